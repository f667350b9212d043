"""Grid solvers' accuracy against cost: error vs solve time vs resolution/order.

Each grid-solver integrator renders g = E + S_1 + S_ms (single scattering exact,
the multiply scattered share S_ms from a voxel-grid solve), so its error against a
converged multiple-scattering reference (``dvr_multiple_mc``, max_depth -1) is the
error of the solver's S_ms alone. Scenes (32x32, sun only, isotropic, albedo 0.9):

``cube``   homogeneous ``dvr`` cube, sigma_t 2 over [-1, 1]^3 (optical depth 4 across);
``smoke``  the smoke density 111x222x112 (voxel 0.47619) as ``dvr`` extinction, scaled
           to a mean z-column optical depth of SMOKE_TAU.

Resolutions are voxels along the longest axis, and "32 32 32" = the medium
resampled to 32³ (the smoke downsampled to 32³).

For every knob (zonal resolution; ordinates order at two resolutions; P_N order when
``dvr_pn`` is registered): solve_s = ``integrator.solution.solve_time``; cold_s = wall
time of the first render including grid resampling, the solve and JIT compilation;
warm_s = a second render (the solution is cached per scene state, so no solve) with
another seed; x is the mean of the two renders. error = ||x - ref|| / ||ref||, with
the noise of the reference and of x (each from two independent halves: pixel
footprint and Monte Carlo noise) subtracted in quadrature. ``dvr_single_scatter`` (no S_ms) gives the model-error floor.

Run:  python -m benchmarks.grid_solvers [--spp-ref N] [--spp N] [--size N] [--equal-error]
(--equal-error: S8 at 32³ on an HG cube against dvr_multiple_mc at equal error, ``equal_error``)
Writes benchmarks/results/grid_solvers.json and benchmarks/charts/grid_solvers.png.
"""
import argparse
import json
import pathlib
import time
import warnings

import numpy as np

from benchmarks.common import panel_row, save_chart, write_results
from optical_models.app import bench, bench_scenes as scenes

SMOKE_TAU = 4.0
ALBEDO = 0.9
SUN = {"type": "directional", "direction": [0.3, -1.0, -0.4], "irradiance": {"type": "rgb", "value": [2.0] * 3}}
R32 = "32 32 32"          # 32³ voxels (the smoke's are then anisotropic: 3.5 x 6.9 x 3.5)
SERIES = [("zonal", "dvr_zonal", "resolution", [{"resolution": r} for r in (6, 8, 12, 16, R32)]),
          ("ordinates r8", "dvr_discrete_ordinates", "order", [{"resolution": 8, "order": n} for n in (2, 4, 8)]),
          ("ordinates r12", "dvr_discrete_ordinates", "order", [{"resolution": 12, "order": n} for n in (2, 4, 8)]),
          ("ordinates 32³", "dvr_discrete_ordinates", "order", [{"resolution": R32, "order": n} for n in (2, 4)]),
          ("pn r12", "dvr_pn", "order", [{"resolution": 12, "order": n} for n in (1, 3)]),
          ("pn 32³", "dvr_pn", "order", [{"resolution": R32, "order": n} for n in (1, 3)])]
TIMING = ("solve_s: integrator.solution.solve_time; cold_s: first mi.render + dr.eval + sync, including "
          "the grid resampling, the solve and JIT compilation; warm_s: a second render of the same "
          "scene (solution cached, compile excluded)")


def cube_scene(size, sigma_t=2.0, phase=None, albedo=ALBEDO):
    import mitsuba as mi
    T = mi.ScalarTransform4f
    interior = {"type": "dvr", "sigma_t": sigma_t, "albedo": albedo}
    if phase:
        interior["phase"] = phase
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}}},
        "box": {"type": "cube", "bsdf": {"type": "null"},
                "interior": interior},
        "sun": SUN})


def piecewise_constant(vol, cells, sub=8, repeat=4):
    """``vol`` made constant on cells³ blocks of its bbox (each the mean of sub³ nearest-voxel samples),
    stored with ``repeat`` voxels per block and axis, so that a grid solve at ``cells`` voxels holds the
    medium exactly (the dvr medium interpolates trilinearly; the solver's 2x sub-cell samples then fall
    between equal voxels)."""
    import dataclasses
    idx = [np.minimum(((np.arange(cells * sub) + 0.5) / (cells * sub) * n).astype(int), n - 1) for n in vol.data.shape[:3]]
    block = vol.data[np.ix_(*idx)].astype(np.float64).reshape(cells, sub, cells, sub, cells, sub).mean((1, 3, 5))
    for axis in range(3):
        block = np.repeat(block, repeat, axis)
    return dataclasses.replace(vol, data=block.astype(np.float32), spacing=tuple(vol.extent / (cells * repeat)))


def smoke_scene(size, cells=None):
    """The smoke scene; ``cells``: its extinction made constant on cells³ blocks (``piecewise_constant``)."""
    import mitsuba as mi
    import optical_models as om
    vol = scenes.smoke_density()
    vol.data *= np.float32(SMOKE_TAU / scenes.SMOKE_TAU)
    if cells:
        vol = piecewise_constant(vol, cells)
    sun = dict(SUN, direction=scenes._unit_normalised(SUN["direction"]))
    d = om.scene_for_volume(vol, None, width=size, height=size, light=sun)
    d.pop("background", None)
    d["volume_box"]["interior"]["albedo"] = ALBEDO
    return mi.load_dict(d)


def timed_render(scene, integrator, spp, seed):
    """(image as float64, wall seconds) of one synchronised render."""
    import drjit as dr
    import mitsuba as mi
    t0 = time.perf_counter()
    img = mi.render(scene, integrator=integrator, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return np.array(img, np.float64), time.perf_counter() - t0


def reference(scene, spp, log):
    import mitsuba as mi
    mc = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1})
    a, ta = timed_render(scene, mc, spp // 2, 101)
    b, tb = timed_render(scene, mc, spp // 2, 202)
    ref = (a + b) / 2
    noise = bench.rel_l2(a, b) / 2   # ||a-b||/2 = noise of the mean of the halves
    log("  reference dvr_multiple_mc %d spp: %.1f s, noise %.4f" % (spp, ta + tb, noise))
    return ref, {"model": "dvr_multiple_mc", "spp": spp, "time_s": ta + tb, "noise_rel_l2": noise}


def _pair(scene, integrator, spp):
    """Two independent renders (seeds 1, 2; the first is the cold one): their mean, its noise, times."""
    a, cold = timed_render(scene, integrator, spp, 1)
    b, warm = timed_render(scene, integrator, spp, 2)
    return (a + b) / 2, bench.rel_l2(a, b) / 2, cold, warm


def _err(x, ref, noise, own_noise):
    e = bench.rel_l2(x, ref)
    return float(np.sqrt(max(e * e - noise * noise - own_noise * own_noise, 0.0))), float(e)


def run_scene(name, scene, spp_ref, spp, log):
    import mitsuba as mi
    from optical_models.io.scenes import plugin_exists
    log("scene %s" % name)
    ref, refinfo = reference(scene, spp_ref, log)
    noise = refinfo["noise_rel_l2"]
    single = mi.load_dict({"type": "dvr_single_scatter"})
    x, own, _, t = _pair(scene, single, spp)
    e, raw = _err(x, ref, noise, own)
    floor = {"rel_l2": e, "raw_rel_l2": raw, "noise_rel_l2": own, "warm_s": t}
    log("  single scatter floor: error %.4f, %.2f s" % (floor["rel_l2"], t))
    out = {"reference": refinfo, "single_scatter": floor, "series": []}
    for label, model, knob, configs in SERIES:
        if not plugin_exists(model):
            log("  %s: not registered, skipped" % model)
            continue
        pts = []
        for params in configs:
            integ = mi.load_dict(dict(type=model, **params))
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                x, own, cold, warm = _pair(scene, integ, spp)
            sol = integ.solution
            e, raw = _err(x, ref, noise, own)
            p = dict(params, knob=int(str(params[knob]).split()[0]), solve_s=float(sol.solve_time), cold_s=cold, warm_s=warm,
                     rel_l2=e, raw_rel_l2=raw, noise_rel_l2=own, iterations=int(np.max(sol.iterations)),
                     converged=bool(sol.converged), warnings=sorted({str(w.message)[:160] for w in caught}))
            pts.append(p)
            log("  %-14s %s=%-3s res=%-3s solve %7.2f s  cold %7.2f s  warm %5.2f s  it %4d  err %.4f%s"
                % (label, knob, params[knob], params.get("resolution"), p["solve_s"], cold, warm,
                   p["iterations"], e, "  [%d warnings]" % len(caught) if caught else ""))
        out["series"].append({"label": label, "model": model, "knob": knob, "points": pts})
    return out


EQUAL_ERROR = {"scenes": {"cube": "HG cube: dvr sigma_t 1.5 over [-1, 1]^3 (optical depth 3 across), albedo 0.9, HG g 0.5",
                          "smoke": "the smoke scene above (isotropic, albedo 0.9), S8 on it resampled to 32³"},
               "grid": ("dvr_discrete_ordinates", {"order": 8, "resolution": R32, "tol": 3e-3, "stop": "max"}),
               "mc_spp": (16, 256, 1024)}


def equal_error(name, size, spp_ref, spp, log, direct="exact"):
    """S8 at 32³ against dvr_multiple_mc at equal relative L2 error, both measured in this run: the grid's
    error e_g (reference noise removed) at ``spp``, its time solve_s + a warm render's; MC's warm time and
    error at each of mc_spp, and MC's time for e_g from its largest-spp point, t·(e_mc/e_g)² (MC noise
    ~ 1/sqrt(spp); its bias is 0). cold_s: the grid's first render, compilation included. solve_s is the
    process's first solve (JAX compilation included, or loaded from the persistent cache when an earlier
    process compiled the same programs: jax_cache_entries counts its files at the start);
    warm_solve_s: the same solve again by a second integrator in this process (compiled), ratio_warm
    with it (MC's times are warm too); again_wall_s: that second integrator's whole first render
    (resampling, the supersampled first-collision walks, solve, moments, render; compiled). The solve's
    tol 3e-3 with stop 'max' (default 1e-4, elementwise) is matched to the grid's own error: against a
    tol-1e-6 GMRES solve the gather's moments are off by 0.35% (cube, source iteration, 8 sweeps) in
    relative L2 (``solvers/ordinates.py``); on the smoke (probe rho 0.67 > 0.6: DSA-preconditioned
    GMRES, 12 sweeps + matvecs) the collided radiance by 0.05% and the in-scattered source S by 0.23%
    (source iteration, 23 sweeps, before DSA: 0.18% and 1.1%), where the images' errors are ~1.6% and ~2.6%.
    ``direct``: the grid's S_1 (``exact`` feelers or ``grid``, from the solve)."""
    import mitsuba as mi
    scene = cube_scene(size, 1.5, {"type": "hg", "g": 0.5}) if name == "cube" else smoke_scene(size)
    log("scene %s" % name)
    ref, refinfo = reference(scene, spp_ref, log)
    noise = refinfo["noise_rel_l2"]
    model, params = EQUAL_ERROR["grid"]
    params = dict(params, direct=direct)
    integ = mi.load_dict(dict(type=model, **params))
    again = mi.load_dict(dict(type=model, **params))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x, cold = timed_render(scene, integ, spp, 1)
        _, warm = timed_render(scene, integ, spp, 2)
        _, again_wall = timed_render(scene, again, spp, 3)
    e_grid = _err(x, ref, noise, 0.0)[0]
    t_grid = float(integ.solution.solve_time) + warm
    t_again = float(again.solution.solve_time) + warm
    mc = mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1})
    timed_render(scene, mc, 1, 0)                                            # compile
    points = []
    for n in EQUAL_ERROR["mc_spp"]:
        y, t = timed_render(scene, mc, n, 3)
        points.append({"spp": n, "warm_s": t, "rel_l2": _err(y, ref, noise, 0.0)[0]})
        log("  dvr_multiple_mc %4d spp: %.2f s, error %.4f" % (n, t, points[-1]["rel_l2"]))
    last = points[-1]
    t_mc = last["warm_s"] * (last["rel_l2"] / max(e_grid, 1e-9)) ** 2
    out = {"description": EQUAL_ERROR["scenes"][name], "reference": refinfo, "grid": {
        "model": model, "params": params, "spp": spp, "rel_l2": e_grid, "solve_s": float(integ.solution.solve_time),
        "warm_solve_s": float(again.solution.solve_time), "again_wall_s": again_wall, "warm_render_s": warm, "cold_s": cold, "time_s": t_grid,
        "iterations": int(np.max(integ.solution.iterations)), "method": integ.solution.method},
        "mc": points, "mc_time_at_grid_error_s": t_mc, "ratio": t_grid / t_mc, "ratio_warm": t_again / t_mc}
    log("  %s %s: error %.4f, solve %.1f s (again %.1f s, its whole render %.1f s) + render %.2f s (cold %.1f s); "
        "MC for that error %.2f s; ratio %.2f (warm solve %.2f)"
        % (model, params, e_grid, out["grid"]["solve_s"], out["grid"]["warm_solve_s"], again_wall, warm, cold, t_mc,
           out["ratio"], out["ratio_warm"]))
    return out


def _jax_cache_entries():
    import jax
    d = jax.config.jax_compilation_cache_dir
    return len(list(pathlib.Path(d).glob("*"))) if d and pathlib.Path(d).is_dir() else 0


def chart(result):
    fig, panels = panel_row(result["scenes"], 6, 4.8)
    for ax, name, r in panels:
        for s in r["series"]:
            pts = [q for q in s["points"] if q["rel_l2"] > 0]
            if not pts:
                continue
            line, = ax.loglog([q["solve_s"] for q in pts], [q["rel_l2"] for q in pts], "o-", ms=4,
                              label="%s [%s]" % (s["label"], s["knob"]))
            for q in pts:
                ax.annotate("%g" % q["knob"], (q["solve_s"], q["rel_l2"]), fontsize=7,
                            color=line.get_color(), xytext=(3, 2), textcoords="offset points")
        fl, rf = r["single_scatter"]["rel_l2"], r["reference"]
        ax.axhline(fl, color="k", ls="--", lw=1, label="single scatter floor (no S_ms)")
        ax.axhline(rf["noise_rel_l2"], color="grey", ls=":", lw=1,
                   label="reference noise (MC %d spp)" % rf["spp"])
        ax.set_xlabel("solve time [s] (solution.solve_time)")
        ax.set_ylabel("relative L2 error vs dvr_multiple_mc (noise removed)")
        ax.set_title("%s, %dx%d" % (name, result["size"], result["size"]), fontsize=9)
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("grid solvers: error vs solve time  (%s, %s)" % (result["date"], result["machine"][:50]),
                 fontsize=8)
    fig.tight_layout()
    save_chart(fig, "grid_solvers")


def print_table(result, log=print):
    log("\n%-7s %-14s %-6s %8s %9s %9s %8s %6s %8s" % ("scene", "solver", "knob", "res", "solve_s", "cold_s",
                                                      "warm_s", "iters", "rel_l2"))
    for name, r in result["scenes"].items():
        for s in r["series"]:
            for q in s["points"]:
                log("%-7s %-14s %-6s %8s %9.2f %9.2f %8.2f %6d %8.4f" % (
                    name, s["label"], "%s=%g" % (s["knob"][0], q["knob"]), q["resolution"], q["solve_s"],
                    q["cold_s"], q["warm_s"], q["iterations"], q["rel_l2"]))
        log("%-7s %-14s %-6s %8s %9s %9s %8.2f %6s %8.4f" % (name, "single scatter", "-", "-", "-", "-",
                                                           r["single_scatter"]["warm_s"], "-",
                                                           r["single_scatter"]["rel_l2"]))
        log("%-7s reference noise %.4f (%d spp, %.1f s)" % (name, r["reference"]["noise_rel_l2"],
                                                            r["reference"]["spp"], r["reference"]["time_s"]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--spp-ref", type=int, default=16384)
    ap.add_argument("--spp", type=int, default=64, help="spp of each of the two grid-solver and single-scatter renders")
    ap.add_argument("--scenes", default="cube,smoke")
    ap.add_argument("--direct", default="exact", choices=("exact", "grid"),
                    help="--equal-error: the grid's S_1; rows of 'grid' are written as '<scene> direct grid'")
    ap.add_argument("--equal-error", action="store_true", help="only the S8-32³ vs MC equal-error run (EQUAL_ERROR), "
                    "written to results/grid_solvers_equal_error.json")
    a = ap.parse_args(argv)
    import optical_models as om
    om.use()
    if a.equal_error:
        meta = bench.bench_metadata(a.size, False)
        import optical_models.solvers  # noqa: F401  (configures the persistent JAX cache)
        meta.update(jax_cache_entries=_jax_cache_entries())
        suffix = "" if a.direct == "exact" else " direct grid"
        meta.update(scenes={n + suffix: dict(equal_error(n, a.size, a.spp_ref, a.spp, print, a.direct), spp_ref=a.spp_ref)
                            for n in a.scenes.split(",")})
        path = pathlib.Path(__file__).parent / "results" / "grid_solvers_equal_error.json"
        old = json.loads(path.read_text()) if path.exists() else {}
        for n, r in old.get("scenes", {}).items():          # scenes not rerun keep their own commit
            meta["scenes"].setdefault(n, dict(r, measured_at=r.get("measured_at", old.get("git_commit"))))
        write_results("grid_solvers_equal_error", meta)
        return
    builders = {"cube": cube_scene, "smoke": smoke_scene}
    meta = bench.bench_metadata(a.size, False)
    meta.update(timing=TIMING, size=a.size, spp=a.spp, smoke_tau=SMOKE_TAU, albedo=ALBEDO,
                error="relative L2 over pixels and RGB against dvr_multiple_mc, reference noise "
                      "and the render's own noise (noise_rel_l2, two seeds) subtracted in quadrature (raw_rel_l2 without)")
    result = dict(meta, scenes={})
    for name in a.scenes.split(","):
        result["scenes"][name] = run_scene(name, builders[name](a.size), a.spp_ref, a.spp, print)
    write_results("grid_solvers", result)
    chart(result)
    print_table(result)


if __name__ == "__main__":
    main()
