"""Grid solvers in optically thick cells: the multiply scattered share S_ms against Monte Carlo.

A grid solver renders E + S_1 exactly and looks S_ms up from cell-averaged radiance moments. In a
cell of optical depth tau·Δ >> 1 the collided radiance falls steeply from the cell's lit face
inwards, and the camera sees only the first optical depth or so of it: the cell's mean is not
what lies there. This script measures how far S_ms is off as the cells thicken, each row against
``dvr_multiple_mc`` (max_depth -1) on the same scene:

``cube d``        the isotropic homogeneous cube of ``grid_solvers`` (albedo 0.9, sun, over [-1, 1]^3),
                  sigma_t = 16·d so that S8 at 32³ has cells of optical depth d;
``cube 64 @ n``   sigma_t 64 solved at n³ (cells of depth 128/n): the cell, not the medium, sets it;
``smoke``         the 32³ S8 smoke of ``grid_solvers --equal-error``;
``smoke pc``      the same smoke made constant on the solver's 32³ cells (``piecewise_constant``), so
                  that the grid holds the medium exactly: what is left is the solver's own error.

S_ms(MC) = the image less ``dvr_multiple_mc`` at max_depth 2 (E + S_1 by Monte Carlo); S_ms(grid) = the
grid's image (S8, tol 3e-3, stop 'max', the equal-error settings) less ``dvr_single_scatter``'s, whose
march E + S_1 the grid renders (march_first = Σ E + S_1 of the march / Σ Monte Carlo's: the march's own
error, which S_ms(grid) does not carry). ratio = Σ S_ms(grid) / Σ S_ms(MC); rel_l2 = ||S_ms(grid) -
S_ms(MC)|| / ||S_ms(MC)|| with the noise of the three Monte Carlo and grid images (each from two
independent halves) subtracted in quadrature. tau_first: the cells' optical depth (extinction times the longest
side, of the delta-M scaled grid the solve sees) averaged with the weight of the first scattering
they hold (``solution.direct``); thick_share: the share of that first scattering in cells of optical
depth > 1 (what the grid solvers' warning reads).

Run:  python -m benchmarks.grid_thick_cells [--spp-ref N] [--cases ...]
Writes benchmarks/results/grid_thick_cells.json and benchmarks/charts/grid_thick_cells.png.
"""
import argparse
import os
import warnings

import numpy as np

from benchmarks.common import subplots, save_chart, write_results
from benchmarks.grid_solvers import cube_scene, smoke_scene, timed_render
from optical_models.app import bench

DEPTHS = (0.1, 0.5, 1, 2, 4, 12)
CASES = (["cube %g" % d for d in DEPTHS] + ["cube 64 @ 16", "cube 64 @ 64"] + ["smoke", "smoke pc"])
GRID = {"type": "dvr_discrete_ordinates", "order": 8, "tol": 3e-3, "stop": "max"}


def case(name, size):
    """(scene, solver resolution) of a case name."""
    if name.startswith("cube 64 @"):
        return cube_scene(size, 64.0), int(name.split("@")[1])
    if name.startswith("cube"):
        return cube_scene(size, 16.0 * float(name.split()[1])), 32
    return smoke_scene(size, 32 if name == "smoke pc" else None), 32


def halves(scene, integrator, spp, seeds):
    """Mean of two renders of spp/2 (``grid_solvers.timed_render``), its noise ||a - b||/2, wall seconds."""
    (a, ta), (b, tb) = (timed_render(scene, integrator, spp // 2, seed) for seed in seeds)
    return (a + b) / 2, bench.rel_l2(a, b) / 2, ta + tb


def run_case(name, size, spp_ref, spp_single, spp_grid, log):
    import mitsuba as mi
    from optical_models.solvers.grid import first_scattering_depth
    scene, res = case(name, size)
    ref, n_ref, t_ref = halves(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": -1}), spp_ref, (11, 12))
    first, n_first, _ = halves(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 2}), spp_ref, (13, 14))
    single, _, _ = halves(scene, mi.load_dict({"type": "dvr_single_scatter"}), spp_single, (5, 6))
    integ = mi.load_dict(dict(GRID, resolution="%d %d %d" % (res, res, res)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid, n_grid, t_grid = halves(scene, integ, spp_grid, (7, 8))
    ms_ref, ms_grid = ref - first, grid - single
    scale = np.linalg.norm(ms_ref)
    noise = ((n_ref * np.linalg.norm(ref)) ** 2 + (n_first * np.linalg.norm(first)) ** 2
             + (n_grid * np.linalg.norm(grid)) ** 2) / scale ** 2
    err = np.linalg.norm(ms_grid - ms_ref) / scale
    sol = integ.solution
    tau_first, share, tau_max = first_scattering_depth(sol.medium, sol.direct + sol.sky)
    row = {"resolution": res, "cell_depth": tau_max, "tau_first": tau_first, "thick_share": share,
           "ratio": float(ms_grid.sum() / ms_ref.sum()), "rel_l2": float(np.sqrt(max(err * err - noise, 0.0))),
           "raw_rel_l2": float(err), "ms_share": float(ms_ref.sum() / ref.sum()), "spp_ref": spp_ref,
           "march_first": float(single.sum() / first.sum()),
           "ref_s": t_ref, "grid_s": t_grid, "solve_s": float(integ.solution.solve_time),
           "warnings": sorted({str(w.message)[:200] for w in caught})}
    log("%-13s %4d³ cells %5.2f  tau_first %5.2f  thick %.2f  S_ms share %.3f  ratio %.3f  rel_l2 %.3f  "
        "march E+S_1 / MC's %.3f  solve %.1f s%s"
        % (name, res, tau_max, tau_first, share, row["ms_share"], row["ratio"], row["rel_l2"], row["march_first"], row["solve_s"],
           "  [warned]" if row["warnings"] else ""))
    return row


def chart(result):
    fig, ax = subplots(1, 1, figsize=(6.4, 4.6))
    rows = result["cases"]
    for label, keys, style in (("cube, S8 32³", ["cube %g" % d for d in DEPTHS], "o-"),
                               ("cube sigma_t 64, S8 16³ / 32³ / 64³", ["cube 64 @ 16", "cube 4", "cube 64 @ 64"], "s--")):
        pts = [rows[k] for k in keys if k in rows]
        if pts:
            ax.semilogx([p["cell_depth"] for p in pts], [p["ratio"] for p in pts], style, label=label)
    for k, m in (("smoke", "^"), ("smoke pc", "v")):
        if k in rows:
            ax.semilogx([rows[k]["tau_first"]], [rows[k]["ratio"]], m, ms=8, label="%s (at tau_first)" % k)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axvline(1.0, color="grey", ls=":", lw=1, label="the warning's cell depth")
    ax.set_xlabel("optical depth of a solver cell")
    ax.set_ylabel("S_ms(grid) / S_ms(dvr_multiple_mc), image sums")
    ax.set_title("S8 in optically thick cells (%s)" % result["date"][:10], fontsize=9)
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_chart(fig, "grid_thick_cells")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--spp-ref", type=int, default=8192)
    ap.add_argument("--spp-single", type=int, default=512)
    ap.add_argument("--spp", type=int, default=256, help="spp of the grid solver's two renders together")
    ap.add_argument("--cases", default=",".join(CASES))
    a = ap.parse_args(argv)
    import drjit as dr
    import optical_models as om
    om.use()
    result = dict(bench.bench_metadata(a.size, False), loadavg_start=list(os.getloadavg()), grid=GRID,
                  spp_single=a.spp_single, spp_grid=a.spp, cases={})
    for name in a.cases.split(","):
        result["cases"][name] = run_case(name, a.size, a.spp_ref, a.spp_single, a.spp, print)
        dr.flush_kernel_cache()       # many scenes in one process (Mitsuba #1533)
        dr.flush_malloc_cache()
    write_results("grid_thick_cells", result)
    chart(result)


if __name__ == "__main__":
    main()
