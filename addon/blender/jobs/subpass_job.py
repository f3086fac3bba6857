"""Renders one Cycles subpass per pattern offset and streams each into the accumulator.

Each subpass is a normal Cycles render with the camera shifted by the offset and the pixel filter
narrowed to a point (Gaussian, width 0.01: BOX is forced to 1 px and cannot point-sample).  With
``samples = K·N``, ``use_sample_subset`` and ``sample_offset = k·N`` the K subpasses together are
one continuous Cycles sample sequence, so their noise is decorrelated (same seed without subsets
would repeat the same noise K times).  ``use_persistent_data`` keeps the synced scene and BVH
between subpasses, since only the camera shift changes.

``SubpassRender`` is the task loop of the job interface (``interface.Job``); its parts are
``cycles_setup`` (the point-sampling settings, border, samples and shift), ``cache_key`` (the
cache entry) and ``noise_probe``.  ``AdaptiveRender`` (adaptive_job.py) hands out partial
subpasses through the same interface.  Everything the job changes is restored by
``SceneStateGuard``.

Work Cycles would do for nothing is switched off for the subpasses: denoising, compositing, the
sequencer and stamps.  Render passes: without any pass besides Combined each subpass is a
single-layer RGBA EXR (exactly as before passes existed); with passes enabled on the rendered view
layer (``cycles_setup.PassInfo``) they stay on, the subpass is a multilayer EXR, and every pass
is reconstructed by a ``core.passes.PassSet`` beside the Combined accumulator (rules per pass in
core/passes.py); ``RenderOutput.passes`` holds them.  Farm partials (``only``,
``add_rendered_elsewhere``) refuse passes with a message naming them.
Motion blur and depth of field are scene content and are left exactly as the user set them.

The noise probe (``noise_probe=True``, ``noise_probe.py``) may set N = 1 for a deterministic scene.
"""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Callable, List, Optional, Sequence

import numpy as np

import bpy

from ...core import capabilities, interrupts
from ...core import error as core_error
from ...core import passes as core_passes
from ...core.film import Film, FilmError, SubpassSample, frame_metadata
from ...core.reconstruct import Accumulator
from ...core.settings import SamplingSettings
from ...core.subpass_cache import CorruptCacheFile, SubpassCache
from ..scene_state import SceneStateGuard
from .cache_key import CacheKey
from .cycles_setup import FrameGeometry, SubpassSetup, check_scene, fast_temp_dir
from .interface import Job, Progress, RenderCancelled, RenderError, RenderOutput, Task
from .noise_probe import GIFT_PROBE, NOISE_FREE_NOTE, NoiseProbe, ProbeMemo
from .overlap import BackgroundAdds
from .render_stages import StageClock
from .subpass_files import SubpassFiles


class SubpassRender(Job):
    """One frame: apply point-sampling settings, render or load each subpass, reconstruct.

    Use inside ``with``; then loop ``task = next_task()`` until None, and per task either
    ``load_task(task)`` when ``task_cached(task)``, or ``prepare_task(task)``, a Cycles render and
    ``collect_task(task)``; then ``finish()``.  ``task_cached`` reads and checks the cached image
    (a damaged one is noted in ``notes`` and rendered again), ``load_task`` adds it.

    ``only`` (subpass indices) renders just those subpasses, e.g. one farm task's share of a
    frame; ``finish`` then needs them all, and the accumulator holds the partial sums.
    """

    def __init__(self, scene, settings: SamplingSettings, *, cache_dir=None, pattern_cache_dir=None,
                 temp_dir=None, progress: Optional[Callable[[Progress], None]] = None,
                 cancel: Optional[Callable[[], bool]] = None, refilter_only: bool = False,
                 frame: Optional[int] = None, offsets=None,
                 on_subpass: Optional[Callable[[int, np.ndarray], None]] = None,
                 noise_probe: bool = False, only: Optional[Sequence[int]] = None):
        check_scene(scene)
        self.scene = scene
        self.settings = settings
        self.requested_samples = settings.samples
        self.filter = settings.make_filter()
        # Explicit offsets (tests, per-pixel patterns) bypass the pattern registry.
        t_pattern = time.perf_counter()
        self.offsets = np.asarray(settings.offsets(pattern_cache_dir) if offsets is None else offsets,
                                  dtype=np.float64).reshape(-1, 2)
        t_pattern = time.perf_counter() - t_pattern
        if len(self.offsets) != settings.subpasses:
            raise RenderError(f"{len(self.offsets)} offsets given for {settings.subpasses} subpasses")
        self.only = None if only is None else sorted(set(int(k) for k in only))
        if self.only is not None and not all(0 <= k < settings.subpasses for k in self.only):
            raise RenderError(f"only={list(only)!r}: subpass indices must be in 0..{settings.subpasses - 1}")
        self.progress = progress
        self.on_subpass = on_subpass  # sees every subpass image (comparisons, adaptive passes)
        self.cancel = cancel or (lambda: False)
        self.temp_dir = Path(temp_dir or fast_temp_dir())
        self.frame = scene.frame_current if frame is None else int(frame)
        g = self.geometry = FrameGeometry(scene, self.filter.radius)
        self.rect = g.rect  # the rectangle the subpasses render (the border grown by the filter's reach)
        self.key = CacheKey(scene, settings, self.frame, g)
        self.pass_info = self.key.passes  # read before any override, like the key
        self._check_passes()
        self._pass_planes: dict = {}  # subpass index -> its pass planes, until _add takes them
        self.setup = SubpassSetup(scene, settings, g)
        # Everything that turns subpasses into pixels; this job is its Cycles source.
        self.film = Film(g.film, self.filter, settings.negative,
                         passes=self.pass_info.layout() if self.pass_info else None,
                         support=settings.support, error_pass=settings.error_pass)
        self.files = SubpassFiles(self.film, self.pass_info.layer_name if self.pass_info else None)
        self.cache_dir = cache_dir
        self.cache_entry = None
        self.refilter_only = refilter_only
        self.noise_probe = bool(noise_probe)
        self.probe = NoiseProbe(ProbeMemo(self.key, cache_dir), self.rect)
        self.noise_free: Optional[bool] = None  # the probe's verdict; None when it did not run
        self.notes: List[str] = []
        self.done: List[int] = []
        self.rendered = 0
        self.cached = 0
        # "cycles" is every render call of a subpass, split into the StageClock's stages (setup,
        # sync, trace, finish); "probe" holds the probe renders whole; "pattern" the offsets.
        self.timings = {"cycles": 0.0, "exr_read": 0.0, "reconstruct": 0.0, "cache": 0.0, "probe": 0.0,
                        "pattern": t_pattern, "setup": 0.0, "sync": 0.0, "trace": 0.0, "finish": 0.0}
        self.profile: List[dict] = []  # one entry per task: its stages and its read, cache and add
        # The render callbacks behind the stages are registered by run_blocking only (stage_clock
        # entered around its loop): a modal render keeps none, so disabling the add-on mid-render
        # leaves no handler of ours behind; its stages then read as one (trace).
        self.stage_clock = StageClock()
        # run_blocking sets this when Cycles renders on a GPU (or when asked): subpass k is added
        # on a worker thread while Cycles renders k + 1 (_overlapping says where).  The modal
        # render never does.
        self.overlap = False
        self._adds = BackgroundAdds()
        self._render_seconds: List[float] = []
        self._guard = SceneStateGuard(scene)
        self._t0 = None
        self._tag = f"cs_{os.getpid()}_{id(self):x}"
        self._probe_gift = None  # (path, image): probe render 1, which is subpass 0 at N = 1
        self._fetched = None  # (task, image): what task_cached read, for load_task to add
        self.cache_eviction = None  # the size cap's EvictionReport after finish

    @property
    def accumulator(self) -> Accumulator:
        """The film's Combined accumulator."""
        return self.film.combined

    @property
    def passes(self) -> Optional[core_passes.PassSet]:
        """The film's reconstructors of the other passes (None until the first file is read)."""
        return self.film.passes

    def __repr__(self):
        return (f"{type(self).__name__}({self.scene.name!r}, frame={self.frame}, "
                f"{self.geometry.width}x{self.geometry.height}, K={self.settings.subpasses}, N={self.settings.samples}, "
                f"done={len(self.done)})")

    # -- set-up and tear-down -------------------------------------------------------------
    def fingerprint(self) -> str:
        """The scene's hash, taken once (before any setting is overridden)."""
        return self.key.fingerprint()

    def __enter__(self):
        self._guard.__enter__()
        # A hard stop (a second Ctrl-C) removes this job's temporary subpass images.
        self._temps = interrupts.in_flight(self.temp_dir / self._tag, prefix=True)
        self._temps.__enter__()
        try:
            if self.scene.frame_current != self.frame:
                self.scene.frame_set(self.frame)
            if self.cache_dir is not None:
                # Of the user's scene, before the overrides below; only the cache and the noise
                # probe's memo (kept in the cache folder) need it, and it is not free: 0.42 s on
                # the interior scene, more than a 320x240 subpass there.
                self.fingerprint()
            self._apply_fixed_settings()
            self._start_probe()
            if not self.probe.todo:
                self._open_cache()
        except BaseException:
            self._remove_temp()
            self._temps.__exit__(None, None, None)
            self._guard.__exit__(None, None, None)
            raise
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            self._adds.drain(raise_errors=exc_type is None)
        finally:
            self._adds.close()
            self._remove_temp()
            self._temps.__exit__(None, None, None)
        return self._guard.__exit__(exc_type, exc, tb)

    def _open_cache(self) -> None:
        if self.cache_dir is not None:
            self.cache_entry = self.key.entry(self.cache_dir, self.settings, noise_free=self.noise_free)
            self.cache_entry.touch()
        if self.refilter_only:
            self._check_refilter()

    def _check_refilter(self) -> None:
        missing = [k for k in self._wanted() if not self.is_cached(k)]
        if missing:
            raise RenderError(f"cannot re-filter without rendering: {self._missing_text(missing)}")

    def _missing_text(self, missing) -> str:
        if self.cache_entry is None:
            return "no cache folder was given"
        damaged = [f"cached subpass {k}: {d}" for k in missing[:3]
                   if (d := self.cache_entry.damage(k)) is not None]
        return (f"cache {str(self.cache_entry.path)!r} lacks subpasses "
                f"{missing[:8]}{'...' if len(missing) > 8 else ''} for this scene and settings"
                + "".join(f"; {d}" for d in damaged))

    def _check_passes(self) -> None:
        """RenderError naming the enabled passes this job cannot reconstruct."""
        if not self.pass_info:
            return
        if self.only is not None:
            self.pass_info.refuse(*capabilities.passes_refusal("partial"))
        bad = self.pass_info.unsupported()
        if bad:
            raise RenderError("; ".join(f"pass {name!r} of view layer {self.pass_info.layer_name!r} "
                                        f"cannot be reconstructed: {why}" for name, why in bad))

    def _apply_fixed_settings(self) -> None:
        self.setup.apply_fixed(self.settings.adaptive_sampling, keep_passes=self.pass_info or False)

    def _temp_path(self, k: int) -> Path:
        return self.temp_dir / f"{self._tag}_{k:05d}.exr"

    def _probe_path(self, i: int) -> Path:
        return self.temp_dir / f"{self._tag}_probe{i}.exr"

    def _remove_temp(self) -> None:
        paths = [self._temp_path(k) for k in range(self.settings.subpasses)]
        for p in paths + [self._probe_path(i) for i in range(4)]:
            if p.exists():
                p.unlink()

    # -- noise probe --------------------------------------------------------------------
    def _start_probe(self) -> None:
        if not self.noise_probe or self.settings.samples == 1:
            return
        if "use_sample_subset" not in self.scene.cycles.bl_rna.properties:
            return  # the probe needs sample subsets to reproduce subpass 0
        known = self.probe.start(self.refilter_only)
        if known is not None:
            self._set_noise_free(known)

    def _set_noise_free(self, noise_free: bool) -> None:
        self.noise_free = self.film.noise_free = noise_free
        if noise_free and self.settings.support == "auto" and core_error.NOISE_FREE_SUPPORT_NOTE not in self.notes:
            self.notes.append(core_error.NOISE_FREE_SUPPORT_NOTE)
        if noise_free:
            self.settings = dataclasses.replace(self.settings, samples=1)
            self.setup.settings = self.settings
            self.setup.apply_samples()
            if NOISE_FREE_NOTE not in self.notes:
                self.notes.append(NOISE_FREE_NOTE)

    def _prepare_probe(self, task: Task) -> Path:
        self.stage_clock.mark()
        c = self.scene.cycles
        self.setup.apply_samples(subset=1)
        self.setup.set_camera(self.offsets[0])
        self.setup.set_border(task.rect)
        c.sample_offset = 0
        c.seed = self.probe.seed(task.probe, self.setup.user_seed)
        path = self._probe_path(task.probe)
        self.scene.render.filepath = str(path)
        self._render_started = time.perf_counter()
        return path

    def _collect_probe(self, task: Task) -> None:
        stages = self.stage_clock.split()
        path = self._probe_path(task.probe)
        image, planes = self._read(path, task, count_read=False)  # the probe's time is its render and read
        self.timings["probe"] += time.perf_counter() - self._render_started
        self.profile.append({"task": str(task), "rect": list(task.rect), **stages})
        if task.probe != GIFT_PROBE:
            path.unlink()  # the other probes' images (and passes) are never used
        noise_free = self.probe.collect(task.probe, image, planes)
        if noise_free is None:
            return
        self.scene.cycles.seed = self.setup.user_seed
        self._set_noise_free(noise_free)
        gift = self._probe_path(GIFT_PROBE)
        first, first_planes = self.probe.take_first()
        if not noise_free:
            self.setup.apply_samples()
            if gift.exists():
                gift.unlink()
        else:
            self._probe_gift = (gift, first)
            if first_planes is not None:
                self._pass_planes[0] = first_planes
        self._open_cache()

    # -- tasks ----------------------------------------------------------------------------
    def next_task(self) -> Optional[Task]:
        """The next render to do or load, or None when every subpass is in."""
        if self.probe.todo:
            probe = self.probe.todo[0]
            return Task(0, self.probe.task_rect(probe), probe=probe)
        pending = self.pending()
        return Task(pending[0], self.rect) if pending else None

    def _is_gift(self, task: Task) -> bool:
        return self._probe_gift is not None and task.probe < 0 and task.subpass == 0 \
            and tuple(task.rect) == tuple(self.rect)

    def task_cached(self, task: Task) -> bool:
        """True when ``task`` needs no Cycles render (whole on disk, or the probe rendered it).

        The cached image is read and checked here rather than in ``load_task``: a damaged one
        (truncated, changed, record lost) must be rendered instead, and the callers choose
        between the two from this answer."""
        self._fetched = None
        if task.probe >= 0:
            return False
        if self._is_gift(task):
            return True
        image = self._fetch(task)
        if image is not None:
            self._fetched = (task, image)
        return image is not None

    def _task_in_cache(self, task: Task) -> bool:
        """Whether ``task`` looks cached (record and file size; the hash is checked on loading)."""
        return self.is_cached(task.subpass)

    def _cached_image(self, task: Task) -> Optional[np.ndarray]:
        """``task``'s image from the cache, None when not cached; CorruptCacheFile when damaged."""
        k = task.subpass
        if not self.is_cached(k):
            return None
        image, planes = self.files.load(self.cache_entry, k, self.offsets[k], task)
        if planes is not None:
            self._pass_planes[k] = planes
        return image

    def _task_damage(self, task: Task) -> Optional[str]:
        return self.cache_entry.damage(task.subpass)

    def _fetch(self, task: Task) -> Optional[np.ndarray]:
        """The cached image of ``task``, or None: then it renders, after a note if its cached
        files are damaged.  Re-filtering cannot render, so there damage is the error."""
        if self.cache_entry is None:
            return None
        t = time.perf_counter()
        try:
            image = self._cached_image(task)
            damage = None if image is not None else self._task_damage(task)
        except CorruptCacheFile as exc:
            image, damage = None, str(exc)
        self.timings["cache"] += time.perf_counter() - t
        if damage is not None:
            text = damage if damage.startswith("cached subpass") else f"cached subpass {task.subpass}: {damage}"
            if self.refilter_only:
                raise CorruptCacheFile(f"cannot re-filter without rendering: {text}")
            self.notes.append(f"{text}; rendered again")
        return image

    def load_task(self, task: Task) -> None:
        self._adds.drain()  # cached subpasses are added after the one on the worker thread
        if self._is_gift(task):
            path, image = self._probe_gift
            self._probe_gift = None
            self._keep_rendered(task, path, image)
            return
        fetched, self._fetched = self._fetched, None
        if fetched is not None and fetched[0] == task:
            image = fetched[1]
        else:  # a caller that did not ask task_cached first
            image = self._fetch(task)
            if image is None:
                raise RenderError(f"{task} is not cached")
        self._add_cached(task, image)

    def _add_cached(self, task: Task, image: np.ndarray) -> None:
        t = self.timings["reconstruct"]
        self._add(task.subpass, image)
        self.profile.append({"task": str(task), "rect": list(task.rect), "cached": True,
                             "reconstruct": self.timings["reconstruct"] - t})
        self.cached += 1
        self._report(from_cache=True)

    def prepare_task(self, task: Task) -> Path:
        if task.probe >= 0:
            return self._prepare_probe(task)
        return self._prepare_subpass(task.subpass, task.rect)

    def collect_task(self, task: Task) -> None:
        if task.probe >= 0:
            self._collect_probe(task)
            return
        self._collect_subpass(task.subpass, task.rect)

    # -- per subpass ----------------------------------------------------------------------
    def _wanted(self) -> List[int]:
        return list(range(self.settings.subpasses)) if self.only is None else list(self.only)

    def pending(self) -> List[int]:
        return [k for k in self._wanted() if k not in self.done]

    def is_cached(self, k: int) -> bool:
        return self.cache_entry is not None and self.cache_entry.has(k, self.offsets[k])

    def check_cancel(self) -> None:
        if self.cancel():
            raise RenderCancelled(f"cancelled after {len(self.done)} of {self.settings.subpasses} subpasses")

    def _prepare_subpass(self, k: int, rect) -> Path:
        """Set camera shift, sample subset, border and output path for subpass k; return the EXR path."""
        self.stage_clock.mark()
        self.setup.set_camera(self.offsets[k])
        self.setup.set_border(tuple(rect))
        self.scene.cycles.sample_offset = k * self.settings.samples
        path = self._temp_path(k)
        self.scene.render.filepath = str(path)
        self._render_started = time.perf_counter()
        return path

    def _read(self, path: Path, task: Task, count_read: bool = True):
        """(image, pass planes or None) Cycles wrote for ``task``; the read goes to
        ``timings["exr_read"]`` unless ``count_read`` is False (the probe counts its own)."""
        t = time.perf_counter()
        out = self.files.read(path, task)
        if count_read:
            self.timings["exr_read"] += time.perf_counter() - t
        return out

    def _collect_subpass(self, k: int, rect) -> None:
        """Read the EXR Cycles just wrote for subpass k, cache it, and add it."""
        stages = self.stage_clock.split()
        now = time.perf_counter()
        self._render_seconds.append(now - self._render_started)
        self.timings["cycles"] += now - self._render_started
        for name, seconds in stages.items():
            self.timings[name] += seconds
        task = Task(k, tuple(rect))
        path = self._temp_path(k)
        entry = {"task": str(task), "rect": list(task.rect), **stages, "cycles": now - self._render_started}
        self.profile.append(entry)
        # Read, check and cache here in either case (an unreadable image is never cached; a
        # progress line means the subpass is in the cache).  Overlapped, the add then runs on
        # the worker thread while the caller starts the next Cycles render, and the worker
        # times it into the entry itself.
        overlapped = self._overlapping()
        measured = ("exr_read", "cache") if overlapped else ("exr_read", "cache", "reconstruct")
        before = {name: self.timings[name] for name in measured}
        image, planes = self._read(path, task)
        if planes is not None:
            self._pass_planes[k] = planes
        deliver = (lambda t, img: self._add_later(t.subpass, img, entry)) if overlapped else None
        self._keep_rendered(task, path, image, deliver=deliver)
        entry.update({name: self.timings[name] - t for name, t in before.items()})

    # -- overlap: Cycles renders subpass k + 1 while subpass k is added ----------------------------
    def _overlapping(self) -> bool:
        """Whether collected subpasses are added to the accumulator on the worker thread: only
        when asked (``overlap``: blocking renders), and only where adding has no side effect
        outside the accumulator (no passes, no ``on_subpass`` callback, no subclass that plans
        on the images)."""
        return (self.overlap and not self.pass_info and self.on_subpass is None
                and type(self)._deliver is SubpassRender._deliver)

    def _add_later(self, k: int, image: np.ndarray, entry: dict) -> None:
        self._adds.drain()
        self.done.append(k)
        self._adds.submit(self._add_in_background, k, image, entry)

    def _add_in_background(self, k: int, image: np.ndarray, entry: dict) -> None:
        """On the worker thread: NumPy only, while Cycles (which releases the GIL) traces the
        next subpass.  The main thread reads ``timings["reconstruct"]`` only after a drain."""
        t = time.perf_counter()
        self.film.add(self._sample(k, image))
        seconds = time.perf_counter() - t
        self.timings["reconstruct"] += seconds
        entry["reconstruct"] = seconds

    def _keep_rendered(self, task: Task, path: Path, image: np.ndarray, deliver=None) -> None:
        """A rendered subpass's EXR at ``path`` goes to the cache (then away), and its image, as
        the cache stores it, into the accumulator (``deliver``, by default ``_deliver``): a fresh
        render and a cached one add the same."""
        self._store(task, path)
        image = self._as_stored(image)
        path.unlink()
        self.rendered += 1
        (deliver or self._deliver)(task, image)
        self._report(from_cache=False)

    def _store(self, task: Task, path: Path) -> None:
        if self.cache_entry is not None:
            t = time.perf_counter()
            self.cache_entry.store_file(task.subpass, self.offsets[task.subpass], path)
            self.timings["cache"] += time.perf_counter() - t

    def _as_stored(self, image: np.ndarray) -> np.ndarray:
        """``image`` as the cache gives it back (colour in half float in a half-float cache), so a
        frame is the same image whether its subpasses were rendered now or loaded."""
        return image if self.cache_entry is None else self.cache_entry.as_stored(image)

    def _cache_entries(self) -> list:
        """The cache entries this job uses (spared by the size cap's trim)."""
        return [self.cache_entry] if self.cache_entry is not None else []

    def _trim_cache(self) -> None:
        """After the frame: least recently used entries past the cache's size cap go, never this
        job's; what went is noted (the command line prints notes) and in the metadata."""
        if self.cache_dir is None or SubpassCache(self.cache_dir).max_size is None:
            return
        self.cache_eviction = SubpassCache(self.cache_dir).trim(keep=self._cache_entries())
        if self.cache_eviction.evicted or self.cache_eviction.over:
            self.notes.append(self.cache_eviction.message())

    def _deliver(self, task: Task, image: np.ndarray) -> None:
        self._add(task.subpass, image)

    def add_rendered_elsewhere(self, k: int, image: np.ndarray, noise_free: Optional[bool] = None) -> None:
        """Add subpass k's image rendered by another process (a farm worker) through this job's
        own adding step, so the sums equal a serial render's when added in subpass order;
        ``noise_free`` is the noise probe's verdict that came with it, applied as the probe does."""
        if self.pass_info:
            self.pass_info.refuse(*capabilities.passes_refusal("farm"))
        self._adds.drain()  # after any subpass still being added here
        if noise_free is not None and self.noise_free is None:
            self._set_noise_free(noise_free)
        self._deliver(Task(k, self.rect), image)
        self.rendered += 1

    def _sample(self, k: int, image: np.ndarray, planes=None) -> SubpassSample:
        return SubpassSample(k, tuple(self.offsets[k]), self.rect, image, planes)

    def _add(self, k: int, image: np.ndarray) -> None:
        if self.on_subpass is not None:
            self.on_subpass(k, image)
        t = time.perf_counter()
        planes = None
        if self.pass_info:
            # As the cache gives them back (colour passes in half in a half-float cache; a no-op
            # on planes loaded from it), so rendered and cached frames agree.
            planes = self._pass_planes.pop(k, None)
            planes = None if planes is None else self._as_stored(planes)
        try:
            self.film.add(self._sample(k, image, planes))
        except FilmError as exc:
            raise RenderError(str(exc)) from exc
        self.timings["reconstruct"] += time.perf_counter() - t
        self.done.append(k)

    def _report(self, from_cache: bool) -> None:
        if self.progress is None:
            return
        elapsed = time.perf_counter() - self._t0
        left = [k for k in self.pending() if not self.is_cached(k)]
        mean = (sum(self._render_seconds) / len(self._render_seconds)) if self._render_seconds else 0.0
        self.progress(Progress(len(self.done), len(self._wanted()), elapsed, mean * len(left),
                               self.frame, from_cache))

    # -- result ---------------------------------------------------------------------------
    def _final_image(self) -> np.ndarray:
        if self.pending():
            raise RenderError(f"subpasses {self.pending()[:8]} were not rendered")
        return self.accumulator.result()

    def _subpass_counts(self) -> Optional[np.ndarray]:
        return None

    def _extra_metadata(self) -> dict:
        return {}

    def finish(self) -> RenderOutput:
        self._adds.drain()
        t = time.perf_counter()
        film = self.film.result(self._final_image())
        self.timings["reconstruct"] += time.perf_counter() - t
        self._trim_cache()
        counts = self._subpass_counts()
        if counts is not None:
            counts = self.film.geometry.crop(counts)
        metadata = frame_metadata(self.settings, film, self.film.geometry, frame=self.frame,
                                  rendered=self.rendered, cached=self.cached,
                                  blender_version=bpy.app.version_string,
                                  render_seconds=round(time.perf_counter() - self._t0, 4))
        if self.noise_probe:
            metadata["noise_free"] = self.noise_free
            metadata["requested_samples_per_subpass"] = self.requested_samples
        if self.cache_eviction is not None and self.cache_eviction.evicted:
            metadata["cache_evicted"] = self.cache_eviction.to_json()
        metadata.update(self._extra_metadata())
        if self.notes:
            metadata["notes"] = list(self.notes)
        return RenderOutput(film.pixels, metadata, self.rendered, self.cached,
                            dict(self.timings), film.stats, list(self.notes), counts,
                            passes=film.passes, header=film.header, view_layer=film.view_layer,
                            profile=list(self.profile))
