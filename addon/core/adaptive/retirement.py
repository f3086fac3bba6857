"""Retirement policy: which active tiles may stop after a round.

Under an error target (``TargetRetirement``): every pixel of a frame shares the subpass offsets,
so a tile's error is coherent and its estimate is one draw rather than an average over its
pixels; a tile therefore stops only after ``patience`` rounds in a row below the target, and
never before ``min_subpasses``.  How many rounds that takes is measured on the frame itself: a
tile that looked done and later wakes up is the failure patience guards against, and a frame of
hundreds of tiles in which none ever woke up needs only ``patience_min`` quiet rounds
(``TargetRetirement.patience_now``).

Under a time budget (``BudgetRetirement``): the threshold is re-chosen every round.  Assume each
tile's error falls as 1/sqrt(n), estimate the cost of one more round per active pixel from the
round just rendered, and pick the smallest threshold whose predicted remaining cost fits what is
left of the budget.  Tiles already below it retire now.

Both answer ``decide(errors, counts, active, elapsed, seconds_per_pixel)`` with the tiles that
may stop, and keep the round's ``threshold`` for the report.  When a tile allowed to stop
actually stops is the sampler's choice (deferred retirement, see ``sampler``).
"""
from __future__ import annotations

import math

import numpy as np

from .settings import WAKE_EVIDENCE, AdaptiveSettings
from .tiles import dilate


class TargetRetirement:
    """Patience under an error target or a noise threshold (``settings.stop_value``), measured
    from this frame's own wake-ups."""

    def __init__(self, settings: AdaptiveSettings, shape):
        self.settings = settings
        self.threshold = settings.stop_value
        self._streak = np.zeros(shape, dtype=np.int64)  # quiet rounds running, per tile
        self._tested = np.zeros(shape, dtype=np.int64)  # longest quiet run of each tile
        # The longest quiet run after which a tile of this frame woke up: away from detail, and
        # beside it (a tile next to one above the target when it woke: see ``patience_now``).
        self.woke_after = 0
        self.woke_near_after = 0
        self._beside_detail = np.zeros(shape, dtype=bool)  # as of the last decision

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

    def decide(self, errors: np.ndarray, counts: np.ndarray, active: np.ndarray,
               elapsed: float, seconds_per_pixel: float) -> np.ndarray:
        """Tiles below the target for as many rounds running as they need (``elapsed`` and
        ``seconds_per_pixel`` are the budget's, unused here)."""
        s = self.settings
        n = counts
        below = errors <= s.stop_value
        # Wake-ups: active tiles that were below the target and are not now.  They are what
        # patience guards against, and this frame's own count of them sets it (see below).
        woke = active & (self._streak > 0) & ~below
        for where, name in ((woke & ~self._beside_detail, "woke_after"),
                            (woke & self._beside_detail, "woke_near_after")):
            if where.any():
                setattr(self, name, max(getattr(self, name), int(self._streak[where].max())))
        self._beside_detail = dilate(~below, 1) & below
        # A tile must be below the target in `patience` rounds running: a lucky round (both
        # halves missing the same rare bright path or the same alias) does not stop it.
        self._streak = np.where(below, self._streak + 1, 0)
        self._tested = np.maximum(self._tested, np.where(active, self._streak, 0))
        p = self.patience_now()
        # Beside a tile that keeps sampling, a quiet tile waits longer (``patience_near_now``).
        busy = active & (self._streak < p)
        near = dilate(busy, 1) & ~busy
        need = np.where(near, self.patience_near_now(p), p)
        return (n >= s.min_subpasses) & (self._streak >= need)


class BudgetRetirement:
    """The threshold a time budget affords, re-chosen every round."""

    def __init__(self, settings: AdaptiveSettings, pixels: np.ndarray, subpasses: int):
        self.settings = settings
        self.pixels = pixels  # per tile
        self.subpasses = subpasses
        self.threshold = settings.target_error  # None until the first decision

    def decide(self, errors: np.ndarray, counts: np.ndarray, active: np.ndarray,
               elapsed: float, seconds_per_pixel: float) -> np.ndarray:
        """Tiles at or below this round's threshold; every tile once the budget is spent.
        ``elapsed`` is the wall time since the frame started, ``seconds_per_pixel`` the cost
        of one active pixel in the round just rendered."""
        s = self.settings
        n = counts
        left = s.time_budget - elapsed
        if left <= 0:
            self.threshold = math.inf
            return np.ones_like(active)
        if n[active].min(initial=s.min_subpasses) < s.min_subpasses:
            # Still in the first K0 rounds: all or nothing, as long as a full round still fits.
            round_cost = seconds_per_pixel * float(self.pixels[active].sum())
            self.threshold = math.inf if round_cost > left else None
            return np.full_like(active, round_cost > left)
        act = active
        self.threshold = budget_threshold(errors[act], n[act], self.pixels[act], self.subpasses,
                                          seconds_per_pixel, left)
        return (n >= s.min_subpasses) & ~(errors > self.threshold)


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

