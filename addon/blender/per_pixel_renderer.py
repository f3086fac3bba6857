"""Renders whose offsets vary from pixel to pixel, through the OSL offset camera (osl_camera.py).

Two ways to drive it, both ending in ``PerPixelAccumulator``:

* ``render_camera_mode``: one Cycles render per slot k (K renders), each reading slot k's
  (H, W, 2) offsets from its own EXR.  Sample subsets (``samples = K·N``, ``sample_offset = k·N``)
  decorrelate the slots exactly as the camera-shift subpasses do.
* ``render_atlas``: G slots side by side in one render G·W wide (slot g, pixel i -> render column
  g·W + i), so K slots cost ceil(K / G) renders and the per-render fixed cost is paid once per
  group.  Slots in one render have independent noise because Cycles seeds by pixel; groups use
  sample subsets.

Every scene setting touched is restored: ``SceneStateGuard`` for the sampling/output settings,
``OffsetCamera`` for the camera, and ``_ResolutionGuard`` for the render size the atlas changes.
"""
from __future__ import annotations

import os
import time
import uuid
from pathlib import Path
from typing import Optional

import numpy as np

import bpy

from .. import __version__
from ..core import exr_io
from ..core import image_plane_patterns as ipp
from ..core.camera_shift import effective_resolution
from ..core.reconstruct_per_pixel import PerPixelAccumulator
from ..core.settings import SamplingSettings
from .osl_camera import (OffsetCamera, custom_camera_unavailable, tiled_shader_source,
                         write_offsets_exr)
from .scene_state import SceneStateGuard
from .subpass_renderer import (Progress, RenderCancelled, RenderError, RenderOutput,
                               apply_point_sampling, fast_temp_dir)

# Bounds the atlas render: G·W·H·4 floats for Cycles' film plus our copy, ~64 MB at this size.
DEFAULT_ATLAS_PIXELS = 1 << 22


class _ResolutionGuard:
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


def mode_unavailable_reason(scene=None) -> Optional[str]:
    return custom_camera_unavailable()


def _check(scene) -> None:
    reason = custom_camera_unavailable()
    if reason:
        raise RenderError(reason)
    if scene.render.engine != "CYCLES":
        raise RenderError(f"render engine is {scene.render.engine!r}; Custom Sampling needs 'CYCLES'")
    if scene.camera is None or scene.camera.type != "CAMERA":
        raise RenderError(f"scene {scene.name!r} has no active camera object")
    if scene.render.use_border:
        raise RenderError("render border (render.use_border=True) is not supported in the "
                          "camera and atlas modes; use mode 'shift'")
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


def _render_to(scene, path: Path) -> np.ndarray:
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    if not path.exists():
        raise RenderError(f"Cycles wrote no image (expected {str(path)!r})")
    image, _, _ = exr_io.read_exr(path)
    path.unlink()
    return image[:, :, :4]


def _run(scene, settings: SamplingSettings, offsets, group: int, temp_dir, progress, on_slot,
         cancel=None, frame=None):
    _check(scene)
    r = scene.render
    W, H = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
    K, N = settings.subpasses, settings.samples
    if offsets is None:
        offsets = slot_offsets(settings, W, H)
    if not isinstance(offsets, ipp.TiledOffsets):
        offsets = np.asarray(offsets, dtype=np.float64)
    if tuple(offsets.shape) != (K, H, W, 2):
        raise ValueError(f"offsets shape {offsets.shape} must be {(K, H, W, 2)}")
    G = max(1, min(int(group), K))
    renders = -(-K // G)
    # Balance the groups (16 slots at a limit of 13: 2 x 8, not 13 + 3 padded to 13).
    G = -(-K // renders)
    tmp = Path(temp_dir or fast_temp_dir())
    tag = f"cs_pp_{os.getpid()}_{uuid.uuid4().hex[:8]}"
    acc = PerPixelAccumulator(H, W, 4, settings.make_filter(), settings.negative, alpha_channel=3)
    timings = {"cycles": 0.0, "reconstruct": 0.0, "offsets": 0.0}
    t0 = time.perf_counter()
    first_path = tmp / f"{tag}_off_0.exr"
    try:
        return _render_slots(scene, settings, offsets, G, renders, tmp, tag, acc, timings, t0,
                             progress, on_slot, cancel, first_path, W, H, K, N, frame)
    finally:
        for p in tmp.glob(f"{tag}_*.exr"):
            p.unlink()


def _render_slots(scene, settings, offsets, G, renders, tmp, tag, acc, timings, t0, progress,
                  on_slot, cancel, first_path, W, H, K, N, frame):
    r = scene.render
    with SceneStateGuard(scene), _ResolutionGuard(scene):
        if frame is not None and int(frame) != scene.frame_current:
            scene.frame_set(int(frame))  # the guard puts the user's frame back
        _apply_point_sampling(scene, settings)
        c = scene.cycles
        c.samples = renders * N
        c.use_sample_subset = True
        c.sample_subset_length = N
        if G > 1:
            r.resolution_percentage = 100
            r.resolution_x, r.resolution_y = G * W, H
        # Tiled offsets are compiled into the shader (no texture lookup per ray, see
        # osl_camera); any other offset map goes through an EXR texture.
        tiled = isinstance(offsets, ipp.TiledOffsets)
        write_offsets_exr(first_path, np.zeros((H, W * G, 2)) + 0.5)
        with OffsetCamera(scene, first_path, W, G * W) as camera:
            cam = scene.camera.data
            for j in range(renders):
                if cancel is not None and cancel():
                    raise RenderCancelled(f"cancelled after {j} of {renders} renders")
                ks = list(range(j * G, min(K, (j + 1) * G)))
                t = time.perf_counter()
                if tiled:
                    bank = offsets.bank[:, ks].transpose(1, 0, 2, 3, 4)  # (G, tiles, T, T, 2)
                    camera.set_source(tiled_shader_source(bank, offsets.choice, offsets.shift))
                else:
                    atlas = np.full((H, G * W, 2), 0.5)
                    for g, k in enumerate(ks):
                        atlas[:, g * W:(g + 1) * W] = offsets[k]
                    # A new file name per render: OIIO's texture cache keys on the name.
                    opath = tmp / f"{tag}_off_{j + 1}.exr"
                    write_offsets_exr(opath, atlas)
                    cam.cycles_custom["offsets"] = str(opath)
                    cam.update_tag()  # an ID property change alone does not re-sync the camera
                c.sample_offset = j * N
                timings["offsets"] += time.perf_counter() - t
                t = time.perf_counter()
                image = _render_to(scene, tmp / f"{tag}_img_{j}.exr")
                timings["cycles"] += time.perf_counter() - t
                if not tiled:
                    opath.unlink()
                if image.shape[:2] != (H, G * W):
                    raise RenderError(f"render came back {image.shape[1]}x{image.shape[0]}, "
                                      f"expected {G * W}x{H}")
                t = time.perf_counter()
                for g, k in enumerate(ks):
                    slot = image[:, g * W:(g + 1) * W]
                    if on_slot is not None:
                        on_slot(k, slot)
                    if tiled:
                        acc.add(slot, offsets.table(k), index=offsets.index_map())
                    else:
                        acc.add(slot, offsets[k])
                timings["reconstruct"] += time.perf_counter() - t
                if progress is not None:
                    el = time.perf_counter() - t0
                    progress(Progress(j + 1, renders, el, el / (j + 1) * (renders - j - 1),
                                      scene.frame_current, False))
    t = time.perf_counter()
    pixels = acc.result()
    timings["reconstruct"] += time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    stats = {"nonfinite_samples": int(acc.nonfinite_count), "guard_pixels": int(acc.guard_count),
             "clamped": int(acc.clamp_count)}
    metadata = {**settings.to_metadata(), "addon_version": __version__,
                "blender_version": bpy.app.version_string,
                "frame": scene.frame_current if frame is None else int(frame),
                "atlas_group": G,
                "cycles_renders": renders, "render_seconds": round(timings["total"], 4), **stats}
    return RenderOutput(pixels, metadata, renders, 0, timings, stats, [])


def render_camera_mode(scene, settings: SamplingSettings, *, offsets=None, temp_dir=None,
                       progress=None, on_slot=None, cancel=None, frame=None,
                       **_ignored) -> RenderOutput:
    """K Cycles renders through the offset camera, slot k at ``offsets[k]`` (K, H, W, 2); by
    default the image-plane version of ``settings.pattern``.  ``on_slot(k, image)`` sees each
    raw slot image (tests, benchmarks)."""
    out = _run(scene, settings, offsets, 1, temp_dir, progress, on_slot, cancel, frame)
    out.metadata["mode"] = "camera"
    return out


def render_atlas(scene, settings: SamplingSettings, *, offsets=None, group: Optional[int] = None,
                 max_pixels: int = DEFAULT_ATLAS_PIXELS, temp_dir=None, progress=None,
                 on_slot=None, cancel=None, frame=None, **_ignored) -> RenderOutput:
    """All K slots in ceil(K / G) renders G·W wide; G defaults to the most slots within
    ``max_pixels`` render pixels (memory bound)."""
    r = scene.render
    W, H = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
    if group is None:
        group = max(1, min(settings.subpasses, max_pixels // max(1, W * H)))
    if isinstance(group, bool) or not isinstance(group, int) or group < 1:
        raise ValueError(f"group={group!r} must be an integer >= 1")
    if group * W > 65536:
        raise ValueError(f"group={group} makes the atlas {group * W} px wide (Blender's limit is 65536)")
    out = _run(scene, settings, offsets, group, temp_dir, progress, on_slot, cancel, frame)
    out.metadata["mode"] = "atlas"
    return out
