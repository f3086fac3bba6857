"""Renders whose offsets vary from pixel to pixel, through the OSL offset camera (osl_camera.py).

``PerPixelRender`` is the job (the task interface of ``SubpassRender``: blocking through
``run_blocking``, or stepped by the panel's modal operator); three ways to use it, the first two
ending in a per-pixel ``core.film.Film`` (its ``PerPixelAccumulator`` takes each slot as a
``SubpassSample`` whose offset differs from pixel to pixel):

* ``render_camera_mode``: one Cycles render per slot k (K renders), each reading slot k's
  (H, W, 2) offsets (compiled into the shader for tiled offsets, else from an EXR).  Sample subsets (``samples = K·N``, ``sample_offset = k·N``)
  decorrelate the slots exactly as the camera-shift subpasses do.
* ``render_atlas``: G slots side by side in one render G·W wide (slot g, pixel i -> render column
  g·W + i), so K slots cost ceil(K / G) renders and the per-render fixed cost is paid once per
  group.  Slots in one render have independent noise because Cycles seeds by pixel; groups use
  sample subsets.
* ``render_mapped``: one render W wide with K·N samples; each sample takes one of its pixel's K
  offsets from Cycles' lens random number (``osl_camera.SLOT_FROM_SAMPLE``), N samples each, and
  Cycles' film averages them, with no accumulator: the box reconstruction of the K slots, or
  for another non-negative filter its importance-sampled image (each offset moved through the
  filter's inverse CDF; every sample then serves one pixel).

Every scene setting touched is restored: ``SceneStateGuard`` for the sampling/output settings,
``OffsetCamera`` for the camera, and ``_AtlasGuard`` for the render size the atlas changes.
"""
from __future__ import annotations

import os
import time
import uuid
from pathlib import Path
from typing import Optional

import numpy as np

import bpy

from ... import __version__
from ...core import capabilities, exr_io
from ...core import image_plane_patterns as ipp
from ...core.camera_shift import effective_resolution
from ...core.filters import inverse_cdf
from ...core.film import Film, FilmGeometry, SubpassSample
from ...core.settings import SamplingSettings
from ...core.modes import mapped_problem
from ..osl_camera import (MAX_SHADER_CONSTANTS, SHADER_SOURCE, OffsetCamera,
                         custom_camera_unavailable, tiled_shader_constants, tiled_shader_source,
                         write_offsets_exr)
from ..scene_state import SceneStateGuard
from .cycles_setup import PassInfo, apply_point_sampling, check_engine, check_render_size, fast_temp_dir
from .interface import Job, Progress, RenderCancelled, RenderError, RenderOutput, Task
from .subpass_files import TempImages

# Bounds the atlas render: G·W·H·4 floats for Cycles' film plus our copy, ~64 MB at this size.
DEFAULT_ATLAS_PIXELS = 1 << 22


class _AtlasGuard:
    """The render size that the atlas changes, restored on exit.  (Cycles' auto tiling stays
    as the user set it: a 10240 x 480 atlas rendered in 3.24 s tiled and 3.23 s untiled.)"""

    ATTRS = ("resolution_x", "resolution_y", "resolution_percentage")

    def __init__(self, scene):
        self.render = scene.render

    def __enter__(self):
        self._saved = [(a, getattr(self.render, a)) for a in self.ATTRS]
        return self

    def __exit__(self, *exc):
        for a, v in self._saved:
            if getattr(self.render, a) != v:
                setattr(self.render, a, v)
        return False


def _check(scene) -> None:
    reason = custom_camera_unavailable()
    if reason:
        raise RenderError(reason)
    check_engine(scene)
    if scene.camera is None or scene.camera.type != "CAMERA":
        raise RenderError(f"scene {scene.name!r} has no active camera object")
    check_render_size(scene)  # else the offsets' "width=0" would be the message
    if scene.render.use_border:
        raise RenderError("render border (render.use_border=True) is not supported in the "
                          "per-pixel modes (camera, atlas, mapped); use mode 'shift'")
    if scene.cycles.device == "GPU":
        # OSL cameras run on CPU and OptiX only; CUDA/HIP/Metal would silently ignore the shader.
        prefs = bpy.context.preferences.addons.get("cycles")
        backend = getattr(prefs.preferences, "compute_device_type", "NONE") if prefs else "NONE"
        if backend != "OPTIX":
            raise RenderError(f"GPU backend {backend!r} cannot run OSL cameras; use CPU or OPTIX")


def _apply_point_sampling(scene, settings: SamplingSettings) -> None:
    # Adaptive sampling stays off: the slots must keep equal sample counts.
    apply_point_sampling(scene, adaptive_sampling=False)


def slot_offsets(settings: SamplingSettings, width: int, height: int, tile: int = ipp.DEFAULT_TILE,
                 tiles: int = ipp.DEFAULT_TILES) -> ipp.TiledOffsets:
    """(K, H, W, 2) offsets of ``settings.pattern`` as an image-plane pattern, in tiled form
    (``offsets[k]`` is slot k's dense map)."""
    if settings.pattern not in ipp.IMAGE_PLANE_PATTERNS:
        raise RenderError(f"pattern {settings.pattern!r} has no image-plane version; choose one "
                          f"of {list(ipp.IMAGE_PLANE_PATTERNS)}")
    return ipp.tiled_offsets(settings.pattern, width, height, settings.subpasses, settings.seed,
                             tile=tile, tiles=tiles)


class PerPixelRender(Job):
    """One per-pixel render as a job with the task interface of ``SubpassRender`` (``next_task``,
    ``prepare_task``, ``collect_task``, ``finish``), so that ``run_blocking`` and the panel's
    modal operator (progress, Esc) drive both the same way.  Task j is Cycles render j, holding
    slots j*G .. j*G + G - 1 side by side (G = 1: the camera mode).

    ``with PerPixelRender(...) as job:`` sets the scene up (point sampling, sample subsets, the
    atlas size, the offset camera) and restores all of it on exit."""

    refilter_only = False

    def __init__(self, scene, settings: SamplingSettings, *, offsets=None, group: int = 1,
                 temp_dir=None, progress=None, on_slot=None, cancel=None, frame=None,
                 mode: str = "camera"):
        _check(scene)
        # One render holds many slots' samples per pixel; the passes are not carried there.
        PassInfo(scene).refuse(*capabilities.passes_refusal(mode))
        r = scene.render
        W, H = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
        K = settings.subpasses
        if offsets is None:
            offsets = slot_offsets(settings, W, H)
        if not isinstance(offsets, ipp.TiledOffsets):
            offsets = np.asarray(offsets, dtype=np.float64)
        if tuple(offsets.shape) != (K, H, W, 2):
            raise ValueError(f"offsets shape {tuple(offsets.shape)} must be {(K, H, W, 2)}")
        self.mode = mode
        self.warp = None  # mapped: the filter's inverse CDF, None for the plain box
        if self.mapped:
            problem = mapped_problem(settings)
            if problem:
                raise ValueError(problem)
            if on_slot is not None:
                raise ValueError("on_slot: mode 'mapped' has no per-slot images (Cycles averages "
                                 "the slots in its film); use mode 'camera' or 'atlas'")
            group = K  # all slots in the one render's shader
            f = settings.make_filter()
            # Box 0.5 needs no warp: the offset itself is where the film's box wants the sample.
            self.warp = None if (f.name, f.radius) == ("box", 0.5) else inverse_cdf(f)
        G = max(1, min(int(group), K))
        self.renders = -(-K // G)
        # Balance the groups (16 slots at a limit of 13: 2 x 8, not 13 + 3 padded to 13).
        self.group = -(-K // self.renders)
        self.scene, self.settings, self.offsets = scene, settings, offsets
        self.size = (W, H)
        # The atlas puts its G slots side by side; mapped keeps them all in each pixel.
        self.render_width = W if self.mapped else self.group * W
        # Tiled offsets are reconstructed from their table (the filter once per distinct
        # offset) and compiled into the shader (no texture lookup per ray, see osl_camera)
        # unless that makes too big a shader; any other offset map goes through an EXR texture.
        self.compiled = self.tiled and (tiled_shader_constants(self.group, offsets)
                                        <= MAX_SHADER_CONSTANTS)
        if self.mapped and not self.compiled:
            raise ValueError(
                "mode 'mapped' needs tiled offsets compiled into the shader" + (
                    f": {tiled_shader_constants(self.group, offsets)} constants exceed "
                    f"{MAX_SHADER_CONSTANTS}" if self.tiled else " (a dense offset map was given)")
                + "; use mode 'atlas'")
        self.progress, self.on_slot, self.frame = progress, on_slot, frame
        self.cancel = cancel or (lambda: False)
        self.temps = TempImages(temp_dir or fast_temp_dir(), f"cs_pp_{os.getpid()}_{uuid.uuid4().hex[:8]}")
        # The film of the slots (mapped: none, Cycles' own film averages them in each pixel).
        self.film = None if self.mapped else Film(FilmGeometry.whole_frame(W, H), settings.make_filter(),
                                                  settings.negative, per_pixel=True)
        self._image = None  # mapped: the render is the result
        self.notes: list = []  # for the user, as RenderOutput.notes
        self.timings = {"cycles": 0.0, "reconstruct": 0.0, "offsets": 0.0}
        self.done: list = []  # slots reconstructed so far
        self._next = 0
        self._started = None
        self._stack = []

    mapped = property(lambda self: self.mode == "mapped")
    tiled = property(lambda self: isinstance(self.offsets, ipp.TiledOffsets))
    width = property(lambda self: self.size[0])
    height = property(lambda self: self.size[1])

    def __repr__(self):
        return (f"PerPixelRender({self.scene.name!r}, mode={self.mode!r}, {self.settings!r}, "
                f"group={self.group}, renders={self.renders})")

    # -- scene set-up and restore -----------------------------------------------------------
    def __enter__(self):
        try:
            self._enter()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _enter(self):
        scene, r, N = self.scene, self.scene.render, self.settings.samples
        for guard in (SceneStateGuard(scene), _AtlasGuard(scene), self.temps):
            guard.__enter__()
            self._stack.append(guard)
        if self.frame is not None and int(self.frame) != scene.frame_current:
            scene.frame_set(int(self.frame))  # the guard puts the user's frame back
        _apply_point_sampling(scene, self.settings)
        c = scene.cycles
        G, W, H = self.group, self.width, self.height
        # Mapped: one render of all K·N samples (sample_offset 0, a power-of-two block).
        per_render = G * N if self.mapped else N
        c.samples = self.renders * per_render
        c.use_sample_subset = True
        c.sample_subset_length = per_render
        if self.mapped and (c.scrambling_distance < 1.0 or c.auto_scrambling_distance):
            # Tabulated Sobol with a scrambling distance below 1 shares samples between pixels,
            # and then floor(u0 * K) is no longer a permutation in every pixel (measured: 25 % of
            # the pixels kept it at distance 0.2, K = 4).  The guard restores the user's value.
            was = "automatic" if c.auto_scrambling_distance else f"{c.scrambling_distance:g}"
            c.auto_scrambling_distance, c.scrambling_distance = False, 1.0
            self.notes.append(f"scrambling distance {was} set to 1 for this render: mode 'mapped' "
                              f"needs every pixel's own stratified samples")
        if self.render_width != W:
            r.resolution_percentage = 100
            r.resolution_x, r.resolution_y = self.render_width, H
        if self.compiled:
            # Compiled straight away with render 0's offsets: no placeholder texture to write,
            # no texture shader to compile only to replace it.
            first, source = "", self._tiled_source(0)
        else:
            first, source = self._offsets_path(0), SHADER_SOURCE
            write_offsets_exr(first, np.zeros((H, self.render_width, 2)) + 0.5)
        self.camera = OffsetCamera(scene, first, W, self.render_width, source=source)
        self.camera.__enter__()
        self._stack.append(self.camera)
        self._started = time.perf_counter()

    def __exit__(self, exc_type, exc, tb):
        error = None
        while self._stack:
            guard = self._stack.pop()
            try:
                guard.__exit__(None, None, None)
            except Exception as e:  # noqa: BLE001 - restore the rest, then report the first
                error = error or e
        if error is not None and exc_type is None:
            raise error
        return False

    # -- tasks ------------------------------------------------------------------------------
    def next_task(self) -> Optional[Task]:
        return Task(self._next, (0, 0, self.width, self.height)) if self._next < self.renders else None

    def task_cached(self, task: Task) -> bool:
        return False

    def check_cancel(self) -> None:
        if self.cancel():
            raise RenderCancelled(f"cancelled after {self._next} of {self.renders} renders")

    def _slots(self, j: int) -> list:
        return list(range(j * self.group, min(self.settings.subpasses, (j + 1) * self.group)))

    def _offsets_path(self, j: int) -> Path:
        """The offsets texture of render j - 1 (0: the placeholder the camera starts with)."""
        return self.temps.named(f"off_{j}")

    def _image_path(self, j: int) -> Path:
        return self.temps.named(f"img_{j}")

    def _tiled_source(self, j: int) -> str:
        bank = self.offsets.bank[:, self._slots(j)].transpose(1, 0, 2, 3, 4)  # (G, tiles, T, T, 2)
        return tiled_shader_source(bank, self.offsets.choice, self.offsets.shift,
                                   slot_from_sample=self.mapped, warp=self.warp)

    def prepare_task(self, task: Task) -> Path:
        """Point the camera at render j's offsets and sample subset; the image path."""
        j, t = task.subpass, time.perf_counter()
        if self.compiled:
            source = self._tiled_source(j)
            if source != self.camera.source:  # render 0's is compiled already
                self.camera.set_source(source)
        else:
            W, cam = self.width, self.scene.camera.data
            atlas = np.full((self.height, self.render_width, 2), 0.5)
            for g, k in enumerate(self._slots(j)):
                atlas[:, g * W:(g + 1) * W] = self.offsets[k]
            # A new file name per render: OIIO's texture cache keys on the name.
            opath = self._offsets_path(j + 1)
            write_offsets_exr(opath, atlas)
            cam.cycles_custom["offsets"] = str(opath)
            cam.update_tag()  # an ID property change alone does not re-sync the camera
        self.scene.cycles.sample_offset = j * self.settings.samples
        path = self._image_path(j)
        self.scene.render.filepath = str(path)
        self.timings["offsets"] += time.perf_counter() - t
        self._render_t0 = time.perf_counter()
        return path

    def collect_task(self, task: Task) -> None:
        """Read render j, hand each slot to the accumulator, report progress."""
        j = task.subpass
        self.timings["cycles"] += time.perf_counter() - self._render_t0
        path = self._image_path(j)
        if not path.exists():
            raise RenderError(f"Cycles wrote no image (expected {str(path)!r})")
        image = exr_io.read_exr(path)[0][:, :, :4]
        path.unlink()
        self._offsets_path(j + 1).unlink(missing_ok=True)
        W = self.width
        if image.shape[:2] != (self.height, self.render_width):
            raise RenderError(f"render came back {image.shape[1]}x{image.shape[0]}, "
                              f"expected {self.render_width}x{self.height}")
        t = time.perf_counter()
        if self.mapped:  # Cycles' film has averaged the slots: the render is the result
            self._image = image
            self.done.extend(self._slots(j))
        else:
            rect = (0, 0, W, self.height)
            for g, k in enumerate(self._slots(j)):
                slot = image[:, g * W:(g + 1) * W]
                if self.on_slot is not None:
                    self.on_slot(k, slot)
                if self.tiled:
                    sample = SubpassSample(k, self.offsets.table(k), rect, slot, index=self.offsets.index_map())
                else:
                    sample = SubpassSample(k, self.offsets[k], rect, slot)
                self.film.add(sample)
                self.done.append(k)
        self.timings["reconstruct"] += time.perf_counter() - t
        self._next = j + 1
        if self.progress is not None:
            el = time.perf_counter() - self._started
            self.progress(Progress(j + 1, self.renders, el, el / (j + 1) * (self.renders - j - 1),
                                   self.scene.frame_current, False))

    def finish(self) -> RenderOutput:
        if self._next < self.renders:
            raise RenderError(f"finish() after {self._next} of {self.renders} renders")
        t = time.perf_counter()
        scene = self.scene
        if self.mapped:
            pixels, stats = self._mapped_result()
        else:
            result = self.film.result()
            pixels, stats = result.pixels, result.stats
        self.timings["reconstruct"] += time.perf_counter() - t
        self.timings["total"] = time.perf_counter() - self._started
        metadata = {**self.settings.to_metadata(), "addon_version": __version__,
                    "blender_version": bpy.app.version_string, "mode": self.mode,
                    "frame": scene.frame_current if self.frame is None else int(self.frame),
                    # Slots side by side per render (mapped: none, its slots share each pixel).
                    "atlas_group": None if self.mapped else self.group, "cycles_renders": self.renders,
                    "offsets_in_shader": self.compiled,
                    **({"mapped_sampling": "box" if self.warp is None else "filter importance"}
                       if self.mapped else {}),
                    "render_seconds": round(self.timings["total"], 4), **stats}
        if self.notes:
            metadata["notes"] = list(self.notes)
        return RenderOutput(pixels, metadata, self.renders, 0, dict(self.timings), stats, list(self.notes))

    def _mapped_result(self):
        """The film's average as the image.  A non-finite sample cannot be rejected inside the
        film, so a pixel it reached is set to 0 and counted (``uncovered_pixels``), as the
        accumulators do with a pixel left without usable samples."""
        pixels = np.array(self._image, dtype=np.float32)
        bad = ~np.isfinite(pixels).all(axis=-1)
        pixels[bad] = 0.0
        n = int(np.count_nonzero(bad))
        return pixels, {"nonfinite_samples": 0, "guard_pixels": 0, "clamped": 0, "uncovered_pixels": n}


def make_per_pixel_job(scene, settings: SamplingSettings, *, mode: str = "camera", group=None,
             max_pixels: int = DEFAULT_ATLAS_PIXELS, **kw) -> PerPixelRender:
    """The job of mode ``camera`` (one slot per render) or ``atlas`` (G slots per render; G
    defaults to the most slots within ``max_pixels`` render pixels, a memory bound)."""
    if mode in ("camera", "mapped"):
        return PerPixelRender(scene, settings, group=1, mode=mode, **kw)
    if mode != "atlas":
        raise ValueError(f"mode={mode!r} is not a per-pixel mode; choose 'camera', 'atlas' or 'mapped'")
    r = scene.render
    W, H = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
    if group is None:
        group = max(1, min(settings.subpasses, max_pixels // max(1, W * H)))
    if isinstance(group, bool) or not isinstance(group, int) or group < 1:
        raise ValueError(f"group={group!r} must be an integer >= 1")
    if group * W > 65536:
        raise ValueError(f"group={group} makes the atlas {group * W} px wide (Blender's limit is 65536)")
    return PerPixelRender(scene, settings, group=group, mode=mode, **kw)
