"""Form factors F_ij of the zonal method (eq16) between one voxel and itself, its near
neighbours and far voxels; the formulas and their accuracy are in ``zonal``'s docstring.

* ``self_collision``: F_ii = P_self(tau_i), tabulated exactly for the homogeneous box.
* The other pairs as the kernel h_ij = F_ij/tau_i, symmetric in i and j (reciprocity), so the
  dense build computes it once per pair:
  * ``near_kernel`` (class ``near_class``): face/edge/corner neighbours, the exact homogeneous
    pair integral K_d(tau_m)/tau_m;
  * ``far_kernel``: V m_i m_j T_ij/(4π r²) with the escape factor ``moment_factor`` and the
    first-order coupling of 1/r² with the positions inside the voxels.
"""
import functools

import jax.numpy as jnp
import numpy as np

from . import grid


# ---------------------------------------------------------------- self term
@functools.lru_cache(maxsize=16)
def _self_table(spacing, n_tab=161, n_ang=64, n_s=24):
    """(log x grid, P_self) for the box ``spacing``; x = tau · min(spacing)."""
    l = np.asarray(spacing, np.float64)
    V = np.prod(l)
    ga, wa = np.polynomial.legendre.leggauss(n_ang)
    mu, wmu = 0.5 * (ga + 1), 0.5 * wa                          # cos θ in [0, 1]
    ph, wph = 0.25 * np.pi * (ga + 1), 0.25 * np.pi * wa         # φ in [0, π/2]
    M, P = np.meshgrid(mu, ph, indexing="ij")
    W = np.outer(wmu, wph)
    st = np.sqrt(1 - M ** 2)
    om = np.stack([st * np.cos(P), st * np.sin(P), M], -1)      # [a, a, 3]
    with np.errstate(divide="ignore"):
        R = np.min(np.where(om > 0, l / om, np.inf), -1)
    gs, ws = np.polynomial.legendre.leggauss(n_s)
    logx = np.linspace(np.log(1e-6), np.log(1e6), n_tab)
    out = np.empty(n_tab)
    for k, lx_ in enumerate(logx):
        tau = np.exp(lx_) / l.min()
        S = -np.expm1(-tau * R)                                  # [a, a]
        s = 0.5 * S[..., None] * (gs + 1)                        # [a, a, n_s]
        r = -np.log1p(-s) / tau
        prod = _box_overlap(l, r, om, 0.0)
        inner = 0.5 * S * np.sum(ws * prod, -1)
        out[k] = 2.0 / (np.pi * V) * np.sum(W * inner)
    return logx, out


def _box_overlap(l, r, om, shift):
    """Π_k max(0, l_k - |r·Ω_k - shift_k|) [a, a, s] for distances r >= 0 [a, a, s] along octant
    directions om >= 0 [a, a, 3]: the volume of the point pairs of two boxes offset by ``shift`` whose
    difference vector is r·Ω (one axis at a time, with no [a, a, s, 3] temporaries: 2.8 s -> 1.0 s
    for both tables, bit for bit the same)."""
    shift = np.broadcast_to(shift, 3)
    out = 1.0
    for k in range(3):
        out = out * np.clip(l[k] - np.abs(r * om[:, :, None, k] - shift[k]), 0, None)
    return out


NEAR = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1) if dx or dy or dz]


@functools.lru_cache(maxsize=16)
def _near_table(spacing, n_tab=81, n_ang=40, n_s=24):
    """(log x grid, K_d [7, n_tab]) exact homogeneous F for the face/edge/corner neighbours NEAR."""
    l = np.asarray(spacing, np.float64)
    V = np.prod(l)
    ga, wa = np.polynomial.legendre.leggauss(n_ang)
    mu, wmu = 0.5 * (ga + 1), 0.5 * wa
    ph, wph = 0.25 * np.pi * (ga + 1), 0.25 * np.pi * wa
    M, P = np.meshgrid(mu, ph, indexing="ij")
    W = np.outer(wmu, wph)
    st = np.sqrt(1 - M ** 2)
    om = np.stack([st * np.cos(P), st * np.sin(P), M], -1)
    gs, ws = np.polynomial.legendre.leggauss(n_s)
    logx = np.linspace(np.log(1e-4), np.log(1e4), n_tab)
    out = np.zeros((len(NEAR), n_tab))
    for c, d in enumerate(NEAR):
        d = np.asarray(d, np.float64)
        lo, hi = np.maximum(0, (d - 1) * l), (d + 1) * l
        with np.errstate(divide="ignore", invalid="ignore"):
            r0 = np.max(np.where(om > 0, lo / om, np.where(lo > 0, np.inf, 0)), -1)
            r1 = np.min(np.where(om > 0, hi / om, np.inf), -1)
        ok = r1 > r0
        r0, r1 = np.where(ok, r0, 0), np.where(ok, r1, 0)
        fold = 2.0 ** np.sum(d == 0)
        for k, lx_ in enumerate(logx):
            tau = np.exp(lx_) / l.min()
            s0, s1 = -np.expm1(-tau * r0), -np.expm1(-tau * r1)
            s = s0[..., None] + 0.5 * (s1 - s0)[..., None] * (gs + 1)
            r = -np.log1p(-s) / tau
            wgt = _box_overlap(l, r, om, d * l)
            inner = 0.5 * (s1 - s0) * np.sum(ws * wgt, -1)
            out[c, k] = fold / (4 * np.pi * V) * np.sum(W * inner)
    return logx, out


def near_kernel(tau_i, tau_j, cls, spacing):
    """F_ij/tau_i of neighbours of class NEAR[cls] (array): K(tau_m)/tau_m, tau_m = (tau_i + tau_j)/2."""
    logx, tab = _near_table(tuple(spacing))
    ltab = jnp.asarray(np.log(np.maximum(tab, 1e-300)), jnp.float32)
    lmin = min(spacing)
    tm = 0.5 * (tau_i + tau_j)
    xt = tm * lmin
    x = jnp.clip(xt, np.exp(logx[0]), np.exp(logx[-1]))
    f = (jnp.log(x) - logx[0]) / (logx[1] - logx[0])
    i0 = jnp.clip(jnp.floor(f).astype(jnp.int32), 0, len(logx) - 2)
    w = f - i0
    k = jnp.exp(ltab[cls, i0] * (1 - w) + ltab[cls, i0 + 1] * w)
    # K ∝ tau below the table, K ∝ 1/tau above it
    k = k * jnp.where(xt < x, xt / x, 1.0) * jnp.where(xt > x, x / jnp.where(xt > x, xt, 1.0), 1.0)
    return jnp.where(tm > 0, k / jnp.where(tm > 0, tm, 1.0), 0.0)


def near_class(d):
    """Index into NEAR of offsets d [..., 3] with max |d| = 1 (0 elsewhere)."""
    a = jnp.clip(jnp.abs(d), 0, 1)
    return jnp.clip(a[..., 0] * 4 + a[..., 1] * 2 + a[..., 2] - 1, 0, 6)


def self_collision(sigma_t, spacing):
    """P_self: probability that flux emitted uniformly in a voxel is first intercepted in it."""
    logx, tab = _self_table(tuple(spacing))
    lmin = min(spacing)
    x = sigma_t * lmin
    u = jnp.log(jnp.maximum(x, 1e-30))
    p = jnp.interp(u, jnp.asarray(logx), jnp.asarray(tab, jnp.float32))
    lo, hi = np.exp(logx[0]), np.exp(logx[-1])
    p = jnp.where(x < lo, tab[0] * x / lo, p)
    return jnp.where(x > hi, 1.0 - (1.0 - tab[-1]) * hi / jnp.maximum(x, hi), p)


def moment_factor(tau, d_world, spacing):
    """Escape factor m(Ω) of a voxel towards unit direction Ω (excluding its centre half-chord c).

    m = min(M(Ω)·e^{-tau c}, phi1(tau·l̄)): M = Π_k sinh(x_k)/x_k, x_k = tau |Ω_k| l_k/2, the
    moment generating function of a uniform point's projection (exact for far pairs of a
    homogeneous medium), capped by the mean-chord escape phi1(tau V/A_proj(Ω)) (thick voxels).
    """
    n = jnp.sqrt(jnp.sum(d_world * d_world, -1, keepdims=True))
    om = jnp.abs(d_world) / jnp.where(n > 0, n, 1.0)
    h = 0.5 * jnp.asarray(spacing, jnp.float32)
    x = tau[..., None] * om * h
    c = jnp.min(jnp.where(om > 1e-9, h / jnp.where(om > 1e-9, om, 1.0), jnp.inf), -1)
    log_m = jnp.sum(x + jnp.log(grid.phi1(2 * x)), -1) - tau * c
    chord = grid.mean_chord(spacing, om)
    return jnp.exp(jnp.minimum(log_m, jnp.log(grid.phi1(tau * chord))))


def langevin(x):
    small = x < 1e-3
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, x / 3.0, 1.0 / jnp.tanh(xs) - 1.0 / xs)


def far_kernel(tau_i, tau_j, dw, od, r2, spacing):
    """F_ij/tau_i, j not adjacent: escape factors, the coupling of 1/r² with the positions in the voxels
    (first order in the weighted longitudinal offset, second order in the variances) and the
    lengthening of the path by transverse offsets; symmetric in i and j (dw enters by its absolute
    components)."""
    V = float(np.prod(spacing))
    r = jnp.sqrt(jnp.where(r2 > 0, r2, 1.0))
    om = jnp.abs(dw) / r[..., None]
    corr = 1.0
    var = 0.0
    trans = 0.0
    for k in range(3):
        h = 0.5 * spacing[k]
        corr = corr + (2.0 / r) * om[..., k] * h * (langevin(tau_i * om[..., k] * h)
                                                    + langevin(tau_j * om[..., k] * h))
        var = var + (4.0 * om[..., k] ** 2 - 1.0) * spacing[k] ** 2 / 6.0
        trans = trans + (1.0 - om[..., k] ** 2) * spacing[k] ** 2 / 6.0
    hv = 0.5 * jnp.asarray(spacing, jnp.float32)
    c = jnp.min(jnp.where(om > 1e-9, hv / jnp.where(om > 1e-9, om, 1.0), jnp.inf), -1)
    tau_path = (od + (tau_i + tau_j) * c) / r              # mean extinction on the centre segment
    lateral = jnp.exp(-tau_path * trans / (2.0 * r))       # e^{-tau t²/2r}: transverse offsets t
    # (corr + var/r²) is a second-order expansion in voxel size / r: it turns negative for voxels
    # much wider than the pair distance (flat voxels, see zonal.ASPECT_MAX); F is never negative.
    return (V / (4 * np.pi)) * moment_factor(tau_i, dw, spacing) * moment_factor(tau_j, dw, spacing) \
        * jnp.maximum(corr + var / (r * r), 0.0) * lateral * jnp.exp(-od) / (r * r)
