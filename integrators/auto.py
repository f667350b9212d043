"""``dvr_auto``: renders with, and how it picks, the model: the cheapest rung of Max's ladder (or
grid solver) whose predicted error against full multiple scattering (eq15) is within tolerance.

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
3. No rung within tolerance: the cheapest way to reach it. Monte Carlo's noise
   at ``probe_spp`` (e_mc = ||m1 - m2|| / sqrt(2) / ||y||, falling as 1/sqrt(spp),
   bias 0) and its warm probe time per sample (the lesser of two warm renders: one render
   stalled by another process cannot flip the choice) give its cost at the full film,
   t_mc = t_probe/(pixels·spp)·pixels_film·probe_spp·(e_mc/tolerance)². Each grid
   candidate (S4 and S8 at 16 and 32 voxels, ``auto_grid``) has a predicted error
   e_ss·r from the probe's multiply scattered share e_ss and the medium's optical
   depth per cell, structure and anisotropy; those within tolerance are costed as
   solve (cells · directions · iterations) + gather (dvr_single_scatter's time at
   the spp its noise, measured by two 4-spp probes, needs within the rest of the
   tolerance; its time the lesser of two warm ones). The cheapest candidate wins.
The probe costs a few percent of a full render; the choice, the predicted errors
and the costs are kept in a ``Choice`` and logged in one line.
"""
import time
import contextlib
import math
from dataclasses import dataclass, field

import drjit as dr
import mitsuba as mi
import numpy as np

from optical_models.errors import InputError

from . import auto_grid
from .media import optical_properties, scene_media
from .params import register_integrator


RUNGS = (("dvr_emission_absorption", {}), ("dvr_single_scatter", {"shadows": True}))
FULL = ("dvr_multiple_mc", {"max_depth": -1})


@dataclass
class Choice:
    model: str
    params: dict
    reason: str
    estimates: dict = field(default_factory=dict)   # rung or candidate -> predicted relative error
    costs: dict = field(default_factory=dict)       # candidate -> predicted seconds at the tolerance
    note: str = ""                                  # why no grid solver was considered

    def __str__(self):
        est = ", ".join("%s %.2g" % (k, v) for k, v in self.estimates.items())
        cost = ", ".join("%s %.3g s" % (k, v) for k, v in self.costs.items())
        return "dvr_auto chose %s (%s)%s%s%s" % (self.model, self.reason, "; predicted errors: " + est if est else "",
                                                "; predicted cost at the tolerance: " + cost if cost else "",
                                                "; " + self.note if self.note else "")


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


def film_pixels(scene):
    crop = mi.traverse(scene)
    key = next(k for k in crop.keys() if k.endswith("film.crop_size"))
    return int(np.prod(np.array(crop[key])))


def grid_medium(scene):
    """(the one medium a grid solver would solve, whether the lights are grey, "") or (None, None,
    why the grid solvers do not apply); without importing the solvers (JAX: ~10 s cold)."""
    from .grid_scene import DIRECT_EMITTERS, SAMPLED_EMITTERS, refuse_opaque_inside
    media = scene_media(scene)
    if len(media) != 1:
        return None, None, "grid solvers not considered: %d media (they need one)" % len(media)
    grey = True
    for emitter in scene.emitters():
        kind = emitter.class_name()
        if kind not in DIRECT_EMITTERS + SAMPLED_EMITTERS:
            return None, None, "grid solvers not considered: emitter %s" % kind
        values = [np.ravel(np.array(v)) for k, v in mi.traverse(emitter).items() if k.endswith(".value")]
        grey = grey and kind in DIRECT_EMITTERS and all(np.ptp(v) == 0 for v in values)
    try:
        refuse_opaque_inside(scene, media[0], "dvr_auto")
    except InputError as e:
        return None, None, "grid solvers not considered: %s" % e
    return media[0], grey, ""


def choose(scene, tolerance=0.01, probe_size=32, probe_spp=64, seed=0, rung_params=None):
    """Pick the cheapest adequate model for ``scene``; returns a ``Choice``."""
    rung_params = rung_params or {}
    if not scene.emitters():
        return Choice(RUNGS[0][0], dict(rung_params), "no emitters: nothing to scatter, exact")
    if max_albedo(scene) == 0.0:
        return Choice(RUNGS[0][0], dict(rung_params), "albedo 0: nothing scatters, exact")

    def render(name, params, spp, s):
        integrator = mi.load_dict(dict({"type": name}, **params))
        t0 = time.perf_counter()
        image = mi.render(scene, integrator=integrator, spp=spp, seed=s)
        dr.eval(image)
        dr.sync_thread()
        return np.array(image, np.float64), time.perf_counter() - t0

    pixels = film_pixels(scene)
    with _resized(scene, probe_size):
        probe_pixels = film_pixels(scene)
        (m0, _), (m1, t_mc) = (render(FULL[0], FULL[1], probe_spp, seed + i) for i in (0, 1))   # m1 warm
        t_mc = min(t_mc, render(FULL[0], FULL[1], probe_spp, seed + 1)[1])
        s = [render(FULL[0], dict(FULL[1], max_depth=2), probe_spp, seed + i)[0] for i in (0, 1)]
        x = render(RUNGS[0][0], dict(rung_params), 1, seed)[0]
        norm2 = max(float(np.vdot(m0, m1)), 1e-30)
        bias2 = {RUNGS[0][0]: float(np.vdot(m0 - x, m1 - x)),
                 RUNGS[1][0]: float(np.vdot(m0 - s[0], m1 - s[1]))}
        estimates = {}
        for name, params in RUNGS:
            err = float(np.sqrt(max(bias2[name], 0.0) / norm2))
            estimates[name] = err
            if err <= tolerance:
                return Choice(name, dict(params, **rung_params),
                              "predicted error %.2g <= tolerance %.2g" % (err, tolerance), estimates)
        e_mc = float(np.sqrt(np.sum((m0 - m1) ** 2) / 2 / norm2))          # one probe render's noise
        costs = {FULL[0]: t_mc / (probe_pixels * probe_spp) * pixels * probe_spp * (e_mc / tolerance) ** 2}
        medium, _, note = grid_medium(scene)
        grid = {}
        if medium is not None:
            structures = {r: auto_grid.medium_structure(scene, medium, r) for r in auto_grid.RESOLUTIONS}
            for model, params in auto_grid.CANDIDATES:
                structure = structures[params["resolution"]]
                key = "%s order=%d resolution=%d" % (model, params["order"], params["resolution"])
                estimates[key] = auto_grid.predict(estimates[RUNGS[1][0]], structure, auto_grid.phase_g(medium),
                                                   params["order"])
                if estimates[key] < tolerance:
                    grid[key] = (model, params, structure)
        if grid:            # the gather's noise and time: two dvr_single_scatter probes at 4 spp
            (g0, _), (g1, t_ss) = (render(RUNGS[1][0], dict(RUNGS[1][1]), 4, seed + 10 + i) for i in (0, 1))
            t_ss = min(t_ss, render(RUNGS[1][0], dict(RUNGS[1][1]), 4, seed + 11)[1])
            e_g = float(np.sqrt(np.sum((g0 - g1) ** 2) / 2 / norm2))
            per_sample = auto_grid.GATHER_FACTOR * t_ss / (probe_pixels * 4) * pixels
            for key, (model, params, structure) in grid.items():
                budget2 = tolerance ** 2 - estimates[key] ** 2
                spp = max(1.0, 4 * e_g ** 2 / budget2)
                costs[key] = auto_grid.solve_seconds(structure, params["order"]) + per_sample * spp
    best = min(costs, key=costs.get)
    if best == FULL[0]:
        return Choice(FULL[0], dict(FULL[1]), "no cheaper rung or grid solver within tolerance %.2g" % tolerance,
                      estimates, costs, note)
    model, params, _ = grid[best]
    return Choice(model, dict(params), "the cheapest within tolerance %.2g" % tolerance, estimates, costs, note)


def _checked(props, field, default, integer=False):
    """A parameter of dvr_auto: a finite number > 0 (an integer >= 1 if ``integer``), else one InputError line."""
    value = props.get(field, default)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not number or not math.isfinite(value) or value <= 0 or (integer and value != int(value)):
        raise InputError("integrator dvr_auto: field '%s': %r must be %s" % (
            field, value, "a whole number >= 1" if integer else "a finite number > 0"))
    return int(value) if integer else float(value)


class AutoIntegrator(mi.ad.integrators.common.ADIntegrator):
    r"""The cheapest adequate rung of Max's ladder or grid solver (``dvr_auto``)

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
    (the module docstring derives them). When neither cheap rung is within tolerance it
    takes the cheaper of ``dvr_multiple_mc`` at the spp the tolerance needs and a grid
    solver (``dvr_discrete_ordinates`` S4 or S8 at 16 or 32 voxels) whose predicted error
    is within it: solve + gather cost against Monte Carlo's (``integrators.auto_grid``
    states the model and its measurements). The choice is made once per scene and logged
    in one line with every candidate's predicted error and cost.

    **Where it fails:** the prediction is statistical (probe noise at ``probe_spp``) and
    made at ``probe_size``, so an error concentrated in a few pixels of the full image
    can be missed; the rungs' own quadrature error is not part of it (their step size
    controls it). The grid solvers' error and cost are a model fitted to three measured
    scenes (``auto_grid``: where it fails); the costs are for the film's size at the
    tolerance, not for the spp the caller renders with. A scene changed after the first
    render keeps its first choice.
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
