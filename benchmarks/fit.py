"""Inverse-rendering benchmark: ``python -m benchmarks.fit``.

1. Transfer-function recovery (neghip CT, dvr_emission_absorption, Levenberg-Marquardt):
   targets rendered with a known TF, fit from a different one; max relative error of
   the control values (target 1%) and image PSNR (target >= 45 dB).
2. Extinction grid of the smoke (downsampled to 32^3) from 8 orbit views under
   dvr_emission_absorption, dvr_single_scatter (LBFGS) and dvr_multiple_mc (Adam):
   held-out-view PSNR, relative volume error, wall time.
3. Albedo grid under multiple scattering (dvr_multiple_mc, Adam).
4. The tutorial approach (Mitsuba's prbvolpath + mi.ad.Adam, coarse to fine) on the
   multiple-scattering extinction problem with the same time budget; both fitted grids
   are scored by Mitsuba's volpath on the held-out view.

Wall times include JAX tracing and Dr.Jit kernel compilation of the first step
(``first_step_s`` reports it separately). Writes benchmarks/results/fit.json and
benchmarks/charts/fit.png.
"""
import argparse
import pathlib
import time

import numpy as np

from benchmarks.common import save_chart, subplots, write_results

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SIZE = 32          # image width = height
VIEWS = 8
SMOKE_TAU = 40.0   # peak extinction per unit length of the smoke in a 0.5 x 1 x 0.5 box
TF_STEPS = 12      # Levenberg-Marquardt steps of the TF recovery
TUTORIAL_LR = 0.02 # the tutorial's Adam learning rate (grid values in [0, 1], medium scale SMOKE_TAU)
MC_LR = 0.1        # Adam learning rate on log(sigma_t) (MC extinction fit)
ALBEDO_LR = 0.1    # Adam learning rate on logit(albedo)
ALBEDO_C2F = [8, 16]  # coarse-to-fine resolutions of the albedo fit
NOISE = 1e-3       # per-pixel image noise for the predicted TF identifiability
BUDGET_S = {"dvr_emission_absorption": 45, "dvr_single_scatter": 60, "dvr_multiple_mc": 60}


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


def smoke_scene(om, mi, vol, model, sigma_t=None, albedo=0.8, emission=0.0, scale=1.0):
    ip = {"max_depth": -1} if model in ("dvr_multiple_mc", "volpath", "prbvolpath") else {}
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


def smoke_extinction(om, mi, vol, model, optimiser, spp, targets, held_target, budget, target_model=None):
    from optical_models.fitting import fit as F
    sensors, held = views(om, vol, spp)
    init = np.full(vol.data.shape, 0.1 * SMOKE_TAU, np.float32)
    scene = smoke_scene(om, mi, vol, model, sigma_t=init, emission=0.5 if model != "dvr_multiple_mc" else 0.0)
    # the dvr medium's majorant grid (medium.py), which only the Monte Carlo model reads, keeps its
    # first resolution: dvr_multiple_mc renders the coarse levels upsampled to 32^3 in JAX
    mc = model == "dvr_multiple_mc"
    t = time.perf_counter()
    # deterministic models are scored at the targets' own spp and seed (same pixel positions)
    r = F.fit(scene, list(targets), sensors, params={"sigma_t": None}, optimiser=optimiser,
              coarse_to_fine=[8, 16], render_full_grid=mc, max_steps=400, spp=spp, learning_rate=MC_LR, time_budget_s=budget,
              held_out=(held, held_target), progress=False, eval_spp=64 if optimiser == "adam" else None)
    wall = time.perf_counter() - t
    (key,) = r.values
    return {"problem": "smoke extinction 32^3, %d views %dx%d" % (VIEWS, SIZE, SIZE), "model": model,
            "method": "optimistix %s, coarse-to-fine 8-16-32%s" % (
                optimiser, " (rendered upsampled to 32^3), lr %g, spp %d" % (MC_LR, spp) if mc else ""),
            "held_out_psnr_db": r.held_out["psnr_db"], "train_psnr_db": r.train_psnr,
            "rel_volume_error": rel_err(r.values[key][..., 0], vol.data), "wall_s": wall,
            "first_step_s": r.timings["first_step_s"], "steps": r.timings["steps"],
            "renders": r.timings["renders"], "loss_initial": r.initial_loss, "loss_final": r.final_loss,
            "_grid": r.values[key][..., 0]}


def tutorial_baseline(om, mi, dr, vol, targets, budget, spp):
    """Mitsuba's volume-optimisation tutorial as written: prbvolpath, a heterogeneous medium with
    ``scale`` = SMOKE_TAU over a grid in [0, 1] starting at 0.1 (our start), mi.ad.Adam(lr=0.02),
    values clipped to [1e-6, 1], upsampling 8 -> 16 -> 32 at 1/3 and 2/3 of the time budget; the
    same 8 views, spp and target images as our fit."""
    sensors, _ = views(om, vol, spp)
    scene = smoke_scene(om, mi, vol, "prbvolpath", sigma_t=np.full((8, 8, 8), 0.1, np.float32), scale=SMOKE_TAU)
    params = mi.traverse(scene)
    key = "volume_box.interior_medium.sigma_t.data"
    opt = mi.ad.Adam(lr=TUTORIAL_LR)
    opt[key] = params[key]
    params.update(opt)
    t0, it, res = time.perf_counter(), 0, 8
    levels = [(budget / 3, 16), (2 * budget / 3, 32)]
    while time.perf_counter() - t0 < budget:
        if levels and time.perf_counter() - t0 > levels[0][0]:
            res = levels.pop(0)[1]
            opt[key] = dr.resample(opt[key], (res, res, res, 1))
            params.update(opt)
        loss = 0
        for i, s in enumerate(sensors):
            img = mi.render(scene, params, sensor=s, spp=spp, seed=it * VIEWS + i)
            loss = loss + dr.mean(dr.square(img - mi.TensorXf(targets[i])), axis=None)
        dr.backward(loss / len(sensors))
        opt.step()
        opt[key] = dr.clip(opt[key], 1e-6, 1.0)
        params.update(opt)
        it += 1
    wall = time.perf_counter() - t0
    grid = np.array(params[key])[..., 0] * SMOKE_TAU
    if grid.shape != vol.data.shape:
        grid = np.array(dr.resample(mi.TensorXf(grid[..., None]), vol.data.shape + (1,)))[..., 0]
    return grid, wall, it


def score_with_volpath(om, mi, vol, grid, held_target):
    from optical_models.fitting import views as V
    from optical_models.io.metrics import psnr
    _, held = views(om, vol, 256)
    scene = smoke_scene(om, mi, vol, "volpath", sigma_t=grid)
    return psnr(V.render_views(scene, [held], spp=256)[0], held_target)


def albedo_grid(om, mi, vol, budget):
    from optical_models.fitting import fit as F
    from optical_models.fitting import views as V
    zz, yy, xx = np.meshgrid(*(np.linspace(0, 1, n) for n in vol.data.shape), indexing="ij")
    true = (0.35 + 0.6 * yy).astype(np.float32)            # albedo rising with height
    sensors, held = views(om, vol, 16)
    ref = smoke_scene(om, mi, vol, "dvr_multiple_mc", albedo=true)
    targets = V.render_views(ref, sensors, spp=256)
    held_target = V.render_views(ref, [held], spp=256)[0]
    scene = smoke_scene(om, mi, vol, "dvr_multiple_mc", albedo=np.full_like(true, 0.5))
    t = time.perf_counter()
    # coarse levels are rendered upsampled: the dvr medium needs all its grids at one resolution
    r = F.fit(scene, list(targets), sensors, params={"albedo": None}, optimiser="adam", max_steps=400, spp=8,
              coarse_to_fine=ALBEDO_C2F, render_full_grid=True, learning_rate=ALBEDO_LR, time_budget_s=budget,
              held_out=(held, held_target), progress=False, eval_spp=64)
    (key,) = r.values
    mask = vol.data > 0.05 * SMOKE_TAU                       # albedo is unobservable where tau ~ 0
    return {"problem": "albedo grid 32^3 (known extinction), %d views" % VIEWS, "model": "dvr_multiple_mc",
            "method": "optimistix adam, lr %g, coarse-to-fine 8-16-32 (rendered at 32^3)" % ALBEDO_LR,
            "held_out_psnr_db": r.held_out["psnr_db"], "train_psnr_db": r.train_psnr,
            "rel_volume_error": rel_err(r.values[key][..., 0][mask], true[mask]),
            "wall_s": time.perf_counter() - t, "first_step_s": r.timings["first_step_s"],
            "steps": r.timings["steps"], "renders": r.timings["renders"],
            "loss_initial": r.initial_loss, "loss_final": r.final_loss}


def main(argv=None):
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)   # --help, no options
    import drjit as dr
    import mitsuba as mi
    import optical_models as om
    from optical_models.fitting import views as V
    om.use()
    t_all = time.perf_counter()
    rows = [tf_recovery(om, mi)]
    print(rows[-1], flush=True)
    vol = smoke_volume(om)
    sensors, held = views(om, vol, 256)
    for model, optimiser, spp in (("dvr_emission_absorption", "lbfgs", 1), ("dvr_single_scatter", "lbfgs", 1),
                                  ("dvr_multiple_mc", "adam", 4)):
        if model == "dvr_multiple_mc":   # Mitsuba's volpath renders the targets both methods fit
            ref = smoke_scene(om, mi, vol, "volpath")
        else:
            ref = smoke_scene(om, mi, vol, model, emission=0.5)
        targets = V.render_views(ref, sensors, spp=256 if model == "dvr_multiple_mc" else spp)
        held_target = V.render_views(ref, [held], spp=256 if model == "dvr_multiple_mc" else spp)[0]
        row = smoke_extinction(om, mi, vol, model, optimiser, spp, targets, held_target, BUDGET_S[model])
        grid = row.pop("_grid")
        if model == "dvr_multiple_mc":
            row["held_out_psnr_volpath_db"] = score_with_volpath(om, mi, vol, grid, held_target)
            base, wall, iters = tutorial_baseline(om, mi, dr, vol, targets, row["wall_s"], spp)
            rows.append(row)
            print(rows[-1], flush=True)
            rows.append({"problem": row["problem"], "model": "prbvolpath (heterogeneous)",
                         "method": "tutorial: mi.ad.Adam, upsample 8-16-32", "steps": iters,
                         "held_out_psnr_volpath_db": score_with_volpath(om, mi, vol, base, held_target),
                         "rel_volume_error": rel_err(base, vol.data), "wall_s": wall})
        else:
            rows.append(row)
        print(rows[-1], flush=True)
    rows.append(albedo_grid(om, mi, vol, 60))
    print(rows[-1], flush=True)
    report(rows, time.perf_counter() - t_all)


def report(rows, total_s):
    print("\n%-46s %-28s %9s %9s %9s %8s" % ("problem", "model", "held dB", "vol err", "ctrl err", "wall s"))
    for r in rows:
        held = r.get("held_out_psnr_volpath_db", r.get("held_out_psnr_db"))
        print("%-46s %-28s %9.2f %9s %9s %8.1f" % (
            r["problem"][:46], r["model"][:28], held,
            "%.3f" % r["rel_volume_error"] if "rel_volume_error" in r else "-",
            "%.4f" % r["max_rel_control_error"] if "max_rel_control_error" in r else "-", r["wall_s"]))
    write_results("fit", {"note": "wall times include JAX tracing and Dr.Jit compilation of the first step "
                                  "(first_step_s); 2 shared CPU cores, llvm_ad_rgb",
                          "total_s": total_s, "rows": rows})
    chart(rows)


def chart(rows):
    labels = ["%s\n%s" % (r["problem"].split(",")[0][:24], r["model"][:24]) for r in rows]
    held = [r.get("held_out_psnr_volpath_db", r.get("held_out_psnr_db", 0)) for r in rows]
    wall = [r["wall_s"] for r in rows]
    fig, (a, b) = subplots(1, 2, figsize=(13, 4.5))
    a.barh(labels, held, color="tab:blue")
    a.set_xlabel("held-out view PSNR (dB)")
    b.barh(labels, wall, color="tab:orange")
    b.set_xlabel("wall time (s)")
    for ax in (a, b):
        ax.invert_yaxis()
        ax.tick_params(axis="y", labelsize=7)
    b.set_yticklabels([])
    fig.suptitle("optical-models fit: inverse rendering with optimistix")
    fig.tight_layout()
    save_chart(fig, "fit")


if __name__ == "__main__":
    main()
