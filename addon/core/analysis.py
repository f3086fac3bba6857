"""Measures of a point set on the unit torus, all vectorised NumPy.

- ``min_distance`` and ``relative_radius`` (rho = d_min / d_max, d_max = sqrt(2 / (sqrt(3)·N))
  the spacing of the hexagonal packing; Lagae & Dutré 2008), toroidal unless asked otherwise;
- ``periodogram``: |sum_k exp(-2 pi i w·x_k)|² / N on the integer frequencies w of the torus,
  averaged over several sets if given a stack;
- ``radial_spectrum``: radially averaged power and anisotropy (variance / mean² per annulus, in
  dB: about -10·log10(M) for an isotropic set averaged over M sets); ``radial_power`` for short;
- ``star_discrepancy``: exact, or a documented lower bound for very large sets.
"""
from __future__ import annotations

import math

import numpy as np


def _points(points, what: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{what} must have shape (N, 2), got {p.shape}")
    if not np.isfinite(p).all() or (p < 0).any() or (p >= 1).any():
        raise ValueError(f"{what} must be finite and lie in [0, 1)²")
    return p


def hex_spacing(n: int) -> float:
    """d_max: nearest-neighbour distance of the hexagonal packing of n points on the unit torus,
    an upper bound of any set's minimum distance."""
    return math.sqrt(2.0 / (math.sqrt(3.0) * n))


def min_distance(points, toroidal: bool = True) -> float:
    """Smallest distance between two of the points (on the torus unless ``toroidal=False``).

    Exact.  Points are sorted by x and compared with the one s places further on, s = 1, 2, ...,
    until every x gap at offset s exceeds the best distance found; sets as even as blue noise
    stop after about sqrt(N) offsets."""
    p = _points(points)
    n = len(p)
    if n < 2:
        raise ValueError(f"min_distance needs at least 2 points, got {n}")
    p = p[np.argsort(p[:, 0], kind="stable")]
    best = np.inf
    for s in range(1, n // 2 + 1 if toroidal else n):
        q = np.roll(p, -s, axis=0) if toroidal else p[s:]
        a = p if toroidal else p[:-s]
        gap = (q[:, 0] - a[:, 0]) % 1.0 if toroidal else q[:, 0] - a[:, 0]
        # x gaps at a larger offset are larger: nothing left can beat best
        if gap.min() >= best:
            break
        d = np.abs(q - a)
        if toroidal:
            d = np.minimum(d, 1.0 - d)
        best = min(best, float(np.sqrt((d * d).sum(axis=1).min())))
    return best


def relative_radius(points, toroidal: bool = True) -> float:
    """rho = min_distance / d_max: 1 for the hexagonal lattice, about 0.75-0.78 for maximal
    Poisson-disk sets, near 0 for white noise."""
    p = _points(points)
    return min_distance(p, toroidal) / hex_spacing(len(p))


def periodogram(points, kmax: int = 32, chunk: int = 16384):
    """``(freqs, power)``: freqs = -kmax..kmax and power[iy, ix] = |sum exp(-2 pi i (fx·x + fy·y))|²
    / N at (fx, fy) = (freqs[ix], freqs[iy]), so the DC term power[kmax, kmax] is N.

    ``points`` is one set (N, 2) or a stack (M, N, 2), whose periodograms are averaged.  The sum
    factors into per-axis phases, so each set costs one (K×N)·(N×K) complex product."""
    kmax = int(kmax)
    if kmax < 1:
        raise ValueError(f"kmax={kmax!r} must be a positive integer")
    arr = np.asarray(points, dtype=np.float64)
    sets = arr[None] if arr.ndim == 2 else arr
    if sets.ndim != 3 or sets.shape[1] == 0:
        raise ValueError(f"points must have shape (N, 2) or (M, N, 2) with N > 0, got {arr.shape}")
    freqs = np.arange(-kmax, kmax + 1)
    power = np.zeros((freqs.size, freqs.size))
    for s in sets:
        s = _points(s)
        total = np.zeros((freqs.size, freqs.size), dtype=np.complex128)
        for c in range(0, len(s), chunk):
            ex = np.exp(-2j * np.pi * np.outer(freqs, s[c : c + chunk, 0]))
            ey = np.exp(-2j * np.pi * np.outer(freqs, s[c : c + chunk, 1]))
            total += ey @ ex.T
        power += np.abs(total) ** 2 / len(s)
    return freqs, power / len(sets)


def radial_spectrum(freqs, power):
    """``(radius, mean_power, anisotropy_db)`` over annuli of unit width: annulus j holds the
    frequencies with j - 1/2 <= |w| < j + 1/2, j = 1 .. kmax (DC is left out).  Anisotropy is
    10·log10(variance / mean²) of the power in the annulus."""
    freqs = np.asarray(freqs)
    power = np.asarray(power, dtype=np.float64)
    if power.shape != (freqs.size, freqs.size):
        raise ValueError(f"power must have shape {(freqs.size, freqs.size)}, got {power.shape}")
    kmax = int(np.abs(freqs).max())
    fx, fy = np.meshgrid(freqs, freqs)
    ring = np.rint(np.hypot(fx, fy)).astype(np.int64).ravel()  # |w| is never j + 1/2 exactly
    keep = (ring >= 1) & (ring <= kmax)
    ring, value = ring[keep], power.ravel()[keep]
    count = np.bincount(ring, minlength=kmax + 1)[1:]
    mean = np.bincount(ring, weights=value, minlength=kmax + 1)[1:] / count
    var = np.bincount(ring, weights=(value - mean[ring - 1]) ** 2, minlength=kmax + 1)[1:] / count
    with np.errstate(divide="ignore", invalid="ignore"):
        anisotropy = 10.0 * np.log10(var / mean**2)
    return np.arange(1, kmax + 1), mean, anisotropy


def default_kmax(n: int) -> int:
    """A periodogram range that shows the blue-noise ring (near 1.07·sqrt(N)) and beyond it."""
    return max(8, math.ceil(2.5 * math.sqrt(n)))


def radial_power(points, kmax: int | None = None):
    """``(radius, mean_power)``: the radially averaged periodogram of one set (N, 2), or the
    average over several equal-size sets (a stack or a sequence of them).  kmax defaults to
    ``default_kmax(N)``."""
    arr = np.asarray(points, dtype=np.float64)
    freqs, power = periodogram(arr, kmax or default_kmax(arr.shape[-2]))
    radius, mean, _ = radial_spectrum(freqs, power)
    return radius, mean


def _box_counts(x, y, a, b, side: str, rows: int):
    """Yield (row slice, counts) with counts[i, j] = #{x ? a[i], y ? b[j]}, where ? is <= for
    side='left' (closed boxes) and < for side='right' (open ones), a few rows at a time."""
    ix = np.searchsorted(a, x, side=side)  # point counted in rows >= ix
    iy = np.searchsorted(b, y, side=side)
    order = np.argsort(ix, kind="stable")
    ix, iy = ix[order], iy[order]
    carry = np.zeros(len(b), dtype=np.int64)
    for r0 in range(0, len(a), rows):
        r1 = min(len(a), r0 + rows)
        lo, hi = np.searchsorted(ix, [r0, r1])
        hist = np.zeros((r1 - r0, len(b) + 1), dtype=np.int64)
        np.add.at(hist, (ix[lo:hi] - r0, iy[lo:hi]), 1)
        counts = np.cumsum(np.cumsum(hist[:, :-1], axis=1), axis=0) + carry
        carry = counts[-1]
        yield slice(r0, r1), counts


def star_discrepancy(points, max_exact: int = 4096) -> float:
    """Star discrepancy D* = sup over boxes [0, a) × [0, b) of |#inside / N - a·b|.

    The supremum is reached at box corners built from the point coordinates and 1 (closed
    boxes for the excess of points, open ones for the deficit).  With up to ``max_exact``
    distinct coordinates per axis all corners are evaluated: exact, O(N²) time, O(N) memory.
    Beyond that only every s-th coordinate is used (s = ceil(distinct / max_exact)): a lower
    bound of D*."""
    p = _points(points)
    n = len(p)
    if n == 0:
        return 1.0
    a, b = np.unique(p[:, 0]), np.unique(p[:, 1])
    a = np.append(a[:: max(1, math.ceil(len(a) / max_exact))], 1.0)
    b = np.append(b[:: max(1, math.ceil(len(b) / max_exact))], 1.0)
    rows = max(1, (1 << 20) // len(b))
    worst = 0.0
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for sl, counts in _box_counts(p[:, 0], p[:, 1], a, b, side, rows):
            worst = max(worst, float((sign * (counts / n - a[sl, None] * b[None, :])).max()))
    return worst
