"""Quadratures on the sphere for discrete ordinates (``ordinates.py``): level-symmetric LQn and a
product set of double-Gauss polar cosines (``product``).

An S_N set has N/2 levels: the same cosines mu_1 < ... < mu_{N/2} on each axis, with

    mu_i² = mu_1² + (i-1)·2(1 - 3·mu_1²)/(N - 2),

and a direction (mu_i, mu_j, mu_k) wherever i + j + k = N/2 + 2 (1-based), N(N+2) directions in
all.  The set is invariant under the octahedral group (the 48 permutations and sign flips of the
axes), so every odd moment vanishes.  Directions whose index triples are permutations of each
other share a weight (a point class).  mu_1 and the class weights follow from the even-moment
conditions on one axis,

    Σ_k w_k mu_{k,x}^(2n) = 4π/(2n+1),   n = 0, 2, 3, ..., N/2

(n = 1 holds by symmetry): N/2 conditions on as many unknowns for N <= 12, so the set is unique.
For N = 16 there is one condition fewer than unknowns (8 weights on 8 levels whose level-weight
equations have rank 7); the published set fixes that direction, and the weights here are its
values brought onto the conditions (the nearest member of the family to Lewis & Miller's 7
digits, within 2e-7 of them).  Each set then integrates exactly every polynomial of degree <= N + 1
for N <= 8 and <= 11 for N = 12, 16 (degree 12 has two octahedral invariants: of those only
mu_x^12, ..., mu_x^N are exact; a mixed moment of degree 12 errs by up to 1e-4 of itself at S12,
4e-3 at S16, e.g. x^4 y^4 z^4).  All weights are positive.

Values: Lewis & Miller, "Computational Methods of Neutron Transport" (1984), table 4-1 (Carlson's
LQn sets), here to 12 digits from the conditions above (tests/test_quadrature.py derives them).

Product set (``product``, ``directions(order, "product")``): polar cosines mu = ±z from double-Gauss,
the N/2 Gauss-Legendre nodes of [0, 1] on each hemisphere (weights summing to 1 on it), times
M = 4·(N//4 + 1) azimuths phi_j = (j + 1/2)·2π/M (equal weights; M > N, a multiple of 4, none on an
axis), N·M directions (S8: 96, against LQn's 80; S4 32 / 24, S12 192 / 168, S16 320 / 288).  It
integrates exactly every polynomial of degree <= N - 1 over the sphere *and over each z-hemisphere*
(each half-range Gauss rule is exact to degree N - 1 in mu, the azimuthal rule to frequency M - 1),
which LQn's levels are not (their z-levels as a half-range rule: the thick slab's R(mu=1) -2.5% at
N = 8 in ``benchmarks.grid_slab.polar_errors``, double-Gauss -0.12%).  Not exact: degree N (the
products of the l = N/2 harmonics the gather takes), and the set is symmetric only under the
reflections of x, y, z and the swap of x and y (z is the polar axis: the one to align with a slab's
normal).
"""
import itertools

import numpy as np

from optical_models.errors import InputError

# LQn: N -> (mu_1, [(index triple of a point class, its weight per octant; weights sum to 1)])
_LQN = {
    2: (0.577350269190, [((0, 0, 0), 1.0)]),
    4: (0.350021174582, [((0, 0, 1), 1.0 / 3.0)]),
    6: (0.266635401517, [((0, 0, 2), 0.176126130863), ((0, 1, 1), 0.157207202470)]),
    8: (0.218217890236, [((0, 0, 3), 0.120987654321), ((0, 1, 2), 0.0907407407407),
                         ((1, 1, 1), 0.0925925925926)]),
    12: (0.167212652823, [((0, 0, 5), 0.0707625899701), ((0, 1, 4), 0.0558811015649),
                          ((0, 2, 3), 0.0373376737588), ((1, 1, 3), 0.0502819010601),
                          ((1, 2, 2), 0.0258512916558)]),
    16: (0.138956875070, [((0, 0, 7), 0.0489872391590), ((0, 1, 6), 0.0413295978692),
                          ((0, 2, 5), 0.0212326469490), ((0, 3, 4), 0.0256206295726),
                          ((1, 1, 5), 0.0360485483772), ((1, 2, 4), 0.0144589509879),
                          ((1, 3, 3), 0.0344958296174), ((2, 2, 3), 0.00851806542233)]),
}
ORDERS = tuple(sorted(_LQN))
KINDS = ("lqn", "product")


def levels(order):
    """The N/2 cosines mu_i of the LQn set of order N."""
    mu1 = _LQN[order][0]
    if order == 2:
        return np.asarray([mu1])
    return np.sqrt(mu1 ** 2 + np.arange(order // 2) * 2 * (1 - 3 * mu1 ** 2) / (order - 2))


def _check_order(order):
    if order not in _LQN:
        raise InputError("solve_ordinates: field 'order': %r is not %s"
                         % (order, ", ".join(map(str, ORDERS[:-1])) + " or %d" % ORDERS[-1]))


def level_symmetric(order):
    """LQn directions [N(N+2), 3] (unit) and weights summing to 4π."""
    _check_order(order)
    mu = levels(order)
    octant = []
    for idx, w in _LQN[order][1]:
        octant += [(mu[list(p)], w) for p in sorted(set(itertools.permutations(idx)))]
    wsum = sum(w for _, w in octant)
    dirs, wts = [], []
    for sx in (1, -1):
        for sy in (1, -1):
            for sz in (1, -1):
                for v, w in octant:
                    dirs.append(v / np.linalg.norm(v) * (sx, sy, sz))
                    wts.append(w / wsum * np.pi / 2)
    return np.asarray(dirs), np.asarray(wts)


def azimuths(order):
    """M = 4·(N//4 + 1) azimuths of the product set of order N (module docstring)."""
    return 4 * (order // 4 + 1)


def product(order):
    """Product set of order N: double-Gauss polar cosines x uniform azimuths (module docstring);
    directions [N·M, 3] (unit) and weights summing to 4π."""
    _check_order(order)
    x, gw = np.polynomial.legendre.leggauss(order // 2)
    mu, wmu = 0.5 * (x + 1), 0.5 * gw                          # Gauss-Legendre on [0, 1], weights sum 1
    m = azimuths(order)
    phi = (np.arange(m) + 0.5) * 2 * np.pi / m
    dirs, wts = [], []
    for sz in (1, -1):
        for mi, wi in zip(mu, wmu):
            s = np.sqrt(1 - mi ** 2)
            dirs.append(np.stack([s * np.cos(phi), s * np.sin(phi), np.full(m, sz * mi)], 1))
            wts.append(np.full(m, 2 * np.pi * wi / m))
    return np.concatenate(dirs), np.concatenate(wts)


def directions(order, kind="lqn"):
    """The S_N set of ``kind`` ('lqn': ``level_symmetric``, 'product': ``product``): directions, weights."""
    if kind not in KINDS:
        raise InputError("solve_ordinates: field 'quadrature': %r is not 'lqn' or 'product'" % (kind,))
    return level_symmetric(order) if kind == "lqn" else product(order)
