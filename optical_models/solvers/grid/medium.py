"""The grid medium of the solvers (piecewise constant on voxels) and their lights.

``GridMedium`` holds sigma_t, albedo and emission C as [z, y, x, C] arrays (a JAX pytree, so
solves differentiate through it); ``DirectionalLight``, ``PointLight`` and ``Sky`` are the
light sources the solvers know.
"""
import dataclasses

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


def block_mean(v, f):
    """Mean of a [z, y, x, ...] array over f x f x f blocks (a remainder beyond whole blocks is dropped)."""
    nz, ny, nx = (n // f for n in v.shape[:3])
    return v[:nz * f, :ny * f, :nx * f].reshape(nz, f, ny, f, nx, f, -1).mean(axis=(1, 3, 5))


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

    def block_average(self, factor):
        """Downsample by averaging ``factor``-cubed blocks (extinction and albedo·extinction averaged)."""
        f = int(factor)
        nz, ny, nx = (n // f for n in self.shape)
        if min(nz, ny, nx) < 1:
            raise InputError("GridMedium.block_average: factor %d exceeds grid shape %s" % (f, self.shape))

        sig = block_mean(self.sigma_t, f)
        scat = block_mean(self.sigma_t * self.albedo, f)
        emi = block_mean(self.sigma_t * self.emission, f)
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
