"""Scenes, grids and checks shared by several test modules (tests import this, never each other).

Ladder scenes (``grid``, ``dvr``, ``box_scene``, ``render``, ``ladder``), the random 4³ gradient scene
and its finite-difference check (``grad_scene``, ``random_medium``, ``check_gradient``), and the
medium tests' grids and volpath scene (``medium_grid``, ``medium_scene``, ``SIGMA1`` ...).
"""
import drjit as dr
import mitsuba as mi
import numpy as np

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
