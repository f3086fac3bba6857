"""Properties of addon.core.analysis, against brute force and known values."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from addon.core import analysis, patterns


def brute_min_distance(p, toroidal=True):
    d = np.abs(p[:, None, :] - p[None, :, :])
    if toroidal:
        d = np.minimum(d, 1.0 - d)
    d = np.sqrt((d**2).sum(axis=2))
    d[np.arange(len(p)), np.arange(len(p))] = np.inf
    return d.min()


def brute_star_discrepancy(p):
    """Every box corner from the coordinates and 1, counted point by point."""
    n, best = len(p), 0.0
    for a, b in itertools.product(sorted(set(p[:, 0]) | {1.0}), sorted(set(p[:, 1]) | {1.0})):
        closed = sum(1 for x, y in p if x <= a and y <= b)
        open_ = sum(1 for x, y in p if x < a and y < b)
        best = max(best, closed / n - a * b, a * b - open_ / n)
    return best


def hexagonal_lattice(cols=26, rows=30):
    """rows·cols points, every other row shifted by half a column; 30 / 26 ≈ 2 / sqrt(3) makes
    the lattice nearly regular on the unit torus."""
    j, i = np.divmod(np.arange(rows * cols), cols)
    return np.column_stack([((i + 0.5 * (j % 2)) / cols) % 1.0, j / rows])


unit = st.floats(0.0, 1.0, exclude_max=True, allow_subnormal=False)
point_sets = st.integers(2, 60).flatmap(lambda n: arrays(np.float64, (n, 2), elements=unit))


@settings(max_examples=60, deadline=None)
@given(point_sets, st.booleans())
def test_min_distance_matches_brute_force(p, toroidal):
    assert analysis.min_distance(p, toroidal) == pytest.approx(brute_min_distance(p, toroidal), abs=1e-15)


@pytest.mark.parametrize("name", sorted(patterns.PATTERNS))
def test_min_distance_of_patterns_matches_brute_force(name):
    p = patterns.generate(name, 300, seed=2)  # grid and jittered share x coordinates
    assert analysis.min_distance(p) == pytest.approx(brute_min_distance(p), abs=1e-15)


def test_wraparound_counts_on_the_torus_only():
    p = np.array([[0.01, 0.5], [0.99, 0.5], [0.5, 0.1]])
    assert analysis.min_distance(p) == pytest.approx(0.02)
    assert analysis.min_distance(p, toroidal=False) == pytest.approx(math.hypot(0.49, 0.4))


def test_hexagonal_lattice_has_rho_one():
    p = hexagonal_lattice()
    assert analysis.relative_radius(p) == pytest.approx(1.0, abs=0.005)
    shifted = (p + [0.123, 0.456]) % 1.0
    assert analysis.relative_radius(shifted) == pytest.approx(analysis.relative_radius(p), abs=1e-12)


@pytest.mark.parametrize("side", [4, 16, 64])
def test_square_grid_rho_is_the_square_to_hexagon_ratio(side):
    rho = analysis.relative_radius(patterns.generate("grid", side * side))
    assert rho == pytest.approx(math.sqrt(math.sqrt(3) / 2), abs=1e-12)


@pytest.mark.parametrize("bad, match", [
    (np.zeros((1, 2)), "at least 2 points"), (np.zeros((5, 3)), r"shape \(N, 2\)"),
    (np.array([[0.5, 1.0], [0.1, 0.1]]), r"\[0, 1\)"), (np.array([[np.nan, 0.1], [0.1, 0.1]]), "finite"),
])
def test_bad_points_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        analysis.relative_radius(bad)


def test_periodogram_basics():
    p = patterns.generate("random", 100, seed=1)
    freqs, power = analysis.periodogram(p, 12)
    assert freqs.tolist() == list(range(-12, 13)) and power.shape == (25, 25)
    assert power[12, 12] == pytest.approx(100.0)
    assert np.allclose(power, power[::-1, ::-1])  # real points: P(w) = P(-w)
    _, shifted = analysis.periodogram((p + [0.3, 0.77]) % 1.0, 12)
    assert np.allclose(shifted, power)  # translation only turns the phases
    _, one = analysis.periodogram(p[:1], 12)
    assert np.allclose(one, 1.0)
    # power[iy, ix] is at (fx, fy) = (freqs[ix], freqs[iy]): lines x = const have power on fx only
    col = np.column_stack([np.full(50, 0.25), (np.arange(50) + 0.5) / 50])
    _, lines = analysis.periodogram(col, 12)
    assert lines[12, 13] == pytest.approx(50.0) and lines[13, 12] == pytest.approx(0.0, abs=1e-9)


def test_periodogram_bad_input():
    with pytest.raises(ValueError, match="kmax=0"):
        analysis.periodogram(np.zeros((3, 2)), 0)
    with pytest.raises(ValueError, match="shape"):
        analysis.periodogram(np.zeros((3,)), 4)


def test_white_noise_is_flat_and_anisotropy_follows_the_set_count():
    sets = np.stack([patterns.generate("random", 256, seed=s) for s in range(16)])
    radius, mean, aniso = analysis.radial_spectrum(*analysis.periodogram(sets, 40))
    assert radius.tolist() == list(range(1, 41))
    assert np.abs(mean[4:] - 1.0).max() < 0.3 and abs(mean[4:].mean() - 1.0) < 0.05
    assert abs(np.median(aniso[4:]) + 10 * math.log10(16)) < 1.5  # about -12 dB


@pytest.mark.parametrize("name", ["jittered", "poisson-disk", "best-candidate"])
def test_even_patterns_have_little_power_near_dc(name):
    n = 256
    sets = [patterns.generate(name, n, seed=s) for s in range(8)]
    radius, mean = analysis.radial_power(sets, 40)
    near_dc = radius < (0.25 if name == "jittered" else 0.5) * math.sqrt(n)  # jittered: a small disc
    white = analysis.radial_power([patterns.generate("random", n, seed=s) for s in range(8)], 40)[1]
    assert mean[near_dc].max() < 0.35 and white[near_dc].mean() > 0.6
    if name != "jittered":  # blue noise: a peak near the mean spacing, then flat
        assert mean.max() > 1.2 and abs(mean[radius > 1.8 * math.sqrt(n)].mean() - 1.0) < 0.2


def test_radial_spectrum_of_a_constant_and_of_a_grid():
    freqs = np.arange(-5, 6)
    radius, mean, aniso = analysis.radial_spectrum(freqs, np.full((11, 11), 2.0))
    assert np.allclose(mean, 2.0) and np.isneginf(aniso).all()
    _, mean, aniso = analysis.radial_spectrum(*analysis.periodogram(patterns.generate("grid", 64), 16))
    assert aniso[7] > 5  # all the power of |w| = 8 sits on the 4 axis peaks
    with pytest.raises(ValueError, match="shape"):
        analysis.radial_spectrum(freqs, np.zeros((3, 3)))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 12).flatmap(lambda n: arrays(np.float64, (n, 2), elements=unit)))
def test_star_discrepancy_matches_brute_force(p):
    assert analysis.star_discrepancy(p) == pytest.approx(brute_star_discrepancy(p), abs=1e-12)


@given(unit, unit)
def test_star_discrepancy_of_one_point(x, y):
    assert analysis.star_discrepancy(np.array([[x, y]])) == pytest.approx(max(1 - x * y, x, y))


@pytest.mark.parametrize("n", [9, 16, 30])
def test_star_discrepancy_with_shared_coordinates(n):
    p = patterns.generate("grid", n)
    assert analysis.star_discrepancy(p) == pytest.approx(brute_star_discrepancy(p), abs=1e-12)


def test_star_discrepancy_approximation_is_a_lower_bound():
    p = patterns.generate("random", 300, seed=5)
    exact = analysis.star_discrepancy(p)
    rough = analysis.star_discrepancy(p, max_exact=40)
    assert rough <= exact and rough > 0.5 * exact


def test_halton_has_lower_discrepancy_than_random():
    halton = analysis.star_discrepancy(patterns.generate("halton", 512, seed=0))
    random = np.mean([analysis.star_discrepancy(patterns.generate("random", 512, seed=s)) for s in range(4)])
    assert halton < 0.02 < random
