"""Sampling patterns: N points on the unit torus [0, 1)², pure NumPy.

One entry point, ``generate(name, n, seed=None, **params)``, over one name -> class registry,
``PATTERNS``, that the Blender enum, the CLI and the core share.  Every pattern returns an (n, 2)
float64 array in [0, 1)²; distances are toroidal everywhere, so a pattern tiles the plane without
seams.  In the renderer a point (x, y) is the position inside the pixel square, x to the right,
y down; the patterns themselves know nothing about pixels.

Seeds follow the project convention (``None | int | numpy Generator``): an int gives bit-identical
output, a Generator is advanced in place.

Flags a caller can rely on:

- ``progressive``: every prefix of the output is itself a good pattern of its own size.
- ``nested``: ``generate(n, seed)`` equals ``generate(N, seed)[:n]`` for n <= N, so one long tile
  can serve every shorter request (the tile cache uses this).
- ``randomized``: the output depends on the seed (False for ``grid``).
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from .analysis import hex_spacing
from .registry import Parameter, lookup, validate_params
from .seeding import as_generator

# Jamming coverage of random sequential adsorption of disks in the plane (Hinrichsen, Feder &
# Jossang 1986: 0.5470); sets the Poisson-disk radius expected to hold a given number of points.
RSA_JAMMING_COVERAGE = 0.547


def check_n(n) -> int:
    """``n`` as an int, or ValueError naming it."""
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
        raise ValueError(f"n={n!r} must be a non-negative integer")
    return int(n)


def most_square_factors(n: int) -> tuple[int, int]:
    """(rows, cols) with rows * cols = n, rows the largest divisor of n not above sqrt(n)."""
    rows = math.isqrt(n)
    while n % rows:
        rows -= 1
    return rows, n // rows


def _wrap(x: np.ndarray) -> np.ndarray:
    """Map onto [0, 1): ``x % 1`` alone returns 1.0 for tiny negatives, which is the point 0.0."""
    x = np.mod(x, 1.0)
    x[x >= 1.0] = 0.0
    return x


def _torus_d2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared toroidal distance between broadcastable (..., 2) arrays of points in [0, 1]²."""
    # per axis: arithmetic on the interleaved last axis is several times slower
    dx = np.abs(a[..., 0] - b[..., 0])
    np.minimum(dx, 1.0 - dx, out=dx)
    dy = np.abs(a[..., 1] - b[..., 1])
    np.minimum(dy, 1.0 - dy, out=dy)
    dx *= dx
    dy *= dy
    dx += dy
    return dx


def _window(ij: np.ndarray, w: int, g: int) -> np.ndarray:
    """Flat indices (row-major, g×g toroidal cells) of the (2w+1)² cells around each cell
    ``ij`` (k, 2); each cell once when the window is as wide as the grid."""
    offs = np.arange(-w, w + 1) if 2 * w + 1 < g else np.arange(g)
    cx = (ij[:, 0, None] + offs) % g
    cy = (ij[:, 1, None] + offs) % g
    return (cy[:, :, None] * g + cx[:, None, :]).reshape(len(ij), offs.size**2)


class _TorusGrid:
    """Indices of points binned into g×g toroidal cells, for neighbour queries in a radius.

    ``points`` is a preallocated (capacity, 2) array owned by the caller; rows are registered with
    ``add``.  A cell keeps its indices in a fixed-width slot row that widens when one overflows.
    """

    def __init__(self, points: np.ndarray, g: int, slots: int = 1):
        self.points, self.g = points, max(1, int(g))
        self.slots = np.full((self.g * self.g, slots), -1, dtype=np.int64)
        self.count = np.zeros(self.g * self.g, dtype=np.int64)

    def _ij(self, x: np.ndarray) -> np.ndarray:
        # min() because x * g can round up to g for x just below 1
        return np.minimum((x * self.g).astype(np.int64), self.g - 1)

    def add(self, idx: np.ndarray) -> None:
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size == 0:
            return
        ij = self._ij(self.points[idx])
        cell = ij[:, 1] * self.g + ij[:, 0]
        order = np.argsort(cell, kind="stable")
        cell, idx = cell[order], idx[order]
        start = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
        rank = np.arange(cell.size) - np.repeat(start, np.diff(np.r_[start, cell.size]))
        slot = self.count[cell] + rank
        if slot.max() >= self.slots.shape[1]:
            wider = np.full((self.slots.shape[0], 2 * (slot.max() + 1)), -1, dtype=np.int64)
            wider[:, : self.slots.shape[1]] = self.slots
            self.slots = wider
        self.slots[cell, slot] = idx
        np.add.at(self.count, cell, 1)

    def window(self, ij: np.ndarray, w: int) -> np.ndarray:
        return _window(ij, w, self.g)

    def neighbours(self, q: np.ndarray, radius: float):
        """(indices, squared distances), shape (len(q), cells, slots), covering every registered
        point within ``radius`` of each query; index -1 marks an empty slot (distance inf)."""
        w = int(math.ceil(radius * self.g))
        idx = self.slots[self.window(self._ij(q), w)]
        d2 = _torus_d2(q[:, None, None, :], self.points[idx])
        d2[idx < 0] = np.inf
        return idx, d2

    def nearest(self, q: np.ndarray, radius: float, chunk: int = 4096):
        """(distance, index) of each query's nearest point; exact wherever the distance is
        <= ``radius`` (a larger one only says that no point lies within ``radius``)."""
        dist = np.full(len(q), np.inf)
        near = np.full(len(q), -1, dtype=np.int64)
        for s in range(0, len(q), chunk):
            idx, d2 = self.neighbours(q[s : s + chunk], radius)
            idx, d2 = idx.reshape(len(idx), -1), d2.reshape(len(d2), -1)
            if idx.shape[1]:
                best = d2.argmin(axis=1)
                rows = np.arange(len(idx))
                dist[s : s + chunk] = np.sqrt(d2[rows, best])
                near[s : s + chunk] = idx[rows, best]
        return dist, near

    def nearest_exact(self, q: np.ndarray, radius: float):
        """Exact (distance, index), widening the search where nothing lay within ``radius``."""
        dist, near = self.nearest(q, radius)
        miss = dist > radius
        while miss.any() and radius < 1.0:
            radius *= 2.0
            dist[miss], near[miss] = self.nearest(q[miss], radius)
            miss[miss] = dist[miss] > radius
        return dist, near


class Pattern:
    """Base class: ``generate`` validates and normalises the seed, ``_generate`` does the work."""

    name = ""
    label = ""
    description = ""
    progressive = False
    nested = False
    randomized = True
    parameters: tuple = ()

    def __init__(self, **params):
        self.params = validate_params(self.name, self.parameters, params)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"{type(self).__name__}({args})"

    def generate(self, n, seed=None) -> np.ndarray:
        """(n, 2) float64 points in [0, 1)²; see the module docstring for the seed convention."""
        n = check_n(n)
        rng = as_generator(seed)
        if n == 0:
            return np.empty((0, 2))
        points = np.asarray(self._generate(n, rng), dtype=np.float64)
        assert points.shape == (n, 2), (self, points.shape)
        return _wrap(points)

    def _generate(self, n: int, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError


class Grid(Pattern):
    """Cell centres of a rows × cols grid, n = rows·cols with rows the largest divisor of n not
    above √n (so a prime n gives a single row), ordered row by row from the top.  Ignores the
    seed: the classic regular sampler that aliases."""

    name, label = "grid", "Grid"
    description = "Regular grid of cell centres, the most square rows x cols factorisation of n"
    randomized = False

    def _generate(self, n, rng):
        rows, cols = most_square_factors(n)
        j, i = np.divmod(np.arange(n), cols)
        return np.column_stack([(i + 0.5) / cols, (j + 0.5) / rows])


class Random(Pattern):
    """Independent uniform points (white noise)."""

    name, label = "random", "Random"
    description = "Independent uniform random points (white noise)"
    progressive = nested = True

    def _generate(self, n, rng):
        return rng.random((n, 2))


class Jittered(Pattern):
    """One uniform point in each cell of the same rows × cols grid as ``grid`` (largest divisor
    of n not above √n as rows), ordered row by row from the top."""

    name, label = "jittered", "Jittered"
    description = "One random point in each cell of the most square rows x cols grid"

    def _generate(self, n, rng):
        rows, cols = most_square_factors(n)
        j, i = np.divmod(np.arange(n), cols)
        u = rng.random((n, 2))
        return np.column_stack([(i + u[:, 0]) / cols, (j + u[:, 1]) / rows])


class Halton(Pattern):
    """Halton sequence in bases 2 and 3, scrambled by an independent random permutation of the
    digits at each digit position (random digit permutation, as scipy's ``qmc.Halton``).  The
    permutations cover every digit down to float64 resolution and do not depend on n, so the
    output is nested."""

    name, label = "halton", "Halton"
    description = "Scrambled Halton sequence in bases 2 and 3, a low-discrepancy baseline"
    progressive = nested = True

    def _generate(self, n, rng):
        out = np.empty((n, 2))
        for axis, base in enumerate((2, 3)):
            digits = math.ceil(53 * math.log(2) / math.log(base))
            perm = np.argsort(rng.random((digits, base)), axis=1)
            index = np.arange(n)
            value = np.zeros(n)
            scale = 1.0
            for k in range(digits):
                scale /= base
                index, digit = np.divmod(index, base)
                value += perm[k, digit] * scale
            out[:, axis] = value
        return out


# --- Poisson disk ---------------------------------------------------------------------------

# The automatic radius aims at a maximal set of n·(1 + _PD_EXCESS) points, so that n is reached
# in one pass nearly always; rho of the first n is then about 0.777 / sqrt(1 + _PD_EXCESS).
_PD_EXCESS = 0.03
_PD_DARTS_PER_FLAT = 0.5
_PD_ROUNDS = 2
_PD_MAX_LEVEL = 40  # flats 2**-40 of a cell across: what remains uncovered has no area


def _sequential_accept(points: np.ndarray, dist: float, g: int) -> np.ndarray:
    """Mask of the darts that sequential dart throwing keeps, in the given order: a dart is
    kept unless an earlier kept dart lies closer than ``dist``.  Resolved in parallel rounds;
    each round settles at least the first undecided dart."""
    e = len(points)
    grid = _TorusGrid(points, g)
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


def _uncovered(grid: _TorusGrid, fij: np.ndarray, level: int, dist: float) -> np.ndarray:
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
    grid = _TorusGrid(points, g)
    grid.add(np.arange(count))
    level = 0
    fij = np.stack(np.divmod(np.arange(g * g), g)[::-1], axis=1)
    fij = fij[_uncovered(grid, fij, level, dist)]
    while len(fij) and count < n:
        side = 1.0 / (g << level)
        for _ in range(_PD_ROUNDS):
            darts = fij[rng.integers(len(fij), size=max(1, int(_PD_DARTS_PER_FLAT * len(fij))))]
            darts = _wrap((darts + rng.random(darts.shape)) * side)
            darts = darts[grid.nearest(darts, dist)[0] >= dist]
            darts = darts[_sequential_accept(darts, dist, g)][: n - count]
            points[count : count + len(darts)] = darts
            grid.add(np.arange(count, count + len(darts)))
            count += len(darts)
            fij = fij[_uncovered(grid, fij, level, dist)]
            if count == n or not len(fij):
                return count
        if level == _PD_MAX_LEVEL:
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
    r = radius or math.sqrt(RSA_JAMMING_COVERAGE / (math.pi * n * (1.0 + _PD_EXCESS)))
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
        r *= min(0.98, math.sqrt(count / (n * (1.0 + _PD_EXCESS))))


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


# --- Best candidate ---------------------------------------------------------------------------

_BC_BRUTE_FORCE = 1 << 14  # below m·k² of this, all candidates against all points is cheapest
_BC_RASTER = 4  # bound raster: 4·sqrt(k_end) cells across, about a quarter spacing wide
_BC_SUB = 4  # tight cells keep bounds on 4×4 sub-cells, where candidates are drawn
_BC_LIST = 6  # points kept per tight cell: those that can be nearest to part of it
_BC_BLOCK = 8  # blocks of 8×8 raster cells keep their largest bound, to find hot cells fast
_BC_STEPS = 16  # steps drawn together against the points placed before them
_BC_TOP = 4  # leaders per step checked first against the points placed in the block
_BC_EXPECTED = 8  # candidates a step should expect in its band, at least
_BC_TAU = 0.99  # band threshold of a block, as a fraction of the last winning score


class _Bounds:
    """Upper bounds of the nearest-point distance d(x) on a gr×gr raster, for best candidate.

    Every bound holds; tight ones are also close.  ``U[c]`` bounds d over cell c.  A tight cell
    also keeps ``sub[c]``, bounds over its S×S sub-cells (exact d at the sub-centre plus half a
    sub-cell diagonal: d is 1-Lipschitz), U being their maximum, and ``near[c]``, every point
    that can be nearest to part of the cell (those within U + half a cell diagonal of its
    centre), so a candidate in it is scored exactly against that list alone.  Cells are
    tightened lazily, when they enter a band; a new point updates the tight cells it can reach
    and lowers the loose ones.  A refined raster starts from its parent's bounds, which still
    hold.  Blocks of cells keep their largest U in ``BU``."""

    def __init__(self, points: np.ndarray, gr: int, parent: "_Bounds | None" = None):
        self.points, self.gr, self.h = points, gr, 1.0 / gr
        self.slack = self.h / math.sqrt(2.0)
        self.tight = np.zeros(gr * gr, dtype=bool)
        self.sub = np.empty((gr * gr, _BC_SUB**2))
        if parent is None:
            self.U = np.full(gr * gr, 1.0)  # no torus distance reaches sqrt(0.5)
            self.listed = np.zeros(gr * gr, dtype=bool)
            self.near = np.full((gr * gr, _BC_LIST), -1, dtype=np.int64)
            self.count = np.zeros(gr * gr, dtype=np.int64)
        else:
            # a child inherits its parent's bound and list: both still hold for the quarter
            def inherit(a):
                pg = parent.gr
                shape = (pg, 1, pg, 1) + a.shape[1:]
                return np.broadcast_to(a.reshape(shape), (pg, 2, pg, 2) + a.shape[1:]).reshape(
                    (gr * gr,) + a.shape[1:])
            self.U, self.listed = inherit(parent.U), inherit(parent.listed)
            self.near, self.count = inherit(parent.near), inherit(parent.count)
        self.nb = gr // _BC_BLOCK
        self.BU = self.U.reshape(self.nb, _BC_BLOCK, self.nb, _BC_BLOCK).max(axis=(1, 3)).ravel()
        s = (np.arange(_BC_SUB) + 0.5) / _BC_SUB - 0.5
        self.offsets = np.stack(np.meshgrid(s, s), axis=-1).reshape(-1, 2) * self.h

    def centres(self, cells: np.ndarray) -> np.ndarray:
        return (np.column_stack([cells % self.gr, cells // self.gr]) + 0.5) * self.h

    def _sub_d2(self, cells: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Squared distances (len(cells), S², len(p[0])) from sub-centres to points p (cells, k, 2)."""
        sub = _wrap(self.centres(cells)[:, None, :] + self.offsets)
        return _torus_d2(sub[:, :, None, :], p[:, None, :, :])

    def draw(self, subcells: np.ndarray, rng) -> np.ndarray:
        """One uniform point in each of ``subcells`` (cell · S² + sub-cell index)."""
        cells, s = np.divmod(subcells, _BC_SUB**2)
        sy, sx = np.divmod(s, _BC_SUB)
        ij = np.column_stack([(cells % self.gr) * _BC_SUB + sx, (cells // self.gr) * _BC_SUB + sy])
        return _wrap((ij + rng.random((len(cells), 2))) * (self.h / _BC_SUB))

    def score(self, q: np.ndarray, cells: np.ndarray, grid: _TorusGrid) -> np.ndarray:
        """Exact nearest-point distance of points q lying in tight ``cells``."""
        near = self.near[cells]
        d2 = _torus_d2(q[:, None, :], self.points[near])
        d2[near < 0] = np.inf
        d = np.sqrt(d2.min(axis=1, initial=np.inf))
        full = self.count[cells] > _BC_LIST
        if full.any():
            d[full] = grid.nearest(q[full], self.U[cells[full]].max())[0]
        return d

    def _block_cells(self, blocks: np.ndarray) -> np.ndarray:
        by, bx = np.divmod(blocks, self.nb)
        off = np.arange(_BC_BLOCK)
        rows = by[:, None] * _BC_BLOCK + off
        cols = bx[:, None] * _BC_BLOCK + off
        return (rows[:, :, None] * self.gr + cols[:, None, :]).reshape(len(blocks), off.size**2)

    def _refresh(self, cells: np.ndarray) -> None:
        by, bx = np.divmod(cells, self.gr)
        blocks = np.unique((by // _BC_BLOCK) * self.nb + bx // _BC_BLOCK)
        self.BU[blocks] = self.U[self._block_cells(blocks)].max(axis=1)

    def tighten(self, cells: np.ndarray, grid: _TorusGrid) -> None:
        listed = self.listed[cells]
        if listed.any():
            self._tighten_listed(cells[listed])
        if not listed.all():
            self._tighten_from_grid(cells[~listed], grid)
        self._refresh(cells)

    def _set_bounds(self, cells: np.ndarray, idx: np.ndarray, d2: np.ndarray) -> np.ndarray:
        """Sub-cell bounds and U of ``cells`` from their possible nearest points ``idx`` (d2 is
        inf where unused); clipped to the old U so that a cell's bounds never rise."""
        sub = self._sub_d2(cells, self.points[idx])
        sub[np.broadcast_to(np.isinf(d2)[:, None, :], sub.shape)] = np.inf
        sub = np.minimum(np.sqrt(sub.min(axis=2)) + self.slack / _BC_SUB, self.U[cells, None])
        self.sub[cells] = sub
        self.U[cells] = u = sub.max(axis=1)
        self.tight[cells] = True
        return u

    def _tighten_listed(self, cells: np.ndarray) -> None:
        idx = self.near[cells]
        d2 = _torus_d2(self.centres(cells)[:, None, :], self.points[idx])
        d2[idx < 0] = np.inf
        u = self._set_bounds(cells, idx, d2)
        keep = d2 <= (u + self.slack)[:, None] ** 2
        order = np.argsort(~keep, axis=1, kind="stable")  # kept entries first, for appends
        self.near[cells] = np.take_along_axis(np.where(keep, idx, -1), order, 1)
        self.count[cells] = keep.sum(axis=1)

    def _tighten_from_grid(self, cells: np.ndarray, grid: _TorusGrid) -> None:
        reach = self.U[cells] + self.slack
        idx, d2 = grid.neighbours(self.centres(cells), reach.max())
        idx, d2 = idx.reshape(len(cells), -1), d2.reshape(len(cells), -1)
        d2[d2 > reach[:, None] ** 2] = np.inf
        if idx.shape[1] < _BC_LIST:
            pad = ((0, 0), (0, _BC_LIST - idx.shape[1]))
            idx, d2 = np.pad(idx, pad, constant_values=-1), np.pad(d2, pad, constant_values=np.inf)
        order = np.argsort(d2, axis=1)[:, :_BC_LIST]
        near, nd2 = np.take_along_axis(idx, order, 1), np.take_along_axis(d2, order, 1)
        u = self._set_bounds(cells, near, nd2)
        r2 = (u + self.slack)[:, None] ** 2
        self.near[cells] = np.where(nd2 <= r2, near, -1)
        self.count[cells] = count = (d2 <= r2).sum(axis=1)
        self.listed[cells] = count <= _BC_LIST  # a longer list was cut: score() asks the grid

    def band(self, tau: float, hi: float, grid: _TorusGrid) -> np.ndarray:
        """Sub-cells (cell · S² + index) with tau <= bound < hi; loose cells are tightened."""
        cells = self._block_cells(np.flatnonzero(self.BU >= tau)).ravel()
        cells = cells[self.U[cells] >= tau]
        loose = cells[~self.tight[cells]]
        if loose.size:
            self.tighten(loose, grid)
            cells = cells[self.U[cells] >= tau]
        sub = self.sub[cells]
        hit = np.flatnonzero((sub >= tau) & (sub < hi))
        return cells[hit // _BC_SUB**2] * _BC_SUB**2 + hit % _BC_SUB**2

    def lower(self, new: np.ndarray) -> None:
        """Account for new points (indices into points) in the cells they can be nearest to."""
        w = math.ceil((self.BU.max() + self.slack) * self.gr) + 1
        c = np.minimum((self.points[new] * self.gr).astype(np.int64), self.gr - 1)
        win = _window(c, w, self.gr)
        who = np.broadcast_to(new[:, None], win.shape)
        dz = np.sqrt(_torus_d2(self.centres(win.ravel()).reshape(*win.shape, 2),
                               self.points[new][:, None, :]))
        reach = dz <= self.U[win] + self.slack
        cells, who, dz = win[reach], who[reach], dz[reach]
        order = np.argsort(cells, kind="stable")
        cells, who, dz = cells[order], who[order], dz[order]
        np.minimum.at(self.U, cells, dz + self.slack)
        # lists take the new point; a list that overflows is dropped, to regather when needed
        first = np.r_[True, cells[1:] != cells[:-1]]
        rank = np.arange(cells.size) - np.maximum.accumulate(np.where(first, np.arange(cells.size), 0))
        slot = self.count[cells] + rank
        fits = slot < _BC_LIST
        self.near[cells[fits], slot[fits]] = who[fits]
        np.add.at(self.count, cells, 1)
        self.listed[cells[~fits]] = self.tight[cells[~fits]] = False
        tight = self.tight[cells]
        cells, who = cells[tight], who[tight]
        if cells.size:
            sub = np.sqrt(self._sub_d2(cells, self.points[who][:, None, :])[:, :, 0])
            flat = cells[:, None] * _BC_SUB**2 + np.arange(_BC_SUB**2)
            np.minimum.at(self.sub.reshape(-1), flat, sub + self.slack / _BC_SUB)
            self.U[cells] = self.sub[cells].max(axis=1)
        self._refresh(win.ravel())


def _bc_fallback(best_d, best_p, tau, remaining, rest, new, grid, bounds, rng):
    """Finish a step whose band [tau, inf) held no candidate scoring >= tau: lower the band and
    split the remaining candidates again until the best score reaches the band's floor."""
    while best_d < tau and rest:
        hi, tau = tau, (best_d if best_d > 0 else _BC_TAU * tau)
        band = bounds.band(tau, hi, grid)
        c = rng.binomial(remaining, band.size / rest) if band.size else 0
        remaining, rest = remaining - c, rest - band.size
        if c:
            sub = band[rng.integers(band.size, size=c)]
            cand = bounds.draw(sub, rng)
            d = bounds.score(cand, sub // _BC_SUB**2, grid)
            if len(new):
                d = np.minimum(d, np.sqrt(_torus_d2(cand[:, None, :], new[None]).min(axis=1)))
            i = np.argmax(d)
            if d[i] > best_d:
                best_d, best_p = d[i], cand[i]
    return best_p, best_d


def _bc_block(pts, k0, steps, n, m, low, grid, bounds, rng) -> float:
    """Place points k0 .. k0+steps-1 (those below n); returns their lowest winning score.
    ``low`` is that of the previous block: the band threshold is a little below it.

    The candidates of all steps are drawn in one go from the band (sub-cells bounded >= tau)
    and scored against the points before k0; step j then takes the minimum with the distance
    to points k0 .. j-1.  Bounds only fall as points are added, so the band chosen at k0 still
    holds every sub-cell that can beat tau."""
    tau, low = _BC_TAU * low, np.inf
    M = m * np.arange(k0, k0 + steps)
    total = bounds.U.size * _BC_SUB**2
    band = bounds.band(tau, np.inf, grid)
    # few candidates (small m·k) rarely reach tau: widen the band before drawing, not after
    while M[0] * band.size < _BC_EXPECTED * total and band.size < total:
        tau *= _BC_TAU**4
        band = bounds.band(tau, np.inf, grid)
    rest = total - band.size
    counts = rng.binomial(M, band.size / total)
    sub = band[rng.integers(band.size, size=counts.sum())] if band.size else band
    cand = bounds.draw(sub, rng)
    score = bounds.score(cand, sub // _BC_SUB**2, grid)
    start = np.r_[0, np.cumsum(counts)]
    for i in range(min(steps, n - k0)):
        j, a, b = k0 + i, start[i], start[i + 1]
        s, c, new = score[a:b], cand[a:b], pts[k0:j]
        if i and b > a:
            # the points placed since k0 only lower scores: try the leaders first
            part = np.argpartition(-s, _BC_TOP) if b - a > _BC_TOP else np.arange(b - a)
            top = part[:_BC_TOP]
            t = np.minimum(s[top], np.sqrt(_torus_d2(c[top, None, :], new[None]).min(axis=1)))
            if b - a > _BC_TOP and t.max() < s[part[_BC_TOP]]:  # the largest of the others
                s = np.minimum(s, np.sqrt(_torus_d2(c[:, None, :], new[None]).min(axis=1)))
            else:
                s, c = t, c[top]
        best = np.argmax(s) if len(s) else -1
        best_d, best_p = (s[best], c[best]) if best >= 0 else (-1.0, None)
        if best_d < tau:
            best_p, best_d = _bc_fallback(best_d, best_p, tau, M[i] - counts[i], rest, new,
                                          grid, bounds, rng)
        pts[j], low = best_p, min(low, best_d)
    new = np.arange(k0, min(n, k0 + steps))
    grid.add(new)
    bounds.lower(new)
    return low


def _best_candidate(n: int, m: int, rng: np.random.Generator, start=None) -> np.ndarray:
    """Mitchell's best candidate, exact: point k+1 is the farthest (toroidal nearest-point
    distance) of m·k independent uniform candidates.

    Only the candidates that can win are drawn.  ``_Bounds`` keeps an upper bound U of the score
    over each raster cell.  The m·k candidates are split binomially between the cells with U in a
    band [tau, hi) and the rest; those in the band are drawn and scored exactly.  Once the best
    score reaches tau no other cell can beat it; otherwise the band is lowered and the remaining
    candidates split again.  This is the distribution of drawing all m·k, at a cost that hardly
    grows with m.  Block and raster sizes depend on k only (structures are rebuilt when k passes
    a power of four), so the random stream does not depend on n and the output is nested.
    ``start`` (k0 points) continues an existing sequence instead of drawing the first point."""
    pts = np.zeros((n, 2))  # zeros: unused rows are read (and masked) by the lists
    if start is None:
        pts[0] = rng.random(2)
        k = 1
    else:
        k = len(start)
        pts[:k] = start
    last = 1.0
    while k < n and m * k * k <= _BC_BRUTE_FORCE:
        cand = rng.random((m * k, 2))
        d2 = _torus_d2(cand[:, None, :], pts[None, :k, :]).min(axis=1)
        best = np.argmax(d2)
        pts[k], last = cand[best], math.sqrt(d2[best])
        k += 1
    bounds = None
    while k < n:
        level = (k.bit_length() + 1) // 2  # k_end = 4**level is the next power of four above k
        k_end = 4**level
        grid = _TorusGrid(pts, math.floor(1.0 / hex_spacing(k_end)), slots=4)
        grid.add(np.arange(k))
        while bounds is None or bounds.gr < _BC_RASTER << level:
            bounds = _Bounds(pts, _BC_RASTER << level if bounds is None else 2 * bounds.gr, bounds)
        while k < min(n, k_end):
            steps = min(_BC_STEPS, max(1, k // 4), k_end - k)
            last = _bc_block(pts, k, steps, n, m, last, grid, bounds, rng)
            k = min(n, k + steps)
    return pts


class BestCandidate(Pattern):
    """Mitchell's (1991) best candidate: each new point is the farthest of m·k uniform
    candidates from the k points already placed (toroidal), exactly (see ``_best_candidate``).
    Progressive and nested: a prefix of any length is itself a good blue-noise pattern.

    Default m = 32, by benchmark (scripts/bench_patterns.py, N = 4096, one seed): rho 0.719,
    0.721, 0.728, 0.737, 0.745, 0.747, 0.748, 0.752 for m = 1, 4, 8, 16, 32, 64, 128, 256, while
    the time stays near its m-independent floor (about 1.2-1.3 s) up to m = 32 and grows beyond
    (about 2.2 s at m = 256).  m = 32 is the smallest m reaching rho >= 0.74.  Prefix rho dips to
    about 0.66-0.69 just after the pattern completes a near-regular arrangement (k about 17-70):
    that is the greedy process itself (farthest-point sampling dips there too), not the grid
    shortcut that left pbrt-v2's early points random."""

    name, label = "best-candidate", "Best Candidate"
    description = "Progressive blue noise: each point is the farthest of m times k random candidates"
    progressive = nested = True
    parameters = (
        Parameter("m", 32, 1, 10000,
                  "Candidates per point already placed; more gives a more even pattern", int),
    )

    def _generate(self, n, rng):
        return _best_candidate(n, self.params["m"], rng)


PATTERNS: dict[str, type] = {
    cls.name: cls for cls in (Grid, Random, Jittered, Halton, PoissonDisk, BestCandidate)
}


def make(name, **params) -> Pattern:
    """The pattern object registered as ``name``, with validated parameters."""
    return lookup(PATTERNS, name, "pattern")(**params)


def generate(name, n, seed=None, **params) -> np.ndarray:
    """(n, 2) float64 points in [0, 1)² of the pattern registered as ``name``."""
    return make(name, **params).generate(n, seed)
