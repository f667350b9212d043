"""Internal consistency of the closed forms in optical_models.physics.reference (pure numpy).

Every closed form is checked against brute-force Gauss–Legendre quadrature of
its ray integral (eq. 14) and against its optically thin / thick limits.
Deterministic: no random numbers.
"""
import math

import numpy as np
import pytest

from optical_models.physics import reference as ref
from optical_models.errors import InputError


def _gauss(f, a, b, panels=400, nodes=20):
    """Composite Gauss–Legendre of a vectorised f over [a, b]."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    edges = np.linspace(a, b, panels + 1)
    half = 0.5 * np.diff(edges)
    t = (0.5 * (edges[1:] + edges[:-1]))[:, None] + half[:, None] * x
    return float(np.sum(half[:, None] * w * f(t)))


def test_beer_lambert():
    assert ref.beer_lambert(2.0, 0.0, 5.0) == 2.0
    assert ref.beer_lambert(2.0, 1e4, 5.0) == 0.0
    assert ref.beer_lambert(2.0, 0.3, 5.0) == pytest.approx(2.0 * math.exp(-1.5), rel=1e-15)


def test_emission_only_and_emission_absorption():
    I0, C, tau, D = 0.4, 1.5, 0.7, 2.0
    assert ref.emission_only(I0, C, tau, D) == pytest.approx(I0 + C * tau * D, rel=1e-15)
    brute = I0 * math.exp(-tau * D) + _gauss(lambda s: C * tau * np.exp(-tau * (D - s)), 0, D)
    assert ref.emission_absorption(I0, C, tau, D) == pytest.approx(brute, rel=1e-13)
    # tau -> 0: background, first order equals emission only; tau -> inf: C (opaque glow)
    assert ref.emission_absorption(I0, C, 0.0, D) == I0
    small = 1e-7
    assert ref.emission_absorption(0.0, C, small, D) == pytest.approx(
        ref.emission_only(0.0, C, small, D), rel=1e-6)
    assert ref.emission_absorption(I0, C, 1e4, D) == pytest.approx(C, rel=1e-15)
    np.testing.assert_allclose(ref.emission_absorption([0.0, 1.0], [1.0, 2.0], 0.5, 1.0),
                               [1 - math.exp(-0.5), math.exp(-0.5) + 2 * (1 - math.exp(-0.5))])


def test_furnace():
    np.testing.assert_array_equal(ref.furnace([0.5, 1.0, 2.0]), [0.5, 1.0, 2.0])


def _slab_brute(E, a, tau, H, mu0, mu, p, shadows, reflected):
    """Ray integral over depth z from the top: source a·tau·p·E·T_light, path to the eye."""
    def integrand(z):
        light = np.exp(-tau * z / mu0) if shadows else 1.0
        eye = np.exp(-tau * z / mu) if reflected else np.exp(-tau * (H - z) / mu)
        return a * tau * p * E * light * eye / mu
    return _gauss(integrand, 0.0, H)


SLAB_CASES = [   # (tau, thickness, mu0, mu)
    (1.0, 1.0, 0.5, 0.8),
    (2.0, 0.5, 0.9, 0.3),
    (0.05, 2.0, 0.7, 0.7),              # mu = mu0
    (1.3, 1.0, 0.6, 0.6 + 1e-9),        # mu ~ mu0
    (5.0, 10.0, 0.2, 1.0),              # thick: tau0 = 50
    (0.8, 3.0, 1.0, 0.15),
]


@pytest.mark.parametrize("tau, H, mu0, mu", SLAB_CASES)
@pytest.mark.parametrize("shadows", [True, False])
def test_slab_against_brute_force(tau, H, mu0, mu, shadows):
    E, a, p = 2.5, 0.7, 0.09
    up = ref.slab_reflected(E, a, tau, H, mu0, mu, p, shadows=shadows)
    down = ref.slab_transmitted(E, a, tau, H, mu0, mu, p, shadows=shadows)
    assert up == pytest.approx(_slab_brute(E, a, tau, H, mu0, mu, p, shadows, True), rel=1e-10)
    assert down == pytest.approx(_slab_brute(E, a, tau, H, mu0, mu, p, shadows, False), rel=1e-10)


def test_slab_textbook_forms():
    E, a, p, tau0, mu0, mu = 1.0, 0.9, 0.1, 0.8, 0.5, 0.7
    assert ref.slab_reflected(E, a, tau0, 1.0, mu0, mu, p) == pytest.approx(
        a * E * p * mu0 / (mu + mu0) * (1 - math.exp(-tau0 * (1 / mu + 1 / mu0))), rel=1e-13)
    assert ref.slab_transmitted(E, a, tau0, 1.0, mu0, mu, p) == pytest.approx(
        a * E * p * mu0 / (mu - mu0) * (math.exp(-tau0 / mu) - math.exp(-tau0 / mu0)), rel=1e-13)
    assert ref.slab_transmitted(E, a, tau0, 1.0, mu0, mu0, p) == pytest.approx(
        a * E * p * tau0 / mu0 * math.exp(-tau0 / mu0), rel=1e-13)
    for f in (ref.slab_reflected, ref.slab_transmitted):
        assert f(E, a, tau0, 1.0, mu0, mu, p, shadows=False) == pytest.approx(
            a * E * p * (1 - math.exp(-tau0 / mu)), rel=1e-13)


def test_slab_limits():
    E, a, p, mu0, mu = 1.0, 0.6, 0.2, 0.4, 0.9
    thin = 1e-9   # optically thin: source times path length, a·E·p·tau0/mu
    for f in (ref.slab_reflected, ref.slab_transmitted):
        for shadows in (True, False):
            assert f(E, a, thin, 1.0, mu0, mu, p, shadows=shadows) == pytest.approx(
                a * E * p * thin / mu, rel=1e-8)
            assert f(E, a, 0.0, 1.0, mu0, mu, p, shadows=shadows) == 0.0
    thick = 1e4   # semi-infinite
    assert ref.slab_reflected(E, a, thick, 1.0, mu0, mu, p) == pytest.approx(
        a * E * p * mu0 / (mu + mu0), rel=1e-14)
    assert ref.slab_reflected(E, a, thick, 1.0, mu0, mu, p, shadows=False) == pytest.approx(
        a * E * p, rel=1e-14)
    assert ref.slab_transmitted(E, a, thick, 1.0, mu0, mu, p) == 0.0
    # transmitted with mu < mu0 and a huge tau0 must not overflow
    assert ref.slab_transmitted(E, a, 1e3, 1.0, 0.9, 0.001, p) == 0.0


def test_slab_phase_callable_and_scatter_cosine():
    assert ref.scatter_cosine(0.6, 0.6, 0.0) == pytest.approx(-1.0, abs=1e-15)          # backscatter
    assert ref.scatter_cosine(0.6, 0.6, math.pi, transmitted=True) == pytest.approx(1.0)  # forward
    args = (1.0, 0.8, 1.2, 1.0, 0.6, 0.6)
    assert ref.slab_reflected(*args, ref.blinn_numpy) == pytest.approx(
        ref.slab_reflected(*args, 2 / (3 * math.pi)), rel=1e-12)
    assert ref.slab_transmitted(*args, ref.blinn_numpy, dphi=math.pi) == pytest.approx(0.0, abs=1e-12)
    mu = np.array([0.2, 0.5, 0.9])   # broadcasting over arrays
    np.testing.assert_allclose(ref.slab_reflected(1.0, 0.8, 1.2, 1.0, 0.6, mu, 0.1),
                               [ref.slab_reflected(1.0, 0.8, 1.2, 1.0, 0.6, m, 0.1) for m in mu])


def test_slab_rejects_bad_cosines():
    with pytest.raises(InputError, match="'mu0'"):
        ref.slab_reflected(1.0, 0.5, 1.0, 1.0, 0.0, 0.5, 0.1)
    with pytest.raises(InputError, match="'mu'"):
        ref.slab_transmitted(1.0, 0.5, 1.0, 1.0, 0.5, 1.5, 0.1)


def _light_from(mu0, azimuth=0.0):
    """Propagation direction of a light whose direction towards it has cosine mu0 with +z."""
    s0 = math.sqrt(1 - mu0 * mu0)
    return np.array([-s0 * math.cos(azimuth), -s0 * math.sin(azimuth), -mu0])


def _view_from(mu, azimuth=0.0, below=False):
    s = math.sqrt(1 - mu * mu)
    return np.array([s * math.cos(azimuth), s * math.sin(azimuth), -mu if below else mu])


@pytest.mark.parametrize("mu0, mu, dphi", [(0.5, 0.8, 0.0), (0.9, 0.3, 2.0), (0.7, 0.7, math.pi)])
@pytest.mark.parametrize("shadows", [True, False])
def test_box_equals_slab_in_the_wide_limit(mu0, mu, dphi, shadows):
    tau, H, W, a, E = 1.3, 1.0, 1e3, 0.8, 2.0
    lo, hi = [-W, -W, 0.0], [W, W, H]
    light = _light_from(mu0)
    phase = ref.blinn_numpy
    for below in (False, True):
        to_eye = _view_from(mu, dphi, below)
        origin = np.array([0.0, 0.0, H / 2]) + 5.0 * to_eye
        box = ref.box_single_scatter(E, a, tau, lo, hi, origin, -to_eye, light, phase,
                                     shadows=shadows)
        slab = (ref.slab_transmitted if below else ref.slab_reflected)(
            E, a, tau, H, mu0, mu, phase, dphi=dphi, shadows=shadows)
        assert box == pytest.approx(slab, rel=1e-10)


@pytest.mark.parametrize("tau", [0.7, 4.0])
def test_box_against_fine_trapezoid(tau):
    """A cube where the shadow feelers leave through three different faces along the ray
    (kinks in l(t)), against a 2e6-point trapezoid rule without breakpoints."""
    lo, hi = np.zeros(3), np.ones(3)
    origin = np.array([-0.5, 0.2, 1.6])
    direction = np.array([1.0, 0.3, -1.1])
    direction /= np.linalg.norm(direction)
    light = np.array([-0.4, 0.9, -0.5])
    light /= np.linalg.norm(light)
    p = lambda c: ref.hg_numpy(c, 0.3)
    value = ref.box_single_scatter(1.5, 0.9, tau, lo, hi, origin, direction, light, p)

    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - origin) / direction, (hi - origin) / direction
    t0, t1 = np.max(np.minimum(ta, tb)), np.min(np.maximum(ta, tb))
    t = np.linspace(t0, t1, 2_000_001)
    x = origin + t[:, None] * direction
    u = -light
    with np.errstate(divide="ignore"):
        shadow = np.min(np.where(u > 0, (hi - x) / u, (lo - x) / u), axis=1)
    f = np.exp(-tau * shadow - tau * (t - t0))
    h = t[1] - t[0]
    brute = 0.9 * tau * p(np.dot(light, -direction)) * 1.5 * h * (f.sum() - 0.5 * (f[0] + f[-1]))
    assert value == pytest.approx(brute, rel=1e-9)
    faces = np.argmin(np.where(u > 0, (hi - x) / u, (lo - x) / u), axis=1)
    assert len(np.unique(faces)) >= 2     # the case really has kinks


def test_box_backscatter_along_an_axis():
    """Light from behind the eye along the ray: the shadow feeler retraces the eye path,
    I = a·E·p·(1 − e^(−2 tau D))/2."""
    tau, a, E, D = 0.9, 0.7, 3.0, 2.0
    d = np.array([0.0, 0.0, -1.0])
    value = ref.box_single_scatter(E, a, tau, [-1] * 3, [1] * 3, [0.1, -0.2, 4.0], d, d,
                                   ref.blinn_numpy)
    expected = a * E * (2 / (3 * math.pi)) * (1 - math.exp(-2 * tau * D)) / 2
    assert value == pytest.approx(expected, rel=1e-12)


def test_box_misses_inside_and_thick():
    args = (1.0, 0.5, 2.0, [-1] * 3, [1] * 3)
    light = np.array([0.0, 0.0, -1.0])
    assert ref.box_single_scatter(*args, [0, 3, 3], [0, 0, -1], light, 0.1) == 0.0   # misses
    assert ref.box_single_scatter(*args, [0, 0, 3], [0, 0, 1], light, 0.1) == 0.0    # points away
    assert ref.box_single_scatter(*args, [5, 0, 0], [0, 1, 0], light, 0.1) == 0.0    # parallel, outside
    # starting inside: the segment from the origin on
    inside = ref.box_single_scatter(*args, [0, 0, 0.0], [0, 0, -1], light, 0.1, shadows=False)
    assert inside == pytest.approx(0.5 * 0.1 * (1 - math.exp(-2.0)), rel=1e-12)
    # very thick: reflected semi-infinite limit a·E·p·mu0/(mu + mu0) with mu = mu0 = 1
    thick = ref.box_single_scatter(1.0, 0.5, 500.0, [-1] * 3, [1] * 3, [0, 0, 3], [0, 0, -1],
                                   light, 0.1)
    assert thick == pytest.approx(0.5 * 0.1 * 0.5, rel=1e-10)


def test_blinn_cdf():
    theta = np.linspace(0, math.pi, 2001)
    F = ref.blinn_cdf(theta)
    assert F[0] == 0 and F[-1] == pytest.approx(1, abs=1e-15)
    assert np.all(np.diff(F) >= 0)
    # dF/dtheta = 2π p(theta) sin(theta)
    h = 1e-6
    mid = theta[1:-1]
    dF = (ref.blinn_cdf(mid + h) - ref.blinn_cdf(mid - h)) / (2 * h)
    np.testing.assert_allclose(dF, 2 * math.pi * ref.blinn_numpy(np.cos(mid)) * np.sin(mid),
                               atol=1e-8)
    # series and closed form agree at the switch; complement identity
    assert ref.blinn_cdf(0.1 - 1e-15) == pytest.approx(ref.blinn_cdf(0.1), rel=1e-10)
    phi = np.array([0.05, 0.5, 1.3])
    np.testing.assert_allclose(ref.blinn_cdf(math.pi - phi),
                               1 - 2 / 3 * np.sin(phi) ** 2 - ref.blinn_cdf(phi), rtol=1e-12)


@pytest.mark.parametrize("g", [-0.7, 0.0, 0.5, 0.9])
def test_hg_numpy_normalised_with_mean_cosine_g(g):
    x, w = np.polynomial.legendre.leggauss(400)
    p = ref.hg_numpy(x, g)
    assert 2 * math.pi * np.sum(w * p) == pytest.approx(1, abs=1e-8)
    assert 2 * math.pi * np.sum(w * p * x) == pytest.approx(g, abs=1e-8)
    if g == 0:
        np.testing.assert_allclose(p, 1 / (4 * math.pi))
