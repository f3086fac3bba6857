"""Retirement policy: which active tiles may stop after a round.

Under an error target (``TargetRetirement``): every pixel of a frame shares the subpass offsets,
so a tile's error is coherent and its estimate is one draw rather than an average over its
pixels; a tile therefore stops only after ``patience`` rounds in a row below the target, and
never before ``min_subpasses``.  How many rounds that takes is measured on the frame itself: a
tile that looked done and later wakes up is the failure patience guards against, and a frame of
hundreds of tiles in which none ever woke up needs only ``patience_min`` quiet rounds
(``TargetRetirement.patience_now``).

Under a budget (``BudgetRetirement``), in mean subpasses or seconds: the allocation that
minimises the frame's MSE (``allocation``), re-made every round from the tiles' estimates.  A
threshold spends n in proportion to a tile's variance, where the MSE wants its square root.

Both answer ``decide(errors, counts, active, elapsed, seconds_per_pixel)`` with the tiles that
may stop, keep the round's ``threshold`` for the report, and say with ``estimate_due(round)``
whether the sampler must estimate the tiles' errors for that round.  When a tile allowed to stop
actually stops is the sampler's choice (deferred retirement, see ``sampler``).
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .allocation import allocate, uniform_share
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

    def estimate_due(self, round_: int) -> bool:
        """The tiles' errors are needed after every round."""
        return True

    def decide(self, errors: np.ndarray, counts: np.ndarray, active: np.ndarray,
               elapsed: float, seconds_per_pixel: float, **_budget) -> np.ndarray:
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


# The least predicted gain over the uniform share for which a budget allocates (see ``decide``).
ALLOCATION_MIN_GAIN = 1.05
# Settled on the uniform share, a budget re-estimates every this many rounds.  Profiled on
# room_corner at 320x240 (B = 16): an estimate takes about 6 ms (0.044 s for 7), so the skipped
# ones save about 0.05 s of an 8 s render.
UNIFORM_RECHECK_ROUNDS = 4


class BudgetRetirement:
    """A budget - mean subpasses a pixel, or seconds - shared as the MSE wants (``allocation``).

    After the pilot (``min_subpasses`` uniform rounds) each round re-estimates every active
    tile's error at one subpass, a_t = error_t^2 n_t, and re-allocates what is left; a tile stops
    once it has its share.  The budget is counted in rendered pixel-subpasses (margins and
    merged rectangles included), or in seconds: then what is left is turned into
    pixel-subpasses at the last round's cost a pixel.  ``unestimated`` counts the tiles whose
    estimate was not finite; they get the uniform share.
    """

    def __init__(self, settings: AdaptiveSettings, pixels: np.ndarray, subpasses: int):
        self.settings = settings
        self.pixels = np.asarray(pixels, dtype=np.float64)  # per tile
        self.subpasses = subpasses
        self.threshold = None  # no threshold: RoundReport's is None
        self.targets: Optional[np.ndarray] = None  # per tile, the subpasses allotted
        self.cap: Optional[int] = None  # the most any tile is allotted
        self.unestimated = 0
        self.pilot_over_budget = False  # a time budget the pilot alone spent
        self.predicted_gain = 1.0  # the last allocation's predicted MSE gain over the uniform share
        self._uniform_since: Optional[int] = None  # the round the uniform share was settled on

    def estimate_due(self, round_: int) -> bool:
        """Whether the tiles' errors are needed after round ``round_`` (the sampler skips them)."""
        since = self._uniform_since
        return since is None or (round_ - since) % UNIFORM_RECHECK_ROUNDS == 0

    def total(self, rendered: float, elapsed: float, seconds_per_pixel: float) -> float:
        """The pixel-subpasses this frame may render in all."""
        s = self.settings
        if s.budget is not None:
            return s.budget * float(self.pixels.sum())
        if seconds_per_pixel <= 0:
            return rendered
        return rendered + max(0.0, s.time_budget - elapsed) / seconds_per_pixel

    def decide(self, errors: np.ndarray, counts: np.ndarray, active: np.ndarray,
               elapsed: float, seconds_per_pixel: float, rendered: float = 0.0,
               round_cost: float = 0.0) -> np.ndarray:
        """The tiles that have their share after this round.  ``rendered``: pixel-subpasses
        rendered so far; ``round_cost``: one round's fixed cost in pixel-subpasses."""
        s = self.settings
        if counts[active].min(initial=s.min_subpasses) < s.min_subpasses:
            return np.zeros_like(active)  # the pilot: every tile
        if s.time_budget is not None and elapsed >= s.time_budget:
            self.pilot_over_budget = self.pilot_over_budget or self.targets is None
            return np.ones_like(active)
        round_now = int(counts[active].max(initial=0))
        if self.targets is not None and not self.estimate_due(round_now - 1):
            return counts >= np.round(self.targets)  # the uniform share, settled
        a = np.where(active, errors.astype(np.float64) ** 2 * counts, 0.0)
        unknown = active & ~np.isfinite(a)
        self.unestimated = max(self.unestimated, int(unknown.sum()))
        # What each tile will have cost: retired tiles their counts, active ones at least theirs.
        budget = self.total(rendered, elapsed, seconds_per_pixel)
        spent_model = float((self.pixels * counts).sum())
        budget -= max(0.0, rendered - spent_model)  # margins and merging already paid for
        self.targets, self.cap = allocate(a, self.pixels, counts, budget, self.subpasses, round_now, round_cost)
        # Where the allocation predicts little over the uniform share, every tile takes that share:
        # a round over part of the frame pays its margins and its renders' fixed costs, and the
        # estimate's noise alone spreads an even scene's tiles (room_corner, docs/adaptive.md).
        share = uniform_share(budget, self.pixels, counts, self.subpasses)
        known = np.isfinite(a)
        weighted = self.pixels[known] * a[known]
        self.predicted_gain = (float((weighted / share[known]).sum()) / float((weighted / self.targets[known]).sum())
                               if weighted.sum() > 0 else 1.0)
        if self.predicted_gain < ALLOCATION_MIN_GAIN:
            self.targets, self.cap = share, int(np.round(share.max()))
            if self._uniform_since is None:
                self._uniform_since = round_now - 1
        else:
            self._uniform_since = None
        return counts >= np.round(self.targets)
