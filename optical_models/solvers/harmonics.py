"""Spherical-harmonics (P_N) multiple scattering on a voxel grid: P1 and SP3, anisotropic phase.

First-collision form: the uncollided light of the lights and sky (exact, shadowed,
``grid.direct_fluence`` + ``grid.sky_fluence``), fluence phi_u, is the source of the collided
fluence phi_c.  The phase function enters through its Legendre moments g_l = 2π∫p(μ)P_l(μ)dμ
(``grid.legendre_moments``: HG g^l, isotropic 0, blinn numerically: g1 = -4/9, g2 = 1/16, g3 = 0) as the
transport extinctions sigma_al = sigma_t - g_l·sigma_s.  Sources (sigma_s = a·tau):

    Q  = sigma_s·phi_u + 4π·C·tau                  (isotropic part; emission E_C = C·tau)
    Q1 = sigma_s·g1·Σ_lights phi_d·ω_light         (first moment of the first scattering of the
                                                    point/directional lights; the sky's is neglected)

and the result is the isotropic in-scattered source of eq15/eq16

    scatter = a·tau·(phi_u + phi_c)/4π,    direct = a·tau·phi_d/4π (lights only, as zonal.py).

The emitted light enters through Q, so its uncollided part is approximated too.

order 1, P1: from the moment equations ∇·J + sigma_a phi = Q, ∇phi/3 + sigma_a1 J = Q1,
J = -D ∇phi + 3D·Q1 with the transport-corrected D = 1/(3 sigma_a1), and Marshak vacuum
boundaries J·n = phi/2:

    -∇·(D ∇phi_c) + sigma_a phi_c = Q - ∇·(3D·Q1),    phi_c/2 + D ∂phi_c/∂n = 3D·Q1·n.

order 3, SP3 (Klose & Larsen, J. Comput. Phys. 220, 2006, anisotropic, matched refractive
index), composite moments phi_1 = f_0 + 2 f_2, phi_2 = 3 f_2 (f_l the Legendre moments), fluence
phi_c = phi_1 - (2/3) phi_2:

    -∇·(1/(3 sigma_a1) ∇phi_1) + sigma_a phi_1 - (2/3) sigma_a phi_2 = Q - ∇·(Q1/sigma_a1)
    -∇·(1/(7 sigma_a3) ∇phi_2) + ((4/9) sigma_a + (5/9) sigma_a2) phi_2 - (2/3) sigma_a phi_1
                                                        = -(2/3) Q + (5/3) q2 - ∇·(Q3/sigma_a3)
    (1/2) phi_1 - J_1·n = (1/8) phi_2,   (7/24) phi_2 - J_3·n = (1/8) phi_1,
    J_1 = -1/(3 sigma_a1) ∇phi_1 + Q1/sigma_a1,   J_3 = -1/(7 sigma_a3) ∇phi_2 + Q3/sigma_a3

(the P3 moment equations of a slab with source moments q_l, the currents J_1 = f_1, J_3 = f_3).
The first-collision source's moments l = 2, 3 (``source_moments``) are the slab's m = 0 moments
sigma_s·g_l·phi_d·P_l(n·ω_light) along the local slab normal n (``slab_normal``: the direction in
which the uncollided fluence falls, exact for a slab under any beam; in 3D a locally planar
approximation, as SP_N itself): q2 a scalar, Q3 = q3·n.  The gather takes SP3's moments up to
l = 3: f_0 = phi_c, f_1 = J_1 (a vector: c_1m = Y_1m(J_1)), f_2 = phi_2/3 and f_3 = n·J_3 along
n (c_lm = f_l·Y_lm(n); ``delta_m.collided_moments``).  Measured on the MCML slab (HG 0.75, normal
incidence, delta-M f = g^4; benchmarks/grid_slab.py): diffuse R +7.7% / +18.7% at nz 8 / 32
without the l = 2, 3 sources (a fluence ~20% high, which cancelled the l <= 1 gather's truncation:
-16% even on the exact transport field), -23% with them but the l <= 1 gather, -1.0% / -2.0%
with both.  The lights' first-collision source sits at its centroid in each cell
(``source_displacement``): DISORT 1 thick (tau0 32, mu0 0.1, R(mu=1), benchmarks/grid_slab.py) P1
+32.4/+10.5/+0.7% -> +8.4/-0.4/-2.9% at nz 32/64/128, SP3 +42.4/+17.1/+4.6% -> +13.7/+3.4/-0.1%; MCML
unchanged.  8^3 cube (tau 1 per voxel, albedo 0.9, sun (0.3, 0.2, -1)), L1 error of the multiple
scattering against S8: HG 0.7 P1 0.079 (centred 0.096; isotropic-treated 0.339), SP3 0.110 (0.101;
0.384); against S8 before its exponential closure, centred: P1 0.070 (no Q1 0.322), SP3 0.094 (no l = 2,
3 sources 0.138, n = z 0.089, n = ω_light 0.136); HG -0.5 P1 0.133 (0.152); blinn P1 0.110 (0.140);
isotropic P1 0.062, SP3 0.144.  The sky's higher moments are neglected (sky light keeps Q only).

SP3 (not full P3) is what P_N volume renderers commonly use; it is exact P3 in slab geometry.

Discretisation: cell-centred finite volumes on the voxels (piecewise-constant medium), harmonic
mean face diffusion coefficients, the boundary faces closed by the Marshak relation through the
half cell; ∇·(3D·Q1) (and ∇·(7 D_2·Q3)) as the flux 3 D_f·mean(Q1) through interior faces and the
source part of the Marshak current through boundary faces (``_moment_source``); the cell currents
J_1, J_3 as the mean of the cell's two face currents per axis, the boundary faces' from the
Marshak relation (``currents``; a one-sided gradient there put the MCML top cell's J at 0.49
instead of ~0.01).  The operator is symmetric
positive definite (the SP3 coupling and boundary matrices are symmetric), solved matrix-free by
Jacobi-preconditioned conjugate gradients to a true relative 2-norm residual tol (own loop under
jax.lax.custom_linear_solve, see _pcg); jax.grad flows through its implicit adjoint.  Smoke at 12
voxels (6x12x6, mean depth 4, floor on 44%): Jacobi-scaled condition number ~300 (P1), 360 (SP3);
float32 reaches a true residual ~7e-6 (floor), solution within 4e-7 (max-norm, relative) of a
float64 solve at tol 1e-5.

Vacuum / low density: D = 1/(3 sigma_a1) is unbounded as sigma_t -> 0, so the transport
extinctions sigma_a1..3 (only there) are floored at ``sigma_t_floor`` (default
max(1e-3·max sigma_t, 1e-3/min spacing)).
A RuntimeWarning is given when the floor is active on more than 25% of the voxels or when the
largest axis-aligned optical depth across the grid is below 2 (optically thin: P_N inaccurate).
"""
import functools
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from optical_models.errors import InputError
from . import first_collision, grid

ORDERS = (1, 3)
THIN_DEPTH = 2.0            # warn below this largest optical depth across the grid
FLOOR_FRACTION = 0.25       # warn when the floor is active on more voxels than this

# SP3 Marshak boundary matrix M (M Φ + K ∂Φ/∂n = 0, Φ = (phi_1, phi_2)) and its inverse
_M = np.array([[0.5, -0.125], [-0.125, 7.0 / 24.0]])
_MI = np.linalg.inv(_M)


def default_floor(medium):
    """max(1e-3 · max sigma_t, 1e-3 / min spacing), held constant under differentiation."""
    return jnp.maximum(1e-3 * jax.lax.stop_gradient(jnp.max(medium.sigma_t)), 1e-3 / min(medium.spacing))


def max_optical_depth(medium):
    """Largest optical depth along a grid row, column or pillar (any channel)."""
    sig = np.asarray(medium.sigma_t)
    return max(float(np.max(np.sum(sig, axis=ax) * medium.spacing[2 - ax])) for ax in range(3))


def _face_weights(D, spacing):
    """Harmonic-mean face coefficients D_f/h² per axis of [.., z, y, x, C] arrays (z, y, x axes)."""
    out = []
    for ax, h in zip((-4, -3, -2), (spacing[2], spacing[1], spacing[0])):
        n = D.shape[ax]
        a = jax.lax.slice_in_dim(D, 0, n - 1, axis=ax)
        b = jax.lax.slice_in_dim(D, 1, n, axis=ax)
        out.append(2 * a * b / (a + b) / (h * h))
    return out


def _diffuse(x, weights):
    """Σ_faces W (x_i - x_j) (the finite-volume -∇·D∇), x and weights [.., z, y, x, C]."""
    y = 0.0
    for ax, w in zip((-4, -3, -2), weights):
        d = jnp.diff(x, axis=ax) * w
        pad = [(0, 0)] * x.ndim
        pad_hi, pad_lo = list(pad), list(pad)
        pad_hi[ax % x.ndim] = (0, 1)
        pad_lo[ax % x.ndim] = (1, 0)
        y = y + jnp.pad(-d, pad_hi) + jnp.pad(d, pad_lo)
    return y


def _boundary_faces(shape, spacing):
    """Σ over each voxel's boundary faces of 1/h (counts 0, 1 or 2 per axis), [z, y, x, 1] per axis."""
    nz, ny, nx = shape
    out = []
    for n, h, ax in ((nz, spacing[2], 0), (ny, spacing[1], 1), (nx, spacing[0], 2)):
        c = np.zeros(n)
        c[0] += 1
        c[-1] += 1
        s = [1, 1, 1]
        s[ax] = n
        out.append((c.reshape(s)[..., None], h))
    return out


def _face_diag(W):
    """Per voxel, the sum of the face weights W of its six faces: the diffusion part of the diagonal."""
    d = 0.0
    for ax, w in zip((0, 1, 2), W):
        w = w[0]
        pad = [(0, 0)] * 4
        hi, lo = list(pad), list(pad)
        hi[ax], lo[ax] = (0, 1), (1, 0)
        d = d + jnp.pad(w, hi) + jnp.pad(w, lo)
    return d


def _operator_p1(sig_a, D, spacing, shape):
    """apply(x), diagonal for P1; x [z, y, x, C]."""
    W = _face_weights(D[None], spacing)
    bc = 0.0
    for cnt, h in _boundary_faces(shape, spacing):
        bc = bc + cnt * 2 * D / (h * (h + 4 * D))        # outward Marshak flux phi_b/2 per volume
    diag = sig_a + bc + _face_diag(W)

    def apply(x):
        return (sig_a + bc) * x[0] + _diffuse(x, W)[0]
    return lambda x: apply(x)[None], diag[None]


def _marshak_sp3(D1, D2, h):
    """Outward boundary current per face B = (G^-1 + M^-1)^-1, G = diag(2 D_k / h): (B11, B12, B22)."""
    n11 = h / (2 * D1) + _MI[0, 0]
    n22 = h / (2 * D2) + _MI[1, 1]
    n12 = _MI[0, 1]
    det = n11 * n22 - n12 * n12
    return n22 / det, -n12 / det, n11 / det


def _operator_sp3(sig_a, sig_a2, D1, D2, spacing, shape):
    """apply(x), diagonal for SP3; x [2, z, y, x, C] = (phi_1, phi_2)."""
    W1 = _face_weights(D1[None], spacing)
    W2 = _face_weights(D2[None], spacing)
    a11, a12, a22 = sig_a, -2.0 / 3.0 * sig_a, 4.0 / 9.0 * sig_a + 5.0 / 9.0 * sig_a2
    b11 = b12 = b22 = 0.0
    for cnt, h in _boundary_faces(shape, spacing):
        B11, B12, B22 = _marshak_sp3(D1, D2, h)         # Marshak through the half cell, per volume /h
        b11, b12, b22 = b11 + cnt * B11 / h, b12 + cnt * B12 / h, b22 + cnt * B22 / h
    m11, m12, m22 = a11 + b11, a12 + b12, a22 + b22
    diag = jnp.stack([m11 + _face_diag(W1), m22 + _face_diag(W2)])

    def apply(x):
        p1, p2 = x[0], x[1]
        y1 = m11 * p1 + m12 * p2 + _diffuse(p1[None], W1)[0]
        y2 = m12 * p1 + m22 * p2 + _diffuse(p2[None], W2)[0]
        return jnp.stack([y1, y2])
    return apply, diag


def _moment_source(Q1, Q3, D1, D2, spacing, order):
    """-∇·(3 D1 Q1) and -∇·(7 D2 Q3) of the vector sources Q1, Q3 [3 (x, y, z), z, y, x, C] (Q3 SP3 only,
    None: absent), finite volumes, [order-rows, ...].

    Interior faces: the flux 3 D_f mean(Q1) into the phi_1 row, 7 D_f mean(Q3) into the phi_2 row (D_f
    the harmonic mean, as for the diffusion); boundary faces: the source part of the Marshak current
    through the half cell, B G^-1 (3 D1 Q1·n, 7 D2 Q3·n), into both rows."""
    rows = [0.0, 0.0]
    terms = [(0, 3.0, Q1, D1)] + ([(1, 7.0, Q3, D2)] if Q3 is not None else [])
    for comp, ax, h in ((0, 2, spacing[0]), (1, 1, spacing[1]), (2, 0, spacing[2])):
        n = Q1.shape[ax + 1]
        side = np.zeros(n)
        side[-1] += 1.0                                           # outward normal +axis: Q·n = q
        side[0] -= 1.0                                            # -axis: Q·n = -q
        shape = [1, 1, 1, 1]
        shape[ax] = n
        side = jnp.asarray(side.reshape(shape), Q1.dtype)
        pad_hi, pad_lo = [(0, 0)] * 4, [(0, 0)] * 4
        pad_hi[ax], pad_lo[ax] = (0, 1), (1, 0)
        for row, k, Q, D in terms:
            q = Q[comp]
            lo = jax.lax.slice_in_dim(D, 0, n - 1, axis=ax)
            hi = jax.lax.slice_in_dim(D, 1, n, axis=ax)
            qf = 0.5 * (jax.lax.slice_in_dim(q, 0, n - 1, axis=ax) + jax.lax.slice_in_dim(q, 1, n, axis=ax))
            flux = k * 2 * lo * hi / (lo + hi) * qf               # along +axis through interior faces
            rows[row] = rows[row] - (jnp.pad(flux, pad_hi) - jnp.pad(flux, pad_lo)) / h
            qn = side * q
            if order == 1:
                rows[0] = rows[0] - 3 * D1 * qn / (h + 4 * D1)    # (1/h)·B·(h/2D)·3 D Q1·n, B = 2D h/(h+4D)/h
            else:                                                 # (1/h)·B·G^-1·(.., k D Q·n, ..), G^-1 k D = k h/2
                B11, B12, B22 = _marshak_sp3(D1, D2, h)
                rows[0] = rows[0] - 0.5 * k * (B11 if row == 0 else B12) * qn
                rows[1] = rows[1] - 0.5 * k * (B12 if row == 0 else B22) * qn
    return jnp.stack(rows) if order == 3 else rows[0][None]


def _pcg(matvec, b, diag, tol, max_iter, every=20):
    """Jacobi-preconditioned conjugate gradients on the (unscaled, SPD) system until the true residual
    ||b - A x||_2 <= tol·||b||_2, or it stalls at round-off; (x, (steps, ok)).

    The true residual is recomputed every ``every`` steps and whenever the recurrence claims
    convergence (float32 recurrences drift below the true residual).  Stall: a periodic true residual
    within 100·target that is not below 0.9 of the previous one (float32 floors at ~6e-6 relative
    on the smoke); then ok, and solve_pn's check res < 10·tol decides.  Own loop: lineax 0.1.1's
    CG rejects a step whose Rayleigh quotient is below 100·N·eps of the residual's (its breakdown
    test), which in float32 fails smooth modes for N >~ 8000 unknowns.  Differentiated through
    jax.lax.custom_linear_solve (implicit adjoint: the same PCG on the symmetric operator).
    """
    target = tol * jnp.linalg.norm(b)
    diag = jax.lax.stop_gradient(diag)

    def refresh(args):
        x, _, last, periodic = args
        r = b - matvec(x)
        nr = jnp.linalg.norm(r)
        stall = periodic & (nr > 0.9 * last) & (nr <= 100 * target)
        return r, jnp.where(periodic, nr, last), (nr <= target) | stall

    def body(st):
        x, r, p, rz, k, last, _ = st
        ap = matvec(p)
        alpha = rz / jnp.maximum(jnp.vdot(p, ap), 1e-37)
        x = x + alpha * p
        r = r - alpha * ap
        periodic = (k + 1) % every == 0
        r, last, done = jax.lax.cond(periodic | (jnp.linalg.norm(r) <= target), refresh,
                                     lambda a: (a[1], a[2], jnp.asarray(False)), (x, r, last, periodic))
        z = r / diag
        rzn = jnp.vdot(r, z)
        p = z + rzn / jnp.maximum(rz, 1e-37) * p
        return x, r, p, rzn, k + 1, last, done

    z = b / diag
    nb = jnp.linalg.norm(b)
    st = (jnp.zeros_like(b), b, z, jnp.vdot(b, z), jnp.asarray(0), nb, nb <= target)
    x, _, _, _, k, _, done = jax.lax.while_loop(lambda st: (st[4] < max_iter) & ~st[6], body, st)
    return x, (k, done)


@functools.partial(jax.jit, static_argnums=(8, 9, 10, 11))
def _collided(sig_a, sig_a1, sig_a2, sig_a3, Q, Q1, q2, Q3, spacing, order, tol, max_iter):
    """Collided fluence [z, y, x, C], CG steps, CG success, relative residual of the unscaled system.

    sig_a1, sig_a3: the (floored) transport extinctions of the diffusion coefficients, sig_a2 SP3's."""
    D1 = 1.0 / (3 * sig_a1)
    if order == 1:
        apply, diag = _operator_p1(sig_a, D1, spacing, sig_a.shape[:3])
        b = Q[None]
    else:
        D2 = 1.0 / (7 * sig_a3)
        apply, diag = _operator_sp3(sig_a, sig_a2, D1, D2, spacing, sig_a.shape[:3])
        b = jnp.stack([Q, -2.0 / 3.0 * Q + (0.0 if q2 is None else 5.0 / 3.0 * q2)])
    if Q1 is not None:
        b = b + _moment_source(Q1, Q3 if order == 3 else None, D1, None if order == 1 else D2, spacing, order)
    x, (steps, ok) = jax.lax.custom_linear_solve(apply, b, lambda mv, rhs: _pcg(mv, rhs, diag, tol, max_iter),
                                                 symmetric=True, has_aux=True)
    res = jnp.linalg.norm(apply(x) - b) / jnp.maximum(jnp.linalg.norm(b), 1e-30)
    phi_c = x[0] if order == 1 else x[0] - 2.0 / 3.0 * x[1]
    return phi_c, x, currents(x, Q1, Q3, D1, None if order == 1 else D2, spacing, order), steps, ok, res


def currents(x, Q1, Q3, D1, D2, spacing, order):
    """Cell-centred currents of the finite-volume solution x [rows, z, y, x, C]: the mean of each
    cell's two face currents per axis, interior faces -D_f ∂x/∂n + k D_f mean(Q), boundary faces the
    Marshak current through the half cell (B Φ + (h/2)·B·(3 Q1·n, 7 Q3·n), ``_moment_source``; k = 3, Q = Q1
    for the phi_1 row: the net flux J = f_1; k = 7, Q = Q3 for SP3's phi_2 row: its l = 3 moment
    f_3); [rows, 3 (x, y, z), z, y, x, C]. Q1, Q3 may be None (no source)."""
    rows = x.shape[0]
    D = [D1, D2][:rows]
    src = [(3.0, Q1), (7.0, Q3)][:rows]
    out = [[None] * 3 for _ in range(rows)]
    for comp, ax, h in ((0, 2, spacing[0]), (1, 1, spacing[1]), (2, 0, spacing[2])):
        n = x.shape[ax + 1]
        if order == 1:
            B = [[2 * D1 / (h + 4 * D1)]]
        else:
            B11, B12, B22 = _marshak_sp3(D1, D2, h)
            B = [[B11, B12], [B12, B22]]
        for r in range(rows):
            lo = jax.lax.slice_in_dim(D[r], 0, n - 1, axis=ax)
            hi = jax.lax.slice_in_dim(D[r], 1, n, axis=ax)
            Df = 2 * lo * hi / (lo + hi)
            inner = -Df * jnp.diff(x[r], axis=ax) / h
            k, Q = src[r]
            if Q is not None:
                q = Q[comp]
                inner = inner + k * Df * 0.5 * (jax.lax.slice_in_dim(q, 0, n - 1, axis=ax)
                                                 + jax.lax.slice_in_dim(q, 1, n, axis=ax))
            ends = []
            for idx, sign in ((0, -1.0), (n - 1, 1.0)):     # boundary faces; outward normal sign·axis
                cell = lambda v: jax.lax.slice_in_dim(v, idx, idx + 1, axis=ax)
                o = sum(cell(B[r][c]) * cell(x[c]) for c in range(rows))
                for c, (kc, Qc) in enumerate(src):
                    if Qc is not None:
                        o = o + 0.5 * h * kc * cell(B[r][c]) * sign * cell(Qc[comp])
                ends.append(sign * o)                          # along +axis
            faces = jnp.concatenate([ends[0], inner, ends[1]], axis=ax)
            out[r][comp] = 0.5 * (jax.lax.slice_in_dim(faces, 0, n, axis=ax)
                                  + jax.lax.slice_in_dim(faces, 1, n + 1, axis=ax))
    return jnp.stack([jnp.stack(o) for o in out])


def slab_normal(direct, spacing):
    """The local slab normal n [3 (x, y, z), z, y, x] of SP3's higher moments: the direction in which the
    uncollided fluence of the point/directional lights falls, -∇Σ_c phi_d (normalised; exact for a slab
    under any beam), where that gradient vanishes (below 1e-6 of its largest) the uncollided flux
    Σ phi_d·ω_light."""
    phi = jnp.sum(direct.fluence, -1)
    grad = [jnp.gradient(phi, h, axis=ax) if phi.shape[ax] > 1 else jnp.zeros_like(phi)
            for ax, h in ((2, spacing[0]), (1, spacing[1]), (0, spacing[2]))]
    v = -jnp.stack(grad)
    flux = 0.0
    for d, phi_j in direct.components:
        d = jnp.moveaxis(jnp.reshape(d, (-1, 3)), -1, 0)                      # [3, 1 or N]
        flux = flux + d * jnp.sum(phi_j, -1)[None]
    flux = jnp.broadcast_to(jnp.reshape(flux, (3, -1)), (3, phi.size)).reshape(v.shape)
    size = jnp.sqrt(jnp.sum(v * v, 0))
    v = jnp.where(size > 1e-6 * jax.lax.stop_gradient(jnp.max(size)), v, flux)
    return v / jnp.maximum(jnp.sqrt(jnp.sum(v * v, 0)), 1e-30)


def source_moments(direct, sig_s, g, shape, normal=None):
    """(Q1, q2, Q3): the angular moments l = 1, 2, 3 of the first-collision source of the point and
    directional lights as SP3's sources. Q1 = sigma_s·g1·Σ phi_d·ω_light (the first moment, a vector,
    exact in 3D), and, along the local slab ``normal`` n (SP3; None: P1, q2 = Q3 = None), the scalar
    q2 = sigma_s·g2·Σ phi_d·P_2(n·ω_light) and the vector Q3 = sigma_s·g3·Σ phi_d·P_3(n·ω_light)·n
    (the slab's m = 0 moments: exact P3 in a slab); [3 (x, y, z), z, y, x, C] and [z, y, x, C]. The
    sky's moments are neglected."""
    full = (3,) + shape + (-1,)
    q1 = q2 = q3 = 0.0
    for d, phi in direct.components:
        d = jnp.reshape(jnp.moveaxis(jnp.reshape(d, (-1, 3)), -1, 0), (3, -1))          # [3, 1 or N]
        d = jnp.broadcast_to(d, (3, int(np.prod(shape)))).reshape(full[:-1])
        phi = jnp.reshape(phi, shape + (-1,))
        q1 = q1 + d[..., None] * phi[None]
        if normal is not None:
            c = jnp.sum(normal * d, 0)[..., None]
            q2 = q2 + (1.5 * c * c - 0.5) * phi
            q3 = q3 + (2.5 * c ** 3 - 1.5 * c) * phi
    Q1 = float(g[1]) * q1 * sig_s[None]
    if normal is None:
        return Q1, None, None
    return Q1, float(g[2]) * q2 * sig_s, float(g[3]) * normal[..., None] * (q3 * sig_s)[None]


def source_displacement(direct, sig_s, spacing, shape):
    """Dipole M = Q_d·δ [3 (x, y, z), z, y, x, C] of the lights' first-collision source Q_d = sigma_s·phi_d:
    it falls as the beam, e^(-s_a·u) across the cell (u in [-1/2, 1/2], s_a ``grid.first_collision_slopes``),
    centroid δ_a = -Δ_a·(coth(s_a/2) - 2/s_a)/2 (-Δ_a/2 opaque): the centred source plus -∇·M, as Q1/sigma_a1."""
    s = jnp.clip(grid.first_collision_slopes(direct.fluence, shape), -30.0, 30.0)
    h = 0.5 * jnp.where(jnp.abs(s) < 1e-2, 1.0, s)
    u = -0.5 * jnp.where(jnp.abs(s) < 1e-2, s / 6.0, 1.0 / jnp.tanh(h) - 1.0 / h) * np.asarray(spacing)[:, None, None]
    return u.reshape((3,) + shape + (-1,)) * (sig_s * direct.fluence)[None]


def solve_pn(medium, lights=None, *, order=1, phase="isotropic", sigma_t_floor=None, tol=1e-5,
             max_iter=2000, sky_directions=64, fine=None):
    """P1 (order=1) or SP3 (order=3) collided fluence; returns a grid.Solution (isotropic scatter;
    ``flux_ms`` the collided net flux, ``collided_flux``).

    phase: 'isotropic', ('hg', g) or 'blinn' (grid.phase_eval), entering through its Legendre
    moments g1..g3 (module docstring).  sigma_t_floor: the smallest extinction used in the
    diffusion coefficients (> 0, default ``default_floor``).  info: order, floor, moments,
    fluence_collided, and (concrete inputs only; the warnings too) floor_fraction, max_optical_depth.
    fine: the same medium on f³ times the cells, from which the lights' first-collision source is taken
    (``first_collision.lights``; default: this grid's own walk).
    """
    if order not in ORDERS:
        raise InputError("solve_pn: field 'order': %r is not 1 (P1) or 3 (SP3)" % (order,))
    grid.phase_eval(phase, jnp.zeros(1))                                        # validates the phase
    t0 = time.perf_counter()
    g = grid.legendre_moments(phase)
    local, sky = grid.split_lights(lights)
    direct = first_collision.lights(medium, local, fine)
    phi_u = direct.fluence if sky is None else direct.fluence + grid.sky_fluence(medium, sky, sky_directions)
    sig, alb = medium.sigma_t, medium.albedo
    emission = medium.emission * sig
    sig_s = alb * sig
    sig_a = sig - sig_s
    if sigma_t_floor is not None and not float(sigma_t_floor) > 0:
        raise InputError("solve_pn: field 'sigma_t_floor': %r must be > 0" % (sigma_t_floor,))
    floor = default_floor(medium) if sigma_t_floor is None else jnp.float32(sigma_t_floor)
    name = "P1" if order == 1 else "SP3"
    sig_an = [jnp.maximum(sig - float(g[l]) * sig_s, floor) for l in (1, 2, 3)]
    Q = sig_s * phi_u + 4 * np.pi * emission
    Q1 = q2 = Q3 = normal = None
    if direct.components:
        normal = slab_normal(direct, medium.spacing) if order == 3 and np.any(g[2:] != 0) else None
        Q1, q2, Q3 = source_moments(direct, sig_s, g, medium.shape, normal)
        M = source_displacement(direct, sig_s, medium.spacing, medium.shape)
        Q1 = Q1 + M * sig_an[0][None]                      # -∇·(Q1/sigma_a1 + M) in the phi_1 row
        if order == 3:                                     # and -(2/3) of the displaced source in phi_2's
            Q3 = (0.0 if Q3 is None else Q3) - 2.0 / 3.0 * M * sig_an[2][None]
    phi_c, x, cur, steps, ok, res = _collided(sig_a, *sig_an, Q, Q1, q2, Q3, medium.spacing, order, tol, max_iter)
    scatter = sig_s * (phi_u + phi_c) / (4 * np.pi)
    conv = ok & (res < 10 * tol)
    info = {"order": order, "floor": floor, "moments": g, "fluence_collided": phi_c}
    if normal is not None:       # SP3's l = 2, 3 moments along the slab normal (delta_m.collided_moments)
        info["slab_moments"] = (normal, x[1] / 3.0, jnp.sum(normal[..., None] * cur[1], 0))
    if grid.concrete(sig):
        info["floor_fraction"] = float(np.mean(np.asarray(sig) < float(floor)))
        info["max_optical_depth"] = max_optical_depth(medium)
        if info["floor_fraction"] > FLOOR_FRACTION:
            warnings.warn("solve_pn: the extinction floor %.3g (diffusion coefficients) is active on %.0f%% of "
                          "the voxels: vacuum/low-density regions, %s is unreliable there"
                          % (float(floor), 100 * info["floor_fraction"], name), RuntimeWarning, stacklevel=2)
        if info["max_optical_depth"] < THIN_DEPTH:
            warnings.warn("solve_pn: optically thin medium (largest optical depth across the grid %.3g < %g): "
                          "%s is inaccurate here; use solve_zonal or solve_ordinates"
                          % (info["max_optical_depth"], THIN_DEPTH, name), RuntimeWarning, stacklevel=2)
    sol = grid.Solution(medium, emission, sig_s * direct.fluence / (4 * np.pi), scatter,
                        "pn/" + name, steps, res, conv, info=info,
                        sky=sig_s * (phi_u - direct.fluence) / (4 * np.pi), direct_components=direct.components,
                        flux_ms=cur[0])
    return grid.finish(sol, t0, max_iter, hint="raise max_iter")
