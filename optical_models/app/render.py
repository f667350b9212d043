"""Render scenes with progress (loading scenes and integrators by name: ``optical_models.io.scenes``).

Rendering is split into passes with a progress bar; passes use distinct seeds and
are averaged, which equals one render with the total sample count in expectation.
The split depends on the sample count and the film size only, never on time, so a
seed gives the same image on every run and machine, serial or batch: the first pass
has 1 spp (it pays the kernel compile and any grid solve), the second up to 4, every
later one at most ``pass_rays`` (``PASS_RAYS``, 2^20) camera samples, so that SIGINT,
which Python can only raise between passes, is answered within one pass (a few
seconds on a 2-core CPU for the multiple-scattering rung). The second pass's time
gives an estimate: above ``max_hours`` (default ``MAX_RENDER_HOURS``, raised with
``--max-render-hours``) the render is refused, above ten minutes the estimate is
printed (also with ``-q``).

``check_scene`` runs before any pass: a sensor, a film of at least 1x1 and at most
``MAX_PIXELS`` (``--max-pixels``), a sample count >= 1, and Mitsuba's own media
(``homogeneous``, ``heterogeneous``) with finite values (sigma_t >= 0, albedo in
[0, 1], scale finite and >= 0), refused in the same one line as the ``dvr`` medium.
"""
import sys
import time

import numpy as np

from optical_models.errors import InputError
from optical_models.io.scenes import (MODELS, REFERENCE_INTEGRATORS, available_models,  # noqa: F401 (render's API)
                                      check_integrator, load_scene, make_integrator, mitsuba_error, plugin_exists)


def _input_error_in(e):
    """The InputError that caused a (wrapped) Mitsuba/Dr.Jit exception, if any."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, InputError):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


MAX_RENDER_HOURS = 2.0      # estimated render time above which a render is refused
MAX_PIXELS = 8192 * 8192    # film pixels above which a render is refused
WARN_SECONDS = 600.0        # estimated render time above which the estimate is printed
PASS_RAYS = 1 << 20         # camera samples (spp x pixels) of a pass after the second


def check_scene(scene, where="scene", max_pixels=None, sensor=None):
    """Refuse a scene that cannot render: no sensor, an empty or huge film, bad values in Mitsuba's media."""
    import mitsuba as mi
    from optical_models.plugins.medium import DVRMedium, validate_values
    if sensor is None and not scene.sensors():
        raise InputError("%s: the scene has no sensor (add a <sensor> with a <film>)" % where)
    w, h = (int(n) for n in (sensor or scene.sensors()[0]).film().crop_size())
    if min(w, h) < 1:
        raise InputError("%s: film size %dx%d is empty; width and height must be >= 1" % (where, w, h))
    limit = MAX_PIXELS if max_pixels is None else max_pixels
    if w * h > limit:
        raise InputError("%s: film size %dx%d has %d pixels, over the budget of %d (raise it with --max-pixels)"
                         % (where, w, h, w * h, limit))
    media = {}
    for shape in scene.shapes():
        for medium in (shape.interior_medium(), shape.exterior_medium()):
            if medium is not None and not isinstance(medium, DVRMedium):
                media[id(medium)] = medium
    for medium in media.values():
        label = "%s: medium '%s' (%s)" % (where, medium.id() or "<no id>", medium.class_name())
        params = mi.traverse(medium)
        for key in params.keys():
            quantity = key.split(".")[0]
            if quantity == "scale" or (quantity in ("sigma_t", "albedo") and key.endswith((".data", ".value"))):
                value = params[key]
                values = np.asarray(value.numpy() if hasattr(value, "numpy") else value, np.float64)
                validate_values(quantity, values if values.ndim == 4 else np.atleast_1d(values).ravel(), label)


def render(scene, integrator=None, spp=None, seed=0, progress=True, pass_rays=PASS_RAYS, max_hours=None,
           max_pixels=None, where="scene", sensor=None):
    """Render ``sensor`` (default: the scene's first); see ``_render``. An InputError raised by a plugin
    during rendering (wrapped by Dr.Jit's custom operation) is re-raised as itself.
    ``where`` names the scene (its file) in error messages."""
    try:
        check_scene(scene, where, max_pixels, sensor)
        return _render(scene, integrator, spp, seed, progress, pass_rays,
                       MAX_RENDER_HOURS if max_hours is None else max_hours, where, sensor or scene.sensors()[0])
    except Exception as e:
        cause = _input_error_in(e)
        if cause is None:
            raise
        text = str(cause)   # a plugin's refusal during rendering names the plugin; the scene's file too
        if where not in text:
            raise InputError("%s: %s" % (where, text)) from None
        if cause is e:
            raise
        raise InputError(text) from None


def _render(scene, integrator, spp, seed, progress, pass_rays, max_hours, where, sensor):
    """Render ``sensor``; returns (image [h,w,C] float32, seconds).

    With a progress bar when the estimated total time exceeds a few seconds.
    """
    import drjit as dr
    import mitsuba as mi
    if spp is not None and (isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or spp < 1):
        raise InputError("spp: %r is not a positive sample count" % (spp,))
    total = int(spp or sensor.sampler().sample_count())
    if total < 1:
        raise InputError("%s: sampler: sample_count %d is not a positive sample count (set it >= 1, or pass --spp)"
                         % (where, total))

    def samples(k, done):   # k samples per pixel with their own seed, weighted by k
        return np.array(mi.render(scene, sensor=sensor, integrator=integrator, spp=k, seed=seed + done),
                        np.float64) * k

    w, h = (int(n) for n in sensor.film().crop_size())
    chunk = max(1, int(pass_rays) // (w * h))
    t0 = time.perf_counter()
    acc, done = samples(1, 0), 1   # 1 spp: the kernel compile (and a grid solve) in the shortest pass
    if done < total:   # a short warm pass gives the estimate
        k = min(total - done, 4, chunk)
        t1 = time.perf_counter()
        acc += samples(k, done)
        done, per_spp = done + k, (time.perf_counter() - t1) / k
    if done < total:
        estimate = per_spp * total
        if estimate > max_hours * 3600:
            raise InputError("spp: %d samples per pixel would take about %.3g h (%.3g s per sample measured), over "
                             "the limit of %g h (raise it with --max-render-hours)"
                             % (total, estimate / 3600, per_spp, max_hours))
        if estimate > WARN_SECONDS:
            print("optical-models: warning: %d spp will take about %.0f s (%.3g s per sample)"
                  % (total, estimate, per_spp), file=sys.stderr)
        bar = None
        if progress and per_spp * (total - done) > 3.0:
            from tqdm import tqdm
            bar = tqdm(total=total, initial=done, unit="spp", desc="render", leave=False)
        while done < total:
            k = min(chunk, total - done)
            acc += samples(k, done)
            done += k
            if bar:
                bar.update(k)
        if bar:
            bar.close()
    dr.sync_thread()
    image = (acc / done).astype(np.float32)
    return image, time.perf_counter() - t0
