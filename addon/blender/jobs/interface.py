"""The job interface every render engine implements, and the loop that drives one with blocking
renders.  The panel's modal operator (``ui.modal_render``) drives the same interface one Cycles
render per timer tick, so a new engine works in both once it implements ``Job``.  Both take
their steps through ``next_render``, which holds the cancel check and the cached loads.

A job renders one frame as a sequence of ``Task``s, each one Cycles render (a subpass over a
rectangle, a noise-probe render, or a group of per-pixel slots)::

    with job:                            # sets the scene up; __exit__ restores every setting
        while (task := job.next_task()) is not None:
            job.check_cancel()           # RenderCancelled when the job's cancel callback says so
            if job.task_cached(task):    # nothing to render: the image is on disk already
                job.load_task(task)
            else:
                job.prepare_task(task)   # camera, samples, border and output path for the render
                <one Cycles render that writes its image>
                job.collect_task(task)   # read what Cycles wrote and reconstruct it
        out = job.finish()               # -> RenderOutput

Contract for implementations:

* ``next_task`` may depend on what was collected so far (the noise probe, adaptive tiles), and
  returns None only when ``finish`` can run.
* ``task_cached`` is called once before each task is loaded or rendered; it may read and check
  the cached image (a damaged one answers False and is rendered again).  Engines without a
  cache answer False.
* ``prepare_task``/``collect_task`` come in pairs around exactly one render; the job never starts
  a render itself, so the driver decides how (blocking, or Blender's render job).
* Every scene setting a job changes is restored by ``__exit__``, on success, error and cancel.
* ``refilter_only``: a job that must not render raises ``RenderError`` rather than hand out a task
  that is not cached.
"""
from __future__ import annotations

import abc
import contextlib
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np


class RenderError(ValueError):
    """A scene or request the renderer cannot handle; the message says which value and why."""


class RenderCancelled(Exception):
    """Raised between renders when the cancel callback says so; the scene is restored."""


@dataclass(frozen=True)
class Progress:
    subpass: int  # 1-based count of subpasses (or renders) done, cached ones included
    total: int
    elapsed: float
    eta: float  # seconds, from the mean time of the renders so far
    frame: int
    from_cache: bool


@dataclass
class RenderOutput:
    pixels: np.ndarray  # float32 (H, W, 4), rows top-down, linear scene colour + alpha
    metadata: dict
    rendered: int = 0
    cached: int = 0
    timings: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)  # for the user: "noise-free scene: ..."
    subpass_counts: Optional[np.ndarray] = None  # int32 (H, W) like pixels; adaptive renders only
    # Render passes besides Combined: full "ViewLayer.Pass.Channel" -> (H, W) float32, cropped like
    # pixels; {} when only Combined is enabled (the output is then the single-layer RGBA EXR).
    passes: Dict[str, np.ndarray] = field(default_factory=dict)
    header: Dict[str, str] = field(default_factory=dict)  # extra EXR header attributes (Cryptomatte)
    view_layer: Optional[str] = None  # the layer of ``passes`` (names may contain dots)
    # Per Cycles render or cached load, in order: its stages (render_stages.STAGES) and its EXR
    # read, cache and reconstruction seconds; [] where a job keeps none (the per-pixel modes).
    profile: List[dict] = field(default_factory=list)


@dataclass(frozen=True)
class Task:
    """One Cycles render: subpass ``subpass`` over ``rect`` (frame pixels, half-open, rows top-down).

    ``probe`` is 0..3 for the noise-probe renders (one sample, two seeds; 0 and 1 over a band of
    rows, 2 and 3 over the whole frame: ``noise_probe``), -1 otherwise.
    """

    subpass: int
    rect: Tuple[int, int, int, int]
    probe: int = -1

    def __str__(self):
        if self.probe >= 0:
            return f"noise probe {self.probe % 2 + 1}/2 ({'band' if self.probe < 2 else 'frame'})"
        return f"subpass {self.subpass} over {self.rect}"


class Job(abc.ABC):
    """One frame rendered as a sequence of tasks (see the module docstring for the contract)."""

    scene = None
    settings = None
    refilter_only = False
    done: List[int]

    @abc.abstractmethod
    def __enter__(self) -> "Job":
        ...

    @abc.abstractmethod
    def __exit__(self, exc_type, exc, tb):
        ...

    @abc.abstractmethod
    def next_task(self) -> Optional[Task]:
        ...

    def task_cached(self, task: Task) -> bool:
        return False

    def load_task(self, task: Task) -> None:
        raise RenderError(f"{task} is not cached")

    @abc.abstractmethod
    def prepare_task(self, task: Task):
        ...

    @abc.abstractmethod
    def collect_task(self, task: Task) -> None:
        ...

    @abc.abstractmethod
    def check_cancel(self) -> None:
        ...

    @abc.abstractmethod
    def finish(self) -> RenderOutput:
        ...


def _renders_on_gpu(scene) -> bool:
    try:
        return scene.cycles.device == "GPU"
    except AttributeError:  # not a Cycles scene: the jobs refuse it before any render
        return False


def run_blocking(job: Job, overlap: Optional[bool] = None) -> RenderOutput:
    """Drive an entered job to the end with blocking Cycles renders.  Blender's own lines of each
    render (its ``Saved:`` of the temporary image, Cycles' log) are captured by ``render_log``,
    which passes its errors on (and everything with --verbose or into --log)."""
    import bpy

    from ...core.render_log import captured

    if hasattr(job, "overlap"):
        # The next render may trace while the last subpass is added (no window to update).  By
        # default only when Cycles renders on a GPU, which leaves the CPU idle meanwhile: on the
        # CPU it takes the cores Cycles is using (measured, 640x480 test card, K = 16: overlapped
        # over serial 1.022, paired median of 6, scripts/bench_subpasses.py).
        job.overlap = overlap if overlap is not None else _renders_on_gpu(job.scene)
    clock = getattr(job, "stage_clock", None)  # a job that profiles its renders' stages
    with clock if clock is not None else contextlib.nullcontext():
        return _run_tasks(job, captured, bpy)


# What ``next_render`` returns when its deadline passed while it loaded cached subpasses.
PAUSE = Task(-1, (0, 0, 0, 0), probe=-2)


def next_render(job: Job, deadline: Optional[float] = None, call=None):
    """The one step every driver takes: load cached tasks until one needs a Cycles render, then
    prepare it and return it; None when the job is ready to ``finish``; ``PAUSE`` when
    ``deadline`` (a ``time.perf_counter()``) passed after a load (a window stays responsive
    while a big cache loads).  ``call(fn, task)`` runs ``prepare_task`` (the modal render's write
    gate); the cancel check and the re-filter guard are here, for every driver."""
    while True:
        task = job.next_task()
        if task is None:
            return None
        job.check_cancel()
        if job.task_cached(task):
            job.load_task(task)
            if deadline is not None and time.perf_counter() > deadline:
                return PAUSE
            continue
        if job.refilter_only:
            raise RenderError(f"{task} is not cached")
        (call or (lambda fn, t: fn(t)))(job.prepare_task, task)
        return task


def _run_tasks(job: Job, captured, bpy) -> RenderOutput:
    while (task := next_render(job)) is not None:
        with captured():
            bpy.ops.render.render(write_still=True)
        job.collect_task(task)
    return job.finish()
