"""Adaptive settings: ``AdaptiveSettings``, the merge strategies, and the defaults with the
measurements behind them.

One frozen, validated value that the panel, the CLI and the renderer build and the rest of the
package reads.  The render's fixed cost, in pixel-equivalents (``overhead_pixels``), is a setting
too: given, or measured by the renderer and turned into one here.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Dict, Optional

MERGE_STRATEGIES = {
    "auto": "Merge render rectangles where the cost model says one bigger render is cheaper",
    "regions": "One render per disjoint rectangle of the pixels that need samples (no wasted pixels)",
    "bbox": "One render of the bounding box of everything that needs samples",
}
DEFAULT_TARGET_ERROR = 0.005  # the absolute RMS target (--target-error), linear colour units
# The default stopping rule: Cycles' noise threshold (``estimate.noise_errors`` says how it maps),
# at Cycles' own default.  A relative measure: the absolute target above stopped nothing on a
# path-traced interior (issue 19) while its bright and dark walls need very different errors.
DEFAULT_NOISE_THRESHOLD = 0.01
# Cycles tests |full - half| / sqrt(intensity) against 5x the threshold the user gives.
CYCLES_THRESHOLD_SCALE = 5.0
# A tile's noise value is the mean of its pixels' or its worst 3x3 neighbourhood's over this,
# whichever is more (see ``estimate``): pixel-to-pixel noise alone keeps the worst 3x3 mean of a
# 16x16 tile within about this factor of the tile's mean.
NOISE_DETAIL_FACTOR = 3.0
DEFAULT_TILE_SIZE = 16
# What a budget minimises (``BudgetRetirement``): the MSE of x / (1 + x) (bright emitters
# thousands of times the walls do not take the whole budget; the benchmark's RMSE), of linear
# values, or relative to each pixel's value.
BUDGET_METRICS = {
    "compressed": "MSE of x / (1 + x): linear values, bright ones compressed (the benchmark's RMSE)",
    "linear": "MSE of the linear values",
    "relative": "MSE relative to each pixel's value (sigma / mu)",
}
DEFAULT_BUDGET_METRIC = "compressed"
# The pilot of a budget (its first uniform subpasses): the allocation is only as good as the
# estimate of each tile's error it starts from (see docs/adaptive.md).
DEFAULT_BUDGET_PILOT = 4
# Without --subpasses, the most a pixel gets under a budget of B mean subpasses is this times B.
BUDGET_MAX_FACTOR = 4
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
# quiet rounds (see ``TargetRetirement.patience_now``), judged over at least WAKE_EVIDENCE tiles.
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


def check_number(name: str, value) -> float:
    """``value`` as a float, or ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name}={value!r} must be a finite number")
    return float(value)


def check_integer(name: str, value, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi], or ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= value <= hi:
        raise ValueError(f"{name}={value!r} must be an integer between {lo} and {hi}")
    return int(value)


@dataclass(frozen=True)
class AdaptiveSettings:
    """When a tile stops getting subpasses: a noise threshold (the default), an absolute error
    target, or a budget (mean subpasses a pixel, or seconds) - one of them."""

    target_error: Optional[float] = None  # estimated RMS error per tile, linear colour units
    noise_threshold: Optional[float] = None  # Cycles' relative noise threshold (the default mode)
    time_budget: Optional[float] = None  # seconds for the whole frame
    budget: Optional[float] = None  # mean subpasses a pixel
    metric: str = DEFAULT_BUDGET_METRIC  # what a budget minimises (BUDGET_METRICS)
    tile_size: int = DEFAULT_TILE_SIZE
    # K0: every tile gets at least these (a budget's pilot); None: DEFAULT_BUDGET_PILOT under a
    # budget, else DEFAULT_MIN_SUBPASSES.
    min_subpasses: Optional[int] = None
    patience: int = DEFAULT_PATIENCE  # rounds running a tile must be below the target to stop
    patience_near: int = DEFAULT_PATIENCE_NEAR  # the same, for a tile next to one still sampling
    patience_min: int = DEFAULT_PATIENCE_MIN  # the least patience this frame's wake-ups can justify
    merge: str = "auto"
    overhead_pixels: Optional[float] = None  # None: measured by the renderer (see ``overhead_pixels``)

    def __post_init__(self):
        given = [f"{name}={getattr(self, name)!r}" for name in ("noise_threshold", "target_error", "time_budget",
                                                                "budget") if getattr(self, name) is not None]
        if len(given) > 1:
            raise ValueError(f"{' and '.join(given)}: give a noise threshold, an error target or a "
                             "budget, not several (they are different stopping rules)")
        if not given:
            object.__setattr__(self, "noise_threshold", DEFAULT_NOISE_THRESHOLD)
        if self.noise_threshold is not None:
            t = check_number("noise_threshold", self.noise_threshold)
            if not 0 < t <= 1:
                raise ValueError(f"noise_threshold={self.noise_threshold!r} must be > 0 and <= 1 (Cycles' "
                                 "default is 0.01; for noise-free scenes use target_error=0, the exact test)")
            object.__setattr__(self, "noise_threshold", t)
        if self.target_error is not None:
            e = check_number("target_error", self.target_error)
            if e < 0:
                raise ValueError(f"target_error={self.target_error!r} must be >= 0")
            object.__setattr__(self, "target_error", e)
        if self.time_budget is not None:
            t = check_number("time_budget", self.time_budget)
            if t <= 0:
                raise ValueError(f"time_budget={self.time_budget!r} must be > 0 seconds")
            object.__setattr__(self, "time_budget", t)
        object.__setattr__(self, "tile_size", check_integer("tile_size", self.tile_size, 1, MAX_TILE_SIZE))
        if self.min_subpasses is None:
            object.__setattr__(self, "min_subpasses", DEFAULT_BUDGET_PILOT if self.mode == "budget"
                               else DEFAULT_MIN_SUBPASSES)
        object.__setattr__(self, "min_subpasses",
                           check_integer("min_subpasses", self.min_subpasses, 2, 1 << 16))
        if self.budget is not None:
            b = check_number("budget", self.budget)
            if b < 1:
                raise ValueError(f"budget={self.budget!r} is below one subpass a pixel; the smallest valid "
                                 f"budget is {self.min_subpasses} (the pilot)")
            if b < self.min_subpasses:
                raise ValueError(f"budget={self.budget!r} is below the pilot of {self.min_subpasses} subpasses "
                                 f"every pixel gets first; the smallest valid budget is {self.min_subpasses} "
                                 f"(or a smaller min_subpasses, at least 2)")
            object.__setattr__(self, "budget", b)
        if self.metric not in BUDGET_METRICS:
            raise ValueError(f"metric={self.metric!r} is not a budget metric; choose one of {sorted(BUDGET_METRICS)}")
        object.__setattr__(self, "patience", check_integer("patience", self.patience, 1, 1 << 16))
        object.__setattr__(self, "patience_near", check_integer("patience_near", self.patience_near, 1, 1 << 16))
        # Capped at patience, so that a small patience asked for is not raised.
        object.__setattr__(self, "patience_min",
                           min(self.patience, check_integer("patience_min", self.patience_min, 1, 1 << 16)))
        if self.merge not in MERGE_STRATEGIES:
            raise ValueError(f"merge={self.merge!r} is not a merge strategy; choose one of "
                             f"{sorted(MERGE_STRATEGIES)}")
        if self.overhead_pixels is not None:
            o = check_number("overhead_pixels", self.overhead_pixels)
            if o < 0:
                raise ValueError(f"overhead_pixels={self.overhead_pixels!r} must be >= 0")
            object.__setattr__(self, "overhead_pixels", o)

    @property
    def mode(self) -> str:
        """"noise" (relative threshold), "target" (absolute RMS) or "budget" (subpasses or seconds)."""
        if self.time_budget is not None or self.budget is not None:
            return "budget"
        return "noise" if self.noise_threshold is not None else "target"

    @property
    def stop_value(self) -> Optional[float]:
        """What a tile's estimate is compared with: the threshold or the target (None: budget)."""
        return self.noise_threshold if self.noise_threshold is not None else self.target_error

    def to_metadata(self) -> Dict[str, object]:
        out = {"mode": self.mode, "noise_threshold": self.noise_threshold,
               "target_error": self.target_error, "time_budget": self.time_budget,
               "tile_size": self.tile_size, "min_subpasses": self.min_subpasses, "patience": self.patience,
               "patience_near": self.patience_near, "patience_min": self.patience_min,
               "merge": self.merge,
               "overhead_pixels": self.overhead_pixels}
        if self.mode == "budget":  # only here: the other modes' schedules keep their keys
            out.update(budget=self.budget, metric=self.metric)
        return out


def overhead_pixels(seconds_per_pixel: float, overhead_seconds: float = RENDER_OVERHEAD_SECONDS) -> float:
    """A render's fixed cost in pixel-equivalents, rounded to a power of two so that timing
    jitter between two runs of the same scene does not change the plan (and the cache keys)."""
    if not (seconds_per_pixel > 0 and math.isfinite(seconds_per_pixel)):
        return DEFAULT_OVERHEAD_PIXELS
    px = overhead_seconds / seconds_per_pixel
    return float(2.0 ** round(math.log2(min(max(px, 1.0), 1 << 24))))
