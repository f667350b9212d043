"""Transfer functions: opacity <-> extinction, exact piecewise-linear evaluation, gradients,
JSON round trip, presets, validation (all deterministic)."""
import gzip
import json
import os
import subprocess
import sys

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from optical_models.errors import InputError
from optical_models.physics.transfer import (TransferFunction as TF, extinction_to_opacity, list_presets,
                                     opacity_to_extinction)
import optical_models.physics.transfer as transfer

EPS32 = 2.0 ** -24
RNG = np.random.default_rng(20240601)


def random_tf(k, seed=0):
    rng = np.random.default_rng(seed)
    x = np.sort(rng.choice(np.arange(0, 1000), size=k, replace=False)).astype(np.float64)
    return TF(x, rng.random((k, 3)) * 3, rng.random((k, 3)), rng.random((k, 3)) * 2, (0, 1000), "random")


def dr_eval(tf, f):
    out = tf.eval(mi.Float(np.asarray(f, dtype=np.float32)))
    return [np.array(o.numpy()).T for o in out]   # Color3f.numpy() is [3, N]


def test_opacity_extinction_round_trip_float32():
    alpha = np.concatenate([[0.0, 1e-7, 0.5, 0.999, 1 - 1e-6], RNG.random(200)])
    for l in (1.0, 0.37, 12.5):
        tau = opacity_to_extinction(alpha, l)
        np.testing.assert_allclose(extinction_to_opacity(tau, l), alpha, rtol=1e-14, atol=0)
        # through float32 storage and Dr.Jit arithmetic: alpha error <= (1-alpha)|ln(1-alpha)| eps32 + a few ulps
        a32 = 1 - dr.exp(-mi.Float(tau.astype(np.float32)) * l)
        np.testing.assert_allclose(a32.numpy(), alpha, rtol=0, atol=4 * EPS32)


def test_opacity_is_exact_log1p_and_alpha_one_rejected():
    tf = TF.from_dict({"field_range": [0, 1], "unit": "opacity", "opacity_distance": 0.5,
                       "points": [{"x": 0, "alpha": 0.25}, {"x": 1, "alpha": [0.5, 0.9, 1e-9]}]})
    np.testing.assert_array_equal(tf.values()["tau"][1], -np.log1p(-np.array([0.5, 0.9, 1e-9])) / 0.5)
    assert tf.values()["tau"][0, 0] == -np.log1p(-0.25) / 0.5
    with pytest.raises(InputError, match=r"alpha.*1\.0 is outside \[0, 1\)"):
        opacity_to_extinction([0.2, 1.0], 1.0)
    with pytest.raises(InputError, match="opacity_distance"):
        opacity_to_extinction(0.5, 0.0)


@pytest.mark.parametrize("k", [1, 2, 5, 40])   # 40 > SELECT_CHAIN: the binary-search path
def test_exact_at_control_points_and_constant_outside(k):
    tf = random_tf(k, seed=k)
    x32 = tf.x.astype(np.float32)
    got = dr_eval(tf, x32)
    for g, v in zip(got, tf.values().values()):
        np.testing.assert_array_equal(g, v.astype(np.float32))
    below, above = dr_eval(tf, [x32[0] - 5, -1e30]), dr_eval(tf, [x32[-1] + 3, 1e30])
    for lo, hi, v in zip(below, above, tf.values().values()):
        np.testing.assert_array_equal(lo, np.tile(v[0].astype(np.float32), (2, 1)))
        np.testing.assert_array_equal(hi, np.tile(v[-1].astype(np.float32), (2, 1)))


@pytest.mark.parametrize("k", [2, 7, 40])
def test_linear_between_points_matches_numpy(k):
    tf = random_tf(k, seed=10 + k)
    f = RNG.uniform(-50, 1050, 2000).astype(np.float32)
    ref = tf.eval_numpy(f.astype(np.float64))
    for g, r in zip(dr_eval(tf, f), ref):
        np.testing.assert_allclose(g, r, rtol=4e-6, atol=4e-6 * np.abs(r).max())


def test_select_chain_equals_binary_search(monkeypatch):
    tf = random_tf(12, seed=3)
    f = RNG.uniform(-10, 1010, 4000)
    a = dr_eval(tf, f)
    monkeypatch.setattr(transfer, "SELECT_CHAIN", 0)
    for x, y in zip(a, dr_eval(tf, f)):
        np.testing.assert_array_equal(x, y)


def test_gradient_wrt_control_values_matches_central_differences():
    tf = random_tf(6, seed=5)
    f = RNG.uniform(-20, 1020, 300)
    w = {k: RNG.standard_normal((300, 3)) for k in transfer.CHANNELS}

    def loss_numpy(values):
        t = TF(tf.x, values["tau"], values["albedo"], values["emission"], tf.field_range)
        return sum(float(np.sum(w[k] * o)) for k, o in zip(transfer.CHANNELS, t.eval_numpy(f)))

    base = {k: v.copy() for k, v in tf.values().items()}
    p = tf.params
    for v in p.values():
        dr.enable_grad(v)
    out = tf.eval(mi.Float(f.astype(np.float32)))
    loss = sum(dr.sum(mi.TensorXf(w[k].astype(np.float32)).array *
                      dr.ravel(o), axis=None) for k, o in zip(transfer.CHANNELS, out))
    dr.backward(loss)
    h = 1e-3
    for key in transfer.CHANNELS:
        grad = dr.grad(p[key]).numpy()
        fd = np.zeros_like(base[key])
        for i in range(base[key].shape[0]):
            for c in range(3):
                up = {k: v.copy() for k, v in base.items()}
                dn = {k: v.copy() for k, v in base.items()}
                up[key][i, c] += h
                dn[key][i, c] -= h
                fd[i, c] = (loss_numpy(up) - loss_numpy(dn)) / (2 * h)
        np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-3)
        assert np.abs(fd).max() > 0.1


def _dense_max(values):      # per channel over the points: [N, C] -> [C]
    return values.max(axis=0)


def _dense_spread(values):   # the largest spread between the channels over the points: [N, C] -> ()
    return np.ptp(values, axis=1).max()


@pytest.mark.parametrize("method,dense,shape,rtol,atol", [("max_over", _dense_max, (300, 3), 1e-12, 0),
                                                          ("channel_range_over", _dense_spread, (300,), 1e-9, 1e-12)])
def test_bounds_over_intervals_are_exact(method, dense, shape, rtol, atol):
    """``max_over`` (each channel's maximum) and ``channel_range_over`` (the largest spread between
    tau's channels) over field intervals: against a dense sampling of each interval plus the
    control points inside it. A grey tau has no spread."""
    tf = random_tf(9, seed=8)
    lo = RNG.uniform(-100, 1100, 300)
    hi = lo + RNG.uniform(0, 400, 300)
    m = getattr(tf, method)(lo, hi)
    for i in range(0, 300, 7):
        pts = np.concatenate([np.linspace(lo[i], hi[i], 2001), tf.x[(tf.x > lo[i]) & (tf.x < hi[i])]])
        np.testing.assert_allclose(m[i], dense(tf.eval_numpy(pts)[0]), rtol=rtol, atol=atol)
    assert m.shape == shape and m.max() > 1
    assert np.all(TF([0, 1], [2, 3], 0.5, 0.0, (0, 1)).channel_range_over(lo, hi) == 0)


def test_json_round_trip_and_atomic_write(tmp_path):
    tf = random_tf(7, seed=2)
    path = tmp_path / "tf.json"
    tf.to_json(path)
    assert sorted(os.listdir(tmp_path)) == ["tf.json"]
    back = TF.from_json(path)
    np.testing.assert_array_equal(back.x, tf.x)
    for k in transfer.CHANNELS:
        np.testing.assert_array_equal(back.values()[k], tf.values()[k])
    assert (back.name, back.field_range, back.unit) == (tf.name, tf.field_range, tf.unit)
    assert TF.loads(tf.dumps()).values()["tau"].tolist() == tf.values()["tau"].tolist()
    op = TF.from_opacity([0, 10], [[0.1, 0.2, 0.3], [0.9, 0.95, 0.999]], 2.0, field_range=(0, 10))
    op.to_json(path)
    d = json.loads(path.read_text())
    assert d["unit"] == "opacity" and d["opacity_distance"] == 2.0
    np.testing.assert_allclose(d["points"][1]["alpha"], [0.9, 0.95, 0.999], rtol=1e-13)
    np.testing.assert_allclose(TF.from_json(path).values()["tau"], op.values()["tau"], rtol=1e-12)


def test_params_are_the_values_after_edit():
    tf = random_tf(3, seed=1)
    tf.params["tau"] = mi.TensorXf(np.full((3, 3), 2.0, np.float32))
    assert np.all(tf.values()["tau"] == 2.0)
    assert np.all(tf.max_over(0, 1000) == 2.0)


def test_rescaled_preset_maps_positions():
    tf = TF.preset("ct_bone", field_range=(-100, 2900))
    base = TF.preset("ct_bone")
    np.testing.assert_allclose(tf.x, -100 + base.x * 3000)
    assert tf.field_range == (-100.0, 2900.0)
    np.testing.assert_array_equal(tf.values()["tau"], base.values()["tau"])


DATASETS = ["bucky", "nucleon", "neghip", "hydrogen_atom", "tooth", "walnut", "headsq", "stent", "lidc2"]


def test_every_preset_loads():
    names = list_presets()
    assert set(DATASETS + ["ct_bone", "ct_soft_tissue"]) <= set(names)
    for name in names:
        tf = TF.preset(name)
        tau, albedo, emission = tf.eval_numpy(np.linspace(*tf.field_range, 50))
        assert tau.max() > 0 and albedo.max() <= 1 and emission.min() >= 0
        assert tf.values()["tau"][0].max() == 0   # background invisible
    with pytest.raises(InputError, match="preset 'nope' not found; available: bucky"):
        TF.preset("nope")


def _load_raw(data_dir, name):
    if name == "stent":
        import nrrd
        return nrrd.read(str(next(data_dir.glob("stent_*.nrrd"))), index_order="C")[0], [1.0, 1.0, 1.0]
    nhdr = next(data_dir.glob(name + "_*.nhdr"))
    h = dict(line.split(": ", 1) for line in nhdr.read_text().splitlines()[1:] if ": " in line)
    sizes = [int(v) for v in h["sizes"].split()]
    spacing = [float(v) for v in h["spacings"].split()]
    raw = (data_dir / h["data file"].strip()).read_bytes()
    raw = gzip.decompress(raw) if h["encoding"].strip() == "gzip" else raw
    dtype = {"uint8": "u1", "int16": "<i2", "uint16": "<u2"}[h["type"].strip()]
    return np.frombuffer(raw, dtype).reshape(sizes[::-1]), spacing


SHIPPED = ["bucky", "neghip", "headsq"]     # in optical_models/data; the others only beside the repository


@pytest.mark.parametrize("name", SHIPPED)
def test_dataset_presets_reach_optical_depth_3_to_10(data_dir, name):
    _check_optical_depth(data_dir, name)


def test_big_dataset_presets_reach_optical_depth_3_to_10(shared_data_dir):
    """The same for the presets of the big volumes (not shipped: skipped, with the path, without them)."""
    for name in DATASETS:
        if name not in SHIPPED:
            _check_optical_depth(shared_data_dir, name)


def _check_optical_depth(data_dir, name):
    """99th percentile of the optical depth of axis-aligned rays through the physical-size volume."""
    data, (sx, sy, sz) = _load_raw(data_dir, name)
    tf = TF.preset(name)
    if data.dtype.kind in "iu":   # classify through a table over the integer range (fast)
        lo = int(data.min())
        table = tf.eval_numpy(np.arange(lo, int(data.max()) + 1))[0].max(axis=-1)
        tau = table[data.astype(np.int64) - lo]
    else:
        tau = tf.eval_numpy(data.astype(np.float64))[0].max(axis=-1)
    depth = np.concatenate([(tau.sum(axis=0) * sz).ravel(), (tau.sum(axis=1) * sy).ravel(),
                            (tau.sum(axis=2) * sx).ravel()])
    assert 3 <= np.percentile(depth, 99) <= 10, name


def bad(d, match, source="bad.json"):
    with pytest.raises(InputError, match=match):
        TF.from_dict(d, source)


def good(**kw):
    d = {"field_range": [0, 10], "points": [{"x": 0, "tau": 0.0}, {"x": 5, "tau": 1.0, "albedo": 0.5}]}
    d.update(kw)
    return d


def test_validation_errors(tmp_path):
    bad(good(points=[{"x": 5, "tau": 0}, {"x": 2, "tau": 1}]),
        r"bad.json: field 'points\[1\].x': 2.0 is not greater than the previous position 5.0")
    bad(good(points=[{"x": 2, "tau": 0}, {"x": 2, "tau": 1}]), r"points\[1\].x': 2.0 is not greater")
    bad(good(points=[{"x": 1, "tau": 0}, {"x": 1 + 1e-9, "tau": 1}]), "also in float32")
    bad(good(points=[{"x": 0, "tau": float("nan")}]), r"points\[0\].tau': nan is not finite")
    bad(good(points=[{"x": float("inf"), "tau": 0}]), r"points\[0\].x': inf is not finite")
    bad(good(points=[{"x": 0, "tau": [0, -0.5, 0]}]), r"points\[0\].tau\[1\]': -0.5 must be finite and >= 0")
    bad(good(points=[{"x": 0, "tau": 0, "albedo": 1.5}]), r"points\[0\].albedo\[0\]': 1.5 must be \[0, 1\]")
    bad(good(points=[{"x": 0, "tau": 0, "albedo": -0.1}]), r"albedo\[0\]': -0.1 must be \[0, 1\]")
    bad(good(points=[{"x": 0, "tau": 0, "emission": [1, 1, -2]}]), r"emission\[2\]': -2.0 must be finite")
    bad(good(points=[{"x": 12, "tau": 0}]), r"points\[0\].x': 12.0 lies outside field_range \[0.0, 10.0\]")
    op = good(unit="opacity", opacity_distance=1.0, points=[{"x": 0, "alpha": 1.0}])
    bad(op, r"bad.json: field 'points\[0\].alpha': 1.0 is outside \[0, 1\)")
    op["points"] = [{"x": 0, "alpha": [0.5, -0.1, 0.2]}]
    bad(op, r"points\[0\].alpha': -0.1 is outside \[0, 1\)")
    op["points"] = [{"x": 0, "alpha": 0.5}]
    bad(dict(op, opacity_distance=-1), r"'opacity_distance': -1 must be a positive")
    bad({k: v for k, v in op.items() if k != "opacity_distance"}, r"'opacity_distance': missing key")
    bad(dict(op, points=[{"x": 0, "tau": 0.5}]), r"points\[0\].alpha': missing key \(unit is 'opacity'\)")
    bad({"points": []}, r"bad.json: field 'field_range': missing key")
    bad({"field_range": [0, 1]}, r"bad.json: field 'points': missing key")
    bad(good(points=[]), r"'points': must be a non-empty list")
    bad(good(points=[{"tau": 0}]), r"points\[0\].x': missing key")
    bad(good(points=[{"x": 0}]), r"points\[0\].tau': missing key")
    bad(good(points=[{"x": 0, "tau": 0, "colour": 1}]), r"unknown key\(s\) \['colour'\]")
    bad(good(points=[{"x": 0, "tau": [1, 2]}]), r"points\[0\].tau': \[1, 2\] must be a scalar or 3 values")
    bad(good(field_range=[3, 3]), r"'field_range': \[3.0, 3.0\] must be finite with lo < hi")
    bad(good(field_range="0-10"), r"'field_range': '0-10' must be \[lo, hi\]")
    bad(good(unit="density"), r"'unit': 'density' must be 'extinction' or 'opacity'")
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(InputError, match="broken.json: not valid JSON"):
        TF.from_json(path)
    with pytest.raises(InputError, match="missing.json: cannot read transfer function"):
        TF.from_json(tmp_path / "missing.json")
    with pytest.raises(InputError, match=r"field 'tau': shape \(2,\) does not match 3 control points"):
        TF([0, 1, 2], [1, 2])


def test_mono_variant_takes_luminance():
    """Run in a fresh process: the variant is global to the test session."""
    code = ("import optical_models as om, numpy as np; om.use('llvm_ad_mono'); import mitsuba as mi\n"
            "from optical_models.physics.transfer import TransferFunction as TF\n"
            "tf = TF([0, 1], [[0, 0, 0], [1, 2, 3]], 0.5, [[0, 0, 0], [3, 0, 0]])\n"
            "s, a, e = tf.eval(mi.Float(0.5))\n"
            "print(s[0][0], a[0][0], e[0][0])\n")
    env = dict(os.environ, OPTICAL_MODELS_VARIANT="llvm_ad_mono")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    s, a, e = (float(v) for v in out.stdout.split())
    lum = np.array([0.212671, 0.715160, 0.072169])
    np.testing.assert_allclose([s, a, e], [0.5 * lum @ [1, 2, 3], 0.5, 0.5 * 3 * lum[0]], rtol=1e-5)


def test_for_volume_picks_the_dataset_preset_or_builds_one():
    from types import SimpleNamespace as NS
    data = RNG.random((10, 12, 14)) * 250
    vol = NS(data=data, spacing=(1.0, 1.0, 1.0), path="/x/hydrogen_atom_14x12x10_uint8.raw", data_range=None)
    assert TF.for_volume(vol).name == "hydrogen_atom"
    norm = NS(data=data / 250, spacing=(1.0, 1.0, 1.0), path=vol.path, data_range=(0.0, 250.0))
    np.testing.assert_allclose(TF.for_volume(norm).x, TF.preset("hydrogen_atom").x / 250, rtol=1e-12)
    blob = np.exp(-np.sum(np.square(np.mgrid[-1:1:20j, -1:1:24j, -1:1:28j]), axis=0) * 3) ** 2
    auto = TF.for_volume(NS(data=blob * 7, spacing=(0.5, 2.0, 1.0), path="cloud.npy", data_range=None))
    assert auto.name == "cloud.npy" and np.all(np.diff(auto.x) > 0) and auto.values()["tau"][0].max() == 0
    depth = np.concatenate([(t.sum(axis=a) * s).ravel() for t in [auto.eval_numpy(blob * 7)[0].max(-1)]
                            for a, s in ((0, 1.0), (1, 2.0), (2, 0.5))])
    np.testing.assert_allclose(np.percentile(depth, 99), 5.0, rtol=1e-9)
    with pytest.raises(InputError, match="flat.raw: field 'data': constant value 3.0"):
        TF.for_volume(NS(data=np.full((4, 4, 4), 3.0), spacing=(1, 1, 1), path="flat.raw", data_range=None))
    with pytest.raises(InputError, match="rgb.npy: field 'data': shape \\(4, 4, 4, 3\\)"):
        TF.for_volume(NS(data=np.ones((4, 4, 4, 3)), spacing=(1, 1, 1), path="rgb.npy", data_range=None))


# ---- issue 16: hostile transfer-function files and API arguments, one line each

def test_hostile_json_files(tmp_path):
    cases = {
        "digits.json": ('{"field_range": [0, 1], "points": [{"x": 0, "tau": %s}]}' % ("9" * 400),
                        r"digits.json: field 'points\[0\].tau': 9999.*overflows a float"),
        "deep.json": ("[" * 100000 + "]" * 100000, "deep.json: not valid JSON: nested too deeply"),
        "bool.json": (json.dumps({"field_range": [0, 1], "points": [{"x": 0, "tau": True}]}),
                      r"bool.json: field 'points\[0\].tau': True is not a number"),
        "overflow.json": (json.dumps({"field_range": [0, 1], "points": [{"x": 0, "tau": 3e38, "emission": 3e38}]}),
                          r"overflow.json: field 'points\[0\].tau\[0\]': 3e\+38 must be finite and >= 0 \(at most"),
        "many.json": (json.dumps({"field_range": [0, 1e6], "points": [{"x": i, "tau": 1} for i in range(5000)]}),
                      "many.json: field 'points': 5000 control points, over the budget of 4096 "
                      r"\(raise it with --max-tf-points"),
    }
    for name, (text, match) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(InputError, match=match):
            TF.from_json(tmp_path / name)
    (tmp_path / "binary.json").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(InputError, match="binary.json: not UTF-8 text"):
        TF.from_json(tmp_path / "binary.json")
    big = json.dumps({"field_range": [0, 1e7], "points": [{"x": i, "tau": 1} for i in range(100000)]})
    (tmp_path / "big.json").write_text(big)
    with pytest.raises(InputError, match=r"big.json: cannot read transfer function: \d+ bytes, over the file budget"):
        TF.from_json(tmp_path / "big.json")
    assert len(TF.from_json(tmp_path / "many.json", max_points=5000).x) == 5000
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(InputError, match="dir.json: cannot read transfer function: not a regular file"):
        TF.from_json(tmp_path / "dir.json")
    os.mkfifo(tmp_path / "fifo.json")
    with pytest.raises(InputError, match="fifo.json: cannot read transfer function: not a regular file"):
        TF.from_json(tmp_path / "fifo.json")


def test_api_arguments_are_input_errors():
    for call, match in ((lambda: TF(["a", "b"], 1.0), r"field 'x': \['a', 'b'\] is not a number"),
                        (lambda: TF([0, 1], "abc"), "field 'tau': 'abc' is not a number"),
                        (lambda: TF.from_opacity([0, 1], 0.5, "x"), "field 'opacity_distance': 'x' is not a number"),
                        (lambda: TF([0, 1], 1.0).eval_numpy("abc"), "field 'f': 'abc' is not a number"),
                        (lambda: TF([[0, 1], [2, 3]], 1.0), r"field 'x': shape \(2, 2\); need a non-empty 1-D"),
                        (lambda: TF(None, 1.0), "field 'x': None is not a number"),
                        (lambda: TF([0, 1], 1.0, field_range=(0, 1, 2)), "field 'field_range'"),
                        (lambda: TF([0, 0], [1.0, 2.0]), r"points\[1\].x': 0.0 is not greater than the previous"),
                        (lambda: TF(np.arange(5000.0), 1.0), "5000 control points, over the budget of 4096"),
                        (lambda: TF.preset("../presets/bucky"), "preset '../presets/bucky' is not a preset name"),
                        (lambda: TF.preset("/etc/passwd"), "is not a preset name")):
        with pytest.raises(InputError, match=match):
            call()
    assert len(TF(np.arange(5000.0), 1.0, max_points=5000).x) == 5000
