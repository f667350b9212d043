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
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from .media import optical_properties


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


class AutoIntegrator(mi.ad.integrators.common.ADIntegrator):
    def __init__(self, props):
        super().__init__(props)
        self.tolerance = props.get("tolerance", 0.01)
        self.probe_size = props.get("probe_size", 32)
        self.probe_spp = props.get("probe_spp", 64)
        if not self.tolerance > 0:
            raise ValueError("dvr_auto: 'tolerance' must be > 0 (got %r)" % self.tolerance)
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
    mi.register_integrator("dvr_auto", lambda props: AutoIntegrator(props))
