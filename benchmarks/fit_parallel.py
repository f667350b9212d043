"""Data-parallel fitting benchmark: ``python -m benchmarks.fit_parallel``.

The same fit (an 8^3 extinction grid seen by an orbit of VIEWS views of SIZE^2 pixels,
dvr_emission_absorption, Adam for STEPS steps) run in one process (serial) and with
``workers`` = 1 and 2 Ray actors, side by side in one process: each repeat runs the three in a
rotated order, so that a change of machine load falls on all of them alike. Ray itself is
started once, before the clock (its start is reported separately).

Reported per configuration (medians over the repeats, with min and max):

- ``step_s``: a steady-state step (``optimise_s - first_step_s``) / (steps - 1): parameters
  out, every block's loss and gradient back, Adam's update;
- ``wall_s``: the whole ``fit()`` call (for workers: actor start, scene build and kernel
  compilation in the actors included);
- ``overhead``: step_s(workers) / step_s(serial) - 1 within the same repeat, the per-step cost
  of the split (target <= 15% for workers=1; on 2 cores workers=2 shares the same 2 cores);
- ``round_trip_s``: the split's own cost without the renders, measured alone: the two calls of
  an Adam step (loss, then gradient) to ``workers`` echo actors, with the step's payload (the
  parameters out, a scalar and a gradient back), ``ray.put`` and the driver-side sum included;
  ``round_trip_share`` is it over the serial step.
  At a high machine load the step ratios above mix this cost with how the OS schedules one
  process of 2 threads against 1-2 actor processes; the round trip bounds the split's share.

The fits must agree: the largest relative difference of the loss histories from the serial
one is recorded. Writes benchmarks/results/fit_parallel.json (with the run metadata: machine,
load average at start and end, commit) and prints a table.
"""
import argparse
import dataclasses
import os
import statistics
import time

import numpy as np

from benchmarks.common import write_results

VIEWS = 32
SIZE = 16
STEPS = 6
REPEATS = 3
CONFIGS = (None, 1, 2)     # workers: None = one process


def problem(om, views, size):
    """(scene dict, sensor dicts, target images) of the benchmark fit."""
    from optical_models.fitting import views as V
    from optical_models.fitting.bridge import SceneRenderer
    from optical_models.fitting.fit import resolve_keys
    import mitsuba as mi
    vol = om.default_volume().normalized()
    vol = dataclasses.replace(vol, data=vol.data[::4, ::4, ::4] * 0.3, spacing=(4.0, 4.0, 4.0))
    scene = om.scene_for_volume(vol, model="dvr_emission_absorption", width=size, height=size, spp=1,
                                integrator_params={"rr_threshold": 0.0})
    sensors = V.orbit_sensor_dicts(vol, V.orbit_views(views, elevation_deg=20.0), size, size, 1)
    loaded, loaded_sensors = V.load_views(scene, sensors)
    key, = resolve_keys(mi.traverse(loaded), ["sigma_t"])
    serial = SceneRenderer(loaded, [key], loaded_sensors)
    return scene, sensors, list(serial.render(serial.values(), 0))


def one_fit(F, scene, sensors, targets, workers, steps):
    t = time.perf_counter()
    r = F.fit(scene, targets, sensors, params={"sigma_t": 0.05}, optimiser="adam", learning_rate=0.05,
              max_steps=steps, progress=False, workers=workers)
    wall = time.perf_counter() - t
    steady = (r.timings["optimise_s"] - r.timings["first_step_s"]) / (r.timings["steps"] - 1)
    return {"wall_s": wall, "step_s": steady, "setup_s": r.timings["setup_s"],
            "first_step_s": r.timings["first_step_s"], "steps": r.timings["steps"],
            "renders": r.timings["renders"], "history": [h["loss"] for h in r.history],
            "loadavg": list(os.getloadavg())}


class Echo:
    """An actor answering ``ViewActor``'s loss and gradient calls without rendering."""

    def loss(self, values, seed, spp, loss, scale):
        return 0.0

    def gradient(self, values, seed, spp, loss, scale):
        import numpy as np
        return {k: np.zeros_like(v) for k, v in values.items()}


def round_trip(workers, repeats=40):
    """Median seconds of one Adam step's two calls (loss, gradient) to ``workers`` echo actors."""
    import ray
    from optical_models import cluster
    from optical_models.fitting.parallel import ViewPool
    actors = [ray.remote(Echo).options(**cluster.worker_options(workers)).remote() for _ in range(workers)]
    pool = ViewPool.__new__(ViewPool)   # the pool's own call path (_each, the sums), on echo actors
    pool.actors, pool.keys, pool.image_shape, pool.spp = actors, ["sigma_t"], (VIEWS, SIZE, SIZE, 3), 0
    values = {"sigma_t": np.full((8, 8, 8, 1), 0.05, np.float32)}
    times = []
    for i in range(repeats + 2):
        t = time.perf_counter()
        pool.data_loss(values, 0, "l2")
        pool.data_gradient(values, 0, "l2")
        times.append(time.perf_counter() - t)
    pool.close()
    return statistics.median(times[2:])


def summary(values):
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=VIEWS)
    ap.add_argument("--size", type=int, default=SIZE)
    ap.add_argument("--steps", type=int, default=STEPS)
    ap.add_argument("--repeats", type=int, default=REPEATS)
    args = ap.parse_args(argv)
    import optical_models as om
    om.use()
    from optical_models import cluster
    from optical_models.fitting import fit as F
    scene, sensors, targets = problem(om, args.views, args.size)
    t = time.perf_counter()
    cluster.start()
    ray_start_s = time.perf_counter() - t
    runs = {str(w): [] for w in CONFIGS}
    for rep in range(args.repeats):
        order = CONFIGS[rep % len(CONFIGS):] + CONFIGS[:rep % len(CONFIGS)]
        for workers in order:
            run = one_fit(F, scene, sensors, targets, workers, args.steps)
            run["repeat"] = rep
            runs[str(workers)].append(run)
            print("repeat %d  workers %-4s  step %.3f s  wall %.1f s  load %.1f"
                  % (rep, workers, run["step_s"], run["wall_s"], run["loadavg"][0]), flush=True)
    serial = runs["None"]
    trips = {w: round_trip(w) for w in CONFIGS if w is not None}
    out = {"views": args.views, "size": args.size, "steps": args.steps, "repeats": args.repeats,
           "grid": [8, 8, 8, 1], "model": "dvr_emission_absorption", "optimiser": "adam",
           "ray_start_s": ray_start_s, "cpus": len(os.sched_getaffinity(0)), "configs": {}}
    for w in CONFIGS:
        mine = runs[str(w)]
        entry = {k: summary([r[k] for r in mine]) for k in ("step_s", "wall_s", "setup_s", "first_step_s")}
        entry["renders"] = mine[0]["renders"]
        if w is not None:
            entry["round_trip_s"] = trips[w]
            entry["round_trip_share"] = trips[w] / statistics.median([r["step_s"] for r in serial])
            entry["overhead"] = summary([m["step_s"] / s["step_s"] - 1 for m, s in zip(mine, serial)])
            entry["history_max_rel_diff"] = max(
                float(np.max(np.abs(np.subtract(m["history"], s["history"])) / np.abs(s["history"])))
                for m, s in zip(mine, serial))
        entry["runs"] = [{k: v for k, v in r.items() if k != "history"} for r in mine]
        out["configs"]["serial" if w is None else "workers_%d" % w] = entry
    path = write_results("fit_parallel", out)
    print("\n%d views of %dx%d, 8^3 grid, Adam, %d steps x %d repeats (Ray start %.1f s, not in the times)"
          % (args.views, args.size, args.size, args.steps, args.repeats, ray_start_s))
    print("%-10s %12s %26s %16s %8s %8s %13s" % ("config", "step s (med)", "vs serial (med; min..max)",
                                                  "round trip ms", "wall s", "renders", "loss rel diff"))
    for name, e in out["configs"].items():
        o = e.get("overhead")
        print("%-10s %12.3f %26s %16s %8.1f %8d %13s"
              % (name, e["step_s"]["median"],
                 "%+.1f%% (%+.1f..%+.1f)" % (100 * o["median"], 100 * o["min"], 100 * o["max"]) if o else "-",
                 "%.1f (%.2f%%)" % (1e3 * e["round_trip_s"], 100 * e["round_trip_share"]) if o else "-",
                 e["wall_s"]["median"], e["renders"],
                 "%.1e" % e["history_max_rel_diff"] if o else "-"))
    print("wrote", path)


if __name__ == "__main__":
    main()
