"""Gauss-Newton step cost against the number of unknowns: ``python -m benchmarks.fit_gn``.

A Levenberg-Marquardt step (optimistix) costs one primal render of every view plus its linear
solve: a dense Jacobian (one J v per unknown) and QR, or matrix-free CG on the normal equations
(J^T r, then one J v and one J^T w per CG iteration). Three problems, 8 orbit views at 32^2, 4 spp,
dvr_emission_absorption, fitted from a generic start:

- 36 unknowns: ``tf.tau tf.emission`` of the neghip preset (6 control points x RGB x 2);
- 256: the smoke's extinction on a 4 x 16 x 4 grid;
- 32^3: the smoke's extinction grid.

Settings, side by side in one process (``--settings``):

- ``before``: one render call per view (``SceneRenderer(wavefront=False)``), each J v and J^T w
  marching its own primal again; the linear solve as ``fit()`` picks it (QR on the dense
  Jacobian up to 64 unknowns; above, CG with the same budget as ``after`` so that the step fits
  in the run: ``fit()``'s default budget is min(n, 256) iterations).
- ``after-qr``: all views in one wavefront (``fitting.wavefront``) with the primal radiance kept
  for the derivative passes, the dense Jacobian from one J v per control point (all RGB channels
  at once), lineax's QR;
- ``after``: the one wavefront, and CG with a budget of ``--cg`` iterations (Marquardt-scaled
  unknowns: Jacobi-preconditioned);
- ``exact-jacobian``: up to 64 unknowns only, the dense Jacobian of the TF from the primal march
  itself (``fitting.tf_jacobian``, where it applies: the 36-unknown problem; else J v columns) and
  ``optimise.normal_cholesky`` (``fit()``'s default); ``exact-jacobian-qr`` the same with QR.

Per step: the median seconds of steps 2.. (the first compiles), the primal renders, J v, J^T w and
one-pass linearisations it made, and its cost in renders: seconds / the time of one primal render
of all the views at the same size and spp, timed in the same process both ways (per view, as
``integrator.render`` and the targets do it, and as one wavefront); where the one pass applies,
also its own time alone (images and Jacobian). Writes benchmarks/results/fit_gn.json and
benchmarks/charts/fit_gn.png.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from benchmarks.common import save_chart, subplots, write_results
from benchmarks.fit import DATA, ROOT, SIZE, VIEWS, smoke_scene, smoke_volume, views

SPP = 4


def tf_problem(om, mi):
    vol = om.load_volume(DATA / "neghip_64x64x64_uint8.nhdr")
    true = om.TransferFunction.preset("neghip")
    start = om.TransferFunction(true.x, np.ones_like(true.values()["tau"]), true.values()["albedo"],
                                np.full_like(true.values()["tau"], 0.5), true.field_range)
    scene_of = lambda tf: mi.load_dict(om.scene_for_volume(vol, transfer_function=tf, width=SIZE, height=SIZE,
                                                           model="dvr_emission_absorption", spp=SPP))
    return vol, scene_of(true), scene_of(start), {"tf.tau": None, "tf.emission": None}


def grid_problem(om, mi, shape):
    vol = smoke_volume(om)
    true = smoke_scene(om, mi, vol, "dvr_emission_absorption", sigma_t=vol.data, emission=0.5)
    start = np.full(shape, 0.1 * vol.data.max(), np.float32)
    scene = smoke_scene(om, mi, vol, "dvr_emission_absorption", sigma_t=start[..., 0], emission=0.5)
    return vol, true, scene, {"sigma_t": None}


PROBLEMS = {"36": lambda om, mi: tf_problem(om, mi),
            "256": lambda om, mi: grid_problem(om, mi, (4, 16, 4, 1)),
            "32768": lambda om, mi: grid_problem(om, mi, (32, 32, 32, 1))}


class Counted:
    """Counts SceneRenderer.render / jvp / vjp calls (the benchmark's instrumentation only)."""

    def __init__(self, cls):
        self.cls, self.calls, self.saved = cls, {"render": 0, "jvp": 0, "vjp": 0, "linearise": 0}, {}

    def __enter__(self):
        for name in self.calls:
            fn = self.saved[name] = getattr(self.cls, name)

            def wrapped(obj, *a, _fn=fn, _name=name, **k):
                self.calls[_name] += 1
                return _fn(obj, *a, **k)
            setattr(self.cls, name, wrapped)
        return self

    def __exit__(self, *exc):
        for name, fn in self.saved.items():
            setattr(self.cls, name, fn)


def _median_seconds(dr, r, op, repeats):
    """Median seconds of ``op(values, 0)`` on renderer r (after one untimed call), fresh values each
    time (no cache)."""
    x = r.values()
    op(x, 0)
    ts = []
    for i in range(repeats):
        xi = {k: v * np.float32(1 + 0.01 * (i + 1)) for k, v in x.items()}
        t = time.perf_counter()
        op(xi, 0)
        dr.sync_thread()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def render_seconds(mi, dr, scene, keys, sensors, wavefront, repeats=7):
    """Median seconds of one primal render of all the views."""
    from optical_models.fitting.bridge import SceneRenderer
    r = SceneRenderer(scene, keys, sensors, spp=SPP, wavefront=wavefront)
    return _median_seconds(dr, r, r.render, repeats)


def linearise_seconds(mi, dr, scene, keys, sensors, repeats=7):
    """Median seconds of one one-pass linearisation (images and the dense Jacobian) of all the
    views, or None where it does not apply."""
    from optical_models.fitting.bridge import SceneRenderer
    r = SceneRenderer(scene, keys, sensors, spp=SPP)
    if not r.one_pass():
        return None
    return _median_seconds(dr, r, r.linearise, repeats)


SETTINGS = {   # name: (one wavefront, one-pass Jacobian, linear solve up to 64 unknowns, above)
    "before": (False, False, "qr", "lineax-cg"),
    "after-qr": (True, False, "qr", None),
    "after": (True, False, "cg", "cg"),
    "exact-jacobian": (True, True, "cholesky", None),
    "exact-jacobian-qr": (True, True, "qr", None),
}
SOLVES = {"qr": "dense Jacobian + QR", "cholesky": "dense Jacobian + Cholesky", "lineax-cg": "lineax Normal(CG), %d it.",
          "cg": "CGLS (normal_cg), %d it."}


def step_cost(om, mi, dr, problem, setting, steps, cg):
    from optical_models.fitting import fit as F
    from optical_models.fitting import optimise as O
    from optical_models.fitting import views as V
    from optical_models.fitting.bridge import SceneRenderer
    n = int(problem)
    wavefront, one_pass, small, large = SETTINGS[setting]
    solve = small if n <= F.LM_DENSE_MAX else large
    if solve is None:
        return None
    vol, true, scene, params = PROBLEMS[problem](om, mi)
    sensors, held = views(om, vol, SPP)
    targets = V.render_views(true, sensors)
    held_target = V.render_views(true, [held])[0]
    keys = F.resolve_keys(mi.traverse(scene), list(params))
    log = []
    # fit() takes 'cholesky', 'qr' or 'cg'; the old lineax solve is swapped in under the name 'cg'
    SceneRenderer.WAVEFRONT, SceneRenderer.ONE_PASS = wavefront, one_pass
    F.make_solver = lambda o, lr, k, lm: O.make_solver(o, lr, k, solve if lm == "cg" else lm)
    try:
        with Counted(SceneRenderer) as counted, O.step_hook(lambda dt: log.append((dt, dict(counted.calls)))):
            r = F.fit(scene, list(targets), sensors, params=params, optimiser="lm",
                      lm_solver=solve if solve in ("qr", "cholesky") else "cg", cg_steps=cg, max_steps=steps, spp=SPP,
                      held_out=(held, held_target), progress=False)
    finally:
        SceneRenderer.WAVEFRONT, SceneRenderer.ONE_PASS, F.make_solver = True, True, O.make_solver
    per_view = render_seconds(mi, dr, scene, keys, sensors, False)
    one_launch = render_seconds(mi, dr, scene, keys, sensors, True)
    one_pass_s = linearise_seconds(mi, dr, scene, keys, sensors) if one_pass else None
    dts = [dt for dt, _ in log[1:]]
    counts = [{k: log[i][1][k] - log[i - 1][1][k] for k in log[i][1]} for i in range(1, len(log))]
    step_s = float(np.median(dts))
    median = lambda key: float(np.median([c[key] for c in counts]))
    return {"unknowns": n, "setting": setting, "wavefront": wavefront, "one_pass_jacobian": one_pass_s is not None,
            "linear_solve": SOLVES[solve] % cg if "%" in SOLVES[solve] else SOLVES[solve],
            "steps": len(log), "step_s": step_s, "step_s_all": dts, "first_step_s": log[0][0],
            "renders_per_step": median("render"), "jvps_per_step": median("jvp"), "vjps_per_step": median("vjp"),
            "one_pass_linearisations_per_step": median("linearise") if one_pass_s is not None else 0.0,
            "render_s_per_view_calls": per_view, "render_s_one_launch": one_launch,
            "one_pass_s": one_pass_s, "one_pass_in_renders_one_launch": one_pass_s / one_launch if one_pass_s else None,
            "step_in_renders_per_view_calls": step_s / per_view, "step_in_renders_one_launch": step_s / one_launch,
            "loss_initial": r.initial_loss, "loss_final": r.final_loss, "held_out_psnr_db": r.held_out["psnr_db"]}


def chart(rows):
    fig, axes = subplots(1, 2, figsize=(13, 6))
    for setting, style in (("before", "o--"), ("after-qr", "^:"), ("after", "s-"), ("exact-jacobian", "D-"),
                           ("exact-jacobian-qr", "v:")):
        for solve in sorted({r["linear_solve"] for r in rows if r["setting"] == setting}):
            sel = sorted((r for r in rows if r["setting"] == setting and r["linear_solve"] == solve),
                         key=lambda r: r["unknowns"])
            n, label = [r["unknowns"] for r in sel], "%s: %s" % (setting, solve)
            axes[0].plot(n, [r["step_s"] for r in sel], style, label=label)
            axes[1].plot(n, [r["step_in_renders_per_view_calls"] for r in sel], style, label=label + " / per-view render")
            axes[1].plot(n, [r["step_in_renders_one_launch"] for r in sel], style, alpha=0.4,
                         label=label + " / one-launch render")
    axes[1].axhline(5, color="k", lw=0.8, ls=":", label="target: 5 renders")
    for ax, label in zip(axes, ("seconds per LM step", "LM step / one render of all views")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("unknowns")
        ax.set_ylabel(label)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
    fig.suptitle("Gauss-Newton (LM) step cost, %d views %d^2 %d spp, dvr_emission_absorption" % (VIEWS, SIZE, SPP))
    fig.tight_layout()
    return fig


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--steps", type=int, default=4, help="LM steps per run (the first is not timed)")
    ap.add_argument("--cg", type=int, nargs="+", default=[2, 4],
                    help="CG iterations per step: one 'after' row each; 'before' above 64 unknowns uses the largest")
    ap.add_argument("--out", default=None, help="results folder (default benchmarks/)")
    ap.add_argument("--row", nargs=3, metavar=("UNKNOWNS", "SETTING", "CG"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.row:   # one row in this process (its fit and its render baselines side by side)
        import optical_models as om
        om.use()
        import drjit as dr
        import mitsuba as mi
        row = step_cost(om, mi, dr, args.row[0], args.row[1], args.steps, int(args.row[2]))
        print("ROW " + json.dumps(row))
        return
    load0 = list(os.getloadavg())
    rows = []
    print("%8s %-17s %-30s %8s %7s %5s %5s %5s %10s %10s %9s" % (
        "unknowns", "setting", "linear solve", "step s", "renders", "J v", "J^T w", "1pass", "x render*", "x render1",
        "PSNR dB"))
    runs = [(p, s, k) for p in args.problems for s in args.settings
            for k in (args.cg if s == "after" else [max(args.cg)])]
    for p, s, k in runs:
        # one process per row: a long-lived process rendering many scenes can hang in the JIT (Mitsuba #1533)
        out = subprocess.run([sys.executable, "-m", "benchmarks.fit_gn", "--steps", str(args.steps),
                              "--row", p, s, str(k)], capture_output=True, text=True, cwd=ROOT)
        lines = [line for line in out.stdout.splitlines() if line.startswith("ROW ")]
        if out.returncode or not lines:
            sys.exit("row %s %s %d failed:\n%s" % (p, s, k, out.stderr[-3000:]))
        row = json.loads(lines[-1][4:])
        if row is None:
            continue
        rows.append(row)
        print("%8d %-17s %-30s %8.2f %7.0f %5.0f %5.0f %5.0f %10.1f %10.1f %9.2f" % (
            row["unknowns"], s, row["linear_solve"], row["step_s"], row["renders_per_step"], row["jvps_per_step"],
            row["vjps_per_step"], row["one_pass_linearisations_per_step"], row["step_in_renders_per_view_calls"],
            row["step_in_renders_one_launch"], row["held_out_psnr_db"]), flush=True)
        if row["one_pass_s"]:
            print("%8s one pass alone (images + Jacobian): %.3f s = %.2f one-launch renders" % (
                "", row["one_pass_s"], row["one_pass_in_renders_one_launch"]), flush=True)
    print("x render*: step / one render of all views as per-view calls; x render1: / one wavefront render; "
          "1pass: one-pass linearisations (images + dense Jacobian, fitting.tf_jacobian)")
    kw = {"out_dir": args.out} if args.out else {}
    result = {"benchmark": "fit_gn", "views": VIEWS, "size": SIZE, "spp": SPP, "steps": args.steps, "cg": args.cg,
              "loadavg_start": load0, "rows": rows}
    print(write_results("fit_gn", result, **kw))
    print(save_chart(chart(rows), "fit_gn", **kw))


if __name__ == "__main__":
    main()
