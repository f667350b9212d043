"""Property-based fuzzing (hypothesis) of every input surface: volume and image files,
transfer-function JSON, the dvr medium's parameters and the command line.

The one property everywhere: an input is either accepted and gives valid values (finite data,
a validated transfer function, finite optical properties, exit 0 with a file that reads back)
or refused with an ``InputError`` of one line naming the file (exit 2 with one stderr line on
the CLI), nothing written; never another exception, a hang or a large allocation.

Examples are derandomized (a fixed seed: the same inputs on every run) and bounded:
OPTICAL_MODELS_FUZZ_EXAMPLES per property (default 25, ~15 s; ``make fuzz`` runs 1000).
"""
import gzip
import json
import os
import re
import time

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings, strategies as st

import optical_models as om
from optical_models.errors import InputError
from optical_models.physics.transfer import TransferFunction as TF

EXAMPLES = int(os.environ.get("OPTICAL_MODELS_FUZZ_EXAMPLES", "25"))
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])
SECONDS = 2.0   # no single load may take longer (the hostile cases of issue 16 took 8-150 s)


def refused_in_one_line(error, name):
    event("refused")
    msg = str(error)
    assert "\n" not in msg and msg.strip(), msg
    assert name in msg, (name, msg)


# ---------------------------------------------------------------- volume files

def _valid_file(tmp, kind, data):
    """A valid volume file of ``kind`` holding ``data`` [z, y, x] uint8."""
    z, y, x = data.shape
    if kind == "vol":
        path = tmp / "v.vol"
        om.save_volume(path, om.Volume(data.astype(np.float32)))
    elif kind == "npy":
        path = tmp / "v.npy"
        np.save(path, data)
    elif kind in ("raw", "raw.gz"):
        path = tmp / ("v_%dx%dx%d_uint8.%s" % (x, y, z, kind))
        blob = data.tobytes()
        path.write_bytes(gzip.compress(blob) if kind == "raw.gz" else blob)
    else:
        encoding = kind.split("-")[1]
        path = tmp / "v.nrrd"
        head = "NRRD0004\ntype: uint8\ndimension: 3\nsizes: %d %d %d\nencoding: %s\n\n" % (x, y, z, encoding)
        body = {"raw": data.tobytes(), "gzip": gzip.compress(data.tobytes()),
                "ascii": " ".join(map(str, data.ravel())).encode()}[encoding]
        path.write_bytes(head.encode() + body)
    return path


def _mutate(blob, edits):
    blob = bytearray(blob)
    for kind, pos, value in edits:
        if not blob:
            break
        i = pos % len(blob)
        if kind == "flip":
            blob[i] = value
        elif kind == "cut":
            del blob[i:]
        else:
            blob[i:i] = bytes([value]) * (1 + value % 7)
    return bytes(blob)


EDITS = st.lists(st.tuples(st.sampled_from(["flip", "cut", "insert"]), st.integers(0, 10 ** 6), st.integers(0, 255)),
                 max_size=4)


@FUZZ
@given(kind=st.sampled_from(["vol", "npy", "raw", "raw.gz", "nrrd-raw", "nrrd-gzip", "nrrd-ascii"]),
       shape=st.tuples(st.integers(1, 4), st.integers(1, 4), st.integers(1, 4)), edits=EDITS)
def test_mutated_volume_files(tmp_path_factory, kind, shape, edits):
    tmp = tmp_path_factory.mktemp("vol")
    data = np.arange(np.prod(shape), dtype=np.uint8).reshape(shape)
    path = _valid_file(tmp, kind, data)
    path.write_bytes(_mutate(path.read_bytes(), edits))
    t0 = time.perf_counter()
    try:
        vol = om.load_volume(path)
    except InputError as e:
        refused_in_one_line(e, path.name)
    else:
        event("accepted")
        assert vol.data.dtype == np.float32 and np.isfinite(vol.data).all()
        assert vol.data.shape[:3] == tuple(vol.sizes[::-1])
        if not edits:
            np.testing.assert_array_equal(vol.data, data)
    assert time.perf_counter() - t0 < SECONDS


def mostly(good):
    """``good`` three times in four, else an arbitrary argument."""
    return st.integers(0, 3).flatmap(lambda i: good if i else ARG)


ARG = st.none() | st.integers(-3, 10 ** 12) | st.floats() | st.text(max_size=3) | st.booleans() | \
    st.lists(st.integers(-2, 6) | st.floats(-1, 6), max_size=4) | st.tuples(st.integers(1, 4), st.integers(1, 4))


@FUZZ
@given(sizes=mostly(st.sampled_from([(4, 4, 2), (2, 2, 2), (4, 2, 2)])),
       dtype=mostly(st.sampled_from(["uint8", "float32", "uint16"])), spacing=mostly(st.none()),
       endian=mostly(st.sampled_from(["little", "big"])))
def test_raw_loader_arguments(tmp_path_factory, sizes, dtype, spacing, endian):
    path = tmp_path_factory.mktemp("raw") / "r.raw"
    path.write_bytes(bytes(range(32)))   # 4x4x2 uint8, or 4x2x1 float32 ...
    try:
        vol = om.load_volume(path, sizes=sizes, dtype=dtype, spacing=spacing, endian=endian)
    except InputError as e:
        refused_in_one_line(e, "r.raw")
    else:
        event("accepted")
        assert np.isfinite(vol.data).all() and vol.data.size * np.dtype(vol.dtype).itemsize == 32
        assert all(np.isfinite(vol.spacing)) and min(vol.spacing) > 0


@FUZZ
@given(ext=st.sampled_from([".exr", ".png"]), size=st.tuples(st.integers(1, 6), st.integers(1, 6)), edits=EDITS)
def test_mutated_image_files(tmp_path_factory, ext, size, edits):
    from optical_models.io.imageio import read_image, write_image
    path = tmp_path_factory.mktemp("img") / ("i" + ext)
    image = np.random.default_rng(size[0]).random(size + (3,)).astype(np.float32)
    write_image(path, image)
    path.write_bytes(_mutate(path.read_bytes(), edits))
    try:
        back = read_image(path)
    except InputError as e:
        refused_in_one_line(e, path.name)
    else:
        event("accepted")
        assert back.dtype == np.float32 and back.ndim == 3 and back.shape[2] == 3 and np.isfinite(back).all()


NRRD_FIELDS = {
    "type": st.sampled_from(["uint8", "float", "short", "int64", "complex", "", "uchar uchar"]),
    "dimension": st.sampled_from(["3", "4", "2", "0", "-3", "x", "99999999999999999999"]),
    "sizes": st.sampled_from(["2 2 2", "1 2 2 2", "0 2 2", "-2 2 2", "2000 2000 2000", "2 2", "a b c",
                              "99999999999999999999 1 1"]),
    "encoding": st.sampled_from(["raw", "gzip", "bzip2", "ascii", "hex", ""]),
    "endian": st.sampled_from(["little", "big", "middle"]),
    "line skip": st.sampled_from(["0", "1", "100000000", "-5", "x", "1.5"]),
    "byte skip": st.sampled_from(["0", "-1", "-5", "3", "100000000", "x"]),
    "data file": st.sampled_from(["d.raw", "missing.raw", "/dev/zero", "sub", "LIST", "d%03d.raw", "fifo.raw"]),
    "spacings": st.sampled_from(["1 1 1", "0 1 1", "nan 1 1", "-1 1 1", "1 1"]),
    "space origin": st.sampled_from(["(0,0,0)", "(nan,0,0)", "(1,2)"]),
}


NRRD_BASE = {"type": "uint8", "dimension": "3", "sizes": "2 2 2", "encoding": "raw", "data file": "d.raw"}


@FUZZ
@given(changed=st.fixed_dictionaries({}, optional=NRRD_FIELDS), dropped=st.sets(st.sampled_from(sorted(NRRD_BASE))))
def test_nrrd_headers(tmp_path_factory, changed, dropped):
    fields = {k: v for k, v in dict(NRRD_BASE, **changed).items() if k not in dropped}
    tmp = tmp_path_factory.mktemp("nhdr")
    (tmp / "d.raw").write_bytes(bytes(range(8)))
    (tmp / "sub").mkdir()
    os.mkfifo(tmp / "fifo.raw")
    path = tmp / "h.nhdr"
    path.write_text("NRRD0004\n" + "".join("%s: %s\n" % kv for kv in fields.items()) + "\n")
    t0 = time.perf_counter()
    try:
        vol = om.load_volume(path)
    except InputError as e:
        refused_in_one_line(e, "h.nhdr")
    else:
        event("accepted")
        assert np.isfinite(vol.data).all() and all(s > 0 for s in vol.spacing)
    assert time.perf_counter() - t0 < SECONDS


# ---------------------------------------------------------------- transfer-function JSON

JSON = st.recursive(st.none() | st.booleans() | st.floats() | st.integers(-10 ** 400, 10 ** 400) | st.text(max_size=4),
                    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
                    max_leaves=8)
NUMBER = st.floats(-2, 300) | st.sampled_from([0, 1, 255, 1e38, -1e-3, float("nan"), float("inf")])
VALUE = NUMBER | st.lists(NUMBER, min_size=3, max_size=3) | JSON
POINT = st.fixed_dictionaries({}, optional={"x": NUMBER | JSON, "tau": VALUE, "alpha": VALUE, "albedo": VALUE,
                                            "emission": VALUE, "colour": JSON})
GOOD_POINTS = st.lists(st.tuples(st.floats(0, 255), st.floats(0, 10), st.floats(0, 1), st.floats(0, 5)),
                       min_size=1, max_size=6).map(
    lambda rows: [{"x": x, "tau": t, "albedo": a, "emission": e} for x, t, a, e in sorted(rows)])
TF_CHANGES = st.fixed_dictionaries({}, optional={
    "field_range": st.sampled_from([[0, 255], [0, 1], [5, 5], [1, 0]]) | JSON,
    "points": st.lists(POINT, max_size=5) | JSON,
    "unit": st.sampled_from(["extinction", "opacity", "density"]) | JSON,
    "opacity_distance": NUMBER | JSON,
    "name": st.text(max_size=6) | JSON})


@FUZZ
@given(points=GOOD_POINTS, changed=TF_CHANGES, dropped=st.sets(st.sampled_from(["field_range", "points"])))
def test_transfer_function_json(points, changed, dropped):
    d = {k: v for k, v in dict({"field_range": [0, 255], "points": points}, **changed).items() if k not in dropped}
    text = json.dumps(d, allow_nan=True)
    try:
        tf = TF.loads(text, "fuzz.json")
    except InputError as e:
        refused_in_one_line(e, "fuzz.json")
        return
    event("accepted")
    v = tf.values()
    assert np.all(np.diff(tf.x) > 0) and np.all(np.diff(tf.x.astype(np.float32)) > 0)
    assert tf.field_range[0] <= tf.x[0] and tf.x[-1] <= tf.field_range[1]
    assert all(np.isfinite(a).all() and (a >= 0).all() for a in v.values()) and (v["albedo"] <= 1).all()
    back = TF.loads(tf.dumps(), "round trip").values()   # what is accepted writes back the same values
    for key in v:
        np.testing.assert_allclose(back[key], v[key], rtol=1e-12, atol=1e-300)


@FUZZ
@given(x=mostly(st.sampled_from([[0, 1, 2], [0.5]])), tau=mostly(st.sampled_from([1.0, [0, 1, 2]])),
       albedo=mostly(st.sampled_from([0.5, [0.1, 0.2, 1]])), emission=mostly(st.just(0.0)),
       field_range=mostly(st.none() | st.just((0, 2))))
def test_transfer_function_api(x, tau, albedo, emission, field_range):
    try:
        tf = TF(x, tau, albedo, emission, field_range)
    except InputError as e:
        refused_in_one_line(e, "field '")
        return
    event("accepted")
    v = tf.values()
    assert np.all(np.diff(tf.x) > 0) and all(np.isfinite(a).all() and (a >= 0).all() for a in v.values())
    assert np.isfinite(tf.eval_numpy(np.linspace(-1, 3, 7))[0]).all()


@FUZZ
@given(text=st.text(max_size=64) | st.binary(max_size=64).map(lambda b: b.decode("latin-1")))
def test_transfer_function_text(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("tf") / "t.json"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    with pytest.raises(InputError) as info:
        TF.from_json(path)
    refused_in_one_line(info.value, "t.json")


# ---------------------------------------------------------------- dvr medium parameters

SCALAR = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([0.0, 0.5, 1.0, 2.0, -2.0, 1e38])
PROP = SCALAR | st.just("abc") | st.lists(st.floats(-1, 2), min_size=3, max_size=3) | \
    st.tuples(st.just("grid"), st.integers(1, 3), st.sampled_from([1, 3]), SCALAR)


def _prop(value):
    if isinstance(value, list):
        return {"type": "rgb", "value": value}
    if isinstance(value, tuple):
        _, n, channels, extreme = value
        data = np.full((n, n, n, channels), 0.5)
        data[0, 0, 0, 0] = extreme
        with np.errstate(over="ignore"):   # a float64 past float32 becomes Inf: one more bad value
            return {"type": "gridvolume", "data": mi.TensorXf(data.astype(np.float32))}
    return value


@FUZZ
@given(props=st.fixed_dictionaries({}, optional={"sigma_t": PROP, "albedo": PROP, "emission": PROP,
                                                 "scale": SCALAR | st.just("abc")}))
def test_dvr_medium_parameters(props):
    desc = {"type": "dvr", "id": "fuzz"}
    desc.update({k: _prop(v) for k, v in props.items()})
    try:
        medium = mi.load_dict(desc)
    except (RuntimeError, InputError) as e:
        text = str(e)
        assert not re.search(r"\b(?!Input)[A-Z]\w*Error: ", text), text   # no Python error but InputError
        from optical_models.app.render import mitsuba_error
        refused_in_one_line(mitsuba_error(e, "fuzz"), "fuzz")
        return
    event("accepted")
    p = mi.Point3f(*(mi.Float(np.linspace(0.05, 0.95, 5).astype(np.float32)) for _ in range(3)))
    for q in medium.eval_optical(p):
        q = np.asarray(q)
        assert np.isfinite(q).all() and (q >= 0).all(), (props, q)
    dr.flush_kernel_cache()


# ---------------------------------------------------------------- the command line

GOOD_TOKEN = st.sampled_from(["1", "2", "4", "res=4"])
TOKEN = GOOD_TOKEN | st.sampled_from(["0", "-1", "1e9", "1e-9", "nan", "abc", "", "=5", "x=1"])
OPTION = st.one_of(
    st.tuples(st.sampled_from(["--spp", "--width", "--height", "--max-voxels", "--max-tf-points", "--max-pixels",
                               "--max-render-hours", "-D", "--dtype"]), TOKEN),
    st.tuples(st.sampled_from(["--model", "--integrator"]),
              st.sampled_from(["dvr_absorption", "dvr_emission_absorption", "volpath", "dvr_nope", ""])),
    st.tuples(st.just("--transfer-function"), st.sampled_from(["tf.json", "bad_tf.json", "missing.json", "sub"])),
    st.tuples(st.sampled_from(["--sizes", "--spacing"]), TOKEN, TOKEN, TOKEN),
    st.tuples(st.sampled_from(["-q", "--debug", "--bogus"])))
SOURCE = st.sampled_from([("s.xml",), ("--volume", "v.npy")]) | \
    st.sampled_from([("missing.xml",), ("nosensor.xml",), ("--volume", "v4.npy"), ("--volume", "missing.nhdr"),
                     ("--volume", "sub/"), ()])
OUTPUT = st.sampled_from(["out.exr", "out.png"]) | st.sampled_from(["out.tiff", "sub", "missing/out.exr",
                                                                    "file/out.png"])
FUZZ_SCENE = """<scene version="3.0.0"><default name="res" value="6"/>
  <integrator type="volpath"><integer name="max_depth" value="1"/></integrator>
  <sensor type="perspective"><transform name="to_world"><lookat origin="0,0,4" target="0,0,0" up="0,1,0"/>
  </transform><film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/>
  </film></sensor><emitter type="constant"/>
  <shape type="cube"><bsdf type="null"/><medium type="dvr" name="interior"><float name="sigma_t" value="1"/>
  </medium></shape></scene>"""


def _main_in(tmp, argv, capsys, before):
    """Run the CLI in process from ``tmp``: (exit code 0 or 2, non-empty stderr lines, files it added)."""
    from optical_models.app.cli import main
    cwd = os.getcwd()
    os.chdir(tmp)
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    finally:
        os.chdir(cwd)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code in (0, 2), (argv, code, err)
    return code, err, set(os.listdir(tmp)) - before


@FUZZ
@given(source=SOURCE, output=OUTPUT, options=st.lists(OPTION, max_size=3))
def test_render_command_line(tmp_path_factory, capsys, source, output, options):
    from optical_models.io.imageio import read_image
    tmp = tmp_path_factory.mktemp("cli")
    (tmp / "s.xml").write_text(FUZZ_SCENE)
    (tmp / "nosensor.xml").write_text("<scene version='3.0.0'/>")
    np.save(tmp / "v.npy", np.random.default_rng(0).random((4, 4, 4)).astype(np.float32))
    np.save(tmp / "v4.npy", np.ones((4, 4, 4, 2), np.float32))
    (tmp / "tf.json").write_text(json.dumps({"field_range": [0, 1], "points": [{"x": 0, "tau": 0.5}]}))
    (tmp / "bad_tf.json").write_text('{"field_range": [0, 1], "points": [{"x": 0, "tau": true}]}')
    (tmp / "sub").mkdir()
    (tmp / "file").write_text("x")
    before = set(os.listdir(tmp))
    argv = ["render", *source, "-o", str(tmp / output), "--spp", "1"]
    if "--volume" in source:
        argv += ["--width", "6", "--height", "6"]   # small unless an option below overrides them
    for option in options:
        argv += [option[0]] + [str(tmp / v) if option[0] == "--transfer-function" else v for v in option[1:]]
    code, err, new = _main_in(tmp, argv, capsys, before)
    if code == 2:
        event("refused")
        lines = err if "--debug" not in argv else err[-1:]
        assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in lines[0], (argv, err)
        assert not new, (argv, new)
    else:
        event("rendered")
        assert new == {output}, (argv, new)
        image = read_image(tmp / output)
        assert np.isfinite(image).all() and (image >= 0).all()
    dr.flush_kernel_cache()
    dr.flush_malloc_cache()


COMPARE_OPTION = st.one_of(
    st.tuples(st.sampled_from(["--spp", "--against-spp", "--max-pixels", "--max-render-hours"]), TOKEN),
    st.tuples(st.sampled_from(["--against", "--integrator"]),
              st.sampled_from(["volpath", "dvr_absorption", "dvr_single_scatter", "dvr_nope"])),
    st.tuples(st.sampled_from(["-A", "-D"]), st.sampled_from(["max_depth=2", "max_depth", "=1", "max_depth=x",
                                                              "res=4", "bogus=1"])),
    st.tuples(st.sampled_from(["-o", "--json"]), st.sampled_from(["r.png", "m.json", "missing/r.png", "sub"])),
    st.tuples(st.sampled_from(["--ladder", "-q"])))


@FUZZ
@given(scene=st.sampled_from(["s.xml", "s.xml", "missing.xml", "nosensor.xml"]),
       options=st.lists(COMPARE_OPTION, max_size=3))
def test_compare_command_line(tmp_path_factory, capsys, scene, options):
    tmp = tmp_path_factory.mktemp("compare")
    (tmp / "s.xml").write_text(FUZZ_SCENE)
    (tmp / "nosensor.xml").write_text("<scene version='3.0.0'/>")
    (tmp / "sub").mkdir()
    before = set(os.listdir(tmp))
    argv = ["compare", scene, "--spp", "1", "--against-spp", "1", "-q"] + [v for option in options for v in option]
    code, err, new = _main_in(tmp, argv, capsys, before)
    if code == 2:
        event("refused")
        assert len(err) == 1 and "error" in err[0], (argv, err)
        assert not new, (argv, new)
    else:
        event("compared")
        last = {option[0]: option[1] for option in options if option[0] in ("-o", "--json")}   # the last one wins
        assert new == set(last.values()), (argv, new)
        if "m.json" in new:
            assert np.isfinite(json.loads((tmp / "m.json").read_text())["rmse"])
    dr.flush_kernel_cache()
    dr.flush_malloc_cache()
