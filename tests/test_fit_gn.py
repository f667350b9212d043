"""Cheap Gauss-Newton steps: the one-wavefront bridge, the one-pass TF Jacobian, and the CGLS
and Cholesky solves of Levenberg-Marquardt.

The one-wavefront path (``fitting.wavefront``) is checked against Mitsuba's own per-view
``integrator.render`` / ``render_forward`` / ``render_backward`` (the bridge's per-view path) on
the same scenes and seeds; the one-pass Jacobian (``fitting.tf_jacobian``) against Dr.Jit's
forward mode, one J v per control point, and central finite differences; ``normal_cg`` and
``normal_cholesky`` against numpy's least-squares solution and the closed form of CG's first
iterate (the Cauchy step).
"""
import numpy as np
import pytest

import mitsuba as mi
from optical_models.fitting import fit as F
from optical_models.fitting import views as V
from optical_models.fitting.bridge import SceneRenderer
from optical_models.fitting.optimise import normal_cg, normal_cholesky
from helpers import same_render
from test_fit import grid_scene, tf_scene, two_views


@pytest.fixture(scope="module")
def tf_pair():
    scene, vol = tf_scene()
    keys = F.resolve_keys(mi.traverse(scene), ["tf.tau", "tf.emission"])
    sensors = two_views(vol, spp=2)
    return (SceneRenderer(scene, keys, sensors, wavefront=False), SceneRenderer(scene, keys, sensors), keys)


def test_one_wavefront_renders_and_derivatives_equal_the_per_view_ones(tf_pair):
    """Same rays, same sums: images, J v and J^T w agree to float32 rounding (measured 6e-8,
    7e-8 and 1.3e-5 relative on neghip at 32²; the reverse pass sums in another order)."""
    per_view, wavefront, keys = tf_pair
    assert per_view.wavefront is None and wavefront.wavefront is not None
    rng = np.random.default_rng(4)
    x = {k: v * np.float32(1.3) for k, v in per_view.values().items()}
    v = {k: rng.standard_normal(x[k].shape).astype(np.float32) for k in keys}
    w = rng.standard_normal(per_view.image_shape).astype(np.float32)
    for seed in (0, 7):
        img = per_view.render(x, seed)
        assert np.abs(wavefront.render(x, seed) - img).max() <= 1e-5 * np.abs(img).max()
        jv = per_view.jvp(x, seed, v)
        assert np.abs(wavefront.jvp(x, seed, v) - jv).max() <= 1e-5 * np.abs(jv).max()
        a, b = per_view.vjp(x, seed, w), wavefront.vjp(x, seed, w)
        for k in keys:
            assert np.abs(b[k] - a[k]).max() <= 1e-4 * np.abs(a[k]).max(), k
    # the primal kept for the derivative passes is that of the last (values, seed): a new point re-marches
    y = {k: x[k] * np.float32(0.7) for k in keys}
    assert np.abs(wavefront.jvp(y, 0, v) - per_view.jvp(y, 0, v)).max() <= 1e-5 * np.abs(jv).max()


def test_wavefront_follows_a_change_of_spp(tf_pair):
    """The rays and the kept primal are keyed by (seed, spp): fit()'s evaluation at eval_spp after
    training renders at another spp reshaped 2-spp rays as 4-spp ones (ValueError) before."""
    per_view, wavefront, keys = tf_pair
    x = per_view.values()
    wavefront.render(x, 3)
    try:
        for r in (per_view, wavefront):
            r.spp = 4
        img = per_view.render(x, 3)
        assert np.abs(wavefront.render(x, 3) - img).max() <= 1e-5 * np.abs(img).max()
    finally:
        for r in (per_view, wavefront):
            r.spp = 0


def test_channel_compressed_jacobian_equals_the_per_view_one():
    """One J v per control point (all RGB channels at once) gives every column exactly."""
    scene, vol = tf_scene()
    keys = F.resolve_keys(mi.traverse(scene), ["tf.emission"])
    per_view, wavefront = (SceneRenderer(scene, keys, two_views(vol), wavefront=w) for w in (False, True))
    x = per_view.values()
    n = per_view.renders
    dense = per_view.jacobian(x, 0)
    assert per_view.renders - n == 2 * dense.shape[0] * 2      # 2 views, primal + forward per column
    n = wavefront.renders
    compressed = wavefront.jacobian(x, 0)
    assert wavefront.renders - n <= 2 + 2 * dense.shape[0] // 3   # one primal, one pass per entry
    assert np.abs(compressed - dense).max() <= 1e-6 * np.abs(dense).max()


def test_scattering_and_jittered_models_keep_the_per_view_path():
    """Their march draws random numbers (light samples, jitter): one sampler for all the views'
    lanes would change the images, so they are not batched."""
    scene, vol = grid_scene("dvr_single_scatter")
    key = F.resolve_keys(mi.traverse(scene), ["sigma_t"])
    assert SceneRenderer(scene, key, two_views(vol)).wavefront is None
    jittered = mi.load_dict({"type": "dvr_emission_absorption", "jitter": True})
    assert SceneRenderer(scene, key, two_views(vol), integrator=jittered).wavefront is None
    assert SceneRenderer(scene, key, two_views(vol), integrator=mi.load_dict(
        {"type": "dvr_emission_absorption"})).wavefront is not None


def _least_squares(seed=0, m=40, n=6):
    import jax.numpy as jnp
    import lineax as lx
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((m, n)) * np.logspace(0, 1, n)
    b = rng.standard_normal(m)
    return a, b, lx.MatrixLinearOperator(jnp.asarray(a)), jnp.asarray(b)


def test_normal_cg_solves_least_squares_and_its_first_iterate_is_the_cauchy_step():
    import jax
    import lineax as lx
    with jax.enable_x64(True):
        a, b, op, vec = _least_squares()
        full = lx.linear_solve(op, vec, normal_cg(a.shape[1], rtol=1e-12)).value
        assert np.allclose(np.asarray(full), np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-8, atol=1e-10)
        g = a.T @ b
        cauchy = g * (g @ g) / np.sum((a @ g) ** 2)
        one = lx.linear_solve(op, vec, normal_cg(1)).value
        assert np.allclose(np.asarray(one), cauchy, rtol=1e-10)


def test_normal_cg_spends_k_products_each_way_for_k_iterations():
    """k iterations: k J v and k J^T w (lineax's Normal(CG) spends k + 1 of each)."""
    import jax
    import jax.numpy as jnp
    import lineax as lx
    a, b, _, vec = _least_squares(1)
    calls = {"mv": 0, "rmv": 0}

    def counted(name):
        return lambda: calls.__setitem__(name, calls[name] + 1)

    def mv(x):
        jax.debug.callback(counted("mv"))
        return jnp.asarray(a) @ x

    def rmv(y):
        jax.debug.callback(counted("rmv"))
        return jnp.asarray(a).T @ y
    op = lx.FunctionLinearOperator(mv, jax.ShapeDtypeStruct((a.shape[1],), jnp.float64))
    op_t = lx.FunctionLinearOperator(rmv, jax.ShapeDtypeStruct((a.shape[0],), jnp.float64))
    with jax.enable_x64(True):
        x, _, stats = normal_cg(3).compute(_Pair(op, op_t), vec, {})
        jax.effects_barrier()
        assert int(stats["num_steps"]) == 3 and calls == {"mv": 3, "rmv": 3}
        assert np.all(np.isfinite(np.asarray(x)))


class _Pair:
    """A linear operator (``mv``) with an explicitly given transpose (``transpose().mv``)."""

    def __init__(self, op, op_t):
        self.op, self.op_t = op, op_t

    def mv(self, x):
        return self.op.mv(x)

    def transpose(self):
        return _Pair(self.op_t, self.op)


def test_levenberg_marquardt_with_a_few_cg_iterations_fits_the_tf():
    """The 12 TF extinction values of test_fit's LM test with CGLS at 4 iterations per step
    (matrix-free: 5 J v + 4 J^T w per step) instead of the dense Jacobian. Over 9 runs, 15 steps
    took the loss from 5.0e-3 to 6.8e-8 ... 8.6e-8; the largest relative error (the weakly seen
    blue extinction of the densest point) was 0.024 ... 0.032 in the 4 runs that logged it (dense
    QR, test_fit: 1e-4 after 10 steps). The runs differ a little: the reverse pass's float atomics
    sum in a varying order. 5e-7 and 0.1 leave about 6x and 3x. (Before the bridge ran its host
    callbacks one at a time, about 1 run in 3 ended near 5e-6 and 0.2, with Dr.Jit on one thread
    too: most likely two callbacks at once on the shared scene; none did in 13 runs since.)"""
    scene, vol = tf_scene()
    sensors = two_views(vol)
    targets = list(V.render_views(scene, sensors))
    r = F.fit(scene, targets, sensors, params={"tf.tau": 0.05}, max_steps=15, lm_solver="cg", cg_steps=4,
              progress=False)
    key = F.resolve_keys(mi.traverse(scene), ["tf.tau"])[0]
    tau = np.ravel(r.values[key]).reshape(4, -1)
    assert r.final_loss < 5e-7 < r.initial_loss / 1e3
    assert np.abs(tau / np.array([0.02, 0.05, 0.1, 0.2])[:, None] - 1).max() < 0.1, tau


ONE_PASS_CASES = [   # model, quadrature, rr_threshold; finite differences where the render is smooth
    ("dvr_emission_absorption", "riemann", 0.0),
    ("dvr_emission_absorption", "exact", 0.0),
    ("dvr_emission_absorption", "linear", 0.0),
    ("dvr_emission_absorption", "exact", 0.5),    # Russian roulette on most steps (Tr / q)
    ("dvr_emission", "linear", 0.0),             # no attenuation
    ("dvr_absorption", "riemann", 0.0),          # no source: the emission columns are 0
]


@pytest.mark.parametrize("model,quadrature,rr", ONE_PASS_CASES)
def test_one_pass_jacobian_equals_forward_mode_and_finite_differences(model, quadrature, rr):
    """Every column of the TF's tau and emission from the primal march equals Dr.Jit's J v with a
    tangent of 1 on that control point (``jacobian``: the forward-mode replay, another pass), to
    1e-5 of the largest entry of tau's (emission's) columns: measured <= 5.3e-7 here (tau doubled:
    optical depths up to ~10 across the box, 0.8 per step), 2e-4 at neghip's opaque uniform start,
    where A and I B cancel in float32. The images are the plain render's to float rounding
    (same_render). Along a random direction the columns give central differences (step 1e-3 relative, float32 renders) to 1e-3
    of the largest entry (measured 4e-5 ... 1.2e-4) where the render is smooth (no roulette)."""
    scene, vol = tf_scene()
    keys = F.resolve_keys(mi.traverse(scene), ["tf.tau", "tf.emission"])
    integrator = mi.load_dict({"type": model, "quadrature": quadrature, "rr_threshold": rr})
    r = SceneRenderer(scene, keys, two_views(vol, spp=2), integrator=integrator)
    assert r.wavefront.probe() is not None
    x = r.values()
    x[keys[0]] = x[keys[0]] * np.float32(2)
    img, J = r.linearise(x, 5)
    assert same_render(img, r.render(x, 5))
    reference = r.jacobian(x, 5)
    assert J.shape == reference.shape == (24,) + r.image_shape
    for block in (slice(0, 12), slice(12, 24)):       # tau's columns, then the emission's
        peak = np.abs(reference[block]).max()
        err = np.abs(J[block] - reference[block]).max()
        assert (peak > 0) == (block.start == 0 or model != "dvr_absorption")
        assert err <= 1e-5 * peak, (err, peak)
    if rr:
        return
    rng = np.random.default_rng(6)
    v = {k: rng.standard_normal(x[k].shape).astype(np.float32) for k in keys}
    eps = 1e-3
    plus = r.render({k: x[k] * (1 + eps * v[k]) for k in keys}, 5)
    minus = r.render({k: x[k] * (1 - eps * v[k]) for k in keys}, 5)
    xv = np.concatenate([(x[k] * v[k]).ravel() for k in keys])
    jv = np.tensordot(xv, J, axes=1)
    fd = (plus - minus) / (2 * eps)
    assert np.abs(fd - jv).max() <= 1e-3 * np.abs(jv).max(), (np.abs(fd - jv).max(), np.abs(jv).max())


def test_one_pass_jacobian_applies_only_to_a_transfer_function():
    """Grids, scattering models and a TF key beside another parameter keep J v per unknown."""
    scene, vol = grid_scene()
    sensors = two_views(vol)
    assert SceneRenderer(scene, F.resolve_keys(mi.traverse(scene), ["sigma_t"]), sensors).wavefront.probe() is None
    scene, vol = tf_scene()
    keys = F.resolve_keys(mi.traverse(scene), ["tf.tau", "tf.albedo"])
    assert SceneRenderer(scene, keys, sensors).wavefront.probe() is None
    keys = F.resolve_keys(mi.traverse(scene), ["tf.emission"])
    assert SceneRenderer(scene, keys, sensors).wavefront.probe() is not None


def test_levenberg_marquardt_on_the_tf_renders_no_forward_pass(monkeypatch):
    """fit()'s default for 24 TF unknowns (dense Cholesky) takes every Jacobian from the primal
    march: no J v is rendered, the exact column norms included. 8 steps from half the truth: the
    loss went 0.0199 -> 3.93e-6 (5000x), the same to 5 digits as with lineax's QR on J v columns
    (one forward pass per control point); 1000x leaves 5x."""
    def refuse(*args):
        raise AssertionError("a J v was rendered")
    scene, vol = tf_scene()
    sensors = two_views(vol)
    targets = list(V.render_views(scene, sensors))
    keys = F.resolve_keys(mi.traverse(scene), ["tf.tau", "tf.emission"])
    truth = SceneRenderer(scene, keys, sensors).values()
    monkeypatch.setattr(SceneRenderer, "jvp", refuse)
    r = F.fit(scene, targets, sensors, params={k: v * 0.5 for k, v in truth.items()}, optimiser="lm",
              max_steps=8, progress=False)
    assert r.final_loss < r.initial_loss / 1000, (r.initial_loss, r.final_loss)


def test_normal_cholesky_solves_least_squares_and_its_transpose():
    import jax
    import lineax as lx
    with jax.enable_x64(True):
        a, b, op, vec = _least_squares(2)
        x = lx.linear_solve(op, vec, normal_cholesky()).value
        assert np.allclose(np.asarray(x), np.linalg.lstsq(a, b, rcond=None)[0], rtol=1e-9, atol=1e-12)
        solver = normal_cholesky()
        state, _ = solver.transpose(solver.init(op, {}), {})
        c = np.random.default_rng(3).standard_normal(a.shape[1])
        y = solver.compute(state, jax.numpy.asarray(c), {})[0]
        assert np.allclose(np.asarray(y), np.linalg.pinv(a).T @ c, rtol=1e-9, atol=1e-12)
