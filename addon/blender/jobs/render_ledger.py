"""What a frame's renders cost and how far the frame is: the bookkeeping every job keeps.

The timings are split as ``RenderOutput.timings`` reports them: ``cycles`` is every render call
of a subpass, split again into the ``StageClock``'s stages (setup, sync, trace, finish);
``probe`` holds the noise probe's renders whole; ``pattern`` the offsets; ``exr_read``, ``cache``
and ``reconstruct`` the work around Cycles.  ``profile`` has one entry per task.
"""
from __future__ import annotations

import contextlib
import time
from typing import Callable, List, Optional

from .interface import Progress, Task
from .render_stages import StageClock


class RenderLedger:
    def __init__(self, progress: Optional[Callable[[Progress], None]] = None, pattern_seconds: float = 0.0):
        self.progress = progress
        self.timings = {"cycles": 0.0, "exr_read": 0.0, "reconstruct": 0.0, "cache": 0.0, "probe": 0.0,
                        "pattern": pattern_seconds, "setup": 0.0, "sync": 0.0, "trace": 0.0, "finish": 0.0}
        self.profile: List[dict] = []
        self.rendered = 0
        self.cached = 0
        self.render_seconds: List[float] = []  # each subpass render, set-up to collected
        # When the render in flight was set up; the adaptive planner takes (and clears) it to
        # learn what one more render costs.
        self.started: Optional[float] = None
        self.t0: Optional[float] = None
        # The render callbacks behind the stages are registered by run_blocking only (the clock
        # entered around its loop): a modal render keeps none, so disabling the add-on mid-render
        # leaves no handler of ours behind; its stages then read as one (trace).
        self.stage_clock = StageClock()

    def start(self) -> None:
        self.t0 = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    @contextlib.contextmanager
    def timed(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] += time.perf_counter() - t

    def render_ready(self) -> None:
        """The render's settings are in place: Cycles starts now."""
        self.started = time.perf_counter()

    def subpass_rendered(self, task: Task) -> dict:
        """Cycles returned from ``task``: its time and stages, and its new profile entry."""
        stages = self.stage_clock.split()
        seconds = time.perf_counter() - self.started
        self.render_seconds.append(seconds)
        self.timings["cycles"] += seconds
        for name, s in stages.items():
            self.timings[name] += s
        entry = {"task": str(task), "rect": list(task.rect), **stages, "cycles": seconds}
        self.profile.append(entry)
        return entry

    def mean_render(self) -> float:
        return sum(self.render_seconds) / len(self.render_seconds) if self.render_seconds else 0.0

    def report(self, done: int, total: int, eta: float, frame: int, from_cache: bool) -> None:
        if self.progress is not None:
            self.progress(Progress(done, total, self.elapsed(), eta, frame, from_cache))
