"""Inverse-rendering benchmark: ``python -m benchmarks.fit [--problems NAME ...]``.

Problems (``--problems``, default all; each row names the problem it came from):

``tf``          Transfer-function recovery (neghip CT, dvr_emission_absorption, Levenberg-Marquardt):
                targets rendered with a known TF, fit from a different one; max relative error of
                the control values and image PSNR.
``extinction``  The smoke's extinction grid (downsampled to 32^3) from 8 orbit views under
                dvr_emission_absorption and dvr_single_scatter (L-BFGS), targets by the same model.
``multiple``    The smoke's extinction under multiple scattering (albedo 0.9, sun + sky), targets
                rendered by dvr_multiple_mc at TARGET_SPP (not by a fitting model):
                every fit TOTAL_S (5 minutes) from the same flat start:
                - dvr_discrete_ordinates (S4 on a 16^3 solve grid) with L-BFGS, the solve held
                  fixed between re-solves (``fit_ms.HeldSolve``);
                - MC + Adam as before (lr 0.1, 4 spp), and Mitsuba's tutorial (prbvolpath +
                  mi.ad.Adam);
                - MC + Adam coarse to fine 8-16-32 with ``integrators.mc_adjoint``'s decorrelated
                  adjoint, a learning rate per level and 16 spp (``fit_ms.EXTINCTION``), in
                  TOTAL_S - EVAL_S (the fit's own setup and final render inside TOTAL_S).
``albedo``      An albedo grid under multiple scattering (known extinction), MC + Adam.

Held-out scores. A deterministic model is scored at its targets' own spp and seed (the true
volume scores exactly). A Monte Carlo problem is scored by dvr_multiple_mc rendering the
held-out view of the fitted volume at SCORE_SPP against the held-out target at SCORE_SPP (another
seed); ``noise_ceiling_db`` is the true volume scored the same way, what render noise alone
leaves (the old 64-spp score against a 256-spp target capped every fit near 30 dB).

Wall times include JAX tracing and Dr.Jit kernel compilation (``first_step_s`` reports the
first step). Writes benchmarks/results/fit.json (rows of the problems not run are kept from
the previous file, each row naming its commit) and benchmarks/charts/fit.png.
"""
import argparse
import json
import os
import pathlib
import time

import numpy as np

from benchmarks.common import HERE, save_chart, subplots, write_results

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
PROBLEMS = ("tf", "extinction", "multiple", "albedo")
SIZE = 32          # image width = height
VIEWS = 8
SMOKE_TAU = 40.0   # peak extinction per unit length of the smoke in a 0.5 x 1 x 0.5 box
TF_STEPS = 12      # Levenberg-Marquardt steps of the TF recovery
NOISE = 1e-3       # per-pixel image noise for the predicted TF identifiability
BUDGET_S = {"dvr_emission_absorption": 45, "dvr_single_scatter": 60}


def smoke_volume(om):
    from optical_models.fitting.fit import resample
    v = om.load_volume(DATA / "smoke_density_111x222x112_float16.raw")
    d = np.maximum(resample(v.data[..., None], (32, 32, 32, 1))[..., 0], 0)
    return om.Volume(d / d.max() * SMOKE_TAU, spacing=(0.5 / 32, 1 / 32, 0.5 / 32))


def views(om, vol, spp):
    from optical_models.fitting import views as V
    return (V.orbit_sensors(vol, V.orbit_views(VIEWS), SIZE, SIZE, spp),
            V.orbit_sensors(vol, V.held_out_view(VIEWS), SIZE, SIZE, spp)[0])


def rel_err(x, ref):
    return float(np.linalg.norm(np.ravel(x) - np.ravel(ref)) / np.linalg.norm(np.ravel(ref)))


def tf_recovery(om, mi):
    from optical_models.fitting import fit as F
    from optical_models.fitting import views as V
    vol = om.load_volume(DATA / "neghip_64x64x64_uint8.nhdr")
    true = om.TransferFunction.preset("neghip")
    tau = np.maximum(true.values()["tau"], 0.01)
    true = om.TransferFunction(true.x, tau, true.values()["albedo"], true.values()["emission"], true.field_range)
    start = om.TransferFunction(true.x, tau * np.linspace(0.5, 1.6, len(true.x))[:, None],
                                true.values()["albedo"], np.full_like(tau, 0.5), true.field_range)
    scene_of = lambda tf: mi.load_dict(om.scene_for_volume(vol, transfer_function=tf, width=SIZE,
                                                           height=SIZE, model="dvr_emission_absorption", spp=4))
    sensors, held = views(om, vol, 4)
    targets = V.render_views(scene_of(true), sensors[:4])
    held_target = V.render_views(scene_of(true), [held])[0]
    t = time.perf_counter()
    r = F.fit(scene_of(start), list(targets), sensors[:4], params={"tf.tau": None, "tf.emission": None},
              optimiser="lm", max_steps=TF_STEPS, held_out=(held, held_target), progress=False)
    wall = time.perf_counter() - t
    keys = sorted(r.values, key=lambda k: not k.endswith(".tau"))       # tau first, then emission
    fitted = np.concatenate([r.values[k].ravel() for k in keys])
    ref = np.concatenate([tau.ravel(), true.values()["emission"].ravel()])
    err = np.abs(fitted - ref) / ref
    names = ["%s[x=%g,%s]" % (n, x, c) for n in ("tau", "emission") for x in true.x for c in "rgb"]
    return {"problem": "TF recovery (neghip 64^3, %d control points, tau+emission)" % len(true.x),
            "model": "dvr_emission_absorption",
            "method": "optimistix LM, dense Jacobian (forward mode) + QR, float64, Marquardt scaling",
            "max_rel_control_error": float(err.max()),
            "control_errors": dict(zip(names, err.round(5).tolist())),
            "identifiability": identifiability(om, mi, scene_of(true), sensors[:4], keys),
            "train_psnr_db": r.train_psnr, "held_out_psnr_db": r.held_out["psnr_db"],
            "wall_s": wall, "first_step_s": r.timings["first_step_s"], "steps": r.timings["steps"],
            "renders": r.timings["renders"], "loss_initial": r.initial_loss, "loss_final": r.final_loss}


def identifiability(om, mi, scene, sensors, keys):
    """Which TF control values the views constrain: the dense Jacobian of the renders with
    respect to log(control value) at the true TF, column-scaled; the predicted 1-sigma relative
    error of each value for image noise of NOISE per pixel (float32 renders are ~1e-7)."""
    from optical_models.fitting.bridge import SceneRenderer
    r = SceneRenderer(scene, keys, sensors)
    x = r.values()
    J = r.jacobian(x, 0).reshape(sum(v.size for v in x.values()), -1).T.astype(np.float64)
    J = J * np.concatenate([x[k].ravel() for k in keys])                  # d image / d log value
    norms = np.linalg.norm(J, axis=0)
    s = np.linalg.svd(J / norms, compute_uv=False)
    std = np.sqrt(np.diag(np.linalg.inv(J.T @ J))) * NOISE
    return {"scaled_condition_number": float(s[0] / s[-1]), "noise_per_pixel": NOISE,
            "max_predicted_rel_std": float(std.max()), "min_column_norm": float(norms.min()),
            "max_column_norm": float(norms.max())}


def smoke_scene(om, mi, vol, model, sigma_t=None, albedo=0.8, emission=0.0, scale=1.0, integrator_params=None):
    ip = {"max_depth": -1} if model in ("dvr_multiple_mc", "volpath", "prbvolpath") else {}
    ip.update(integrator_params or {})
    sd = om.scene_for_volume(vol, model=model, width=SIZE, height=SIZE, spp=4, integrator_params=ip)
    med = sd["volume_box"]["interior"]
    # a grid of any resolution spans the smoke's bbox
    over_bbox = lambda a: om.Volume(a, spacing=tuple(np.asarray(vol.extent) / np.shape(a)[2::-1]),
                                    origin=vol.origin).to_mitsuba()
    if sigma_t is not None:
        med["sigma_t"] = over_bbox(sigma_t)
    med["albedo"] = albedo if np.ndim(albedo) == 0 else over_bbox(albedo)
    # Mitsuba's own integrators need Mitsuba's heterogeneous medium; ours render the dvr medium
    if model in ("volpath", "prbvolpath"):
        med = {"type": "heterogeneous", "sigma_t": med["sigma_t"], "albedo": med["albedo"], "scale": scale}
        sd["volume_box"]["interior"] = med
    elif emission:
        med["emission"] = emission
    return mi.load_dict(sd)


def smoke_extinction(om, mi, vol, model, targets, held_target, budget):
    """The deterministic rows: L-BFGS, coarse to fine, targets by the same model at 1 spp."""
    from optical_models.fitting import fit as F
    sensors, held = views(om, vol, 1)
    init = np.full(vol.data.shape, 0.1 * SMOKE_TAU, np.float32)
    scene = smoke_scene(om, mi, vol, model, sigma_t=init, emission=0.5)
    t = time.perf_counter()
    # scored at the targets' own spp and seed (same pixel positions): the true volume scores exactly
    r = F.fit(scene, list(targets), sensors, params={"sigma_t": None}, optimiser="lbfgs",
              coarse_to_fine=[8, 16], max_steps=400, spp=1, time_budget_s=budget,
              held_out=(held, held_target), progress=False)
    wall = time.perf_counter() - t
    (key,) = r.values
    return {"problem": "smoke extinction 32^3, %d views %dx%d" % (VIEWS, SIZE, SIZE), "model": model,
            "method": "optimistix lbfgs, coarse-to-fine 8-16-32", "targets": "%s, 1 spp" % model,
            "held_out_psnr_db": r.held_out["psnr_db"], "noise_ceiling_db": None,
            "noise_ceiling": "deterministic: the true volume reproduces the targets exactly",
            "train_psnr_db": r.train_psnr, "rel_volume_error": rel_err(r.values[key][..., 0], vol.data),
            "wall_s": wall, "first_step_s": r.timings["first_step_s"], "steps": r.timings["steps"],
            "renders": r.timings["renders"], "loss_initial": r.initial_loss, "loss_final": r.final_loss}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", nargs="+", choices=PROBLEMS, default=list(PROBLEMS),
                    help="which problems to run (rows of the others are kept from the previous results file)")
    args = ap.parse_args(argv)
    import drjit as dr
    import mitsuba as mi
    import optical_models as om
    from optical_models.fitting import views as V
    from optical_models.io.files import run_metadata
    om.use()
    t_all = time.perf_counter()
    commit = run_metadata()["git_commit"]
    rows = []

    def add(name, new):
        load = list(os.getloadavg())   # the machine is shared: budgets in seconds buy fewer steps under load
        for r in new:
            r.update(problem_set=name, git_commit=commit, loadavg_after=load)
        rows.extend(new)

    if "tf" in args.problems:
        add("tf", [tf_recovery(om, mi)])
        print(rows[-1], flush=True)
    vol = smoke_volume(om)
    if "extinction" in args.problems:
        sensors, held = views(om, vol, 1)
        for model in ("dvr_emission_absorption", "dvr_single_scatter"):
            ref = smoke_scene(om, mi, vol, model, emission=0.5)
            targets = V.render_views(ref, sensors, spp=1)
            held_target = V.render_views(ref, [held], spp=1)[0]
            add("extinction", [smoke_extinction(om, mi, vol, model, targets, held_target, BUDGET_S[model])])
            print(rows[-1], flush=True)
            dr.flush_kernel_cache()
    if "multiple" in args.problems:
        from benchmarks.fit_ms import multiple_scattering
        add("multiple", multiple_scattering(om, mi, dr, vol))
    if "albedo" in args.problems:
        from benchmarks.fit_ms import albedo_grid
        add("albedo", albedo_grid(om, mi, vol))
    report(rows, time.perf_counter() - t_all, args.problems)


def report(rows, total_s, problems):
    old = HERE / "results" / "fit.json"
    kept = []
    if old.exists() and set(problems) != set(PROBLEMS):
        kept = [r for r in json.loads(old.read_text()).get("rows", []) if r.get("problem_set") not in (None, *problems)]
    rows = sorted(kept + rows, key=lambda r: PROBLEMS.index(r.get("problem_set", "tf")))
    print("\n%-46s %-28s %9s %9s %9s %9s %8s" % ("problem", "model", "held dB", "ceiling", "vol err", "ctrl err",
                                                 "wall s"))
    for r in rows:
        ceiling = r.get("noise_ceiling_db")
        print("%-46s %-28s %9.2f %9s %9s %9s %8.1f" % (
            r["problem"][:46], r["model"][:28], r["held_out_psnr_db"], "%.2f" % ceiling if ceiling else "exact",
            "%.3f" % r["rel_volume_error"] if "rel_volume_error" in r else "-",
            "%.4f" % r["max_rel_control_error"] if "max_rel_control_error" in r else "-", r["wall_s"]))
    write_results("fit", {"note": "wall times include JAX tracing and Dr.Jit compilation (first_step_s); 2 shared "
                                  "CPU cores, llvm_ad_rgb; each row names the commit and problem set it ran at",
                          "problems_run": list(problems), "total_s": total_s, "rows": rows})
    chart(rows)


def chart(rows):
    labels = ["%s\n%s" % (r["problem"].split(",")[0][:30], r["model"][:30]) for r in rows]
    held = [r["held_out_psnr_db"] for r in rows]
    ceiling = [r.get("noise_ceiling_db") or np.nan for r in rows]
    wall = [r["wall_s"] for r in rows]
    fig, (a, b) = subplots(1, 2, figsize=(13, 5.5))
    y = np.arange(len(rows))
    a.barh(y, np.minimum(held, 60), color="tab:blue", label="held-out PSNR (capped at 60)")
    a.plot(ceiling, y, "k|", markersize=14, label="noise ceiling (true volume)")
    a.axvline(30, color="gray", lw=0.8, ls="--")
    a.set_yticks(y, labels)
    a.set_xlabel("held-out view PSNR (dB)")
    a.legend(fontsize=7, loc="lower right")
    b.barh(y, wall, color="tab:orange")
    b.set_yticks(y, [])
    b.set_xlabel("wall time (s)")
    for ax in (a, b):
        ax.invert_yaxis()
        ax.tick_params(axis="y", labelsize=7)
    fig.suptitle("optical-models fit: inverse rendering with optimistix")
    fig.tight_layout()
    save_chart(fig, "fit")


if __name__ == "__main__":
    main()
