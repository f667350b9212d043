"""The grid-solver integrators (dvr_zonal, ...) rendered through the ray-march core.

Against dvr_multiple_mc on a homogeneous cube (albedo 0.9, optical depth 4 across):
the zonal image must be far closer to full multiple scattering than single
scattering is; the solution is cached per scene state, re-solved when a
parameter changes, and exportable as .vol.
"""
import mitsuba as mi
import numpy as np
import pytest

import optical_models as om
from optical_models.app.render import plugin_exists

T = mi.ScalarTransform4f
pytestmark = pytest.mark.skipif(not plugin_exists("dvr_zonal"), reason="zonal solver not available")


def cube(sigma_t=2.0, albedo=0.9, medium=None, size=12, sky=None):
    """A cube of medium under a sun (and a constant ``sky`` radiance), seen from (0, 0, 4)."""
    scene = {"type": "scene"}
    if sky is not None:
        scene["sky"] = {"type": "constant", "radiance": sky}
    return mi.load_dict(dict(scene, **{
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}}},
        "box": {"type": "cube", "bsdf": {"type": "null"},
                "interior": medium or {"type": "dvr", "id": "m", "sigma_t": sigma_t, "albedo": albedo}},
        "sun": {"type": "directional", "direction": [0.3, -1, -0.4], "irradiance": 2.0}}))


def sampled_emitter_cube(light):
    """The 8x8 cube of optical depth 4 under one of benchmarks.grid_emitters' ``lights`` (area, spot, ...)."""
    import sys
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    from benchmarks.grid_emitters import lights
    return mi.load_dict({
        "type": "scene", "light": lights(T)[light],
        "sensor": {"type": "perspective", "fov": 40, "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0],
                                                                          up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}}},
        "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "dvr", "sigma_t": 2.0, "albedo": 0.9}}})


def rel_err(x, ref):
    return float(np.sqrt(np.sum((x - ref) ** 2) / np.sum(ref ** 2)))


@pytest.fixture(scope="module")
def scene_and_reference():
    scene = cube()
    ref = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_multiple_mc"}), spp=1024, seed=3))
    return scene, ref


SOLVERS = [("dvr_zonal", {}), ("dvr_discrete_ordinates", {"order": 4}), ("dvr_pn", {"order": 1})]


@pytest.mark.parametrize("name,params", SOLVERS)
def test_grid_solver_adds_the_multiple_scattering(scene_and_reference, tmp_path, name, params):
    if not plugin_exists(name):
        pytest.skip("%s not available" % name)
    scene, ref = scene_and_reference
    single = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_single_scatter"}), spp=2))
    solver = mi.load_dict(dict({"type": name, "resolution": 8, "export": str(tmp_path / "ms.vol")}, **params))
    image = np.array(mi.render(scene, integrator=solver, spp=2))
    e_single, e_grid = rel_err(single, ref), rel_err(image, ref)
    # measured at 8^3 (12x12 image): single scattering misses ~58% of the image; zonal 0.13,
    # discrete ordinates S4 0.124, P1 0.125 relative L2 (MC reference noise ~1%); the shared
    # ~12% is the coarse grid's multiple-scattering share (see README)
    assert e_single > 0.4 and e_grid < 0.15, (e_single, e_grid)
    assert np.isfinite(image).all()
    vol = om.load_volume(tmp_path / "ms.vol")
    assert vol.data.shape[:3] == (8, 8, 8) and vol.data.min() >= 0 and vol.data.max() > 0


@pytest.mark.parametrize("name,params", SOLVERS)
def test_first_scattering_from_the_grid(scene_and_reference, name, params):
    """``direct = "grid"``: S_1 from the solve's uncollided light (SHDOM's way) instead of the exact
    feelers, so the march has no emitter sample and no shadow feeler (E and the grid term only).
    The isotropic cube of test_grid_solver_adds_the_multiple_scattering (the unscaled path, f = 0:
    the sun's fluence as the peak term), same resolution and spp, same bound 0.15 against
    dvr_multiple_mc; deterministic (fixed seeds). Measured 0.121 (zonal), 0.120 (S4), 0.120 (P1), against
    0.124, 0.122, 0.124 with the exact feelers; with the grid's uncollided light left out 0.44-0.46."""
    from integrators import terms
    scene, ref = scene_and_reference
    solver = mi.load_dict(dict({"type": name, "resolution": 8, "direct": "grid"}, **params))
    image = np.array(mi.render(scene, integrator=solver, spp=2))
    assert solver.marcher(scene).source.terms[0] is terms.emission
    assert rel_err(image, ref) < 0.15, rel_err(image, ref)


def test_first_scattering_of_a_sky_from_the_ordinates():
    """S4 with ``direct = "grid"`` on an HG cube (g = 0.5) under a sun and a sky: the sky's first
    scattering comes from its uncollided radiance in the solve's ordinates (moments to l = 2), the
    sun's from its scaled uncollided fluence with the exact phase function. Against dvr_multiple_mc
    at 1024 spp, 12x12, 8³: measured 0.045 against 0.050 with the exact feelers and single
    scattering's 0.50, and 0.20 with the sky's uncollided radiance left out; deterministic (fixed seeds)."""
    scene = cube(medium={"type": "dvr", "sigma_t": 2.0, "albedo": 0.9, "phase": {"type": "hg", "g": 0.5}}, sky=0.5)
    ref = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_multiple_mc"}), spp=1024, seed=3))
    image = np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": "dvr_discrete_ordinates", "order": 4, "resolution": 8, "direct": "grid"}), spp=16, seed=1))
    assert rel_err(image, ref) < 0.07, rel_err(image, ref)


def test_solution_cached_until_parameters_change(scene_and_reference):
    scene, _ = scene_and_reference
    zonal = mi.load_dict({"type": "dvr_zonal", "resolution": 6})
    mi.render(scene, integrator=zonal, spp=1)
    first = zonal.solution
    mi.render(scene, integrator=zonal, spp=1)
    assert zonal.solution is first
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("albedo"))
    params[key] = mi.Color3f(0.5)
    params.update()
    mi.render(scene, integrator=zonal, spp=1)
    assert zonal.solution is not first
    params[key] = mi.Color3f(0.9)
    params.update()


def grid_cube(sigma_t, albedo=0.9):
    volume = {"type": "gridvolume", "data": mi.TensorXf(sigma_t), "to_world": T().translate(-1).scale(2)}
    return cube(size=8, medium={"type": "dvr", "sigma_t": volume, "albedo": albedo})


def test_every_changed_parameter_re_solves():
    """Changes by mi.traverse + update, as fits and users make them, re-solve; enabling gradients and
    writing the same albedo again do not. Against exact answers: doubling the sun's irradiance doubles
    the image (the model is linear in the light; missed, S_ms would not double); a new albedo or grid
    renders as a fresh integrator on a scene loaded with it (missed: the old S_ms). Three grid writes
    between renders (a fit's line search), three times: without the state's held copies of the
    parameters a freed JIT index came back by the third write and the change was missed (measured:
    the third cycle)."""
    import drjit as dr
    rng = np.random.default_rng(5)
    grids = [rng.uniform(0.5, 3.0, (4, 4, 4, 1)).astype(np.float32) for _ in range(4)]
    scene, zonal = grid_cube(grids[0]), mi.load_dict({"type": "dvr_zonal", "resolution": 4})
    params = mi.traverse(scene)

    def render(s, integrator=zonal):
        return np.array(mi.render(s, integrator=integrator, spp=1, seed=1))

    def fresh(s):
        return render(s, mi.load_dict({"type": "dvr_zonal", "resolution": 4}))
    before, first = render(scene), zonal.solution
    assert before.mean() > 0.01
    dr.enable_grad(params["box.interior_medium.albedo"])
    params["box.interior_medium.albedo"] = mi.Color3f(0.9)                   # the same value again
    params.update()
    dr.disable_grad(params["box.interior_medium.albedo"])
    assert rel_err(render(scene), before) < 1e-6 and zonal.solution is first

    params["sun.irradiance.value"] = mi.Float(4.0)                           # was 2
    params.update()
    np.testing.assert_allclose(render(scene), 2 * before, rtol=1e-4, atol=1e-6)
    params["sun.irradiance.value"] = mi.Float(2.0)
    params["box.interior_medium.albedo"] = mi.Color3f(0.6)
    params.update()
    assert rel_err(render(scene), fresh(grid_cube(grids[0], 0.6))) < 1e-4
    for cycle in range(3):
        previous = zonal.solution
        for g in grids[1:] if cycle % 2 else grids[:0:-1]:
            params["box.interior_medium.sigma_t.data"] = mi.TensorXf(g)
            params.update()
        render(scene)
        assert zonal.solution is not previous, cycle
    assert rel_err(render(scene), fresh(grid_cube(grids[1], 0.6))) < 1e-4


def test_unsupported_emitter_is_a_clear_error():
    scene = mi.load_dict({"type": "scene", "sensor": {"type": "perspective", "film": {
        "type": "hdrfilm", "width": 4, "height": 4}},
        "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "dvr", "sigma_t": 1.0}},
        "projector": {"type": "projector", "irradiance": 1.0,
                      "to_world": T().look_at(origin=[0, 3, 0], target=[0, 0, 0], up=[0, 0, 1])}})
    from optical_models.app.render import render
    with pytest.raises(om.InputError, match="Projector is not supported by the grid solvers"):
        render(scene, integrator=mi.load_dict({"type": "dvr_zonal", "resolution": 4}), spp=1)


def test_mitsuba_homogeneous_medium():
    """Mitsuba's homogeneous medium (one constant lookup value) is resampled like any other."""
    scene = cube(medium={"type": "homogeneous", "sigma_t": 2.0, "albedo": 0.9}, size=8)
    integ = mi.load_dict({"type": "dvr_pn", "resolution": 4})
    img = np.array(mi.render(scene, integrator=integ, spp=1))
    single = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_single_scatter"}), spp=1))
    assert np.all(np.isfinite(img)) and img.mean() > 1.2 * single.mean()


def test_solution_cached_with_an_hg_phase():
    """HG's g is a literal that the solve's own read evaluates in place (a new JIT index, the same
    value): the cache compares it by value and does not re-solve."""
    scene = cube(medium={"type": "dvr", "sigma_t": 2.0, "albedo": 0.9, "phase": {"type": "hg", "g": 0.5}},
                 size=8)
    integ = mi.load_dict({"type": "dvr_discrete_ordinates", "resolution": 4, "order": 2})
    mi.render(scene, integrator=integ, spp=1)
    first = integ.solution
    mi.render(scene, integrator=integ, spp=1, seed=1)
    # grey: 1 texture channel x (4 moments to l = 1 for S2 + the sun's forward-peak fluence, delta-M f = g²)
    assert integ.solution is first and integ.radiance.shape[-1] == 5


# ------------------------------------------------------------------ parameters (issues 14, 16)
def construct(cls, **values):
    from integrators import params
    props = mi.Properties(cls.name)
    for k, v in values.items():
        props[k] = v
    return params.checked(cls, props)


@pytest.mark.parametrize("solver,field,value,message", [
    ("Zonal", "resolution", 10000, "10000 gives up to 1000000000000 voxels, above the budget max_cells=262144"),
    ("DiscreteOrdinates", "resolution", "100 100 100", "above the budget max_cells=262144"),
    ("SphericalHarmonics", "resolution", -2, "'resolution': -2 is not n >= 0"),
    ("Zonal", "order", 2, "unknown or inapplicable parameter 'order'"),
    ("DiscreteOrdinates", "order", 5, "'order': 5 is not one of 2, 4, 6, 8"),
    ("SphericalHarmonics", "order", 2, "'order': 2 is not one of 1, 3"),
    ("SphericalHarmonics", "method", "gmres", "unknown or inapplicable parameter 'method'"),
    ("Zonal", "method", "newton", "'method': 'newton' is not one of auto, fixed_point, gmres"),
    ("DiscreteOrdinates", "accelerate", "cg", "'accelerate': 'cg' is not one of dsa, none"),
    ("SphericalHarmonics", "direct", "feelers", "'direct': 'feelers' is not one of exact, grid"),
    ("DiscreteOrdinates", "tol", -1.0, "'tol': -1.0 must be a finite number > 0 and <= 0.5"),
    ("Zonal", "tol", float("nan"), "'tol': nan must be"),
    ("SphericalHarmonics", "max_iter", 0, "'max_iter': 0 must be an integer >= 1"),
    ("Zonal", "step_size", 0.0, "'step_size': 0.0 must be a finite number > 0"),
])
def test_bad_solver_parameters_refused_in_one_line(solver, field, value, message):
    from integrators import grid_solvers
    with pytest.raises(om.InputError) as e:
        construct(getattr(grid_solvers, solver), **{field: value})
    assert message in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_solver_settings_reach_the_solver():
    """max_iter=1 stops the solve unconverged (a warning says so); the defaults converge."""
    from integrators import grid_solvers
    scene = cube(size=4)
    for cls, kw in ((grid_solvers.Zonal, {"method": "fixed_point"}), (grid_solvers.DiscreteOrdinates, {}),
                    (grid_solvers.SphericalHarmonics, {})):
        short = construct(cls, resolution=4, max_iter=1, tol=1e-6, **kw)
        with pytest.warns(UserWarning, match="did not converge"):
            mi.render(scene, integrator=short, spp=1)
        assert not short.solution.converged
        default = construct(cls, resolution=4, **kw)
        mi.render(scene, integrator=default, spp=1)
        assert default.solution.converged, cls.name


def test_surface_inside_the_medium_refused():
    """An opaque sphere inside the medium's box: the grid solve could not see it; refused naming it."""
    d = {"type": "scene", "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 4, "height": 4},
                                     "to_world": T().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0])},
         "box": {"type": "cube", "bsdf": {"type": "null"}, "interior": {"type": "dvr", "sigma_t": 1.0}},
         "ball": {"type": "sphere", "radius": 0.3, "bsdf": {"type": "diffuse"}},
         "sun": {"type": "directional", "direction": [0, -1, 0]}}
    from optical_models.app.render import render
    with pytest.raises(om.InputError, match="shape 0 'ball' \\(BSDF SmoothDiffuse\\) lies in the medium's bounding box"):
        render(mi.load_dict(d), integrator=mi.load_dict({"type": "dvr_pn", "resolution": 4}), spp=1)


@pytest.mark.parametrize("light", ["area", "spot"])
def test_sampled_emitters_add_the_multiple_scattering(light):
    """Area and spot emitters enter the solve as sampled solver lights. Measured by
    benchmarks/grid_emitters.py (zonal 8³, 12x12, MC 1024 spp, reference noise ~0.03): relative L2
    single scattering 0.57 / 0.60, zonal 0.078 / 0.16 (area / spot; directional light 0.041). Here
    zonal 6³ against MC at 256 spp (noise ~0.07): the grid must at least halve single scattering's error."""
    scene = sampled_emitter_cube(light)
    ref = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_multiple_mc"}), spp=256, seed=3))
    single = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_single_scatter"}), spp=16))
    grid = np.array(mi.render(scene, integrator=mi.load_dict({"type": "dvr_zonal", "resolution": 6}), spp=16))
    e_single, e_grid = rel_err(single, ref), rel_err(grid, ref)
    assert e_grid < 0.5 * e_single, (e_single, e_grid)


def test_first_scattering_from_the_grid_warns_for_sampled_local_emitters():
    """direct = 'grid' with a spot light: its S_1 comes from the sampled point light (no falloff across the
    medium: zonal / S4 at 8³, relative L2 against dvr_multiple_mc 0.38 against 0.15 with direct = 'exact'),
    so a one-line warning names it; direct = 'exact' renders it without that warning."""
    import warnings
    scene = sampled_emitter_cube("spot")
    for direct in ("grid", "exact"):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mi.render(scene, integrator=mi.load_dict({"type": "dvr_zonal", "resolution": 6, "direct": direct}), spp=1)
        named = [str(w.message) for w in caught if "takes the first scattering of the SpotLight" in str(w.message)]
        assert len(named) == (direct == "grid") and all("\n" not in m for m in named), (direct, named)


def test_thick_cells_warn_in_one_line():
    """A cube of cells of optical depth 2 (sigma_t 8 at 8³ over [-1, 1]^3: all of its first scattering in
    thick cells) warns in one line that names the share and the deepest cell; cells of depth 0.5 do not
    (benchmarks/grid_thick_cells.py: S8 S_ms x0.84 of Monte Carlo's at cell depth 2)."""
    import warnings
    for sigma_t, expect in ((8.0, "100% of the first scattering falls in cells of optical depth > 1 (up to 2)"),
                            (2.0, None)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mi.render(cube(sigma_t, size=8), integrator=mi.load_dict({"type": "dvr_zonal", "resolution": 8}), spp=1)
        thick = [str(w.message) for w in caught if "cells of optical depth" in str(w.message)]
        if expect is None:
            assert thick == [], thick
        else:
            assert len(thick) == 1 and expect in thick[0] and "\n" not in thick[0], thick


def test_every_solver_parameter_in_the_table_is_read():
    """Each solver's docstring table lists what it reads: all of its rows at valid values are accepted."""
    from integrators import grid_solvers, params
    values = dict(step_size=0.1, quadrature="linear", jitter=True, rr_threshold=0.01, max_steps=10, surfaces="black",
                  max_depth=2, rr_depth=3, shadows=False, shadow_mode="cache", cache_resolution=8, resolution="4 4 2",
                  max_cells=64, export="", tol=1e-3, max_iter=20, emitter_samples=4, gather="trilinear", stop="max",
                  directions="product", view_baked=False, accelerate="none", direct="grid")
    orders = {"dvr_zonal": None, "dvr_discrete_ordinates": 2, "dvr_pn": 3}
    methods = {"dvr_zonal": "gmres", "dvr_discrete_ordinates": "source_iteration", "dvr_pn": None}
    for cls in (grid_solvers.Zonal, grid_solvers.DiscreteOrdinates, grid_solvers.SphericalHarmonics):
        names = [n for n, _, _ in params.parameter_table(cls)]
        given = dict(values, order=orders[cls.name], method=methods[cls.name])
        integrator = construct(cls, **{k: given[k] for k in names})
        assert integrator.settings["tol"] == 1e-3 and integrator.settings["max_iter"] == 20, cls.name
        assert set(names) <= set(given), (cls.name, names)
        assert ("order" in names) == (orders[cls.name] is not None), (cls.name, names)
        assert ("method" in names) == (methods[cls.name] is not None), (cls.name, names)
        assert integrator.direct == "grid", cls.name


@pytest.mark.parametrize("name,params", SOLVERS + [("dvr_single_scatter", None)])
def test_rgb_albedo_channels_equal_grey_renders(name, params):
    """A constant RGB albedo (three numbers) renders each channel as the grey medium with that
    channel's albedo (same seed, same march). Measured (4³ solve, 8x8, 2 spp): max relative
    difference 0 (zonal, single scattering), 2.7e-6 (S4), 1.6e-6 (P1): solver convergence only.
    Before the fix eval_optical widened the stored constant to the solve's query points and the
    march failed with "operands have incompatible sizes"."""
    albedo = [0.9, 0.6, 0.3]
    spec = dict({"type": name}, **(dict(resolution=4, **params) if params is not None else {}))
    rgb = np.array(mi.render(cube(albedo=albedo, size=8), integrator=mi.load_dict(spec), spp=2, seed=1))
    for c, a in enumerate(albedo):
        grey = np.array(mi.render(cube(albedo=a, size=8), integrator=mi.load_dict(spec), spp=2, seed=1))
        assert grey[..., c].max() > 0
        assert rel_err(rgb[..., c], grey[..., c]) < 1e-4, (name, c)


def test_rgb_albedo_multiple_mc_renders_twice():
    """dvr_multiple_mc with the same RGB albedo: two renders at different spp (query widths) both
    succeed, channels ordered as their albedos (0.9 > 0.6 > 0.3). Fixed seed (deterministic); measured
    means at 1 spp 0.092 / 0.042 / 0.017, a factor 2 between channels."""
    scene, integ = cube(albedo=[0.9, 0.6, 0.3], size=8), mi.load_dict({"type": "dvr_multiple_mc"})
    for spp in (1, 4):
        mean = np.array(mi.render(scene, integrator=integ, spp=spp, seed=2)).mean(axis=(0, 1))
        assert np.all(np.isfinite(mean)) and mean[0] > mean[1] > mean[2] > 0, mean


def test_stochastic_gather_is_the_trilinear_one_in_expectation():
    """gather = "stochastic" (one texel drawn with its trilinear weight) has the trilinear gather's
    expectation: on a coarse 4³ zonal grid (neighbouring texels differ most), the image means of
    8 renders per mode (independent seeds) agree by a two-sample t test, |t| < 4.5 (14 degrees of
    freedom: false-failure rate ~5e-4). Measured: t = 0.03; the jitter without its half-texel
    shift (nearest texel of X + u/res, biased by half a texel) gave t = 7.4."""
    scene = cube(size=12)
    means = {}
    for gather in ("stochastic", "trilinear"):
        integ = mi.load_dict({"type": "dvr_zonal", "resolution": 4, "gather": gather})
        means[gather] = np.array([np.array(mi.render(scene, integrator=integ, spp=4, seed=s)).mean()
                                  for s in range(8)])
    a, b = means["stochastic"], means["trilinear"]
    t = (a.mean() - b.mean()) / np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    assert abs(t) < 4.5, (t, a.mean(), b.mean())


def hg_cube_seen_by(sensor, origin=(0, 0, 4)):
    """An HG cube (g = 0.5) under a sun, 24x24, seen by a ``sensor`` plugin from ``origin``."""
    sensor_dict = {"type": sensor, "to_world": T().look_at(origin=list(origin), target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 24, "rfilter": {"type": "box"}}}
    if sensor != "orthographic":
        sensor_dict["fov"] = 40
    if sensor == "thinlens":
        sensor_dict.update(aperture_radius=0.05, focus_distance=4.0)
    return mi.load_dict({"type": "scene", "sensor": sensor_dict,
                         "box": {"type": "cube", "bsdf": {"type": "null"},
                                 "interior": {"type": "dvr", "sigma_t": 2.0, "albedo": 0.9,
                                              "phase": {"type": "hg", "g": 0.5}}},
                         "sun": {"type": "directional", "direction": [0.3, -1, -0.4], "irradiance": 2.0}})


@pytest.mark.parametrize("sensor,baked,bound", [("perspective", True, 8e-3), ("orthographic", True, 1e-6),
                                                ("thinlens", False, 0.0)])
def test_view_baked_source_is_the_per_sample_one(sensor, baked, bound):
    """The source baked toward the sensor once per texel (``view_baked``, the default) against the
    moments evaluated per sample (view_baked = false) with the same seed, so the same texels drawn:
    S4 at 8³ on an HG cube (g = 0.5, the angular moments matter), 24x24, 4 spp. Deterministic (fixed
    seed). Perspective: the bake takes ω at the texel centre; measured relative L2 2.5e-3 (the image's
    own noise 0.04), against 0.044 with the view reversed and 0.027 with the sensor's origin twice
    as far: bound 8e-3. Orthographic: one ω for every ray, measured 0. A thin lens (an aperture)
    is not baked: the per-sample moments, the same image."""
    scene = hg_cube_seen_by(sensor)
    images = {}
    for view_baked in (True, False):
        integ = mi.load_dict({"type": "dvr_discrete_ordinates", "order": 4, "resolution": 8, "view_baked": view_baked})
        images[view_baked] = np.array(mi.render(scene, integrator=integ, spp=4, seed=1))
        assert (integ._gather.baked is not None) == (baked and view_baked), (sensor, view_baked)
    assert images[False].max() > 0
    assert rel_err(images[True], images[False]) <= bound, (sensor, rel_err(images[True], images[False]))


def test_view_baked_source_follows_a_moved_sensor():
    """The baked view is kept while the sensor's parameters are unchanged, and baked again when its
    ``to_world`` is set: the cube of test_view_baked_source_is_the_per_sample_one seen from (0, 0, 4),
    then by the same integrator after the sensor moves to (4, 0, 0), against a fresh integrator's
    render of a scene loaded with the sensor at (4, 0, 0). Deterministic (same seed, same solve):
    equal to 1e-6. Measured: 0; the view kept from (0, 0, 4) (the memo keyed by the sensor alone)
    gave a relative L2 of 0.27."""
    def s4():
        return mi.load_dict({"type": "dvr_discrete_ordinates", "order": 4, "resolution": 8})
    integ, scene = s4(), hg_cube_seen_by("perspective")
    mi.render(scene, integrator=integ, spp=4, seed=1)
    params = mi.traverse(scene)
    params["sensor.to_world"] = T().look_at(origin=[4, 0, 0], target=[0, 0, 0], up=[0, 1, 0])
    params.update()
    moved = np.array(mi.render(scene, integrator=integ, spp=4, seed=1))
    fresh = np.array(mi.render(hg_cube_seen_by("perspective", (4, 0, 0)), integrator=s4(), spp=4, seed=1))
    assert fresh.max() > 0
    assert rel_err(moved, fresh) <= 1e-6, rel_err(moved, fresh)
