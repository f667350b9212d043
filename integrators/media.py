"""The one adapter between Mitsuba media and this project's integrators.

Every integrator (the ray-march core, the Monte Carlo tracker, the grid
solvers) reads a medium's optical properties at world-space points through
``optical_properties``: extinction tau (``sigma_t``), single-scattering
``albedo`` a and emission colour C, so that the source of Max's particle model
is g = C·tau. Our ``dvr`` medium provides all three (``eval_optical``);
Mitsuba's own ``homogeneous`` and ``heterogeneous`` media are read through
their C++ interface and have C = 0.

Mitsuba's grid media clamp lookups outside their volume, so callers must clip
ray segments to ``medium.intersect_aabb(ray)`` (done by ``segment``).
"""
import drjit as dr
import mitsuba as mi
import numpy as np


def scene_media(scene):
    """Every distinct medium of the scene (shape interiors/exteriors, sensor media), in a stable order."""
    media, seen = [], set()
    candidates = []
    for shape in scene.shapes():
        candidates += [shape.interior_medium(), shape.exterior_medium()]
    for sensor in scene.sensors():
        candidates.append(sensor.get_medium() if hasattr(sensor, "get_medium") else None)
    for m in candidates:
        if m is not None and id(m) not in seen:
            seen.add(id(m))
            media.append(m)
    return media


def optical_properties(medium, p, active=True):
    """(sigma_t, albedo, emission) as ``mi.Spectrum`` at world points ``p``."""
    if hasattr(medium, "eval_optical"):
        return medium.eval_optical(p, active)
    mei = dr.zeros(mi.MediumInteraction3f, dr.width(p))
    mei.p = p
    sigma_s, _, sigma_t = medium.get_scattering_coefficients(mei, active)
    albedo = dr.select(sigma_t > 0, sigma_s / dr.select(sigma_t > 0, sigma_t, 1), 0)
    return sigma_t, albedo, dr.zeros(mi.Spectrum, dr.width(p))


def segment(medium, ray, mint, maxt, active=True):
    """Clip the ray interval [mint, maxt] to the medium's bounding box.

    Returns (valid, t0, t1); homogeneous media are unbounded.
    """
    if medium.is_homogeneous():   # intersect_aabb gives [0, inf] there: keep mint < 0
        return mi.Bool(active) & (maxt > mint), mi.Float(mint), mi.Float(maxt)
    hit, t0, t1 = medium.intersect_aabb(ray)
    t0 = dr.maximum(dr.select(hit, t0, mint), mint)
    t1 = dr.minimum(dr.select(hit, t1, maxt), maxt)
    valid = mi.Bool(active) & hit & (t1 > t0)
    return valid, t0, t1


def parameter_state(objects):
    """Identity of the current parameter values of Mitsuba objects (``ParameterState``): equal states
    mean nothing derived from those parameters needs rebuilding. Taking it runs no kernel."""
    return ParameterState([(k, v) for obj in objects for k, v in mi.traverse(obj).items()])


class ParameterState:
    """The ``mi.traverse`` leaves of some objects by identity: a Dr.Jit value by the JIT indices of its
    variables (``dr.detail.collect_indices``, the AD part dropped: enabling gradients changes nothing),
    any other value (a float, a bool, a scalar array) by its repr. Replacing a value (``params[k] = v;
    params.update()``, an optimizer's step, a literal evaluated in place) gives it new indices. A state
    holds a detached copy of each Dr.Jit value, so those indices are not reused while it lives and a
    scatter into a parameter copies it (Dr.Jit's copy-on-write) instead of writing in place. Comparing
    states reads nothing back where the indices agree; where those of a small value (<= 16 entries:
    a scalar, a colour) differ, the two values are read back and compared (the old one holds a literal
    since evaluated in place, or the same value was set again)."""

    def __init__(self, leaves):
        self.leaves = {}
        for k, v in leaves:
            ids = dr.detail.collect_indices(v)
            self.leaves[k] = (tuple(i & 0xFFFFFFFF for i in ids), dr.detach(v)) if ids else (repr(v), None)

    def __eq__(self, other):
        if not isinstance(other, ParameterState) or self.leaves.keys() != other.leaves.keys():
            return False
        return all(a == b or _same_small(x, y) for (a, x), (b, y) in
                   ((self.leaves[k], other.leaves[k]) for k in self.leaves))


def _same_small(x, y):
    """Whether two Dr.Jit arrays of at most 16 entries hold the same values (False for anything else)."""
    if not (dr.is_array_v(x) and type(x) is type(y)
            and dr.width(getattr(x, "array", x)) == dr.width(getattr(y, "array", y)) <= 16):
        return False
    return bool(np.array_equal(np.array(x), np.array(y)))


def medium_bbox(scene, medium):
    """World bounding box (mi.ScalarBoundingBox3f) of a medium.

    Our ``dvr`` medium reports its own ``bbox()``; for Mitsuba's media it is
    the union of the bounding boxes of the shapes whose interior it is.
    """
    if getattr(medium, "bbox", lambda: None)() is not None:
        return mi.ScalarBoundingBox3f(medium.bbox())
    box = mi.ScalarBoundingBox3f()
    for shape in scene.shapes():
        if shape.interior_medium() is not None and shape.interior_medium().ptr == medium.ptr:
            box.expand(mi.ScalarBoundingBox3f(shape.bbox()))
    return box if box.valid() else mi.ScalarBoundingBox3f(scene.bbox())


def voxel_size(scene, medium):
    """Smallest voxel edge (scene units) of a grid medium, None for homogeneous media.

    ``dvr`` media report ``voxel_size()``; for Mitsuba's ``heterogeneous``
    medium it is the boundary shape's bbox extent divided by the resolution of
    its ``sigma_t`` grid (traversal key ``sigma_t.data``, shaped [z, y, x, C]).
    """
    if medium.is_homogeneous():
        return None
    if hasattr(medium, "voxel_size"):
        return float(dr.min(mi.ScalarVector3f(medium.voxel_size())))
    params = mi.traverse(medium)
    key = next((k for k in params.keys() if k.endswith("sigma_t.data")), None)
    if key is None:
        return None
    z, y, x = params[key].shape[:3]
    extent = medium_bbox(scene, medium).extents()
    return float(min(extent[0] / x, extent[1] / y, extent[2] / z))


class MediumLanes:
    """The medium lane table: a scene's media numbered 1..n per lane (0 is vacuum).

    Kernels carry a medium as this 1-based ``UInt32`` index instead of a
    ``MediumPtr``: ``index(ptr)`` maps pointers to indices, ``ptr(idx)`` back,
    and ``properties(idx, p, active)`` reads ``optical_properties`` of each
    lane's medium (one symbolic call per medium: ``dr.switch``)."""

    def __init__(self, media):
        self.media = list(media)

    def __len__(self):
        return len(self.media)

    def index_of(self, medium):
        """Scalar index of a scalar medium object (0: None or not in the table)."""
        if medium is None:
            return 0
        return next((k + 1 for k, m in enumerate(self.media) if m.ptr == medium.ptr), 0)

    def index(self, ptr):
        """Per-lane index of a ``MediumPtr``."""
        idx = mi.UInt32(0)
        for k, m in enumerate(self.media):
            idx = dr.select(ptr == mi.MediumPtr(m), k + 1, idx)
        return idx

    def ptr(self, idx):
        """Per-lane ``MediumPtr`` of an index (the medium object itself when there is one)."""
        if len(self.media) == 1:
            return self.media[0]
        ptr = dr.zeros(mi.MediumPtr, dr.width(idx))
        for k, m in enumerate(self.media):
            ptr = dr.select(idx == k + 1, mi.MediumPtr(m), ptr)
        return ptr

    def properties(self, idx, p, active):
        """(sigma_t, albedo, emission) of each lane's medium at world points p (zero in vacuum)."""
        p = mi.Point3f(p)        # o + d·t is a Vector3f in the bindings: media need points
        if len(self.media) == 1:
            return optical_properties(self.media[0], p, mi.Bool(active) & (idx > 0))
        targets = [lambda p, active, m=m: optical_properties(m, p, active) for m in self.media]
        return dr.switch(dr.select(idx > 0, idx - 1, 0), targets, p, active=mi.Bool(active) & (idx > 0))
