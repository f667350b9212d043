"""Shared grid description for the multiple-scattering solvers (eq15/eq16).

Quantities (per channel c, per unit length, consistent with the renderer's
I(D) = I0·T(0,D) + ∫ g(s)·T(s,D) ds):

* ``emission``  E_C(X) = C(X)·tau(X)                       (particle model, §3)
* ``direct``    S_1(X) = a·tau·(1/4π)·phi_d(X)              single scattering of the point and
  directional lights (isotropic average; phi_d = shadowed uncollided fluence, voxel-averaged)
* ``sky``       a·tau·(1/4π)·phi_sky(X)                      single scattering of a uniform Sky
  (each solver's own first-collision sky fluence; 0 without a sky)
* ``scatter``   S(X) = a·tau·(1/4π)·∫ L(X, ω') dω'          all in-scattered light (lights, sky,
  emission, any number of bounces); for anisotropic phase functions see Solution.source(omega)
* ``g`` = E_C + S, the unknown of eq16.

The medium is piecewise constant on the voxels (as the zonal method assumes).
Voxel (ix, iy, iz) is array element [iz, iy, ix] and covers
origin + ([ix, iy, iz] + [0, 1]) * spacing.  Directions are unit vectors in
world (x, y, z) giving the direction light *propagates*.
"""
import dataclasses
import functools
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from optical_models.errors import InputError


def _channels(name, value, shape):
    arr = jnp.asarray(value, dtype=jnp.float32)
    if arr.ndim == 0:
        arr = jnp.full(shape[:3] + (1,), arr)
    if arr.ndim == 3:
        arr = arr[..., None]
    if arr.ndim != 4 or arr.shape[:3] != tuple(shape[:3]):
        raise InputError("GridMedium: field %r: shape %s does not match sigma_t %s"
                         % (name, tuple(arr.shape), tuple(shape)))
    return arr


@jax.tree_util.register_pytree_node_class
@dataclasses.dataclass
class GridMedium:
    """sigma_t, albedo, emission C as [z, y, x, C] (or [z, y, x]) arrays; spacing (sx, sy, sz)."""
    sigma_t: object
    albedo: object = 0.0
    emission: object = 0.0
    spacing: tuple = (1.0, 1.0, 1.0)
    origin: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        sig = jnp.asarray(self.sigma_t, dtype=jnp.float32)
        if sig.ndim == 3:
            sig = sig[..., None]
        if sig.ndim != 4 or min(sig.shape) < 1:
            raise InputError("GridMedium: field 'sigma_t': shape %s is not [z, y, x] or [z, y, x, C]"
                             % (tuple(sig.shape),))
        alb = _channels("albedo", self.albedo, sig.shape)
        emi = _channels("emission", self.emission, sig.shape)
        nc = max(sig.shape[3], alb.shape[3], emi.shape[3])
        full = sig.shape[:3] + (nc,)
        self.sigma_t, self.albedo, self.emission = (jnp.broadcast_to(v, full) for v in (sig, alb, emi))
        sp = tuple(float(s) for s in np.ravel(self.spacing))
        if len(sp) != 3 or not all(np.isfinite(s) and s > 0 for s in sp):
            raise InputError("GridMedium: field 'spacing': %r is not three positive numbers" % (self.spacing,))
        self.spacing = sp
        self.origin = tuple(float(o) for o in np.ravel(self.origin))
        if not isinstance(sig, jax.core.Tracer):
            for name, v in (("sigma_t", sig), ("albedo", alb), ("emission", emi)):
                v = np.asarray(v)
                if not np.all(np.isfinite(v)) or (v < 0).any():
                    raise InputError("GridMedium: field %r: values must be finite and >= 0 (min %g)"
                                     % (name, float(np.nanmin(v))))
            if (np.asarray(alb) > 1).any():
                raise InputError("GridMedium: field 'albedo': max %g is above 1" % float(np.max(alb)))

    def tree_flatten(self):
        return (self.sigma_t, self.albedo, self.emission), (self.spacing, self.origin)

    @classmethod
    def tree_unflatten(cls, aux, children):
        obj = object.__new__(cls)
        obj.sigma_t, obj.albedo, obj.emission = children
        obj.spacing, obj.origin = aux
        return obj

    @property
    def shape(self):
        """(nz, ny, nx)."""
        return tuple(self.sigma_t.shape[:3])

    @property
    def channels(self):
        return int(self.sigma_t.shape[3])

    @property
    def voxel_volume(self):
        return float(np.prod(self.spacing))

    def centers(self):
        """World positions of voxel centres, [z, y, x, 3] (x, y, z)."""
        nz, ny, nx = self.shape
        idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="xy"), -1)
        idx = np.transpose(idx, (2, 0, 1, 3))           # [z, y, x, (ix, iy, iz)]
        return np.asarray(self.origin) + (idx + 0.5) * np.asarray(self.spacing)

    @classmethod
    def from_volume(cls, vol, sigma_scale=1.0, albedo=0.0, emission=0.0):
        """A medium whose extinction is ``sigma_scale`` times an ``om.Volume``'s data."""
        return cls(np.asarray(vol.data) * sigma_scale, albedo, emission, vol.spacing, vol.bbox[0])

    def block_average(self, factor):
        """Downsample by averaging ``factor``-cubed blocks (extinction and albedo·extinction averaged)."""
        f = int(factor)
        nz, ny, nx = (n // f for n in self.shape)
        if min(nz, ny, nx) < 1:
            raise InputError("GridMedium.block_average: factor %d exceeds grid shape %s" % (f, self.shape))

        def avg(v):
            v = v[:nz * f, :ny * f, :nx * f]
            return v.reshape(nz, f, ny, f, nx, f, -1).mean(axis=(1, 3, 5))
        sig = avg(self.sigma_t)
        scat = avg(self.sigma_t * self.albedo)
        emi = avg(self.sigma_t * self.emission)
        safe = jnp.where(sig > 0, sig, 1.0)
        return GridMedium(sig, jnp.where(sig > 0, scat / safe, 0.0), jnp.where(sig > 0, emi / safe, 0.0),
                          tuple(s * f for s in self.spacing), self.origin)


@dataclasses.dataclass
class DirectionalLight:
    """A distant light: ``direction`` of propagation, ``irradiance`` on a perpendicular plane (per channel)."""
    direction: tuple
    irradiance: object = 1.0


@dataclasses.dataclass
class PointLight:
    """An isotropic point light: ``position`` (world), radiant ``intensity`` per steradian (per channel)."""
    position: tuple
    intensity: object = 1.0


@dataclasses.dataclass
class Sky:
    """Uniform ambient radiance arriving at the grid's boundary from every direction (per channel)."""
    radiance: object = 1.0


def split_lights(lights):
    """(list of Directional/Point lights, sky radiance or None) from a light or sequence of lights."""
    if lights is None:
        return [], None
    if isinstance(lights, (DirectionalLight, PointLight, Sky)):
        lights = [lights]
    local, sky = [], None
    for light in lights:
        if isinstance(light, Sky):
            if sky is not None:
                raise InputError("lights: more than one Sky given")
            sky = light
        elif isinstance(light, (DirectionalLight, PointLight)):
            local.append(light)
        else:
            raise InputError("lights: %r is not a DirectionalLight, PointLight or Sky" % (light,))
    return local, sky


def per_channel(value, nc, name):
    v = jnp.ravel(jnp.asarray(value, dtype=jnp.float32))
    if v.shape[0] == 1:
        v = jnp.broadcast_to(v, (nc,))
    if v.shape[0] != nc:
        raise InputError("lights: field %r has %d channels, the medium %d" % (name, v.shape[0], nc))
    return v


def phi1(x):
    """(1 - e^-x)/x, stable at 0 and for huge x (the exact integral of a piecewise-constant segment)."""
    small = x < 1e-4
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 - 0.5 * x + x * x / 6.0, -jnp.expm1(-xs) / xs)


# ---------------------------------------------------------------- ray traversal (3D DDA)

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


def _walk_depth(shape, spacing, sigma_flat, p, d, skip_first, tmax):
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


def mean_chord(spacing, d):
    """Mean chord V / A_proj(d) of a voxel along directions d [..., 3]."""
    sx, sy, sz = spacing
    ad = jnp.abs(d)
    return sx * sy * sz / (ad[..., 0] * sy * sz + ad[..., 1] * sx * sz + ad[..., 2] * sx * sy)


def _grid_points(medium):
    nz, ny, nx = medium.shape
    c = (medium.centers() - np.asarray(medium.origin)) / np.asarray(medium.spacing)
    return jnp.asarray(c.reshape(-1, 3), jnp.float32)


def _to_boundary(medium, p_grid, d):
    """World distance from grid points along d to the grid's boundary, [R]."""
    sp = np.asarray(medium.spacing)
    size = np.asarray(medium.shape[::-1], np.float64)
    dg = d / sp
    safe = jnp.where(jnp.abs(dg) > 1e-12, dg, 1e-12)
    t = jnp.where(dg > 0, (size - p_grid) / safe, -p_grid / safe)
    return jnp.min(jnp.where(jnp.abs(dg) > 1e-12, t, jnp.inf), axis=1)


def transmittance_from(medium, d, tmax=None, points=None):
    """Voxel-averaged transmittance of light propagating along d [R, 3] into each voxel (R = all).

    exp(-optical depth from the voxel back along -d to the boundary, or tmax) times the in-voxel
    average (1 - e^-x)/x with x = tau·mean chord.  Returns [R, C].
    """
    p = _grid_points(medium) if points is None else points
    back = -d
    if tmax is None:
        tmax = _to_boundary(medium, p, back)
    sig = medium.sigma_t.reshape(-1, medium.channels)
    od, _ = optical_depth(medium.shape, medium.spacing, sig, p, back, True, tmax)
    x = sig * mean_chord(medium.spacing, d)[:, None]
    return jnp.exp(-od) * phi1(x)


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
            p = _grid_points(medium)
            inside = np.all((grid_pos >= 0) & (grid_pos <= np.asarray(medium.shape[::-1])))
            tb = _to_boundary(medium, p, -d)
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
    corner = _grid_points(medium) - 0.5                                             # [N, 3]
    sig = medium.sigma_t.reshape(-1, nc)
    own = jnp.repeat(sig, k ** 3, axis=0)
    sp = np.asarray(medium.spacing)

    def one(args):
        d, off = args
        p = (corner[:, None, :] + off[None]).reshape(-1, 3)
        dd = jnp.broadcast_to(d, p.shape)
        od, _ = optical_depth(medium.shape, medium.spacing, sig, p, dd, True, _to_boundary(medium, p, dd))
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


def uncollided_fluence(medium, lights, sky_directions=64):
    """(DirectField of the point/directional lights, their shadowed fluence plus the sky's)."""
    local, sky = split_lights(lights)
    direct = direct_fluence(medium, local)
    phi = direct.fluence
    if sky is not None:
        phi = phi + sky_fluence(medium, sky, sky_directions)
    return direct, phi


def phase_eval(phase, cos):
    """Phase function p(cos θ) normalised to 1 over the sphere; θ between propagation directions."""
    if phase == "isotropic":
        return jnp.full_like(cos, 1.0 / (4 * np.pi))
    if phase == "blinn":
        th = jnp.arccos(jnp.clip(cos, -1.0, 1.0))
        return (8.0 / (3 * np.pi)) * (jnp.sin(th) - th * jnp.cos(th)) / (4 * np.pi)
    if isinstance(phase, (tuple, list)) and len(phase) == 2 and phase[0] == "hg":
        g = float(phase[1])
        if not -1 < g < 1:
            raise InputError("phase: HG g = %r is not in (-1, 1)" % (g,))
        return (1 - g * g) / (4 * np.pi * (1 + g * g - 2 * g * cos) ** 1.5)
    raise InputError("phase: %r is not 'isotropic', ('hg', g) or 'blinn'" % (phase,))


def legendre_moments(phase, lmax=3, n=128):
    """g_l = 2π ∫ p(μ) P_l(μ) dμ, l = 0..lmax (g_0 = 1, g_1 the mean cosine), by Gauss-Legendre on phase_eval."""
    if phase == "isotropic":
        return np.eye(lmax + 1)[0]
    if isinstance(phase, (tuple, list)) and phase[0] == "hg":
        return float(phase[1]) ** np.arange(lmax + 1)
    mu, w = np.polynomial.legendre.leggauss(n)
    p = np.asarray(phase_eval(phase, jnp.asarray(mu, jnp.float32)), np.float64)
    return np.array([2 * np.pi * np.sum(w * p * np.polynomial.legendre.Legendre.basis(l)(mu))
                     for l in range(lmax + 1)])


# ---------------------------------------------------------------- solution

@dataclasses.dataclass
class Solution:
    """A grid solve: fields [z, y, x, C] (see the module docstring) and diagnostics."""
    medium: GridMedium
    emission: object
    direct: object
    scatter: object
    method: str
    iterations: object = 0
    residual: object = 0.0
    converged: object = True
    solve_time: float = 0.0
    info: dict = dataclasses.field(default_factory=dict)
    radiance: object = None            # ordinates: [K, z, y, x, C] collided + sky radiance
    directions: object = None          # ordinates: [K, 3]
    weights: object = None             # ordinates: [K]
    phase: object = "isotropic"
    direct_components: list = None
    sky: object = 0.0                  # a·tau·phi_sky/4π (see the module docstring)
    flux_ms: object = None             # ordinates: Σ_k w_k Ω_k psi_k, net flux of the collided
                                       # radiance, [3 (x, y, z), z, y, x, C]

    @property
    def g(self):
        """Isotropic source E_C + S of eq16 (radiance per unit length)."""
        return self.emission + self.scatter

    def source(self, omega):
        """g(X, ω) = E_C + S(X, ω) for light propagating along ``omega`` (unit 3-vector), [z, y, x, C]."""
        if self.radiance is None or self.phase == "isotropic":
            return self.g
        w = jnp.asarray(omega, jnp.float32)
        w = w / jnp.linalg.norm(w)
        m = self.medium
        scat = m.albedo * m.sigma_t
        p = phase_eval(self.phase, jnp.asarray(self.directions) @ w)           # [K]
        p = p / jnp.sum(jnp.asarray(self.weights) * p)
        total = jnp.einsum("k,kzyxc->zyxc", jnp.asarray(self.weights) * p, self.radiance)
        for dirs, phi in self.direct_components or []:
            cos = (dirs @ w) if dirs.ndim == 1 else jnp.sum(dirs * w, -1)
            pc = phase_eval(self.phase, cos)
            total = total + (jnp.reshape(pc, (-1, 1)) * phi).reshape(m.shape + (m.channels,))
        return self.emission + scat * total

    def to_vol(self, path, field="g"):
        """Write a field ('g', 'scatter', 'direct', 'emission') as a Mitsuba .vol via om.save_volume."""
        from optical_models.io.volumes import Volume, save_volume
        if field not in ("g", "scatter", "direct", "emission"):
            raise InputError("Solution.to_vol: field %r is not g, scatter, direct or emission" % (field,))
        m = self.medium
        save_volume(path, Volume(np.asarray(getattr(self, field)), m.spacing, m.origin))

    def summary(self):
        return ("%s: %s iterations, residual %.3g, converged %s, %.3f s"
                % (self.method, self.iterations, float(self.residual), bool(self.converged), self.solve_time))


def concrete(x):
    return not isinstance(x, jax.core.Tracer)


def finish(sol, t0, max_iter, hint="raise max_iter or use method='gmres'"):
    """Time the solve and warn (never silently) on non-convergence when values are concrete.

    ``hint``: the advice the warning gives (the default is zonal's: fixed point -> GMRES).
    """
    if concrete(sol.scatter):
        jax.block_until_ready(sol.scatter)
        sol.solve_time = time.perf_counter() - t0
        sol.iterations = int(np.max(np.asarray(sol.iterations)))
        sol.residual = float(np.max(np.asarray(sol.residual)))
        sol.converged = bool(np.all(np.asarray(sol.converged)))
        if not np.all(np.isfinite(np.asarray(sol.scatter))):
            raise FloatingPointError("%s: non-finite values in the solution" % sol.method)
        if not sol.converged:
            warnings.warn("%s did not converge (%d iterations, at most %d; relative residual %.3g); "
                          "%s" % (sol.method, sol.iterations, max_iter, sol.residual, hint),
                          RuntimeWarning, stacklevel=3)
    return sol


def march(medium, source, origin, direction, tmax=None):
    """Radiance arriving at ``origin`` propagating along ``direction``:

    I = ∫ g(s)·T(s) ds over the ray x(s) = origin - s·direction inside the grid, where light
    propagates along +direction towards ``origin``; source [z,y,x,C] piecewise constant, exact
    per-segment integration.  origin may lie outside the grid.  Returns [C].
    """
    o = np.asarray(origin, np.float64)
    w = -np.asarray(direction, np.float64)
    w = w / np.linalg.norm(w)
    lo = np.asarray(medium.origin)
    hi = lo + np.asarray(medium.shape[::-1]) * np.asarray(medium.spacing)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(w != 0, (lo - o) / w, -np.inf)
        t1 = np.where(w != 0, (hi - o) / w, np.inf)
    tn = max(0.0, np.max(np.minimum(t0, t1)))
    tf = np.min(np.maximum(t0, t1))
    nc = medium.channels
    if tf <= tn:
        return jnp.zeros(nc)
    start = (o + (tn + 1e-6 * (tf - tn)) * w - lo) / np.asarray(medium.spacing)
    sig = medium.sigma_t.reshape(-1, nc)
    src = jnp.asarray(source).reshape(-1, nc)

    def body(acc, flat, seg):
        od, rad = acc
        s = sig[flat]
        rad = rad + jnp.exp(-od) * src[flat] * seg[:, None] * phi1(s * seg[:, None])
        return od + s * seg[:, None], rad
    init = (jnp.zeros((1, nc)), jnp.zeros((1, nc)))
    (_, rad), _ = _dda_loop(medium.shape, medium.spacing, jnp.asarray(start[None], jnp.float32),
                            jnp.asarray(w[None], jnp.float32), jnp.asarray([tf - tn], jnp.float32),
                            False, body, init)
    return rad[0]
