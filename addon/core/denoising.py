"""Denoising of a reconstructed frame: the names the UI, the CLI and the Blender layer share, and
the NumPy side (which planes feed the denoiser, and how the result is laid out in the EXR).

The denoiser itself runs in Blender (``addon/blender/denoise.py``: Intel Open Image Denoise
through the compositor's Denoise node); nothing here imports bpy.

Output layout, the one a Cycles render with denoising and Denoising Data writes, so that a
compositing artist's setups read our file as they read Cycles' own: ``<layer>.Combined`` holds the
denoised image, ``<layer>.Noisy Image`` the undenoised reconstruction, and ``<layer>.Denoising
Albedo`` / ``<layer>.Denoising Normal`` the auxiliary images the denoiser used.
"""
from __future__ import annotations

import time
from typing import Dict, Mapping, Optional, Tuple

import numpy as np

from .film import FilmError
from .reconstruct import Accumulator
from .settings import SamplingSettings

# name -> what it is (CLI help and the panel's tooltip); one denoiser today.
DENOISERS: Dict[str, str] = {
    "oidn": "Intel Open Image Denoise, through the Denoise node of Blender's own compositor",
}
DEFAULT_DENOISER = "oidn"

# OIDN's prefilter of the auxiliary images, as Blender and Cycles name it: NONE trusts them as
# noise-free (OIDN cleanAux), FAST and ACCURATE denoise them first.  ACCURATE is Cycles' default
# and ours: see docs/denoise.md for why our reconstructed albedo and normal are not clean.
PREFILTERS = ("NONE", "FAST", "ACCURATE")
DEFAULT_PREFILTER = "ACCURATE"

ALBEDO_PASS = "Denoising Albedo"
NORMAL_PASS = "Denoising Normal"
NOISY_PASS = "Noisy Image"
ALBEDO_CHANNELS = ("R", "G", "B")
NORMAL_CHANNELS = ("X", "Y", "Z")
COMBINED_CHANNELS = ("R", "G", "B", "A")


# What OIDN is given: the box reconstruction of the same subpasses.  OIDN needs noise that is
# independent from pixel to pixel ("weighted pixel sampling (splatting) introduces correlation
# between neighboring pixels, which causes the denoising to fail", OIDN's documentation); our
# filters splat every sample over several pixels, and denoising that removed 6-8 % of the error
# where the box reconstruction lost 50-51 % (scripts/bench_denoise.py, docs/denoise.md).  With the
# box of radius 0.5 every sample lands in exactly one pixel, as in Cycles' own film, which
# importance-samples its filter instead of splatting.
DENOISE_INPUT_FILTER = "box"


class DenoiseInput:
    """A film sensor (``Film.attach``): every subpass's Combined RGBA with its Denoising Albedo
    and Normal, into one accumulator of the box filter (``DENOISE_INPUT_FILTER``); what OIDN
    denoises.  ``layer`` names the view layer in the error for a subpass without those passes."""

    NAMES = ([f"{ALBEDO_PASS}.{c}" for c in ALBEDO_CHANNELS] + [f"{NORMAL_PASS}.{c}" for c in NORMAL_CHANNELS])

    def __init__(self, layer: str):
        self.layer = layer
        self.accumulator = None  # sized by the first sample
        self.seconds = 0.0

    def add(self, sample) -> None:
        t = time.perf_counter()
        planes = sample.planes
        missing = [n for n in self.NAMES if planes is None or n not in planes]
        if missing:
            raise FilmError(f"subpass {sample.k} has no {missing}: Cycles wrote no Denoising Data for view layer "
                            f"{self.layer!r}")
        stack = np.concatenate([sample.image[..., :4], np.stack([planes[n] for n in self.NAMES], axis=-1)], axis=-1)
        if self.accumulator is None:
            box = SamplingSettings(filter=DENOISE_INPUT_FILTER).make_filter()
            self.accumulator = Accumulator(stack.shape[0], stack.shape[1], stack.shape[2], box, alpha_channel=3)
        self.accumulator.add(stack, (float(sample.offset[0]), float(sample.offset[1])))
        self.seconds += time.perf_counter() - t

    def result(self) -> Optional[np.ndarray]:
        """(h, w, 10) over the film's rendered rectangle: RGBA, albedo RGB, normal XYZ; None when
        no subpass came."""
        return None if self.accumulator is None else self.accumulator.result()


def check_denoiser(value) -> Optional[str]:
    """``value`` as a denoiser name (None: no denoising); ValueError naming a bad one."""
    if value is None or value is False:
        return None
    if value is True:
        return DEFAULT_DENOISER
    if not isinstance(value, str) or value.lower() not in DENOISERS:
        raise ValueError(f"denoiser {value!r} is not available; choose one of {sorted(DENOISERS)}")
    return value.lower()


def check_prefilter(value) -> str:
    if not isinstance(value, str) or value.upper() not in PREFILTERS:
        raise ValueError(f"prefilter {value!r} is not one of {list(PREFILTERS)}")
    return value.upper()


def _stack(passes: Mapping[str, np.ndarray], prefix: str, channels) -> Optional[np.ndarray]:
    names = [f"{prefix}.{c}" for c in channels]
    if not all(n in passes for n in names):
        return None
    return np.stack([np.asarray(passes[n], np.float32) for n in names], axis=-1)


def aux_images(passes: Mapping[str, np.ndarray], layer: str) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(albedo (H, W, 3), normal (H, W, 3)) of view layer ``layer`` from ``passes`` (full
    "<layer>.<pass>.<channel>" names), conditioned for OIDN; None when either is missing."""
    albedo = _stack(passes, f"{layer}.{ALBEDO_PASS}", ALBEDO_CHANNELS)
    normal = _stack(passes, f"{layer}.{NORMAL_PASS}", NORMAL_CHANNELS)
    if albedo is None or normal is None:
        return None
    return condition_aux(albedo, normal)


def condition_aux(albedo: np.ndarray, normal: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """OIDN wants albedo in [0, 1] and normals in [-1, 1].  A filter with negative lobes (Mitchell,
    Lanczos) overshoots both at edges, so they are clamped; the normal is not renormalised, since
    OIDN takes normals of any length (a short one marks a pixel whose samples disagree)."""
    albedo = np.clip(np.nan_to_num(np.asarray(albedo, np.float32), nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    normal = np.clip(np.nan_to_num(np.asarray(normal, np.float32), nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
    return albedo, normal


def with_noisy(passes: Mapping[str, np.ndarray], layer: str, noisy: np.ndarray) -> Dict[str, np.ndarray]:
    """``passes`` plus the undenoised Combined ``noisy`` (H, W, 4) as ``<layer>.Noisy Image``
    (Cycles' layout; it replaces a Noisy Image reconstructed from the subpasses, which is the same
    image: the subpasses are not denoised)."""
    out = dict(passes)
    for i, c in enumerate(COMBINED_CHANNELS):
        out[f"{layer}.{NOISY_PASS}.{c}"] = np.ascontiguousarray(noisy[..., i], np.float32)
    return out

