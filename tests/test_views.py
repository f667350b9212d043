"""The camera view sets of ``optical_models.fitting.views``: geometry only (no renders).

The Fibonacci lattice of ``sphere_views`` takes its heights uniform in y, so by Archimedes'
hat-box theorem every band of the sphere holds views in proportion to its area; its covering
radius must come near the area bound sqrt(4 pi / (pi n)) = 2 / sqrt(n) radians (one cap per view;
sqrt(2 / n) for the lines of a half lattice, two caps per view), while the one-circle
``orbit_views`` leaves the poles unseen at any n.
"""
import numpy as np
import pytest

from optical_models.fitting import views as V


def covering_radius_deg(dirs, lines, probes):
    """The largest angle from a probe direction to its nearest view (to its nearest line if ``lines``)."""
    c = probes @ dirs.T
    c = np.abs(c) if lines else c
    return float(np.degrees(np.arccos(np.clip(c.max(axis=1), -1, 1))).max())


@pytest.fixture(scope="module")
def probes():
    p = np.random.default_rng(7).normal(size=(20000, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


@pytest.mark.parametrize("hemisphere", [False, True])
@pytest.mark.parametrize("n", [8, 64])
def test_sphere_views_are_unit_and_equal_area(n, hemisphere):
    d = V.sphere_views(n, hemisphere)
    assert d.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-12)
    lo = 0.0 if hemisphere else -1.0
    assert d[:, 1].min() > lo
    for a, b in ((lo, lo + (1 - lo) / 4), (0.1, 0.7), (0.5, 1.0)):   # bands of the sphere (or half)
        count = np.count_nonzero((d[:, 1] >= a) & (d[:, 1] < b))
        assert abs(count - n * (b - a) / (1 - lo)) <= 1


@pytest.mark.parametrize("n", [16, 64])
def test_sphere_views_cover_the_sphere_and_the_orbit_misses_the_poles(n, probes):
    # 1.5x the area bound (a hexagonal cover has 1.10x, a square grid 1.25x; measured 1.34-1.43x)
    assert covering_radius_deg(V.sphere_views(n), False, probes) < 1.5 * np.degrees(2 / np.sqrt(n))
    # the half lattice as lines d ~ -d (what emission-absorption images see)
    assert covering_radius_deg(V.sphere_views(n, hemisphere=True), True, probes) < 1.5 * np.degrees(np.sqrt(2 / n))
    # the orbit at 25 degrees elevation: the poles' line lies 65 degrees from every view
    assert covering_radius_deg(V.orbit_views(n), True, probes) > 60
