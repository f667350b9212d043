"""Smoke test of the `bench` machinery (optical_models/app/bench.py): a tiny run of one scene.

8x8 pixels, --quick references, one point per series: checks the JSON schema, that
every point was measured, that the chart and the summary table are written, and the
command-line parser (bad input is an InputError naming the field).
"""
import argparse
import json

import pytest

from optical_models.app import bench, bench_scenes as scenes
from optical_models.errors import InputError

POINT_KEYS = {"knob", "spp", "time_s", "cold_time_s", "rel_l2", "rmse", "rel_mse", "psnr_db", "mean"}
META_KEYS = {"machine", "cpus", "date", "git_commit", "variant", "sizes", "timing", "error", "scene",
             "series", "references", "skipped", "default_step"}


def test_bench_tiny_run(tmp_path):
    results = bench.run(["ct_emission"], 8, True, tmp_path, log=lambda m: None, max_points=1)
    data = json.loads((tmp_path / "results" / "bench_ct_emission.json").read_text())
    assert META_KEYS <= set(data)
    assert data["sizes"] == [8, 8] and data["quick"] is True and data["variant"]
    assert {"point", "footprint"} <= set(data["references"])
    assert data["references"]["footprint"]["noise_rel_l2"] >= 0
    assert "volpath" in data["skipped"]
    models = {s["model"] for s in data["series"]}
    assert {"dvr_emission_absorption", "dvr_multiple_mc", "dvr_absorption", "dvr_emission", "dvr_auto"} <= models
    for s in data["series"]:
        assert {"label", "model", "params", "knob", "target", "role", "points"} <= set(s)
        assert len(s["points"]) == 1
        p = s["points"][0]
        assert POINT_KEYS <= set(p), p
        assert p["time_s"] > 0 and p["rel_l2"] >= 0
    # the absorption-only rung misses all emission: a large model error
    absorption = next(s for s in data["series"] if s["model"] == "dvr_absorption")
    assert absorption["points"][0]["rel_l2"] > 0.3
    # albedo 0: nothing scatters, so emission + absorption is the scene's exact physics and dvr_auto
    # must pick it without a probe; its choice is recorded and shown in the summary
    auto = next(s for s in data["series"] if s["model"] == "dvr_auto")
    assert "chose dvr_emission_absorption" in auto["points"][0]["choice"]
    assert (tmp_path / "charts" / "bench_ct_emission.png").stat().st_size > 1000
    md = (tmp_path / "results" / "bench_summary.md").read_text()
    assert "(chose dvr_emission_absorption)" in md
    assert md.count("| ct_emission |") == len(data["series"]) + len(data["skipped"])
    assert results[0]["scene"] == "ct_emission"


def _parse(argv):
    parser = argparse.ArgumentParser()
    bench.add_bench_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["bench"] + argv)


def test_bench_parser_and_bad_input(tmp_path):
    args = _parse(["--quick", "--size", "8", "--scenes", "ct_emission", "--out-dir", str(tmp_path)])
    assert args.func is bench.cmd_bench and args.quick and args.size == 8
    with pytest.raises(InputError, match="'--scenes': 'nope'"):
        bench.cmd_bench(_parse(["--scenes", "nope", "--out-dir", str(tmp_path)]))
    with pytest.raises(InputError, match="'--size'"):
        bench.cmd_bench(_parse(["--size", "-3", "--out-dir", str(tmp_path)]))
    with pytest.raises(InputError, match="scene 'nope'"):
        scenes.scene_dict("nope", 8)
    assert not (tmp_path / "results").exists()


def test_mitsuba_scenes_pools_rounds_over_runs(tmp_path, capsys):
    """``benchmarks.mitsuba_scenes --pool``: the rounds' time-matched ratios of two results files pooled
    per scene, mean and 95% Student-t interval computed by hand (0.4, 0.5, 0.6: mean 0.5, s 0.1,
    t(2) = 4.303, half width 0.248); a file that is not a results file is one line and exit code 2."""
    from benchmarks import mitsuba_scenes
    def run(commit, per):
        doc = {"run_metadata": {"git_commit": commit}, "scenes": [{"scene": "a", "ratio_time_matched_rounds": per}]}
        path = tmp_path / (commit + ".json")
        path.write_text(json.dumps(doc))
        return str(path)
    assert mitsuba_scenes.main(["--pool", run("aaaaaaa", [0.4, 0.5]), run("bbbbbbb", [0.6])]) == 0
    line = capsys.readouterr().out.splitlines()[-1].split()
    assert line[:3] == ["a", "3", "rounds"] and line[3:] == ["0.500", "[0.252,", "0.748]"], line
    with pytest.raises(SystemExit) as e:
        mitsuba_scenes.main(["--pool", str(tmp_path / "missing.json")])
    assert e.value.code == 2 and "missing.json" in capsys.readouterr().err
