"""What the panel asks to render: ``RenderRequest.from_scene(scene)``, the one reading of it.

The Render button (modal and blocking), Re-filter, live re-filter and the cache probe all render
what ``RenderRequest.from_scene`` reads from ``Scene.custom_sampling``, so they cannot disagree on
the settings, the mode, the cache folder or the output.  The property -> core mapping it is built
from (``to_settings``, ``to_adaptive``, ``mode_problem``, ...) is public for the panel, which
greys out what cannot render, and for the previews, which draw the chosen pattern and filter.
"""
import dataclasses
import os
import tempfile
from typing import Optional

import bpy

from ...core import capabilities
from ...core.adaptive import DEFAULT_MIN_SUBPASSES, AdaptiveSettings
from ...core.image_plane_patterns import IMAGE_PLANE_PATTERNS
from ...core.settings import SamplingSettings
from ...core.subpass_cache import SubpassCache, parse_size
from ...core import modes
from .. import jobs
from ..output import check_writable, frame_path
from ..denoise import job_key
from ..jobs import RenderError, check_scene
from .properties import FILTER_PARAMS, PATTERN_PARAMS, uses_radius


@dataclasses.dataclass(frozen=True, eq=False)
class RenderRequest:
    """Everything a render of ``scene`` needs, validated before anything starts."""

    scene: object
    mode: str
    settings: SamplingSettings
    adaptive: Optional[AdaptiveSettings]  # None: Adaptive off, or a per-pixel mode
    noise_probe: bool
    cache: Optional[SubpassCache]  # folder, cap, half; None: Use Cache off, or a per-pixel mode
    out: Optional[str]  # the checked EXR path; None when read with check=False
    denoise: Optional[str] = None  # the denoiser (core/denoising.DENOISERS); None: Denoise off

    @classmethod
    def from_scene(cls, scene, *, check: bool = True) -> "RenderRequest":
        """The render the panel shows for ``scene``; ValueError (RenderError, OutputError) naming
        what cannot render.  ``check=False`` reads only the settings, not the scene, the mode's
        availability or the output, for the cache probe: it answers on every redraw, also while
        the output path is still unsaved or the camera missing, and renders nothing."""
        if check:
            check_scene(scene)
        cs = scene.custom_sampling
        mode = to_mode(cs)
        settings = to_settings(cs)
        if check:
            problem = mode_problem(scene)
            if problem:
                raise RenderError(problem)
        adaptive = to_adaptive(cs)
        denoise = cs.denoiser if cs.denoise else None
        settings, _ = job_key(settings, denoise)  # the job's own settings: the cache probe finds its entry
        out = str(check_writable(resolve_output(scene))) if check else None
        return cls(scene=scene, mode=mode, settings=settings, adaptive=adaptive,
                   # Greyed out in the panel where the mode lacks them (the capabilities table).
                   noise_probe=bool(cs.noise_probe) and capabilities.has(mode, "noise_probe"),
                   cache=resolve_cache_dir(cs) if capabilities.has(mode, "cache") else None, out=out,
                   denoise=denoise)

    @property
    def switches(self):
        """The passes the job's sinks turn on (the denoiser's Denoising Data), for cache keys."""
        return job_key(self.settings, self.denoise)[1]

    @property
    def per_pixel(self) -> bool:
        return self.mode != "shift"

    def __repr__(self):
        return (f"RenderRequest({self.scene.name!r}, mode={self.mode!r}, {self.settings!r}, "
                f"adaptive={self.adaptive!r})")

    def kwargs(self) -> dict:
        """The engine's keyword arguments (``jobs.make_job`` and the blocking render)."""
        kw = {} if self.denoise is None else dict(denoise=self.denoise)
        if self.per_pixel:
            return kw
        return dict(adaptive=self.adaptive, cache_dir=self.cache, noise_probe=self.noise_probe, **kw)

    def render(self, **kw):
        """The blocking render of the chosen mode."""
        return jobs.render_frame(self.mode, self.scene, self.settings, **self.kwargs(), **kw)


# -- the properties <-> core mapping ----------------------------------------------------------
def filter_params(cs) -> dict:
    return {name: getattr(cs, prop) for name, prop in FILTER_PARAMS.get(cs.filter, [])}


def pattern_params(cs) -> dict:
    return {name: getattr(cs, prop) for name, prop in PATTERN_PARAMS.get(cs.pattern, [])}


def to_settings(cs) -> SamplingSettings:
    """The validated core settings; ValueError naming the bad value otherwise."""
    return SamplingSettings(
        pattern=cs.pattern, subpasses=cs.subpasses, samples=cs.samples, seed=cs.seed,
        filter=cs.filter, radius=cs.radius if uses_radius(cs.filter) else None,
        filter_params=filter_params(cs), pattern_params=pattern_params(cs), negative=cs.negative,
        support=cs.support, error_pass=bool(cs.error_pass),
    )


def from_settings(cs, settings: SamplingSettings) -> None:
    """Set the properties from core settings (the inverse of ``to_settings``)."""
    cs.pattern = settings.pattern
    cs.subpasses = settings.subpasses
    cs.samples = settings.samples
    cs.seed = settings.seed
    cs.filter = settings.filter
    if settings.radius is not None:
        cs.radius = settings.radius
    for name, prop in FILTER_PARAMS.get(settings.filter, []):
        if name in settings.filter_params:
            setattr(cs, prop, settings.filter_params[name])
    for name, prop in PATTERN_PARAMS.get(settings.pattern, []):
        if name in settings.pattern_params:
            setattr(cs, prop, settings.pattern_params[name])
    cs.negative = settings.negative
    cs.support = settings.support
    cs.error_pass = settings.error_pass


def is_per_pixel(cs) -> bool:
    """True in the modes with per-pixel offsets (no cache, re-filter, adaptive or noise probe)."""
    return cs.mode != "shift"


def to_mode(cs) -> str:
    """The validated render mode name (``modes.check_mode`` names the bad value otherwise)."""
    modes.check_mode(cs.mode)
    return cs.mode


def mode_pattern_problem(cs):
    """Why the chosen pattern cannot be used in the chosen mode, or None."""
    if is_per_pixel(cs) and cs.pattern not in IMAGE_PLANE_PATTERNS:
        return (f"pattern {cs.pattern!r} has no image-plane version for mode {cs.mode!r}; choose one "
                f"of {list(IMAGE_PLANE_PATTERNS)}")
    if cs.mode == "mapped":
        try:
            return modes.mapped_problem(to_settings(cs))
        except ValueError as exc:  # the settings themselves are invalid: the render says so too
            return str(exc)
    return None


def mode_problem(scene):
    """Why the chosen mode cannot render ``scene`` (the panel greys Render out), or None."""
    cs = scene.custom_sampling
    try:
        reason = jobs.mode_unavailable_reason(scene, cs.mode)
    except ValueError as exc:
        return str(exc)
    if reason:
        return f"mode {cs.mode!r} is unavailable: {reason}"
    return mode_pattern_problem(cs)


def to_adaptive(cs):
    """The validated ``AdaptiveSettings``, or None when Adaptive is off or the mode has no adaptivity."""
    if not cs.use_adaptive or not capabilities.has(to_mode(cs), "adaptive"):
        return None
    mode = cs.adaptive_mode
    budget = mode in ("BUDGET", "SUBPASS_BUDGET")
    # Left at its default, First Subpasses is the mode's own (a budget's pilot is larger).
    pilot = None if budget and cs.min_subpasses == DEFAULT_MIN_SUBPASSES else cs.min_subpasses
    try:
        return _adaptive_settings(cs, mode, pilot)
    except ValueError as exc:  # in the panel's words
        raise ValueError(str(exc).replace("budget=", "Budget ").replace("min_subpasses", "First Subpasses")) from None


def _adaptive_settings(cs, mode: str, pilot) -> AdaptiveSettings:
    return AdaptiveSettings(
        noise_threshold=cs.noise_threshold if mode == "NOISE" else None,
        target_error=cs.target_error if mode == "TARGET" else None,
        time_budget=cs.time_budget if mode == "BUDGET" else None,
        budget=cs.budget if mode == "SUBPASS_BUDGET" else None, metric=cs.budget_metric.lower(),
        tile_size=cs.tile_size, min_subpasses=pilot, patience=cs.patience,
        patience_near=cs.patience_near, merge=cs.merge.lower(),
    )


def resolve_output(scene) -> str:
    """The absolute EXR path for the current frame, or ValueError when '//' has no .blend folder."""
    return str(frame_path(resolve_output_template(scene), scene.frame_current, many_frames=False))


def resolve_output_template(scene) -> str:
    """The absolute EXR path, '#' runs still standing for the frame (Render Animation fills them
    per frame); ValueError when it is empty or '//' has no .blend folder."""
    raw = scene.custom_sampling.output_path.strip()
    if not raw:
        raise ValueError("output path is empty; choose an EXR file in Custom Sampling > Output")
    if raw.startswith("//") and not bpy.data.filepath:
        raise ValueError(f"output path {raw!r} is relative to the .blend file, which is not saved yet; "
                         "save the file or choose an absolute path")
    return bpy.path.abspath(raw)


def resolve_cache_dir(cs):
    """The cache (folder, size cap, half-float colour), or None when caching is off; ValueError
    naming a size cap that is not a size."""
    if not cs.use_cache:
        return None
    raw = cs.cache_dir.strip()
    if not raw or (raw.startswith("//") and not bpy.data.filepath):
        folder = os.path.join(tempfile.gettempdir(), "custom_sampling_cache")
    else:
        folder = bpy.path.abspath(raw)
    cap = cs.cache_max_size.strip()
    return SubpassCache(folder, half=cs.cache_half, max_size=parse_size(cap) if cap else None)
