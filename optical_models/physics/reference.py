"""Closed forms for homogeneous media: the tests' oracle and dvr_auto's estimates.

Pure numpy (no Mitsuba). Symbols follow Max, "Optical Models for Direct Volume
Rendering" (1995):

    tau     extinction coefficient per unit length (1/scene unit)
    D       length of the ray inside the medium
    I0      background intensity entering the far end of the ray
    C       emitted colour per unit projected area; particle model g = C·tau
    a       albedo (scattered fraction of the extinction)
    p       phase function, normalised to 1 over the sphere (isotropic 1/4π)
    E       irradiance of a distant light, measured on a plane perpendicular
            to its direction (Mitsuba's ``directional`` ``irradiance``)
    mu0     cosine between the slab normal and the direction towards the light
    mu      cosine between the slab normal and the direction towards the eye
    tau0    optical thickness of a slab, tau·thickness

Every ray integral here is eq.(14) of the paper,
    I = I0·T(0,D) + ∫_0^D g(s)·T(s) ds,   T(s) = exp(-tau·s),
with g = C·tau (emission) and/or g = a·tau·p·E·T_light (single scattering; the
"shadow feeler" T_light = 1 without shadows). The scattered parts below do not
include the background, which adds ``beer_lambert(I0, tau, D)``.

Phase functions are functions of cos Θ, Θ the scattering angle between the
light's propagation direction and the scattered propagation direction
(Θ = 0 is forward).
"""
import math

import numpy as np

from optical_models.errors import InputError
from optical_models.physics.series import horner

# sin θ − θ cos θ = θ³ Σ_k BLINN_SERIES[k] θ^(2k) (Taylor), used where the closed
# form cancels (small θ); the next term is below 6e-9 relative for θ < 1.
BLINN_SERIES = (1 / 3, -1 / 30, 1 / 840, -1 / 45360, 1 / 3991680)
# 6π·F(θ) = θ⁵ Σ_k BLINN_CDF_SERIES[k] θ^(2k) for the sampling CDF F (see
# blinn_cdf); the next term is below 1e-8 relative for θ < 1.
BLINN_CDF_SERIES = tuple(8 * c for c in (1 / 15, -4 / 315, 1 / 945, -8 / 155925, 2 / 1216215,
                                         -8 / 212837625))
BLINN_NORM = 2 / (3 * math.pi ** 2)   # (8/3π)/(4π): paper's form normalised to 1


def blinn_numpy(cos_theta):
    """Blinn's Lambertian-sphere phase function, normalised to 1 over the sphere.

    The paper's §5 form (8/3π)(sin α + (π − α) cos α) of the phase angle
    α = π − Θ, divided by 4π. In the scattering angle Θ it reads
    p(Θ) = 2/(3π²)·(sin Θ − Θ cos Θ): 0 forward (Θ = 0), 2/(3π) straight back
    towards the light (Θ = π) -- Lambertian spheres scatter backwards.
    """
    c = np.clip(np.asarray(cos_theta, dtype=np.float64), -1.0, 1.0)
    theta = np.arccos(c)
    small = theta < 0.1
    series = theta ** 3 * horner(theta * theta, BLINN_SERIES)
    direct = np.sqrt(np.maximum(1.0 - c * c, 0.0)) - theta * c
    return BLINN_NORM * np.where(small, series, np.maximum(direct, 0.0))


def blinn_paper(alpha):
    """The paper's form (8/3π)(sin α + (π − α) cos α) of the phase angle α, over 4π."""
    alpha = np.asarray(alpha, dtype=np.float64)
    return 8 / (3 * math.pi) * (np.sin(alpha) + (math.pi - alpha) * np.cos(alpha)) / (4 * math.pi)


def blinn_cdf(theta):
    """F(Θ) = 2π ∫_0^Θ p(t) sin t dt = (4Θ + 2Θ cos 2Θ − 3 sin 2Θ) / (6π).

    The marginal distribution of the scattering angle that ``blinn`` samples;
    F(π − φ) = 1 − (2/3) sin²φ − F(φ), used for accuracy near Θ = π.
    """
    theta = np.asarray(theta, dtype=np.float64)
    direct = (4 * theta + 2 * theta * np.cos(2 * theta) - 3 * np.sin(2 * theta)) / (6 * math.pi)
    series = theta ** 5 * horner(theta * theta, BLINN_CDF_SERIES) / (6 * math.pi)
    return np.where(theta < 0.1, series, direct)


def hg_numpy(cos_theta, g):
    """Henyey–Greenstein, (1/4π)(1 − g²)/(1 + g² − 2g cos Θ)^(3/2); g > 0 forward.

    Equal to Mitsuba's ``hg`` with cos Θ = dot(-wi, wo); 1/4π at g = 0.
    """
    c = np.asarray(cos_theta, dtype=np.float64)
    return (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * c) ** 1.5)


def beer_lambert(I0, tau, D):
    """Absorption only (paper §2): I = I0·exp(−tau·D)."""
    return np.asarray(I0, dtype=np.float64) * np.exp(-np.asarray(tau, dtype=np.float64) * D)


def emission_only(I0, C, tau, D):
    """Emission only (paper §3), particle model g = C·tau, no attenuation: I = I0 + C·tau·D."""
    return np.asarray(I0, dtype=np.float64) + np.asarray(C, dtype=np.float64) * tau * D


def emission_absorption(I0, C, tau, D):
    """Emission and absorption (paper §4.2): I = I0·T + C·(1 − T), T = exp(−tau·D)."""
    T = np.exp(-np.asarray(tau, dtype=np.float64) * D)
    return np.asarray(I0, dtype=np.float64) * T + np.asarray(C, dtype=np.float64) * (1 - T)


def furnace(L_env):
    """Albedo 1, no emission, in a uniform environment of radiance L_env: I = L_env.

    L = L_env everywhere solves the transfer equation for every tau field and
    phase function (extinction and in-scattering cancel), so every model with
    multiple scattering must return the environment. With albedo a < 1 there is
    no closed form: the answer depends on the medium's shape and optical size
    (only L_env·T <= I <= L_env along a ray holds).
    """
    return np.asarray(L_env, dtype=np.float64)


def _positive_cosine(name, value):
    value = np.asarray(value, dtype=np.float64)
    if np.any(~(value > 0)) or np.any(value > 1):
        raise InputError("optical_models.physics.reference: field %r: %s must lie in (0, 1]"
                         % (name, np.array2string(value, threshold=5)))
    return value


def _phase_value(phase, cos_scatter):
    return phase(cos_scatter) if callable(phase) else np.asarray(phase, dtype=np.float64)


def _one_minus_exp_over(x):
    """h(x) = (1 − e^(−x))/x with h(0) = 1, stable for all x >= 0."""
    x = np.asarray(x, dtype=np.float64)
    safe = np.where(x > 1e-12, x, 1.0)
    return np.where(x > 1e-12, -np.expm1(-safe) / safe, 1.0 - 0.5 * x)


def scatter_cosine(mu0, mu, dphi=0.0, transmitted=False):
    """cos Θ between the light's propagation direction and the scattered one.

    Towards the light: (sqrt(1 − mu0²), 0, mu0); towards the eye:
    (sqrt(1 − mu²) cos dphi, sqrt(1 − mu²) sin dphi, ±mu) (+ above the slab,
    reflected; − below it, transmitted). Light propagates along minus the first.
    dphi = 0, mu = mu0 is exact backscatter when reflected; dphi = π, mu = mu0 is
    straight forward when transmitted.
    """
    s0 = np.sqrt(np.maximum(1 - np.asarray(mu0, dtype=np.float64) ** 2, 0))
    s = np.sqrt(np.maximum(1 - np.asarray(mu, dtype=np.float64) ** 2, 0))
    return -(s0 * s * np.cos(dphi)) + (mu0 * mu if transmitted else -mu0 * mu)


def slab_reflected(E, albedo, tau, thickness, mu0, mu, phase, dphi=0.0, shadows=True):
    """Single-scattered radiance leaving the top of a homogeneous slab.

    A slab of optical thickness tau0 = tau·thickness is lit from above by a
    distant light of irradiance E at cosine mu0 and viewed from above at
    cosine mu. At depth z the source is g = a·tau·p(Θ)·E·T_light(z) and the
    path to the eye has transmittance exp(−tau·z/mu); integrating dz/mu over the
    slab:

    with shadows, T_light = exp(−tau·z/mu0):
        I_up = a·E·p(Θ)·mu0/(mu + mu0)·[1 − exp(−tau0·(1/mu + 1/mu0))]
    without shadows, T_light = 1 (the light is unattenuated inside the slab;
    the particle model with C = a·p(Θ)·E):
        I_up = a·E·p(Θ)·[1 − exp(−tau0/mu)]

    Both are evaluated as a·E·p·(tau0/mu)·h(x), h(x) = (1 − e^(−x))/x.
    ``phase`` is p(Θ) as a number, or a callable of cos Θ (``scatter_cosine``).
    """
    mu0, mu = _positive_cosine("mu0", mu0), _positive_cosine("mu", mu)
    tau0 = np.asarray(tau, dtype=np.float64) * thickness
    p = _phase_value(phase, scatter_cosine(mu0, mu, dphi, transmitted=False))
    x = tau0 / mu + tau0 / mu0 if shadows else tau0 / mu
    return np.asarray(albedo, dtype=np.float64) * E * p * tau0 / mu * _one_minus_exp_over(x)


def slab_transmitted(E, albedo, tau, thickness, mu0, mu, phase, dphi=0.0, shadows=True):
    """Single-scattered radiance leaving the bottom of a homogeneous slab.

    Same slab and light as ``slab_reflected``, viewed from below at cosine mu.
    The source at depth z reaches the eye through exp(−tau·(thickness − z)/mu):

    with shadows (mu ≠ mu0):
        I_down = a·E·p(Θ)·mu0/(mu − mu0)·[exp(−tau0/mu) − exp(−tau0/mu0)]
    and its limit mu = mu0:
        I_down = a·E·p(Θ)·(tau0/mu0)·exp(−tau0/mu0),
    both evaluated stably (no overflow, no 0/0) as
        I_down = a·E·p·(tau0/mu)·exp(−min(A, B))·h(|A − B|),  A = tau0/mu, B = tau0/mu0;
    without shadows the slab glows like the particle model with C = a·p(Θ)·E:
        I_down = a·E·p(Θ)·[1 − exp(−tau0/mu)].
    """
    mu0, mu = _positive_cosine("mu0", mu0), _positive_cosine("mu", mu)
    tau0 = np.asarray(tau, dtype=np.float64) * thickness
    p = _phase_value(phase, scatter_cosine(mu0, mu, dphi, transmitted=True))
    A, B = tau0 / mu, tau0 / mu0
    if shadows:
        shape = np.exp(-np.minimum(A, B)) * _one_minus_exp_over(np.abs(A - B))
    else:
        shape = _one_minus_exp_over(A)
    return np.asarray(albedo, dtype=np.float64) * E * p * tau0 / mu * shape


def _box_exit_lengths(x, u, box_min, box_max):
    """Distance from points x (N, 3) along unit u to the box boundary (N,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(u > 0, box_max, box_min)
        t = np.where(u != 0, (bound - x) / np.where(u != 0, u, 1.0), np.inf)
    return np.maximum(np.min(t, axis=-1), 0.0)


def box_single_scatter(E, albedo, tau, box_min, box_max, origin, direction, light_dir, phase,
                       shadows=True, nodes=12):
    """Single-scattered radiance reaching ``origin`` from a homogeneous box.

    The eye ray x(t) = origin + t·direction crosses the box on [t0, t1]; light
    of irradiance E propagates along ``light_dir``. The radiance arriving at the
    eye (flowing along −direction) is eq.(14) without background:

        I = ∫_t0^t1 a·tau·p(Θ)·E·exp(−tau·l(x(t)))·exp(−tau·(t − t0)) dt,
        cos Θ = dot(light_dir, −direction),

    l(x) the distance from x to the box boundary towards the light (the shadow
    feeler; l = 0 without shadows). l is piecewise linear in t, so the integral
    is split where the exit face of the shadow ray changes, each piece into
    panels across which the exponent changes by at most 1, and each panel is
    integrated by ``nodes``-point Gauss–Legendre: relative error below 1e-12.
    """
    box_min = np.asarray(box_min, dtype=np.float64)
    box_max = np.asarray(box_max, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    w = np.asarray(light_dir, dtype=np.float64)
    u = -w / np.linalg.norm(w)                       # towards the light
    parallel = d == 0
    if np.any(parallel & ((o < box_min) | (o > box_max))):
        return 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = np.where(parallel, -np.inf, (box_min - o) / np.where(parallel, 1.0, d))
        tb = np.where(parallel, np.inf, (box_max - o) / np.where(parallel, 1.0, d))
    t0 = max(np.max(np.minimum(ta, tb)), 0.0)
    t1 = np.min(np.maximum(ta, tb))
    if not t1 > t0:
        return 0.0
    p = float(_phase_value(phase, np.dot(-u, -d)))
    # Breakpoints: where two faces' shadow distances c_i(t) = alpha_i + beta_i·t cross.
    axes = np.nonzero(u)[0]
    bound = np.where(u > 0, box_max, box_min)
    alpha = (bound[axes] - o[axes]) / u[axes]
    beta = -d[axes] / u[axes]
    breaks = [t0, t1]
    if shadows:
        for i in range(len(axes)):
            for j in range(i + 1, len(axes)):
                if beta[i] != beta[j]:
                    tc = (alpha[j] - alpha[i]) / (beta[i] - beta[j])
                    if t0 < tc < t1:
                        breaks.append(tc)
    breaks = np.sort(breaks)
    gx, gw = np.polynomial.legendre.leggauss(nodes)
    total = 0.0
    for lo, hi in zip(breaks[:-1], breaks[1:]):
        # exponent −tau·(l + t) has slope −tau·(1 + beta_j), j the face the shadow ray exits
        slope = 1.0 + (beta[np.argmin(alpha + beta * 0.5 * (lo + hi))] if shadows else 0.0)
        panels = int(min(max(np.ceil(tau * abs(slope) * (hi - lo)), 1), 100000))
        edges = np.linspace(lo, hi, panels + 1)
        half = 0.5 * (edges[1:] - edges[:-1])
        t = (0.5 * (edges[1:] + edges[:-1]))[:, None] + half[:, None] * gx[None, :]
        x = o + t.reshape(-1, 1) * d
        shadow = _box_exit_lengths(x, u, box_min, box_max).reshape(t.shape) if shadows else 0.0
        f = np.exp(-tau * shadow - tau * (t - t0))
        total += np.sum(half[:, None] * gw[None, :] * f)
    return albedo * tau * p * E * total
