"""The grid solvers' final gather: S_ms(X, ω) looked up from the solve's moments in the march.

``GridScatter`` is a source term of the ray-march core (``terms``). What depends only on the ray
direction is evaluated once per ray segment (``along``, before the step loop): the basis
``dr.sh_eval(ω)`` and the phase function toward each directional forward-peak light. Per march
sample it is one lookup of all channels' moments and a dot product with that basis. The default
lookup is stochastic trilinear filtering: one texel, drawn from the step's shared 2D sample
(``march.Context.next_2d``, single scattering's emitter sample), instead of eight.

Where every camera ray of a render comes from one point (a perspective sensor: no lens aperture)
or runs along one direction (orthographic), and no surface turns a ray, ω at a point is known
before the march: the source is then baked once per view (``GridScatter.look_from``), per texel
toward the sensor, and the per-sample lookup is C values (1 or 3) instead of the moments.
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
    Y_k = dr.sh_eval(ω, order), p the phase function of ``medium`` toward light j, times the
    full-resolution a·tau; ω = wi, the direction the light propagates towards the sensor. The
    phase functions the solvers take (isotropic, hg, blinn: ``grid_scene.phase_spec``) are the same
    in every channel and do not vary in space: p is their first channel.

    Per segment (``along``, the moments per sample): Y_k(ω), and p(ω, ω_j) of the directional lights
    j (ω_j fixed). In the derivative passes p(ω, ω_j) stays per sample, where derivatives reach the
    phase function's parameters. Point lights' p(ω, ω_j) varies along the ray: per sample.

    ``stochastic`` (``gather = "stochastic"``): stochastic trilinear filtering. With X the sample in
    texel units, per axis the texel floor(X) + 1 is taken with probability frac(X), else floor(X)
    (the grid is padded by a copy of its edge texels: ``packets``), so texel i is drawn with its
    trilinear weight at X and the expected lookup is the trilinear one, with one texel fetched
    instead of eight. All three draws come from u of the step's 2D sample (u, v): x takes the first
    frac(X_x) of [0, 1), y the first frac(X_y) of the part of [0, 1) the x draw left, z likewise of
    what x and y left (u is uniform on each such part, so the draws are independent; no division).
    The sample is shared with single scattering's emitter sample: the two terms are correlated,
    each is unbiased, so their sum is too. Otherwise the deterministic trilinear lookup.

    The view-baked source (``look_from``, stochastic lookups): for camera rays that all start at
    the sensor's origin O (or all run along one direction) and that no surface turns, the source
    toward the sensor S_t = max(0, Σ_k v_k(X_t)·Y_k(ω_t) + Σ_j p(ω_t, ω_j)·v_j(X_t)), with
    ω_t = (O - X_t)/|O - X_t| at the texel centre X_t, is computed once per view for every texel
    (differentiably: the derivative passes fetch it too); the march fetches the drawn texel's S_t
    (C values) instead of its moments. Its only error is ω_t for the sample's own ω, up to the
    angle a texel subtends at the sensor (none for an orthographic view); measured by
    ``benchmarks.grid_gather`` (``baked_rel_l2``) and test_grid_integrators."""

    def __init__(self, radiance, bbox, medium, channels, order, peaks=(), stochastic=True, bounded=True):
        from optical_models.solvers.grid import DirectionalLight
        self.channels, self.order, self.stochastic, self.medium = channels, order, stochastic, medium
        self.nsh = (order + 1) ** 2
        self.radiance, self.baked, self._bake = radiance, None, (None, None)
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
        # X = p·scale + offset in texel units of the padded packets (``packets``): texel i's centre at i + 1
        self.scale = [float(n / e) for n, e in zip(self.res, ext)]
        self.offset = [float(-l * n / e + 0.5) for l, n, e in zip(lo, self.res, ext)]
        to_world = mi.ScalarAffineTransform4f().translate(bbox.min).scale(bbox.extents())
        self.to_local = mi.AffineTransform4f(to_world.inverse())
        # bounded: every march sample in the medium lies in ``bbox`` (``grid_scene.bounded``); else
        # the lookup is masked off outside it
        self.bbox = None if bounded else mi.BoundingBox3f(mi.Point3f(bbox.min), mi.Point3f(bbox.max))

    def look_from(self, view):
        """Bake the source toward ``view`` (``camera_view``: ("origin", O) or ("direction", ω)) for the
        renders that follow, or use the moments per sample (``view`` None, or a trilinear lookup). A
        view's bake is kept until another view is asked for; it is differentiable in the moments."""
        if view is None or not self.stochastic:
            self.baked = None
            return
        if self._bake[0] != view:
            self._bake = (view, packets(self.bake(view)))
        self.baked = self._bake[1]

    def bake(self, view):
        """[z, y, x, C] tensor of each texel's source toward ``view`` (class docstring)."""
        from .march import Context
        with dr.resume_grad():   # (a derivative pass: the march's gradient reaches the moments through it)
            nx, ny, nz = self.res
            t = dr.arange(mi.UInt32, nx * ny * nz)
            cell = (t % nx, (t // nx) % ny, t // (nx * ny))
            x = mi.Point3f(*[(mi.Float(c) + 1 - o) / s for c, o, s in zip(cell, self.offset, self.scale)])
            kind, value = view
            w = dr.normalize(mi.Point3f(value) - x) if kind == "origin" else dr.zeros(mi.Vector3f, len(t)) + value
            v = [dr.gather(mi.Float, self.radiance.array, t * self.stored + k) for k in range(self.stored)]
            ctx = Context(None, None, dr.ADMode.Primal, 1)
            s = self.source(v, dr.sh_eval(w, self.order), self.peak_phases(ctx, self.medium, x, w, True))
            out = dr.zeros(mi.Float, len(t) * self.channels)
            for c, sc in enumerate(s):
                dr.scatter(out, sc, t * self.channels + c)
            return mi.TensorXf(out, (nz, ny, nx, self.channels))

    def peak_phases(self, ctx, medium, p, w, active, fixed=()):
        """{j: p(ω, ω_j)} toward each forward-peak light j at p for propagation direction w (``fixed``:
        the directional lights' values already evaluated once per segment)."""
        phases = dict(fixed)
        for j, wo in self.directional:
            if j not in phases:
                phases[j] = _terms.phase_value(ctx, medium, p, w, mi.Vector3f(wo), active)[0]
        for j, position in self.points:     # toward the light
            phases[j] = _terms.phase_value(ctx, medium, p, w, dr.normalize(mi.Point3f(position) - p), active)[0]
        return phases

    def source(self, v, y, phases):
        """max(0, Σ_k v_k·Y_k + Σ_j p_j·v_j) per channel, from the moments v and the basis y."""
        nc, nsh = self.channels, self.nsh
        s = []
        for c in range(nc):
            sc = v[c * nsh] * y[0]
            for k in range(1, nsh):
                sc = dr.fma(v[c * nsh + k], y[k], sc)
            for j, pv in phases.items():
                sc = dr.fma(pv, v[nc * nsh + j * nc + c], sc)
            s.append(dr.maximum(sc, 0))
        return s

    def spectrum(self, s):
        """Per-channel values as the march's Spectrum (one channel: grey)."""
        return s[0] if len(s) == 1 else mi.Spectrum(*[s[min(i, len(s) - 1)] for i in range(dr.size_v(mi.Spectrum))])

    def along(self, ctx, p, wi, medium, active):
        """This term along one segment of propagation direction ω = wi from p: its per-ray factors
        evaluated once (class docstring); returns the per-sample source term."""
        if self.baked is not None:
            return _Baked(self)
        w = dr.normalize(mi.Vector3f(dr.detach(wi)))
        fixed = {}
        if ctx.mode == dr.ADMode.Primal:
            fixed = {j: _terms.phase_value(ctx, medium, mi.Point3f(dr.detach(p)), w, mi.Vector3f(wo), active)[0]
                     for j, wo in self.directional}
        return _Along(self, dr.sh_eval(w, self.order), w, fixed)

    def __call__(self, ctx, p, wi, sigma_t, albedo, emission, medium, active):
        return self.along(ctx, p, wi, medium, active)(ctx, p, wi, sigma_t, albedo, emission, medium, active)

    def lookup(self, ctx, p, active, parts=None, stored=None):
        """The stored values at p: one texel drawn with its trilinear weight from ``parts``
        (``packets``; default the moments'), or the trilinear value of the moments; 0 outside the grid."""
        if self.bbox is not None:
            active = mi.Bool(active) & self.bbox.contains(p)
        if not self.stochastic:
            return self.texture.eval(self.to_local @ p, active)
        parts, stored = (self.packets, self.stored) if parts is None else (parts, stored)
        u = ctx.next_2d(active)[0]
        x = [dr.fma(p[a], self.scale[a], self.offset[a]) for a in range(3)]    # texel units
        lo = [dr.floor(c) for c in x]
        f = [c - l for c, l in zip(x, lo)]
        # axis by axis, texel floor(X) + 1 where u falls in the first frac(X) of what the previous
        # axes' draws left of [0, 1), [start, start + width): u is uniform there, whatever they drew
        up0 = u < f[0]
        start, width = dr.select(up0, 0.0, f[0]), dr.select(up0, f[0], 1 - f[0])
        w = width * f[1]
        split = start + w
        up1 = u < split
        up2 = u < dr.fma(dr.select(up1, w, width - w), f[2], dr.select(up1, start, split))
        nx, ny, _ = (n + 2 for n in self.res)               # the packets' grid: one texel of padding
        index = dr.fma(dr.fma(lo[2], ny, lo[1]), nx, lo[0])       # exact in float (< 2^24)
        index = mi.UInt32(index + dr.select(up0, 1.0, 0.0) + dr.select(up1, nx, 0.0) + dr.select(up2, nx * ny, 0.0))
        out = []
        for values, n in parts:
            packet = dr.gather(mi.ArrayXf, values, index, active, shape=(n, dr.width(index)))
            out += [packet[k] for k in range(min(n, stored - len(out)))]   # (not the padding)
        return out


def camera_view(sensor):
    """("origin", O) of a perspective sensor (every ray starts on a line through O), ("direction",
    ω toward the sensor) of an orthographic one, else None (a lens aperture, other sensors)."""
    kind = sensor.class_name()
    if kind not in ("PerspectiveCamera", "OrthographicCamera"):
        return None
    to_world = sensor.world_transform()
    if kind == "PerspectiveCamera":
        return "origin", tuple(float(c) for c in np.ravel(to_world.translation()))
    d = np.ravel(to_world @ mi.Vector3f(0, 0, 1)).astype(np.float64)
    return "direction", tuple(float(c) for c in -d / np.linalg.norm(d))


def packets(radiance):
    """The [z, y, x, C] tensor as per-texel packets for one-texel lookups: on the grid padded by one
    texel on every side (a copy of the nearest edge texel, so that a lookup needs no clamping), C
    padded (to a power of two up to 16, else to a multiple of 16) and split into power-of-two parts,
    each its own flat array [texels·n], which Dr.Jit fetches with packet loads (``dr.gather`` of n
    contiguous values). Returns [(values, n)]; differentiable in ``radiance``."""
    shape, c = [int(n) for n in radiance.shape[:3]], int(radiance.shape[3])
    cells = [np.clip(np.arange(n + 2) - 1, 0, n - 1) for n in shape]          # padded -> stored, per axis
    z, y, x = np.meshgrid(*cells, indexing="ij")
    source = ((z * shape[1] + y) * shape[2] + x).ravel()
    width = 1 << (c - 1).bit_length() if c <= 16 else -(-c // 16) * 16
    out, start = [], 0
    for bit in reversed(range(width.bit_length())):
        n = 1 << bit
        if width & n:
            k = np.arange(source.size * n)
            channel = start + k % n
            index = mi.UInt32((source[k // n] * c + np.minimum(channel, c - 1)).astype(np.uint32))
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
        v = g.lookup(ctx, p, active)
        phases = g.peak_phases(ctx, medium, p, self.w, active, self.fixed)
        return albedo * sigma_t * g.spectrum(g.source(v, self.y, phases))


class _Baked:
    """GridScatter with the source baked toward the view (``GridScatter.look_from``): one C-value lookup."""

    def __init__(self, grid):
        self.grid = grid

    def __call__(self, ctx, p, wi, sigma_t, albedo, emission, medium, active):
        g = self.grid
        return albedo * sigma_t * g.spectrum(g.lookup(ctx, p, active, g.baked, g.channels))   # (p: not differentiated)
