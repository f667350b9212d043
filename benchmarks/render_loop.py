"""A grid solver's renders in a loop with no sync between them: the view kept while the sensor is
unchanged against the view read back from the sensor at every render.

A grid solver's gather bakes its source toward the camera (``GridScatter.look_from``); finding
the camera's origin reads the sensor's transform back from the JIT, which waits for every kernel
in flight, so the Python tracing of the next render cannot overlap the previous render's kernels.
``grid_solvers._looking`` keeps the view while the sensor's transform holds the same JIT variables.
Here N renders (seeds 0..N-1) are issued back to back and the clock stops after one
``dr.sync_thread()``; "read back" resets the kept view before each render, which is what every
render did before. The two modes alternate within each round, after warm-up renders (the solve
and the compiles excluded); the table gives the median over rounds of the wall time per render.

Scene: S4 (``dvr_discrete_ordinates`` order 4) at 16³ on an HG cube (g = 0.5, albedo 0.9,
sigma_t 2) under a sun, 24x24 perspective.

Run:  .venv/bin/python -m benchmarks.render_loop [--spp 4 16 64] [--renders 8] [--rounds 6]
Writes benchmarks/results/render_loop.json and benchmarks/charts/render_loop.png.
"""
import argparse
import os
import time

import numpy as np

MODES = ("kept", "read back")


def scene_dict():
    T = __import__("mitsuba").ScalarTransform4f
    return {"type": "scene",
            "sensor": {"type": "perspective", "fov": 40,
                       "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 24, "height": 24, "rfilter": {"type": "box"}}},
            "box": {"type": "cube", "bsdf": {"type": "null"},
                    "interior": {"type": "dvr", "sigma_t": 2.0, "albedo": 0.9, "phase": {"type": "hg", "g": 0.5}}},
            "sun": {"type": "directional", "direction": [0.3, -1, -0.4], "irradiance": 2.0}}


def measure(spp, renders, rounds):
    """Per round and mode, the wall ms per render of ``renders`` renders issued back to back."""
    import drjit as dr
    import mitsuba as mi
    scene = mi.load_dict(scene_dict())
    integ = mi.load_dict({"type": "dvr_discrete_ordinates", "order": 4, "resolution": 16})
    for _ in range(3):
        mi.render(scene, integrator=integ, spp=spp, seed=0)
        dr.sync_thread()
    ms = {m: [] for m in MODES}
    for _ in range(rounds):
        for mode in MODES:
            dr.sync_thread()
            t0 = time.perf_counter()
            for seed in range(renders):
                if mode == "read back":
                    integ._views = (None, None, None)
                mi.render(scene, integrator=integ, spp=spp, seed=seed)
            dr.sync_thread()
            ms[mode].append((time.perf_counter() - t0) / renders * 1e3)
    per = [a / b for a, b in zip(ms["kept"], ms["read back"])]
    return {"ms_per_render": ms, "median_ms": {m: float(np.median(v)) for m, v in ms.items()},
            "ratio_per_round": per, "median_ratio": float(np.median(per))}


def chart(rows):
    from benchmarks.common import save_chart, subplots
    fig, ax = subplots(figsize=(5, 3.2))
    spps = [r["spp"] for r in rows]
    for mode in MODES:
        ax.plot(spps, [r["median_ms"][mode] for r in rows], "o-", label="view " + mode)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("spp per render")
    ax.set_ylabel("wall ms per render (loop, no sync)")
    ax.set_title("S4 16³ renders back to back")
    ax.legend()
    return save_chart(fig, "render_loop")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spp", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--renders", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=6)
    args = ap.parse_args(argv)
    import optical_models as om
    om.use()
    from benchmarks.common import write_results
    load0 = list(os.getloadavg())
    rows = []
    print("%6s %12s %14s %8s" % ("spp", "kept ms", "read back ms", "ratio"))
    for spp in args.spp:
        r = dict(spp=spp, **measure(spp, args.renders, args.rounds))
        rows.append(r)
        print("%6d %12.1f %14.1f %8.3f" % (spp, r["median_ms"]["kept"], r["median_ms"]["read back"], r["median_ratio"]))
    path = write_results("render_loop", {"loadavg_start": load0, "renders": args.renders, "rounds": args.rounds,
                                         "scene": "S4 16^3, HG cube, 24x24", "rows": rows})
    print("wrote", path, "and", chart(rows))


if __name__ == "__main__":
    main()
