"""The ``dvr`` medium: Max's optical properties tau(p), albedo a(p), emission C(p).

Two forms (a plugin module: the class is bound to the variant set by om.use()):

* grids: ``sigma_t`` (extinction tau per unit length), ``albedo`` and
  ``emission`` are each a float, an rgb value or a volume (a nested
  ``gridvolume``: ``data`` tensor or ``filename``), ``scale`` multiplies tau;
* field + transfer function: a scalar ``field`` volume and a
  ``transfer_function`` (a path to a JSON file, the JSON text itself, or a
  preset name; mi.Properties cannot carry a Python TransferFunction object, so
  pass ``tf.dumps()``). The field is interpolated first and classified after
  (post-classification): tau(p) = scale * TF_tau(f(p)), a(p) = TF_a(f(p)),
  C(p) = TF_C(f(p)).

A nested phase function is used (default isotropic). Grids must share their
resolution and world box (the gridvolume's to_world, axis-aligned; checked);
the medium's bbox is that box (the unit cube when every quantity is constant). Lookups are trilinear, cell-centred and clamped,
exactly as Mitsuba's gridvolume, so ``volpath`` renders this medium as it
renders ``heterogeneous`` with the same grids (sigma_s = a * tau, null
density majorant - tau, one global majorant = scale * max tau).

For this project's integrators: ``eval_optical(p)`` (one fused texture lookup
for all channels, zero outside the bbox), ``bbox()``, ``voxel_size()``,
``resolution()`` and ``majorant_grid(res)``. ``mi.traverse`` exposes
``<id>.sigma_t.data``, ``<id>.albedo.data``, ``<id>.emission.data`` (or plain
values when constant), ``<id>.field.data``, ``<id>.scale``,
``<id>.transfer_function.{tau,albedo,emission}`` and ``<id>.phase_function.*``;
any update rebuilds the fused texture and the majorant (no re-validation).
"""
import drjit as dr
import mitsuba as mi
import numpy as np

from optical_models.errors import InputError
from optical_models.physics.transfer import MAX_VALUE, TransferFunction, check_grey, to_spectrum

QUANTITIES = ("sigma_t", "albedo", "emission")
DEFAULTS = {"sigma_t": 1.0, "albedo": 0.75, "emission": 0.0}
MAJORANT_MARGIN = 1.0 + 2.0 ** -20   # covers float32 rounding of the interpolation
FIELD_PAD = 2.0 ** -20               # field intervals widened by this * max|f|: a float32 trilinear
                                     # lookup may leave [min, max] of its corners by a few ulps


def _first_bad(arr, bad, name, rule, where):
    """InputError naming the first bad entry: a voxel [z, y, x, c] of a grid or a channel of a value."""
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    loc = ("voxel [z, y, x, c] = %s" % list(idx) if arr.ndim == 4 else
           "= %s, channel %d," % ([float(v) for v in arr], idx[0]))
    raise InputError("%s: parameter '%s' %s is %r; must be %s" % (where, name, loc, float(arr[idx]), rule))


def validate_values(name, arr, where="dvr medium", scale=1.0):
    """albedo in [0, 1]; sigma_t, emission and scale finite and >= 0, and at most MAX_VALUE (sigma_t
    times ``scale``); arr is [z, y, x, c] or [c]."""
    arr = np.asarray(arr, dtype=np.float64)
    bad = ~np.isfinite(arr) | (arr < 0)
    if name == "albedo":
        bad |= arr > 1
        rule = "in [0, 1]"
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            bad |= arr * scale > MAX_VALUE
        rule = "finite and >= 0 (at most MAX_VALUE = %g%s)" % (MAX_VALUE, " / scale %g" % scale if scale != 1 else "")
    if bad.any():
        _first_bad(arr, bad, name, rule, where)


def _number(props, key, default, where):
    """A float property; a string or other type is refused naming the parameter."""
    value = props.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError("%s: parameter '%s' is %r; must be a float" % (where, key, value))
    return float(value)


def _box(b):
    return "[%s .. %s]" % (list(b.min), list(b.max))


def _grid_data(vol, name, where):
    params = mi.traverse(vol)
    if "data" not in params:
        raise InputError("%s: parameter '%s' must be a gridvolume, a float or an rgb value (got %s)"
                         % (where, name, vol.class_name()))
    return params["data"]



def _constant_like(v):
    """A float, an RGB colour, or three numbers (a Python scene dict's list arrives as a 3-vector)."""
    if isinstance(v, dr.ArrayBase):
        return len(v) == 3
    return not isinstance(v, (str, bool)) and isinstance(v, (int, float, mi.Object))

class DVRMedium(mi.Medium):
    r"""Direct-volume-rendering medium (``dvr``)

    .. pluginparameters::

     * - sigma_t
       - |float|, |spectrum| or |volume|
       - Extinction tau per unit length, finite, >= 0 and at most MAX_VALUE (Default: 1.0; grid form)
     * - albedo
       - |float|, |spectrum| or |volume|
       - Single-scattering albedo a in [0, 1], sigma_s = a * tau (Default: 0.75; grid form)
     * - emission
       - |float|, |spectrum| or |volume|
       - Emission colour C, source g = C * tau, finite and >= 0 (Default: 0.0; grid form)
     * - field
       - |volume|
       - One-channel scalar field classified by the transfer function (field form, with transfer_function)
     * - transfer_function
       - |string|
       - Path to a JSON file, the JSON text or a preset name (field form, with field)
     * - scale
       - |float|
       - Multiplies tau; finite, >= 0, and scale * max tau at most MAX_VALUE (Default: 1.0)
     * - accel
       - |bool|
       - Hardware-accelerated texture lookups (Default: true)
     * - has_spectral_extinction
       - |bool|
       - Whether tau varies across channels (Default: true)
     * - phase
       - |phase|
       - Nested phase function (Default: isotropic); microflake phase functions are refused

    The two forms and what the integrators read from the medium are in the
    module docstring. **Where it fails:** a rotated or mirrored gridvolume
    ``to_world`` (refused: lookups would disagree), grids of different
    resolution or box (refused), values past float32 (refused by MAX_VALUE).
    Unknown parameters are refused by Mitsuba's unreferenced-property check.
    """

    def __init__(self, props):
        mi.Medium.__init__(self, props)
        self.m_is_homogeneous = False
        self.m_has_spectral_extinction = props.get("has_spectral_extinction", True)
        self._where = "dvr medium '%s'" % (props.id() or "<no id>")
        self._accel = props.get("accel", True)
        if self.phase_function().flags() & mi.PhaseFunctionFlags.Microflake:
            raise InputError("%s: microflake phase functions are not supported" % self._where)
        scale = _number(props, "scale", 1.0, self._where)
        if not (0 <= scale <= MAX_VALUE):
            raise InputError("%s: parameter 'scale' is %r; must be finite and >= 0 (at most MAX_VALUE = %g)"
                             % (self._where, scale, MAX_VALUE))
        self._scale = mi.Float(scale)
        self._grids, self._consts, self._field, self.transfer_function = {}, {}, None, None
        if "field" in props or "transfer_function" in props:
            self._init_field(props)
        else:
            for key in QUANTITIES:
                v = props.get(key, DEFAULTS[key])
                if isinstance(v, mi.Volume):
                    self._grids[key] = v
                elif not _constant_like(v):
                    raise InputError("%s: parameter '%s' is %r; must be a float, an rgb value or a volume"
                                     % (self._where, key, v))
                else:
                    c = np.broadcast_to(np.asarray([float(x) for x in v] if hasattr(v, "__len__") else v,
                                                    dtype=np.float64), (3,))
                    validate_values(key, c, self._where, scale if key == "sigma_t" else 1.0)
                    if mi.is_spectral:
                        check_grey({key: c}, self._where)
                    self._consts[key] = mi.Color3f(*(float(x) for x in c))
        self._check_shapes()
        self._validate_grids()
        self._build()
        self._check_transform()

    def _volumes(self):
        """(name, mi.Volume) of every grid, the field included."""
        return list(self._grids.items()) + ([("field", self._field)] if self._field is not None else [])

    def _init_field(self, props):
        extra = [k for k in QUANTITIES if k in props]
        if extra or "field" not in props or "transfer_function" not in props:
            raise InputError("%s: the field form takes 'field' and 'transfer_function' together and no %s"
                             % (self._where, "/".join(QUANTITIES)))
        self._field = props["field"]
        if not isinstance(self._field, mi.Volume):
            raise InputError("%s: parameter 'field' must be a gridvolume" % self._where)
        spec = props["transfer_function"]
        if isinstance(spec, str) and not spec.lstrip().startswith("{"):
            spec = str(mi.file_resolver().resolve(spec)) if spec.endswith(".json") else spec
        self.transfer_function = TransferFunction.resolve(spec)
        if mi.is_spectral:
            check_grey(self.transfer_function.values(), self._where)

    def _check_shapes(self):
        vols = [v for _, v in self._volumes()]
        for key, vol in self._volumes():
            nc = _grid_data(vol, key, self._where).shape[3]
            if nc not in ((1,) if key == "field" else (1, 3)):
                raise InputError("%s: parameter '%s' has %d channels; need %s"
                                 % (self._where, key, nc, "1" if key == "field" else "1 or 3"))
        if not vols:   # constants only: homogeneous, bounded by the boundary shape like `homogeneous`
            self.m_is_homogeneous = True
            self._bbox = mi.ScalarBoundingBox3f(mi.ScalarPoint3f(-dr.inf), mi.ScalarPoint3f(dr.inf))
            self._res = (1, 1, 1)
            return
        (first, _), *others = self._volumes()
        self._bbox, self._res = vols[0].bbox(), tuple(int(r) for r in vols[0].resolution())
        for key, vol in others:
            if tuple(int(r) for r in vol.resolution()) != self._res or vol.bbox() != self._bbox:
                raise InputError("%s: all grids must share one resolution and world box; parameter '%s' is %s in %s "
                                 "but parameter '%s' is %s in %s"
                                 % (self._where, first, self._res, _box(self._bbox), key, tuple(vol.resolution()),
                                    _box(vol.bbox())))

    def _validate_grids(self):
        scale = float(self._scale[0])
        for key, vol in self._grids.items():
            data = _grid_data(vol, key, self._where).numpy()
            validate_values(key, data, self._where, scale if key == "sigma_t" else 1.0)
            if mi.is_spectral and data.shape[3] == 3:
                check_grey({key: data}, self._where)
        if self._field is not None:
            data = _grid_data(self._field, "field", self._where).numpy()
            if not np.all(np.isfinite(data)):
                _first_bad(data, ~np.isfinite(data), "field", "finite", self._where)
            tmax = float(np.max(self.transfer_function.values()["tau"]))
            if scale * tmax > MAX_VALUE:
                raise InputError("%s: parameter 'scale' %g times the transfer function's largest tau %g is over "
                                 "MAX_VALUE = %g" % (self._where, scale, tmax, MAX_VALUE))

    # ------------------------------------------------------------------ internal state
    def _build(self):
        """Stack the grids into one texture; world->local as gridvolume; global majorant."""
        bmin, ext = ((0, 0, 0), (1, 1, 1)) if self.m_is_homogeneous else (self._bbox.min, self._bbox.extents())
        to_world = mi.ScalarAffineTransform4f().translate(bmin).scale(ext)
        self._to_local = mi.AffineTransform4f(to_world.inverse())
        self._bbox_dr = mi.BoundingBox3f(mi.Point3f(self._bbox.min), mi.Point3f(self._bbox.max))
        tensors, self._slots, c = [], {}, 0
        for key, vol in self._volumes():
            t = _grid_data(vol, key, self._where)   # gridvolume keeps [z, y, x, C]
            self._slots[key] = (c, t.shape[3])
            c += t.shape[3]
            tensors.append(t)
        self._texture = None
        if tensors:
            stacked = tensors[0] if len(tensors) == 1 else dr.concat(tensors, axis=3)
            self._texture = mi.Texture3f(stacked, use_accel=self._accel, migrate=False,
                                         filter_mode=dr.FilterMode.Linear, wrap_mode=dr.WrapMode.Clamp)
        if self._field is not None:
            tf = self.transfer_function
            f = dr.detach(_grid_data(self._field, "field", self._where).array)
            fmin, fmax = float(dr.min(f)[0]), float(dr.max(f)[0])
            pad = FIELD_PAD * max(abs(fmin), abs(fmax))
            tmax = float(np.max(tf.max_over(fmin - pad, fmax + pad))) * MAJORANT_MARGIN
            self._majorant = dr.detach(self._scale) * mi.Float(np.float32(tmax))
        elif "sigma_t" in self._grids:
            t = dr.detach(_grid_data(self._grids["sigma_t"], "sigma_t", self._where).array)
            self._majorant = dr.detach(self._scale) * dr.max(t)
        else:
            self._majorant = dr.detach(self._scale) * dr.max(dr.detach(self._consts["sigma_t"]))
        self._majorant = mi.Float(self._majorant)
        dr.make_opaque(self._majorant)

    def _check_transform(self):
        """The fused lookup must reproduce each gridvolume: catches rotated or mirrored to_world."""
        if self._texture is None:
            return
        rng = np.random.default_rng(7)
        u = rng.random((3, 64)).astype(np.float32)
        lo, ext = np.array(self._bbox.min), np.array(self._bbox.extents())
        p = mi.Point3f(*(mi.Float(lo[i] + u[i] * ext[i]) for i in range(3)))
        it = dr.zeros(mi.Interaction3f, 64)
        it.p = p
        mine = self._texture.eval(self._to_local @ p)
        for key, vol in self._volumes():
            c0, nc = self._slots[key]
            ref = vol.eval_1(it) if nc == 1 else vol.eval_3(it)
            ref = [ref] if nc == 1 else [ref[i] for i in range(3)]
            for i in range(nc):
                a, b = mine[c0 + i].numpy(), ref[i].numpy()
                if not np.allclose(a, b, rtol=1e-4, atol=1e-6 * max(1.0, float(np.abs(b).max()))):
                    raise InputError("%s: parameter '%s': its gridvolume's to_world is not an axis-aligned "
                                     "scale and translation (lookups disagree); the dvr medium needs one"
                                     % (self._where, key))

    # ------------------------------------------------------------------ project interface
    def eval_optical(self, p, active=True):
        """(sigma_t, albedo, emission) as mi.Spectrum at world points p; zero outside the bbox."""
        if self._field is not None:
            f, inside = self.field_value(p, active)
            sigma_t, albedo, emission = self.transfer_function.eval(f, inside)
            sigma_t = self._scale * sigma_t
        else:
            p = mi.Point3f(p)   # a Vector3f would drop the translation of the world->grid transform
            inside = mi.Bool(active) & (self.m_is_homogeneous | self._bbox_dr.contains(p))
            v = self._texture.eval(self._to_local @ p, inside) if self._texture is not None else None
            out = []
            for key in QUANTITIES:
                if key in self._grids:
                    c0, nc = self._slots[key]
                    q = to_spectrum(mi.Color3f(v[c0], v[c0 + 1], v[c0 + 2])) if nc == 3 else mi.Spectrum(v[c0])
                else:   # a copy: dr.select under a literal mask (a constant-only medium's `inside`)
                    # resizes a sole-owner literal in place, which widened the stored constant
                    q = to_spectrum(mi.Color3f(self._consts[key]))
                out.append(q)
            sigma_t, albedo, emission = out
            sigma_t = self._scale * sigma_t
        zero = dr.zeros(mi.Spectrum)
        return (dr.select(inside, sigma_t, zero), dr.select(inside, albedo, zero),
                dr.select(inside, emission, zero))

    def field_value(self, p, active=True):
        """(f, inside) in field form: the scalar field at world points p (trilinear), and the lanes
        inside the bbox (f is 0 outside)."""
        p = mi.Point3f(p)   # a Vector3f would drop the translation of the world->grid transform
        inside = mi.Bool(active) & self._bbox_dr.contains(p)
        return self._texture.eval(self._to_local @ p, inside)[0], inside

    def bbox(self):
        """World bounding box (mi.ScalarBoundingBox3f); None for constants (bounded by the shape)."""
        return None if self.m_is_homogeneous else mi.ScalarBoundingBox3f(self._bbox)

    def resolution(self):
        """Grid resolution (X, Y, Z)."""
        return self._res

    def voxel_size(self):
        """Smallest voxel side in world units; None for constants."""
        if self.m_is_homogeneous:
            return None
        return float(np.min(np.array(self._bbox.extents()) / np.array(self._res)))

    def majorant_grid(self, resolution):
        """Conservative per-block maxima of the largest channel of sigma_t, float32 [rz, ry, rx].

        ``resolution`` is an int or (rx, ry, rz); blocks split the bbox evenly. Each block takes the
        maximum over the voxels whose trilinear support touches it (grids), or
        TransferFunction.max_over of their field range widened by FIELD_PAD (field form), times
        scale and MAJORANT_MARGIN (float32 rounding of the interpolation).
        """
        blocks = _blocks(resolution)
        if self._field is not None:
            m = np.max(self.transfer_function.max_over(*self._field_ranges(blocks)), axis=-1)
        elif "sigma_t" in self._grids:
            m = _block_reduce(self._sigma_t_voxels().max(axis=-1), blocks, np.max)
        else:
            m = np.full(blocks, float(np.max(self._consts["sigma_t"].numpy())))
        return (m * self._scale_value() * MAJORANT_MARGIN).astype(np.float32)

    def channel_range_grid(self, resolution):
        """Per-block maxima of sigma_t's spread between its channels, max_k - min_k (0 where sigma_t is
        grey), float32 [rz, ry, rx], blocks as ``majorant_grid``: over the voxels (a trilinear lookup's
        spread is at most its voxels' largest) or TransferFunction.channel_range_over (field form)."""
        blocks = _blocks(resolution)
        if self._field is not None:
            m = self.transfer_function.channel_range_over(*self._field_ranges(blocks))
        elif "sigma_t" in self._grids:
            s = self._sigma_t_voxels()
            m = _block_reduce(s.max(axis=-1) - s.min(axis=-1), blocks, np.max)
        else:
            c = self._consts["sigma_t"].numpy()
            m = np.full(blocks, float(np.max(c) - np.min(c)))
        return (m * self._scale_value()).astype(np.float32)

    def _scale_value(self):
        return float(dr.detach(self._scale)[0])

    def _sigma_t_voxels(self):
        """The sigma_t grid as numpy [z, y, x, C]."""
        return _grid_data(self._grids["sigma_t"], "sigma_t", self._where).numpy().reshape(self._res[::-1] + (-1,))

    def _field_ranges(self, blocks):
        """(fmin, fmax) of the field per block, widened by FIELD_PAD · max|f|."""
        f = _grid_data(self._field, "field", self._where).numpy().reshape(self._res[::-1])
        pad = FIELD_PAD * float(np.abs(f).max())
        return _block_reduce(f, blocks, np.min) - pad, _block_reduce(f, blocks, np.max) + pad

    # ------------------------------------------------------------------ Mitsuba interface
    def get_majorant(self, mei, active=True):
        return mi.UnpolarizedSpectrum(self._majorant)

    def get_scattering_coefficients(self, mei, active=True):
        sigma_t, albedo, _ = self.eval_optical(mei.p, active)
        return sigma_t * albedo, self._majorant - sigma_t, sigma_t

    def intersect_aabb(self, ray):
        if self.m_is_homogeneous:   # as Mitsuba's homogeneous medium
            return mi.Bool(True), mi.Float(0), mi.Float(dr.inf)
        return self._bbox_dr.ray_intersect(ray)

    def traverse(self, cb):
        flags = mi.ParamFlags.Differentiable
        for key, vol in self._grids.items():
            cb.put(key, vol, flags)
        for key, value in self._consts.items():
            cb.put(key, value, flags)
        if self._field is not None:
            cb.put("field", self._field, flags)
            for key, value in self.transfer_function.params.items():
                cb.put("transfer_function." + key, value, flags)
        cb.put("scale", self._scale, flags)
        cb.put("phase_function", self.phase_function(), flags)

    def parameters_changed(self, keys=()):
        self._check_shapes()   # an update may change the grids' resolution (coarse-to-fine fits)
        self._build()

    def to_string(self):
        form = ("field %s + %r" % (self._res, self.transfer_function) if self._field is not None else
                "grids %s of %s" % (self._res, ", ".join(sorted(self._grids)) or "constants"))
        return "DVRMedium[%s, bbox=%s, scale=%s]" % (form, _box(self._bbox), self._scale)


def _blocks(resolution):
    """(bz, by, bx) blocks of an int or (rx, ry, rz) resolution."""
    rx, ry, rz = (resolution,) * 3 if np.isscalar(resolution) else tuple(resolution)
    return rz, ry, rx


def _block_reduce(a, blocks, op):
    """op over the voxels whose trilinear support touches each of blocks (bz, by, bx) equal boxes."""
    for axis, nb in enumerate(blocks):
        n = a.shape[axis]
        edges = np.arange(nb + 1, dtype=np.float64) / nb * n - 0.5   # texel coordinates of block edges
        lo = np.clip(np.floor(edges[:-1] - 1e-3), 0, n - 1).astype(int)   # widened for float32 rounding
        hi = np.clip(np.floor(edges[1:] + 1e-3) + 1, 0, n - 1).astype(int)
        a = np.stack([op(np.take(a, np.arange(l, h + 1), axis=axis), axis=axis) for l, h in zip(lo, hi)],
                     axis=axis)
    return a


def register():
    mi.register_medium("dvr", lambda props: DVRMedium(props))
