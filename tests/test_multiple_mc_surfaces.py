"""dvr_multiple_mc in scenes with surfaces: lights and dielectric boundaries against volpath,
extinction gradients with surfaces (FD), determinism per seed, parameter checks and the homogeneous
closed form. Statistics as in test_multiple_mc (helpers.Z_CRIT: Bonferroni over the <= N_TESTS tests
of both files at an overall false-failure rate of 1e-3).
"""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from helpers import Z_CRIT, ad_fd, hetero_medium, mc_batches, same_render, z_tests

def _surface_scene(medium, size=8, lights=("area",), extra=None):
    """A diffuse floor, a rough-plastic wall, the lights named, ``medium`` in a null cube, ``extra`` shapes."""
    T = mi.ScalarTransform4f
    d = {"type": "scene",
         "sensor": {"type": "perspective", "fov": 45,
                    "to_world": T().look_at([0.5, -4.0, 1.6], [0, 0, 0.2], [0, 0, 1]),
                    "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent"}},
         "floor": {"type": "rectangle", "to_world": T().translate([0, 0, -1.01]).scale(3),
                   "bsdf": {"type": "diffuse", "reflectance": 0.6}},
         "wall": {"type": "rectangle", "to_world": T().translate([0, 1.6, 0]).rotate([1, 0, 0], 90).scale(3),
                  "bsdf": {"type": "roughplastic", "diffuse_reflectance": {"type": "rgb", "value": [0.2, 0.5, 0.3]}}}}
    if "area" in lights:
        d["lamp"] = {"type": "rectangle", "to_world": T().look_at([1.2, -0.6, 1.8], [0, 0, 0], [0, 0, 1]).scale(0.5),
                     "emitter": {"type": "area", "radiance": 12.0}}
    if "point" in lights:
        d["point"] = {"type": "point", "position": [-1.5, -1.2, 1.5], "intensity": 6.0}
    if "directional" in lights:
        d["sun"] = {"type": "directional", "direction": [0.3, 0.5, -1.0], "irradiance": 1.5}
    if "constant" in lights:
        d["sky"] = {"type": "constant", "radiance": 0.3}
    if medium is not None:
        d["box"] = {"type": "cube", "bsdf": {"type": "null"}, "interior": medium,
                    "to_world": T().scale(0.8)}
    d.update(extra or {})
    return mi.load_dict(d)


def test_point_directional_constant_lights_and_dielectric_vs_volpath():
    """The emitters the Mitsuba suite lacks (point, directional, constant), surfaces, and a medium
    behind a rough dielectric boundary: same image as volpath (z-tests at Z_CRIT)."""
    med = {"type": "homogeneous", "sigma_t": 1.5, "albedo": {"type": "rgb", "value": [0.9, 0.7, 0.5]}}
    glass = {"type": "sphere", "radius": 0.45, "to_world": mi.ScalarTransform4f().translate([-1.3, -0.6, -0.5]),
             "bsdf": {"type": "roughdielectric", "alpha": 0.2, "int_ior": 1.33},
             "interior": {"type": "homogeneous", "sigma_t": 3.0, "albedo": 0.8}}
    scene = _surface_scene(med, size=12, lights=("point", "directional", "constant"), extra={"glass": glass})
    for md in (2, 8):
        ours = mc_batches(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": md}), 32, 4, 800 + md)
        ref = mc_batches(scene, mi.load_dict({"type": "volpath", "max_depth": md}), 32, 4, 900 + md)
        assert ours.mean() > 0.05
        assert np.abs(z_tests(ours, ref, tile=4)).max() < Z_CRIT


def test_medium_sealed_in_smooth_dielectric_vs_volpath():
    """A scattering medium inside a smooth dielectric sphere under a sun and a sky: no emitter
    sample from inside can reach a light, so its vertices draw none (``surfaces.sealed_media``);
    the image is volpath's (z-tests at Z_CRIT). A point light, which could lie inside, or a thin
    dielectric (a null lobe) leaves the medium unsealed."""
    from integrators.surfaces import sealed_media

    def glass(bsdf):
        return {"glass": {"type": "sphere", "radius": 0.6, "bsdf": bsdf,
                          "interior": {"type": "homogeneous", "sigma_t": 2.0, "albedo": 0.9}}}
    smooth = {"type": "dielectric", "int_ior": 1.33}
    scene = _surface_scene(None, lights=("directional", "constant"), extra=glass(smooth))
    media = [s.interior_medium() for s in scene.shapes() if s.interior_medium() is not None]
    assert sealed_media(scene, media) == [True]
    for lights, bsdf in ((("point", "constant"), smooth), (("directional",), {"type": "thindielectric"})):
        other = _surface_scene(None, lights=lights, extra=glass(bsdf))
        assert sealed_media(other, [s.interior_medium() for s in other.shapes() if s.interior_medium()]) == [False]
    ours = mc_batches(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 8}), 32, 4, 700)
    ref = mc_batches(scene, mi.load_dict({"type": "volpath", "max_depth": 8}), 32, 4, 710)
    assert ours.mean() > 0.05
    assert np.abs(z_tests(ours, ref, tile=4)).max() < Z_CRIT


def _scalar_ad_fd(scene, integ, suffix, h, seeds, spp):
    """Per seed: (AD, FD) of d(mean image)/d(params[key]) for a Color3f parameter moved in all channels."""
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith(suffix))
    base = type(params[key])(params[key])
    size = scene.sensors()[0].film().size()
    w = mi.TensorXf(np.full((size[1], size[0], 3), 1 / (3 * size[0] * size[1]), np.float32))
    ad, fd = [], []
    for s in seeds:
        vals = []
        for sign in (1, -1):
            params[key] = base + sign * h
            params.update()
            vals.append(np.array(integ.render(scene, seed=s, spp=spp), np.float64).mean())
        fd.append((vals[0] - vals[1]) / (2 * h))
        params[key] = type(base)(base)
        dr.enable_grad(params[key])
        params.update()
        integ.render_backward(scene, params, w, seed=s, spp=spp)
        ad.append(float(np.sum(np.array(dr.grad(params[key]), np.float64))))
        dr.disable_grad(params[key])
    params[key] = base
    params.update()
    return np.array(ad), np.array(fd)


@pytest.mark.parametrize("medium", ["homogeneous", "homogeneous_rgb", "grid"])
def test_extinction_gradient_with_surfaces(medium):
    """d(mean image)/d(sigma_t) in a scene with a floor, a rough-plastic wall and an area light (the
    medium shadows them and scatters their light): path-replay AD against central differences
    (h = 0.15, the majorant re-derived at each FD point), two-sample z-test over 12 seeds at Z_CRIT."""
    if medium.startswith("homogeneous"):      # rgb: flights sampled exactly with spectral MIS
        med = {"type": "homogeneous", "sigma_t": 1.2, "albedo": 0.8}
        if medium == "homogeneous_rgb":                                # tau = (1.2, 0.6, 1.6)
            med.update(sigma_t={"type": "rgb", "value": [0.6, 0.3, 0.8]}, scale=2.0)
        suffix, integ_params = "sigma_t.value.value", {}
    else:
        rng = np.random.default_rng(21)
        med = hetero_medium(rng.uniform(0.5, 2.0, (4, 4, 4, 1)), albedo=0.8, g=0.2)
        med["sigma_t"]["to_world"] = mi.ScalarTransform4f().translate([-0.8, -0.8, -0.8]).scale(1.6)
        suffix, integ_params = "sigma_t.data", {"majorant_resolution": 1}
    scene = _surface_scene(med)
    integ = mi.load_dict(dict({"type": "dvr_multiple_mc", "max_depth": 6}, **integ_params))
    if medium.startswith("homogeneous"):
        ad, fd = _scalar_ad_fd(scene, integ, suffix, 0.15, range(12), 64)
    else:
        v = np.ones((4, 4, 4, 1), np.float32)
        ad, fd = ad_fd(scene, integ, suffix, v, 0.15, range(12), spp=64)
    z = (ad.mean() - fd.mean()) / np.sqrt(ad.var(ddof=1) / len(ad) + fd.var(ddof=1) / len(fd))
    assert ad.mean() < 0 and abs(ad.mean()) > 4 * ad.std(ddof=1) / np.sqrt(len(ad)), ad   # shadows darken
    assert abs(z) < Z_CRIT, (ad, fd)


def test_deterministic_per_seed():
    scene = _surface_scene({"type": "homogeneous", "sigma_t": 1.0, "albedo": 0.9}, lights=("area", "constant"))
    integ = mi.load_dict({"type": "dvr_multiple_mc"})
    a, b, c = (np.array(mi.render(scene, integrator=integ, spp=8, seed=s)) for s in (5, 5, 6))
    assert same_render(a, b) and not same_render(a, c)


@pytest.mark.parametrize("field,value", [("max_depth", -5), ("rr_depth", -3), ("rr_depth", 0),
                                         ("majorant_resolution", 0), ("majorant_margin", -0.1),
                                         ("nee_samples", -1)])
def test_bad_parameters_refused_in_one_line(field, value):
    with pytest.raises(Exception) as e:
        mi.load_dict({"type": "dvr_multiple_mc", field: value})
    msg = str(e.value).strip().splitlines()[-1]
    assert field in msg and repr(value) in msg, msg


def test_unknown_parameter_refused():
    with pytest.raises(Exception, match="step_size"):
        mi.load_dict({"type": "dvr_multiple_mc", "step_size": 0.1})


@pytest.mark.parametrize("sigma_t", [1.0, [0.125, 0.5, 1.0]])
def test_homogeneous_absorbing_sphere_closed_form(sigma_t):
    """A purely absorbing homogeneous sphere (radius 1, null boundary) against a constant sky of 1,
    seen by an orthographic camera: a pixel's expected value is the pixel-average of
    exp(-sigma_t·2·sqrt(1 - r²)) (Max's eq4 with I0 = 1), here by a 64² sub-pixel midpoint rule.
    Grey sigma_t (1) takes the exact free-flight sampling, RGB (2·[0.125, 0.5, 1]) the spectral
    tracking. Every sample lies in [0, 1] per channel (0/1, or a product of null weights
    sigma_n/mu), so its variance is at most p(1 - p): z-tests of the image mean and of the central
    4×4 tile per channel (6 per case, within the N_TESTS budget). Measured: a reference with
    sigma_t 10% off (grey) or 5% off (RGB) fails it."""
    res, half, spp = 16, 1.2, 256
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "dvr_multiple_mc"},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 3], [0, 0, 0], [0, 1, 0])
                   @ mi.ScalarTransform4f().scale([half, half, 1]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}},
        "sky": {"type": "constant", "radiance": 1.0},
        "ball": {"type": "sphere", "bsdf": {"type": "null"},
                 "interior": {"type": "homogeneous", "albedo": 0.0, "scale": 2.0 if isinstance(sigma_t, list) else 1.0,
                              "sigma_t": {"type": "rgb", "value": sigma_t} if isinstance(sigma_t, list) else sigma_t}}})
    img = np.array(mi.render(scene, spp=spp, seed=3), np.float64)[..., :3]
    sub = 64
    u = ((np.arange(res * sub) + 0.5) / (res * sub) * 2 - 1) * half
    r2 = u[None, :] ** 2 + u[:, None] ** 2
    chord = 2 * np.sqrt(np.maximum(1 - r2, 0))
    sig = np.asarray(sigma_t, np.float64) * 2 if isinstance(sigma_t, list) else np.full(3, sigma_t)
    ref = np.exp(-chord[..., None] * sig).reshape(res, sub, res, sub, 3).mean(axis=(1, 3))
    for sl in (np.s_[:, :], np.s_[6:10, 6:10]):
        n = ref[sl].shape[0] * ref[sl].shape[1] * spp
        p = ref[sl].mean(axis=(0, 1))
        z = (img[sl].mean(axis=(0, 1)) - p) / np.sqrt(np.maximum(p * (1 - p), 1e-6) / n)
        assert np.all(np.abs(z) < Z_CRIT), (z, p)


def _env_bitmap():
    """A 32x16 RGB environment: a dim sky gradient, a dimmer ground and one bright patch."""
    theta = (np.arange(16) + 0.5) / 16
    env = np.zeros((16, 32, 3), np.float32)
    env[...] = (0.2 + 0.8 * (theta < 0.5))[:, None, None] * np.array([0.6, 0.8, 1.0], np.float32)
    env[3:5, 20:23] = [40.0, 30.0, 20.0]
    return mi.Bitmap(env)


def test_resampled_emitter_samples_diffuse_plane_closed_form():
    """A diffuse plane (reflectance 0.5) filling the view under a constant sky of RGB radiance L:
    every pixel's expectation is 0.5·L (the plane sees the whole upper hemisphere, nothing else).
    The sky's samples are uniform on the sphere, so the resampled (RIS) surface emitter samples are
    on, with the MIS weights against BSDF sampling; a wrong RIS weight or selection changes the mean.
    z-tests of the image mean and of one tile per channel at Z_CRIT (standard errors from the
    per-pixel variances over 4 independent renders)."""
    L = np.array([1.0, 0.5, 0.25])
    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 3], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}}},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": L.tolist()}},
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(4),
                  "bsdf": {"type": "diffuse", "reflectance": 0.5}}})
    imgs = mc_batches(scene, mi.load_dict({"type": "dvr_multiple_mc"}), 32, 4, 40)
    ref = 0.5 * L
    for sl in (np.s_[:, :], np.s_[4:12, 4:12]):
        a = imgs[:, sl[0], sl[1]]                                  # [K, h, w, 3], pixels independent
        se = np.sqrt(a.var(0, ddof=1).mean(axis=(0, 1)) / (len(a) * a.shape[1] * a.shape[2]))
        z = (a.mean(axis=(0, 1, 2)) - ref) / se
        assert np.all(np.abs(z) < Z_CRIT), (z, a.mean(axis=(0, 1, 2)), ref)


def test_resampled_emitter_samples_envmap_occluded_vs_volpath():
    """Mitsuba's hetero_spectral_sigmat_no_scattering in small: an envmap with one bright patch lights
    a diffuse floor and a diffuse sphere inside a null cube of absorbing RGB grid medium (the sphere
    shadows the floor, the cube attenuates). The surface emitter samples are resampled (RIS) from
    several envmap candidates at every surface vertex: same image as volpath (z-tests of the image and
    of 12x12 tiles per channel at Z_CRIT)."""
    rng = np.random.default_rng(5)
    med = hetero_medium(rng.uniform(0.2, 1.5, (4, 4, 4, 3)), albedo=0.0)
    med["sigma_t"]["to_world"] = mi.ScalarTransform4f().translate([-0.8, -0.8, -0.8]).scale(1.6)
    T = mi.ScalarTransform4f()
    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 45, "to_world": T.look_at([0.5, -4.0, 1.6], [0, 0, 0.2], [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 24, "rfilter": {"type": "box"}}},
        "env": {"type": "envmap", "bitmap": _env_bitmap(), "to_world": T.rotate([1, 0, 0], 90)},
        "floor": {"type": "rectangle", "to_world": T.translate([0, 0, -0.81]).scale(3),
                  "bsdf": {"type": "diffuse", "reflectance": 0.6}},
        "ball": {"type": "sphere", "radius": 0.5, "bsdf": {"type": "diffuse", "reflectance": 0.7}},
        "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": med, "to_world": T.scale(0.8)}})
    ours = mc_batches(scene, mi.load_dict({"type": "dvr_multiple_mc", "max_depth": 4}), 32, 4, 60)
    ref = mc_batches(scene, mi.load_dict({"type": "volpath", "max_depth": 4}), 32, 4, 70)
    assert ours.mean() > 0.05
    assert np.abs(z_tests(ours, ref, tile=12)).max() < Z_CRIT
