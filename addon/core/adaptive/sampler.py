"""The sampler: runs the rounds, one subpass of the progressive pattern at a time.

Each round: ``plan()`` asks the ``Planner`` for the rectangles that render the active tiles,
``observe`` feeds every rendered rectangle into the ``ErrorEstimate``'s per-pixel record, and
``end_round`` estimates the tiles' errors and asks the retirement policy which may stop.
``AdaptiveSampler`` holds the tiles' state (``active``, ``counts``) and the round's plan; each
collaborator does one job and gets that state passed in.

Deferred retirement.  A tile that may stop stops when the next round's plan is made, and only if
that plan is partial: while the tiles still sampling need the whole frame anyway, the quiet ones
get the subpass too (no extra Cycles time, no stored values, no pieces).  A render in which no
partial round ever pays is therefore the uniform render, sample for sample, with only the
estimate's bookkeeping on top.

``ReplaySampler`` repeats a recorded schedule instead of deciding.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

from .estimate import ErrorEstimate
from .planner import Planner
from .rects import Rect, rect_area
from .retirement import BudgetRetirement, TargetRetirement
from .settings import DEFAULT_OVERHEAD_PIXELS, AdaptiveSettings, check_integer
from .tiles import TileGrid


@dataclass
class RoundReport:
    """What one round did, for the render's report (``AdaptiveSampler.history``)."""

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
    The work is done by ``planner`` (the rectangles), ``estimate`` (the tiles' errors) and
    ``retirement`` (which tiles may stop).
    """

    def __init__(self, height: int, width: int, subpasses: int, settings: AdaptiveSettings,
                 margin: int, region: Optional[Rect] = None, support: Optional[int] = None,
                 kernel: Optional[np.ndarray] = None):
        self.settings = settings
        self.subpasses = check_integer("subpasses", subpasses, 1, 1 << 20)
        if settings.budget is not None and settings.budget > self.subpasses:
            raise ValueError(f"a budget of {settings.budget:g} mean subpasses exceeds the {self.subpasses} subpasses "
                             f"a pixel may get (Subpasses, --subpasses); give at least "
                             f"{math.ceil(settings.budget)} subpasses")
        self.margin = check_integer("margin", margin, 0, 1 << 12)
        # A pixel's reconstruction reads its neighbours within the filter support: a flat tile
        # next to an edge is not done while the edge's samples still move its border pixels, so
        # a pixel's error is the mean over its support.
        support = self.margin if support is None else check_integer("support", support, 0, self.margin)
        self.grid = TileGrid(height, width, settings.tile_size, region)
        self.counts = np.zeros(self.grid.shape, dtype=np.int64)
        self.active = np.ones(self.grid.shape, dtype=bool)
        self.estimate = ErrorEstimate(self.grid, settings, support, kernel)
        self.planner = Planner(self.grid, self.margin, settings.merge,
                               DEFAULT_OVERHEAD_PIXELS if settings.overhead_pixels is None
                               else settings.overhead_pixels)
        self.retirement = (TargetRetirement(settings, self.grid.shape) if settings.mode != "budget"
                           else BudgetRetirement(settings, self.grid.pixels, self.subpasses))
        self.round = 0
        self.history: List[RoundReport] = []
        self._plan: Optional[List[Rect]] = None
        self._needed = None  # (round, version, mask): the dilated active tiles, once per round
        self._needed_of = object()  # replaced whenever tiles retire
        # Tiles the decisions let stop; they retire when the next plan is made (see ``plan``).
        self._quiet = np.zeros(self.grid.shape, dtype=bool)
        self._pieces: Dict[Rect, List[Rect]] = {}
        self._observed = 0
        self._round_seconds = 0.0
        self._elapsed = 0.0
        self._rendered = 0.0  # pixel-subpasses rendered so far (a budget counts them)
        self.last_errors = np.full(self.grid.shape, np.inf)
        self.defer_retirement = True  # see ``plan``; a replayed schedule retires when recorded
        self.plan_fraction = 1.0  # modelled cost of this round's plan over a full round's

    def __repr__(self):
        return (f"AdaptiveSampler(round={self.round}/{self.subpasses}, active={int(self.active.sum())}"
                f"/{self.active.size} tiles, {self.settings.mode})")

    @property
    def done(self) -> bool:
        return self.round >= self.subpasses or not self.active.any()

    @property
    def overhead_pixels(self) -> float:
        """Pixel-equivalents of one render's fixed cost, the planner's; the renderer may measure
        it (set once)."""
        return self.planner.overhead_pixels

    @overhead_pixels.setter
    def overhead_pixels(self, value: float) -> None:
        self.planner.overhead_pixels = value

    @property
    def partial_worth(self) -> float:
        """The share of a full round a partial plan may cost (see ``plan_rects``), the planner's;
        the renderer may measure it."""
        return self.planner.partial_worth

    @partial_worth.setter
    def partial_worth(self, value: float) -> None:
        self.planner.partial_worth = value

    def needed_mask(self) -> np.ndarray:
        """Frame pixels whose samples the active tiles read in this round."""
        if self._needed is None or self._needed[0] != self.round or self._needed[1] is not self._needed_of:
            self._needed = (self.round, self._needed_of, self.planner.needed_mask(self.active))
        return self._needed[2]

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
                plan = self.planner.plan(self.active & ~quiet)
                if plan != full:
                    self._retire(quiet)
            else:
                plan = self.planner.plan(self.active)
            self._set_plan(plan)
            self.plan_fraction = self.planner.fraction(self._plan)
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
        self._pieces = self.planner.pieces(self._plan)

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
        tracked = self.estimate.tracked_tiles(self.active, self.round)
        for px0, py0, px1, py1 in self.pieces(rect):
            ix0, iy0, ix1, iy1 = max(px0, rx0), max(py0, ry0), min(px1, rx1), min(py1, ry1)
            if ix0 >= ix1 or iy0 >= iy1:
                continue
            window = (ix0 - rx0, iy0 - ry0, ix1 - rx0, iy1 - ry0)
            act = np.ones((iy1 - iy0, ix1 - ix0), bool) if tracked.all() else self.grid.expand(tracked, window)
            if act.any():
                values = image[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0]
                self.estimate.stats.update(iy0 - ry0, ix0 - rx0, values, act, self.round + 1)
        self._observed += 1
        self._round_seconds += float(seconds)

    def tile_errors(self) -> np.ndarray:
        """Estimated RMS error of each active tile's current estimate; retired tiles keep the
        estimate they retired with (inf where it cannot be told yet)."""
        return self.estimate.tile_errors(self.active, self.counts, self.last_errors, self.round)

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
        self._rendered += float(sum(rect_area(r) for r in plan))
        self.counts[self.active] += 1
        # A budget that settled on the uniform share re-estimates only every few rounds.
        errors = self.tile_errors() if self.retirement.estimate_due(self.round) else self.last_errors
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
            int(sum(rect_area(r) for r in plan)), needed, round_wall, self.retirement.threshold))
        self.active &= ~retire
        self._quiet = quiet & self.active
        if retire.any():
            self._needed_of = object()
        self.round += 1
        self._plan, self._observed, self._round_seconds = None, 0, 0.0
        return retire

    def _decide(self, errors: np.ndarray, elapsed: float, seconds_per_pixel: float) -> np.ndarray:
        """The tiles the retirement policy lets stop after this round."""
        # One more round costs at least one render's fixed cost.  Counting each of the round's
        # renders instead (measured at 320x240: 4 to 6 a round) lowered dof_subject's cap from 32
        # to 21 subpasses and its speed-up from 1.11x to 0.95x (docs/adaptive.md).
        return self.retirement.decide(errors, self.counts, self.active, elapsed, seconds_per_pixel,
                                      rendered=self._rendered, round_cost=self.planner.overhead_pixels)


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
