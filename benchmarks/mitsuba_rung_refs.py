"""References of the deterministic rungs on Mitsuba's participating-media scenes.

    python -m benchmarks.mitsuba_rung_refs [--spp 1024] [NAMES...]

For each of the suite's scenes without a dielectric boundary (``SCENES``, the
10 of ``optical_models.app.suite`` less homo_dielectric_envmap and
homo_roughdielectric_spot), Mitsuba's own path tracer at 48x48 with
``max_depth = 2`` (one scattering vertex: what ``dvr_single_scatter`` with
shadows estimates), once as the scene is and once with every medium albedo set
to 0 (what ``dvr_absorption`` with lit surfaces estimates): the moment
integrator's mean and per-sample variance in XYZ, written as EXRs to
``tests/data/mitsuba_rungs/<scene>_d2[_albedo0](_var).exr``. The path tracer
is the one the scene was written for (``volpath``; ``volpathmis`` for the two
RGB-extinction scenes, whose volpath estimate has heavy tails). Each render
runs in its own process (``suite.render_reference``). The spp and the times
are written to ``benchmarks/results/mitsuba_rung_refs.json``.
"""
import argparse
import json
import pathlib
import time

from benchmarks.common import write_results
from optical_models.app import suite

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "data" / "mitsuba_rungs"
DIELECTRIC = ("homo_dielectric_envmap", "homo_roughdielectric_spot")
SPP = 1024
RES = 48
SEED = 7


def scenes():
    return [n for n in suite.scene_names() if n not in DIELECTRIC]


def paths(name, albedo_zero):
    stem = "%s_d2%s" % (name, "_albedo0" if albedo_zero else "")
    return OUT / (stem + ".exr"), OUT / (stem + "_var.exr")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*")
    ap.add_argument("--spp", type=int, default=SPP)
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.names or scenes():
        for albedo_zero in (False, True):
            mean_path, var_path = paths(name, albedo_zero)
            integrator = suite.reference_integrator(name)
            t0 = time.perf_counter()
            # a scene without media is its own albedo-0 scene (rendered again, another seed)
            zero = albedo_zero and "<medium" in suite.scene_path(name).read_text()
            mean, var = suite.render_reference(name, mean_path, var_path, integrator, {"max_depth": 2},
                                               spp=args.spp, res=RES, seed=SEED + albedo_zero, albedo_zero=zero)
            rows.append(dict(scene=name, albedo_zero=albedo_zero, integrator=integrator, spp=args.spp,
                             res=RES, seed=SEED + albedo_zero, seconds=time.perf_counter() - t0, mean=float(mean.mean()),
                             mean_var=float(var.mean())))
            print("%-40s albedo0=%-5s %-10s %6.1f s  mean %.5f" % (name, albedo_zero, integrator,
                                                                 rows[-1]["seconds"], rows[-1]["mean"]), flush=True)
    result = ROOT / "benchmarks" / "results" / "mitsuba_rung_refs.json"
    done = {(r["scene"], r["albedo_zero"]) for r in rows}
    if result.is_file() and args.names:     # a partial run keeps the other scenes' rows
        rows = [r for r in json.loads(result.read_text())["rows"] if (r["scene"], r["albedo_zero"]) not in done] + rows
    write_results("mitsuba_rung_refs", dict(rows=rows))


if __name__ == "__main__":
    main()
