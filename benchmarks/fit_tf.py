"""Transfer functions fitted from generic starts: ``python -m benchmarks.fit_tf``.

Issue 17: for each volume with its preset (neghip, hydrogen_atom, headsq), targets are rendered
with the preset under dvr_emission_absorption from an orbit of VIEWS views at SIZE^2 (4 spp), and
the preset's tau and emission (every control point, RGB) are fitted by ``fit()`` with its defaults
(no optimiser, step count or tolerance given: the staged ``tf`` fit) from starts that know
nothing of the preset:

- ``uniform``: tau = 1 and emission = 0.5 everywhere (the issue's start; opaque across each volume),
- ``random-1``, ``random-2``: tau and emission uniform in [0, 1) per control value and channel
  (numpy seeds 1 and 2).

Per case: the held-out view's PSNR (a view between two training ones, higher up), the
recovered TF's error as the relative RMS of tau(f) and of the source C(f) tau(f) over the
volume's voxels (the values the views can see; emission where tau = 0 is invisible), the
largest error of a tau control value relative to the preset's largest tau, and the wall time of
the ``fit()`` call (scene set-up, compilation and every render included; targets excluded) with
its process CPU time (all threads; on a shared machine the wall time is inflated by the load).
Each volume runs in its own process (Mitsuba #1533). Target: every held-out PSNR >= 40 dB,
median wall time <= 120 s. Writes benchmarks/results/fit_tf.json and benchmarks/charts/fit_tf.png.
"""
import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

from benchmarks.common import save_chart, subplots, write_results

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
VOLUMES = {"neghip": "neghip_64x64x64_uint8.nhdr", "hydrogen_atom": "hydrogen_atom_128x128x128_uint8.nhdr",
           "headsq": "headsq_64x64x93_int16.nhdr"}
STARTS = ("uniform", "random-1", "random-2")
SIZE = 64
VIEWS = 8
SPP = 4
TARGET_PSNR_DB = 40.0
TARGET_MEDIAN_S = 120.0


def start_values(name, k):
    """(tau, emission) [k, 3] of a named generic start."""
    if name == "uniform":
        return np.full((k, 3), 1.0), np.full((k, 3), 0.5)
    rng = np.random.default_rng(int(name.split("-")[1]))
    return rng.uniform(0, 1, (k, 3)), rng.uniform(0, 1, (k, 3))


def volume_path(name):
    local = ROOT / "optical_models" / "data" / VOLUMES[name]
    return local if local.exists() else DATA / VOLUMES[name]


def tf_errors(tf, tau, emission, field):
    """Relative RMS over the voxels of tau(f) and of C(f) tau(f); largest tau control error / max tau."""
    import optical_models as om
    v = tf.values()
    fitted = om.TransferFunction(tf.x, tau, v["albedo"], emission, tf.field_range)
    f = np.asarray(field, np.float64).ravel()
    t0, _, c0 = tf.eval_numpy(f)
    t1, _, c1 = fitted.eval_numpy(f)
    rel = lambda a, b: float(np.linalg.norm(a - b) / np.linalg.norm(b))
    return {"tau_rel_rms": rel(t1, t0), "source_rel_rms": rel(c1 * t1, c0 * t0),
            "tau_control_max_err": float(np.abs(tau - v["tau"]).max() / v["tau"].max())}


def run_volume(name, starts):
    """Every start on one volume (in this process): a list of case records."""
    import mitsuba as mi
    import optical_models as om
    om.use()
    from optical_models.fitting import fit as F
    from optical_models.fitting import views as V
    vol = om.load_volume(volume_path(name))
    tf = om.TransferFunction.preset(name)
    scene_of = lambda: mi.load_dict(om.scene_for_volume(vol, transfer_function=tf, width=SIZE, height=SIZE,
                                                        model="dvr_emission_absorption", spp=SPP))
    sensors = V.orbit_sensors(vol, V.orbit_views(VIEWS), SIZE, SIZE, SPP)
    held = V.orbit_sensors(vol, V.held_out_view(VIEWS), SIZE, SIZE, SPP)[0]
    truth = scene_of()
    targets = V.render_views(truth, sensors)
    held_target = V.render_views(truth, [held])[0]
    keys = F.resolve_keys(mi.traverse(truth), ["tf.tau", "tf.emission"])
    rows = []
    for start in starts:
        tau0, em0 = start_values(start, len(tf.x))
        load = os.getloadavg()[0]
        t, cpu = time.perf_counter(), time.process_time()
        r = F.fit(scene_of(), list(targets), sensors, params={"tf.tau": tau0, "tf.emission": em0},
                  held_out=(held, held_target), progress=False)
        wall, cpu = time.perf_counter() - t, time.process_time() - cpu
        tau, em = (np.asarray(r.values[k], np.float64) for k in keys)
        rows.append(dict({"volume": name, "start": start, "control_points": len(tf.x), "optimiser": r.optimiser,
                          "held_out_psnr_db": r.held_out["psnr_db"], "train_psnr_db": r.train_psnr,
                          "wall_s": wall, "cpu_s": cpu, "setup_s": r.timings["setup_s"], "optimise_s": r.timings["optimise_s"],
                          "first_step_s": r.timings["first_step_s"], "steps": r.timings["steps"],
                          "renders": r.timings["renders"], "loss_initial": r.initial_loss,
                          "loss_final": r.final_loss, "levels": [lv[keys[0]][0] for lv in r.levels],
                          "level_end_s": [max(h["time_s"] for h in r.history if h["level"] == i)
                                          for i in range(len(r.levels))],
                          "loadavg_1min_before": load, "loadavg_1min_after": os.getloadavg()[0],
                          "tau_fitted": tau.round(6).tolist(), "emission_fitted": em.round(6).tolist()},
                         **tf_errors(tf, tau, em, vol.data)))
    return rows


def chart(rows):
    fig, (a, b) = subplots(1, 2, figsize=(11, 3.8))
    labels = ["%s\n%s" % (r["volume"].replace("_atom", ""), r["start"]) for r in rows]
    x = np.arange(len(rows))
    a.bar(x, [min(r["held_out_psnr_db"], 150) for r in rows], color="tab:blue")
    a.axhline(TARGET_PSNR_DB, color="k", ls="--", lw=1, label="target %g dB" % TARGET_PSNR_DB)
    a.set_ylabel("held-out PSNR (dB)")
    b.bar(x, [r["wall_s"] for r in rows], color="tab:orange")
    b.axhline(TARGET_MEDIAN_S, color="k", ls="--", lw=1, label="target median %g s" % TARGET_MEDIAN_S)
    b.axhline(float(np.median([r["wall_s"] for r in rows])), color="tab:red", lw=1, label="median")
    b.set_ylabel("wall time of fit() (s)")
    for ax in (a, b):
        ax.set_xticks(x)
        ax.set_xticklabels(labels, fontsize=6)
        ax.legend(fontsize=7)
    fig.suptitle("TF tau + emission from generic starts (dvr_emission_absorption, %d views at %d², %d spp)"
                 % (VIEWS, SIZE, SPP), fontsize=9)
    fig.tight_layout()
    return save_chart(fig, "fit_tf")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--volumes", nargs="+", default=list(VOLUMES), choices=list(VOLUMES))
    p.add_argument("--starts", nargs="+", default=list(STARTS))
    p.add_argument("--one", metavar="VOLUME", help=argparse.SUPPRESS)   # a child process: one volume, JSON out
    args = p.parse_args(argv)
    if args.one:
        print("RESULT " + json.dumps(run_volume(args.one, args.starts)))
        return 0
    load_start = list(os.getloadavg())
    rows = []
    for name in args.volumes:
        out = subprocess.run([sys.executable, "-m", "benchmarks.fit_tf", "--one", name, "--starts", *args.starts],
                             cwd=ROOT, capture_output=True, text=True, check=True).stdout
        rows += json.loads(next(line for line in out.splitlines() if line.startswith("RESULT "))[7:])
        for r in rows[-len(args.starts):]:
            print("%-14s %-9s held-out %7.2f dB  tau err %.2e  source err %.2e  %6.1f s (cpu %6.1f s)  %2d steps"
                  "  load %.1f" % (r["volume"], r["start"], r["held_out_psnr_db"], r["tau_rel_rms"],
                                   r["source_rel_rms"], r["wall_s"], r["cpu_s"], r["steps"],
                                   r["loadavg_1min_before"]), flush=True)
    median = float(np.median([r["wall_s"] for r in rows]))
    worst = min(r["held_out_psnr_db"] for r in rows)
    print("worst held-out PSNR %.2f dB (target >= %g), median wall time %.1f s (target <= %g)"
          % (worst, TARGET_PSNR_DB, median, TARGET_MEDIAN_S))
    path = write_results("fit_tf", {"loadavg_start": load_start, "size": SIZE, "views": VIEWS, "spp": SPP,
                                    "model": "dvr_emission_absorption", "starts": list(args.starts),
                                    "worst_held_out_psnr_db": worst, "median_wall_s": median,
                                    "median_cpu_s": float(np.median([r["cpu_s"] for r in rows])),
                                    "target_psnr_db": TARGET_PSNR_DB, "target_median_wall_s": TARGET_MEDIAN_S,
                                    "cases": rows})
    print("wrote", path, chart(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
