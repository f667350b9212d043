"""Discrete ordinates (S_N) for multiple scattering on a voxel grid (paper §7, eq15).

For the collided radiance psi_k(X) = L_c(X, ω_k) on the quadrature directions ω_k (weights w_k,
Σ w_k = 4π) the steady transport equation

    ω_k·∇psi_k + tau·psi_k = C·tau + a·tau·Σ_l w_l P_kl psi_l + q1_k

is solved with a first-collision source: the uncollided light of the point/directional lights
(``grid.direct_fluence``) and of the sky (the Fibonacci directions of ``grid.sky_fluence``) is
integrated analytically along its own rays, and only its first scattering enters the sweeps,

    q1_k = a·tau·Σ_light p̂(ω_k·d_light)·phi_light,   p̂ = p / Σ_k' w_k' p(ω_k'·d)  (energy exact).

This is the standard mitigation of ray effects from small bright sources: the light's own
shadowed beam never sees the quadrature.  What remains are ray effects of the *collided* source,
visible at low order (N <= 4) in optically thin media (max optical depth across the grid < 1),
where the collided source stays concentrated near the light: ``solve_ordinates`` warns
(RuntimeWarning) in that regime (``warn_ray_effects``).

* Quadrature: level-symmetric LQn, N = 2, 4, 6, 8, 12, 16 (N(N+2) directions; ``quadrature.py``:
  Lewis & Miller, "Computational Methods of Neutron Transport", table 4-1, derived there).
* Phase matrix P_kl = d_k p(ω_k·ω_l) d_l, symmetrically scaled (Sinkhorn) so that
  Σ_l w_l P_kl = 1 = Σ_k w_k P_kl: scattering conserves energy and keeps an isotropic field
  isotropic (isotropic, ('hg', g), 'blinn').
* Sweep: cell balance with a tau-weighted diamond closure per axis,
  psi_cell = θ psi_out + (1-θ) psi_in, θ(x) = (1 - (1-e^-x)/x)/(1 - e^-x), x = tau·Δ_a/|Ω_a|
  (exact in 1D for a constant source; diamond in vacuum, step for opaque cells), negative
  outflows set to 0 (fix-up).  The lights' first-collision source is not constant in a cell: it
  falls as the beam does, e^-(slope_a) per cell along each axis (``grid.first_collision_slopes``, from
  the uncollided fluence of neighbour cells), and its share of the closure gets the 1D-exact term
  psi_cell = θ psi_out + (1-θ) psi_in + beta·q_1/tau (``exponential_closure``).  Measured (DISORT 1
  thick slab, tau0 32, mu0 0.1, S8, R(mu=1); benchmarks/grid_slab.py): +26.9% / +10.8% at nz 32 / 64
  with the source uniform in the cell (the top cell's source sits in its top 0.1 optical depth, so its
  light was kept in the slab instead of escaping) -> +1.8% / -2.6%; MCML S8 R -1.4% -> -1.3% (nz 8).  Cells are visited in wavefronts ix+iy+iz = const (in each
  direction's upwind order) by ``jax.lax.scan``, all directions vectorised.  Vacuum boundaries:
  no collided radiance enters the grid.
* The fixed point psi = T(psi), T(psi) = Sweep(C·tau + q1 + a·tau·P psi), solved by
  ``method``:
  - 'source_iteration': psi <- T(psi) by ``optimistix.fixed_point`` (stop when the change is below
    tol relative to psi, elementwise).  The error shrinks by the spectral radius rho of
    K = Sweep(a·tau·P ·) per sweep, rho -> 1 as albedo -> 1 in thick media.
  - 'gmres': Newton-Krylov, psi += (I - T')^-1 (T(psi) - psi) with restarted GMRES (``restart``),
    each matvec one linearised sweep.  T is affine except for the negative-flux fix-up, so one
    Newton step usually suffices; stop when max|T(psi) - psi| <= tol·max|T(psi)|, then one more
    source iteration.
  - 'auto' (default): rho from 4 power iterations of K on a flat field (info['spectral_radius']);
    source iteration if rho < ``rho_switch`` (0.9), else GMRES (as solve_zonal does).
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
from . import grid, krylov
from .quadrature import level_symmetric

METHODS = ("auto", "source_iteration", "gmres")
PROBE = 4                  # power iterations that estimate the spectral radius for method='auto'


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


@functools.lru_cache(maxsize=8)
def _wavefronts(shape, signs):
    """Per direction-octant sign triple: cell, upwind-neighbour and boundary-face index tables.

    Returns idx [W, M] (padding N+1), up [3, W, M] (outside/padding -> N, a zero slot) and
    out [3, N] (1 where the downwind face along that axis is on the grid boundary).
    """
    nz, ny, nx = shape
    n = nx * ny * nz
    iz, iy, ix = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    pos = [ix.ravel(), iy.ravel(), iz.ravel()]
    size = (nx, ny, nz)
    f = [p if s > 0 else size[a] - 1 - p for a, (p, s) in enumerate(zip(pos, signs))]
    wave = f[0] + f[1] + f[2]
    nw = nx + ny + nz - 2
    m = max(np.bincount(wave, minlength=nw))
    idx = np.full((nw, m), n + 1, np.int32)
    for s in range(nw):
        cells = np.nonzero(wave == s)[0]
        idx[s, :len(cells)] = cells
    up = np.full((3, nw, m), n, np.int32)
    stride = (1, nx, nx * ny)
    out = np.zeros((3, n), np.float32)
    for a in range(3):
        nb = pos[a] - signs[a]
        ok = (nb >= 0) & (nb < size[a])
        upa = np.where(ok, np.arange(n) - signs[a] * stride[a], n)
        valid = idx < n
        up[a] = np.where(valid, upa[np.minimum(idx, n - 1)], n)
        dn = pos[a] + signs[a]
        out[a] = ((dn < 0) | (dn >= size[a])).astype(np.float32)
    return idx, up, out


def _theta(x):
    """Weight of the outflow in the cell average, (1 - phi1(x))/(1 - e^-x), 1/2 at 0, -> 1."""
    small = x < 1e-3
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, 0.5 + x / 12.0, (1.0 - grid.phi1(xs)) / -jnp.expm1(-xs))


def _exprel(z):
    """(e^z - 1)/z, 1 at 0."""
    small = jnp.abs(z) < 1e-3
    zs = jnp.where(small, 1.0, z)
    return jnp.where(small, 1.0 + z / 2.0, jnp.expm1(zs) / zs)


def exponential_closure(x, lam):
    """beta of the cell closure psi_cell = θ·psi_out + (1-θ)·psi_in + beta·q/tau for a source
    q·e^(lam·u)/exprel(lam) across the cell (u = 0 upwind .. 1 downwind; cell average q), x = tau·Δ/|Ω_a|
    the cell's optical thickness along the ordinate. Exact in 1D: with no inflow psi_out = x·R·q/tau
    and psi_cell = (1 - R)·q/tau, R = (e^lam - e^-x)/((lam + x)·exprel(lam)), so beta = 1 - R - θ·x·R
    (0 for a uniform source, lam = 0)."""
    s = lam + x
    small = jnp.abs(s) < 1e-3
    ss = jnp.where(small, 1.0, s)
    ratio = jnp.where(small, jnp.exp(-x) * (1.0 + s / 2.0), (jnp.exp(lam) - jnp.exp(-x)) / ss)
    R = ratio / _exprel(lam)
    return 1.0 - R - _theta(x) * x * R


def _sweep_one(q, sig, idx, up, c, qf, slope, sign):
    """One direction: q [N, C] source, sig [N, C], c [3] = |Ω_a|/Δ_a, sign [3] of Ω; qf [N, C] the part
    of q that varies as e^(-slope_a·i_a) across the cells (slope [3, N, C], i_a the cell coordinate
    along axis a: the lights' first-collision source), closed by ``exponential_closure``;
    returns psi, outflows [3, N, C]."""
    n, nc = q.shape
    pad = jnp.zeros((2, nc), q.dtype)
    q = jnp.concatenate([q, pad])
    sig = jnp.concatenate([sig, pad])
    x = sig[None] / c[:, None, None]                                # [3, N+2, C]
    th = _theta(x)
    rf = jnp.concatenate([jnp.where(sig[:n] > 0, qf / jnp.where(sig[:n] > 0, sig[:n], 1.0), 0.0), pad])
    lam = jnp.clip(-sign[:, None, None] * jnp.concatenate([slope, jnp.zeros((3, 2, nc), q.dtype)], 1), -30.0, 30.0)
    beta = exponential_closure(x, lam) * rf[None]                   # [3, N+2, C]: beta·qf/tau

    def step(carry, s):
        psi, out = carry
        cells = idx[s]
        inflow = jnp.stack([out[a, up[a, s]] for a in range(3)])      # [3, M, C]
        t = th[:, cells]
        ca = c[:, None, None] / t
        b = beta[:, cells]
        val = (q[cells] + jnp.sum(ca * (inflow + b), 0)) / (sig[cells] + jnp.sum(ca, 0))
        o = jnp.maximum((val[None] - (1 - t) * inflow - b) / t, 0.0)
        return (psi.at[cells].set(val), out.at[:, cells].set(o)), None

    init = (jnp.zeros((n + 2, nc), q.dtype), jnp.zeros((3, n + 2, nc), q.dtype))
    (psi, out), _ = jax.lax.scan(step, init, jnp.arange(idx.shape[0]))
    return psi[:n], out[:, :n]


@functools.partial(jax.jit, static_argnums=(0,))
def _sweep(shape, q, sig, idx, up, c, qf, slope, sign):
    """All directions: q, qf [K, N, C] -> psi [K, N, C], outflows [K, 3, N, C] (``_sweep_one``)."""
    return jax.vmap(_sweep_one, in_axes=(0, None, 0, 0, 0, 0, None, 0))(q, sig, idx, up, c, qf, slope, sign)


def _transmittances(medium, dirs):
    """grid.transmittance_from for every voxel and each direction of dirs [J, 3], one walk: [J, N, C]."""
    n = int(np.prod(medium.shape))
    one = lambda d: grid.transmittance_from(medium, jnp.broadcast_to(d, (n, 3)))
    return jax.vmap(one)(jnp.asarray(dirs, jnp.float32))


def _spectral_radius(transport, args, like, steps=PROBE):
    """||K x|| / ||x|| after ``steps`` power iterations from a flat x, K x = Sweep(a·tau·P x) (no source):
    the asymptotic error reduction per source iteration (measured within 2% of it after 4 steps)."""
    args = (jnp.zeros_like(args[0]),) + tuple(args[1:7]) + (jnp.zeros_like(args[7]),) + tuple(args[8:])
    x = jnp.ones_like(like) / np.sqrt(like.size)
    lam = 0.0
    for _ in range(steps):
        y = transport(x, args)
        lam = jnp.linalg.norm(y)
        x = y / jnp.maximum(lam, 1e-30)
    return lam


# Measured (this machine, 2 shared cores, float32, S4, tol 1e-4, sun (0.3, 0.2, -1), homogeneous cube tau 2 per
# voxel; sweeps / warm wall time incl. ~0.5 s of set-up / max error of S against a tol-1e-6 GMRES solve):
#   albedo   8^3 source it.      8^3 gmres           16^3 source it.       16^3 gmres        rho 16^3
#   0.5       17  0.48 s 3e-7    14  0.49 s 1e-7     18   1.6 s 2e-7       15  2.7 s 2e-7     0.49
#   0.9       70  0.78 s 4e-6    23  0.77 s 3e-6     98  13.6 s 8e-7       28  4.2 s 3e-6     0.87
#   0.99     138  0.87 s 1e-4    31  0.97 s 8e-6    329  42.2 s 9e-5       55  9.8 s 8e-6     0.96
#   0.999    154  0.97 s 2e-4    33  0.83 s 7e-6    441  30.7 s 4e-4       64  5.1 s 1e-5     0.97
# (source iteration's change criterion stops early when rho -> 1: its error is ~ change/(1 - rho)).
@functools.lru_cache(maxsize=8)
def _transport(shape):
    """T(psi, args) = Sweep(q0 + a·tau·P psi), args = (q0, a·tau, P, tau, idx, up, c, qf, slope, sign): one
    source iteration (qf: the part of q0 with the exponential closure, ``_sweep_one``)."""
    def T(psi, args):
        q0, scat, P, sig, idx, up, c, qf, slope, sign = args
        return _sweep(shape, q0 + scat[None] * jnp.einsum("kl,lnc->knc", P, psi), sig, idx, up, c, qf, slope,
                      sign)[0]
    return T


@functools.partial(jax.jit, static_argnums=(0, 2))
def _newton_krylov(shape, args, restart, max_sweeps, psi, tol):
    """Solve psi = T(psi) by Newton steps psi += (I - T')^-1 (T(psi) - psi) with GMRES (each matvec one
    linearised sweep).  T is affine but for the negative-flux fix-up, so one step usually suffices;
    stop when max|T(psi) - psi| <= tol·max|T(psi)|.  Returns (psi, sweeps incl. matvecs, ok)."""
    def T(p):
        return _transport(shape)(p, args)

    def step(st):
        p, sweeps, _ = st
        fx, lin = jax.linearize(T, p)
        r = fx - p
        ok = jnp.max(jnp.abs(r)) <= tol * jnp.max(jnp.abs(fx))
        d, mv, _ = krylov.gmres(lambda v: v - lin(v), r, 0.5 * tol * jnp.max(jnp.abs(fx)), restart,
                       jnp.where(ok, 0, max_sweeps - sweeps - 1))
        return p + d, sweeps + 1 + mv, ok

    p, sweeps, ok = jax.lax.while_loop(lambda st: ~st[2] & (st[1] < max_sweeps), step,
                                       (psi, jnp.asarray(0), jnp.asarray(False)))
    return p, sweeps, ok


def _max_optical_depth(medium):
    sig = np.asarray(medium.sigma_t)
    sx, sy, sz = medium.spacing
    return float(max(sig.sum(2).max() * sx, sig.sum(1).max() * sy, sig.sum(0).max() * sz))


def solve_ordinates(medium, lights=None, *, order=4, phase="isotropic", tol=1e-4, max_iter=200,
                    method="auto", rho_switch=0.9, restart=30, warn_ray_effects=True, sky_directions=64):
    """Discrete-ordinates solve of a GridMedium (see the module docstring); returns a grid.Solution.

    order: N of the level-symmetric set (2, 4, 6, 8, 12, 16); phase: 'isotropic', ('hg', g) or 'blinn';
    method: 'auto', 'source_iteration' or 'gmres' (module docstring; rho_switch, restart);
    tol: relative change (source iteration) or relative residual (gmres) of the collided radiance;
    max_iter: the most sweeps + matvecs (non-convergence is reported: converged=False and a
    RuntimeWarning).
    Ray effects: with order <= 4 and a grid whose largest optical depth along an axis is < 1 the
    collided radiance shows streaks along the quadrature directions; a RuntimeWarning says so.
    """
    if method not in METHODS:
        raise InputError("solve_ordinates: field 'method': %r is not 'auto', 'source_iteration' or 'gmres'"
                         % (method,))
    t0 = time.perf_counter()
    dirs, wts = level_symmetric(order)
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
    direct = grid.direct_fluence(medium, local)
    wj = jnp.asarray(wts, jnp.float32)
    q1 = jnp.zeros((len(wts), n, nc), jnp.float32)
    for d, phi in direct.components:
        lobe = _normalised_lobe(phase, dirs, wts, jnp.reshape(d, (-1, 3)))       # [K, 1 or N]
        q1 = q1 + lobe[..., None] * phi[None]
    qf = scat[None] * q1
    slope = grid.first_collision_slopes(direct.fluence, shape)
    phi_sky = jnp.zeros((n, nc), jnp.float32)
    sky_rad = 0.0
    if sky is not None:
        L = grid.per_channel(sky.radiance, nc, "radiance")
        sd, sw = grid.fibonacci_sphere(sky_directions)
        lobe = _normalised_lobe(phase, dirs, wts, jnp.asarray(sd, jnp.float32))  # [K, J]
        tj = _transmittances(medium, sd) * L                                     # [J, N, C]
        phi_sky = jnp.einsum("j,jnc->nc", jnp.asarray(sw, jnp.float32), tj)
        q1 = q1 + jnp.einsum("kj,jnc->knc", lobe * jnp.asarray(sw, jnp.float32)[None], tj)
        sky_rad = _transmittances(medium, dirs) * L
    q0 = scat[None] * q1 + emission.reshape(n, nc)[None]
    P = jnp.asarray(phase_matrix(phase, dirs, wts) * wts[None, :], jnp.float32)    # [K, K] incl. w_l

    signs = [tuple(int(v) for v in np.sign(dk)) for dk in dirs]
    tabs = [_wavefronts(shape, s) for s in signs]
    idx = jnp.asarray(np.stack([t[0] for t in tabs]))
    up = jnp.asarray(np.stack([t[1] for t in tabs]))
    outmask = np.stack([t[2] for t in tabs])                                        # [K, 3, N]
    sp = np.asarray(medium.spacing)
    c = jnp.asarray(np.abs(dirs) / sp[None, :], jnp.float32)
    sign = jnp.asarray(np.sign(dirs), jnp.float32)

    transport = _transport(shape)
    args = (q0, scat, P, sig, idx, up, c, qf, slope, sign)
    # forward solve on constants; the implicit adjoint of the last fixed-point step carries gradients
    cst = tuple(jax.lax.stop_gradient(v) for v in args)
    psi = _sweep(shape, *cst[:1], sig, idx, up, c, *cst[7:])[0]
    scale = jnp.max(jnp.abs(psi)) + 1e-30
    rho = None
    if method == "auto":
        rho = _spectral_radius(transport, cst, psi)
        method = "source_iteration" if grid.concrete(rho) and float(rho) < rho_switch else "gmres"
    solver = optx.FixedPointIteration(rtol=tol, atol=tol * 1e-3 * scale)
    adj = optx.ImplicitAdjoint(linear_solver=krylov.Krylov(tol, restart, max_iter))
    left = max_iter
    if method == "source_iteration":
        if left > 0:
            out = optx.fixed_point(transport, solver, psi, args, max_steps=left, throw=False, adjoint=adj)
            psi, steps, ok = out.value, out.stats["num_steps"], out.result == optx.RESULTS.successful
        else:
            steps, ok = 0, False
    else:
        psi, steps, _ = _newton_krylov(shape, cst, restart, max(left - 1, 0), psi, tol)
        ok = None
        if left > 0:           # one more source iteration: the verified result, and gradients
            psi = optx.fixed_point(transport, solver, psi, args, max_steps=1, throw=False, adjoint=adj).value
            steps = steps + 1
    q = q0 + scat[None] * jnp.einsum("kl,lnc->knc", P, psi)
    nxt, faces = _sweep(shape, q, sig, idx, up, c, qf, slope, sign)
    residual = jnp.max(jnp.abs(nxt - psi)) / jnp.maximum(jnp.max(jnp.abs(nxt)), 1e-30)
    if ok is None:
        ok = residual <= tol
    area = np.asarray([sp[1] * sp[2], sp[0] * sp[2], sp[0] * sp[1]])
    flux = jnp.asarray(np.abs(dirs)[:, :, None] * area[None, :, None] * outmask, jnp.float32)   # [K, 3, N]
    escape = jnp.einsum("k,kan,kanc->c", wj, flux, faces)
    V = medium.voxel_volume
    fluence_c = jnp.einsum("k,knc->nc", wj, psi)
    total = fluence_c + direct.fluence.reshape(n, nc) + phi_sky
    scatter = (scat * total / (4 * np.pi)).reshape(shape + (nc,))
    radiance = psi.reshape((len(wts),) + shape + (nc,))
    if sky is not None:
        sky_rad = sky_rad.reshape(radiance.shape)
        radiance = radiance + sky_rad
    info = {"escape": escape,
            "first_collision": jnp.sum(scat * (direct.fluence.reshape(n, nc) + phi_sky), 0) * V,
            "emitted": jnp.sum(emission.reshape(n, nc), 0) * V * 4 * np.pi,
            "absorbed": jnp.sum((sig - scat) * fluence_c, 0) * V,
            "order": order, "sky_radiance": sky_rad}
    if rho is not None:
        info["spectral_radius"] = rho
    sol = grid.Solution(medium, emission, (medium.albedo * medium.sigma_t * direct.fluence / (4 * np.pi)),
                        scatter, "ordinates/S%d/%s" % (order, method), steps, residual,
                        ok, info=info, radiance=radiance,
                        directions=dirs, weights=wts, phase=phase, direct_components=direct.components,
                        sky=(scat * phi_sky / (4 * np.pi)).reshape(shape + (nc,)),
                        flux_ms=jnp.einsum("k,ka,knc->anc", wj, jnp.asarray(dirs, jnp.float32),
                                           psi).reshape((3,) + shape + (nc,)))
    return grid.finish(sol, t0, max_iter, hint="raise max_iter" + ("" if method == "gmres" else
                                                                  " or use method='gmres'"))
