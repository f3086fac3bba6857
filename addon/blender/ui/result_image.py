"""The images a render leaves in Blender: "Custom Sampling Result" and "Custom Sampling Subpasses".

Every path that produces a reconstruction (modal render, blocking render, re-filter, live
re-filter) delivers it here: the EXR is written, the float image updated in place (Image Editors
showing it stay on it) and shown, and ``summary`` words the report.
"""
import numpy as np

import bpy

from ...core import error as core_error
from ..output import write_render

RESULT_IMAGE = "Custom Sampling Result"
COUNTS_IMAGE = "Custom Sampling Subpasses"  # adaptive renders: subpasses per pixel, as colours
ERROR_IMAGE = "Custom Sampling Error"  # the Error pass (RGB), where one was asked for


def store_result(pixels: np.ndarray, name: str = RESULT_IMAGE):
    """Put the reconstruction into the float image "Custom Sampling Result" (created or reused)."""
    h, w = pixels.shape[:2]
    img = bpy.data.images.get(name)
    if img is not None and (img.source != "GENERATED" or not img.is_float):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    elif tuple(img.size) != (w, h):
        # Scaling keeps the same datablock, so Image Editors already showing it stay on it.
        img.scale(w, h)
    img.pixels.foreach_set(np.ascontiguousarray(pixels[::-1], np.float32).ravel())
    img.update()
    return img


def show_result(context, img) -> bool:
    """Show ``img`` in an Image Editor: the render view if open, else any; True when shown."""
    wm = context.window_manager
    editors = [(area, area.spaces.active) for win in wm.windows for area in win.screen.areas
               if area.type == "IMAGE_EDITOR"]
    if not editors and context.window is not None and not bpy.app.background:
        try:
            # Opens the render view the way the user's preferences say (new window by default).
            bpy.ops.render.view_show("INVOKE_DEFAULT")
        except RuntimeError:
            pass
        editors = [(area, area.spaces.active) for win in wm.windows for area in win.screen.areas
                   if area.type == "IMAGE_EDITOR"]
    if not editors:
        return False

    def rank(item):
        shown = item[1].image
        return 0 if shown is img else 1 if shown is not None and shown.type == "RENDER_RESULT" else 2

    area, space = min(editors, key=rank)
    space.image = img
    area.tag_redraw()
    return True


def store_counts(counts: np.ndarray, k_max: int):
    """Subpasses per pixel as the colour image "Custom Sampling Subpasses" (dark: few, bright: many)."""
    from ..jobs.adaptive_job import count_colours

    rgba = count_colours(counts, k_max)
    h, w = counts.shape
    img = bpy.data.images.get(COUNTS_IMAGE)
    if img is not None and (img.source != "GENERATED" or not img.is_float or tuple(img.size) != (w, h)):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(COUNTS_IMAGE, w, h, alpha=True, float_buffer=True)
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], np.float32).ravel())
    img.update()
    return img


def deliver(context, result, out_path: str):
    """Save ``result`` (a ``RenderOutput``) as the EXR, into the images, and show it."""
    write_render(out_path, result)
    img = store_result(result.pixels)
    if result.subpass_counts is not None:
        store_counts(result.subpass_counts, int(result.metadata.get("subpasses", 1)))
    error = error_planes(result)
    if error is not None:
        store_result(error, ERROR_IMAGE)
    show_result(context, img)
    return img


def error_planes(result):
    """The Error pass of ``result`` as (H, W, 4) RGBA (alpha 1), or None without one."""
    layer = result.view_layer or "ViewLayer"
    names = [f"{layer}.Error.{c}" for c in "RGB"]
    if not all(n in (result.passes or {}) for n in names):
        return None
    rgb = np.stack([result.passes[n] for n in names], axis=-1)
    return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,), rgb.dtype)], axis=-1)


def summary(result, out_path: str, seconds: float) -> str:
    """The one-line report of a finished render or re-filter, naming the EXR and the images."""
    mode = result.metadata.get("mode", "shift")
    if mode != "shift":
        return (f"Custom Sampling: mode {mode!r}, {result.metadata.get('subpasses', '?')} per-pixel slots in "
                f"{result.rendered} Cycles renders, {seconds:.1f} s; saved {out_path}"
                + "".join(f"; {note}" for note in result.notes))
    what = "renders" if "adaptive" in result.metadata else "subpasses"
    text = (f"Custom Sampling: {result.rendered} {what} rendered, {result.cached} from cache, "
            f"{seconds:.1f} s; saved {out_path}")
    ad = result.metadata.get("adaptive")
    if ad:
        text += (f"; adaptive: {ad['mean_subpasses']:.1f} subpasses per pixel on average "
                 f"({ad['min_subpasses_got']}-{ad['max_subpasses_got']}, image {COUNTS_IMAGE!r})")
    text += core_error.summary(result.metadata).replace(", ", "; ", 1)
    if error_planes(result) is not None:
        text += f" (image {ERROR_IMAGE!r})"
    for note in result.notes:
        text += f"; {note}"
    return text
