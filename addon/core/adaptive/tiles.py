"""Tile state: the grid of tiles over the frame, and per pixel what its subpasses have shown.

``TileGrid`` cuts the tiled region into square tiles (edge tiles cut) and moves arrays between
tiles and pixels.  The per-pixel records are updated from every rendered piece: ``PixelStats``
keeps the running means of the even and odd subpasses, which the error estimate compares;
``VariationMask`` keeps, for a target of 0, whether a pixel has ever taken two values.  Both have
the same ``update``, so the sampler holds whichever its target needs.
"""
from __future__ import annotations

import sys
from typing import Optional, Tuple

import numpy as np

from .rects import Rect

RGB = 3  # the channels the estimate reads (alpha is left out)


class TileGrid:
    """Square tiles over ``region`` (x0, y0, x1, y1) of a height x width frame; edge tiles are cut."""

    def __init__(self, height: int, width: int, tile_size: int, region: Optional[Rect] = None):
        self.height, self.width = int(height), int(width)
        self.size = int(tile_size)
        rx0, ry0, rx1, ry1 = region if region is not None else (0, 0, self.width, self.height)
        if not (0 <= rx0 < rx1 <= self.width and 0 <= ry0 < ry1 <= self.height):
            raise ValueError(f"region={region!r} must lie inside the {self.width}x{self.height} frame")
        self.region = (int(rx0), int(ry0), int(rx1), int(ry1))
        self.xs = np.arange(rx0, rx1, self.size)  # left edge of each tile column
        self.ys = np.arange(ry0, ry1, self.size)
        self.shape = (len(self.ys), len(self.xs))
        rw, rh = rx1 - rx0, ry1 - ry0
        self.tile_w = np.minimum(self.size, rx1 - self.xs)
        self.tile_h = np.minimum(self.size, ry1 - self.ys)
        self.pixels = np.multiply.outer(self.tile_h, self.tile_w)
        self._col = np.arange(rw) // self.size  # tile column of each region column
        self._row = np.arange(rh) // self.size

    def __repr__(self):
        return f"TileGrid({self.width}x{self.height}, tile={self.size}, region={self.region}, tiles={self.shape})"

    def expand(self, tiles: np.ndarray, window: Optional[Rect] = None) -> np.ndarray:
        """A per-tile array as a per-pixel array over the region, or over ``window`` of it
        (x0, y0, x1, y1 relative to the region's corner)."""
        rx0, ry0, rx1, ry1 = self.region
        x0, y0, x1, y1 = window if window is not None else (0, 0, rx1 - rx0, ry1 - ry0)
        t = self.size
        ty0, tx0 = y0 // t, x0 // t
        sub = tiles[ty0:(y1 - 1) // t + 1, tx0:(x1 - 1) // t + 1]
        big = np.repeat(np.repeat(sub, t, axis=0), t, axis=1)
        return big[y0 - ty0 * t:y1 - ty0 * t, x0 - tx0 * t:x1 - tx0 * t]

    def reduce_sum(self, pixels: np.ndarray) -> np.ndarray:
        """Per-tile sums of a per-pixel (region-sized, optionally with trailing axes) array,
        or of a tile-aligned window of it starting at a tile corner."""
        s = np.add.reduceat(pixels, np.arange(0, pixels.shape[0], self.size), axis=0)
        return np.add.reduceat(s, np.arange(0, pixels.shape[1], self.size), axis=1)

    def reduce_max(self, pixels: np.ndarray) -> np.ndarray:
        """Per-tile maxima of a per-pixel array laid out like ``reduce_sum``'s input."""
        s = np.maximum.reduceat(pixels, np.arange(0, pixels.shape[0], self.size), axis=0)
        return np.maximum.reduceat(s, np.arange(0, pixels.shape[1], self.size), axis=1)

    def reduce_any(self, mask: np.ndarray) -> np.ndarray:
        """Per-tile "any" of a per-pixel mask laid out like ``reduce_sum``'s input."""
        h, w = mask.shape[:2]
        t = self.size
        th, tw = -(-h // t), -(-w // t)
        if (th * t, tw * t) != (h, w):  # cut edge tiles: pad with False to whole tiles
            padded = np.zeros((th * t, tw * t), bool)
            padded[:h, :w] = mask
            mask = padded
        return mask.reshape(th, t, tw, t).any(axis=(1, 3))

    def tile_window(self, tiles: np.ndarray) -> Optional[Tuple[int, int, int, int]]:
        """(ty0, tx0, ty1, tx1): the bounding box of the true tiles, or None."""
        rows, cols = np.flatnonzero(tiles.any(axis=1)), np.flatnonzero(tiles.any(axis=0))
        if rows.size == 0:
            return None
        return int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1

    def pixel_window(self, ty0: int, tx0: int, ty1: int, tx1: int) -> Rect:
        """Region-relative pixel bounds of a block of tiles."""
        rx0, ry0, rx1, ry1 = self.region
        t = self.size
        return tx0 * t, ty0 * t, min(tx1 * t, rx1 - rx0), min(ty1 * t, ry1 - ry0)

    def pixel_mask(self, tiles: np.ndarray, margin: int = 0) -> np.ndarray:
        """Frame-sized mask of the given tiles, dilated by ``margin`` pixels and clipped."""
        mask = np.zeros((self.height, self.width), dtype=bool)
        box = self.tile_window(tiles)
        if box is None:
            return mask
        rx0, ry0 = self.region[:2]
        x0, y0, x1, y1 = self.pixel_window(*box)
        # Only the tiles' bounding box (plus the margin) can change: dilate just that window.
        fx0, fy0 = max(0, rx0 + x0 - margin), max(0, ry0 + y0 - margin)
        fx1, fy1 = min(self.width, rx0 + x1 + margin), min(self.height, ry0 + y1 + margin)
        mask[ry0 + y0:ry0 + y1, rx0 + x0:rx0 + x1] = self.expand(tiles, (x0, y0, x1, y1))
        mask[fy0:fy1, fx0:fx1] = dilate(mask[fy0:fy1, fx0:fx1], margin)
        return mask


def dilate(a: np.ndarray, radius: int) -> np.ndarray:
    """Square (Chebyshev) dilation of a mask, or running maximum of an array, by ``radius``
    pixels, clipped at the frame edge."""
    out = a.copy()
    for axis in (0, 1):
        src = out.copy()
        n = src.shape[axis]
        for d in range(1, min(radius, n - 1) + 1):
            lo = [slice(None)] * a.ndim
            hi = [slice(None)] * a.ndim
            lo[axis], hi[axis] = slice(d, None), slice(None, n - d)
            np.maximum(out[tuple(lo)], src[tuple(hi)], out=out[tuple(lo)])
            np.maximum(out[tuple(hi)], src[tuple(lo)], out=out[tuple(hi)])
    return out


class PixelStats:
    """Per pixel, the running means of its even- and odd-numbered subpass values (float64, RGB).

    The two halves are independent estimates of the same pixel, each from a well-spread subset
    of the progressive pattern; how far apart they are is how much the result still depends on
    which samples were taken.  Every pixel updated in a round gets exactly one value in it, so
    all of them share one count, the round number + 1.  Means, not sums: a constant pixel stays
    exactly constant (x - mean is exactly 0), so a flat tile's estimate is exactly 0.  (A target
    of 0 uses the stricter ``VariationMask``.)
    """

    def __init__(self, height: int, width: int, channels: int = RGB, stored: Optional[int] = None):
        # float32: a constant pixel stays exact all the same, and the estimate needs no more.
        # ``stored`` channels are kept (the estimate reads the first ``channels``): all four of an
        # RGBA subpass, so the update reads it contiguously - a 3-of-4 channel slice was slower
        # than the whole update.
        self.stored = channels if stored is None else max(int(stored), channels)
        self.means = np.zeros((2, height, width, self.stored), np.float32)
        self.channels = channels
        self._step: Optional[np.ndarray] = None

    def update(self, y0: int, x0: int, values: np.ndarray, where: np.ndarray, n: int) -> None:
        h, w = where.shape
        half = (n - 1) % 2
        count = (n + 1) // 2 if half == 0 else n // 2  # values in this half, the new one included
        c = min(self.stored, values.shape[-1])
        mean = self.means[half, y0:y0 + h, x0:x0 + w, :c]
        if self._step is None or self._step.size < mean.size:
            self._step = np.empty(mean.size, np.float32)  # one buffer for every round
        step = self._step[:mean.size].reshape(mean.shape)
        np.subtract(values if values.shape[-1] == c else values[..., :c], mean, out=step, dtype=np.float32)
        if count > 1:
            step *= np.float32(1.0 / count)
        if where.all():
            mean += step
        else:
            np.add(mean, step, out=mean, where=where[..., None])

    def mean(self, window: Optional[Rect] = None) -> np.ndarray:
        """Per pixel and estimated channel, the mean of both halves' means (the pixel's value)."""
        x0, y0, x1, y1 = window if window is not None else (0, 0, self.means.shape[2], self.means.shape[1])
        m = self.means[0, y0:y1, x0:x1] + self.means[1, y0:y1, x0:x1]
        m *= np.float32(0.5)
        return m[..., :self.channels]

    def difference(self, window: Optional[Rect] = None) -> np.ndarray:
        """Per pixel and channel, the even half's mean minus the odd half's."""
        x0, y0, x1, y1 = window if window is not None else (0, 0, self.means.shape[2], self.means.shape[1])
        # All stored channels, contiguous (a 3-of-4 channel subtraction took 4x as long), then a
        # view of the estimated ones.
        return (self.means[0, y0:y1, x0:x1] - self.means[1, y0:y1, x0:x1])[..., :self.channels]


class VariationMask:
    """Per pixel, whether it has ever taken two different values: target 0's exact test.

    Each pixel's first value is kept and every later one is compared with it, bit for bit over
    RGB (alpha is left out, as the estimate leaves it out).  Sticky on purpose: a pixel that
    took two values is not flat whatever comes after (the halves' means of a, b, b, a agree; its
    samples do not), so a tile it reaches can never stop at target 0 and needs no more tracking
    - which is what makes the test cheap on detailed frames (``ErrorEstimate.tracked_tiles``
    stops updating around such tiles).  NaN never equals itself, so a NaN sample counts as
    variation: wrong at worst in the safe direction (more samples), never in the other.
    """

    def __init__(self, height: int, width: int, channels: int = RGB, stored: Optional[int] = None):
        self.stored = channels if stored is None else max(int(stored), channels)
        self.channels = channels
        self.first = np.zeros((height, width, self.stored), np.float32)
        self.varied = np.zeros((height, width), dtype=bool)

    def update(self, y0: int, x0: int, values: np.ndarray, where: np.ndarray, n: int) -> None:
        """Take round n's values (n = 1 stores them; the first round reaches every pixel of the
        region - all tiles are active then; a pixel first seen later is compared with 0, which
        can only make it look varied)."""
        h, w = where.shape
        c = min(self.stored, values.shape[-1])
        first = self.first[y0:y0 + h, x0:x0 + w, :c]
        values = (values if values.shape[-1] == c else values[..., :c]).astype(np.float32, copy=False)
        if n <= 1:
            np.copyto(first, values, where=where[..., None])
            return
        ne = np.not_equal(values, first)
        if c == 4 and self.channels == 3 and sys.byteorder == "little":
            # One contiguous compare of all four channels; a pixel's four flags read as one
            # uint32 whose low three bytes are R, G and B (a reduction over a last axis of 3 is
            # slow in NumPy).
            flags = (ne.view(np.uint32)[..., 0] & np.uint32(0x00FFFFFF)) != 0
        else:
            flags = ne[..., 0].copy()
            for i in range(1, min(c, self.channels)):
                flags |= ne[..., i]
        flags &= where
        self.varied[y0:y0 + h, x0:x0 + w] |= flags
