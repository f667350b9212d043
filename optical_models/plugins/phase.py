"""The ``blinn`` phase function plugin: Blinn's Lambertian-sphere phase function.

Paper §5: for spheres much larger than the wavelength whose surface reflects by
Lambert's law, p = (8/3π)(sin α + (π − α) cos α) with α = π − Θ the phase
angle; divided by 4π it is normalised to 1 over the sphere:

    p(Θ) = 2/(3π²)·(sin Θ − Θ cos Θ),      cos Θ = dot(−wi, wo)

(Mitsuba: ``mei.wi = −ray.d`` points back towards the light, forward is
wo = −wi). p is 0 straight forward and 2/(3π) straight back: Lambertian spheres
scatter towards the light.

Sampling inverts the marginal CDF of Θ exactly (up to float rounding),
F(Θ) = (4Θ + 2Θ cos 2Θ − 3 sin 2Θ)/(6π), by Newton's method on F^(1/5) for
u < 1/2 and on sqrt(1 − F) for u >= 1/2 (both regular at their end point), with
a uniform azimuth; the returned pdf is the value, so the weight is exactly 1.

The numpy versions (``blinn_numpy``, ``hg_numpy``) live in
``optical_models.physics.reference`` so that they import without a Mitsuba variant.
"""
import math

import drjit as dr
import mitsuba as mi

from optical_models.physics.reference import BLINN_CDF_SERIES, BLINN_NORM, BLINN_SERIES, blinn_numpy, hg_numpy, horner

__all__ = ["BlinnPhase", "register", "blinn_numpy", "hg_numpy"]

_NEWTON_STEPS = 4   # 3 reach float32 precision (|F(Θ(u)) − u| < 4e-7); one spare
_LOW_SLOPE = (4 / (45 * math.pi)) ** 0.2                # d F^(1/5)/dΘ at Θ = 0
_HIGH_SLOPE = math.sqrt(2 / 3)                          # d sqrt(1 − F)/dφ at φ = 0


def _sin_minus_theta_cos(theta, sin_t, cos_t):
    """sin Θ − Θ cos Θ, by its Taylor series where the closed form cancels."""
    series = theta * theta * theta * horner(theta * theta, BLINN_SERIES)
    return dr.select(theta < 1, series, dr.maximum(sin_t - theta * cos_t, 0))


def _cdf(theta):
    """F(Θ) (see module docstring), by its Taylor series for Θ < 1."""
    t2 = theta * theta
    series = t2 * t2 * theta * horner(t2, BLINN_CDF_SERIES)
    direct = 4 * theta + 2 * theta * dr.cos(2 * theta) - 3 * dr.sin(2 * theta)
    return dr.select(theta < 1, series, direct) * (1 / (6 * math.pi))


def _sample_theta(u):
    """(sin Θ, cos Θ) of the scattering angle Θ with F(Θ) = u, u uniform on [0, 1].

    Near Θ = π the angle is carried as φ = π − Θ, so cos Θ = −cos φ keeps full
    precision where the function peaks.
    """
    low = u < 0.5
    # unknown x: Θ for u < 1/2 (F(x) = u), φ = π − Θ otherwise (1 − F(π − φ) = 1 − u,
    # with 1 − F(π − φ) = (2/3) sin²φ + F(φ)); solve h(x) = target, h regular at 0.
    target = dr.select(low, dr.power(u, 0.2), dr.sqrt(1 - u))
    x = dr.select(low, dr.power(45 * math.pi / 4 * u, 0.2), dr.sqrt(1.5 * (1 - u)))
    x = dr.clip(x, 0, math.pi)
    for _ in range(_NEWTON_STEPS):
        sin_x, cos_x = dr.sincos(x)
        F = _cdf(x)
        G = F + (2 / 3) * sin_x * sin_x
        h = dr.select(low, dr.power(F, 0.2), dr.sqrt(G))
        # dF/dΘ = (4/3π) sin Θ (sin Θ − Θ cos Θ); dG/dφ = (4/3π) sin φ (sin φ + (π − φ) cos φ)
        dF = (4 / (3 * math.pi)) * sin_x * _sin_minus_theta_cos(x, sin_x, cos_x)
        dG = (4 / (3 * math.pi)) * sin_x * (sin_x + (math.pi - x) * cos_x)
        dh = dr.select(low, dF / (5 * dr.power(F, 0.8)), dG / (2 * h))
        dh = dr.select(h > 1e-12, dh, dr.select(low, _LOW_SLOPE, _HIGH_SLOPE))
        x = dr.clip(x - (h - target) / dh, 0, math.pi)
    sin_x, cos_x = dr.sincos(x)
    return sin_x, dr.select(low, cos_x, -cos_x)


def blinn_eval(cos_theta, sin_theta):
    """p(Θ) = 2/(3π²)(sin Θ − Θ cos Θ) from cos Θ and sin Θ >= 0 (Dr.Jit arrays)."""
    theta = dr.atan2(sin_theta, cos_theta)
    return BLINN_NORM * _sin_minus_theta_cos(theta, sin_theta, cos_theta)


class BlinnPhase(mi.PhaseFunction):
    r"""Blinn's Lambertian-sphere phase function (``blinn``)

    .. pluginparameters::

     (none: p is fixed by the sphere model; Mitsuba refuses any property given)

    p(Θ) = 2/(3π²)(sin Θ − Θ cos Θ) (paper §5), sampled exactly by inverting its
    marginal CDF (module docstring), so the sample weight is 1. **Where it
    fails:** it models large Lambertian spheres only (no wavelength-scale
    particles); float32 Newton iterations leave |F(Θ(u)) − u| < 4e-7.
    """

    def __init__(self, props):
        mi.PhaseFunction.__init__(self, props)
        self.m_flags = mi.PhaseFunctionFlags.Anisotropic

    def eval_pdf(self, ctx, mei, wo, active=True):
        cos_theta = -dr.dot(mei.wi, wo)
        sin_theta = dr.norm(dr.cross(mei.wi, wo))
        value = dr.select(active, blinn_eval(cos_theta, sin_theta), 0)
        return mi.Spectrum(value), value

    def sample(self, ctx, mei, sample1, sample2, active=True):
        sin_t, cos_t = _sample_theta(sample2.x)
        sin_p, cos_p = dr.sincos(2 * math.pi * sample2.y)
        wo = mi.Frame3f(-mei.wi).to_world(mi.Vector3f(sin_t * cos_p, sin_t * sin_p, cos_t))
        _, pdf = self.eval_pdf(ctx, mei, wo, active)
        weight = dr.select(active & (pdf > 0), 1.0, 0.0)   # value == pdf
        return wo, mi.Spectrum(weight), pdf

    def to_string(self):
        return "BlinnPhase[Lambertian sphere, p = 2/(3 pi^2) (sin t - t cos t)]"


def register():
    mi.register_phase("blinn", lambda props: BlinnPhase(props))
