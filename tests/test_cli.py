"""The command line end to end, in subprocesses: success paths and every bad input.

Each bad input must exit with code 2, print one line naming the file/field/value,
show no traceback, and leave no output file behind.
"""
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run_cli(*args, cwd=None):
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "optical_models.app.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd or ROOT, env=env, timeout=600)


def assert_bad_input(proc, *fragments):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])


@pytest.fixture
def small_vol(tmp_path):
    rng = np.random.default_rng(1)
    data = rng.random((8, 8, 8), dtype=np.float32)
    p = tmp_path / "v.npy"
    np.save(p, data)
    return p


def test_models_lists_registered_models():
    proc = run_cli("models")
    assert proc.returncode == 0, proc.stderr
    assert "volpath" in proc.stdout


def test_render_volume_png_and_exr(tmp_path, small_vol):
    for ext in (".png", ".exr"):
        out = tmp_path / ("img" + ext)
        proc = run_cli("render", "--volume", small_vol, "-o", out, "--width", 16, "--height", 16,
                       "--spp", 2, "-q")
        assert proc.returncode == 0, proc.stderr
        assert out.is_file() and out.stat().st_size > 0
    from optical_models.io.imageio import read_image
    img = read_image(tmp_path / "img.exr")
    assert img.shape == (16, 16, 3) and np.isfinite(img).all() and img.max() > 0


def test_render_scene_xml_with_define_and_integrator(tmp_path):
    xml = tmp_path / "s.xml"
    xml.write_text("""<scene version="3.0.0">
  <default name="res" value="8"/>
  <integrator type="volpath"><integer name="max_depth" value="1"/></integrator>
  <sensor type="perspective">
    <transform name="to_world"><lookat origin="0,0,4" target="0,0,0" up="0,1,0"/></transform>
    <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/></film>
  </sensor>
  <emitter type="constant"/>
  <shape type="cube"><bsdf type="null"/>
    <medium type="homogeneous" name="interior"><rgb name="sigma_t" value="1"/></medium>
  </shape>
</scene>""")
    out = tmp_path / "o.exr"
    proc = run_cli("render", xml, "-o", out, "-D", "res=12", "--spp", 256, "-q")
    assert proc.returncode == 0, proc.stderr
    from optical_models.io.imageio import read_image
    img = read_image(out)
    assert img.shape == (12, 12, 3)
    # the central 2x2 pixels' rays cross ~2 units of sigma_t = 1: Beer-Lambert e^-2 of the unit
    # background. volpath max_depth=1 is a binary estimator: sd = sqrt(p(1-p)/(256*4)) = 0.011,
    # so the 0.05 tolerance is 4.5 sd (false-failure rate < 1e-5).
    assert abs(img[5:7, 5:7].mean() - np.exp(-2)) < 0.05


SCENE_WITH_DVR = """<scene version="3.0.0">
  <integrator type="volpath"/>
  <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="4"/>
    <integer name="height" value="4"/></film></sensor>
  <shape type="cube"><bsdf type="null"/>
    <medium type="dvr" name="interior">
      <volume type="gridvolume" name="sigma_t"><string name="filename" value="%s"/></volume>
    </medium>
  </shape>
</scene>"""

BAD_TF = {"field_range": [0, 1], "unit": "extinction",
          "points": [{"x": 0.6, "tau": 1.0}, {"x": 0.2, "tau": 2.0}]}


@pytest.mark.parametrize("case", ["missing_volume", "garbled_volume", "sizes_mismatch", "nan_volume",
                                  "negative_volume", "unsorted_tf", "unknown_model", "bad_xml",
                                  "missing_xml", "unknown_integrator", "bad_extension"])
def test_bad_input(case, tmp_path, small_vol):
    out = tmp_path / "out.png"
    args = ["render", "-o", out, "--width", 8, "--height", 8, "--spp", 1, "-q"]
    if case == "missing_volume":
        proc = run_cli(*args, "--volume", tmp_path / "nope.nhdr")
        assert_bad_input(proc, "nope.nhdr")
    elif case == "garbled_volume":
        p = tmp_path / "g.nhdr"
        p.write_text("this is not an nrrd header\n")
        assert_bad_input(run_cli(*args, "--volume", p), "g.nhdr")
    elif case == "sizes_mismatch":
        p = tmp_path / "r.raw"
        np.zeros(100, np.uint8).tofile(p)
        assert_bad_input(run_cli(*args, "--volume", p, "--sizes", 5, 5, 5, "--dtype", "uint8"),
                         "r.raw", "100")
    elif case == "nan_volume":
        data = np.ones((4, 4, 4), np.float32)
        data[1, 2, 3] = np.nan
        p = tmp_path / "nan_volume.npy"
        np.save(p, data)
        assert_bad_input(run_cli(*args, "--volume", p), "nan_volume.npy", "(1, 2, 3)")
    elif case == "negative_volume":
        import optical_models as om
        data = np.ones((4, 4, 4), np.float32)
        data[1, 2, 3] = -1.0
        om.save_volume(tmp_path / "neg.vol", om.Volume(data=data, spacing=(1, 1, 1), origin=(0, 0, 0)))
        xml = tmp_path / "neg.xml"
        xml.write_text(SCENE_WITH_DVR % (tmp_path / "neg.vol"))
        assert_bad_input(run_cli("render", xml, "-o", out), "neg.xml", "sigma_t", "-1")
    elif case == "unsorted_tf":
        tf = tmp_path / "tf.json"
        tf.write_text(json.dumps(BAD_TF))
        assert_bad_input(run_cli(*args, "--volume", small_vol, "--transfer-function", tf), "tf.json")
    elif case == "unknown_model":
        assert_bad_input(run_cli(*args, "--volume", small_vol, "--model", "dvr_nonsense"), "dvr_nonsense")
    elif case == "bad_xml":
        p = tmp_path / "bad.xml"
        p.write_text("<scene version='3.0.0'><sensor type=")
        assert_bad_input(run_cli("render", p, "-o", out), "bad.xml")
    elif case == "missing_xml":
        assert_bad_input(run_cli("render", tmp_path / "none.xml", "-o", out), "none.xml")
    elif case == "unknown_integrator":
        p = tmp_path / "ok.xml"
        p.write_text("<scene version='3.0.0'><sensor type='perspective'><film type='hdrfilm'>"
                     "<integer name='width' value='4'/><integer name='height' value='4'/></film>"
                     "</sensor></scene>")
        assert_bad_input(run_cli("render", p, "-o", out, "--integrator", "nope_int"), "nope_int")
    elif case == "bad_extension":
        assert_bad_input(run_cli("render", "--volume", small_vol, "-o", tmp_path / "x.tiff"), "x.tiff")
    assert not out.exists()
    assert not [f for f in tmp_path.iterdir() if f.name.startswith(".out")]


def test_compare_report_and_ladder(tmp_path):
    xml = tmp_path / "c.xml"
    xml.write_text("""<scene version="3.0.0">
  <integrator type="dvr_single_scatter"/>
  <sensor type="perspective">
    <transform name="to_world"><lookat origin="0,0,4" target="0,0,0" up="0,1,0"/></transform>
    <film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="8"/></film>
  </sensor>
  <emitter type="directional"><vector name="direction" value="0.3,-1,-0.4"/></emitter>
  <shape type="cube"><bsdf type="null"/>
    <medium type="dvr" name="interior"><float name="sigma_t" value="1"/><float name="albedo" value="0.8"/>
      <float name="emission" value="0"/></medium>
  </shape>
</scene>""")
    report, js = tmp_path / "r.png", tmp_path / "r.json"
    proc = run_cli("compare", xml, "--against", "dvr_multiple_mc", "-A", "max_depth=2", "--spp", 4,
                   "--against-spp", 512, "-o", report, "--json", js, "-q")
    assert proc.returncode == 0, proc.stderr
    m = json.loads(js.read_text())
    assert report.stat().st_size > 0 and 0 <= m["rmse"] < 0.05 and m["psnr_db"] > 15
    proc = run_cli("compare", xml, "--ladder", "--spp", 8, "-o", tmp_path / "l.png", "-q")
    assert proc.returncode == 0, proc.stderr
    shares = [float(l.split()[-1].rstrip("%")) for l in proc.stdout.splitlines() if l.endswith("%")]
    assert len(shares) == 5 and abs(sum(shares) - 100) < 1.0
