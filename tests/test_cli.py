"""The command line end to end: success paths and every bad input, in subprocesses (the first
tests) and in process through main(argv) (the cases of issue 16, which are many and fast).

Each bad input must exit with code 2, print one line naming the file/field/value,
show no traceback, and leave no output file behind.
"""
import json
import os
import pathlib
import re
import subprocess
import sys
import time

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
    xml = scene_file(tmp_path)   # volpath max_depth=1, a homogeneous sigma_t = 1 cube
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


# ---- issue 16: every case of the hostile-user run, in process (main(argv): one Python, fast)

SCENE_OK = """<scene version="3.0.0">
  <default name="res" value="8"/>
  <integrator type="volpath"><integer name="max_depth" value="1"/></integrator>
  <sensor type="perspective">
    <transform name="to_world"><lookat origin="0,0,4" target="0,0,0" up="0,1,0"/></transform>
    <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/></film>
    %s
  </sensor>
  <emitter type="constant"/>
  <shape type="cube"><bsdf type="null"/>%s</shape>
</scene>"""
HOMOGENEOUS = '<medium type="homogeneous" name="interior"><rgb name="sigma_t" value="1"/></medium>'


def main_cli(capsys, *args):
    """(exit code, stderr lines) of the CLI's main() in this process."""
    from optical_models.app.cli import main
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    return code, [line for line in err.splitlines() if line.strip()]


def refused(capsys, *args, fragments=()):
    code, lines = main_cli(capsys, *args)
    assert code == 2 and len(lines) == 1 and "Traceback" not in lines[0], (code, lines)
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def scene_file(tmp_path, name="s.xml", sampler="", medium=HOMOGENEOUS, body=None):
    path = tmp_path / name
    path.write_text(body if body is not None else SCENE_OK % (sampler, medium))
    return path


def test_full_disk_leaves_no_file(tmp_path, capsys, monkeypatch):
    """A 64 KB tmpfs filled up (root), else ENOSPC injected into the writer: exit 2, no file."""
    import errno
    import subprocess as sp
    xml = scene_file(tmp_path)
    full = tmp_path / "full"
    full.mkdir()
    mounted = os.geteuid() == 0 and sp.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(full)],
                                           capture_output=True).returncode == 0
    try:
        if mounted:
            with open(full / "fill", "wb", buffering=0) as f:   # every block
                try:
                    while True:
                        f.write(b"\0" * 1024)
                except OSError as e:
                    assert e.errno == errno.ENOSPC
        else:
            from optical_models.io import imageio

            def no_space(path, image):
                open(path, "wb").close()   # what OpenEXR left behind: an empty file
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            monkeypatch.setattr(imageio, "_write", no_space)
        for ext in (".exr", ".png"):
            refused(capsys, "render", xml, "-o", full / ("x" + ext), "--spp", 1, "-q",
                    fragments=("x" + ext, "disk full"))
        assert sorted(p.name for p in full.iterdir()) == (["fill"] if mounted else [])
    finally:
        if mounted:
            sp.run(["umount", str(full)], check=True)


def test_output_paths_refused_before_rendering(tmp_path, capsys):
    import subprocess as sp
    nosensor = scene_file(tmp_path, "nosensor.xml", body="<scene version='3.0.0'/>")   # fails only when loaded
    (tmp_path / "file").write_text("x")
    (tmp_path / "dir.exr").mkdir()
    refused(capsys, "render", nosensor, "-o", tmp_path / "file" / "x.exr", fragments=("is a file, not a folder",))
    refused(capsys, "render", nosensor, "-o", tmp_path / "dir.exr", fragments=("dir.exr", "is a directory"))
    refused(capsys, "render", nosensor, "-o", tmp_path / "no" / "x.exr", fragments=("does not exist",))
    refused(capsys, "compare", nosensor, "-o", tmp_path / "no" / "r.png", fragments=("r.png", "does not exist"))
    refused(capsys, "compare", nosensor, "--json", tmp_path / "no" / "r.json", fragments=("r.json", "does not exist"))
    ro = tmp_path / "ro"
    ro.mkdir()
    mounted = os.geteuid() == 0 and sp.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)],
                                           capture_output=True).returncode == 0
    if not mounted:
        if os.geteuid() == 0:
            pytest.skip("root without mount: a read-only folder cannot be made")
        ro.chmod(0o555)
    try:
        refused(capsys, "render", nosensor, "-o", ro / "x.exr", fragments=("is not writable",))
    finally:
        sp.run(["umount", str(ro)], check=True) if mounted else ro.chmod(0o755)


def test_written_images_get_the_umask_and_read_back(tmp_path, capsys):
    xml = scene_file(tmp_path)
    old = os.umask(0o022)
    try:
        code, lines = main_cli(capsys, "render", xml, "-o", tmp_path / "o.png", "--spp", 1, "-q")
    finally:
        os.umask(old)
    assert code == 0, lines
    assert (tmp_path / "o.png").stat().st_mode & 0o777 == 0o644   # mkstemp made 0600


def test_nonfinite_images_are_not_written(tmp_path):
    from optical_models.errors import InputError
    from optical_models.io.imageio import write_image
    image = np.ones((4, 4, 3), np.float32)
    image[2, 1, 0] = np.inf
    image[3, 3, 2] = np.nan
    with pytest.raises(InputError, match=r"x.exr: the image has 2 non-finite values .* pixel \(x 1, y 2\)"):
        write_image(tmp_path / "x.exr", image)
    assert not list(tmp_path.iterdir())


def test_argument_errors_are_one_line(tmp_path, capsys):
    xml = scene_file(tmp_path)
    out = tmp_path / "o.exr"
    for args, fragment in (((xml, "--spp", 0), "--spp: '0' is not a positive integer"),
                           ((xml, "--spp", "abc"), "--spp: 'abc'"),
                           (("--volume", "v.npy", "--width", 0), "--width: '0'"),
                           (("--volume", "v.npy", "--height", -3), "--height"),
                           ((xml, "--bogus"), "unrecognized arguments: --bogus")):
        refused(capsys, "render", *args, "-o", out, fragments=(fragment,))
    refused(capsys, "compare", xml, "--against-spp", 0, fragments=("--against-spp",))
    refused(capsys, "nonsense", fragments=("invalid choice",))
    for args, fragment in ((("--size", 0), "--size"), (("--time-budget", -5), "--time-budget"),
                           (("--coarse-to-fine", 0, 3), "--coarse-to-fine"), (("--lr", "nan"), "--lr")):
        refused(capsys, "fit", "--volume", "v.npy", "--render-targets", 2, "-o", tmp_path / "f", *args,
                fragments=(fragment,))
    assert not out.exists() and not (tmp_path / "f").exists()


def test_spp_that_would_take_hours_is_refused_with_an_estimate(tmp_path, capsys):
    xml = scene_file(tmp_path)
    line = refused(capsys, "render", xml, "-o", tmp_path / "o.exr", "--spp", "1e9", "-q",
                   fragments=("spp: 1000000000 samples per pixel would take about", "--max-render-hours"))
    assert re.search(r"about [\d.e+]+ h \([\d.e+-]+ s per sample measured\)", line), line
    refused(capsys, "render", xml, "-o", tmp_path / "o.exr", "-D", "res=100000",
            fragments=("100000x100000", "--max-pixels"))


def test_render_passes_are_short_and_fixed_by_the_sample_count(tmp_path, monkeypatch):
    """Python raises KeyboardInterrupt only between mi.render calls: the first pass (the compile) has
    1 spp, the second up to 4, the later ones at most ``pass_rays`` camera samples. The split ignores
    time, so a slow machine (a clock 1000x slower here) gives the same image for the same seed (it used
    to size its passes by time: the same seed gave different images above 8 spp)."""
    import mitsuba as mi
    from helpers import same_render
    from optical_models.app import render as render_mod
    scene = mi.load_file(str(scene_file(tmp_path)))
    calls, real = [], mi.render

    def recorded(*args, spp=None, **kwargs):
        calls.append(spp)
        return real(*args, spp=spp, **kwargs)
    monkeypatch.setattr(mi, "render", recorded)
    image, _ = render_mod.render(scene, spp=40, progress=False, pass_rays=64 * 8)
    assert calls == [1, 4, 8, 8, 8, 8, 3] and image.shape == (8, 8, 3), calls
    clock = time.perf_counter
    monkeypatch.setattr(render_mod.time, "perf_counter", lambda: 1000.0 * clock())
    slow, _ = render_mod.render(scene, spp=40, progress=False, pass_rays=64 * 8)
    assert calls[7:] == calls[:7] and same_render(slow, image)


def test_scene_errors_keep_their_cause(tmp_path, capsys):
    out = tmp_path / "o.exr"
    xml = scene_file(tmp_path)
    inc = scene_file(tmp_path, "inc.xml", body='<scene version="3.0.0"><include filename="nothere.xml"/></scene>')
    refused(capsys, "render", inc, "-o", out, fragments=("inc.xml", 'included file "nothere.xml" not found'))
    refused(capsys, "render", xml, "-o", out, "-D", "=5", fragments=("-D '=5'", "non-empty name"))
    refused(capsys, "render", xml, "-o", out, "-D", "unused=1", fragments=("s.xml", "$unused=1"))
    (tmp_path / "bad.vol").write_bytes(b"XYZ" + bytes(60))
    bad = scene_file(tmp_path, "badvol.xml", medium='<medium type="heterogeneous" name="interior"><volume '
                     'type="gridvolume" name="sigma_t"><string name="filename" value="bad.vol"/></volume></medium>')
    refused(capsys, "render", bad, "-o", out, fragments=("badvol.xml", "bad.vol: field 'header'"))
    nosensor = scene_file(tmp_path, "nosensor.xml", body="<scene version='3.0.0'/>")
    refused(capsys, "render", nosensor, "-o", out, fragments=("nosensor.xml", "no sensor"))
    zero = scene_file(tmp_path, "zero.xml", sampler='<sampler type="independent"><integer name="sample_count" '
                      'value="0"/></sampler>')
    refused(capsys, "render", zero, "-o", out, fragments=("zero.xml", "sample_count 0"))
    refused(capsys, "compare", xml, "-A", "max_depth", fragments=("-A 'max_depth'",))
    (tmp_path / "vdir").mkdir()
    refused(capsys, "render", "--volume", str(tmp_path / "vdir") + "/", "-o", out, fragments=("vdir",))
    fine = scene_file(tmp_path, "fine.xml", body=(SCENE_OK % ("", HOMOGENEOUS)).replace(
        '<integrator type="volpath"><integer name="max_depth" value="1"/></integrator>',
        '<integrator type="dvr_absorption"><float name="step_size" value="1e-12"/></integrator>'))
    refused(capsys, "render", fine, "-o", out, fragments=("fine.xml: ", "step_size': 1e-12", "max_steps"))   # at render time
    assert not out.exists()


def test_deep_xml_and_empty_film_refused_before_mitsuba_parses(tmp_path, capsys):
    """100000 nested elements crashed Mitsuba's parser (SIGSEGV); a film width of 0 was reported as a
    field of view out of [0, 180]."""
    deep = scene_file(tmp_path, "deep.xml", body="<scene version='3.0.0'>" + "<shape type='cube'>" * 100000
                      + "</shape>" * 100000 + "</scene>")
    refused(capsys, "render", deep, "-o", tmp_path / "o.exr", fragments=("deep.xml", "nested 101 deep"))
    zero = scene_file(tmp_path, "zero.xml", body=SCENE_OK.replace('name="width" value="$res"', 'name="width" value="0"')
                      % ("", HOMOGENEOUS))
    refused(capsys, "render", zero, "-o", tmp_path / "o.exr", fragments=("zero.xml", "film: field 'width': 0"))
    assert not (tmp_path / "o.exr").exists()


def test_mitsuba_media_with_bad_values(tmp_path, capsys):
    import mitsuba as mi
    out = tmp_path / "o.exr"
    for name, medium, fragment in (
            ("neg.xml", '<medium type="homogeneous" name="interior"><float name="sigma_t" value="-1"/></medium>',
             "'sigma_t'"),
            ("scale.xml", '<medium type="homogeneous" name="interior"><float name="scale" value="-2"/></medium>',
             "'scale'")):
        refused(capsys, "render", scene_file(tmp_path, name, medium=medium), "-o", out,
                fragments=(name, "HomogeneousMedium", fragment, "must be finite and >= 0"))
    grid = np.ones((2, 2, 2, 1), np.float32)
    grid[1, 0, 1, 0] = np.nan
    mi.VolumeGrid(grid).write(str(tmp_path / "nan.vol"))
    nan = scene_file(tmp_path, "nan.xml", medium='<medium type="heterogeneous" name="interior"><volume '
                     'type="gridvolume" name="sigma_t"><string name="filename" value="nan.vol"/></volume></medium>')
    refused(capsys, "render", nan, "-o", out, fragments=("nan.xml", "HeterogeneousMedium", "[1, 0, 1, 0]", "nan"))
    rgb = scene_file(tmp_path, "rgb.xml", medium='<medium type="homogeneous" name="interior"><rgb name="albedo" '
                     'value="0.5, 2, 0.5"/></medium>')   # Mitsuba: "Invalid RGB reflectance value", no field
    refused(capsys, "render", rgb, "-o", out, fragments=("rgb.xml", "field 'albedo': 0.5, 2, 0.5 must be in [0, 1]"))
    assert not out.exists()


def test_options_that_do_not_apply_are_refused(tmp_path, capsys, small_vol):
    xml = scene_file(tmp_path)
    out = tmp_path / "o.exr"
    for args, fragment in (((xml, "--width", 8), "--width: does not apply to a scene XML"),
                           ((xml, "--transfer-function", "t.json"), "--transfer-function: does not apply"),
                           ((xml, "--model", "dvr_absorption", "--integrator", "volpath"), "name the same thing"),
                           (("--volume", small_vol, "-D", "a=1"), "-D a=1: sets a $parameter of a scene XML")):
        refused(capsys, "render", *args, "-o", out, fragments=(fragment,))
    refused(capsys, "compare", xml, "--ladder", "-A", "max_depth=2", fragments=("--against-param: does not apply",))
    refused(capsys, "compare", xml, "--ladder", "--json", tmp_path / "m.json", fragments=("--json: does not apply",))
    for channels in (2, 5):
        np.save(tmp_path / ("c%d.npy" % channels), np.ones((4, 4, 4, channels), np.float32))
        tf = tmp_path / "tf.json"
        tf.write_text(json.dumps({"field_range": [0, 1], "points": [{"x": 0, "tau": 1}]}))
        refused(capsys, "render", "--volume", tmp_path / ("c%d.npy" % channels), "--transfer-function", tf,
                "-o", out, fragments=("c%d.npy" % channels, "%d channels" % channels, "one-channel"))
    assert not out.exists()


def test_debug_after_the_subcommand_shows_the_traceback(tmp_path, capsys):
    code, lines = main_cli(capsys, "render", tmp_path / "none.xml", "-o", tmp_path / "o.exr", "--debug")
    assert code == 2 and lines[0].startswith("Traceback") and "none.xml: scene file not found" in lines[-1]


def test_internal_faults_exit_1_naming_the_first_cause(capsys, monkeypatch):
    from optical_models.app import cli

    def fault(args):
        try:
            1 / 0
        except ZeroDivisionError as e:
            raise RuntimeError("drjit.custom(): error while performing a custom operation (see above)") from e
    monkeypatch.setattr(cli, "cmd_models", fault)
    code, lines = main_cli(capsys, "models")
    assert code == 1 and len(lines) == 1 and "internal error: ZeroDivisionError: division by zero" in lines[0]

    def interrupted(args):   # SIGINT during a Dr.Jit callback (a fit's or dvr_multiple_mc's trace): exit 130
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise RuntimeError("drjit.custom(): error while performing a custom operation (see above)") from e
    monkeypatch.setattr(cli, "cmd_models", interrupted)
    assert main_cli(capsys, "models") == (130, ["optical-models: interrupted"])


def test_read_image_refuses_fifos_huge_headers_and_nonfinite_pixels(tmp_path):
    import OpenEXR
    from optical_models.errors import InputError
    from optical_models.io.imageio import read_image
    image = np.ones((4, 5, 3), np.float32)
    image[1, 2, 0] = np.nan
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": image}).write(str(tmp_path / "nan.exr"))
    with pytest.raises(InputError, match=r"nan.exr: the image has 1 non-finite values .* \(x 2, y 1\); not used"):
        read_image(tmp_path / "nan.exr")
    with pytest.raises(InputError, match=r"nan.exr: header 'dataWindow': 5x4 pixels, over the budget of 19"):
        read_image(tmp_path / "nan.exr", max_pixels=19)
    os.mkfifo(tmp_path / "fifo.png")
    with pytest.raises(InputError, match="fifo.png: image file is not a regular file"):
        read_image(tmp_path / "fifo.png")


def test_scene_naming_a_fifo_or_a_device_is_refused_before_mitsuba_opens_it(tmp_path, capsys):
    os.mkfifo(tmp_path / "fifo.vol")
    for target, name in ((tmp_path / "fifo.vol", "fifo.vol"), ("/dev/zero", "/dev/zero")):
        xml = scene_file(tmp_path, "named.xml", medium='<medium type="heterogeneous" name="interior"><volume '
                         'type="gridvolume" name="sigma_t"><string name="filename" value="%s"/></volume></medium>'
                         % target)
        refused(capsys, "render", xml, "-o", tmp_path / "o.exr", fragments=("named.xml", name, "not a regular file"))
    refused(capsys, "render", tmp_path / "fifo.vol", "-o", tmp_path / "o.exr",
            fragments=("fifo.vol: scene file is not a regular file",))
