"""Plane-parallel slab benchmarks with dvr_multiple_mc (harness: optical_models.physics.slab).

Fast tests check at the precision their sample counts afford: |m - ref| < 3·se, se
measured (quoted per test; false-failure rate ~0.3% each); the slow ones demand what the
issue asks, 3·se AND 0.5%, with se ~0.1-0.15% so that both bounds are ~3.5 se wide.
"""
import math

import pytest

from optical_models import reference, slab

MC = {"type": "dvr_multiple_mc", "max_depth": -1}
ISO = 1 / (4 * math.pi)
THIN, THICK = (1 / 32, 0.2), (32.0, 1.0)
MCML_TAU, MCML_ALB, MCML_G = slab.MCML["tau0"], slab.MCML["albedo"], slab.MCML["g"]


def _report(m, se, ref):
    print("measured %.6g +- %.2g (%.3f%%) vs published %.6g: %+.3f%%, z = %+.2f"
          % (m, se, 100 * se / ref, ref, 100 * (m / ref - 1), (m - ref) / se))


def _strict(m, se, ref):
    _report(m, se, ref)
    return abs(m - ref) < 3 * se and abs(m - ref) < 0.005 * ref


@pytest.mark.parametrize("mu", [0.5, 1.0])
def test_thin_single_scattering_closed_form(mu):
    """Normalisation: max_depth 2 (single scattering with shadows) vs the closed form
    (se ~2-3% at 64 spp x 1024 pixels)."""
    m, se = slab.slab_radiance({"type": "dvr_multiple_mc", "max_depth": 2}, *THIN, None, 0.1, mu,
                               spp=64, seed=11)
    cf = float(reference.slab_reflected(math.pi / 0.1, 0.2, 1 / 32, 1.0, 0.1, mu, ISO))
    assert abs(m - cf) < 3 * se, (m, se, cf)


@pytest.mark.parametrize("mu", [0.5, 1.0])
def test_disort1_thin_fast(mu):
    """van de Hulst Table 12, tau0 = 1/32, omega = 0.2, mu0 = 0.1 (se ~1% at 256 spp)."""
    ref = slab.DISORT1[THIN][mu]
    m, se = slab.slab_radiance(MC, *THIN, None, 0.1, mu, spp=256, seed=12)
    assert abs(m - ref) < 3 * se, (m, se, ref)


@pytest.mark.parametrize("mu", [0.1, 0.5, 1.0])
def test_disort1_thick_fast(mu):
    """tau0 = 32, omega = 1, mu0 = 0.1 (se ~0.4-0.9% at 128 spp x 256 pixels). Catches the
    float32 spawn-offset skip of the top layer (2-4% low; see optical_models.physics.slab)."""
    ref = slab.DISORT1[THICK][mu]
    m, se = slab.slab_radiance(MC, *THICK, None, 0.1, mu, spp=128, seed=130 + int(10 * mu), size=16)
    _report(m, se, ref)
    assert abs(m - ref) < 3 * se, (m, se, ref)


def test_thick_energy_fast():
    """omega = 1: diffuse R + T = 1 (exp(-320) unscattered); se ~0.6% at 8 x 4096 paths."""
    R, se_r = slab.slab_flux(MC, *THICK, None, 0.1, "top", spp=4096, batches=8, seed=14)
    T, se_t = slab.slab_flux(MC, *THICK, None, 0.1, "bottom", spp=4096, batches=8, seed=15)
    se = math.hypot(se_r, se_t)
    assert abs(R + T - 1) < 3 * se, (R, se_r, T, se_t)


def test_mcml_fast():
    """MCML slab: diffuse reflectance (se ~1.4%) and total transmittance (se ~0.6%)."""
    g = {"type": "hg", "g": MCML_G}
    R, se_r = slab.slab_flux(MC, MCML_TAU, MCML_ALB, g, 1.0, "top", spp=4096, batches=8, seed=21)
    T, se_t = slab.slab_flux(MC, MCML_TAU, MCML_ALB, g, 1.0, "bottom", spp=4096, batches=8, seed=31)
    T += slab.direct_transmittance(MCML_TAU, 1.0)
    assert abs(R - slab.MCML["diffuse_reflectance"]) < 3 * se_r, (R, se_r)
    assert abs(T - slab.MCML["total_transmittance"]) < 3 * se_t, (T, se_t)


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
