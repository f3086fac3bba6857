"""Poisson-disk pattern: sequential dart throwing on the torus, no two points closer than 2r.

``poisson_disk`` gives the points and the radius it used, ``PoissonDisk`` is the registered
pattern.  Darts fall only on the "active flats", squares that may still hold uncovered area
(Ebeida et al. 2011), so few are wasted as the torus fills up, and the points still come in the
order of plain sequential dart throwing (``_dart_throwing`` says why).
"""
from __future__ import annotations

import math

import numpy as np

from ..registry import Parameter
from ..seeding import as_generator
from .basic import Pattern, check_n
from .torus import TorusGrid, wrap

# Jamming coverage of random sequential adsorption of disks in the plane (Hinrichsen, Feder &
# Jossang 1986: 0.5470); sets the Poisson-disk radius expected to hold a given number of points.
RSA_JAMMING_COVERAGE = 0.547

# The automatic radius aims at a maximal set of n·(1 + _EXCESS) points, so that n is reached
# in one pass nearly always; rho of the first n is then about 0.777 / sqrt(1 + _EXCESS).
_EXCESS = 0.03
_DARTS_PER_FLAT = 0.5
_ROUNDS = 2
_MAX_LEVEL = 40  # flats 2**-40 of a cell across: what remains uncovered has no area


def _sequential_accept(points: np.ndarray, dist: float, g: int) -> np.ndarray:
    """Mask of the darts that sequential dart throwing keeps, in the given order: a dart is
    kept unless an earlier kept dart lies closer than ``dist``.  Resolved in parallel rounds;
    each round settles at least the first undecided dart."""
    e = len(points)
    grid = TorusGrid(points, g)
    grid.add(np.arange(e))
    idx, d2 = grid.neighbours(points, dist)
    later = np.broadcast_to(np.arange(e)[:, None, None], idx.shape)
    hit = (idx >= 0) & (idx < later) & (d2 < dist * dist)
    later, earlier = later[hit], idx[hit]
    state = np.zeros(e, dtype=np.int8)  # 0 undecided, 1 kept, -1 rejected
    while True:
        blocked = np.zeros(e, dtype=bool)
        blocked[later[state[earlier] >= 0]] = True
        state[(state == 0) & ~blocked] = 1
        killed = np.zeros(e, dtype=bool)
        killed[later[state[earlier] == 1]] = True
        state[(state == 0) & killed] = -1
        if not (state == 0).any():
            return state == 1


def _uncovered(grid: TorusGrid, fij: np.ndarray, level: int, dist: float) -> np.ndarray:
    """Mask of the flats (squares of side 1/(g·2^level) at integer corners ``fij``) that no single
    disk of radius ``dist`` around a registered point covers (a square is inside a disk iff its
    farthest corner is)."""
    side = 1.0 / (grid.g << level)
    # a covering point lies within dist minus the flat's half diagonal of its centre
    w = int(math.ceil((dist - side / math.sqrt(2.0)) * grid.g))
    idx = grid.slots[grid.window(fij >> level, w)]
    far2 = np.zeros(idx.shape)
    for axis in (0, 1):
        d = np.abs((fij[:, axis, None, None] + 0.5) * side - grid.points[idx, axis])
        d = np.minimum(d, 1.0 - d) + 0.5 * side
        far2 += d * d
    covered = (idx >= 0) & (far2 <= dist * dist)
    return ~covered.reshape(len(fij), -1).any(axis=1) if len(fij) else np.zeros(0, bool)


def _dart_throwing(points: np.ndarray, count: int, n: int, r: float, rng) -> int:
    """Continue dart throwing at radius r (no two points closer than 2r) from ``points[:count]``
    until n points or a maximal set (every location of the torus within 2r of a point).

    Darts fall uniformly on the active flats, squares that may still hold uncovered area
    (Ebeida et al. 2011): the base cells of side <= r·√2, each holding at most one point, split
    into four after a couple of rounds and dropped once one disk covers them.  Uniform darts on
    the union of active flats, kept in order, are exactly sequential dart throwing, so the
    insertion order is that of the classic algorithm.  Returns the new count."""
    dist = 2.0 * r
    g = math.ceil(1.0 / (math.sqrt(2.0) * r))
    grid = TorusGrid(points, g)
    grid.add(np.arange(count))
    level = 0
    fij = np.stack(np.divmod(np.arange(g * g), g)[::-1], axis=1)
    fij = fij[_uncovered(grid, fij, level, dist)]
    while len(fij) and count < n:
        side = 1.0 / (g << level)
        for _ in range(_ROUNDS):
            darts = fij[rng.integers(len(fij), size=max(1, int(_DARTS_PER_FLAT * len(fij))))]
            darts = wrap((darts + rng.random(darts.shape)) * side)
            darts = darts[grid.nearest(darts, dist)[0] >= dist]
            darts = darts[_sequential_accept(darts, dist, g)][: n - count]
            points[count : count + len(darts)] = darts
            grid.add(np.arange(count, count + len(darts)))
            count += len(darts)
            fij = fij[_uncovered(grid, fij, level, dist)]
            if count == n or not len(fij):
                return count
        if level == _MAX_LEVEL:
            break
        level += 1
        fij = (2 * fij[:, None, :] + np.array([[0, 0], [1, 0], [0, 1], [1, 1]])).reshape(-1, 2)
        fij = fij[_uncovered(grid, fij, level, dist)]
    return count


def poisson_disk(n, seed=None, radius: float = 0.0) -> tuple[np.ndarray, float]:
    """``(points, r)``: n points of sequential dart throwing, no two closer than 2r, in insertion
    order (so every prefix is itself a Poisson-disk set at r).

    radius = 0 chooses r so that a maximal set holds about 3 % more than n points and returns the
    first n; if a maximal set falls short, r shrinks and throwing continues around the points
    already placed (still >= 2r apart for the final, smaller r).  A fixed radius that cannot hold
    n points raises ValueError."""
    n = check_n(n)
    rng = as_generator(seed)
    radius = PoissonDisk.parameters[0].validate(radius, PoissonDisk.name)
    points = np.zeros((n, 2))  # zeros: empty grid slots read (and mask) the last row
    if n == 0:
        return points, float(radius)
    if radius > 0.0 and n > 1 and n > 1.0 / (2.0 * math.sqrt(3.0) * radius**2):
        raise ValueError(
            f"poisson-disk: n={n} points cannot be 2*radius={2 * radius:g} apart on the unit "
            f"torus (hexagonal packing holds {int(1 / (2 * math.sqrt(3) * radius**2))}); "
            "lower n or radius, or use radius=0 to choose it from n"
        )
    r = radius or math.sqrt(RSA_JAMMING_COVERAGE / (math.pi * n * (1.0 + _EXCESS)))
    count = 0
    while True:
        count = _dart_throwing(points, count, n, r, rng)
        if count == n:
            return points, r
        if radius:
            raise ValueError(
                f"poisson-disk: n={n} points are not reachable at radius={radius:g}: a maximal "
                f"set holds only {count}; lower n or radius (about "
                f"{radius * math.sqrt(count / n):.3g}), or use radius=0 to choose it from n"
            )
        r *= min(0.98, math.sqrt(count / (n * (1.0 + _EXCESS))))


class PoissonDisk(Pattern):
    """Sequential dart throwing on the torus, exactly n points in insertion order; the radius it
    used is kept in ``last_radius`` (all points are at least 2·last_radius apart).  See
    ``poisson_disk`` for how the radius is chosen."""

    name, label = "poisson-disk", "Poisson Disk"
    description = "Dart throwing: random points no closer than twice a radius chosen from n"
    progressive = True
    parameters = (
        Parameter("radius", 0.0, 0.0, 0.5,
                  "Disk radius r (points at least 2r apart); 0 chooses r from the point count"),
    )
    last_radius: float | None = None

    def _generate(self, n, rng):
        points, self.last_radius = poisson_disk(n, rng, self.params["radius"])
        return points
