"""Cycles' own render with its own pixel filter: the baseline every script compares with.

One function, ``render``, for compare.py, benchmark.py and the bench_*.py scripts: denoiser,
adaptive sampling, time limit, sample subsets, compositing and the border off; 32-bit EXR read
back; every scene setting restored afterwards.

Persistent data is on, as in the subpass renderer, so that neither side pays for a scene re-sync
the other skips (a native render right after a settings change pays a one-off re-sync either
way; the benchmark absorbs it with an untimed render).  Persistent data once returned the
previous image for a render that changed only the sample count, so it is watched:
tests/blender/test_native_render.py checks that a render changing only the samples, the seed, the
camera shift or following a subpass job equals a fresh non-persistent one, and ``render``
itself re-renders without persistent data (and says so on stderr) when an image comes back
bit-identical to the previous native render's although samples, seed, filter, camera, frame or
scene differ.
"""
from __future__ import annotations

import hashlib
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple, Optional, Tuple

import numpy as np

# Cycles' native baselines of the comparisons: (label, Cycles filter type, Cycles width).
BASELINES = (("blackman-harris 1.5", "BLACKMAN_HARRIS", 1.5), ("box", "BOX", 1.0))
# Cycles' own default sampling pattern (properties.py: default=5, "Automatic", blue noise for final
# renders).  The .blend files in blend/ pin Tabulated Sobol, so "Cycles' default" has to be asked for.
DEFAULT_SAMPLING_PATTERN = "AUTOMATIC"


class NativeRender(NamedTuple):
    pixels: np.ndarray  # float32 (H, W, 4), linear, rows top-down
    seconds: float  # the render call: Cycles, including Blender writing the EXR
    io_seconds: float  # the rest: settings, reading the EXR back, restoring the scene


# The previous render's settings key and pixel digest, for the stale-image check.
_previous: dict = {"key": None, "digest": None}
stale_rerenders = 0  # renders done again without persistent data (tests expect none)


def cycles_equivalent(f) -> Optional[Tuple[str, float]]:
    """The native Cycles (filter type, width) whose pixel filter is exactly ``f``, if any."""
    if f.name == "box" and f.radius == 0.5:
        return "BOX", 1.0
    if f.name in ("blackman-harris", "cycles-blackman-harris"):
        return "BLACKMAN_HARRIS", f.radius  # both are zero for |x| >= width
    if f.name == "cycles-gaussian":
        return "GAUSSIAN", f.params["cycles_width"]
    return None


def render(scene, filter_type: str, width: float, samples: int, *, seed: Optional[int] = None,
           adaptive_threshold: Optional[float] = None, sampling_pattern: Optional[str] = None) -> NativeRender:
    """A plain Cycles render of ``scene`` with Cycles' ``filter_type`` of ``width`` at ``samples``
    per pixel; ``seed`` replaces the scene's Cycles seed for this render only.  With
    ``adaptive_threshold``, Cycles' own adaptive sampling is on at that noise threshold (automatic
    minimum samples, ``samples`` the maximum).  ``sampling_pattern`` (a Cycles identifier, e.g.
    ``DEFAULT_SAMPLING_PATTERN``) replaces the scene's for this render only."""
    global stale_rerenders
    key = settings_key(scene, filter_type, width, samples, seed) + (adaptive_threshold, sampling_pattern)
    extra = {} if sampling_pattern is None else {"pattern": sampling_pattern}
    out = _render(scene, filter_type, width, samples, seed, persistent=True, adaptive=adaptive_threshold, **extra)
    digest = _digest(out.pixels)
    if is_stale(_previous["key"], _previous["digest"], key, digest):
        stale_rerenders += 1
        print(f"native render: persistent data returned the previous image for {key}; "
              "rendered again without it", file=sys.stderr, flush=True)
        out = _render(scene, filter_type, width, samples, seed, persistent=False, adaptive=adaptive_threshold,
                      **extra)
        digest = _digest(out.pixels)
    _previous.update(key=key, digest=digest)
    return out


def reset_session(scene, filter_type: str, width: float, *, sampling_pattern: Optional[str] = None) -> None:
    """Start Cycles' persistent state over before a timed native render: a 1-sample render
    without persistent data, then one with (neither is meant to be timed).

    Under Cycles' blue-noise sampling (``AUTOMATIC``, its default) persistent data keeps the
    sequence length of the longest render so far.  Measured on bpy 5.0.1 (dof_subject, 32x24):
    a persistent 64-sample render after a 128-sample one, or after a subpass job whose sample
    subsets reach past 64 (17 x 4 and more; 16 x 4 did not), differed from a fresh 64-sample
    render by up to 9.8 in a pixel, and 62 after 67 by 6.5; Tabulated Sobol was unaffected.
    After this pair, the next persistent render is the fresh image bit for bit and costs what a
    repeated render costs (tests/scripts/test_equal_time.py checks the image)."""
    _render(scene, filter_type, width, 1, None, persistent=False,
            **({} if sampling_pattern is None else {"pattern": sampling_pattern}))
    render(scene, filter_type, width, 1, sampling_pattern=sampling_pattern)


def is_stale(previous_key, previous_digest, key, digest) -> bool:
    """Whether an image looks like the previous one handed back: the same pixels (``digest``)
    for different settings (``key``).  A flat image would match too; it costs one more render."""
    return previous_key is not None and key != previous_key and digest == previous_digest


def settings_key(scene, filter_type: str, width: float, samples: int, seed: Optional[int]) -> tuple:
    """What the render depends on that the scripts change between native renders."""
    cam = scene.camera.data if scene.camera is not None else None
    r = scene.render
    return (scene.name, scene.frame_current, r.resolution_x, r.resolution_y, r.resolution_percentage,
            filter_type, float(width), int(samples), scene.cycles.seed if seed is None else int(seed),
            None if cam is None else (cam.type, cam.shift_x, cam.shift_y))


def _digest(pixels: np.ndarray) -> bytes:
    return hashlib.blake2b(np.ascontiguousarray(pixels).tobytes(), digest_size=16).digest() + repr(
        pixels.shape).encode()


def _render(scene, filter_type, width, samples, seed, persistent: bool, adaptive=None, pattern=None) -> NativeRender:
    import bpy

    from addon.blender.scene_state import SceneStateGuard
    from addon.blender.jobs import fast_temp_dir
    from addon.core import exr_io

    t0 = time.perf_counter()
    tmp = Path(fast_temp_dir()) / f"cs_native_{os.getpid()}.exr"
    with SceneStateGuard(scene):
        c, r = scene.cycles, scene.render
        c.pixel_filter_type, c.filter_width, c.samples = filter_type, width, samples
        if seed is not None:
            c.seed = seed
        if pattern is not None:
            c.sampling_pattern = pattern  # SceneStateGuard restores the scene's
        c.use_sample_subset = False
        c.sample_offset = 0
        c.use_adaptive_sampling = adaptive is not None
        if adaptive is not None:
            c.adaptive_threshold, c.adaptive_min_samples = adaptive, 0
        c.use_denoising = False
        c.time_limit = 0.0
        for layer in scene.view_layers:
            layer.cycles.use_denoising = False
        r.use_persistent_data = persistent
        r.use_compositing = r.use_sequencer = r.use_multiview = r.use_stamp = False
        r.use_single_layer = True
        r.use_border = False
        r.use_file_extension = False
        im = r.image_settings
        if hasattr(im, "media_type"):
            im.media_type = "IMAGE"
        im.file_format, im.color_depth, im.exr_codec, im.color_mode = "OPEN_EXR", "32", "NONE", "RGBA"
        im.color_management = "FOLLOW_SCENE"
        r.filepath = str(tmp)
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        seconds = time.perf_counter() - t
    try:
        pixels = exr_io.read_exr(tmp)[0][..., :4].copy()
    finally:
        if tmp.exists():
            tmp.unlink()
    return NativeRender(pixels, seconds, time.perf_counter() - t0 - seconds)
