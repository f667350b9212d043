"""The S_N sweep (``solvers/ordinates.py``): the wavefront layout, the cell closure and one transport sweep.

Cells are visited in wavefronts f_x + f_y + f_z = s, f_a counted in each direction's upwind order; a
wavefront's cells sit in a dense [K, nu, nv] plane (``wavefronts``), so a cell's upwind neighbours are
the previous plane shifted by one slot along u or v, or the same slot: each step of the scan is
elementwise, all directions at once.  The cell balance closes with a tau-weighted diamond per axis,
psi_cell = θ psi_out + (1-θ) psi_in (``theta``), plus the 1D-exact term of the lights' exponentially
falling first-collision source (``exponential_closure``); tau, 1/θ and that term are laid out once per
solve (``sweep_coefficients``).  Negative outflows are set to 0 (fix-up); vacuum boundaries.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import grid


@functools.lru_cache(maxsize=8)
def wavefronts(shape, signs):
    """The sweep layout: cell (f_u, f_v, f_w) of wavefront s = f_u + f_v + f_w in slot [s, f_u, f_v].

    f_a is the cell's coordinate along axis a counted in each direction's upwind order (signs: one sign
    triple per direction), w the longest axis (fewest empty slots), u, v the others.  Returns
    gather [W, K, nu·nv] (into [K·(N+1)]: direction k's cells, N its zero slot), back [K, N] (into
    [W·K·nu·nv]: where each cell's value lands), mask [W, 4, nu, nv] (1 on the slots that hold a cell;
    and on those whose downwind face along u, v, w is on the grid's boundary), the axes (u, v, w) and
    their sizes (nu, nv, nw)."""
    nz, ny, nx = shape
    n, size = nx * ny * nz, (nx, ny, nz)
    w = int(np.argmax(size))
    u, v = (a for a in range(3) if a != w)
    nu, nv, nw = size[u], size[v], size[w]
    iz, iy, ix = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    pos = [ix.ravel(), iy.ravel(), iz.ravel()]
    nslot, K = (nx + ny + nz - 2) * nu * nv, len(signs)
    octants = sorted(set(signs))
    cells, slots = np.empty((len(octants), nslot), np.int32), np.empty((len(octants), n), np.int32)
    for o, sg in enumerate(octants):
        f = [p if s > 0 else size[a] - 1 - p for a, (p, s) in enumerate(zip(pos, sg))]
        slots[o] = ((f[0] + f[1] + f[2]) * nu + f[u]) * nv + f[v]
        cells[o] = n
        cells[o, slots[o]] = np.arange(n)
    o = np.asarray([octants.index(t) for t in signs])
    k = np.arange(K, dtype=np.int32)
    gather = cells.reshape(len(octants), -1, nu * nv)[o].transpose(1, 0, 2) + (k * (n + 1))[None, :, None]
    back = (slots[o] // (nu * nv) * K + k[:, None]) * nu * nv + slots[o] % (nu * nv)
    s, i, j = np.meshgrid(np.arange(nx + ny + nz - 2), np.arange(nu), np.arange(nv), indexing="ij")
    fw = s - i - j
    valid = (fw >= 0) & (fw < nw)
    mask = np.stack([valid, valid & (i == nu - 1), valid & (j == nv - 1), valid & (fw == nw - 1)], 1)
    return gather, back, mask.astype(np.float32), (u, v, w), (nu, nv, nw)


def theta(x):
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
    return 1.0 - R - theta(x) * x * R


def _to_layout(a, gather, dims, pad=0.0):
    """a [K, N, C] (per direction and cell) -> [W, K, nu, nv, C] in the sweep layout (``wavefronts``),
    empty slots = pad."""
    K, n, nc = a.shape
    a = jnp.concatenate([a, jnp.full((K, 1, nc), pad, a.dtype)], 1)
    return a.reshape(K * (n + 1), nc)[gather].reshape(gather.shape[:2] + dims[:2] + (nc,))


def sweep_coefficients(sig, qf, slope, c, sign, gather, axes, dims):
    """What a sweep needs besides its source, per direction and cell, in the sweep layout (``wavefronts``):
    cf = (tau, 1/θ_u, 1/θ_v, 1/θ_w) and b = (beta_a·qf/tau for a = u, v, w), each [W, K, nu, nv, C]
    (``exponential_closure``: the lights' first-collision source qf [K, N, C], falling as e^(-slope_a)
    per cell, slope [3, N, C]); c [K, 3] = |Ω_a|/Δ_a and sign [K, 3] of Ω (numpy), axis order (u, v, w).
    θ and beta depend on a direction only through (c_a, sign_a), a few distinct pairs per axis: each is
    evaluated once."""
    keys = []
    for a in axes:
        pairs, which = np.unique(np.stack([c[:, a], sign[:, a]], 1), axis=0, return_inverse=True)
        keys.append((a, tuple(map(tuple, pairs.tolist())), tuple(which.ravel().tolist())))
    return _coefficients(tuple(keys), dims, sig, qf, slope, gather)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _coefficients(keys, dims, sig, qf, slope, gather):
    pos = sig > 0
    rf = jnp.where(pos, qf / jnp.where(pos, sig, 1.0), 0.0)           # [K, N, C]
    r, b = [], []
    for a, pairs, which in keys:
        pairs, which = np.asarray(pairs, np.float32), np.asarray(which)
        x = sig[None] / pairs[:, 0, None, None]                        # [U, N, C]
        lam = jnp.clip(-pairs[:, 1, None, None] * slope[a][None], -30.0, 30.0)
        r.append((1.0 / theta(x))[which])
        b.append(exponential_closure(x, lam)[which] * rf)
    cf = [_to_layout(jnp.broadcast_to(sig, qf.shape), gather, dims)]   # empty slots: tau 0, θ 1/2 (never read)
    return tuple(cf + [_to_layout(v, gather, dims, 2.0) for v in r]), tuple(_to_layout(v, gather, dims) for v in b)


@functools.partial(jax.jit, static_argnums=(0,), static_argnames=("faces",))
def sweep(dims, q, b, cf, mask, gather, back, c, faces=False):
    """All directions, one wavefront per step: q [K, N, C] source, (b, cf) from ``sweep_coefficients``,
    mask [W, 4, nu, nv] (``wavefronts``), c [K, 3] = |Ω_a|/Δ_a in axis order (u, v, w).  Returns
    psi [K, N, C] and, with ``faces``, the outflow through the grid's downwind faces per axis (u, v, w)
    and direction, [3, K, C]."""
    K, n, nc = q.shape
    qs = _to_layout(q, gather, dims)                                          # [W, K, nu, nv, C]
    cc = [c[:, a, None, None, None] for a in range(3)]

    def step(carry, xs):
        inflow, esc = carry[:3], carry[3]                   # the upwind faces' radiance, shifted into place
        qw, cw, bw, mw = xs
        ca = [cc[a] * cw[1 + a] for a in range(3)]
        val = (qw + sum(ca[a] * (inflow[a] + bw[a]) for a in range(3))) / (cw[0] + sum(ca))
        m = mw[:, None, :, :, None]
        out = [m[0] * jnp.maximum(cw[1 + a] * (val - bw[a]) - (cw[1 + a] - 1.0) * inflow[a], 0.0) for a in range(3)]
        if faces:
            esc = esc + jnp.stack([jnp.sum(m[1 + a] * out[a], (1, 2)) for a in range(3)])
        return (jnp.pad(out[0][:, :-1], ((0, 0), (1, 0), (0, 0), (0, 0))),
                jnp.pad(out[1][:, :, :-1], ((0, 0), (0, 0), (1, 0), (0, 0))), out[2], esc), val

    zero = jnp.zeros((K,) + dims[:2] + (nc,), q.dtype)
    (_, _, _, esc), ys = jax.lax.scan(step, (zero, zero, zero, jnp.zeros((3, K, nc), q.dtype)), (qs, cf, b, mask))
    psi = ys.reshape(-1, nc)[back]
    return (psi, esc) if faces else psi
