"""Transfer-function JSON: reading (with budgets) and writing (atomic, verified).

The format is described in ``optical_models.physics.transfer``; this module
turns a file or a text into the fields ``TransferFunction`` is built from and
back, and knows nothing of the optics. Budgets, checked before the text is
parsed: at most ``MAX_POINTS`` control points (``max_points=``, raised on the
command line with ``--max-tf-points``) and files of at most
``BYTES_PER_POINT`` bytes per allowed point; only regular UTF-8 files are read.
Every malformed value (a boolean, a 400-digit integer, JSON nested too deeply
to parse) is refused in one line naming the file, the field and the value.
"""
import json
import math
import numbers
import os
import pathlib
import re
import stat

import numpy as np

from optical_models.errors import InputError

MAX_POINTS = 4096           # control points a transfer function may have
BYTES_PER_POINT = 256       # file-size budget per allowed point (a pretty-printed point is ~100)
PRESET_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
_HOW_TO_RAISE = "raise it with --max-tf-points (max_points=)"


def where(source, field):
    return "%s: field '%s'" % (source, field) if source else "field '%s'" % field


def max_points(value=None):
    """The point budget: ``value`` if given, else the module's ``MAX_POINTS``."""
    value = MAX_POINTS if value is None else value
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InputError("field 'max_points': %r is not a positive integer" % (value,))
    return int(value)


def check_point_count(k, source, limit=None):
    limit = max_points(limit)
    if k > limit:
        raise InputError("%s: %d control points, over the budget of %d (%s)"
                         % (where(source, "points"), k, limit, _HOW_TO_RAISE))


def number(value, source, field):
    """A JSON number as float (booleans, strings and overflowing integers refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise InputError("%s: %s is not a number" % (where(source, field), _short(value)))
    try:
        return float(value)
    except OverflowError:
        raise InputError("%s: %s overflows a float" % (where(source, field), _short(value))) from None


def rgb(value, source, field):
    """A scalar or [r, g, b] of finite numbers as a float64 array of shape (3,)."""
    if isinstance(value, (list, tuple, np.ndarray)):
        if len(value) != 3:
            raise InputError("%s: %s must be a scalar or 3 values [r, g, b]" % (where(source, field), _short(value)))
        arr = np.array([number(v, source, field) for v in value])
    else:
        arr = np.full(3, number(value, source, field))
    if not np.all(np.isfinite(arr)):
        raise InputError("%s: %s is not finite" % (where(source, field), _short(value)))
    return arr


def _short(value):
    text = repr(value)
    return text if len(text) <= 60 else text[:40] + "... (%d characters)" % len(text)


def read_text(path, limit=None):
    """The text of a transfer-function file (a regular UTF-8 file within the size budget)."""
    path = pathlib.Path(os.fsdecode(path))
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise InputError("%s: cannot read transfer function: not a regular file" % path)
        budget = BYTES_PER_POINT * max_points(limit) + 65536
        if st.st_size > budget:
            raise InputError("%s: cannot read transfer function: %d bytes, over the file budget of %d for %d "
                             "points (%s)" % (path, st.st_size, budget, max_points(limit), _HOW_TO_RAISE))
        return path.read_bytes().decode("utf-8")
    except OSError as e:
        raise InputError("%s: cannot read transfer function: %s" % (path, e.strerror)) from None
    except UnicodeDecodeError as e:
        raise InputError("%s: not UTF-8 text (byte %d is 0x%02x)" % (path, e.start, e.object[e.start])) from None


def loads(text, source):
    """The JSON value of ``text`` (one line naming ``source`` when it does not parse)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError("%s: not valid JSON: %s" % (source, e)) from None
    except RecursionError:
        raise InputError("%s: not valid JSON: nested too deeply" % source) from None
    except ValueError as e:   # Python's limit on the digits of an integer
        raise InputError("%s: not valid JSON: %s" % (source, str(e).splitlines()[0])) from None


def parse_dict(d, source="", limit=None):
    """The fields of a transfer function from its JSON object.

    Returns a dict: ``x`` [K], ``values`` [K, 3] (tau, or alpha when ``unit`` is
    'opacity'), ``albedo`` and ``emission`` [K, 3], ``field_range``, ``name``,
    ``unit`` and ``opacity_distance``.
    """
    if not isinstance(d, dict):
        raise InputError("%s: top level must be a JSON object" % (source or "transfer function"))
    for key in ("field_range", "points"):
        if key not in d:
            raise InputError("%s: missing key" % where(source, key))
    unit = d.get("unit", "extinction")
    if unit not in ("extinction", "opacity"):
        raise InputError("%s: %s must be 'extinction' or 'opacity'" % (where(source, "unit"), _short(unit)))
    fr = d["field_range"]
    if not (isinstance(fr, (list, tuple)) and len(fr) == 2):
        raise InputError("%s: %s must be [lo, hi]" % (where(source, "field_range"), _short(fr)))
    fr = tuple(number(v, source, "field_range") for v in fr)
    distance = None
    if unit == "opacity":
        if "opacity_distance" not in d:
            raise InputError("%s: missing key (required when unit is 'opacity')" % where(source, "opacity_distance"))
        distance = number(d["opacity_distance"], source, "opacity_distance")
        if not (distance > 0 and math.isfinite(distance)):
            raise InputError("%s: %s must be a positive finite length"
                             % (where(source, "opacity_distance"), _short(d["opacity_distance"])))
    pts = d["points"]
    if not isinstance(pts, list) or not pts:
        raise InputError("%s: must be a non-empty list of control points" % where(source, "points"))
    check_point_count(len(pts), source, limit)
    key = "alpha" if unit == "opacity" else "tau"
    x, values, albedo, emission = [], [], [], []
    for k, pt in enumerate(pts):
        f = "points[%d]" % k
        if not isinstance(pt, dict):
            raise InputError("%s: %s must be an object" % (where(source, f), _short(pt)))
        for required in ("x", key):
            if required not in pt:
                raise InputError("%s: missing key (unit is %r)" % (where(source, f + "." + required), unit))
        unknown = set(pt) - {"x", key, "albedo", "emission"}
        if unknown:
            raise InputError("%s: unknown key(s) %s (unit is %r)" % (where(source, f), sorted(unknown), unit))
        x.append(number(pt["x"], source, f + ".x"))
        v = rgb(pt[key], source, f + "." + key)
        if unit == "opacity" and np.any((v < 0) | (v >= 1)):
            raise InputError("%s: %r is outside [0, 1) (alpha = 1 would be infinite extinction)"
                             % (where(source, f + ".alpha"), float(v[(v < 0) | (v >= 1)][0])))
        values.append(v)
        albedo.append(rgb(pt.get("albedo", 0.0), source, f + ".albedo"))
        emission.append(rgb(pt.get("emission", 0.0), source, f + ".emission"))
    name = d.get("name", pathlib.Path(source).stem if source else "transfer_function")
    if not isinstance(name, str):
        raise InputError("%s: %s must be a string" % (where(source, "name"), _short(name)))
    return {"x": x, "values": np.array(values), "albedo": np.array(albedo), "emission": np.array(emission),
            "field_range": fr, "name": name, "unit": unit, "opacity_distance": distance}


def dumps(d):
    """The JSON text of a transfer function's dict: one line per control point."""
    head = ",\n".join(" %s: %s" % (json.dumps(k), json.dumps(v)) for k, v in d.items() if k != "points")
    pts = ",\n".join("  " + json.dumps(p) for p in d["points"])
    return "{\n%s,\n \"points\": [\n%s]}" % (head, pts)


def write(path, d):
    """Write the dict as JSON atomically; the file is re-read and must parse to the same dict."""
    from optical_models.io.files import atomic_write_text
    text = dumps(d)

    def verify(tmp):
        if json.loads(tmp.read_text(encoding="utf-8")) != json.loads(text):
            raise ValueError("the JSON read back differs")
    atomic_write_text(path, text, verify)


def preset_path(folder, name, available):
    """The preset file ``folder/NAME.json``; names with a path (``../x``) or unknown names are refused."""
    if not isinstance(name, str) or not PRESET_NAME.match(name):
        raise InputError("transfer function preset %s is not a preset name (letters, digits, _ . -; "
                         "available: %s)" % (_short(name), ", ".join(available)))
    path = pathlib.Path(folder) / (name + ".json")
    if not path.is_file():
        raise InputError("transfer function preset %r not found; available: %s" % (name, ", ".join(available)))
    return path
