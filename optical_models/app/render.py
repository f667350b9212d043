"""Load scenes, render them with progress, and know which models exist.

``MODELS`` is the table of the project's integrators (Max's ladder, DESIGN.md)
with one line each; ``available_models()`` says which are registered for the
current variant. Rendering with many samples is split into passes with a
progress bar; passes use distinct seeds and are averaged, which equals one
render with the total sample count in expectation.
"""
import pathlib
import re
import time

import numpy as np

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


def _input_error_in(e):
    """The InputError that caused a (wrapped) Mitsuba/Dr.Jit exception, if any."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, InputError):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def render(scene, integrator=None, spp=None, seed=0, progress=True, pass_budget_s=2.0):
    """Render the scene's first sensor; see ``_render``. An InputError raised by a plugin
    during rendering (wrapped by Dr.Jit's custom operation) is re-raised as itself."""
    try:
        return _render(scene, integrator, spp, seed, progress, pass_budget_s)
    except Exception as e:
        cause = _input_error_in(e)
        if cause is None or cause is e:
            raise
        raise InputError(str(cause)) from None


def _render(scene, integrator, spp, seed, progress, pass_budget_s):
    """Render the scene's first sensor; returns (image [h,w,C] float32, seconds).

    With a progress bar when the estimated total time exceeds a few seconds.
    """
    import drjit as dr
    import mitsuba as mi
    sensor = scene.sensors()[0]
    total = int(spp or sensor.sampler().sample_count())
    if total < 1:
        raise InputError("spp: %r is not a positive sample count" % spp)
    t0 = time.perf_counter()
    first = min(total, 4)
    acc = np.array(mi.render(scene, integrator=integrator, spp=first, seed=seed), np.float64) * first
    done, elapsed = first, time.perf_counter() - t0
    if done < total:
        per_spp = elapsed / done
        chunk = int(max(1, min(total - done, pass_budget_s / max(per_spp, 1e-9))))
        bar = None
        if progress and per_spp * (total - done) > 3.0:
            from tqdm import tqdm
            bar = tqdm(total=total, initial=done, unit="spp", desc="render", leave=False)
        while done < total:
            k = min(chunk, total - done)
            img = mi.render(scene, integrator=integrator, spp=k, seed=seed + done)
            acc += np.array(img, np.float64) * k
            done += k
            if bar:
                bar.update(k)
        if bar:
            bar.close()
    dr.sync_thread()
    image = (acc / done).astype(np.float32)
    return image, time.perf_counter() - t0
