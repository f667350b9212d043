"""Render scenes with progress (loading scenes and integrators by name: ``optical_models.io.scenes``).

Rendering with many samples is split into passes with a progress bar; passes use
distinct seeds and are averaged, which equals one render with the total sample count
in expectation.
"""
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
