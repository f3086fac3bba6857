"""Rectangles: exact covers of pixel masks, the render cost model, and the merge strategies.

A round renders the pixels its active tiles read as a few Blender render borders.  Every
rectangle here is ``Rect`` (x0, y0, x1, y1), half-open frame pixels, rows top-down.  The cost
model counts a render as its fixed overhead plus its pixels (``plan_cost``); ``plan_rects``
turns the needed pixels into renders by the settings' merge strategy, and ``split_pieces`` says
which part of each render to add so that no sample is added twice.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .settings import MERGE_STRATEGIES

Rect = Tuple[int, int, int, int]  # (x0, y0, x1, y1), half-open pixels, rows top-down

# A partial round is rendered only if the model says it costs at most this share of a full one:
# its pieces, freezes and bookkeeping cost time the pixel model does not see, and the model's
# pixels are not equal - the tiles still sampling are the detailed ones, dearer per pixel than the
# flat ones left out (text.blend: a partial round of 78 % of the pixels took 100 % of a full
# round's Cycles time, modelled at 0.83 of one; checker_horizon: 77 % took 85 %).  This is the
# start; the renderer replaces it with what it measures (``Planner.partial_worth``).
PARTIAL_WORTH = 0.75
# Greedy merging costs O(n^2) per merge; beyond this many tile rectangles the planner keeps them
# as they are (and still compares with the exact cover and the bounding box).
MAX_MERGE_RECTS = 400
# The planner coarsens its cover of the active tiles until it has at most this many rectangles
# before merging (0.3 ms for 48, against 100 ms for 250 scattered ones).
MERGE_RECTS = 48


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
