"""The cases of ``benchmarks.hostile``: the issue's list, bullet by bullet (``issue_cases``, ids
``i_*``), and the classes it says already work (``benchmarks.hostile_more``).

A case is a command (the CLI, or a Python snippet whose InputError is printed in one line with
exit 2, as the CLI does) run in a fresh folder that ``setup`` fills with small inputs: 8^3-32^3
volumes, 16x16 films, 1 spp. ``frag`` are the strings its one-line refusal must contain (the
file, field or value it has to name).
"""
import dataclasses
import errno
import json
import os
import pathlib
import struct
import subprocess
import typing

import numpy as np

from benchmarks.hostile_inputs import (RAW8, directory, fifo, field, image, npy_bytes, nrrd_text, symlink_to, tf_text, write_files)

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLI = [str(ROOT / ".venv" / "bin" / "optical-models")]
PY = str(ROOT / ".venv" / "bin" / "python")
QUIET = ["--spp", "1", "-q"]
VOL = ["--width", "16", "--height", "16", "--spp", "1", "-q"]
PRELUDE = """import sys, numpy as np
import optical_models as om
from optical_models.errors import InputError
om.use()
try:
%s
except InputError as e:
    print("error: %%s" %% e, file=sys.stderr)
    sys.exit(2)
"""


@dataclasses.dataclass
class Case:
    id: str
    group: str
    what: str
    argv: list = None
    setup: typing.Callable = None      # setup(folder) -> argv or None; writes the inputs
    teardown: typing.Callable = None
    expect: str = "bad"                # bad | ok | either | sigint
    frag: tuple = ()
    outputs: tuple = ()
    timeout: float = None
    sigint_after: float = None
    serial: bool = False
    partial_ok: bool = False           # a failed command may leave complete, valid files (one per output)
    warn: str = None
    issue: bool = False


def param(name, value):
    if isinstance(value, bool):
        return '<boolean name="%s" value="%s"/>' % (name, str(value).lower())
    if isinstance(value, int):
        return '<integer name="%s" value="%d"/>' % (name, value)
    if isinstance(value, float):
        return '<float name="%s" value="%r"/>' % (name, value)
    return '<string name="%s" value="%s"/>' % (name, value)


def params(d):
    return "".join(param(k, v) for k, v in (d or {}).items())


DVR_CONST = {"sigma_t": 1.0, "albedo": 0.8, "emission": 0.5}
GRID = '<volume type="gridvolume" name="%s"><string name="filename" value="%s"/></volume>'


def scene_xml(integrator="dvr_single_scatter", iparams=None, medium=None, medium_body=None, width=16,
              height=16, spp=1, sensor=True, extra="", media_type="dvr"):
    """A cube of ``media_type`` medium before a directional light, seen by a 16x16 perspective sensor."""
    body = medium_body if medium_body is not None else params(DVR_CONST if medium is None else medium)
    sensor_xml = ("""<sensor type="perspective">
    <transform name="to_world"><lookat origin="0,0,4" target="0,0,0" up="0,1,0"/></transform>
    <film type="hdrfilm"><integer name="width" value="%s"/><integer name="height" value="%s"/></film>
    <sampler type="independent"><integer name="sample_count" value="%s"/></sampler>
  </sensor>""" % (width, height, spp)) if sensor else ""
    return """<scene version="3.0.0">
  <integrator type="%s">%s</integrator>
  %s
  <emitter type="directional"><vector name="direction" value="0.3,-1,-0.4"/></emitter>
  %s
  <shape type="cube"><bsdf type="null"/><medium type="%s" name="interior">%s</medium></shape>
</scene>""" % (integrator, params(iparams), sensor_xml, extra, media_type, body)


BASE = {"v.npy": npy_bytes(field()), "scene.xml": scene_xml()}


def cli_case(id, group, what, args, files=None, base=True, **kw):
    """A case running ``optical-models ARGS`` in a folder holding BASE (v.npy, scene.xml) and ``files``."""
    def setup(folder):
        write_files(folder, dict(BASE, **(files or {})) if base else files)
        return CLI + [str(a) for a in args]
    return Case(id, group, what, setup=setup, **kw)


def py_case(id, group, what, code, files=None, **kw):
    """A case running a Python snippet (InputError -> one line, exit 2) in a folder holding BASE and ``files``."""
    def setup(folder):
        write_files(folder, dict(BASE, **(files or {})))
        body = "\n".join("    " + line for line in code.strip().splitlines())
        return [PY, "-c", PRELUDE % body]
    return Case(id, group, what, setup=setup, **kw)


def xml_case(id, group, what, xml, extra_args=(), files=None, **kw):
    return cli_case(id, group, what, ["render", "s.xml", "-o", "o.exr", "-q", *extra_args],
                    dict(files or {}, **{"s.xml": xml}), **kw)


# ---------------------------------------------------------------- a full disk (a 64 KB tmpfs)

def mount_tmpfs(path, size="64k", free_pages=0, ro=False):
    """Mount a tmpfs at ``path`` and fill it (leaving ``free_pages`` 4 KiB pages); False if not allowed."""
    path.mkdir(exist_ok=True)
    opts = ("ro," if ro else "") + "size=" + size
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)],
                                           capture_output=True).returncode:
        return False
    if ro:
        return True
    with open(path / "fill", "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError as e:
            assert e.errno == errno.ENOSPC
    if free_pages:
        os.truncate(path / "fill", max(0, os.path.getsize(path / "fill") - 4096 * free_pages))
    return True


def umount(folder, name):
    subprocess.run(["umount", str(folder / name)], capture_output=True)


def disk_case(id, what, args, files=None, free_pages=0, mount="full", **kw):
    """A case whose ``mount`` folder is a full 64 KB tmpfs (ENOSPC injected where mount is refused)."""
    inner = cli_case(id, "disk", what, args, files)

    def setup(folder):
        argv = inner.setup(folder)
        if mount_tmpfs(folder / mount, free_pages=free_pages):
            return argv
        hook = ("import errno, os\n"   # ENOSPC from fsync, as a full disk reports it late
                "def full(fd):\n"
                "    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))\n"
                "os.fsync = full\n")
        return [PY, "-c", hook + "import sys; from optical_models.app.cli import main; sys.exit(main(%r))"
                % argv[1:]]
    return Case(id, "disk", what, setup=setup, teardown=lambda folder: umount(folder, mount), **kw)


# ---------------------------------------------------------------- the issue's list, bullet by bullet

def _ss(iparams, **kw):
    return scene_xml("dvr_single_scatter", iparams, **kw)


def _tf_points(n):
    xs = np.linspace(0.0, 1.0, n)
    return json.dumps({"field_range": [0, 1], "unit": "extinction",
                       "points": [{"x": float(x), "tau": 1.0, "albedo": 0.5, "emission": 0.5} for x in xs]})


def _fit_render(out="out"):
    return ["fit", "--volume", "v.npy", "--render-targets", "1", "--size", "16", "--spp", "1", "-q", "-o", out]


def _fit(*extra):
    return ["fit", "--volume", "v.npy", "--targets", "t.exr", "--steps", "2", "--spp", "1", "-q", "-o", "out",
            *extra]


SIGINT_SCENE = ["render", "--volume", str(ROOT / "optical_models" / "data" / "bucky_32x32x32_uint8.nhdr"),
                "--width", "64", "--height", "64", "-q", "-o", "o.exr", "--spp", "100000", "--max-render-hours", "1000"]


def issue_cases():
    I = dict(issue=True)
    nhdr_raw = {"v.raw": RAW8}
    big_npy = (b"\x93NUMPY\x01\x00" + (lambda h: struct.pack("<H", len(h)) + h)(
        ("{'descr': '<f4', 'fortran_order': False, 'shape': (2000, 2000, 2000), }".ljust(117) + "\n").encode()))
    cases = [
        # Wrong file, exit 0
        disk_case("i_disk_full_render_exr", "render scene.xml -o full/x.exr on a full 64 KB tmpfs",
                  ["render", "scene.xml", "-o", "full/x.exr", *QUIET], frag=("x.exr",), **I),
        disk_case("i_disk_full_fit_target", "fit --render-targets into a full tmpfs (target_00.exr)",
                  _fit_render("full"), frag=("target_00.exr",), **I),
        disk_case("i_disk_full_fit_held_out", "fit --render-targets: target_00.exr fits, held_out.exr does not",
                  _fit_render("full"), free_pages=1, frag=("held_out.exr",), partial_ok=True, **I),
        # Hangs
        xml_case("i_step_size_1e-12", "hang", "step_size=1e-12", _ss({"step_size": 1e-12}),
                 frag=("s.xml", "step_size", "1e-12"), **I),
        cli_case("i_nhdr_line_skip_1e8", "hang", "NHDR line skip: 100000000",
                 ["render", "--volume", "v.nhdr", "-o", "o.png", *VOL],
                 dict(nhdr_raw, **{"v.nhdr": nrrd_text("line skip: 100000000\n")}), frag=("v.nhdr", "line skip"), **I),
        cli_case("i_tf_1.2M_points", "hang", "a 78 MB transfer function (1.2 M points)",
                 ["render", "--volume", "v.npy", "--transfer-function", "tf.json", "-o", "o.png", *VOL],
                 {"tf.json": _tf_points(1_200_000)}, frag=("tf.json", "points"), **I),
        cli_case("i_tf_100k_points", "hang", "a transfer function of 100 k points",
                 ["render", "--volume", "v.npy", "--transfer-function", "tf.json", "-o", "o.png", *VOL],
                 {"tf.json": _tf_points(100_000)}, frag=("tf.json", "points"), **I),
        cli_case("i_fifo_raw", "hang", "a FIFO named *.raw",
                 ["render", "--volume", "v_8x8x8_uint8.raw", "-o", "o.png", *VOL], {"v_8x8x8_uint8.raw": fifo},
                 frag=("v_8x8x8_uint8.raw",), **I),
        cli_case("i_spp_1e9_quiet", "hang", "--spp 1000000000 -q",
                 ["render", "--volume", "v.npy", "-o", "o.png", "--width", "16", "--height", "16", "--spp",
                  "1000000000", "-q"], frag=("spp", "1000000000"), **I),
        # Memory
        cli_case("i_nhdr_data_file_dev_zero", "memory", "NHDR data file: /dev/zero",
                 ["render", "--volume", "v.nhdr", "-o", "o.png", *VOL], {"v.nhdr": nrrd_text(datafile="/dev/zero")},
                 frag=("v.nhdr", "data file"), **I),
        cli_case("i_raw_symlink_dev_zero", "memory", ".raw symlink to /dev/zero",
                 ["render", "--volume", "z_8x8x8_uint8.raw", "-o", "o.png", *VOL],
                 {"z_8x8x8_uint8.raw": symlink_to("/dev/zero")}, frag=("z_8x8x8_uint8.raw",), **I),
        cli_case("i_npy_header_2000cubed", "memory", ".npy header claiming 2000^3",
                 ["render", "--volume", "big.npy", "-o", "o.png", *VOL], {"big.npy": big_npy},
                 frag=("big.npy", "shape"), **I),
        # NaN, Inf or negative images
        xml_case("i_step_size_nan", "nan", "step_size=nan", _ss({"step_size": float("nan")}),
                 frag=("s.xml", "step_size", "nan"), **I),
        xml_case("i_scale_nan", "nan", "medium scale=nan", _ss(None, medium=dict(DVR_CONST, scale=float("nan"))),
                 frag=("s.xml", "scale", "nan"), **I),
        xml_case("i_scale_1e38", "nan", "medium scale=1e38 (overflow)", _ss(None, medium=dict(DVR_CONST, scale=1e38)),
                 frag=("s.xml", "scale"), **I),
        xml_case("i_scale_-2", "nan", "medium scale=-2 (negative radiance)",
                 _ss(None, medium=dict(DVR_CONST, scale=-2.0)), frag=("s.xml", "scale", "-2"), **I),
        cli_case("i_tf_tau_emission_3e38", "nan", "a TF with tau = emission = 3e38",
                 ["render", "--volume", "v.npy", "--transfer-function", "tf.json", "-o", "o.exr", *VOL],
                 {"tf.json": tf_text(p0_tau=3e38, p0_emission=3e38)}, frag=("tf.json", "tau"), **I),
        # Exit 1 for bad input
        cli_case("i_nhdr_symlink_loop", "exit1", "a symlink-loop .nhdr",
                 ["render", "--volume", "loop.nhdr", "-o", "o.png", *VOL], {"loop.nhdr": symlink_to("loop.nhdr")},
                 frag=("loop.nhdr",), **I),
        cli_case("i_nhdr_directory", "exit1", "a directory named .nhdr",
                 ["render", "--volume", "d.nhdr", "-o", "o.png", *VOL], {"d.nhdr": directory}, frag=("d.nhdr",), **I),
        cli_case("i_tf_400_digit_int", "exit1", "TF JSON with a 400-digit integer",
                 ["render", "--volume", "v.npy", "--transfer-function", "tf.json", "-o", "o.png", *VOL],
                 {"tf.json": tf_text().replace('"tau": 0.5', '"tau": ' + "9" * 400)}, frag=("tf.json", "tau"), **I),
        cli_case("i_tf_deeply_nested", "exit1", "deeply nested TF JSON",
                 ["render", "--volume", "v.npy", "--transfer-function", "tf.json", "-o", "o.png", *VOL],
                 {"tf.json": "[" * 100000 + "]" * 100000}, frag=("tf.json",), **I),
        cli_case("i_tf_non_utf8", "exit1", "non-UTF-8 TF JSON",
                 ["render", "--volume", "v.npy", "--transfer-function", "tf.json", "-o", "o.png", *VOL],
                 {"tf.json": b'{"name": "\xff\xfe", ' + tf_text().encode()[1:]}, frag=("tf.json",), **I),
        xml_case("i_scene_no_sensor", "exit1", "a scene with no sensor", _ss(None, sensor=False),
                 frag=("s.xml", "sensor"), **I),
    ]
    for name in ("zonal", "discrete_ordinates", "pn"):
        cases.append(xml_case("i_%s_resolution_10000" % name, "exit1", "dvr_%s resolution=10000" % name,
                              scene_xml("dvr_" + name, {"resolution": 10000}), frag=("resolution", "10000"), **I))
    cases += [
        xml_case("i_cache_resolution_100000", "exit1", "cache_resolution=100000",
                 _ss({"shadow_mode": "cache", "cache_resolution": 100000}), frag=("cache_resolution", "100000"), **I),
        xml_case("i_film_width_0", "exit1", "film width 0", _ss(None, width=0), frag=("s.xml", "width"), **I),
        cli_case("i_cli_width_0", "exit1", "--width 0", ["render", "--volume", "v.npy", "-o", "o.png", "--width", "0",
                                                         "--height", "16", *QUIET], frag=("--width", "0"), **I),
        cli_case("i_cli_height_0", "exit1", "--height 0", ["render", "--volume", "v.npy", "-o", "o.png", "--width",
                                                           "16", "--height", "0", *QUIET], frag=("--height", "0"), **I),
        cli_case("i_fit_size_0", "exit1", "fit --size 0", _fit_render()[:6] + ["0", "-o", "out"],
                 frag=("--size", "0"), **I),
        Case("i_out_read_only_folder", "exit1", "-o into a read-only folder", issue=True,
             setup=lambda d: (write_files(d, BASE), mount_tmpfs(d / "ro", ro=True) or os.chmod(d / "ro", 0o555),
                              CLI + ["render", "scene.xml", "-o", "ro/x.exr", *QUIET])[-1],
             teardown=lambda d: umount(d, "ro"), frag=("x.exr", "not writable")),
        cli_case("i_out_parent_is_file", "exit1", "-o under a parent that is a file",
                 ["render", "scene.xml", "-o", "file/x.exr", *QUIET], {"file": "x"}, frag=("x.exr", "file"), **I),
        cli_case("i_out_is_directory", "exit1", "-o naming a directory", ["render", "scene.xml", "-o", "dir.exr",
                                                                          *QUIET], {"dir.exr": directory},
                 frag=("dir.exr", "directory"), **I),
        cli_case("i_compare_o_missing_folder", "exit1", "compare -o into a missing folder",
                 ["compare", "scene.xml", "--against", "dvr_single_scatter", "-o", "no/r.png", *QUIET],
                 frag=("r.png", "does not exist"), **I),
        cli_case("i_compare_json_missing_folder", "exit1", "compare --json into a missing folder",
                 ["compare", "scene.xml", "--against", "dvr_single_scatter", "--json", "no/r.json", *QUIET],
                 frag=("r.json", "does not exist"), **I),
        # Exit 2, but the message loses its cause
        xml_case("i_max_depth_-5", "cause", "max_depth=-5", _ss({"max_depth": -5}), frag=("max_depth", "-5"), **I),
        xml_case("i_rr_depth_-3", "cause", "rr_depth=-3", _ss({"rr_depth": -3}), frag=("rr_depth", "-3"), **I),
        xml_case("i_step_size_abc", "cause", 'step_size="abc"', _ss({"step_size": "abc"}),
                 frag=("step_size", "abc"), **I),
        xml_case("i_sigma_t_abc", "cause", 'sigma_t="abc"', _ss(None, medium=dict(DVR_CONST, sigma_t="abc")),
                 frag=("sigma_t", "abc"), **I),
        xml_case("i_auto_tolerance_-1", "cause", "dvr_auto tolerance -1", scene_xml("dvr_auto", {"tolerance": -1.0}),
                 frag=("tolerance", "-1"), **I),
        xml_case("i_auto_tolerance_nan", "cause", "dvr_auto tolerance NaN",
                 scene_xml("dvr_auto", {"tolerance": float("nan")}), frag=("tolerance", "nan"), **I),
        xml_case("i_missing_include", "cause", "a missing <include>",
                 _ss(None, extra='<include filename="nope.xml"/>'), frag=("nope.xml",), **I),
        cli_case("i_define_empty_name", "cause", "-D =5", ["render", "scene.xml", "-o", "o.exr", "-D", "=5", *QUIET],
                 frag=("-D", "=5"), **I),
        cli_case("i_define_unused", "cause", "-D unused=1", ["render", "scene.xml", "-o", "o.exr", "-D", "unused=1",
                                                             *QUIET], frag=("unused",), **I),
    ]
    for c in (2, 5):
        cases.append(cli_case("i_npy_%d_channel_tf" % c, "cause", "a %d-channel .npy with a TF" % c,
                              ["render", "--volume", "v%d.npy" % c, "--transfer-function", "tf.json", "-o", "o.png",
                               *VOL], {"v%d.npy" % c: npy_bytes(np.ones((8, 8, 8, c), np.float32) * 0.5),
                                       "tf.json": tf_text()}, frag=("v%d.npy" % c,), **I))
    cases += [
        xml_case("i_sample_count_0", "cause", "sample_count=0", _ss(None, spp=0), frag=("sample_count", "0"), **I),
        cli_case("i_compare_A_no_value", "cause", "compare -A max_depth (no =)",
                 ["compare", "scene.xml", "-A", "max_depth", *QUIET], frag=("-A", "max_depth"), **I),
        cli_case("i_volume_dir_slash", "cause", "--volume dir/", ["render", "--volume", "vdir/", "-o", "o.png", *VOL],
                 {"vdir": directory}, frag=("vdir",), **I),
        xml_case("i_vol_bad_magic_xml", "cause", "a bad-magic .vol in XML",
                 _ss(None, medium_body=GRID % ("sigma_t", "bad.vol")), files={"bad.vol": b"XYZ" + bytes(60)},
                 frag=("bad.vol",), **I),
        cli_case("i_spp_1e9_string", "cause", "--spp 1e9 (8 usage lines)",
                 ["render", "scene.xml", "-o", "o.exr", "--spp", "1e9", "-q"], frag=("spp",), **I),
        # Accepted silently
        cli_case("i_spp_0", "silent", "--spp 0", ["render", "scene.xml", "-o", "o.exr", "--spp", "0", "-q"],
                 frag=("--spp", "0"), **I),
        cli_case("i_compare_against_spp_0", "silent", "compare --against-spp 0",
                 ["compare", "scene.xml", "--against-spp", "0", *QUIET], frag=("--against-spp", "0"), **I),
        cli_case("i_model_and_integrator", "silent", "--model together with --integrator",
                 ["render", "--volume", "v.npy", "--model", "dvr_emission", "--integrator", "dvr_absorption",
                  "-o", "o.png", *VOL], frag=("--model", "--integrator"), **I),
        xml_case("i_step_size_0", "silent", "step_size=0", _ss({"step_size": 0.0}), frag=("step_size", "0"), **I),
        xml_case("i_step_size_inf", "silent", "step_size=inf", _ss({"step_size": float("inf")}),
                 frag=("step_size", "inf"), **I),
        xml_case("i_rr_threshold_-1", "silent", "rr_threshold -1", _ss({"rr_threshold": -1.0}),
                 frag=("rr_threshold", "-1"), **I),
        xml_case("i_rr_threshold_nan", "silent", "rr_threshold NaN", _ss({"rr_threshold": float("nan")}),
                 frag=("rr_threshold", "nan"), **I),
        xml_case("i_cache_resolution_-4", "silent", "cache_resolution=-4",
                 _ss({"shadow_mode": "cache", "cache_resolution": -4}), frag=("cache_resolution", "-4"), **I),
        xml_case("i_probe_size_0", "silent", "dvr_auto probe_size=0", scene_xml("dvr_auto", {"probe_size": 0}),
                 frag=("probe_size", "0"), **I),
        cli_case("i_tf_tau_true", "silent", '"tau": true',
                 ["render", "--volume", "v.npy", "--transfer-function", "tf.json", "-o", "o.png", *VOL],
                 {"tf.json": tf_text(p0_tau=True)}, frag=("tf.json", "tau"), **I),
        cli_case("i_nrrd_byte_skip_-5", "silent", "NRRD byte skip: -5 (raw encoding)",
                 ["render", "--volume", "v.nhdr", "-o", "o.png", *VOL],
                 dict(nhdr_raw, **{"v.nhdr": nrrd_text("byte skip: -5\n")}), frag=("v.nhdr", "byte skip", "-5"), **I),
        cli_case("i_fit_time_budget_-5", "silent", "fit --time-budget -5", _fit("--time-budget", "-5"),
                 {"t.exr": image}, frag=("--time-budget", "-5"), **I),
        cli_case("i_fit_coarse_to_fine_0_-3", "silent", "fit --coarse-to-fine 0 -3",
                 _fit("--coarse-to-fine", "0", "-3"), {"t.exr": image}, frag=("--coarse-to-fine",), **I),
        cli_case("i_fit_lr_nan", "silent", "fit --lr nan", _fit("--lr", "nan"), {"t.exr": image},
                 frag=("--lr", "nan"), **I),
        cli_case("i_fit_creates_out_folder", "silent", "fit creates --out before validating (missing target)",
                 ["fit", "--volume", "v.npy", "--targets", "nope.exr", "-q", "-o", "newout"], frag=("nope.exr",), **I),
        cli_case("i_output_mode_0600", "silent", "output images get the umask (were 0600)",
                 ["render", "scene.xml", "-o", "o.png", *QUIET], expect="ok", outputs=("o.png",), **I),
        # Python API
        py_case("i_api_load_volume_bytes", "api", 'load_volume(b"v.npy")', 'om.load_volume(b"v.npy")',
                expect="either", frag=("v.npy",), **I),
        py_case("i_api_tf_string_points", "api", "TransferFunction with string points",
                'om.TransferFunction(["a", "b"], [1.0, 2.0])', frag=("x", "'a'"), **I),
        py_case("i_api_tf_tau_abc", "api", "TransferFunction(tau='abc')", 'om.TransferFunction([0, 1], "abc")',
                frag=("tau", "abc"), **I),
        py_case("i_api_from_opacity_x", "api", "from_opacity(..., 'x')",
                'om.TransferFunction.from_opacity([0, 1], [0.1, 0.2], "x")', frag=("opacity_distance", "'x'"), **I),
        py_case("i_api_eval_numpy_abc", "api", "eval_numpy('abc')",
                'om.TransferFunction([0, 1], [1.0, 2.0]).eval_numpy("abc")', frag=("abc",), **I),
        py_case("i_api_from_json_binary", "api", "from_json on a binary file", 'om.TransferFunction.from_json("b.json")',
                {"b.json": bytes(range(256)) * 4}, frag=("b.json",), **I),
        py_case("i_api_tf_2d_x", "api", "a 2-D x", 'om.TransferFunction([[0, 1], [2, 3]], 1.0)', frag=("'x'", "shape"),
                **I),
        py_case("i_api_tf_x_none", "api", "x=None", 'om.TransferFunction(None, 1.0)', frag=("'x'", "None"), **I),
        py_case("i_api_sizes_float", "api", "sizes=(32.5, 32, 32)",
                'om.load_volume("v.raw", sizes=(32.5, 32, 32), dtype="uint8")', {"v.raw": bytes(32 ** 3)},
                frag=("sizes", "32.5"), **I),
        py_case("i_api_preset_relative", "api", "TransferFunction.preset('../presets/bucky')",
                'om.TransferFunction.preset("../presets/bucky")', frag=("../presets/bucky",), **I),
        cli_case("i_sigint_single_scatter", "sigint", "dvr_single_scatter reacts to SIGINT (was 10 s)",
                 SIGINT_SCENE + ["--model", "dvr_single_scatter"], expect="sigint",
                 sigint_after=12.0, serial=True, **I),
    ]
    return cases


def build_cases():
    from benchmarks.hostile_more import more_cases
    return issue_cases() + more_cases()
