"""The ray-march core shared by every rung of Max's ladder, primal and adjoint.

Along a ray leaving the eye (Max's eq14 parametrisation: s grows away from the
eye) the core integrates

    I = I0 · T(0, D) + ∫_0^D g(s) · T(0, s) ds,      T(a, b) = exp(-∫_a^b tau),

front to back, through every medium the ray crosses: the scene is traced,
null-BSDF boundaries switch the medium (``si.target_medium``), the sensor's
medium holds at the eye, and the segment inside each medium is clipped to its
bounding box (``media.segment``). Only a medium transition changes the medium.
Where the ray meets a surface, ``integrators.surfaces`` gives I0 (the
environment for an escaping ray, an emitter's radiance, with ``lit`` an opaque
surface's direct light from one emitter sample) and where the ray goes on
(straight through null lobes, along a sampled lobe for the ray's one bounce,
after which sources see ``Context.first`` false), as volpath max_depth=2 does.
Shadow feelers use the same core with g = 0 and I0 = 1 (0 at an opaque hit,
``eval_null_transmission`` at a null-flagged one).

Each segment is cut into steps [a, b] of length h = ``step_size`` (the first
one is u·h with u in (0, 1], random when ``jitter``). With tau0, g0 at a and
tau1, g1 at b, a step has transmittance T and adds h·(A·g0 + B·g1)·Tr to I,
where Tr is the transmittance from the eye to a:

  ``riemann`` (paper §4.1, right end): T = 1 - tau1·h, contribution g1·h.
              Global error O(h). When tau1·h > 1 the step is opaque: T is
              clamped to 0 and the contribution to (g1/tau1)·1 (the opacity
              alpha = min(1, tau·h)), so I is never negative or NaN.
  ``exact``   (§4.2): tau, g constant over the step (their value at the step's
              MIDPOINT, where this rule reads the medium) and integrated
              exactly: T = exp(-x), x = tau·h, B = (1 - T)/x; for g = C·tau
              this is the compositing I <- I + Tr·C·(1 - T). O(h²) for smooth
              fields (the midpoint rule in optical depth); never outside [0, 1].
  ``linear``  tau linear over the step, optical depth by the trapezoid
              x = (tau0 + tau1)·h/2 (exact for linear tau), and the source
              function S = g/tau linear in optical depth, integrated exactly:
              x·(S0·(φ1 - φ2) + S1·φ2), φ1 = (1 - e^-x)/x,
              φ2 = (1 - e^-x·(1 + x))/x² (the "linear short characteristic"
              formal solution). O(h²); exact for the particle model with
              constant C (I0 = C returns C for any tau).

``attenuate=False`` (the emission-only rung) sets x = 0: T = 1, I = I0 + ∫g.
The medium is evaluated once per step (``riemann``, ``linear``: the step end,
which ``linear`` caches as the next step's start; ``exact``: the midpoint). Early termination is Russian roulette, unbiased:
once max(Tr) < ``rr_threshold`` a step survives with probability
q = max(Tr)/rr_threshold and Tr is divided by q (0 disables it: march on).

Adjoint (path replay, as Mitsuba's prb*.py): the primal pass is detached;
the replay marches again with the same random numbers, carrying the radiance
still to come, L_rest = L - (what is in front). Each step's local surrogate
Tr·c(θ) + L_after·log T(θ), with L_after = L_rest - Tr·c, has the step's
exact contribution to dI/dθ; it is sent to the parameters with
``dr.backward_from(δL · surrogate)`` (or ``dr.forward_to`` in forward mode).
Memory does not grow with the number of steps (symbolic loops, no tape).
The riemann adjoint treats steps with 1 - tau·h < 1e-3 as opaque (zero
derivative through T) so that round-off in L_after is not amplified.
Gradients flow to the medium's parameters, not to emitters or geometry.

Probe (the primal march only): ``march(..., probe=...)`` reads the medium through
``probe.properties(p, active)`` (the same values as ``properties``, with what the probe keeps of the
lookup), carries the probe's own loop state beside (Tr, L) and hands it every step once the step's
contribution is added: the step length, the lookup at its sample point, Tr in front of the step and
L so far (``probe.step``); the ``linear`` rule also shows it the segment start (``probe.start``).
The march then returns the probe's final state too. ``optical_models.fitting.tf_jacobian`` is one:
the dense Jacobian of a transfer function's control values in the same pass as I.

Sources are callables ``g = source(ctx, p, wi, sigma_t, albedo, emission,
medium, active)`` (Spectrum; wi = -ray direction; ``medium`` is the medium
object, or a ``MediumPtr`` when the scene has several). A source with an
``along(ctx, p, wi, medium, active)`` method is asked once per segment,
before the step loop, for the term along that segment: what depends only on
the direction (a spherical-harmonic basis Y(wi)) is then evaluated once per
ray instead of once per step. Terms that need a 2D sample per step share one
(``Context.next_2d``). A source that runs
its own marches (shadow feelers) propagates through them itself: in
backward mode ``ctx.delta_g`` holds d(loss)/dg; in forward mode it stores
the tangent of g through them in ``ctx.tangent_g``.
"""
import drjit as dr
import mitsuba as mi

from optical_models.physics import series
from optical_models.physics.series import SMALL_X, horner

from . import media as _media
from . import surfaces as _surfaces

QUADRATURES = {"riemann": 1, "exact": 2, "linear": 2}   # rule -> global error order in h
MAX_CROSSINGS = 64                                       # surfaces one ray may cross


def phi1(x):
    """(1 - exp(-x)) / x, accurate and finite (with finite derivatives) for x >= 0."""
    return series.phi1(x, dr.select, dr.exp)


def phi2(x):
    """(1 - exp(-x)·(1 + x)) / x², accurate and finite for x >= 0 (phi2(0) = 1/2)."""
    xs = dr.select(x < SMALL_X, SMALL_X, x)
    terms = horner(x, [1 / 2, -1 / 3, 1 / 8, -1 / 30, 1 / 144, -1 / 840, 1 / 5760])
    return dr.select(x < SMALL_X, terms, (1 - dr.exp(-xs) * (1 + xs)) / (xs * xs))


def step_rule(quadrature, h, tau0, tau1, attenuate=True):
    """(T, log_T, A, B) of one step of length h: transmittance, its log (for
    the adjoint) and source weights, contribution = h·(A·g0 + B·g1)."""
    zero = dr.zeros(mi.Spectrum, dr.width(tau1))
    if not attenuate:
        one = zero + 1
        if quadrature == "linear":
            return one, zero, zero + 0.5, zero + 0.5
        return one, zero, zero, one
    if quadrature == "riemann":
        x = tau1 * h
        T = dr.maximum(1 - x, 0)
        B = dr.select(x > 1, dr.rcp(dr.maximum(x, 1)), 1)
        return T, dr.log(dr.maximum(1 - x, 1e-3)), zero, B
    if quadrature == "exact":
        x = tau1 * h
        return dr.exp(-x), -x, zero, phi1(x)
    # source function S = g/tau linear in optical depth u in [0, x]:
    # ∫ S(u)·e^-u du = x·(S0·(φ1 - φ2) + S1·φ2), and g_i = S_i·tau_i
    mean = (tau0 + tau1) * 0.5
    x = mean * h
    p1, p2 = phi1(x), phi2(x)
    # where tau vanishes at one end S is unknown there: S is taken constant
    # (= the other end's), and with tau = 0 at both ends g is trapezoidal
    pos0, pos1 = tau0 > 0, tau1 > 0
    A = dr.select(pos0, dr.select(pos1, mean * (p1 - p2) / dr.select(pos0, tau0, 1), 0.5 * p1),
                  dr.select(pos1, 0, 0.5))
    B = dr.select(pos1, dr.select(pos0, mean * p2 / dr.select(pos1, tau1, 1), 0.5 * p1),
                  dr.select(pos0, 0, 0.5))
    return dr.exp(-x), -x, A, B


class Context:
    """What a source term may use: the scene, the sampler, the AD mode, the
    lanes' medium index (``idx``, 1-based, for nested marches), ``first``
    (lanes before the ray's one bounce: in-scattered light counts there), the
    step's shared 2D sample (``next_2d``) and, in derivative modes, the adjoint
    (``delta_g``) / tangent (``tangent_g``)."""

    def __init__(self, scene, sampler, mode, idx, delta_g=None, first=True):
        self.scene, self.sampler, self.mode, self.idx = scene, sampler, mode, idx
        self.delta_g, self.tangent_g, self.first = delta_g, None, mi.Bool(first)
        self.sample_2d = None

    def next_2d(self, active):
        """The step's 2D sample, drawn by the first term that asks and shared with the others
        (single scattering's emitter sample, the grid gather's texel): each term is unbiased
        alone, so their sum is, correlated or not."""
        if self.sample_2d is None:
            self.sample_2d = self.sampler.next_2d(active)
        return self.sample_2d


class Marcher:
    """Ray marcher for one scene and one rung (``source``, ``attenuate``).

    end: ``"emitters"`` (camera rays: I0 from the emitters) or
    ``"transmittance"`` (shadow feelers: I0 = 1, 0 behind opaque surfaces).
    lit: a ``surfaces.SurfaceLight`` (camera rays: opaque surfaces lit by one
    emitter sample, the specular chain followed), or None (surfaces black).
    """

    def __init__(self, scene, source=None, attenuate=True, quadrature="exact", step_size=None,
                 jitter=False, rr_threshold=1e-3, end="emitters", lit=None):
        if quadrature not in QUADRATURES:
            raise ValueError("quadrature %r: must be one of %s" % (quadrature, ", ".join(QUADRATURES)))
        self.scene, self.source, self.attenuate = scene, source, attenuate
        self.quadrature, self.jitter, self.rr_threshold, self.end = quadrature, jitter, rr_threshold, end
        self.lit = lit if end == "emitters" else None
        # only plain null boundaries (e.g. a medium's bbox shape): no surface is lit or followed,
        # the lit term is zero, and skipping its trace (a shadow march per stretch) halves the
        # trace; its random numbers are still drawn (masked off, as the term draws them there)
        self.draws_only = self.lit is not None and _surfaces.only_pure_null(scene)
        self.media = _media.scene_media(scene)
        self.lanes = _media.MediumLanes(self.media)
        self.steps = [step_size or default_step(scene, m) for m in self.media]
        sensor_medium = scene.sensors()[0].get_medium() if scene.sensors() else None
        self.sensor_index = self.index_of(sensor_medium)
        bb = scene.bbox()
        self.scene_extent = float(dr.norm(bb.extents())) if bb.valid() else 1.0

    # ---------------------------------------------------------------- media
    def index_of(self, medium):
        """Scalar index (1-based, 0 = vacuum) of a scalar medium object."""
        return self.lanes.index_of(medium)

    def lane_index(self, ptr):
        return self.lanes.index(ptr)

    def locate(self, p, d, active=True):
        """Index of the medium each point p is in, from the first surface the
        ray (p, d) meets: the medium on its near side (vacuum if none)."""
        si = self.scene.ray_intersect(mi.Ray3f(p, d), active)
        return dr.select(si.is_valid(), self.lane_index(si.target_medium(-d)), 0)

    def medium_arg(self, idx):
        return self.lanes.ptr(idx)

    def per_medium(self, values, idx):
        if not values:
            return mi.Float(0)
        if len(values) == 1:
            return mi.Float(values[0])
        r = mi.Float(values[0])
        for k, v in enumerate(values[1:]):
            r = dr.select(idx == k + 2, v, r)
        return r

    def properties(self, idx, p, active):
        """(sigma_t, albedo, emission) of each lane's medium at p."""
        return self.lanes.properties(idx, p, active)

    def lookup(self, probe, idx, p, active):
        """(sigma_t, albedo, emission, what the probe keeps of the lookup: None without one)."""
        if probe is None:
            return tuple(self.properties(idx, p, active)) + (None,)
        return probe.properties(p, mi.Bool(active) & (idx > 0))

    def segment(self, idx, o, d, mint, maxt, active):
        """Clip [mint, maxt] to the bbox of each lane's medium: (valid, t0, t1)."""
        ray = mi.Ray3f(o, d)
        valid, t0, t1 = mi.Bool(False), mi.Float(0), mi.Float(0)
        for k, m in enumerate(self.media):
            v, a, b = _media.segment(m, ray, mint, maxt, active & (idx == k + 1))
            valid, t0, t1 = dr.select(v, True, valid), dr.select(v, a, t0), dr.select(v, b, t1)
        # an unbounded (homogeneous) medium with nothing behind: stop past the scene
        t1 = dr.minimum(t1, 2 * self.scene_extent + dr.norm(o - self.scene.bbox().center()))
        return valid, t0, t1

    def along(self, ctx, idx, p, wi, active):
        """The source for one segment from p along -wi: a source with an ``along(ctx, p, wi,
        medium, active)`` method evaluates there, once, what depends only on the ray direction
        (e.g. the grid gather's spherical-harmonic basis) and returns the per-step term."""
        if self.source is None or not hasattr(self.source, "along"):
            return self.source
        return self.source.along(ctx, p, wi, self.medium_arg(idx), active)

    def g(self, source, ctx, idx, p, wi, sigma_t, albedo, emission, active):
        if source is None:
            return dr.zeros(mi.Spectrum, dr.width(p))
        return source(ctx, p, wi, sigma_t, albedo, emission, self.medium_arg(idx), active)

    # ---------------------------------------------------------------- march
    def march(self, mode, sampler, o, d, maxt, idx, active, delta_L=None, state_in=None, probe=None):
        """March rays (o, d) over [0, maxt] starting in media ``idx``.

        Primal: returns (I, valid). Backward: propagates ``delta_L`` (adjoint
        of I) to the parameters, returns (0, valid). Forward: returns (dI, valid).
        ``state_in`` is the primal I, needed by both derivative modes.
        ``probe`` (primal only, see the module docstring): returns (I, valid, probe state).
        """
        primal = mode == dr.ADMode.Primal
        n = dr.width(o)
        o, d = mi.Point3f(o), dr.detach(mi.Vector3f(d))
        depth = mi.UInt32(0)      # bounces so far (volpath's depth; a rung has one)
        pdf, p_bounce = mi.Float(0), mi.Point3f(o)   # the bounce's BSDF pdf (0: delta) and vertex
        maxt, idx, active = mi.Float(maxt), mi.UInt32(idx), mi.Bool(active)
        dL_in = mi.Spectrum(0) if delta_L is None else mi.Spectrum(delta_L)
        # opaque (evaluated) start values: loop state that starts as a literal
        # constant confuses dr.while_loop's constant detection
        Tr = dr.opaque(mi.Spectrum, 1, n)
        L = dr.opaque(mi.Spectrum, 0, n) if primal else mi.Spectrum(state_in)
        dL = dr.opaque(mi.Spectrum, 0, n)
        valid, crossings, tmin = mi.Bool(False), mi.UInt32(0), mi.Float(0)
        acc = probe.initial(n) if probe is not None else ()
        scene = self.scene

        def outer_cond(o, d, tmin, maxt, idx, depth, pdf, p_bounce, Tr, L, dL, acc, active, valid, crossings, sampler):
            return active

        def outer_body(o, d, tmin, maxt, idx, depth, pdf, p_bounce, Tr, L, dL, acc, active, valid, crossings, sampler):
            ray = mi.Ray3f(o, d)
            ray.maxt = maxt       # (Ray3f's third positional argument is the time, not maxt)
            si = scene.ray_intersect(ray, active)
            hit = active & si.is_valid()
            t_end = dr.select(hit, si.t, maxt)
            valid |= hit
            if self.media:
                seg, t0, t1 = self.segment(idx, o, d, tmin, t_end, active & (idx > 0))
                valid |= seg
                Tr, L, dL, acc, sampler = self.march_segment(mode, sampler, o, d, idx, t0, t1, seg,
                                                             Tr, L, dL, dL_in, depth == 0, acc, probe)
            # end of this stretch: a surface (I0 and where the ray goes on, see
            # integrators.surfaces), or the end of the ray
            bsdf = si.bsdf(ray)
            if self.end == "emitters":
                I0 = _surfaces.emission(scene, si, depth, pdf, p_bounce, active)
                if self.draws_only:
                    _surfaces.unlit_draws(sampler)
                elif self.lit is not None:
                    ctx = Context(scene, sampler, mode, idx, delta_g=dL_in * Tr)
                    I0 += self.lit(ctx, si, bsdf, hit & (depth == 0))
                    if ctx.tangent_g is not None:
                        dL += Tr * ctx.tangent_g
            else:
                I0 = dr.select(active & ~hit, 1.0, 0.0)
            L = (L + Tr * I0) if primal else (L - Tr * I0)
            bounced = depth
            passes, d_next, weight, depth, pdf_next = _surfaces.next_direction(
                sampler, si, bsdf, d, depth, hit, self.lit is not None and not self.draws_only)
            bounced = passes & (depth != bounced)
            pdf = dr.select(bounced, pdf_next, pdf)
            p_bounce = dr.select(bounced, si.p, p_bounce)
            passes &= crossings < MAX_CROSSINGS
            Tr = dr.select(passes, Tr * weight, Tr)
            # only a medium transition changes the medium (as in volpath: a shape without media
            # inside a medium leaves the ray in it)
            idx = dr.select(passes & si.is_medium_transition(), self.lane_index(si.target_medium(d_next)), idx)
            # the next stretch starts at the exact crossing point (t = tmin < 0
            # before the offset origin that ray tracing needs), so no length is lost
            o_next = si.spawn_ray(d_next).o
            turned = dr.any(d_next != d)
            tmin = dr.select(passes, -dr.dot(o_next - si.p, d_next), tmin)
            o = dr.select(passes, o_next, o)
            maxt = dr.select(passes, dr.select(turned, dr.inf, maxt - si.t), maxt)
            d = dr.select(passes, d_next, d)
            crossings += 1
            active = passes & dr.any(Tr > 0)
            return o, d, tmin, maxt, idx, depth, pdf, p_bounce, Tr, L, dL, acc, active, valid, crossings, sampler

        state = dr.while_loop((o, d, tmin, maxt, idx, depth, pdf, p_bounce, Tr, L, dL, acc, active, valid, crossings,
                               sampler), outer_cond, outer_body, label="dvr march (%s)" % mode.name)
        Tr, L, dL, acc, valid = state[8], state[9], state[10], state[11], state[13]
        if probe is not None:
            return L, valid, acc
        if primal:
            return L, valid
        return (dL if mode == dr.ADMode.Forward else dr.zeros(mi.Spectrum, n)), valid

    def march_segment(self, mode, sampler, o, d, idx, t0, t1, active, Tr, L, dL, dL_in, first=True, acc=(),
                      probe=None):
        """March one medium segment [t0, t1] (per lane); returns (Tr, L, dL, acc, sampler).
        first: lanes before the ray's bounce (``Context.first``); acc: the probe's state."""
        primal = mode == dr.ADMode.Primal
        linear = self.quadrature == "linear"
        h = self.per_medium(self.steps, idx)
        u = (1 - sampler.next_1d(active)) if self.jitter else mi.Float(1)
        wi = -d
        ctx = Context(self.scene, sampler, dr.ADMode.Primal, idx, first=first)
        p0 = mi.Point3f(o + t0 * d)
        source = self.along(Context(self.scene, sampler, mode, idx, first=first), idx, p0, wi, active)
        tau0 = dr.zeros(mi.Spectrum, dr.width(o))
        g0 = dr.zeros(mi.Spectrum, dr.width(o))
        if linear:   # value at the segment start, cached as the first step's start
            st, al, em, sample = self.lookup(probe, idx, p0, active)
            tau0 = st if self.attenuate else tau0
            g0 = self.g(source, ctx, idx, p0, wi, st, al, em, active)
            if probe is not None:
                acc = probe.start(acc, sample, active)
        t = mi.Float(t0)
        hcur = dr.opaque(mi.Float, 0, dr.width(o)) + u * h   # not a literal: the body changes it

        def body(t, hcur, Tr, L, dL, tau0, g0, acc, active, sampler):
            b = dr.minimum(t + hcur, t1)
            hs = b - t
            p1 = mi.Point3f(o + self.sample_t(t, b) * d)
            if primal:
                st, al, em, sample = self.lookup(probe, idx, p1, active)
                tau1 = st if self.attenuate else dr.zeros(mi.Spectrum, dr.width(st))
                g1 = self.g(source, Context(self.scene, sampler, mode, idx, first=first), idx, p1, wi, st, al, em,
                            active)
                T, _, A, B = step_rule(self.quadrature, hs, tau0, tau1, self.attenuate)
                c = hs * (A * g0 + B * g1)
                L = L + dr.select(active, Tr * c, 0)
                if probe is not None:
                    acc = probe.step(acc, hs, sample, Tr, L, active)
            else:
                T, c, tau1, g1, dL = self.replay_step(mode, sampler, source, o, d, idx, t, b, hs, tau0, g0,
                                                      Tr, L, dL, dL_in, active, first)
                L = L - dr.select(active, Tr * c, 0)
            Tr = dr.select(active, Tr * T, Tr)
            if self.rr_threshold > 0:
                m = dr.max(Tr)
                roulette = active & (m < self.rr_threshold)
                q = m / self.rr_threshold
                survive = sampler.next_1d(active) < q
                Tr = dr.select(roulette, dr.select(survive, Tr / dr.maximum(q, 1e-30), 0), Tr)
            t, hcur = b, mi.Float(h)
            active = active & (t < t1) & dr.any(Tr > 0)
            return t, hcur, Tr, L, dL, tau1, g1, acc, active, sampler

        if linear:   # carry the step end's values as the next step's start
            loop_body, state = body, (t, hcur, Tr, L, dL, tau0, g0, acc, mi.Bool(active), sampler)
        else:
            def loop_body(t, hcur, Tr, L, dL, acc, active, sampler):
                t, hcur, Tr, L, dL, _, _, acc, active, sampler = body(t, hcur, Tr, L, dL, tau0, g0, acc, active,
                                                                      sampler)
                return t, hcur, Tr, L, dL, acc, active, sampler
            state = (t, hcur, Tr, L, dL, acc, mi.Bool(active), sampler)
        state = dr.while_loop(state, lambda *s: s[-2], loop_body, label="dvr step (%s)" % mode.name)
        Tr, L, dL, acc, sampler = state[2], state[3], state[4], state[-3], state[-1]
        return Tr, L, dL, acc, sampler

    def sample_t(self, a, b):
        """Where a step [a, b] reads the medium: the midpoint for ``exact``, else the end."""
        return 0.5 * (a + b) if self.quadrature == "exact" else b

    def replay_step(self, mode, sampler, source, o, d, idx, a, b, hs, tau0_det, g0_det, Tr, L_rest, dL,
                    dL_in, active, first=True):
        """One step of the replay (``source``: the segment's, ``along``): send its contribution
        to dI/dθ, return the detached (T, c, tau1, g1) to continue the march exactly as the primal did."""
        linear = self.quadrature == "linear"
        wi = -d
        backward = mode == dr.ADMode.Backward
        p0, p1 = mi.Point3f(o + a * d), mi.Point3f(o + self.sample_t(a, b) * d)
        with dr.resume_grad():
            st1, al1, em1 = self.properties(idx, p1, active)
            tau1 = st1 if self.attenuate else dr.zeros(mi.Spectrum, dr.width(st1))
            start = None
            if linear:   # re-evaluate the start attached (the primal cached it detached)
                st0, al0, em0 = self.properties(idx, p0, active)
                tau0 = st0 if self.attenuate else dr.zeros(mi.Spectrum, dr.width(st0))
                start = (st0, al0, em0)
            else:
                tau0 = tau0_det
            T, log_T, A, B = step_rule(self.quadrature, hs, tau0, tau1, self.attenuate)
            Ad, Bd = dr.detach(A), dr.detach(B)
            adj = dr.select(active, dL_in * Tr * hs, 0)
            ctx1 = Context(self.scene, sampler, mode, idx, delta_g=adj * Bd, first=first)
            g1 = self.g(source, ctx1, idx, p1, wi, st1, al1, em1, active)
            g0, ctx0 = g0_det, None
            if linear:
                ctx0 = Context(self.scene, sampler.clone(), mode, idx, delta_g=adj * Ad, first=first)
                g0 = self.g(source, ctx0, idx, p0, wi, *start, active)
            c = hs * (A * g0 + B * g1)
            L_after = dr.detach(L_rest - Tr * dr.detach(c))
            surrogate = dr.select(active, Tr * c + L_after * log_T, 0)
            if backward:
                # AllowNoGrad: a step (e.g. a shadow feeler) may depend on no differentiated parameter
                dr.backward_from(dL_in * surrogate, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
            else:
                dL = dL + dr.forward_to(surrogate, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
                for ctx, w in ((ctx1, Bd), (ctx0, Ad)):
                    if ctx is not None and ctx.tangent_g is not None:
                        dL = dL + dr.select(active, Tr * hs * w * ctx.tangent_g, 0)
        return (dr.detach(T), dr.detach(c), dr.detach(tau1), dr.detach(g1), dL)


TAU_STEP = 0.1     # default_step: the most optical depth a default step through a homogeneous medium spans


def default_step(scene, medium):
    """Half the smallest voxel; for homogeneous media 1/64 of the smallest bbox edge, and no more than
    TAU_STEP optical depths of its largest extinction. The step's source is read at its midpoint, so
    S_1's light transmittance, which falls by e^-tau across a step, is what a long step gets wrong
    (measured, ``dvr_single_scatter`` E + S_1 against ``dvr_multiple_mc`` max_depth 2 on the
    isotropic cube of ``benchmarks.grid_solvers``: 0.974 / 0.998 of Monte Carlo's at tau·h 0.25 / 0.1 with
    sigma_t 8, 0.249 at tau·h 2 with sigma_t 64, where 1/64 of the edge alone gave those steps)."""
    vs = _media.voxel_size(scene, medium)
    if vs is not None:
        return 0.5 * vs
    bbox = _media.medium_bbox(scene, medium)
    with dr.suspend_grad():
        sigma_t = _media.optical_properties(medium, mi.Point3f(bbox.center()))[0]
        sigma_max = float(dr.max(dr.detach(sigma_t), axis=None)[0]) if dr.width(sigma_t) else 0.0
    h = float(min(bbox.extents())) / 64.0
    return min(h, TAU_STEP / sigma_max) if sigma_max > 0 else h
