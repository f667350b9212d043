"""Surfaces for the ray-march rungs: what I0 is where a ray ends, and where it goes on.

Max's rungs integrate I = I0·T(0, D) + ∫ g·T along a ray; in a scene with
surfaces I0 is what volpath sees with **one bounce** (``max_depth = 2``: one
scattering vertex, at a surface or in a medium, lit by one emitter sample):

    I0 = L_e(x, wi) + f(x, wi, wo)·cos·L_e(light)/pdf · T(x -> light)      (``lit``)
    I0 = L_e(x, wi)                                                        (``black``)

L_e is the surface's own emission (area emitters), the light is one sample of
``scene.sample_emitter_direction`` (every emitter type), f·cos is
``bsdf.eval`` (its smooth lobes), and T is the shadow feeler marched by the
same core (``march.Marcher(end="transmittance")``): attenuated by the media,
multiplied by ``eval_null_transmission`` at null-flagged boundaries (1 for a
``null`` BSDF, 1 - R for ``thindielectric``) and 0 behind an opaque surface.
The emitter sample alone (no MIS with BSDF sampling) is unbiased because the
rungs never add an emitter that a smooth BSDF sample hits.

Where the ray goes on (``next_direction``), as volpath counts depth:

* a ``null`` BSDF (the media's bounding shapes) is passed straight through, as
  before, and does not count as a bounce;
* ``black`` and shadow feelers pass every null-flagged BSDF straight through
  with weight ``eval_null_transmission`` (volpath ``max_depth = 1``: no
  reflection is seen) and stop at every other surface;
* ``lit`` **follows the specular chain** where the BSDF has delta or null lobes
  (smooth dielectric, conductor, thin dielectric, plastic's coating): one
  ``bsdf.sample`` picks the lobe and weights the rest of the ray by its
  weight. A null lobe goes straight on; a delta lobe is the ray's one bounce
  (depth 0 -> 1), after which only emission is gathered (emitters, the
  medium's own C·tau) and no surface or medium light, exactly as volpath
  max_depth = 2 does. Inside a medium behind a smooth dielectric the
  single-scattering source therefore vanishes, as in volpath max_depth = 2;
  the BSDF sample is random, so such scenes need spp like a Monte Carlo
  estimate. Smooth lobes end the ray (their light is the emitter sample).
"""
import drjit as dr
import mitsuba as mi
from mitsuba.ad.integrators.common import mis_weight

from . import terms as _terms

SURFACES = ("lit", "black")
# Mitsuba's BSDFFlags.Delta includes Null: the delta lobes proper
DELTA_LOBES = int(mi.BSDFFlags.DeltaReflection) | int(mi.BSDFFlags.DeltaTransmission)


def has_delta_lobe(flags):
    return mi.has_flag(flags, mi.BSDFFlags.DeltaReflection) | mi.has_flag(flags, mi.BSDFFlags.DeltaTransmission)


def _flags(bsdf, hit):
    flags = dr.select(hit, bsdf.flags(), 0)
    null = mi.has_flag(flags, mi.BSDFFlags.Null)
    delta = has_delta_lobe(flags)
    smooth = mi.has_flag(flags, mi.BSDFFlags.Smooth)
    return null, delta, smooth


def pure_null(null, delta, smooth):
    """A null boundary with no lobes: passed straight, never lit."""
    return null & ~delta & ~smooth


def passes_straight(bsdf, hit):
    """Where a hit BSDF is a pure null boundary (``pure_null``)."""
    hit = mi.Bool(hit)
    return hit & pure_null(*_flags(bsdf, hit))


def only_pure_null(scene):
    """Whether every shape of the scene is a pure null boundary (e.g. a medium's bbox shape)."""
    return all(dr.all(passes_straight(shape.bsdf(), True)) for shape in scene.shapes())


def crossable(bsdf, hit):
    """Where a hit BSDF has a null lobe and no smooth one (a pure null boundary, a thin dielectric):
    no emitter sample is drawn there, so a ray that takes the null lobe can go on in place."""
    hit = mi.Bool(hit)
    null, _, smooth = _flags(bsdf, hit)
    return hit & null & ~smooth


def null_boundaries(scene):
    """Per shape that bounds a medium: (whether it is a pure null surface, whether it is ``crossable``)."""
    return [(bool(dr.all(passes_straight(shape.bsdf(), True))), bool(dr.all(crossable(shape.bsdf(), True))))
            for shape in scene.shapes() if shape.interior_medium() is not None or shape.exterior_medium() is not None]


def emitters_in_media(scene):
    """Whether some emitter shape meets the box of a shape that bounds a medium (it may be seen through
    the medium), and no emitter shape has a null lobe (a view of it ends there)."""
    boxes = [mi.ScalarBoundingBox3f(s.bbox()) for s in scene.shapes() if s.interior_medium() is not None]
    lights = [s for s in scene.shapes() if s.emitter() is not None]
    inside = any(b.overlaps(mi.ScalarBoundingBox3f(s.bbox())) for s in lights for b in boxes)
    return inside and not any(dr.all(mi.has_flag(s.bsdf().flags(), mi.BSDFFlags.Null)) for s in lights)


def sealed_media(scene, media):
    """Per medium of ``media``: whether no emitter sample from inside it can reach a light. It
    is only ever a shape's interior (no sensor is in it), behind BSDFs with delta lobes only (a
    smooth dielectric or conductor: every shadow ray ends there), and every emitter of the scene
    is infinite or directional (none can lie inside)."""
    far = (mi.EmitterFlags.Infinite, mi.EmitterFlags.DeltaDirection)
    if not all(any(mi.has_flag(e.flags(), f) for f in far) for e in scene.emitters()):
        return [False] * len(media)
    viewed = [s.get_medium().ptr for s in scene.sensors() if s.get_medium() is not None]

    def sealed(m):
        inner = [sh for sh in scene.shapes() if sh.interior_medium() is not None and sh.interior_medium().ptr == m.ptr]
        outer = [sh for sh in scene.shapes() if sh.exterior_medium() is not None and sh.exterior_medium().ptr == m.ptr]
        return (bool(inner) and not outer and m.ptr not in viewed
                and all(bool(dr.all(_only_delta(sh.bsdf()))) for sh in inner))
    return [sealed(m) for m in media]


def _only_delta(bsdf):
    null, delta, smooth = _flags(bsdf, mi.Bool(True))
    return delta & ~null & ~smooth


def null_lobe(sampler, si, hit):
    """(crossed, weight, pending, bs, w) at the ``crossable`` hits ``hit``. A pure null boundary is
    crossed with weight 1 and draws nothing; any other BSDF is sampled once (``bsdf.sample``, the
    draws the vertex would make): its null lobe is crossed with the sample's weight w; where another
    lobe was drawn the sample (bs, w) is ``pending``: the vertex must take it instead of sampling again."""
    bsdf = si.bsdf()
    null, delta, smooth = _flags(bsdf, hit)
    pure = mi.Bool(hit) & pure_null(null, delta, smooth)
    lobes = mi.Bool(hit) & ~pure
    bs, w = bsdf.sample(mi.BSDFContext(), si, sampler.next_1d(lobes), sampler.next_2d(lobes), lobes)
    took = lobes & (bs.pdf > 0) & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
    return pure | took, dr.select(took, w, 1.0), lobes & ~took, bs, w


def unlit_draws(sampler):
    """The random numbers ``SurfaceLight`` (one 2D emitter sample) and the followed
    ``next_direction`` (1D + 2D for the BSDF sample) draw at a pure null boundary, all masked off:
    drawn alike where they are skipped, so that every sampler's sequence stays theirs."""
    off = mi.Bool(False)
    sampler.next_2d(off)
    sampler.next_1d(off)
    sampler.next_2d(off)


def next_direction(sampler, si, bsdf, d, depth, hit, follow):
    """(passes, d_next, weight, depth_next, pdf) at a surface hit by rays along ``d``.

    follow (``lit`` camera rays): one ``bsdf.sample``; a null lobe goes straight
    on, any other lobe is the ray's one bounce (at depth 0 only), with ``pdf``
    its BSDF pdf (0 for a delta lobe) for the MIS weight of the emitter it
    reaches (``emission``). Otherwise only null-flagged BSDFs pass, straight,
    weighted by ``eval_null_transmission``.
    """
    null, delta, smooth = _flags(bsdf, hit)
    passed = hit & pure_null(null, delta, smooth)
    weight = dr.ones(mi.Spectrum, dr.width(d))
    pdf = dr.zeros(mi.Float, dr.width(d))
    if not follow:
        through = hit & null
        weight = dr.select(through & ~passed, bsdf.eval_null_transmission(si, through & ~passed), weight)
        return through, mi.Vector3f(d), weight, depth, pdf
    chain = hit & ~passed & (null | (depth == 0))
    bs, w = bsdf.sample(mi.BSDFContext(), si, sampler.next_1d(chain), sampler.next_2d(chain), chain)
    chain &= (bs.pdf > 0) & dr.any(w > 0)
    sampled_null = chain & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
    bounce = chain & ~sampled_null & (depth == 0)
    passes = passed | sampled_null | bounce
    d_next = dr.select(bounce, si.to_world(bs.wo), d)
    weight = dr.select(sampled_null | bounce, w, weight)
    pdf = dr.select(bounce & ~has_delta_lobe(bs.sampled_type), bs.pdf, 0)
    return passes, mi.Vector3f(d_next), weight, dr.select(bounce, depth + 1, depth), pdf


def emission(scene, si, depth, pdf, p_bounce, active):
    """The radiance of the emitter the ray meets (the environment where it escapes): in full
    before the bounce or after a delta lobe, MIS-weighted against the emitter sample after a
    smooth lobe of pdf ``pdf`` at ``p_bounce``."""
    emitter = si.emitter(scene, active)
    L_e = emitter.eval(si, active)
    smooth = active & (depth > 0) & (pdf > 0)
    ref = dr.zeros(mi.Interaction3f, dr.width(pdf))
    ref.p = p_bounce
    ds = mi.DirectionSample3f(scene, si, ref)
    emitter_pdf = scene.pdf_emitter_direction(ref, ds, smooth)
    return dr.select(active, L_e * dr.select(smooth, mis_weight(pdf, emitter_pdf), 1), 0)


class SurfaceLight:
    """Direct illumination of opaque surfaces, f·cos·L_e/pdf·T·w_MIS (one emitter sample).

    shadow: a ``march.Marcher`` with ``end="transmittance"``. Called as a
    source is (``ctx.delta_g`` = adjoint of I0 in backward mode, the tangent of
    T returned in ``ctx.tangent_g`` in forward mode), so gradients reach the
    media along the shadow ray.
    """

    def __init__(self, shadow):
        self.shadow = shadow

    def __call__(self, ctx, si, bsdf, active):
        _, _, smooth = _flags(bsdf, active)
        active = mi.Bool(active) & smooth
        with dr.suspend_grad():
            ds, L_e = ctx.scene.sample_emitter_direction(si, ctx.sampler.next_2d(active), False, active)
            active &= ds.pdf > 0
            f, pdf = bsdf.eval_pdf(mi.BSDFContext(), si, si.to_local(ds.d), active)
            light = dr.select(active, f * L_e * mis_weight(ds.pdf, dr.select(ds.delta, 0, pdf)), 0)
            active &= dr.any(light > 0)
            o = si.spawn_ray(ds.d).o
            maxt = _terms.shadow_maxt(ds)
            idx = dr.select(si.is_medium_transition(), self.shadow.lane_index(si.target_medium(ds.d)), ctx.idx)
        T = _terms.feeler(ctx, self.shadow, o, ds.d, maxt, idx, light, active)
        return dr.select(active, light * T, 0)
