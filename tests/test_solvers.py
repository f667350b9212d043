"""Grid solvers for multiple scattering (optical_models.solvers): zonal method (eq16).

Deterministic checks (no sampling, so no false-failure rate); tolerances stated per test.
"""
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from optical_models.errors import InputError
from optical_models.solvers import grid, zonal

SP = (1.0, 1.0, 1.0)
SUN = [grid.DirectionalLight((0.0, 0.0, -1.0), 1.0)]


def cube(n, tau, albedo, emission=0.0):
    return grid.GridMedium(np.full((n, n, n), tau, np.float32), albedo, emission, SP)


def test_self_collision_matches_chord_integral():
    # probability of first collision inside a unit cube for a uniform isotropic source, compared
    # with a 2e5-sample Monte Carlo (fixed seed; standard error < 0.0011) done once offline:
    for tau, ref in [(0.1, 0.04345), (1.0, 0.33141), (10.0, 0.86252)]:
        assert abs(float(zonal.self_collision(jnp.float32(tau), SP)) - ref) < 0.003


def test_direct_illumination_exact_column():
    # axis-aligned sun: the voxel-averaged transmittance is exp(-tau k l)(1-e^{-tau l})/(tau l)
    m = cube(6, 2.0, 0.5)
    phi = np.asarray(grid.direct_fluence(m, SUN).fluence[:, 3, 3, 0])
    x = 2.0
    ref = np.array([np.exp(-x * k) * (1 - np.exp(-x)) / x for k in range(6)])[::-1]
    np.testing.assert_allclose(phi, ref, rtol=1e-5)


def test_zonal_albedo_zero_is_direct_and_emission():
    m = cube(6, 1.0, 0.0, emission=0.3)
    s = zonal.solve_zonal(m, SUN)
    np.testing.assert_allclose(np.asarray(s.scatter), 0.0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(s.emission), 0.3, rtol=1e-6)


def hetero(n, seed=1):
    """Random extinction 0.2..2 per voxel with a vacuum slab (x = 1) and one 1e-4 voxel."""
    sig = np.random.default_rng(seed).uniform(0.2, 2.0, (n, n, n)).astype(np.float32)
    sig[:, :, 1] = 0.0
    sig[0, 0, 0] = 1e-4
    return grid.GridMedium(sig, 1.0, 0.0, SP)


def test_exchange_areas_are_symmetric():
    # G_ij = F_ij·tau_j is symmetric (reciprocity). The dense build computes F_ij/tau_i once per pair
    # and mirrors it, which is right only if the far and near kernels are symmetric in (i, j):
    # checked on random pairs (float32 rounding only: measured 9.5e-8 far, 0 near). The clustered operator's
    # fine and coarse terms are checked whole: measured max |G - G^T| / max G 1.4e-8.
    rng = np.random.default_rng(3)
    ti, tj = (jnp.asarray(rng.uniform(0.0, 3.0, 512).astype(np.float32)) for _ in range(2))
    dw = jnp.asarray(rng.integers(-7, 8, (512, 3)).astype(np.float32))
    dw = dw.at[:, 0].set(jnp.where(jnp.max(jnp.abs(dw), -1) < 2, 5.0, dw[:, 0]))
    od, r2 = jnp.asarray(rng.uniform(0, 4, 512).astype(np.float32)), jnp.sum(dw * dw, -1)
    a, b = zonal.far_kernel(ti, tj, dw, od, r2, SP), zonal.far_kernel(tj, ti, -dw, od, r2, SP)
    assert float(jnp.max(jnp.abs(a - b))) < 1e-6 * float(jnp.max(a))
    cls = jnp.asarray(rng.integers(0, 7, 512))
    a, b = zonal.near_kernel(ti, tj, cls, SP), zonal.near_kernel(tj, ti, cls, SP)
    assert float(jnp.max(jnp.abs(a - b))) < 1e-6 * float(jnp.max(a))
    # finite derivatives where both voxels of a near pair are vacuum (the table's upper clamp once
    # divided by max(tau, 1e-30) there, and its derivative overflowed: NaN in 35 of the 210 voxels
    # of test_dense_build_equals_the_pair_formulas's grid)
    vacuum = jax.grad(lambda t: jnp.sum(zonal.near_kernel(t, t, cls[:2], SP)))(jnp.zeros(2))
    assert np.all(np.isfinite(np.asarray(vacuum)))
    m = hetero(8)
    tau = m.sigma_t[..., 0].reshape(-1)
    apply = zonal.clustered_operator(m.sigma_t[..., 0], SP, 2)
    Gc = np.asarray(jax.vmap(apply, 1, 1)(jnp.diag(tau)))
    assert np.abs(Gc - Gc.T).max() < 1e-6 * Gc.max()


def test_dense_build_equals_the_pair_formulas():
    # the tiled, mirrored build (tile pairs I <= J, each summing only the path chunks its pairs can
    # cross) against every pair evaluated directly: the optical depth over all of its path cells,
    # then tau_i times far_kernel / near_kernel, or self_collision. A grid that the 4³ tiles do not divide,
    # with vacuum and near-vacuum voxels, and voxels that are not cubes. float32 summation order
    # only: measured max |F - ref| / max F 5.7e-8.
    sig = np.asarray(hetero(8).sigma_t[..., 0])[:5, :7, :6]
    sp = (1.0, 1.2, 0.9)
    n = sig.size
    _, ext, pflat, plen, r2 = zonal._paths(sig.shape, sp, tuple(k - 1 for k in sig.shape[::-1]))
    c = zonal._coords(sig.shape)
    i, j = (v.reshape(-1) for v in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))
    d = c[j] - c[i]
    off = zonal._offset_index(d, ext)
    t = sig.reshape(-1)
    od = np.sum(t[i[:, None] + pflat[off]] * plen[off], -1)
    cheb = np.abs(d).max(-1)

    @jax.jit                                        # one compile instead of one per operation
    def pairs(ti, tj, dw, od, r2, cls):
        return ti * zonal.far_kernel(ti, tj, dw, od, r2, sp), ti * zonal.near_kernel(ti, tj, cls, sp)
    far, near = pairs(t[i], t[j], np.where(cheb[:, None] > 1, d * np.asarray(sp), sp), od, r2[off],
                      np.asarray(zonal.near_class(d)))
    ref = np.where(cheb > 1, far, np.where(cheb == 1, near, np.asarray(zonal.self_collision(t, sp))[i]))
    F = np.asarray(zonal.dense_form_factors(jnp.asarray(sig), sp)).reshape(-1)
    assert np.abs(F - ref).max() < 1e-5 * ref.max()


def test_escape_probability_matches_monte_carlo():
    # 8^3 homogeneous cube; references: 2e6-sample Monte Carlo of exp(-tau·distance to the
    # boundary) from uniform points and directions in the voxel (fixed seed, standard error
    # <= 0.0002, i.e. <= 0.05% of 1 - e), done once offline.  Measured |e - ref|/(1 - ref) <= 1.8%
    # (64 directions, 2³ lines); the centre-line mean-chord form of grid.sky_fluence is off by up
    # to 9.5% (corner, tau·l = 1), which made the old zonal furnace overshoot by 16%.
    refs = {1.0: [0.44448, 0.33969, 0.19985, 0.01124], 3.0: [0.21431, 0.15238, 0.08201, 0.00001]}
    for tau, ref in refs.items():
        e = np.asarray(grid.escape_probability(cube(8, tau, 1.0), 64))[..., 0]
        got = np.array([e[iz, iy, ix] for ix, iy, iz in ((0, 0, 0), (0, 0, 4), (0, 4, 4), (4, 4, 4))])
        assert np.all(np.abs(got - ref) < 0.025 * (1 - np.asarray(ref))), (tau, got)


def test_balanced_form_factors_conserve_energy():
    # flux leaving a voxel is intercepted somewhere or escapes: sum_j F_ji + e_i = 1.  Raw F:
    # measured max |sum_j F_ji + e_i - 1| 0.023 (8^3 cube, tau·l = 1; 0.3% against the Monte Carlo
    # escape, the rest is e's own error), 0.048 on the heterogeneous 6^3 grid (thin voxels next to
    # thick ones: near pairs homogenised).  Balanced F' = D F D: exact to the balancing tolerance
    # 1e-6 (measured max 8e-7 and 3e-7) in 7 and 15 iterations, max |d - 1| 0.024 and 0.061.
    for medium, raw_tol in ((cube(8, 1.0, 1.0), 0.03), (hetero(6), 0.06)):
        tau = medium.sigma_t[..., 0].reshape(-1)
        F = zonal.dense_form_factors(medium.sigma_t[..., 0], SP)
        esc = grid.escape_probability(medium, 64)[..., 0].reshape(-1)
        active = np.asarray((tau > 0) & (1 - esc > zonal.MIN_INTERCEPT))
        raw = np.asarray(F.sum(0) + esc)
        assert np.abs(raw[active] - 1).max() < raw_tol
        d, iters, ok = zonal.balance_factors(lambda g, F=F: F @ g, tau, esc)
        assert bool(ok) and int(iters) < 30
        col = np.asarray((d[:, None] * F * d[None, :]).sum(0) + esc)
        assert np.abs(col[active] - 1).max() < 5e-6
        assert np.all(np.asarray(d)[~active] == 1.0)


def test_zonal_furnace_energy_conservation():
    # albedo 1, uniform sky of radiance 1: exact answer S = tau·L everywhere.  Balanced: measured
    # |S/tau - 1| <= 1e-5 (tau·l 0.3), 5e-5 (1), 5e-6 (3): the solve tolerance 1e-5 times
    # 1/(1 - rho); exact because E's sky term and the balancing use one escape array.  Raw form
    # factors (balance=False, same E): S/tau 0.979..1.017, 0.943..1.042, 0.859..1.105 (small
    # per-voxel conservation errors amplified by 1/(1 - rho)).
    for tau in (0.3, 1.0, 3.0):
        s = zonal.solve_zonal(cube(6, tau, 1.0), [grid.Sky(1.0)], sky_directions=48)
        S = np.asarray(s.scatter) / tau
        assert np.all(np.isfinite(S)) and np.abs(S - 1).max() < 5e-4, (tau, S.min(), S.max())
        assert 0.005 < s.info["balance_max_deviation"].max() < 0.1
    raw = zonal.solve_zonal(cube(6, 1.0, 1.0), [grid.Sky(1.0)], sky_directions=48, balance=False)
    assert np.abs(np.asarray(raw.scatter) - 1).max() > 0.03 and "balance_iterations" not in raw.info


def test_zonal_methods_agree_and_iterations_grow_with_albedo():
    m = cube(6, 1.0, 0.7)
    a = zonal.solve_zonal(m, SUN, method="fixed_point", tol=1e-6)
    b = zonal.solve_zonal(m, SUN, method="gmres", tol=1e-6)
    np.testing.assert_allclose(np.asarray(a.g), np.asarray(b.g), rtol=1e-4, atol=1e-7)
    its = [zonal.solve_zonal(cube(6, 1.0, alb), SUN, method="fixed_point", tol=1e-6).iterations
           for alb in (0.3, 0.7, 0.95)]
    assert its[0] < its[1] < its[2]


def test_zonal_non_convergence_is_reported():
    with pytest.warns(RuntimeWarning, match="did not converge"):
        s = zonal.solve_zonal(cube(6, 3.0, 0.999), SUN, method="fixed_point", max_iter=5)
    assert s.converged is False


def test_dense_form_factors_refused_above_limit():
    with pytest.raises(InputError, match="limit is 4096 voxels"):
        zonal.dense_form_factors(jnp.ones((17, 16, 16)), SP)


def test_no_nan_for_vacuum_and_huge_extinction():
    sig = np.zeros((6, 6, 6), np.float32)
    sig[2:4, 2:4, 2:4] = 1e6
    sig[0] = 0.5
    s = zonal.solve_zonal(grid.GridMedium(sig, 0.9, 0.1, SP), SUN + [grid.Sky(0.5)], sky_directions=16)
    assert np.all(np.isfinite(np.asarray(s.g)))


def test_zonal_gradient_matches_finite_differences():
    @jax.jit                                     # one compile for the solve instead of one per operation
    def loss(scale, alb):
        sig = jnp.full((5, 5, 5), 1.3) * scale       # off the tables' knots (piecewise-linear)
        m = grid.GridMedium(sig, alb, 0.0, SP)
        return jnp.sum(zonal.solve_zonal(m, SUN, method="gmres", tol=1e-5).g)
    g_s, g_a = jax.grad(loss, argnums=(0, 1))(1.0, 0.8)
    h = 1e-2
    fd_s = (loss(1.0 + h, 0.8) - loss(1.0 - h, 0.8)) / (2 * h)
    fd_a = (loss(1.0, 0.8 + h) - loss(1.0, 0.8 - h)) / (2 * h)
    # float32 solve, central differences: 2% relative
    assert abs(g_s - fd_s) < 0.02 * abs(fd_s)
    assert abs(g_a - fd_a) < 0.02 * abs(fd_a)


def test_flat_voxels_warn_and_form_factors_stay_non_negative():
    # a wide slab's voxels (aspect 80): the second-order far-pair expansion went negative (rows
    # summing to -16..-93 were measured); now F >= 0 and the solve warns that it is unreliable
    sp = (8.0, 8.0, 0.1)
    F = np.asarray(zonal.dense_form_factors(jnp.full((8, 3, 3), 5.0), sp))
    assert F.min() >= 0
    with pytest.warns(RuntimeWarning, match="aspect ratio"):
        s = zonal.solve_zonal(grid.GridMedium(np.full((8, 3, 3), 5.0, np.float32), 0.9, 0.0, sp), SUN)
    assert np.all(np.isfinite(np.asarray(s.g)))


def test_first_collision_from_the_fine_grid_is_exact_where_the_coarse_walk_is_not():
    # A 2x2x4 fine grid (unit cells) under a sun along -z: in the top coarse cell (fine z = 2, 3) only the
    # x = 0 column holds extinction (2 per cell: optical depth 4), the bottom one (z = 0, 1) is uniform (1).
    # Power scattered first, a·F·A·(1 - e^-tau) per column (exact: axis-aligned columns of uniform cells):
    # top a·2·(1 - e^-4), bottom a·(2 e^-4 + 2)·(1 - e^-2). The coarse 1x1x2 grid's own walk sees the
    # block average (extinction 1 in cells of size 2): a·4·(1 - e^-2) and a·4·e^-2·(1 - e^-2).
    from optical_models.solvers import first_collision, harmonics, ordinates
    a = 0.5
    sig = np.zeros((4, 2, 2), np.float32)
    sig[2:, :, 0], sig[:2] = 2.0, 1.0
    fine = grid.GridMedium(sig, a, 0.0, SP)
    coarse = fine.block_average(2)
    exact = a * np.array([(2 * np.exp(-4) + 2) * (1 - np.exp(-2)), 2 * (1 - np.exp(-4))])     # [bottom, top]
    walk = a * np.array([4 * np.exp(-2) * (1 - np.exp(-2)), 4 * (1 - np.exp(-2))])
    cell = lambda field: np.asarray(a * coarse.sigma_t[..., 0] * field.fluence[..., 0]).ravel() * coarse.voxel_volume
    np.testing.assert_allclose(cell(first_collision.lights(coarse, SUN, fine)), exact, rtol=1e-5)
    np.testing.assert_allclose(cell(first_collision.lights(coarse, SUN)), walk, rtol=1e-5)
    # a point light 1e4 above the grid is that sun to 1e-3 (1/r² across the grid: 8e-4), its component
    # directions the ones from the light to the coarse cells' centres
    far = [grid.PointLight((1.0, 1.0, 1e4), 1e8)]
    field = first_collision.lights(coarse, far, fine)
    r2 = (1e4 - np.array([1.0, 3.0])) ** 2
    np.testing.assert_allclose(cell(field), exact * 1e8 / r2, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(field.components[0][0]), [[0, 0, -1]] * 2, atol=1e-3)
    with warnings.catch_warnings():     # the solvers take it (zonal: the same one line, not compiled here)
        warnings.simplefilter("ignore")
        for s in (harmonics.solve_pn(coarse, SUN, fine=fine), ordinates.solve_ordinates(coarse, SUN, order=2, fine=fine)):
            np.testing.assert_allclose(np.asarray(s.direct).ravel() * 4 * np.pi * coarse.voxel_volume, exact, rtol=1e-5)
    with pytest.raises(InputError, match="integer multiple"):
        first_collision.lights(coarse, SUN, grid.GridMedium(np.ones((4, 3, 2), np.float32), a, 0.0, SP))
