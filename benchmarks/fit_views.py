"""Volume error against the number of views: ``python -m benchmarks.fit_views``.

The smoke's extinction grid (32^3, the volume of ``benchmarks.fit``) is fitted from N = 8, 16, 32,
64 views under dvr_emission_absorption with a constant emission: noise-free, deterministic renders,
so the image is C (1 - exp(-integral of tau)) and the fit is tomography from X-ray-like projections.
Each N is fitted with every TV weight of a small grid; the weight is chosen per N by the PSNR of
one held-out view that no training set contains (``held_out_view(8)``: elevation 50 degrees, its
angle to the nearest training line is reported). The relative L2 volume error is the score the
fit never sees.

Views: ``hemisphere`` is the Fibonacci lattice on the y >= 0 half sphere
(``views.sphere_views``; without lighting d and -d see the same line integrals), ``orbit`` the one
circle at 25 degrees elevation that ``benchmarks.fit`` and ``fit --render-targets`` use, which never
sees within 25 degrees of the poles however many views it has (a missing cone); fitted at
``--orbit-views`` only, for comparison.

Every fit: L-BFGS from tau = 0.1 peak, coarse to fine 8-16-32, at most ``--steps`` steps per level
and ``--budget`` seconds in all (the cap, so that a loaded machine cannot run away; rows report
the steps taken), 32^2 images, 1 spp (pixel centres: the targets' own positions). One process per
(layout, N), its fits in turn with Dr.Jit's caches flushed between them (Mitsuba #1533). Writes
benchmarks/results/fit_views.json and benchmarks/charts/fit_views.png.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from benchmarks.common import save_chart, subplots, write_results

MODEL = "dvr_emission_absorption"
SIZE = 32
VIEWS = (8, 16, 32, 64)
ORBIT_VIEWS = (8, 64) # the one-circle orbit, for comparison
TV_WEIGHTS = (0.0, 1e-5, 1e-4)   # a pilot at 8 views: 1e-6 and 1e-3 scored below 1e-5 and 1e-4
STEPS = 60            # L-BFGS steps per level, 3 levels (at 20 every fit stops near 43 dB on its own views)
BUDGET_S = 600        # cap on one fit's wall time
HELD_OUT = 8          # held_out_view(8): elevation 50 degrees, azimuth 22.5 degrees, for every N


def directions(layout, n):
    from optical_models.fitting import views as V
    return V.sphere_views(n, hemisphere=True) if layout == "hemisphere" else V.orbit_views(n)


def nearest_line_deg(views, d):
    """Angle from direction ``d`` to the nearest training line (d and -d see the same line integrals)."""
    c = np.abs(np.asarray(views) @ np.asarray(d)) / np.linalg.norm(views, axis=1) / np.linalg.norm(d)
    return float(np.degrees(np.arccos(min(1.0, c.max()))))


def fits_of(layout, n, tv_weights, steps, budget):
    """Rows of the fits of one view set (run in its own process)."""
    import drjit as dr
    import mitsuba as mi
    import optical_models as om
    from benchmarks.fit import SMOKE_TAU, rel_err, smoke_scene, smoke_volume
    from optical_models.fitting import fit as F
    from optical_models.fitting import views as V
    om.use()
    vol = smoke_volume(om)
    dirs, held_dir = directions(layout, n), V.held_out_view(HELD_OUT)
    sensors = V.orbit_sensors(vol, dirs, SIZE, SIZE, 1)
    held = V.orbit_sensors(vol, held_dir, SIZE, SIZE, 1)[0]
    ref = smoke_scene(om, mi, vol, MODEL, emission=0.5)
    targets = V.render_views(ref, sensors, spp=1)
    held_target = V.render_views(ref, [held], spp=1)[0]
    rows = []
    for tv in tv_weights:
        dr.flush_kernel_cache()
        dr.flush_malloc_cache()
        scene = smoke_scene(om, mi, vol, MODEL, sigma_t=np.full(vol.data.shape, 0.1 * SMOKE_TAU, np.float32),
                            emission=0.5)
        t = time.perf_counter()
        r = F.fit(scene, list(targets), sensors, params={"sigma_t": None}, optimiser="lbfgs",
                  coarse_to_fine=[8, 16], max_steps=steps, spp=1, tv_weight=tv, time_budget_s=budget,
                  held_out=(held, held_target), progress=False)
        wall = time.perf_counter() - t
        (key,) = r.values
        rows.append({"layout": layout, "views": n, "tv_weight": tv,
                     "rel_volume_error": rel_err(r.values[key][..., 0], vol.data),
                     "held_out_psnr_db": r.held_out["psnr_db"], "train_psnr_db": r.train_psnr,
                     "wall_s": wall, "first_step_s": r.timings["first_step_s"], "steps": r.timings["steps"],
                     "renders": r.timings["renders"], "loss_initial": r.initial_loss, "loss_final": r.final_loss,
                     "held_out_nearest_line_deg": nearest_line_deg(dirs, held_dir)})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    return rows


def choose(rows):
    """Mark, per (layout, N), the TV weight of the best held-out PSNR."""
    for key in sorted({(r["layout"], r["views"]) for r in rows}):
        group = [r for r in rows if (r["layout"], r["views"]) == key]
        best = max(group, key=lambda r: r["held_out_psnr_db"])
        for r in group:
            r["chosen"] = r is best
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, nargs="+", default=list(VIEWS))
    p.add_argument("--tv", type=float, nargs="+", default=list(TV_WEIGHTS), help="TV weights to choose from")
    p.add_argument("--orbit-views", type=int, nargs="*", default=list(ORBIT_VIEWS),
                   help="view counts of the one-circle orbit (none: the hemisphere only)")
    p.add_argument("--steps", type=int, default=STEPS, help="L-BFGS steps per level")
    p.add_argument("--budget", type=float, default=BUDGET_S, help="cap on one fit's wall time (s)")
    p.add_argument("--name", default="fit_views", help="results/charts file name")
    p.add_argument("--one", nargs=2, metavar=("LAYOUT", "N"), help=argparse.SUPPRESS)   # a child process
    a = p.parse_args(argv)
    if a.one:
        print(json.dumps(fits_of(a.one[0], int(a.one[1]), a.tv, a.steps, a.budget)))
        return
    load0, t_all, rows = list(os.getloadavg()), time.perf_counter(), []
    for layout, n in [("hemisphere", n) for n in a.views] + [("orbit", n) for n in a.orbit_views]:
        cmd = [sys.executable, "-m", "benchmarks.fit_views", "--one", layout, str(n), "--steps", str(a.steps),
               "--budget", str(a.budget), "--tv", *map(repr, a.tv)]
        out = subprocess.run(cmd, stdout=subprocess.PIPE, check=True, text=True).stdout
        rows += json.loads(out.strip().splitlines()[-1])
    import optical_models as om
    om.use()   # the metadata names the variant
    report(choose(rows), a, time.perf_counter() - t_all, load0)


def report(rows, a, total_s, load0):
    print("\n%-10s %5s %8s %9s %9s %9s %7s %6s %6s" % (
        "layout", "views", "TV", "vol err", "held dB", "train dB", "wall s", "steps", "held°"))
    for r in rows:
        print("%-10s %5d %8.0e %9.3f %9.2f %9.2f %7.1f %6d %6.1f%s" % (
            r["layout"], r["views"], r["tv_weight"], r["rel_volume_error"], r["held_out_psnr_db"],
            r["train_psnr_db"], r["wall_s"], r["steps"], r["held_out_nearest_line_deg"],
            "  <- chosen" if r["chosen"] else ""))
    write_results(a.name, {
        "note": "smoke extinction 32^3 under %s with emission 0.5 (noise-free, deterministic renders), %d^2 images, "
                "1 spp; L-BFGS from tau = 4 (0.1 peak), coarse to fine 8-16-32, <= %d steps per level, <= %g s "
                "per fit; TV weight chosen per (layout, views) by the PSNR of held_out_view(%d); wall times "
                "include compilation; 2 shared CPU cores, llvm_ad_rgb"
                % (MODEL, SIZE, a.steps, a.budget, HELD_OUT),
        "command": "python -m benchmarks.fit_views " + " ".join(sys.argv[1:]),
        "loadavg_start": load0, "total_s": total_s, "rows": rows})
    chart(rows, a.name)


def chart(rows, name):
    fig, (a, b) = subplots(1, 2, figsize=(12, 4.5))
    colours = dict(zip(sorted({r["tv_weight"] for r in rows}),
                       ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")))
    for layout, style, marker in (("hemisphere", "-", "o"), ("orbit", "--", "s")):
        for tv, colour in colours.items():
            line = sorted((r for r in rows if r["layout"] == layout and r["tv_weight"] == tv),
                          key=lambda r: r["views"])
            if not line:
                continue
            for ax, field in ((a, "rel_volume_error"), (b, "held_out_psnr_db")):
                ax.plot([r["views"] for r in line], [r[field] for r in line], style, color=colour, marker=marker,
                        ms=3, label="%s, TV %g" % (layout, tv))
                chosen = [r for r in line if r["chosen"]]
                ax.plot([r["views"] for r in chosen], [r[field] for r in chosen], "*", color=colour, ms=14,
                        mec="black")
    for ax, label in ((a, "relative L2 volume error"), (b, "held-out view PSNR (dB)")):
        ax.set_xscale("log", base=2)
        ax.set_xticks(sorted({r["views"] for r in rows}), [str(n) for n in sorted({r["views"] for r in rows})])
        ax.set_xlabel("training views (32x32)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    a.legend(fontsize=7)
    fig.suptitle("smoke extinction 32^3, %s, noise-free: stars = TV weight chosen on the held-out view" % MODEL)
    fig.tight_layout()
    save_chart(fig, name)


if __name__ == "__main__":
    main()
