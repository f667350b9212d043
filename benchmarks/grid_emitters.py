"""Grid solvers with area, spot and environment emitters against dvr_multiple_mc.

    python -m benchmarks.grid_emitters [--spp 1024] [--solver dvr_zonal]

A homogeneous dvr cube (sigma_t 2, albedo 0.9, optical depth 4 across), 12x12, lit by
one emitter at a time: a directional light (the solvers' own light: the baseline), a
rectangular area light, a spot light (25 degrees) and the museum environment map of
../shared/mitsuba-data (skipped when absent). For each, the relative L2 error against
dvr_multiple_mc (``--spp``, seed 3) of dvr_single_scatter and of the grid solver at
resolution 8 (64 spp each), and the reference's own noise (RMSE of two independent
references / sqrt 2, relative). Area and environment emitters enter the solve as 64
sampled solver lights (``integrators.grid_scene.sampled_lights``), the spot as one.
Writes benchmarks/results/grid_emitters.json.
"""
import argparse
import pathlib

import numpy as np

from benchmarks.common import write_results

ENVMAP = pathlib.Path(__file__).resolve().parents[2] / "shared" / "mitsuba-data" / "common" / "textures" / "museum.exr"


def lights(T):
    out = {"directional": {"type": "directional", "direction": [0.3, -1, -0.4], "irradiance": 2.0},
           "area": {"type": "rectangle", "to_world": T().translate([0.5, 2.5, 0.3]).rotate([1, 0, 0], 90).scale(0.8),
                    "emitter": {"type": "area", "radiance": 3.0}},
           "spot": {"type": "spot", "to_world": T().look_at(origin=[0.5, 3, 0.5], target=[0, 0, 0], up=[0, 0, 1]),
                    "intensity": 12.0, "cutoff_angle": 25}}
    if ENVMAP.is_file():
        out["envmap"] = {"type": "envmap", "filename": str(ENVMAP)}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", type=int, default=1024)
    ap.add_argument("--solver", default="dvr_zonal")
    args = ap.parse_args(argv)
    import drjit as dr
    import mitsuba as mi
    import optical_models as om
    om.use()
    T = mi.ScalarTransform4f

    def rel(x, r):
        return float(np.sqrt(np.sum((x - r) ** 2) / np.sum(r ** 2)))

    rows = []
    for name, light in lights(T).items():
        scene = mi.load_dict({
            "type": "scene", "light": light,
            "sensor": {"type": "perspective", "fov": 40,
                       "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 12, "height": 12, "rfilter": {"type": "box"}}},
            "box": {"type": "cube", "bsdf": {"type": "null"},
                    "interior": {"type": "dvr", "sigma_t": 2.0, "albedo": 0.9}}})

        def render(integrator, spp, seed):
            img = np.array(mi.render(scene, integrator=mi.load_dict(integrator), spp=spp, seed=seed), np.float64)
            dr.sync_thread()
            return img
        ref = render({"type": "dvr_multiple_mc"}, args.spp, 3)
        ref2 = render({"type": "dvr_multiple_mc"}, args.spp, 4)
        single = render({"type": "dvr_single_scatter"}, 64, 1)
        grid = render({"type": args.solver, "resolution": 8}, 64, 1)
        rows.append(dict(emitter=name, rel_l2_single=rel(single, ref), rel_l2_grid=rel(grid, ref),
                         ref_noise=rel(ref2, ref) / np.sqrt(2), mean_ref=float(ref.mean()), mean_grid=float(grid.mean())))
        r = rows[-1]
        print("%-12s single %.3f  %s %.3f  (reference noise %.3f)  mean ref %.4f grid %.4f"
              % (name, r["rel_l2_single"], args.solver, r["rel_l2_grid"], r["ref_noise"], r["mean_ref"],
                 r["mean_grid"]), flush=True)
        dr.flush_kernel_cache()
        dr.flush_malloc_cache()
    write_results("grid_emitters", dict(solver=args.solver, spp=args.spp, rows=rows))


if __name__ == "__main__":
    main()
