"""Gradients through the grid solves (dvr_zonal, dvr_discrete_ordinates, dvr_pn) vs finite differences.

The multiply scattered radiance L_ms is a JAX function of the medium (block average, solve,
extraction) joined to the render with dr.wrap; mi.render's adjoint (render_backward) and, for
P-N, forward mode (render_forward) must match central differences of the same deterministic
render (helpers.check_gradient: Σ w·image, 8x8, 1 spp, same seed; |AD - FD| <= 2e-2·|FD| + 2e-3
on the two largest entries; forward vs adjoint to 1e-3), for sigma_t and albedo. The medium is
the random 4³ dvr grid of test_ladder_gradients with extinction x3 (optical depth ~5 across),
albedo 0.2-0.9, solved on the tiny grid 2³ (resolution 4 earlier: AD within 2e-4 of FD for all
three solvers). With L_ms held constant the check fails (test_detached_solve_fails_the_check).

Cost: at this size the time is XLA compilation, not the solve: the adjoint runs op by op through
dr.wrap (~270 small compiles per solver), so XLA's optimisation passes are switched off (for the
whole suite, tests/conftest.py; S2 adjoint at resolution 2: 57 s -> 28 s), and each solver's albedo check reuses the ops
its sigma_t check compiled. Measured on the shared 2-core machine at load ~10 (five sessions):
P-N 111 s, S4 141 s, zonal 386 s; jitting the wrapped solve would compile it once.
"""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from optical_models.app.render import plugin_exists
from helpers import KEY, RES, check_gradient, grad_scene, grid, random_medium

SOLVERS = ["dvr_pn", "dvr_discrete_ordinates", "dvr_zonal"]


def solver_scene(name):
    if not plugin_exists(name):
        pytest.skip("%s not available" % name)
    return grad_scene({"type": name, "resolution": 2, "quadrature": "exact"}, random_medium(scale=3.0), env=False)


@pytest.mark.parametrize("name", SOLVERS)
def test_gradients_through_the_solve(name):
    scene = solver_scene(name)
    check_gradient(scene, KEY % "sigma_t", n_check=2, forward=False)
    check_gradient(scene, KEY % "albedo", n_check=2, forward=name == "dvr_pn")


def test_gradient_with_the_first_scattering_from_the_grid():
    """``direct = "grid"``: S_1 from the solve's uncollided light, so the albedo and extinction reach
    the light only through the solve (no shadow feelers); adjoint and forward mode still match finite
    differences (P1, the scene of test_gradients_through_the_solve)."""
    scene = grad_scene({"type": "dvr_pn", "resolution": 2, "quadrature": "exact", "direct": "grid"},
                       random_medium(scale=3.0), env=False)
    check_gradient(scene, KEY % "albedo", n_check=2)


def test_detached_solve_fails_the_check(monkeypatch):
    """The solve's share of the albedo gradient is large in this scene: without it (L_ms held
    constant) the adjoint misses the finite difference (by 24-43% at resolution 4)."""
    scene = solver_scene("dvr_pn")
    integ = scene.integrator()
    monkeypatch.setattr(integ, "attached_radiance", lambda scene: None)
    with pytest.raises(AssertionError):
        check_gradient(scene, KEY % "albedo", n_check=1, forward=False)
    params = mi.traverse(scene)
    assert not dr.grad_enabled(params[KEY % "albedo"])


def test_no_gradient_work_without_differentiated_media():
    """With no medium parameter differentiated, the march reads a plain (detached) L_ms."""
    scene = solver_scene("dvr_pn")
    integ = scene.integrator()
    params = mi.traverse(scene)
    dr.enable_grad(params["light.irradiance.value"])
    params.update()
    integ.render_backward(scene, params, mi.TensorXf(np.ones((RES, RES, 3), np.float32)), seed=1)
    assert not dr.grad_enabled(integ.radiance)
    assert np.isfinite(np.array(dr.grad(params["light.irradiance.value"]))).all()


@pytest.mark.slow
def test_anisotropic_gradient_through_the_first_moment():
    """HG 0.6: S4 stores the moments of L_ms to l = N/2 = 2 (9 per RGB channel) and the
    forward-peak light (one light x RGB: solvers.delta_m), 30 channels; the albedo gradient still
    matches finite differences (it lost the solve's share before parameter_state compared HG's g
    by value: every render re-solved and the attached copy was dropped)."""
    scene = grad_scene({"type": "dvr_discrete_ordinates", "resolution": 4, "quadrature": "exact"},
                       dict(random_medium(scale=3.0), phase={"type": "hg", "g": 0.6}), env=False)
    check_gradient(scene, KEY % "albedo", n_check=2)
    assert scene.integrator().radiance.shape[-1] == 9 * 3 + 3


def test_gradient_where_source_iteration_probes_its_contraction():
    """method 'auto' in a near-conservative medium (albedo 0.97-0.99, optical depth 3-6 per solver cell): the
    first 16 source iterations do not converge, so the solve measures its contraction again (two
    sweeps, ``ordinates._source_iteration``) while jax.vjp traces it; that measurement read a traced
    value and raised ConcretizationTypeError until it probed a detached copy."""
    rng = np.random.default_rng(1)
    medium = {"type": "dvr", "sigma_t": grid(rng.uniform(3, 6, (4, 4, 4, 1))),
              "albedo": grid(rng.uniform(0.97, 0.99, (4, 4, 4, 1))), "emission": grid(rng.uniform(0.1, 1, (4, 4, 4, 3)))}
    scene = grad_scene({"type": "dvr_discrete_ordinates", "order": 2, "resolution": 2, "quadrature": "exact",
                        "tol": 1e-5}, medium, env=False)
    check_gradient(scene, KEY % "albedo", n_check=1, forward=False)


def test_repeated_backward_renders_give_the_same_gradient():
    """Two render_backward calls with the parameters unchanged (two views of one fit step, say) give the
    same gradient (deterministic: same seed). Before, the final traversal through the solve cleared the
    AD edges from the medium's parameters to its lookups, and the second call returned zero (P1 at 2³,
    8x8, 1 spp: sum |grad| 5.07, then 0; dvr_single_scatter 1.40 twice)."""
    scene = solver_scene("dvr_pn")       # the scene (and compiled ops) of test_gradients_through_the_solve
    params = mi.traverse(scene)
    key = KEY % "sigma_t"
    weight = mi.TensorXf(np.random.default_rng(2).uniform(0, 1, (RES, RES, 3)).astype(np.float32))
    dr.enable_grad(params[key])
    params.update()
    grads = []
    for _ in range(2):
        scene.integrator().render_backward(scene, params, weight, seed=3, spp=1)
        grads.append(dr.grad(params[key]).numpy().ravel().copy())
        dr.set_grad(params[key], 0)
    assert np.abs(grads[0]).sum() > 0
    assert np.allclose(grads[1], grads[0], rtol=1e-5, atol=1e-7), np.abs(grads[1] - grads[0]).max()
