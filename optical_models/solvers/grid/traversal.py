"""Exact optical depth through the voxel grid: a 3D DDA (Amanatides-Woo) and what is built on it.

``optical_depth`` integrates sigma_t along rays through the piecewise-constant grid (exact per
segment, differentiable in sigma_t); ``transmittance_from`` is the voxel-averaged
transmittance e^-tau·phi1(tau·l̄) of light arriving along a direction (Max's eq. 5 over
one voxel, l̄ the mean chord).
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np

from optical_models.physics import series


def phi1(x):
    """(1 - e^-x)/x on JAX arrays (``optical_models.physics.series.phi1``)."""
    return series.phi1(x, jnp.where, jnp.exp)


def _dda_setup(shape, spacing, p, d):
    nz, ny, nx = shape
    sp = jnp.asarray(spacing, jnp.float32)
    dg = d / sp                                          # grid units per unit world length
    size = jnp.asarray([nx, ny, nz], jnp.int32)
    cell = jnp.clip(jnp.floor(p).astype(jnp.int32), 0, size - 1)
    step = jnp.where(dg > 0, 1, -1).astype(jnp.int32)
    nxt = jnp.where(dg > 0, cell + 1, cell).astype(jnp.float32)
    adg = jnp.abs(dg)
    ok = adg > 1e-12
    tnext = jnp.where(ok, (nxt - p) / jnp.where(ok, dg, 1.0), jnp.inf)
    tdelta = jnp.where(ok, 1.0 / jnp.where(ok, adg, 1.0), jnp.inf)
    return size, cell, step, tnext, tdelta


def _dda_loop(shape, spacing, p, d, tmax, skip_first, body, init):
    """Walk rays (p in grid units, d world unit vectors, up to world length tmax) cell by cell.

    ``body(acc, flat_index, seg_length)`` accumulates (seg_length is 0 outside the grid and for a
    skipped first voxel); returns (acc, first segment length).
    """
    size, cell, step, tnext, tdelta = _dda_setup(shape, spacing, p, d)
    nz, ny, nx = shape
    r = p.shape[0]
    nsteps = nx + ny + nz + 1
    rows = jnp.arange(r)

    def one(k, state):
        t, cell, tnext, acc, first = state
        inside = jnp.all((cell >= 0) & (cell < size), axis=1)
        axis = jnp.argmin(tnext, axis=1)
        texit = tnext[rows, axis]
        seg = jnp.clip(jnp.minimum(texit, tmax) - t, 0.0, None)
        flat = (jnp.clip(cell[:, 2], 0, nz - 1) * ny + jnp.clip(cell[:, 1], 0, ny - 1)) * nx \
            + jnp.clip(cell[:, 0], 0, nx - 1)
        use = inside & ((k > 0) | (not skip_first))
        acc = body(acc, flat, jnp.where(use, seg, 0.0))
        first = jnp.where(k == 0, seg, first)
        onehot = jax.nn.one_hot(axis, 3, dtype=jnp.int32)
        cell = cell + onehot * step
        tnext = jnp.where(onehot.astype(bool), tnext + tdelta, tnext)
        return jnp.minimum(texit, tmax), cell, tnext, acc, first

    state = (jnp.zeros(r), cell, tnext, init, jnp.zeros(r))
    _, _, _, acc, first = jax.lax.fori_loop(0, nsteps, one, state)
    return acc, first


@functools.partial(jax.jit, static_argnums=(0, 1, 5))
def _walk_depth(shape, spacing, sigma_flat, p, d, skip_first, tmax):
    """(Compiled once per grid shape: an eager fori_loop re-traces and re-compiles its body on
    every call, 1.4 s of a 16³ S8 solve's 4.5 s.)"""
    def body(acc, flat, seg):
        return acc + sigma_flat[flat] * seg[:, None]
    init = jnp.zeros((p.shape[0], sigma_flat.shape[1]), sigma_flat.dtype)
    return _dda_loop(shape, spacing, p, d, tmax, skip_first, body, init)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 5))
def optical_depth(shape, spacing, sigma_flat, p, d, skip_first, tmax):
    """∫ sigma_t along rays through the piecewise-constant grid (exact), [R, C]; and the first segment.

    sigma_flat: [nz*ny*nx, C]; p: [R, 3] grid units (x, y, z); d: [R, 3] world unit directions;
    tmax: [R] world length.  ``skip_first`` leaves out the ray's own starting voxel.
    Differentiable in sigma_flat only (the rays are fixed), forward and reverse: the tangent is
    the same walk over the tangent extinction (linear), rematerialised, so reverse mode holds one
    walk's segments at a time.
    """
    return _walk_depth(shape, spacing, sigma_flat, p, d, skip_first, tmax)


@optical_depth.defjvp
def _od_jvp(shape, spacing, skip_first, primals, tangents):
    sigma_flat, p, d, tmax = primals
    out = optical_depth(shape, spacing, sigma_flat, p, d, skip_first, tmax)
    walk = jax.checkpoint(lambda ds: _walk_depth(shape, spacing, ds, p, d, skip_first, tmax)[0])
    return out, (walk(tangents[0]), jnp.zeros_like(out[1]))


def mean_chord(spacing, d):
    """Mean chord V / A_proj(d) of a voxel along directions d [..., 3]."""
    sx, sy, sz = spacing
    ad = jnp.abs(d)
    return sx * sy * sz / (ad[..., 0] * sy * sz + ad[..., 1] * sx * sz + ad[..., 2] * sx * sy)


def grid_points(medium):
    nz, ny, nx = medium.shape
    c = (medium.centers() - np.asarray(medium.origin)) / np.asarray(medium.spacing)
    return jnp.asarray(c.reshape(-1, 3), jnp.float32)


def to_boundary(medium, p_grid, d):
    """World distance from grid points along d to the grid's boundary, [R]."""
    sp = np.asarray(medium.spacing)
    size = np.asarray(medium.shape[::-1], np.float64)
    dg = d / sp
    safe = jnp.where(jnp.abs(dg) > 1e-12, dg, 1e-12)
    t = jnp.where(dg > 0, (size - p_grid) / safe, -p_grid / safe)
    return jnp.min(jnp.where(jnp.abs(dg) > 1e-12, t, jnp.inf), axis=1)


@jax.jit
def transmittance_from(medium, d, tmax=None, points=None):
    """Voxel-averaged transmittance of light propagating along d [R, 3] into each voxel (R = all).

    exp(-optical depth from the voxel back along -d to the boundary, or tmax) times the in-voxel
    average (1 - e^-x)/x with x = tau·mean chord.  Returns [R, C].  (One program: eagerly its ~25
    small operations cost a solve's first call 1.2 s of lowering and cache look-ups at 32³.)

    Known error: the one line gives every face the shadow of the face it leaves by, so a voxel whose side
    faces lie in a neighbour's shadow takes too much light: on a homogeneous 64³ grid of cells of optical
    depth 0.25 (the 2x grid of benchmarks.grid_solvers' cube at sigma_t 8, 32³) the absorbed power is 4.7%
    above the exact per-voxel average of e^-tau (5.760 per unit irradiance, from 64 points per voxel); on the
    smoke's 2x grid 7.4% above a form with one line per lit face (3260 against 3035). That face form (scratch,
    within 0.4% of the exact average) is not used: with it S8's S_ms reads 0.964 / 0.975 of Monte Carlo's at
    32³ / 64³ on that cube (0.953 on the smoke) against 1.010 / 1.000 (1.045) with this one, so the solve's
    own shortfall of ~2-3% near lit faces, which this excess offsets, has to be found first (session 16).
    """
    p = grid_points(medium) if points is None else points
    back = -d
    if tmax is None:
        tmax = to_boundary(medium, p, back)
    sig = medium.sigma_t.reshape(-1, medium.channels)
    od, _ = optical_depth(medium.shape, medium.spacing, sig, p, back, True, tmax)
    x = sig * mean_chord(medium.spacing, d)[:, None]
    return jnp.exp(-od) * phi1(x)
