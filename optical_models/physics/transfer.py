"""Transfer functions: scalar field value f -> optical properties (Max 1995, §1-2).

A ``TransferFunction`` is piecewise linear between sorted control positions
x_0 < x_1 < ... < x_{K-1} (field units) and constant outside [x_0, x_{K-1}].
Each control point carries, per RGB channel,

* tau      extinction coefficient per unit length (1 / scene unit),
* albedo   single-scattering albedo a in [0, 1] (sigma_s = a * tau),
* emission emission colour C (the particle model's source is g = C * tau).

Transfer functions may be authored as opacity alpha per unit distance l
instead of extinction (paper §2): alpha = 1 - exp(-tau * l), converted exactly
in float64 as tau = -log1p(-alpha) / l. alpha = 1 (infinite extinction) is
rejected, never clamped.

``eval(f)`` evaluates in Dr.Jit (differentiable in the control values, which
are exposed by ``params`` as ``tau``, ``albedo`` and ``emission`` TensorXf of
shape [K, 3]); ``eval_numpy(f)`` is the float64 reference. Results are
``mi.Spectrum``: RGB as is in rgb variants; the luminance in mono variants;
in spectral variants the control values must be grey (r = g = b) and are
returned as a constant spectrum. Once ``params`` exist they are the values
used everywhere (numpy evaluation, ``max_over``, ``to_json``).

JSON format (file extension .json; see presets/README.md)::

    {"name": "bucky",                  # optional, defaults to the file stem
     "field_range": [0, 255],          # range of the field the TF is made for
     "unit": "extinction",             # or "opacity" (then points give "alpha")
     "opacity_distance": 1.0,          # l, required when unit is "opacity"
     "points": [                       # >= 1 point, strictly increasing "x"
        {"x": 0,   "tau": 0.0, "albedo": 0.5, "emission": [1, 1, 1]},
        {"x": 255, "tau": [0.2, 0.1, 0.1], "albedo": [0.9, 0.8, 0.7]}]}

``tau``/``alpha``, ``albedo`` and ``emission`` are a scalar (grey) or [r, g, b];
``albedo`` and ``emission`` default to 0. Positions lie inside field_range.
tau and emission are at most ``MAX_VALUE``, and a function has at most
``optical_models.io.transfer_json.MAX_POINTS`` points (``max_points=``). Reading
and writing the JSON (budgets, atomic verified writes) is
``optical_models.io.transfer_json``.
"""
import math
import os
import pathlib

import numpy as np

from optical_models.errors import InputError
from optical_models.io import transfer_json
from optical_models.io.transfer_json import where as _where

PRESET_DIR = pathlib.Path(__file__).resolve().parents[1] / "presets"
CHANNELS = ("tau", "albedo", "emission")
SELECT_CHAIN = 16   # eval() finds the segment with selects up to this many points, else binary search
MAX_VALUE = 1e15    # largest tau and emission: float32 keeps C*tau (<= 1e30) and its sums along a ray finite


def _floats(value, source, field):
    """``value`` as a float64 array, or an InputError naming the field (strings, None, objects)."""
    if value is None or isinstance(value, (str, bytes)):
        raise InputError("%s: %r is not a number or a list of numbers" % (_where(source, field), value))
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError("%s: %r is not a number or a list of numbers" % (_where(source, field), value)) from None


def opacity_to_extinction(alpha, distance):
    """tau = -log1p(-alpha) / l, in float64; alpha must lie in [0, 1)."""
    alpha = _floats(alpha, "", "alpha")
    distance = float(_floats(distance, "", "opacity_distance")) if np.ndim(distance) == 0 else distance
    if not (isinstance(distance, float) and distance > 0 and math.isfinite(distance)):
        raise InputError("field 'opacity_distance': %r must be a positive finite length" % (distance,))
    if np.any(~np.isfinite(alpha)) or np.any(alpha < 0) or np.any(alpha >= 1):
        bad = alpha[~(np.isfinite(alpha) & (alpha >= 0) & (alpha < 1))].ravel()[0]
        raise InputError("field 'alpha': %r is outside [0, 1) (alpha = 1 is infinite extinction)" % float(bad))
    return -np.log1p(-alpha) / distance


def extinction_to_opacity(tau, distance):
    """alpha = 1 - exp(-tau * l) = -expm1(-tau * l), in float64."""
    return -np.expm1(-np.asarray(tau, dtype=np.float64) * distance)


def _per_point(value, k, source, field):
    """Control values as float64 [K, 3] from a scalar, [K] (grey per point), [1, 3] (one RGB) or [K, 3]."""
    arr = _floats(value, source, field)
    if arr.ndim == 0:
        arr = np.full((k, 3), float(arr))
    elif arr.shape == (k,):
        arr = np.repeat(arr[:, None], 3, axis=1)
    elif arr.shape == (1, 3):
        arr = np.tile(arr, (k, 1))
    if arr.shape != (k, 3):
        raise InputError("%s: shape %s does not match %d control points (need a scalar, [K], [1, 3] or [K, 3])"
                         % (_where(source, field), arr.shape, k))
    return arr.copy()


def _compact(rgb):
    """A JSON value: a scalar when r = g = b, else [r, g, b]."""
    rgb = [float(c) for c in rgb]
    return rgb[0] if rgb[0] == rgb[1] == rgb[2] else rgb


class TransferFunction:
    """Piecewise-linear transfer function (see the module docstring)."""

    def __init__(self, x, tau, albedo=0.0, emission=0.0, field_range=None, name="transfer_function",
                 unit="extinction", opacity_distance=None, source="", max_points=None):
        """Control positions ``x`` [K] (strictly increasing) and values ``tau``, ``albedo``,
        ``emission``, each a scalar, [K] (grey per point), [1, 3] (one RGB) or [K, 3].
        ``field_range`` defaults to (x_0, x_{K-1}); ``unit``/``opacity_distance`` only record how
        the function was authored (``to_json`` writes it back that way); ``source`` names the file
        in error messages; ``max_points`` is the point budget (default transfer_json.MAX_POINTS)."""
        if unit not in ("extinction", "opacity"):
            raise InputError("%s: %r must be 'extinction' or 'opacity'" % (_where(source, "unit"), unit))
        if unit == "opacity" and not (isinstance(opacity_distance, (int, float)) and opacity_distance > 0
                                      and math.isfinite(opacity_distance)):
            raise InputError("%s: %r must be a positive finite length"
                             % (_where(source, "opacity_distance"), opacity_distance))
        self.name = str(name)
        self.unit = unit
        self.opacity_distance = opacity_distance
        self._source = source
        x = np.atleast_1d(_floats(x, source, "x"))
        k = len(x)
        if x.ndim != 1 or k == 0:
            raise InputError("%s: shape %s; need a non-empty 1-D list of control positions"
                             % (_where(source, "x"), x.shape))
        transfer_json.check_point_count(k, source, max_points)
        vals = {key: _per_point(v, k, source, key)
                for key, v in (("tau", tau), ("albedo", albedo), ("emission", emission))}
        self.x = x
        fr = (x[0], x[-1]) if field_range is None else _floats(field_range, source, "field_range")
        if np.shape(fr) != (2,):
            raise InputError("%s: %r must be (lo, hi)" % (_where(source, "field_range"), field_range))
        self.field_range = (float(fr[0]), float(fr[1]))
        self._tau, self._albedo, self._emission = vals["tau"], vals["albedo"], vals["emission"]
        self._dr = None
        self._validate()

    @classmethod
    def from_opacity(cls, x, alpha, opacity_distance, albedo=0.0, emission=0.0, field_range=None,
                     name="transfer_function"):
        """Authored as opacity alpha per distance l: tau = -log1p(-alpha) / l exactly (alpha < 1)."""
        tau = opacity_to_extinction(alpha, opacity_distance)   # validates the distance
        return cls(x, tau, albedo, emission, field_range, name, "opacity", float(opacity_distance))

    # ------------------------------------------------------------------ validation
    def _validate(self):
        src, x = self._source, self.x
        for k, xk in enumerate(x.tolist()):   # the positions first: the default field_range comes from them
            f = "points[%d].x" % k
            if not math.isfinite(xk):
                raise InputError("%s: %r is not finite" % (_where(src, f), xk))
            if k and not (xk > x[k - 1] and np.float32(xk) > np.float32(x[k - 1])):
                raise InputError("%s: %r is not greater than the previous position %r (positions must be "
                                 "strictly increasing, also in float32)" % (_where(src, f), xk, float(x[k - 1])))
        lo, hi = self.field_range
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise InputError("%s: [%r, %r] must be finite with lo < hi" % (_where(src, "field_range"), lo, hi))
        for k, xk in enumerate(x.tolist()):
            if not lo <= xk <= hi:
                raise InputError("%s: %r lies outside field_range [%r, %r]"
                                 % (_where(src, "points[%d].x" % k), xk, lo, hi))
        for key, arr, lo_v, hi_v in (("tau", self._tau, 0.0, MAX_VALUE), ("albedo", self._albedo, 0.0, 1.0),
                                     ("emission", self._emission, 0.0, MAX_VALUE)):
            bad = ~np.isfinite(arr) | (arr < lo_v) | (arr > hi_v)
            if bad.any():
                k, c = np.argwhere(bad)[0]
                rule = "[0, 1]" if key == "albedo" else "finite and >= 0 (at most MAX_VALUE = %g)" % MAX_VALUE
                raise InputError("%s: %r must be %s" % (_where(src, "points[%d].%s[%d]" % (k, key, c)),
                                                        float(arr[k, c]), rule))

    # ------------------------------------------------------------------ values
    def values(self):
        """Current control values as float64 numpy arrays: dict tau/albedo/emission -> [K, 3]."""
        if self._dr is None:
            return {"tau": self._tau, "albedo": self._albedo, "emission": self._emission}
        return {k: np.asarray(self._dr[k].numpy(), dtype=np.float64).reshape(-1, 3) for k in CHANNELS}

    @property
    def params(self):
        """Dr.Jit control values (mi.TensorXf [K, 3]) by name; enable_grad on them to differentiate."""
        if self._dr is None:
            import mitsuba as mi
            self._dr = {k: mi.TensorXf(v.astype(np.float32)) for k, v in
                        (("tau", self._tau), ("albedo", self._albedo), ("emission", self._emission))}
            self._x_dr = mi.Float(self.x.astype(np.float32))
        return self._dr

    def eval_numpy(self, f):
        """(tau, albedo, emission), each float64 [..., 3], at field values f (numpy)."""
        f = _floats(f, self._source, "f")
        out = []
        for arr in self.values().values():
            out.append(np.stack([np.interp(f, self.x, arr[:, c]) for c in range(3)], axis=-1))
        return tuple(out)

    def eval(self, f, active=True):
        """(sigma_t, albedo, emission) as mi.Spectrum at Dr.Jit field values f (mi.Float).

        Segment [x_i0, x_i1] with i0 the last k <= K-2 such that x_k < f (else 0), i1 = i0 + 1;
        v = (1 - t) v_i0 + t v_i1 with t = clip((f - x_i0) / (x_i1 - x_i0), 0, 1): exact at the
        control points, constant outside. Up to SELECT_CHAIN points the segment is found with a
        chain of selects on width-1 values (no per-lane gathers, ~6x faster on the CPU); above
        that, with dr.binary_search and gathers. Both give identical results.
        """
        import drjit as dr
        import mitsuba as mi
        p, k = self.params, len(self.x)
        if mi.is_spectral:
            check_grey(self.values(), self._source or self.name)
        f = mi.Float(f)
        if k <= SELECT_CHAIN:
            xs = [float(np.float32(v)) for v in self.x]
            pts = {key: [dr.gather(mi.Color3f, p[key].array, mi.UInt32(j)) for j in range(k)] for key in CHANNELS}
            x0, x1 = mi.Float(xs[0]), mi.Float(xs[min(1, k - 1)])
            v0 = {key: pts[key][0] for key in CHANNELS}
            v1 = {key: pts[key][min(1, k - 1)] for key in CHANNELS}
            for j in range(1, k - 1):
                m = xs[j] < f
                x0, x1 = dr.select(m, xs[j], x0), dr.select(m, xs[j + 1], x1)
                for key in CHANNELS:
                    v0[key] = dr.select(m, pts[key][j], v0[key])
                    v1[key] = dr.select(m, pts[key][j + 1], v1[key])
        else:
            x = self._x_dr
            i1 = dr.binary_search(1, k - 1, lambda i: dr.gather(mi.Float, x, i, active) < f)
            i0 = i1 - 1
            x0, x1 = dr.gather(mi.Float, x, i0, active), dr.gather(mi.Float, x, i1, active)
            v0 = {key: dr.gather(mi.Color3f, p[key].array, i0, active) for key in CHANNELS}
            v1 = {key: dr.gather(mi.Color3f, p[key].array, i1, active) for key in CHANNELS}
        t = dr.zeros(mi.Float, dr.width(f)) if k == 1 else dr.clip((f - x0) / (x1 - x0), 0.0, 1.0)
        return tuple(to_spectrum((1.0 - t) * v0[key] + t * v1[key]) for key in CHANNELS)

    def max_over(self, fmin, fmax):
        """Exact per-channel maximum of tau over field intervals [fmin, fmax] (numpy, broadcast) -> [..., 3]."""
        fmin = np.asarray(fmin, dtype=np.float64)
        fmax = np.asarray(fmax, dtype=np.float64)
        tau = self.values()["tau"]
        m = np.maximum(self.eval_numpy(fmin)[0], self.eval_numpy(fmax)[0])
        for xk, tk in zip(self.x, tau):
            inside = ((fmin < xk) & (xk < fmax))[..., None]
            m = np.where(inside, np.maximum(m, tk), m)
        return m

    def channel_range_over(self, fmin, fmax):
        """Exact maximum of tau's spread between its channels, max_k tau_k - min_k tau_k, over field
        intervals [fmin, fmax] (numpy, broadcast) -> [...]. Between control points every tau_k is
        linear, so the spread (a convex maximum minus a concave minimum) is convex there and peaks
        at an interval's end or at a control point inside it."""
        fmin = np.asarray(fmin, dtype=np.float64)
        fmax = np.asarray(fmax, dtype=np.float64)
        tau = np.asarray(self.values()["tau"], np.float64)
        spread = lambda t: np.max(t, axis=-1) - np.min(t, axis=-1)
        m = np.maximum(spread(self.eval_numpy(fmin)[0]), spread(self.eval_numpy(fmax)[0]))
        for xk, sk in zip(self.x, spread(tau)):
            m = np.where((fmin < xk) & (xk < fmax), np.maximum(m, sk), m)
        return m

    def rescaled(self, field_range):
        """A copy whose positions are mapped linearly from self.field_range onto ``field_range``."""
        lo, hi = self.field_range
        nlo, nhi = float(field_range[0]), float(field_range[1])
        x = nlo + (self.x - lo) * ((nhi - nlo) / (hi - lo))
        v = self.values()
        return TransferFunction(x, v["tau"], v["albedo"], v["emission"], (nlo, nhi), self.name,
                                self.unit, self.opacity_distance, self._source)

    # ------------------------------------------------------------------ JSON (optical_models.io.transfer_json)
    @classmethod
    def from_dict(cls, d, source="", max_points=None):
        """Build from the JSON structure described in the module docstring."""
        f = transfer_json.parse_dict(d, source, max_points)
        tau = opacity_to_extinction(f["values"], f["opacity_distance"]) if f["unit"] == "opacity" else f["values"]
        return cls(f["x"], tau, f["albedo"], f["emission"], f["field_range"], f["name"], f["unit"],
                   f["opacity_distance"], source, max_points)

    def to_dict(self):
        v = self.values()
        d = {"name": self.name, "field_range": list(self.field_range), "unit": self.unit}
        if self.unit == "opacity":
            d["opacity_distance"] = self.opacity_distance
        key = "alpha" if self.unit == "opacity" else "tau"
        pts = []
        for k, xk in enumerate(self.x):
            t = v["tau"][k]
            t = extinction_to_opacity(t, self.opacity_distance) if self.unit == "opacity" else t
            pts.append({"x": float(xk), key: _compact(t), "albedo": _compact(v["albedo"][k]),
                        "emission": _compact(v["emission"][k])})
        d["points"] = pts
        return d

    def dumps(self):
        """The JSON text (what ``to_json`` writes; accepted by the dvr medium's transfer_function)."""
        return transfer_json.dumps(self.to_dict())

    @classmethod
    def loads(cls, text, source="<json text>", max_points=None):
        return cls.from_dict(transfer_json.loads(text, source), source, max_points)

    @classmethod
    def from_json(cls, path, max_points=None):
        path = pathlib.Path(os.fsdecode(path))
        return cls.loads(transfer_json.read_text(path, max_points), path.name, max_points)

    def to_json(self, path):
        """Write atomically and verified (``optical_models.io.transfer_json.write``)."""
        transfer_json.write(path, self.to_dict())

    @classmethod
    def preset(cls, name, field_range=None):
        """A shipped preset (optical_models/presets/NAME.json), optionally rescaled onto field_range."""
        tf = cls.from_json(transfer_json.preset_path(PRESET_DIR, name, list_presets()))
        return tf.rescaled(field_range) if field_range is not None else tf

    @classmethod
    def for_volume(cls, vol, target_depth=5.0):
        """A transfer function for a one-channel volume (``vol.data`` [z, y, x], ``vol.spacing``).

        The dataset preset its file is named after (``bucky_32x32x32_uint8.raw`` -> ``bucky``;
        positions mapped onto [0, 1] when ``vol.data_range`` says the data were normalized),
        otherwise ``from_histogram``.
        """
        data = np.asarray(vol.data)
        data = data[..., 0] if data.ndim == 4 and data.shape[3] == 1 else data
        name = os.path.basename(getattr(vol, "path", None) or "") or "<array>"
        if data.ndim != 3:
            raise InputError("%s: field 'data': shape %s; a transfer function needs a one-channel volume"
                             % (name, data.shape))
        match = [n for n in list_presets() if not n.startswith("ct_") and name.startswith((n + "_", n + "."))]
        if not match:
            return cls.from_histogram(data, vol.spacing, target_depth, name=name)
        tf = cls.preset(max(match, key=len))
        if getattr(vol, "data_range", None) is not None:
            lo, hi = vol.data_range
            a, b = tf.field_range
            tf = tf.rescaled(((a - lo) / (hi - lo), (b - lo) / (hi - lo)))
        return tf

    @classmethod
    def from_histogram(cls, data, spacing=(1.0, 1.0, 1.0), target_depth=5.0, name="histogram"):
        """Automatic transfer function for a scalar field ``data`` [z, y, x].

        Control points at the minimum, the 50th, 90th and 99th percentiles and the maximum
        (duplicates merged): the lower half of the voxels (the background) is invisible, tau rises
        to 0.1, 0.5 and 1 (relative), emission goes blue -> cyan -> yellow -> red. tau is scaled
        so that the 99th percentile of the optical depth of axis-aligned rays through the volume
        (world extent = sizes * spacing) is ``target_depth``.
        """
        data = np.asarray(data, dtype=np.float64)
        lo, hi = float(data.min()), float(data.max())
        if not hi > lo:
            raise InputError("%s: field 'data': constant value %r; no transfer function can show structure"
                             % (name, lo))
        q50, q90, q99 = np.percentile(data, [50, 90, 99])
        pts = {}
        for x, t, c, a in ((lo, 0.0, [0.2, 0.3, 1.0], 0.5), (q50, 0.0, [0.2, 0.3, 1.0], 0.5),
                           (q90, 0.1, [0.3, 0.8, 1.0], 0.6), (q99, 0.5, [1.0, 0.85, 0.3], 0.7),
                           (hi, 1.0, [1.0, 0.35, 0.2], 0.8)):
            pts[float(np.float32(x))] = (float(x), t, c, a)   # later (denser) points win on ties
        rows = [pts[k] for k in sorted(pts)]
        x = [r[0] for r in rows]
        rel = cls(x, [r[1] for r in rows], [r[3] for r in rows], [r[2] for r in rows], (lo, hi), name)
        scale = target_depth / optical_depth_percentile(rel, data, spacing)
        return cls(x, [r[1] * scale for r in rows], [r[3] for r in rows], [r[2] for r in rows], (lo, hi), name)

    @classmethod
    def resolve(cls, spec):
        """A TransferFunction from a path, JSON text or preset name (what the dvr medium accepts)."""
        if isinstance(spec, TransferFunction):
            return spec
        spec = str(spec)
        if spec.lstrip().startswith("{"):
            return cls.loads(spec, "transfer_function (JSON text)")
        if os.path.exists(spec) or spec.endswith(".json"):
            return cls.from_json(spec)
        return cls.preset(spec)

    def __repr__(self):
        return "TransferFunction(%r, %d points, field_range=%s)" % (self.name, len(self.x), self.field_range)


def optical_depth_percentile(tf, data, spacing=(1.0, 1.0, 1.0), q=99.0):
    """q-th percentile of the optical depth (largest channel of tau) of the axis-aligned rays
    through every voxel column of ``data`` [z, y, x], with voxel sides ``spacing`` (sx, sy, sz)."""
    tau = tf.eval_numpy(np.asarray(data))[0].max(axis=-1)
    sx, sy, sz = spacing
    depth = [tau.sum(axis=0) * sz, tau.sum(axis=1) * sy, tau.sum(axis=2) * sx]
    return float(np.percentile(np.concatenate([d.ravel() for d in depth]), q))


def list_presets():
    """Names of the shipped presets."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.json"))


def to_spectrum(c):
    """An RGB mi.Color3f as mi.Spectrum: rgb as is, mono its luminance, spectral its (grey) first channel."""
    import mitsuba as mi
    if mi.is_rgb:
        return c
    if mi.is_monochromatic:
        return mi.Spectrum(mi.luminance(c))
    return mi.Spectrum(c[0])


def check_grey(arrays, source):
    """Spectral variants take RGB values (arrays [..., 3]) only when r = g = b (no spectral upsampling)."""
    import mitsuba as mi
    for key, arr in arrays.items():
        arr = np.asarray(arr)
        if not np.all((arr[..., 0] == arr[..., 1]) & (arr[..., 1] == arr[..., 2])):
            raise InputError("%s: '%s' is coloured, but the spectral variant %s takes only grey (r = g = b) "
                             "values; use an rgb or mono variant" % (source, key, mi.variant()))
