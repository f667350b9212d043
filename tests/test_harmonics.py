"""P-N grid solver (optical_models.solvers.harmonics): P1 and SP3 with Marshak vacuum boundaries.

Deterministic checks (no sampling, so no false-failure rate); every tolerance is a measured value
with a stated margin (measurements on this machine, float32).
"""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from optical_models.errors import InputError
from optical_models.solvers import grid, harmonics, zonal

SP = (1.0, 1.0, 1.0)
SUN = [grid.DirectionalLight((0.0, 0.0, -1.0), 1.0)]


def cube(n, tau, albedo, emission=0.0):
    return grid.GridMedium(np.full((n, n, n), tau, np.float32), albedo, emission, SP)


def solve(m, lights, order, **kw):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s = harmonics.solve_pn(m, lights, order=order, **kw)
    return s, [str(x.message) for x in w if issubclass(x.category, RuntimeWarning)]


def multiple(s):
    return np.asarray(s.scatter - s.direct)


def l1(a, b):
    return float(np.abs(a - b).sum() / np.abs(b).sum())


def slab_transport(T, c, q, n, n_mu=32, sub=8):
    """Exact 1D transport (S_64-like Gauss quadrature, step characteristics, source iteration)
    for a slab of optical thickness T (sigma_t = 1), albedo c, uniform isotropic source q:
    fluence averaged over n cells."""
    N = n * sub
    h = T / N
    mu, w = np.polynomial.legendre.leggauss(2 * n_mu)
    t = h / np.abs(mu)
    e = np.exp(-t)
    phi = np.zeros(N)
    for _ in range(2000):
        S = (c * phi + q) / 2
        psi = np.zeros_like(mu)
        new = np.zeros(N)
        fwd, bwd = mu > 0, mu < 0
        for i in range(N):                      # both sweeps at once: cell i forward, N-1-i backward
            for sel, j in ((fwd, i), (bwd, N - 1 - i)):
                out = psi[sel] * e[sel] + S[j] * (1 - e[sel])
                new[j] += np.sum(w[sel] * (S[j] + (psi[sel] - out) / t[sel]))
                psi[sel] = out
        if np.max(np.abs(new - phi)) < 1e-9:
            break
        phi = new
    return new.reshape(n, sub).mean(1)


def test_albedo_zero_has_no_scattering_and_small_albedo_is_single_scattering():
    m = cube(6, 1.0, 0.0, emission=0.3)
    s, _ = solve(m, SUN + [grid.Sky(0.5)], 1, sky_directions=8)
    assert float(jnp.max(jnp.abs(s.scatter))) == 0.0 and float(jnp.max(jnp.abs(s.direct))) == 0.0
    # albedo 1e-3: S = direct + sky single scattering + O(albedo) multiple scattering
    m = cube(6, 1.0, 1e-3)
    sky = grid.Sky(0.5)
    single = np.asarray(m.albedo * m.sigma_t * (grid.direct_fluence(m, SUN).fluence
                                                + grid.sky_fluence(m, sky, 8)) / (4 * np.pi))
    for order in (1, 3):
        s, _ = solve(m, SUN + [sky], order, sky_directions=8)
        np.testing.assert_allclose(np.asarray(s.scatter), single, rtol=3e-3)   # measured < 1e-3


def test_slab_sp3_closer_to_transport_than_p1():
    # slab of optical thickness 4, albedo 0.9, uniform emission: a 32x1x1 grid with 1e4-wide
    # voxels (lateral boundary terms ~1e-9 of the absorption); exact 1D transport as reference.
    # measured mean |error| of the fluence: P1 5.0%, SP3 1.2%; total P1 -4.4%, SP3 -0.7%
    n, T, c, C = 32, 4.0, 0.9, 0.05
    m = grid.GridMedium(np.ones((n, 1, 1), np.float32), c, C, (1e4, 1e4, T / n))
    ref = slab_transport(T, c, 4 * np.pi * C, n)
    err = {}
    for order in (1, 3):
        s, _ = solve(m, None, order)
        phi = np.asarray(s.scatter)[:, 0, 0, 0] * 4 * np.pi / c
        err[order] = float(np.mean(np.abs(phi / ref - 1)))
    assert err[3] < 0.02 and err[1] > 0.03 and err[3] < 0.5 * err[1], err


def test_thick_cube_agrees_with_zonal():
    # 8^3 voxels, tau·l = 2 (16 mfp across), albedo 0.9, sun from +z.  Measured total S relative to
    # zonal: P1 +12.9%, SP3 +16.7% (both converge with resolution: P1 on 12^3 +7.5% against zonal
    # 12^3; the difference is mostly the P1/SP3 discretisation of the steep first-collision source)
    m = cube(8, 2.0, 0.9)
    z = zonal.solve_zonal(m, SUN)
    tz = float(np.sum(np.asarray(z.scatter)))
    for order, tol in ((1, 0.15), (3, 0.19)):
        s, warns = solve(m, SUN, order)
        assert s.converged and not warns
        np.testing.assert_allclose(np.asarray(s.direct), np.asarray(z.direct), rtol=1e-6)
        assert abs(float(np.sum(np.asarray(s.scatter))) / tz - 1) < tol


def test_p1_much_worse_in_thin_cube_and_warns():
    # measured L1 error of the multiple scattering against zonal: 10^3 tau 1 (10 mfp): P1 0.060;
    # 8^3 tau 0.03 (0.24 mfp): P1 0.239, SP3 0.117
    thick = cube(10, 1.0, 0.9)
    p_thick, w_thick = solve(thick, SUN, 1)
    e_thick = l1(multiple(p_thick), multiple(zonal.solve_zonal(thick, SUN)))
    thin = cube(8, 0.03, 0.9)
    z_thin = multiple(zonal.solve_zonal(thin, SUN))
    p_thin, w_thin = solve(thin, SUN, 1)
    s_thin, _ = solve(thin, SUN, 3)
    e_thin, e_sp3 = l1(multiple(p_thin), z_thin), l1(multiple(s_thin), z_thin)
    assert not w_thick and any("optically thin" in w for w in w_thin)
    assert e_thick < 0.08 and e_thin > 3 * e_thick
    assert e_sp3 < 0.6 * e_thin


def test_no_nan_with_vacuum_and_huge_extinction_and_floor_warning():
    sig = np.zeros((8, 8, 8), np.float32)
    sig[3:5, 3:5, 3:5] = 1e6
    sig[0] = 0.5
    m = grid.GridMedium(sig, 0.9, 0.1, SP)
    for order in (1, 3):
        s, warns = solve(m, SUN + [grid.Sky(0.5)], order, sky_directions=16)
        assert np.all(np.isfinite(np.asarray(s.scatter))) and s.converged
        assert s.info["floor_fraction"] > 0.25 and any("floor" in w for w in warns)
        assert float(jnp.min(s.scatter)) >= -1e-6 * float(jnp.max(s.scatter))


def test_non_convergence_is_reported():
    s, warns = solve(cube(6, 1.0, 0.9), SUN, 1, max_iter=1)
    assert not s.converged and s.iterations == 1 and any("did not converge" in w for w in warns)
    assert not any("gmres" in w for w in warns)          # P-N has no GMRES method to suggest


def test_bad_order_and_floor_are_refused():
    with pytest.raises(InputError, match="order"):
        harmonics.solve_pn(cube(4, 1.0, 0.5), SUN, order=2)
    with pytest.raises(InputError, match="sigma_t_floor"):
        harmonics.solve_pn(cube(4, 1.0, 0.5), SUN, sigma_t_floor=0.0)


@pytest.mark.parametrize("order", [1, 3])
def test_gradient_matches_finite_differences(order):
    def loss(scale, alb):
        m = grid.GridMedium(jnp.full((6, 6, 6), 1.3) * scale, alb, 0.0, SP)
        return jnp.sum(harmonics.solve_pn(m, SUN, order=order, tol=1e-6).scatter)
    g_s, g_a = jax.grad(loss, argnums=(0, 1))(1.0, 0.8)
    h = 1e-2
    fd_s = (loss(1.0 + h, 0.8) - loss(1.0 - h, 0.8)) / (2 * h)
    fd_a = (loss(1.0, 0.8 + h) - loss(1.0, 0.8 - h)) / (2 * h)
    # float32 solve, central differences: 1% relative
    assert abs(g_s - fd_s) < 0.01 * abs(fd_s)
    assert abs(g_a - fd_a) < 0.01 * abs(fd_a)


def test_legendre_moments():
    np.testing.assert_allclose(grid.legendre_moments("isotropic"), [1, 0, 0, 0])
    np.testing.assert_allclose(grid.legendre_moments(("hg", 0.6)), [1, 0.6, 0.36, 0.216])
    # Blinn's Lambertian sphere: mean cosine -4/9, g2 = 1/16, g3 = 0 (float32 phase_eval: 1e-6)
    np.testing.assert_allclose(grid.legendre_moments("blinn"), [1, -4 / 9, 1 / 16, 0], atol=1e-6)
    with pytest.raises(InputError, match="phase"):
        harmonics.solve_pn(cube(4, 1.0, 0.5), SUN, phase=("hg", 1.5))


@pytest.fixture(scope="module")
def hg_cube():
    """8^3, tau 1 per voxel, albedo 0.9, HG 0.7, oblique sun; S8 ordinates with the same phase."""
    from optical_models.solvers import ordinates
    m = cube(8, 1.0, 0.9)
    light = [grid.DirectionalLight((0.3, 0.2, -1.0), 1.0)]
    ref = ordinates.solve_ordinates(m, light, order=8, phase=("hg", 0.7))
    return m, light, multiple(ref)


@pytest.mark.parametrize("order", [1, 3])
def test_hg_phase_closer_to_ordinates_than_isotropic_treatment(hg_cube, order):
    # measured L1 error of the multiple scattering against S8 (with its exponential first-collision
    # closure): P1 0.079 (isotropic-treated 0.339; 0.096 with the first-collision source at the cell
    # centre instead of its centroid), SP3 0.110 (0.384 isotropic-treated; 0.101 centred), total +0.4%,
    # -7.4%.  Against S8 before its closure, centred: P1 0.070, SP3 0.094; the transport-corrected D
    # without the first-moment source Q1 is as bad as the isotropic treatment (P1 0.322), so Q1 is what matters
    m, light, ref = hg_cube
    iso, _ = solve(m, light, order)
    hg, warns = solve(m, light, order, phase=("hg", 0.7))
    assert hg.converged and not warns
    e_iso, e_hg = l1(multiple(iso), ref), l1(multiple(hg), ref)
    assert e_hg < (0.09, 0.12)[order // 3] and e_hg < 0.5 * e_iso, (e_hg, e_iso)
    assert abs(multiple(hg).sum() / ref.sum() - 1) < (0.03, 0.08)[order // 3]   # measured +0.4%, -7.4%


@pytest.mark.parametrize("order", [1, 3])
def test_hg_gradient_matches_finite_differences(order):
    # SP3: through the l = 2, 3 sources along the slab normal (from the direct fluence's gradient)
    def loss(scale):
        m = grid.GridMedium(jnp.full((6, 6, 6), 1.3) * scale, 0.8, 0.0, SP)
        return jnp.sum(harmonics.solve_pn(m, SUN, order=order, phase=("hg", 0.6), tol=1e-6).scatter)
    g = jax.grad(loss)(1.0)
    fd = (loss(1.01) - loss(0.99)) / 0.02
    assert abs(g - fd) < 0.01 * abs(fd)


def test_float32_residual_floor_is_reached_not_reported_as_failure():
    # A 6x12x6 cloud-like grid (25% empty voxels, floor active on 44%), measured on the real smoke at
    # 12 voxels: the old max-norm test on the Jacobi-scaled system stopped at an unscaled residual
    # 1.4e-4 and warned; the solution was within 5e-6 of float64.  Now: true 2-norm residual to tol,
    # float32 floor ~7e-6 (tol 1e-6 stalls there: converged, res < 10 tol; tol 1e-7: reported).
    rng = np.random.default_rng(3)
    sig = rng.gamma(0.6, 0.5, (6, 12, 6)).astype(np.float32)
    sig[rng.random(sig.shape) < 0.25] = 0.0
    m = grid.GridMedium(sig, 0.9, 0.0, (8.6, 8.6, 8.6))
    light = [grid.DirectionalLight((0.27, -0.9, -0.36), 2.0)]
    for tol, conv in ((1e-5, True), (1e-6, True), (1e-7, False)):
        s, warns = solve(m, light, 1, tol=tol)
        assert s.converged == conv and s.iterations < 500, (tol, s.summary())
        assert any("did not converge" in w for w in warns) == (not conv)
        if conv:
            assert s.residual < 10 * tol


def test_delta_m_closed_forms():
    """Delta-M (Wiscombe 1977) against its closed forms: order 1 is delta-Eddington (Joseph, Wiscombe
    & Weinman 1976: f = g², g' = g/(1 + g)), order 0 the similarity relation (f = g, isotropic); at
    every order the scaled medium keeps sigma_s·(1 - g) (Wiscombe's eq. 11) and the emission C·tau.
    The truncated series ('legendre', chi) evaluates the Legendre sum: its untruncated HG moments
    give HG's closed form."""
    from optical_models.solvers import delta_m
    g, a, tau = 0.75, 0.9, 2.0
    f, phase = delta_m.truncation(("hg", g), 1)
    assert f == pytest.approx(g * g)
    assert phase[1][1] == pytest.approx(g / (1 + g))
    assert delta_m.truncation(("hg", g), 0) == (pytest.approx(g), "isotropic")
    assert delta_m.truncation("isotropic", 4) == (0.0, "isotropic")
    assert delta_m.truncation("blinn", 1) == (0.0, "blinn")       # backward (g1 = -4/9): no forward peak
    m = grid.GridMedium(np.full((2, 2, 2), tau, np.float32), a, 0.5, SP)
    for order in (0, 1, 4):
        f, phase = delta_m.truncation(("hg", g), order)
        s = delta_m.scale_medium(m, f)
        g_scaled = grid.legendre_moments(phase, 1)[1]
        np.testing.assert_allclose(np.asarray(s.albedo * s.sigma_t) * (1 - g_scaled), a * tau * (1 - g), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(s.emission * s.sigma_t), 0.5 * tau, rtol=1e-5)
    mu = jnp.linspace(-1, 1, 9)
    np.testing.assert_allclose(grid.phase_eval(("legendre", 0.6 ** np.arange(40)), mu),
                               grid.phase_eval(("hg", 0.6), mu), rtol=1e-4)
