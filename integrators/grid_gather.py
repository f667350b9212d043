"""The grid solvers' final gather: S_ms(X, ω) looked up from the solve's moments in the march.

``GridScatter`` is a source term of the ray-march core (``terms``). What depends only on the ray
direction is evaluated once per ray segment (``along``, before the step loop): the basis
``dr.sh_eval(ω)`` and the phase function toward each directional forward-peak light. Per march
sample it is one lookup of all channels' moments and a dot product with that basis. The default
lookup is stochastic trilinear filtering: one texel, drawn from the step's shared 2D sample
(``march.Context.next_2d``, single scattering's emitter sample), instead of eight.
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
    Y_k = dr.sh_eval(ω, order), p the medium's own phase function toward light j, times the
    full-resolution a·tau; ω = wi, the direction the light propagates towards the sensor. The
    phase functions the solvers take (isotropic, hg, blinn: ``grid_scene.phase_spec``) are the same
    in every channel and do not vary in space: p is their first channel.

    Per segment (``along``): Y_k(ω), and p(ω, ω_j) of the directional lights j (ω_j fixed). In the
    derivative passes p(ω, ω_j) stays per sample, where derivatives reach the phase function's
    parameters. Point lights' p(ω, ω_j) varies along the ray: per sample.

    ``stochastic`` (``gather = "stochastic"``): stochastic trilinear filtering. With X the sample in
    texel units (texel centres at integers), per axis the texel floor(X) + 1 is taken with
    probability frac(X), else floor(X) (clamped to the grid), so texel i is drawn with its trilinear
    weight at X and the expected lookup is the trilinear one, with one texel fetched instead of
    eight. The draws: x from u, y from v of the step's 2D sample (u, v), z from u rescaled after
    the x draw (u/frac or (u - frac)/(1 - frac): uniform and independent of the x draw). The sample
    is shared with single scattering's emitter sample: the two terms are correlated, each is
    unbiased, so their sum is too. Otherwise the deterministic trilinear lookup."""

    def __init__(self, radiance, bbox, channels, order, peaks=(), stochastic=True):
        from optical_models.solvers.grid import DirectionalLight
        self.channels, self.order, self.stochastic = channels, order, stochastic
        self.nsh = (order + 1) ** 2
        with dr.resume_grad():   # the march may be built under suspend_grad (a primal pass)
            if stochastic:
                self.packets, self.stored = packets(radiance), int(radiance.shape[3])
            else:
                self.texture = mi.Texture3f(radiance, use_accel=False, filter_mode=dr.FilterMode.Linear)
        self.directional, self.points = [], []      # (j, toward the light: -its direction / its position)
        for j, light in enumerate(peaks):
            if isinstance(light, DirectionalLight):
                d = np.asarray(light.direction, np.float64)
                self.directional.append((j, [-float(c) for c in d / np.linalg.norm(d)]))
            else:
                self.points.append((j, [float(c) for c in np.ravel(light.position)]))
        self.res = [int(n) for n in radiance.shape[:3][::-1]]       # x, y, z
        lo, ext = np.array(bbox.min, np.float64), np.array(bbox.extents(), np.float64)
        self.scale = [float(n / e) for n, e in zip(self.res, ext)]   # X = p·scale + offset, texel units
        self.offset = [float(-l * n / e - 0.5) for l, n, e in zip(lo, self.res, ext)]
        to_world = mi.ScalarAffineTransform4f().translate(bbox.min).scale(bbox.extents())
        self.to_local = mi.AffineTransform4f(to_world.inverse())
        self.bbox = mi.BoundingBox3f(mi.Point3f(bbox.min), mi.Point3f(bbox.max))

    def along(self, ctx, p, wi, medium, active):
        """This term along one segment of propagation direction ω = wi from p: its per-ray factors
        evaluated once (class docstring); returns the per-sample source term."""
        w = dr.normalize(mi.Vector3f(dr.detach(wi)))
        fixed = {}
        if ctx.mode == dr.ADMode.Primal:
            fixed = {j: _terms.phase_value(ctx, medium, mi.Point3f(dr.detach(p)), w, mi.Vector3f(wo), active)[0]
                     for j, wo in self.directional}
        return _Along(self, dr.sh_eval(w, self.order), w, fixed)

    def __call__(self, ctx, p, wi, sigma_t, albedo, emission, medium, active):
        return self.along(ctx, p, wi, medium, active)(ctx, p, wi, sigma_t, albedo, emission, medium, active)

    def lookup(self, ctx, p, inside, active):
        """The stored moments at p: one texel drawn with its trilinear weight, or the trilinear value."""
        if not self.stochastic:
            return self.texture.eval(self.to_local @ p, inside)
        u, v = ctx.next_2d(active)
        x = [dr.fma(p[a], self.scale[a], self.offset[a]) for a in range(3)]    # texel units
        lo = [dr.floor(c) for c in x]
        f = [c - l for c, l in zip(x, lo)]
        w = dr.select(u < f[0], u / f[0], (u - f[0]) / (1 - f[0]))      # u rescaled after its x draw: the z draw
        i = [dr.clip(l + dr.select(r < fa, 1.0, 0.0), 0, n - 1) for l, fa, r, n in zip(lo, f, (u, v, w), self.res)]
        index = mi.UInt32(dr.fma(dr.fma(i[2], self.res[1], i[1]), self.res[0], i[0]))   # exact in float (< 2^24)
        out = []
        for values, n in self.packets:
            packet = dr.gather(mi.ArrayXf, values, index, inside, shape=(n, dr.width(index)))
            out += [packet[k] for k in range(min(n, self.stored - len(out)))]   # (not the padding)
        return out


def packets(radiance):
    """The [z, y, x, C] tensor as per-texel packets for one-texel lookups: C padded (to a power of
    two up to 16, else to a multiple of 16) and split into power-of-two parts, each its own flat
    array [texels·n], which Dr.Jit fetches with packet loads (``dr.gather`` of n contiguous
    values). Returns [(values, n)]; differentiable in ``radiance``."""
    texels, c = int(np.prod(radiance.shape[:3])), int(radiance.shape[3])
    width = 1 << (c - 1).bit_length() if c <= 16 else -(-c // 16) * 16
    out, start = [], 0
    for bit in reversed(range(width.bit_length())):
        n = 1 << bit
        if width & n:
            k = np.arange(texels * n)
            channel = start + k % n
            index = mi.UInt32(np.minimum(k // n * c + channel, texels * c - 1).astype(np.uint32))
            values = dr.gather(mi.Float, radiance.array, index, mi.Bool(channel < c))
            dr.eval(values)
            out.append((values, n))
            start += n
    return out


class _Along:
    """GridScatter along one segment: Y_k(ω) and the directional lights' p(ω, ω_j) given."""

    def __init__(self, grid, y, w, fixed):
        self.grid, self.y, self.w, self.fixed = grid, y, w, fixed

    def __call__(self, ctx, p, wi, sigma_t, albedo, emission, medium, active):
        g = self.grid
        p = mi.Point3f(dr.detach(p))
        inside = mi.Bool(active) & g.bbox.contains(p)
        v = g.lookup(ctx, p, inside, active)
        phases = dict(self.fixed)
        for j, wo in g.directional:
            if j not in phases:
                phases[j] = _terms.phase_value(ctx, medium, p, self.w, mi.Vector3f(wo), inside)[0]
        for j, position in g.points:     # toward the light
            phases[j] = _terms.phase_value(ctx, medium, p, self.w, dr.normalize(mi.Point3f(position) - p), inside)[0]
        nc, nsh = g.channels, g.nsh
        s = []
        for c in range(nc):
            sc = v[c * nsh] * self.y[0]
            for k in range(1, nsh):
                sc = dr.fma(v[c * nsh + k], self.y[k], sc)
            for j, pv in phases.items():
                sc = dr.fma(pv, v[nc * nsh + j * nc + c], sc)
            s.append(dr.maximum(sc, 0))
        # (zero outside the grid: the fetches there are masked off)
        s = s[0] if nc == 1 else mi.Spectrum(*[s[min(i, nc - 1)] for i in range(dr.size_v(mi.Spectrum))])
        return albedo * sigma_t * s
