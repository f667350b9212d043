"""Equal-time noise of dvr_multiple_mc against Mitsuba's volpath on Mitsuba's participating-media scenes.

For each of the 12 scenes of the suite (``optical_models.app.suite``), each integrator is
given the same wall-time budget per render: its spp is set by timed calibration renders
(spp -> spp·budget/t, three times, which sets the sample count, not the error),
then K renders with independent seeds are timed, the integrators interleaved (warm: each
configuration is rendered once first, so scene tracing and JIT compilation are excluded;
mi.render + dr.sync_thread).

    noise RMSE  = sqrt(mean over pixels and RGB of the per-pixel variance across the K seeds),
                  the RMS error of one render at that time (no reference needed, no extrapolation);
    ratio       = noise RMSE(dvr_multiple_mc) / noise RMSE(volpath) at the measured times (reported);
    ratio·sqrt(t_ours / t_volpath) (``ratio_time_matched``) corrects what calibration left of the
                  time difference, with the variance of a render in 1/spp (both times are printed).

With ``--rounds R`` the K seeds are rendered R times over (new seeds each round, one calibration):
the ratios above pool all R·K renders (the per-pixel variance is the mean of the rounds'), and each
round's own time-matched ratio gives a 95% Student-t interval of their mean
(``ratio_time_matched_ci95``), which is what decides a ratio near its target: one run's ratio moved
by about ±0.05 between runs of the same estimator (machine load, timing).

Per first-hit shape of each pixel's centre ray (shapes in scene order, "none" for misses): the pixels'
count (``pixels_by_shape``) and each integrator's share of the image's summed per-pixel variance
(``variance_share_by_shape``), so that the noise in the pixels that see the medium and in those that
do not can be compared side by side.

The scenes written for volpathmis (RGB extinction) also get volpathmis as a second baseline
(``ratio_vs_volpathmis``, ``ratio_time_matched_vs_volpathmis``); the chart shows each scene's
time-matched ratio against the integrator it is written for.
Every scene runs in its own subprocess (the JIT hang of Mitsuba #1533).

Run:  .venv/bin/python -m benchmarks.mitsuba_scenes [--budget 1.5] [--seeds 4] [--rounds 1] [--res 48] [NAMES...]
Writes benchmarks/results/mitsuba_scenes.json and benchmarks/charts/mitsuba_scenes.png.
``[NAMES...] --pool A.json B.json ...`` prints the rounds of several runs pooled per scene (``pool``).
"""
import argparse
import json
import pathlib
import subprocess
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
OURS = "dvr_multiple_mc"
SPP_CAL = 8
CALIBRATIONS = 3
T975 = dict(enumerate([12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
                       2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
                       2.060, 2.056, 2.052, 2.048, 2.045], start=1))   # Student t, 97.5%, by degrees of freedom


def _timed(mi, dr, scene, integrator, spp, seed):
    t0 = time.perf_counter()
    img = mi.render(scene, integrator=integrator, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return np.array(img, np.float64)[..., :3], time.perf_counter() - t0


def measure(name, budget, seeds, res, rounds=1):
    """In this process: one scene, every integrator at the same time budget; ``rounds`` rounds of
    ``seeds`` interleaved renders each (independent seeds throughout)."""
    import drjit as dr
    import mitsuba as mi
    import optical_models as om
    om.use()
    from optical_models.app import suite
    path = suite.scene_path(name)
    params = suite._xml_integrator_params(path)
    scene = mi.load_file(str(path), integrator="volpath", spp=SPP_CAL, res=res)
    names = [OURS, "volpath"] + (["volpathmis"] if suite.reference_integrator(name) == "volpathmis" else [])
    integrators = {n: mi.load_dict(dict({"type": n}, **params)) for n in names}
    spp, t_cal = {}, {}
    for n, integrator in integrators.items():
        spp[n] = SPP_CAL
        for k in range(CALIBRATIONS):        # the render time is affine in spp: iterate to the budget
            _timed(mi, dr, scene, integrator, spp[n], 980 + k)              # warm-up: a new spp may recompile
            _, t_cal[n] = _timed(mi, dr, scene, integrator, spp[n], 990 + k)
            spp[n] = max(1, int(round(spp[n] * budget / t_cal[n])))
        _timed(mi, dr, scene, integrator, spp[n], 999)
    imgs, times = {n: [[] for _ in range(rounds)] for n in names}, {n: [[] for _ in range(rounds)] for n in names}
    for r in range(rounds):
        for k in range(seeds):               # interleaved, so that a change of machine load hits all alike
            for n, integrator in integrators.items():
                img, t = _timed(mi, dr, scene, integrator, spp[n], 1000 + r * seeds + k)
                imgs[n][r].append(img)
                times[n][r].append(t)
    out, shape = {}, first_hit_shapes(mi, scene, res)
    for n in names:
        var_r = [np.stack(a).var(0, ddof=1).mean(-1) for a in imgs[n]]     # per round: per-pixel variance
        var = np.mean(var_r, 0)
        out[n] = {"spp": spp[n], "time_s": float(np.median(times[n])), "times_s": times[n],
                  "calibration_time_s": t_cal[n], "noise_rmse": float(np.sqrt(var.mean())),
                  "rounds": [{"noise_rmse": float(np.sqrt(v.mean())), "time_s": float(np.median(t))}
                             for v, t in zip(var_r, times[n])],
                  "image_mean": float(np.mean(imgs[n])),
                  "variance_share_by_shape": {k: float(var[shape == k].sum() / var.sum()) for k in set(shape.ravel())}}
    return {"scene": name, "reference_integrator": suite.reference_integrator(name), "nested_params": params,
            "pixels_by_shape": {k: int((shape == k).sum()) for k in set(shape.ravel())}, "integrators": out}


def first_hit_shapes(mi, scene, res):
    """[res, res] labels "<index>:<BSDF>[+medium]" of the shape each pixel's centre ray hits first ("none": a miss)."""
    y, x = np.mgrid[0:res, 0:res]
    pos = mi.Point2f(((x + 0.5) / res).ravel(), ((y + 0.5) / res).ravel())
    ray, _ = scene.sensors()[0].sample_ray(0.0, 0.0, pos, mi.Point2f(0.5))
    si = scene.ray_intersect(ray)
    label = np.full(res * res, "none", dtype=object)
    for k, sh in enumerate(scene.shapes()):
        hit = np.array(si.is_valid() & (si.shape == mi.ShapePtr(sh)))
        label[hit] = "%d:%s%s" % (k, str(sh.bsdf()).split("[")[0], "+medium" if sh.interior_medium() else "")
    return label.reshape(res, res)


def _run_one(name, args):
    proc = subprocess.run([sys.executable, "-m", "benchmarks.mitsuba_scenes", "--one", name, "--budget",
                           str(args.budget), "--seeds", str(args.seeds), "--res", str(args.res),
                           "--rounds", str(args.rounds)],
                          cwd=ROOT, capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        return {"scene": name, "error": (proc.stderr or proc.stdout).strip().splitlines()[-1:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _time_matched(o, b):
    return o["noise_rmse"] / b["noise_rmse"] * np.sqrt(o["time_s"] / b["time_s"])


def ratios(r):
    """A scene row's ratios against volpath (and volpathmis where it ran): noise RMSE ours / theirs at
    the measured times, and that ratio times sqrt(t_ours / t_theirs) (``_time_matched``), over all
    rounds; with several rounds also each round's time-matched ratio and the 95% t-interval of
    their mean (``_ci95``: what the machine's drift between rounds and the seeds leave open)."""
    o = r["integrators"][OURS]
    for base, suffix in (("volpath", ""), ("volpathmis", "_vs_volpathmis")):
        if base in r["integrators"]:
            b = r["integrators"][base]
            r["ratio_vs_" + base] = o["noise_rmse"] / b["noise_rmse"]
            r["ratio_time_matched" + suffix] = _time_matched(o, b)
            per = [_time_matched(x, y) for x, y in zip(o["rounds"], b["rounds"])]
            r["ratio_time_matched_rounds" + suffix] = per
            if len(per) > 1:
                r["ratio_time_matched_ci95" + suffix] = _ci95(per)


def _ci95(per):
    """The 95% Student-t interval of the mean of per-round ratios."""
    half = T975[len(per) - 1] * np.std(per, ddof=1) / np.sqrt(len(per))
    return [float(np.mean(per) - half), float(np.mean(per) + half)]


def pool(paths, names=()):
    """Print each scene's per-round time-matched ratios pooled over the results files ``paths`` (runs
    whose estimator is the same on that scene: the caller says which): the mean and its 95% interval.
    Writes nothing."""
    runs = []
    for p in paths:
        try:
            runs.append(json.loads(pathlib.Path(p).read_text()))
        except (OSError, ValueError) as e:
            print("%s: not a results file of this benchmark (%s)" % (p, e), file=sys.stderr)
            raise SystemExit(2) from None
    print("pooled: " + ", ".join("%s (%s)" % (p, r["run_metadata"]["git_commit"][:7]) for p, r in zip(paths, runs)))
    for name in names or [r["scene"] for r in runs[0]["scenes"]]:
        rows = [r for run in runs for r in run["scenes"] if r["scene"] == name and "error" not in r]
        for suffix in ("", "_vs_volpathmis"):
            per = [x for r in rows for x in r.get("ratio_time_matched_rounds" + suffix, [])]
            if len(per) > 1:
                print("%-38s %-16s %3d rounds  %.3f [%.3f, %.3f]" % (name, suffix[1:], len(per), np.mean(per),
                                                                    *_ci95(per)))


def _interval(r, suffix):
    ci = r.get("ratio_time_matched_ci95" + suffix)
    return "[%.3f, %.3f]" % tuple(ci) if ci else ""


def chart(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optical_models.io.imageio import save_figure
    ok = [r for r in rows if "ratio_vs_volpath" in r]
    fig, ax = plt.subplots(figsize=(9, 4.2))
    x = np.arange(len(ok))
    # each scene against the integrator it is written for (volpathmis for the RGB-extinction ones)
    suffix = lambda r: "_vs_volpathmis" if "ratio_time_matched_vs_volpathmis" in r else ""
    y = [r["ratio_time_matched" + suffix(r)] for r in ok]
    ci = [r.get("ratio_time_matched_ci95" + suffix(r), [v, v]) for r, v in zip(ok, y)]
    ax.bar(x, y, color=["tab:orange" if r["scene"].startswith("hetero") else "tab:blue" for r in ok],
           yerr=np.abs(np.array(ci).T - np.array(y)), capsize=3)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(0.5, color="k", lw=0.8, ls=":")
    ax.set_xticks(x, [r["scene"] for r in ok], rotation=40, ha="right", fontsize=8)
    ax.set_ylabel("equal-time noise RMSE, ours / volpath(mis), time-matched")
    ax.set_yscale("log")
    ax.set_title("dvr_multiple_mc vs volpath on Mitsuba's media scenes (orange: heterogeneous)")
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*")
    ap.add_argument("--budget", type=float, default=1.5, help="wall seconds per render (default 1.5)")
    ap.add_argument("--seeds", type=int, default=4, help="independent renders per integrator (default 4)")
    ap.add_argument("--res", type=int, default=48)
    ap.add_argument("--rounds", type=int, default=1, choices=range(1, 11), metavar="1..10",
                    help="rounds of --seeds renders each, for an interval of the ratio (default 1)")
    ap.add_argument("--pool", nargs="+", metavar="JSON",
                    help="only print the rounds' ratios pooled over these results files, per scene")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.pool:
        pool(args.pool, args.names)
        return 0
    if args.one:
        print(json.dumps(measure(args.one, args.budget, args.seeds, args.res, args.rounds)))
        return 0
    from optical_models.app import suite
    from optical_models.io.files import atomic_write_text, run_metadata
    meta = run_metadata(budget_s=args.budget, seeds=args.seeds, res=args.res, rounds=args.rounds)
    rows = []
    print("%-38s %6s %6s %8s %8s %9s %9s %7s %7s %15s" % ("scene", "spp", "spp_vp", "t ours", "t vp", "rmse ours",
                                                          "rmse vp", "ratio", "t-match", "95% (rounds)"))
    for name in args.names or suite.scene_names():
        r = _run_one(name, args)
        if "error" not in r:
            ratios(r)
            o, v = r["integrators"][OURS], r["integrators"]["volpath"]
            print("%-38s %6d %6d %8.2f %8.2f %9.5f %9.5f %7.3f %7.3f %15s%s" % (
                name, o["spp"], v["spp"], o["time_s"], v["time_s"], o["noise_rmse"], v["noise_rmse"],
                r["ratio_vs_volpath"], r["ratio_time_matched"], _interval(r, ""),
                "  (vs volpathmis %.3f, time-matched %.3f %s)" % (
                    r["ratio_vs_volpathmis"], r["ratio_time_matched_vs_volpathmis"], _interval(r, "_vs_volpathmis"))
                if "ratio_vs_volpathmis" in r else ""), flush=True)
        else:
            print("%-38s ERROR %s" % (name, r["error"]), flush=True)
        rows.append(r)
    meta["loadavg_end"] = list(__import__("os").getloadavg())
    doc = {"run_metadata": meta, "timing": "median warm wall time of mi.render + dr.sync_thread over the seeds; "
           "each integrator rendered once first (JIT excluded)",
           "error": "noise_rmse: sqrt(mean over pixels/RGB of the per-pixel variance over independent seeds)",
           "scenes": rows}
    atomic_write_text(HERE / "results" / "mitsuba_scenes.json", json.dumps(doc, indent=1))
    chart(rows, HERE / "charts" / "mitsuba_scenes.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
