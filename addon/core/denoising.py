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
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from .adaptive.estimate import smooth
from .error import CLIP, gaussian_taps, half_of
from .film import FilmError
from .placement import own_weights

# name -> what it is (CLI help and the panel's tooltip).  Both run Intel Open Image Denoise
# through the Denoise node of Blender's own compositor; "oidn" blends its output with the
# reconstruction per pixel (the ensemble, docs/denoise.md), "oidn-alone" takes it everywhere.
DENOISERS: Dict[str, str] = {
    "oidn": "OIDN (Blender's compositor), blended per pixel with the filtered image where the two halves of "
            "the subpasses say that errs less (the Denoise Weight pass)",
    "oidn-alone": "OIDN (Blender's compositor) everywhere, as Cycles' own denoiser",
}
DEFAULT_DENOISER = "oidn"
ENSEMBLE_DENOISERS = ("oidn",)


def ensemble(denoiser: str) -> bool:
    """Whether ``denoiser`` blends the denoised image with the reconstruction."""
    return denoiser in ENSEMBLE_DENOISERS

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


# What OIDN is given: each pixel's own samples, weighted so that their mean converges to the
# chosen filter.  OIDN needs noise that is independent from pixel to pixel ("weighted pixel
# sampling (splatting) introduces correlation between neighboring pixels, which causes the
# denoising to fail", OIDN's documentation), and a pixel filter only when the samples are
# distributed as it: placement 'filter' (core/placement.py) spreads each pixel's own samples over
# the filter's support, with weights of almost equal size (docs/denoise.md).
DENOISE_INPUT = "own samples, filter-placed"
# A pixel whose signed weights sum to less than this share of their magnitudes (a negative-lobe
# filter with few subpasses) takes the magnitudes' mean: bounded, at a little bias.
SIGNED_GUARD = 0.05


class DenoiseInput:
    """A film sensor (``Film.attach``): every subpass's Combined RGBA with its Denoising Albedo
    and Normal, each render pixel's own sample weighted by ``placement.own_weights`` (the subpass
    must be filter-placed); what OIDN denoises.  It keeps half A's sums as well (the subpasses of
    even k, ``core/error.half_of``): the ensemble denoises each half on its own.  ``layer``
    names the view layer in the error for a subpass without those passes."""

    NAMES = ([f"{ALBEDO_PASS}.{c}" for c in ALBEDO_CHANNELS] + [f"{NORMAL_PASS}.{c}" for c in NORMAL_CHANNELS])

    def __init__(self, layer: str, filter_):
        self.layer = layer
        self.filter = filter_
        self._sums = None  # [all, half A] x (numerator (h, w, 10), weights, |weights|), by the first sample
        self.counts = [0, 0]
        self.seconds = 0.0

    def __repr__(self):
        return f"DenoiseInput({self.layer!r}, {self.filter!r}, A={self.counts[0]}, B={self.counts[1]})"

    def add(self, sample) -> None:
        t = time.perf_counter()
        planes = sample.planes
        missing = [n for n in self.NAMES if planes is None or n not in planes]
        if missing:
            raise FilmError(f"subpass {sample.k} has no {missing}: Cycles wrote no Denoising Data for view layer "
                            f"{self.layer!r}")
        stack = np.concatenate([sample.image[..., :4], np.stack([planes[n] for n in self.NAMES], axis=-1)],
                               axis=-1).astype(np.float64)
        w = own_weights(self.filter, sample.offset)
        if self._sums is None:
            h, wd, c = stack.shape
            self._sums = [[np.zeros((h, wd, c)), np.zeros((h, wd)), np.zeros((h, wd))] for _ in range(2)]
        finite = np.isfinite(stack).all(axis=2)
        if not finite.all():  # a rejected sample leaves its pixel's sums alone, as in the film
            stack[~finite] = 0.0
        half = half_of(sample.k)
        self.counts[half] += 1
        terms = (w * stack, w * finite, abs(w) * finite)  # once, for the whole and for half A
        for sums in self._sums[:1] if half else self._sums:
            for total, term in zip(sums, terms):
                total += term
        self.seconds += time.perf_counter() - t

    @staticmethod
    def _mean(num, wsum, wabs):
        signed = np.abs(wsum) > SIGNED_GUARD * wabs
        den = np.where(signed, wsum, wabs)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where((den != 0)[..., None], num / np.where(den != 0, den, 1.0)[..., None], 0.0)

    def result(self, half: Optional[int] = None) -> Optional[np.ndarray]:
        """(h, w, 10) over the film's rendered rectangle: RGBA, albedo RGB, normal XYZ of all the
        subpasses (``half`` None), of half A (0) or of half B (1); None when no subpass came."""
        if self._sums is None:
            return None
        if half is None or half == 0:
            return self._mean(*self._sums[0 if half is None else 1]).astype(np.float32)
        (n, w, a), (na, wa, aa) = self._sums
        return self._mean(n - na, w - wa, a - aa).astype(np.float32)


# The ensemble: the weight of the denoised image against the reconstruction, per pixel.
ENSEMBLE_SIGMA = 2.0  # px, the smoothing of the cross-validation sums
WEIGHT_PASS = "Denoise Weight"
WEIGHT_CHANNELS = ("V",)


def ensemble_weights(den: Sequence[np.ndarray], rec: Sequence[np.ndarray], user: Sequence[np.ndarray],
                     sigma: float = ENSEMBLE_SIGMA) -> np.ndarray:
    """Per pixel, the weight w in [0, 1] of the denoised image in R + w (D - R), from the two
    halves: ``den`` = (D(A), D(B)) the denoised halves, ``rec`` = (R(A), R(B)) the halves'
    reconstructions, ``user`` = (F_u(A), F_u(B)) the halves of the user's filter, each (h, w, >=3).

    For half X and the other half Y, w minimises the smoothed |R(X) + w (D(X) - R(X)) - F_u(Y)|^2:
    F_u(Y) is independent of X's noise and converges to the user's filter, so the expected square
    is the combination's error plus a term w does not change.  Least squares over both orders:
    w = sum e (F_u(Y) - R(X)) / sum e^2 with e = D(X) - R(X), each sum smoothed over ``sigma``
    pixels, then clipped to [0, 1].  Values are clipped to [0, CLIP] first, as the error
    estimate's are (``core/error.py`` says why)."""
    def clip(x):
        return np.clip(np.nan_to_num(np.asarray(x, np.float64)[..., :3], nan=0.0), 0.0, CLIP)

    taps = gaussian_taps(sigma)
    num = den_sum = 0.0
    for x, y in ((0, 1), (1, 0)):
        r = clip(rec[x])
        e = clip(den[x]) - r
        num = num + (e * (clip(user[y]) - r)).sum(axis=2)
        den_sum = den_sum + (e * e).sum(axis=2)
    num, den_sum = smooth(num[..., None], taps)[..., 0], smooth(den_sum[..., None], taps)[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(den_sum > 1e-12, num / np.where(den_sum > 1e-12, den_sum, 1.0), 0.0)
    return np.clip(w, 0.0, 1.0).astype(np.float32)


def blend(rec: np.ndarray, den: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """R + w (D - R) on RGB; alpha (and any other channel) from ``rec``."""
    out = np.array(rec, dtype=np.float32, copy=True)
    w = weights[..., None].astype(np.float64)
    out[..., :3] = (rec[..., :3] + w * (den[..., :3].astype(np.float64) - rec[..., :3])).astype(np.float32)
    return out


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

