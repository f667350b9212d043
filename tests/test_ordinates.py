"""Discrete ordinates (optical_models.solvers.ordinates): quadrature, limits, energy, zonal cross-check.

Deterministic solves (no sampling): tolerances are stated against measured values.
"""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from optical_models.errors import InputError
from optical_models.solvers import grid, ordinates, sweep
from optical_models.solvers.zonal import solve_zonal

LIGHT = [grid.DirectionalLight((0.3, 0.2, -1.0), 1.0)]


def cube(n=6, tau=0.5, albedo=0.8, **kw):
    return grid.GridMedium(np.full((n, n, n), tau), albedo, 0.0, (1.0, 1.0, 1.0), **kw)


@pytest.mark.parametrize("order", [2, 4, 6, 8, 12, 16])
def test_quadrature_and_phase_matrix(order):
    dirs, w = ordinates.level_symmetric(order)
    assert len(w) == order * (order + 2)
    assert abs(w.sum() - 4 * np.pi) < 1e-12
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert np.allclose(w @ dirs, 0.0, atol=1e-12)
    for phase in ("isotropic", ("hg", 0.7), "blinn"):
        P = ordinates.phase_matrix(phase, dirs, w)
        assert np.allclose(P @ w, 1.0, atol=1e-9) and np.allclose(w @ P, 1.0, atol=1e-9)


def test_bad_order():
    with pytest.raises(InputError, match="order"):
        ordinates.solve_ordinates(cube(), LIGHT, order=3)


def test_low_albedo_is_single_scattering():
    """albedo 0: scatter == direct exactly; albedo 1e-3: scatter - direct - sky single scattering
    (Solution.sky, as the integrator subtracts it) is O(albedo) of it."""
    sky = grid.Sky(0.5)
    for a in (0.0, 1e-3):
        m = cube(albedo=a, tau=1.0)
        s = ordinates.solve_ordinates(m, LIGHT + [sky], order=4, sky_directions=8)
        single = np.asarray(s.direct + s.sky)
        if a == 0:
            assert np.array_equal(np.asarray(s.scatter), single) and not np.asarray(s.direct).any()
        else:
            rel = np.abs(np.asarray(s.scatter) - single).max() / single.max()
            assert 0 < rel < 2 * a


def test_energy_conservation_albedo_one():
    """albedo 1: nothing absorbed, collided escape = first-collision power (the scheme's balance,
    measured rel 8e-7 at tol 1e-6; the negative-flux fix-up could lose a little), and the
    first-collision power = the uncollided power removed from the normally incident beam,
    E·A·(1 - e^{-tau L}) (measured rel 2e-7)."""
    m = cube(n=6, tau=0.4, albedo=1.0)
    s = ordinates.solve_ordinates(m, [grid.DirectionalLight((0, 0, -1), 1.0)], order=4, tol=1e-6)
    info = {k: float(np.asarray(v).ravel()[0]) for k, v in s.info.items()}
    assert abs(info["absorbed"]) < 1e-6 * info["first_collision"]
    assert abs(info["escape"] / info["first_collision"] - 1) < 1e-4
    removed = 36.0 * (1 - np.exp(-0.4 * 6))
    assert abs(info["first_collision"] / removed - 1) < 1e-4


@pytest.fixture(scope="module")
def zonal_ref():
    m = cube(n=8, tau=0.5, albedo=0.8)
    z = solve_zonal(m, LIGHT)
    return m, np.asarray(z.scatter - z.direct)


def test_agrees_with_zonal_and_converges_with_order(zonal_ref):
    """Multiple scattering of an isotropic homogeneous 8^3 cube (tau 0.5/voxel, albedo 0.8).
    Measured |S_N - zonal| max / zonal max: S2 0.125, S4 0.059, S8 0.033; means: S2 -7.7%,
    S4 -3.5%, S8 -2.0% (-6.2 / -2.0 / -0.5% before the sweep closed the first-collision source's
    exponential profile in each cell, while zonal took that source uniform in the cell, +2.5% above the
    grid-converged S8 mean; test_grid_convergence_of_the_mean). With zonal's source at its centroid
    (zonal.dipole_transfer) S8 - zonal: mean -0.14%, max 0.035. Tolerance: mean 1.5%, max 0.045."""
    m, ms_z = zonal_ref
    ms = {}
    for order in (2, 4, 8):
        s = ordinates.solve_ordinates(m, LIGHT, order=order)
        assert s.converged and s.radiance.shape == (order * (order + 2), 8, 8, 8, 1)
        ms[order] = np.asarray(s.scatter - s.direct)
    err = {k: np.abs(v - ms_z).max() / ms_z.max() for k, v in ms.items()}
    assert err[8] < 0.045 and abs(ms[8].mean() / ms_z.mean() - 1) < 0.015
    assert err[8] < err[4] < err[2]
    assert np.abs(ms[4] - ms[8]).max() < np.abs(ms[2] - ms[8]).max()


def test_grid_convergence_of_the_mean():
    """The cube of test_agrees_with_zonal... (side 8, sigma_t 0.5, albedo 0.8) at 8^3 and 16^3 voxels:
    S8's mean multiple scattering per volume, measured 0.011282 / 0.011282 (24^3: 0.011229) with the
    exponential first-collision closure; with the source uniform in each cell 0.011508 / 0.011377
    (24^3: 0.011277), the 8^3 value 1.2% above the 16^3 one. Tolerance 0.5%."""
    means = []
    for n in (8, 16):
        m = grid.GridMedium(np.full((n, n, n), 0.5), 0.8, 0.0, (8.0 / n,) * 3)
        s = ordinates.solve_ordinates(m, LIGHT, order=8)
        means.append(float(np.asarray(s.scatter - s.direct).mean()))
    assert abs(means[0] / means[1] - 1) < 0.005, means


def test_exponential_closure_is_exact_in_1d():
    """beta against the 1D transport of a source e^(lam·u) across a cell (midpoint quadrature of the
    exact solution, 20000 points): psi_cell = θ·psi_out + beta·q/tau with no inflow; beta = 0 for a
    uniform source."""
    for x, lam in ((0.5, -5.0), (0.5, 5.0), (3.0, -3.0), (0.05, 2.0), (2.0, 0.0), (1.0, -1.0)):
        t = (np.arange(20000) + 0.5) / 20000
        w = np.exp(lam * t) / np.mean(np.exp(lam * t))                       # cell average 1
        # psi(t)·tau/q = x ∫_0^t w(t') e^{-x (t - t')} dt'
        psi = x * np.exp(-x * t) * np.cumsum(w * np.exp(x * t)) / 20000
        out = x * np.mean(w * np.exp(-x * (1 - t)))
        theta = float(sweep.theta(jnp.float32(x)))
        beta = float(sweep.exponential_closure(jnp.float32(x), jnp.float32(lam)))
        assert abs(psi.mean() - (theta * out + beta)) < 2e-3 * max(psi.mean(), 1e-3), (x, lam, beta)
    assert abs(float(sweep.exponential_closure(jnp.float32(0.7), jnp.float32(0.0)))) < 1e-6


def test_hg_zero_equals_isotropic():
    m = cube()
    a = ordinates.solve_ordinates(m, LIGHT, order=4)
    b = ordinates.solve_ordinates(m, LIGHT, order=4, phase=("hg", 0.0))
    assert np.allclose(np.asarray(a.scatter), np.asarray(b.scatter), rtol=1e-5, atol=0)


def test_anisotropic_source_averages_to_g():
    """Solution.source(ω) (HG 0.6, light + sky) averaged over 256 Fibonacci directions = the isotropic
    g within the quadrature error of the sharp HG lobe (measured max 1.4%, mean -0.7%)."""
    m = cube(tau=1.0)
    s = ordinates.solve_ordinates(m, LIGHT + [grid.Sky(0.3)], order=4, phase=("hg", 0.6))
    d, w = grid.fibonacci_sphere(256)
    src = np.stack([np.asarray(s.source(x)) for x in d])
    g = np.asarray(s.g)
    avg = np.einsum("k,k...->...", w, src) / (4 * np.pi)
    assert np.abs(avg - g).max() < 0.03 * g.max()
    assert np.abs(src - g[None]).max() > 0.5 * g.max()      # and it is anisotropic (measured 1.86)


def test_vacuum_and_opaque_voxels_no_nan():
    sig = np.full((6, 6, 6), 0.3)
    sig[:, :, :2] = 0.0
    sig[2:4, 2:4, 3:5] = 1e6
    m = grid.GridMedium(sig, 0.9, 0.5, (1.0, 1.0, 1.0))
    lights = [grid.PointLight((1.0, 3.0, 3.0), 5.0), grid.DirectionalLight((1, 0, 0), 1.0), grid.Sky(0.2)]
    for phase in (("hg", 0.7), "blinn"):
        s = ordinates.solve_ordinates(m, lights, order=4, phase=phase, warn_ray_effects=False)
        for field in (s.scatter, s.radiance, s.source((0.0, 0.0, 1.0))):
            assert np.all(np.isfinite(np.asarray(field))) and (np.asarray(field) >= 0).all()
        assert s.converged and s.iterations < 120     # measured: HG 70, blinn 66 iterations


def test_ray_effects_warned_and_measured():
    """Thin 10^3 cube (tau 0.05/voxel, albedo 0.9), point light at the centre: the multiple scattering
    on a ring of voxels (radius 3-4) around it should be nearly uniform.  Spread (max-min)/mean
    measured: S2 0.466 (ray effects, warned), S4 0.079, S8 0.104 (the ring's own radial spread)."""
    m = cube(n=10, tau=0.05, albedo=0.9)
    light = [grid.PointLight((5.0, 5.0, 5.0), 10.0)]
    yy, xx = np.mgrid[0:10, 0:10]
    r = np.hypot(xx - 4.5, yy - 4.5)
    ring = (r > 3) & (r < 4)
    spread = {}
    for order in (2, 8):
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            s = ordinates.solve_ordinates(m, light, order=order)
        assert any("ray effects" in str(r.message) for r in rec) == (order == 2)
        v = np.asarray(s.scatter - s.direct)[5, ..., 0][ring]
        spread[order] = (v.max() - v.min()) / v.mean()
    assert spread[2] > 3 * spread[8]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ordinates.solve_ordinates(cube(tau=0.5), LIGHT, order=2)


@pytest.mark.slow
def test_gradient_matches_finite_difference():
    """d Σ scatter / d (sigma_t scale) through the implicit adjoint vs central differences
    (h = 1e-2; 4^3 S2: measured 1.4e-6 relative; 6^3 S4: 4e-6)."""
    base = np.full((4, 4, 4), 0.5)

    def total(k):
        gm = grid.GridMedium(base * k, 0.8, 0.0, (1.0, 1.0, 1.0))
        return jnp.sum(ordinates.solve_ordinates(gm, LIGHT, order=2, tol=1e-6, warn_ray_effects=False).scatter)
    g = float(jax.grad(total)(1.0))
    fd = float((total(1.01) - total(0.99)) / 0.02)
    assert abs(g / fd - 1) < 1e-3


def test_non_convergence_reported():
    with pytest.warns(RuntimeWarning, match="did not converge"):
        s = ordinates.solve_ordinates(cube(albedo=0.99, tau=1.0), LIGHT, order=2, max_iter=2)
    assert not s.converged and s.iterations == 2


def test_gmres_beats_source_iteration_at_high_albedo():
    """6^3 cube, tau 2/voxel (12 mfp across), albedo 0.99, S2: source iteration converges at rate
    rho ~ 0.83 (measured 90 sweeps), Newton-GMRES in 27 sweeps + matvecs; both solve the same
    fixed point (measured max difference 8e-5 of max S, within SI's own error, tol 1e-4).
    method='auto' estimates rho (measured 0.90 here, 0.45 at albedo 0.5) and picks accordingly."""
    m = grid.GridMedium(np.full((6, 6, 6), 2.0, np.float32), 0.99, 0.0, (1.0, 1.0, 1.0))
    si = ordinates.solve_ordinates(m, LIGHT, order=2, method="source_iteration")
    gm = ordinates.solve_ordinates(m, LIGHT, order=2, method="gmres")
    assert si.converged and gm.converged and gm.method.endswith("gmres")
    assert gm.iterations < 0.5 * si.iterations
    assert gm.residual < 1e-4
    ms = np.asarray(si.scatter)
    assert np.abs(np.asarray(gm.scatter) - ms).max() < 3e-4 * ms.max()
    auto = ordinates.solve_ordinates(m, LIGHT, order=2, rho_switch=0.85)
    assert auto.method.endswith("gmres") and 0.85 < auto.info["spectral_radius"] < 0.95
    low = ordinates.solve_ordinates(cube(albedo=0.5, tau=2.0), LIGHT, order=2)
    assert low.method.endswith("source_iteration") and low.info["spectral_radius"] < 0.6


def test_gmres_non_convergence_reported_and_bad_method():
    with pytest.warns(RuntimeWarning, match="did not converge") as rec:
        s = ordinates.solve_ordinates(cube(albedo=0.99, tau=2.0), LIGHT, order=2, method="gmres", max_iter=4)
    assert not s.converged and s.iterations <= 4
    assert not any("method='gmres'" in str(r.message) for r in rec)   # no advice to use what was used
    with pytest.raises(InputError, match="method"):
        ordinates.solve_ordinates(cube(), LIGHT, method="dsa")


@pytest.mark.slow
def test_gmres_gradient_matches_finite_difference():
    """As test_gradient_matches_finite_difference, through the Newton-GMRES forward solve (albedo 0.95)."""
    base = np.full((4, 4, 4), 1.0)

    def total(k):
        gm = grid.GridMedium(base * k, 0.95, 0.0, (1.0, 1.0, 1.0))
        return jnp.sum(ordinates.solve_ordinates(gm, LIGHT, order=2, tol=1e-6, method="gmres",
                                                 warn_ray_effects=False).scatter)
    g = float(jax.grad(total)(1.0))
    fd = float((total(1.01) - total(0.99)) / 0.02)
    assert abs(g / fd - 1) < 1e-3


def test_auto_hands_over_to_gmres_where_the_probe_underestimates_rho():
    """A conservative slab, 64 cells of optical depth 0.5 (tau0 32, one lateral cell 1000 thicknesses
    wide), sun at mu0 0.1, S4: the 4-sweep probe reads rho ~0.9 from below while source iteration
    converges far slower (at 531faa3's probe, S12 at nz 64 stopped after 200 sweeps, R(μ=1) -4.2%
    for -1.7%). 'auto' must end converged, at GMRES's answer (tol 1e-4), within max_iter."""
    m = grid.GridMedium(np.full((64, 1, 1), 0.5, np.float32), 1.0, 0.0, (64000.0, 64000.0, 1.0))
    sun = [grid.DirectionalLight((np.sqrt(1 - 0.01), 0.0, -0.1), 1.0)]
    gm = ordinates.solve_ordinates(m, sun, order=4, method="gmres")
    auto = ordinates.solve_ordinates(m, sun, order=4)
    assert gm.converged and auto.converged and auto.method.endswith("gmres")
    ref = np.asarray(gm.scatter)
    assert np.abs(np.asarray(auto.scatter) - ref).max() < 1e-3 * ref.max()


def test_max_stop_ends_sooner_where_cells_are_nearly_empty_and_keeps_its_bound():
    # A dense 2³ core (tau 2 per voxel, albedo 0.9) in a near-vacuum 6³ grid (tau 1e-3): the elementwise
    # test waits for the empty cells' radiance, which converges as slowly as the core's but from far
    # below it; stop='max' ends when max|Δpsi| <= tol·max psi. Its error against a tight solve is at
    # most Δ·rho/(1 - rho), rho the contraction of the sweeps ('auto' measures 0.61, from below: margin 2).
    # Measured: 12 -> 8 sweeps, max error 0.0010 -> 0.0074 (bound 0.031).
    sig = np.full((6, 6, 6), 1e-3, np.float32)
    sig[2:4, 2:4, 2:4] = 2.0
    m = grid.GridMedium(sig, 0.9, 0.0, (1.0, 1.0, 1.0))
    ref = ordinates.solve_ordinates(m, LIGHT, order=2, tol=1e-6, method="gmres")
    rho = float(ordinates.solve_ordinates(m, LIGHT, order=2, tol=1e-2).info["spectral_radius"])
    runs = {stop: ordinates.solve_ordinates(m, LIGHT, order=2, tol=1e-2, method="source_iteration", stop=stop)
            for stop in ordinates.STOPS}
    assert runs["max"].iterations < runs["elementwise"].iterations
    err = float(jnp.max(jnp.abs(runs["max"].radiance - ref.radiance)) / jnp.max(ref.radiance))
    assert err <= 2 * 1e-2 * rho / (1 - rho)
    with pytest.raises(InputError, match="'stop'"):
        ordinates.solve_ordinates(m, LIGHT, order=2, stop="l2")


def test_dsa_reaches_the_unaccelerated_fixed_point_in_fewer_sweeps():
    """Diffusion synthetic acceleration (``solvers/dsa.py``) keeps T's fixed point: 8^3 cube, tau 1 per
    voxel (8 mfp across), albedo 0.95, S4, Newton-GMRES at tol 1e-3 with and without the DSA
    preconditioner against an unaccelerated tol-1e-6 solve.  Measured: DSA 12 sweeps + matvecs, relative
    L2 error of S 2.1e-5; unaccelerated 21, 2.9e-5; 'auto' (probe rho 0.82 > 0.6) takes the DSA path in
    11 (4e-5); source iteration (stop 'max') needs 35 for 1.1e-3.  A sign or scale error in the correction (F/4π) makes the
    preconditioned GMRES slower than the plain one, or its answer wrong."""
    m = grid.GridMedium(np.full((8, 8, 8), 1.0, np.float32), 0.95, 0.0, (1.0, 1.0, 1.0))
    ref = ordinates.solve_ordinates(m, LIGHT, order=4, tol=1e-6, method="gmres", accelerate=None, stop="max")
    runs = {a: ordinates.solve_ordinates(m, LIGHT, order=4, tol=1e-3, method="gmres", accelerate=a) for a in ("dsa", None)}
    s_ref = np.asarray(ref.scatter)
    err = {a: float(np.linalg.norm(np.asarray(r.scatter) - s_ref) / np.linalg.norm(s_ref)) for a, r in runs.items()}
    assert runs["dsa"].converged and err["dsa"] < 1e-3
    assert runs["dsa"].iterations < 0.7 * runs[None].iterations
    # converged is the solver's own stop, the 2-norm residual here: at tol 1e-7 it stops after 17 of
    # 200 sweeps with a max-norm residual of 2e-7 (it used to say converged=False, with a warning)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tight = ordinates.solve_ordinates(m, LIGHT, order=4, tol=1e-7, method="gmres")
    assert tight.converged and tight.iterations < 100
    auto = ordinates.solve_ordinates(m, LIGHT, order=4, tol=1e-3)
    assert auto.method.endswith("gmres") and auto.info["spectral_radius"] > 0.6
    with pytest.raises(InputError, match="'accelerate'"):
        ordinates.solve_ordinates(m, LIGHT, order=2, accelerate="cmfd")
