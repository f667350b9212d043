"""The deterministic rungs of Max's ladder as Mitsuba integrators.

Each is the ray-march core (``integrators.march``) with one source term
(``integrators.terms``), I = I0·T(0,D) + ∫ g(s)·T(0,s) ds:

  ``dvr_absorption``           g = 0                          (§2, I = I0·T)
  ``dvr_emission``             g = C·tau, no attenuation      (§3, I = I0 + ∫g)
  ``dvr_emission_absorption``  g = C·tau                      (§4)
  ``dvr_single_scatter``       g = C·tau + a·tau·p·L·T_light  (§5-6, eq12-eq14)

and I0 from the surfaces where the ray ends (``integrators.surfaces``). The
parameters are in each class's table. All are RBIntegrators: mi.render
differentiates them (path replay, constant memory), forward and backward.
Mitsuba's homogeneous/heterogeneous media work everywhere (C = 0). Spectral
variants are refused (the media adapter reads RGB/mono coefficients).
"""

import drjit as dr
import mitsuba as mi

from optical_models.errors import InputError
from . import march as _march
from . import media as _media
from . import surfaces as _surfaces
from . import terms as _terms
from .light_cache import LightCache
from .params import read_bool, read_choice, read_number, register_integrator

SHADOW_MODES = ("exact", "cache")
MAX_STEPS = 1_000_000              # default bound on march steps per ray and medium
MAX_CACHE_RESOLUTION = 256         # light cache: 256³ nodes = 201 MB per light (RGB float32)


def _grad_enabled(params):
    values = [params[k] for k in params.keys()] if hasattr(params, "keys") else list(params)
    return [v for v in values if dr.is_array_v(v) and dr.grad_enabled(v)]


COMMON_ROWS = """\
     * - step_size
       - |float|
       - March step in scene units, > 0 (Default: half the smallest voxel; for a homogeneous medium 1/64
         of the smallest bbox edge, at most 0.1 optical depths)
     * - quadrature
       - |string|
       - Step rule: ``riemann``, ``exact`` or ``linear`` (Default: ``exact``)
     * - jitter
       - |bool|
       - Random start offset per segment (Default: false)
     * - rr_threshold
       - |float|
       - Russian roulette once the transmittance falls below it, in [0, 1); 0 marches on (Default: 0.001)
     * - max_steps
       - |int|
       - Bound on the steps per ray through one medium (its bbox diagonal / step_size): a finer
         step is refused (Default: 1000000)
     * - surfaces
       - |string|
       - ``lit``: opaque surfaces show their emission plus one emitter sample of direct light, and
         the specular chain is followed (volpath max_depth=2); ``black``: only their emission
         (volpath max_depth=1) (Default: ``lit``)
     * - max_depth
       - |int|
       - Read by Mitsuba's base class (>= -1) and not used: a rung has one scattering vertex
     * - rr_depth
       - |int|
       - Read by Mitsuba's base class (> 0) and not used
"""


def plugin_doc(title, rows, prose):
    """A plugin docstring in Mitsuba's form: title, ``.. pluginparameters::`` (own rows, then the
    rows every rung shares), prose (the equation, what it estimates, where it fails)."""
    return "%s\n\n.. pluginparameters::\n\n%s%s\n%s" % (title, rows, COMMON_ROWS, prose)


class DVRIntegrator(mi.ad.integrators.common.RBIntegrator):
    __doc__ = plugin_doc("Shared parameters and the glue between mi.render and the march core (a base class)",
                         "", "")

    name = "dvr"
    attenuate = True

    def __init__(self, props):
        n = self.name
        read_number(props, n, "max_depth", 6, int, lo=-1)
        read_number(props, n, "rr_depth", 5, int, lo=0, open_lo=True)
        super().__init__(props)
        if mi.is_spectral:
            raise InputError("integrator %s: variant %s: spectral variants are not supported; "
                             "use an *_rgb or *_mono variant" % (n, mi.variant()))
        self.step_size = None
        if "step_size" in props:
            self.step_size = read_number(props, n, "step_size", None, lo=0, open_lo=True,
                                         hint=" (omit it for the default, half the smallest voxel)")
        self.quadrature = read_choice(props, n, "quadrature", "exact", tuple(_march.QUADRATURES))
        self.jitter = read_bool(props, n, "jitter", False)
        self.rr_threshold = read_number(props, n, "rr_threshold", 1e-3, lo=0, hi=0.999)
        self.max_steps = int(read_number(props, n, "max_steps", MAX_STEPS, int, lo=1))
        self.surfaces = read_choice(props, n, "surfaces", "lit", _surfaces.SURFACES)
        self._cache = (None, None)

    def marcher_args(self):
        return dict(quadrature=self.quadrature, step_size=self.step_size, jitter=self.jitter,
                    rr_threshold=self.rr_threshold)

    def source(self, scene):
        return None

    def shadow_marcher(self, scene):
        """The transmittance marcher of this rung's shadow feelers (surfaces and medium light)."""
        return _march.Marcher(scene, end="transmittance", attenuate=self.attenuate, **self.marcher_args())

    def check_steps(self, scene):
        """Refuse a step_size that would need more than ``max_steps`` steps through a medium
        (before any march is built: a grid solve's source marches shadow feelers too)."""
        for medium in _media.scene_media(scene):
            h = self.step_size or _march.default_step(scene, medium)
            diagonal = float(dr.norm(_media.medium_bbox(scene, medium).extents()))
            if diagonal / h > self.max_steps:
                raise InputError("integrator %s: field 'step_size': %g needs %.3g steps across a medium's "
                                 "%.3g-unit bbox, above max_steps=%d (raise max_steps to allow it)"
                                 % (self.name, h, diagonal / h, diagonal, self.max_steps))

    def marcher(self, scene):
        if self._cache[0] is not scene:
            self.check_steps(scene)
            lit = None
            if self.surfaces == "lit":
                lit = _surfaces.SurfaceLight(self.shadow_marcher(scene))
            m = _march.Marcher(scene, source=self.source(scene), attenuate=self.attenuate, lit=lit,
                               **self.marcher_args())
            self._cache = (scene, m)
        return self._cache[1]
    def sample(self, mode, scene, sampler, ray, δL, state_in, active, **kwargs):
        m = self.marcher(scene)
        L, valid = m.march(mode, sampler, ray.o, ray.d, ray.maxt, m.sensor_index, active,
                           delta_L=δL, state_in=state_in)
        return L, valid, [], (L if mode == dr.ADMode.Primal else state_in)

    def forward_tangents(self, scene):
        """Called before the tangents are propagated; may return a callable run after (to hand
        tangents of derived quantities to the march)."""
        return None

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        # Tangents must reach the medium's lookups (e.g. the dvr medium's fused
        # texture, derived from the parameters) before the symbolic march loop.
        after = self.forward_tangents(scene)
        dr.enqueue(dr.ADMode.Forward, _grad_enabled(params))
        dr.traverse(dr.ADMode.Forward, dr.ADFlag.ClearEdges)
        if after is not None:
            after()
        return super().render_forward(scene, params, sensor, seed, spp)

    def to_string(self):
        return "%s[quadrature=%s, step_size=%s, jitter=%s, rr_threshold=%g]" % (
            self.name, self.quadrature, self.step_size or "auto", self.jitter, self.rr_threshold)


SURFACE_PROSE = """\
I0 is what the ray meets at its end (``integrators.surfaces``): the environment, an area emitter's
radiance, and with ``surfaces=lit`` an opaque surface's direct light from one emitter sample of any
Mitsuba emitter type, shadowed by the media through the core's transmittance; null boundaries are
crossed, smooth dielectric/conductor/thin-dielectric boundaries are followed by sampling the BSDF
(the ray's one bounce, after which only emission is gathered). In expectation this is volpath with
max_depth=2 (``black``: max_depth=1) on the same scene with the medium's albedo set to 0 for the
rungs without scattering.

**Where it fails.** The march error is the quadrature's (O(h) riemann, O(h²) exact/linear); a
medium field finer than ``step_size`` is missed. Light scattered more than once (in the medium or
between surfaces) is absent: the rungs are dark where multiple scattering dominates (use
``dvr_multiple_mc`` or a grid solver). Surfaces lit by area, environment or several lights, and
specular chains, are Monte Carlo estimates (one sample each): ``spp`` matters there. A step finer
than the scene allows (``max_steps``) and bad values are refused at construction in one line.
"""


class Absorption(DVRIntegrator):
    __doc__ = plugin_doc("Absorption only (``dvr_absorption``)", "", """\
Max §2: I = I0·T(0, D), T = exp(-∫ tau ds) (eq3), g = 0.
""" + SURFACE_PROSE)
    name = "dvr_absorption"


class Emission(DVRIntegrator):
    __doc__ = plugin_doc("Emission only (``dvr_emission``)", "", """\
Max §3: I = I0 + ∫ g ds with g = C·tau (the particle model's glow), no attenuation: surfaces and
shadow feelers are not attenuated either (only opaque surfaces block).
""" + SURFACE_PROSE)
    name = "dvr_emission"
    attenuate = False

    def source(self, scene):
        return _terms.emission


class EmissionAbsorption(DVRIntegrator):
    __doc__ = plugin_doc("Emission and absorption (``dvr_emission_absorption``)", "", """\
Max §4: I = I0·T(0, D) + ∫ C·tau·T(0, s) ds (eq5-eq7, the particle model).
""" + SURFACE_PROSE)
    name = "dvr_emission_absorption"

    def source(self, scene):
        return _terms.emission


SINGLE_SCATTER_ROWS = """\
     * - shadows
       - |bool|
       - Attenuate the light by shadow feelers (Default: true)
     * - shadow_mode
       - |string|
       - ``exact``: one shadow feeler per step; ``cache``: a cached T_light grid for directional and
         point lights, exact feelers for the others (Default: ``exact``)
     * - cache_resolution
       - |int|
       - Light-cache nodes per axis, 0 (the media's own grid, at most 128) or 2..256: 256³ nodes
         take 201 MB per light (Default: 0)
"""

SINGLE_SCATTER_PROSE = """\
Max §5-6, eq12-eq14: g = C·tau + a·tau·p(ω, ω')·L·T_light, where L/pdf is one sample of
``scene.sample_emitter_direction`` per step (directional, point, spot, area, constant, envmap;
shadowed by the media and blocked by opaque surfaces), p the medium's phase function and T_light
the shadow feeler marched by the same core (or the light cache). With shadows it estimates volpath
max_depth=2: the single-scattered light plus lit surfaces.
""" + SURFACE_PROSE + """\
With ``shadows=false`` the light reaches every point unattenuated (eq12), which is not volpath.
"""


class SingleScatter(DVRIntegrator):
    __doc__ = plugin_doc("Single scattering with shadows (``dvr_single_scatter``)", SINGLE_SCATTER_ROWS,
                         SINGLE_SCATTER_PROSE)
    name = "dvr_single_scatter"

    def __init__(self, props):
        super().__init__(props)
        n = self.name
        self.shadows = read_bool(props, n, "shadows", True)
        self.shadow_mode = read_choice(props, n, "shadow_mode", "exact", SHADOW_MODES)
        budget = " (0: auto; the budget: %d³ nodes take %d MB per light)" % (
            MAX_CACHE_RESOLUTION, MAX_CACHE_RESOLUTION ** 3 * 12 // 10 ** 6)
        self.cache_resolution = int(read_number(props, n, "cache_resolution", 0, int, lo=0,
                                                hi=MAX_CACHE_RESOLUTION, hint=budget))
        if self.cache_resolution == 1:
            raise InputError("integrator %s: field 'cache_resolution': 1 must be 0 or 2..%d%s"
                             % (n, MAX_CACHE_RESOLUTION, budget))
        self.light_cache = None

    def source(self, scene):
        if not self.shadows:
            return _terms.SingleScatter()
        shadow = self.shadow_marcher(scene)
        cache = None
        if self.shadow_mode == "cache":
            cache = self.light_cache = LightCache(scene, shadow, self.cache_resolution)
        return _terms.SingleScatter(shadow=shadow, cache=cache)

    def to_string(self):
        return "%s, shadows=%s, shadow_mode=%s]" % (super().to_string()[:-1], self.shadows, self.shadow_mode)


INTEGRATORS = (Absorption, Emission, EmissionAbsorption, SingleScatter)


def register():
    for cls in INTEGRATORS:
        register_integrator(cls.name, cls)
