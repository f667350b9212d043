"""Batch renders on Ray (app/batch.py, optical_models/cluster.py) through the CLI's main(argv).

One local Ray for the module. Images are 16x16 at 2 spp; a task's image must equal the serial
render of the same scene, sensor and seed to 1e-5, whichever worker made it.
"""
import os
import pathlib

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

SCENE = """<scene version="3.0.0">
  <default name="sigma" value="1"/>
  <integrator type="volpath"><integer name="max_depth" value="2"/></integrator>
  <sensor type="perspective">
    <transform name="to_world"><lookat origin="1,1,4" target="0,0,0" up="0,1,0"/></transform>
    <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/></film>
    <sampler type="independent"><integer name="sample_count" value="2"/></sampler>
  </sensor>
  <emitter type="constant"/>
  <shape type="sphere"><bsdf type="null"/>
    <medium type="homogeneous" name="interior"><float name="sigma_t" value="$sigma"/></medium></shape>
</scene>"""


@pytest.fixture(scope="module")
def ray_running():
    import optical_models as om
    from optical_models import cluster
    om.use()
    cluster.start()
    yield
    cluster.shutdown()


def cli(capfd, *args):
    """(exit code, stdout lines, stderr lines) of main(argv) in this process (file descriptors captured)."""
    from optical_models.app.cli import main
    code = main([str(a) for a in args])
    out, err = capfd.readouterr()
    return code, out.splitlines(), [line for line in err.splitlines() if line.strip()]


def scene(tmp_path, name, text=SCENE):
    path = tmp_path / name
    path.write_text(text)
    return path


def read(path):
    from optical_models.io.imageio import read_image
    return read_image(path)


def test_orbit_is_the_same_for_one_and_two_workers_and_equals_the_serial_render(tmp_path, capfd, ray_running):
    import mitsuba as mi
    from optical_models.app import render
    from optical_models.app.scene import scene_for_volume
    from optical_models.fitting.views import orbit_sensors, orbit_views
    from optical_models.io.volumes import load_volume
    from optical_models.physics.transfer import TransferFunction
    volume = ROOT / "optical_models" / "data" / "bucky_32x32x32_uint8.nhdr"
    images = {}
    for workers in (1, 2):
        code, out, err = cli(capfd, "render", "--volume", volume, "--width", 16, "--height", 16, "--spp", 2,
                             "--views", 4, "--workers", workers, "-q", "-o", "%s/w%d/" % (tmp_path, workers))
        assert code == 0 and err == [], (code, err)   # nothing from Ray on the terminal
        assert len(out) == 1 and out[0].startswith("wrote 4 of 4 images to %s/w%d (%d worker"
                                                   % (tmp_path, workers, workers)), out
        names = sorted(p.name for p in (tmp_path / ("w%d" % workers)).iterdir())
        assert names == ["view_%03d.exr" % i for i in range(4)]
        images[workers] = [read(tmp_path / ("w%d" % workers) / n) for n in names]
    vol = load_volume(volume)
    tf = TransferFunction.for_volume(vol)   # what render --volume uses without --transfer-function
    serial = mi.load_dict(scene_for_volume(vol, transfer_function=tf, width=16, height=16, spp=2))
    for i, sensor in enumerate(orbit_sensors(vol, orbit_views(4), 16, 16, 2)):
        expected, _ = render.render(serial, spp=2, seed=0, progress=False, sensor=sensor)
        np.testing.assert_allclose(images[1][i], expected, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(images[2][i], expected, rtol=1e-5, atol=1e-6)
    assert min(np.abs(images[1][0] - images[1][i]).max() for i in (1, 2, 3)) > 1e-2   # four different views


def test_scene_list_and_sweep_are_named_as_documented_and_equal_single_renders(tmp_path, capfd, ray_running):
    a, b = scene(tmp_path, "a.xml"), scene(tmp_path, "b.xml", SCENE.replace("1,1,4", "-1,1,4"))
    code, out, err = cli(capfd, "render", a, b, "--workers", 2, "-q", "-o", "%s/list/" % tmp_path)
    assert code == 0 and err == [], err
    assert sorted(os.listdir(tmp_path / "list")) == ["a.exr", "b.exr"]
    code, out, err = cli(capfd, "render", a, "-D", "sigma=0.25,4", "--workers", 2, "-q", "-o", "%s/sweep/" % tmp_path)
    assert code == 0 and err == [], err
    assert sorted(os.listdir(tmp_path / "sweep")) == ["sigma-0.25.exr", "sigma-4.exr"]
    for path, args in ((tmp_path / "list" / "b.exr", [b]), (tmp_path / "sweep" / "sigma-4.exr", [a, "-D", "sigma=4"])):
        single = tmp_path / ("single_" + path.name)
        assert cli(capfd, "render", *args, "-q", "-o", single)[0] == 0
        np.testing.assert_allclose(read(path), read(single), rtol=1e-5, atol=1e-6)
    thin, thick = read(tmp_path / "sweep" / "sigma-0.25.exr"), read(tmp_path / "sweep" / "sigma-4.exr")
    assert thick.mean() < thin.mean()   # the swept value reached the scene: a thicker sphere hides more sky


def test_a_failing_scene_is_reported_by_name_and_the_others_are_written(tmp_path, capfd, ray_running):
    good = scene(tmp_path, "good.xml")
    bad = scene(tmp_path, "bad.xml", SCENE.replace('value="$sigma"', 'value="-1"'))
    code, out, err = cli(capfd, "render", good, bad, "-q", "-o", "%s/out/" % tmp_path)
    assert code == 2, (code, out, err)
    assert len(err) == 1 and err[0].startswith("optical-models: error: bad: ") and "bad.xml" in err[0], err
    assert out[0].startswith("wrote 1 of 2 images")
    assert sorted(os.listdir(tmp_path / "out")) == ["good.exr"]


def test_tasks_are_retried_except_on_bad_input(tmp_path, ray_running):
    from optical_models import cluster
    from optical_models.errors import InputError

    def flaky(path, fails, bad=False):   # nested: Ray pickles it by value (workers cannot import tests/)
        """Fails its first ``fails`` runs (counted in a file); returns the runs it took and Dr.Jit's threads."""
        import drjit as dr
        with open(path, "a") as f:
            f.write("x")
        runs = len(pathlib.Path(path).read_text())
        if runs <= fails:
            raise (InputError if bad else RuntimeError)("flaky run %d" % runs)
        return runs, dr.thread_count()
    results, failures = cluster.run_tasks(flaky, {"once": dict(path=str(tmp_path / "once"), fails=1),
                                                  "twice": dict(path=str(tmp_path / "twice"), fails=2),
                                                  "input": dict(path=str(tmp_path / "input"), fails=1, bad=True)},
                                          workers=2, retries=1, progress=False)
    share = max(1, int(cluster.cpus() / 2))   # each of 2 workers: its half of the cores (1 thread on 2 cores)
    assert results == {"once": (2, share)}, failures
    assert not failures["twice"].bad_input and failures["twice"] == "RuntimeError: flaky run 2"
    assert failures["input"].bad_input and failures["input"] == "flaky run 1"
    assert (tmp_path / "input").read_text() == "x"   # bad input is not run again


def test_an_address_where_no_ray_answers_is_one_line_and_exit_2(tmp_path, capfd):
    import socket
    with socket.socket() as s:   # a local port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code, out, err = cli(capfd, "render", scene(tmp_path, "s.xml"), "--address", "127.0.0.1:%d" % port,
                         "-o", "%s/out/" % tmp_path)
    assert code == 2 and len(err) == 1, (code, err)
    assert "--address 127.0.0.1:%d: no Ray cluster answers there" % port in err[0]
    assert not (tmp_path / "out").exists()


def test_names_of_a_two_parameter_sweep_an_orbit_of_two_scenes_and_collisions():
    from optical_models.app import batch
    sweep = batch.plan({"s": {"xml": "/x/s.xml"}}, {"sigma": "0.5,2", "g": "0,0.5", "res": "16"})
    assert list(sweep) == ["sigma-0.5_g-0", "sigma-0.5_g-0.5", "sigma-2_g-0", "sigma-2_g-0.5"]
    assert sweep["sigma-2_g-0.5"]["scene"]["defines"] == {"sigma": "2", "g": "0.5", "res": "16"}
    orbit = batch.plan({"a": {"xml": "/a.xml"}, "b": {"xml": "/b.xml"}}, {}, views=2)
    assert list(orbit) == ["a_view_000", "a_view_001", "b_view_000", "b_view_001"]
    assert orbit["a_view_001"]["view"] == orbit["b_view_001"]["view"] != orbit["a_view_000"]["view"]
    assert list(batch.plan({"s": {"xml": "/s.xml"}}, {"path": "a/b,a_b"})) == ["000_path-a_b", "001_path-a_b"]


def test_a_batch_render_into_an_image_name_is_refused_before_any_work(tmp_path, capfd):
    code, out, err = cli(capfd, "render", scene(tmp_path, "s.xml"), "--views", 2, "-o", tmp_path / "out.exr")
    assert code == 2 and len(err) == 1 and "out.exr: a batch render" in err[0] and "give -o DIR/" in err[0], err
    assert sorted(os.listdir(tmp_path)) == ["s.xml"]


def test_an_orbit_of_a_scene_xml_frames_its_bounding_box_at_its_film_size(tmp_path, capfd, ray_running):
    from types import SimpleNamespace
    from optical_models.app import render
    from optical_models.fitting.views import orbit_sensors, orbit_views
    xml = scene(tmp_path, "s.xml")
    code, out, err = cli(capfd, "render", xml, "--views", 2, "-q", "-o", "%s/orbit/" % tmp_path)
    assert code == 0 and err == [], err
    assert sorted(os.listdir(tmp_path / "orbit")) == ["view_000.exr", "view_001.exr"]
    serial = render.load_scene(xml)
    box = SimpleNamespace(bbox=(list(serial.bbox().min), list(serial.bbox().max)))
    for i, sensor in enumerate(orbit_sensors(box, orbit_views(2), 16, 16, 2)):
        expected, _ = render.render(serial, seed=0, progress=False, sensor=sensor)
        np.testing.assert_allclose(read(tmp_path / "orbit" / ("view_%03d.exr" % i)), expected, rtol=1e-5, atol=1e-6)
