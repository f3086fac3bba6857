"""The unit torus [0, 1)² that every pattern lives on: wrapping, toroidal distance, and a grid of
toroidal cells for neighbour queries.

Poisson disk and best candidate both ask "which placed points lie within this radius" of a
growing point set; ``TorusGrid`` answers it by binning the points into g×g cells that wrap at the
edges, so a query reads only the cells its radius can reach.
"""
from __future__ import annotations

import math

import numpy as np


def wrap(x: np.ndarray) -> np.ndarray:
    """Map onto [0, 1): ``x % 1`` alone returns 1.0 for tiny negatives, which is the point 0.0."""
    x = np.mod(x, 1.0)
    x[x >= 1.0] = 0.0
    return x


def torus_d2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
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


def cell_window(ij: np.ndarray, w: int, g: int) -> np.ndarray:
    """Flat indices (row-major, g×g toroidal cells) of the (2w+1)² cells around each cell
    ``ij`` (k, 2); each cell once when the window is as wide as the grid."""
    offs = np.arange(-w, w + 1) if 2 * w + 1 < g else np.arange(g)
    cx = (ij[:, 0, None] + offs) % g
    cy = (ij[:, 1, None] + offs) % g
    return (cy[:, :, None] * g + cx[:, None, :]).reshape(len(ij), offs.size**2)


class TorusGrid:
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
        return cell_window(ij, w, self.g)

    def neighbours(self, q: np.ndarray, radius: float):
        """(indices, squared distances), shape (len(q), cells, slots), covering every registered
        point within ``radius`` of each query; index -1 marks an empty slot (distance inf)."""
        w = int(math.ceil(radius * self.g))
        idx = self.slots[self.window(self._ij(q), w)]
        d2 = torus_d2(q[:, None, None, :], self.points[idx])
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
