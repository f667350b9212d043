"""dvr_multiple_mc: a volumetric path tracer, unbiased Monte Carlo of Max's eq15 in scenes with surfaces.

    I(X, w) = I0 · T(0, D) + ∫_0^D [ E(s) + a·tau ∫_4pi p(w, w') I(s, w') dw' ] T(0, s) ds,
    E = C·tau (the particle model's emission),  T(a, b) = exp(-∫_a^b tau),

with I0 the radiance leaving the surface at D (its emission plus the light its BSDF
reflects or transmits: the rendering equation), as Mitsuba's volpath/volpathmis.
"""
import drjit as dr
import mitsuba as mi
from mitsuba.ad.integrators.common import RBIntegrator, mis_weight

from .media import parameter_state, scene_media
from .mc_nee import emitter_samples, shadow_rays
from .mc_pilot import channel_weights, chromatic, pilot_colour
from .majorant import dda_clip
from .mc_tracking import Media, exact_distance, free_flight, medium_interaction, transmittance
from .params import read_number, register_integrator
from .surfaces import crossable, emitters_in_media, null_boundaries, null_lobe, sealed_media

NAME = "dvr_multiple_mc"
UNBOUNDED = 0xffffffff


class MultipleMCIntegrator(RBIntegrator):
    r"""Volumetric path tracer with null-collision tracking (``dvr_multiple_mc``)

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path, in vertices (medium scatterings and surface bounces both count, as
         volpath): 1 is the emitters and surfaces' emission seen through the media, 2 adds
         direct lighting (single scattering with shadows); -1 is unbounded (Default: -1)
     * - rr_depth
       - |int|
       - Depth from which Russian roulette may end a path (Default: 5)
     * - hide_emitters
       - |bool|
       - Hide emitters seen directly from the sensor (Default: false)
     * - majorant_resolution
       - |int|
       - Majorant cells along the longest axis of each grid medium (Default: chosen per
         medium among 1, 2, 4, ..., 64 by the expected work of a walk: cell steps plus
         tentative collisions, ``majorant.walk_cost``)
     * - majorant_margin
       - |float|
       - Relative slack on every majorant cell: keeps null collisions possible where the
         majorant is tight, which extinction gradients need (Default: 0.05)
     * - nee_samples
       - |int|
       - Emitter samples at the path's first real vertex, stratified (one random shift of
         the points (k/n, k·0.618 mod 1)) and averaged, with MIS weights for n samples;
         0: 2 where every medium boundary is a pure null surface, else 1. At surface
         vertices each is resampled from 2 emitter candidates (``integrators.mc_nee``),
         and a first surface vertex draws 2n where no medium scatters (Default: 0)

    Estimates I(X, w) of eq15 in any Mitsuba scene volpath renders: every BSDF through
    ``mi.BSDF`` (textured, plastic, rough, two-sided, null, smooth and rough dielectric
    boundaries with media on both sides: the medium changes where a surface is a medium
    transition), every emitter (area, point, spot, directional, constant, envmap, also
    inside media), nested media, and the ``dvr`` medium's emission g = C·tau. Per vertex:

    * **free flight** by delta tracking against a majorant grid mu >= max_channel tau,
      walked by 3D-DDA (sparse media cost what their occupied cells cost; the resolution
      that makes a walk cheapest, one cell where the bound is as tight without cells); RGB extinction
      by history-aware spectral tracking (one grey majorant, raised above the largest channel by
      the cell's spread between channels so that no null collision weighs a channel by more than 2,
      and the throughput weighted by the
      squared colour of the radiance leaving the media, which a pilot of 4096 of its own camera
      paths measures once per scene; see ``integrators.mc_tracking``, ``integrators.majorant``
      and ``integrators.mc_pilot``);
      in a grid medium that only absorbs (albedo and emission 0), the transmittance to the
      surface by the shadow rays' residual ratio tracking (exact for a constant volume);
      a medium whose sigma_t is not a grid has one cell of Mitsuba's majorant; in a
      homogeneous medium the flight is sampled exactly before the scene is intersected
      (RGB tau: one channel, chosen by the weighted throughput's share, and the MIS pdf over the
      channels, as volpathmis), and the intersection stops at it (volpath's ``ray.maxt``);
      a boundary between vacuum and a medium with a null lobe and no smooth one (a pure null
      surface, a thin dielectric; no emitter) costs no loop iteration of its own where the ray
      takes the null lobe (one ``bsdf.sample``, kept as the vertex's sample where it drew another
      lobe: the draws and their order are those of the loop without it): a ray entering goes on
      inside, one leaving unscattered goes on to the next surface; where an emitter shape meets a
      medium's box, the sensor's straight view into a medium scores the emission it meets going
      straight on as T·L_e, T tracked as for shadow rays, instead of the Bernoulli of its free
      flight (its own emitter hits before the first real vertex are then not scored; 18% less
      per-sample variance on ``homo_emitter_inside_medium`` for 4% more time), and a ray in a
      homogeneous medium whose next surface is an emitter scores its emission times the exact
      exp(-tau·l) instead of the flight's Bernoulli (the scene is then intersected without
      volpath's ``ray.maxt``: 14% less variance there for 9% more time);
    * **next-event estimation** from medium and surface vertices (smooth BSDF lobes) in one
      emitter sample (``nee_samples`` at the first real vertex, where most of the image's
      variance is: with 2, stratified, the per-sample variance of Mitsuba's scenes with null
      medium boundaries drops by 19-49% for 18-28% more time; behind thin, smooth or rough
      dielectric boundaries it dropped by 0-10% and did not pay); at surface vertices each
      shadow ray's sample is resampled from emitter candidates by the BSDF times the emitted
      radiance (RIS, ``integrators.mc_nee``; no shadow ray where that product is 0); its
      shadow ray crosses null surfaces and media with residual ratio tracking (exact in
      homogeneous media and constant volumes, per-channel controls and rates in RGB grids);
      combined with phase or BSDF sampling by MIS (power heuristic), emitter hits weighted
      accordingly (full weight after a delta lobe); none from inside a medium sealed by smooth
      dielectric or conductor boundaries where every emitter is infinite or directional
      (``surfaces.sealed_media``: no shadow ray could reach a light; 25% less time at the same
      variance on ``homo_dielectric_envmap``);
    * **Russian roulette** on max(beta)·eta² after ``rr_depth`` vertices.

    Gradients (``mi.render`` backward) follow prbvolpath's path replay with detached
    sampling, in the medium parameters (extinction, albedo, emission, phase): collision
    weights, emission, phase values and ratio-tracking factors are re-evaluated attached
    and back-propagated with the replayed remaining radiance. BSDF, emitter and shape
    parameters are not differentiated. Renders are deterministic per seed, to float rounding
    (Dr.Jit's threads add the film's splats in the order they finish: 2e-7 apart at 16 threads).

    **Where it fails:** forward-mode differentiation is refused. A majorant that does not
    bound the extinction (a rotated grid whose block bounds fail the sampled check) falls
    back to one global majorant with a warning. Paths whose only way to the light is a delta
    chain (a light seen in a thin dielectric after a medium scattering) are found by BSDF
    sampling alone, as in volpath: rare bright samples that need a few hundred spp before
    Mitsuba's z-test accepts the image (tests/test_mitsuba_suite.py).
    """

    def __init__(self, props):
        max_depth = int(read_number(props, NAME, "max_depth", -1, int, lo=-1, hint=" (or -1: unbounded)"))
        read_number(props, NAME, "rr_depth", 5, int, lo=1)
        super().__init__(props)
        self.max_depth = UNBOUNDED if max_depth == -1 else max_depth
        self.majorant_resolution = (int(read_number(props, NAME, "majorant_resolution", 1, int, lo=1))
                                    if "majorant_resolution" in props else None)
        self.majorant_margin = read_number(props, NAME, "majorant_margin", 0.05, lo=0)
        self.nee_samples = int(read_number(props, NAME, "nee_samples", 0, int, lo=0))
        self._cache = {}
        self._sensor = self._sensor_medium = None

    def to_string(self):
        return ("MultipleMCIntegrator[max_depth = %d, rr_depth = %d, majorant_resolution = %s, nee_samples = %d]"
                % (self.max_depth if self.max_depth != UNBOUNDED else -1, self.rr_depth,
                   self.majorant_resolution or "auto", self.nee_samples))

    def prepare_media(self, scene):
        key = parameter_state(scene_media(scene))
        hit = self._cache.get(id(scene))
        if hit is None:
            M = Media(scene, self.majorant_resolution, self.majorant_margin)
            bounds = null_boundaries(scene)
            sealed = sealed_media(scene, M.lanes.media)
            hit = (key, M, [b[0] for b in bounds], [b[1] for b in bounds], emitters_in_media(scene),
                   mi.Bool([False] + sealed) if any(sealed) else None)
            self._cache[id(scene)] = hit
            if M.scatters and mi.is_rgb and chromatic(M.lanes, M.box):
                # the pilot's paths run with the light's weights (this cache entry)
                colour = pilot_colour(self.sample, scene, self._sensor or scene.sensors()[0], M.box)
                if colour is not None:
                    M.weights = channel_weights(colour)
        elif hit[0] != key:
            # the media's parameters changed: the majorant tables are rebuilt (keeping the resolution
            # choices and the channel weights); the shapes, BSDFs and emitters these analyses read did not
            hit = (key, Media(scene, self.majorant_resolution, self.majorant_margin, hit[1])) + hit[2:]
        self._cache[id(scene)] = hit
        return hit[1:]

    def sample_rays(self, scene, sensor, sampler):
        self._sensor, self._sensor_medium = sensor, sensor.get_medium()
        return super().sample_rays(scene, sensor, sampler)

    # ---------------------------------------------------------------- main loop
    @dr.syntax
    def sample(self, mode, scene, sampler, ray, δL, state_in, active, **kwargs):
        if mode == dr.ADMode.Forward:
            raise RuntimeError("dvr_multiple_mc: forward-mode differentiation is not supported; "
                               "use render_backward")
        is_primal = mode == dr.ADMode.Primal
        M, pure_bounds, cross_bounds, lights_inside, sealed = self.prepare_media(scene)
        has_media = len(M.lanes) > 0
        max_depth, rr_depth, hide = self.max_depth, self.rr_depth, self.hide_emitters
        nee_samples = self.nee_samples or (2 if all(pure_bounds) else 1)
        skip_null = has_media and any(cross_bounds)
        see_through = skip_null and lights_inside and not hide and max_depth >= 1

        o, d = mi.Point3f(ray.o), mi.Vector3f(ray.d)
        med = mi.UInt32(M.lanes.index_of(self._sensor_medium))
        beta = mi.Spectrum(1.0)
        eta = mi.Float(1.0)
        L = mi.Spectrum(0.0 if is_primal else state_in)
        δL = mi.Spectrum(δL if δL is not None else 0.0)
        depth = mi.UInt32(0)
        last_p = mi.Point3f(o)              # last real vertex (MIS of emitter hits)
        last_pdf = mi.Float(0.0)            # its direction pdf
        last_delta = mi.Bool(True)          # its lobe was a delta (or it is the sensor)
        last_nee = mi.Float(1.0)            # its emitter samples
        valid = mi.Bool(False)
        seen = mi.Bool(False)               # the sensor's straight view took its emission in one estimate
        active = mi.Bool(active)

        while dr.hint(active, label="dvr_multiple_mc (%s)" % mode.name):
            active &= depth < max_depth
            cur = mi.Ray3f(o, d)
            flight = None
            if dr.hint(has_media, mode="scalar"):
                flight = exact_distance(M, sampler, o, d, med, beta, active)
                if dr.hint(not lights_inside, mode="scalar"):
                    cur.maxt = flight[2]
            si = scene.ray_intersect(cur, active)
            if dr.hint(skip_null, mode="scalar"):
                # a ray in vacuum that meets a boundary with a null lobe and no smooth one (no
                # emitter) into a medium, and takes the null lobe, goes on inside without a loop
                # iteration of its own
                enter = active & (med == 0) & si.is_valid() & si.is_medium_transition() & \
                    (si.emitter(scene) == None) & crossable(si.bsdf(), active)
                enter, w_x, pend, bs_pend, w_pend = null_lobe(sampler, si, enter)
                beta[enter] = beta * w_x
                o[enter] = si.spawn_ray(d).o
                med[enter] = M.lanes.index(si.target_medium(d))
                inner = exact_distance(M, sampler, o, d, med, beta, enter)
                ray_in = mi.Ray3f(o, d)
                if dr.hint(not lights_inside, mode="scalar"):
                    ray_in.maxt = inner[2]
                si = dr.select(enter, scene.ray_intersect(ray_in, enter), si)
                cur = dr.select(enter, ray_in, cur)
                flight = (dr.select(enter, inner[0], flight[0]), dr.select(enter, inner[1], flight[1]),
                          dr.select(enter, inner[2], flight[2]))
                if dr.hint(see_through, mode="scalar"):
                    # the sensor's view into a medium: the emission it meets going straight on, T·L_e by
                    # the shadow rays' tracking (the path's own emitter hits before its first real
                    # vertex are then not scored)
                    cam = enter & (depth == 0) & ~seen
                    cam_sampler = sampler if is_primal else sampler.clone()
                    R = transmittance(M, scene, sampler, o, d, dr.inf, med, cam, dr.ADMode.Primal, emitted=True)
                    contrib = beta * R
                    L[cam] = L + (contrib if is_primal else -contrib)
                    if dr.hint(not is_primal, mode="scalar"):
                        transmittance(M, scene, cam_sampler, o, d, dr.inf, med, cam, mode, adj=dr.detach(δL * contrib),
                                      emitted=True)
                    seen |= cam

            expected = mi.Bool(False)
            if dr.hint(lights_inside, mode="scalar"):
                # a light met straight on in a homogeneous medium: its emission times the exact T
                # instead of the free flight's Bernoulli (the hit itself is then not scored)
                light = si.emitter(scene)
                expected = active & flight[0] & si.is_valid() & (light != None) & ~((hide | seen) & (depth == 0))
                with dr.suspend_grad():
                    L_e = beta * _hit_weight(scene, si, last_p, last_pdf, last_delta, last_nee, expected) * \
                        light.eval(si, expected)
                _, t0, t1 = dda_clip(M.tables, med, o, d, si.t, expected)
                with dr.resume_grad(when=not is_primal):
                    sigma_t, _, _ = M.lanes.properties(med, o + d * t0, expected)
                    contrib = L_e * dr.exp(-sigma_t * (t1 - t0))
                    L[expected] = L + dr.detach(contrib if is_primal else -contrib)
                    if dr.hint(not is_primal and dr.grad_enabled(contrib), mode="scalar"):
                        dr.backward(δL * dr.select(expected, contrib, 0.0))

            # ---- free flight through the lane's medium to the surface
            scattered, absorbed, t = mi.Bool(False), mi.Bool(False), mi.Float(0.0)
            if dr.hint(has_media, mode="scalar"):
                t, scattered, absorbed, beta, L = free_flight(M, sampler, o, d, si.t, med, beta, L, δL,
                                                              active, mode, flight)
            active &= ~absorbed & dr.any(beta != 0)
            if dr.hint(skip_null, mode="scalar"):
                # one that leaves its medium through such a boundary into vacuum, and takes the null
                # lobe, goes on to the next surface in the same iteration
                leave = active & ~scattered & (med != 0) & si.is_valid() & si.is_medium_transition() & \
                    (si.emitter(scene) == None) & crossable(si.bsdf(), active)
                leave &= M.lanes.index(si.target_medium(d)) == 0
                leave, w_x, pend_l, bs_l, w_l = null_lobe(sampler, si, leave)
                pend |= pend_l
                bs_pend = dr.select(pend_l, bs_l, bs_pend)
                w_pend = dr.select(pend_l, w_l, w_pend)
                beta[leave] = beta * w_x
                o[leave] = si.spawn_ray(d).o
                med[leave] = 0
                ray_out = mi.Ray3f(o, d)
                si = dr.select(leave, scene.ray_intersect(ray_out, leave), si)
                cur = dr.select(leave, ray_out, cur)
            sc = active & scattered
            depth[sc] += 1
            active &= ~sc | (depth < max_depth)
            sc &= active
            surf = active & ~scattered

            with dr.suspend_grad():
                # ---- emitter hit (area emitters, the environment where the ray escapes)
                emitter = si.emitter(scene)
                hit_e = surf & (emitter != None) & ~((hide | seen) & (depth == 0)) & ~expected
                w_e = _hit_weight(scene, si, last_p, last_pdf, last_delta, last_nee, hit_e)
                contrib = beta * w_e * emitter.eval(si, hit_e)
                L[hit_e] = L + (contrib if is_primal else -contrib)

            surf &= si.is_valid()
            bsdf = si.bsdf(cur)
            bsdf_ctx = mi.BSDFContext()
            phase_ctx = mi.PhaseFunctionContext(sampler)
            p_sc = mi.Point3f(o + d * t)
            mei = medium_interaction(p_sc, d, t)
            phase = M.phase(med) if has_media else None

            # ---- emitter sampling from the vertex (medium: phase; surface: smooth BSDF lobes);
            # the path's first real vertex draws nee_samples of them (averaged)
            nee_surf = surf & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth) & (depth + 1 < max_depth)
            first = ~valid
            nee_sc = sc
            if dr.hint(sealed is not None, mode="scalar"):   # no light reachable from inside: no samples
                nee_sc = sc & ~dr.gather(mi.Bool, sealed, med, sc)
            L = emitter_samples(M, scene, sampler, si, mei, bsdf, phase, med, beta, L, δL, nee_sc, nee_surf, first,
                                nee_samples, mode)

            # ---- direction sampling: the phase function (detached, re-evaluated attached) or the BSDF
            wo, w, pdf_next = mi.Vector3f(d), mi.Spectrum(0.0), mi.Float(0.0)
            if dr.hint(has_media, mode="scalar"):
                with dr.suspend_grad():
                    wo, w, pdf_next = phase.sample(phase_ctx, mei, sampler.next_1d(sc), sampler.next_2d(sc), sc)
                sc &= pdf_next > 0
                if dr.hint(not is_primal, mode="scalar"):
                    with dr.resume_grad():
                        ph_eval, _ = phase.eval_pdf(phase_ctx, mei, wo, sc)
                    if dr.hint(dr.grad_enabled(ph_eval), mode="scalar"):
                        dr.backward(δL * ph_eval * dr.detach(dr.select(sc & (ph_eval != 0), L / ph_eval, 0.0)))
            with dr.suspend_grad():
                draw = surf & ~pend if skip_null else surf     # a crossing's pending sample is the vertex's
                bs, bsdf_w = bsdf.sample(bsdf_ctx, si, sampler.next_1d(draw), sampler.next_2d(draw), surf)
                if dr.hint(skip_null, mode="scalar"):
                    bs = dr.select(pend, bs_pend, bs)
                    bsdf_w = dr.select(pend, w_pend, bsdf_w)
            surf &= bs.pdf > 0
            wo_s = si.to_world(bs.wo)
            real_s = surf & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
            depth[real_s] += 1
            eta[surf] = eta * bs.eta

            beta[sc] = beta * w
            beta[surf] = beta * bsdf_w

            # ---- Russian roulette at real vertices
            real = sc | real_s
            rr = real & (depth > rr_depth)
            q = dr.minimum(dr.max(beta) * dr.square(eta), 0.999)
            survive = sampler.next_1d(rr) < q
            sc &= ~rr | survive
            surf &= ~rr | survive
            real &= sc | surf
            beta[rr & survive] = beta / q
            valid |= real

            # ---- the next ray
            last_p[sc] = p_sc
            last_p[real_s & surf] = si.p
            last_pdf[real] = dr.select(sc, pdf_next, bs.pdf)
            last_delta[real] = ~sc & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            last_nee[real] = dr.select(sc & ~nee_sc, 0.0, shadow_rays(M, nee_samples, first, real_s))
            o[sc] = p_sc
            d[sc] = wo
            o[surf] = si.spawn_ray(wo_s).o
            d[surf] = wo_s
            if dr.hint(has_media, mode="scalar"):
                med[surf & si.is_medium_transition()] = M.lanes.index(si.target_medium(wo_s))
            active &= sc | surf

        return L if is_primal else δL, valid, [], L


def _hit_weight(scene, si, last_p, last_pdf, last_delta, last_nee, active):
    """MIS weight of an emitter hit reached from the real vertex last_p (direction pdf last_pdf,
    last_nee emitter samples there; 1 after a delta lobe or from the sensor)."""
    it = dr.zeros(mi.Interaction3f)
    it.p = last_p
    ds_e = mi.DirectionSample3f(scene, si, it)
    em_pdf = scene.pdf_emitter_direction(it, ds_e, active & ~last_delta)
    return dr.select(last_delta, 1.0, mis_weight(last_pdf, last_nee * em_pdf))


def register():
    register_integrator(NAME, MultipleMCIntegrator)
