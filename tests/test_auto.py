"""dvr_auto on scenes whose right answer is known.

no emitters -> emission+absorption (exact); albedo 0 -> emission+absorption (exact);
thin low-albedo haze -> single scattering; dense cloud with albedo 0.99 -> multiple scattering.
Grid solvers: a homogeneous cube seen on a large film (Monte Carlo's cost grows with the pixels,
the solve's does not) -> discrete ordinates; the same cube on a small film, or a medium of random
voxels (structure the grid cannot hold) -> Monte Carlo.
"""
import mitsuba as mi
import numpy as np
import pytest

from integrators.auto import choose
from optical_models.errors import InputError
from optical_models.io.scenes import make_integrator

T = mi.ScalarTransform4f


def cube_scene(sigma_t, albedo, lights=True, size=16, sky=0.2, emission=0.05, medium=None):
    """The probes render at most 32 pixels on the long side, so a large ``size`` costs only the film."""
    scene = {
        "type": "scene",
        "integrator": {"type": "dvr_auto"},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}}},
        "box": {"type": "cube", "bsdf": {"type": "null"},
                "interior": medium or {"type": "dvr", "sigma_t": sigma_t, "albedo": albedo,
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


PROBE = dict(probe_size=16, probe_spp=16)      # small probes: the decisions below have wide margins


def test_large_film_picks_a_grid_solver():
    """A homogeneous cube (optical depth 4, albedo 0.9) on a 2048² film at tolerance 0.03: predicted
    S_N error 0.013-0.018 (single scattering 0.56), and with these probes Monte Carlo 1.5e4-2.7e4 s
    against 540-850 s for a solve + gather (probe seeds 0 and 5, auto_grid's costs of 7c34280, load
    ~4; 8e4-1e5 against 5e3-9e3 s with the costs before): a >= 20x margin."""
    c = choose(cube_scene(2.0, 0.9, size=2048, sky=0, emission=0), tolerance=0.03, **PROBE)
    assert c.model == "dvr_discrete_ordinates" and c.params["resolution"] in (16, 32), c
    assert c.costs[min(c.costs, key=c.costs.get)] < c.costs["dvr_multiple_mc"] and "predicted cost" in str(c), c


def test_thick_cells_keep_the_grid_solvers_out():
    """A cube of sigma_t 32 (cells of optical depth 4 at 16³, 2 at 32³) on the 2048² film at tolerance 0.1:
    S8's S_ms there is off by 0.19-0.58 of itself (benchmarks/grid_thick_cells.py), so the grid's
    predicted error (the thick-cell term of auto_grid: r 0.27-0.53) is above the tolerance and Monte Carlo
    is kept (S8 and S4 0.17 at 32³, 0.34 at 16³). Without that term S4 at 16³ is chosen, predicted 0.055."""
    c = choose(cube_scene(32.0, 0.9, size=2048, sky=0, emission=0), tolerance=0.1, **PROBE)
    grid = [k for k in c.estimates if "ordinates" in k]
    assert c.model == "dvr_multiple_mc" and grid and all(c.estimates[k] > 0.1 for k in grid), c


def test_small_film_keeps_monte_carlo():
    """The same cube on 16² at tolerance 0.1: the grid solvers are within it (0.018) but a solve
    (>= 3.1 s predicted) costs far more than Monte Carlo's 0.06-0.1 s (probe seeds 0 and 5)."""
    c = choose(cube_scene(2.0, 0.9, size=16, sky=0, emission=0), tolerance=0.1, **PROBE)
    assert c.model == "dvr_multiple_mc" and any("ordinates" in k for k in c.costs), c


def test_a_stalled_probe_render_does_not_flip_the_choice(monkeypatch):
    """The small-film case of test_small_film_keeps_monte_carlo with Monte Carlo's warm probe render
    stalled by 0.6 s (as another process can stall it on a shared machine): its predicted cost would
    then be ~3.5 s, above the grid's 3.1 s (one .ci/run saw the choice flip so); the probe takes the
    lesser of two warm renders, and the choice stays dvr_multiple_mc."""
    import time
    from integrators import auto
    calls, render = [], auto.mi.render

    def stalled(*args, **kwargs):
        calls.append(1)
        image = render(*args, **kwargs)
        if len(calls) == 2:                 # the first warm Monte Carlo probe render
            auto.dr.eval(image)
            time.sleep(0.6)
        return image
    monkeypatch.setattr(auto.mi, "render", stalled)
    c = choose(cube_scene(2.0, 0.9, size=16, sky=0, emission=0), tolerance=0.1, **PROBE)
    assert c.model == "dvr_multiple_mc", c


def test_structured_medium_keeps_monte_carlo():
    """Random voxels (64³, sigma_t uniform in [0, 4]) on a 2048² film: the structure the 16³/32³
    grid cannot hold puts every grid candidate's predicted error above 0.02 (measured 0.034-0.069
    with probe seeds 0 and 5; the homogeneous cube's are 0.013-0.018)."""
    rng = np.random.default_rng(1)
    grid = mi.VolumeGrid(rng.uniform(0, 4, (64, 64, 64, 1)).astype(np.float32))
    medium = {"type": "dvr", "albedo": 0.9, "sigma_t": {"type": "gridvolume", "grid": grid}}
    c = choose(cube_scene(2.0, 0.9, size=2048, sky=0, emission=0, medium=medium), tolerance=0.02, **PROBE)
    grid = [k for k in c.estimates if "ordinates" in k]
    assert c.model == "dvr_multiple_mc" and grid and all(c.estimates[k] > 0.02 for k in grid), c


def test_plugin_renders_and_logs_its_choice():
    scene = cube_scene(2.0, 0.0)
    image = np.array(mi.render(scene, spp=2))
    assert np.isfinite(image).all() and image.mean() > 0
    assert scene.integrator().last_choice.model == "dvr_emission_absorption"


@pytest.mark.parametrize("field,value,why", [("tolerance", -1.0, "a finite number > 0"),
                                             ("tolerance", float("nan"), "a finite number > 0"),
                                             ("tolerance", 0.0, "a finite number > 0"),
                                             ("probe_size", 0, "a whole number >= 1"),
                                             ("probe_spp", 2.5, "a whole number >= 1")])
def test_bad_parameters_refused_in_one_line(field, value, why):
    """Issue #16: tolerance -1/NaN and probe_size 0 are refused at construction, naming the value."""
    with pytest.raises(InputError) as e:
        make_integrator("dvr_auto", {field: value})
    msg = str(e.value)
    assert "\n" not in msg and "field '%s': %r must be %s" % (field, value, why) in msg, msg


def test_unknown_parameter_refused():
    with pytest.raises(InputError, match="unknown or inapplicable parameter 'probe_sz'.*tolerance, probe_size"):
        make_integrator("dvr_auto", {"probe_sz": 3})
