"""The `dvr` medium against Mitsuba's `heterogeneous` (same grids, same seed: identical renders),
trilinear lookups against numpy, majorant grids, traversal, gradients, bad input."""
import re
import time

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from optical_models.errors import InputError
from optical_models.plugins.medium import DVRMedium
from optical_models.physics.transfer import TransferFunction as TF
from helpers import (ALBEDO3, EMISSION3, MEDIUM_RNG as RNG, ODD, SIGMA1, SIGMA3, medium_grid as grid,
                     medium_scene as scene)

CASES = {
    "sigma1_albedo3_hg": lambda: {"sigma_t": grid(SIGMA1), "albedo": grid(ALBEDO3), "scale": 1.5,
                                  "phase": {"type": "hg", "g": 0.4}},
    "sigma3_albedo_const": lambda: {"sigma_t": grid(SIGMA3), "albedo": 0.6},
}


@pytest.mark.parametrize("depth", [1, 3])
@pytest.mark.parametrize("case", sorted(CASES))
def test_volpath_dvr_equals_heterogeneous(case, depth):
    imgs = []
    for mtype in ("heterogeneous", "dvr"):
        props = dict(CASES[case](), type=mtype)
        imgs.append(mi.render(mi.load_dict(scene(props, depth=depth)), seed=5).numpy())
    assert imgs[0].mean() > 0.05
    np.testing.assert_allclose(imgs[1], imgs[0], rtol=0, atol=1e-5)


def test_prbvolpath_renders_and_gradient_matches_heterogeneous():
    out = {}
    for mtype in ("heterogeneous", "dvr"):
        s = mi.load_dict(scene(dict(CASES["sigma1_albedo3_hg"](), type=mtype), "prbvolpath"))
        params = mi.traverse(s)
        dr.enable_grad(params["med.sigma_t.data"])
        params.update()
        img = mi.render(s, params, seed=2, spp=8)
        dr.backward(dr.mean(img, axis=None))
        out[mtype] = img.numpy(), dr.grad(params["med.sigma_t.data"]).numpy()
    np.testing.assert_allclose(out["dvr"][0], out["heterogeneous"][0], rtol=0, atol=1e-5)
    g_dvr, g_het = out["dvr"][1], out["heterogeneous"][1]
    assert np.abs(g_het).max() > 1e-4
    np.testing.assert_allclose(g_dvr, g_het, rtol=1e-4, atol=1e-6 * np.abs(g_het).max())


def trilinear(data, bbox_min, extent, p):
    """numpy reference: cell-centred trilinear lookup with clamping, data [z, y, x, c], p [N, 3]."""
    res = np.array(data.shape[:3][::-1])
    q = (p - bbox_min) / extent * res - 0.5
    i0 = np.floor(q).astype(int)
    w = q - i0
    out = 0
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                ix = np.clip(i0[:, 0] + dx, 0, res[0] - 1)
                iy = np.clip(i0[:, 1] + dy, 0, res[1] - 1)
                iz = np.clip(i0[:, 2] + dz, 0, res[2] - 1)
                wt = ((w[:, 0] if dx else 1 - w[:, 0]) * (w[:, 1] if dy else 1 - w[:, 1]) *
                      (w[:, 2] if dz else 1 - w[:, 2]))
                out = out + wt[:, None] * data[iz, iy, ix]
    return out


def points(medium, n, margin=0.3):
    lo, ext = np.array(medium.bbox().min), np.array(medium.bbox().extents())
    p = lo - margin * ext + RNG.random((n, 3)) * ext * (1 + 2 * margin)
    return p, mi.Point3f(*(mi.Float(p[:, i].astype(np.float32)) for i in range(3)))


def cols(spectrum):
    return np.array(spectrum.numpy()).T   # [N, 3]


def test_eval_optical_matches_numpy_trilinear():
    m = mi.load_dict({"type": "dvr", "sigma_t": grid(SIGMA1, ODD), "albedo": grid(ALBEDO3, ODD),
                      "emission": grid(EMISSION3, ODD), "scale": 2.5})
    assert m.resolution() == (4, 5, 6)
    np.testing.assert_allclose(m.voxel_size(), min(1.7 / 4, 2.3 / 5, 2.9 / 6), rtol=1e-6)
    p, pd = points(m, 3000)
    lo, ext = np.array(m.bbox().min), np.array(m.bbox().extents())
    inside = np.all((p >= lo) & (p <= lo + ext), axis=1)
    assert 0.2 < inside.mean() < 0.8
    got = [cols(v) for v in m.eval_optical(pd)]
    for g, data, s in zip(got, (SIGMA1, ALBEDO3, EMISSION3), (2.5, 1, 1)):
        ref = s * trilinear(data, lo, ext, p) * np.ones((1, 3))
        np.testing.assert_allclose(g[inside], ref[inside], rtol=2e-5, atol=2e-6)
        assert np.all(g[~inside] == 0)



def test_constant_rgb_values_survive_queries_of_any_width():
    """Constant, distinct-per-channel values (a constant-only medium's mask is a literal): a query
    at 512 points must not widen the stored constant, so a later query at 7 points still works and
    both return the given values (the grid solvers' batched samples followed by the march)."""
    m = mi.load_dict({"type": "dvr", "sigma_t": [1.0, 2.0, 3.0], "albedo": [0.9, 0.6, 0.3],
                      "emission": [0.1, 0.2, 0.4]})
    for n in (512, 7):
        p = mi.Point3f(*(mi.Float(np.linspace(-0.5, 0.5, n, dtype=np.float32)) for _ in range(3)))
        for v, ref in zip(m.eval_optical(p), ([1, 2, 3], [0.9, 0.6, 0.3], [0.1, 0.2, 0.4])):
            np.testing.assert_allclose(cols(v), np.tile(np.float32(ref), (n, 1)), rtol=1e-7)


def test_field_with_linear_tf_equals_explicit_grids():
    """Linear TF: post-classification (interpolate f, then classify) equals pre-classified grids."""
    f = RNG.random((6, 5, 4))
    tf = TF([0, 1], [[0, 0, 0], [2, 3, 4]], [[0.2, 0.4, 0.6], [0.8, 0.6, 0.4]], [[1, 0, 0], [0, 0, 1]], (0, 1))
    m_field = mi.load_dict({"type": "dvr", "field": grid(f, ODD), "transfer_function": tf.dumps(), "scale": 1.5})
    tau, albedo, emission = tf.eval_numpy(f)
    m_grid = mi.load_dict({"type": "dvr", "sigma_t": grid(tau, ODD), "albedo": grid(albedo, ODD),
                           "emission": grid(emission, ODD), "scale": 1.5})
    _, pd = points(m_field, 3000)
    for a, b in zip(m_field.eval_optical(pd), m_grid.eval_optical(pd)):
        np.testing.assert_allclose(cols(a), cols(b), rtol=1e-5, atol=1e-6)
    maj_f = m_field.get_majorant(dr.zeros(mi.MediumInteraction3f, 1))
    maj_g = m_grid.get_majorant(dr.zeros(mi.MediumInteraction3f, 1))
    np.testing.assert_allclose(np.array(maj_f.numpy()), np.array(maj_g.numpy()), rtol=2e-6)


def test_field_with_preset_and_xml_filename(tmp_path):
    f = (RNG.random((8, 8, 8, 1)) * 255).astype(np.float32)
    mi.VolumeGrid(f).write(str(tmp_path / "field.vol"))
    TF.preset("bucky").to_json(tmp_path / "tf.json")
    xml = f"""<scene version="3.0.0"><medium type="dvr" id="med">
        <volume name="field" type="gridvolume"><string name="filename" value="{tmp_path / 'field.vol'}"/></volume>
        <string name="transfer_function" value="{tmp_path / 'tf.json'}"/></medium>
        <shape type="cube"><bsdf type="null"/><ref name="interior" id="med"/></shape></scene>"""
    s = mi.load_string(xml)
    m = [sh.interior_medium() for sh in s.shapes()][0]
    p, pd = points(m, 500, margin=0)
    ref = TF.preset("bucky").eval_numpy(trilinear(f, np.array(m.bbox().min), np.array(m.bbox().extents()), p)[:, 0])
    for g, r in zip(m.eval_optical(pd), ref):
        np.testing.assert_allclose(cols(g), r, rtol=1e-4, atol=1e-5)
    keys = set(mi.traverse(s).keys())
    assert {"med.field.data", "med.transfer_function.tau", "med.transfer_function.albedo",
            "med.transfer_function.emission", "med.scale"} <= keys
    m2 = mi.load_dict({"type": "dvr", "field": grid(f), "transfer_function": "bucky"})
    assert "bucky" in str(m2)


@pytest.mark.parametrize("form", ["grid1", "grid3", "field", "field3"])
def test_majorant_grid_bounds_eval_optical(form):
    """``majorant_grid`` bounds the largest channel of sigma_t in every block, and
    ``channel_range_grid`` the spread between channels (0 for a grey sigma_t, tight at one block)."""
    z, y, x = np.meshgrid(*(np.linspace(-1, 1, n) for n in (11, 13, 9)), indexing="ij")
    f = np.exp(-2 * ((x - 0.3) ** 2 + y ** 2 + (z + 0.2) ** 2)) * (0.9 + 0.1 * RNG.random(x.shape))
    if form.startswith("field"):
        tau = np.array([0, 2, 0.1, 5, 0.5])                                       # non-monotonic
        tau = np.stack([tau, tau[::-1], 0.5 * tau], axis=1) if form == "field3" else tau
        tf = TF([0, 0.3, 0.5, 0.8, 1], tau, 0.5, 0.0, (0, 1))
        m = mi.load_dict({"type": "dvr", "field": grid(f, ODD), "transfer_function": tf.dumps(), "scale": 1.3})
    else:
        s = (f[..., None] ** 4 * 3) * (RNG.random((1, 1, 1, 3)) if form == "grid3" else 1)
        m = mi.load_dict({"type": "dvr", "sigma_t": grid(s, ODD), "scale": 1.3})
    _, pd = points(m, 100000, margin=0)
    lo, ext = np.array(m.bbox().min), np.array(m.bbox().extents())
    p = np.stack([pd.x.numpy(), pd.y.numpy(), pd.z.numpy()], axis=1).astype(np.float64)
    sigma_t = cols(m.eval_optical(pd)[0])
    sig, spread = sigma_t.max(axis=1), np.ptp(sigma_t, axis=1)
    glob = float(m.get_majorant(dr.zeros(mi.MediumInteraction3f, 1))[0][0])
    assert sig.max() <= glob * (1 + 1e-6)
    for res in (1, 3, (4, 5, 7), 16):
        g, c = m.majorant_grid(res), m.channel_range_grid(res)
        r = np.array((res,) * 3 if np.isscalar(res) else res)
        assert g.shape == c.shape == tuple(r[::-1]) and g.dtype == c.dtype == np.float32
        b = np.clip(np.floor((p - lo) / ext * r).astype(int), 0, r - 1)
        assert np.all(sig <= g[b[:, 2], b[:, 1], b[:, 0]])
        assert np.all(spread <= c[b[:, 2], b[:, 1], b[:, 0]] * (1 + 1e-5) + 1e-6)
        assert g.max() <= glob * 1.00001 and g.min() >= 0
    chromatic = form in ("grid3", "field3")
    assert (m.channel_range_grid(1).max() > 0) == chromatic
    assert m.channel_range_grid(1).max() <= 1.1 * spread.max() + 1e-6
    # the blocks are informative: at 16^3 most are well below the global maximum
    assert np.median(m.majorant_grid(16)) < 0.9 * g.max()


def test_traversal_updates_rebuild_state():
    s = mi.load_dict(scene({"type": "dvr", "sigma_t": grid(SIGMA1), "albedo": grid(ALBEDO3),
                            "emission": grid(EMISSION3)}))
    params = mi.traverse(s)
    assert {"med.sigma_t.data", "med.albedo.data", "med.emission.data", "med.scale"} <= set(params.keys())
    hg = mi.traverse(mi.load_dict(scene(CASES["sigma1_albedo3_hg"]() | {"type": "dvr"})))
    assert "med.phase_function.g" in hg.keys()
    m = [sh.interior_medium() for sh in s.shapes()][0]
    mei = dr.zeros(mi.MediumInteraction3f, 1)
    p = mi.Point3f(0.1, 0.2, 0.3)
    before = cols(m.eval_optical(p)[0])
    params["med.scale"] = mi.Float(3.0)
    params["med.emission.data"] = mi.TensorXf(np.full((6, 5, 4, 3), 0.25, np.float32))
    params.update()
    np.testing.assert_allclose(cols(m.eval_optical(p)[0]), 3 * before, rtol=1e-6)
    np.testing.assert_allclose(cols(m.eval_optical(p)[2]), 0.25, rtol=1e-6)
    np.testing.assert_allclose(m.get_majorant(mei)[0][0], 3 * np.float32(SIGMA1.max()), rtol=1e-6)
    np.testing.assert_allclose(m.majorant_grid(1).max(), 3 * SIGMA1.max(), rtol=1e-5)


def test_gradients_of_eval_optical_wrt_grid_and_tf_values():
    """Through mi.traverse + update: d(sum of weighted eval_optical)/d(values), against central FD."""
    w = mi.Color3f(0.3, -0.7, 1.1)
    _, pd = points(mi.load_dict({"type": "dvr", "sigma_t": grid(SIGMA1)}), 64, margin=0)

    def loss(m):
        s, a, e = m.eval_optical(pd)
        return dr.sum(dr.sum(w * (s + 2 * a * s + 0.5 * e), axis=None))

    tf = TF([0, 0.4, 1], [0.5, 3.0, 1.0], [0.2, 0.9, 0.5], [1, 0, 2], (0, 1))
    forms = {"sigma_t.data": {"sigma_t": grid(SIGMA1), "albedo": grid(ALBEDO3)},
             "albedo.data": {"sigma_t": grid(SIGMA1), "albedo": grid(ALBEDO3)},
             "transfer_function.tau": {"field": grid(RNG.random((6, 5, 4))), "transfer_function": tf.dumps()},
             "transfer_function.albedo": {"field": grid(RNG.random((6, 5, 4))), "transfer_function": tf.dumps()}}
    for key, props in forms.items():
        m = mi.load_dict(dict(props, type="dvr"))
        params = mi.traverse(m)
        value = params[key]
        dr.enable_grad(value)
        params.update()
        dr.backward(loss(m))
        grad = dr.grad(value).numpy().ravel()
        base = dr.detach(value).numpy().ravel().copy()
        h = 1e-2
        for i in RNG.choice(len(base), size=min(6, len(base)), replace=False):
            vals = []
            for sgn in (1, -1):
                v = base.copy()
                v[i] += sgn * h
                params[key] = mi.TensorXf(v.reshape(value.shape).astype(np.float32))
                params.update()
                vals.append(float(loss(m)[0]))
            fd = (vals[0] - vals[1]) / (2 * h)
            assert abs(grad[i] - fd) <= 2e-3 * max(1.0, abs(fd)), (key, i, grad[i], fd)
        assert np.abs(grad).max() > 1e-3, key


def make(**kw):
    props = mi.Properties("dvr")
    for k, v in kw.items():
        props[k] = mi.load_dict(v) if isinstance(v, dict) else v
    return DVRMedium(props)


def test_bad_input_errors(tmp_path):
    d = np.ones((3, 4, 5, 1))
    for value, rule in ((-2.0, "finite and >= 0"), (np.nan, "finite and >= 0"), (np.inf, "finite and >= 0")):
        bad = d.copy()
        bad[1, 2, 3, 0] = value
        with pytest.raises(InputError, match=r"parameter 'sigma_t' voxel \[z, y, x, c\] = \[1, 2, 3, 0\] is "
                                             + str(float(value)) + "; must be " + rule):
            make(sigma_t=grid(bad))
    alb = np.full((3, 4, 5, 3), 0.5)
    alb[2, 0, 1, 2] = 1.5
    with pytest.raises(InputError, match=r"'albedo' voxel \[z, y, x, c\] = \[2, 0, 1, 2\] is 1.5; must be in \[0, 1\]"):
        make(sigma_t=grid(d), albedo=grid(alb))
    em = np.zeros((3, 4, 5, 3))
    em[0, 0, 0, 1] = -1
    with pytest.raises(InputError, match=r"'emission' voxel \[z, y, x, c\] = \[0, 0, 0, 1\] is -1.0"):
        make(emission=grid(em))
    with pytest.raises(InputError, match=r"'albedo' = \[0.5, 1.25, 0.5\], channel 1, is 1.25"):
        make(albedo=mi.ScalarColor3d(0.5, 1.25, 0.5))
    with pytest.raises(InputError, match=r"'sigma_t' = \[-1.0, -1.0, -1.0\], channel 0, is -1.0"):
        make(sigma_t=-1.0)
    with pytest.raises(InputError, match="all grids must share one resolution and world box; parameter 'sigma_t' is "
                       r"\(5, 4, 3\) .* but parameter 'albedo' is \(6, 4, 3\)"):
        make(sigma_t=grid(d), albedo=grid(np.ones((3, 4, 6, 1)) * 0.5))
    with pytest.raises(InputError, match="all grids must share one resolution and world box"):
        make(sigma_t=grid(d), albedo=grid(d * 0.5, ODD))
    with pytest.raises(InputError, match="to_world is not an axis-aligned"):
        make(sigma_t=grid(RNG.random((3, 4, 5)), mi.ScalarTransform4f().rotate([0, 0, 1], 30)))
    with pytest.raises(InputError, match="'field' and 'transfer_function' together"):
        make(field=grid(d))
    with pytest.raises(InputError, match="'field' and 'transfer_function' together"):
        make(field=grid(d), transfer_function="bucky", sigma_t=1.0)
    with pytest.raises(InputError, match="parameter 'field' has 3 channels; need 1"):
        make(field=grid(alb * 0.1), transfer_function="bucky")
    with pytest.raises(InputError, match="parameter 'sigma_t' must be a gridvolume, a float or an rgb"):
        make(sigma_t={"type": "constvolume", "value": 1.0})
    with pytest.raises(InputError, match="nothere.json: cannot read transfer function"):
        make(field=grid(d), transfer_function=str(tmp_path / "nothere.json"))
    with pytest.raises(InputError, match=r"transfer_function \(JSON text\): field 'points': missing key"):
        make(field=grid(d), transfer_function='{"field_range": [0, 1]}')
    nan_field = d.copy()
    nan_field[0, 1, 2, 0] = np.nan
    with pytest.raises(InputError, match=r"'field' voxel \[z, y, x, c\] = \[0, 1, 2, 0\] is nan; must be finite"):
        make(field=grid(nan_field), transfer_function="bucky")
    # through the scene loader the message survives (Mitsuba wraps it in a RuntimeError)
    with pytest.raises(RuntimeError, match="InputError: dvr medium 'm': parameter 'sigma_t'"):
        mi.load_dict({"type": "scene", "m": {"type": "dvr", "sigma_t": -1.0}})


VARIANT_CHECK = """
import sys, numpy as np, optical_models as om
om.use(sys.argv[1])
import mitsuba as mi
sys.path.insert(0, sys.argv[2])
from helpers import medium_scene as scene, medium_grid as grid, SIGMA1, ALBEDO3
albedo = ALBEDO3[..., :1] if mi.is_spectral else ALBEDO3
imgs = [mi.render(mi.load_dict(scene({"type": t, "sigma_t": grid(SIGMA1), "albedo": grid(albedo)})), seed=1).numpy()
        for t in ("heterogeneous", "dvr")]
print("RESULT", float(np.abs(imgs[0] - imgs[1]).max()), float(imgs[0].mean()))
"""


@pytest.mark.parametrize("variant", ["llvm_ad_mono", "llvm_ad_spectral"])
def test_other_variants_match_heterogeneous(variant):
    """In a fresh process (the variant is global): volpath renders of dvr and heterogeneous agree."""
    import os
    import pathlib
    import subprocess
    import sys
    env = dict(os.environ, OPTICAL_MODELS_VARIANT=variant)
    out = subprocess.run([sys.executable, "-c", VARIANT_CHECK, variant, str(pathlib.Path(__file__).parent)],
                         capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    line = next(ln for ln in out.stdout.splitlines() if "RESULT" in ln)
    diff, mean = (float(v) for v in line.split("RESULT")[1].split())
    assert mean > 0.05 and diff <= 1e-5


@pytest.mark.slow
def test_eval_optical_timing_128():
    """16.7M points (256x256 rays x 256 steps, coherent) on a 128^3 grid, warm (compile excluded)."""
    n, r = 128, 256
    f = RNG.random((n, n, n)).astype(np.float32)
    media = {"field+tf": {"field": grid(f), "transfer_function": "bucky"},
             "grids 1+3+3": {"sigma_t": grid(f), "albedo": grid(RNG.random((n, n, n, 3))),
                             "emission": grid(RNG.random((n, n, n, 3)))}}
    i = np.arange(r * r)
    z = np.repeat((np.arange(r) + 0.5) / r, r * r)
    x, y = (np.tile((i % r + 0.5) / r, r) + 0.3 * z) % 1.0, np.tile((i // r + 0.5) / r, r)
    p = mi.Point3f(*(mi.Float((2 * a - 1).astype(np.float32)) for a in (x, y, z)))
    dr.eval(p)
    for name, props in media.items():
        m = mi.load_dict(dict(props, type="dvr", scale=255.0))
        times = []
        for _ in range(4):
            dr.sync_thread()
            t0 = time.perf_counter()
            s, a, e = m.eval_optical(p)
            dr.eval(s[0] + s[1] + s[2] + a[0] + a[1] + a[2] + e[0] + e[1] + e[2])
            dr.sync_thread()
            times.append(time.perf_counter() - t0)
        print("eval_optical %s: %.3f s warm (first %.3f s)" % (name, min(times[1:]), times[0]))
        assert min(times[1:]) < 0.5


# ---- issue 16: values that rendered NaN, Inf or negative images are refused at construction

def test_scale_and_value_types_refused():
    for scale in (float("nan"), 1e38, -2.0, float("inf")):
        with pytest.raises(InputError, match=r"parameter 'scale' is %s; must be finite and >= 0" % re.escape(repr(scale))):
            make(sigma_t=1.0, scale=scale)
    with pytest.raises(InputError, match="parameter 'scale' is 'abc'; must be a float"):
        make(sigma_t=1.0, scale="abc")
    with pytest.raises(InputError, match="parameter 'sigma_t' is 'abc'; must be a float, an rgb value or a volume"):
        make(sigma_t="abc")
    with pytest.raises(InputError, match=r"'sigma_t' voxel \[z, y, x, c\] = \[0, 0, 0, 0\] is 2.0; must be finite "
                                         r"and >= 0 \(at most MAX_VALUE = 1e\+15 / scale 1e\+15\)"):
        make(sigma_t=grid(np.full((2, 2, 2, 1), 2.0)), scale=1e15)
    with pytest.raises(InputError, match="'scale' 1e\\+15 times the transfer function's largest tau"):
        make(field=grid(np.ones((2, 2, 2, 1))), transfer_function=TF([0, 1], 10.0).dumps(), scale=1e15)
    assert make(sigma_t=1.0, scale=0.0) is not None   # scale 0: a transparent medium is valid
