"""Error versus time: dvr_multiple_mc (majorant-grid DDA tracking) against Mitsuba's volpath.

Scenes: the smoke (albedo 0.95, extinction scaled so the mean optical depth through its
occupied columns along the view axis is 10) and the headsq CT with a density mapping
(ramp 400..1600 -> 0..1, albedo 0.9, mean optical depth 5), both under a directional light
and a constant sky, 64x64, max_depth -1. Reference: the average of both integrators at
REF_SPP each (both unbiased). Times are warm (each spp rendered once before timing, so JIT
compilation is excluded) wall times of mi.render + dr.eval. Equal-time RMSE ratio: for each
integrator c = median(RMSE·sqrt(t)) (Monte Carlo error ~ t^-1/2); ratio = c_ours/c_volpath,
reported with the measured points. Run:  .venv/bin/python -m benchmarks.mc_vs_volpath
"""
import argparse
import os
import pathlib
import time

import numpy as np

from benchmarks.common import save_chart, subplots, write_results

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
SIZE = int(os.environ.get("BENCH_SIZE", 64))
REF_SPP = int(os.environ.get("BENCH_REF_SPP", 512))
SPPS = [1, 2, 4, 8, 16, 32]
INTEGRATORS = ["dvr_multiple_mc", "volpath"]


def _scene(mi, sigma, extent, albedo, view_axis_tau):
    ext = np.asarray(extent, np.float64) / max(extent) * 2.0
    tw = mi.ScalarTransform4f().translate((-ext / 2).tolist()).scale(ext.tolist())
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 38,
                   "to_world": mi.ScalarTransform4f().look_at([0.4, 0.3, 3.4], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": SIZE, "height": SIZE, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
        "box": {"type": "cube", "bsdf": {"type": "null"}, "to_world": tw @ mi.ScalarTransform4f().translate([0.5, 0.5, 0.5]).scale(0.5),
                "interior": {"type": "heterogeneous", "albedo": albedo, "scale": 1.0,
                             "phase": {"type": "hg", "g": 0.4},
                             "sigma_t": {"type": "gridvolume", "to_world": tw,
                                         "data": mi.TensorXf(sigma[..., None].astype(np.float32))}}},
        "sky": {"type": "constant", "radiance": 0.3},
        "sun": {"type": "directional", "direction": [-0.4, -0.8, -0.45], "irradiance": 3.0},
    })


def _scaled(density, voxel_len_z, tau_mean):
    """Scale density so the mean optical depth of occupied z-columns is tau_mean."""
    col = density.sum(axis=0) * voxel_len_z
    return density * (tau_mean / col[col > 0].mean())


def scenes(mi):
    smoke = np.fromfile(DATA / "smoke_density_111x222x112_float16.raw", "<f2").astype(np.float32)
    smoke = smoke.reshape(112, 222, 111)
    ext_s = np.array([111, 222, 112], np.float64) * 0.47619
    vz = 2.0 / max(ext_s) * 0.47619
    head = np.fromfile(DATA / "headsq_64x64x93_int16.raw", "<i2").astype(np.float32).reshape(93, 64, 64)
    head = np.clip((head - 400.0) / 1200.0, 0, 1)
    ext_h = np.array([64 * 3.2, 64 * 3.2, 93 * 1.5])
    vz_h = 2.0 / max(ext_h) * 1.5
    return {"smoke": _scene(mi, _scaled(smoke, vz, 10.0), ext_s, 0.95, 10.0),
            "headsq_ct": _scene(mi, _scaled(head, vz_h, 5.0), ext_h, 0.9, 5.0)}


def _render(mi, dr, scene, integ, spp, seed):
    img = mi.render(scene, integrator=integ, spp=spp, seed=seed)
    dr.eval(img)
    dr.sync_thread()
    return np.array(img, np.float64)[..., :3]


def main(argv=None):
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)   # --help, no options
    import drjit as dr
    import mitsuba as mi
    import optical_models as om
    om.use()
    results = {"size": SIZE, "ref_spp": REF_SPP,
               "timing": "warm wall time of mi.render + dr.eval; JIT compile excluded (each spp rendered once first)",
               "scenes": {}}
    for name, scene in scenes(mi).items():
        integs = {n: mi.load_dict({"type": n, "max_depth": -1}) for n in INTEGRATORS}
        ref = np.mean([_render(mi, dr, scene, integs[n], REF_SPP, 10_000 + i) for i, n in enumerate(INTEGRATORS)],
                      axis=0)
        entry = {"reference_mean": float(ref.mean())}
        for n in INTEGRATORS:
            pts = []
            for spp in SPPS:
                _render(mi, dr, scene, integs[n], spp, 1)          # warm-up (compile)
                t0 = time.perf_counter()
                img = _render(mi, dr, scene, integs[n], spp, 2)
                t = time.perf_counter() - t0
                rmse = float(np.sqrt(np.mean((img - ref) ** 2)))
                pts.append({"spp": spp, "time_s": t, "rmse": rmse})
                print("%-10s %-16s spp %3d  time %7.3f s  RMSE %.5f" % (name, n, spp, t, rmse), flush=True)
            entry[n] = pts
        c = {n: float(np.median([p["rmse"] * np.sqrt(p["time_s"]) for p in entry[n]])) for n in INTEGRATORS}
        entry["equal_time_rmse_ratio_ours_over_volpath"] = c["dvr_multiple_mc"] / c["volpath"]
        results["scenes"][name] = entry
    print("\n%-10s %s" % ("scene", "equal-time RMSE ratio ours/volpath"))
    for name, e in results["scenes"].items():
        print("%-10s %.3f" % (name, e["equal_time_rmse_ratio_ours_over_volpath"]))
    out = write_results("mc_vs_volpath", results, indent=2)
    fig, axes = subplots(1, len(results["scenes"]), figsize=(10, 4))
    for ax, (name, e) in zip(np.atleast_1d(axes), results["scenes"].items()):
        for n in INTEGRATORS:
            ax.loglog([p["time_s"] for p in e[n]], [p["rmse"] for p in e[n]], "o-", label=n)
        ax.set_title("%s (ratio %.2f)" % (name, e["equal_time_rmse_ratio_ours_over_volpath"]))
        ax.set_xlabel("warm render time [s]")
        ax.set_ylabel("RMSE vs reference")
        ax.legend()
    fig.tight_layout()
    save_chart(fig, "mc_vs_volpath", dpi=120)
    print("wrote", out)


if __name__ == "__main__":
    main()
