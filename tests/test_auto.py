"""dvr_auto on scenes whose right answer is known.

no emitters -> emission+absorption (exact); albedo 0 -> emission+absorption (exact);
thin low-albedo haze -> single scattering; dense cloud with albedo 0.99 -> multiple scattering.
"""
import mitsuba as mi
import numpy as np
import pytest

from integrators.auto import choose

T = mi.ScalarTransform4f


def cube_scene(sigma_t, albedo, lights=True, size=16, sky=0.2, emission=0.05):
    scene = {
        "type": "scene",
        "integrator": {"type": "dvr_auto"},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}}},
        "box": {"type": "cube", "bsdf": {"type": "null"},
                "interior": {"type": "dvr", "sigma_t": sigma_t, "albedo": albedo,
                             "emission": emission}},
    }
    if lights:
        scene["sun"] = {"type": "directional", "direction": [0.3, -1, -0.4], "irradiance": 2.0}
        if sky:
            scene["sky"] = {"type": "constant", "radiance": sky}
    return mi.load_dict(scene)


def test_no_emitters_is_emission_absorption():
    c = choose(cube_scene(2.0, 0.9, lights=False))
    assert c.model == "dvr_emission_absorption" and "no emitters" in c.reason


def test_albedo_zero_is_emission_absorption():
    c = choose(cube_scene(2.0, 0.0))
    assert c.model == "dvr_emission_absorption" and "albedo 0" in c.reason


def test_thin_haze_is_single_scattering():
    # sunlit haze of optical depth ~0.1 against a black sky: single scattering is the whole
    # image, so emission+absorption is far off, and multiple scattering adds ~a*tau << 1%
    c = choose(cube_scene(0.05, 0.1, sky=0, emission=0), tolerance=0.01)
    assert c.model == "dvr_single_scatter", c


def test_dense_cloud_is_multiple_scattering():
    c = choose(cube_scene(5.0, 0.99), tolerance=0.01)
    assert c.model == "dvr_multiple_mc", c


def test_plugin_renders_and_logs_its_choice():
    scene = cube_scene(2.0, 0.0)
    image = np.array(mi.render(scene, spp=2))
    assert np.isfinite(image).all() and image.mean() > 0
    assert scene.integrator().last_choice.model == "dvr_emission_absorption"
