"""Scenes and plugins by file and by name, with Mitsuba's errors turned into one-line InputErrors.

``MODELS`` is the table of the project's integrators (Max's ladder, DESIGN.md) with one line
each; ``available_models()`` says which are registered for the current variant;
``load_scene`` reads a scene XML and ``make_integrator`` builds an integrator by name.
"""
import pathlib
import re

from optical_models.errors import InputError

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


def mitsuba_error(e, where):
    """An InputError for a Mitsuba RuntimeError (an InputError raised inside a plugin keeps its text)."""
    text = str(e).strip()
    if "InputError: " in text:
        msg = text.rsplit("InputError: ", 1)[1].strip().splitlines()[0]
    else:
        msg = re.sub(r"^\[[^\]]*\]\s*", "", text.splitlines()[0] if text else "")
    return InputError("%s: %s" % (where, msg))


def load_scene(path, defines=None):
    """Load a Mitsuba scene XML; ``defines`` maps $name parameters to values."""
    import mitsuba as mi
    path = pathlib.Path(path)
    if not path.is_file():
        raise InputError("%s: scene file not found" % path)
    try:
        return mi.load_file(str(path), **(defines or {}))
    except RuntimeError as e:
        raise mitsuba_error(e, "%s: cannot load scene" % path) from None


def make_integrator(name, params=None):
    import mitsuba as mi
    check_integrator(name)
    try:
        return mi.load_dict(dict({"type": name}, **(params or {})))
    except RuntimeError as e:
        raise mitsuba_error(e, "integrator %r" % name) from None
