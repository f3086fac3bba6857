"""Properties > Render > Custom Sampling, with Pattern, Reconstruction and Output subpanels.

The Pattern subpanel also holds what decides how many subpasses each part of the frame gets
(the noise probe and Adaptive); the main panel says what the cache already holds, so the user
knows before pressing Render whether it will render or only re-filter.

The Mode row picks how offsets reach Cycles (``core.modes``, ``jobs``).  When the chosen mode cannot run
here, Render is greyed out and the reason shown; options the per-pixel modes do not have
(adaptive, cache and re-filter, noise probe, patterns without an image-plane version) are greyed
out with a line saying why.
"""
from bpy.types import Panel

from ...core import capabilities
from ...core.patterns import PATTERNS
from . import previews
from .cache_probe import PROBE
from .operators import (CUSTOMSAMPLING_OT_preset, CUSTOMSAMPLING_OT_refilter, CUSTOMSAMPLING_OT_render,
                        CUSTOMSAMPLING_OT_render_animation)
from .properties import FILTER_PARAMS, PATTERN_PARAMS, uses_radius
from .request import is_per_pixel, mode_pattern_problem, mode_problem
from .result_image import COUNTS_IMAGE

PREVIEW_SCALE = 6.0  # template_icon scale: 6 x 20 UI px


class _CyclesOnly:
    """What every Custom Sampling panel shares: its place (Properties > Render) and its poll,
    which shows it only under Cycles and while the add-on's settings exist on the scene."""

    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "render"
    COMPAT_ENGINES = {"CYCLES"}

    @classmethod
    def poll(cls, context):
        scene = context.scene
        return scene is not None and scene.render.engine == "CYCLES" and hasattr(scene, "custom_sampling")


class _SubPanel(_CyclesOnly):
    """A subpanel of Custom Sampling (its draw starts with ``_split_layout``)."""

    bl_parent_id = "CUSTOMSAMPLING_PT_render"


def _split_layout(layout, context):
    """Lay ``layout`` out label | value; (layout, the scene's Custom Sampling settings)."""
    layout.use_property_split = True
    layout.use_property_decorate = False
    return layout, context.scene.custom_sampling


def _draw_param_props(layout, cs, pairs):
    for _name, prop in pairs:
        layout.prop(cs, prop)


def _draw_preview(layout, icon_id, error, caption):
    box = layout.box()
    if error:
        box.label(text=error, icon="ERROR")
        return
    col = box.column(align=True)
    col.template_icon(icon_value=icon_id, scale=PREVIEW_SCALE)
    col.label(text=caption)


def _not_in_mode(layout, cs, feature):
    """Grey out ``layout`` and say why (the capabilities table's words) when ``cs.mode`` lacks
    ``feature``; True when it did."""
    text = capabilities.mode_refusal(feature, cs.mode, panel=True)
    if text is None:
        return False
    layout.active = False
    layout.label(text=capabilities.short(text), icon="INFO")
    return True


def _draw_adaptive(layout, cs):
    box = layout.box()
    per_pixel = _not_in_mode(box, cs, "adaptive")
    box.prop(cs, "use_adaptive")
    col = box.column()
    col.active = cs.use_adaptive and not per_pixel
    if cs.use_adaptive and not PATTERNS[cs.pattern].progressive:
        col.label(text=f"{cs.pattern!r} is not progressive: choose another pattern", icon="ERROR")
    col.prop(cs, "adaptive_mode")
    col.prop(cs, {"NOISE": "noise_threshold", "TARGET": "target_error",
                  "SUBPASS_BUDGET": "budget"}.get(cs.adaptive_mode, "time_budget"))
    if cs.adaptive_mode in ("BUDGET", "SUBPASS_BUDGET"):
        col.prop(cs, "budget_metric")
    col.prop(cs, "min_subpasses")
    col.prop(cs, "patience")
    col.prop(cs, "patience_near")
    col.prop(cs, "tile_size")
    col.prop(cs, "merge")
    col.label(text=f"Subpasses per pixel: image {COUNTS_IMAGE!r}", icon="IMAGE_DATA")


class CUSTOMSAMPLING_PT_render(_CyclesOnly, Panel):
    bl_label = "Custom Sampling"
    bl_order = 100  # below Cycles' own render panels

    def draw(self, context):
        layout = self.layout
        cs = context.scene.custom_sampling
        layout.prop(cs, "mode", expand=True)
        problem = mode_problem(context.scene)
        row = layout.row(align=True)
        row.scale_y = 1.4
        sub = row.row(align=True)
        sub.enabled = problem is None
        sub.operator(CUSTOMSAMPLING_OT_render.bl_idname, icon="RENDER_STILL")
        row.operator(CUSTOMSAMPLING_OT_refilter.bl_idname, icon="FILE_REFRESH")
        row = layout.row()  # its own row: three labels in one do not fit a narrow editor
        row.enabled = problem is None
        row.operator(CUSTOMSAMPLING_OT_render_animation.bl_idname, icon="RENDER_ANIMATION")
        if problem:
            layout.label(text=problem[0].upper() + problem[1:], icon="ERROR")
        total = cs.subpasses * cs.samples
        if cs.is_rendering:
            col = layout.column(align=True)
            if hasattr(col, "progress"):  # Blender 4.0+
                col.progress(factor=cs.progress, type="BAR", text=cs.progress_text)
            else:
                col.prop(cs, "progress", text=cs.progress_text, slider=True)
            col.label(text="Press Esc to cancel", icon="CANCEL")
        elif cs.progress_text:
            layout.label(text=cs.progress_text, icon="INFO")
        else:
            layout.label(text=f"{cs.subpasses} subpasses x {cs.samples} samples = {total} samples per pixel")
        if not cs.is_rendering:
            report = PROBE.report(context)
            if report:
                layout.label(text=report, icon="FILE_CACHE")


class CUSTOMSAMPLING_PT_pattern(_SubPanel, Panel):
    bl_label = "Pattern"

    def draw(self, context):
        layout, cs = _split_layout(self.layout, context)
        col = layout.column()
        col.prop(cs, "pattern")
        problem = mode_pattern_problem(cs)
        if problem:
            col.label(text=f"No image-plane {cs.pattern!r} for mode {cs.mode!r}", icon="ERROR")
        if is_per_pixel(cs):
            col.prop(cs, "subpasses", text="Slots")  # one image-plane offset per pixel per slot
        else:
            col.prop(cs, "subpasses")
        col.prop(cs, "samples")
        col.prop(cs, "seed")
        params = col.column()
        if is_per_pixel(cs):
            params.active = False  # the image-plane patterns have no parameters
        _draw_param_props(params, cs, PATTERN_PARAMS.get(cs.pattern, []))
        probe = col.column()
        _not_in_mode(probe, cs, "noise_probe")
        probe.prop(cs, "noise_probe")
        icon_id, error = previews.pattern_icon(cs)
        _draw_preview(layout, icon_id, error, f"{cs.subpasses} offsets in one pixel")
        _draw_adaptive(layout, cs)


class CUSTOMSAMPLING_PT_reconstruction(_SubPanel, Panel):
    bl_label = "Reconstruction"

    def draw(self, context):
        layout, cs = _split_layout(self.layout, context)
        layout.operator_menu_enum(CUSTOMSAMPLING_OT_preset.bl_idname, "preset",
                                  text="Presets", icon="PRESET")
        col = layout.column()
        col.prop(cs, "filter")
        if uses_radius(cs.filter):
            col.prop(cs, "radius")
        _draw_param_props(col, cs, FILTER_PARAMS.get(cs.filter, []))
        col.prop(cs, "negative")
        estimate = col.column()
        _not_in_mode(estimate, cs, "error")
        estimate.prop(cs, "support")
        estimate.prop(cs, "error_pass")
        live = col.column()
        _not_in_mode(live, cs, "refilter")
        live.prop(cs, "live_refilter")
        icon_id, error = previews.filter_icon(cs)
        _draw_preview(layout, icon_id, error, "Profile; ticks at the pixel edges")


class CUSTOMSAMPLING_PT_output(_SubPanel, Panel):
    bl_label = "Output"

    def draw(self, context):
        layout, cs = _split_layout(self.layout, context)
        col = layout.column()
        col.prop(cs, "output_path")
        col.prop(cs, "denoise")
        sub = col.column()
        sub.active = cs.denoise
        sub.prop(cs, "denoiser")
        cache = col.column()
        per_pixel = _not_in_mode(cache, cs, "cache")
        cache.prop(cs, "use_cache")
        sub = cache.column()
        sub.active = cs.use_cache and not per_pixel
        sub.prop(cs, "cache_dir")
        sub.prop(cs, "cache_max_size")
        sub.prop(cs, "cache_half")


classes = (CUSTOMSAMPLING_PT_render, CUSTOMSAMPLING_PT_pattern, CUSTOMSAMPLING_PT_reconstruction,
           CUSTOMSAMPLING_PT_output)
