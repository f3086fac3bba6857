"""Every scene setting the subpass renderer touches, saved on entry and restored on exit.

One context manager, used for success, exception and cancel alike, so the user's scene is never
left with a shifted camera, a point filter or an EXR output path.  The list is explicit (not "all
properties") because restoring read-only or derived properties would fail or fight Blender.
"""
from __future__ import annotations

from typing import Any, List, Tuple

# Order matters on restore: file_format must come back before the depth/codec it enables.
RENDER_ATTRS = (
    "filepath", "use_file_extension", "use_persistent_data", "use_border", "use_crop_to_border",
    "border_min_x", "border_max_x", "border_min_y", "border_max_y", "use_compositing",
    "use_sequencer", "use_single_layer", "use_multiview", "use_stamp",
)
IMAGE_ATTRS = ("media_type", "file_format", "color_depth", "exr_codec", "color_mode", "color_management")
CYCLES_ATTRS = (
    "pixel_filter_type", "filter_width", "samples", "use_sample_subset", "sample_offset",
    "sample_subset_length", "use_adaptive_sampling", "use_denoising", "time_limit", "seed",
    "scrambling_distance", "auto_scrambling_distance",
    "use_pixel_jitter",  # Blender 5.2+
    "sampling_pattern", "use_layer_samples",  # set on Blender 4.2, which has no sample subsets
)
CAMERA_ATTRS = ("shift_x", "shift_y")
# Kept off the list on purpose: the shadow catcher pass changes how Cycles computes Combined
# (approximate catcher without it), the Grease Pencil one moves strokes out of Combined when
# on (and into it when off), and light groups / AOVs cannot be switched off, only deleted.
KEEP_PASSES = {"use_pass_combined", "use_pass_shadow_catcher", "use_pass_grease_pencil"}
# Cycles-only extra outputs of a view layer that cost render time and never reach the EXR.
LAYER_CYCLES_EXTRA = ("pass_debug_sample_count", "pass_render_time", "denoising_store_passes")


def view_layer_pass_attrs(layer) -> Tuple[str, ...]:
    """Every data pass of ``layer`` other than Combined (Blender version dependent, so from RNA)."""
    return tuple(p.identifier for p in layer.bl_rna.properties
                 if p.identifier.startswith("use_pass_") and p.identifier not in KEEP_PASSES
                 and not p.is_readonly)


def view_layer_cycles_pass_attrs(layer) -> Tuple[str, ...]:
    cyc = getattr(layer, "cycles", None)
    if cyc is None:
        return ()
    return tuple(p.identifier for p in cyc.bl_rna.properties
                 if (p.identifier.startswith("use_pass_") or p.identifier in LAYER_CYCLES_EXTRA)
                 and p.identifier not in KEEP_PASSES and not p.is_readonly)


def _owners(scene) -> List[Tuple[str, Any, Tuple[str, ...]]]:
    owners = [
        ("render", scene.render, RENDER_ATTRS),
        ("image_settings", scene.render.image_settings, IMAGE_ATTRS),
        ("cycles", scene.cycles, CYCLES_ATTRS),
    ]
    for layer in scene.view_layers:
        owners.append((f"view_layers[{layer.name!r}].cycles", layer.cycles,
                       ("use_denoising",) + view_layer_cycles_pass_attrs(layer)))
        owners.append((f"view_layers[{layer.name!r}]", layer, view_layer_pass_attrs(layer)))
    if scene.camera is not None:
        owners.append(("camera", scene.camera.data, CAMERA_ATTRS))
    return owners


def snapshot(scene) -> dict:
    """Every guarded setting as ``{"owner.attr": value}``; tests compare two snapshots."""
    state = {"scene.frame_current": scene.frame_current, "scene.camera": scene.camera}
    for label, owner, attrs in _owners(scene):
        for attr in attrs:
            if hasattr(owner, attr):
                state[f"{label}.{attr}"] = getattr(owner, attr)
    return state


class SceneStateGuard:
    """``with SceneStateGuard(scene): ...`` restores every setting in ``snapshot`` on exit."""

    def __init__(self, scene):
        self.scene = scene

    def __enter__(self):
        self._camera = self.scene.camera
        self._frame = self.scene.frame_current
        self._saved = [
            (owner, attr, getattr(owner, attr))
            for _, owner, attrs in _owners(self.scene)
            for attr in attrs
            if hasattr(owner, attr)  # e.g. media_type is new in Blender 5.0
        ]
        return self

    def __exit__(self, exc_type, exc, tb):
        errors = []
        for owner, attr, value in self._saved:
            try:
                if getattr(owner, attr) != value:
                    setattr(owner, attr, value)
            except Exception as err:  # keep restoring the rest; report after
                errors.append(f"{attr}: {err}")
        if self.scene.camera != self._camera:
            self.scene.camera = self._camera
        if self.scene.frame_current != self._frame:
            self.scene.frame_set(self._frame)
        if errors and exc is None:
            raise RuntimeError("could not restore scene settings: " + "; ".join(errors))
        return False
