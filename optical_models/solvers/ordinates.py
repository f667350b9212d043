"""Discrete ordinates (S_N) for multiple scattering on a voxel grid (paper §7, eq15).

For the collided radiance psi_k(X) = L_c(X, ω_k) on the quadrature directions ω_k (weights w_k,
Σ w_k = 4π) the steady transport equation

    ω_k·∇psi_k + tau·psi_k = C·tau + a·tau·Σ_l w_l P_kl psi_l + q1_k

is solved with a first-collision source: the uncollided light of the point/directional lights
(``grid.direct_fluence``) and of the sky (the Fibonacci directions of ``grid.sky_fluence``) is
integrated analytically along its own rays, and only its first scattering enters the sweeps,

    q1_k = a·tau·Σ_light p̂(ω_k·d_light)·phi_light,   p̂ = p / Σ_k' w_k' p(ω_k'·d)  (energy exact).

This is the standard mitigation of ray effects from small bright sources: the light's own
shadowed beam never sees the quadrature.  With ``fine`` (the same medium on f³ times the cells:
the integrators pass their 2x supersampled grid) phi_light is the scattering-weighted cell average
of the finer grid's walk (``first_collision``), so each cell scatters the power it scatters there.  What remains are ray effects of the *collided* source,
visible at low order (N <= 4) in optically thin media (max optical depth across the grid < 1),
where the collided source stays concentrated near the light: ``solve_ordinates`` warns
(RuntimeWarning) in that regime (``warn_ray_effects``).

* Quadrature (``quadrature``): level-symmetric LQn, N = 2, 4, 6, 8, 12, 16 (N(N+2) directions;
  ``quadrature.py``: Lewis & Miller, "Computational Methods of Neutron Transport", table 4-1, derived
  there), or 'product': double-Gauss polar cosines about z (N/2 per hemisphere) x 4(N//4 + 1) azimuths
  (S8: 96 directions), exact on each z-hemisphere to degree N - 1, where LQn's levels are not:
  DISORT 1 thick R(mu=1) S8 nz 32 / 64 +0.87 / +0.20% (LQn -2.15 / -2.61%), MCML diffuse R nz 32
  -0.12% (LQn -1.64%) (``benchmarks.grid_slab`` run_config at 4e76d5f); 3D S8 32³: 5-8% more time.
* Phase matrix P_kl = d_k p(ω_k·ω_l) d_l, symmetrically scaled (Sinkhorn) so that
  Σ_l w_l P_kl = 1 = Σ_k w_k P_kl: scattering conserves energy and keeps an isotropic field
  isotropic (isotropic, ('hg', g), 'blinn').
* Sweep: cell balance with a tau-weighted diamond closure per axis,
  psi_cell = θ psi_out + (1-θ) psi_in, θ(x) = (1 - (1-e^-x)/x)/(1 - e^-x), x = tau·Δ_a/|Ω_a|
  (exact in 1D for a constant source; diamond in vacuum, step for opaque cells), negative
  outflows set to 0 (fix-up).  The lights' first-collision source is not constant in a cell: it
  falls as the beam does, e^-(slope_a) per cell along each axis (``grid.first_collision_slopes``, from
  the uncollided fluence of neighbour cells), and its share of the closure gets the 1D-exact term
  psi_cell = θ psi_out + (1-θ) psi_in + beta·q_1/tau (``sweep.exponential_closure``).  Measured (DISORT 1
  thick slab, tau0 32, mu0 0.1, S8, R(mu=1); benchmarks/grid_slab.py): +26.9% / +10.8% at nz 32 / 64
  with the source uniform in the cell (the top cell's source sits in its top 0.1 optical depth, so its
  light was kept in the slab instead of escaping) -> +1.8% / -2.6%; MCML S8 R -1.4% -> -1.3% (nz 8).
* Sweep layout (``sweep.wavefronts``): cells are visited in wavefronts f_x + f_y + f_z = s (f_a: the cell's
  coordinate counted in each direction's upwind order) by ``jax.lax.scan``, all directions at once.  The
  cells of wavefront s lie in a dense [K, nu, nv] plane indexed by their coordinates along the two
  shorter axes (f_w = s - f_u - f_v), so a cell's upwind neighbours along u, v and w sit in the previous
  plane one slot back along u, along v, or in the same slot: the step is elementwise arithmetic and two
  shifts, with no gather or scatter (about 3x as many slots as cells: nu·nv·(nx + ny + nz - 2)).  The
  sources enter the layout by one gather per sweep and psi leaves it by one; tau, 1/θ_a and the
  first-collision term are laid out once per solve (``sweep.sweep_coefficients``).  Vacuum boundaries:
  no collided radiance enters the grid.
* The fixed point psi = T(psi), T(psi) = Sweep(C·tau + q1 + a·tau·P psi), solved by
  ``method``:
  - 'source_iteration': psi <- T(psi) by ``optimistix.fixed_point`` (``stop``: 'elementwise', stop when
    the change is below tol relative to psi in every cell and direction; 'max', below tol·max psi).  The
    error shrinks by the spectral radius rho of K = Sweep(a·tau·P ·) per sweep, rho -> 1 as albedo -> 1
    in thick media.  The elementwise test waits for near-empty cells, whose radiance converges as slowly
    from far below the rest: measured on the 32³ smoke of ``benchmarks.grid_solvers`` (S8, rho ~0.7),
    tol 1e-2 takes 38 sweeps elementwise (moments 0.02% off a tol-1e-6 GMRES solve, relative L2) and 14
    with 'max' (0.93%), tol 3e-3 'max' 23 (0.21%); on its HG cube 9, 6 (1.25%), 8 (0.35%).
  - 'gmres': Newton-Krylov, psi += (I - T')^-1 (T(psi) - psi) with restarted GMRES (``restart``),
    each matvec one linearised sweep.  T is affine except for the negative-flux fix-up, so one
    Newton step usually suffices; stop when max|T(psi) - psi| <= tol·max|T(psi)|, then one more
    source iteration.
  - ``accelerate`` 'dsa' (default): GMRES is left-preconditioned by diffusion synthetic acceleration
    (``dsa.py``: after each sweep a P1 diffusion solve on the same grid for the scalar-flux error,
    added isotropically), GMRES on (I + C)(I - T') to a relative 2-norm residual tol, restart
    ``DSA_RESTART``, and each Newton step ends with one plain sweep.  Source iteration itself is
    not accelerated: on the 32³ smoke of ``benchmarks.grid_solvers`` (S8, cells up to optical depth
    12) DSA-accelerated source iteration diverges (its changes grow by 1.07 per sweep, the error
    largest in cells of optical depth 6: the diffusion operator is not the sweep's, "inconsistent"
    DSA), while inside GMRES it converges.  Measured there (S8, tol 3e-3, stop 'max'; error of the
    scalar flux phi against a tol-1e-6 GMRES solve, relative L2): source iteration 24 sweeps 2.2e-3,
    31 sweeps 7.7e-4; unaccelerated GMRES from the first sweep 1 + 6 matvecs + 1 sweep 6.7e-3, 1 + 8 + 1
    2.0e-3; DSA-GMRES 1 + 4 + 1 2.6e-3, 1 + 5 + 1 8.1e-4; after the 4-sweep probe, DSA 1 + 3 + 1 2.2e-3.
  - 'auto' (default): the first 4 source iterations measure rho from the ratios of their changes
    (a power iteration on K, Aitken-extrapolated: ``_probe``; info['spectral_radius']) and are kept;
    source iteration if rho < ``rho_switch`` (default ``RHO_SWITCH``: 0.6 with DSA, 0.9 without), else
    GMRES (as solve_zonal does).  The probe's rho
    rises towards the true one from below, so source iteration measures its contraction again every
    16 sweeps and hands over to GMRES above rho_switch (``_source_iteration``).
  ``iterations`` counts sweeps (source iteration) or sweeps + GMRES matvecs (gmres).  Gradients:
  both finish with ``optimistix.fixed_point`` on T (implicit adjoint: the same GMRES, to relative
  residual tol in the 2-norm, on the tangent or transposed system); the forward iterations
  themselves are not differentiated.

Solution fields: ``scatter`` = a·tau·(1/4π)(Σ_k w_k psi_k + phi_d + phi_sky) (all in-scattered
light), ``direct`` = a·tau·phi_d/4π of the point/directional lights, ``radiance`` [K, z, y, x, C] =
collided radiance plus the sky's uncollided radiance on ω_k (so ``Solution.source(ω)`` holds the sky;
the lights enter through ``direct_components``), ``directions`` [K, 3], ``weights`` [K], ``phase``;
``info['sky_radiance']``: the sky's uncollided part of ``radiance`` (0 without a sky),
``info['escape']``: collided power leaving the grid per channel, ``info['first_collision']``: power
of the first-collision source, ``info['emitted']``: power of C·tau.
"""
import functools
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from optical_models.errors import InputError
from . import dsa, first_collision, grid, krylov, sweep
from .quadrature import directions as quadrature_set, level_symmetric  # noqa: F401 (tests use ordinates.level_symmetric)

METHODS = ("auto", "source_iteration", "gmres")
STOPS = ("elementwise", "max")
ACCELERATIONS = ("dsa", None)
DSA_RESTART = 10          # GMRES restart of the DSA-preconditioned solve (11 Krylov vectors of psi's size)
RHO_SWITCH = {"dsa": 0.6, None: 0.9}    # method 'auto': GMRES above this measured rho (default rho_switch)
PROBE = 4                  # source iterations that estimate the spectral radius for method='auto'
WATCH = 16                 # method='auto': source iterations between two measurements of the contraction


def phase_matrix(phase, dirs, weights, iters=500):
    """P [K, K] with Σ_l w_l P_kl = Σ_k w_k P_kl = 1 (symmetric scaling of p(ω_k·ω_l))."""
    cos = np.clip(dirs @ dirs.T, -1.0, 1.0)
    p = np.asarray(grid.phase_eval(phase, jnp.asarray(cos, jnp.float32)), np.float64)
    p = 0.5 * (p + p.T)
    d = np.ones(len(weights))
    for _ in range(iters):
        d = np.sqrt(d / ((p * weights[None, :]) @ d))
    return d[:, None] * p * d[None, :]


def _normalised_lobe(phase, dirs, weights, d):
    """p̂_k = p(ω_k·d)/Σ_k w_k p(ω_k·d) for light directions d [R, 3] -> [K, R]."""
    p = grid.phase_eval(phase, jnp.asarray(dirs, jnp.float32) @ d.T)
    return p / jnp.sum(jnp.asarray(weights, jnp.float32)[:, None] * p, 0, keepdims=True)


def _transmittances(medium, dirs):
    """grid.transmittance_from for every voxel and each direction of dirs [J, 3], one walk: [J, N, C]."""
    n = int(np.prod(medium.shape))
    one = lambda d: grid.transmittance_from(medium, jnp.broadcast_to(d, (n, 3)))
    return jax.vmap(one)(jnp.asarray(dirs, jnp.float32))


@functools.partial(jax.jit, static_argnums=(0, 3))
def _probe(dims, args, psi, steps):
    """``steps`` source iterations from psi and the spectral radius rho of K psi = Sweep(a·tau·P psi)
    from their changes Δ_k = psi_k+1 - psi_k = K Δ_k-1: the ratios r_k = ||Δ_k|| / ||Δ_k-1|| of this
    power iteration rise slowly towards rho from the first-collision start (6^3 cube, albedo 0.99, S2:
    0.77, 0.80, 0.82, ... 0.88 after 10; a flat start gave 0.90 after 4), so the last three are
    Aitken-extrapolated (0.885; albedo 0.5: 0.448 for 0.454) where they rise and flatten, else the last
    ratio.  Returns (psi, rho; nan for fewer than 2 steps)."""
    changes = []
    for _ in range(steps):
        nxt = _transport(dims)(psi, args)
        changes.append(jnp.linalg.norm(nxt - psi))
        psi = nxt
    r = [c / jnp.maximum(p, 1e-30) for p, c in zip(changes, changes[1:])]
    if len(r) < 3:
        return psi, r[-1] if r else jnp.nan
    d1, d2 = r[-2] - r[-3], r[-1] - r[-2]
    aitken = r[-1] - d2 * d2 / jnp.minimum(d2 - d1, -1e-30)
    return psi, jnp.where((d2 > 0) & (d2 < d1), jnp.minimum(aitken, 1.0), r[-1])


# Measured (this machine, 2 shared cores, float32, S4, tol 1e-4, sun (0.3, 0.2, -1), homogeneous cube tau 2 per
# voxel; sweeps / warm wall time incl. ~0.5 s of set-up / max error of S against a tol-1e-6 GMRES solve):
#   albedo   8^3 source it.      8^3 gmres           16^3 source it.       16^3 gmres        rho 16^3
#   0.5       17  0.48 s 3e-7    14  0.49 s 1e-7     18   1.6 s 2e-7       15  2.7 s 2e-7     0.49
#   0.9       70  0.78 s 4e-6    23  0.77 s 3e-6     98  13.6 s 8e-7       28  4.2 s 3e-6     0.87
#   0.99     138  0.87 s 1e-4    31  0.97 s 8e-6    329  42.2 s 9e-5       55  9.8 s 8e-6     0.96
#   0.999    154  0.97 s 2e-4    33  0.83 s 7e-6    441  30.7 s 4e-4       64  5.1 s 1e-5     0.97
# (source iteration's change criterion stops early when rho -> 1: its error is ~ change/(1 - rho); the
# times are those of 531faa3's sweeps, which gathered and scattered index tables at every wavefront).
# Profile, 32^3 S8 (80 directions, 94 wavefronts of 32x32 slots), the equal-error benchmark's delta-M HG-0.5
# cube, one channel, sun, tol 1e-4, 2 shared cores at load ~7.5, 531faa3 -> now, in consecutive processes:
# one sweep 1.2-1.55 s -> 0.21-0.23 s; second solve in a process 31.9-35.9 s -> 4.9-5.6 s (16 source it. +
# 4 probe + 2 sweeps -> 12 + 4 probe + 2; now 0.7 s of it lays out the coefficients); first solve with an
# empty JAX cache 44.7 s -> 14.9 s (compilation 12.8 -> 9.3 s), with the persistent cache filled 40.0 s ->
# 6.6 s.  The phase-matrix product (80x80 per cell) is 5-30 ms of a sweep: the wavefront steps are the cost.
@functools.lru_cache(maxsize=8)
def _transport(dims, spacing=None):
    """T(psi, args) = Sweep(q0 + a·tau·P psi), args = (q0, b, a·tau, P, cf, mask, gather, back, c): one
    source iteration (b, cf: ``sweep.sweep_coefficients``; mask, gather, back: ``sweep.wavefronts``).
    With the grid's ``spacing`` the diffusion-accelerated T_dsa(psi) = T(psi) + F(T(psi) - psi)/4π
    (``dsa.correction``; args then end with (sigma_a, D, w) from ``dsa.operator``), which has T's fixed
    point (F(0) = 0)."""
    def T(psi, args):
        q0, b, scat, P, cf = args[:5]
        nxt = sweep.sweep(dims, q0 + scat[None] * jnp.einsum("kl,lnc->knc", P, psi), b, cf, *args[5:9])
        if spacing is None:
            return nxt
        sig_a, D, w = args[9]
        return nxt + dsa.correction((sig_a, D), spacing, w, scat, nxt - psi)[None]
    return T


def _source_iteration(dims, cst, transport, solver, psi, args, adj, left, rho_switch):
    """Up to ``left`` source iterations by ``optimistix.fixed_point``; returns (psi, sweeps, converged).
    With ``rho_switch`` (method 'auto') they run in blocks of ``WATCH`` sweeps, each unconverged block
    followed by two more that measure the contraction ||Δ_k+1|| / ||Δ_k|| (``_probe``); above rho_switch
    it returns converged=None for GMRES to finish. The probe's rho rises towards the true one from below
    and can stay under the switch where source iteration cannot converge: 0.895 on a 1x1x64 albedo-1
    slab (S12 stopped after 200 sweeps, R(μ=1) -4.2% for -1.7%)."""
    done = 0
    while True:
        block = left - done if rho_switch is None else min(WATCH, left - done)
        out = optx.fixed_point(transport, solver, psi, args, max_steps=block, throw=False, adjoint=adj)
        psi, done = out.value, done + int(out.stats["num_steps"])
        converged = out.result == optx.RESULTS.successful
        if converged or rho_switch is None or left - done < 2:
            return psi, done, converged
        psi, rho = _probe(dims, cst, jax.lax.stop_gradient(psi), 2)   # (rho concrete under jax.vjp too)
        done += 2
        if float(rho) >= rho_switch:
            return psi, done, None


@functools.partial(jax.jit, static_argnums=(0, 2, 6))
def _newton_krylov(dims, args, restart, max_sweeps, psi, tol, spacing=None):
    """Solve psi = T(psi) by Newton steps psi += (I - T')^-1 (T(psi) - psi) with GMRES (each matvec one
    linearised sweep).  T is affine but for the negative-flux fix-up, so one step usually suffices;
    stop when max|T(psi) - psi| <= tol·max|T(psi)|.  Returns (psi, sweeps incl. matvecs, ok).

    With the grid's ``spacing``, T is the diffusion-accelerated T_dsa (``_transport``; args end with
    ``dsa.operator``'s fields): GMRES on (I + C)(I - T') (left-preconditioned by DSA), and the stop
    is ||T_dsa(psi) - psi||_2 <= tol·||T_dsa(psi)||_2, GMRES's own target.  The max-norm test took
    each further Newton step (1 sweep + 1 matvec + 1 sweep) for a 0.65x smaller residual on the 32³
    smoke (S8, tol 3e-3: 4 + 1 + 1 + 1 matvecs, 18 iterations in all, for a max residual that
    started at 0.006 with the 2-norm's at 6e-4).  Each Newton step ends with one plain sweep of its
    result, which removes the negative radiance GMRES leaves in near-empty cells (there T(psi) - psi
    was ~2% of max psi where the swept result was converged to 2e-4)."""
    def T(p):
        return _transport(dims, spacing)(p, args)

    def step(st):
        p, sweeps, _ = st
        fx, lin = jax.linearize(T, p)
        r = fx - p
        if spacing is None:
            ok, target = jnp.max(jnp.abs(r)) <= tol * jnp.max(jnp.abs(fx)), 0.5 * tol * jnp.max(jnp.abs(fx))
        else:
            target = tol * jnp.linalg.norm(fx)
            ok = jnp.linalg.norm(r) <= target
        d, mv, _ = krylov.gmres(lambda v: v - lin(v), r, target, restart,
                                jnp.where(ok, 0, max_sweeps - sweeps - 1 - (spacing is not None)))
        if spacing is None:
            return p + d, sweeps + 1 + mv, ok
        p = jax.lax.cond(ok, lambda q: q, lambda q: _transport(dims)(q, args), p + d)
        return p, sweeps + 1 + mv + jnp.where(ok, 0, 1), ok

    p, sweeps, ok = jax.lax.while_loop(lambda st: ~st[2] & (st[1] < max_sweeps), step,
                                       (psi, jnp.asarray(0), jnp.asarray(False)))
    return p, sweeps, ok


def _hashable(phase):
    """The phase spec as nested tuples (a static argument of the jitted set-up)."""
    return tuple(_hashable(v) for v in phase) if isinstance(phase, (list, tuple)) else phase


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _sources(order, kind, phase, shape, scat, emission, components, fluence, q1_sky):
    """q0 = a·tau·q1 + C·tau [K, N, C] (q1: the first-collision source of the lights, their
    ``grid.direct_fluence`` components and fluence, and of the sky, q1_sky), qf = a·tau·q1 of the lights
    alone and their slopes (``grid.first_collision_slopes``)."""
    dirs, wts = quadrature_set(order, kind)
    q1 = jnp.zeros((len(wts),) + scat.shape, jnp.float32)
    for d, phi in components:
        lobe = _normalised_lobe(phase, dirs, wts, jnp.reshape(d, (-1, 3)))       # [K, 1 or N]
        q1 = q1 + lobe[..., None] * phi[None]
    qf = scat[None] * q1
    return scat[None] * (q1 + q1_sky) + emission[None], qf, grid.first_collision_slopes(fluence, shape)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _fields(dims, shape, V, psi, args, wj, flux, dirs, sig, phi_d, phi_sky, emission):
    """One more sweep of psi (its relative residual and the escaping power) and the solution's fields."""
    q0, b, scat, P, cf = args[:5]
    nxt, faces = sweep.sweep(dims, q0 + scat[None] * jnp.einsum("kl,lnc->knc", P, psi), b, cf, *args[5:9], faces=True)
    fluence_c = jnp.einsum("k,knc->nc", wj, psi)
    return {"residual": jnp.max(jnp.abs(nxt - psi)) / jnp.maximum(jnp.max(jnp.abs(nxt)), 1e-30),
            "escape": jnp.einsum("k,ka,akc->c", wj, flux, faces),
            "scatter": scat * (fluence_c + phi_d + phi_sky) / (4 * np.pi),
            "flux_ms": jnp.einsum("k,ka,knc->anc", wj, dirs, psi),
            "first_collision": jnp.sum(scat * (phi_d + phi_sky), 0) * V,
            "emitted": jnp.sum(emission, 0) * V * 4 * np.pi,
            "absorbed": jnp.sum((sig - scat) * fluence_c, 0) * V}


def _max_optical_depth(medium):
    sig = np.asarray(medium.sigma_t)
    sx, sy, sz = medium.spacing
    return float(max(sig.sum(2).max() * sx, sig.sum(1).max() * sy, sig.sum(0).max() * sz))


def solve_ordinates(medium, lights=None, *, order=4, phase="isotropic", tol=1e-4, max_iter=200,
                    method="auto", rho_switch=None, restart=30, warn_ray_effects=True, sky_directions=64,
                    stop="elementwise", fine=None, quadrature="lqn", accelerate="dsa"):
    """Discrete-ordinates solve of a GridMedium (see the module docstring); returns a grid.Solution.

    order: N of the quadrature set (2, 4, 6, 8, 12, 16); quadrature: 'lqn' (level-symmetric) or
    'product' (double-Gauss polar x azimuths, ``quadrature.product``); phase: 'isotropic', ('hg', g) or 'blinn';
    method: 'auto', 'source_iteration' or 'gmres' (module docstring; rho_switch, restart);
    accelerate: 'dsa' (GMRES preconditioned by diffusion synthetic acceleration, ``dsa.py``) or None;
    tol: relative change (source iteration) or relative residual (gmres) of the collided radiance;
    stop: source iteration's test of that change, 'elementwise' (|Δpsi| <= tol·|psi| + 1e-3·tol·max psi
    in every cell and direction) or 'max' (max|Δpsi| <= tol·max psi, psi of the first sweep);
    fine: the same medium on f³ times the cells, from which the lights' first-collision source is taken
    (``first_collision.lights``; default: this grid's own walk);
    max_iter: the most sweeps + matvecs (non-convergence is reported: converged=False and a
    RuntimeWarning); converged is the solver's own stop test (source iteration's change; on the
    GMRES path the max-norm residual, with DSA the 2-norm one), the reported residual the max-norm
    relative residual of one more sweep.
    Ray effects: with order <= 4 and a grid whose largest optical depth along an axis is < 1 the
    collided radiance shows streaks along the quadrature directions; a RuntimeWarning says so.
    """
    if method not in METHODS:
        raise InputError("solve_ordinates: field 'method': %r is not 'auto', 'source_iteration' or 'gmres'"
                         % (method,))
    if stop not in STOPS:
        raise InputError("solve_ordinates: field 'stop': %r is not 'elementwise' or 'max'" % (stop,))
    if accelerate not in ACCELERATIONS:
        raise InputError("solve_ordinates: field 'accelerate': %r is not 'dsa' or None" % (accelerate,))
    rho_switch = RHO_SWITCH[accelerate] if rho_switch is None else rho_switch
    t0 = time.perf_counter()
    dirs, wts = quadrature_set(order, quadrature)
    grid.phase_eval(phase, jnp.zeros(1))                             # validates the phase
    if warn_ray_effects and order <= 4 and grid.concrete(medium.sigma_t):
        tmax = _max_optical_depth(medium)
        if tmax < 1:
            warnings.warn("solve_ordinates: S%d in an optically thin medium (max optical depth %.3g < 1): "
                          "expect ray effects in the collided radiance; use order 6 or 8" % (order, tmax),
                          RuntimeWarning, stacklevel=2)
    nc, shape = medium.channels, medium.shape
    n = int(np.prod(shape))
    sig = medium.sigma_t.reshape(n, nc)
    scat = (medium.albedo * medium.sigma_t).reshape(n, nc)
    emission = medium.emission * medium.sigma_t
    local, sky = grid.split_lights(lights)
    direct = first_collision.lights(medium, local, fine)
    wj = jnp.asarray(wts, jnp.float32)
    phi_sky = jnp.zeros((n, nc), jnp.float32)
    q1_sky, sky_rad = 0.0, 0.0
    if sky is not None:
        L = grid.per_channel(sky.radiance, nc, "radiance")
        sd, sw = grid.fibonacci_sphere(sky_directions)
        lobe = _normalised_lobe(phase, dirs, wts, jnp.asarray(sd, jnp.float32))  # [K, J]
        tj = _transmittances(medium, sd) * L                                     # [J, N, C]
        phi_sky = jnp.einsum("j,jnc->nc", jnp.asarray(sw, jnp.float32), tj)
        q1_sky = jnp.einsum("kj,jnc->knc", lobe * jnp.asarray(sw, jnp.float32)[None], tj)
        sky_rad = _transmittances(medium, dirs) * L
    q0, qf, slope = _sources(order, quadrature, _hashable(phase), shape, scat, emission.reshape(n, nc), direct.components,
                             direct.fluence, q1_sky)
    P = jnp.asarray(phase_matrix(phase, dirs, wts) * wts[None, :], jnp.float32)    # [K, K] incl. w_l

    signs = tuple(tuple(int(v) for v in np.sign(dk)) for dk in dirs)
    gather, back, mask, axes, dims = sweep.wavefronts(shape, signs)
    gather, back, mask = jnp.asarray(gather), jnp.asarray(back), jnp.asarray(mask)
    sp = np.asarray(medium.spacing)
    c = np.abs(dirs) / sp[None, :]
    cf, b = sweep.sweep_coefficients(sig, qf, slope, c, np.sign(dirs), gather, axes, dims)
    cu = jnp.asarray(c[:, list(axes)], jnp.float32)                                  # [K, 3] in (u, v, w)

    transport = _transport(dims)
    args = (q0, b, scat, P, cf, mask, gather, back, cu)
    # forward solve on constants; the implicit adjoint of the last fixed-point step carries gradients
    cst = tuple(jax.lax.stop_gradient(v) for v in args)
    psi = sweep.sweep(dims, cst[0], cst[1], *cst[4:9])
    scale = jnp.max(jnp.abs(psi)) + 1e-30
    rho, probe = None, 0
    if method == "auto":       # the first source iterations measure rho (< 2 of them: source iteration)
        probe = max(0, min(PROBE, max_iter - 1))
        psi, rho = _probe(dims, cst, psi, probe)
        method = "source_iteration" if probe < 2 or (grid.concrete(rho) and float(rho) < rho_switch) else "gmres"
    solver = optx.FixedPointIteration(rtol=tol, atol=tol * 1e-3 * scale) if stop == "elementwise" else \
        optx.FixedPointIteration(rtol=0.0, atol=tol * scale)
    adj = optx.ImplicitAdjoint(linear_solver=krylov.Krylov(tol, restart, max_iter))
    steps = probe
    if method == "source_iteration":
        watch = rho_switch if rho is not None and grid.concrete(psi) else None
        psi, done, ok = _source_iteration(dims, cst, transport, solver, psi, args, adj, max_iter - probe, watch)
        steps += done
        if ok is None:        # 'auto' measured a slower contraction than its probe: GMRES finishes
            method = "gmres"
    if method == "gmres":
        if accelerate == "dsa":
            acc = jax.lax.stop_gradient(dsa.operator(medium, dsa.mean_cosine(phase)))
            psi, done, ok = _newton_krylov(dims, cst + ((acc[0], acc[1], wj),), min(restart, DSA_RESTART),
                                           max(max_iter - steps - 1, 0),
                                           psi, tol, medium.spacing)
        else:
            psi, done, ok = _newton_krylov(dims, cst, restart, max(max_iter - steps - 1, 0), psi, tol)
        # one more source iteration: the verified result, and gradients
        psi = optx.fixed_point(transport, solver, psi, args, max_steps=1, throw=False, adjoint=adj).value
        steps = steps + done + 1
    area = np.asarray([sp[1] * sp[2], sp[0] * sp[2], sp[0] * sp[1]])
    flux = jnp.asarray((np.abs(dirs) * area[None, :])[:, list(axes)], jnp.float32)              # [K, 3]
    f = _fields(dims, shape, medium.voxel_volume, psi, args, wj, flux, jnp.asarray(dirs, jnp.float32), sig,
                direct.fluence.reshape(n, nc), phi_sky, emission.reshape(n, nc))
    residual = f.pop("residual")
    radiance = psi.reshape((len(wts),) + shape + (nc,))
    if sky is not None:
        sky_rad = sky_rad.reshape(radiance.shape)
        radiance = radiance + sky_rad
    scatter, flux_ms = f.pop("scatter"), f.pop("flux_ms")
    info = dict(f, order=order, sky_radiance=sky_rad)
    if rho is not None:
        info["spectral_radius"] = rho
    sol = grid.Solution(medium, emission, (scat * direct.fluence.reshape(n, nc) / (4 * np.pi)).reshape(shape + (nc,)),
                        scatter.reshape(shape + (nc,)), "ordinates/S%d%s/%s" % (order, "-product" * (quadrature == "product"), method), steps, residual,
                        ok, info=info, radiance=radiance,
                        directions=dirs, weights=wts, phase=phase, direct_components=direct.components,
                        sky=(scat * phi_sky / (4 * np.pi)).reshape(shape + (nc,)),
                        flux_ms=flux_ms.reshape((3,) + shape + (nc,)))
    return grid.finish(sol, t0, max_iter, hint="raise max_iter" + ("" if method == "gmres" else
                                                                  " or use method='gmres'"))
