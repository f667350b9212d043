"""Grid solvers against the published plane-parallel slab values (harness: optical_models.physics.slab).

Each grid-solver integrator (``dvr_zonal``, ``dvr_discrete_ordinates`` order N,
``dvr_pn`` order N) renders g = E + S_1 + S_ms: exact single scattering plus the
multiply scattered radiance L_ms from a voxel-grid solve. Through
``slab.slab_radiance`` / ``slab.slab_flux`` it is compared with

``thin``   DISORT test 1 / van de Hulst Table 12: tau0 = 1/32, albedo 0.2, mu0 = 0.1,
           R(mu, mu0) at mu = 0.1, 0.5, 1 (isotropic);
``thick``  the same at tau0 = 32, albedo 1;
``mcml``   MCML (Wang, Jacques & Zheng 1995): tau0 = 2, albedo 0.9, HG g = 0.75, mu0 = 1:
           diffuse reflectance and total transmittance (diffuse + exp(-tau0)).

Grid: ``resolution = "n n nz"``, n lateral voxels over the slab's width (LATERAL, the slab is
laterally uniform) and nz across its thickness (the swept knob). Widths (in thicknesses) are
chosen per case: the thin case needs >= 20 (at mu0 = mu = 0.1 the sun's and the camera's rays
cross 10 thicknesses laterally through the slab), the others less (their light is spent within a
few thicknesses). MCML is the exception: its light diffuses sideways, and with 3 lateral voxels
the grid's side faces (vacuum) leak multiply scattered light that an infinite slab keeps: S8 at
nz 8 (with delta-M; measured with this module's run_config): diffuse R -7.5 / -2.7 / -2.2% at widths 8 / 24 / 64 thicknesses (7 lateral
voxels at width 8: -3.7%), total T -1.8 / -1.0 / -0.9%; so MCML uses width 64.
The thick case is one lateral voxel 1000 thicknesses wide (a 1D solve): with 3 or 5 lateral voxels
the side columns next to the vacuum side faces bias the centre column by several percent, with a
sign and size that change with nz (S8 R(mu=1) at nz 32 / 64 / 128: 3 voxels at width 8 +1.75 /
-2.6 / -4.95%, 5 voxels +8.5 / +1.2 / -2.65%; one voxel at width 1000 -2.1 / -2.6 / -2.65%, and at
nz 64 -2.9% at width 200, -3.4% at 100: the leak through the one column's side faces; measured when
the exponential first-collision closure came in). The --sensitivity rows repeat some of it.
``--sensitivity`` measures the result's dependence on width and lateral voxels.
``polar`` (always, a few seconds): the thick case as a 1D slab solved on 510 layers (0.002 optical depths
at the top, 1% thicker each; S piecewise constant, exact exponentials, a direct solve) with only a
polar quadrature, the LQn sets' z-levels and level weights against double-Gauss with as many cosines
per hemisphere: whether the S_N error is the quadrature's own (``polar_errors``).
The medium is the project's ``dvr`` medium with constant coefficients (the grid solvers fail on
Mitsuba's ``homogeneous`` medium at commits 922de90 and b90991a: grid resampling cannot shape its width-1
lookups). The thick case marches with step_size 0.25 (world units, thickness 1000): the
default (thickness/64 = 0.5 optical depth) makes the *single* scattering 64% low at mu = 1.
``dvr_single_scatter`` (no S_ms) is the floor: a solver must beat it.

Timing: the first measurement of a configuration is rendered cold (JAX/Dr.Jit compilation,
form-factor tables; cold_s), the others warm (the harness rebuilds the scene, so warm_s = grid
resampling + solve + render, compile excluded; solve_s = their solution.solve_time). A
configuration with one measurement renders it twice. The renders are deterministic up to pixel
jitter (1 spp, 4x4 pixels; the slab is laterally uniform), so the cold value is kept.

Run:  python -m benchmarks.grid_slab [--cases thin,thick,mcml] [--sensitivity]
(a case not in --cases keeps its previous results, marked ``measured_at`` their commit)
Writes benchmarks/results/grid_slab.json and benchmarks/charts/grid_slab.png.
"""
import argparse
import time
import warnings

import numpy as np

from benchmarks.common import panel_row, save_chart, write_results
from optical_models.app import bench

LATERAL = {"thin": 3, "thick": 1, "mcml": 3}   # lateral voxels per case (below)
CASES = {
    "thin": dict(tau0=1 / 32, albedo=0.2, g=0.0, mu0=0.1, width=40.0, nz=(4, 16), step=0.0),
    "thick": dict(tau0=32.0, albedo=1.0, g=0.0, mu0=0.1, width=1000.0, nz=(32, 64, 128), step=0.25),
    "mcml": dict(tau0=2.0, albedo=0.9, g=0.75, mu0=1.0, width=64.0, nz=(8, 16, 32), step=0.0),
}
FLUX_SPP, FLUX_BATCHES = 8192, 8  # meter direction sampling, fixed seeds. Measured standard errors (S8, nz 8):
# 512 x 4: R 0.69%, T 1.57% (the R -2.17% reported at 7012b0f was that noise: -1.43% at 16384 x 8,
# se 0.07%, T -0.49%, se 0.17%)
# (label, plugin, params, per case: "all" of its nz, "first" only, or absent). S2/S6 at one nz keep
# the run shorter (the harness re-solves for every measurement); S8 runs at every nz (the MCML
# target is S8 at nz <= 32); S12 and S16 on the thick case only (its R(mu=1) is limited by the order);
# S8p, S12p: directions "product", the double-Gauss x azimuth set (solvers/quadrature.product), whose polar
# rule is the one polar_errors measures.
ALL = {"thin": "all", "thick": "all", "mcml": "all"}
SERIES = [("zonal", "dvr_zonal", {}, ALL),
          ("S2", "dvr_discrete_ordinates", {"order": 2}, {"thin": "first", "thick": "first"}),
          ("S4", "dvr_discrete_ordinates", {"order": 4}, ALL),
          ("S6", "dvr_discrete_ordinates", {"order": 6}, {"thin": "first", "thick": "first"}),
          ("S8", "dvr_discrete_ordinates", {"order": 8}, ALL),
          ("S12", "dvr_discrete_ordinates", {"order": 12}, {"thick": "all"}),
          ("S16", "dvr_discrete_ordinates", {"order": 16}, {"thick": "all"}),
          ("S8p", "dvr_discrete_ordinates", {"order": 8, "directions": "product"}, {"thick": "all", "mcml": "all"}),
          ("S12p", "dvr_discrete_ordinates", {"order": 12, "directions": "product"}, {"thick": "all"}),
          ("P1", "dvr_pn", {"order": 1}, ALL),
          ("P3", "dvr_pn", {"order": 3}, ALL)]
# (case, series label, [(width, lateral)]) at the case's second nz, last measurement only
# (thick: S8, whose error depends on the lateral voxels: the vacuum side faces of the finite grid)
SENSITIVITY = [("thin", "S4", [(24.0, 3), (40.0, 3), (80.0, 3), (40.0, 9)]),
               ("thick", "S8", [(200.0, 1), (1000.0, 1), (8.0, 3), (8.0, 5)]),
               ("mcml", "S8", [(8.0, 3), (24.0, 3), (64.0, 3), (8.0, 7)])]
TIMING = ("cold_s: the first measurement of a configuration (compilation, tables, solve); warm_s: the "
          "other measurements (the harness rebuilds the scene: grid resampling + solve + render, compile "
          "excluded; a one-measurement configuration is rendered twice); solve_s: their solution.solve_time")


def medium(case):
    """The case's slab as a constant-coefficient ``dvr`` medium (world thickness slab.THICKNESS)."""
    from optical_models.physics import slab
    c = CASES[case]
    phase = {"type": "hg", "g": c["g"]} if c["g"] else {"type": "isotropic"}
    return {"type": "dvr", "sigma_t": c["tau0"] / slab.THICKNESS, "albedo": c["albedo"], "phase": phase}


def measurements(case):
    """[(quantity, published value, fn(integrator dict, width) -> value)] of a case."""
    from optical_models.physics import slab
    c = CASES[case]
    med = medium(case)
    if case in ("thin", "thick"):
        table = slab.DISORT1[(c["tau0"], c["albedo"])]
        return [("R(mu=%g)" % mu, table[mu],
                 lambda integ, width, mu=mu: slab.slab_radiance(integ, c["tau0"], c["albedo"], None, c["mu0"], mu,
                                                                spp=1, size=4, width=width, medium=med)[0])
                for mu in sorted(table)]
    phase = med["phase"]

    def flux(side):
        def f(integ, width):
            v = slab.slab_flux(integ, c["tau0"], c["albedo"], phase, c["mu0"], side, spp=FLUX_SPP,
                               batches=FLUX_BATCHES, width=width, medium=med)[0]
            return v + (slab.direct_transmittance(c["tau0"], c["mu0"]) if side == "bottom" else 0.0)
        return f
    return [("diffuse R", slab.MCML["diffuse_reflectance"], flux("top")),
            ("total T", slab.MCML["total_transmittance"], flux("bottom"))]


def integrator(case, model, params, nz=None, lateral=None):
    import mitsuba as mi
    d = dict(type=model, **params)
    lateral = lateral or LATERAL[case]
    if nz is not None:
        d["resolution"] = "%d %d %d" % (lateral, lateral, nz)
    if CASES[case]["step"]:
        d["step_size"] = CASES[case]["step"]
        d["max_steps"] = 10 ** 7        # the march's bound on steps across the (1000-thickness-wide) bbox
    return mi.load_dict(d)


def _measure(fn, make, width):
    """(value, wall seconds, solution or None, warning messages) of one harness measurement."""
    integ = make()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        v = fn(integ, width)
        dt = time.perf_counter() - t0
    return v, dt, getattr(integ, "solution", None), sorted({str(w.message)[:200] for w in caught})


def run_config(case, model, params, nz, width, lateral=None, meas=None):
    """All measurements of one configuration. The first is rendered cold (its value is kept: the
    renders are deterministic up to pixel jitter); the others, warm, give the times. With a single
    measurement it is rendered twice."""
    meas = meas or measurements(case)
    lateral = lateral or LATERAL[case]
    make = lambda: integrator(case, model, params, nz, lateral)
    runs = [_measure(fn, make, width) for _, _, fn in (meas if len(meas) > 1 else meas * 2)]
    cold, warm_runs = runs[0][1], runs[1:]
    values = [{"quantity": q, "value": r[0], "published": ref, "rel_err": r[0] / ref - 1}
              for (q, ref, _), r in zip(meas, runs[-len(meas):])]
    sols = [r[2] for r in runs if r[2] is not None]
    return {"nz": nz, "resolution": "%d %d %d" % (lateral, lateral, nz) if nz else None, "width": width,
            "values": values, "max_abs_rel_err": max(abs(x["rel_err"]) for x in values), "cold_s": cold,
            "warm_s": [r[1] for r in warm_runs], "solve_s": [float(s.solve_time) for s in sols[1:] or sols],
            "iterations": [int(np.max(np.asarray(s.iterations))) for s in sols],
            "directions": len(sols[0].weights) if sols and sols[0].weights is not None else None,
            "converged": [bool(s.converged) for s in sols],
            "warnings": sorted({w for r in runs for w in r[3]})}


def run_case(case, log):
    from optical_models.io.scenes import plugin_exists
    c = CASES[case]
    meas = measurements(case)
    log("== %s: %s" % (case, {k: v for k, v in c.items()}))
    floor = run_config(case, "dvr_single_scatter", {}, None, c["width"], meas=meas)
    log("  single scatter: " + _fmt(floor))
    out = {"parameters": dict(c, lateral=LATERAL[case]), "published": {q: ref for q, ref, _ in meas},
           "single_scatter": floor, "series": []}
    for label, model, params, which in SERIES:
        if not plugin_exists(model):
            log("  %s: %s not registered, skipped" % (label, model))
            continue
        pts = []
        if case not in which:
            continue
        for nz in (c["nz"] if which[case] == "all" else c["nz"][:1]):
            p = run_config(case, model, params, nz, c["width"], meas=meas)
            pts.append(p)
            log("  %-5s nz=%-4d %s" % (label, p["nz"], _fmt(p)))
        out["series"].append({"label": label, "model": model, "params": params, "points": pts})
    return out


def polar_errors(log, growth=1.01, top=0.002):
    """R(mu=1) of the thick case (1D, module docstring) per order: the LQn z-levels vs double-Gauss."""
    from optical_models.physics import slab
    from optical_models.solvers import quadrature
    c = CASES["thick"]
    tau0, albedo, mu0 = c["tau0"], c["albedo"], c["mu0"]
    edges = [0.0]
    while edges[-1] < tau0:
        edges.append(min(tau0, edges[-1] + top * growth ** len(edges)))
    t = np.asarray(edges)
    dt = np.diff(t)
    ref = slab.DISORT1[(tau0, albedo)][1.0]

    def reflectance(mus, wts):            # cosines per hemisphere, weights summing to 1 over it
        i, j = np.arange(len(dt))[:, None], np.arange(len(dt))[None, :]
        lam = np.zeros((len(dt), len(dt)))   # Σ_k w_k <I_k> in layer i per unit source S in layer j
        for mu, w in zip(mus, wts):
            avg = mu * -np.expm1(-dt / mu) / dt                    # layer average of e^(-depth/mu)
            leave = -np.expm1(-dt / mu)                            # what leaves layer j, per unit S
            down = np.where(i > j, np.exp(-np.maximum(t[:-1, None] - t[None, 1:], 0) / mu), 0.0)
            up = np.where(i < j, np.exp(-np.maximum(t[None, :-1] - t[1:, None], 0) / mu), 0.0)
            lam += w * ((down + up) * leave[None] * avg[:, None] + 2 * np.diag(1 - avg))
        s1 = albedo / (4 * np.pi) * mu0 * (np.exp(-t[:-1] / mu0) - np.exp(-t[1:] / mu0)) / dt   # F0 = 1
        src = np.linalg.solve(np.eye(len(dt)) - albedo / 2 * lam, s1)
        return np.pi / mu0 * np.sum(src * (np.exp(-t[:-1]) - np.exp(-t[1:])))

    out = []
    for order in quadrature.ORDERS:
        dirs, w = quadrature.level_symmetric(order)
        up = dirs[:, 2] > 0
        mus = np.unique(dirs[up, 2].round(12))
        lw = np.asarray([w[up][np.isclose(dirs[up, 2], m)].sum() for m in mus])
        x, gw = np.polynomial.legendre.leggauss(order // 2)
        row = {"order": order, "lqn_levels": reflectance(mus, lw / lw.sum()) / ref - 1,
               "double_gauss": reflectance(0.5 * (x + 1), 0.5 * gw) / ref - 1}
        out.append(row)
        log("  polar  N=%-3d LQn z-levels R(mu=1) %+.2f%%   double-Gauss %d/hemisphere %+.2f%%"
            % (order, 100 * row["lqn_levels"], order // 2, 100 * row["double_gauss"]))
    return {"layers": len(dt), "published": ref, "rows": out}


def run_sensitivity(log):
    out = []
    for case, label, variants in SENSITIVITY:
        _, model, params, _ = next(s for s in SERIES if s[0] == label)
        nz = CASES[case]["nz"][1]
        meas = measurements(case)[-1:]
        for width, lateral in variants:
            p = run_config(case, model, params, nz, width, lateral, meas)
            p.update(case=case, label=label, lateral=lateral)
            out.append(p)
            log("  sensitivity %-5s %-3s W=%-4g lateral=%d nz=%d %s" % (case, label, width, lateral, nz, _fmt(p)))
    return out


def _fmt(p):
    v = "  ".join("%s %.5g (%+.2f%%)" % (x["quantity"], x["value"], 100 * x["rel_err"]) for x in p["values"])
    it = ("  it %d%s" % (max(p["iterations"]), "" if all(p["converged"]) else " NOT CONVERGED")) if p["iterations"] else ""
    return "%s  solve %.2f s  warm %.2f s  cold %.1f s%s" % (v, max(p["solve_s"] or [0]), max(p["warm_s"]),
                                                            p["cold_s"], it)


def chart(result):
    fig, panels = panel_row(result["cases"], 5.2, 4.6)
    for ax, name, r in panels:
        for s in r["series"]:
            pts = s["points"]
            ax.loglog([q["nz"] for q in pts], [max(q["max_abs_rel_err"], 1e-5) for q in pts],
                      "o-" if len(pts) > 1 else "s", ms=4, label=s["label"])
        ax.axhline(r["single_scatter"]["max_abs_rel_err"], color="k", ls="--", lw=1, label="single scatter (no S_ms)")
        p = r["parameters"]
        ax.set_title("%s: tau0 %g, albedo %g, g %g, mu0 %g\nwidth %g thicknesses, %d lateral voxels"
                     % (name, p["tau0"], p["albedo"], p["g"], p["mu0"], p["width"], p["lateral"]), fontsize=8)
        ax.set_xlabel("voxels across the slab thickness (nz)")
        ax.set_ylabel("max |relative error| vs published (%s)" % ", ".join(r["published"]), fontsize=7)
        ax.set_xticks([q for q in CASES[name]["nz"]])
        ax.set_xticklabels([str(q) for q in CASES[name]["nz"]])
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("grid solvers vs published slab values  (%s, %s, %s)"
                 % (result["date"], result["git_commit"][:12], result["machine"][:40]), fontsize=8)
    fig.tight_layout()
    save_chart(fig, "grid_slab")


def print_table(result, log=print):
    log("\n%-6s %-7s %5s %-12s %10s %10s %9s %8s %8s %6s" % ("case", "solver", "nz", "quantity", "value",
                                                            "published", "rel_err", "solve_s", "warm_s", "iters"))
    log("(solve_s, warm_s: the largest over the configuration's warm renders)")
    for name, r in result["cases"].items():
        rows = [("single", r["single_scatter"])] + [(s["label"], q) for s in r["series"] for q in s["points"]]
        for label, q in rows:
            it = ("%d%s" % (max(q["iterations"]), "" if all(q["converged"]) else "*")) if q["iterations"] else "-"
            for x in q["values"]:
                log("%-6s %-7s %5s %-12s %10.5g %10.5g %+8.2f%% %8.2f %8.2f %6s" % (
                    name, label, q["nz"] or "-", x["quantity"], x["value"], x["published"], 100 * x["rel_err"],
                    max(q["solve_s"] or [0.0]), max(q["warm_s"]), it))
    log("(* = solver reported non-convergence)")
    for p in result.get("sensitivity", []):
        x = p["values"][0]
        log("sensitivity %-6s %-3s nz=%-4d width %-4g lateral %d: %s %.5g (%+.2f%%)" % (
            p["case"], p["label"], p["nz"], p["width"], p["lateral"], x["quantity"], x["value"], 100 * x["rel_err"]))


def _previous():
    """The committed results file, or {}."""
    import json
    import pathlib
    path = pathlib.Path(__file__).parent / "results" / "grid_slab.json"
    return json.loads(path.read_text()) if path.exists() else {}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="thin,thick,mcml")
    ap.add_argument("--sensitivity", action="store_true", help="also measure width / lateral-voxel sensitivity")
    a = ap.parse_args(argv)
    import optical_models as om
    om.use()
    t0 = time.perf_counter()
    meta = bench.bench_metadata(4, False)
    meta.update(timing=TIMING, size=4, spp=1, flux_spp=FLUX_SPP, flux_batches=FLUX_BATCHES,
                error="rel_err = value / published - 1; max_abs_rel_err over a case's quantities",
                medium="dvr (constant coefficients), thickness 1000 world units")
    result = dict(meta, cases={})
    for name in a.cases.split(","):
        result["cases"][name] = run_case(name, print)
    previous = _previous()
    for name, case in previous.get("cases", {}).items():     # cases not rerun keep their own commit
        if name not in result["cases"]:
            result["cases"][name] = dict(case, measured_at=case.get("measured_at", previous.get("git_commit")))
    result["polar"] = polar_errors(print)
    if a.sensitivity:
        result["sensitivity"] = run_sensitivity(print)
    result["total_s"] = time.perf_counter() - t0
    write_results("grid_slab", result)
    chart(result)
    print_table(result)
    print("total %.0f s" % result["total_s"])


if __name__ == "__main__":
    main()
