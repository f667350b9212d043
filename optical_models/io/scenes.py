"""Scenes and plugins by file and by name, with Mitsuba's errors turned into one-line InputErrors.

``MODELS`` is the table of the project's integrators (Max's ladder, DESIGN.md) with one line
each; ``available_models()`` says which are registered for the current variant;
``load_scene`` reads a scene XML and ``make_integrator`` builds an integrator by name.
Mitsuba's error texts keep their cause in the one line: the nested line of an
``<include>``, the list of unused ``-D`` parameters, the ``.vol`` file a gridvolume
could not read (Mitsuba says only "Invalid volume file!"); an XML nested too deeply
(Mitsuba's parser crashed) or a film of width or height 0 is refused before Mitsuba reads it.
"""
import os
import pathlib
import re

from optical_models.errors import InputError
from optical_models.io.files import regular_file

MODELS = {
    "dvr_absorption": "absorption only: background through black smoke, I = I0*T",
    "dvr_emission": "emission only: I = I0 + integral of g = C*tau, no attenuation",
    "dvr_emission_absorption": "emission + absorption: I = I0*T(0,D) + integral g*T(s,D)",
    "dvr_single_scatter": "single scattering (eq12-14), shadows=true adds shadow feelers",
    "dvr_multiple_mc": "multiple scattering, unbiased Monte Carlo of eq15 (null-collision tracking)",
    "dvr_zonal": "multiple scattering, zonal method (eq16) on the grid, isotropic",
    "dvr_discrete_ordinates": "multiple scattering, discrete ordinates S_N sweeps on the grid",
    "dvr_pn": "multiple scattering, spherical harmonics P-N on the grid",
    "dvr_auto": "picks the cheapest rung whose estimated error is within `tolerance`",
}
REFERENCE_INTEGRATORS = ("volpath", "prbvolpath")


def plugin_exists(name):
    import mitsuba as mi
    try:
        mi.load_dict({"type": name})
        return True
    except RuntimeError as e:
        if "not found" in str(e):
            return False
        return True   # exists but needs parameters


def available_models():
    return [m for m in MODELS if plugin_exists(m)]


def check_integrator(name):
    if not plugin_exists(name):
        known = ", ".join(available_models() + list(REFERENCE_INTEGRATORS))
        raise InputError("integrator %r: unknown integrator or model (known: %s)" % (name, known))


def mitsuba_text(text):
    """One line from a Mitsuba error: source tags dropped, a nested cause (the last line) kept."""
    lines = [re.sub(r"^\[[^\]]*\]\s*", "", line.strip()) for line in text.strip().splitlines() if line.strip()]
    if not lines:
        return ""
    if len(lines) > 1 and lines[0].endswith(":"):
        rest = lines[1:]
        if all(line.startswith("- ") for line in rest):   # "Found unused parameters:" and its list
            return "%s %s" % (lines[0], ", ".join(line[2:] for line in rest))
        return rest[-1]
    return lines[0]


def mitsuba_error(e, where):
    """An InputError for a Mitsuba RuntimeError (an InputError raised inside a plugin keeps its text)."""
    text = str(e).strip()
    if "InputError: " in text:
        msg = text.rsplit("InputError: ", 1)[1].strip().splitlines()[0]
    else:
        msg = mitsuba_text(text)
    return InputError("%s: %s" % (where, msg))


def _named_files(path, defines, pattern=r"[^\"']+"):
    """The files a scene XML names in a value="..." or filename="..." attribute (relative to its folder)."""
    text = path.read_text(errors="replace")
    for name, value in (defines or {}).items():
        text = text.replace("$" + name, str(value))
    for filename in re.findall(r"(?:value|filename)\s*=\s*[\"'](%s)[\"']" % pattern, text):
        yield pathlib.Path(filename) if os.path.isabs(filename) else path.parent / filename


def _check_named_files(path, defines):
    """Refuse a FIFO, device or directory named as a file (Mitsuba would block in open() or read forever)."""
    import stat
    for full in _named_files(path, defines):
        try:
            mode = os.stat(full).st_mode
        except (OSError, ValueError):
            continue   # not a file name, or missing: Mitsuba says which
        if not stat.S_ISREG(mode) and not stat.S_ISDIR(mode):
            raise InputError("%s: %s is not a regular file (a FIFO or a device)" % (path, full))


MAX_XML_DEPTH = 100   # element nesting a scene XML may have (Mitsuba's recursive parser crashed at 20000)


def _check_structure(path):
    """Refuse, before Mitsuba parses it, an XML nested deeper than ``MAX_XML_DEPTH``, a film whose
    literal width or height is < 1 (Mitsuba reports only a field of view out of range) and a medium's
    rgb sigma_t < 0 or albedo outside [0, 1] (Mitsuba names neither; floats are checked
    after loading, by ``app.render.check_scene``). An XML that expat cannot
    parse is left to Mitsuba, which names the line."""
    from xml.parsers import expat
    parser, stack = expat.ParserCreate(), []

    def start(tag, attrs):
        stack.append(tag)
        if len(stack) > MAX_XML_DEPTH:
            raise InputError("%s: line %d: elements nested %d deep, over the limit of %d"
                             % (path, parser.CurrentLineNumber, len(stack), MAX_XML_DEPTH))
        name, value = attrs.get("name"), attrs.get("value", "")
        if tag == "integer" and name in ("width", "height") and stack[-2:-1] == ["film"] \
                and re.fullmatch(r"\s*-?\d+\s*", value) and int(value) < 1:
            raise InputError("%s: line %d: film: field '%s': %s must be >= 1"
                             % (path, parser.CurrentLineNumber, name, value.strip()))
        if tag == "rgb" and name in ("sigma_t", "albedo") and stack[-2:-1] == ["medium"]:
            try:
                numbers = [float(v) for v in re.split(r"[\s,]+", value.strip())]
            except ValueError:
                return   # a $parameter, or left to the medium
            bad = [v for v in numbers if not v >= 0 or (name == "albedo" and v > 1)]
            if bad:   # Mitsuba's homogeneous medium said only "Invalid RGB reflectance value"
                raise InputError("%s: line %d: medium: field '%s': %s must be %s"
                                 % (path, parser.CurrentLineNumber, name, value.strip(),
                                    "in [0, 1]" if name == "albedo" else "finite and >= 0"))
    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    try:
        with open(path, "rb") as f:
            parser.ParseFile(f)
    except expat.ExpatError:
        pass


def _bad_vol_file(path, defines):
    """The error of the first .vol file named in a scene XML whose header does not read, or None."""
    from optical_models.io.volume_formats import read_vol_header
    for full in _named_files(path, defines, r"[^\"']+\.vol"):
        try:
            read_vol_header(full.name, str(full))
        except InputError as err:
            return err
    return None


def load_scene(path, defines=None):
    """Load a Mitsuba scene XML; ``defines`` maps $name parameters to values."""
    import mitsuba as mi
    path = regular_file(path, "scene file")
    _check_structure(path)
    _check_named_files(path, defines)
    try:
        return mi.load_file(str(path), **(defines or {}))
    except RuntimeError as e:
        bad = _bad_vol_file(path, defines) if "Invalid volume file" in str(e) else None
        if bad is not None:
            raise InputError("%s: cannot load scene: %s" % (path, bad)) from None
        if "Found unused parameters" in str(e):
            raise InputError("%s: cannot load scene: %s (a -D names no $parameter of the scene)"
                             % (path, mitsuba_text(str(e)))) from None
        raise mitsuba_error(e, "%s: cannot load scene" % path) from None


def make_integrator(name, params=None):
    import mitsuba as mi
    check_integrator(name)
    try:
        return mi.load_dict(dict({"type": name}, **(params or {})))
    except RuntimeError as e:
        raise mitsuba_error(e, "integrator %r" % name) from None
