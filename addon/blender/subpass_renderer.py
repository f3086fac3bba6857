"""Renders one Cycles subpass per pattern offset and streams each into the accumulator.

Each subpass is a normal Cycles render with the camera shifted by the offset and the pixel filter
narrowed to a point (Gaussian, width 0.01: BOX is forced to 1 px and cannot point-sample).  With
``samples = K·N``, ``use_sample_subset`` and ``sample_offset = k·N`` the K subpasses together are
one continuous Cycles sample sequence, so their noise is decorrelated (same seed without subsets
would repeat the same noise K times).  ``use_persistent_data`` keeps the synced scene and BVH
between subpasses, since only the camera shift changes.

``SubpassRender`` is the engine; ``render_blocking`` drives it with blocking renders (scripts,
background mode) and the add-on's modal operator drives the same object one render per timer
tick.  Both speak one task protocol: ``next_task()`` gives the next ``Task`` (a subpass over a
rectangle, or one of the two noise-probe renders), then either ``load_task`` (cached) or
``prepare_task`` -> Cycles render -> ``collect_task``.  ``AdaptiveRender`` (adaptive_renderer.py)
hands out partial subpasses through the same protocol.  Everything the engine changes is restored
by ``SceneStateGuard``.

Work Cycles would do for nothing is switched off for the subpasses: denoising, compositing, the
sequencer, stamps, and every view-layer pass except Combined (Combined is all the EXR keeps).
Motion blur and depth of field are scene content and are left exactly as the user set them.

Noise probe (``noise_probe=True``): before the first subpass, subpass 0 is rendered with one
sample under two Cycles seeds.  Sample 0 of every pixel sits at the pixel centre whatever the seed,
so the two images can only differ through Monte Carlo noise (lights, BSDFs, lens, motion).  If
they are bit-identical the scene is deterministic (emission only, or shading without random
sampling), one sample per subpass gives the same image as N, and the render uses N = 1; the
first probe image *is* subpass 0 of that render and is kept.  A comparison of sample 0 against
sample N (another subset) does not work: the point filter's 0.0025 px jitter alone changed 75 %
of the zone plate's pixels.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Tuple

import numpy as np

import bpy

from .. import __version__
from ..core import exr_io
from ..core.camera_shift import effective_resolution, offset_to_shift
from ..core.reconstruct import Accumulator
from ..core.settings import SamplingSettings
from ..core.subpass_cache import CacheError, CorruptCacheFile, SubpassCache
from .scene_fingerprint import scene_fingerprint
from .scene_state import SceneStateGuard, view_layer_cycles_pass_attrs, view_layer_pass_attrs

# Point sampling: Cycles' Gaussian of width 0.01 has sigma 0.0025 px (DESIGN.md).
POINT_FILTER_WIDTH = 0.01
# Subpasses render this many extra pixels around a border so the filter has its full support.
MIN_BORDER_MARGIN = 4
NOISE_FREE_NOTE = "noise-free scene: using 1 sample per subpass"
PROBE_MEMO = "noise_probe.json"  # in the cache folder: the probe's verdict per scene and frame


class RenderError(ValueError):
    """A scene or request the renderer cannot handle; the message says which value and why."""


class RenderCancelled(Exception):
    """Raised between subpasses when the cancel callback says so; the scene is restored."""


@dataclass(frozen=True)
class Progress:
    subpass: int  # 1-based count of subpasses done, cached ones included
    total: int
    elapsed: float
    eta: float  # seconds, from the mean time of the subpasses rendered so far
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


@dataclass(frozen=True)
class Task:
    """One Cycles render: subpass ``subpass`` over ``rect`` (frame pixels, half-open, rows top-down).

    ``probe`` is 0 or 1 for the two noise-probe renders (one sample, two seeds), -1 otherwise.
    """

    subpass: int
    rect: Tuple[int, int, int, int]
    probe: int = -1

    def __str__(self):
        if self.probe >= 0:
            return f"noise probe {self.probe + 1}/2"
        return f"subpass {self.subpass} over {self.rect}"


def fast_temp_dir() -> str:
    """tmpfs when present: subpass EXRs are written and read back once, never kept."""
    shm = "/dev/shm"
    if os.path.isdir(shm) and os.access(shm, os.W_OK):
        return shm
    return tempfile.gettempdir()


def border_rect(scene) -> Tuple[int, int, int, int]:
    """The scene's render border as (x0, y0, x1, y1) pixels, rows top-down; the whole frame if off.

    Blender truncates ``border * size`` in float32 (RE_InitState), and counts rows bottom-up.
    """
    r = scene.render
    w, h = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
    if not r.use_border:
        return 0, 0, w, h
    f32 = np.float32
    x0, x1 = (int(f32(v) * f32(w)) for v in (r.border_min_x, r.border_max_x))
    yb0, yb1 = (int(f32(v) * f32(h)) for v in (r.border_min_y, r.border_max_y))
    x0, x1 = max(0, min(x0, w)), max(0, min(x1, w))
    yb0, yb1 = max(0, min(yb0, h)), max(0, min(yb1, h))
    if x1 <= x0 or yb1 <= yb0:
        raise RenderError(
            f"render border ({r.border_min_x:.4g}..{r.border_max_x:.4g}, "
            f"{r.border_min_y:.4g}..{r.border_max_y:.4g}) covers no pixel at {w}x{h}"
        )
    return x0, h - yb1, x1, h - yb0


def check_engine(scene) -> None:
    """Refuse a scene set to another render engine, saying how to switch.

    Refused rather than switched to Cycles in memory: the add-on's panel shows only under
    Cycles (``panels._CyclesOnly``) and never changes the engine, and a scene set up for EEVEE
    or Workbench (their own light, material and world settings) would silently render as
    something its author never looked at."""
    if scene.render.engine != "CYCLES":
        raise RenderError(f"scene {scene.name!r} renders with {scene.render.engine!r}; Custom Sampling "
                          f"renders with Cycles: set Render Properties > Render Engine to Cycles "
                          f"(scene.render.engine = 'CYCLES')")


def check_render_size(scene) -> None:
    r = scene.render
    w, h = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
    if w < 1 or h < 1:
        raise RenderError(f"render size {w}x{h} ({r.resolution_x}x{r.resolution_y} at "
                          f"{r.resolution_percentage}%) has no pixels")


def check_scene(scene) -> None:
    check_engine(scene)
    cam = scene.camera
    if cam is None:
        raise RenderError(f"scene {scene.name!r} has no active camera")
    if cam.type != "CAMERA":
        raise RenderError(f"active camera {cam.name!r} is a {cam.type!r} object, not a camera")
    if cam.data.type not in ("PERSP", "ORTHO"):
        raise RenderError(
            f"camera {cam.name!r} is {cam.data.type!r}; subpixel shifts need a perspective or "
            "orthographic camera (panoramic and custom cameras have no planar pixel grid)"
        )
    check_render_size(scene)


def apply_point_sampling(scene, adaptive_sampling: bool = False) -> None:
    """Settings every point-sampled render shares (camera-shift subpasses and OSL slots): a point
    filter, no work the single-layer EXR does not keep, and persistent data across renders."""
    r, c = scene.render, scene.cycles
    c.pixel_filter_type = "GAUSSIAN"
    c.filter_width = POINT_FILTER_WIDTH
    c.use_adaptive_sampling = adaptive_sampling
    c.use_denoising = False
    c.time_limit = 0.0  # a time limit would cut subpasses short by different sample counts
    for layer in scene.view_layers:
        layer.cycles.use_denoising = False
        # Cycles computes every enabled pass for every sample; the EXR keeps Combined only.
        for owner, attrs in ((layer, view_layer_pass_attrs(layer)),
                             (layer.cycles, view_layer_cycles_pass_attrs(layer))):
            for attr in attrs:
                if getattr(owner, attr):
                    setattr(owner, attr, False)
    r.use_persistent_data = True
    r.use_compositing = False
    r.use_sequencer = False
    r.use_single_layer = True  # only the active view layer, as the EXR holds one layer
    r.use_multiview = False
    r.use_stamp = False  # stamp burns text into the pixels
    r.use_file_extension = False
    im = r.image_settings
    if hasattr(im, "media_type"):  # Blender 5.0+
        im.media_type = "IMAGE"
    im.file_format = "OPEN_EXR"
    im.color_depth = "32"
    im.exr_codec = "NONE"
    im.color_mode = "RGBA"
    im.color_management = "FOLLOW_SCENE"


class SubpassRender:
    """One frame: apply point-sampling settings, render or load each subpass, reconstruct.

    Use inside ``with``; then loop ``task = next_task()`` until None, and per task either
    ``load_task(task)`` when ``task_cached(task)``, or ``prepare_task(task)``, a Cycles render and
    ``collect_task(task)``; then ``finish()``.  ``task_cached`` reads and checks the cached image
    (a damaged one is noted in ``notes`` and rendered again), ``load_task`` adds it.  The per-subpass methods ``pending()``,
    ``is_cached(k)``, ``load_cached(k)``, ``prepare(k)`` and ``collect(k)`` are the same protocol
    for whole subpasses.
    """

    def __init__(self, scene, settings: SamplingSettings, *, cache_dir=None, pattern_cache_dir=None,
                 temp_dir=None, progress: Optional[Callable[[Progress], None]] = None,
                 cancel: Optional[Callable[[], bool]] = None, refilter_only: bool = False,
                 frame: Optional[int] = None, offsets=None,
                 on_subpass: Optional[Callable[[int, np.ndarray], None]] = None,
                 noise_probe: bool = False):
        check_scene(scene)
        self.scene = scene
        self.settings = settings
        self.requested_samples = settings.samples
        self.filter = settings.make_filter()
        # Explicit offsets (tests, per-pixel patterns) bypass the pattern registry.
        self.offsets = np.asarray(settings.offsets(pattern_cache_dir) if offsets is None else offsets,
                                  dtype=np.float64).reshape(-1, 2)
        if len(self.offsets) != settings.subpasses:
            raise RenderError(f"{len(self.offsets)} offsets given for {settings.subpasses} subpasses")
        self.progress = progress
        self.on_subpass = on_subpass  # sees every subpass image (comparisons, adaptive passes)
        self.cancel = cancel or (lambda: False)
        self.temp_dir = Path(temp_dir or fast_temp_dir())
        self.frame = scene.frame_current if frame is None else int(frame)
        r = scene.render
        # The user's own border choices; the renderer overrides both while subpasses render.
        self.user_border = r.use_border
        self.user_crop = r.use_crop_to_border
        self.width, self.height = effective_resolution(r.resolution_x, r.resolution_y,
                                                       r.resolution_percentage)
        self.border = border_rect(scene)
        # Render a margin around a border so pixels at its edge see all their neighbours.
        m = self.margin = max(MIN_BORDER_MARGIN, math.ceil(self.filter.radius))
        bx0, by0, bx1, by1 = self.border
        self.rect = (max(0, bx0 - m), max(0, by0 - m), min(self.width, bx1 + m), min(self.height, by1 + m))
        x0, y0, x1, y1 = self.rect
        self.accumulator = Accumulator(y1 - y0, x1 - x0, 4, self.filter, negative=settings.negative,
                                       alpha_channel=3)
        self.cache_dir = cache_dir
        self.cache_entry = None
        self.refilter_only = refilter_only
        self.noise_probe = bool(noise_probe)
        self.noise_free: Optional[bool] = None  # the probe's verdict; None when it did not run
        self.notes: List[str] = []
        self.done: List[int] = []
        self.rendered = 0
        self.cached = 0
        self.timings = {"cycles": 0.0, "exr_read": 0.0, "reconstruct": 0.0, "cache": 0.0, "probe": 0.0}
        self._render_seconds: List[float] = []
        self._guard = SceneStateGuard(scene)
        self._t0 = None
        self._tag = f"cs_{os.getpid()}_{id(self):x}"
        self._fingerprint: Optional[str] = None
        self._probe_todo: List[int] = []
        self._probe_images: List[np.ndarray] = []
        self._probe_gift = None  # (path, image): probe render 1, which is subpass 0 at N = 1
        self._fetched = None  # (task, image): what task_cached read, for load_task to add
        self._border_set = None

    def __repr__(self):
        return (f"{type(self).__name__}({self.scene.name!r}, frame={self.frame}, "
                f"{self.width}x{self.height}, K={self.settings.subpasses}, N={self.settings.samples}, "
                f"done={len(self.done)})")

    # -- set-up and tear-down -------------------------------------------------------------
    def fingerprint(self) -> str:
        """The scene's hash, taken once (before any setting is overridden)."""
        if self._fingerprint is None:
            self._fingerprint = scene_fingerprint(self.scene)
        return self._fingerprint

    def _cache_fields(self) -> dict:
        s = self.settings
        return {
            "scene": self.fingerprint(),
            "frame": self.frame,
            "size": [self.width, self.height],
            "rect": list(self.rect),
            "pattern": s.pattern, "pattern_params": dict(sorted(s.pattern_params.items())),
            "seed": s.seed, "samples": s.samples, "adaptive": s.adaptive_sampling,
        }

    def __enter__(self):
        self._guard.__enter__()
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
            if not self._probe_todo:
                self._open_cache()
        except BaseException:
            self._remove_temp()
            self._guard.__exit__(None, None, None)
            raise
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, exc_type, exc, tb):
        self._remove_temp()
        return self._guard.__exit__(exc_type, exc, tb)

    def _open_cache(self) -> None:
        if self.cache_dir is not None:
            self.cache_entry = SubpassCache(self.cache_dir).entry(self._cache_fields())
        if self.refilter_only:
            self._check_refilter()

    def _check_refilter(self) -> None:
        missing = [k for k in range(self.settings.subpasses) if not self.is_cached(k)]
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

    def _apply_fixed_settings(self) -> None:
        c = self.scene.cycles
        self._base_shift = (self.scene.camera.data.shift_x, self.scene.camera.data.shift_y)
        self._user_seed = c.seed
        apply_point_sampling(self.scene, adaptive_sampling=self.settings.adaptive_sampling)
        self._apply_samples()
        self._set_border(self.rect)

    def _apply_samples(self, subset: Optional[int] = None) -> None:
        s, c = self.settings, self.scene.cycles
        n = s.samples if subset is None else subset
        if "use_sample_subset" in c.bl_rna.properties:
            c.samples = s.subpasses * n
            c.use_sample_subset = True
            c.sample_subset_length = n
        else:
            # Blender < 3.5 has no subsets: there, samples counts from sample_offset.
            c.samples = n

    def _set_border(self, rect) -> None:
        """Render ``rect`` (frame pixels) and crop to it; the whole frame without a border."""
        if rect == self._border_set:
            return
        r = self.scene.render
        x0, y0, x1, y1 = rect
        if (x0, y0, x1, y1) == (0, 0, self.width, self.height):
            r.use_border = False
        else:
            # +0.25 px so Blender's float32 truncation lands exactly on the intended pixel.
            r.use_border = True
            r.use_crop_to_border = True
            r.border_min_x = (x0 + 0.25) / self.width
            r.border_max_x = (x1 + 0.25) / self.width
            r.border_min_y = (self.height - y1 + 0.25) / self.height
            r.border_max_y = (self.height - y0 + 0.25) / self.height
        self._border_set = tuple(rect)

    def _temp_path(self, k: int) -> Path:
        return self.temp_dir / f"{self._tag}_{k:05d}.exr"

    def _probe_path(self, i: int) -> Path:
        return self.temp_dir / f"{self._tag}_probe{i}.exr"

    def _remove_temp(self) -> None:
        paths = [self._temp_path(k) for k in range(self.settings.subpasses)]
        for p in paths + [self._probe_path(0), self._probe_path(1)]:
            if p.exists():
                p.unlink()

    # -- noise probe --------------------------------------------------------------------
    def _probe_key(self) -> str:
        blob = json.dumps({"scene": self.fingerprint(), "frame": self.frame, "rect": list(self.rect),
                           "size": [self.width, self.height], "version": 1}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:32]

    def _probe_memo_path(self) -> Optional[Path]:
        return None if self.cache_dir is None else Path(self.cache_dir).expanduser() / PROBE_MEMO

    def _read_probe_memo(self) -> Optional[bool]:
        path = self._probe_memo_path()
        if path is None or not path.is_file():
            return None
        try:
            memo = json.loads(path.read_text())
        except (OSError, ValueError):
            return None  # a damaged memo only costs a new probe
        value = memo.get(self._probe_key()) if isinstance(memo, dict) else None
        return value if isinstance(value, bool) else None

    def _write_probe_memo(self, noise_free: bool) -> None:
        path = self._probe_memo_path()
        if path is None:
            return
        exr_io.make_dirs(path.parent, "the subpass cache folder")
        memo = {}
        if path.is_file():
            try:
                memo = json.loads(path.read_text())
            except (OSError, ValueError):
                memo = {}
        if not isinstance(memo, dict):
            memo = {}
        memo[self._probe_key()] = bool(noise_free)
        exr_io.write_atomic(path, json.dumps(memo, indent=1, sort_keys=True), what="the noise-probe memo")

    def _start_probe(self) -> None:
        if not self.noise_probe or self.settings.samples == 1:
            return
        if "use_sample_subset" not in self.scene.cycles.bl_rna.properties:
            return  # the probe needs sample subsets to reproduce subpass 0
        known = self._read_probe_memo()
        if known is not None:
            self._set_noise_free(known)
        elif not self.refilter_only:  # re-filtering never renders, not even a probe
            self._probe_todo = [0, 1]

    def _set_noise_free(self, noise_free: bool) -> None:
        self.noise_free = noise_free
        if noise_free:
            self.settings = dataclasses.replace(self.settings, samples=1)
            self._apply_samples()
            if NOISE_FREE_NOTE not in self.notes:
                self.notes.append(NOISE_FREE_NOTE)

    def _prepare_probe(self, task: Task) -> Path:
        c = self.scene.cycles
        self._apply_samples(subset=1)
        self._set_camera(0)
        self._set_border(task.rect)
        c.sample_offset = 0
        # Sample 0 sits at the pixel centre under every seed: only the random numbers differ.
        c.seed = self._user_seed if task.probe == 0 else (self._user_seed + 1) % (2**31 - 1)
        path = self._probe_path(task.probe)
        self.scene.render.filepath = str(path)
        self._render_started = time.perf_counter()
        return path

    def _collect_probe(self, task: Task) -> None:
        path = self._probe_path(task.probe)
        image = self._read(path, task)
        self.timings["probe"] += time.perf_counter() - self._render_started
        self._probe_todo.remove(task.probe)
        self._probe_images.append(image)
        if self._probe_todo:
            return
        self.scene.cycles.seed = self._user_seed
        a, b = self._probe_images
        self._probe_images = []
        noise_free = bool(np.array_equal(a, b))
        self._probe_path(1).unlink()
        self._set_noise_free(noise_free)
        if not noise_free:
            self._apply_samples()
            self._probe_path(0).unlink()
        else:
            self._probe_gift = (self._probe_path(0), a)
        self._write_probe_memo(noise_free)
        self._open_cache()

    # -- tasks ----------------------------------------------------------------------------
    def next_task(self) -> Optional[Task]:
        """The next render to do or load, or None when every subpass is in."""
        if self._probe_todo:
            return Task(0, self.rect, probe=self._probe_todo[0])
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
        return self.cache_entry.load(k, self.offsets[k])[:, :, :4]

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
        if self._is_gift(task):
            path, image = self._probe_gift
            self._probe_gift = None
            self._store(task, path)
            path.unlink()
            self.rendered += 1
            self._deliver(task, image)
            self._report(from_cache=False)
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
        self._add(task.subpass, image)
        self.cached += 1
        self._report(from_cache=True)

    def prepare_task(self, task: Task) -> Path:
        if task.probe >= 0:
            return self._prepare_probe(task)
        return self.prepare(task.subpass, task.rect)

    def collect_task(self, task: Task) -> None:
        if task.probe >= 0:
            self._collect_probe(task)
            return
        self.collect(task.subpass, task.rect)

    # -- per subpass ----------------------------------------------------------------------
    def pending(self) -> List[int]:
        return [k for k in range(self.settings.subpasses) if k not in self.done]

    def is_cached(self, k: int) -> bool:
        return self.cache_entry is not None and self.cache_entry.has(k, self.offsets[k])

    def check_cancel(self) -> None:
        if self.cancel():
            raise RenderCancelled(f"cancelled after {len(self.done)} of {self.settings.subpasses} subpasses")

    def load_cached(self, k: int) -> None:
        t = time.perf_counter()
        image = self.cache_entry.load(k, self.offsets[k])[:, :, :4]
        self.timings["cache"] += time.perf_counter() - t
        self._add_cached(Task(k, self.rect), image)

    def _set_camera(self, k: int) -> None:
        r = self.scene.render
        cam = self.scene.camera.data
        dx, dy = offset_to_shift(self.offsets[k], self.width, self.height,
                                 r.pixel_aspect_x, r.pixel_aspect_y, cam.sensor_fit)
        cam.shift_x = self._base_shift[0] + dx
        cam.shift_y = self._base_shift[1] + dy

    def prepare(self, k: int, rect=None) -> Path:
        """Set camera shift, sample subset, border and output path for subpass k; return the EXR path."""
        self._set_camera(k)
        self._set_border(self.rect if rect is None else tuple(rect))
        self.scene.cycles.sample_offset = k * self.settings.samples
        path = self._temp_path(k)
        self.scene.render.filepath = str(path)
        self._render_started = time.perf_counter()
        return path

    def _read(self, path: Path, task: Task) -> np.ndarray:
        if not path.exists():
            raise RenderError(f"Cycles wrote no image for {task} (expected {str(path)!r})")
        t = time.perf_counter()
        image, _, _ = exr_io.read_exr(path)
        self.timings["exr_read"] += time.perf_counter() - t
        x0, y0, x1, y1 = task.rect
        if image.shape[:2] != (y1 - y0, x1 - x0) or image.shape[2] < 4:
            raise RenderError(
                f"{task} came back {image.shape[1]}x{image.shape[0]}x{image.shape[2]}, "
                f"expected {x1 - x0}x{y1 - y0} RGBA"
            )
        return image[:, :, :4]

    def collect(self, k: int, rect=None) -> None:
        """Read the EXR Cycles just wrote for subpass k, cache it, and add it."""
        now = time.perf_counter()
        self._render_seconds.append(now - self._render_started)
        self.timings["cycles"] += now - self._render_started
        task = Task(k, self.rect if rect is None else tuple(rect))
        path = self._temp_path(k)
        image = self._read(path, task)
        self._store(task, path)
        path.unlink()
        self.rendered += 1
        self._deliver(task, image)
        self._report(from_cache=False)

    def _store(self, task: Task, path: Path) -> None:
        if self.cache_entry is not None:
            t = time.perf_counter()
            self.cache_entry.store_file(task.subpass, self.offsets[task.subpass], path)
            self.timings["cache"] += time.perf_counter() - t

    def _deliver(self, task: Task, image: np.ndarray) -> None:
        self._add(task.subpass, image)

    def _add(self, k: int, image: np.ndarray) -> None:
        if self.on_subpass is not None:
            self.on_subpass(k, image)
        t = time.perf_counter()
        self.accumulator.add(image, tuple(self.offsets[k]))
        self.timings["reconstruct"] += time.perf_counter() - t
        self.done.append(k)

    def _report(self, from_cache: bool) -> None:
        if self.progress is None:
            return
        elapsed = time.perf_counter() - self._t0
        left = [k for k in self.pending() if not self.is_cached(k)]
        mean = (sum(self._render_seconds) / len(self._render_seconds)) if self._render_seconds else 0.0
        self.progress(Progress(len(self.done), self.settings.subpasses, elapsed, mean * len(left),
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

    def _crop(self, full: np.ndarray, fill=0) -> np.ndarray:
        x0, y0, x1, y1 = self.rect
        bx0, by0, bx1, by1 = self.border
        pixels = full[by0 - y0:by1 - y0, bx0 - x0:bx1 - x0]
        if self.user_border and not self.user_crop:
            canvas = np.full((self.height, self.width) + full.shape[2:], fill, full.dtype)
            canvas[by0:by1, bx0:bx1] = pixels
            pixels = canvas
        return np.ascontiguousarray(pixels)

    def finish(self) -> RenderOutput:
        t = time.perf_counter()
        full = self._final_image()
        self.timings["reconstruct"] += time.perf_counter() - t
        pixels = self._crop(full)
        counts = self._subpass_counts()
        if counts is not None:
            counts = self._crop(counts)
        acc = self.accumulator
        stats = {
            "nonfinite_samples": int(acc.nonfinite_count),
            "guard_pixels": int(acc.guard_count),
            "clamped": int(acc.clamp_count),
            "uncovered_pixels": int(acc.uncovered_count),  # no sample reached them: they are 0
        }
        metadata = {
            **self.settings.to_metadata(),
            "addon_version": __version__,
            "blender_version": bpy.app.version_string,
            "frame": self.frame,
            "render_seconds": round(time.perf_counter() - self._t0, 4),
            "subpasses_rendered": self.rendered,
            "subpasses_cached": self.cached,
            "border": list(self.border) if self.user_border else None,
            **stats,
        }
        if self.noise_probe:
            metadata["noise_free"] = self.noise_free
            metadata["requested_samples_per_subpass"] = self.requested_samples
        metadata.update(self._extra_metadata())
        if self.notes:
            metadata["notes"] = list(self.notes)
        return RenderOutput(pixels, metadata, self.rendered, self.cached,
                            dict(self.timings), stats, list(self.notes), counts)


def effective_settings(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False):
    """The settings a render would really use: N = 1 where a cached noise probe said so."""
    if not noise_probe or settings.samples == 1 or cache_dir is None:
        return settings
    job = SubpassRender(scene, settings, cache_dir=cache_dir, noise_probe=True)
    if job._read_probe_memo():
        return dataclasses.replace(settings, samples=1)
    return settings


def missing_subpasses(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False) -> List[int]:
    """Indices of the subpasses a re-filter would still have to render (the scene is untouched)."""
    settings = effective_settings(scene, settings, cache_dir, noise_probe)
    job = SubpassRender(scene, settings, cache_dir=cache_dir)
    job.cache_entry = SubpassCache(cache_dir).entry(job._cache_fields())
    return [k for k in range(settings.subpasses) if not job.is_cached(k)]


@dataclass(frozen=True)
class CacheReport:
    """What a render with these settings would take from the cache (uniform renders)."""

    cached: int
    total: int
    pattern: str
    progressive: bool  # nested: subpass k is the same whatever K, so raising K reuses the first K
    stale: int  # cached subpasses of another K whose offsets no longer match

    @property
    def to_render(self) -> int:
        return self.total - self.cached

    def message(self) -> str:
        if self.cached == self.total:
            return f"all {self.total} subpasses cached: filter changes re-filter without rendering"
        if not self.progressive and self.stale:
            return (f"pattern {self.pattern!r} is not progressive: its offsets change with the number "
                    f"of subpasses, so all {self.total} subpasses are rendered again "
                    f"({self.stale} cached ones were for another count)")
        if self.cached:
            return f"{self.cached} of {self.total} subpasses cached; rendering the other {self.to_render}"
        if not self.progressive:
            return (f"pattern {self.pattern!r} is not progressive: changing the number of subpasses "
                    "later re-renders all of them")
        return "nothing cached yet; raising the subpass count later renders only the new subpasses"


def cache_report(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False) -> CacheReport:
    """Which subpasses of ``settings`` are cached (the scene is untouched)."""
    from ..core import patterns

    settings = effective_settings(scene, settings, cache_dir, noise_probe)
    job = SubpassRender(scene, settings, cache_dir=cache_dir)
    entry = SubpassCache(cache_dir).entry(job._cache_fields()) if cache_dir is not None else None
    cached = [k for k in range(settings.subpasses) if entry is not None and entry.has(k, job.offsets[k])]
    stale = 0
    if entry is not None:
        stale = sum(1 for k in entry.available()
                    if k < settings.subpasses and not entry.has(k, job.offsets[k]))
    nested = bool(getattr(patterns.PATTERNS[settings.pattern], "nested", False))
    return CacheReport(len(cached), settings.subpasses, settings.pattern, nested, stale)


def make_job(scene, settings: SamplingSettings, adaptive=None, **kwargs) -> SubpassRender:
    """A uniform ``SubpassRender``, or an ``AdaptiveRender`` when ``adaptive`` settings are given."""
    if adaptive is None:
        return SubpassRender(scene, settings, **kwargs)
    from .adaptive_renderer import AdaptiveRender

    return AdaptiveRender(scene, settings, adaptive, **kwargs)


def run_blocking(job: SubpassRender) -> RenderOutput:
    """Drive an entered job to the end with blocking Cycles renders."""
    while True:
        task = job.next_task()
        if task is None:
            return job.finish()
        job.check_cancel()
        if job.task_cached(task):
            job.load_task(task)
            continue
        if job.refilter_only:
            raise RenderError(f"{task} is not cached")
        job.prepare_task(task)
        bpy.ops.render.render(write_still=True)
        job.collect_task(task)


def render_blocking(scene, settings: SamplingSettings, adaptive=None, **kwargs) -> RenderOutput:
    """Render (or load from cache) every subpass of the current frame with blocking renders.

    ``adaptive`` (an ``AdaptiveSettings``) renders later subpasses only where tiles need them.
    """
    with make_job(scene, settings, adaptive, **kwargs) as job:
        return run_blocking(job)
