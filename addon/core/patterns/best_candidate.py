"""Best-candidate pattern: Mitchell's (1991) algorithm, exact, drawing only the candidates that
can win.

``BestCandidate`` is the registered pattern and ``_best_candidate`` the algorithm.  Its
accelerator: ``_Bounds`` keeps upper bounds of the nearest-point distance on a raster, so most
of the m·k candidates of a step are known to lose without being drawn; ``_place_block`` places a
block of points against those bounds and ``_fallback`` lowers the band when a step's best
candidate falls short.  Neighbour queries go through ``torus.TorusGrid``.
"""
from __future__ import annotations

import math

import numpy as np

from ..analysis import hex_spacing
from ..registry import Parameter
from .basic import Pattern
from .torus import TorusGrid, cell_window, torus_d2, wrap

_BRUTE_FORCE = 1 << 14  # below m·k² of this, all candidates against all points is cheapest
_RASTER = 4  # bound raster: 4·sqrt(k_end) cells across, about a quarter spacing wide
_SUB = 4  # tight cells keep bounds on 4×4 sub-cells, where candidates are drawn
_LIST = 6  # points kept per tight cell: those that can be nearest to part of it
_BLOCK = 8  # blocks of 8×8 raster cells keep their largest bound, to find hot cells fast
_STEPS = 16  # steps drawn together against the points placed before them
_TOP = 4  # leaders per step checked first against the points placed in the block
_EXPECTED = 8  # candidates a step should expect in its band, at least
_TAU = 0.99  # band threshold of a block, as a fraction of the last winning score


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
        self.sub = np.empty((gr * gr, _SUB**2))
        if parent is None:
            self.U = np.full(gr * gr, 1.0)  # no torus distance reaches sqrt(0.5)
            self.listed = np.zeros(gr * gr, dtype=bool)
            self.near = np.full((gr * gr, _LIST), -1, dtype=np.int64)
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
        self.nb = gr // _BLOCK
        self.BU = self.U.reshape(self.nb, _BLOCK, self.nb, _BLOCK).max(axis=(1, 3)).ravel()
        s = (np.arange(_SUB) + 0.5) / _SUB - 0.5
        self.offsets = np.stack(np.meshgrid(s, s), axis=-1).reshape(-1, 2) * self.h

    def centres(self, cells: np.ndarray) -> np.ndarray:
        return (np.column_stack([cells % self.gr, cells // self.gr]) + 0.5) * self.h

    def _sub_d2(self, cells: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Squared distances (len(cells), S², len(p[0])) from sub-centres to points p (cells, k, 2)."""
        sub = wrap(self.centres(cells)[:, None, :] + self.offsets)
        return torus_d2(sub[:, :, None, :], p[:, None, :, :])

    def draw(self, subcells: np.ndarray, rng) -> np.ndarray:
        """One uniform point in each of ``subcells`` (cell · S² + sub-cell index)."""
        cells, s = np.divmod(subcells, _SUB**2)
        sy, sx = np.divmod(s, _SUB)
        ij = np.column_stack([(cells % self.gr) * _SUB + sx, (cells // self.gr) * _SUB + sy])
        return wrap((ij + rng.random((len(cells), 2))) * (self.h / _SUB))

    def score(self, q: np.ndarray, cells: np.ndarray, grid: TorusGrid) -> np.ndarray:
        """Exact nearest-point distance of points q lying in tight ``cells``."""
        near = self.near[cells]
        d2 = torus_d2(q[:, None, :], self.points[near])
        d2[near < 0] = np.inf
        d = np.sqrt(d2.min(axis=1, initial=np.inf))
        full = self.count[cells] > _LIST
        if full.any():
            d[full] = grid.nearest(q[full], self.U[cells[full]].max())[0]
        return d

    def _block_cells(self, blocks: np.ndarray) -> np.ndarray:
        by, bx = np.divmod(blocks, self.nb)
        off = np.arange(_BLOCK)
        rows = by[:, None] * _BLOCK + off
        cols = bx[:, None] * _BLOCK + off
        return (rows[:, :, None] * self.gr + cols[:, None, :]).reshape(len(blocks), off.size**2)

    def _refresh(self, cells: np.ndarray) -> None:
        by, bx = np.divmod(cells, self.gr)
        blocks = np.unique((by // _BLOCK) * self.nb + bx // _BLOCK)
        self.BU[blocks] = self.U[self._block_cells(blocks)].max(axis=1)

    def tighten(self, cells: np.ndarray, grid: TorusGrid) -> None:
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
        sub = np.minimum(np.sqrt(sub.min(axis=2)) + self.slack / _SUB, self.U[cells, None])
        self.sub[cells] = sub
        self.U[cells] = u = sub.max(axis=1)
        self.tight[cells] = True
        return u

    def _tighten_listed(self, cells: np.ndarray) -> None:
        idx = self.near[cells]
        d2 = torus_d2(self.centres(cells)[:, None, :], self.points[idx])
        d2[idx < 0] = np.inf
        u = self._set_bounds(cells, idx, d2)
        keep = d2 <= (u + self.slack)[:, None] ** 2
        order = np.argsort(~keep, axis=1, kind="stable")  # kept entries first, for appends
        self.near[cells] = np.take_along_axis(np.where(keep, idx, -1), order, 1)
        self.count[cells] = keep.sum(axis=1)

    def _tighten_from_grid(self, cells: np.ndarray, grid: TorusGrid) -> None:
        reach = self.U[cells] + self.slack
        idx, d2 = grid.neighbours(self.centres(cells), reach.max())
        idx, d2 = idx.reshape(len(cells), -1), d2.reshape(len(cells), -1)
        d2[d2 > reach[:, None] ** 2] = np.inf
        if idx.shape[1] < _LIST:
            pad = ((0, 0), (0, _LIST - idx.shape[1]))
            idx, d2 = np.pad(idx, pad, constant_values=-1), np.pad(d2, pad, constant_values=np.inf)
        order = np.argsort(d2, axis=1)[:, :_LIST]
        near, nd2 = np.take_along_axis(idx, order, 1), np.take_along_axis(d2, order, 1)
        u = self._set_bounds(cells, near, nd2)
        r2 = (u + self.slack)[:, None] ** 2
        self.near[cells] = np.where(nd2 <= r2, near, -1)
        self.count[cells] = count = (d2 <= r2).sum(axis=1)
        self.listed[cells] = count <= _LIST  # a longer list was cut: score() asks the grid

    def band(self, tau: float, hi: float, grid: TorusGrid) -> np.ndarray:
        """Sub-cells (cell · S² + index) with tau <= bound < hi; loose cells are tightened."""
        cells = self._block_cells(np.flatnonzero(self.BU >= tau)).ravel()
        cells = cells[self.U[cells] >= tau]
        loose = cells[~self.tight[cells]]
        if loose.size:
            self.tighten(loose, grid)
            cells = cells[self.U[cells] >= tau]
        sub = self.sub[cells]
        hit = np.flatnonzero((sub >= tau) & (sub < hi))
        return cells[hit // _SUB**2] * _SUB**2 + hit % _SUB**2

    def lower(self, new: np.ndarray) -> None:
        """Account for new points (indices into points) in the cells they can be nearest to."""
        w = math.ceil((self.BU.max() + self.slack) * self.gr) + 1
        c = np.minimum((self.points[new] * self.gr).astype(np.int64), self.gr - 1)
        win = cell_window(c, w, self.gr)
        who = np.broadcast_to(new[:, None], win.shape)
        dz = np.sqrt(torus_d2(self.centres(win.ravel()).reshape(*win.shape, 2),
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
        fits = slot < _LIST
        self.near[cells[fits], slot[fits]] = who[fits]
        np.add.at(self.count, cells, 1)
        self.listed[cells[~fits]] = self.tight[cells[~fits]] = False
        tight = self.tight[cells]
        cells, who = cells[tight], who[tight]
        if cells.size:
            sub = np.sqrt(self._sub_d2(cells, self.points[who][:, None, :])[:, :, 0])
            flat = cells[:, None] * _SUB**2 + np.arange(_SUB**2)
            np.minimum.at(self.sub.reshape(-1), flat, sub + self.slack / _SUB)
            self.U[cells] = self.sub[cells].max(axis=1)
        self._refresh(win.ravel())


def _fallback(best_d, best_p, tau, remaining, rest, new, grid, bounds, rng):
    """Finish a step whose band [tau, inf) held no candidate scoring >= tau: lower the band and
    split the remaining candidates again until the best score reaches the band's floor."""
    while best_d < tau and rest:
        hi, tau = tau, (best_d if best_d > 0 else _TAU * tau)
        band = bounds.band(tau, hi, grid)
        c = rng.binomial(remaining, band.size / rest) if band.size else 0
        remaining, rest = remaining - c, rest - band.size
        if c:
            sub = band[rng.integers(band.size, size=c)]
            cand = bounds.draw(sub, rng)
            d = bounds.score(cand, sub // _SUB**2, grid)
            if len(new):
                d = np.minimum(d, np.sqrt(torus_d2(cand[:, None, :], new[None]).min(axis=1)))
            i = np.argmax(d)
            if d[i] > best_d:
                best_d, best_p = d[i], cand[i]
    return best_p, best_d


def _place_block(pts, k0, steps, n, m, low, grid, bounds, rng) -> float:
    """Place points k0 .. k0+steps-1 (those below n); returns their lowest winning score.
    ``low`` is that of the previous block: the band threshold is a little below it.

    The candidates of all steps are drawn in one go from the band (sub-cells bounded >= tau)
    and scored against the points before k0; step j then takes the minimum with the distance
    to points k0 .. j-1.  Bounds only fall as points are added, so the band chosen at k0 still
    holds every sub-cell that can beat tau."""
    tau, low = _TAU * low, np.inf
    M = m * np.arange(k0, k0 + steps)
    total = bounds.U.size * _SUB**2
    band = bounds.band(tau, np.inf, grid)
    # few candidates (small m·k) rarely reach tau: widen the band before drawing, not after
    while M[0] * band.size < _EXPECTED * total and band.size < total:
        tau *= _TAU**4
        band = bounds.band(tau, np.inf, grid)
    rest = total - band.size
    counts = rng.binomial(M, band.size / total)
    sub = band[rng.integers(band.size, size=counts.sum())] if band.size else band
    cand = bounds.draw(sub, rng)
    score = bounds.score(cand, sub // _SUB**2, grid)
    start = np.r_[0, np.cumsum(counts)]
    for i in range(min(steps, n - k0)):
        j, a, b = k0 + i, start[i], start[i + 1]
        s, c, new = score[a:b], cand[a:b], pts[k0:j]
        if i and b > a:
            # the points placed since k0 only lower scores: try the leaders first
            part = np.argpartition(-s, _TOP) if b - a > _TOP else np.arange(b - a)
            top = part[:_TOP]
            t = np.minimum(s[top], np.sqrt(torus_d2(c[top, None, :], new[None]).min(axis=1)))
            if b - a > _TOP and t.max() < s[part[_TOP]]:  # the largest of the others
                s = np.minimum(s, np.sqrt(torus_d2(c[:, None, :], new[None]).min(axis=1)))
            else:
                s, c = t, c[top]
        best = np.argmax(s) if len(s) else -1
        best_d, best_p = (s[best], c[best]) if best >= 0 else (-1.0, None)
        if best_d < tau:
            best_p, best_d = _fallback(best_d, best_p, tau, M[i] - counts[i], rest, new,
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
    while k < n and m * k * k <= _BRUTE_FORCE:
        cand = rng.random((m * k, 2))
        d2 = torus_d2(cand[:, None, :], pts[None, :k, :]).min(axis=1)
        best = np.argmax(d2)
        pts[k], last = cand[best], math.sqrt(d2[best])
        k += 1
    bounds = None
    while k < n:
        level = (k.bit_length() + 1) // 2  # k_end = 4**level is the next power of four above k
        k_end = 4**level
        grid = TorusGrid(pts, math.floor(1.0 / hex_spacing(k_end)), slots=4)
        grid.add(np.arange(k))
        while bounds is None or bounds.gr < _RASTER << level:
            bounds = _Bounds(pts, _RASTER << level if bounds is None else 2 * bounds.gr, bounds)
        while k < min(n, k_end):
            steps = min(_STEPS, max(1, k // 4), k_end - k)
            last = _place_block(pts, k, steps, n, m, last, grid, bounds, rng)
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

