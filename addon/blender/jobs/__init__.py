"""The render jobs: one ``Job`` per way of rendering a frame, and the one place that picks it.

In the order a frame travels: ``cycles_setup`` (checks and point-sampling settings) ->
``cache_key`` (the subpass cache entry; ``cache_queries``: what it holds) -> ``noise_probe`` -> the task loop
of ``subpass_job.SubpassRender`` (mode ``shift``; its planner ``planners.UniformPlanner`` or
``adaptive_job.AdaptivePlanner``) or ``per_pixel_job.PerPixelRender`` (modes ``camera``, ``atlas``, ``mapped``) ->
``interface.RenderOutput``.  ``interface`` holds the contract every job keeps.
"""
from __future__ import annotations

from typing import Optional

from ...core import capabilities
from ...core import error as core_error
from ...core.modes import DEFAULT_MODE, MODE_NAMES, PER_PIXEL_MODES, check_mode, mapped_problem  # noqa: F401
from .cache_key import CacheKey  # noqa: F401
from .cache_queries import CacheReport, cache_report, effective_settings, missing_subpasses  # noqa: F401
from .cycles_setup import border_rect, check_scene, fast_temp_dir  # noqa: F401
from .interface import (PAUSE, Job, Progress, RenderCancelled, RenderError, RenderOutput, Task,  # noqa: F401
                        next_render, run_blocking)
from .noise_probe import NOISE_FREE_NOTE  # noqa: F401
from .subpass_job import SubpassRender  # noqa: F401

# Keywords that only the camera-shift jobs understand (the capabilities table's features).
_SHIFT_ONLY = ("cache_dir", "refilter_only", "noise_probe", "only")
# Keywords that only the camera-shift jobs use, harmless to drop for the per-pixel ones.
_SHIFT_EXTRAS = ("pattern_cache_dir", "on_subpass")


def requested_features(adaptive=None, settings=None, **kw):
    """The features of ``capabilities`` a ``make_job`` call asks for."""
    estimate = [] if settings is None else core_error.features(settings.support, settings.error_pass)
    return estimate + [name for name, on in (("adaptive", adaptive is not None), ("denoise", kw.get("denoise") is not None),
                                  ("cache", kw.get("cache_dir") is not None),
                                  ("refilter", bool(kw.get("refilter_only"))),
                                  ("noise_probe", bool(kw.get("noise_probe"))),
                                  ("partial", kw.get("only") is not None)) if on]


def make_job(mode: str, scene, settings, *, adaptive=None, **kw) -> Job:
    """The job that renders ``scene`` in ``mode``; enter it, then drive it (``run_blocking`` or the
    panel's modal render).  ``adaptive`` (``AdaptiveSettings``) exists only in mode 'shift';
    ``denoise`` ('oidn', or None) denoises the result (the sink ``blender/denoise.DenoiseSink``)."""
    check_mode(mode)
    refused = capabilities.refusal(mode, requested_features(adaptive, settings, **kw))
    if refused:
        raise RenderError(refused)
    if settings is not None and settings.placement != "pixel" and (adaptive is not None or mode != "shift"):
        # Adaptive tiles and the per-pixel slots place their samples themselves.
        raise RenderError(f"placement {settings.placement!r} moves uniform camera-shift subpasses; "
                          f"mode {mode!r}{' with adaptive subpasses' if adaptive is not None else ''} "
                          "places its own samples (use placement 'pixel')")
    denoiser = kw.pop("denoise", None)
    if denoiser is not None:  # only mode 'shift' has it (the table refused the others)
        from ..denoise import DenoiseSink, check_available

        check_available()
        kw["sinks"] = [DenoiseSink(denoiser)]
    if mode == "shift":
        if adaptive is None:
            return SubpassRender(scene, settings, **kw)
        from .adaptive_job import adaptive_render

        return adaptive_render(scene, settings, adaptive, **kw)
    for key in _SHIFT_ONLY + _SHIFT_EXTRAS:  # unset: the table refused every one that was set
        kw.pop(key, None)
    from .per_pixel_job import make_per_pixel_job

    return make_per_pixel_job(scene, settings, mode=mode, **kw)


def render_frame(mode: str, scene, settings, *, adaptive=None, **kw) -> RenderOutput:
    """Render (or load from the cache) one frame in ``mode`` with blocking Cycles renders."""
    with make_job(mode, scene, settings, adaptive=adaptive, **kw) as job:
        return run_blocking(job)


def mode_unavailable_reason(scene, mode: str = "camera") -> Optional[str]:
    """Why ``mode`` cannot run for ``scene`` in this Blender (for greying out the panel), or None."""
    check_mode(mode)
    if mode == "shift":
        return None
    from ..osl_camera import custom_camera_unavailable, unsupported_camera_features

    reason = custom_camera_unavailable()
    if reason:
        return reason
    if scene is not None and scene.camera is not None and scene.camera.type == "CAMERA":
        bad = unsupported_camera_features(scene)
        if bad:
            return "the OSL camera cannot reproduce " + "; ".join(bad)
    return None
