"""Grid-solver integrators against the published slab values (harness: optical_models.physics.slab).

The renders are deterministic (exact single scattering + the grid solve; 1 spp, 4x4 pixels of
a laterally uniform slab), so each tolerance is a measured error (benchmarks/grid_slab.py at
commits 922de90 and b90991a, benchmarks/results/grid_slab.json; the same unless stated) plus a
stated margin, never a noise bound.
Every tolerance is also checked to FAIL for dvr_single_scatter (no multiple scattering), so a
solver whose S_ms vanished would not pass. Grid: resolution "3 3 nz" (the slab is laterally
uniform), the project's dvr medium with constant coefficients (the grid solvers cannot
resample Mitsuba's homogeneous medium at b90991a), thickness 1000 world units.
"""
import pytest

from optical_models.physics import slab
from optical_models.app.render import plugin_exists

THIN, THICK = (1 / 32, 0.2), (32.0, 1.0)
THIN_WIDTH = 40.0    # at mu0 = mu = 0.1 the rays cross 10 thicknesses laterally through the slab
THICK_WIDTH = 8.0    # the light is spent within a few thicknesses
THICK_STEP = 0.25    # world units: the default (0.5 optical depth) makes single scattering 64% low at mu = 1


def need(name):
    if not plugin_exists(name):
        pytest.skip("%s not available" % name)


def dvr(tau0, albedo, phase=None):
    return {"type": "dvr", "sigma_t": tau0 / slab.THICKNESS, "albedo": albedo,
            "phase": phase or {"type": "isotropic"}}


def radiance(integrator, case, mu):
    width = THIN_WIDTH if case == THIN else THICK_WIDTH
    if case == THICK:
        integrator = dict(integrator, step_size=THICK_STEP)
    m, _ = slab.slab_radiance(integrator, *case, None, 0.1, mu, spp=1, size=4, width=width, medium=dvr(*case))
    return m / slab.DISORT1[case][mu] - 1


def grid(name, nz, **params):
    return dict({"type": name, "resolution": "3 3 %d" % nz}, **params)


@pytest.fixture(scope="module")
def single_scatter_errors():
    """dvr_single_scatter's errors: -1.36% (thin, mu = 1), -71.5% (thick, mu = 1)."""
    ss = {"type": "dvr_single_scatter"}
    return {"thin": radiance(ss, THIN, 1.0), "thick": radiance(ss, THICK, 1.0)}


# ---------------------------------------------------------------- thin: tau0 1/32, albedo 0.2
# Multiple scattering is 1.36% of R here. Measured at mu = 1 (the same within 0.04% at mu = 0.1,
# 0.5; no dependence on nz 4..16): S2 -0.79%, S4 -0.60%, S8 -0.43%, P1 -0.75%, P3 -0.55%, zonal
# -1.36% (= single scattering). Tolerance: measured + 0.15% (solver changes of that size are
# worth a look), all well below the 1.36% of single scattering.
THIN_TOL = [("dvr_discrete_ordinates", {"order": 8}, 0.0060), ("dvr_pn", {"order": 3}, 0.0070)]


@pytest.mark.parametrize("name,params,tol", THIN_TOL)
def test_disort1_thin(single_scatter_errors, name, params, tol):
    need(name)
    err = radiance(grid(name, 4, **params), THIN, 1.0)
    assert abs(single_scatter_errors["thin"]) > tol            # the tolerance rejects single scattering
    assert abs(err) < tol, (name, params, err)


def test_disort1_thin_zonal(single_scatter_errors):
    """Until 359cc98 zonal's far-pair form factors went negative on these flat voxels (aspect ~36-210),
    S_ms was clipped to 0 and R equalled single scattering (-1.36%); with F >= 0 (and the aspect
    warning) measured -0.12% at mu = 1 (after 359cc98, python -m benchmarks.grid_slab)."""
    need("dvr_zonal")
    err = radiance(grid("dvr_zonal", 4), THIN, 1.0)
    assert abs(err) < 0.5 * abs(single_scatter_errors["thin"]), err


# ---------------------------------------------------------------- thick: tau0 32, albedo 1
# Vertical resolution limits every solver here: with nz voxels a cell is 32/nz optical depths
# thick, and R at mu = 1 comes from the top ~1 optical depth, where the trilinear lookup holds the
# top cell's (deeper, larger) L_ms up to the surface. Measured R(mu = 1) errors for nz 32/64/128
# (b90991a): P1 +44.5/+15.1/+2.3%, P3 +55.6/+22.0/+6.3%, S4 +23.4/+7.4/-2.9% (S_N now converges;
# at 922de90 it stopped at 200 source iterations: +21.0/+5.6/-4.5%). Zonal: see the xfail below.

def test_disort1_thick_pn_converges_in_vertical_resolution(single_scatter_errors):
    """P1, mu = 1: the error must shrink by more than 2x when nz doubles 32 -> 64 (measured 2.9x),
    and at nz 64 stay within 20% (measured +15.1%; single scattering: -71.5%)."""
    need("dvr_pn")
    e32 = radiance(grid("dvr_pn", 32, order=1), THICK, 1.0)
    e64 = radiance(grid("dvr_pn", 64, order=1), THICK, 1.0)
    assert abs(single_scatter_errors["thick"]) > 0.20
    assert abs(e64) < 0.5 * abs(e32), (e32, e64)
    assert abs(e64) < 0.20, e64


def test_disort1_thick_ordinates_first_collision_closure():
    """S8, nz 32 (1 optical depth per cell), mu = 1: measured +1.75% (mu 0.1 / 0.5: -3.0 / -0.03%) with
    the exponential first-collision closure (solvers.ordinates); +26.9% with the source uniform in each
    cell (the top cell's first collisions sit in its top 0.1 optical depth). Tolerance 3%."""
    need("dvr_discrete_ordinates")
    err = radiance(grid("dvr_discrete_ordinates", 32, order=8), THICK, 1.0)
    assert abs(err) < 0.03, err


def test_disort1_thick_s12_within_two_percent(single_scatter_errors):
    """Issue 13's target, R(mu = 1) within 2% at nz <= 64, met by the angular order: S12 at nz 32 on one
    lateral voxel 1000 thicknesses wide (a 1D solve, as benchmarks/grid_slab.py runs it) measured -1.10%
    (nz 64: -1.66%; S16 -0.56 / -1.17%; S8 -2.15 / -2.59%, which fails). Tolerance 2%."""
    need("dvr_discrete_ordinates")
    integ = dict(type="dvr_discrete_ordinates", order=12, resolution="1 1 32", step_size=THICK_STEP,
                 max_steps=10 ** 7)
    m, _ = slab.slab_radiance(integ, *THICK, None, 0.1, 1.0, spp=1, size=4, width=1000.0, medium=dvr(*THICK))
    err = m / slab.DISORT1[THICK][1.0] - 1
    assert abs(single_scatter_errors["thick"]) > 0.02
    assert abs(err) < 0.02, err


def test_disort1_thick_s8_product_within_two_percent(single_scatter_errors):
    """The same target with S8 on the product set (directions 'product': double-Gauss polar cosines,
    exact on each hemisphere; 96 directions): at nz 32 on the 1D slab measured +0.87% (nz 64 +0.20%;
    mu 0.1 / 0.5 at nz 32: -3.9 / -1.4%), where LQn's S8 gives -2.15% (nz 64 -2.61%). Tolerance 2%."""
    need("dvr_discrete_ordinates")
    integ = dict(type="dvr_discrete_ordinates", order=8, directions="product", resolution="1 1 32",
                 step_size=THICK_STEP, max_steps=10 ** 7)
    m, _ = slab.slab_radiance(integ, *THICK, None, 0.1, 1.0, spp=1, size=4, width=1000.0, medium=dvr(*THICK))
    err = m / slab.DISORT1[THICK][1.0] - 1
    assert abs(single_scatter_errors["thick"]) > 0.02
    assert abs(err) < 0.02, err


@pytest.mark.slow
@pytest.mark.parametrize("mu", [0.1, 0.5, 1.0])
def test_disort1_thick_s8_fine(single_scatter_errors, mu):
    """S8 at nz 128 (0.25 optical depth per cell), 5 lateral voxels at width 8:
    measured -2.69/-2.37/-2.65% at mu 0.1/0.5/1 with the exponential first-collision closure; with 3
    lateral voxels -3.43/-3.93/-4.95% (before the closure -1.95/-0.04/+0.12%, where its vertical error
    cancelled this negative bias). Tolerance 4%; single scattering: -35 to -72%."""
    need("dvr_discrete_ordinates")
    m, _ = slab.slab_radiance(dict(type="dvr_discrete_ordinates", order=8, resolution="5 5 128",
                                   step_size=THICK_STEP), *THICK, None, 0.1, mu, spp=1, size=4,
                              width=THICK_WIDTH, medium=dvr(*THICK))
    err = m / slab.DISORT1[THICK][mu] - 1
    assert abs(single_scatter_errors["thick"]) > 0.04          # single scattering fails this tolerance
    assert abs(err) < 0.04, (mu, err)


@pytest.mark.slow
@pytest.mark.xfail(reason="zonal does not converge in nz on the flat voxels of a wide slab: at 922de90 R(mu=1) "
                          "-7.8/-32.7% at nz 32/64 (form-factor rows lose flux); at b90991a (balanced) R(mu=1) "
                          "+31.8/+11.9% but R(mu=0.1) +9.7/+10.7% (and +20.7% at nz 128)", strict=False)
def test_disort1_thick_zonal_converges():
    need("dvr_zonal")
    for mu in (0.1, 1.0):
        e32 = radiance(grid("dvr_zonal", 32), THICK, mu)
        e64 = radiance(grid("dvr_zonal", 64), THICK, mu)
        assert abs(e64) < abs(e32), (mu, e32, e64)


# ---------------------------------------------------------------- MCML: tau0 2, albedo 0.9, HG g 0.75
# Until the first angular moment was stored, S_N kept the multiply scattered radiance's angular
# mean (R +38..+46%, T -26%); with the first moment only (L_ms1 = 3·g1·J/4π), S8 R -23.5%, T -5.1%.
# Now (solvers.delta_m): delta-M at order N/2, moments of the collided radiance to l = N/2 times
# the unscaled g^l, and the forward-peak light scattered with the exact phase function. The grid's
# vacuum side faces leak laterally diffusing light that the infinite slab keeps, so the width is
# 64 thicknesses (benchmarks/grid_slab.py: S8 nz 8 R -7.5 / -2.7 / -2.2% at widths 8 / 24 / 64).
MCML_WIDTH = 64.0


def mcml(integrator, side):
    g = {"type": "hg", "g": slab.MCML["g"]}
    v, _ = slab.slab_flux(integrator, slab.MCML["tau0"], slab.MCML["albedo"], g, 1.0, side, spp=512, batches=4,
                          width=MCML_WIDTH, medium=dvr(slab.MCML["tau0"], slab.MCML["albedo"], g))
    if side == "bottom":
        v += slab.direct_transmittance(slab.MCML["tau0"], 1.0)
        return v / slab.MCML["total_transmittance"] - 1
    return v / slab.MCML["diffuse_reflectance"] - 1


def test_mcml_ordinates_delta_m():
    """S8, nz 8: measured diffuse R -2.2%, total T -0.9% at these 512 x 4 meter samples (fixed seeds;
    standard error 0.7%, 1.6%: the values at 16384 x 8 are -1.43%, -0.49%). Tolerance R 3.5%, T 2%:
    single scattering (R -84%, T -52%) and the first-moment form before delta-M (R -23.5%, T -5.1%)
    fail it."""
    need("dvr_discrete_ordinates")
    r = mcml(grid("dvr_discrete_ordinates", 8, order=8), "top")
    t = mcml(grid("dvr_discrete_ordinates", 8, order=8), "bottom")
    assert abs(r) < 0.035 and abs(t) < 0.02, (r, t)


def test_mcml_sp3_higher_moments():
    """SP3, nz 8: measured diffuse R -0.98%, total T -0.16% (8192 x 4 meter samples; standard error
    0.16%, 0.26%). Before the first-collision source's l = 2, 3 moments entered the phi_2 equation and
    the gather took SP3's l = 2, 3 moments (along the slab normal), R was +7.7% at nz 8 and +18.7% at
    nz 32 (a fluence 20% high cancelling the l <= 1 gather's truncation, -16% even on the exact field);
    with the sources but the l <= 1 gather R was -22.8%. Tolerance R 3%, T 2% (both fail)."""
    need("dvr_pn")
    r = mcml(grid("dvr_pn", 8, order=3), "top")
    t = mcml(grid("dvr_pn", 8, order=3), "bottom")
    assert abs(r) < 0.03 and abs(t) < 0.02, (r, t)
