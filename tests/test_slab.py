"""Plane-parallel slab benchmarks with dvr_multiple_mc (harness: optical_models.physics.slab).

Default tests check the published values at sample counts whose 3-sigma band is narrower than 1%
of the value, so a 1% bias fails them: |m - ref| < 3·se AND 3·se < 1% (se measured: the pixel
spread of a laterally uniform slab, or the spread of independent batches; the se each count gives
is quoted per test, measured with seeds 5-31). Seeds are fixed, so a run always passes or always
fails; over seeds the false-failure rate is ~0.3% per check. The slow tests (-m slow) demand what
the README quotes, 3·se AND 0.5%, with se ~0.1-0.15%.
"""
import math

import pytest

from optical_models.physics import reference, slab

MC = {"type": "dvr_multiple_mc", "max_depth": -1}
ISO = 1 / (4 * math.pi)
THIN, THICK = (1 / 32, 0.2), (32.0, 1.0)
MCML_TAU, MCML_ALB, MCML_G = slab.MCML["tau0"], slab.MCML["albedo"], slab.MCML["g"]


def _report(m, se, ref):
    print("measured %.6g +- %.2g (%.3f%%) vs published %.6g: %+.3f%%, z = %+.2f"
          % (m, se, 100 * se / ref, ref, 100 * (m / ref - 1), (m - ref) / se))


def _separates_1_percent(m, se, ref):
    _report(m, se, ref)
    return abs(m - ref) < 3 * se and 3 * se < 0.01 * ref


def _strict(m, se, ref):
    _report(m, se, ref)
    return abs(m - ref) < 3 * se and abs(m - ref) < 0.005 * ref


@pytest.mark.parametrize("mu", [0.5, 1.0])
def test_thin_single_scattering_closed_form(mu):
    """Normalisation: max_depth 2 (single scattering with shadows) vs the closed form
    (se 0.25-0.3% at 4096 spp x 1024 pixels)."""
    m, se = slab.slab_radiance({"type": "dvr_multiple_mc", "max_depth": 2}, *THIN, None, 0.1, mu,
                               spp=4096, seed=11)
    cf = float(reference.slab_reflected(math.pi / 0.1, 0.2, 1 / 32, 1.0, 0.1, mu, ISO))
    assert _separates_1_percent(m, se, cf), (m, se, cf)


# spp x 1024 pixels: se 0.36%, 0.84%, 1.2% at 256 spp, so 512/2560/5120 spp give 0.25-0.27%
@pytest.mark.parametrize("mu,spp", [(0.1, 512), (0.5, 2560), (1.0, 5120)])
def test_disort1_thin(mu, spp):
    """van de Hulst Table 12, tau0 = 1/32, omega = 0.2, mu0 = 0.1."""
    ref = slab.DISORT1[THIN][mu]
    m, se = slab.slab_radiance(MC, *THIN, None, 0.1, mu, spp=spp, seed=12)
    assert _separates_1_percent(m, se, ref), (m, se, ref)


# spp x 256 pixels (size 16): se 0.40%, 0.72%, 0.92% at 128 spp, so 256, 768 and 1280 spp give 0.28%,
# 0.29% and 0.29% (~4 s and ~8 s); mu = 1 at 1280 spp measured se 0.26% (3 se 0.79% < 1%; -0.04%,
# z -0.14; 9.8 s at load 4.6, 137 s at load 17 on the 2 shared cores)
@pytest.mark.parametrize("mu,spp", [(0.1, 256), (0.5, 768), (1.0, 1280)])
def test_disort1_thick(mu, spp):
    """tau0 = 32, omega = 1, mu0 = 0.1. Catches the float32 spawn-offset skip of the top layer
    (2-4% low; see optical_models.physics.slab)."""
    ref = slab.DISORT1[THICK][mu]
    m, se = slab.slab_radiance(MC, *THICK, None, 0.1, mu, spp=spp, seed=130 + int(10 * mu), size=16)
    assert _separates_1_percent(m, se, ref), (m, se, ref)


def test_mcml():
    """MCML slab: diffuse reflectance and total transmittance. se 1.24% (R) and 0.6% (T) at
    8 x 4096 paths; R at 32 x 32768 gave 0.25-0.31% (3 seeds), T at 16 x 16384 0.21-0.22%."""
    g = {"type": "hg", "g": MCML_G}
    R, se_r = slab.slab_flux(MC, MCML_TAU, MCML_ALB, g, 1.0, "top", spp=32768, batches=32, seed=21)
    T, se_t = slab.slab_flux(MC, MCML_TAU, MCML_ALB, g, 1.0, "bottom", spp=16384, batches=16, seed=31)
    T += slab.direct_transmittance(MCML_TAU, 1.0)
    assert _separates_1_percent(R, se_r, slab.MCML["diffuse_reflectance"]), (R, se_r)
    assert _separates_1_percent(T, se_t, slab.MCML["total_transmittance"]), (T, se_t)


@pytest.mark.slow
@pytest.mark.parametrize("mu,spp", [(0.1, 2048), (0.5, 8192), (1.0, 16384)])
def test_disort1_thin_precise(mu, spp):
    ref = slab.DISORT1[THIN][mu]
    m, se = slab.slab_radiance(MC, *THIN, None, 0.1, mu, spp=spp, seed=41)
    assert _strict(m, se, ref), (m, se, ref)


@pytest.mark.slow
@pytest.mark.parametrize("mu,spp", [(0.1, 512), (0.5, 1024), (1.0, 2048)])
def test_disort1_thick_precise(mu, spp):
    ref = slab.DISORT1[THICK][mu]
    m, se = slab.slab_radiance(MC, *THICK, None, 0.1, mu, spp=spp, seed=51)
    assert _strict(m, se, ref), (m, se, ref)


@pytest.mark.slow
def test_thick_energy_precise():
    R, se_r = slab.slab_flux(MC, *THICK, None, 0.1, "top", spp=32768, batches=16, seed=101)
    T, se_t = slab.slab_flux(MC, *THICK, None, 0.1, "bottom", spp=32768, batches=16, seed=201)
    assert _strict(R + T, math.hypot(se_r, se_t), 1.0), (R, se_r, T, se_t)


@pytest.mark.slow
def test_mcml_precise():
    g = {"type": "hg", "g": MCML_G}
    R, se_r = slab.slab_flux(MC, MCML_TAU, MCML_ALB, g, 1.0, "top", spp=65536, batches=32, seed=61)
    T, se_t = slab.slab_flux(MC, MCML_TAU, MCML_ALB, g, 1.0, "bottom", spp=65536, batches=16, seed=71)
    T += slab.direct_transmittance(MCML_TAU, 1.0)
    assert _strict(R, se_r, slab.MCML["diffuse_reflectance"]), (R, se_r)
    assert _strict(T, se_t, slab.MCML["total_transmittance"]), (T, se_t)
