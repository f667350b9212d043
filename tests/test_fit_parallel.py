"""Data-parallel fitting (``fit --workers``): the views split across Ray actors give the serial answers.

The reference is the one-process fit (``bridge.SceneRenderer``): each actor renders its views
with the same seeds, so images, J v and the dense Jacobian must be equal, and the summed loss
and gradients equal to 1e-5 relative (they differ only in the order of float32 sums). Renders
are 16x16, 4 views, an 8^3 grid, the deterministic emission-absorption march; Ray starts once.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mitsuba as mi
import optical_models as om
from optical_models import cluster
from optical_models.errors import InputError
from optical_models.fitting import fit as F
from optical_models.fitting import views as V
from optical_models.fitting.bridge import SceneRenderer
from optical_models.fitting.parallel import ViewPool, blocks
from helpers import same_render

SIZE, VIEWS, RTOL = 16, 4, 1e-5


@pytest.fixture(scope="module")
def ray_runtime():
    cluster.start()
    yield
    cluster.shutdown()


def problem(model="dvr_emission_absorption"):
    """(scene dict, sensor dicts, sigma_t key, initial values, targets) of a tiny extinction fit."""
    vol = om.default_volume().normalized()
    vol = dataclasses.replace(vol, data=vol.data[::4, ::4, ::4] * 0.3, spacing=(4.0, 4.0, 4.0))
    scene = om.scene_for_volume(vol, model=model, width=SIZE, height=SIZE, spp=1,
                                integrator_params={"rr_threshold": 0.0})
    sensors = V.orbit_sensor_dicts(vol, V.orbit_views(VIEWS), SIZE, SIZE, 1)
    loaded, loaded_sensors = V.load_views(scene, sensors)
    key, = F.resolve_keys(mi.traverse(loaded), ["sigma_t"])
    serial = SceneRenderer(loaded, [key], loaded_sensors)
    x = serial.values()
    rng = np.random.default_rng(7)
    truth = {key: x[key] * rng.uniform(0.5, 1.5, x[key].shape).astype(np.float32)}
    return scene, sensors, key, serial, x, serial.render(truth, 0)


XML = """<scene version="3.0.0">
  <integrator type="dvr_emission_absorption"><float name="rr_threshold" value="0"/></integrator>
  %s
  <shape type="cube">
    <bsdf type="null"/>
    <medium type="dvr" name="interior">
      <volume type="gridvolume" name="sigma_t"><string name="filename" value="tiny.vol"/></volume>
      <float name="albedo" value="0.8"/>
    </medium>
  </shape>
  <emitter type="constant"><rgb name="radiance" value="0.1"/></emitter>
</scene>"""
SENSOR = """<sensor type="perspective"><float name="fov" value="30"/>
    <transform name="to_world"><lookat origin="%s" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="%d"/><integer name="height" value="%d"/>
      <string name="pixel_format" value="rgb"/><rfilter type="box"/></film>
    <sampler type="independent"><integer name="sample_count" value="1"/></sampler></sensor>"""


def xml_problem(folder):
    """(XML path, sensor indices, ...) as ``problem``: an unnamed cube, so keys carry object ids."""
    rng = np.random.default_rng(5)
    om.save_volume(folder / "tiny.vol", om.Volume(rng.uniform(0.2, 1.0, (6, 6, 6)).astype(np.float32),
                                                  spacing=(2 / 6,) * 3, origin=(-1, -1, -1)))
    origins = [V.orbit_origin(np.zeros(3), np.sqrt(3), v) for v in V.orbit_views(VIEWS)]
    path = folder / "scene.xml"
    path.write_text(XML % "\n  ".join(SENSOR % (", ".join("%.6f" % c for c in o), SIZE, SIZE) for o in origins))
    loaded, loaded_sensors = V.load_views(str(path))
    key, = F.resolve_keys(mi.traverse(loaded), ["sigma_t"])
    assert key.startswith("object_")   # the case that needs the actors to find their own keys
    serial = SceneRenderer(loaded, [key], loaded_sensors)
    return str(path), list(range(VIEWS)), key, serial, serial.values(), serial.render(serial.values(), 0)


def position(serial, key):
    return list(mi.traverse(serial.scene).keys()).index(key)


def rel(a, b):
    return float(np.linalg.norm(np.ravel(a) - np.ravel(b)) / np.linalg.norm(np.ravel(b)))


def test_blocks_cover_the_views_and_refuse_more_workers_than_views():
    assert blocks(5, 2) == [(0, 3), (3, 2)]
    assert blocks(4, 4) == [(0, 1), (1, 1), (2, 1), (3, 1)]
    for bad in (0, True, 2.0):
        with pytest.raises(InputError, match="workers"):
            blocks(4, bad)
    with pytest.raises(InputError, match="5 workers for 4 views"):
        blocks(4, 5)


def test_workers_refuse_loaded_mitsuba_objects_in_one_line():
    scene, sensors, key, serial, x, target = problem()
    with pytest.raises(InputError, match="workers: the scene must be a dict or an XML path"):
        F.fit(mi.load_dict(scene), list(target), sensors, params={"sigma_t": None}, workers=2)
    with pytest.raises(InputError, match=r"workers: sensors\[0\] must be a dict"):
        F.fit(scene, list(target), serial.sensors, params={"sigma_t": None}, workers=2)


def test_pool_products_and_loss_gradient_equal_the_serial_ones(ray_runtime):
    scene, sensors, key, serial, x, target = problem()
    rng = np.random.default_rng(1)
    w = rng.normal(size=target.shape).astype(np.float32)
    v = {key: rng.normal(size=x[key].shape).astype(np.float32)}
    with ViewPool(scene, sensors, None, [key], [position(serial, key)], target, 0, 2) as pool:
        assert pool.blocks == [(0, 2), (2, 2)]
        assert same_render(pool.render(x, 3), serial.render(x, 3))
        assert same_render(pool.jvp(x, 3, v), serial.jvp(x, 3, v))
        assert rel(pool.vjp(x, 3, w)[key], serial.vjp(x, 3, w)[key]) < RTOL
        x_small = {key: x[key][:2, :2, :2]}   # a coarse level: 8 unknowns, 8 columns
        assert same_render(pool.jacobian(x_small, 3), serial.jacobian(x_small, 3))
        # the data term through JAX, as Run.objective uses it: one seed each, from 0
        for loss in ("l2", "l1"):
            rho = (lambda d: jnp.mean(d ** 2)) if loss == "l2" else (lambda d: jnp.mean(jnp.abs(d)))
            serial._next_seed = pool._next_seed = 0
            render = serial.jax_function()
            ls, gs = jax.value_and_grad(lambda y: rho(render(y) - target))({key: jnp.asarray(x[key])})
            lp, gp = jax.value_and_grad(pool.loss_function(loss))({key: jnp.asarray(x[key])})
            assert abs(float(lp) - float(ls)) <= RTOL * abs(float(ls)), loss
            assert rel(gp[key], gs[key]) < RTOL, loss
            assert np.linalg.norm(gs[key]) > 0


# the LM case takes 18-30 s at load 12-15 (the project's mark for slow); its pieces (images, J v,
# the dense Jacobian) are compared in the default suite above
@pytest.mark.parametrize("optimiser", ["lbfgs", pytest.param("lm", marks=pytest.mark.slow)])
def test_fit_with_two_workers_follows_the_serial_fit(ray_runtime, optimiser, tmp_path):
    """Same loss history (every evaluation), fitted values and render count as one process.

    L-BFGS on a scene XML (the actors load the file; its cube is unnamed) and the full grid;
    LM on the generated scene dict and a 2^3 grid (8 unknowns: the dense Jacobian, QR)."""
    scene, sensors, key, serial, x, target = problem() if optimiser == "lm" else xml_problem(tmp_path)
    start = np.full((2, 2, 2, 1), 0.05, np.float32) if optimiser == "lm" else np.full(x[key].shape, 0.3, np.float32)
    kwargs = dict(params={"sigma_t": start}, optimiser=optimiser, max_steps=2, progress=False)
    one = F.fit(scene, list(target), sensors, **kwargs)
    two = F.fit(scene, list(target), sensors, workers=2, **kwargs)
    assert two.final_loss < 0.8 * two.initial_loss   # the fits move: not two equal starting points
    assert len(two.history) == len(one.history)
    for a, b in zip(two.history, one.history):
        assert abs(a["loss"] - b["loss"]) <= RTOL * abs(b["loss"])
    (fitted_two,), (fitted_one,) = two.values.values(), one.values.values()   # an XML's keys change per load
    assert rel(fitted_two, fitted_one) < RTOL
    assert rel(two.images, one.images) < RTOL
    assert two.timings["renders"] == one.timings["renders"]   # no render more than in one process


def test_an_actor_that_cannot_build_its_scene_is_refused_in_one_line(ray_runtime, tmp_path):
    scene, sensors, key, serial, x, target = problem()
    missing = str(tmp_path / "gone.xml")   # the actor loads the scene itself
    with pytest.raises(InputError, match="gone.xml"):
        ViewPool(missing, [0], None, [key], [position(serial, key)], target[:1], 0, 1)


def _cli(argv):
    import argparse
    from optical_models.app.fit_cli import add_fit_parser
    parser = argparse.ArgumentParser()
    add_fit_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["fit"] + argv)
    return args.func(args)


def test_cli_workers_options_are_checked_before_any_work(tmp_path):
    path = tmp_path / "tiny.npy"
    np.save(path, np.full((4, 4, 4), 0.1, np.float32))
    out = str(tmp_path / "o")
    with pytest.raises(InputError, match="--address: does not apply without --workers"):
        _cli(["--volume", str(path), "--targets", "a.exr", "--address", "HOST:6379", "-o", out])
    with pytest.raises(InputError, match="--workers: does not apply to --render-targets"):
        _cli(["--volume", str(path), "--render-targets", "2", "--workers", "2", "-o", out])
    with pytest.raises(SystemExit):   # argparse: not a positive integer
        _cli(["--volume", str(path), "--targets", "a.exr", "--workers", "0", "-o", out])
    assert not (tmp_path / "o").exists()
