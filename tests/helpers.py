"""Scenes, grids and checks shared by several test modules (tests import this, never each other).

Ladder scenes (``grid``, ``dvr``, ``box_scene``, ``render``, ``ladder``), the random 4³ gradient scene
and its finite-difference check (``grad_scene``, ``random_medium``, ``check_gradient``), and the
medium tests' grids and volpath scene (``medium_grid``, ``medium_scene``, ``SIGMA1`` ...).
"""
import drjit as dr
import mitsuba as mi
import numpy as np
from scipy.stats import norm, t as t_dist

T = mi.ScalarTransform4f


def grid(values, lo=(-1, -1, -1), hi=(1, 1, 1)):
    """gridvolume over the box [lo, hi] from a [z, y, x] (or [z, y, x, C]) array or a constant."""
    a = np.asarray(values, np.float32)
    if a.ndim == 0:
        a = np.full((2, 2, 2, 1), a, np.float32)
    elif a.ndim == 1:
        a = np.broadcast_to(a, (2, 2, 2, a.shape[0])).copy()
    elif a.ndim == 3:
        a = a[..., None]
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return {"type": "gridvolume", "data": mi.TensorXf(a),
            "to_world": T().translate(lo.tolist()).scale((hi - lo).tolist())}


def dvr(sigma_t, albedo=0.5, emission=0.0, lo=(-1, -1, -1), hi=(1, 1, 1), **extra):
    m = {"type": "dvr", "sigma_t": grid(sigma_t, lo, hi), "albedo": albedo, "emission": emission}
    m.update(extra)
    return m


def box_scene(integrator, medium, res=8, lo=(-1, -1, -1), hi=(1, 1, 1), env=1.0, light=None,
              view=0.25, origin=(0, 0, 4), direction=(0, 0, -1), sensor_medium=False, spp=1,
              extra_shapes=None):
    """An orthographic camera looking along ``direction`` at a null-BSDF box holding ``medium``."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    o = np.asarray(origin, float)
    sensor = {"type": "orthographic",
              "to_world": T().look_at(origin=o.tolist(), target=(o + direction).tolist(),
                                      up=[0, 1, 0] if abs(direction[1]) < 0.9 else [1, 0, 0]).scale([view, view, 1]),
              "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"},
                       "pixel_format": "rgb"},
              "sampler": {"type": "independent", "sample_count": spp}}
    medium = dict(medium, id="med")
    if sensor_medium:
        sensor["medium"] = {"type": "ref", "id": "med"}
        sensor["near_clip"] = 1e-6
    d = {"type": "scene", "integrator": integrator, "sensor": sensor,
         "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": medium,
                 "to_world": T().translate(((lo + hi) / 2).tolist()).scale(((hi - lo) / 2).tolist())}}
    if env is not None:
        d["env"] = {"type": "constant", "radiance": {"type": "rgb", "value": np.broadcast_to(env, 3).tolist()}}
    if light is not None:
        d["light"] = light
    d.update(extra_shapes or {})
    return mi.load_dict(d)


def render(scene, spp=1, seed=0):
    return np.array(mi.render(scene, spp=spp, seed=seed), np.float64)


def same_render(a, b, rtol=1e-5):
    """Two renders of one seed agree to float rounding. Not bit for bit: Dr.Jit's LLVM threads add the
    film's splats (and reductions) in the order they finish, so on a machine with many threads the same
    seed differs in the last bits (measured: 1.8e-7 on an 8x8 film at 16 threads, 0 at 2). Another seed
    or another split of the samples differs by the Monte Carlo noise, orders of magnitude more."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= rtol * max(np.abs(a).max(), 1e-30)))


def ladder(name, **params):
    return dict({"type": name, "rr_threshold": 0.0}, **params)


# ------------------------------------------------------------------ gradients
RES = 8


def grad_scene(integrator, medium, light=True, env=True):
    d = {"type": "scene", "integrator": dict({"rr_threshold": 0.0, "step_size": 0.1}, **integrator),
         "sensor": {"type": "perspective", "fov": 40,
                    "to_world": T().look_at(origin=[1, 2, 5], target=[0, 0, 0], up=[0, 1, 0]),
                    "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent", "sample_count": 1}},
         "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": medium}}
    if env:
        d["env"] = {"type": "constant", "radiance": 0.5}
    if light:
        d["light"] = {"type": "directional", "direction": [0.3, -1, -0.2], "irradiance": 2.0}
    return mi.load_dict(d)


def random_medium(kind="dvr", scale=1.0):
    rng = np.random.default_rng(1)
    st = rng.uniform(0.2, 1.5, (4, 4, 4, 1)) * scale
    if kind == "heterogeneous":
        return {"type": "heterogeneous", "sigma_t": grid(st), "albedo": grid(rng.uniform(0.2, 0.9, (4, 4, 4, 1)))}
    return {"type": "dvr", "sigma_t": grid(st), "albedo": grid(rng.uniform(0.2, 0.9, (4, 4, 4, 1))),
            "emission": grid(rng.uniform(0.1, 1, (4, 4, 4, 3)))}


def check_gradient(scene, key, n_check=4, forward=True):
    integ = scene.integrator()
    params = mi.traverse(scene)
    w = mi.TensorXf(np.random.default_rng(2).uniform(0, 1, (RES, RES, 3)).astype(np.float32))
    x0 = np.array(params[key].numpy() if hasattr(params[key], "numpy") else params[key], np.float32)
    dr.enable_grad(params[key])
    params.update()
    integ.render_backward(scene, params, w, seed=3, spp=1)
    g = dr.grad(params[key]).numpy().ravel()
    dr.disable_grad(params[key])
    assert np.all(np.isfinite(g))
    x = x0.ravel()
    top = np.argsort(-np.abs(g))[:n_check]
    for i in top:
        vals = []
        for s in (1, -1):
            xx = x.copy()
            xx[i] += s * 1e-2
            params[key] = type(params[key])(xx.reshape(x0.shape))
            params.update()
            vals.append(dr.sum(w.array * integ.render(scene, seed=3, spp=1).array)[0])
        fd = (vals[0] - vals[1]) / 2e-2
        assert abs(g[i] - fd) <= 2e-2 * abs(fd) + 2e-3, (key, i, g[i], fd)
    params[key] = type(params[key])(x0)
    params.update()
    if forward:
        dr.enable_grad(params[key])
        params.update()
        tangent = np.zeros_like(x)
        tangent[top[0]] = 1
        dr.set_grad(params[key], type(params[key])(tangent.reshape(x0.shape)))
        gi = integ.render_forward(scene, params, seed=3, spp=1)
        fwd = dr.sum(w.array * gi.array)[0]
        dr.disable_grad(params[key])
        assert abs(fwd - g[top[0]]) <= 1e-3 * abs(g[top[0]]) + 1e-5, (fwd, g[top[0]])


KEY = "box.interior_medium.%s.data"


# ------------------------------------------------------------------ dvr medium vs heterogeneous
MEDIUM_RNG = np.random.default_rng(11)   # test_medium's stream: the draws below come first
CUBE = mi.ScalarTransform4f().translate([-1, -1, -1]).scale([2, 2, 2])     # exactly the [-1, 1]^3 cube
ODD = mi.ScalarTransform4f().translate([-0.9, -1.1, -1.3]).scale([1.7, 2.3, 2.9])


def medium_grid(data, to_world=CUBE):
    return {"type": "gridvolume", "data": mi.TensorXf(np.asarray(data, np.float32)), "to_world": to_world}


SIGMA1 = MEDIUM_RNG.random((6, 5, 4, 1)) * 2
SIGMA3 = MEDIUM_RNG.random((6, 5, 4, 3)) * 2
ALBEDO3 = MEDIUM_RNG.random((6, 5, 4, 3))
EMISSION3 = MEDIUM_RNG.random((6, 5, 4, 3))


def medium_scene(medium, integrator="volpath", depth=3, spp=8):
    return {"type": "scene",
            "integrator": {"type": integrator, "max_depth": depth},
            "sensor": {"type": "perspective", "fov": 40,
                       "to_world": mi.ScalarTransform4f().look_at([0, 0.5, 5], [0, 0, 0], [0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
                       "sampler": {"type": "independent", "sample_count": spp}},
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": [0.8, 0.9, 1.0]}},
            "sun": {"type": "directional", "direction": [0.3, -1, -0.2],
                    "irradiance": {"type": "rgb", "value": [3, 2.5, 2]}},
            "med": medium,
            "cube": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "med"}}}


# ---------------------------------------------------------------- Monte Carlo statistics and scenes
# Bonferroni over all z- and t-tests of test_multiple_mc*.py (<= N_TESTS) at an overall false-failure rate
# of 1e-3: |z| < Z_CRIT; a paired t-test over n seeds uses t_crit(n) at the same per-test rate.
N_TESTS = 400
Z_CRIT = float(norm.isf(1e-3 / N_TESTS / 2))      # 4.71


def t_crit(n):
    """Two-sided critical value of a t-test over n paired samples at the per-test rate."""
    return float(t_dist.isf(1e-3 / N_TESTS / 2, n - 1))


def mc_batches(scene, integrator, spp, K, seed0):
    imgs = [np.array(mi.render(scene, integrator=integrator, spp=spp, seed=seed0 + k), np.float64)[..., :3]
            for k in range(K)]
    return np.stack(imgs)                      # [K, H, W, 3]


def z_tests(a, b, tile=8):
    """z of image means and tile means (per channel) from per-pixel sample variances."""
    ma, mb = a.mean(0), b.mean(0)
    va, vb = a.var(0, ddof=1) / len(a), b.var(0, ddof=1) / len(b)
    H, W, _ = ma.shape
    zs = []
    regions = [(slice(None), slice(None))] + [(slice(i, i + tile), slice(j, j + tile))
                                               for i in range(0, H, tile) for j in range(0, W, tile)]
    for r in regions:
        n = ma[r].shape[0] * ma[r].shape[1]
        d = ma[r].mean((0, 1)) - mb[r].mean((0, 1))
        s = np.sqrt((va[r].sum((0, 1)) + vb[r].sum((0, 1))) / n ** 2)
        zs.append(np.where(s > 0, d / np.maximum(s, 1e-30), 0.0))
    return np.array(zs)


def mc_scene(medium, size=16, sky=0.4, sun=3.0, camera=None, extra=None):
    d = {"type": "scene",
         "sensor": camera or {"type": "perspective", "fov": 35,
                              "to_world": mi.ScalarTransform4f().look_at([0.3, -4.2, 1.0], [0, 0, 0], [0, 0, 1]),
                              "film": {"type": "hdrfilm", "width": size, "height": size,
                                       "rfilter": {"type": "box"}},
                              "sampler": {"type": "independent"}},
         "sky": {"type": "constant", "radiance": sky},
         "sun": {"type": "directional", "direction": [0.4, 0.6, -1.0], "irradiance": sun}}
    if medium is not None:
        d["box"] = {"type": "cube", "bsdf": {"type": "null"}, "interior": medium}
    d.update(extra or {})
    return mi.load_dict(d)


def hetero_medium(sigma_t, albedo=0.9, g=0.3):
    return {"type": "heterogeneous", "scale": 1.0, "albedo": albedo, "phase": {"type": "hg", "g": g},
            "sigma_t": {"type": "gridvolume", "data": mi.TensorXf(np.asarray(sigma_t, np.float32)),
                        "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2)}}


def ad_fd(scene, integ, suffix, v, h, seeds, spp=16, fd_too=True):
    """Per seed: (AD, FD) of d(mean image)/d(params[key]) along v (FD empty unless fd_too)."""
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith(suffix))
    base = np.array(params[key])
    w = mi.TensorXf(np.full((8, 8, 3), 1 / 192, np.float32))
    ad, fd = [], []
    for s in seeds:
        vals = []
        for sign in ((1, -1) if fd_too else ()):
            params[key] = mi.TensorXf(base + sign * h * v)
            params.update()
            vals.append(np.array(integ.render(scene, seed=s, spp=spp), np.float64).mean())
        if fd_too:
            fd.append((vals[0] - vals[1]) / (2 * h))
        params[key] = mi.TensorXf(base)
        dr.enable_grad(params[key])
        params.update()
        integ.render_backward(scene, params, w, seed=s, spp=spp)
        ad.append(float(np.sum(np.array(dr.grad(params[key]), np.float64) * v)))
        dr.disable_grad(params[key])
    params[key] = mi.TensorXf(base)
    params.update()
    return np.array(ad), np.array(fd)
