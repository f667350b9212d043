"""The zonal method (paper §7.1, eq16) for isotropic multiple scattering on a voxel grid.

    g(X_i) = E(X_i) + a(X_i) · Σ_j F_ij · g(X_j)

g: isotropic source (radiance per unit length), E = C·tau + a·tau·phi_d/4π (emission plus the
first scattering of the shadowed lights and sky), F_ij: the fraction of the flux emitted by zone
(voxel) j that zone i intercepts (extinguishes) first:

    F_ij = tau_i/(4π V) ∫_{V_i}∫_{V_j} T(X, Y)/|X - Y|² dX dY.

* Self term F_ii = P_self(tau_i): exact for the homogeneous box (the medium is piecewise constant),
  tabulated from (2/πV) ∫_{octant} dΩ ∫_0^{1-exp(-tau R(Ω))} Π_k (l_k - r(s) Ω_k) ds,
  r(s) = -ln(1-s)/tau (the difference-vector density of two points in a box).
* j ≠ i, far-field form: F_ij = tau_i V m_i(Ω) m_j(Ω) T_ij / (4π r_ij²), Ω the direction between
  the centres, T_ij the exact transmittance along the centre segment outside the two voxels and
  m(Ω) the voxel's escape factor (moment_factor: exact for far pairs of a homogeneous medium,
  capped by the mean-chord escape for thick voxels), times the first-order coupling of 1/r² with
  the position inside the voxels.
* Face/edge/corner neighbours: the exact homogeneous pair integral K_d(tau_m) (tabulated like the
  self term, spherical coordinates about the difference vector), scaled by tau_i/tau_m with
  tau_m = (tau_i + tau_j)/2 ("homogenised near pairs").
* Dense F for at most DENSE_MAX voxels; above that ``far_field='clustered'``: the fine F within
  the 3×3×3 neighbouring blocks of ``block``³ voxels, and beyond them the dense F of the
  block-averaged grid, its intercepted flux shared out in proportion to tau_i (matrix-free).

Balancing (exchange-area smoothing as in Larsen & Howell, "Least-squares smoothing of direct-
exchange areas in zonal analysis", J. Heat Transfer 108, 1986, who impose reciprocity and
conservation by an additive least-squares correction; here the correction is multiplicative,
G' = D G D, which keeps G' symmetric and non-negative and needs only products G·x, so it also
works matrix-free).  The direct-exchange areas G_ij = F_ij·tau_j
= tau_i tau_j/(4πV) ∫∫ T/r² are symmetric, for the exact F and for every term above (far pairs:
symmetric formula; near pairs: tau_i tau_j K(tau_m)/tau_m; the coarse part: Fc_IJ/tau_I is
symmetric).  Flux leaving zone i is intercepted somewhere or escapes, Σ_j F_ji + e_i = 1, i.e.
Σ_j G_ij = b_i = tau_i (1 - e_i).  Measured against Monte Carlo escape probabilities, the raw
form factors meet this to 0.3% in a homogeneous cube but miss up to ~37% of the interception of
thin voxels next to thick ones (homogenised near pairs).  In the furnace (albedo 1, uniform sky
L = 1, exact g = tau) eq16 reads tau_i = tau_i phi_i/4π + Σ_j F_ij tau_j, exact iff
Σ_j F_ij tau_j = tau_i (1 - phi_i/4π): so e_i must be phi_sky,i/4π of the SAME array that gives
the sky's first scattering in E.  grid.escape_probability (exact along lines, ~1% quadrature
error; grid.sky_fluence = 4π·L·e) is that array; the older centre-line sky fluence overestimated e by up to 9.5% of 1 - e at
thick boundary voxels, which, amplified by 1/(1 - rho), was the old furnace's +16%.
balance_factors finds d with d_i (G d)_i = b_i and the solve uses F' = D F D (symmetric,
conservative, matrix-free for the clustered operator): the furnace is exact to the solve
tolerance (5e-5 at tau·l = 1) and the lit cube's and smoke's errors against Monte Carlo drop.

First-collision source.  The lights' first scattering a·tau·phi_d/4π falls across a voxel as the beam
does, e^(-s_a·u) along each axis (s_a ``grid.first_collision_slopes``), while F takes the emitter uniform
in voxel j.  Its first transfer is corrected to first order in the centroid offset δ_a
(``harmonics.source_displacement``, as P-N places it): E' = E + a·Σ_a D^a (δ_a·E1), D^a the central
difference of F in the source position (``dipole_transfer``), with the balanced F of the solve.
Measured (8³ cube, tau 0.5 per voxel, albedo 0.8, sun (0.3, 0.2, -1)): mean multiple scattering
0.011509 -> 0.011297 (S8, grid-converged at 8³ and 16³: 0.011282; tests/test_ordinates.py).

The pair formulas are in ``zonal_factors``; this module assembles F (dense or clustered),
balances it and solves eq16.
"""
import functools
import time
import warnings

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from optical_models.errors import InputError
from . import first_collision, grid, krylov
from .harmonics import source_displacement
from .zonal_factors import far_kernel, near_class, near_kernel, self_collision

DENSE_MAX = 4096          # 16³ voxels: F is 4096² float32 = 64 MB per channel
DENSE_TILE = 4            # voxels per edge of the tiles whose pairs the dense build takes together
DENSE_STEP = 16           # tile pairs per step of the dense build
PATH_CHUNK = 8            # path cells per chunk of a pair's optical-depth sum
ASPECT_MAX = 4.0          # warn above this voxel aspect ratio (the pair forms assume near-cubic voxels)
BALANCE_TOL = 1e-6        # max |Δd| / (1 + |d|) of the balancing iteration at convergence
BALANCE_MAX_ITER = 100
MIN_INTERCEPT = 1e-3      # 1 - e below which a voxel is left unbalanced (float32 precision of 1 - e)


# ---------------------------------------------------------------- pair paths

@functools.lru_cache(maxsize=8)
def _paths(shape, spacing, reach):
    """Straight paths between voxel centres by offset (translation invariant).

    For every offset d in [-reach, reach]^3 (per axis, clipped to the grid): flat index offsets of
    the voxels crossed strictly between the two end voxels, their world lengths, and |d|² (world).
    """
    nz, ny, nx = shape
    ext = [min(reach[a], n - 1) for a, n in enumerate((nx, ny, nz))]
    ax = [np.arange(-e, e + 1) for e in ext]
    D = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)     # (dx, dy, dz), x slowest
    kmax = max(1, sum(ext))
    ts = []
    for a in range(3):
        m = np.arange(1, ext[a] + 1)
        ad = np.abs(D[:, a:a + 1]).astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(m[None, :] <= ad, (m[None, :] - 0.5) / ad, 1.0)
        ts.append(t)
    t = np.sort(np.concatenate(ts + [np.zeros((len(D), 1)), np.ones((len(D), 1))], 1), 1)
    mid = 0.5 * (t[:, :-1] + t[:, 1:])
    cell = np.floor(0.5 + mid[..., None] * D[:, None, :]).astype(np.int64)
    length = (t[:, 1:] - t[:, :-1]) * np.linalg.norm(D * np.asarray(spacing), axis=1)[:, None]
    own = np.all(cell == 0, -1) | np.all(cell == D[:, None, :], -1)
    length = np.where(own, 0.0, length)
    flat = (cell[..., 2] * ny + cell[..., 1]) * nx + cell[..., 0]
    flat = np.where(length > 0, flat, 0)
    order = np.argsort(-(length > 0).astype(np.int8), axis=1, kind="stable")[:, :kmax]
    flat = np.take_along_axis(flat, order, 1)
    length = np.take_along_axis(length, order, 1)
    r2 = np.sum((D * np.asarray(spacing)) ** 2, 1)
    return D, ext, flat.astype(np.int32), length.astype(np.float32), r2.astype(np.float32)


def _offset_index(d, ext):
    """Row of _paths for offsets d [..., 3] (dx, dy, dz)."""
    ex, ey, ez = ext
    return ((d[..., 0] + ex) * (2 * ey + 1) + (d[..., 1] + ey)) * (2 * ez + 1) + (d[..., 2] + ez)


def _coords(shape):
    nz, ny, nx = shape
    iz, iy, ix = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    return np.stack([ix.ravel(), iy.ravel(), iz.ravel()], 1).astype(np.int32)


def _pair_kernel(tau_i, tau_j, d, od, r2, spacing):
    """h_ij = F_ij/tau_i of voxel pairs i != j at cell offsets d [..., 3] (``far_kernel`` beyond the
    neighbours, ``near_kernel`` for them; 0 for d = 0), od the optical depth between the centres."""
    cheb = jnp.max(jnp.abs(d), -1)
    sp = jnp.asarray(spacing, jnp.float32)
    dw = jnp.where((cheb > 1)[..., None], d * sp, sp)                   # world offset (a stand-in at d = 0)
    h = jnp.where(cheb > 1, far_kernel(tau_i, tau_j, dw, od, r2, spacing), 0.0)
    return jnp.where(cheb == 1, near_kernel(tau_i, tau_j, near_class(d), spacing), h)


@functools.lru_cache(maxsize=8)
def _tile_pairs(shape, tile, kmax, step):
    """The dense build's work list: voxels in tiles of ``tile``³ and the tile pairs I <= J, ordered
    by the longest path between them.

    Returns (flat [T, M] and coords [T, M, 3] of each tile's slots, a slot past the grid standing on the
    tile's voxel nearest to it (its entries are computed and dropped); pos [N], the slot of each voxel in T·M order; pairs [S, step, 2], the pairs in
    steps of ``step``; chunks [S], the PATH_CHUNK-cell chunks of path that no pair of the step needs
    more of: a centre-to-centre segment crosses at most Σ_a |d_a| - 1 cells between its ends;
    sel [T·T]: the row of [pair blocks; their transposes] that holds tile pair (I, J)).
    """
    size = np.asarray(shape[::-1])                                           # (nx, ny, nz)
    t = np.minimum(tile, size)
    nt = -(-size // t)
    loc = np.stack(np.meshgrid(*(np.arange(k) for k in t), indexing="ij"), -1).reshape(-1, 3)
    org = np.stack(np.meshgrid(*(np.arange(k) for k in nt), indexing="ij"), -1).reshape(-1, 3)
    coords = np.minimum(org[:, None, :] * t + loc[None, :, :], size - 1)     # [T, M, 3]
    flat = (coords[..., 2] * shape[1] + coords[..., 1]) * shape[2] + coords[..., 0]
    inside = np.all(org[:, None, :] * t + loc[None, :, :] < size, -1)
    pos = np.empty(int(np.prod(shape)), np.int64)
    pos[flat[inside]] = np.flatnonzero(inside.reshape(-1))
    I, J = np.triu_indices(len(org))
    reach = np.minimum(np.abs(org[J] - org[I]) * t + t - 1, size - 1)
    bound = np.minimum(kmax, np.maximum(reach.sum(1) - 1, 1))
    order = np.argsort(bound, kind="stable")
    pad = -len(order) % step
    steps = np.concatenate([order, np.repeat(order[-1:], pad)]).reshape(-1, step)
    chunks = -(-bound[steps[:, -1]] // PATH_CHUNK)
    row = np.empty(len(I), np.int64)
    row[order] = np.arange(len(I))
    sel = np.empty((len(org), len(org)), np.int64)
    sel[I, J] = row
    sel[J, I] = row + len(I)                                                 # the transposed copies
    sel[I[I == J], I[I == J]] = row[I == J]
    return (flat.astype(np.int32), coords.astype(np.int32), pos, np.stack([I, J], 1)[steps].astype(np.int32),
            chunks.astype(np.int32), sel.reshape(-1))


@functools.partial(jax.jit, static_argnums=(1,))
def dense_form_factors(sigma_t, spacing):
    """F [N, N] for one channel, sigma_t [nz, ny, nx] (N = nz·ny·nx ≤ DENSE_MAX).

    Built from the symmetric kernel h_ij = F_ij/tau_i (``far_kernel``, ``near_kernel``): h of the
    tile pairs I <= J (``_tile_pairs``), each pair's optical depths summed over no more chunks of
    path than its paths can cross, then F = tau_i·h with F_ii = P_self(tau_i)."""
    shape = tuple(sigma_t.shape)
    n = int(np.prod(shape))
    if n > DENSE_MAX:
        raise InputError("solve_zonal: dense form factors for %s = %d voxels need %.0f MB per channel; "
                         "the limit is %d voxels (16^3): use far_field='clustered' or resample"
                         % (shape, n, n * n * 4 / 2 ** 20, DENSE_MAX))
    reach = tuple(n_ - 1 for n_ in shape[::-1])
    _, ext, pflat, plen, r2 = _paths(shape, tuple(spacing), reach)
    flat, coords, pos, steps, chunks, sel = _tile_pairs(shape, DENSE_TILE, pflat.shape[1], DENSE_STEP)
    nk = -(-pflat.shape[1] // PATH_CHUNK)
    pf, pl = (jnp.asarray(np.pad(v, ((0, 0), (0, nk * PATH_CHUNK - v.shape[1])))
                          .reshape(len(v), nk, PATH_CHUNK).transpose(1, 0, 2)) for v in (pflat, plen))
    sig = sigma_t.reshape(-1)
    tflat, tcoords, r2 = jnp.asarray(flat), jnp.asarray(coords), jnp.asarray(r2)

    @jax.checkpoint
    def block(args):
        ij, k = args
        fi, fj = tflat[ij[:, 0]], tflat[ij[:, 1]]                                    # [B, M]
        d = tcoords[ij[:, 1]][:, None, :, :] - tcoords[ij[:, 0]][:, :, None, :]       # [B, M, M, 3]
        off = _offset_index(d, ext)

        def path(od, c):
            return jax.lax.cond(c < k, lambda: od + jnp.sum(sig[fi[:, :, None, None] + pf[c][off]] * pl[c][off], -1),
                                lambda: od), None
        od = jax.lax.scan(path, jnp.zeros(off.shape, sig.dtype), jnp.arange(nk))[0]
        return _pair_kernel(sig[fi][:, :, None], sig[fj][:, None, :], d, od, r2[off], spacing)
    t, m = flat.shape
    h = jax.lax.map(block, (jnp.asarray(steps), jnp.asarray(chunks))).reshape(-1, m, m)[:t * (t + 1) // 2]
    h = jnp.concatenate([h, jnp.swapaxes(h, 1, 2)])[sel]                             # [T·T, M, M]
    h = h.reshape(t, t, m, m).transpose(0, 2, 1, 3).reshape(t * m, t * m)[pos][:, pos]
    return (sig[:, None] * h).at[jnp.arange(n), jnp.arange(n)].set(self_collision(sig, spacing))


def clustered_operator(sigma_t, spacing, block):
    """Matrix-free F·g for one channel: fine pairs within neighbouring blocks, coarse beyond.

    Returns apply(g [N]) -> [N].  Blocks of ``block``³ voxels; the grid must divide evenly and the
    block-averaged grid must fit the dense limit.
    """
    shape = tuple(sigma_t.shape)
    b = int(block)
    if b < 1 or any(n % b for n in shape):
        raise InputError("solve_zonal: grid %s is not divisible by block %d" % (shape, b))
    cshape = tuple(n // b for n in shape)
    n = int(np.prod(shape))
    sig = sigma_t.reshape(-1)
    P = self_collision(sig, spacing)
    reach = (2 * b - 1,) * 3
    _, ext, pflat, plen, r2 = (jnp.asarray(v) if isinstance(v, np.ndarray) else v
                               for v in _paths(shape, tuple(spacing), reach))
    coords = _coords(shape)
    base = (coords // b) * b
    loc = np.stack(np.meshgrid(*(np.arange(-b, 2 * b),) * 3, indexing="ij"), -1).reshape(-1, 3)
    size = np.asarray(shape[::-1])

    def rows(i):                                   # fine near field of voxels i, [B, M]
        nb = base[i][:, None, :] + loc[None, :, :]
        valid = np.all((nb >= 0) & (nb < size), -1) & np.any(nb != coords[i][:, None, :], -1)
        d = np.where(valid[..., None], nb - coords[i][:, None, :], 0)
        jn = np.where(valid, (nb[..., 2] * shape[1] + nb[..., 1]) * shape[2] + nb[..., 0], 0)
        return jnp.asarray(d), jnp.asarray(jn), jnp.asarray(valid)
    d, jn, valid = rows(np.arange(n))

    @jax.checkpoint
    def near_rows(args):
        i, d, jn, valid = args
        off = _offset_index(d, ext)
        od = jnp.sum(sig[i[:, None, None] + pflat[off]] * plen[off], -1)
        return jnp.where(valid, sig[i][:, None] * _pair_kernel(sig[i][:, None], sig[jn], d, od, r2[off], spacing), 0.0)
    chunk = 512 if n % 512 == 0 else 1
    near = jax.lax.map(near_rows, (jnp.arange(n).reshape(-1, chunk), d.reshape(-1, chunk, *d.shape[1:]),
                                   jn.reshape(-1, chunk, jn.shape[1]), valid.reshape(-1, chunk, valid.shape[1])))
    near = near.reshape(n, -1)
    coarse = sigma_t.reshape(cshape[0], b, cshape[1], b, cshape[2], b).mean(axis=(1, 3, 5))
    Fc = dense_form_factors(coarse, tuple(s_ * b for s_ in spacing))
    cc = _coords(cshape)
    far_mask = np.max(np.abs(cc[None, :, :] - cc[:, None, :]), -1) >= 2
    Fc = jnp.where(jnp.asarray(far_mask), Fc, 0.0)
    blk = jnp.asarray((coords[:, 2] // b * cshape[1] + coords[:, 1] // b) * cshape[2] + coords[:, 0] // b)
    csig = coarse.reshape(-1)
    share = jnp.where(csig[blk] > 0, sig / jnp.where(csig[blk] > 0, csig[blk], 1.0), 0.0)
    nc_ = int(np.prod(cshape))

    def apply(g):
        gbar = jax.ops.segment_sum(g, blk, nc_) / b ** 3
        return P * g + jnp.sum(near * g[jn], 1) + share * (Fc @ gbar)[blk]
    return apply


# ---------------------------------------------------------------- escape and balancing

def balance_factors(apply, tau, escape, tol=BALANCE_TOL, max_iter=BALANCE_MAX_ITER):
    """Symmetric scaling d of the form factors, F' = D F D, that conserves energy exactly.

    G_ij = F_ij·tau_j is symmetric (reciprocity); Σ_j F'_ji + e_i = 1  <=>  d_i (G d)_i = b_i,
    b_i = tau_i (1 - e_i), with (G d)_i = apply(tau·d)_i (dense or matrix-free).  Iterates
    d <- sqrt(d·b/(G d)) from d = 1 (optimistix fixed point, implicit adjoint).  d = 1 where
    tau = 0 (vacuum: G's row and column vanish) and where 1 - e_i < MIN_INTERCEPT (float32 1 - e
    too imprecise to balance against; such a voxel intercepts almost nothing of its own flux).
    Returns (d [N], iterations, converged).
    """
    active = (tau > 0) & (1 - escape > MIN_INTERCEPT)
    b = jnp.where(active, tau * (1 - escape), 1.0)
    solver = optx.FixedPointIteration(rtol=tol, atol=tol)
    adj = optx.ImplicitAdjoint(linear_solver=krylov.Krylov(tol, 40, max_iter))
    out = optx.fixed_point(_balance_step, solver, jnp.ones_like(tau), (apply, tau, b, active), max_steps=max_iter,
                           throw=False, adjoint=adj)
    return out.value, out.stats["num_steps"], out.result == optx.RESULTS.successful


def _balance_step(d, args):
    """d <- sqrt(d·b/(G d)) (module level, so that every solve reuses one compiled iteration)."""
    apply, tau, b, active = args
    gd = apply(tau * d)
    ok = active & (gd > 0)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, d * b / jnp.where(ok, gd, 1.0), 1.0)), 1.0)


# ---------------------------------------------------------------- first-collision dipole

def _shift(v, axis, step):
    """v [z, y, x] moved by ``step`` (+-1) cells along ``axis`` (0 x, 1 y, 2 z), zero where it enters."""
    ax = 2 - axis
    v = jnp.moveaxis(v, ax, 0)
    pad = jnp.zeros_like(v[:1])
    v = jnp.concatenate([pad, v[:-1]]) if step > 0 else jnp.concatenate([v[1:], pad])
    return jnp.moveaxis(v, 0, ax)


def _clamped_neighbour(v, axis, step):
    """v at the neighbour cell ``step`` along ``axis`` of each cell, the cell itself past the grid's face."""
    ax = 2 - axis
    n = v.shape[ax]
    idx = np.clip(np.arange(n) + step, 0, n - 1)
    return jnp.take(v, jnp.asarray(idx), axis=ax)


def dipole_transfer(apply, y, shape):
    """Σ_j Σ_a D^a_ij y_aj: the first-order change of the intercepted flux F·E1 when the lights' first-
    collision source of each voxel j sits at its centroid, offset y_a/E1_j cells along axis a (y [3, N]).
    D^a_ij = (F(j+e_a -> i) - F(j-e_a -> i))/2, the central difference of F in the source position;
    past the grid's face (j±e_a outside) the translated pair F(j -> i∓e_a) stands in for it (the receiver
    clamped to the grid), so the flux a top voxel's raised source would send upwards escapes.  The self
    term's first-order change is 0 (a symmetric box), the face neighbours' ±(F_self - F(2e))/2."""
    out = 0.0
    for a in range(3):
        v = y[a].reshape(shape)
        if shape[2 - a] == 1:
            continue
        ones = jnp.ones(shape)
        face_hi, face_lo = 1 - _shift(ones, a, -1), 1 - _shift(ones, a, 1)    # last / first layer along a
        up = apply(_shift(v, a, 1).reshape(-1)) \
            + _clamped_neighbour(apply((face_hi * v).reshape(-1)).reshape(shape), a, -1).reshape(-1)
        down = apply(_shift(v, a, -1).reshape(-1)) \
            + _clamped_neighbour(apply((face_lo * v).reshape(-1)).reshape(shape), a, 1).reshape(-1)
        out = out + 0.5 * (up - down)
    return out


# ---------------------------------------------------------------- solve

def _spectral_radius(apply, a, n, iters=12):
    x = jnp.ones(n) / np.sqrt(n)
    lam = 0.0
    for _ in range(iters):
        y = a * apply(x)
        lam = jnp.linalg.norm(y)
        x = y / jnp.maximum(lam, 1e-30)
    return lam


def _matvec(F, g):
    return F @ g


def _balanced(d, apply, g):
    return d * apply(d * g)


def _operator(sigma, esc, spacing, far_field, block):
    """(apply, balancing iterations, max |d - 1|) for one channel: apply(g) = F·g, or D F D g
    when ``esc`` (escape probabilities) is given."""
    if far_field == "dense":
        F = dense_form_factors(sigma, spacing)
        apply = jax.tree_util.Partial(_matvec, F)
    else:
        apply = clustered_operator(sigma, spacing, block)
    if esc is None:
        return apply, 0, 0.0
    d, it, ok = balance_factors(apply, sigma.reshape(-1), esc.reshape(-1))
    if grid.concrete(d) and not bool(ok):
        warnings.warn("solve_zonal: form-factor balancing did not converge in %d iterations"
                      % BALANCE_MAX_ITER, RuntimeWarning, stacklevel=3)
    return jax.tree_util.Partial(_balanced, d, apply), it, jnp.max(jnp.abs(d - 1))


def solve_zonal(medium, lights=None, *, tol=1e-5, max_iter=500, method="auto", far_field="auto",
                block=2, sky_directions=64, rho_switch=0.9, balance=True, centroid=True, fine=None):
    """Solve eq16 per channel; returns a grid.Solution (isotropic: scatter = g - C·tau).

    method: 'auto' (fixed point while the spectral radius of a·F < rho_switch, else GMRES),
    'fixed_point' or 'gmres'.  far_field: 'dense' (≤ DENSE_MAX voxels), 'clustered' or 'auto'.
    balance: scale F to exact conservation (balance_factors) against the escape probability of
    the same ``sky_directions`` quadrature that gives the sky's first scattering in E; False
    keeps the raw form factors.  centroid: the lights' first-collision source at its centroid in each
    voxel (``dipole_transfer``); False takes it uniform in the voxel.  Solution.info: 'balance_iterations', 'balance_max_deviation'
    (max |d - 1|: how far the raw form factors were from conservative), per channel.
    fine: the same medium on f³ times the cells, from which the lights' first-collision source is taken
    (``first_collision.lights``; default: this grid's own walk).
    """
    if method not in ("auto", "fixed_point", "gmres"):
        raise InputError("solve_zonal: method %r is not 'auto', 'fixed_point' or 'gmres'" % (method,))
    if far_field not in ("auto", "dense", "clustered"):
        raise InputError("solve_zonal: far_field %r is not 'auto', 'dense' or 'clustered'" % (far_field,))
    t0 = time.perf_counter()
    aspect = max(medium.spacing) / min(medium.spacing)
    if aspect > ASPECT_MAX:
        warnings.warn("solve_zonal: voxel aspect ratio %.3g > %g (spacing %s): the far-pair and neighbour "
                      "form factors assume near-cubic voxels and are unreliable here (measured on a wide "
                      "slab at aspect 50-200: tens of percent off); resample to near-cubic voxels or use "
                      "solve_ordinates" % (aspect, ASPECT_MAX, tuple(round(v, 4) for v in medium.spacing)),
                      RuntimeWarning, stacklevel=2)
    n = int(np.prod(medium.shape))
    if far_field == "auto":
        far_field = "dense" if n <= DENSE_MAX else "clustered"
    local, sky = grid.split_lights(lights)
    direct = first_collision.lights(medium, local, fine)
    phi = direct.fluence
    if balance or sky is not None:
        esc = grid.escape_probability(medium, sky_directions)
    if sky is not None:       # the one array esc for E and the balancing: the furnace is exact
        phi = phi + 4 * np.pi * grid.per_channel(sky.radiance, medium.channels, "radiance") * esc
    sig, alb = medium.sigma_t, medium.albedo
    emission = medium.emission * sig
    E = emission + alb * sig * phi / (4 * np.pi)
    dip = None
    if direct.components and centroid:       # the lights' first-collision source at its centroid (cells)
        dip = source_displacement(direct, alb * sig, medium.spacing, medium.shape) \
            / (4 * np.pi * np.asarray(medium.spacing, np.float32)[:, None, None, None, None])
    gs, iters, res, conv, used, ops = [], [], [], [], [], []
    for c in range(medium.channels):
        same = [k for k in range(c) if grid.concrete(sig) and np.array_equal(sig[..., k], sig[..., c])]
        ops.append(ops[same[0]] if same else
                   _operator(sig[..., c], esc[..., c] if balance else None, medium.spacing, far_field, block))
        apply = ops[c][0]
        a = alb[..., c].reshape(-1)
        e = E[..., c].reshape(-1)
        if dip is not None:
            e = e + a * dipole_transfer(apply, dip[..., c].reshape(3, -1), medium.shape)
        m = method
        if m == "auto":
            rho = _spectral_radius(apply, a, n)
            m = "fixed_point" if (grid.concrete(rho) and float(rho) < rho_switch) else "gmres"
        g, it, _ = _solve_linear(apply, a, e, m, tol, max_iter)
        r = jnp.linalg.norm(g - a * apply(g) - e) / jnp.maximum(jnp.linalg.norm(e), 1e-30)
        gs.append(g.reshape(medium.shape))
        iters.append(it)
        res.append(r)
        conv.append(r < 10 * tol)        # the true residual decides (float32 GMRES may report stagnation)
        used.append(m)
    g = jnp.stack(gs, -1)
    sol = grid.Solution(medium, emission, alb * sig * direct.fluence / (4 * np.pi), g - emission,
                        "zonal/%s/%s%s" % (far_field, "+".join(sorted(set(used))), "/balanced" * balance),
                        jnp.stack(iters), jnp.stack(res), jnp.stack(conv),
                        sky=alb * sig * (phi - direct.fluence) / (4 * np.pi),
                        direct_components=direct.components)
    if balance:
        sol.info = {"balance_iterations": jnp.stack([op[1] for op in ops]),
                    "balance_max_deviation": jnp.stack([op[2] for op in ops])}
        if grid.concrete(g):
            sol.info = {k: np.asarray(v) for k, v in sol.info.items()}
    return grid.finish(sol, t0, max_iter)


def _source_step(g, args):
    """g <- e + a·F g (module level, so that every channel and solve reuses one compiled iteration)."""
    apply, a, e = args
    return e + a * apply(g)


def _solve_linear(apply, a, e, method, tol, max_iter):
    """(I - a·F) g = e by fixed-point iteration or GMRES; derivatives by implicit adjoints whose
    solves (and the primal GMRES) use krylov.Krylov (a 2-norm test float32 can meet)."""
    krylov_solver = krylov.Krylov(tol, 40, max_iter)
    if method == "fixed_point":
        solver = optx.FixedPointIteration(rtol=tol, atol=tol * 1e-3 * (jnp.max(jnp.abs(e)) + 1e-30))
        out = optx.fixed_point(_source_step, solver, e, (apply, a, e), max_steps=max_iter, throw=False,
                               adjoint=optx.ImplicitAdjoint(linear_solver=krylov_solver))
        return out.value, out.stats["num_steps"], out.result == optx.RESULTS.successful
    op = lx.FunctionLinearOperator(lambda g: g - a * apply(g), jax.ShapeDtypeStruct(e.shape, e.dtype))
    out = lx.linear_solve(op, e, krylov_solver, throw=False)
    return out.value, out.stats["num_steps"], out.result == lx.RESULTS.successful
