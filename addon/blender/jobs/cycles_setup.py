"""Cycles set-up shared by every point-sampled render: the checks a scene must pass, the render
border in pixels, the settings that make a render a point-sampled subpass, and the per-subpass
changes (sample subset, border, camera shift).  Everything changed here is restored by
``scene_state.SceneStateGuard``, which the jobs hold.
"""
from __future__ import annotations

import math
import os
import tempfile
from typing import Optional, Tuple

import numpy as np

from ...core import capabilities, passes
from ...core.camera_shift import effective_resolution, offset_to_shift
from ...core.film import FilmGeometry, PassLayout
from ..scene_state import view_layer_cycles_pass_attrs, view_layer_pass_attrs
from .interface import RenderError

# Point sampling: Cycles' Gaussian of width 0.01 has sigma 0.0025 px (docs/design.md).
POINT_FILTER_WIDTH = 0.01
# Subpasses render this many extra pixels around a border so the filter has its full support.
MIN_BORDER_MARGIN = 4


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


# -- render passes (issue 17) ------------------------------------------------------------------
# Blender's pass names (as in a multilayer EXR) of the view-layer switches; the reconstruction
# rule per name is in core/passes.py.  A switch missing here is named by its identifier.
PASS_NAMES = passes.SWITCH_NAMES
# Switches that are no pass (a Cryptomatte option) or that Cycles never renders (EEVEE's):
# they are left out of "enabled passes" and switched off as before.
NOT_CYCLES_PASSES = {"use_pass_cryptomatte_accurate", "use_pass_shadow", "use_pass_subsurface_direct",
                     "use_pass_subsurface_indirect", "use_pass_subsurface_color"}
# "Denoising Data" stands for these passes of the EXR (Noisy Shadow Catcher with the catcher).
DENOISING_DATA = ("Noisy Image", "Denoising Normal", "Denoising Albedo", "Denoising Depth")


def render_layer(scene):
    """The view layer a subpass renders (``use_single_layer``: the context's, else the first)."""
    import bpy

    layer = getattr(bpy.context, "view_layer", None)
    if layer is not None and scene.view_layers.get(layer.name) == layer:
        return layer
    return scene.view_layers[0]


class PassInfo:
    """The passes the user enabled on the rendered view layer besides Combined, read from the
    scene before any setting is overridden: switches, shader AOVs, light groups.  ``switches``
    are read as on whatever the scene says: a sink turns them on when the job starts."""

    def __init__(self, scene, layer=None, switches=()):
        layer = self.layer = layer or render_layer(scene)
        self.layer_name = layer.name
        self.switches = []
        for owner, attrs in ((layer, view_layer_pass_attrs(layer)),
                             (layer.cycles, view_layer_cycles_pass_attrs(layer))):
            for attr in attrs:
                if attr not in NOT_CYCLES_PASSES and getattr(owner, attr):
                    self.switches.append(attr)
        for attr in ("use_pass_shadow_catcher", "use_pass_grease_pencil"):  # kept on by KEEP_PASSES
            owner = layer.cycles if attr == "use_pass_shadow_catcher" else layer
            if getattr(owner, attr, False) and attr not in self.switches:
                self.switches.append(attr)
        self.switches.extend(a for a in switches if a not in self.switches)
        self.switches.sort()
        self.aovs = [(a.name, a.type) for a in getattr(layer, "aovs", ())]
        self.lightgroups = [g.name for g in getattr(layer, "lightgroups", ())]
        crypto = any(a.startswith("use_pass_cryptomatte_") for a in self.switches)
        self.crypto_levels = int(layer.pass_cryptomatte_depth) if crypto else 0

    def helper_switches(self):
        """Switches the subpasses need on besides the user's (``core.passes.division_helpers``)."""
        return passes.division_helpers(self.switches)

    def __bool__(self):
        return bool(self.switches or self.aovs or self.lightgroups)

    def __repr__(self):
        return f"PassInfo({self.layer_name!r}, {self.names()})"

    def names(self):
        """The enabled passes by Blender's names (for messages)."""
        return ([PASS_NAMES.get(a, a) for a in self.switches] + [n for n, _ in self.aovs]
                + [f"Combined_{g}" for g in self.lightgroups])

    def key(self) -> dict:
        """What the cache key needs: a change of any of these changes the subpass files."""
        return {"layer": self.layer_name, "switches": list(self.switches),
                "aovs": [list(a) for a in self.aovs], "lightgroups": list(self.lightgroups),
                "crypto_levels": self.crypto_levels}

    def layout(self) -> PassLayout:
        """What the film needs to reconstruct these passes."""
        return PassLayout.from_key(self.key())

    def unsupported(self):
        """[(pass name, why)] of the enabled passes the camera-shift mode cannot reconstruct."""
        out = []
        for attr in self.switches:
            name = PASS_NAMES.get(attr, attr)
            if name == "Denoising Data":
                continue
            kind = passes.kind_of(name)
            if kind is None:
                out.append((name, "no reconstruction rule for it"))
            elif passes.missing_reason(kind):
                out.append((name, passes.missing_reason(kind)))
        return out

    def check(self, partial: bool = False) -> None:
        """RenderError naming the enabled passes a camera-shift job cannot reconstruct; a share of
        a frame's subpasses (``partial``: a farm task's) reconstructs none."""
        if not self:
            return
        if partial:
            self.refuse(*capabilities.passes_refusal("partial"))
        bad = self.unsupported()
        if bad:
            raise RenderError("; ".join(f"pass {name!r} of view layer {self.layer_name!r} "
                                        f"cannot be reconstructed: {why}" for name, why in bad))

    def refuse(self, where: str, instead: str) -> None:
        """RenderError naming every enabled pass: ``where`` ("mode 'camera'") renders Combined
        only, and a pass is never dropped silently; ``instead`` is the way that renders them
        ("render in mode 'shift'")."""
        if self:
            raise RenderError(
                f"{where} reconstructs the Combined pass only, but view layer {self.layer_name!r} "
                f"has passes {self.names()} enabled: switch them off (View Layer Properties > "
                f"Passes; shader AOVs and light groups: remove them) or {instead}")


def enable_passes(scene, switches) -> None:
    """Turn on view-layer pass switches (``core.passes.parse_pass_names``) on the rendered view
    layer of the loaded scene (``--passes``, ``--cryptomatte``); the .blend on disk is untouched.
    A switch this Blender does not have is a ValueError naming it."""
    layer = render_layer(scene)
    for attr in switches:
        owner = next((o for o in (layer, layer.cycles) if hasattr(o, attr)), None)
        if owner is None:
            raise ValueError(f"Blender has no pass switch {attr!r} (pass {PASS_NAMES.get(attr, attr)!r}) on "
                             f"view layer {layer.name!r}")
        setattr(owner, attr, True)


def apply_point_sampling(scene, adaptive_sampling: bool = False, keep_passes=False) -> None:
    """Settings every point-sampled render shares (camera-shift subpasses and OSL slots): a point
    filter, no work the EXR does not keep, and persistent data across renders.

    ``keep_passes`` (False, or the job's ``PassInfo``): the user's view-layer passes stay on, its
    ``helper_switches`` go on, and the subpass is written as a multilayer EXR; otherwise every
    pass but Combined is switched off."""
    r, c = scene.render, scene.cycles
    disable_native_pixel_jitter(scene)
    c.pixel_filter_type = "GAUSSIAN"
    c.filter_width = POINT_FILTER_WIDTH
    c.use_adaptive_sampling = adaptive_sampling
    c.use_denoising = False
    c.time_limit = 0.0  # a time limit would cut subpasses short by different sample counts
    for layer in scene.view_layers:
        layer.cycles.use_denoising = False
        # Cycles computes every enabled pass for every sample; without keep_passes the EXR
        # keeps Combined only.
        for owner, attrs in ((layer, view_layer_pass_attrs(layer)),
                             (layer.cycles, view_layer_cycles_pass_attrs(layer))):
            for attr in attrs:
                if getattr(owner, attr) and (not keep_passes or attr in NOT_CYCLES_PASSES):
                    setattr(owner, attr, False)
    if keep_passes:
        for attr in keep_passes.helper_switches():
            setattr(keep_passes.layer, attr, True)
    r.use_persistent_data = True
    r.use_compositing = False
    r.use_sequencer = False
    r.use_single_layer = True  # only the active view layer, as the EXR holds one layer
    r.use_multiview = False
    r.use_stamp = False  # stamp burns text into the pixels
    r.use_file_extension = False
    im = r.image_settings
    if hasattr(im, "media_type"):  # Blender 5.0+: the multilayer format lives under its own media type
        im.media_type = "MULTI_LAYER_IMAGE" if keep_passes else "IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER" if keep_passes else "OPEN_EXR"
    im.color_depth = "32"
    im.exr_codec = "NONE"
    im.color_mode = "RGBA"
    im.color_management = "FOLLOW_SCENE"


def disable_native_pixel_jitter(scene) -> None:
    """Blender 5.2's ``use_pixel_jitter`` puts every sample of a render at one raster offset (a
    Halton point per scene update, or ``scene["override_pixel_jitter_sample"]``) instead of the
    pixel filter: left on, subpasses landed 0.4-0.6 px from their offsets.  It cannot replace
    the camera shift either, as it re-hashes the seed with a counter of the session's updates,
    so under persistent data a subpass's noise depends on what rendered before it
    (docs/pixel_jitter.md).  Off, samples follow the filter as in every other version."""
    c = scene.cycles
    if getattr(c, "use_pixel_jitter", False):
        c.use_pixel_jitter = False


class FrameGeometry:
    """Where a frame's subpasses render: the effective size, the user's border, and the rectangle
    rendered (the border grown by the filter's reach, so pixels at its edge see all their
    neighbours).  Read from the scene once, before any setting is overridden."""

    def __init__(self, scene, filter_radius: float):
        r = scene.render
        self.user_border = r.use_border
        self.user_crop = r.use_crop_to_border
        self.width, self.height = effective_resolution(r.resolution_x, r.resolution_y,
                                                       r.resolution_percentage)
        self.border = border_rect(scene)
        m = self.margin = max(MIN_BORDER_MARGIN, math.ceil(filter_radius))
        bx0, by0, bx1, by1 = self.border
        self.rect = (max(0, bx0 - m), max(0, by0 - m), min(self.width, bx1 + m), min(self.height, by1 + m))
        self.film = FilmGeometry(self.width, self.height, self.rect, self.border, bool(self.user_border),
                                 bool(self.user_crop))


class SubpassSetup:
    """The per-render changes of camera-shift subpasses: samples (subsets), border and shift."""

    def __init__(self, scene, settings, geometry: FrameGeometry):
        self.scene = scene
        self.settings = settings
        self.geometry = geometry
        self._border_set = None
        self.base_shift = (0.0, 0.0)
        self.user_seed = 0

    def apply_fixed(self, adaptive_sampling: bool, keep_passes=False) -> None:
        """Point sampling and this job's samples and border, once, inside the scene guard."""
        c = self.scene.cycles
        self.base_shift = (self.scene.camera.data.shift_x, self.scene.camera.data.shift_y)
        self.user_seed = c.seed
        apply_point_sampling(self.scene, adaptive_sampling=adaptive_sampling, keep_passes=keep_passes)
        self.apply_samples()
        self.set_border(self.geometry.rect)

    def apply_samples(self, subset: Optional[int] = None) -> None:
        s, c = self.settings, self.scene.cycles
        n = s.samples if subset is None else subset
        if "use_sample_subset" in c.bl_rna.properties:
            c.samples = s.subpasses * n
            c.use_sample_subset = True
            c.sample_subset_length = n
        else:
            # Blender 4.2 has no subsets: samples counts from sample_offset.  That continues one
            # sample sequence only with Tabulated Sobol (measured on 4.2.23: 4 renders of 2
            # samples at offsets 0, 2, 4, 6 average to the 8-sample render within 5e-7; with
            # 4.2's default blue noise, whose pattern depends on the total count, they miss it
            # by 0.75), and a view layer's own sample count would replace ``samples``.
            c.samples = n
            try:  # a dynamic enum (no enum_items to ask): Blender 3.4 offers SOBOL and PMJ only
                c.sampling_pattern = "TABULATED_SOBOL"
            except TypeError:
                pass  # 3.4 (the window tests' Blender) renders with its own pattern, as it always did
            c.use_layer_samples = "IGNORE"

    def set_border(self, rect) -> None:
        """Render ``rect`` (frame pixels) and crop to it; the whole frame without a border."""
        if rect == self._border_set:
            return
        r = self.scene.render
        g = self.geometry
        x0, y0, x1, y1 = rect
        if (x0, y0, x1, y1) == (0, 0, g.width, g.height):
            r.use_border = False
        else:
            # +0.25 px so Blender's float32 truncation lands exactly on the intended pixel.
            r.use_border = True
            r.use_crop_to_border = True
            r.border_min_x = (x0 + 0.25) / g.width
            r.border_max_x = (x1 + 0.25) / g.width
            r.border_min_y = (g.height - y1 + 0.25) / g.height
            r.border_max_y = (g.height - y0 + 0.25) / g.height
        self._border_set = tuple(rect)

    def set_camera(self, offset) -> None:
        r = self.scene.render
        cam = self.scene.camera.data
        g = self.geometry
        dx, dy = offset_to_shift(offset, g.width, g.height, r.pixel_aspect_x, r.pixel_aspect_y, cam.sensor_fit)
        cam.shift_x = self.base_shift[0] + dx
        cam.shift_y = self.base_shift[1] + dy
