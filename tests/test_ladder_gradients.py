"""Gradients of the ladder (path-replay adjoint and forward mode) vs central finite differences.

Loss = Σ w·image for a fixed random weight image w, 8x8 pixels, 1 spp with
the same seed for the adjoint and the FD renders (render_backward /
render(seed) share ray positions). Tolerance: |AD - FD| <= 2e-2·|FD| + 2e-3
(float32 FD with eps = 1e-2 has ~1e-4 absolute error) on the 4 largest
gradient entries. Memory: the adjoint's peak RSS must not grow with the
number of steps (64 vs 1024 steps, separate processes, < 10% growth + 64 MiB).
"""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import optical_models as om
from benchmarks.adjoint_memory import adjoint_peak_rss
from helpers import KEY, RES, check_gradient, grad_scene, grid, random_medium


@pytest.mark.parametrize("quadrature", ["riemann", "exact", "linear"])
@pytest.mark.parametrize("rung,param", [("dvr_emission_absorption", "sigma_t"),
                                        ("dvr_emission_absorption", "emission"),
                                        ("dvr_emission", "emission"),
                                        ("dvr_absorption", "sigma_t")])
def test_grid_gradients(rung, param, quadrature):
    scene = grad_scene({"type": rung, "quadrature": quadrature}, random_medium(), light=False)
    check_gradient(scene, KEY % param)


@pytest.mark.parametrize("shadows,mode", [(True, "exact"), (False, "exact"), (True, "cache")])
@pytest.mark.parametrize("param", ["sigma_t", "albedo"])
def test_single_scatter_gradients(param, shadows, mode):
    """Through the shadow feelers too (exact); the cache's T_light is constant in gradients, so
    with shadow_mode='cache' only albedo (which the cache does not depend on) is checked. One
    directional light and no environment: the light sample is deterministic, so the linear rule's
    replay (which re-evaluates the step start with fresh random numbers) reproduces the primal."""
    if mode == "cache" and param == "sigma_t":
        pytest.skip("the light cache is detached: gradients do not flow through cached shadows")
    scene = grad_scene({"type": "dvr_single_scatter", "quadrature": "linear", "shadows": shadows,
                        "shadow_mode": mode}, random_medium(), env=False)
    check_gradient(scene, KEY % param, n_check=3)


def test_mitsuba_heterogeneous_gradient():
    scene = grad_scene({"type": "dvr_absorption", "quadrature": "exact"}, random_medium("heterogeneous"),
                       light=False)
    check_gradient(scene, KEY % "sigma_t")


def test_transfer_function_gradient(data_dir):
    """Field (bucky, downsampled to 8³) + transfer function: gradient w.r.t. its tau control values."""
    vol = om.load_volume(str(data_dir / "bucky_32x32x32_uint8.raw"))
    field = vol.data.reshape(8, 4, 8, 4, 8, 4).mean(axis=(1, 3, 5))
    tf = om.TransferFunction(x=[0, 60, 140, 255], tau=[0.0, 0.6, 1.5, 2.5], albedo=0.7,
                             emission=[[0, 0, 0], [0.2, 0.4, 1.0], [1.0, 0.6, 0.2], [1, 1, 1]],
                             field_range=(0, 255))
    med = {"type": "dvr", "field": grid(field), "transfer_function": tf.dumps()}
    scene = grad_scene({"type": "dvr_emission_absorption", "quadrature": "linear"}, med, light=False)
    key = next(k for k in mi.traverse(scene).keys() if k.endswith("transfer_function.tau"))
    check_gradient(scene, key, n_check=3)


@pytest.mark.parametrize("scale", [1e-9, 1e6])
@pytest.mark.parametrize("quadrature", ["riemann", "exact", "linear"])
def test_extreme_tau_gradients_finite(scale, quadrature):
    scene = grad_scene({"type": "dvr_single_scatter", "quadrature": quadrature}, random_medium(scale=scale))
    params = mi.traverse(scene)
    for key in (KEY % "sigma_t", KEY % "albedo", KEY % "emission"):
        dr.enable_grad(params[key])
    params.update()
    scene.integrator().render_backward(scene, params, mi.TensorXf(np.ones((RES, RES, 3), np.float32)), seed=1)
    for key in (KEY % "sigma_t", KEY % "albedo", KEY % "emission"):
        assert np.all(np.isfinite(dr.grad(params[key]).numpy())), key


def test_adjoint_memory_constant_in_steps():
    """Peak RSS of a backward render (8x8 px, 64 spp) with ~64 vs ~1024 steps per ray."""
    few, many = adjoint_peak_rss(64), adjoint_peak_rss(1024)
    assert many <= 1.1 * few + 64, (few, many)


@pytest.mark.parametrize("rung,param", [("dvr_absorption", "sigma_t"), ("dvr_single_scatter", "sigma_t"),
                                        ("dvr_single_scatter", "albedo")])
def test_gradients_with_a_lit_surface(rung, param):
    """A diffuse floor under the medium, lit by a directional light whose shadow feelers cross the
    medium (surfaces=lit): the gradient also flows through the floor's shadow (its adjoint is
    replayed like a source's feeler). Same tolerance as above."""
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": rung, "rr_threshold": 0.0, "step_size": 0.1, "quadrature": "exact"},
        "sensor": {"type": "perspective", "fov": 50,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[1, 2, 5], target=[0, -0.5, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 1}},
        "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": random_medium()},
        "floor": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": 0.6},
                  "to_world": mi.ScalarTransform4f().translate([0, -1.5, 0]).rotate([1, 0, 0], -90).scale(4)},
        "light": {"type": "directional", "direction": [0.3, -1, -0.2], "irradiance": 2.0}})
    check_gradient(scene, KEY % param, n_check=3)
