"""dvr_auto on the bench scenes: its choice, its predicted error, and the error
it realises against full multiple scattering (``dvr_multiple_mc`` at high spp).

    python -m benchmarks.auto [--size 48] [--ref-spp 2048]

The realised error is the model error (bias) of the chosen rung, free of
Monte Carlo noise: with two independent renders x1, x2 of the chosen model
(its default settings, ``--spp`` samples each) and two independent halves
y1, y2 of the reference, <x1 - y1, x2 - y2> is an unbiased estimate of
||E x - E y||^2, and the realised error is its square root over ||y||. (When
the choice is dvr_multiple_mc itself the bias is zero by construction; the
render's noise at ``--spp`` is reported beside it.) Each row also keeps every candidate's
predicted error and, where no cheap rung was within tolerance, the predicted cost at the
tolerance of Monte Carlo and of the grid solvers within it (``integrators.auto_grid``).
``--solves`` adds the grid candidates' solve costs: for the homogeneous cube of tests/test_auto.py
(optical depth 4 across, albedo 0.9, sun) and the bench scenes with one medium, each candidate of
``auto_grid.CANDIDATES`` solved as dvr_auto would render it (its settings, the scene's channels),
the first solve in the process (JAX compilation included, as a first render pays it) and again on
a new integrator (compiled), beside ``auto_grid.solve_seconds`` / ``iterations``'s predictions.
Prints a table and writes benchmarks/results/auto.json.
"""
import argparse

import numpy as np

from benchmarks.common import write_results
from optical_models.app import bench_scenes
from optical_models.app.bench import bench_metadata


def cube_scene():
    """tests/test_auto.py's homogeneous cube (sigma_t 2 over [-1, 1]^3, albedo 0.9, sun), 16² film."""
    import mitsuba as mi
    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16}},
        "box": {"type": "cube", "bsdf": {"type": "null"},
                "interior": {"type": "dvr", "sigma_t": 2.0, "albedo": 0.9, "emission": 0.0}},
        "sun": {"type": "directional", "direction": [0.3, -1, -0.4], "irradiance": 2.0}})


def solve_costs(scenes):
    """Per scene and grid candidate: measured solve seconds (first, again) and iterations beside
    auto_grid's predictions (module docstring)."""
    import time
    import mitsuba as mi
    from integrators import auto_grid
    from integrators.auto import grid_medium
    rows = []
    for name, scene in scenes:
        medium, grey_lights, note = grid_medium(scene)
        if medium is None:
            print("%-16s %s" % (name, note))
            continue
        for model, params in auto_grid.CANDIDATES:
            structure = auto_grid.medium_structure(scene, medium, params["resolution"])
            structure = structure[:3] + (structure[3] and grey_lights,) + structure[4:]
            seconds = []
            for _ in range(2):
                integrator = mi.load_dict(dict({"type": model}, **params))
                t0 = time.perf_counter()
                integrator.solve_scene(scene)
                seconds.append(time.perf_counter() - t0)
            sol = integrator.solution
            row = {"scene": name, "model": model, "params": params, "cells": structure[2],
                   "channels": 1 if structure[3] else 3, "a_max": structure[4],
                   "tau_chord": structure[5],
                   "solve_s": seconds[0], "again_s": seconds[1], "solver_s": sol.solve_time,
                   "iterations": int(sol.iterations), "method": sol.method,
                   "predicted_s": auto_grid.solve_seconds(structure, params["order"]),
                   "predicted_iterations": auto_grid.iterations(structure)}
            row["c_sweep_s"] = seconds[0] / (row["cells"] * params["order"] * (params["order"] + 2)
                                             * row["iterations"] * row["channels"])
            rows.append(row)
            print("%-16s S%-2d %2d^3 x%d: solve %6.2f s (again %6.2f), %3d it. (%s) | predicted %6.2f s, %3d it. "
                  "| C %.2e" % (name, params["order"], params["resolution"], row["channels"], seconds[0], seconds[1],
                                row["iterations"], sol.method, row["predicted_s"], row["predicted_iterations"],
                                row["c_sweep_s"]))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--spp", type=int, default=64, help="samples of the chosen model's render")
    ap.add_argument("--ref-spp", type=int, default=2048)
    ap.add_argument("--tolerance", type=float, default=0.01)
    ap.add_argument("--solves", action="store_true", help="also measure the grid candidates' solve costs")
    args = ap.parse_args(argv)
    import mitsuba as mi
    import optical_models as om
    om.use()
    from integrators.auto import choose
    rows = []
    for name in bench_scenes.SCENES:
        scene = mi.load_dict(bench_scenes.scene_dict(name, args.size))
        choice = choose(scene, tolerance=args.tolerance)
        chosen = mi.load_dict(dict({"type": choice.model}, **choice.params))
        x1, x2 = (np.array(mi.render(scene, integrator=chosen, spp=args.spp, seed=s), np.float64)
                  for s in (11, 12))
        ref = mi.load_dict({"type": "dvr_multiple_mc"})
        h1 = np.array(mi.render(scene, integrator=ref, spp=args.ref_spp // 2, seed=101), np.float64)
        h2 = np.array(mi.render(scene, integrator=ref, spp=args.ref_spp // 2, seed=202), np.float64)
        norm2 = np.sum(((h1 + h2) / 2) ** 2)
        realised = float(np.sqrt(max(np.vdot(x1 - h1, x2 - h2), 0.0) / norm2))
        render_noise = float(np.sqrt(np.sum((x1 - x2) ** 2) / 2 / norm2))
        rows.append({"scene": name, "choice": choice.model, "params": choice.params, "reason": choice.reason,
                     "predicted": choice.estimates, "predicted_cost_s": choice.costs, "grid_note": choice.note,
                     "realised_model_error": realised,
                     "render_noise_at_spp": render_noise, "within_tolerance": realised <= args.tolerance})
        print("%-16s %-26s realised model error %.4f (render noise at %d spp %.4f)  %s" % (
            name, choice.model, realised, args.spp, render_noise, choice))
    out = dict(bench_metadata(args.size, False), tolerance=args.tolerance, spp=args.spp, ref_spp=args.ref_spp,
               rows=rows)
    if args.solves:
        scenes = [("cube", cube_scene())] + [(name, mi.load_dict(bench_scenes.scene_dict(name, args.size)))
                                             for name in bench_scenes.SCENES]
        out["solve_costs"] = solve_costs(scenes)
    path = write_results("auto", out, indent=2)
    print("wrote", path)


if __name__ == "__main__":
    main()
