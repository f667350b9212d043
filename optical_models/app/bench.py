"""``optical-models bench``: error against warm render time for every model on fixed scenes.

For each scene of ``optical_models.app.bench_scenes`` every applicable model is rendered with its
accuracy knob swept (step size for the ray-march rungs, spp for the Monte Carlo
estimators, volpath and dvr_auto, resolution/order for the grid solvers on the smoke),
and each render is scored against a converged reference of the scene's physics:

    error = ||x - ref||_2 / ||ref||_2          (relative L2 over pixels and RGB, the measure
                                                of dvr_auto's tolerance), plus RMSE, relMSE
                                                and PSNR from optical_models.io.metrics.metrics.

Times are warm: every configuration is rendered once first (scene tracing and JIT
compilation, excluded), then timed: mi.render + dr.eval + dr.sync_thread. What the
first render also pays once per scene is recorded beside: a grid solver's solve
(``solve_s``, its iterations and convergence) and dvr_auto's probe (in
``cold_time_s``, its choice in ``choice``).

Two sampling regimes keep pixel-footprint noise (7% relative at 1 spp, 128x128) out
of the quadrature errors:
* ``point`` series (deterministic ray-march rungs, jitter off) render 1 spp with one
  fixed seed, i.e. the same pixel positions as the ``point`` reference, so their error
  is the model + quadrature error alone;
* ``footprint`` series (Monte Carlo: dvr_multiple_mc, volpath, rungs lit by a sky)
  average random pixel positions and are scored against the ``footprint`` reference,
  averaged over many positions (its own noise is estimated from two independent
  halves and drawn as a dotted line: no point can be trusted much below it).

Cheaper rungs whose physics is wrong for the scene (e.g. single scattering in the
dense smoke) converge to a floor: their *model error*, what modelling less costs.

Run:  python -m optical_models.app.bench [--scenes a,b] [--quick] [--size N] [--out-dir DIR]
Writes DIR/results/bench_<scene>.json, DIR/charts/bench_<scene>.png and
DIR/results/bench_summary.md (DIR defaults to this folder).
"""
import argparse
import dataclasses
import json
import os
import pathlib
import sys
import time

import numpy as np

from optical_models.app import bench_scenes
from optical_models.app.bench_report import chart, print_summary, summary_markdown
from optical_models.io import metrics
from optical_models.io.files import atomic_write_text, run_metadata

HERE = pathlib.Path(__file__).resolve().parents[2] / "benchmarks"
POINT_SEED = 7
REPEATS, REPEAT_BELOW_S = 3, 1.0   # renders faster than this are timed REPEATS times, the minimum kept
NO_RR = 10 ** 6                    # rr_depth that switches Russian roulette off
TIMING = ("time_s: warm wall time of mi.render + dr.eval + dr.sync_thread; each configuration is rendered "
          "once first, so scene tracing, JIT compilation and per-scene caches (the light cache) are "
          "excluded; renders under %g s are timed %d times and the minimum is kept (the machine is shared); "
          "cold_time_s: that first render, which includes them" % (REPEAT_BELOW_S, REPEATS))
ERROR = ("relative L2 error ||x - ref|| / ||ref|| over all pixels and RGB channels; rmse, rel_mse and "
         "psnr_db from optical_models.io.metrics.metrics")
GRID_SOLVERS = {"dvr_zonal": ("resolution", (8, 16, 32)),
                "dvr_discrete_ordinates": ("order", (2, 4, 8)),
                "dvr_pn": ("order", (1, 3))}          # P1 and SP3: the orders dvr_pn has


@dataclasses.dataclass
class Series:
    """One curve of a chart: ``model`` with ``params``, ``knob`` taking ``values``.

    target: "point" (1 spp, fixed pixel positions) or "footprint" (random positions);
    role: "physics" (models the scene's physics), "volpath" or "cheaper rung" (a
    model error floor); spp: the fixed spp of step/resolution sweeps.
    """
    label: str
    model: str
    params: dict
    knob: str
    values: tuple
    target: str
    role: str = "physics"
    spp: int = 1

    def configs(self):
        for v in self.values:
            if self.knob == "spp":
                yield v, dict(self.params), int(v)
            else:
                yield v, dict(self.params, **{self.knob: v}), self.spp


@dataclasses.dataclass
class Plan:
    point_ref: tuple      # (model, params) rendered at 1 spp, POINT_SEED; None if no point series
    point_check: dict     # params overriding point_ref's for the self-check (a coarser step)
    footprint_ref: tuple  # (model, params, spp)
    series: list
    skipped: dict
    checks: list = ()     # [(model, params)] run through smoke_checks (superposition, furnace)


def _steps(h0, factors):
    return tuple(float(h0 * f) for f in factors)


def plan(name, h0, quick):
    """The references and series of scene ``name``; ``h0`` is the default step (half a voxel)."""
    q = quick
    mc_spp = (1, 4, 16) if q else (1, 4, 16, 64)
    steps = _steps(h0, (4, 2, 1) if q else (4, 2, 1, 0.5, 0.25))
    no_volpath = {"volpath": "Mitsuba's volpath ignores medium emission, which is this scene's physics"}
    if name == "ct_emission":
        series = [Series("emission+absorption, %s" % rule, "dvr_emission_absorption", {"quadrature": rule},
                         "step_size", steps, "point") for rule in ("riemann", "exact", "linear")]
        series += [Series("multiple MC", "dvr_multiple_mc", {"max_depth": -1}, "spp", mc_spp, "footprint"),
                   Series("absorption only", "dvr_absorption", {"quadrature": "linear"}, "step_size",
                          _steps(h0, (2, 1)), "point", "cheaper rung"),
                   Series("emission only", "dvr_emission", {"quadrature": "linear"}, "step_size",
                          _steps(h0, (2, 1)), "point", "cheaper rung")]
        series.append(_auto_series(mc_spp))
        return Plan(("dvr_emission_absorption", {"quadrature": "linear", "step_size": h0 / 16, "rr_threshold": 0}),
                    {"step_size": h0 / 8},
                    ("dvr_emission_absorption", {"quadrature": "linear", "step_size": h0 / 2}, 32 if q else 256),
                    series, no_volpath)
    if name == "neghip_single":
        ss_steps = _steps(h0, (4, 2, 1) if q else (4, 2, 1, 0.5))
        series = [Series("single scatter, %s" % rule, "dvr_single_scatter", {"quadrature": rule}, "step_size",
                         ss_steps, "point") for rule in ("riemann", "exact", "linear")]
        series += [Series("single scatter, linear, light cache", "dvr_single_scatter",
                          {"quadrature": "linear", "shadow_mode": "cache"}, "step_size", ss_steps, "point"),
                   Series("volpath max_depth=2", "volpath", {"max_depth": 2}, "spp", mc_spp, "footprint",
                          "volpath"),
                   Series("MC max_depth=2", "dvr_multiple_mc", {"max_depth": 2}, "spp", mc_spp, "footprint"),
                   Series("single scatter, unshadowed", "dvr_single_scatter",
                          {"quadrature": "linear", "shadows": False}, "step_size", _steps(h0, (2, 1)), "point",
                          "cheaper rung"),
                   Series("emission+absorption", "dvr_emission_absorption", {"quadrature": "linear"},
                          "step_size", _steps(h0, (1,)), "point", "cheaper rung")]
        series.append(_auto_series(mc_spp))
        return Plan(("dvr_single_scatter", {"quadrature": "linear", "step_size": h0 / 4, "rr_threshold": 0}),
                    {"step_size": h0 / 2},
                    ("dvr_single_scatter", {"quadrature": "linear", "shadow_mode": "cache"}, 32 if q else 256),
                    series, {})
    if name == "smoke_multiple":
        series = [Series("multiple MC", "dvr_multiple_mc", {"max_depth": -1}, "spp", mc_spp, "footprint"),
                  Series("multiple MC, no Russian roulette", "dvr_multiple_mc", {"max_depth": -1, "rr_depth": NO_RR},
                         "spp", mc_spp, "footprint"),
                  Series("volpath", "volpath", {"max_depth": -1}, "spp", (1, 2) if q else (1, 4, 16),
                         "footprint", "volpath"),
                  Series("single scatter (sky sampled)", "dvr_single_scatter",
                         {"quadrature": "linear", "jitter": True}, "spp", (1,) if q else (1, 4), "footprint",
                         "cheaper rung"),
                  Series("emission+absorption", "dvr_emission_absorption", {"quadrature": "linear"}, "spp",
                         (1, 16) if q else (1, 4, 16), "footprint", "cheaper rung")]
        series += _grid_solver_series(q) + [_auto_series(mc_spp)]
        return Plan(None, None, ("dvr_multiple_mc", {"max_depth": -1, "rr_depth": NO_RR}, 64 if q else 1024),
                    series, {}, checks=[("dvr_multiple_mc", {"max_depth": -1, "rr_depth": NO_RR})] +
                    ([] if q else [("dvr_multiple_mc", {"max_depth": -1})]))
    raise ValueError(name)


def _auto_series(spp):
    """dvr_auto at its default tolerance (1%): whichever rung it picks, rendered at ``spp``; its probe
    is paid in the first (cold) render of each configuration, and its choice is recorded per point."""
    return Series("dvr_auto (tolerance 1%)", "dvr_auto", {}, "spp", spp, "footprint")


def _grid_solver_series(quick):
    from optical_models.io.scenes import plugin_exists
    out = []
    for model, (knob, values) in GRID_SOLVERS.items():
        if plugin_exists(model):
            out.append(Series(model, model, {}, knob, values[:2] if quick else values, "footprint", spp=4))
    return out


# ---------------------------------------------------------------- rendering

def _integrator(model, params):
    from optical_models.io.scenes import make_integrator
    return make_integrator(model, params)


def _timed(scene, integrator, spp, seed):
    import drjit as dr
    import mitsuba as mi
    t0 = time.perf_counter()
    img = mi.render(scene, integrator=integrator, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    seconds = time.perf_counter() - t0
    return np.array(img, np.float64)[..., :3], seconds


def _long(scene, integrator, spp, seed):
    from optical_models.app.render import render
    img, seconds = render(scene, integrator=integrator, spp=spp, seed=seed, progress=False)
    return np.asarray(img, np.float64)[..., :3], seconds


def rel_l2(x, ref):
    return metrics.rmse(x, ref) / (metrics.rmse(np.zeros_like(ref), ref) or 1.0)


def score(x, ref):
    return dict(metrics.metrics(x, ref), rel_l2=rel_l2(x, ref), mean=float(np.mean(x)))


def references(scene, p, log):
    """The point and footprint references of plan ``p`` with their self-checks."""
    out = {}
    if p.point_ref is not None:
        model, params = p.point_ref
        ref, seconds = _long(scene, _integrator(model, params), 1, POINT_SEED)
        check, _ = _long(scene, _integrator(model, dict(params, **p.point_check)), 1, POINT_SEED)
        out["point"] = {"model": model, "params": params, "spp": 1, "seed": POINT_SEED, "time_s": seconds,
                        "check_params": p.point_check, "rel_l2_to_check": rel_l2(check, ref), "image": ref}
        log("reference (point): %s %s 1 spp, %.1f s; vs %s: %.2e" % (model, params, seconds, p.point_check,
                                                                     out["point"]["rel_l2_to_check"]))
    model, params, spp = p.footprint_ref
    integ = _integrator(model, params)
    half = max(1, spp // 2)
    a, ta = _long(scene, integ, half, 100_000)
    b, tb = _long(scene, integ, half, 200_000)
    ref = (a + b) / 2
    noise = rel_l2(a, b) / 2   # ||a - b|| / 2 estimates the error of the mean of two halves
    fp = {"model": model, "params": params, "spp": 2 * half, "time_s": ta + tb, "noise_rel_l2": noise}
    if "point" in out:
        # control variate: the fine point reference plus the pixel-footprint correction of the
        # cheaper model, mean over 2*half positions minus its value at the point positions
        at_point, _ = _long(scene, integ, 1, POINT_SEED)
        ref = out["point"]["image"] + (ref - at_point)
        fp["method"] = "point reference + (%s at %d spp - %s at the point positions)" % (model, 2 * half, model)
        fp["rel_l2_to_point"] = rel_l2(out["point"]["image"], ref)
    else:
        fp["method"] = "mean of two independent halves"
    out["footprint"] = dict(fp, image=ref)
    log("reference (footprint): %s %s %d spp, %.1f s; noise estimate %.2e" % (model, params, 2 * half,
                                                                              ta + tb, noise))
    return out


CHECK_SIZE, CHECK_BATCHES = 32, 4


def _batch_mean(scene, integ, spp, seed):
    """Image mean over CHECK_BATCHES independent renders, and its standard error."""
    m = np.array([_long(scene, integ, spp, seed + 1000 * k)[0].mean() for k in range(CHECK_BATCHES)])
    return float(m.mean()), float(m.std(ddof=1) / np.sqrt(len(m)))


def reference_checks(p, quick, log):
    """Superposition (sun only + sky only = both) and furnace (exact 1) tests of ``p.checks``."""
    import mitsuba as mi
    if not p.checks:
        return []
    spp = 8 if quick else 32
    check_scenes = {k: mi.load_dict(v) for k, v in bench_scenes.smoke_checks(CHECK_SIZE).items()}
    out = []
    for model, params in p.checks:
        integ = _integrator(model, params)
        m = {k: _batch_mean(sc, integ, spp, 50_000 + 7919 * i) for i, (k, sc) in enumerate(check_scenes.items())}
        parts, parts_se = m["sun only"][0] + m["sky only"][0], np.hypot(m["sun only"][1], m["sky only"][1])
        both, both_se = m["combined"]
        furnace, furnace_se = m["furnace"]
        entry = {"model": model, "params": params, "size": CHECK_SIZE, "spp": spp, "batches": CHECK_BATCHES,
                 "means": {k: {"mean": v[0], "se": v[1]} for k, v in m.items()},
                 "superposition_rel": (both - parts) / parts,
                 "superposition_z": (both - parts) / float(np.hypot(parts_se, both_se) or 1e-30),
                 "furnace_rel": furnace - 1.0, "furnace_z": (furnace - 1.0) / (furnace_se or 1e-30)}
        out.append(entry)
        log("check %s %s: combined/(sun only + sky only) - 1 = %+.4f (z %+.1f); furnace - 1 = %+.4f (z %+.1f)"
            % (model, params, entry["superposition_rel"], entry["superposition_z"], entry["furnace_rel"],
               entry["furnace_z"]))
    return out


def run_series(scene, s, refs, log, max_points=None):
    """Warm-time and score every configuration of series ``s``; failures are recorded, not raised."""
    from optical_models.errors import InputError
    ref = refs[s.target]["image"]
    points = []
    for i, (value, params, spp) in enumerate(s.configs()):
        if max_points is not None and i >= max_points:
            break
        try:
            integ = _integrator(s.model, params)
            seeds = (POINT_SEED, POINT_SEED) if s.target == "point" else (1, 2)
            _, cold = _timed(scene, integ, spp, seeds[0])           # warm-up: compile, caches
            img, seconds = _timed(scene, integ, spp, seeds[1])
            times = [seconds] + [_timed(scene, integ, spp, seeds[1] + k)[1]
                                 for k in range(1, REPEATS) if seconds < REPEAT_BELOW_S]
            seconds = min(times)
        except (InputError, RuntimeError) as e:
            points.append({"knob": value, "spp": spp, "failed": str(e).splitlines()[0]})
            log("  %-38s %s=%-8g FAILED: %s" % (s.label, s.knob, value, points[-1]["failed"]))
            continue
        points.append(dict({"knob": value, "spp": spp, "time_s": seconds, "time_repeats": len(times),
                            "cold_time_s": cold}, **score(img, ref), **_what_it_did(integ)))
        log("  %-38s %s=%-8.4g time %8.3f s  error %.3e" % (s.label, s.knob, value, seconds,
                                                            points[-1]["rel_l2"]))
    return dict({k: v for k, v in dataclasses.asdict(s).items() if k != "values"}, points=points)


def _what_it_did(integ):
    """A grid solver's solve (time, iterations, convergence: paid in the cold render only, the solution
    is cached per scene) and dvr_auto's choice, for the point's record."""
    out = {}
    solution = getattr(integ, "solution", None)
    if solution is not None:
        out["solve"] = solution.summary()
        out["solve_s"] = float(solution.solve_time)
    if getattr(integ, "last_choice", None) is not None:
        out["choice"] = str(integ.last_choice)
    return out


def bench_metadata(size, quick):
    return run_metadata(sizes=[size, size], quick=quick, timing=TIMING, error=ERROR)


def run_scene(name, size, quick, out_dir, log=print, max_points=None, metadata=None):
    """Benchmark one scene; writes its JSON and chart, returns the result dict. ``metadata``: the run's
    (taken before any scene wrote its results: a later scene would see the tree dirty)."""
    import mitsuba as mi
    from integrators.march import default_step
    from integrators.media import scene_media
    scene = mi.load_dict(bench_scenes.scene_dict(name, size))
    h0 = default_step(scene, scene_media(scene)[0])
    p = plan(name, h0, quick)
    result = dict(metadata or bench_metadata(size, quick), loadavg_start=list(os.getloadavg()), scene=name,
                  description=bench_scenes.SCENES[name], default_step=h0)
    log("== %s (%dx%d): %s" % (name, size, size, bench_scenes.SCENES[name]))
    t0 = time.perf_counter()
    refs = references(scene, p, log)
    result["reference_checks"] = reference_checks(p, quick, log)
    result["series"] = [run_series(scene, s, refs, log, max_points) for s in p.series]
    result["skipped"] = p.skipped
    result["references"] = {k: {kk: vv for kk, vv in r.items() if kk != "image"} for k, r in refs.items()}
    result["wall_s"] = time.perf_counter() - t0
    result["loadavg_end"] = list(os.getloadavg())
    (out_dir / "results").mkdir(parents=True, exist_ok=True)
    (out_dir / "charts").mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "results" / ("bench_%s.json" % name), json.dumps(result, indent=1))
    chart(result, out_dir / "charts" / ("bench_%s.png" % name))
    return result


def run(names, size, quick, out_dir, log=print, max_points=None):
    """Benchmark the scenes ``names``; writes results, charts and results/bench_summary.md."""
    out_dir = pathlib.Path(out_dir)
    metadata = bench_metadata(size, quick)
    results = [run_scene(n, size, quick, out_dir, log, max_points, metadata) for n in names]
    print_summary(results, log)
    atomic_write_text(out_dir / "results" / "bench_summary.md", summary_markdown(results).rstrip("\n"))
    log("wrote %s" % (out_dir / "results" / "bench_summary.md"))
    return results


# ---------------------------------------------------------------- command line

def add_bench_parser(subparsers):
    """Add the ``bench`` subcommand (``func=cmd_bench``) to an argparse ``subparsers``."""
    b = subparsers.add_parser("bench", help="error against warm render time for every model on fixed scenes")
    _add_arguments(b)
    b.set_defaults(func=cmd_bench)
    return b


def _add_arguments(b):
    b.add_argument("--scenes", default=",".join(bench_scenes.SCENES),
                   help="comma-separated scenes (default all: %s)" % ",".join(bench_scenes.SCENES))
    b.add_argument("--quick", action="store_true", help="fewer sweep points, smaller references and images "
                                                        "(about a minute)")
    b.add_argument("--size", type=int, default=None, help="image width = height (default 128, --quick 48)")
    b.add_argument("--out-dir", default=str(HERE), help="folder of results/ and charts/ (default %s)" % HERE)
    b.add_argument("--max-points", type=int, default=None, help="at most this many points per series")


def cmd_bench(args):
    """Run the benchmark described by parsed ``args``; returns the exit status."""
    from optical_models.errors import InputError
    names = [n.strip() for n in args.scenes.split(",") if n.strip()]
    for n in names:
        if n not in bench_scenes.SCENES:
            raise InputError("bench: field '--scenes': %r is not one of %s" % (n, ", ".join(bench_scenes.SCENES)))
    size = args.size or (48 if args.quick else 128)
    if size < 1:
        raise InputError("bench: field '--size': %d is not a positive image size" % size)
    if args.max_points is not None and args.max_points < 1:
        raise InputError("bench: field '--max-points': %d must be >= 1" % args.max_points)
    run(names, size, args.quick, args.out_dir, lambda m: print(m, flush=True), args.max_points)
    return 0


def main(argv=None):
    import optical_models as om
    from optical_models.errors import InputError
    parser = argparse.ArgumentParser(prog="python -m optical_models.app.bench", description=__doc__.split("\n")[0])
    _add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        om.use()
        return cmd_bench(args)
    except InputError as e:
        print("bench: error: %s" % e, file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
