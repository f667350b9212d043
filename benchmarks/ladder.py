"""Benchmark of the deterministic ladder: ``python -m benchmarks.ladder [--size N]``.

Every rung on neghip 64³ (field + a transfer function, dvr medium) and on the
smoke 111x222x112 (density as sigma_t, Mitsuba's heterogeneous medium), 128x128
(at 256x256 it had not finished neghip after 36 min at the shared machine's load 15),
beside Mitsuba's volpath max_depth=1 (vs dvr_absorption) and max_depth=2 (vs
dvr_single_scatter with shadows) at equal error.

Times are warm: each configuration is rendered once (1 spp) with a first
integrator instance (tracing + kernel compilation, excluded), then timed with
a FRESH instance, so the kernels come from Dr.Jit's cache but everything a
user pays per image is in ``time_s``: its set-up ``setup_s`` (the light
cache's sweep in cache mode, once per image) + ``render_s`` (tracing, the
render, ``dr.sync_thread``). Renders of more than CHUNK spp are split.

Error = RMSE against a reference less the reference's own noise variance,
err = sqrt(max(0, RMSE² - noise²)). Every reference is the mean of two
independent halves A, B (different seeds); its noise is RMSE(A - B)/2. Every
reference and every row of ours in a series uses ``jitter`` (a random start
offset, so more spp average both the pixel footprint and the step positions).

* absorption: dvr_absorption, linear rule, h = voxel/4, no Russian roulette
  (RR), REF_SPP spp; beside it RMSE[h/2 - h/4] at the same seeds (its step
  error is about a third of that: O(h²)).
* single scattering with shadows (Max's eq14 shadow feelers, exactly what
  volpath max_depth=2 estimates): the light cache at h = voxel/4, REF_SPP spp,
  plus a control variate [exact shadows - cache] at h = voxel/2 with the SAME
  seeds (the pixel footprint cancels in the difference), CV_SPP spp; no RR
  anywhere. E[ref] = exact shadows at h/2 with the camera march refined to
  h/4. Beside it: RMSE of the correction (the cache's own error at the grid's
  resolution), of [cache h/2 - h/4] (camera step) and of [exact h - h/2] at
  the same seeds; a third of the last estimates (from above: it includes
  the camera part the control variate refines) the reference's remaining
  quadrature error (O(h²)).

Lit scenes (single scattering, volpath max_depth=2) have no medium emission
(volpath has none) and no background emitter (the light only). volpath is
measured at VOLPATH_SPP; the equal-error target is its error at the largest
spp it was measured at (nothing extrapolated: the target's time and error are
that render's). Each of our series (one configuration, several spp) is
interpolated in log-log (error vs time) between two of its measured points at
that error; the ratio is that time over volpath's measured time. The log-log
slope of volpath's error against spp is reported beside it (-0.5 for an
unbiased estimator against a good reference).

Also, the light cache's cost per sample: at equal spp and step, the time of
exact shadow feelers over the time of the cached transmittance, per spp.

Also: dvr_emission_absorption on the 128³ hydrogen atom at 256² (target
<= 0.5 s warm) and the adjoint's peak RSS for 64 vs 1024 steps. Writes
benchmarks/results/ladder.json and benchmarks/charts/ladder.png (another
``--size``, a quick check of the script: /tmp/ladder_N/ instead).
"""
import argparse
import os
import pathlib
import time

import numpy as np

from benchmarks.common import HERE, save_chart, subplots, write_results

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CHUNK = 64                                        # spp per mi.render call (memory)
REF_SPP = 128                                     # reference spp (two halves)
CV_SPP = {"neghip": 8, "smoke": 4}                # control-variate correction spp (two halves)
VOLPATH_SPP = {"neghip": (16, 64, 256), "smoke": (4, 16, 64)}
SS_SERIES = {   # (shadow_mode, voxel/step, cache_resolution (0: the grid's)) -> spp
    "neghip": {("cache", 2, 0): (1, 4, 16, 64), ("cache", 2, 128): (4, 16, 64), ("exact", 1, 0): (1, 4, 16),
               ("exact", 2, 0): (1, 4)},
    "smoke": {("cache", 2, 0): (1, 4, 16, 64), ("exact", 1, 0): (1, 4, 16), ("exact", 2, 0): (1, 4)}}
SIZE = 128
TARGET_SIZE = 256                                 # the 128³ emission+absorption target's image


def render(scene, integ, spp, seed):
    """Mean image of ``spp`` samples, in chunks of at most CHUNK spp (seeds seed, seed+1, ...)."""
    import drjit as dr
    import mitsuba as mi
    acc, done, k = 0.0, 0, 0
    while done < spp:
        n = min(CHUNK, spp - done)
        img = mi.render(scene, integrator=integ, spp=n, seed=seed + k)
        dr.eval(img)
        acc = acc + np.array(img, np.float64) * n
        done, k = done + n, k + 1
    dr.sync_thread()
    return acc / spp


def integrator(name, **params):
    import mitsuba as mi
    return mi.load_dict(dict({"type": name}, **params))


def timed(scene, name, spps, seed, **params):
    """[(spp, image, setup seconds, render seconds)]: warm-up with one instance, timing with a fresh one.

    Setup is the fresh instance's march set-up (the light cache's sweep in
    cache mode), paid once per image and reused by every render of it.
    """
    import drjit as dr
    render(scene, integrator(name, **params), 1, seed + 7919)
    fresh = integrator(name, **params)
    t = time.perf_counter()
    if hasattr(fresh, "marcher"):
        fresh.marcher(scene)
        dr.sync_thread()
    setup = time.perf_counter() - t
    out = []
    for spp in spps:
        t = time.perf_counter()
        img = render(scene, fresh, spp, seed + 100 * spp)
        out.append((spp, img, setup, time.perf_counter() - t))
    return out


def mse(a, b):
    return float(np.mean((a - b) ** 2))


class Reference:
    """Mean of two halves; ``noise2`` is the variance of the mean (per pixel and channel, averaged)."""

    def __init__(self, a, b, **info):
        self.image = (a + b) / 2
        self.noise2 = mse(a, b) / 4
        self.info = dict(info, noise_rmse=self.noise2 ** 0.5)

    def error(self, img):
        raw = mse(img, self.image)
        return max(raw - self.noise2, 0.0) ** 0.5, raw ** 0.5


def _difference(a, b):
    """RMSE of the mean difference of two pairs of halves, and that RMSE less the halves' noise."""
    d = [x - y for x, y in zip(a, b)]
    rms2, noise2 = float(np.mean(((d[0] + d[1]) / 2) ** 2)), mse(d[0], d[1]) / 4
    return rms2 ** 0.5, max(rms2 - noise2, 0.0) ** 0.5


def absorption_reference(scene, h):
    p = dict(quadrature="linear", jitter=True, rr_threshold=0.0)
    fine, coarse = (integrator("dvr_absorption", step_size=h / 4, **p), integrator("dvr_absorption", step_size=h / 2, **p))
    halves = [render(scene, fine, REF_SPP // 2, s) for s in (1000, 2000)]
    seeds = (1500, 2500)
    step = _difference([render(scene, coarse, 4, s) for s in seeds], [render(scene, fine, 4, s) for s in seeds])
    return Reference(*halves, what="dvr_absorption linear h=voxel/4, jitter, no RR, %d spp" % REF_SPP,
                     h2_minus_h4_rmse=step[0], h2_minus_h4_rmse_less_noise=step[1])


def single_scatter_reference(scene, h, cv_spp):
    """Cache at h/4 + [exact - cache] at h/2 with the same seeds (a control variate for exact shadows)."""
    def ss(mode, step):
        return integrator("dvr_single_scatter", quadrature="linear", jitter=True, rr_threshold=0.0,
                          shadow_mode=mode, step_size=step)

    cache4, cache2, exact2, exact1 = ss("cache", h / 4), ss("cache", h / 2), ss("exact", h / 2), ss("exact", h)
    seeds = (3500, 4500)
    img = {k: [render(scene, integ, cv_spp // 2, s) for s in seeds]
           for k, integ in (("cache4", cache4), ("cache2", cache2), ("exact2", exact2), ("exact1", exact1))}
    halves = [render(scene, cache4, REF_SPP // 2, s) + img["exact2"][i] - img["cache2"][i]
              for i, s in enumerate((3000, 4000))]
    shadow, camera, exact_step = (_difference(img["exact2"], img["cache2"]), _difference(img["cache2"], img["cache4"]),
                                  _difference(img["exact1"], img["exact2"]))
    return Reference(*halves, what="dvr_single_scatter cache h=voxel/4 %d spp + [exact - cache] at h=voxel/2 "
                                   "%d spp (same seeds), linear, jitter, no RR" % (REF_SPP, cv_spp),
                     cache_resolution=cache2.light_cache.resolution,
                     exact_minus_cache_h2_rmse=shadow[0], exact_minus_cache_h2_rmse_less_noise=shadow[1],
                     cache_h2_minus_h4_rmse=camera[0], cache_h2_minus_h4_rmse_less_noise=camera[1],
                     exact_h_minus_h2_rmse=exact_step[0], exact_h_minus_h2_rmse_less_noise=exact_step[1],
                     quadrature_bias_bound=exact_step[1] / 3)


def scenes():
    import optical_models as om
    import mitsuba as mi
    neghip = om.load_volume(str(DATA / "neghip_64x64x64_uint8.raw"))
    tf = om.TransferFunction(x=[0, 40, 90, 160, 255], tau=[0.0, 0.0, 0.08, 0.4, 1.2], albedo=0.85,
                             emission=[[0, 0, 0], [0, 0, 0], [0.1, 0.3, 0.9], [0.9, 0.5, 0.1], [1, 1, 1]],
                             field_range=(0, 255))
    dark = om.TransferFunction(x=tf.x, tau=[0.0, 0.0, 0.08, 0.4, 1.2], albedo=0.85, emission=0.0,
                               field_range=(0, 255))   # volpath has no emission: lit scenes use C = 0
    smoke = om.load_volume(str(DATA / "smoke_density_111x222x112_float16.raw"))
    light = {"type": "directional", "direction": [-0.4, -1.0, -0.6], "irradiance": 3.0}
    out = {}
    for name, vol, kw, lit_kw in (("neghip", neghip, {"transfer_function": tf}, {"transfer_function": dark}),
                                  ("smoke", smoke, {}, {})):
        d = om.scene_for_volume(vol, width=SIZE, height=SIZE, spp=1, light=light, **kw)
        d_lit = om.scene_for_volume(vol, width=SIZE, height=SIZE, spp=1, light=light, **lit_kw)
        if name == "smoke":   # density as extinction, Mitsuba's own grid medium
            for dd in (d, d_lit):
                dd["volume_box"]["interior"] = {"type": "heterogeneous", "sigma_t": vol.to_mitsuba(),
                                                "albedo": 0.9, "scale": 1.0}
        lit = dict(d_lit)
        lit.pop("background")                  # single scattering: the light only, black background
        unlit = dict(d)
        unlit.pop("light")
        out[name] = {"unlit": mi.load_dict(unlit), "lit": mi.load_dict(lit),
                     "voxel": float(np.min(vol.voxel_size))}
    return out


def row(volume, name, spp, setup, t, ref=None, img=None, **params):
    total = setup + t
    r = {"volume": volume, "integrator": name, "spp": spp, "time_s": total, "setup_s": setup, "render_s": t,
         "samples_per_s": spp * SIZE * SIZE / total}
    r.update(params)
    if ref is not None:
        r["error"], r["rmse_raw"] = ref.error(img)
    return r


def loglog_fit(x, y):
    b, a = np.polyfit(np.log(x), np.log(y), 1)
    return float(a), float(b)


def equal_error(volpath_rows, ours_rows):
    """volpath's error at its largest measured spp (the target) and each of our series' time at that error."""
    vp = sorted(volpath_rows, key=lambda r: r["spp"])
    spp = np.array([r["spp"] for r in vp], float)
    err = np.array([r["error"] for r in vp])
    _, slope = loglog_fit(spp, err)
    e_target, t_target = vp[-1]["error"], vp[-1]["time_s"]
    out = {"volpath_spp_measured": spp.tolist(), "volpath_loglog_slope": slope,
           "volpath_target_spp": int(vp[-1]["spp"]), "volpath_target_error": e_target,
           "volpath_target_time_s": t_target, "series": {}}
    series = {}
    for r in ours_rows:
        series.setdefault(r["series"], []).append(r)
    for key, rs in series.items():
        pts = [(r["time_s"], r["error"]) for r in sorted(rs, key=lambda r: r["spp"])]
        t_hit, how = None, "not reached (lowest error %.3g)" % min(e for _, e in pts)
        if pts[0][1] <= e_target:
            t_hit, how = pts[0][0], "reached at the lowest spp (time is an upper bound)"
        else:
            for (t0, e0), (t1, e1) in zip(pts, pts[1:]):
                if e1 <= e_target < e0:
                    f = np.log(e_target / e0) / np.log(e1 / e0)
                    t_hit, how = float(np.exp(np.log(t0) + f * np.log(t1 / t0))), "log-log interpolation"
                    break
        out["series"][key] = {"time_s_at_volpath_error": t_hit, "how": how,
                              "time_ratio_ours_over_volpath": t_hit / t_target if t_hit else None}
    return out


def cache_speedup(rows):
    """Exact shadow feelers' time over the light cache's at equal step and spp (h/2, every spp both ran):
    per image (``time_s``, the cache's sweep included) and per sample (``render_s``, the sweep excluded)."""
    def times(mode, key):
        return {r["spp"]: r[key] for r in rows if r.get("series") == "dvr_single_scatter %s h/2" % mode}
    out = {}
    for what, key in (("per_image", "time_s"), ("per_sample", "render_s")):
        exact, cache = times("exact", key), times("cache", key)
        out[what] = {str(n): exact[n] / cache[n] for n in sorted(set(exact) & set(cache))}
    return out


def bench_volume(name, sc):
    rows = []
    h = sc["voxel"]
    unlit, lit = sc["unlit"], sc["lit"]
    # --- absorption / emission rungs and volpath max_depth=1 -----------------------------
    ref_abs = absorption_reference(unlit, h)
    for rung in ("dvr_absorption", "dvr_emission", "dvr_emission_absorption"):
        for q in ("riemann", "exact", "linear"):
            ((spp, img, setup, t),) = timed(unlit, rung, (1,), 11, quadrature=q)
            rows.append(row(name, rung, 1, setup, t, ref_abs if rung == "dvr_absorption" else None, img,
                            quadrature=q, step_size=h / 2, jitter=False))
    for spp, img, setup, t in timed(unlit, "dvr_absorption", (1, 4, 16, 64), 20, quadrature="linear", jitter=True):
        rows.append(row(name, "dvr_absorption", spp, setup, t, ref_abs, img, quadrature="linear", step_size=h / 2,
                        jitter=True, series="dvr_absorption linear h/2"))
    for spp, img, setup, t in timed(unlit, "volpath", VOLPATH_SPP[name], 6000, max_depth=1):
        rows.append(row(name, "volpath max_depth=1", spp, setup, t, ref_abs, img))
    # --- single scattering and volpath max_depth=2 -------------------------------------
    ref_ss = single_scatter_reference(lit, h, CV_SPP[name])
    for (mode, step, res), spps in SS_SERIES[name].items():
        label = "dvr_single_scatter %s h%s%s" % (mode, {1: "", 2: "/2"}[step], " res%d" % res if res else "")
        for spp, img, setup, t in timed(lit, "dvr_single_scatter", spps, 40, quadrature="linear",
                                        step_size=h / step, shadow_mode=mode, cache_resolution=res, jitter=True):
            rows.append(row(name, "dvr_single_scatter", spp, setup, t, ref_ss, img, quadrature="linear",
                            step_size=h / step, shadow_mode=mode, cache_resolution=res, jitter=True, series=label))
    ((spp, img, setup, t),) = timed(lit, "dvr_single_scatter", (1,), 90, shadows=False)
    rows.append(row(name, "dvr_single_scatter shadows=false", 1, setup, t, ref_ss, img, quadrature="exact",
                    step_size=h / 2, jitter=False))
    for spp, img, setup, t in timed(lit, "volpath", VOLPATH_SPP[name], 7000, max_depth=2):
        rows.append(row(name, "volpath max_depth=2", spp, setup, t, ref_ss, img))
    sel = lambda k: [r for r in rows if r["integrator"] == k]
    equal = {"absorption_vs_volpath1": equal_error(sel("volpath max_depth=1"),
                                                   [r for r in sel("dvr_absorption") if "series" in r]),
             "single_scatter_vs_volpath2": equal_error(sel("volpath max_depth=2"),
                                                       [r for r in sel("dvr_single_scatter") if "series" in r])}
    equal["cache_speedup_at_equal_spp"] = cache_speedup(rows)
    return rows, equal, {"absorption": ref_abs.info, "single_scatter": ref_ss.info}


def target_128():
    import optical_models as om
    import mitsuba as mi
    vol = om.load_volume(str(DATA / "hydrogen_atom_128x128x128_uint8.raw"))
    tf = om.TransferFunction(x=[0, 20, 80, 255], tau=[0, 0.05, 0.3, 1.0], albedo=0.8,
                             emission=[[0, 0, 0], [0.2, 0.4, 1.0], [1.0, 0.6, 0.2], [1, 1, 1]], field_range=(0, 255))
    scene = mi.load_dict(om.scene_for_volume(vol, transfer_function=tf, width=TARGET_SIZE, height=TARGET_SIZE,
                                             spp=1))
    return {q: min(setup + t for _, _, setup, t in timed(scene, "dvr_emission_absorption", (1, 1, 1), 0,
                                                         quadrature=q))
            for q in ("riemann", "exact", "linear")}


def memory():
    from benchmarks.adjoint_memory import adjoint_peak_rss
    return {str(n): adjoint_peak_rss(n) for n in (64, 1024)}


def chart(rows, equal, refs, out_dir):
    fig, axes = subplots(2, 2, figsize=(12, 9))
    for col, vol in enumerate(("neghip", "smoke")):
        for ax, key, vp_name, ref_key in ((axes[0, col], "absorption_vs_volpath1", "volpath max_depth=1", "absorption"),
                                          (axes[1, col], "single_scatter_vs_volpath2", "volpath max_depth=2",
                                           "single_scatter")):
            e = equal[vol][key]
            vp = sorted((r for r in rows if r["volume"] == vol and r["integrator"] == vp_name), key=lambda r: r["spp"])
            ax.loglog([r["time_s"] for r in vp], [r["error"] for r in vp], "ks-", label=vp_name + " (spp %s)"
                      % ",".join(str(r["spp"]) for r in vp))
            ax.loglog([e["volpath_target_time_s"]], [e["volpath_target_error"]], "kX", ms=10,
                      label="target: volpath %d spp (measured; slope %.2f)" % (e["volpath_target_spp"],
                                                                             e["volpath_loglog_slope"]))
            ax.axhline(e["volpath_target_error"], color="k", lw=0.5)
            for (label, s), marker in zip(e["series"].items(), "o^vD<>"):
                pts = [(r["time_s"], max(r["error"], 1e-7)) for r in sorted(rows, key=lambda r: r["spp"])
                   if r["volume"] == vol and r.get("series") == label]
                ratio = s["time_ratio_ours_over_volpath"]
                ax.loglog(*zip(*pts), marker + "-", label="%s: ratio %s" % (label, "%.4f" % ratio if ratio else "-"))
            ax.axhline(refs[vol][ref_key]["noise_rmse"], color="grey", ls="--", lw=0.8, label="reference noise")
            ax.set_title("%s %dx%d: %s" % (vol, SIZE, SIZE, key.replace("_", " ")), fontsize=9)
            ax.set_xlabel("warm time [s] (compile excluded)")
            ax.set_ylabel("RMSE vs reference (its noise subtracted)")
            ax.legend(fontsize=7)
    fig.tight_layout()
    save_chart(fig, "ladder", out_dir, dpi=100)


def print_table(rows, equal, refs, t128, mem):
    print("%-7s %-33s %-7s %-6s %6s %5s %9s %10s %9s %9s" % ("volume", "integrator", "quad", "shadow", "step",
                                                           "spp", "time_s", "samples/s", "error", "rmse_raw"))
    for r in rows:
        f = lambda k: "%.2e" % r[k] if r.get(k) is not None else "-"
        print("%-7s %-33s %-7s %-6s %6s %5d %9.3f %10.3g %9s %9s" % (
            r["volume"], r["integrator"], r.get("quadrature", "-"), r.get("shadow_mode", ""),
            "%.3g" % r["step_size"] if "step_size" in r else "-", r["spp"], r["time_s"], r["samples_per_s"],
            f("error"), f("rmse_raw")))
    for vol, d in refs.items():
        for k, v in d.items():
            print("reference %s %s: %s" % (vol, k, {a: (round(b, 7) if isinstance(b, float) else b)
                                                    for a, b in v.items()}))
    for vol, e in equal.items():
        print("%s light cache speed-up at equal spp (exact / cache time, h/2) by spp: %s" % (
            vol, {w: {k: round(v, 2) for k, v in d.items()} for w, d in e["cache_speedup_at_equal_spp"].items()}))
        for key, v in e.items():
            if key == "cache_speedup_at_equal_spp":
                continue
            print("%s %s: volpath-%d error %.3e in %.1f s (measured; log-log slope %.2f)" % (
                vol, key, v["volpath_target_spp"], v["volpath_target_error"], v["volpath_target_time_s"],
                v["volpath_loglog_slope"]))
            for label, s in v["series"].items():
                print("    %-36s time %s -> ratio ours/volpath %s (%s)" % (
                    label, "%.3f s" % s["time_s_at_volpath_error"] if s["time_s_at_volpath_error"] else "-",
                    "%.5f" % s["time_ratio_ours_over_volpath"] if s["time_ratio_ours_over_volpath"] else "-",
                    s["how"]))
    print("dvr_emission_absorption 128^3 @%d^2 warm:" % TARGET_SIZE, {k: round(v, 3) for k, v in t128.items()},
          "target <= 0.5 s")
    print("adjoint peak RSS [MiB] by steps:", mem)


def main():
    global SIZE
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=SIZE, help="image width = height (default %d)" % SIZE)
    SIZE = parser.parse_args().size
    import optical_models as om
    om.use()
    t0, load_start = time.time(), list(os.getloadavg())
    sc = scenes()
    rows, equal, refs = [], {}, {}
    for name in ("neghip", "smoke"):
        r, e, ref = bench_volume(name, sc[name])
        rows += r
        equal[name], refs[name] = e, ref
        print("%s done at %.0f s" % (name, time.time() - t0), flush=True)
    t128 = target_128()
    mem = memory()
    result = {"image": [SIZE, SIZE], "loadavg_start": load_start,
              "timing": "warm: a first render with another instance of the same configuration (tracing + "
                        "kernel compilation) is excluded; the timed render uses a fresh instance, so the "
                        "light cache's sweep and tracing are included, as is dr.sync_thread. The 2 cores "
                        "were shared with other jobs: compare ratios within this run",
              "error": "RMSE vs the reference with the reference's own noise variance subtracted "
                       "(error = sqrt(max(0, rmse_raw^2 - noise^2)))",
              "references": refs, "rows": rows, "equal_error": equal,
              "emission_absorption_128cubed_warm_s": t128, "target_128cubed_s": 0.5,
              "adjoint_peak_rss_mib_by_steps": mem, "total_benchmark_s": time.time() - t0}
    out = HERE if SIZE == 128 else pathlib.Path("/tmp/ladder_%d" % SIZE)
    write_results("ladder", result, out)
    chart(rows, equal, refs, out)
    print_table(rows, equal, refs, t128, mem)
    print("total %.0f s" % (time.time() - t0))


if __name__ == "__main__":
    main()
