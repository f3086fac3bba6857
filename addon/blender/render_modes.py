"""The render modes behind ``--mode`` and the panel: one name -> one callable with the signature of
``subpass_renderer.render_blocking(scene, settings, **kw) -> RenderOutput``.

* ``shift`` (default): camera-shift subpasses, same offsets in every pixel; works everywhere.
* ``camera``: the OSL offset camera, one render per slot, offsets varying from pixel to pixel.
* ``atlas``: the OSL offset camera with G slots side by side per render (fewer renders).
* ``mapped``: the OSL offset camera in one ordinary render of K·N samples, each sample placed
  on one of its pixel's K offsets by Cycles' own stratified lens number (see
  ``osl_camera.SLOT_FROM_SAMPLE``); Cycles' film averages them.  That mean is the box filter's
  image, and with the offsets warped through another filter's inverse CDF that filter's
  (filter importance sampling, as Cycles does): no per-render or per-slot cost; filters
  without negative lobes, K and N powers of two.

The per-pixel modes need Blender 4.5+ custom cameras, CPU or OptiX, and an image-plane pattern
(``image_plane_patterns.IMAGE_PLANE_PATTERNS``).
"""
from __future__ import annotations

from typing import Optional

MODE_NAMES = ("shift", "camera", "atlas", "mapped")
DEFAULT_MODE = "shift"


def mapped_problem(settings) -> Optional[str]:
    """Why ``settings`` (``SamplingSettings``) cannot render in mode 'mapped', or None."""
    from ..core.filters import importance_problem  # NumPy only

    problem = importance_problem(settings.make_filter())
    if problem:
        return (f"{problem}: mode 'mapped' places each sample by the filter's own distribution and "
                f"Cycles' film averages them with weight 1 (a negative camera throughput is clamped); "
                f"choose a filter without negative lobes (box, triangle, gaussian, blackman-harris, "
                f"cycles-*), or mode 'camera' or 'atlas'")
    for name, v in (("subpasses", settings.subpasses), ("samples", settings.samples)):
        if v & (v - 1):
            return (f"{name}={v} must be a power of two in mode 'mapped': only then do Cycles' "
                    f"samples take each of a pixel's offsets equally often")
    return None


def _shift(scene, settings, **kw):
    from .subpass_renderer import render_blocking

    return render_blocking(scene, settings, **kw)


def _check_per_pixel(mode: str, adaptive, kw) -> None:
    if adaptive is not None:
        raise ValueError(f"adaptive={adaptive!r}: adaptive subpasses exist only in mode 'shift'")
    for key in ("cache_dir", "refilter_only", "noise_probe"):
        if kw.get(key):
            raise ValueError(f"{key}={kw[key]!r} is not supported in mode {mode!r}")
        kw.pop(key, None)


def _per_pixel(fn_name, mode):
    def run(scene, settings, adaptive=None, **kw):
        from . import per_pixel_renderer

        _check_per_pixel(mode, adaptive, kw)
        return getattr(per_pixel_renderer, fn_name)(scene, settings, **kw)

    run.__name__ = fn_name
    return run


def make_job(mode: str, scene, settings, adaptive=None, **kw):
    """The job of ``mode`` with the task interface that ``subpass_renderer.run_blocking`` and the
    panel's modal operator drive (``next_task``, ``prepare_task``, ``collect_task``, ...)."""
    get(mode)
    if mode == "shift":
        from .subpass_renderer import make_job as shift_job

        return shift_job(scene, settings, adaptive, **kw)
    from . import per_pixel_renderer

    _check_per_pixel(mode, adaptive, kw)
    return per_pixel_renderer.make_job(scene, settings, mode=mode, **kw)


MODES = {
    "shift": _shift,
    "camera": _per_pixel("render_camera_mode", "camera"),
    "atlas": _per_pixel("render_atlas", "atlas"),
    "mapped": _per_pixel("render_mapped", "mapped"),
}


def get(mode: str):
    if mode not in MODES:
        raise ValueError(f"{mode!r} is not a render mode; choose one of {list(MODE_NAMES)}")
    return MODES[mode]


def mode_unavailable_reason(scene, mode: str = "camera") -> Optional[str]:
    """Why ``mode`` cannot run for ``scene`` in this Blender (for greying out the panel), or None."""
    get(mode)
    if mode == "shift":
        return None
    from .osl_camera import custom_camera_unavailable, unsupported_camera_features

    reason = custom_camera_unavailable()
    if reason:
        return reason
    if scene is not None and scene.camera is not None and scene.camera.type == "CAMERA":
        bad = unsupported_camera_features(scene)
        if bad:
            return "the OSL camera cannot reproduce " + "; ".join(bad)
    return None
