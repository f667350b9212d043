"""What the grid solvers take from a Mitsuba scene (the glue's inputs for ``integrators.grid_solvers``).

The medium resampled on the solver's voxel grid (``fine_samples``, with the
``resolution`` parameter and its voxel budget), its phase function in the
solvers' terms (``phase_spec``), the emitters as solver lights
(``scene_lights``: directional, point, constant; any other emitter is refused
in one line naming it) and the check that no surface lies inside the medium's
bounding box (``refuse_opaque_inside``), which a grid solve could not see, and whether the march
samples the medium only inside that box (``bounded``).
"""
import drjit as dr
import mitsuba as mi
import numpy as np

from optical_models.errors import InputError
from . import media as _media
from . import surfaces as _surfaces

DEFAULT_RESOLUTION = 16   # the largest grid with dense zonal form factors
MAX_CELLS = 64 ** 3       # default budget of solver voxels (``max_cells``)
EMITTER_SAMPLES = 64      # solver lights per area light or envmap (``emitter_samples``)
DIRECT_EMITTERS = ("DirectionalEmitter", "PointLight", "ConstantBackgroundEmitter")   # solver lights as they are
POINT_SAMPLED = ("AreaLight", "SpotLight")      # sampled as point lights from the medium's centre
SAMPLED_EMITTERS = POINT_SAMPLED + ("EnvironmentMapEmitter",)


def _numpy(value):
    return np.asarray(value, np.float64).reshape(-1)


def sampled_lights(emitter, center, samples):
    """An area light, spot light or environment map as solver lights by sampling it from the point
    ``center`` (the medium's bbox centre): ``samples`` stratified ``emitter.sample_direction`` draws
    (one for a spot), each with weight w = L/pdf. A direction d of an infinite emitter becomes a
    directional light propagating along -d with irradiance w/K; a point y on an area light (or the
    spot's position) a point light at y of intensity w·|y - center|²/K, exact at the centre, which
    elsewhere misses the emitter's cosine and the spot's falloff across the medium."""
    from optical_models.solvers import grid
    k = 1 if emitter.class_name() == "SpotLight" else samples
    n = int(np.ceil(np.sqrt(k)))
    i = np.arange(n * n)
    u = mi.Point2f(((i % n) + 0.5) / n, ((i // n) + 0.5) / n)
    with dr.suspend_grad():
        it = dr.zeros(mi.Interaction3f, n * n)
        it.p = mi.Point3f(*[float(c) for c in center])
        ds, w = emitter.sample_direction(it, u, True)
        zero = dr.zeros(mi.Float, n * n)          # (literal results have width 1)
        w, d, p, dist = ((np.array(v + zero, np.float64).reshape(-1, n * n).T) for v in (w, ds.d, ds.p, ds.dist))
    w = w / (n * n)
    lights = []
    for j in np.flatnonzero(np.any(w > 0, axis=1)):
        if emitter.is_environment():
            lights.append(grid.DirectionalLight(tuple(-d[j]), w[j]))
        else:
            lights.append(grid.PointLight(tuple(p[j]), w[j] * dist[j, 0] ** 2))
    return lights


def scene_lights(scene, name, center=(0.0, 0.0, 0.0), samples=EMITTER_SAMPLES):
    """The scene's emitters as solver lights: directional, point and constant as they are, area,
    spot and envmap emitters sampled from ``center`` (``sampled_lights``)."""
    from optical_models.solvers import grid
    lights = []
    for emitter in scene.emitters():
        params, kind = mi.traverse(emitter), emitter.class_name()
        if kind == "DirectionalEmitter":
            direction = np.array(emitter.world_transform() @ mi.ScalarVector3f(0, 0, 1)).reshape(-1)
            lights.append(grid.DirectionalLight(tuple(direction / np.linalg.norm(direction)),
                                                _numpy(params["irradiance.value"])))
        elif kind == "PointLight":
            lights.append(grid.PointLight(tuple(_numpy(params["position"])), _numpy(params["intensity.value"])))
        elif kind == "ConstantBackgroundEmitter":
            lights.append(grid.Sky(_numpy(params["radiance.value"])))
        elif kind in SAMPLED_EMITTERS:
            lights += sampled_lights(emitter, center, samples)
        else:
            raise InputError("integrator %s: emitter %s is not supported by the grid solvers (directional, "
                             "point, constant, area, spot, envmap)" % (name, kind))
    return lights


def phase_spec(medium):
    """The solvers' phase description of the medium's phase function."""
    phase = medium.phase_function()
    kind = phase.class_name()
    if kind == "IsotropicPhaseFunction":
        return "isotropic"
    if kind == "HGPhaseFunction":
        return ("hg", float(np.asarray(mi.traverse(phase)["g"]).reshape(-1)[0]))
    if kind == "BlinnPhase":
        return "blinn"
    raise InputError("phase function %s is not supported by the grid solvers (isotropic, hg, blinn)" % kind)


def parse_resolution(value, name, max_cells=MAX_CELLS):
    """``resolution``: 0 (auto), n (voxels along the longest axis) or "nx ny nz"; at most
    ``max_cells`` voxels (n³ for a single n: the most a cube-shaped medium would get)."""
    parts = str(value).replace(",", " ").split()
    try:
        cells = [int(v) for v in parts]
    except ValueError:
        cells = []
    if len(cells) not in (1, 3) or min(cells) < 0 or (len(cells) == 3 and min(cells) < 1):
        raise InputError("integrator %s: field 'resolution': %r is not n >= 0 or three integers "
                         "'nx ny nz' >= 1" % (name, value))
    count = int(np.prod(cells)) if len(cells) == 3 else cells[0] ** 3
    if count > max_cells:
        raise InputError("integrator %s: field 'resolution': %r gives up to %d voxels, above the budget "
                         "max_cells=%d (the solvers' memory grows with the voxels, S_N's with the "
                         "directions too; raise max_cells to allow it)" % (name, value, count, max_cells))
    return cells[0] if len(cells) == 1 else tuple(cells)


SURFACE_PROBES = 64          # per axis: 4096 area-uniform points per shape for the test below


def refuse_opaque_inside(scene, medium, name):
    """A grid solve carries scattered light through its voxels: an opaque or non-null surface
    inside the medium's bbox would be ignored. Refuse it in one line naming the shape. A shape is
    inside when one of 4096 stratified points of its surface is (a background mesh whose bbox
    encloses the medium is not)."""
    box = _media.medium_bbox(scene, medium)
    i = np.arange(SURFACE_PROBES ** 2)
    u = mi.Point2f((i % SURFACE_PROBES + 0.5) / SURFACE_PROBES, (i // SURFACE_PROBES + 0.5) / SURFACE_PROBES)
    lo, hi = mi.Point3f(box.min), mi.Point3f(box.max)
    for number, shape in enumerate(scene.shapes()):
        bsdf = shape.bsdf()
        flags = int(bsdf.flags()) if bsdf is not None else 0
        if flags & int(mi.BSDFFlags.Null) and not flags & (_surfaces.DELTA_LOBES | int(mi.BSDFFlags.Smooth)):
            continue
        if not box.overlaps(mi.ScalarBoundingBox3f(shape.bbox())):
            continue
        with dr.suspend_grad():
            p = shape.sample_position(0.0, u).p
        if dr.any(dr.all((p > lo) & (p < hi))):
            raise InputError("integrator %s: shape %d %r (BSDF %s) lies in the medium's bounding box: the grid "
                             "solvers need null boundaries and no surfaces inside the medium"
                             % (name, number, shape.id() or shape.class_name(), bsdf.class_name() if bsdf else "none"))


def bounded(scene, medium):
    """Whether every point of the medium a march samples lies in its bbox (``media.medium_bbox``): the
    march clips a heterogeneous medium's segments to it (``media.segment``); a homogeneous medium is
    unbounded, and is inside its bbox where it is only the interior of shapes (the union of their
    bboxes), neither a shape's exterior nor a sensor's medium."""
    if not medium.is_homogeneous():
        return True
    same = lambda m: m is not None and m.ptr == medium.ptr
    return (any(same(s.interior_medium()) for s in scene.shapes()) and not any(same(s.exterior_medium())
            for s in scene.shapes()) and not any(same(s.get_medium()) for s in scene.sensors()))


def fine_samples(scene, medium, resolution):
    """The medium's (sigma_t, albedo, emission) at the cell centres of a 2x-supersampled voxel
    grid, as [z, y, x, C] tensors (attached to the AD graph when the medium's parameters are),
    and (fine spacing, origin, world bbox)."""
    bbox = _media.medium_bbox(scene, medium)
    lo, ext = np.array(bbox.min, np.float64), np.array(bbox.extents(), np.float64)
    if isinstance(resolution, tuple):
        res = np.asarray(resolution, int)                                        # (x, y, z)
    else:
        own = getattr(medium, "resolution", lambda: None)() or (DEFAULT_RESOLUTION,) * 3
        cells = resolution or min(DEFAULT_RESOLUTION, max(own))
        res = np.maximum(1, np.rint(cells * ext / ext.max())).astype(int)
    fine = 2 * res
    axes = [lo[i] + (np.arange(fine[i]) + 0.5) * ext[i] / fine[i] for i in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    p = mi.Point3f(x.ravel(), y.ravel(), z.ravel())
    shape = tuple(int(n) for n in fine[::-1]) + (dr.size_v(mi.Spectrum),)
    zero = dr.zeros(mi.Spectrum, dr.width(p))      # constant (homogeneous) media return one value
    samples = [mi.TensorXf(dr.ravel(zero + v, order="F"), shape) for v in _media.optical_properties(medium, p, True)]
    return samples, (tuple(ext / fine), tuple(lo), bbox)
