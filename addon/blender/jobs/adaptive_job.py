"""Adaptive subpasses in Cycles: after K0 full subpasses, render the rest only where tiles need them.

The decisions are ``core.adaptive``'s (tile error estimates, retirement, rectangle planning);
this module renders the rectangles it asks for with a render border and crop, as the planner of a
``SubpassRender`` (``planners``), so ``run_blocking`` and the modal operator drive it like any job.

Cache.  A subpass over the whole frame goes into the same cache entry as a uniform render's, so
uniform and adaptive renders of a scene share them.  A partial subpass is keyed by its rectangle
(the render's cache fields plus ``region``); a request for a rectangle is also served by cropping
a cached full subpass of the same index, since a border render with crop is bit-identical to that
region of a full render.  The schedule - each round's rectangles and each tile's final count - is
saved beside the cache, keyed by everything except the filter.  A later render with the same
scene, sampling and adaptive settings replays it: the same samples in the same order, so changing
the filter re-filters an adaptive render without rendering, too.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import List, Optional

import numpy as np

from ...core import capabilities, exr_io, patterns
from ...core.adaptive import (RENDER_OVERHEAD_SECONDS, AdaptiveAccumulation, AdaptiveSampler, AdaptiveSettings,
                             ReplaySampler, filter_reach, overhead_pixels, pixel_kernel, rect_area)
from .cache_key import CacheKey
from .interface import RenderError, Task
from .planners import Planner
from .subpass_job import SubpassRender

SCHEDULE_DIR = "adaptive_schedules"
SCHEDULE_VERSION = 1
# Samples are rendered this far around the active tiles: at least the filter's reach, and 3 so
# that re-filtering a schedule with any filter up to Lanczos-3 still gives every pixel its whole
# support (a wider margin costs more pixels on every partial render).
MIN_ADAPTIVE_MARGIN = 3


def check_adaptive_pattern(pattern: str) -> None:
    """Adaptive rendering stops tiles at different prefixes, so every prefix must be a good pattern."""
    cls = patterns.PATTERNS[pattern]
    if not cls.progressive:
        good = sorted(n for n, c in patterns.PATTERNS.items() if c.progressive)
        raise RenderError(f"pattern {pattern!r} is not progressive (its first n offsets are not a good "
                          f"pattern of n), so adaptive sampling cannot stop tiles early; choose one of {good}")


class AdaptivePlanner(Planner):
    """After the first K0 full subpasses, rounds that cover only the tiles that still need samples.

    ``sampler`` holds the decisions (``counts``, ``history``); the result has the per-pixel
    subpass counts (``RenderOutput.subpass_counts``) and an ``adaptive`` metadata block.
    ``check_pattern`` is False where the job's offsets are given explicitly (tests).
    """

    def __init__(self, adaptive: AdaptiveSettings, check_pattern: bool = True):
        if not isinstance(adaptive, AdaptiveSettings):
            raise RenderError(f"adaptive={adaptive!r} must be AdaptiveSettings")
        self.adaptive = adaptive
        self.check_pattern = check_pattern
        self.replayed = False
        self.renders = 0  # tasks rendered or loaded
        self.pixel_subpasses = 0
        self._queue: List[Task] = []
        self._rounds: List[List[tuple]] = []
        self._round_started = None
        self._full_rounds: List[float] = []
        self._partial_rounds: List[tuple] = []  # (modelled share of a full round, seconds)
        self._render_log: List[tuple] = []  # (pixels, seconds) of each Cycles render, set-up to added

    def bind(self, job) -> None:
        super().bind(job)
        # Adaptive tiles add partial subpasses over regions; the passes are not carried there.
        job.pass_info.refuse(*capabilities.passes_refusal("adaptive"))
        if self.check_pattern:
            check_adaptive_pattern(job.settings.pattern)
        x0, y0, x1, y1 = job.rect
        bx0, by0, bx1, by1 = job.geometry.border
        self.region = (bx0 - x0, by0 - y0, bx1 - x0, by1 - y0)  # the output, in film pixels
        self.reach = filter_reach(job.filter.radius)
        self.margin = max(MIN_ADAPTIVE_MARGIN, self.reach)
        self._use(self._new_sampler())

    def _use(self, sampler: AdaptiveSampler) -> None:
        self.sampler = sampler
        self.acc = AdaptiveAccumulation(self.job.accumulator, sampler, self.job.offsets)

    def _new_sampler(self, schedule=None) -> AdaptiveSampler:
        x0, y0, x1, y1 = self.job.rect
        args = (y1 - y0, x1 - x0, self.job.settings.subpasses, self.adaptive, self.margin, self.region)
        kernel = pixel_kernel(self.job.filter, self.reach)
        if schedule is None:
            return AdaptiveSampler(*args, support=self.reach, kernel=kernel)
        return ReplaySampler(*args, schedule["rounds"], np.array(schedule["counts"]), support=self.reach,
                             kernel=kernel)

    # -- cache and schedule ---------------------------------------------------------------
    def _schedule_path(self) -> Optional[Path]:
        return schedule_path(self.job.key, self.job.settings, self.adaptive, self.job.cache.cache_dir)

    def opened(self, cache) -> None:
        """A schedule saved by an earlier render of these settings is replayed."""
        path = self._schedule_path()
        if path is None or not path.is_file():
            return
        try:
            schedule = json.loads(path.read_text())
            sampler = self._new_sampler(schedule)
        except (OSError, ValueError, KeyError, TypeError):
            return  # a damaged or foreign schedule: decide afresh
        if schedule.get("margin", -1) < self.reach:
            return
        self._use(sampler)
        self.replayed = True

    def _save_schedule(self) -> None:
        path = self._schedule_path()
        if path is None or self.replayed:
            return
        exr_io.make_dirs(path.parent, "the adaptive schedule folder")
        data = {"rounds": [[list(r) for r in plan] for plan in self._rounds],
                "counts": self.sampler.counts.tolist(), "margin": self.margin,
                "tile_size": self.adaptive.tile_size, "region": list(self.region)}
        exr_io.write_atomic(path, json.dumps(data), what="the adaptive schedule")

    def check_refilter(self, cache) -> None:
        if not self.replayed:
            where = ("no cache folder was given" if cache.entry is None else
                     "no adaptive render with these scene, sampling and adaptive settings is cached")
            raise RenderError(f"cannot re-filter without rendering: {where}")
        x0, y0 = self.job.rect[:2]
        missing = [(k, r) for k, plan in enumerate(self.sampler.rounds) for r in plan
                   if not cache.has_task(Task(k, (r[0] + x0, r[1] + y0, r[2] + x0, r[3] + y0)))]
        if missing:
            raise RenderError(f"cannot re-filter without rendering: {len(missing)} partial subpasses of "
                              f"the cached adaptive render are gone from {str(cache.entry.path)!r}")

    # -- tasks ----------------------------------------------------------------------------
    def pending(self) -> List[int]:
        if self.sampler.done and not self._queue:
            return []
        return list(range(self.sampler.round, self.job.settings.subpasses))

    def next_task(self) -> Optional[Task]:
        if not self._queue:
            if self.sampler.done:
                return None
            k = self.sampler.round
            x0, y0 = self.job.rect[:2]
            plan = self.sampler.plan()
            self._rounds.append(plan)
            self._queue = [Task(k, (a + x0, b + y0, c + x0, d + y0)) for a, b, c, d in plan]
            self._round_started = time.perf_counter()
        return self._queue[0]

    def deliver(self, task: Task, image: np.ndarray) -> None:
        job = self.job
        if not self._queue or task != self._queue[0]:
            raise RenderError(f"{task} delivered out of order (expected "
                              f"{self._queue[0] if self._queue else 'nothing'})")
        if job.on_subpass is not None:
            job.on_subpass(task.subpass, image)
        x0, y0 = job.rect[:2]
        a, b, c, d = task.rect
        with job.ledger.timed("reconstruct"):
            self.acc.add(task.subpass, (a - x0, b - y0, c - x0, d - y0), image)
        self._queue.pop(0)
        self.renders += 1
        self.pixel_subpasses += rect_area(task.rect)
        started = job.ledger.started
        if started is not None and not self.replayed:
            # Set-up, Cycles, EXR read and adding: what one more render costs (not the decisions).
            self._render_log.append((rect_area(task.rect), time.perf_counter() - started))
            job.ledger.started = None
        if not self._queue:
            self._end_round(task)

    def _end_round(self, task: Task) -> None:
        job = self.job
        t = time.perf_counter()
        full_round = self.sampler.plan_fraction >= 1.0
        fraction = self.sampler.plan_fraction
        self.acc.end_round(elapsed=time.perf_counter() - job.ledger.t0)
        job.timings["reconstruct"] += time.perf_counter() - t
        job.done.append(task.subpass)
        if not self.replayed and not full_round:
            self._partial_rounds.append((fraction, time.perf_counter() - self._round_started))
            self._measure_partial_worth()
        if full_round and not self.replayed:
            self._full_rounds.append(t - self._round_started)
        if not self.replayed and self.adaptive.overhead_pixels is None and self._full_rounds:
            self.sampler.overhead_pixels = self._measured_overhead_pixels()

    def _measured_overhead_pixels(self) -> float:
        """One render's fixed cost in pixel-equivalents, from this frame's own renders.

        A render of a pixels costs about c + s a.  The median full round gives c + s A; each
        partial render (a < A) then gives its own c, and the median of the last few counts.
        Before any partial render, c is the default RENDER_OVERHEAD_SECONDS.  The fixed cost
        is Blender's and Cycles' per-render set-up, the EXR write and read and the Python per
        render - measured 3 to 4 ms on the 2-core machine, against 0.2 to 0.4 us per pixel."""
        area = rect_area(self.job.rect)
        full = float(np.median(self._full_rounds))
        fixed = []
        for a, sec in self._render_log[-24:]:
            share = a / area
            if share < 0.5:  # small renders tell the fixed cost; big ones mostly their pixels
                fixed.append((sec - full * share) / (1.0 - share))
        c = float(np.clip(np.median(fixed), 0.0, 0.5 * full)) if fixed else RENDER_OVERHEAD_SECONDS
        per_pixel = max(full - c, 0.5 * full) / area
        return overhead_pixels(per_pixel, c)

    def _measure_partial_worth(self) -> None:
        """What a partial round really costs beyond its modelled share of a full one (pieces,
        freezes, bookkeeping, many small renders), as a share of a full round; a partial round
        is only planned while its modelled share plus that stays below 1.  Timing decides which
        renders run, never the image: a full render adds the same samples over the active tiles."""
        if self.adaptive.merge != "auto" or not self._full_rounds or not self._partial_rounds:
            return
        full = float(np.median(self._full_rounds))
        extra = float(np.median([(sec - f * full) / full for f, sec in self._partial_rounds[-4:]]))
        self.sampler.partial_worth = min(0.95, max(0.2, 1.0 - extra))

    def report(self, from_cache: bool) -> None:
        job = self.job
        if job.ledger.progress is None or self._queue:
            return  # one line per finished round, not per rectangle
        s, k, K = self.adaptive, self.sampler.round, job.settings.subpasses
        if self.sampler.done:
            eta = 0.0
        elif s.time_budget is not None:
            eta = max(0.0, s.time_budget - job.ledger.elapsed())
        else:
            last = self.sampler.history[-1].seconds if self.sampler.history else 0.0
            eta = last * (K - k)  # an upper bound: tiles keep retiring
        job.ledger.report(k, K, eta, job.frame, from_cache)

    # -- result ---------------------------------------------------------------------------
    def final_image(self) -> np.ndarray:
        if not self.sampler.done or self._queue:
            raise RenderError(f"adaptive render stopped in round {self.sampler.round}")
        self._save_schedule()
        retirement = self.sampler.retirement
        if self.adaptive.mode == "budget" and retirement.pilot_over_budget:
            self.job.notes.append(f"the pilot of {self.adaptive.min_subpasses} subpasses alone took the time budget "
                                  f"of {self.adaptive.time_budget:g} s: the image has the pilot's subpasses only")
        if self.adaptive.mode == "budget" and retirement.unestimated:
            self.job.notes.append(f"{retirement.unestimated} tiles had no finite error estimate and were sampled "
                                  f"as in a uniform render")
        return self.acc.result()

    def subpass_counts(self) -> np.ndarray:
        return self.acc.subpass_counts()

    def metadata(self) -> dict:
        g = self.sampler.grid
        counts = self.sampler.counts
        px = g.pixels
        K = self.job.settings.subpasses
        full = float(px.sum()) * K
        hist = self.sampler.history
        return {"adaptive": {
            **self.adaptive.to_metadata(),
            "replayed": self.replayed,
            "tiles": list(g.shape),
            "rounds": len(hist),
            "renders": self.renders,
            "mean_subpasses": round(float((counts * px).sum() / px.sum()), 4),
            "min_subpasses_got": int(counts.min()),
            "max_subpasses_got": int(counts.max()),
            # Pixel-subpasses of the output the adaptive render computed, against a uniform one.
            "work_fraction": round(float((counts * px).sum()) / full, 4),
            "rendered_pixel_fraction": round(self.pixel_subpasses / (rect_area(self.job.rect) * K), 4),
            "active_tiles_per_round": [h.active_tiles for h in hist],
            "overhead_pixels_used": self.sampler.overhead_pixels,
            "partial_worth_used": round(self.sampler.partial_worth, 3),
            "final_threshold": None if not hist or hist[-1].threshold is None else float(hist[-1].threshold),
            **self._budget_metadata(),
        }}

    def _budget_metadata(self) -> dict:
        """Under a budget: the most any tile was allotted, and the tiles without an estimate."""
        r = self.sampler.retirement
        if self.adaptive.mode != "budget" or self.replayed:
            return {}
        return {"allotted_max": r.cap, "unestimated_tiles": r.unestimated,
                "pilot_over_budget": r.pilot_over_budget}


def adaptive_render(scene, settings, adaptive: AdaptiveSettings, **kw) -> SubpassRender:
    """A camera-shift job whose planner is ``AdaptivePlanner(adaptive)``."""
    planner = AdaptivePlanner(adaptive, check_pattern=kw.get("offsets") is None)
    return SubpassRender(scene, settings, planner=planner, **kw)


def schedule_path(key: CacheKey, settings, adaptive: AdaptiveSettings, cache_dir) -> Optional[Path]:
    """Where the rounds an adaptive render decided are kept, so that a re-filter replays them."""
    if cache_dir is None:
        return None
    fields = {**key.fields(settings), "subpasses": settings.subpasses,
              "adaptive_settings": adaptive.to_metadata(), "version": SCHEDULE_VERSION}
    digest = hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:32]
    return Path(cache_dir).expanduser() / SCHEDULE_DIR / f"{digest}.json"


def missing_renders(scene, settings, adaptive: AdaptiveSettings, cache_dir) -> Optional[int]:
    """How many renders a re-filter of this adaptive render lacks: None when none is cached at all.
    Reads the schedule and the cache records only (no job, no accumulator)."""
    key = CacheKey(scene, settings)
    path = schedule_path(key, settings, adaptive, cache_dir)
    try:
        schedule = json.loads(path.read_text())
        rounds = [[tuple(int(v) for v in r) for r in plan] for plan in schedule["rounds"]]
        usable = schedule.get("margin", -1) >= filter_reach(settings.make_filter().radius)
    except (OSError, ValueError, KeyError, TypeError):
        return None  # none, or a damaged or foreign schedule: the render decides afresh
    if not usable:
        return None
    offsets = settings.offsets()
    full = key.entry(cache_dir)
    x0, y0, x1, y1 = key.geometry.rect
    missing = 0
    for k, plan in enumerate(rounds):
        for r in plan:
            rect = (r[0] + x0, r[1] + y0, r[2] + x0, r[3] + y0)
            found = full.has(k, offsets[k]) or (
                rect != (x0, y0, x1, y1) and key.entry(cache_dir, region=list(rect)).has(k, offsets[k]))
            missing += not found
    return missing


# -- the debug image: subpasses per pixel ------------------------------------------------------------
# Dark blue (few subpasses) through teal and green to yellow (all K), in display sRGB: ordered by
# lightness, so it reads without a legend and survives conversion to grey.
_RAMP = np.array([[0.05, 0.03, 0.33], [0.13, 0.40, 0.56], [0.12, 0.65, 0.52], [0.55, 0.80, 0.25],
                  [0.99, 0.90, 0.14]])


def count_display_colours(counts: np.ndarray, k_max: int) -> np.ndarray:
    """(H, W, 3) display sRGB in [0, 1]: counts 1..k_max along the ramp, 0 (outside) black."""
    counts = np.asarray(counts, dtype=np.float64)
    t = np.clip((counts - 1.0) / max(1, k_max - 1), 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(t.astype(int), len(_RAMP) - 2)
    f = (t - i)[..., None]
    rgb = _RAMP[i] * (1 - f) + _RAMP[i + 1] * f
    rgb[counts <= 0] = 0.0
    return rgb


def count_colours(counts: np.ndarray, k_max: int) -> np.ndarray:
    """The same colours as linear RGBA float32, for a Blender float image."""
    srgb = count_display_colours(counts, k_max)
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    out = np.ones(srgb.shape[:2] + (4,), np.float32)
    out[..., :3] = lin
    return out


def _png_bytes(rgb8: np.ndarray) -> bytes:
    import struct
    import zlib

    h, w, _ = rgb8.shape
    raw = b"".join(b"\x00" + rgb8[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def write_count_map(path, counts: np.ndarray, k_max: int, metadata: Optional[dict] = None) -> Path:
    """The per-pixel subpass counts: ``.png`` as colours (see ``count_display_colours``), anything
    else as an EXR whose single channel ``Y`` holds the counts themselves."""
    path = Path(path)
    if path.suffix.lower() == ".png":
        rgb8 = np.round(count_display_colours(counts, k_max) * 255).astype(np.uint8)
        return exr_io.write_atomic(path, _png_bytes(rgb8), what="the subpass map")
    return exr_io.write_exr(path, np.asarray(counts, np.float32)[..., None], ("Y",),
                            {"subpasses": k_max, **(metadata or {})}, what="the subpass map")
