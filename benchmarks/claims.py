"""The README's Monte Carlo claims, measured: ``python -m benchmarks.claims [--quick]``.

* ``furnace``: the bench smoke (``bench_scenes.smoke_checks``: albedo 1, constant sky 1, no
  sun; the exact image is 1 everywhere) rendered by Mitsuba's volpath and by dvr_multiple_mc
  at the same spp, BATCHES independent seeds each: image mean +- its standard error over the
  batches, and the darkest and brightest pixel of the batch-mean image.
* ``fireflies``: Mitsuba issue #1846's case, RGB extinction (2, 6, 9) per channel, albedo 0.995,
  isotropic, on a cube in a constant sky 0.4 (the scene of ``tests/test_multiple_mc.py::
  test_spectral_extinction_no_fireflies``), volpath and dvr_multiple_mc at the same spp and
  seeds: the brightest pixel of any batch and the per-pixel spread (std over batches, mean
  over pixels) per channel.
* ``slabs``: the published slabs (``optical_models.physics.slab``) with dvr_multiple_mc at the
  sample counts of ``tests/test_slab.py``'s precise (``-m slow``) tests: DISORT 1 thin and
  thick (R at mu = 0.1, 0.5, 1) and MCML (diffuse R, total T), each with its standard error,
  its deviation from the published value and whether that is within 3 s.e. and 0.5%.

Noise comes from independent seeds only; nothing is extrapolated. ``--quick`` (a check of
the script) uses 1/16 of the samples and writes /tmp/claims_quick/ instead. Writes
benchmarks/results/claims.json.
"""
import argparse
import math
import os
import pathlib
import time

import numpy as np

from benchmarks.common import HERE, write_results

BATCHES = 4
FURNACE_SIZE, FURNACE_SPP = 32, 64
FIREFLY_SIZE, FIREFLY_SPP = 16, 16
# (tau0, albedo) -> [(mu, spp)], seeds: tests/test_slab.py's precise tests
THIN, THICK = (1 / 32, 0.2), (32.0, 1.0)
DISORT_RUNS = {THIN: ([(0.1, 2048), (0.5, 8192), (1.0, 16384)], 41),
               THICK: ([(0.1, 512), (0.5, 1024), (1.0, 2048)], 51)}
MCML_RUNS = {"diffuse_reflectance": ("top", 65536, 32, 61), "total_transmittance": ("bottom", 65536, 16, 71)}


def _flush():
    """Between scenes (Mitsuba #1533: a long process tracing many scenes can hang in the JIT)."""
    import drjit as dr
    dr.flush_kernel_cache()
    dr.flush_malloc_cache()


def _batches(scene, integrator, spp, seed0):
    import mitsuba as mi
    return np.stack([np.array(mi.render(scene, integrator=integrator, spp=spp, seed=seed0 + 1000 * k),
                              np.float64)[..., :3] for k in range(BATCHES)])


def _timed_batches(scene, integrator, spp, seed0):
    import drjit as dr
    t = time.perf_counter()
    imgs = _batches(scene, integrator, spp, seed0)
    dr.sync_thread()
    return imgs, time.perf_counter() - t


def furnace(scale):
    import mitsuba as mi
    from optical_models.app import bench_scenes
    scene = mi.load_dict(bench_scenes.smoke_checks(FURNACE_SIZE)["furnace"])
    spp = max(1, FURNACE_SPP // scale)
    out = {"scene": "bench smoke_multiple (55x111x56, mean z-column depth %g), albedo 1, constant sky 1, no sun;"
                    " exact image 1" % bench_scenes.SMOKE_TAU,
           "size": FURNACE_SIZE, "spp_per_batch": spp, "batches": BATCHES}
    for name, params in (("volpath", {"max_depth": -1}), ("dvr_multiple_mc", {"max_depth": -1})):
        integ = mi.load_dict(dict({"type": name}, **params))
        imgs, seconds = _timed_batches(scene, integ, spp, 500)
        means = imgs.mean(axis=(1, 2, 3))
        mean_img = imgs.mean(0).mean(-1)
        out[name] = {"mean": float(means.mean()), "se": float(means.std(ddof=1) / math.sqrt(BATCHES)),
                     "pixel_min": float(mean_img.min()), "pixel_max": float(mean_img.max()),
                     "time_s": seconds}
        print("furnace %-16s mean %.4f +- %.4f, pixels %.3f .. %.3f (%d x %d spp, %.1f s)" % (
            name, out[name]["mean"], out[name]["se"], out[name]["pixel_min"], out[name]["pixel_max"],
            BATCHES, spp, seconds), flush=True)
    _flush()
    return out


def firefly_scene():
    import mitsuba as mi
    sigma_t = np.broadcast_to(np.float32([2.0, 6.0, 9.0]), (2, 2, 2, 3)).copy()
    medium = {"type": "heterogeneous", "scale": 1.0, "albedo": 0.995, "phase": {"type": "hg", "g": 0.0},
              "sigma_t": {"type": "gridvolume", "data": mi.TensorXf(sigma_t),
                          "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2)}}
    return mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 35,
                   "to_world": mi.ScalarTransform4f().look_at([0.3, -4.2, 1.0], [0, 0, 0], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": FIREFLY_SIZE, "height": FIREFLY_SIZE,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
        "sky": {"type": "constant", "radiance": 0.4},
        "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": medium}})


def fireflies(scale):
    import mitsuba as mi
    scene = firefly_scene()
    spp = max(1, FIREFLY_SPP // scale)
    out = {"scene": "Mitsuba #1846: cube, RGB sigma_t (2, 6, 9), albedo 0.995, isotropic, constant sky 0.4",
           "size": FIREFLY_SIZE, "spp_per_batch": spp, "batches": BATCHES}
    for name in ("volpath", "dvr_multiple_mc"):
        imgs, seconds = _timed_batches(scene, mi.load_dict({"type": name, "max_depth": -1}), spp, 1)
        out[name] = {"max_pixel": float(imgs.max()), "mean": imgs.mean(axis=(0, 1, 2)).tolist(),
                     "pixel_spread_per_channel": imgs.std(0, ddof=1).mean(axis=(0, 1)).tolist(),
                     "time_s": seconds}
        print("fireflies %-16s brightest pixel %.3g, spread per channel %s (%d x %d spp, %.1f s)" % (
            name, out[name]["max_pixel"], np.round(out[name]["pixel_spread_per_channel"], 4), BATCHES, spp,
            seconds), flush=True)
    _flush()
    return out


def _row(case, m, se, ref, seconds):
    row = {"case": case, "measured": m, "se": se, "published": ref, "rel_dev": m / ref - 1,
           "z": (m - ref) / se, "within_3se_and_0.5%": bool(abs(m - ref) < 3 * se and abs(m - ref) < 0.005 * ref),
           "time_s": seconds}
    print("slab %-40s %.6g +- %.2g vs %.6g: %+.3f%%, z %+.2f (%.0f s)" % (
        case, m, se, ref, 100 * row["rel_dev"], row["z"], seconds), flush=True)
    return row


def slabs(scale):
    from optical_models.physics import slab
    mc = {"type": "dvr_multiple_mc", "max_depth": -1}
    rows = []
    for (tau0, albedo), (runs, seed) in DISORT_RUNS.items():
        for mu, spp in runs:
            t = time.perf_counter()
            m, se = slab.slab_radiance(mc, tau0, albedo, None, 0.1, mu, spp=max(1, spp // scale), seed=seed)
            rows.append(_row("DISORT 1 tau0=%g omega=%g mu0=0.1 R(mu=%g)" % (tau0, albedo, mu), m, se,
                             slab.DISORT1[(tau0, albedo)][mu], time.perf_counter() - t))
            _flush()
    g = {"type": "hg", "g": slab.MCML["g"]}
    for key, (side, spp, batches, seed) in MCML_RUNS.items():
        t = time.perf_counter()
        m, se = slab.slab_flux(mc, slab.MCML["tau0"], slab.MCML["albedo"], g, 1.0, side, spp=max(1, spp // scale),
                               batches=batches, seed=seed)
        if side == "bottom":
            m += slab.direct_transmittance(slab.MCML["tau0"], 1.0)
        rows.append(_row("MCML %s" % key, m, se, slab.MCML[key], time.perf_counter() - t))
        _flush()
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1/16 of the samples, results in /tmp/claims_quick")
    ap.add_argument("--parts", default="furnace,fireflies,slabs")
    args = ap.parse_args(argv)
    import optical_models as om
    om.use()
    scale = 16 if args.quick else 1
    t0 = time.time()
    parts = {"furnace": furnace, "fireflies": fireflies, "slabs": slabs}
    result = {"quick": args.quick, "batches": BATCHES, "loadavg_start": list(os.getloadavg())}
    for name in args.parts.split(","):
        result[name] = parts[name](scale)
    result["total_s"] = time.time() - t0
    path = write_results("claims", result, pathlib.Path("/tmp/claims_quick") if args.quick else HERE, indent=2)
    print("wrote %s (%.0f s)" % (path, result["total_s"]))


if __name__ == "__main__":
    main()
