"""The grid solvers' final gather: S_ms(X, ω) looked up from the solve's moments in the march.

``GridScatter`` is a source term of the ray-march core (``terms``): per march sample, one texture
lookup of all channels' spherical-harmonic moments (one multi-channel ``mi.Texture3f``, which
Dr.Jit pads per texel to the next power of two and fetches as one packet), the basis
``dr.sh_eval(ω)`` once for all channels, and the medium's phase function toward each forward-peak
light. The default lookup is stochastic trilinear filtering (one texel instead of eight).
Its cost against ``dvr_single_scatter``: ``python -m benchmarks.grid_gather`` (results/grid_gather.json).
"""
import drjit as dr
import mitsuba as mi
import numpy as np

from . import terms as _terms


class GridScatter:
    """Source term S_ms(X, ω) = a(X)·tau(X)·(Σ_k v_k(X)·Y_k(ω) + Σ_j p(ω, ω_j)·v_j(X)) >= 0: lookup over
    ``bbox`` of the moments v_k of the multiply scattered radiance and of the forward-peak fluence v_j
    of the ``peaks`` lights (``delta_m.source_moments``: [z, y, x, C·(order+1)² + C·J]),
    Y_k = dr.sh_eval(ω, order) once per sample for all channels, p the medium's own phase function
    toward light j, times the full-resolution a·tau; ω = wi, the direction the light propagates
    towards the sensor.

    ``stochastic`` (``gather = "stochastic"``): stochastic trilinear filtering. The nearest texel to
    X + (u - 1/2)/res, u uniform in [0, 1)³, is texel i with probability equal to its trilinear
    weight at X (per axis: floor(x + u - 1/2) = i0 + 1 with probability frac(x - 1/2); the clamped
    border likewise), so the expected lookup is the trilinear one, with one texel fetched instead of
    eight. Otherwise the deterministic trilinear lookup."""

    def __init__(self, radiance, bbox, channels, order, peaks=(), stochastic=True):
        mode = dr.FilterMode.Nearest if stochastic else dr.FilterMode.Linear
        with dr.resume_grad():   # the march may be built under suspend_grad (a primal pass)
            self.texture = mi.Texture3f(radiance, use_accel=False, filter_mode=mode)
        self.channels, self.order, self.peaks, self.stochastic = channels, order, list(peaks), stochastic
        self.texel = [1.0 / n for n in radiance.shape[:3][::-1]]     # x, y, z
        to_world = mi.ScalarAffineTransform4f().translate(bbox.min).scale(bbox.extents())
        self.to_local = mi.AffineTransform4f(to_world.inverse())
        self.bbox = mi.BoundingBox3f(mi.Point3f(bbox.min), mi.Point3f(bbox.max))

    def __call__(self, ctx, p, wi, sigma_t, albedo, emission, medium, active):
        from optical_models.solvers.grid import DirectionalLight
        p = mi.Point3f(dr.detach(p))
        inside = mi.Bool(active) & self.bbox.contains(p)
        x = self.to_local @ p
        if self.stochastic:
            u, w = ctx.sampler.next_2d(inside), ctx.sampler.next_1d(inside)
            x += mi.Vector3f((u.x - 0.5) * self.texel[0], (u.y - 0.5) * self.texel[1], (w - 0.5) * self.texel[2])
        v = self.texture.eval(x, inside)
        nc, nsh = self.channels, (self.order + 1) ** 2
        y = dr.sh_eval(dr.normalize(mi.Vector3f(dr.detach(wi))), self.order)
        phases = []
        for light in self.peaks:       # toward the light: -its propagation direction, or its position
            if isinstance(light, DirectionalLight):
                wo = mi.Vector3f(*[-float(c) for c in np.asarray(light.direction) / np.linalg.norm(light.direction)])
            else:
                wo = dr.normalize(mi.Point3f(*[float(c) for c in light.position]) - p)
            phases.append(_terms.phase_value(ctx, medium, p, dr.detach(wi), wo, inside))
        base = nc * nsh
        channels = [min(i, nc - 1) for i in range(dr.size_v(mi.Spectrum))]
        s = mi.Spectrum(*[sum(v[c * nsh + k] * y[k] for k in range(nsh)) for c in channels])
        for j, pv in enumerate(phases):
            s += pv * mi.Spectrum(*[v[base + j * nc + c] for c in channels])
        return dr.select(inside, albedo * sigma_t * dr.maximum(s, 0), 0)
