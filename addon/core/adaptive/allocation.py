"""How a budget is shared between tiles: the allocation that minimises the frame's MSE.

A tile t of p_t pixels whose error after n subpasses is a_t / n (``a_t``: its error at one
subpass, estimated from the halves as ``error^2 * n``) adds p_t a_t / n_t to the frame's summed
squared error.  For a budget of sum p_t n_t pixel-subpasses the least error is Neyman's
allocation, n_t in proportion to sqrt(a_t) (Lagrange: d/dn (a / n) = -a / n^2 equal for all
tiles), clipped to what each tile already has and to the most a pixel may get.

Rounds are not free: round k renders subpass k over every tile still sampling, and each render
costs Cycles a fixed start (13 ms on the interior, docs/adaptive.md) whatever its size.  So the
cap m on every tile's count is chosen too: raising it from m to m + 1 costs one more round's
fixed cost, taken from the tiles' budget, and pays only where a few tiles need many more
subpasses than the rest.  ``allocate`` tries caps on a geometric grid and keeps the one with the
least predicted error.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np


def neyman(a: np.ndarray, pixels: np.ndarray, have: np.ndarray, cap: float, budget: float) -> Optional[np.ndarray]:
    """n_t = clip(lambda sqrt(a_t), have_t, cap) with sum pixels n = budget; None when even
    ``have`` costs more than ``budget``; every tile at ``cap`` when that costs less."""
    have = np.minimum(have.astype(np.float64), cap)
    floor = float((pixels * have).sum())
    if floor > budget * (1 + 1e-12):
        return None
    if float(pixels.sum()) * cap <= budget:
        return np.full(a.shape, float(cap))
    root = np.sqrt(np.maximum(a, 0.0))
    most = np.where(root > 0, cap, have)  # what lambda -> infinity gives
    if float((pixels * most).sum()) <= budget:
        return most
    lo, hi = 0.0, 1.0
    while float((pixels * np.clip(hi * root, have, cap)).sum()) < budget:
        hi *= 4.0
    for _ in range(48):  # the spend rises with lambda: bisection
        mid = 0.5 * (lo + hi)
        if float((pixels * np.clip(mid * root, have, cap)).sum()) <= budget:
            lo = mid
        else:
            hi = mid
    return np.clip(lo * root, have, cap)


def uniform_share(budget: float, pixels: np.ndarray, have: np.ndarray, k_max: int) -> np.ndarray:
    """Every tile's count under the uniform share of ``budget`` (``budget / sum pixels``), no
    less than it ``have`` and no more than ``k_max``."""
    return np.clip(np.full(np.shape(have), budget / float(np.sum(pixels))), have, k_max)


def allocate(a: np.ndarray, pixels: np.ndarray, have: np.ndarray, budget: float, k_max: int,
             round_now: int, round_cost: float) -> Tuple[np.ndarray, int]:
    """(subpasses per tile, the cap chosen) for ``budget`` pixel-subpasses in all, ``have``
    already spent per tile; ``round_cost`` is one more round's fixed cost in pixel-subpasses
    and ``round_now`` the round about to be planned.  Tiles with a non-finite ``a`` get the
    uniform share of the budget (``budget / sum pixels``)."""
    a = np.asarray(a, dtype=np.float64)
    pixels = np.asarray(pixels, dtype=np.float64)
    have = np.asarray(have, dtype=np.float64)
    unknown = ~np.isfinite(a)
    fixed_n = uniform_share(budget, pixels, have, k_max)
    lo_cap = max(int(have.max(initial=0)), round_now, 1)
    caps = sorted({min(k_max, max(lo_cap, int(round(lo_cap * 2 ** (i / 4))))) for i in range(0, 64)} | {k_max})
    best, best_err = None, math.inf
    for cap in caps:
        rest = budget - round_cost * max(0, cap - round_now)
        if unknown.any():
            n_fixed = np.minimum(fixed_n[unknown], cap)
            rest -= float((pixels[unknown] * n_fixed).sum())
        known = ~unknown
        n_known = neyman(a[known], pixels[known], have[known], cap, rest)
        if n_known is None:
            continue
        n = np.empty(a.shape)
        n[known] = n_known
        if unknown.any():
            n[unknown] = n_fixed
        err = float((pixels[known] * np.maximum(a[known], 0.0) / np.maximum(n_known, 1e-12)).sum())
        if err < best_err * (1 - 1e-9):
            best, best_err = (n, cap), err
    if best is None:  # the budget is spent: nobody gets more
        return have.copy(), int(have.max(initial=0))
    return best
