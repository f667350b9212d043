"""Level-symmetric LQn sets (optical_models.solvers.quadrature) against their defining conditions
and the published table (Lewis & Miller, "Computational Methods of Neutron Transport", table 4-1)."""
import itertools
from math import gamma, prod

import numpy as np
import pytest
from scipy.optimize import least_squares

from optical_models.errors import InputError
from optical_models.solvers import quadrature

ORDERS = (2, 4, 6, 8, 12, 16)
# Lewis & Miller table 4-1 (7 digits): mu_1, the point-class weights per octant (sum 1)
PUBLISHED = {
    4: (0.3500212, [0.3333333]),
    6: (0.2666355, [0.1761263, 0.1572071]),
    8: (0.2182179, [0.1209877, 0.0907407, 0.0925926]),
    12: (0.1672126, [0.0707626, 0.0558811, 0.0373377, 0.0502819, 0.0258513]),
    16: (0.1389568, [0.0489872, 0.0413296, 0.0212326, 0.0256207, 0.0360486, 0.0144589, 0.0344958,
                     0.0085179]),
}


def sphere_moment(a, b, c):
    """∫ x^a y^b z^c dΩ over the unit sphere (exact)."""
    if a % 2 or b % 2 or c % 2:
        return 0.0
    dfac = lambda k: prod(range(k, 0, -2))
    return 4 * np.pi * dfac(a - 1) * dfac(b - 1) * dfac(c - 1) / dfac(a + b + c + 1)


def exact_degree(order):
    """Degree up to which every polynomial is integrated exactly (module docstring)."""
    return order + 1 if order <= 8 else 11


@pytest.mark.parametrize("order", ORDERS)
def test_directions_weights_and_levels(order):
    dirs, w = quadrature.level_symmetric(order)
    assert len(w) == order * (order + 2) and np.all(w > 0)
    assert abs(w.sum() - 4 * np.pi) < 1e-12
    mu = quadrature.levels(order)
    # the level rule mu_i² = mu_1² + (i-1)·2(1-3mu_1²)/(N-2) makes every class triple a unit vector
    for idx, _ in quadrature._LQN[order][1]:
        assert abs(np.sum(mu[list(idx)] ** 2) - 1) < 1e-11
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-11)
    assert np.allclose(np.sort(np.unique(np.abs(dirs).round(10))), mu.round(10))


@pytest.mark.parametrize("order", ORDERS)
def test_octahedral_invariance(order):
    """Each of the 48 axis permutations with sign flips maps the set onto itself, weights included."""
    dirs, w = quadrature.level_symmetric(order)
    key = {tuple(d.round(9)): wk for d, wk in zip(dirs, w)}
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            for d, wk in zip(dirs[:, perm] * signs, w):
                assert abs(key[tuple(d.round(9))] - wk) < 1e-13


@pytest.mark.parametrize("order", ORDERS)
def test_integrates_polynomials_exactly(order):
    """Every monomial x^a y^b z^c of degree <= exact_degree (so every spherical harmonic of that
    degree), and the one-axis even powers mu_x^n up to n = N (the moment conditions)."""
    dirs, w = quadrature.level_symmetric(order)
    x, y, z = dirs.T
    for deg in range(exact_degree(order) + 1):
        for a in range(deg + 1):
            for b in range(deg - a + 1):
                c = deg - a - b
                assert abs(w @ (x ** a * y ** b * z ** c) - sphere_moment(a, b, c)) < 1e-11, (a, b, c)
    for n in range(0, order + 1, 2):
        assert abs(w @ x ** n - 4 * np.pi / (n + 1)) < 1e-11, n


@pytest.mark.parametrize("order", [12, 16])
def test_mixed_moments_of_degree_12_are_not_exact(order):
    """The docstring's limit: degree 12 has two octahedral invariants; only mu_x^12 is a condition."""
    dirs, w = quadrature.level_symmetric(order)
    x, y, z = dirs.T
    err = abs(w @ (x * y * z) ** 4 / sphere_moment(4, 4, 4) - 1)
    assert 1e-5 < err < 1e-2


@pytest.mark.parametrize("order", sorted(PUBLISHED))
def test_published_table(order):
    mu1, published = PUBLISHED[order]
    assert abs(quadrature._LQN[order][0] - mu1) < 1.5e-7
    assert np.allclose([wk for _, wk in quadrature._LQN[order][1]], published, atol=2e-7, rtol=0)


def _conditions(x, order):
    """sum_k w_k mu_x^(2n) - 1/(2n+1) over one octant (weights summing to 1), n = 0 and 2..N/2,
    for x = (mu_1, class weights): the levels from mu_1 by the level rule."""
    mu = np.sqrt(x[0] ** 2 + np.arange(order // 2) * 2 * (1 - 3 * x[0] ** 2) / (order - 2))
    classes = [idx for idx, _ in quadrature._LQN[order][1]]
    rows = [sum(wk * sum(mu[p[0]] ** (2 * n) for p in set(itertools.permutations(idx)))
                for idx, wk in zip(classes, x[1:])) - 1 / (2 * n + 1) for n in [0] + list(range(2, order // 2 + 1))]
    return np.asarray(rows)


@pytest.mark.parametrize("order", [4, 6, 8, 12])
def test_derived_from_the_moment_conditions(order):
    """N <= 12: as many conditions as unknowns; solved from the published values rounded to 2
    digits, they give the table (to its 12 digits)."""
    mu1, published = PUBLISHED[order]
    x = least_squares(_conditions, np.round([mu1] + published, 2), args=(order,), xtol=1e-15, ftol=1e-15,
                      gtol=1e-15).x
    table = [quadrature._LQN[order][0]] + [wk for _, wk in quadrature._LQN[order][1]]
    assert np.abs(_conditions(x, order)).max() < 1e-14
    assert np.allclose(x, table, atol=1e-11, rtol=0)


def test_s16_satisfies_the_moment_conditions():
    """N = 16: one direction of the weights is free (module docstring); the table meets the conditions."""
    x = [quadrature._LQN[16][0]] + [wk for _, wk in quadrature._LQN[16][1]]
    assert np.abs(_conditions(np.asarray(x), 16)).max() < 1e-11


def test_bad_order():
    with pytest.raises(InputError, match="'order': 10 is not 2, 4, 6, 8, 12 or 16"):
        quadrature.level_symmetric(10)


# ---------------------------------------------------------------- product set (double-Gauss x azimuths)

def hemisphere_moment(a, b, c):
    """∫ x^a y^b z^c dΩ over the upper hemisphere z > 0 (exact): the azimuthal integral of
    cos^a sin^b times ∫_0^1 (1 - mu²)^((a+b)/2) mu^c dmu = B((c+1)/2, (a+b)/2 + 1) / 2."""
    if a % 2 or b % 2:
        return 0.0
    dfac = lambda k: prod(range(k, 0, -2))
    k = (a + b) // 2
    azimuthal = 2 * np.pi * dfac(a - 1) * dfac(b - 1) / dfac(a + b)
    return azimuthal * 0.5 * gamma((c + 1) / 2) * gamma(k + 1) / gamma((c + 1) / 2 + k + 1)


@pytest.mark.parametrize("order", ORDERS)
def test_product_directions_and_weights(order):
    dirs, w = quadrature.directions(order, "product")
    m = quadrature.azimuths(order)
    assert m > order and m % 4 == 0
    assert len(w) == order * m and np.all(w > 0) and abs(w.sum() - 4 * np.pi) < 1e-12
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-12)
    assert np.min(np.abs(dirs)) > 1e-3                                   # none on an axis or a plane
    # the polar cosines are double-Gauss: the N/2 Gauss-Legendre nodes of [0, 1] on each hemisphere
    x, _ = np.polynomial.legendre.leggauss(order // 2)
    assert np.allclose(np.unique(np.abs(dirs[:, 2]).round(12)), np.sort(0.5 * (x + 1)).round(12))
    key = {tuple(d.round(9)): wk for d, wk in zip(dirs, w)}
    for t in ((-1, 1, 1), (1, -1, 1), (1, 1, -1)):                         # reflections and x <-> y
        assert all(abs(key[tuple((d * t).round(9))] - wk) < 1e-13 for d, wk in zip(dirs, w))
    assert all(abs(key[tuple(d[[1, 0, 2]].round(9))] - wk) < 1e-13 for d, wk in zip(dirs, w))


@pytest.mark.parametrize("order", ORDERS)
def test_product_integrates_polynomials_exactly_on_each_hemisphere(order):
    """Every monomial of degree <= N - 1 over the sphere and over the hemisphere z > 0 (the half-range
    moments LQn's levels miss); degree N is not exact (z^N over a hemisphere)."""
    dirs, w = quadrature.directions(order, "product")
    x, y, z = dirs.T
    up = z > 0
    for deg in range(order):
        for a in range(deg + 1):
            for b in range(deg - a + 1):
                c = deg - a - b
                f = x ** a * y ** b * z ** c
                assert abs(w @ f - sphere_moment(a, b, c)) < 1e-11, (a, b, c)
                assert abs(w[up] @ f[up] - hemisphere_moment(a, b, c)) < 1e-11, (a, b, c)
    assert abs(w[up] @ z[up] ** order / hemisphere_moment(0, 0, order) - 1) > 1e-9     # S16: 6e-9


def test_quadrature_kind_refused():
    with pytest.raises(InputError, match="field 'quadrature': 'gauss' is not 'lqn' or 'product'"):
        quadrature.directions(8, "gauss")
