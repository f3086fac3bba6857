"""Writing the reconstructed image: EXR (atomic, with metadata), and colour-managed PNG, JPEG
and TIFF images (``core/output_formats.py`` says which extension is which).

A render with passes (``RenderOutput.passes``) is one multilayer EXR per frame with Blender's
``<view layer>.<pass>.<channel>`` names, Combined as ``<view layer>.Combined.R/G/B/A``; without
passes it is the single-layer RGBA EXR it always was (``write_exr``, byte for byte)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np

import bpy

from ..core import exr_io, film, render_log
from ..core.output_formats import FORMATS, JPEG_QUALITY, ImageFormat
from .scene_state import SceneStateGuard


class OutputError(ValueError):
    """An output path that cannot be written; raised before any rendering starts."""


def check_writable(path) -> Path:
    """Fail fast, before minutes of rendering, when the output cannot be written."""
    path = Path(bpy.path.abspath(str(path)))
    folder = path.parent
    if path.is_dir():
        raise OutputError(f"output path {str(path)!r} is a folder, not a file")
    if not folder.is_dir():
        raise OutputError(f"output folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK):
        raise OutputError(f"output folder {str(folder)!r} is not writable")
    return path


def frame_path(path, frame: int, many_frames: bool) -> Path:
    """Blender's convention: a run of '#' becomes the zero-padded frame number."""
    text = str(path)
    if "#" in text:
        start = text.rindex("#")
        end = start
        while end > 0 and text[end - 1] == "#":
            end -= 1
        return Path(text[:end] + str(frame).zfill(start - end + 1) + text[start + 1:])
    if many_frames:
        p = Path(text)
        return p.with_name(f"{p.stem}_{frame:04d}{p.suffix}")
    return Path(text)


def write_exr(path, pixels: np.ndarray, metadata: dict) -> Path:
    return exr_io.write_exr(check_writable(path), pixels, ("R", "G", "B", "A"), metadata, what="the output EXR")


def multilayer_planes(out) -> dict:
    """Every plane of a ``RenderOutput`` with passes, by full name, Combined first."""
    return film.multilayer_planes(out.pixels, out.passes, out.view_layer)


def write_render(path, out) -> Path:
    """The EXR of a ``RenderOutput``: multilayer when it has passes, else ``write_exr``'s."""
    if not out.passes:
        return write_exr(path, out.pixels, out.metadata)
    return exr_io.write_multilayer_exr(check_writable(path), multilayer_planes(out), out.metadata,
                                       header=out.header, what="the output EXR")


def write_output(scene, out, path, fmt: ImageFormat, depth: Optional[str] = None) -> Path:
    """The sink of a frame's result (a ``RenderOutput``): the format its path's extension picked
    (``core/output_formats.FORMATS``).  EXR is written by the add-on, linear and with every pass;
    a display format goes through Blender's image writer (its lines captured), the image only.
    A new format is a row there and a branch here."""
    if fmt.is_exr:
        return write_render(path, out)
    with render_log.captured():
        return write_image(scene, out.pixels, path, fmt, depth)


def write_image(scene, pixels: np.ndarray, path, fmt: ImageFormat, depth: Optional[str] = None,
                what: str = "the output image") -> Path:
    """``pixels`` as a PNG, JPEG or TIFF (``fmt``) through the scene's view transform, look,
    exposure and gamma, like Blender's own save of a render."""
    if fmt.is_exr:
        raise ValueError(f"write_image writes display images, not {fmt.label}")
    path = check_writable(path)
    h, w = pixels.shape[:2]
    image = bpy.data.images.new("Custom Sampling output", w, h, alpha=True, float_buffer=True)
    try:
        # Blender images are stored bottom-up.
        image.pixels.foreach_set(np.ascontiguousarray(pixels[::-1], np.float32).ravel())
        with SceneStateGuard(scene), exr_io.published(path, suffix=path.suffix, what=what) as tmp:
            im = scene.render.image_settings
            if hasattr(im, "media_type"):
                im.media_type = "IMAGE"
            im.file_format = fmt.name
            im.color_mode = fmt.color_mode
            im.color_depth = fmt.depth(depth)
            if fmt.name == "JPEG":
                im.quality = JPEG_QUALITY
            im.color_management = "FOLLOW_SCENE"
            image.save_render(tmp, scene=scene)
    finally:
        bpy.data.images.remove(image)
    return path


def write_png_preview(scene, pixels: np.ndarray, path) -> Path:
    """PNG through the scene's view transform, look, exposure and gamma, like Blender's own save."""
    return write_image(scene, pixels, path, FORMATS[".png"], what="the PNG preview")
