"""Cached light transmittance T_light(X) for single scattering with shadows.

For each directional or point light of the scene, T_light (Max's shadow
feeler exp(-∫ tau) from X toward the light, eq14) is computed once per render
on a grid of ``resolution``³ cell-centred nodes spanning the union of the
media's bounding boxes: one shadow ray per node, marched with the same core
as the exact feelers (so the cache error is only its trilinear
interpolation). Every camera-ray step then reads T_light with one trilinear
texture lookup instead of marching a feeler: the cost is R³ feelers once
instead of one per step per camera ray and per sample.

The cached values are detached: with the cache, gradients do not flow
through T_light (use exact shadows to differentiate the shadows).
"""
import drjit as dr
import mitsuba as mi

from . import media as _media
from . import terms as _terms

CACHED_LIGHTS = ("DirectionalEmitter", "PointLight")


def cacheable(emitter):
    return emitter.class_name() in CACHED_LIGHTS


class LightCache:
    """T_light textures, one per cacheable emitter of ``scene``.

    marcher: a ``march.Marcher`` with ``end="transmittance"``.
    resolution: nodes per axis (0: the largest grid resolution of the media,
    from their voxel size, at most 128).
    """

    def __init__(self, scene, marcher, resolution=0, seed=0):
        self.emitters = [e for e in scene.emitters() if cacheable(e)]
        self.covers_all = len(self.emitters) == len(scene.emitters())
        box = mi.ScalarBoundingBox3f()
        for m in marcher.media:
            box.expand(_media.medium_bbox(scene, m))
        self.lo, self.extent = box.min, box.extents()
        if resolution <= 0:
            vs = [_media.voxel_size(scene, m) for m in marcher.media]
            vs = min([v for v in vs if v] or [float(dr.max(self.extent)) / 64])
            resolution = int(min(128, max(2, round(float(dr.max(self.extent)) / vs))))
        self.resolution = resolution
        self.textures = [self._build(scene, marcher, e, seed) for e in self.emitters]

    def _nodes(self):
        r = self.resolution
        i = dr.arange(mi.UInt32, r ** 3)
        x, y, z = i % r, (i // r) % r, i // (r * r)
        unit = (mi.Vector3f(mi.Float(x), mi.Float(y), mi.Float(z)) + 0.5) / r
        return mi.Point3f(self.lo) + unit * mi.Vector3f(self.extent)

    def _build(self, scene, marcher, emitter, seed):
        with dr.suspend_grad():
            p = self._nodes()
            n = dr.width(p)
            it = dr.zeros(mi.Interaction3f, n)
            it.p = p
            ds, _ = emitter.sample_direction(it, dr.full(mi.Point2f, 0.5, n), True)
            maxt = _terms.shadow_maxt(ds)
            sampler = mi.load_dict({"type": "independent"})
            sampler.seed(seed, n)
            idx = marcher.locate(p, ds.d)
            T, _ = marcher.march(dr.ADMode.Primal, sampler, p, ds.d, maxt, idx, True)
            channels = dr.size_v(mi.Spectrum)
            data = dr.zeros(mi.TensorXf, (self.resolution,) * 3 + (channels,))
            for c in range(channels):
                dr.scatter(data.array, T[c], dr.arange(mi.UInt32, n) * channels + c)
            return mi.Texture3f(data, use_accel=False, filter_mode=dr.FilterMode.Linear,
                                wrap_mode=dr.WrapMode.Clamp)

    def eval(self, p, emitter, active=True):
        """(T_light, covered): the cached transmittance toward ``emitter`` (EmitterPtr)."""
        unit = (p - mi.Point3f(self.lo)) / mi.Vector3f(self.extent)
        T = dr.ones(mi.Spectrum, dr.width(p))
        covered = mi.Bool(False)
        for e, tex in zip(self.emitters, self.textures):
            hit = mi.Bool(active) & (emitter == mi.EmitterPtr(e))
            values = tex.eval(unit, hit)
            T = dr.select(hit, mi.Spectrum(*values) if len(values) > 1 else mi.Spectrum(values[0]), T)
            covered |= hit
        return T, covered
