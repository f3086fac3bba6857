"""Mode 'shift': one Cycles subpass per pattern offset, each streamed into the film.

Each subpass is a normal Cycles render with the camera shifted by the offset and the pixel filter
narrowed to a point (Gaussian, width 0.01: BOX is forced to 1 px and cannot point-sample).  With
``samples = K·N``, ``use_sample_subset`` and ``sample_offset = k·N`` the K subpasses together are
one continuous Cycles sample sequence, so their noise is decorrelated (same seed without subsets
would repeat the same noise K times).  ``use_persistent_data`` keeps the synced scene and BVH
between subpasses, since only the camera shift changes.

``SubpassRender`` is the job loop (``interface.Job``) around its parts:

* a planner (``planners``) decides what to render next and how a subpass enters the film:
  ``UniformPlanner`` (every subpass, or a farm task's share) or the adaptive one
  (``adaptive_job.AdaptivePlanner``);
* its sources are Cycles (``cycles_setup``: the point-sampling settings, border, samples and
  shift; ``subpass_files``: the EXR it wrote) and the cache (``cache_source``);
* the noise probe (``probe_step``) runs before the planner's first task;
* the film (``core/film.py``) accumulates; sinks (``denoise.DenoiseSink``) finish the result;
* ``render_ledger`` keeps the timings, the profile and the progress line.

Everything the job changes is restored by ``SceneStateGuard``.  Work Cycles would do for nothing
is switched off for the subpasses: denoising, compositing, the sequencer and stamps.  With passes
enabled on the rendered view layer (``cycles_setup.PassInfo``) they stay on, the subpass is a
multilayer EXR, and the film reconstructs every pass (core/passes.py).  Farm partials (``only``,
``add_rendered_elsewhere``) refuse passes with a message naming them.  Motion blur and depth of
field are scene content and are left exactly as the user set them.
"""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

import bpy

from ...core import capabilities
from ...core import error as core_error
from ...core import passes as core_passes
from ...core.film import Film, FilmError, SubpassSample, frame_metadata
from ...core.placement import place
from ...core.reconstruct import Accumulator
from ...core.settings import SamplingSettings
from ..scene_state import SceneStateGuard
from .cache_key import CacheKey
from .cache_source import CacheSource
from .cycles_setup import FrameGeometry, SubpassSetup, check_scene, fast_temp_dir
from .interface import Job, Progress, RenderCancelled, RenderError, RenderOutput, Task
from .noise_probe import NOISE_FREE_NOTE
from .overlap import BackgroundAdds, add_timed
from .planners import Planner, UniformPlanner
from .probe_step import ProbeStep
from .render_ledger import RenderLedger
from .subpass_files import SubpassFiles, TempImages


def placed_settings(settings: SamplingSettings, sinks: Sequence) -> SamplingSettings:
    """``settings`` with the placement its sinks need (the denoiser's: 'filter')."""
    wanted = {sink.placement for sink in sinks if getattr(sink, "placement", None)}
    if len(wanted) > 1:
        raise RenderError(f"the sinks {list(sinks)!r} need different placements {sorted(wanted)}")
    if wanted and settings.placement not in wanted:
        return dataclasses.replace(settings, placement=wanted.pop())
    return settings


def job_offsets(settings: SamplingSettings, offsets, pattern_cache_dir) -> np.ndarray:
    """The K offsets a job renders: the settings' own, or explicit ones (tests, per-pixel
    patterns bypass the pattern registry), which placement 'filter' moves like the pattern's."""
    if offsets is None:
        return np.asarray(settings.offsets(pattern_cache_dir), dtype=np.float64).reshape(-1, 2)
    offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 2)
    return place(settings.placement, settings.make_filter(), offsets)


class SubpassRender(Job):
    """One frame: apply point-sampling settings, render or load each subpass, reconstruct.

    Use inside ``with``, driven by ``interface.run_blocking`` or the panel's modal render.
    ``planner`` (default: ``UniformPlanner(K, only)``) chooses the tasks; ``only`` (subpass
    indices) renders just those, a farm task's share, whose film holds the partial sums.
    ``sinks`` finish the result in order (``sink.finish(out, job)``); a sink's ``switches`` are
    view-layer passes it needs rendered, which ``enable(scene)`` turns on inside the scene guard.
    """

    def __init__(self, scene, settings: SamplingSettings, *, cache_dir=None, pattern_cache_dir=None,
                 temp_dir=None, progress: Optional[Callable[[Progress], None]] = None,
                 cancel: Optional[Callable[[], bool]] = None, refilter_only: bool = False,
                 frame: Optional[int] = None, offsets=None,
                 on_subpass: Optional[Callable[[int, np.ndarray], None]] = None,
                 noise_probe: bool = False, only: Optional[Sequence[int]] = None,
                 planner: Optional[Planner] = None, sinks: Sequence = ()):
        check_scene(scene)
        self.scene = scene
        self.settings = settings = placed_settings(settings, sinks)
        self.filter = settings.make_filter()
        t_pattern = time.perf_counter()
        self.offsets = job_offsets(settings, offsets, pattern_cache_dir)
        t_pattern = time.perf_counter() - t_pattern
        if len(self.offsets) != settings.subpasses:
            raise RenderError(f"{len(self.offsets)} offsets given for {settings.subpasses} subpasses")
        if planner is not None and only is not None:
            raise RenderError(f"only={list(only)!r} is a share of a uniform render; the planner "
                              f"{type(planner).__name__} decides its own subpasses")
        self.planner = planner or UniformPlanner(settings.subpasses, only)
        self.ledger = RenderLedger(progress, t_pattern)
        self.on_subpass = on_subpass  # sees every subpass image (comparisons, adaptive passes)
        self.cancel = cancel or (lambda: False)
        self.frame = scene.frame_current if frame is None else int(frame)
        self.sinks = list(sinks)
        g = self.geometry = FrameGeometry(scene, settings.reach())
        self.key = CacheKey(scene, settings, self.frame, g,
                            switches=[s for sink in self.sinks for s in sink.switches])
        self.pass_info.check(partial=self.planner.partial)
        self._pass_planes: dict = {}
        self.setup = SubpassSetup(scene, settings, g)
        self.film = Film(g.film, self.filter, settings.negative,
                         passes=self.pass_info.layout() if self.pass_info else None,
                         support=settings.support, error_pass=settings.error_pass)
        self.files = SubpassFiles(self.film, self.pass_info.layer_name if self.pass_info else None)
        for sink in self.sinks:
            sink.attach(self.film, self.pass_info.layer_name)
        self.notes: list = []
        self.refilter_only = refilter_only
        self.cache = CacheSource(cache_dir, self.key, self.files, self.offsets, self.ledger, self.notes,
                                 refilter_only)
        self.probe = ProbeStep(self, noise_probe)
        self.done: list = []
        # Set by run_blocking on a GPU (or when asked): subpass k is added on a worker thread
        # while Cycles renders k + 1 (_overlapping says where).  The modal render never does.
        self.overlap = False
        self._adds = BackgroundAdds()
        self._guard = SceneStateGuard(scene)
        self.temps = TempImages(temp_dir or fast_temp_dir(), f"cs_{os.getpid()}_{id(self):x}")
        self.planner.bind(self)

    # What the drivers, the farm and the benchmarks read of a job.
    accumulator: Accumulator = property(lambda self: self.film.combined, doc="The film's Combined accumulator.")
    passes: Optional[core_passes.PassSet] = property(lambda self: self.film.passes)
    pass_info = property(lambda self: self.key.passes)  # read before any override, like the key
    rect = property(lambda self: self.geometry.rect)  # the border grown by the filter's reach
    noise_free = property(lambda self: self.film.noise_free)  # the probe's verdict; None if it did not run
    stage_clock = property(lambda self: self.ledger.stage_clock)
    timings = property(lambda self: self.ledger.timings)

    def __repr__(self):
        return (f"{type(self).__name__}({self.scene.name!r}, frame={self.frame}, "
                f"{self.geometry.width}x{self.geometry.height}, K={self.settings.subpasses}, N={self.settings.samples}, "
                f"{type(self.planner).__name__}, done={len(self.done)})")

    # -- set-up and tear-down -------------------------------------------------------------
    def fingerprint(self) -> str:
        """The scene's hash, taken once (before any setting is overridden)."""
        return self.key.fingerprint()

    def __enter__(self):
        self._guard.__enter__()
        self.temps.__enter__()
        try:
            for sink in self.sinks:
                sink.enable(self.scene)  # before the fingerprint: the scene renders with them on
            if self.scene.frame_current != self.frame:
                self.scene.frame_set(self.frame)
            if self.cache.cache_dir is not None:
                # Of the user's scene, before the overrides below; only the cache and the probe's
                # memo need it, and it is not free (0.42 s on the interior scene).
                self.fingerprint()
            self.setup.apply_fixed(self.settings.adaptive_sampling, keep_passes=self.pass_info or False)
            self.probe.start()
            if not self.probe.running:
                self.open_cache()
        except BaseException:
            self.temps.__exit__(None, None, None)
            self._guard.__exit__(None, None, None)
            raise
        self.ledger.start()
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            self._adds.drain(raise_errors=exc_type is None)
        finally:
            self._adds.close()
            self.temps.__exit__(None, None, None)
        return self._guard.__exit__(exc_type, exc, tb)

    def open_cache(self) -> None:
        """After the noise probe (which may set N = 1): the cache entry, and the planner's look."""
        self.cache.open(self.settings, noise_free=self.noise_free)
        self.planner.opened(self.cache)
        if self.refilter_only:
            self.planner.check_refilter(self.cache)

    def set_noise_free(self, noise_free: bool) -> None:
        """The noise probe's verdict (rendered, remembered, or a farm worker's)."""
        self.film.noise_free = noise_free
        if noise_free and self.settings.support == "auto" and core_error.NOISE_FREE_SUPPORT_NOTE not in self.notes:
            self.notes.append(core_error.NOISE_FREE_SUPPORT_NOTE)
        if noise_free:
            self.settings = dataclasses.replace(self.settings, samples=1)
            self.setup.settings = self.settings
            self.setup.apply_samples()
            if NOISE_FREE_NOTE not in self.notes:
                self.notes.append(NOISE_FREE_NOTE)

    def keep_planes(self, k: int, planes: dict) -> None:  # until the film takes them
        self._pass_planes[k] = planes

    # -- tasks ----------------------------------------------------------------------------
    def next_task(self) -> Optional[Task]:
        """The next render to do or load, or None when every subpass is in."""
        return self.probe.next_task() or self.planner.next_task()

    def task_cached(self, task: Task) -> bool:
        """True when ``task`` needs no Cycles render (on disk and whole, or the probe rendered
        it).  The cached image is read and checked here rather than in ``load_task``: a damaged
        one must be rendered instead, and the callers choose between the two from this answer."""
        if task.probe >= 0:
            return False
        return self.probe.is_gift(task) or self.cache.cached(task)

    def load_task(self, task: Task) -> None:
        self._adds.drain()  # cached subpasses are added after the one on the worker thread
        if self.probe.is_gift(task):
            self._keep_rendered(task, *self.probe.take_gift())
            return
        image, planes = self.cache.take(task)
        if planes is not None:
            self.keep_planes(task.subpass, planes)
        t = self.timings["reconstruct"]
        self.planner.deliver(task, image)
        self.ledger.profile.append({"task": str(task), "rect": list(task.rect), "cached": True,
                                    "reconstruct": self.timings["reconstruct"] - t})
        self.ledger.cached += 1
        self.planner.report(from_cache=True)

    def prepare_task(self, task: Task) -> Path:
        """Camera shift, sample subset, border and output path for ``task``; the EXR's path."""
        if task.probe >= 0:
            return self.probe.prepare(task)
        self.ledger.stage_clock.mark()
        k = task.subpass
        self.setup.set_camera(self.offsets[k])
        self.setup.set_border(tuple(task.rect))
        self.scene.cycles.sample_offset = k * self.settings.samples
        path = self.temps.path(k)
        self.scene.render.filepath = str(path)
        self.ledger.render_ready()
        return path

    def collect_task(self, task: Task) -> None:
        """Read the EXR Cycles just wrote for ``task``, cache it, and deliver it."""
        if task.probe >= 0:
            self.probe.collect(task)
            return
        task = Task(task.subpass, tuple(task.rect))
        entry = self.ledger.subpass_rendered(task)
        # Read, check and cache here in either case (an unreadable image is never cached).
        # Overlapped, the add runs on the worker thread, which times it into the entry itself.
        overlapped = self._overlapping()
        measured = ("exr_read", "cache") if overlapped else ("exr_read", "cache", "reconstruct")
        before = {name: self.timings[name] for name in measured}
        path = self.temps.path(task.subpass)
        image, planes = self._read(path, task)
        if planes is not None:
            self.keep_planes(task.subpass, planes)
        deliver = (lambda t, img: self._add_later(t.subpass, img, entry)) if overlapped else None
        self._keep_rendered(task, path, image, deliver=deliver)
        entry.update({name: self.timings[name] - t for name, t in before.items()})

    def check_cancel(self) -> None:
        if self.cancel():
            raise RenderCancelled(f"cancelled after {len(self.done)} of {self.settings.subpasses} subpasses")

    def _read(self, path: Path, task: Task):
        """(image, pass planes or None) Cycles wrote for ``task``."""
        with self.ledger.timed("exr_read"):
            return self.files.read(path, task)

    def _keep_rendered(self, task: Task, path: Path, image: np.ndarray, deliver=None) -> None:
        """A rendered subpass's EXR at ``path`` goes to the cache (then away), and its image, as
        the cache stores it, to the planner (or ``deliver``): a fresh render and a cached one
        add the same."""
        self.cache.store(task, path)
        image = self.cache.as_stored(image)
        path.unlink()
        self.ledger.rendered += 1
        (deliver or self.planner.deliver)(task, image)
        self.planner.report(from_cache=False)

    # -- overlap: Cycles renders subpass k + 1 while subpass k is added ----------------------------
    def _overlapping(self) -> bool:
        """Whether collected subpasses are added to the film on the worker thread: only when
        asked (``overlap``: blocking renders), and only where adding has no side effect outside
        the film (no passes, no ``on_subpass`` callback, a planner that does not plan on the
        images)."""
        return self.overlap and not self.pass_info and self.on_subpass is None and self.planner.overlappable

    def _add_later(self, k: int, image: np.ndarray, entry: dict) -> None:
        self._adds.drain()
        self.done.append(k)
        self._adds.submit(add_timed, self.film, self._sample(k, image), self.timings, entry)

    # -- into the film --------------------------------------------------------------------
    def add_rendered_elsewhere(self, k: int, image: np.ndarray, noise_free: Optional[bool] = None) -> None:
        """Add subpass k's image rendered by another process (a farm worker) through the planner,
        so the sums equal a serial render's when added in subpass order; ``noise_free`` is the
        noise probe's verdict that came with it, applied as the probe does."""
        if self.pass_info:
            self.pass_info.refuse(*capabilities.passes_refusal("farm"))
        self._adds.drain()  # after any subpass still being added here
        if noise_free is not None and self.noise_free is None:
            self.set_noise_free(noise_free)
        self.planner.deliver(Task(k, self.rect), image)
        self.ledger.rendered += 1

    def _sample(self, k: int, image: np.ndarray, planes=None) -> SubpassSample:
        return SubpassSample(k, tuple(self.offsets[k]), self.rect, image, planes)

    def add_subpass(self, k: int, image: np.ndarray) -> None:
        """Subpass k over the whole rectangle into the film, with the pass planes read for it."""
        if self.on_subpass is not None:
            self.on_subpass(k, image)
        planes = None
        with self.ledger.timed("reconstruct"):
            if self.pass_info:
                # As the cache gives them back (colour passes in half in a half-float cache; a
                # no-op on planes loaded from it), so rendered and cached frames agree.
                planes = self._pass_planes.pop(k, None)
                planes = None if planes is None else self.cache.as_stored(planes)
            try:
                self.film.add(self._sample(k, image, planes))
            except FilmError as exc:
                raise RenderError(str(exc)) from exc
        self.done.append(k)

    # -- result ---------------------------------------------------------------------------
    def finish(self) -> RenderOutput:
        self._adds.drain()
        with self.ledger.timed("reconstruct"):
            film = self.film.result(self.planner.final_image())
        self.cache.trim()
        counts = self.planner.subpass_counts()
        if counts is not None:
            counts = self.film.geometry.crop(counts)
        ledger = self.ledger
        metadata = frame_metadata(self.settings, film, self.film.geometry, frame=self.frame,
                                  rendered=ledger.rendered, cached=ledger.cached,
                                  blender_version=bpy.app.version_string,
                                  render_seconds=round(ledger.elapsed(), 4))
        if self.probe.enabled:
            metadata["noise_free"] = self.noise_free
            metadata["requested_samples_per_subpass"] = self.probe.requested_samples
        eviction = self.cache.eviction
        if eviction is not None and eviction.evicted:
            metadata["cache_evicted"] = eviction.to_json()
        metadata.update(self.planner.metadata())
        if self.notes:
            metadata["notes"] = list(self.notes)
        out = RenderOutput(film.pixels, metadata, ledger.rendered, ledger.cached, dict(ledger.timings), film.stats,
                           list(self.notes), counts, passes=film.passes, header=film.header,
                           view_layer=film.view_layer, profile=list(ledger.profile))
        for sink in self.sinks:
            out = sink.finish(out, self)
        return out
