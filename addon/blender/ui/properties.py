"""The declarations of the add-on's settings on ``Scene.custom_sampling`` (the PropertyGroup).

Declarations only: what a render does with these properties is ``request``'s, the presets are
``presets``', and the update callbacks only keep dependent properties consistent (a new filter's
own radius) and announce a changed reconstruction through ``hooks``; nothing here imports the
operators.  Enum items, limits, defaults and descriptions come from the core registries and from
``SamplingSettings``' own defaults, so the panel, the CLI and the renderer never disagree.  Every
pattern or filter parameter gets its own property (``mitchell_b``, ``lanczos_tau``...) so that
switching filters back and forth keeps what the user typed; the Cycles-compatible filters share
one ``cycles_width``, as they do on the command line.

No ``from __future__ import annotations`` here: Blender reads the property definitions from the
class annotations and needs them evaluated, not as strings.
"""
import dataclasses
import math
from collections.abc import Mapping

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from bpy.types import PropertyGroup

from ...core import adaptive, denoising, error, filters, patterns
from ...core.reconstruct import NEGATIVE_POLICIES
from ...core.settings import MAX_SAMPLES, MAX_SUBPASSES, SamplingSettings
from ...core import modes
from . import hooks
from .status import STATUS

_CORE_DEFAULTS = {f.name: f.default for f in dataclasses.fields(SamplingSettings)
                  if f.default is not dataclasses.MISSING}

# Blender stores int properties as 32-bit signed.
_INT_MAX = 2**31 - 1
# Wide enough for any sensible filter, narrow enough that a slider stays usable.
RADIUS_MIN, RADIUS_MAX, RADIUS_SOFT_MAX = 0.05, float(filters.MAX_RADIUS), 8.0
SHARED_PARAMS = ("cycles_width",)  # one property serves every variant with this parameter
# Blender 4.5+ warns about '//' in path properties that do not declare support for it (checked:
# 4.5.17 warns, and takes the flag); 4.2 rejects the flag at registration.
_BLEND_RELATIVE = {"PATH_SUPPORTS_BLEND_RELATIVE"} if bpy.app.version >= (4, 5, 0) else set()

_PARAM_LABELS = {"b": "B", "c": "C", "tau": "\u03c4", "sigma": "\u03c3", "cycles_width": "Width",
                 "m": "Candidates (m)", "radius": "Disk Radius"}
_NEGATIVE_TEXT = {
    "keep": ("Keep", "Keep the filter's negative lobes as they are (sharpest; may ring and go below 0)"),
    "clamp": ("Clamp", "Clamp the reconstructed pixels to be non-negative"),
    "range": ("De-ring",
              "A pixel the filter's negative lobes push outside the range of its samples (a black "
              "hole next to a highlight) takes the mean of its own samples; every other pixel is "
              "the filter's"),
    "compress": ("Range Compress",
                       "Compress HDR values before filtering and expand after, so highlights do not ring"),
}


# -- registry -> property tables (the one place that maps core names to property names) ----
def param_prop(owner: str, param: str) -> str:
    """Property name of ``param`` of registry variant ``owner`` (``mitchell``, ``b`` -> ``mitchell_b``)."""
    if param in SHARED_PARAMS:
        return param
    return f"{owner}_{param}".replace("-", "_")


def _items(registry):
    return [(name, cls.label, cls.description) for name, cls in registry.items()]


def _negative_items():
    out = []
    for name in NEGATIVE_POLICIES:
        label, desc = _NEGATIVE_TEXT.get(name, (name.replace("-", " ").title(), ""))
        if isinstance(NEGATIVE_POLICIES, Mapping) and isinstance(NEGATIVE_POLICIES[name], str):
            desc = NEGATIVE_POLICIES[name]
        out.append((name, label, desc or f"Negative-lobe policy {name!r}"))
    return out


# Labels and tooltips only; the list of modes itself is core.modes.MODE_NAMES.
_MODE_TEXT = {
    "shift": ("Camera Shift", "One Cycles render per subpass with the camera shifted by the subpass's "
                              "offset: every pixel gets the same offsets; cache, re-filter, adaptive "
                              "and noise probe all work"),
    "camera": ("Per-Pixel Camera", "Offsets that vary from pixel to pixel (image-plane pattern) through "
                                   "an OSL custom camera, one Cycles render per slot (Blender 4.5+, "
                                   "CPU or OptiX; no cache, re-filter, adaptive or noise probe)"),
    "atlas": ("Per-Pixel Atlas", "Per-pixel offsets like Per-Pixel Camera, with several slots side by "
                                 "side in one wide render, so fewer Cycles renders (Blender 4.5+, "
                                 "CPU or OptiX; no cache, re-filter, adaptive or noise probe)"),
    "mapped": ("Per-Pixel Mapped", "Per-pixel offsets in one ordinary Cycles render: each sample "
                                   "lands on one of its pixel's offsets (moved by the filter's own "
                                   "distribution) and Cycles' film averages them; filters without "
                                   "negative lobes, subpasses and samples powers of two (Blender "
                                   "4.5+, CPU or OptiX; no cache, re-filter, adaptive or noise probe)"),
}


def _mode_items():
    out = []
    for name in modes.MODE_NAMES:
        label, desc = _MODE_TEXT.get(name, (name.replace("-", " ").title(), f"Render mode {name!r}"))
        out.append((name, label, desc))
    return out


PATTERN_ITEMS = _items(patterns.PATTERNS)
MODE_ITEMS = _mode_items()
FILTER_ITEMS = _items(filters.FILTERS)
NEGATIVE_ITEMS = _negative_items()
SUPPORT_ITEMS = [(name, name.title(), error.SUPPORT_HELP[name].capitalize()) for name in error.SUPPORTS]
_DENOISER_LABELS = {"oidn": "OIDN + Filtered", "oidn-alone": "OIDN Alone"}
DENOISER_ITEMS = [(name, _DENOISER_LABELS.get(name, name), text[0].upper() + text[1:])
                  for name, text in denoising.DENOISERS.items()]


def _default(name, items):
    wanted = _CORE_DEFAULTS.get(name)
    return wanted if wanted in {i[0] for i in items} else items[0][0]


def _finite(value, fallback):
    return value if math.isfinite(value) else fallback


def _param_property(p, label, update=None):
    common = dict(name=label, description=p.description)
    if update is not None:
        common["update"] = update
    if p.kind is int:
        return IntProperty(default=int(p.default), min=int(max(p.minimum, -_INT_MAX)),
                           max=int(min(p.maximum, _INT_MAX)), **common)
    return FloatProperty(default=float(p.default), min=_finite(float(p.minimum), -1e6),
                         max=_finite(float(p.maximum), 1e6), precision=3, step=1, **common)


def _param_table(registry):
    """{property name: (Parameter, label)} and {variant: [(param name, property name)]}."""
    props, by_variant = {}, {}
    for owner, cls in registry.items():
        for p in cls.parameters:
            prop = param_prop(owner, p.name)
            props.setdefault(prop, (p, _PARAM_LABELS.get(p.name, p.name.replace("_", " ").title())))
            by_variant.setdefault(owner, []).append((p.name, prop))
    return props, by_variant


# FILTER_PARAM_PROPS is public for the presets, which reset parameters to these declared defaults.
FILTER_PARAM_PROPS, FILTER_PARAMS = _param_table(filters.FILTERS)
_PATTERN_PARAM_PROPS, PATTERN_PARAMS = _param_table(patterns.PATTERNS)


def uses_radius(filter_name: str) -> bool:
    """The Cycles-compatible filters are sized by their width parameter instead of a radius."""
    return not any(p.name == "cycles_width" for p in filters.FILTERS[filter_name].parameters)


def default_radius(filter_name: str) -> float:
    r = getattr(filters.FILTERS[filter_name], "default_radius", None)
    return float(r) if r is not None else 1.0


def _on_reconstruction_changed(self, context):
    # Changing how subpasses are filtered never needs a render: whoever listens (live re-filter)
    # re-filters from the cache.  Only announced here: declarations do no work.
    hooks.reconstruction_changed(self)


def _on_filter_changed(self, context):
    # A radius only makes sense for the filter it was chosen for: Lanczos-3 needs 3, box 0.5.
    if uses_radius(self.filter):
        self.radius = min(max(default_radius(self.filter), RADIUS_MIN), RADIUS_MAX)
    _on_reconstruction_changed(self, context)


ADAPTIVE_MODE_ITEMS = [
    ("NOISE", "Noise Threshold", "Stop each tile once its noise relative to its brightness is below the "
                                 "threshold, as Cycles' adaptive sampling does"),
    ("TARGET", "Error Target", "Stop each tile once its estimated absolute RMS error is below the target "
                               "(0: only where no pixel has changed, for noise-free scenes)"),
    ("SUBPASS_BUDGET", "Budget", "Spend a mean number of subpasses a pixel, shared between the tiles "
                                 "as the frame's error wants (Neyman allocation after a pilot)"),
    ("BUDGET", "Time Budget", "Spend a fixed time on the frame, shared between the tiles as the frame's "
                              "error wants"),
]
BUDGET_METRIC_ITEMS = [(name.upper(), name.title(), text) for name, text in adaptive.BUDGET_METRICS.items()]
MERGE_ITEMS = [(name.upper(), name.title(), text) for name, text in adaptive.MERGE_STRATEGIES.items()]


class CustomSamplingSettings(PropertyGroup):
    """Pattern, subpasses, reconstruction filter and output of a Custom Sampling render."""

    mode: EnumProperty(
        name="Mode", items=MODE_ITEMS, default=modes.DEFAULT_MODE,
        description="How the subpixel offsets reach Cycles: the same offsets in every pixel (camera "
                    "shift) or offsets that vary from pixel to pixel (OSL camera)",
    )

    pattern: EnumProperty(
        name="Pattern", items=PATTERN_ITEMS, default=_default("pattern", PATTERN_ITEMS),
        description="Where in the pixel each subpass samples: one offset of this pattern per subpass",
    )
    subpasses: IntProperty(
        name="Subpasses", default=_CORE_DEFAULTS["subpasses"], min=1, max=MAX_SUBPASSES, soft_max=256,
        description="Number of Cycles renders, each at one subpixel offset of the pattern",
    )
    samples: IntProperty(
        name="Samples per Subpass", default=_CORE_DEFAULTS["samples"], min=1, max=MAX_SAMPLES,
        soft_max=1024,
        description="Cycles samples in each subpass; the whole render takes subpasses x samples",
    )
    seed: IntProperty(
        name="Pattern Seed", default=_CORE_DEFAULTS["seed"], min=0, max=_INT_MAX,
        description="Seed of the subpixel pattern; Cycles' own noise seed stays the scene's",
    )
    filter: EnumProperty(
        name="Filter", items=FILTER_ITEMS, default=_default("filter", FILTER_ITEMS),
        update=_on_filter_changed,
        description="Reconstruction filter that weights each subpass sample by its distance to the pixel",
    )
    radius: FloatProperty(
        name="Radius", default=default_radius(_default("filter", FILTER_ITEMS)), min=RADIUS_MIN,
        max=RADIUS_MAX, soft_max=RADIUS_SOFT_MAX, precision=3, step=5, subtype="PIXEL",
        update=_on_reconstruction_changed,
        description="Filter radius in pixels; choosing a filter resets it to that filter's own",
    )
    negative: EnumProperty(
        name="Negative Lobes", items=NEGATIVE_ITEMS, default=_default("negative", NEGATIVE_ITEMS),
        update=_on_reconstruction_changed,
        description="What to do with negative values that sharpening filters (Mitchell, Lanczos) produce",
    )
    support: EnumProperty(
        name="Support", items=SUPPORT_ITEMS, default=_default("support", SUPPORT_ITEMS),
        update=_on_reconstruction_changed,
        description="The filter's support: fixed, or chosen per pixel from two halves of the subpasses "
                    f"(at least {error.MIN_SUBPASSES} subpasses)",
    )
    error_pass: BoolProperty(
        name="Error Pass", default=_CORE_DEFAULTS["error_pass"], update=_on_reconstruction_changed,
        description="Estimate each pixel's RMS error from two halves of the subpasses: an Error pass in "
                    "the EXR, the image 'Custom Sampling Error' and the estimated RMSE in the report",
    )
    live_refilter: BoolProperty(
        name="Live Re-filter", default=True,
        description="When a filter setting changes and every subpass is cached, re-filter at once (no render)",
    )
    noise_probe: BoolProperty(
        name="Noise Probe", default=True,
        description="Render subpass 0 under two seeds first; if identical the scene is noise-free and "
                    "each subpass uses 1 sample",
    )
    use_adaptive: BoolProperty(
        name="Adaptive", default=False,
        description="After the first subpasses, render later ones only over the tiles whose error "
                    "estimate still asks for them",
    )
    adaptive_mode: EnumProperty(
        name="Stop At", items=ADAPTIVE_MODE_ITEMS, default="NOISE",
        description="What decides when a tile stops getting subpasses",
    )
    noise_threshold: FloatProperty(
        name="Noise Threshold", default=adaptive.DEFAULT_NOISE_THRESHOLD, min=0.0001, max=1.0, soft_max=0.1,
        precision=4, step=0.01,
        description="Noise relative to brightness below which a tile stops: Cycles' adaptive threshold "
                    "(0.01 is its default and means about the same here)",
    )
    target_error: FloatProperty(
        name="Target Error", default=adaptive.DEFAULT_TARGET_ERROR, min=0.0, max=10.0, soft_max=0.1,
        precision=4, step=0.01,
        description="Estimated RMS error per tile (linear colour, 1.0 = white) below which a tile stops",
    )
    time_budget: FloatProperty(
        name="Time Budget", default=60.0, min=0.1, max=1e6, soft_max=3600.0, precision=1, unit="TIME_ABSOLUTE",
        description="Seconds for the whole frame, shared between the tiles as the frame's error wants",
    )
    budget: FloatProperty(
        name="Budget", default=16.0, min=1.0, max=MAX_SUBPASSES, soft_max=256.0, precision=1,
        description="Mean subpasses a pixel; Subpasses is then the most any pixel gets",
    )
    budget_metric: EnumProperty(
        name="Metric", items=BUDGET_METRIC_ITEMS, default=adaptive.DEFAULT_BUDGET_METRIC.upper(),
        description="The error a budget minimises",
    )
    tile_size: IntProperty(
        name="Tile Size", default=adaptive.DEFAULT_TILE_SIZE, min=4, max=adaptive.MAX_TILE_SIZE, soft_max=64,
        subtype="PIXEL", description="Side of the square tiles whose errors decide where to keep sampling",
    )
    min_subpasses: IntProperty(
        name="First Subpasses", default=adaptive.DEFAULT_MIN_SUBPASSES, min=2, max=MAX_SUBPASSES,
        soft_max=16, description="Subpasses every pixel gets before any tile may stop (a budget's pilot; "
                                 f"left at {adaptive.DEFAULT_MIN_SUBPASSES}, a budget uses "
                                 f"{adaptive.DEFAULT_BUDGET_PILOT})",
    )
    patience: IntProperty(
        name="Patience", default=adaptive.DEFAULT_PATIENCE, min=1, max=64, soft_max=16,
        description="Rounds in a row a tile must look done before it stops; 2 is faster and may miss "
                    "sub-pixel detail in flat-looking areas",
    )
    patience_near: IntProperty(
        name="Patience Near Detail", default=adaptive.DEFAULT_PATIENCE_NEAR, min=1, max=64, soft_max=32,
        description="The same, for a tile next to one that is still sampling",
    )
    merge: EnumProperty(
        name="Regions", items=MERGE_ITEMS, default="AUTO",
        description="How the tiles that still need samples are grouped into render borders",
    )
    output_path: StringProperty(
        name="Output", default="//custom_sampling.exr", subtype="FILE_PATH", maxlen=1024,
        options=_BLEND_RELATIVE,
        description="EXR file the result is saved to; '//' is the .blend file's folder, '#' the frame",
    )
    denoise: BoolProperty(
        name="Denoise", default=False,
        description="Denoise the result with Open Image Denoise (albedo and normal, from the Denoising Data "
                    "turned on for the subpasses); Combined is the result, Noisy Image the filtered image",
    )
    denoiser: EnumProperty(
        name="Denoiser", items=DENOISER_ITEMS, default=denoising.DEFAULT_DENOISER,
        description="What Denoise writes: OIDN's image blended per pixel with the filtered one where the "
                    "two halves of the subpasses say it errs less (the Denoise Weight pass), or OIDN's alone",
    )
    use_cache: BoolProperty(
        name="Use Cache", default=True,
        description="Keep every rendered subpass on disk so changing the filter re-filters instantly",
    )
    cache_dir: StringProperty(
        name="Cache Folder", default="", subtype="DIR_PATH", maxlen=1024, options=_BLEND_RELATIVE,
        description="Folder for cached subpasses; empty uses a folder in the system's temporary directory",
    )
    cache_max_size: StringProperty(
        name="Size Cap", default="", maxlen=32,
        description="Largest size of the cache folder, e.g. 500M or 20G (K/M/G/T: powers of 1024); "
                    "after each frame the least recently used frames are evicted. Empty: no cap",
    )
    cache_half: BoolProperty(
        name="Half-Float Colour", default=False,
        description="Store colour passes in half float (about half the size; at most 2^-11 relative "
                    "error per subpass). IDs, depth and data passes always stay float",
    )
    # Read-only mirrors of STATUS so the panel can draw them like any other property.
    progress: FloatProperty(
        name="Progress", subtype="FACTOR", min=0.0, max=1.0, default=0.0,
        get=lambda self: STATUS.fraction,
        description="Fraction of subpasses done in the running render",
    )
    progress_text: StringProperty(
        name="Status", default="", get=lambda self: STATUS.text,
        description="Subpass k of K and the estimated time left, or the last render's outcome",
    )
    is_rendering: BoolProperty(
        name="Rendering", default=False, get=lambda self: STATUS.running,
        description="A Custom Sampling render is running (press Esc to cancel it)",
    )


for _prop, (_p, _label) in _PATTERN_PARAM_PROPS.items():
    CustomSamplingSettings.__annotations__[_prop] = _param_property(_p, _label)
for _prop, (_p, _label) in FILTER_PARAM_PROPS.items():
    CustomSamplingSettings.__annotations__[_prop] = _param_property(_p, _label, _on_reconstruction_changed)
del _prop, _p, _label
