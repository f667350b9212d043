"""The ray-march core: the quadrature rules' weights and their error order.

Orders as the step h halves (absorption through a smooth grid, reference the
exact integral of the trilinear interpolant): riemann O(h), exact O(h),
linear O(h²). The measured order is the least-squares slope of log error
against log h over h = 0.4 ... 0.05 and must lie within 0.35 of the rule's.
"""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from integrators import march
from helpers import box_scene, dvr, ladder, render

Z = 64                       # grid cells along z over [-1, 1]


def tau_profile():
    centers = -1 + (np.arange(Z) + 0.5) * 2 / Z
    return centers, 0.8 + 0.6 * np.sin(4 * centers + 0.3)


Z_EYE = 0.37                 # the eye sits inside the medium so that tau' != 0 at the ray's start
                             # (the clamped interpolant is flat at the faces: there the trapezoid
                             # would superconverge and hide the O(h²) term)


def exact_optical_depth():
    centers, values = tau_profile()
    z = np.linspace(-1, Z_EYE, 2_000_001)
    return np.trapezoid(np.interp(z, centers, values), z)


def measured_order(quadrature, steps=(0.4, 0.2, 0.1, 0.05)):
    _, values = tau_profile()
    field = np.broadcast_to(values[:, None, None], (Z, 2, 2))
    expected = math.exp(-exact_optical_depth())
    errors = []
    for h in steps:
        img = render(box_scene(ladder("dvr_absorption", quadrature=quadrature, step_size=h), dvr(field),
                               res=1, view=1e-3, origin=(0, 0, Z_EYE), sensor_medium=True))
        errors.append(abs(img[0, 0, 0] - expected))
    return np.polyfit(np.log(steps), np.log(errors), 1)[0], errors


@pytest.mark.parametrize("quadrature", sorted(march.QUADRATURES))
def test_convergence_order(quadrature):
    order, errors = measured_order(quadrature)
    assert abs(order - march.QUADRATURES[quadrature]) < 0.35, (order, errors)


def test_phi_functions_accurate_and_finite():
    """phi1, phi2 against float64 closed forms (rel. 2e-6) for x in [0, 1e6]; finite derivatives."""
    x = np.concatenate([[0.0], np.logspace(-9, 6, 200)])
    xd = mi.Float(x)
    dr.enable_grad(xd)
    p1, p2 = march.phi1(xd), march.phi2(xd)
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = np.where(x > 0, -np.expm1(-x) / x, 1.0)
        e2 = np.where(x > 1e-4, (-np.expm1(-x) - x * np.exp(-x)) / x ** 2, 0.5 - x / 3)
    np.testing.assert_allclose(p1.numpy(), e1, rtol=2e-6)
    np.testing.assert_allclose(p2.numpy(), e2, rtol=2e-6)
    dr.backward(p1 + p2)
    assert np.all(np.isfinite(dr.grad(xd).numpy()))


@pytest.mark.parametrize("quadrature", sorted(march.QUADRATURES))
def test_step_rule_bounds(quadrature):
    """For tau·h from 1e-10 to 1e5: 0 <= T <= 1, weights finite and >= 0, no NaN."""
    tau = mi.Spectrum(mi.Float(np.logspace(-9, 6, 64)))
    T, log_T, A, B = march.step_rule(quadrature, mi.Float(0.1), tau, tau * 0.5)
    for v in (T, A, B):
        a = np.array(v)
        assert np.all(np.isfinite(a)) and np.all(a >= 0), (quadrature, a)
    assert np.all(np.array(T) <= 1) and np.all(np.isfinite(np.array(log_T)))


def test_unknown_quadrature_is_refused():
    from optical_models.errors import InputError
    with pytest.raises(Exception, match="quadrature"):
        render(box_scene(ladder("dvr_absorption", quadrature="simpson"), dvr(1.0), res=1))
    assert issubclass(InputError, ValueError)


def test_report_orders(capsys):
    """Print the measured orders (for the report); asserts nothing beyond test_convergence_order."""
    with capsys.disabled():
        for q in sorted(march.QUADRATURES):
            order, errors = measured_order(q)
            print("\n%s: measured order %.2f, errors %s" % (q, order, ", ".join("%.2e" % e for e in errors)))


def test_shadow_feeler_stops_short_of_the_light():
    """A feeler toward a sample on a spherical area light sees T = 1 in vacuum and exp(-tau·l) through
    a slab of medium: it ends at maxt (Ray3f's third positional argument is the time, which once
    let feelers run on and hit the light's own shape) and short of it by the shadow epsilon."""
    scene = mi.load_dict({"type": "scene",
                          "lamp": {"type": "sphere", "center": [0, 0, 3], "radius": 0.5,
                                   "emitter": {"type": "area", "radiance": 1.0}},
                          "box": {"type": "cube", "bsdf": {"type": "null"},
                                  "interior": {"type": "homogeneous", "sigma_t": 0.5},
                                  "to_world": mi.ScalarTransform4f().translate([0, 0, 1]).scale([5, 5, 0.5])}})
    n = 256
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(1, n)
    for z, tau_l in ((2.2, 0.0), (-1.0, 0.5)):     # above the slab, below it (1 unit of medium)
        it = dr.zeros(mi.Interaction3f, n)
        it.p = mi.Point3f(0, 0, z)
        ds, _ = scene.sample_emitter_direction(it, sampler.next_2d(), False)
        from integrators.terms import shadow_maxt
        feeler = march.Marcher(scene, end="transmittance", rr_threshold=0)
        T, _ = feeler.march(dr.ADMode.Primal, sampler, it.p, ds.d, shadow_maxt(ds), 0, True)
        expected = np.exp(-tau_l / np.abs(np.array(ds.d.z)))     # slant path through the slab
        np.testing.assert_allclose(np.array(T[0]), expected, rtol=1e-4)
