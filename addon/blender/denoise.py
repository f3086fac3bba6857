"""Denoising a reconstructed image with Intel Open Image Denoise, through the Denoise node of
Blender's own compositor, so the add-on ships no denoiser of its own and uses the OIDN build
(and version) that Cycles' own denoiser uses.

How: a temporary scene whose compositor is ``Image`` nodes (our combined, albedo and normal,
float images in bpy.data) -> ``Denoise`` -> the output, rendered with ``bpy.ops.render.render``
and written as a 32-bit EXR to a temporary file that is read back.  A compositor without a
Render Layers node makes Blender skip rendering the scene, so Cycles is never called, and the
user's scene is never touched.  The scene, its node tree and the images are removed afterwards
(and the "Render Result" and "Viewer Node" images, if this render created them): nothing is left in ``bpy.data``.

Blender versions: 4.2 to 4.5 keep the compositor in ``scene.node_tree`` (``use_nodes``, a
Composite node, the Denoise node's ``prefilter``/``use_hdr``/``quality`` properties); 5.0 moved
it to a node group in ``scene.compositing_node_group`` with a Group Output, and the Denoise
node's options became input sockets.  Both are handled; anything else is refused by name.

Render handlers (``render_pre``, ``render_complete``, ...) of other add-ons see this render of
the temporary scene, as they see any compositor-only render.
"""
from __future__ import annotations

import dataclasses
import itertools
import os
import time
from typing import Optional

import numpy as np

import bpy

from ..core import denoising, exr_io, interrupts, render_log
from ..core import error as core_error
from .jobs.cycles_setup import fast_temp_dir, render_layer
from .jobs.interface import RenderCancelled, RenderError, RenderOutput

TEMP_NAME = "Custom Sampling denoise"
# The Denoise node's 'Quality' (4.5+): HIGH is Cycles' own default, and OIDN's.
QUALITY = "HIGH"
QUALITIES = ("HIGH", "BALANCED", "FAST")
# The ensemble's halves only decide the weights: BALANCED took 0.41-0.45 of HIGH's time there, and the
# ensemble's RMSE moved by -2.4 % to +0.2 % (interior, detail, dof_subject at 160x120; docs/denoise.md).
HALF_QUALITY = "BALANCED"
_counter = itertools.count()


class DenoiseError(ValueError):
    """The denoiser cannot run here (Blender version, missing OIDN) or got a bad image."""


def unavailable_reason() -> Optional[str]:
    """Why this Blender cannot denoise through its compositor, or None when it can."""
    version = bpy.app.version
    if version < (4, 2, 0):
        return f"denoising needs Blender 4.2 or newer (this is {bpy.app.version_string})"
    if not hasattr(bpy.types, "CompositorNodeDenoise"):
        return f"Blender {bpy.app.version_string} has no compositor Denoise node"
    scene_type = bpy.types.Scene.bl_rna.properties
    if "compositing_node_group" not in scene_type and "node_tree" not in scene_type:
        return f"Blender {bpy.app.version_string}: no compositor node tree found on the scene"
    return None


def check_available() -> None:
    reason = unavailable_reason()
    if reason:
        raise DenoiseError(reason)


def denoise(image: np.ndarray, albedo: Optional[np.ndarray] = None, normal: Optional[np.ndarray] = None, *,
            prefilter: str = denoising.DEFAULT_PREFILTER, hdr: bool = True, quality: str = QUALITY) -> np.ndarray:
    """The denoised ``image`` (H, W, 4) float32, rows top-down, linear; alpha is passed through.

    ``albedo`` and ``normal`` (H, W, 3) are OIDN's auxiliary images (a normal needs an albedo);
    ``prefilter`` is how OIDN treats them (``denoising.PREFILTERS``).  ``hdr``: the colour is
    scene-linear radiance, not display values in [0, 1].  ``quality``: OIDN's (``QUALITIES``;
    Blender 4.2 has one, whatever is asked)."""
    check_available()
    prefilter = denoising.check_prefilter(prefilter)
    if quality not in QUALITIES:
        raise DenoiseError(f"quality {quality!r} is not one of {list(QUALITIES)}")
    image = _checked("image", image, 4, None)
    h, w = image.shape[:2]
    if normal is not None and albedo is None:
        raise DenoiseError("a normal image needs an albedo image too (OIDN takes albedo, or albedo and normal)")
    aux = {}
    if albedo is not None:
        aux["Albedo"] = _rgba(_checked("albedo", albedo, 3, (h, w)))
    if normal is not None:
        aux["Normal"] = _rgba(_checked("normal", normal, 3, (h, w)))
    out = _run_compositor(image, aux, prefilter=prefilter, hdr=bool(hdr), quality=quality)
    if np.array_equal(out[..., :3], image[..., :3]) and np.ptp(image[..., :3]) > 0:
        # The node passes its input through unchanged when Blender was built without OIDN (or
        # the CPU lacks what OIDN needs): say so rather than hand back an undenoised image.
        raise DenoiseError(f"Blender {bpy.app.version_string}'s compositor Denoise node returned the image "
                           "unchanged: this build has no working Open Image Denoise")
    out[..., 3] = image[..., 3]
    return out


def passthrough(image: np.ndarray) -> np.ndarray:
    """``image`` through the same compositor route with no Denoise node: the tests check that it
    comes back bit for bit (no colour-space, alpha or orientation change on the way)."""
    check_available()
    return _run_compositor(_checked("image", image, 4, None), {}, prefilter=None, hdr=True, quality=QUALITY)


def _checked(what, a, channels, shape):
    a = np.asarray(a)
    if a.ndim != 3 or a.shape[2] != channels or a.shape[0] < 1 or a.shape[1] < 1:
        raise DenoiseError(f"{what} of shape {a.shape} is not (H, W, {channels})")
    if shape is not None and a.shape[:2] != shape:
        raise DenoiseError(f"{what} is {a.shape[1]}x{a.shape[0]}, the image {shape[1]}x{shape[0]}")
    a = np.ascontiguousarray(a, np.float32)
    if not np.isfinite(a).all():
        raise DenoiseError(f"{what} has {int((~np.isfinite(a)).sum())} non-finite values")
    return a


def _rgba(rgb):
    return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,), np.float32)], axis=-1)


def _new_image(name, pixels):
    h, w = pixels.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True)
    # Non-Color: the compositor reads the floats as they are (no colour-space conversion), and
    # CHANNEL_PACKED keeps alpha from being (un)premultiplied on the way in; passthrough() checks.
    img.colorspace_settings.name = "Non-Color"
    img.alpha_mode = "CHANNEL_PACKED"
    img.pixels.foreach_set(pixels[::-1].ravel())  # Blender images are stored bottom-up
    return img


def _set_option(node, socket: str, prop: str, value, socket_value=None):
    """The Denoise node's options: input sockets in 5.0+, properties before."""
    if socket in node.inputs and not node.inputs[socket].is_linked and hasattr(node.inputs[socket], "default_value"):
        node.inputs[socket].default_value = value if socket_value is None else socket_value
    elif hasattr(node, prop):
        setattr(node, prop, value)
    else:
        raise DenoiseError(f"Blender {bpy.app.version_string}: the Denoise node has no {socket!r} option")


def _run_compositor(image, aux, *, prefilter, hdr, quality):
    h, w = image.shape[:2]
    tag = f"{os.getpid()}_{next(_counter)}"
    name = f"{TEMP_NAME} {tag}"
    tmp = os.path.join(fast_temp_dir(), f"cs_denoise_{tag}.exr")
    # The compositor may create "Render Result" and (4.x) "Viewer Node": removed if new.
    images_before = {i.as_pointer() for i in bpy.data.images}
    scene = tree = None
    images = []
    try:
        scene = bpy.data.scenes.new(name)
        r = scene.render
        r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        r.use_border = False
        r.use_compositing = True
        r.use_sequencer = False
        r.use_stamp = False
        r.use_multiview = False
        r.use_file_extension = False
        r.filepath = tmp
        if hasattr(r, "compositor_device"):
            r.compositor_device = "CPU"  # the GPU compositor needs a GPU context (none in background)
        im = r.image_settings
        if hasattr(im, "media_type"):
            im.media_type = "IMAGE"
        im.file_format, im.color_depth, im.exr_codec, im.color_mode = "OPEN_EXR", "32", "NONE", "RGBA"

        if hasattr(scene, "compositing_node_group"):  # Blender 5.0+
            tree = bpy.data.node_groups.new(name, "CompositorNodeTree")
            tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
            output = tree.nodes.new("NodeGroupOutput")
            scene.compositing_node_group = tree
            target = output.inputs[0]
        else:  # 4.2 - 4.5
            scene.use_nodes = True
            nodes = scene.node_tree.nodes
            for node in list(nodes):
                nodes.remove(node)  # the default Render Layers node would render the (empty) scene
            output = nodes.new("CompositorNodeComposite")
            output.use_alpha = True
            target = output.inputs["Image"]
        nt = scene.compositing_node_group if tree is not None else scene.node_tree

        def image_node(label, pixels):
            img = _new_image(f"{name} {label}", pixels)
            images.append(img)
            node = nt.nodes.new("CompositorNodeImage")
            node.image = img
            return node.outputs["Image"]

        source = image_node("image", image)
        if prefilter is None:
            nt.links.new(source, target)
        else:
            dn = nt.nodes.new("CompositorNodeDenoise")
            nt.links.new(source, dn.inputs["Image"])
            for socket, pixels in aux.items():
                nt.links.new(image_node(socket.lower(), pixels), dn.inputs[socket])
            _set_option(dn, "Prefilter", "prefilter", prefilter, prefilter.title())
            _set_option(dn, "HDR", "use_hdr", hdr)
            if "Quality" in dn.inputs or hasattr(dn, "quality"):  # 4.5+; 4.2 has one quality
                _set_option(dn, "Quality", "quality", quality, quality.title())
            nt.links.new(dn.outputs["Image"], target)

        # Its "Saved: '<temp>'" line is Blender's, like every subpass's: captured (errors passed
        # on); a hard stop (a second Ctrl-C) removes the temp image.
        with render_log.captured(), interrupts.in_flight(tmp):
            bpy.ops.render.render(write_still=True, scene=scene.name)
        if not os.path.isfile(tmp):
            raise DenoiseError(f"Blender {bpy.app.version_string}'s compositor wrote no image")
        pixels, names, _ = exr_io.read_exr(tmp)
        if pixels.shape[:2] != (h, w) or names[:4] != ("R", "G", "B", "A"):
            raise DenoiseError(f"the compositor wrote {pixels.shape[1]}x{pixels.shape[0]} {list(names)}, "
                               f"not {w}x{h} RGBA")
        return np.ascontiguousarray(pixels[..., :4], np.float32)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if scene is not None:
            bpy.data.scenes.remove(scene)
        if tree is not None:
            bpy.data.node_groups.remove(tree)
        for img in images:
            bpy.data.images.remove(img)
        for img in [i for i in bpy.data.images if i.as_pointer() not in images_before
                    and i.type in ("RENDER_RESULT", "COMPOSITING")]:
            bpy.data.images.remove(img)


# -- a frame's sink: the denoiser ------------------------------------------------------------------
class DenoiseSink:
    """Denoises a camera-shift job's result (``jobs.make_job(..., denoise='oidn')`` gives the job
    one; the modal render and ``run_blocking`` drive the job as any other).

    It needs the rendered view layer's Denoising Data (``switches``): the job's cache key and
    ``PassInfo`` count it as on, and ``enable`` turns it on inside the job's scene guard, which
    restores the user's setting.  It needs ``placement`` 'filter' (``core/placement.py``): the job
    moves its subpasses so that every pixel's own samples cover the filter's support.  ``attach``
    gives the film a ``core.denoising.DenoiseInput`` sensor (each pixel's own samples, Combined
    with albedo and normal, weighted to converge to the chosen filter), and asks it to keep its
    two halves.  ``finish`` denoises the whole input and, for the ensemble (``denoising.ensemble``),
    each half too, and blends the denoised image with the film's reconstruction by the halves'
    cross-validation weights (``denoising.ensemble_weights``; written as the Denoise Weight pass).
    The layout is Cycles' (``core/denoising.py``): Combined the result, Noisy Image the film's
    reconstruction with the chosen filter; every other pass is the chosen filter's.
    """

    switches = ("denoising_store_passes",)
    placement = "filter"

    def __init__(self, denoiser: str = denoising.DEFAULT_DENOISER, prefilter: str = denoising.DEFAULT_PREFILTER):
        self.denoiser = denoising.check_denoiser(denoiser)
        if self.denoiser is None:
            raise ValueError("DenoiseSink needs a denoiser")
        self.prefilter = denoising.check_prefilter(prefilter)
        self.input: Optional[denoising.DenoiseInput] = None

    def __repr__(self):
        return f"DenoiseSink(denoiser={self.denoiser!r}, prefilter={self.prefilter!r})"

    def attach(self, film, layer_name: str) -> None:
        self.input = denoising.DenoiseInput(layer_name, film.filter)
        film.attach(self.input)
        if denoising.ensemble(self.denoiser):
            film.keep_halves()

    def enable(self, scene) -> None:
        check_available()
        render_layer(scene).cycles.denoising_store_passes = True

    def finish(self, out: RenderOutput, job) -> RenderOutput:
        def check_stop(when: str) -> None:
            if job.cancel():  # each OIDN call takes seconds at 1080p: a stop comes between them
                raise RenderCancelled(f"cancelled {when} (all {job.settings.subpasses} subpasses rendered)")

        check_stop("before denoising")  # asked to stop while the last subpass rendered
        full = self.input.result()
        if full is None:
            raise RenderError("no subpass reached the denoiser")
        t = time.perf_counter()
        crop = job.film.geometry.crop  # as the film crops its own image (render border, crop or not)
        den = _denoise_stack(crop(full), self.prefilter)
        calls, weights, notes = 1, None, []
        halves = job.film.halves if denoising.ensemble(self.denoiser) else None
        if halves is not None and min(self.input.counts) >= 2:
            den_halves = []
            for h in (0, 1):
                check_stop("while denoising")
                den_halves.append(_denoise_stack(crop(self.input.result(h)), self.prefilter, HALF_QUALITY))
            calls += 2
            user = [crop(np.nan_to_num(x)) for x in halves.images()]
            rec = user
            if job.film.selection is not None:  # --support auto: the halves take the film's selection
                sel = crop(job.film.selection)
                rec = [core_error.apply_selection(x, sel, job.film.bank) for x in user]
            weights = denoising.ensemble_weights(den_halves, rec, user)
            result = denoising.blend(out.pixels, den, weights)
        else:
            result = den
            if halves is not None:
                notes.append(f"the ensemble needs two subpasses in each half ({core_error.MIN_SUBPASSES} in all); "
                             f"the {sum(self.input.counts)} subpasses were denoised alone")
        seconds = time.perf_counter() - t + self.input.seconds
        return denoised_output(out, result, self.prefilter, self.denoiser, seconds, calls, weights, notes)


def job_key(settings, denoiser: Optional[str]):
    """(settings, view-layer switches) a job with ``denoiser`` (None: none) keys its cache by: the
    placement and the Denoising Data its sink needs, for the cache reports that must find the
    job's own entry."""
    if denoiser is None:
        return settings, ()
    from .jobs.subpass_job import placed_settings

    return placed_settings(settings, [DenoiseSink]), DenoiseSink.switches


def _denoise_stack(stack: np.ndarray, prefilter: str, quality: str = QUALITY) -> np.ndarray:
    """OIDN on a (h, w, 10) RGBA + albedo + normal stack; (h, w, 4)."""
    albedo, normal = denoising.condition_aux(stack[..., 4:7], stack[..., 7:10])
    return denoise(stack[..., :4], albedo, normal, prefilter=prefilter, quality=quality)


def denoised_output(out: RenderOutput, result: np.ndarray, prefilter: str, denoiser: str, seconds: float,
                    calls: int = 1, weights: Optional[np.ndarray] = None, notes=()) -> RenderOutput:
    """``out`` with ``pixels`` (Combined) replaced by ``result``, the undenoised ``out.pixels``
    kept in ``passes`` as Noisy Image, and the ensemble's ``weights`` (H, W) as the Denoise
    Weight pass."""
    layer = out.view_layer or render_layer(bpy.context.scene).name
    metadata = dict(out.metadata)
    metadata["denoise"] = {"denoiser": denoiser, "prefilter": prefilter, "hdr": True, "quality": QUALITY,
                           "via": "Blender compositor Denoise node", "input": denoising.DENOISE_INPUT,
                           "noisy_pass": denoising.NOISY_PASS, "denoiser_calls": calls,
                           **({"weight_pass": denoising.WEIGHT_PASS, "half_quality": HALF_QUALITY,
                               "mean_weight": round(float(weights.mean()), 4)} if weights is not None else {})}
    passes = denoising.with_noisy(out.passes, layer, out.pixels)
    if weights is not None:
        passes[f"{layer}.{denoising.WEIGHT_PASS}.{denoising.WEIGHT_CHANNELS[0]}"] = np.ascontiguousarray(weights)
    timings = dict(out.timings)
    timings["denoise"] = seconds
    if notes:
        metadata["notes"] = list(metadata.get("notes", [])) + list(notes)
    return dataclasses.replace(out, pixels=np.ascontiguousarray(result, np.float32), passes=passes,
                               metadata=metadata, timings=timings, notes=list(out.notes) + list(notes),
                               view_layer=out.view_layer or layer)
