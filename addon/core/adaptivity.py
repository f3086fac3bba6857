"""Spatial adaptivity: which tiles still need subpasses, and which rectangles to render for them.

Pure NumPy (no ``bpy``): the Blender layer renders the rectangles this module asks for and hands
the pixels back.  Round k renders subpass k of the progressive pattern over the tiles still
active.  Tiles only ever leave the active set, so every pixel sees a prefix 0..n-1 of the
pattern: its reconstruction is exactly the uniform one with n subpasses.

Why a prefix is exact: output pixel p with a filter of radius r reads the samples of pixels q
with |q - p| < r + 0.5 in each axis.  Each round renders the active tiles dilated by a margin
m >= that reach, so a pixel of an active tile gets every sample it reads; when its tile retires,
its value is frozen (``AdaptiveAccumulation``).  Renders may overlap (merged rectangles), but
only the part of each that no earlier render of the round covered is added (``split_pieces``):
every sample enters the accumulator once.  Samples beyond the dilated tiles (a bounding box, a
full-frame round) reach only retired pixels, and those are stored before the first such sample
arrives: they cost time, never exactness.

The error estimate.  Each pixel keeps two running means: of its even- and of its odd-numbered
subpass values, two independent estimates from well-spread halves of the progressive pattern.
Their difference, filtered the way the reconstruction filter spreads a pixel's error into its
neighbours, squared, times 1/4 (the variance of the mean of both halves, for iid halves),
averaged over a tile, is the tile's estimated squared error.  This measures directly whether the
result still depends on which samples were taken - spatial (edges, texture, aliasing) and
path-tracing noise together.  The two are deliberately not separated: every subpass adds N
Cycles samples as well as a position, so a tile that is flat but noisy still gains from more
subpasses, and stopping it for being "only noise" would lose exactly the RMSE the user asked for.
A per-pixel spread of the values (an iid model) was tried first and rejected: for a stratified
pattern it stays put while the real error keeps falling, so tiles never stopped at useful
targets.  A target of 0 replaces the estimate with an exact test (``VariationMask``): a tile
stops only while no pixel within the filter's reach has ever taken two different values, and
the image then equals the uniform one.

Every pixel of a frame shares the subpass offsets, so a tile's error is coherent and its
estimate is one draw rather than an average over its pixels; a tile therefore stops only after
``patience`` rounds in a row below the target, and never before ``min_subpasses``.  How many
rounds that takes is measured on the frame itself: a tile that looked done and later wakes up is
the failure patience guards against, and a frame of hundreds of tiles in which none ever woke up
needs only ``patience_min`` quiet rounds (``AdaptiveSampler.patience_now``).

Deferred retirement.  A tile that may stop stops when the next round's plan is made, and only if
that plan is partial: while the tiles still sampling need the whole frame anyway, the quiet ones
get the subpass too (no extra Cycles time, no stored values, no pieces).  A render in which no
partial round ever pays is therefore the uniform render, sample for sample, with only the
estimate's bookkeeping on top.

Time budget.  With a budget instead of a target, the threshold is re-chosen every round: assume
each tile's error falls as 1/sqrt(n), estimate the cost of one more round per active pixel from
the round just rendered, and pick the smallest threshold whose predicted remaining cost fits
what is left of the budget.  Tiles already below it retire now.
"""
from __future__ import annotations

import math
import numbers
import sys
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .reconstruct import Accumulator

Rect = Tuple[int, int, int, int]  # (x0, y0, x1, y1), half-open pixels, rows top-down

MERGE_STRATEGIES = {
    "auto": "Merge render rectangles where the cost model says one bigger render is cheaper",
    "regions": "One render per disjoint rectangle of the pixels that need samples (no wasted pixels)",
    "bbox": "One render of the bounding box of everything that needs samples",
}
DEFAULT_TARGET_ERROR = 0.005
DEFAULT_TILE_SIZE = 16
# Two halves need two values.  Measured on flat_and_detail (640x480, K = 16): K0 = 2 rendered 0.25
# of the uniform work against 0.36 for K0 = 4, at the same RMSE.
DEFAULT_MIN_SUBPASSES = 2
# Every pixel of a frame shares the subpass offsets, so a tile's error is coherent and its
# estimate one draw, not an average: a lucky run of rounds (both halves missing the same thin
# wire, the same alias, the same rare bright path) must not stop a tile.  And a tile that looks
# flat may hold a feature no offset has hit yet: text.blend's tiny type at 640x480, K = 16, target
# 0, measured RMSE against the uniform render's (flat_and_detail: share of the uniform work):
#   patience 2, near 6: +6.9 % (0.33)    3, 8: +4.9 % (0.39)    4, 8: +2.1 % (0.44)
#   4, 12: +0.4 % (0.47)                 6, 12: +0.3 % (0.56)
# The default is the first one within 1 %; 2 and 6 is the fast choice for scenes known to have
# no sub-pixel detail in flat-looking areas.
DEFAULT_PATIENCE = 4
DEFAULT_PATIENCE_NEAR = 12
# Away from detail, a frame in which no tile ever woke up after looking done needs only this many
# quiet rounds (see ``AdaptiveSampler.patience_now``), judged over at least WAKE_EVIDENCE tiles.
DEFAULT_PATIENCE_MIN = 2
WAKE_EVIDENCE = 300
# Fixed cost of one render through the pipeline (border set-up, Cycles start, EXR write and read,
# Python): measured 3 to 4.5 ms for a 1500-pixel border on a 2-core CPU (1.1 ms of it in Cycles
# for an 8x8 one), against 0.2 us (emission, N = 1) to 65 us (interior, N = 4) per pixel.  The
# renderer turns it into pixel-equivalents from the first full subpasses and re-measures it from
# its own partial renders (see ``overhead_pixels``).
RENDER_OVERHEAD_SECONDS = 0.003
DEFAULT_OVERHEAD_PIXELS = 1024.0  # before anything was measured: between the two cases above
MAX_TILE_SIZE = 1024
# A partial round is rendered only if the model says it costs at most this share of a full one:
# its pieces, freezes and bookkeeping cost time the pixel model does not see, and the model's
# pixels are not equal - the tiles still sampling are the detailed ones, dearer per pixel than the
# flat ones left out (text.blend: a partial round of 78 % of the pixels took 100 % of a full
# round's Cycles time, modelled at 0.83 of one; checker_horizon: 77 % took 85 %).  This is the
# start; the renderer replaces it with what it measures (``AdaptiveSampler.partial_worth``).
PARTIAL_WORTH = 0.75
# Greedy merging costs O(n^2) per merge; beyond this many tile rectangles the planner keeps them
# as they are (and still compares with the exact cover and the bounding box).
MAX_MERGE_RECTS = 400
# The sampler coarsens its cover of the active tiles until it has at most this many rectangles
# before merging (0.3 ms for 48, against 100 ms for 250 scattered ones).
MERGE_RECTS = 48
RGB = 3


def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name}={value!r} must be a finite number")
    return float(value)


def _integer(name: str, value, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= value <= hi:
        raise ValueError(f"{name}={value!r} must be an integer between {lo} and {hi}")
    return int(value)


@dataclass(frozen=True)
class AdaptiveSettings:
    """When a tile stops getting subpasses: an error target or a time budget, not both."""

    target_error: Optional[float] = None  # estimated RMS error per tile, linear colour units
    time_budget: Optional[float] = None  # seconds for the whole frame
    tile_size: int = DEFAULT_TILE_SIZE
    min_subpasses: int = DEFAULT_MIN_SUBPASSES  # K0: every tile gets at least these
    patience: int = DEFAULT_PATIENCE  # rounds running a tile must be below the target to stop
    patience_near: int = DEFAULT_PATIENCE_NEAR  # the same, for a tile next to one still sampling
    patience_min: int = DEFAULT_PATIENCE_MIN  # the least patience this frame's wake-ups can justify
    merge: str = "auto"
    overhead_pixels: Optional[float] = None  # None: measured by the renderer (see ``overhead_pixels``)

    def __post_init__(self):
        if self.target_error is not None and self.time_budget is not None:
            raise ValueError(
                f"target_error={self.target_error!r} and time_budget={self.time_budget!r}: "
                "give an error target or a time budget, not both"
            )
        if self.target_error is None and self.time_budget is None:
            object.__setattr__(self, "target_error", DEFAULT_TARGET_ERROR)
        if self.target_error is not None:
            e = _number("target_error", self.target_error)
            if e < 0:
                raise ValueError(f"target_error={self.target_error!r} must be >= 0")
            object.__setattr__(self, "target_error", e)
        if self.time_budget is not None:
            t = _number("time_budget", self.time_budget)
            if t <= 0:
                raise ValueError(f"time_budget={self.time_budget!r} must be > 0 seconds")
            object.__setattr__(self, "time_budget", t)
        object.__setattr__(self, "tile_size", _integer("tile_size", self.tile_size, 1, MAX_TILE_SIZE))
        object.__setattr__(self, "min_subpasses",
                           _integer("min_subpasses", self.min_subpasses, 2, 1 << 16))
        object.__setattr__(self, "patience", _integer("patience", self.patience, 1, 1 << 16))
        object.__setattr__(self, "patience_near", _integer("patience_near", self.patience_near, 1, 1 << 16))
        # Capped at patience, so that a small patience asked for is not raised.
        object.__setattr__(self, "patience_min",
                           min(self.patience, _integer("patience_min", self.patience_min, 1, 1 << 16)))
        if self.merge not in MERGE_STRATEGIES:
            raise ValueError(f"merge={self.merge!r} is not a merge strategy; choose one of "
                             f"{sorted(MERGE_STRATEGIES)}")
        if self.overhead_pixels is not None:
            o = _number("overhead_pixels", self.overhead_pixels)
            if o < 0:
                raise ValueError(f"overhead_pixels={self.overhead_pixels!r} must be >= 0")
            object.__setattr__(self, "overhead_pixels", o)

    @property
    def mode(self) -> str:
        return "budget" if self.time_budget is not None else "target"

    def to_metadata(self) -> Dict[str, object]:
        return {"mode": self.mode, "target_error": self.target_error, "time_budget": self.time_budget,
                "tile_size": self.tile_size, "min_subpasses": self.min_subpasses, "patience": self.patience,
                "patience_near": self.patience_near, "patience_min": self.patience_min,
                "merge": self.merge,
                "overhead_pixels": self.overhead_pixels}


def overhead_pixels(seconds_per_pixel: float, overhead_seconds: float = RENDER_OVERHEAD_SECONDS) -> float:
    """A render's fixed cost in pixel-equivalents, rounded to a power of two so that timing
    jitter between two runs of the same scene does not change the plan (and the cache keys)."""
    if not (seconds_per_pixel > 0 and math.isfinite(seconds_per_pixel)):
        return DEFAULT_OVERHEAD_PIXELS
    px = overhead_seconds / seconds_per_pixel
    return float(2.0 ** round(math.log2(min(max(px, 1.0), 1 << 24))))


# -- rectangles ---------------------------------------------------------------------------------
def rect_area(r: Rect) -> int:
    return max(0, r[2] - r[0]) * max(0, r[3] - r[1])


def _runs(row: np.ndarray) -> List[Tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate(([0], row.view(np.int8), [0]))))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist()))


def mask_to_rects(mask: np.ndarray) -> List[Rect]:
    """Disjoint rectangles whose union is exactly ``mask`` (rows top-down), in a stable order.

    Rows are grouped into bands of identical rows; a run of one band that continues with the same
    x-extent in the next band extends the same rectangle, so a union of dilated tiles becomes a
    handful of rectangles rather than one per row.
    """
    mask = np.ascontiguousarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    h = mask.shape[0]
    if h == 0 or not mask.any():
        return []
    change = np.flatnonzero(np.any(mask[1:] != mask[:-1], axis=1)) + 1
    starts = [0] + change.tolist()
    ends = starts[1:] + [h]
    out: List[Rect] = []
    open_rects: Dict[Tuple[int, int], int] = {}
    for y0, y1 in zip(starts, ends):
        now: Dict[Tuple[int, int], int] = {}
        for run in _runs(mask[y0]):
            now[run] = open_rects.pop(run, y0)
        out += [(x0, top, x1, y0) for (x0, x1), top in open_rects.items()]
        open_rects = now
    out += [(x0, top, x1, h) for (x0, x1), top in open_rects.items()]
    return sorted(out, key=lambda r: (r[1], r[0]))


def _bbox(rects: Sequence[Rect]) -> Rect:
    return (min(r[0] for r in rects), min(r[1] for r in rects),
            max(r[2] for r in rects), max(r[3] for r in rects))


def _contains(outer: Rect, inner: Rect) -> bool:
    return outer[0] <= inner[0] and outer[1] <= inner[1] and inner[2] <= outer[2] and inner[3] <= outer[3]


def plan_cost(rects: Sequence[Rect], overhead_pixels: float) -> float:
    """Modelled cost of rendering ``rects``, in pixel-equivalents: overhead + area per render
    (pixels where renders overlap are rendered, and paid for, twice)."""
    return float(sum(overhead_pixels + rect_area(r) for r in rects))


def merge_rects(rects: Sequence[Rect], overhead_pixels: float) -> List[Rect]:
    """Greedily replace two renders by their bounding box while that is cheaper; a box also
    swallows any render it contains.  The union never shrinks, so the cover stays a cover."""
    rects = [tuple(int(v) for v in r) for r in rects]
    while len(rects) > 1:
        a = np.array(rects, dtype=np.int64)
        cost = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + overhead_pixels
        bw = np.maximum.outer(a[:, 2], a[:, 2]) - np.minimum.outer(a[:, 0], a[:, 0])
        bh = np.maximum.outer(a[:, 3], a[:, 3]) - np.minimum.outer(a[:, 1], a[:, 1])
        saving = cost[:, None] + cost[None, :] - (bw * bh + overhead_pixels)
        np.fill_diagonal(saving, -np.inf)
        i, j = np.unravel_index(int(np.argmax(saving)), saving.shape)
        if saving[i, j] <= 0:
            break
        box = _bbox([rects[i], rects[j]])
        rects = sorted([r for r in rects if not _contains(box, r)] + [box], key=lambda r: (r[1], r[0]))
    return rects


def plan_rects(needed: np.ndarray, cover: Sequence[Rect], strategy: str,
               overhead_pixels: float, full: Optional[Rect] = None, worth: float = None) -> List[Rect]:
    """Render rectangles whose union contains every ``needed`` pixel, by ``strategy``.

    ``regions`` is the exact disjoint cover of ``needed`` (nothing rendered twice or in vain,
    but a staircase of tiles becomes many renders); ``bbox`` one box; ``auto`` merges ``cover``
    (the dilated rectangles of active tiles, which may overlap) by the cost model and keeps the
    cheapest of the three - or ``full`` (the whole frame), unless that plan costs at most
    ``worth`` (default PARTIAL_WORTH) of it.
    """
    if strategy not in MERGE_STRATEGIES:
        raise ValueError(f"merge={strategy!r} is not a merge strategy; choose one of {sorted(MERGE_STRATEGIES)}")
    exact = mask_to_rects(needed)
    if not exact:
        return []
    if strategy == "regions":
        return exact
    box = [_bbox(exact)]
    if strategy == "bbox":
        return box
    merged = merge_rects(cover, overhead_pixels) if len(cover) <= MAX_MERGE_RECTS else list(cover)
    best = min((merged, exact, box), key=lambda p: (plan_cost(p, overhead_pixels), len(p)))
    worth = PARTIAL_WORTH if worth is None else worth
    if full is not None and plan_cost(best, overhead_pixels) > worth * plan_cost([full], overhead_pixels):
        return [full]  # a partial round also costs pieces, freezes and bookkeeping: not worth it
    return best


def split_pieces(plan: Sequence[Rect], shape: Tuple[int, int],
                 needed: Optional[np.ndarray] = None) -> List[List[Rect]]:
    """For each render of ``plan`` (in order) the disjoint rectangles of it that no earlier render
    covered: adding only those puts every sample into the accumulator exactly once.  With
    ``needed``, only needed pixels are added: a sample nobody active reads would only move
    retired pixels, which then have to be stored first (a full-frame result each time)."""
    covered = np.zeros(shape, dtype=bool) if needed is None else ~needed
    out = []
    for x0, y0, x1, y1 in plan:
        fresh = ~covered[y0:y1, x0:x1]
        out.append([(a + x0, b + y0, c + x0, d + y0) for a, b, c, d in mask_to_rects(fresh)])
        covered[y0:y1, x0:x1] = True
    return out


# -- tiles and per-pixel statistics -----------------------------------------------------------------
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


def _blocks_any(tiles: np.ndarray, block: int) -> np.ndarray:
    """The tile mask with every block x block group of tiles set where any of it is set."""
    h, w = tiles.shape
    bh, bw = -(-h // block), -(-w // block)
    padded = np.zeros((bh * block, bw * block), bool)
    padded[:h, :w] = tiles
    coarse = padded.reshape(bh, block, bw, block).any(axis=(1, 3))
    return np.repeat(np.repeat(coarse, block, axis=0), block, axis=1)[:h, :w]


def coarse_rects(tiles: np.ndarray, rects, limit: int = MERGE_RECTS) -> list:
    """``rects(tiles)``, or ``rects`` of blocks of 2x2, 4x4, ... tiles (any tile set) until there
    are at most ``limit``: a cover of every given tile that stays cheap to merge or to walk."""
    out = rects(tiles)
    block = 1
    while len(out) > limit and block < max(tiles.shape):
        block *= 2
        out = rects(_blocks_any(tiles, block))
    return out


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
    - which is what makes the test cheap on detailed frames (``AdaptiveSampler`` stops updating
    around such tiles).  NaN never equals itself, so a NaN sample counts as variation: wrong at
    worst in the safe direction (more samples), never in the other.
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


def smooth(a: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Separable convolution of an (h, w, ...) array with a centred odd 1-D kernel; at the edges
    the taps that fall outside are left out and the rest renormalised, as the reconstruction does
    at the frame edge.  Computed in the input's float type (float32 for the estimates: half the
    memory traffic, and the estimate needs no more).

    Shifted adds, not FFTs or running sums: a window of exact zeros stays exactly 0.
    """
    r = len(kernel) // 2
    src = np.asarray(a)
    if src.dtype not in (np.float32, np.float64):
        src = src.astype(np.float64)
    src = np.ascontiguousarray(src)  # every tap reads it: strided reads would cost each time
    for axis in (0, 1):
        n = src.shape[axis]
        out = src * src.dtype.type(kernel[r])
        tmp = np.empty_like(src)
        norm = np.full(n, kernel[r])
        for d in range(1, min(r, n - 1) + 1):
            lo = [slice(None)] * src.ndim
            hi = [slice(None)] * src.ndim
            lo[axis], hi[axis] = slice(d, None), slice(None, n - d)
            lo, hi = tuple(lo), tuple(hi)
            for dst, part, w in ((lo, hi, kernel[r - d]), (hi, lo, kernel[r + d])):
                t = tmp[dst]
                np.multiply(src[part], src.dtype.type(w), out=t)
                np.add(out[dst], t, out=out[dst])
            norm[d:] += kernel[r - d]
            norm[:n - d] += kernel[r + d]
        if not np.allclose(norm, 1.0, rtol=0, atol=0):
            shape = [1] * src.ndim
            shape[axis] = n
            inv = (1.0 / np.where(norm != 0, norm, 1.0)).astype(src.dtype).reshape(shape)
            np.multiply(out, inv, out=out)
        src = out
    return src


def pixel_kernel(filter_, reach: int) -> np.ndarray:
    """How much of a pixel's error reaches a neighbour d pixels away through the reconstruction
    filter: |f(d + 0.5 - o)| averaged over the sample offset o in [0, 1), for d = -reach..reach,
    summing to 1.  Averaged over offsets, not taken at o = 0.5, because a filter can be 0 at a
    whole-pixel distance it still reads (Mitchell at 2), and a flat tile beside an edge must see
    the edge's error there."""
    d = np.arange(-reach, reach + 1, dtype=np.float64)
    o = (np.arange(64) + 0.5) / 64
    k = np.abs(np.asarray(filter_.evaluate((d[:, None] + 0.5 - o[None, :]).ravel()), dtype=np.float64))
    k = k.reshape(len(d), len(o)).mean(axis=1)
    total = k.sum()
    return k / total if total > 0 else np.eye(1, len(d), reach).ravel()


def filter_reach(radius: float) -> int:
    """How many pixels away a filter of ``radius`` reads samples: |q - p| < radius + 0.5."""
    return max(0, math.ceil(radius + 0.5) - 1)


# -- the sampler: the per-round decisions ---------------------------------------------------------------
@dataclass
class RoundReport:
    subpass: int
    active_tiles: int  # tiles that got this subpass
    retired_tiles: int  # tiles that stop after it
    rects: int
    rendered_pixels: int
    needed_pixels: int  # pixels of the dilated active tiles (the rest of rendered_pixels is waste)
    seconds: float
    threshold: Optional[float]


class AdaptiveSampler:
    """Decides, round by round, which tiles get subpass k and the rectangles that render them.

    ``plan()`` gives the disjoint rectangles (frame pixels) of the current round, ``observe``
    takes each rendered rectangle, ``end_round`` makes the decisions and returns the tiles that
    retire.  ``counts`` is the number of subpasses each tile has received.  ``margin`` is how far
    around the active tiles samples are rendered (>= the filter's reach), ``support`` how far a
    pixel's error estimate looks at its neighbours (the filter's reach, see ``filter_reach``).
    """

    def __init__(self, height: int, width: int, subpasses: int, settings: AdaptiveSettings,
                 margin: int, region: Optional[Rect] = None, support: Optional[int] = None,
                 kernel: Optional[np.ndarray] = None):
        self.settings = settings
        self.subpasses = _integer("subpasses", subpasses, 1, 1 << 20)
        self.margin = _integer("margin", margin, 0, 1 << 12)
        # A pixel's reconstruction reads its neighbours within the filter support: a flat tile
        # next to an edge is not done while the edge's samples still move its border pixels, so
        # a pixel's error is the mean over its support.
        self.support = self.margin if support is None else _integer("support", support, 0, self.margin)
        if kernel is None:  # a tent over the support, when the caller does not give its filter's
            kernel = np.concatenate([np.arange(1, self.support + 2), np.arange(self.support, 0, -1)]).astype(float)
        kernel = np.asarray(kernel, dtype=np.float64)
        if kernel.ndim != 1 or len(kernel) != 2 * self.support + 1:
            raise ValueError(f"kernel of length {kernel.shape} must have 2 * support + 1 = "
                             f"{2 * self.support + 1} taps")
        self.kernel = kernel / kernel.sum()
        # The estimate (targets above 0) skips taps under 5 % of the centre: they move it by
        # about 1 % and cost two full-frame passes each (a target of 0 uses the exact test).
        keep = np.abs(self.kernel) >= 0.05 * abs(self.kernel[self.support])
        lo = int(np.argmax(keep))
        self._estimate_kernel = self.kernel[lo:len(self.kernel) - lo] / self.kernel[lo:len(self.kernel) - lo].sum()
        self.grid = TileGrid(height, width, settings.tile_size, region)
        self.counts = np.zeros(self.grid.shape, dtype=np.int64)
        self.active = np.ones(self.grid.shape, dtype=bool)
        rx0, ry0, rx1, ry1 = self.grid.region
        # A target of 0 asks only "has anything within the filter's reach varied?": exactly, and
        # for a fraction of the estimate's cost (see ``VariationMask``); other targets and
        # budgets need the estimate.
        self.exact = settings.mode == "target" and settings.target_error == 0.0
        stats_class = VariationMask if self.exact else PixelStats
        self.stats = stats_class(ry1 - ry0, rx1 - rx0, RGB, stored=4)
        # Exact test only: tiles within reach of a pixel that has varied (sticky, never stop).
        self.varied_tiles = np.zeros(self.grid.shape, dtype=bool)
        self._tracked = None  # (round, tiles whose pixels the exact test still updates)
        self.round = 0
        self.history: List[RoundReport] = []
        self._plan: Optional[List[Rect]] = None
        self._needed = None  # (round, version, mask): the dilated active tiles, once per round
        self._needed_of = object()  # replaced whenever tiles retire
        # Tiles the decisions let stop; they retire when the next plan is made (see ``plan``).
        self._quiet = np.zeros(self.grid.shape, dtype=bool)
        self._plan_memo = None  # (tiles and cost model, plan) of the last ``_plan_for``
        self._pieces: Dict[Rect, List[Rect]] = {}
        self._observed = 0
        self._round_seconds = 0.0
        self._elapsed = 0.0
        self.last_errors = np.full(self.grid.shape, np.inf)
        self.threshold: Optional[float] = settings.target_error
        self.partial_worth = PARTIAL_WORTH  # see plan_rects; the renderer may measure it
        self.defer_retirement = True  # see ``plan``; a replayed schedule retires when recorded
        self.plan_fraction = 1.0  # modelled cost of this round's plan over a full round's
        self._streak = np.zeros(self.grid.shape, dtype=np.int64)
        self._tested = np.zeros(self.grid.shape, dtype=np.int64)  # longest quiet run of each tile
        # The longest quiet run after which a tile of this frame woke up: away from detail, and
        # beside it (a tile next to one above the target when it woke: see ``patience_now``).
        self.woke_after = 0
        self.woke_near_after = 0
        self._beside_detail = np.zeros(self.grid.shape, dtype=bool)  # as of the last decision
        self._estimated = np.zeros(self.grid.shape, dtype=bool)  # estimated at least once
        # Pixel-equivalents of one render's fixed cost; the renderer may measure it (set once).
        self.overhead_pixels = (DEFAULT_OVERHEAD_PIXELS if settings.overhead_pixels is None
                                else settings.overhead_pixels)

    def __repr__(self):
        return (f"AdaptiveSampler(round={self.round}/{self.subpasses}, active={int(self.active.sum())}"
                f"/{self.active.size} tiles, {self.settings.mode})")

    @property
    def done(self) -> bool:
        return self.round >= self.subpasses or not self.active.any()

    def needed_mask(self, tiles: Optional[np.ndarray] = None) -> np.ndarray:
        """Frame pixels whose samples the active tiles (or ``tiles``) read in this round."""
        if tiles is not None:
            return self.grid.pixel_mask(tiles, self.margin)
        if self._needed is None or self._needed[0] != self.round or self._needed[1] is not self._needed_of:
            self._needed = (self.round, self._needed_of, self.grid.pixel_mask(self.active, self.margin))
        return self._needed[2]

    def _all_active(self, tiles: Optional[np.ndarray] = None) -> bool:
        """Every tile active and the tiles' dilation covers the whole frame: one full render."""
        if not (self.active if tiles is None else tiles).all():
            return False
        g, m = self.grid, self.margin
        rx0, ry0, rx1, ry1 = g.region
        return rx0 - m <= 0 and ry0 - m <= 0 and rx1 + m >= g.width and ry1 + m >= g.height

    def cover(self, tiles: Optional[np.ndarray] = None) -> List[Rect]:
        """The active tiles (or ``tiles``) as few tile rectangles, each dilated by the margin
        (they may overlap)."""
        g, m = self.grid, self.margin
        rx0, ry0 = g.region[:2]
        out = []
        for tx0, ty0, tx1, ty1 in mask_to_rects(self.active if tiles is None else tiles):
            x0, y0, x1, y1 = g.pixel_window(ty0, tx0, ty1, tx1)
            out.append((max(0, rx0 + x0 - m), max(0, ry0 + y0 - m),
                        min(g.width, rx0 + x1 + m), min(g.height, ry0 + y1 + m)))
        return out

    def _plan_for(self, tiles: np.ndarray) -> List[Rect]:
        """The render rectangles for the given active tiles, by the settings' strategy; the
        same tiles under the same cost model give the same plan, computed once (deferred
        retirement asks for the same plan round after round while it stays the whole frame)."""
        key = (tiles.tobytes(), self.overhead_pixels, self.partial_worth)
        if self._plan_memo is not None and self._plan_memo[0] == key:
            return list(self._plan_memo[1])
        plan = self._plan_for_uncached(tiles)
        self._plan_memo = (key, list(plan))
        return plan

    def _plan_for_uncached(self, tiles: np.ndarray) -> List[Rect]:
        full = (0, 0, self.grid.width, self.grid.height)
        if self._all_active(tiles):
            return [full]
        auto = self.settings.merge == "auto"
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
        return plan_rects(needed, cover, self.settings.merge, o, full if auto else None, self.partial_worth)

    def plan(self) -> List[Rect]:
        """This round's render rectangles (frame pixels); their union holds every needed pixel.

        Tiles that the decisions let stop (``quiet``) retire here, when the round's plan is
        made - unless the plan for the others is the whole frame anyway.  Then they stay active
        and get this subpass too: it costs no more Cycles time, adds no bookkeeping (no pieces, no
        stored values), and every pixel still sees a prefix of the pattern.  A render in which
        every round is full is therefore the uniform render, sample for sample.
        """
        if self.done:
            return []
        if self._plan is None:
            full = [(0, 0, self.grid.width, self.grid.height)]
            quiet = self._quiet & self.active
            if quiet.any() and self.defer_retirement:
                plan = self._plan_for(self.active & ~quiet)
                if plan != full:
                    self._retire(quiet)
            else:
                plan = self._plan_for(self.active)
            self._set_plan(plan)
            self.plan_fraction = (plan_cost(self._plan, self.overhead_pixels)
                                  / plan_cost(full, self.overhead_pixels))
        return list(self._plan)

    def _retire(self, tiles: np.ndarray) -> None:
        tiles = tiles & self.active
        self.active &= ~tiles
        self._quiet &= self.active
        self._needed_of = object()  # the active set changed: the needed pixels did too
        if self.history:
            self.history[-1].retired_tiles += int(tiles.sum())

    def _set_plan(self, plan: List[Rect]) -> None:
        self._plan = [tuple(int(v) for v in r) for r in plan]
        shape = (self.grid.height, self.grid.width)
        if len(self._plan) == 1 and self._plan[0] == (0, 0, self.grid.width, self.grid.height):
            # Adding the whole frame (not only what active tiles read) costs one store of newly
            # retired tiles per round; adding only the needed pixels measured slower (text.blend:
            # 311 small adds instead of 18).
            self._pieces = {self._plan[0]: [self._plan[0]]}
        else:
            self._pieces = dict(zip(self._plan, split_pieces(self._plan, shape)))

    def pieces(self, rect: Rect) -> List[Rect]:
        """The parts of render ``rect`` to add: disjoint from every earlier render of the round."""
        rect = tuple(int(v) for v in rect)
        if self._plan is None or rect not in self._pieces:
            raise ValueError(f"rect {rect!r} is not in this round's plan {self._plan!r}")
        return list(self._pieces[rect])

    def observe(self, rect: Rect, image: np.ndarray, seconds: float = 0.0) -> None:
        """Take one rendered rectangle of the current round (image rows = rect rows)."""
        x0, y0 = rect[:2]
        rx0, ry0, rx1, ry1 = self.grid.region
        tracked = self.tracked_tiles()
        for px0, py0, px1, py1 in self.pieces(rect):
            ix0, iy0, ix1, iy1 = max(px0, rx0), max(py0, ry0), min(px1, rx1), min(py1, ry1)
            if ix0 >= ix1 or iy0 >= iy1:
                continue
            window = (ix0 - rx0, iy0 - ry0, ix1 - rx0, iy1 - ry0)
            act = np.ones((iy1 - iy0, ix1 - ix0), bool) if tracked.all() else self.grid.expand(tracked, window)
            if act.any():
                values = image[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0]
                self.stats.update(iy0 - ry0, ix0 - rx0, values, act, self.round + 1)
        self._observed += 1
        self._round_seconds += float(seconds)

    def tracked_tiles(self) -> np.ndarray:
        """Tiles whose pixels this round's values update: the active ones - and for the exact
        test, the tiles within the support of an active tile that has not varied yet, retired
        ones included (their border pixels are in its reach), but not the active tiles that
        have varied and nothing still undecided reads."""
        if not self.exact:
            return self.active
        if self._tracked is None or self._tracked[0] != self.round:
            open_tiles = self.active & ~self.varied_tiles
            self._tracked = (self.round, dilate(open_tiles, -(-self.support // self.grid.size)))
        return self._tracked[1]

    def _candidates(self) -> np.ndarray:
        """Active tiles whose estimate can change a decision this round.

        With an error target, a tile last estimated above 4x the target cannot get below it by
        the next round (an estimate falls about as 1/sqrt(n), at best as 1/n), so it is only
        re-estimated every 4th round; a budget compares all tiles, so it estimates them all.
        """
        s = self.settings
        if s.mode != "target" or self.round % 4 == 0:
            return self.active.copy()
        return self.active & (~self._estimated | ~(self.last_errors > 4.0 * s.target_error))

    def tile_errors(self) -> np.ndarray:
        """Estimated RMS error of each active tile's current estimate; retired tiles keep the
        estimate they retired with (inf where it cannot be told yet)."""
        errors = self.last_errors.copy()
        want = self._candidates()
        if self.exact:
            errors[self.varied_tiles] = np.inf
            want &= ~self.varied_tiles  # varied for good: nothing to test
        if not want.any() or self.counts[self.active].min() < 2:
            return errors  # one value per pixel tells nothing about the error yet
        if self.exact:
            box = self.grid.tile_window(want)
            self._exact_errors(errors, want, box)
        else:
            # Rectangles of candidate tiles, not their bounding box: late in a frame the tiles
            # still sampling are a band and a block far apart (flat_and_detail at 1280x960: the
            # box was most of the frame, the estimate 0.85 s of a 3.9 s render).  Coarsened like
            # the planner's cover, so there are few; each is grown by the support on its own.
            for tx0, ty0, tx1, ty1 in coarse_rects(want, mask_to_rects):
                self._estimate_errors(errors, want, (ty0, tx0, ty1, tx1))
        self._estimated |= want
        return errors

    def _windows(self, box):
        """Pixel bounds of a block of tiles, and the same grown by the support (clipped), so
        that every pixel of the block sees all the neighbours its estimate reads."""
        g, sup = self.grid, self.support
        rx0, ry0, rx1, ry1 = g.region
        x0, y0, x1, y1 = g.pixel_window(*box)
        wx0, wy0 = max(0, x0 - sup), max(0, y0 - sup)
        wx1, wy1 = min(rx1 - rx0, x1 + sup), min(ry1 - ry0, y1 + sup)
        return (x0, y0, x1, y1), (wx0, wy0, wx1, wy1)

    def _exact_errors(self, errors: np.ndarray, want: np.ndarray, box) -> None:
        """Target 0: 0 where nothing within the filter's reach has varied, else inf."""
        (x0, y0, x1, y1), (wx0, wy0, wx1, wy1) = self._windows(box)
        ty0, tx0, ty1, tx1 = box
        sel = want[ty0:ty1, tx0:tx1]
        varied = dilate(self.stats.varied[wy0:wy1, wx0:wx1], self.support)[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0]
        hit = self.grid.reduce_any(varied) & sel
        block = errors[ty0:ty1, tx0:tx1]
        block[sel] = np.where(hit, np.inf, 0.0)[sel]
        self.varied_tiles[ty0:ty1, tx0:tx1] |= hit

    def _estimate_errors(self, errors: np.ndarray, want: np.ndarray, box) -> None:
        """The halves' estimate of the ``want`` tiles inside ``box`` (ty0, tx0, ty1, tx1)."""
        g = self.grid
        (x0, y0, x1, y1), (wx0, wy0, wx1, wy1) = self._windows(box)
        ty0, tx0, ty1, tx1 = box
        sel = want[ty0:ty1, tx0:tx1]
        diff = self.stats.difference((wx0, wy0, wx1, wy1))
        # Filter the halves' difference the way the reconstruction filters the samples, then
        # square: pixel-to-pixel errors (noise, fine aliasing) average out as they do in the
        # image, errors shared by neighbours do not, and a flat pixel next to an edge inherits
        # the part of the edge's error its filter reads.  Var(mean of n) = Var(A - B) na nb / n^2,
        # 1/4 for even n and just below for odd n; 1/4 is used (slightly cautious).
        d = smooth(diff, self._estimate_kernel)
        d *= d
        c = d.shape[-1]
        per_pixel = d[..., 0] if c == 1 else np.add(d[..., 0], d[..., 1])
        for i in range(2, c):
            per_pixel += d[..., i]
        per_pixel = per_pixel[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0].astype(np.float64) * (0.25 / c)
        with np.errstate(invalid="ignore"):
            mse = g.reduce_sum(per_pixel) / g.pixels[ty0:ty1, tx0:tx1]
        block = errors[ty0:ty1, tx0:tx1]
        block[sel] = np.sqrt(mse)[sel]

    def end_round(self, elapsed: float = 0.0) -> np.ndarray:
        """Close the current round; return the (tiles) mask of tiles that stop after it.

        ``elapsed`` is the wall time since the frame started (budget mode plans with it).
        """
        if self._plan is None or self._observed != len(self._plan):
            raise ValueError(f"round {self.round}: {self._observed} of "
                             f"{0 if self._plan is None else len(self._plan)} rectangles observed")
        round_wall = max(0.0, float(elapsed) - self._elapsed)
        self._elapsed = float(elapsed)
        plan = self._plan
        full_plan = plan == [(0, 0, self.grid.width, self.grid.height)]
        needed = self.grid.width * self.grid.height if full_plan else int(self.needed_mask().sum())
        active_px = float(self.grid.pixels[self.active].sum())
        self.counts[self.active] += 1
        errors = self.tile_errors()
        self.last_errors = errors
        quiet = self._decide(errors, self._elapsed, round_wall / active_px if active_px else 0.0) & self.active
        if self.round + 1 >= self.subpasses:
            quiet = self.active.copy()  # nothing goes past the last subpass
        # Retire now when nothing would be left to render, or when retirement is not deferred;
        # else the quiet tiles retire when the next plan is made (``plan``).
        now = not (self.active & ~quiet).any() or not self.defer_retirement
        retire = quiet if now else np.zeros_like(quiet)
        self.history.append(RoundReport(
            self.round, int(self.active.sum()), int(retire.sum()), len(plan),
            int(sum(rect_area(r) for r in plan)), needed, round_wall, self.threshold))
        self.active &= ~retire
        self._quiet = quiet & self.active
        if retire.any():
            self._needed_of = object()
        self.round += 1
        self._plan, self._observed, self._round_seconds = None, 0, 0.0
        return retire

    def patience_now(self) -> int:
        """Quiet rounds a tile away from detail needs before it stops, from this frame's wake-ups.

        ``patience`` guards against a tile that looks done but holds a feature no sample has hit
        yet; when that happens the tile wakes up (its estimate rises above the target again)
        in a later round, which the full rounds before any tile stops let every tile show.  So
        the frame measures its own risk: if some tile woke after w quiet rounds, w + 1 quiet
        rounds prove nothing and a tile needs w + 2; if none of at least WAKE_EVIDENCE tiles
        that were tested that long ever woke (rule of three: the rate of hidden features is
        then below 3 / WAKE_EVIDENCE with 95 % confidence), ``patience_min`` rounds do.  Never
        more than ``patience``, never fewer than ``patience_min``; with fewer tiles than
        WAKE_EVIDENCE (small frames) it is simply ``patience``.

        Only wake-ups away from detail count here.  The two are different risks: a tile beside
        detail wakes when the detail itself reaches in (a 3-degree edge grazes its border pixels
        at offsets few subpasses hit: flat_and_detail at 1280x960 woke 1 to 5 such tiles, after
        1 to 4 quiet rounds depending on the seed, and no other tile), while a tile inside a
        flat area wakes only for a feature with nothing visible around it.  Wake-ups beside
        detail set ``patience_near_now`` instead; pooled, they held the whole flat backdrop
        for 5 subpasses instead of 3.
        """
        s = self.settings
        p = min(s.patience, max(s.patience_min, self.woke_after + 2))
        away = np.count_nonzero((self._tested >= p - 1) & ~self._beside_detail)
        if p < s.patience and int(away) < WAKE_EVIDENCE:
            return s.patience
        return p

    def patience_near_now(self, p: int) -> int:
        """Quiet rounds a tile beside detail needs, given ``p`` = ``patience_now()``.

        Detail clusters: a quiet tile beside one that keeps sampling is likelier to hold a
        feature every sample so far has missed (tiny type beside text) than one inside a large
        flat area, so it keeps the patience_near / patience times longer run (12 / 4: 3x) - and
        at least 2 more rounds than any tile beside detail in this frame was quiet before it
        woke.  There are too few such tiles for their own absence of wake-ups to prove much,
        so the ratio stays.
        """
        s = self.settings
        longest = max(s.patience, s.patience_near)
        prior = max(p, s.patience_near) if p >= s.patience else max(p, math.ceil(longest * p / s.patience))
        return min(longest, max(prior, self.woke_near_after + 2))

    def _decide(self, errors: np.ndarray, elapsed: float, seconds_per_pixel: float) -> np.ndarray:
        s = self.settings
        n = self.counts
        if s.mode == "target":
            below = errors <= s.target_error
            # Wake-ups: active tiles that were below the target and are not now.  They are what
            # patience guards against, and this frame's own count of them sets it (see below).
            woke = self.active & (self._streak > 0) & ~below
            for where, name in ((woke & ~self._beside_detail, "woke_after"),
                                (woke & self._beside_detail, "woke_near_after")):
                if where.any():
                    setattr(self, name, max(getattr(self, name), int(self._streak[where].max())))
            self._beside_detail = dilate(~below, 1) & below
            # A tile must be below the target in `patience` rounds running: a lucky round (both
            # halves missing the same rare bright path or the same alias) does not stop it.
            self._streak = np.where(below, self._streak + 1, 0)
            self._tested = np.maximum(self._tested, np.where(self.active, self._streak, 0))
            p = self.patience_now()
            # Beside a tile that keeps sampling, a quiet tile waits longer (``patience_near_now``).
            busy = self.active & (self._streak < p)
            near = dilate(busy, 1) & ~busy
            need = np.where(near, self.patience_near_now(p), p)
            return (n >= s.min_subpasses) & (self._streak >= need)
        left = s.time_budget - elapsed
        if left <= 0:
            self.threshold = math.inf
            return np.ones_like(self.active)
        if n[self.active].min(initial=s.min_subpasses) < s.min_subpasses:
            # Still in the first K0 rounds: all or nothing, as long as a full round still fits.
            round_cost = seconds_per_pixel * float(self.grid.pixels[self.active].sum())
            self.threshold = math.inf if round_cost > left else None
            return np.full_like(self.active, round_cost > left)
        act = self.active
        self.threshold = budget_threshold(errors[act], n[act], self.grid.pixels[act], self.subpasses,
                                          seconds_per_pixel, left)
        return (n >= s.min_subpasses) & ~(errors > self.threshold)


class ReplaySampler(AdaptiveSampler):
    """Repeats a recorded schedule: the same rectangles per round, tiles retiring at the recorded
    counts.  Re-filtering an adaptive render this way adds exactly the same samples in the same
    order, so it gives the same image as the render did (for any filter that reaches no further
    than the recorded margin)."""

    def __init__(self, height: int, width: int, subpasses: int, settings: AdaptiveSettings,
                 margin: int, region: Optional[Rect], rounds: Sequence[Sequence[Rect]],
                 final_counts, support: Optional[int] = None, kernel=None):
        super().__init__(height, width, subpasses, settings, margin, region, support, kernel)
        self.defer_retirement = False  # the recorded counts say when each tile stopped
        self.rounds = [[tuple(int(v) for v in r) for r in plan] for plan in rounds]
        self.final_counts = np.asarray(final_counts, dtype=np.int64)
        if self.final_counts.shape != self.grid.shape:
            raise ValueError(f"schedule has {self.final_counts.shape} tiles, the frame {self.grid.shape}")
        if len(self.rounds) > self.subpasses or self.final_counts.max(initial=0) > len(self.rounds) \
                or self.final_counts.min(initial=1) < 1:
            raise ValueError(f"schedule of {len(self.rounds)} rounds does not fit counts "
                             f"{self.final_counts.min(initial=0)}..{self.final_counts.max(initial=0)} "
                             f"and K={self.subpasses}")

    @property
    def done(self) -> bool:
        return self.round >= len(self.rounds) or not self.active.any()

    def plan(self) -> List[Rect]:
        if self.done:
            return []
        if self._plan is None:
            plan = self.rounds[self.round]
            covered = np.zeros((self.grid.height, self.grid.width), dtype=bool)
            for x0, y0, x1, y1 in plan:
                covered[y0:y1, x0:x1] = True
            if (self.needed_mask() & ~covered).any():
                raise ValueError(f"schedule round {self.round} does not cover its active tiles")
            self._set_plan(plan)
        return list(self._plan)

    def _decide(self, errors, elapsed, seconds_per_pixel):
        return self.counts >= self.final_counts


def rounds_needed(errors: np.ndarray, counts: np.ndarray, threshold: float, k_max: int) -> np.ndarray:
    """More subpasses each tile needs to reach ``threshold`` if its error falls as 1/sqrt(n)."""
    counts = np.asarray(counts, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        want = np.ceil(counts * (np.asarray(errors) / threshold) ** 2)
    want = np.where(np.asarray(errors) <= threshold, counts, want)  # also 0/0 and inf/inf
    want = np.where(np.isnan(want), k_max, want)
    return np.clip(want, counts, k_max) - counts


def budget_threshold(errors: np.ndarray, counts: np.ndarray, pixels: np.ndarray, k_max: int,
                     seconds_per_pixel: float, seconds_left: float) -> float:
    """Smallest error threshold whose predicted remaining cost fits in ``seconds_left``."""
    errors = np.asarray(errors, dtype=np.float64)
    pixels = np.asarray(pixels, dtype=np.float64)
    finite = errors[np.isfinite(errors) & (errors > 0)]

    def cost(t):
        return float((rounds_needed(errors, counts, t, k_max) * pixels).sum()) * seconds_per_pixel

    if finite.size == 0 or cost(0.0) <= seconds_left:
        return 0.0
    lo, hi = math.log(finite.min()) - 8.0, math.log(finite.max()) + 1e-9
    if cost(math.exp(hi)) > seconds_left:
        return math.exp(hi)
    for _ in range(60):  # bisection on log(threshold); cost only falls as the threshold rises
        mid = 0.5 * (lo + hi)
        if cost(math.exp(mid)) <= seconds_left:
            hi = mid
        else:
            lo = mid
    return math.exp(hi)


# -- accumulation with frozen tiles ---------------------------------------------------------------------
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
