"""The `blinn` phase function plugin, and Mitsuba's `hg` / `isotropic` against our conventions.

Statistical checks: the chi-square tests run with fixed seeds at a family-wise
significance of 1% (Šidák-corrected over all chi-square tests of this file);
the variance and volpath comparisons use fixed seeds and 5-sigma bounds
(false-failure rate < 1e-6 each if the code is right).
"""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from mitsuba.chi2 import ChiSquareTest, PhaseFunctionAdapter, SphericalDomain

from optical_models.physics import reference as ref

TILTED = [0.6, 0.0, 0.8]
OBLIQUE = [-0.48, 0.6, -0.64]
# SphericalDomain bins (phi, cos theta) about +z; a peak at a pole (hg g = 0.9 with
# wi = ±z) is under-resolved by the reference quadrature itself (PDF sum 1.08), so
# peaked lobes are tested at tilted wi.
CHI2_CASES = [
    ("blinn", {"type": "blinn"}, [0.0, 0.0, 1.0]),
    ("blinn", {"type": "blinn"}, TILTED),
    ("blinn", {"type": "blinn"}, OBLIQUE),
    ("hg", {"type": "hg", "g": -0.7}, TILTED),
    ("hg", {"type": "hg", "g": 0.0}, [0.0, 0.0, 1.0]),
    ("hg", {"type": "hg", "g": 0.5}, OBLIQUE),
    ("hg", {"type": "hg", "g": 0.9}, TILTED),
    ("hg", {"type": "hg", "g": 0.9}, [1.0, 0.0, 0.0]),
    ("isotropic", {"type": "isotropic"}, [0.0, 0.0, 1.0]),
    ("isotropic", {"type": "isotropic"}, TILTED),
    ("isotropic", {"type": "isotropic"}, OBLIQUE),
]


def _mei(wi, n):
    mei = dr.zeros(mi.MediumInteraction3f, n)
    mei.wi = mi.Vector3f(*[float(c) for c in wi])
    mei.sh_frame = mi.Frame3f(mei.wi)
    return mei


def _eval(phase, wi, wo):
    """Plugin value (first channel) for unit wi and an (N, 3) array of wo."""
    wo = np.asarray(wo, dtype=np.float64)
    value, pdf = phase.eval_pdf(mi.PhaseFunctionContext(), _mei(wi, len(wo)),
                                mi.Vector3f(*[mi.Float(wo[:, i]) for i in range(3)]))
    return np.array(value)[0].astype(np.float64), pdf.numpy().astype(np.float64)


def _directions_at(wi, theta):
    """Unit directions at scattering angle theta from the forward direction -wi."""
    forward = -np.asarray(wi, dtype=np.float64)
    side = np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    theta = np.asarray(theta)[:, None]
    return np.cos(theta) * forward + np.sin(theta) * side


@pytest.mark.parametrize("name, plugin, wi", CHI2_CASES,
                         ids=["%s-%s-%s" % (n, p.get("g", ""), "_".join("%g" % c for c in w))
                              for n, p, w in CHI2_CASES])
def test_chi2_sampling_matches_pdf(name, plugin, wi):
    sample, pdf = PhaseFunctionAdapter(name, plugin, wi=wi)
    chi2 = ChiSquareTest(domain=SphericalDomain(), sample_func=sample, pdf_func=pdf,
                         sample_dim=3, res=101, ires=8, seed=7)
    passed = chi2.run(0.01, test_count=len(CHI2_CASES), quiet=True)
    print("%s %s wi=%s p-value %.4f" % (name, plugin, wi, chi2.p_value))
    assert passed, chi2.messages


def test_blinn_numpy_integrates_to_one():
    x, w = np.polynomial.legendre.leggauss(64)
    theta = 0.5 * math.pi * (x + 1)
    total = 2 * math.pi * 0.5 * math.pi * np.sum(w * ref.blinn_numpy(np.cos(theta)) * np.sin(theta))
    assert abs(total - 1) < 1e-12


def test_plugin_integrates_to_one_over_the_sphere():
    phase = mi.load_dict({"type": "blinn"})
    wi = np.array(OBLIQUE)
    x, w = np.polynomial.legendre.leggauss(200)     # cos of the global polar angle
    phi = (np.arange(400) + 0.5) * 2 * math.pi / 400
    z, p = np.meshgrid(x, phi, indexing="ij")
    s = np.sqrt(1 - z * z)
    wo = np.stack([s * np.cos(p), s * np.sin(p), z], axis=-1).reshape(-1, 3)
    value, pdf = _eval(phase, wi, wo)
    total = np.sum(value.reshape(z.shape) * w[:, None]) * 2 * math.pi / 400
    assert abs(total - 1) < 1e-4
    np.testing.assert_array_equal(value, pdf)


def test_matches_paper_form_over_four_pi():
    phase = mi.load_dict({"type": "blinn"})
    alpha = np.array([0.0, 0.3, 1.0, math.pi / 2, 2.0, 2.9, math.pi])   # phase angle
    theta = math.pi - alpha                                             # scattering angle
    expected = ref.blinn_paper(alpha)
    np.testing.assert_allclose(ref.blinn_numpy(np.cos(theta)), expected, rtol=1e-12, atol=1e-15)
    for wi in ([0.0, 0.0, 1.0], OBLIQUE):
        value, _ = _eval(phase, wi, _directions_at(wi, theta))
        np.testing.assert_allclose(value, expected, rtol=1e-5, atol=1e-7)


def test_backward_peaked():
    phase = mi.load_dict({"type": "blinn"})
    wi = np.array(TILTED)
    value, _ = _eval(phase, wi, np.array([wi, -wi]))     # theta = pi (towards the light), 0
    assert value[0] == pytest.approx(2 / (3 * math.pi), rel=1e-6)
    assert value[1] < 1e-7
    assert value[0] > value[1]
    # mean cosine of a Lambertian sphere is -4/9
    x, w = np.polynomial.legendre.leggauss(64)
    theta = 0.5 * math.pi * (x + 1)
    g = math.pi ** 2 * np.sum(w * ref.blinn_numpy(np.cos(theta)) * np.cos(theta) * np.sin(theta))
    assert g == pytest.approx(-4 / 9, abs=1e-12)


def test_sample_weight_is_one_and_pdf_is_the_value():
    phase = mi.load_dict({"type": "blinn"})
    n = 4096
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(3, n)
    mei = _mei(OBLIQUE, n)
    ctx = mi.PhaseFunctionContext()
    wo, weight, pdf = phase.sample(ctx, mei, sampler.next_1d(), sampler.next_2d())
    value, pdf2 = phase.eval_pdf(ctx, mei, wo)
    assert np.all(np.array(weight) == 1)
    np.testing.assert_array_equal(pdf.numpy(), pdf2.numpy())
    np.testing.assert_array_equal(np.array(value)[0], pdf.numpy())
    np.testing.assert_allclose(dr.norm(wo).numpy(), 1, atol=2e-6)
    # the sampled scattering angles follow F^-1: F(theta) is uniform (KS bound, 1e-6 false rate)
    cos_t = -dr.dot(mei.wi, wo).numpy().astype(np.float64)
    u = np.sort(ref.blinn_cdf(np.arccos(np.clip(cos_t, -1, 1))))
    ks = np.max(np.abs(u - (np.arange(n) + 0.5) / n))
    assert ks < 2.7 / math.sqrt(n)


def test_importance_sampling_beats_uniform():
    """Estimate ∫ p(wi, w) f(w) dw, f(w) = 1 + 3 w_z², by phase sampling and by uniform sampling."""
    phase = mi.load_dict({"type": "blinn"})
    n = 1 << 16
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(11, n)
    mei = _mei(TILTED, n)
    ctx = mi.PhaseFunctionContext()
    wo, weight, _ = phase.sample(ctx, mei, sampler.next_1d(), sampler.next_2d())
    est_is = (np.array(weight)[0] * (1 + 3 * wo.z.numpy() ** 2)).astype(np.float64)
    wu = mi.warp.square_to_uniform_sphere(sampler.next_2d())
    value, _ = phase.eval_pdf(ctx, mei, wu)
    est_uni = (4 * math.pi * np.array(value)[0] * (1 + 3 * wu.z.numpy() ** 2)).astype(np.float64)
    se = math.sqrt((est_is.var() + est_uni.var()) / n)
    assert abs(est_is.mean() - est_uni.mean()) < 5 * se
    print("variance: phase sampling %.4f, uniform %.4f" % (est_is.var(), est_uni.var()))
    assert est_is.var() < 0.25 * est_uni.var()


def test_to_string_and_flags():
    phase = mi.load_dict({"type": "blinn"})
    assert "BlinnPhase" in str(phase)
    assert mi.has_flag(phase.m_flags, mi.PhaseFunctionFlags.Anisotropic)


def _cube_scene(phase, light_dir, spp):
    T = mi.ScalarTransform4f
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": 2},   # single scattering with shadows
        "sensor": {"type": "orthographic",
                   "to_world": T().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0])
                   @ T().scale([1e-3, 1e-3, 1]),
                   "film": {"type": "hdrfilm", "width": 1, "height": 1, "pixel_format": "rgb",
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": spp}},
        "light": {"type": "directional", "direction": list(light_dir),
                  "irradiance": {"type": "rgb", "value": 1.0}},
        "cube": {"type": "cube", "bsdf": {"type": "null"},
                 "interior": {"type": "homogeneous", "sigma_t": 1.0, "albedo": 0.8,
                              "phase": phase}},
    })


@pytest.mark.parametrize("plugin, numpy_phase", [
    ({"type": "blinn"}, ref.blinn_numpy),
    ({"type": "hg", "g": 0.5}, lambda c: ref.hg_numpy(c, 0.5)),
    ({"type": "hg", "g": -0.5}, lambda c: ref.hg_numpy(c, -0.5)),
], ids=["blinn", "hg+0.5", "hg-0.5"])
def test_volpath_single_scatter_matches_box_reference(plugin, numpy_phase):
    """volpath (max_depth 2) through a homogeneous cube with the phase nested in the medium,
    against reference.box_single_scatter on the same (nearly single) ray. The light comes
    from behind the camera, so the backward-peaked Blinn function is bright and a flipped
    cos Θ convention would make it ~0."""
    light = np.array([0.3, 0.2, -1.0])
    light /= np.linalg.norm(light)
    scene = _cube_scene(plugin, light, spp=4096)
    values = np.array([np.array(mi.render(scene, seed=s)).mean() for s in range(8)])
    assert np.all(np.isfinite(values)) and np.all(values > 0)
    expected = ref.box_single_scatter(1.0, 0.8, 1.0, [-1] * 3, [1] * 3, [0, 0, 3], [0, 0, -1],
                                      light, numpy_phase)
    se = values.std(ddof=1) / math.sqrt(len(values))
    print("volpath %.5f +- %.5f, reference %.5f" % (values.mean(), se, expected))
    assert abs(values.mean() - expected) < 5 * se + 1e-3 * expected   # 1e-3: pixel footprint


def test_volpath_furnace_with_blinn():
    """Albedo 1 in a uniform environment returns the environment (reference.furnace);
    multiple scattering makes volpath continue paths with BlinnPhase.sample, so a wrong
    sample weight or pdf biases the result."""
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": -1},
        "sensor": {"type": "perspective", "fov": 30,
                   "to_world": T().look_at(origin=[0, 0, 6], target=[0, 0, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": 64}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}},
        "cube": {"type": "cube", "bsdf": {"type": "null"},
                 "interior": {"type": "homogeneous", "sigma_t": 3.0, "albedo": 1.0,
                              "phase": {"type": "blinn"}}},
    })
    values = np.array([np.array(mi.render(scene, seed=s)).mean() for s in range(6)])
    se = values.std(ddof=1) / math.sqrt(len(values))
    print("furnace: %.5f +- %.5f (expected 0.5)" % (values.mean(), se))
    assert abs(values.mean() - float(ref.furnace(0.5))) < 5 * se + 1e-4
