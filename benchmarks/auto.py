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
Prints a table and writes benchmarks/results/auto.json.
"""
import argparse

import numpy as np

from benchmarks.common import write_results
from optical_models.app import bench_scenes
from optical_models.app.bench import bench_metadata


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--spp", type=int, default=64, help="samples of the chosen model's render")
    ap.add_argument("--ref-spp", type=int, default=2048)
    ap.add_argument("--tolerance", type=float, default=0.01)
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
    path = write_results("auto", out, indent=2)
    print("wrote", path)


if __name__ == "__main__":
    main()
