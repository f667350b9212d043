"""Polynomial evaluation and phi1, written once for numpy, JAX and Dr.Jit arrays.

``horner(x, c)`` = Σ_k c[k]·x^k. ``phi1(x)`` = (1 - e^-x)/x, the exact weight of a
piecewise-constant source over a step of optical depth x (Max's eq. 5 integrated over one
segment); below SMALL_X it is its Taylor series, where 1 - e^-x cancels. The array library
comes in as ``where``/``exp`` (numpy's by default; ``jnp.where, jnp.exp`` or
``dr.select, dr.exp``). The series is evaluated at x only where it is used (0 elsewhere), so
neither branch overflows and reverse-mode derivatives stay finite for any x >= 0.
"""
import numpy as np

SMALL_X = 0.25                                                # series below this optical depth
PHI1_SERIES = (1, -1 / 2, 1 / 6, -1 / 24, 1 / 120, -1 / 720, 1 / 5040)   # next term < 2e-9 at SMALL_X


def horner(x, coeffs):
    """Σ_k coeffs[k]·x^k (works on numpy, JAX and Dr.Jit arrays alike)."""
    result = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        result = result * x + c
    return result


def phi1(x, where=np.where, exp=np.exp):
    """(1 - e^-x)/x for x >= 0, accurate and finite (with finite derivatives); phi1(0) = 1."""
    small = x < SMALL_X
    xs = where(small, SMALL_X, x)
    return where(small, horner(where(small, x, 0.0), PHI1_SERIES), (1 - exp(-xs)) / xs)
