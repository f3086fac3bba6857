"""The render modes, by name, and what mode 'mapped' needs of the settings (pure checks, no bpy).

* ``shift`` (default): camera-shift subpasses, the same offsets in every pixel; works everywhere.
* ``camera``: the OSL offset camera, one render per slot, offsets varying from pixel to pixel.
* ``atlas``: the OSL offset camera with G slots side by side per render (fewer renders).
* ``mapped``: the OSL offset camera in one ordinary render of K·N samples, each sample placed on
  one of its pixel's K offsets by Cycles' own stratified lens number; Cycles' film averages them.
  That mean is the box filter's image, and with the offsets warped through another filter's
  inverse CDF that filter's (filter importance sampling, as Cycles does): filters without negative
  lobes, K and N powers of two.

The jobs behind the names are in ``addon/blender/jobs``.
"""
from __future__ import annotations

from typing import Optional

from .filters import importance_problem

MODE_NAMES = ("shift", "camera", "atlas", "mapped")
DEFAULT_MODE = "shift"
PER_PIXEL_MODES = ("camera", "atlas", "mapped")


def check_mode(mode: str) -> str:
    if mode not in MODE_NAMES:
        raise ValueError(f"{mode!r} is not a render mode; choose one of {list(MODE_NAMES)}")
    return mode


def mapped_problem(settings) -> Optional[str]:
    """Why ``settings`` (``SamplingSettings``) cannot render in mode 'mapped', or None."""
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
