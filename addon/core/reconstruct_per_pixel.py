"""Streaming weighted-average reconstruction from slots whose offsets vary from pixel to pixel.

Camera-shift subpasses give every pixel the same offset, so ``reconstruct.Accumulator`` can use
one separable kernel per subpass.  An image-plane pattern (``image_plane_patterns``) gives pixel q
of slot k its own offset o_k(q); the sample sits at q + o_k(q) and weighs

    f(p + 0.5 - q - o_k(q))      in output pixel p,

so each integer tap d = p - q has a per-pixel weight map g(d_x + 0.5 - o_x) * g(d_y + 0.5 - o_y)
instead of a scalar.  A slot costs (2m + 1)^2 element-wise passes over the image (m = ceil(radius)
+ 1), all float64, O(image) memory whatever the number of slots.

Same conventions and stability policy as ``reconstruct`` (see its docstring): rows top-down,
offsets in [0, 1)^2 with y down; a sample with a NaN/Inf/float32-overflowing channel gets zero
weight and is counted; weight-sum guard with the box fallback (each sample lies inside its own
pixel square, so the fallback is the mean of the pixel's own usable samples); uncovered pixels are
0; negative policy keep / clamp / compress (with the clamp of a divided pixel's colour to the range
of the samples that reached it).  With the same offset in every pixel the result equals
``Accumulator``'s up to rounding (tested to 1e-12 relative).
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .reconstruct import (FLOAT32_MAX, GUARD_RATIO, TINY_WEIGHT, check_mergeable, check_setup,
                          RANGE_POLICIES, compress_colour, dering, finish_values, setup_frame)


def check_offsets(offsets, height: int, width: int) -> np.ndarray:
    """Validate an (H, W, 2) per-pixel offset map in [0, 1)^2; return it as float64."""
    arr = np.asarray(offsets, dtype=np.float64)
    if arr.shape != (height, width, 2):
        raise ValueError(f"offsets shape {arr.shape} must be {(height, width, 2)}")
    return _check_unit_range(arr)


def _check_unit_range(arr: np.ndarray) -> np.ndarray:
    inside = (arr >= 0.0) & (arr < 1.0)
    if not np.all(inside):
        raise ValueError(f"offsets must lie in [0, 1); found {arr[~inside].flat[0]!r}")
    return arr


def _axis_taps(filt, x: np.ndarray, o: np.ndarray) -> np.ndarray:
    """g(x - o) for taps x (n,) and an (H, W) offset map o: (n, H, W).  Image-plane patterns
    repeat a few tiles, so a map holds few distinct values: the filter (the costly part) is then
    evaluated once per distinct value and gathered, the same numbers bit for bit."""
    flat = o.ravel()
    if flat.size >= 4096:
        values, inverse = np.unique(flat, return_inverse=True)
        if values.size * 4 <= flat.size:
            return np.take(filt.evaluate(x[:, None] - values[None, :]), inverse.reshape(o.shape),
                           axis=1)
    return filt.evaluate(x[:, None, None] - o[None])


def _check_table(table, index, height: int, width: int):
    """Validate an (n, 2) offset table and its (H, W) integer index; return them."""
    t = np.asarray(table, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 2 or t.shape[0] < 1:
        raise ValueError(f"offset table shape {t.shape} must be (n, 2) with n >= 1")
    _check_unit_range(t)
    i = np.asarray(index)
    if i.shape != (height, width) or not np.issubdtype(i.dtype, np.integer):
        raise ValueError(f"index must be an integer array of shape {(height, width)}, "
                         f"got {i.dtype} {i.shape}")
    lo, hi = int(i.min()), int(i.max())
    if lo < 0 or hi >= t.shape[0]:
        raise ValueError(f"index values must lie in [0, {t.shape[0]}); found "
                         f"{lo if lo < 0 else hi}")
    return t, i


class PerPixelAccumulator:
    """Streaming reconstruction of an (H, W, C) image from slots with per-pixel offsets.

    ``add(image, offsets)`` adds one slot (``offsets`` is (H, W, 2)), ``result()`` may be called
    at any time.  Counters as in ``Accumulator``: ``slots``, ``nonfinite_count``, and from the
    latest ``result()``: ``guard_count``, ``uncovered_count``, ``clamp_count``.

    ``merge(other)`` adds the partial sums of another accumulator of the same setup, as
    ``Accumulator.merge`` does (the same checks and rounding bound, with n <= K (2m + 1)^2 terms
    per element for K slots: one per slot and tap pair); merging into a fresh accumulator copies
    the other bit for bit.
    """

    _BAND_BYTES = 1 << 20  # one band's values and weights (float64): measured best of 2^18..2^22

    def __init__(self, height, width, channels, filter, negative: str = "keep",
                 alpha_channel: Optional[int] = None) -> None:
        # Outputs within `margin` pixels outside the frame are accumulated and dropped, so that
        # every shifted slice stays in bounds.
        shape = setup_frame(self, height, width, channels, filter, negative, alpha_channel)
        filter, m = self.filter, self._margin
        self._num = np.zeros(shape + (self.channels,))
        self._wsum = np.zeros(shape)
        self._fallback = bool(filter.negative_lobes)
        if self._fallback:
            self._wabs = np.zeros(shape)
            self._box = np.zeros((self.height, self.width, self.channels))
            self._count = np.zeros((self.height, self.width))
        self._range = self.negative in RANGE_POLICIES
        if self._range:  # as in Accumulator: the samples' range per value, NaN until reached
            self._lo = np.full(self._num.shape, np.nan)
            self._hi = np.full(self._num.shape, np.nan)
        self.slots = 0
        self.nonfinite_count = 0
        self.guard_count = self.clamp_count = self.uncovered_count = 0
        self._guard_mask = np.zeros((self.height, self.width), dtype=bool)
        self._uncovered_mask = np.zeros((self.height, self.width), dtype=bool)

    def __repr__(self) -> str:
        return (f"PerPixelAccumulator({self.height}x{self.width}x{self.channels}, {self.filter!r}, "
                f"negative={self.negative!r}, slots={self.slots})")

    def add(self, image, offsets, index=None) -> None:
        """Add one slot: pixel q of ``image`` was sampled at q + ``offsets[q]``.

        ``offsets`` is an (H, W, 2) map, or, with ``index`` (H, W) of integers, an (n, 2) table
        of distinct offsets and the row of each pixel in it (``TiledOffsets.table(k)`` and
        ``.index_map()``): the filter is then evaluated once per table row."""
        image = np.asarray(image)
        if image.dtype not in (np.float32, np.float64):
            raise ValueError(f"image dtype {image.dtype} must be float32 or float64")
        if image.shape != (self.height, self.width, self.channels):
            raise ValueError(f"image shape {image.shape} differs from "
                             f"{(self.height, self.width, self.channels)}")
        if index is None:
            table = check_offsets(offsets, self.height, self.width)
        else:
            table, index = _check_table(offsets, index, self.height, self.width)
        with np.errstate(under="ignore"):
            self._add(image, table, index)
        self.slots += 1

    def _add(self, image: np.ndarray, table: np.ndarray, index) -> None:
        values = image.astype(np.float64)
        ok = np.all(np.abs(values) <= FLOAT32_MAX, axis=2)
        if not ok.all():
            self.nonfinite_count += int(ok.size - np.count_nonzero(ok))
            values[~ok] = 0.0
        if self._range:  # the linear samples for the range, rejected ones NaN (ignored by it)
            linear = values.copy()
            linear[~ok] = np.nan
        if self.negative == "compress":
            compress_colour(values, self.alpha_channel)
        if self._fallback:
            self._box += values
            self._count += ok
        m, H, W = self._margin, self.height, self.width
        # Only taps with |d + 0.5 - o| <= radius for some o in [0, 1] can be non-zero.
        r = self.filter.radius
        d = np.arange(max(-m, math.ceil(-r - 0.5)), min(m, math.floor(r + 0.5)) + 1)
        # g(d + 0.5 - o) per tap and distinct offset (the filter is the costly part), gathered
        # per pixel; the x weights carry the rejection of non-finite samples.
        gx, gy = self._taps(d, table, index)
        if not ok.all():
            gx *= ok[None]
        live_x = [i for i in range(len(d)) if gx[i].any()]
        live_y = [j for j in range(len(d)) if gy[j].any()]
        # Every tap in turn over a band of rows small enough to stay in cache: tap by tap over
        # the whole frame was memory-bound (a 640x480 slot: 96 ms Blackman-Harris, 209 ms
        # Mitchell).  Scratch buffers are reused by every band and tap.
        rows_per_band = max(1, min(H, self._BAND_BYTES // (8 * W * (self.channels + 1))))
        w = np.empty((rows_per_band, W))
        wv = np.empty((rows_per_band, W, self.channels))
        if self._range:
            unit, reach = np.empty_like(w), np.empty_like(wv)
        for a in range(0, H, rows_per_band):
            b = min(H, a + rows_per_band)
            n = b - a
            v = values[a:b]
            for j in live_y:
                gyj = gy[j][a:b]
                rows = slice(m + d[j] + a, m + d[j] + b)
                for i in live_x:
                    ww, wwv = w[:n], wv[:n]
                    np.multiply(gx[i][a:b], gyj, out=ww)
                    cols = slice(m + d[i], m + d[i] + W)
                    if self._range:
                        lin = linear[a:b]
                        if not ww.all():
                            # Samples of zero weight do not reach: NaN them (x * 1 is exact;
                            # 0 / 0 is NaN).  A where= mask broadcast over the channels was 10x
                            # slower than the fmin and fmax themselves.
                            with np.errstate(invalid="ignore"):
                                np.divide(ww, ww, out=unit[:n])
                            lin = np.multiply(lin, unit[:n, :, None], out=reach[:n])
                        lo, hi = self._lo[rows, cols], self._hi[rows, cols]
                        np.fmin(lo, lin, out=lo)
                        np.fmax(hi, lin, out=hi)
                    np.multiply(v, ww[..., None], out=wwv)
                    self._num[rows, cols] += wwv
                    self._wsum[rows, cols] += ww
                    if self._fallback:
                        np.abs(ww, out=ww)
                        self._wabs[rows, cols] += ww

    def merge(self, other: "PerPixelAccumulator") -> None:
        """Add the partial sums of ``other`` into this accumulator (see the class docstring);
        ``slots`` and ``nonfinite_count`` add."""
        check_mergeable(self, other)
        sums = ["_num", "_wsum"] + (["_wabs", "_box", "_count"] if self._fallback else [])
        for name in sums:
            mine = getattr(self, name)
            np.add(mine, getattr(other, name), out=mine)
        if self._range:
            np.fmin(self._lo, other._lo, out=self._lo)
            np.fmax(self._hi, other._hi, out=self._hi)
        self.slots += other.slots
        self.nonfinite_count += other.nonfinite_count

    def _taps(self, d: np.ndarray, table: np.ndarray, index):
        """g(d + 0.5 - o_x) and g(d + 0.5 - o_y) for every tap d and pixel: two (len(d), H, W).
        ``index`` None: ``table`` is the (H, W, 2) map itself."""
        x = d + 0.5
        if index is None:
            return (_axis_taps(self.filter, x, table[..., 0]),
                    _axis_taps(self.filter, x, table[..., 1]))
        gx = self.filter.evaluate(x[:, None] - table[None, :, 0])
        gy = self.filter.evaluate(x[:, None] - table[None, :, 1])
        return np.take(gx, index, axis=1), np.take(gy, index, axis=1)

    def weight_sum(self) -> np.ndarray:
        return self._interior(self._wsum).copy()

    def guard_mask(self) -> np.ndarray:
        return self._guard_mask.copy()

    def uncovered_mask(self) -> np.ndarray:
        return self._uncovered_mask.copy()

    def _interior(self, a: np.ndarray) -> np.ndarray:
        m = self._margin
        return a[m:m + self.height, m:m + self.width]

    def result(self, dtype=np.float32) -> np.ndarray:
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype={dtype!r} must be float32 or float64")
        with np.errstate(under="ignore"):
            return self._result().astype(dtype)

    def _result(self) -> np.ndarray:
        wsum = self._interior(self._wsum)
        wabs = self._interior(self._wabs) if self._fallback else wsum
        covered = wabs >= TINY_WEIGHT
        good = covered & (wsum > GUARD_RATIO * wabs)
        out = np.zeros((self.height, self.width, self.channels))
        np.divide(self._interior(self._num), wsum[..., None], out=out, where=good[..., None])
        fallback = np.zeros_like(good)
        if self._fallback:
            fallback = covered & ~good & (self._count > 0)
            np.divide(self._box, self._count[..., None], out=out, where=fallback[..., None])
        self._guard_mask = fallback
        self._uncovered_mask = ~good & ~fallback
        self.guard_count = int(np.count_nonzero(fallback))
        self.uncovered_count = int(np.count_nonzero(self._uncovered_mask))
        sample_range = None
        deringed = 0
        if self._range:
            if self.negative == "range" and self._fallback:
                def own_mean(ys, xs):
                    count = self._count[ys, xs]
                    with np.errstate(invalid="ignore", divide="ignore"):
                        return self._box[ys, xs] / count[:, None], count > 0

                deringed = dering(out, good, self._interior(self._lo), self._interior(self._hi), own_mean,
                                  self.alpha_channel)
            sample_range = tuple(np.where(good[..., None], self._interior(b), np.nan)
                                 for b in (self._lo, self._hi))
        out, clamped = finish_values(out, self.negative, self.alpha_channel, sample_range)
        self.clamp_count = clamped + deringed
        return out


def reference_per_pixel(height, width, channels, filt, slots):
    """Brute force (every sample against every output pixel, f in 2-D) for tests: ``slots`` is a
    list of (image, offsets (H, W, 2)); returns (image, weight_sum) without the guard policy."""
    H, W = height, width
    num = np.zeros((H, W, channels))
    wsum = np.zeros((H, W))
    py, px = np.mgrid[0:H, 0:W]
    for image, off in slots:
        sx = (np.arange(W)[None, :] + off[..., 0]).ravel()
        sy = (np.arange(H)[:, None] + off[..., 1]).ravel()
        f = filt.evaluate((px.ravel() + 0.5)[:, None] - sx[None, :],
                          (py.ravel() + 0.5)[:, None] - sy[None, :])
        wsum += f.sum(axis=1).reshape(H, W)
        num += (f @ np.asarray(image, np.float64).reshape(-1, channels)).reshape(H, W, channels)
    return num / wsum[..., None], wsum
