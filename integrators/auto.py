"""``dvr_auto``: renders with, and how it picks, the model: the cheapest rung of Max's ladder whose
predicted error against full multiple scattering (eq15) is within tolerance.

Error of an image x against the multiple-scattering image y is the relative
L2 error  e(x) = ||x - y||_2 / ||y||_2  over all pixels and channels.

1. Exact screens (no rendering): a scene with no emitters has nothing to
   scatter, and a medium of albedo 0 scatters nothing; in both cases
   emission + absorption *is* eq15, so ``dvr_emission_absorption`` is exact.
2. Probe: at low resolution (``probe_size`` pixels on the long side) render
   ``dvr_multiple_mc`` with two independent seeds, once unbounded (m1, m2)
   and once with max_depth 2 = single scattering with shadows (s1, s2) using
   the *same* seeds, so that d_i = m_i - s_i is a low-variance estimate of
   the multiple-scattering share itself. For independent estimates the inner
   product is an unbiased estimate of the squared norm of their mean, so
       e(dvr_single_scatter)^2     ~ <d1, d2> / <m1, m2>
       e(dvr_emission_absorption)^2 ~ <m1 - x, m2 - x> / <m1, m2>
   (x the emission+absorption image, deterministic). The first rung whose
   prediction is within ``tolerance`` wins; otherwise ``dvr_multiple_mc``.
   The deterministic rungs' own quadrature error is not part of the estimate
   (it is controlled by their step size, and tests hold it far below 1%).
The probe costs a few percent of a full render; the choice and the estimates
are kept in a ``Choice`` for logging.
"""
import contextlib
import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from optical_models.errors import InputError

from .media import optical_properties
from .params import register_integrator


RUNGS = (("dvr_emission_absorption", {}), ("dvr_single_scatter", {"shadows": True}))
FULL = ("dvr_multiple_mc", {"max_depth": -1})


@dataclass
class Choice:
    model: str
    params: dict
    reason: str
    estimates: dict = field(default_factory=dict)   # rung -> predicted relative error

    def __str__(self):
        est = ", ".join("%s %.2g" % (k, v) for k, v in self.estimates.items())
        return "dvr_auto chose %s (%s)%s" % (self.model, self.reason, "; predicted errors: " + est if est else "")


def max_albedo(scene, samples=4096, seed=0):
    """Largest albedo over random points of every medium's boundary shape (exact for constants)."""
    rng = np.random.default_rng(seed)
    best = 0.0
    for shape in scene.shapes():
        medium = shape.interior_medium()
        if medium is None:
            continue
        bbox = shape.bbox()
        lo, hi = np.array(bbox.min), np.array(bbox.max)
        pts = lo + rng.random((samples, 3)) * (hi - lo)
        _, albedo, _ = optical_properties(medium, mi.Point3f(*[mi.Float(pts[:, i]) for i in range(3)]))
        best = max(best, float(np.max(np.array(albedo))))
    return best


def _resized(scene, size):
    """Context manager that renders the first sensor's film at ``size`` on its long side."""

    @contextlib.contextmanager
    def manager():
        params = mi.traverse(scene)
        key = next(k for k in params.keys() if k.endswith("film.size"))
        prefix = key[: -len("size")]
        full, crop = mi.ScalarVector2u(params[key]), mi.ScalarVector2u(params[prefix + "crop_size"])
        offset = mi.ScalarPoint2u(params[prefix + "crop_offset"])
        w, h = int(full[0]), int(full[1])
        s = min(1.0, size / max(w, h))
        small = mi.ScalarVector2u(max(1, round(w * s)), max(1, round(h * s)))
        params[key], params[prefix + "crop_size"], params[prefix + "crop_offset"] = small, small, mi.ScalarPoint2u(0)
        params.update()
        try:
            yield
        finally:
            params[key], params[prefix + "crop_size"], params[prefix + "crop_offset"] = full, crop, offset
            params.update()
    return manager()


def choose(scene, tolerance=0.01, probe_size=32, probe_spp=64, seed=0, rung_params=None):
    """Pick the cheapest adequate rung for ``scene``; returns a ``Choice``."""
    rung_params = rung_params or {}
    if not scene.emitters():
        return Choice(RUNGS[0][0], dict(rung_params), "no emitters: nothing to scatter, exact")
    if max_albedo(scene) == 0.0:
        return Choice(RUNGS[0][0], dict(rung_params), "albedo 0: nothing scatters, exact")

    def render(name, params, spp, s):
        integrator = mi.load_dict(dict({"type": name}, **params))
        return np.array(mi.render(scene, integrator=integrator, spp=spp, seed=s), np.float64)

    with _resized(scene, probe_size):
        m = [render(FULL[0], FULL[1], probe_spp, seed + i) for i in (0, 1)]
        s = [render(FULL[0], dict(FULL[1], max_depth=2), probe_spp, seed + i) for i in (0, 1)]
        x = render(RUNGS[0][0], dict(rung_params), 1, seed)
        norm2 = max(float(np.vdot(m[0], m[1])), 1e-30)
        bias2 = {RUNGS[0][0]: float(np.vdot(m[0] - x, m[1] - x)),
                 RUNGS[1][0]: float(np.vdot(m[0] - s[0], m[1] - s[1]))}
    estimates = {}
    for name, params in RUNGS:
        err = float(np.sqrt(max(bias2[name], 0.0) / norm2))
        estimates[name] = err
        if err <= tolerance:
            return Choice(name, dict(params, **rung_params),
                          "predicted error %.2g <= tolerance %.2g" % (err, tolerance), estimates)
    return Choice(FULL[0], dict(FULL[1]), "no cheaper rung within tolerance %.2g" % tolerance, estimates)


def _checked(props, field, default, integer=False):
    """A parameter of dvr_auto: a finite number > 0 (an integer >= 1 if ``integer``), else one InputError line."""
    value = props.get(field, default)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not number or not math.isfinite(value) or value <= 0 or (integer and value != int(value)):
        raise InputError("integrator dvr_auto: field '%s': %r must be %s" % (
            field, value, "a whole number >= 1" if integer else "a finite number > 0"))
    return int(value) if integer else float(value)


class AutoIntegrator(mi.ad.integrators.common.ADIntegrator):
    r"""The cheapest adequate rung of Max's ladder (``dvr_auto``)

    .. pluginparameters::

     * - tolerance
       - |float|
       - Largest predicted relative L2 error ||x - y|| / ||y|| against full multiple scattering
         y (eq15) a cheaper rung may have, > 0 (Default: 0.01)
     * - probe_size
       - |int|
       - Long side, in pixels, of the probe renders that predict each rung's error, >= 1
         (Default: 32)
     * - probe_spp
       - |int|
       - Samples per pixel of each probe render, >= 1 (Default: 64)
     * - max_depth
       - |int|
       - Read by Mitsuba's base class (>= -1) and not used: the chosen rung has its own
     * - rr_depth
       - |int|
       - Read by Mitsuba's base class (> 0) and not used

    Renders with (forward and adjoint too) whichever of ``dvr_emission_absorption``
    (eq. 3-5), ``dvr_single_scatter`` with shadows (eq. 12-14) and ``dvr_multiple_mc``
    (eq. 15) is the first whose error against eq. 15 is predicted within ``tolerance``.
    No emitters or albedo 0 make emission + absorption exact without a probe; otherwise
    two pairs of independent ``dvr_multiple_mc`` probes (unbounded and max_depth 2, same
    seeds) give unbiased estimates of the squared errors ``<m1 - x, m2 - x> / <m1, m2>``
    (the module docstring derives them). The choice is made once per scene and logged.

    **Where it fails:** the prediction is statistical (probe noise at ``probe_spp``) and
    made at ``probe_size``, so an error concentrated in a few pixels of the full image
    can be missed; the rungs' own quadrature error is not part of it (their step size
    controls it). A scene changed after the first render keeps its first choice.
    """

    def __init__(self, props):
        super().__init__(props)
        self.tolerance = _checked(props, "tolerance", 0.01)
        self.probe_size = _checked(props, "probe_size", 32, integer=True)
        self.probe_spp = _checked(props, "probe_spp", 64, integer=True)
        self.last_choice = None
        self._cache = (None, None)

    def chosen(self, scene):
        if self._cache[0] is not scene:
            with dr.suspend_grad():
                choice = choose(scene, self.tolerance, self.probe_size, self.probe_spp)
            mi.Log(mi.LogLevel.Info, str(choice))
            self.last_choice = choice
            self._cache = (scene, mi.load_dict(dict({"type": choice.model}, **choice.params)))
        return self._cache[1]

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        return self.chosen(scene).render(scene, sensor, seed, spp, develop, evaluate)

    def render_forward(self, scene, params, sensor=0, seed=0, spp=0):
        return self.chosen(scene).render_forward(scene, params, sensor, seed, spp)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        return self.chosen(scene).render_backward(scene, params, grad_in, sensor, seed, spp)

    def to_string(self):
        return "AutoIntegrator[tolerance=%g, choice=%s]" % (
            self.tolerance, self.last_choice.model if self.last_choice else "pending")


def register():
    register_integrator("dvr_auto", AutoIntegrator)
