"""The grid solvers' final gather against ``dvr_single_scatter`` at equal spp (issue 13: the gather
of a grid solver must cost no more than single scattering on the same scene).

A grid solver's render after its solve (cached, so warm renders do not re-solve) is
E + S_1 + S_ms: the ``dvr_single_scatter`` terms plus the grid lookup S_ms, so the render
can only match single scattering if the lookup is nearly free. Scene: the HG cube of
``benchmarks.grid_solvers`` (sigma_t 1.5 over [-1, 1]^3, HG g = 0.5, sun), 32x32, grey
(albedo 0.9: solved on one channel, a one-channel gather texture) and RGB (albedo
0.9 / 0.8 / 0.7: three channels). For S4, S8, P1 and zonal at ``--resolution`` and three
gathers (baked: the default, one texel drawn with its trilinear weight, its source baked toward
the perspective sensor, ``view_baked``; stochastic: the same texel's moments evaluated per sample,
``view_baked = false``; trilinear: the eight corners' moments) and the baked gather with
``direct = "grid"`` (``direct``: S_1 from the solve's uncollided light, no emitter sample and no
shadow feeler; its own solve), ``--rounds`` rounds of warm renders
are timed side by side in this one process (single scattering, baked, stochastic, trilinear,
interleaved; mi.render + dr.eval + dr.sync_thread,
the first render of each compiled and excluded) and the medians compared: ratio = median
grid render / median single-scatter render of the same scene, by wall time (``ratio``) and by
the process's CPU time (``cpu_ratio``: Python's tracing and Dr.Jit's worker threads; less
disturbed by other processes on a shared machine than wall time); ``paired_ratio`` and
``paired_cpu_ratio``: the median of the per-round ratios with its 5-95% bootstrap interval.

Profile per configuration (Dr.Jit kernel history of ``PROFILE_RENDERS`` warm renders, medians):
kernels launched, all history entries (kernels, memsets and the copies of read-backs), the
largest kernel's IR operation count (static: the per-segment work outside the step loop counts
as much as the per-step work inside it) and its execution time (``render_kernel_ms``: the march
itself, without the Python trace before it), texture channels (stored), the packets the stochastic
lookup fetches per texel (``grid_gather.packets``) and texels fetched per lookup. noise_rel_l2: each
image's noise at ``--spp`` (relative L2 difference of the last two rounds' images over sqrt 2);
added_noise = sqrt(noise_stochastic² - noise_trilinear²), the noise the stochastic lookup adds
(``added_noise_baked`` the same for the baked one). baked_rel_l2: the baked source's error, the
relative L2 difference of the baked and the per-sample (stochastic) images at ``--bake-spp`` with
the same seed (the same texels drawn), beside their noise there (``bake_noise_rel_l2``).
direct_rel_l2: the relative L2 difference of the ``direct`` and the baked images there (the mean of
two seeds each): how far S_1 from the grid is from the exact feelers' (errors against
dvr_multiple_mc: ``benchmarks.grid_solvers``).

Run:  python -m benchmarks.grid_gather [--resolution 16] [--spp 16] [--rounds 5]
Writes benchmarks/results/grid_gather.json and benchmarks/charts/grid_gather.png.
"""
import argparse
import time
import warnings

import numpy as np

from benchmarks import grid_solvers
from benchmarks.common import save_chart, subplots, write_results
from integrators.grid_gather import packets
from optical_models.app import bench

MODELS = [("S4", "dvr_discrete_ordinates", {"order": 4}), ("S8", "dvr_discrete_ordinates", {"order": 8}),
          ("P1", "dvr_pn", {"order": 1}), ("zonal", "dvr_zonal", {})]
ALBEDOS = {"grey": 0.9, "rgb": [0.9, 0.8, 0.7]}
GATHERS = ("baked", "stochastic", "trilinear", "direct")
SETTINGS = {"baked": (True, True), "stochastic": (True, False), "trilinear": (False, False)}   # stochastic, view_baked


def scene(albedo, size):
    value = albedo if np.isscalar(albedo) else {"type": "rgb", "value": albedo}
    return grid_solvers.cube_scene(size, 1.5, {"type": "hg", "g": 0.5}, value)


PROFILE_RENDERS = 9


def kernels(render):
    """{launched, entries, max_ops, render_kernel_ms} of one warm render (Dr.Jit kernel history)."""
    import drjit as dr
    dr.kernel_history()                                  # drain
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        render()
        hist = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [h for h in hist if "operation_count" in h]
    big = max(jit, key=lambda h: h["execution_time"])
    return {"launched": len(jit), "entries": len(hist), "max_ops": max(int(h["operation_count"]) for h in jit),
            "render_kernel_ms": float(big["execution_time"])}


def paired(times, kind):
    """Median over rounds of each round's time over single scattering's in the same round (load drift
    between rounds cancels) and the 5-95% bootstrap interval of that median (2000 resamples, seed 0)."""
    r = np.asarray(times[kind]) / np.asarray(times["single_scatter"])
    boot = np.median(np.random.default_rng(0).choice(r, (2000, len(r))), axis=1)
    return {"median": float(np.median(r)), "p5": float(np.percentile(boot, 5)), "p95": float(np.percentile(boot, 95))}


def run(label, model, params, albedo_name, size, resolution, spp, rounds, log, bake_spp=256):
    import drjit as dr
    import mitsuba as mi
    sc = scene(ALBEDOS[albedo_name], size)
    ss = mi.load_dict({"type": "dvr_single_scatter"})
    integ = mi.load_dict(dict(type=model, resolution=resolution, **params))
    direct = mi.load_dict(dict(type=model, resolution=resolution, direct="grid", **params))

    def render(kind, seed, n=spp):          # one solve serves the exact-S_1 gathers: only the march is rebuilt
        if kind in SETTINGS and (integ.stochastic, integ.view_baked) != SETTINGS[kind]:
            (integ.stochastic, integ.view_baked), integ._cache = SETTINGS[kind], (None, None)
            grid_solvers.timed_render(sc, integ, n, seed)       # the rebuilt march's first render: not timed
        cpu = time.process_time()
        img, wall = grid_solvers.timed_render(sc, {"single_scatter": ss, "direct": direct}.get(kind, integ), n, seed)
        return img, wall, time.process_time() - cpu
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        solve = render(GATHERS[0], 0)[1]
        for k in GATHERS[1:] + ("single_scatter",):
            render(k, 0)
        times = {k: [] for k in ("single_scatter",) + GATHERS}
        cpu = {k: [] for k in times}
        images = {k: [] for k in times}
        for r in range(rounds):
            for k in times:
                img, t, c = render(k, 1 + r)
                times[k].append(t)
                cpu[k].append(c)
                images[k] = images[k][-1:] + [img]
        prof = {k: [] for k in times}
        for r in range(PROFILE_RENDERS):        # interleaved as the rounds
            for k in times:
                render(k, 99)                   # (a gather switch rebuilds the march here, not profiled)
                prof[k].append(kernels(lambda: render(k, 100 + r)))
        bake = {k: [render(k, s, bake_spp)[0] for s in (7, 8)] for k in GATHERS[:2] + ("direct",)}
    med = {k: float(np.median(v)) for k, v in times.items()}
    med_cpu = {k: float(np.median(v)) for k, v in cpu.items()}
    channels = int(integ.radiance.shape[-1])
    row = {"solver": label, "model": model, "params": dict(params, resolution=resolution), "albedo": albedo_name,
           "first_render_s": solve, "solve_s": float(integ.solution.solve_time), "texture_channels": channels,
           "packets": [n for _, n in packets(integ.radiance)], "times_s": times, "median_s": med,
           "cpu_s": cpu, "median_cpu_s": med_cpu,
           "ratio": {g: med[g] / med["single_scatter"] for g in GATHERS},
           "cpu_ratio": {g: med_cpu[g] / med_cpu["single_scatter"] for g in GATHERS},
           "paired_ratio": {g: paired(times, g) for g in GATHERS},
           "paired_cpu_ratio": {g: paired(cpu, g) for g in GATHERS},
           "kernels": {k: {f: float(np.median([p[f] for p in v])) for f in v[0]} for k, v in prof.items()},
           "kernel_ratio": {g: float(np.median([p["render_kernel_ms"] for p in prof[g]]) /
                                     np.median([p["render_kernel_ms"] for p in prof["single_scatter"]]))
                            for g in GATHERS},
           "texels_per_lookup": {"baked": 1, "stochastic": 1, "trilinear": 8, "direct": 1},
           "noise_rel_l2": {k: bench.rel_l2(*v) / np.sqrt(2) for k, v in images.items()}}
    for key, g in (("added_noise", "stochastic"), ("added_noise_baked", "baked")):
        row[key] = float(np.sqrt(max(row["noise_rel_l2"][g] ** 2 - row["noise_rel_l2"]["trilinear"] ** 2, 0)))
    row.update(bake_spp=bake_spp, baked_rel_l2=float(np.mean([bench.rel_l2(b, s) for b, s in zip(bake["baked"], bake["stochastic"])])),
               direct_rel_l2=bench.rel_l2(np.mean(bake["direct"], 0), np.mean(bake["baked"], 0)),
               bake_noise_rel_l2={k: bench.rel_l2(*v) / np.sqrt(2) for k, v in bake.items()})
    log("%-5s %-4s solve %6.1f s  ss %.3f s  baked %.3f s (x%.3f, cpu x%.3f, paired x%.3f [%.3f, %.3f], kernel x%.3f)"
        "  stochastic x%.3f (cpu x%.3f, kernel x%.3f)  trilinear x%.3f  direct x%.3f (paired x%.3f [%.3f, %.3f])"
        "  channels %d -> %s  ops %s  noise +%.4f / +%.4f  baked error %.5f (noise %.5f)  direct - baked %.4f" % (
            label, albedo_name, row["solve_s"], med["single_scatter"], med["baked"], row["ratio"]["baked"],
            row["cpu_ratio"]["baked"], *(row["paired_ratio"]["baked"][f] for f in ("median", "p5", "p95")),
            row["kernel_ratio"]["baked"], row["ratio"]["stochastic"], row["cpu_ratio"]["stochastic"],
            row["kernel_ratio"]["stochastic"], row["ratio"]["trilinear"], row["ratio"]["direct"],
            *(row["paired_ratio"]["direct"][f] for f in ("median", "p5", "p95")), channels,
            "+".join(map(str, row["packets"])), " / ".join("%d" % row["kernels"][k]["max_ops"] for k in times),
            row["added_noise_baked"], row["added_noise"], row["baked_rel_l2"], row["bake_noise_rel_l2"]["stochastic"],
            row["direct_rel_l2"]))
    dr.flush_kernel_cache()
    dr.flush_malloc_cache()
    return row


def chart(result):
    fig, ax = subplots(figsize=(8, 4.2))
    rows = result["rows"]
    x = np.arange(len(rows))
    for i, g in enumerate(GATHERS):
        ax.bar(x + (i - 1.5) * 0.2, [r["ratio"][g] for r in rows], 0.2,
               label="direct = grid (baked)" if g == "direct" else "gather = %s" % g)
    ax.axhline(1.0, color="k", lw=1, ls="--", label="dvr_single_scatter (target: <= 1)")
    ax.set_xticks(x, ["%s %s" % (r["solver"], r["albedo"]) for r in rows], fontsize=8)
    ax.set_ylabel("warm render time / dvr_single_scatter's (medians)")
    ax.set_title("grid gather vs single scattering, HG cube %d², %d spp, %s³ (%s, load %.1f)" % (
        result["size"], result["spp"], result["resolution"], result["date"][:16], result["loadavg_start"][0]),
        fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(True, axis="y", lw=0.3)
    fig.tight_layout()
    save_chart(fig, "grid_gather")


def main(argv=None):
    import os
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--resolution", type=int, default=16)
    ap.add_argument("--spp", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--bake-spp", type=int, default=256)
    ap.add_argument("--models", default=",".join(m[0] for m in MODELS))
    a = ap.parse_args(argv)
    import optical_models as om
    om.use()
    load = list(os.getloadavg())
    rows = [run(label, model, params, alb, a.size, a.resolution, a.spp, a.rounds, print, a.bake_spp)
            for label, model, params in MODELS if label in a.models.split(",") for alb in ALBEDOS]
    result = dict(bench.bench_metadata(a.size, False), loadavg_start=load, size=a.size, resolution=a.resolution,
                  spp=a.spp, rounds=a.rounds, rows=rows,
                  timing="median over rounds of warm mi.render + dr.eval + dr.sync_thread, interleaved "
                         "single scatter / baked / stochastic / trilinear / direct in one process; wall (ratio) and "
                         "process CPU time (cpu_ratio)")
    write_results("grid_gather", result)
    chart(result)


if __name__ == "__main__":
    main()
