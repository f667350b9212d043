"""Source terms g of Max's ladder, for the ray-march core (``integrators.march``).

Each term is a callable ``g = term(ctx, p, wi, sigma_t, albedo, emission,
medium, active)`` returning a Spectrum (per RGB channel, or mono):

  ``emission``           E = C·tau (the particle model, §3/§4.2).
  ``SingleScatter``      E + S with S = a·tau·p(ω, ω')·L·T_light (eq12-eq14):
                         the light is one sample of ``scene.sample_emitter_direction``
                         per step (from the step's shared 2D sample,
                         ``Context.next_2d``; the scene's emitters: directional, point,
                         spot, area, constant, envmap, chosen with Mitsuba's
                         emitter-selection pdf, so L is radiance/pdf). For a
                         single delta light this is deterministic; for
                         constant/envmap/area lights or several emitters it is
                         Monte Carlo and ``spp`` matters. ``shadows=False``
                         drops T_light (eq12: light unattenuated); with shadows
                         T_light is the shadow feeler, the transmittance
                         toward the light marched by the same core with g = 0,
                         or looked up in a ``light_cache.LightCache``. S is
                         gathered only before the ray's one bounce
                         (``ctx.first``; volpath max_depth=2).
  ``add(*terms)``        the sum of terms (e.g. a grid solver's S(X, ω) + E), a ``Sum``:
                         along a ray segment, the sum of its terms along it.

Phase p is the medium's own phase function (``medium.phase_function()``,
Mitsuba's convention: mei.wi = -ray direction, wo = direction to the light).
"""
import drjit as dr
import mitsuba as mi


def emission(ctx, p, wi, sigma_t, albedo, emission, medium, active):
    """E = C·tau."""
    return emission * sigma_t


def add(*terms):
    """g = Σ terms (derivative hooks of the parts are combined)."""
    return Sum(terms)


class Sum:
    """The sum of source terms; along a segment (``march.Marcher.along``) the sum of the terms
    along it."""

    def __init__(self, terms):
        self.terms = list(terms)

    def along(self, ctx, p, wi, medium, active):
        return Sum([t.along(ctx, p, wi, medium, active) if hasattr(t, "along") else t for t in self.terms])

    def __call__(self, ctx, p, wi, sigma_t, albedo, emission_, medium, active):
        g, tangent = 0, None
        for term in self.terms:
            g = g + term(ctx, p, wi, sigma_t, albedo, emission_, medium, active)
            if ctx.tangent_g is not None:
                tangent = ctx.tangent_g if tangent is None else tangent + ctx.tangent_g
                ctx.tangent_g = None
        ctx.tangent_g = tangent
        return g


def phase_value(ctx, medium, p, wi, wo, active):
    """p(ω, ω') of the medium at p for light leaving toward wo (seen along -wi)."""
    mei = dr.zeros(mi.MediumInteraction3f, dr.width(p))
    mei.p, mei.wi = p, wi
    mei.sh_frame = mi.Frame3f(wi)
    mei.t = 0
    phase = medium.phase_function()
    value, _ = phase.eval_pdf(mi.PhaseFunctionContext(ctx.sampler), mei, wo, active)
    return value


class SingleScatter:
    """E + a·tau·p·L·T_light (eq14; T_light = 1 when ``shadow`` is None).

    shadow: a ``march.Marcher`` built with ``end="transmittance"`` (exact
    shadow feelers), or None. cache: an optional ``LightCache`` used for the
    lights it covers (its T_light is constant in gradients).
    """

    def __init__(self, shadow=None, cache=None):
        self.shadow, self.cache = shadow, cache

    def __call__(self, ctx, p, wi, sigma_t, albedo, emission_, medium, active):
        scene = ctx.scene
        p_det = dr.detach(p)
        it = dr.zeros(mi.Interaction3f, dr.width(p))
        it.p = p_det
        with dr.suspend_grad():
            ds, L = scene.sample_emitter_direction(it, ctx.next_2d(active), False, active)
        active = active & (ds.pdf > 0) & ctx.first   # no medium light after the ray's one bounce
        light = dr.select(active, albedo * sigma_t * phase_value(ctx, medium, p_det, wi, ds.d, active) * L, 0)
        g = emission_ * sigma_t
        if self.shadow is None and self.cache is None:
            return g + light
        T_light = self.transmittance(ctx, p_det, ds, light, active)
        return g + light * T_light

    def transmittance(self, ctx, p, ds, light, active):
        """Shadow feeler toward the sampled light (and its adjoint/tangent)."""
        T = dr.ones(mi.Spectrum, dr.width(p))
        exact = mi.Bool(active)
        if self.cache is not None:
            with dr.suspend_grad():
                T, covered = self.cache.eval(p, ds.emitter, active)
            exact &= ~covered
        if self.shadow is None or (self.cache is not None and self.cache.covers_all):
            return T
        maxt = shadow_maxt(ds)
        Te = feeler(ctx, self.shadow, p, ds.d, maxt, ctx.idx, light, exact)
        return dr.select(exact, Te, T)


def shadow_maxt(ds):
    """Length of a shadow feeler toward the emitter sample ds: short of the light by Mitsuba's
    relative ShadowEpsilon (as ``spawn_ray_to``; a tighter margin lets the ray hit the emitter's own
    shape, whose intersection is only that precise), unbounded toward infinite emitters."""
    return dr.select(dr.isinf(ds.dist), dr.inf, ds.dist * (1 - mi.math.ShadowEpsilon))


def feeler(ctx, shadow, p, d, maxt, idx, light, active):
    """T(p -> p + maxt·d) by the shadow marcher ``shadow`` from media ``idx``, for a term
    ``light·T``: in backward mode its adjoint ctx.delta_g·light goes to the media, in
    forward mode ctx.tangent_g becomes light·dT."""
    replay = ctx.sampler.clone() if ctx.mode != dr.ADMode.Primal else None
    with dr.suspend_grad():
        T, _ = shadow.march(dr.ADMode.Primal, ctx.sampler, p, d, maxt, idx, active)
        if ctx.mode == dr.ADMode.Backward:
            shadow.march(dr.ADMode.Backward, replay, p, d, maxt, idx, active,
                         delta_L=ctx.delta_g * dr.detach(light), state_in=T)
        elif ctx.mode == dr.ADMode.Forward:
            dT, _ = shadow.march(dr.ADMode.Forward, replay, p, d, maxt, idx, active, state_in=T)
            ctx.tangent_g = dr.detach(light) * dT
    return T
