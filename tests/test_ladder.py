"""The deterministic ladder against exact answers and against Mitsuba's volpath.

Closed forms come from ``optical_models.physics.reference`` (homogeneous slab/cube);
volpath comparisons use a real dataset (bucky, 32³) and a statistical test:
K independent passes of each estimator, a Welch t-test on the image mean and
on each of 4 tiles (Bonferroni), two-sided at false-failure rate 1e-4 per
test (seeds fixed, so a given run either always passes or always fails).
"""
import math
import subprocess
import sys

import mitsuba as mi
import numpy as np
import pytest
from scipy import stats

import optical_models as om
from optical_models.physics import reference as ref
from helpers import T, box_scene, dvr, grid, ladder, render

ALPHA = 1e-4          # false-failure rate of each statistical test




# ------------------------------------------------------------------ closed forms
TAU, C, I0, D = 0.7, np.array([0.3, 0.5, 0.9]), 1.0, 2.0


@pytest.mark.parametrize("quadrature", ["exact", "linear"])
@pytest.mark.parametrize("rung", ["dvr_absorption", "dvr_emission", "dvr_emission_absorption"])
def test_homogeneous_cube_closed_forms(rung, quadrature):
    """exact and linear integrate a homogeneous medium exactly: rel. error < 2e-5."""
    expected = {"dvr_absorption": ref.beer_lambert(I0, TAU, D) * np.ones(3),
                "dvr_emission": ref.emission_only(I0, C, TAU, D),
                "dvr_emission_absorption": ref.emission_absorption(I0, C, TAU, D)}[rung]
    img = render(box_scene(ladder(rung, quadrature=quadrature, step_size=0.3), dvr(TAU, emission=C.tolist())))
    np.testing.assert_allclose(img.reshape(-1, 3), np.broadcast_to(expected, (64, 3)), rtol=2e-5)


@pytest.mark.parametrize("rung", ["dvr_absorption", "dvr_emission", "dvr_emission_absorption"])
def test_riemann_matches_its_discrete_closed_form(rung):
    """Riemann with N = D/h steps: T = (1 - tau·h)^N, emission sum g·h per step (rel. 2e-5)."""
    h, n = 0.1, 20
    t = (1 - TAU * h) ** np.arange(n + 1)
    expected = {"dvr_absorption": I0 * t[n] * np.ones(3),
                "dvr_emission": I0 + C * TAU * h * n,
                "dvr_emission_absorption": I0 * t[n] + C * TAU * h * t[:n].sum()}[rung]
    img = render(box_scene(ladder(rung, quadrature="riemann", step_size=h), dvr(TAU, emission=C.tolist())))
    np.testing.assert_allclose(img.reshape(-1, 3), np.broadcast_to(expected, (64, 3)), rtol=2e-5)


def test_mitsuba_homogeneous_medium_beer_lambert():
    """Mitsuba's own homogeneous medium (C = 0) is valid input: Beer-Lambert to 2e-5."""
    img = render(box_scene(ladder("dvr_emission_absorption"), {"type": "homogeneous", "sigma_t": TAU, "albedo": 0.5}))
    np.testing.assert_allclose(img, ref.beer_lambert(I0, TAU, D), rtol=2e-5)


def slab_scene(integrator, tau, albedo, mu0, E=2.0, res=4):
    """A wide slab (|x|, |y| <= 20, |z| <= 1) seen from straight above, lit by a distant light at mu0."""
    direction = [-math.sqrt(1 - mu0 ** 2), 0.0, -mu0]
    lo, hi = (-20, -20, -1), (20, 20, 1)
    return box_scene(integrator, dvr(tau, albedo, lo=lo, hi=hi), res=res, lo=lo, hi=hi, env=None,
                     light={"type": "directional", "direction": direction, "irradiance": E})


@pytest.mark.parametrize("shadows,mode,rtol", [(False, "exact", 1e-4), (True, "exact", 1e-3),
                                               (True, "cache", 1e-2)])
def test_single_scatter_slab(shadows, mode, rtol):
    """Slab under a distant light vs ref.slab_reflected (isotropic phase); linear rule, h = 0.01:
    without shadows exact to 1e-4, exact feelers 1e-3 (O(h²)), the cached light volume 1e-2."""
    tau, albedo, mu0, E = 0.7, 0.6, 0.8, 2.0
    scene = slab_scene(ladder("dvr_single_scatter", quadrature="linear", step_size=0.01, shadows=shadows,
                              shadow_mode=mode, cache_resolution=64), tau, albedo, mu0, E)
    expected = ref.slab_reflected(E, albedo, tau, 2.0, mu0, 1.0, 1 / (4 * math.pi), shadows=shadows)
    np.testing.assert_allclose(render(scene), expected, rtol=rtol)


def test_constant_light_preserves_background(data_dir):
    """Emission-absorption with C = I0 returns I0 for any tau field (bucky), every quadrature (1e-5)."""
    vol = om.load_volume(str(data_dir / "bucky_32x32x32_uint8.raw"))
    for q in ("riemann", "exact", "linear"):
        med = dvr(vol.data / 32.0, emission=[0.2, 0.5, 0.8])
        img = render(box_scene(ladder("dvr_emission_absorption", quadrature=q), med, env=[0.2, 0.5, 0.8]))
        np.testing.assert_allclose(img, np.broadcast_to([0.2, 0.5, 0.8], img.shape), rtol=1e-5)


# ------------------------------------------------------------------ stability
@pytest.mark.parametrize("tau", [1e-9, 1e-3, 1.0, 1e3, 1e6])
def test_extreme_tau_stays_bounded(tau):
    """No NaN/Inf; exact/linear absorption within [0, I0], riemann never negative (opacity clamp),
    emission-absorption within [min(C, I0), max(C, I0)]; h = 0.1 so tau·h spans 1e-10..1e5."""
    for q in ("riemann", "exact", "linear"):
        a = render(box_scene(ladder("dvr_absorption", quadrature=q, step_size=0.1), dvr(tau), res=2))
        assert np.all(np.isfinite(a)) and np.all(a >= 0) and np.all(a <= I0 * (1 + 1e-6)), (q, a)
        e = render(box_scene(ladder("dvr_emission_absorption", quadrature=q, step_size=0.1),
                             dvr(tau, emission=0.25), res=2))
        assert np.all(np.isfinite(e)) and np.all(e >= 0.25 - 1e-6) and np.all(e <= 1 + 1e-6), (q, e)
    np.testing.assert_allclose(render(box_scene(ladder("dvr_absorption"), dvr(tau), res=2)),
                               ref.beer_lambert(I0, tau, D), rtol=1e-5, atol=1e-30)


def test_empty_and_zero_density_volumes():
    """A zero-density grid and a scene without media return the background exactly."""
    zero = render(box_scene(ladder("dvr_single_scatter"), dvr(0.0, emission=1.0), env=0.3,
                            light={"type": "directional", "direction": [0, -1, 0], "irradiance": 1.0}))
    np.testing.assert_allclose(zero, 0.3, rtol=1e-6)
    scene = mi.load_dict({"type": "scene", "integrator": ladder("dvr_emission_absorption"),
                          "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 4, "height": 4}},
                          "env": {"type": "constant", "radiance": 0.7}})
    np.testing.assert_allclose(render(scene), 0.7, rtol=1e-6)


def test_grazing_rays():
    """Rays running in the box's face planes and edges: finite, within [exp(-tau·D), I0]."""
    img = render(box_scene(ladder("dvr_absorption", quadrature="linear"), dvr(1.0), res=9, view=1.0,
                           origin=(0, 0, 4)))   # pixel rows/columns at x, y = ±1 graze the faces
    assert np.all(np.isfinite(img)) and np.all(img >= math.exp(-2.0) - 1e-6) and np.all(img <= 1 + 1e-6)
    edge = render(box_scene(ladder("dvr_absorption"), dvr(1.0), res=1, view=1e-4, origin=(1, 1, 4)))
    assert np.all(np.isfinite(edge)) and np.all(edge >= math.exp(-2.0) - 1e-6) and np.all(edge <= 1 + 1e-6)


def test_camera_inside_medium():
    """Sensor medium: from the centre of the cube to its face is D = 1 (Beer-Lambert, 2e-5)."""
    for medium in (dvr(TAU), {"type": "homogeneous", "sigma_t": TAU}):
        img = render(box_scene(ladder("dvr_absorption"), medium, origin=(0, 0, 0), sensor_medium=True))
        np.testing.assert_allclose(img, ref.beer_lambert(I0, TAU, 1.0), rtol=2e-5)


def test_several_media_along_a_ray():
    """A dvr box and a Mitsuba homogeneous box behind it: T = exp(-(tau1 + tau2)·2) (2e-5)."""
    second = {"box2": {"type": "cube", "bsdf": {"type": "null"},
                       "interior": {"type": "homogeneous", "sigma_t": 0.3},
                       "to_world": T().translate([0, 0, -3]).scale(1)}}
    img = render(box_scene(ladder("dvr_emission_absorption"), dvr(TAU, emission=0.0), extra_shapes=second))
    np.testing.assert_allclose(img, math.exp(-(TAU + 0.3) * 2), rtol=2e-5)


def test_opaque_surface_ends_the_ray_black():
    """surfaces=black: an opaque diffuse wall behind the medium ends the ray, black."""
    wall = {"wall": {"type": "rectangle", "to_world": T().translate([0, 0, -2]).scale(5)}}
    img = render(box_scene(ladder("dvr_emission_absorption", surfaces="black"), dvr(TAU, emission=0.4),
                           extra_shapes=wall))
    np.testing.assert_allclose(img, ref.emission_absorption(0.0, 0.4, TAU, D), rtol=2e-5)


# ------------------------------------------------------------------ against volpath
def passes(scene, k, spp, integrator=None):
    return np.stack([np.array(mi.render(scene, integrator=integrator, spp=spp, seed=17 + 1000 * i),
                              np.float64) for i in range(k)])


def welch_ok(a, b, alpha):
    """Two-sided Welch t-test of equal means of samples a, b (per-pass image statistics); two
    noise-free samples (e.g. a tile of sky alone) must agree to 1e-5."""
    if np.ptp(a) == 0 and np.ptp(b) == 0:
        return bool(np.isclose(a[0], b[0], rtol=1e-5, atol=1e-7)), 0.0
    t, p = stats.ttest_ind(a, b, equal_var=False)
    return p > alpha, t


def assert_same_mean(ours, theirs, alpha=ALPHA):
    """Image mean and 4 tiles (Bonferroni alpha/4) of two stacks of passes [K, H, W, 3]."""
    ok, t = welch_ok(ours.mean(axis=(1, 2, 3)), theirs.mean(axis=(1, 2, 3)), alpha)
    assert ok, "image mean differs: t = %.2f" % t
    h = ours.shape[1] // 2
    for i in (0, h):
        for j in (0, h):
            sl = (slice(None), slice(i, i + h), slice(j, j + h))
            ok, t = welch_ok(ours[sl].mean(axis=(1, 2, 3)), theirs[sl].mean(axis=(1, 2, 3)), alpha / 4)
            assert ok, "tile (%d, %d) differs: t = %.2f" % (i, j, t)


@pytest.fixture(scope="module")
def bucky(data_dir):
    vol = om.load_volume(str(data_dir / "bucky_32x32x32_uint8.raw"))
    return vol.data / 255.0 * 4.0       # tau up to 4 per unit: optical depths up to ~4 across


def bucky_scene(integrator, bucky, env, light=None):
    """bucky as Mitsuba's heterogeneous medium (volpath renders it natively)."""
    med = {"type": "heterogeneous", "sigma_t": grid(bucky), "albedo": 0.8}
    return box_scene(integrator, med, res=8, view=1.1, origin=(0.4, 0.3, 4), env=env, light=light)


def test_volpath_depth1_equals_absorption(bucky):
    """volpath max_depth=1 (8 passes x 64 spp) vs dvr_absorption (linear, h = voxel/4, 8 x 8 spp,
    the spp average the pixel footprint): Welch t-test, alpha 1e-4 (mean), 1e-4/4 per tile."""
    ours = bucky_scene(ladder("dvr_absorption", quadrature="linear", step_size=2 / 32 / 4), bucky, 1.0)
    theirs = bucky_scene({"type": "volpath", "max_depth": 1}, bucky, 1.0)
    assert_same_mean(passes(ours, 8, 8), passes(theirs, 8, 64))


def test_volpath_depth2_equals_single_scatter(bucky):
    """volpath max_depth=2 vs dvr_single_scatter(shadows=true), directional light, black background
    (8 x 64 spp vs 8 x 8 spp, linear, h = voxel/2): Welch t-test, alpha 1e-4, tiles 1e-4/4."""
    light = {"type": "directional", "direction": [-0.5, -1.0, -0.3], "irradiance": 3.0}
    ours = bucky_scene(ladder("dvr_single_scatter", quadrature="linear", step_size=2 / 32 / 2), bucky,
                       None, light)
    theirs = bucky_scene({"type": "volpath", "max_depth": 2}, bucky, None, light)
    assert_same_mean(passes(ours, 8, 8), passes(theirs, 8, 64))


def test_default_step_resolves_a_dense_homogeneous_medium():
    """A homogeneous cube of sigma_t 16 under an oblique sun: the default step (1/64 of the edge would span
    0.5 optical depths; it is held to 0.1, ``march.TAU_STEP``) gives dvr_single_scatter volpath max_depth
    2's E + S_1 (8 x 8 spp vs 8 x 64 spp): Welch t-test, alpha 1e-4, tiles 1e-4/4 (measured: the mean 0.985
    of volpath's). With the edge's step (step_size 2/64) the image mean differs, t = -28.8 (the light's
    transmittance read at the steps' midpoints)."""
    from integrators import march, media
    light = {"type": "directional", "direction": [0.3, -1.0, -0.4], "irradiance": 2.0}
    medium = {"type": "dvr", "sigma_t": 16.0, "albedo": 0.9}
    ours = box_scene(ladder("dvr_single_scatter"), medium, env=None, light=light)
    theirs = box_scene({"type": "volpath", "max_depth": 2}, medium, env=None, light=light)
    assert march.default_step(ours, media.scene_media(ours)[0]) == pytest.approx(0.1 / 16)
    assert_same_mean(passes(ours, 8, 8), passes(theirs, 8, 64))


@pytest.mark.parametrize("light", [
    {"type": "point", "position": [1.5, 2.5, 1.0], "intensity": 8.0},
    {"type": "spot", "to_world": T().look_at(origin=[1, 3, 1], target=[0, 0, 0], up=[0, 0, 1]),
     "intensity": 8.0, "cutoff_angle": 30},
    {"type": "constant", "radiance": 0.5},
], ids=["point", "spot", "constant"])
def test_lights_against_volpath(light):
    """Point, spot and constant lights: dvr_single_scatter (jittered, 8 passes x 8 spp) vs volpath
    max_depth=2 (8 x 64 spp) on a homogeneous cube; Welch t-test, alpha 1e-4 (mean), 1e-4/4 (tiles)."""
    med = {"type": "homogeneous", "sigma_t": 1.5, "albedo": 0.9}
    ours = box_scene(ladder("dvr_single_scatter", jitter=True, step_size=0.05), med, res=8, view=1.2,
                     origin=(0.3, 0.4, 4), env=None, light=light)
    theirs = box_scene({"type": "volpath", "max_depth": 2}, med, res=8, view=1.2, origin=(0.3, 0.4, 4),
                       env=None, light=light)
    assert_same_mean(passes(ours, 8, 8), passes(theirs, 8, 64))


SUBPROCESS = r"""
import sys, numpy as np, optical_models as om
from optical_models.errors import InputError
om.use(sys.argv[1])
import mitsuba as mi
try:
    s = mi.load_dict({"type": "scene", "integrator": {"type": "dvr_emission_absorption"},
        "sensor": {"type": "orthographic", "film": {"type": "hdrfilm", "width": 2, "height": 2},
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0])},
        "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "homogeneous", "sigma_t": 0.7}},
        "env": {"type": "constant", "radiance": 1.0}})
    print("VALUE", float(np.array(mi.render(s)).mean()))
except Exception as e:
    print("REFUSED", type(e).__name__, str(e))
"""


@pytest.mark.parametrize("variant,expect", [("llvm_ad_mono", "VALUE"), ("llvm_ad_spectral", "REFUSED")])
def test_mono_works_spectral_refuses(variant, expect):
    if variant not in mi.variants():
        pytest.skip("variant %s not built" % variant)
    out = subprocess.run([sys.executable, "-c", SUBPROCESS, variant], capture_output=True, text=True,
                         timeout=300).stdout
    assert expect in out, out
    if expect == "VALUE":
        assert abs(float(out.split("VALUE")[1]) - math.exp(-1.4)) < 1e-5
    else:
        assert "spectral variants are not supported" in out


# ------------------------------------------------------------------ surfaces (integrators.surfaces)
def surface_scene(integrator, ball_bsdf, albedo, env=0.4, ball_medium=False):
    """A homogeneous cube in front of a diffuse wall, a ball of ``ball_bsdf`` beside it (holding a
    second medium with ``ball_medium``), lit by a spherical area lamp, a point light and (``env``) a
    constant sky."""
    shapes = {"wall": {"type": "rectangle", "to_world": T().translate([0, 0, -2]).scale(4),
                       "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.5, 0.3]}}},
              "ball": {"type": "sphere", "center": [1.3, -0.6, -0.8], "radius": 0.6, "bsdf": ball_bsdf},
              "lamp": {"type": "sphere", "center": [2.0, 2.0, 0.5], "radius": 0.4,
                       "emitter": {"type": "area", "radiance": 4.0}}}
    if ball_medium:
        shapes["ball"]["interior"] = {"type": "homogeneous", "sigma_t": 2.0, "albedo": albedo}
    light = {"type": "point", "position": [-1.5, 2.5, 1.5], "intensity": 3.0}
    med = {"type": "homogeneous", "sigma_t": 1.2, "albedo": albedo}
    return box_scene(integrator, med, res=8, view=2.4, origin=(0.2, 0.3, 4), env=env, light=light,
                     extra_shapes=shapes)


BALLS = {"diffuse": {"type": "diffuse"}, "plastic": {"type": "plastic"},
         "thindielectric": {"type": "thindielectric"}, "dielectric": {"type": "dielectric"},
         "conductor": {"type": "conductor"}}


@pytest.mark.parametrize("ball", sorted(BALLS))
def test_lit_surfaces_single_scatter_equals_volpath_depth2(ball):
    """surfaces=lit: dvr_single_scatter (jittered, 8 passes x 16 spp) vs volpath max_depth=2 (8 x 128)
    with an area lamp, a point light and a sky on a diffuse wall and a ball of each BSDF kind (smooth
    dielectric/conductor/thin dielectric: the specular chain is followed, volpath's one bounce);
    Welch t-test, alpha 1e-4 (mean), 1e-4/4 (tiles)."""
    ours = surface_scene(ladder("dvr_single_scatter", jitter=True, step_size=0.05), BALLS[ball], 0.8)
    theirs = surface_scene({"type": "volpath", "max_depth": 2}, BALLS[ball], 0.8)
    assert_same_mean(passes(ours, 8, 16), passes(theirs, 8, 128))


@pytest.mark.parametrize("ball", ["dielectric", "thindielectric"])
def test_dielectric_boundary_around_a_medium(ball):
    """A medium inside a smooth (thin) dielectric ball: the rung follows the specular chain as volpath
    max_depth=2 counts it (refraction is the one bounce: no medium light inside the smooth dielectric;
    the thin dielectric's transmission is null and keeps it); 8 x 16 spp vs 8 x 128, Welch t-test,
    alpha 1e-4 (mean), 1e-4/4 (tiles)."""
    ours = surface_scene(ladder("dvr_single_scatter", jitter=True, step_size=0.05), BALLS[ball], 0.8,
                         ball_medium=True)
    theirs = surface_scene({"type": "volpath", "max_depth": 2}, BALLS[ball], 0.8, ball_medium=True)
    assert_same_mean(passes(ours, 8, 16), passes(theirs, 8, 128))


@pytest.mark.parametrize("surfaces,depth", [("lit", 2), ("black", 1)])
def test_absorption_surfaces_equal_volpath(surfaces, depth):
    """dvr_absorption with surfaces=lit is volpath max_depth=2 with albedo 0 (surfaces lit through a
    medium that only absorbs); with surfaces=black it is volpath max_depth=1. Thin-dielectric ball
    (null transmission 1 - R, reflection); 8 x 16 spp vs 8 x 128; Welch t-test, alpha 1e-4, tiles 1e-4/4."""
    ball = BALLS["thindielectric"]
    ours = surface_scene(ladder("dvr_absorption", surfaces=surfaces), ball, 0.8)
    theirs = surface_scene({"type": "volpath", "max_depth": depth}, ball, 0.0)
    assert_same_mean(passes(ours, 8, 16), passes(theirs, 8, 128))


def test_lit_wall_differs_from_black():
    """The lit wall is brighter than the black one, which shows only the sky and the lamp."""
    lit = render(surface_scene(ladder("dvr_absorption"), BALLS["diffuse"], 0.0), spp=4)
    black = render(surface_scene(ladder("dvr_absorption", surfaces="black"), BALLS["diffuse"], 0.0), spp=4)
    assert lit.mean() > 1.5 * black.mean() > 0


# ------------------------------------------------------------------ parameters
def construct(name, **values):
    """The plugin ``name`` built through its registration check from these properties."""
    from integrators import ladder as _ladder, params
    cls = {c.name: c for c in _ladder.INTEGRATORS}[name]
    props = mi.Properties(name)
    for k, v in values.items():
        props[k] = v
    return params.checked(cls, props)


@pytest.mark.parametrize("field,value,message", [
    ("step_size", 0.0, "'step_size': 0.0 must be a finite number > 0 (omit it"),
    ("step_size", float("nan"), "'step_size': nan must be"),
    ("step_size", float("inf"), "'step_size': inf must be"),
    ("step_size", "abc", "'step_size': 'abc' must be"),
    ("step_size", -0.1, "'step_size': -0.1 must be"),
    ("step_size", True, "'step_size': True must be a finite number"),     # not taken as 1
    ("max_steps", "100", "'max_steps': '100' must be an integer"),        # a string is not converted
    ("rr_threshold", -1.0, "'rr_threshold': -1.0 must be a finite number >= 0 and <= 0.999"),
    ("rr_threshold", float("nan"), "'rr_threshold': nan must be"),
    ("cache_resolution", -4, "'cache_resolution': -4 must be an integer >= 0 and <= 256"),
    ("cache_resolution", 100000, "256³ nodes take 201 MB per light"),
    ("max_depth", -5, "'max_depth': -5 must be an integer >= -1"),
    ("rr_depth", -3, "'rr_depth': -3 must be an integer > 0"),
    ("max_steps", 0, "'max_steps': 0 must be an integer >= 1"),
    ("surfaces", "shiny", "'surfaces': 'shiny' is not one of lit, black"),
    ("shadow_mode", "soft", "'shadow_mode': 'soft' is not one of exact, cache"),
    ("jitter", "abc", "'jitter': 'abc' must be a boolean"),
    ("bogus", 1, "unknown or inapplicable parameter 'bogus'"),
])
def test_bad_parameters_refused_in_one_line(field, value, message):
    from optical_models.errors import InputError
    with pytest.raises(InputError) as e:
        construct("dvr_single_scatter", **{field: value})
    assert message in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_every_parameter_read_is_in_the_table():
    """Each rung's docstring table lists exactly what it reads (a full set of values is accepted)."""
    from integrators import ladder as _ladder, params
    for cls in _ladder.INTEGRATORS:
        names = [n for n, _, _ in params.parameter_table(cls)]
        values = dict(step_size=0.1, quadrature="linear", jitter=True, rr_threshold=0.01, max_steps=10,
                      surfaces="black", max_depth=2, rr_depth=3, shadows=False, shadow_mode="cache",
                      cache_resolution=8)
        construct(cls.name, **{k: values[k] for k in names})
        assert len(names) == len(set(names)) and set(names) <= set(values), (cls.name, names)


def refusal_of(scene):
    from optical_models.errors import InputError
    with pytest.raises(Exception) as e:
        mi.render(scene)
    chain = [e.value]
    while chain[-1].__cause__ is not None:
        chain.append(chain[-1].__cause__)
    refusal = [c for c in chain if isinstance(c, InputError)]
    assert refusal, chain
    return str(refusal[0])


def test_tiny_step_refused_with_its_bound():
    """step_size=1e-12 would march 3e12 steps per ray: refused before rendering, naming max_steps;
    the bound is the medium's bbox diagonal (3.46) / step_size, and raising max_steps allows a step."""
    assert "needs 3.46e+12 steps across a medium's 3.46-unit bbox, above max_steps=1000000 (raise max_steps" \
        in refusal_of(box_scene(ladder("dvr_absorption", step_size=1e-12), dvr(TAU)))
    assert "above max_steps=100 " in refusal_of(box_scene(ladder("dvr_absorption", step_size=0.01, max_steps=100),
                                                          dvr(TAU)))
    light = {"type": "directional", "direction": [0, -1, 0]}   # zonal's solve marched shadow feelers first: a hang
    assert "above max_steps=1000000" in refusal_of(box_scene({"type": "dvr_zonal", "step_size": 1e-12}, dvr(TAU),
                                                             light=light))
    img = render(box_scene(ladder("dvr_absorption", step_size=0.01, max_steps=400), dvr(TAU)))
    np.testing.assert_allclose(img, ref.beer_lambert(I0, TAU, D), rtol=2e-5)
