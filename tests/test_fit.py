"""Inverse rendering: the JAX <-> Dr.Jit bridge's derivatives and the fit API / CLI.

Derivative checks run the deterministic ray marchers with rr_threshold=0 and a
fixed seed, so the render is a smooth deterministic function of the
parameters: central differences (step 1e-2 along a random direction, float32
renders) must match the adjoint to 2%, and <w, J v> must equal <J^T w, v> to
1e-4 (forward vs reverse mode of the same Dr.Jit programme).
"""
import argparse
import dataclasses
import json
import os
import signal
import threading

import numpy as np
import pytest

import mitsuba as mi
import optical_models as om
from optical_models.app.fit_cli import add_fit_parser
from optical_models.fitting import fit as F
from optical_models.fitting import views as V
from optical_models.fitting.bridge import SceneRenderer
from optical_models.errors import InputError

SIZE = 16
FD_RTOL = 0.02


def tiny_volume():
    vol = om.default_volume().normalized()
    return dataclasses.replace(vol, data=vol.data[::4, ::4, ::4] * 0.3, spacing=(4.0, 4.0, 4.0))


def grid_scene(model="dvr_emission_absorption", phase=None):
    vol = tiny_volume()
    rng = np.random.default_rng(3)
    d = om.scene_for_volume(vol, model=model, width=SIZE, height=SIZE, spp=1,
                            integrator_params={"rr_threshold": 0.0})
    med = d["volume_box"]["interior"]
    for name, lo, hi in (("albedo", 0.3, 0.9), ("emission", 0.2, 1.0)):
        data = rng.uniform(lo, hi, vol.data.shape).astype(np.float32)
        med[name] = dataclasses.replace(vol, data=data).to_mitsuba()
    if phase:
        med["phase"] = phase
    return mi.load_dict(d), vol


def tf_scene():
    vol = tiny_volume()
    tf = om.TransferFunction([0.0, 0.1, 0.2, 0.3], tau=[0.02, 0.05, 0.1, 0.2],
                             albedo=0.5, emission=[[0.2, 0.3, 1.0], [0.5, 0.5, 0.5], [1.0, 0.6, 0.2], [1, 1, 1]],
                             field_range=(0.0, 0.3))
    d = om.scene_for_volume(vol, transfer_function=tf, model="dvr_emission_absorption",
                            width=SIZE, height=SIZE, spp=1, integrator_params={"rr_threshold": 0.0})
    return mi.load_dict(d), vol


def two_views(vol, spp=1):
    return V.orbit_sensors(vol, V.orbit_views(2), SIZE, SIZE, spp)


CASES = {
    "sigma_t grid": (lambda: grid_scene(), "sigma_t"),
    "albedo grid": (lambda: grid_scene("dvr_single_scatter"), "albedo"),
    "emission grid": (lambda: grid_scene(), "emission"),
    "tf control values": (tf_scene, "tf.tau"),
    "tf emission values": (tf_scene, "tf.emission"),
    "hg g": (lambda: grid_scene("dvr_single_scatter", {"type": "hg", "g": 0.3}), "g"),
}
@pytest.fixture(params=sorted(CASES))
def case(request):
    make, name = CASES[request.param]
    scene, vol = make()
    key, = F.resolve_keys(mi.traverse(scene), [name])
    renderer = SceneRenderer(scene, [key], two_views(vol))
    return renderer, key


def test_finite_differences_match_the_bridge_gradient(case):
    import jax
    import jax.numpy as jnp
    renderer, key = case
    rng = np.random.default_rng(0)
    x0 = renderer.values()
    v = rng.standard_normal(x0[key].shape).astype(np.float32)
    if key.endswith(".g"):
        v = np.ones_like(v)
    w = rng.standard_normal(renderer.image_shape).astype(np.float32)
    f = renderer.jax_function()
    grad = jax.grad(lambda x: jnp.sum(f(x) * w))({key: jnp.asarray(x0[key])})[key]
    adjoint = float(np.sum(np.asarray(grad) * v))
    eps = 1e-2 * max(1.0, float(np.abs(x0[key]).max()))
    plus = renderer.render({key: x0[key] + eps * v}, 0)
    minus = renderer.render({key: x0[key] - eps * v}, 0)
    fd = float(np.sum((plus - minus) * w)) / (2 * eps)
    assert abs(fd) > 1e-3, "the parameter does not change the image"
    assert adjoint == pytest.approx(fd, rel=FD_RTOL)


def test_bridge_forward_and_reverse_modes_are_transposes():
    import jax
    import jax.numpy as jnp
    scene, vol = grid_scene()
    keys = F.resolve_keys(mi.traverse(scene), ["sigma_t", "emission"])
    renderer = SceneRenderer(scene, keys, two_views(vol))
    rng = np.random.default_rng(1)
    x = {k: jnp.asarray(v) for k, v in renderer.values().items()}
    v = {k: jnp.asarray(rng.standard_normal(x[k].shape), jnp.float32) for k in keys}
    w = jnp.asarray(rng.standard_normal(renderer.image_shape), jnp.float32)
    f = renderer.jax_function()
    _, jv = jax.jvp(f, (x,), (v,))
    _, pullback = jax.vjp(f, x)
    (jtw,) = pullback(w)
    lhs = float(jnp.sum(w * jv))
    rhs = float(sum(jnp.sum(jtw[k] * v[k]) for k in keys))
    assert lhs == pytest.approx(rhs, rel=1e-4)


def test_dense_jacobian_matches_forward_mode():
    """The dense Jacobian (Levenberg-Marquardt's 'qr' solve) applied to v equals J v, to 1e-5."""
    import jax
    import jax.numpy as jnp
    scene, vol = tf_scene()
    keys = F.resolve_keys(mi.traverse(scene), ["tf.tau"])
    renderer = SceneRenderer(scene, keys, two_views(vol))
    rng = np.random.default_rng(2)
    x = {k: jnp.asarray(v) for k, v in renderer.values().items()}
    v = {k: jnp.asarray(rng.standard_normal(x[k].shape), jnp.float32) for k in keys}
    _, dense = jax.jvp(renderer.jax_function(dense=True), (x,), (v,))
    _, matrix_free = jax.jvp(renderer.jax_function(), (x,), (v,))
    scale = float(jnp.max(jnp.abs(matrix_free)))
    assert scale > 0 and float(jnp.max(jnp.abs(dense - matrix_free))) < 1e-5 * scale


def _targets(scene, sensors):
    return list(V.render_views(scene, sensors))


def _relative_error(x, truth):
    x, truth = np.ravel(x), np.ravel(truth)
    return float(np.linalg.norm(x - truth) / np.linalg.norm(truth))


def test_small_fit_moves_the_extinction_grid_towards_the_truth():
    """L-BFGS on the 8³ extinction grid from 2 views (16², noise-free targets of the true grid).
    Two views of 512 voxels leave a null space, so the grid is not recovered exactly: the relative
    error ||x - truth|| / ||truth|| measured 0.828 at the start (constant 0.05), 0.479 after these 15
    steps and 0.397 after 40 (commit 242d643); 0.5 is what 15 steps honestly reach."""
    scene, vol = grid_scene()
    sensors = two_views(vol)
    targets = _targets(scene, sensors)
    key = F.resolve_keys(mi.traverse(scene), ["sigma_t"])[0]
    truth = np.array(mi.traverse(scene)[key])
    held = V.orbit_sensors(vol, V.held_out_view(2), SIZE, SIZE, 1)[0]
    held_target = V.render_views(scene, [held])[0]
    r = F.fit(scene, targets, sensors, params={"sigma_t": 0.05}, max_steps=15, optimiser="lbfgs",
              held_out=(held, held_target), progress=False)
    assert r.final_loss < r.initial_loss / 10
    assert r.optimiser == "lbfgs" and not r.stochastic
    assert r.values[key].shape == (8, 8, 8, 1)
    assert _relative_error(np.full_like(truth, 0.05), truth) > 0.8
    assert _relative_error(r.values[key], truth) < 0.5
    assert np.isfinite(r.held_out["psnr_db"]) and r.history


def test_levenberg_marquardt_recovers_the_tf():
    """The 4 x RGB extinction control values of the transfer function from 0.05 everywhere: the
    truth (0.02, 0.05, 0.1, 0.2) is identifiable from 2 views, and LM converges quadratically.
    Largest relative error measured (commit 242d643): 17% after 5 steps, 9.2% after 6, 5.5% after
    7, 9.8e-5 after 10, 1e-6 (float32 renders) after 20; 1e-3 leaves 10x to the 10-step value."""
    scene, vol = tf_scene()
    sensors = two_views(vol)
    targets = _targets(scene, sensors)
    r = F.fit(scene, targets, sensors, params={"tf.tau": 0.05}, max_steps=10, progress=False)
    assert r.optimiser == "lm"                     # 12 unknowns: Levenberg-Marquardt by default
    assert r.final_loss < r.initial_loss / 10
    key = F.resolve_keys(mi.traverse(scene), ["tf.tau"])[0]
    tau = np.ravel(r.values[key]).reshape(4, -1)
    truth = np.array([0.02, 0.05, 0.1, 0.2])[:, None]
    assert np.abs(tau / truth - 1).max() < 1e-3, tau


def test_levenberg_marquardt_recovers_the_phase_asymmetry():
    """Henyey-Greenstein g of the single-scattering grid scene from g = 0 (truth 0.3): measured
    (commit 242d643) 0.2395 after 5 steps and 0.29999998 after 10; 1e-4 is far above that floor
    (float32 renders) and far below the 5-step error."""
    scene, vol = grid_scene("dvr_single_scatter", {"type": "hg", "g": 0.3})
    sensors = two_views(vol)
    targets = _targets(scene, sensors)
    r = F.fit(scene, targets, sensors, params={"g": 0.0}, max_steps=10, progress=False)
    assert r.optimiser == "lm"
    g = float(np.ravel(r.values[F.resolve_keys(mi.traverse(scene), ["g"])[0]])[0])
    assert abs(g - 0.3) < 1e-4, g


@pytest.mark.parametrize("render_full_grid", [False, True])
def test_coarse_to_fine_ends_at_the_full_grid(render_full_grid):
    vol = tiny_volume()
    scene = mi.load_dict(om.scene_for_volume(vol, width=SIZE, height=SIZE, spp=1))
    sensors = two_views(vol)
    key = "volume_box.interior_medium.sigma_t.data"
    seen, rates = [], []
    original, make = SceneRenderer.set, F.make_solver
    SceneRenderer.set = lambda self, values: (seen.append(np.shape(values[key])), original(self, values))[1]
    F.make_solver = lambda optimiser, rate, *a: (rates.append(rate), make(optimiser, rate, *a))[1]
    try:
        r = F.fit(scene, _targets(scene, sensors), sensors, params={"sigma_t": 0.05}, coarse_to_fine=[4],
                  max_steps=3, optimiser="adam", progress=False, render_full_grid=render_full_grid,
                  learning_rate=[0.2, 0.05])
    finally:
        SceneRenderer.set, F.make_solver = original, make
    assert rates == [0.2, 0.05]   # one Adam rate per level, the full grid last
    assert [lv[key] for lv in r.levels] == [[4, 4, 4, 1], [8, 8, 8, 1]]
    assert r.values[key].shape == (8, 8, 8, 1)
    # rendered at each level's resolution, or always at the full one (upsampled in JAX)
    assert ((4, 4, 4, 1) in seen) != render_full_grid and r.final_loss < r.initial_loss


def test_monte_carlo_models_default_to_adam():
    mc = mi.load_dict({"type": "dvr_multiple_mc"})
    assert F.is_monte_carlo(mc)
    assert not F.is_monte_carlo(mi.load_dict({"type": "dvr_emission_absorption"}))
    assert F.is_monte_carlo(mi.load_dict({"type": "dvr_emission_absorption", "jitter": True}))


def test_ctrl_c_stops_and_keeps_the_best_result():
    scene, vol = grid_scene()
    sensors = two_views(vol)
    targets = _targets(scene, sensors)
    timer = threading.Timer(3.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        r = F.fit(scene, targets, sensors, params={"sigma_t": 0.05}, max_steps=10000, progress=False)
    finally:
        timer.cancel()
    assert r.interrupted and r.timings["steps"] < 10000
    assert r.final_loss <= r.initial_loss
    assert all(np.all(np.isfinite(v)) for v in r.values.values())


# -- bad input: one-line InputError before any work ------------------------------------------
def _bad(**kw):
    scene, vol = grid_scene()
    sensors = two_views(vol)
    args = dict(targets=[np.zeros((SIZE, SIZE, 3), np.float32)] * 2, sensors=sensors, params={"sigma_t": 0.1})
    args.update(kw)
    with pytest.raises(InputError) as e:
        F.fit(scene, args.pop("targets"), args.pop("sensors"), progress=False, **args)
    assert "\n" not in str(e.value)
    return str(e.value)


def test_bad_target_size():
    msg = _bad(targets=[np.zeros((SIZE, SIZE, 3), np.float32), np.zeros((8, SIZE, 3), np.float32)])
    assert "targets[1]" in msg and "16x8" in msg


def test_bad_non_finite_pixels():
    t = np.zeros((SIZE, SIZE, 3), np.float32)
    t[3, 5, 1] = np.nan
    msg = _bad(targets=[np.zeros_like(t), t])
    assert "non-finite" in msg and "(3, 5)" in msg


def test_bad_sensor_count():
    assert "1 images but 2 sensors" in _bad(targets=[np.zeros((SIZE, SIZE, 3), np.float32)])


def test_bad_parameter_name():
    assert "'sigma_z'" in _bad(params={"sigma_z": 1.0})


def test_bad_options():
    assert "optimiser 'sgd'" in _bad(optimiser="sgd")
    assert "not differentiable" in _bad(model="volpath")
    assert "lm_solver 'lu'" in _bad(optimiser="lm", lm_solver="lu")
    assert "learning_rate: 2 rates for 1 coarse-to-fine levels" in _bad(optimiser="adam", learning_rate=[0.1, 0.2])


# -- the command line -------------------------------------------------------------------------
def _cli(argv):
    parser = argparse.ArgumentParser()
    add_fit_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["fit"] + argv)
    return args.func(args)


def test_cli_renders_targets_then_fits_and_writes_every_output(tmp_path):
    vol = tiny_volume()
    path = tmp_path / "tiny.vol"
    om.save_volume(path, vol)
    t = tmp_path / "targets"
    assert _cli([ "--volume", str(path), "--render-targets", "2", "--size", "16", "--spp", "1",
                 "-o", str(t)]) == 0
    out = tmp_path / "fit"
    targets = [str(t / "target_00.exr"), str(t / "target_01.exr")]
    assert _cli(["--volume", str(path), "--targets", *targets, "--held-out", str(t / "held_out.exr"),
                 "--fit", "sigma_t", "--init", "sigma_t=0.05", "--steps", "4", "--spp", "1", "-q",
                 "-o", str(out)]) == 0
    summary = json.loads((out / "fit.json").read_text())
    assert summary["final_loss"] < summary["initial_loss"] and summary["held_out"]["psnr_db"] > 0
    fitted = om.load_volume(out / "fitted_sigma_t.vol")
    assert fitted.data.shape == vol.data.shape and np.allclose(fitted.bbox, vol.bbox)
    for name in ("loss.json", "loss.png", "fit_vs_target_00.png", "fit_vs_target_01.png", "held_out_fitted.png"):
        assert (out / name).is_file()


def test_cli_bad_inputs(tmp_path):
    vol = tiny_volume()
    path = tmp_path / "tiny.vol"
    om.save_volume(path, vol)
    with pytest.raises(InputError, match="not found"):
        _cli(["--volume", str(path), "--targets", str(tmp_path / "missing.exr"), "-o", str(tmp_path / "o")])
    with pytest.raises(InputError, match="NAME=NUMBER"):
        _cli(["--volume", str(path), "--targets", "a.exr", "--init", "sigma_t=x", "-o", str(tmp_path / "o")])
    with pytest.raises(InputError, match="SCENE.xml or --volume"):
        _cli(["--targets", "a.exr", "-o", str(tmp_path / "o")])
