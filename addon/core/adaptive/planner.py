"""The planner: which rectangles to render so that the active tiles get this round's subpass.

A pixel with a filter of radius r reads the samples of pixels up to ``filter_reach(r)`` away,
so the planner renders the active tiles dilated by a ``margin`` of at least that reach: every
pixel of an active tile then gets every sample it reads.  Under the ``auto`` strategy it merges
that cover by the cost model of ``rects`` and falls back to one full-frame render whenever a
partial round would not cost less than ``partial_worth`` of it.  The cost model's two numbers,
``overhead_pixels`` and ``partial_worth``, start from the settings and are replaced by what the
renderer measures.
"""
from __future__ import annotations

from typing import Dict, List

import numpy as np

from .rects import (PARTIAL_WORTH, Rect, coarse_rects, mask_to_rects, plan_cost, plan_rects, rect_area,
                    split_pieces)
from .tiles import TileGrid


class Planner:
    """Render rectangles (frame pixels) for a mask of active tiles, by the ``merge`` strategy."""

    def __init__(self, grid: TileGrid, margin: int, merge: str, overhead_pixels: float):
        self.grid, self.margin, self.merge = grid, margin, merge
        self.overhead_pixels = overhead_pixels  # pixel-equivalents of one render's fixed cost
        self.partial_worth = PARTIAL_WORTH  # see plan_rects
        self._memo = None  # (tiles and cost model, plan) of the last ``plan``

    def needed_mask(self, tiles: np.ndarray) -> np.ndarray:
        """Frame pixels whose samples ``tiles`` read."""
        return self.grid.pixel_mask(tiles, self.margin)

    def _covers_frame(self, tiles: np.ndarray) -> bool:
        """Every tile active and the tiles' dilation covers the whole frame: one full render."""
        if not tiles.all():
            return False
        g, m = self.grid, self.margin
        rx0, ry0, rx1, ry1 = g.region
        return rx0 - m <= 0 and ry0 - m <= 0 and rx1 + m >= g.width and ry1 + m >= g.height

    def cover(self, tiles: np.ndarray) -> List[Rect]:
        """``tiles`` as few tile rectangles, each dilated by the margin (they may overlap)."""
        g, m = self.grid, self.margin
        rx0, ry0 = g.region[:2]
        out = []
        for tx0, ty0, tx1, ty1 in mask_to_rects(tiles):
            x0, y0, x1, y1 = g.pixel_window(ty0, tx0, ty1, tx1)
            out.append((max(0, rx0 + x0 - m), max(0, ry0 + y0 - m),
                        min(g.width, rx0 + x1 + m), min(g.height, ry0 + y1 + m)))
        return out

    def plan(self, tiles: np.ndarray) -> List[Rect]:
        """The render rectangles for the given active tiles; the same tiles under the same cost
        model give the same plan, computed once (deferred retirement asks for the same plan
        round after round while it stays the whole frame)."""
        key = (tiles.tobytes(), self.overhead_pixels, self.partial_worth)
        if self._memo is not None and self._memo[0] == key:
            return list(self._memo[1])
        plan = self._plan_uncached(tiles)
        self._memo = (key, list(plan))
        return plan

    def _plan_uncached(self, tiles: np.ndarray) -> List[Rect]:
        full = (0, 0, self.grid.width, self.grid.height)
        if self._covers_frame(tiles):
            return [full]
        auto = self.merge == "auto"
        o = self.overhead_pixels
        worth = self.partial_worth * plan_cost([full], o)
        if auto and o + float(self.grid.pixels[tiles].sum()) > worth:
            # No partial plan renders fewer pixels than the tiles themselves in fewer than one
            # render: when even that is not worth it, skip building pixel masks and rectangles.
            return [full]
        needed = self.needed_mask(tiles)
        if auto and o + float(np.count_nonzero(needed)) > worth:
            return [full]  # nor fewer than the pixels they read (the same bound, with the margin)
        # Greedy merging costs O(n^3) in the n rectangles (100 ms for 250 scattered tiles): above
        # MERGE_RECTS, merge a coarser cover - blocks of 2x2, 4x4, ... tiles, any tile active -
        # which still contains every needed pixel.
        cover = coarse_rects(tiles, self.cover) if auto else self.cover(tiles)
        if auto and plan_cost(cover, o) > self.partial_worth * plan_cost([full], o) \
                and sum(rect_area(r) for r in cover) >= full[2] * full[3]:
            # Active tiles whose dilation alone covers the frame: one full render.
            return [full]
        return plan_rects(needed, cover, self.merge, o, full if auto else None, self.partial_worth)

    def fraction(self, plan: List[Rect]) -> float:
        """Modelled cost of ``plan`` over a full round's."""
        full = [(0, 0, self.grid.width, self.grid.height)]
        return plan_cost(plan, self.overhead_pixels) / plan_cost(full, self.overhead_pixels)

    def pieces(self, plan: List[Rect]) -> Dict[Rect, List[Rect]]:
        """For each render of ``plan``, the parts of it to add (see ``split_pieces``)."""
        full = (0, 0, self.grid.width, self.grid.height)
        if len(plan) == 1 and plan[0] == full:
            # Adding the whole frame (not only what active tiles read) costs one store of newly
            # retired tiles per round; adding only the needed pixels measured slower (text.blend:
            # 311 small adds instead of 18).
            return {full: [full]}
        return dict(zip(plan, split_pieces(plan, (self.grid.height, self.grid.width))))
