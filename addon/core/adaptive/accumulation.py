"""Accumulation with frozen tiles: the rendered pixels go into the ``Accumulator``, and a retired
tile keeps the value it had when it retired.

Why each pixel's value is exactly the uniform render's with its own number of subpasses: output
pixel p with a filter of radius r reads the samples of pixels q with |q - p| < r + 0.5 in each
axis.  Each round renders the active tiles dilated by a margin m >= that reach, so a pixel of an
active tile gets every sample it reads; when its tile retires, its value is frozen here.
Renders may overlap (merged rectangles), but only the part of each that no earlier render of
the round covered is added (``rects.split_pieces``): every sample enters the accumulator once.
Samples beyond the dilated tiles (a bounding box, a full-frame round) reach only retired
pixels, and those are stored before the first such sample arrives: they cost time, never
exactness.
"""
from __future__ import annotations

import time

import numpy as np

from ..reconstruct import Accumulator
from .estimate import filter_reach
from .rects import Rect
from .sampler import AdaptiveSampler


class AdaptiveAccumulation:
    """An ``Accumulator`` fed by an ``AdaptiveSampler``: a retired tile keeps its value then.

    ``add(k, rect, image)`` adds one rendered rectangle of round k (frame pixels of the
    accumulator), ``end_round`` closes the round, ``result`` gives the image and
    ``subpass_counts`` how many subpasses each pixel got.  A retired tile's value is stored only
    when a later sample is about to reach it, and then only the retired tiles that sample
    reaches, through a windowed ``result()``; a tile no later sample reaches - most of a flat
    background - is read from the final result.
    """

    def __init__(self, accumulator: Accumulator, sampler: AdaptiveSampler, offsets):
        self.acc = accumulator
        self.sampler = sampler
        self.offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
        g = sampler.grid
        if (accumulator.height, accumulator.width) != (g.height, g.width):
            raise ValueError(f"accumulator {accumulator.width}x{accumulator.height} and tile grid "
                             f"{g.width}x{g.height} differ")
        self.reach = filter_reach(accumulator.filter.radius)
        self.frozen = np.zeros((accumulator.height, accumulator.width, accumulator.channels), np.float32)
        self.frozen_mask = np.zeros((accumulator.height, accumulator.width), dtype=bool)
        self.frozen_tiles = np.zeros(g.shape, dtype=bool)  # retired tiles whose value is stored
        self.freezes = 0
        self.frozen_pixels = 0
        self.result_seconds = 0.0

    def __repr__(self):
        return f"AdaptiveAccumulation({self.sampler!r}, {self.freezes} freezes)"

    @property
    def pending(self) -> np.ndarray:
        """Frame pixels of retired tiles whose value is not stored yet."""
        return self.sampler.grid.pixel_mask(~self.sampler.active & ~self.frozen_tiles)

    def _freeze_if_reached(self, piece: Rect) -> None:
        """Store the retired tiles that the samples of ``piece`` reach, before they arrive."""
        g = self.sampler.grid
        if self.sampler.active.all():
            return
        x0, y0, x1, y1 = piece
        r, t = self.reach, g.size
        rx0, ry0, rx1, ry1 = g.region
        # The piece grown by the reach, region-relative, clipped, in tiles.
        ax0, ay0 = max(0, x0 - r - rx0), max(0, y0 - r - ry0)
        ax1, ay1 = min(rx1 - rx0, x1 + r - rx0), min(ry1 - ry0, y1 + r - ry0)
        if ax0 >= ax1 or ay0 >= ay1:
            return
        tx0, ty0, tx1, ty1 = ax0 // t, ay0 // t, (ax1 - 1) // t + 1, (ay1 - 1) // t + 1
        todo = ~self.sampler.active[ty0:ty1, tx0:tx1] & ~self.frozen_tiles[ty0:ty1, tx0:tx1]
        if not todo.any():
            return
        clock = time.perf_counter()
        tiles = np.zeros(g.shape, dtype=bool)
        tiles[ty0:ty1, tx0:tx1] = todo
        bty0, btx0, bty1, btx1 = g.tile_window(tiles)
        px0, py0, px1, py1 = g.pixel_window(bty0, btx0, bty1, btx1)
        window = (rx0 + px0, ry0 + py0, rx0 + px1, ry0 + py1)
        where = g.expand(tiles, (px0, py0, px1, py1))
        values = self.acc.result(region=window)
        fy, fx = slice(window[1], window[3]), slice(window[0], window[2])
        np.copyto(self.frozen[fy, fx], values, where=where[..., None])
        self.frozen_mask[fy, fx] |= where
        self.frozen_tiles |= tiles
        self.freezes += 1
        self.frozen_pixels += int(where.sum())
        self.result_seconds += time.perf_counter() - clock

    def add(self, k: int, rect: Rect, image: np.ndarray, seconds: float = 0.0) -> None:
        if k != self.sampler.round:
            raise ValueError(f"subpass {k} given during round {self.sampler.round}")
        x0, y0 = rect[:2]
        for piece in self.sampler.pieces(rect):
            self._freeze_if_reached(piece)
            px0, py0, px1, py1 = piece
            self.acc.add(image[py0 - y0:py1 - y0, px0 - x0:px1 - x0], tuple(self.offsets[k]), region=piece)
        self.sampler.observe(rect, image, seconds)

    def end_round(self, elapsed: float = 0.0) -> np.ndarray:
        return self.sampler.end_round(elapsed)

    def result(self) -> np.ndarray:
        """Stored tiles at their value when they retired; the rest (and the margin) live."""
        out = self.acc.result()
        np.copyto(out, self.frozen, where=self.frozen_mask[..., None])
        return out

    def subpass_counts(self) -> np.ndarray:
        """Subpasses per pixel of the accumulator frame (0 outside the tiled region)."""
        g = self.sampler.grid
        counts = np.zeros((g.height, g.width), dtype=np.int32)
        rx0, ry0, rx1, ry1 = g.region
        counts[ry0:ry1, rx0:rx1] = g.expand(self.sampler.counts)
        return counts
