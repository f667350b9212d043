"""The staged transfer-function fit (``optical_models.fitting.tf_fit``, fit's ``optimiser='tf'``).

A generic start (issue 17: tau = 1 and emission = 0.5 at every control point, opaque across the
volume) must give back the TF the targets were rendered with: the scale search, the continuation
over control points and the variable-projection LM, with no tuning. The scene is test_fit's
tiny volume (8^3, 4 control points, 24 unknowns) at 16^2 from 4 views, one sample per pixel (the
targets' own pixel positions, so the problem has an exact zero-residual solution).
"""
import dataclasses

import numpy as np
import pytest

import mitsuba as mi
import optical_models as om
from optical_models.errors import InputError
from optical_models.fitting import fit as F
from optical_models.fitting import tf_fit
from optical_models.fitting import views as V

SIZE = 16
TAU = [0.0, 0.02, 0.1, 0.2]   # the background (field 0) is transparent, as in every preset
EMISSION = [[0.2, 0.3, 1.0], [0.5, 0.5, 0.5], [1.0, 0.6, 0.2], [1.0, 1.0, 1.0]]


def tiny_volume():
    vol = om.default_volume().normalized()
    return dataclasses.replace(vol, data=vol.data[::4, ::4, ::4] * 0.3, spacing=(4.0, 4.0, 4.0))


def scene_of(vol, tau=TAU, emission=EMISSION):
    tf = om.TransferFunction([0.0, 0.05, 0.15, 0.3], tau=tau, albedo=0.5, emission=emission,
                             field_range=(0.0, 0.3))
    return mi.load_dict(om.scene_for_volume(vol, transfer_function=tf, model="dvr_emission_absorption",
                                            width=SIZE, height=SIZE, spp=1,
                                            integrator_params={"rr_threshold": 0.0}))


def test_generic_start_recovers_the_transfer_function():
    """From tau = 1, emission = 0.5 (optical depth ~45 across the volume; loss 0.055), measured at
    the commit that added this test (load ~7 on 2 cores): the staged fit reached a held-out PSNR of
    128.8 dB in 11 steps (3.4 s; grey tau at 2, 3 and 4 control points, then RGB tau), the
    background's tau 1.7e-7, every other tau within 3.6e-5 and every emission within 4.4e-5 (relative).
    Plain Levenberg-Marquardt (``optimiser='lm'``, fit's default for 24 unknowns before ``tf``) from
    the same start: 76.2 dB after 30 steps (177 s at load ~12), tau off by up to 1.5%.
    The bounds (1e-3 relative, 60 dB) are far above the first's floor and below the second."""
    vol = tiny_volume()
    sensors = V.orbit_sensors(vol, V.orbit_views(4), SIZE, SIZE, 1)
    held = V.orbit_sensors(vol, V.held_out_view(4), SIZE, SIZE, 1)[0]
    truth = scene_of(vol)
    targets = list(V.render_views(truth, sensors))
    held_target = V.render_views(truth, [held])[0]
    r = F.fit(scene_of(vol), targets, sensors, params={"tf.tau": 1.0, "tf.emission": 0.5},
              held_out=(held, held_target), progress=False)
    assert r.optimiser == "tf"                       # chosen without being asked for
    assert [lv[next(iter(lv))][0] for lv in r.levels] == [2, 3, 4, 4]   # grey tau at 2, 3, 4 points, then RGB tau
    assert r.final_loss < 1e-6 * r.initial_loss
    tau_key, em_key = (F.resolve_keys(mi.traverse(truth), [n])[0] for n in ("tf.tau", "tf.emission"))
    tau, em = r.values[tau_key], r.values[em_key]
    assert np.all(np.abs(tau[0]) < 1e-4), tau       # the transparent background is reached exactly
    assert np.abs(tau[1:] / np.array(TAU)[1:, None] - 1).max() < 1e-3, tau
    # the emission of a point is seen where tau > 0 next to it: all four points here
    assert np.abs(em / np.array(EMISSION) - 1).max() < 1e-3, em
    assert r.held_out["psnr_db"] > 60


def test_coarse_levels_nest_and_interpolate_exactly():
    """A level's TF evaluated at the next level's points and interpolated there is the same function:
    the control points nest, and the hat functions reproduce piecewise-linear data exactly."""
    x = np.array([0.0, 20.0, 60.0, 128.0, 200.0, 255.0])
    levels = tf_fit.nested_levels(len(x))
    assert levels == [[0, 5], [0, 2, 5], [0, 1, 2, 3, 4, 5]]
    u = np.random.default_rng(0).uniform(0, 1, (2, 3))
    coarse = tf_fit.prolongation(x, levels[0]) @ u
    for finer in levels[1:]:
        fine = tf_fit.prolongation(x, finer) @ coarse[finer]
        assert np.allclose(fine, coarse, atol=1e-12)
    assert np.allclose(coarse, u[0] + (x[:, None] / 255.0) * (u[1] - u[0]))


def test_tf_optimiser_is_refused_where_it_does_not_apply():
    vol = tiny_volume()
    sensors = V.orbit_sensors(vol, V.orbit_views(2), SIZE, SIZE, 1)
    scene = scene_of(vol)
    targets = list(V.render_views(scene, sensors))
    with pytest.raises(InputError, match="optimiser 'tf'"):
        F.fit(scene, targets, sensors, params={"tf.tau": None}, optimiser="tf", progress=False)
    with pytest.raises(InputError, match="optimiser 'tf'"):
        F.fit(scene, targets, sensors, params={"tf.tau": None, "tf.emission": None}, optimiser="tf",
              loss="l1", progress=False)


def test_one_pass_columns_give_the_same_fit_as_renders_and_jvps(monkeypatch):
    """The emission basis and Kaufman's Jacobian from one march each (``SceneRenderer.columns``,
    the one-pass Jacobian of ``fitting.tf_jacobian``) against today's path of m + 1 renders and
    1 + m J v (``SceneRenderer.ONE_PASS = False``): the same fit. Measured at the commit that added
    this test, from test_generic_start's start (4 views at 16², 1 spp): the same 16 evaluations over
    the same levels, every loss within 3.7e-9 of the initial loss (relative 8.6e-7 down to 1e-6 of
    it), 132 view renders against 448; the bounds are 1e-7 and 1e-4."""
    from optical_models.fitting.bridge import SceneRenderer
    vol = tiny_volume()
    sensors = V.orbit_sensors(vol, V.orbit_views(4), SIZE, SIZE, 1)
    targets = list(V.render_views(scene_of(vol), sensors))
    runs = {}
    for one_pass in (True, False):
        monkeypatch.setattr(SceneRenderer, "ONE_PASS", one_pass)
        r = F.fit(scene_of(vol), targets, sensors, params={"tf.tau": 1.0, "tf.emission": 0.5}, progress=False)
        runs[one_pass] = (np.array([h["loss"] for h in r.history]), [h["level"] for h in r.history],
                          r.timings["renders"])
    (new, new_levels, new_renders), (old, old_levels, old_renders) = runs[True], runs[False]
    assert new_levels == old_levels
    assert np.abs(new - old).max() < 1e-7 * old[0], np.c_[new, old]
    big = old > 1e-6 * old[0]
    assert np.abs(new[big] / old[big] - 1).max() < 1e-4, np.c_[new, old]
    assert new_renders < old_renders / 3, (new_renders, old_renders)
