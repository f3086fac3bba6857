"""Renders one Cycles subpass per pattern offset and streams each into the accumulator.

Each subpass is a normal Cycles render with the camera shifted by the offset and the pixel filter
narrowed to a point (Gaussian, width 0.01: BOX is forced to 1 px and cannot point-sample).  With
``samples = K·N``, ``use_sample_subset`` and ``sample_offset = k·N`` the K subpasses together are
one continuous Cycles sample sequence, so their noise is decorrelated (same seed without subsets
would repeat the same noise K times).  ``use_persistent_data`` keeps the synced scene and BVH
between subpasses, since only the camera shift changes.

``SubpassRender`` is the engine; ``render_blocking`` drives it with blocking renders (scripts,
background mode) and the add-on's modal operator drives the same object one subpass per timer
tick.  Everything it changes is restored by ``SceneStateGuard``.
"""
from __future__ import annotations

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
from ..core.subpass_cache import CacheError, SubpassCache
from .scene_fingerprint import scene_fingerprint
from .scene_state import SceneStateGuard

# Point sampling: Cycles' Gaussian of width 0.01 has sigma 0.0025 px (DESIGN.md).
POINT_FILTER_WIDTH = 0.01
# Subpasses render this many extra pixels around a border so the filter has its full support.
MIN_BORDER_MARGIN = 4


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


def check_scene(scene) -> None:
    if scene.render.engine != "CYCLES":
        raise RenderError(f"render engine is {scene.render.engine!r}; Custom Sampling needs 'CYCLES'")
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
    r = scene.render
    w, h = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
    if w < 1 or h < 1:
        raise RenderError(f"render size {w}x{h} ({r.resolution_percentage}%) has no pixels")


class SubpassRender:
    """One frame: apply point-sampling settings, render or load each subpass, reconstruct.

    Use inside ``with``; call ``next_index()``/``prepare(k)``/``collect(k)`` per subpass (or
    ``load_cached(k)``), then ``finish()``.
    """

    def __init__(self, scene, settings: SamplingSettings, *, cache_dir=None, pattern_cache_dir=None,
                 temp_dir=None, progress: Optional[Callable[[Progress], None]] = None,
                 cancel: Optional[Callable[[], bool]] = None, refilter_only: bool = False,
                 frame: Optional[int] = None, offsets=None,
                 on_subpass: Optional[Callable[[int, np.ndarray], None]] = None):
        check_scene(scene)
        self.scene = scene
        self.settings = settings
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
        m = max(MIN_BORDER_MARGIN, math.ceil(self.filter.radius))
        bx0, by0, bx1, by1 = self.border
        self.rect = (max(0, bx0 - m), max(0, by0 - m), min(self.width, bx1 + m), min(self.height, by1 + m))
        x0, y0, x1, y1 = self.rect
        self.accumulator = Accumulator(y1 - y0, x1 - x0, 4, self.filter, negative=settings.negative,
                                       alpha_channel=3)
        self.cache_dir = cache_dir
        self.cache_entry = None
        self.refilter_only = refilter_only
        self.done: List[int] = []
        self.rendered = 0
        self.cached = 0
        self.timings = {"cycles": 0.0, "exr_read": 0.0, "reconstruct": 0.0, "cache": 0.0}
        self._render_seconds: List[float] = []
        self._guard = SceneStateGuard(scene)
        self._t0 = None
        self._tag = f"cs_{os.getpid()}_{id(self):x}"

    # -- set-up and tear-down -------------------------------------------------------------
    def _cache_fields(self) -> dict:
        s = self.settings
        return {
            "scene": scene_fingerprint(self.scene),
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
            self._open_cache()
            self._apply_fixed_settings()
        except BaseException:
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
            missing = [k for k in range(self.settings.subpasses) if not self.is_cached(k)]
            if missing:
                where = ("no cache folder was given" if self.cache_entry is None else
                         f"cache {str(self.cache_entry.path)!r} lacks subpasses "
                         f"{missing[:8]}{'...' if len(missing) > 8 else ''} for this scene and settings")
                raise RenderError(f"cannot re-filter without rendering: {where}")

    def _apply_fixed_settings(self) -> None:
        s, r, c = self.settings, self.scene.render, self.scene.cycles
        self._base_shift = (self.scene.camera.data.shift_x, self.scene.camera.data.shift_y)
        c.pixel_filter_type = "GAUSSIAN"
        c.filter_width = POINT_FILTER_WIDTH
        if "use_sample_subset" in c.bl_rna.properties:
            c.samples = s.subpasses * s.samples
            c.use_sample_subset = True
            c.sample_subset_length = s.samples
        else:
            # Blender < 3.5 has no subsets: there, samples counts from sample_offset.
            c.samples = s.samples
        c.use_adaptive_sampling = s.adaptive_sampling
        c.use_denoising = False
        c.time_limit = 0.0  # a time limit would cut subpasses short by different sample counts
        for layer in self.scene.view_layers:
            layer.cycles.use_denoising = False
        r.use_persistent_data = True
        r.use_compositing = False
        r.use_sequencer = False
        r.use_single_layer = True  # only the active view layer, as the EXR holds one layer
        r.use_multiview = False
        r.use_stamp = False  # stamp burns text into the pixels
        r.use_file_extension = False
        x0, y0, x1, y1 = self.rect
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
        im = r.image_settings
        if hasattr(im, "media_type"):  # Blender 5.0+
            im.media_type = "IMAGE"
        im.file_format = "OPEN_EXR"
        im.color_depth = "32"
        im.exr_codec = "NONE"
        im.color_mode = "RGBA"
        im.color_management = "FOLLOW_SCENE"

    def _temp_path(self, k: int) -> Path:
        return self.temp_dir / f"{self._tag}_{k:05d}.exr"

    def _remove_temp(self) -> None:
        for k in range(self.settings.subpasses):
            p = self._temp_path(k)
            if p.exists():
                p.unlink()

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
        image = self.cache_entry.load(k, self.offsets[k])
        self.timings["cache"] += time.perf_counter() - t
        self._add(k, image)
        self.cached += 1
        self._report(from_cache=True)

    def prepare(self, k: int) -> Path:
        """Set camera shift, sample subset and output path for subpass k; return the EXR path."""
        r = self.scene.render
        cam = self.scene.camera.data
        dx, dy = offset_to_shift(self.offsets[k], self.width, self.height,
                                 r.pixel_aspect_x, r.pixel_aspect_y, cam.sensor_fit)
        cam.shift_x = self._base_shift[0] + dx
        cam.shift_y = self._base_shift[1] + dy
        self.scene.cycles.sample_offset = k * self.settings.samples
        path = self._temp_path(k)
        r.filepath = str(path)
        self._render_started = time.perf_counter()
        return path

    def collect(self, k: int) -> None:
        """Read the EXR Cycles just wrote for subpass k, cache it, and add it."""
        now = time.perf_counter()
        self._render_seconds.append(now - self._render_started)
        self.timings["cycles"] += now - self._render_started
        path = self._temp_path(k)
        if not path.exists():
            raise RenderError(f"Cycles wrote no image for subpass {k} (expected {str(path)!r})")
        image, _, _ = exr_io.read_exr(path)
        self.timings["exr_read"] += time.perf_counter() - now
        x0, y0, x1, y1 = self.rect
        if image.shape[:2] != (y1 - y0, x1 - x0) or image.shape[2] < 4:
            raise RenderError(
                f"subpass {k} came back {image.shape[1]}x{image.shape[0]}x{image.shape[2]}, "
                f"expected {x1 - x0}x{y1 - y0} RGBA"
            )
        if self.cache_entry is not None:
            t = time.perf_counter()
            self.cache_entry.store_file(k, self.offsets[k], path)
            self.timings["cache"] += time.perf_counter() - t
        path.unlink()
        self._add(k, image[:, :, :4])
        self.rendered += 1
        self._report(from_cache=False)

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
    def finish(self) -> RenderOutput:
        if self.pending():
            raise RenderError(f"subpasses {self.pending()[:8]} were not rendered")
        t = time.perf_counter()
        full = self.accumulator.result()
        self.timings["reconstruct"] += time.perf_counter() - t
        x0, y0, x1, y1 = self.rect
        bx0, by0, bx1, by1 = self.border
        pixels = full[by0 - y0:by1 - y0, bx0 - x0:bx1 - x0]
        if self.user_border and not self.user_crop:
            canvas = np.zeros((self.height, self.width, 4), np.float32)
            canvas[by0:by1, bx0:bx1] = pixels
            pixels = canvas
        acc = self.accumulator
        stats = {
            "nonfinite_samples": int(acc.nonfinite_count),
            "guard_pixels": int(acc.guard_count),
            "clamped": int(acc.clamp_count),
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
        return RenderOutput(np.ascontiguousarray(pixels), metadata, self.rendered, self.cached,
                            dict(self.timings), stats)


def missing_subpasses(scene, settings: SamplingSettings, cache_dir) -> List[int]:
    """Indices of the subpasses a re-filter would still have to render (the scene is untouched)."""
    job = SubpassRender(scene, settings, cache_dir=cache_dir)
    job.cache_entry = SubpassCache(cache_dir).entry(job._cache_fields())
    return [k for k in range(settings.subpasses) if not job.is_cached(k)]


def render_blocking(scene, settings: SamplingSettings, **kwargs) -> RenderOutput:
    """Render (or load from cache) every subpass of the current frame with blocking renders."""
    with SubpassRender(scene, settings, **kwargs) as job:
        for k in job.pending():
            job.check_cancel()
            if job.is_cached(k):
                job.load_cached(k)
                continue
            if job.refilter_only:
                raise RenderError(f"subpass {k} is not cached")
            job.prepare(k)
            bpy.ops.render.render(write_still=True)
            job.collect(k)
        return job.finish()
