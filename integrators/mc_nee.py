"""Next-event estimation of dvr_multiple_mc: emitter samples from a medium or surface vertex.

``emitter_samples`` draws the vertex's emitter samples (``n`` of them, stratified: one random
shift of the points (k/n, k·0.618 mod 1)), traces each shadow ray with
``mc_tracking.transmittance`` and adds beta·f·L_e·T·w to L, with f the phase function (medium
vertex) or the BSDF (surface vertex) and w the power-heuristic MIS weight against phase or BSDF
sampling for n emitter samples. In the derivative modes the phase value and the transmittance
are re-evaluated attached and back-propagated with δL (path replay).
"""
import drjit as dr
import mitsuba as mi
from mitsuba.ad.integrators.common import mis_weight

from .mc_tracking import transmittance

GOLDEN = 0.6180339887498949


def emitter_samples(M, scene, sampler, si, mei, bsdf, phase, med, beta, L, δL, sc, nee_surf, first, n, mode):
    """Adds the emitter samples of the medium vertices ``sc`` (at mei.p, phase ``phase``) and of the
    surface vertices ``nee_surf`` (at si, BSDF ``bsdf``) to L: ``n`` samples where ``first`` (the
    path's first real vertex), one elsewhere. Returns L."""
    is_primal = mode == dr.ADMode.Primal
    has_media = len(M.lanes) > 0
    bsdf_ctx = mi.BSDFContext()
    phase_ctx = mi.PhaseFunctionContext(sampler)
    n_nee = dr.select(first, float(n), 1.0)
    ref = dr.zeros(mi.Interaction3f)
    ref.p = dr.select(nee_surf, si.p, mei.p)
    ref.n = dr.select(nee_surf, si.n, mi.Normal3f(0.0))
    ref.time, ref.wavelengths = si.time, si.wavelengths
    u_nee = sampler.next_2d(sc | nee_surf)
    for k in range(n):
        nee = (sc | nee_surf) & (first | (k == 0))
        shift = mi.Point2f(k / n, (k * GOLDEN) % 1.0)
        with dr.suspend_grad():
            ds, em_w = scene.sample_emitter_direction(ref, u_nee + shift - dr.floor(u_nee + shift), False, nee)
        nee &= ds.pdf != 0
        shadow_o = ref.spawn_ray(ds.d).o
        shadow_med = med
        if has_media:
            shadow_med = dr.select(nee_surf & si.is_medium_transition(), M.lanes.index(si.target_medium(ds.d)), med)
        shadow_dist = ds.dist * (1 - mi.math.ShadowEpsilon)
        nee_sampler = sampler if is_primal else sampler.clone()
        T = transmittance(M, scene, sampler, shadow_o, ds.d, shadow_dist, shadow_med, nee, dr.ADMode.Primal)
        with dr.suspend_grad():
            f_s, pdf_s = bsdf.eval_pdf(bsdf_ctx, si, si.to_local(ds.d), nee_surf & nee)
        with dr.resume_grad(when=not is_primal):
            f, pdf = f_s, pdf_s
            if has_media:
                f_p, pdf_p = phase.eval_pdf(phase_ctx, mei, ds.d, sc & nee)
                f = dr.select(nee_surf, f_s, f_p)
                pdf = dr.select(nee_surf, pdf_s, pdf_p)
            w_nee = mis_weight(n_nee * ds.pdf, dr.select(ds.delta, 0.0, pdf)) / n_nee
            contrib = beta * f * em_w * T * w_nee
            L[nee] = L + dr.detach(contrib if is_primal else -contrib)
            if not is_primal:
                transmittance(M, scene, nee_sampler, shadow_o, ds.d, shadow_dist, shadow_med, nee, mode,
                              adj=dr.detach(δL * contrib))
                if dr.grad_enabled(contrib):
                    dr.backward(δL * dr.select(nee, contrib, 0.0))
    return L
