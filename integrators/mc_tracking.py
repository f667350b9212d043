"""Null-collision tracking for dvr_multiple_mc: free flights and transmittance.

Both walk the majorant grid of the lane's medium by 3D-DDA (``integrators.majorant``):

* ``free_flight``: delta tracking to the next real scattering (exact sampling in a
  homogeneous medium: ``exact_distance``, spectral MIS over the channels for RGB tau),
  with history-aware spectral tracking for RGB extinction
  (one grey majorant mu >= max_channel tau, ``majorant.CHROMATIC_SLACK`` spreads between the
  channels above it):
  at every tentative collision the emission C·tau/mu is scored, then a real or a
  null collision is chosen with P_r = mean(q·beta·tau)/mean(q·beta·mu), P_n = 1 - P_r
  (volpath's scheme with channel weights q; a real collision scatters with the weight
  sigma_s/(mu·P_r), the albedo for grey tau; a null one with sigma_n/(mu·P_n) =
  (mu - tau_k)/(mu - tau_q), tau_q the q·beta-weighted mean, which the slack keeps <= 2), so the q-weighted mean of the RGB throughput
  beta never grows and no channel can blow up (Mitsuba issue #1846). q is the squared colour of
  the radiance leaving the media (``Media.weights``, ``integrators.mc_pilot``): a channel's share
  of the image's variance goes as its radiance squared, so the channels that carry the light stay
  nearest to analog tracking (``hetero_spectral_sigmat``: per-sample variance 2.91e-2 with q = 1,
  2.30e-2 with the light's colour, 256 spp x 4 seeds). In a homogeneous RGB medium the channel of the
  exact flight is drawn by the same q·beta. Where the albedo is 0 (all channels) a
  path cannot scatter: there P_r = 0 and the null weight sigma_n/mu is ratio tracking,
  a smooth estimator of the transmittance; in a grid medium that only absorbs (every albedo and
  emission parameter 0) the flight is the shadow rays' residual ratio tracking instead, without
  roulette (exact for a constant volume). Weighting absorption everywhere (P_r from
  sigma_s alone) was measured 1.3-1.5x noisier per sample on Mitsuba's heterogeneous
  scenes at equal cost (``benchmarks/mitsuba_scenes.py``).
* ``transmittance``: residual ratio tracking of a shadow ray across null-BSDF
  surfaces (their ``eval_null_transmission``) and media changes (closed form
  exp(-tau·l) in homogeneous media); an opaque surface ends it with T = 0. With ``emitted`` it
  ends at the first surface without a null lobe (or with an emitter) and returns T·L_e there.

In the derivative modes both re-evaluate their weights attached and
back-propagate them with the replayed remaining radiance (path replay,
prbvolpath's scheme): ``free_flight`` through ``L``, ``transmittance`` through
``adj`` (the contribution its T multiplies).
"""
import drjit as dr
import mitsuba as mi
import numpy as np

from .majorant import MajorantTables, medium_grid, dda_clip, dda_start, dda_majorant, dda_advance
from .media import MediumLanes, scene_media
from .mc_pilot import channel_weights, light_colour

SHADOW_RESIDUAL = 2.0   # shadow rays' tentative-collision rate, in units of the cell's max_k (mu_k - c_k)


class Media:
    """The media of a scene: the lane table, the majorant tables (``cells`` along each grid
    medium's longest axis, None: chosen per medium by ``majorant.walk_cost``; ``margin`` of slack
    on every cell keeps null collisions possible where the majorant is tight, which extinction
    gradients need), ``scatters``: False only where every medium's albedo parameters are all 0
    (no medium vertex can occur; a medium without a readable albedo parameter counts as scattering),
    ``box``: the media's bounds (the scene's where none is bounded), and ``weights``: the channel
    weights q of the flights' channel and collision choices (``mc_pilot.channel_weights``; a
    channel's share of an image's variance goes as its radiance squared), here from the light
    reaching the box (``mc_pilot.light_colour``; ones where a medium emits or none scatters); the
    integrator may replace them by a pilot's (``mc_pilot``). A rebuild after the media's parameters
    changed takes ``previous`` (the Media it replaces): its resolution choices (per voxel counts)
    and its weights, so that a fit's kernels keep their constants."""

    def __init__(self, scene, cells, margin, previous=None):
        self.lanes = MediumLanes(scene_media(scene))
        entries = []
        self.choices = [{} for _ in self.lanes.media] if previous is None else previous.choices
        for k, m in enumerate(self.lanes.media):
            box = mi.ScalarBoundingBox3f()
            for shape in scene.shapes():
                if shape.interior_medium() is not None and shape.interior_medium().ptr == m.ptr:
                    box.expand(mi.ScalarBoundingBox3f(shape.bbox()))
            bounded = box.valid()
            if not bounded:
                box = mi.ScalarBoundingBox3f(scene.bbox())
            bbox, res, grid, low, high = medium_grid(scene, m, cells, box, SHADOW_RESIDUAL, self.choices[k])
            if bbox is None and bounded:   # homogeneous inside boundary shapes: clip to them
                bbox = mi.ScalarBoundingBox3f(box.min - 1e-4 * box.extents(), box.max + 1e-4 * box.extents())
            homogeneous = m.is_homogeneous()
            entries.append((bbox, res, grid * (1 + margin), low, high * (1 + margin), homogeneous,
                            homogeneous and float(low.min()) < float(grid.max())))
        self.tables = MajorantTables(entries)
        scatters = [_may_scatter(m) for m in self.lanes.media]   # reads the albedo parameters once
        self.scatters = any(scatters)
        emits = [_may_emit(m) for m in self.lanes.media]
        absorbing = [not m.is_homogeneous() and not s and not e for m, s, e in zip(self.lanes.media, scatters, emits)]
        self.absorbing = mi.Bool([False] + absorbing)
        self.any_absorbing = any(absorbing)
        self.box = mi.ScalarBoundingBox3f()
        for e in entries:
            if e[0] is not None:
                self.box.expand(e[0])
        if not self.box.valid():
            self.box = mi.ScalarBoundingBox3f(scene.bbox())
        if previous is not None:
            self.weights = previous.weights
        elif self.scatters and not any(emits):
            self.weights = channel_weights(light_colour(scene, self.box))
        else:
            self.weights = [1.0] * dr.size_v(mi.Spectrum)

    def phase(self, med):
        """Each lane's phase function (``PhaseFunctionPtr``)."""
        return self.lanes.ptr(med).phase_function()


def _may_scatter(medium):
    """Whether some albedo parameter of ``medium`` is nonzero (or it has none)."""
    return _nonzero(medium, "albedo", True)


def _may_emit(medium):
    """Whether some emission parameter of ``medium`` is nonzero (or it is a ``dvr`` medium without
    one; Mitsuba's media do not emit)."""
    return _nonzero(medium, "emission", hasattr(medium, "eval_optical"))


def _nonzero(medium, name, missing):
    values = [v for k, v in mi.traverse(medium).items() if name in k]
    return missing if not values else any(np.any(_leaf_values(v) != 0) for v in values)


def _leaf_values(v):
    if isinstance(v, mi.TensorXf):
        return np.array(v.array)
    if dr.is_array_v(v) and dr.depth_v(v) > 1:
        return np.concatenate([_leaf_values(c) for c in v])
    return np.atleast_1d(np.array(v))


def medium_interaction(p, d, t):
    """A medium interaction at p for a ray of direction d (what phase functions read)."""
    mei = dr.zeros(mi.MediumInteraction3f)
    mei.p, mei.t = mi.Point3f(p), mi.Float(t)
    mei.wi = -mi.Vector3f(d)
    mei.sh_frame = mi.Frame3f(mei.wi)
    return mei


def _channel_mean(q, x):
    """sum_c q_c·x_c: the pdf of spectral MIS over the channels chosen with probabilities q."""
    return dr.sum(q * x)


def channel_probabilities(beta, weights):
    """Probability of each channel for a homogeneous medium's free flight: q_c·beta_c / sum(q·beta)
    with the channel ``weights`` q (history-aware, volpathmis' spectral MIS; uniform where beta is 0)."""
    b = dr.detach(mi.Spectrum(beta)) * mi.Spectrum(weights)
    total = dr.sum(b)
    return dr.select(total > 0, b / dr.select(total > 0, total, 1.0), 1.0 / dr.size_v(mi.Spectrum))


def exact_distance(M, sampler, o, d, med, beta, active):
    """(exact, t_col, maxt): lanes in a homogeneous medium, their collision distance t0 + s drawn
    exactly before the scene is intersected (s = -ln(1-u)/tau_c of a channel c chosen with
    ``channel_probabilities``; inf where that tau_c is 0 or elsewhere), and how far that
    intersection must look: t_col where it lies inside the medium's box, so that the BVH query
    stops there (volpath's ray.maxt), else inf."""
    tab = M.tables
    exact = mi.Bool(False)
    t_col = maxt = mi.Float(dr.inf)
    if tab.closed_form:
        exact = mi.Bool(active) & (med != 0) & dr.gather(mi.Bool, tab.homogeneous, med, active)
        exact, t0, t1 = dda_clip(tab, med, o, d, dr.inf, exact)
        with dr.suspend_grad():
            sigma_t, _, _ = M.lanes.properties(med, o + d * t0, exact)
        mu = sigma_t[0]
        if tab.chromatic:
            q = channel_probabilities(beta, M.weights)
            u, cdf = sampler.next_1d(exact), mi.Float(0.0)
            for c in range(1, dr.size_v(mi.Spectrum)):
                cdf += q[c - 1]
                mu = dr.select(u >= cdf, sigma_t[c], mu)
        s = -dr.log(1 - sampler.next_1d(exact)) / dr.select(mu > 0, mu, 1.0)
        t_col = dr.select(exact & (mu > 0), t0 + s, dr.inf)
        maxt = dr.select(t_col < t1, t_col, dr.inf)
    return exact, t_col, maxt


def _exact_flight(M, o, d, t0, t_col, t1, med, beta, L, δL, active, mode):
    """Free flight in a homogeneous medium, sampled exactly (``exact_distance``: t_col) with the
    one-sample MIS pdf over the channels, p(s) = sum_c q_c·tau_c·T_c(s) (P(s > l) = sum_c q_c·T_c(l)):
    a collision before t1 scores the emission C·tau·T(s)/p(s) and scatters with weight
    albedo·tau·T(s)/p(s) (the path ends where the albedo is 0); past t1 the weight is
    T(l)/P(s > l) (1 for a grey tau). So the mean of beta never grows (q is beta's share).
    In the derivative modes these ratios are re-evaluated attached."""
    is_primal = mode == dr.ADMode.Primal
    with dr.resume_grad(when=not is_primal):
        sigma_t, albedo, emission = M.lanes.properties(med, o + d * t0, active)
        col = active & (t_col < t1)
        s = dr.select(col, t_col, t1) - t0
        ratio = dr.select(col, sigma_t, 1.0) * dr.exp(-sigma_t * s)
        pdf = dr.detach(_channel_mean(channel_probabilities(beta, M.weights), ratio) if M.tables.chromatic else ratio[0])
        ratio = ratio / dr.select(pdf > 0, pdf, 1.0)
        contrib = dr.select(col, beta * emission * ratio, 0.0)
        w = dr.select(col, albedo, 1.0) * ratio
        L = mi.Spectrum(L) + dr.detach(contrib if is_primal else -contrib)
        if not is_primal and (dr.grad_enabled(contrib) or dr.grad_enabled(w)):
            Lo = dr.detach(dr.select(active & (w != 0), L / w, 0.0))
            dr.backward(δL * (contrib + dr.select(active, w, 0.0) * Lo))
    scattered = col & dr.any(albedo != 0)
    beta = dr.select(active, beta * dr.detach(w), beta)
    return dr.select(active, t0 + s, t0), scattered, col & ~scattered, mi.Spectrum(beta), L


@dr.syntax
def free_flight(M, sampler, o, d, t_max, med, beta, L, δL, active, mode, flight):
    """Delta tracking along o + t·d, t < t_max, in each lane's medium ``med`` (``flight``: what
    ``exact_distance`` drew before the intersection that gave t_max).

    Returns (t, scattered, absorbed, beta, L): the real-scattering distance where
    ``scattered``, ``absorbed`` where the path ended in the medium; the emission of
    every tentative collision is added to L (subtracted in the derivative modes)."""
    is_primal = mode == dr.ADMode.Primal
    tab, lanes = M.tables, M.lanes
    ff, t, t1 = dda_clip(tab, med, o, d, t_max, mi.Bool(active) & (med != 0))
    scattered, absorbed = mi.Bool(False), mi.Bool(False)
    beta, L = mi.Spectrum(beta), mi.Spectrum(L)
    if dr.hint(tab.closed_form, mode="scalar"):
        exact = ff & flight[0]
        t, scattered, absorbed, beta, L = _exact_flight(M, o, d, t, flight[1], t1, med, beta, L, δL, exact, mode)
        ff &= ~exact
    if dr.hint(tab.tracked and M.any_absorbing, mode="scalar"):
        # a grid medium that only absorbs: nothing to sample; T by residual ratio tracking
        ab = ff & dr.gather(mi.Bool, M.absorbing, med, ff)
        T = residual_tracking(M, sampler, o, d, t, t1, med, ab, mi.Spectrum(1.0), mode,
                              None if is_primal else dr.detach(δL * L), roulette=False)
        beta[ab] = beta * T
        t[ab] = t1
        ff &= ~ab
    if dr.hint(tab.tracked, mode="scalar"):
        cell, t_next, walk = dda_start(tab, med, o, d, t, ff)
        tau = -dr.log(1 - sampler.next_1d(ff))
        while ff:
            with dr.resume_grad(when=not is_primal):
                maj = dda_majorant(tab, walk, cell, ff)
                seg_end = dr.minimum(dr.min(t_next), t1)
                dtau = maj * (seg_end - t)
                col = ff & (dtau > tau)
                cross = ff & ~col
                tau[cross] = tau - dtau
                t[cross] = seg_end
                cell, t_next, alive = dda_advance(walk, cell, t_next, cross, seg_end, t1)
                ff &= alive

                t[col] = t + tau / maj
                sigma_t, albedo, emission = lanes.properties(med, o + d * t, col)
                # emission g = C·tau, scored at every tentative collision
                contrib = beta * sigma_t * emission / maj
                L[col] = L + dr.detach(contrib if is_primal else -contrib)

                # real (scattering with weight sigma_s/(mu·p_s)) or null; where the albedo is 0,
                # every collision is null with weight sigma_n/mu (ratio tracking)
                sigma_s = albedo * sigma_t
                sigma_n = maj - sigma_t
                sigma_r = dr.select(dr.any(albedo > 0), sigma_t, 0.0)
                b = dr.detach(beta) * mi.Spectrum(M.weights)
                den = dr.detach(dr.mean(b * (sigma_r + sigma_n)))
                p_s = dr.detach(dr.mean(b * sigma_r)) / dr.select(den > 0, den, 1.0)
                u = sampler.next_1d(col)
                ev_s = col & (den > 0) & (u < p_s)
                ev_n = col & (den > 0) & ~ev_s & (p_s < 1)
                ev_a = col & ~ev_s & ~ev_n
                w = dr.select(ev_s, sigma_s / dr.select(ev_s, maj * p_s, 1.0),
                              dr.select(ev_n, sigma_n / dr.select(ev_n, maj * (1 - p_s), 1.0), 0.0))
                beta[col] = beta * dr.detach(w)
                if dr.hint(not is_primal and (dr.grad_enabled(contrib) or dr.grad_enabled(w)), mode="scalar"):
                    # one backward per collision: the emission and the weight share sigma_t's
                    # graph, and dr.backward clears what it traverses (ADFlag.ClearEdges)
                    Lo = dr.detach(dr.select((ev_s | ev_n) & (w != 0), L / w, 0.0))
                    dr.backward(δL * (dr.select(col, contrib, 0.0) + w * Lo))
                scattered |= ev_s
                absorbed |= ev_a
                ff &= ev_n | ~col
                tau[ev_n] = -dr.log(1 - sampler.next_1d(ev_n))
    return t, scattered, absorbed, beta, L


def _roulette(sampler, T, active):
    """Russian roulette on a small transmittance (pbrt-v4's rule: below 0.05, survive with 1/4)."""
    rr = active & (dr.max(T) < 0.05)
    return dr.select(rr, dr.select(sampler.next_1d(rr) < 0.75, 0.0, T / 0.25), T)


@dr.syntax
def transmittance(M, scene, sampler, o, d, dist, med, active, mode, adj=None, emitted=False):
    """Residual ratio tracking of T along o + t·d, t < dist, across null surfaces and media changes.

    Per cell, the minorant c_k of each channel k (control) is integrated exactly,
    exp(-c_k·l), and tentative collisions at rate lambda = SHADOW_RESIDUAL·max_k (mu_k - c_k), mu_k
    the channel's majorant, weigh 1 - (tau_k - c_k)/lambda (Novák et al. 2014, ``residual_tracking``):
    weights nearer 1 than at the free flights' tight majorant (3-8% less image variance on
    Mitsuba's heterogeneous scenes for 2-5% more time, measured side by side at SHADOW_RESIDUAL 1,
    2, 3); a homogeneous medium is exact in closed form, a constant volume's cell by its exact
    channel bounds.
    With ``adj`` (the contribution T multiplies) in backward mode, back-propagates δL·adj·dr/r
    for every factor r (``adj`` already holds δL).

    ``emitted``: the ray ends at the first surface that has an emitter or no null lobe (the
    environment where it escapes) and T·L_e of that surface is returned: the emission the ray
    would meet going straight on, with T estimated as for a shadow ray."""
    is_primal = mode == dr.ADMode.Primal
    tab, lanes = M.tables, M.lanes
    o, d, med, active = mi.Point3f(o), mi.Vector3f(d), mi.UInt32(med), mi.Bool(active)
    rem = mi.Float(dist)
    T = mi.Spectrum(1.0)
    R = mi.Spectrum(0.0)
    while active:
        shadow_ray = mi.Ray3f(o, d)
        shadow_ray.maxt = rem
        si = scene.ray_intersect(shadow_ray, active)
        if dr.hint(len(lanes) > 0, mode="scalar"):
            t_end = dr.minimum(si.t, rem)
            rt, t, t1 = dda_clip(tab, med, o, d, t_end, active & (med != 0))
            if dr.hint(tab.closed_form, mode="scalar"):
                hom = rt & dr.gather(mi.Bool, tab.homogeneous, med, rt)
                rt &= ~hom
                with dr.resume_grad(when=not is_primal):    # exp(-tau·l)
                    st, _, _ = lanes.properties(med, o + d * t, hom)
                    T_hom = dr.exp(-st * (t1 - t))
                    if dr.hint(not is_primal and adj is not None and dr.grad_enabled(T_hom), mode="scalar"):
                        dr.backward(T_hom * dr.detach(dr.select(hom & (T_hom != 0), adj / T_hom, 0.0)))
                    T[hom] = T * dr.detach(T_hom)
                T = _roulette(sampler, T, hom)
            if dr.hint(tab.tracked, mode="scalar"):
                T = residual_tracking(M, sampler, o, d, t, t1, med, rt, T, mode, adj)
        cross = active & (si.t < rem)
        if dr.hint(emitted, mode="scalar"):
            stop = active & ~(cross & mi.has_flag(si.bsdf().flags(), mi.BSDFFlags.Null) & (si.emitter(scene) == None))
            R[stop] = T * si.emitter(scene, stop).eval(si, stop)
            cross &= ~stop
        T[cross] = T * si.bsdf().eval_null_transmission(si, cross)
        rem[cross] = rem - si.t
        o[cross] = si.spawn_ray(d).o
        if dr.hint(len(lanes) > 0, mode="scalar"):
            med[cross & si.is_medium_transition()] = lanes.index(si.target_medium(d))
        active &= cross & dr.any(T != 0)
    return R if emitted else T


@dr.syntax
def residual_tracking(M, sampler, o, d, t, t1, med, active, T, mode, adj=None, roulette=True):
    """T times the residual ratio tracking estimate of the transmittance of o + s·d, t < s < t1, in
    each lane's medium (a grid walked by DDA; ``transmittance``'s estimator), with Russian roulette
    on a small T where ``roulette`` (without it, each seed's estimate is smooth in tau). With ``adj``
    in backward mode, back-propagates δL·adj·dr/r for every factor r."""
    is_primal = mode == dr.ADMode.Primal
    tab, lanes = M.tables, M.lanes
    rt, t, T = mi.Bool(active), mi.Float(t), mi.Spectrum(T)
    cell, t_next, walk = dda_start(tab, med, o, d, t, rt)
    tau = -dr.log(1 - sampler.next_1d(rt))
    while rt:
        with dr.resume_grad(when=not is_primal):
            _, ctl, spread = dda_majorant(tab, walk, cell, rt, minorant=True)
            rate = SHADOW_RESIDUAL * spread
            rate = dr.select(rate > 0, rate, 1e-30)   # an exact control: no collisions
            seg_end = dr.minimum(dr.min(t_next), t1)
            dtau = rate * (seg_end - t)
            col = rt & (dtau > tau)
            cross = rt & ~col
            t_new = dr.select(col, t + tau / rate, seg_end)
            T[rt] = T * dr.exp(-ctl * (t_new - t))
            tau[cross] = tau - dtau
            t[rt] = t_new
            cell, t_next, alive = dda_advance(walk, cell, t_next, cross, seg_end, t1)
            rt &= alive
            st, _, _ = lanes.properties(med, o + d * t, col)
            r = 1 - (st - ctl) / rate
            if dr.hint(not is_primal and adj is not None and dr.grad_enabled(r), mode="scalar"):
                dr.backward(r * dr.detach(dr.select(col & (r != 0), adj / r, 0.0)))
            T[col] = T * dr.detach(r)
            if dr.hint(roulette, mode="scalar"):
                T = _roulette(sampler, T, rt)
            rt &= dr.any(T != 0)
            tau[col] = -dr.log(1 - sampler.next_1d(col))
    return T
