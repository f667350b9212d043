"""Uncollided light in every voxel: shadowed fluence of point and directional lights, sky
fluence through escape probabilities (reciprocity), and Fibonacci direction sets.
"""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .medium import DirectionalLight, per_channel, split_lights
from .traversal import grid_points, to_boundary, optical_depth, phi1, transmittance_from


def fibonacci_sphere(n, rotation=None):
    """n near-uniform unit directions with equal weights 4π/n (optionally rotated)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    if rotation is not None:
        dirs = dirs @ np.asarray(rotation).T
    return dirs, np.full(n, 4.0 * np.pi / n)


@dataclasses.dataclass
class DirectField:
    """Uncollided light in every voxel: components (dirs [R,3] or [3], fluence [R,C]) and their sum."""
    components: list
    fluence: object


def direct_fluence(medium, local_lights):
    """Shadowed uncollided fluence phi_d of point/directional lights, voxel-averaged, [z, y, x, C]."""
    nc = medium.channels
    n = int(np.prod(medium.shape))
    comps = []
    total = jnp.zeros((n, nc), jnp.float32)
    for light in local_lights:
        if isinstance(light, DirectionalLight):
            w = np.asarray(light.direction, np.float64)
            w = w / np.linalg.norm(w)
            d = jnp.broadcast_to(jnp.asarray(w, jnp.float32), (n, 3))
            phi = transmittance_from(medium, d) * per_channel(light.irradiance, nc, "irradiance")
            comps.append((jnp.asarray(w, jnp.float32), phi))
        else:
            pos = np.asarray(light.position, np.float64)
            c = jnp.asarray(medium.centers().reshape(-1, 3), jnp.float32)
            v = c - jnp.asarray(pos, jnp.float32)
            r2 = jnp.maximum(jnp.sum(v * v, 1), (0.5 * min(medium.spacing)) ** 2)
            r = jnp.sqrt(r2)
            d = v / r[:, None]
            grid_pos = (pos - np.asarray(medium.origin)) / np.asarray(medium.spacing)
            p = grid_points(medium)
            inside = np.all((grid_pos >= 0) & (grid_pos <= np.asarray(medium.shape[::-1])))
            tb = to_boundary(medium, p, -d)
            tmax = jnp.minimum(tb, r) if inside else tb
            phi = transmittance_from(medium, d, tmax, p) * per_channel(light.intensity, nc, "intensity") \
                / r2[:, None]
            comps.append((d, phi))
        total = total + comps[-1][1]
    return DirectField(comps, total.reshape(medium.shape + (nc,)))


ESCAPE_POINTS = 2         # line_escape: 2³ stratified lines per voxel and direction


@functools.partial(jax.jit, static_argnums=(2,))
def line_escape(medium, dirs, points=ESCAPE_POINTS):
    """Probability that light emitted uniformly in each voxel along each direction of dirs [J, 3]
    leaves the grid uncollided, [J, N, C]; by reciprocity also the voxel-averaged transmittance
    of light arriving from the boundary and propagating along -dirs.

    Lines, not voxel centres: for ``points``³ stratified points x per voxel (offsets jittered per
    direction, fixed seed), the line through x along w contributes exp(-tau_out)·(1 -
    e^{-tau_i L})/(tau_i L), L its chord in the voxel and tau_out the exact optical depth from
    the voxel's exit to the grid's boundary: exact along the line, so only its transverse
    position is sampled.  (The centre-line form, ``transmittance_from``: the centre's tau_out
    times the mean-chord factor, overestimates by up to ~9% of 1 - e in thick boundary voxels;
    measured against Monte Carlo in tests/test_solvers.py.)
    """
    k = int(points)
    sub = np.stack(np.meshgrid(*(np.arange(k),) * 3, indexing="ij"), -1).reshape(-1, 3)
    offs = (sub[None] + np.random.default_rng(0).random((dirs.shape[0], 1, 3))) / k   # [J, k³, 3]
    n, nc = int(np.prod(medium.shape)), medium.channels
    corner = grid_points(medium) - 0.5                                             # [N, 3]
    sig = medium.sigma_t.reshape(-1, nc)
    own = jnp.repeat(sig, k ** 3, axis=0)
    sp = np.asarray(medium.spacing)

    def one(args):
        d, off = args
        p = (corner[:, None, :] + off[None]).reshape(-1, 3)
        dd = jnp.broadcast_to(d, p.shape)
        od, _ = optical_depth(medium.shape, medium.spacing, sig, p, dd, True, to_boundary(medium, p, dd))
        dg = jnp.abs(d / sp)
        f = jnp.where(d > 0, 1 - off, off)                        # grid distance to the exit faces
        fwd = jnp.min(jnp.where(dg > 1e-12, f / jnp.maximum(dg, 1e-12), jnp.inf), -1)
        bwd = jnp.min(jnp.where(dg > 1e-12, (1 - f) / jnp.maximum(dg, 1e-12), jnp.inf), -1)
        chord = jnp.tile(fwd + bwd, n)[:, None]                   # [N k³, 1] world
        v = jnp.exp(-od) * phi1(own * chord)
        return v.reshape(n, k ** 3, nc).mean(1)
    return jax.lax.map(one, (jnp.asarray(dirs, jnp.float32), jnp.asarray(offs, jnp.float32)))


def escape_probability(medium, n_dirs=64, points=ESCAPE_POINTS):
    """e_i: probability that flux emitted uniformly and isotropically in voxel i leaves the grid
    uncollided, [z, y, x, C] (``line_escape`` over ``n_dirs`` Fibonacci directions); by
    reciprocity also phi_sky,i/4π of a unit uniform sky."""
    dirs, w = fibonacci_sphere(n_dirs)
    e = jnp.tensordot(jnp.asarray(w / (4 * np.pi), jnp.float32), line_escape(medium, jnp.asarray(dirs), points), 1)
    return e.reshape(medium.shape + (medium.channels,))


def sky_fluence(medium, sky, n_dirs=64):
    """Uncollided fluence of a uniform Sky through the grid, [z, y, x, C]: 4π·L·e (reciprocity,
    e = escape_probability with ``n_dirs`` Fibonacci directions)."""
    return 4 * np.pi * per_channel(sky.radiance, medium.channels, "radiance") * escape_probability(medium, n_dirs)


def first_collision_slopes(phi, shape):
    """Decay of the uncollided fluence phi [z, y, x, C] per cell along each axis, -Δ_a ∂ln phi/∂x_a
    [3 (x, y, z), N, C] (central differences of ln phi between neighbour cells, one-sided at the grid's
    faces; exact for the exponential of a beam, e^-tau_a per cell of optical depth tau_a along its
    path): the profile of the first-collision source inside each cell, closed by
    ``sweep.exponential_closure`` (S_N) and moved to its centroid by ``harmonics.source_displacement`` (P_N)."""
    nc = phi.shape[-1]
    lp = jnp.log(jnp.maximum(phi, jnp.maximum(1e-30 * jnp.max(phi), 1e-37)))
    out = [-jnp.gradient(lp, axis=ax) if shape[ax] > 1 else jnp.zeros_like(lp) for ax in (2, 1, 0)]
    return jnp.stack(out).reshape(3, -1, nc)
