"""integrators.mc_adjoint: the decorrelated adjoint gives an unbiased gradient of an L2 loss.

Loss L = mean(E[I]^2) (target 0) of a random 4³ scattering medium (albedo 0.8, sun + sky), 8x8
at 1 spp. Its gradient along v is 2 mean(E[I] · E[dI/dv]). Reference: central differences of
mean(I^2) rendered at 4096 spp with common random numbers (the render's own estimate, no
adjoint; its bias Var/4096 is negligible). Estimator per seed: 2 mean(I_s · J_s'^T v) with the
primal I_s of seed s and the adjoint of seed s' (``render_backward``). With s' independent of s
(``DecorrelatedMC``) its mean matches the reference (z-test at helpers.Z_CRIT: false-failure rate
1e-3 / N_TESTS). Replaying the primal's own paths (plain dvr_multiple_mc, s' = s) averages to
d mean(E[I^2])/dv = the reference + d mean(Var I)/dv, which must miss the reference by more than
Z_CRIT standard errors (this is what makes the first check able to fail).
"""
import drjit as dr
import mitsuba as mi
import numpy as np

from helpers import Z_CRIT, box_scene, dvr

SEEDS = 192


def _scene():
    rng = np.random.default_rng(5)
    sigma = rng.uniform(0.5, 2.5, (4, 4, 4, 1)).astype(np.float32)
    sigma[0, 0, 0, 0] = 6.0                      # sets the single majorant cell; v = 0 there
    v = rng.uniform(0, 1, sigma.shape).astype(np.float32)
    v[0, 0, 0, 0] = 0
    light = {"type": "directional", "direction": [0.3, -1, -0.2], "irradiance": 2.0}
    scene = box_scene({"type": "dvr_multiple_mc"}, dvr(sigma, albedo=0.8), res=8, env=0.5, light=light,
                      view=1.2)
    return scene, sigma, v


def _integrators():
    from integrators.mc_adjoint import decorrelated
    params = dict(max_depth=-1, majorant_resolution=1)
    return decorrelated(**params), mi.load_dict(dict(type="dvr_multiple_mc", **params))


def _loss_gradients(integ, scene, key, v):
    params = mi.traverse(scene)
    out = []
    for s in range(SEEDS):
        s = dr.opaque(mi.UInt32, s)              # one kernel for every seed
        with dr.suspend_grad():
            image = np.array(integ.render(scene, seed=s, spp=1))
        dr.enable_grad(params[key])
        params.update()
        integ.render_backward(scene, params, mi.TensorXf(2 * image / image.size), seed=s, spp=1)
        out.append(float(np.sum(np.array(dr.grad(params[key])) * v)))
        dr.disable_grad(params[key])
        params.update()
    return np.array(out)


def test_decorrelated_adjoint_is_unbiased_for_the_l2_loss():
    scene, sigma, v = _scene()
    decorrelated, plain = _integrators()
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("sigma_t.data"))
    h, loss = 0.05, []
    for sign in (1, -1):
        params[key] = mi.TensorXf(sigma + sign * h * v)
        params.update()
        image = np.array(plain.render(scene, seed=99, spp=4096), np.float64)
        loss.append(np.mean(image ** 2))
    params[key] = mi.TensorXf(sigma)
    params.update()
    reference = (loss[0] - loss[1]) / (2 * h)
    g = _loss_gradients(decorrelated, scene, key, v)
    se = g.std(ddof=1) / np.sqrt(SEEDS)
    assert abs(reference) > 2 * Z_CRIT * se, (reference, se)
    assert abs(g.mean() - reference) < Z_CRIT * se, (g.mean(), reference, se)
