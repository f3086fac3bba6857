"""The error-aware film: two independent halves of the subpasses, an Error pass, and a filter
support chosen per pixel from them.  Pure NumPy; no bpy.

The K subpasses are independent renders.  Split by k (even and odd: both halves spread over the
progressive pattern, as ``core/adaptive/estimate.py`` splits them), they give two images F_u(A)
and F_u(B) of the user's filter u.  For any reconstruction j of a half (here: the user's image
widened by a blur, one member of ``SupportBank``) and independent halves,

    E|F_j(A) - F_u(B)|^2 = MSE(F_j(A)) + Var(F_u(B))        (E F_u(B) is the converged image)
    E|F_j(A) - F_j(B)|^2 = 2 Var(F_j(half))

so D_j - Delta_j / 2 + kappa Delta_j / 4, with D_j the first and Delta_j the second difference,
estimates MSE_j(full image) + Var_u(half), where a half's variance becomes the full image's as
Var(full) = kappa Var(half) / 2.  The last term is the same for every j: the per-pixel argmin
(after smoothing: one pixel's differences are one draw) picks the support with the least error
against the *user's filter's* converged image, with no model of the noise.  kappa corrects for
the halves being less well stratified than the whole (``STRATIFICATION``); 1 would be iid
subpasses.

Scores and the Error pass are taken on values clipped to [0, CLIP]: the error a viewer can see
(beyond 4 a display transform shows white) and the error the benchmarks measure.  Unclipped, one
firefly's square dominates its neighbourhood's score, and the selection chose wide supports
that raised the RMSE (docs/error.md).

HDR emitters stay sharp by two rules the stress test asked for: the halves are clamped to the
film's per-pixel sample range, as its image is (``HalfImages.images``), and a member may move a
pixel by at most VETO of its own standard deviations (``estimate``).  A scene the noise probe
finds noise-free keeps the filter (``Film.noise_free``): there the halves differ only by where
their offsets fall.

Where no member scores better than the user's filter by more than the float32 resolution of the
half sums (``FLOOR``), the pixel keeps the user's filter: the output there is the plain
reconstruction bit for bit (flat areas, the halves agreeing).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from . import placement
from .adaptive.estimate import smooth
from .reconstruct import Accumulator

SUPPORTS = ("fixed", "auto")
SUPPORT_HELP = {
    "fixed": "the chosen filter everywhere (the plain reconstruction)",
    "auto": "per pixel, the chosen filter or a wider one, whichever the two halves of the subpasses "
            "say has the least error",
}
MIN_SUBPASSES = 4  # two halves of at least two subpasses each
CLIP = 4.0
SMOOTH_SIGMA = 2.0  # px: measured against 1 and 3 px in docs/error.md
# The bank's widths relative to the user's filter: Cycles' 1.5 px becomes 1.5, 2, 2.75, 3.75, 5.
BANK_SCALES = (1.0, 4.0 / 3.0, 11.0 / 6.0, 2.5, 10.0 / 3.0)
# kappa: Var(full) = kappa Var(half) / 2, by K.  The halves of one stratified set err in
# opposite directions more often than independent renders would (the pattern's offsets, and
# Cycles' samples kN..kN+N-1 of one sequence), so their difference overstates the whole's error,
# more so as K grows.  Measured (docs/error.md) on room_corner, dof_subject and interior at 64
# samples a pixel (K x N = 64) against 4096-spp references; interpolated in log2 K, held beyond.
STRATIFICATION = ((4, 0.65), (16, 0.65), (32, 0.48), (64, 0.48))
# A member must beat the user's filter by more than this share of the pixel's value, squared:
# far above the float32 rounding of the half sums (~1e-7), far below any visible error.
FLOOR = 1e-4
# A member may move a pixel by this many of its own standard deviations at most (linear): noise
# moves that far; an emitter spread into its dark neighbours moves them by thousands.
VETO = 16.0


NOISE_FREE_SUPPORT_NOTE = (
    "support 'auto' kept the filter: the noise probe found the scene noise-free, and there the halves "
    "differ only by where their offsets fall, which overstates the error (docs/error.md)")


class ErrorSetupError(ValueError):
    """An error pass or support selection that cannot be made; the message names the value."""


def check(support: str, error_pass: bool, subpasses: int) -> None:
    """ErrorSetupError naming the value when ``support``/``error_pass`` cannot be honoured."""
    if support not in SUPPORTS:
        raise ErrorSetupError(f"support={support!r} is not a support; choose one of {list(SUPPORTS)}")
    if not isinstance(error_pass, bool):
        raise ErrorSetupError(f"error_pass={error_pass!r} must be True or False")
    wants = [n for n, on in (("the Error pass (--error-pass)", error_pass),
                             ("support 'auto' (--support auto)", support == "auto")) if on]
    if wants and subpasses < MIN_SUBPASSES:
        raise ErrorSetupError(
            f"{' and '.join(wants)} {'need' if len(wants) > 1 else 'needs'} at least {MIN_SUBPASSES} subpasses (two halves of two to compare); "
            f"subpasses={subpasses}")


def features(support: str, error_pass: bool) -> list:
    """The capabilities table's features a render with these options asks for."""
    return (["error"] if error_pass else []) + (["support"] if support != "fixed" else [])


def requested(support: str, error_pass: bool) -> bool:
    """Whether a render asks for the halves: an Error pass or the per-pixel support."""
    return bool(features(support, error_pass))


def stratification(subpasses: int) -> float:
    """kappa for K subpasses (``STRATIFICATION``)."""
    ks = [math.log2(k) for k, _ in STRATIFICATION]
    return float(np.interp(math.log2(max(1, subpasses)), ks, [v for _, v in STRATIFICATION]))


def half_of(k: int) -> int:
    """0 for half A, 1 for half B."""
    return int(k) % 2


class HalfImages:
    """A film sensor (``Film.attach``) that keeps half A's RGB sums of the user's filter, light:
    float32 sums, no box fallback, no sample ranges.  Half B is the film's own sums minus A's
    (``Accumulator.raw_sums``), except under 'compress', whose sums are of compressed values:
    there B keeps its own."""

    def __init__(self, combined: Accumulator):
        self.combined = combined
        h, w = combined.height, combined.width

        def light():
            return Accumulator(h, w, 3, combined.filter, "keep", sums_dtype=np.float32, box_fallback=False)

        self.a = light()
        self.b = light() if combined.negative == "compress" else None
        self.counts = [0, 0]

    def __repr__(self):
        return f"HalfImages(A={self.counts[0]}, B={self.counts[1]}, own B={self.b is not None})"

    def add(self, sample) -> None:
        half = half_of(sample.k)
        self.counts[half] += 1
        landed = placement.landing(sample.image.shape, sample.offset)  # as the film adds it
        target = self.a if half == 0 else self.b
        if landed is not None and target is not None:
            (rows, cols), region, offset = landed
            target.add(sample.image[rows, cols, :3], offset, region=region)

    def nbytes(self) -> int:
        return sum(acc._num.nbytes for acc in (self.a, self.b) if acc is not None)

    def images(self) -> Tuple[np.ndarray, np.ndarray]:
        """F_u(A), F_u(B): (h, w, 3) float64, NaN where a half's weights vanish.  Under the
        film's 'range' and 'compress' policies each is clamped to the range of the samples that
        reached the pixel, as the film's own image is: without it, a filter's ringing next to an
        HDR emitter is in both halves and not in the image the selection applies to."""
        num_a, w_a = self.a.raw_sums()
        if self.b is not None:
            num_b, w_b = self.b.raw_sums()
        else:
            num, w = self.combined.raw_sums(slice(0, 3))
            num_b, w_b = num - num_a, w - w_a
        out = []
        for n, wt in ((num_a, w_a), (num_b, w_b)):
            ok = np.abs(wt) > 1e-9 * max(1, self.counts[0] + self.counts[1])
            with np.errstate(divide="ignore", invalid="ignore"):
                out.append(np.where(ok[..., None], n / wt[..., None], np.nan))
        bounds = self.combined.sample_range(slice(0, 3))
        if bounds is not None:
            lo, hi = bounds
            out = [np.fmin(np.fmax(image, lo), hi) for image in out]  # NaN bounds: no samples, left
        return out[0], out[1]


def median3(a: np.ndarray) -> np.ndarray:
    """The median of each pixel's 3x3 neighbourhood (edges repeated).  A pixel's own squared
    difference is one draw (in a grey scene its three channels move together), small by chance
    in a few per cent of pixels; the median of nine is not, and, unlike a mean, it does not take
    an emitter's edge pixels (three of the nine at most) into the noise of their dark
    neighbours."""
    h, w = a.shape
    padded = np.pad(a, 1, mode="edge")
    return np.median(np.stack([padded[y:y + h, x:x + w] for y in range(3) for x in range(3)]), axis=0)


def gaussian_taps(sigma: float) -> np.ndarray:
    r = max(1, int(math.ceil(3.0 * sigma)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def filter_variance(filter_) -> float:
    """The 1-D second moment of the filter's magnitude, normalised: a width that stays positive
    for strong negative lobes (Lanczos' signed second moment is negative)."""
    x = np.linspace(-filter_.radius, filter_.radius, 8001)
    f = np.abs(np.asarray(filter_.evaluate(x), dtype=np.float64))
    return float((f * x * x).sum() / f.sum())


class SupportBank:
    """Wider supports of the user's filter: member 0 is the filter itself, member j its image
    blurred by a Gaussian whose variance widens the filter's by ``scales[j]`` (variances add
    under convolution).  A blur of the reconstructed image, not a new accumulation: the bank
    costs no memory per subpass, and measured against accumulating each width (docs/error.md) it
    chose as well."""

    def __init__(self, filter_, scales: Sequence[float] = BANK_SCALES):
        if not scales or scales[0] != 1.0 or any(b <= a for a, b in zip(scales, scales[1:])):
            raise ErrorSetupError(f"bank scales {list(scales)!r} must start at 1.0 and increase")
        v = filter_variance(filter_)
        self.scales = tuple(float(s) for s in scales)
        self.taps = [None] + [gaussian_taps(math.sqrt(v * (s * s - 1.0))) for s in self.scales[1:]]

    def __len__(self):
        return len(self.scales)

    def __repr__(self):
        return f"SupportBank(scales={[round(s, 3) for s in self.scales]})"

    def member(self, image: np.ndarray, j: int) -> np.ndarray:
        return image if j == 0 else smooth(image, self.taps[j])


@dataclass
class ErrorMaps:
    """Over the film's rendered rectangle: the bank member each pixel takes (0: the user's filter)
    and the estimated RMS error of the written image per RGB channel (clipped values)."""

    selection: np.ndarray  # (h, w) uint8
    error: np.ndarray  # (h, w, 3) float32
    image: Optional[np.ndarray] = None  # (h, w, 3) float64: ``full`` with the selection applied

    def rmse(self, window: Optional[Tuple[slice, slice]] = None) -> float:
        e = self.error if window is None else self.error[window]
        return float(np.sqrt(np.mean(np.square(e, dtype=np.float64)))) if e.size else 0.0

    def share(self, window: Optional[Tuple[slice, slice]] = None) -> float:
        """The fraction of pixels (of ``window``) that took a wider support."""
        s = self.selection if window is None else self.selection[window]
        return float(np.count_nonzero(s)) / max(1, s.size)


def estimate(half_a: np.ndarray, half_b: np.ndarray, bank: Optional[SupportBank], kappa: float,
             sigma: float = SMOOTH_SIGMA, full: Optional[np.ndarray] = None) -> ErrorMaps:
    """The per-pixel selection (with ``bank``; None: the user's filter everywhere) and the error
    of the image that selection writes, for halves of a K-subpass film (``kappa`` =
    ``stratification(K)``).  Pixels a half does not cover score as agreeing.

    ``full`` is the image the selection applies to (the film's result, RGB), returned with it
    applied as ``ErrorMaps.image`` (each member's blur of it is made once, here): a member may move a
    pixel of it by at most VETO times that pixel's own noise: its halves' squared difference, or
    where more the median of its 3x3 neighbourhood's (``median3``), so that a firefly (its own
    difference is large) may be blurred and a pixel whose difference is small by chance is not
    held.  Smoothed scores are dominated by their largest terms: beside an HDR emitter, the
    edge pixels' clipped scores decide for the dark pixels next to them, and a wide member would
    spread the emitter into pixels whose halves agree.

    The error of the written image is its variance, kappa |F_j(A) - F_j(B)|^2 / 4, plus its
    bias against the user's filter, estimated as the product (F_j(A) - F_u(A)) . (F_j(B) - F_u(B))
    of two independent estimates of it (its expectation is the bias squared, with no noise term
    to subtract), smoothed and kept >= 0.  Not the selection's own score minus Var_u: that is a
    difference of two large noisy numbers, and the selection picks the members whose score is
    low by chance, so it read 0.79 of the measured error on room_corner where this reads 1.02
    (docs/error.md)."""
    unknown = ~(np.isfinite(half_a).all(axis=2) & np.isfinite(half_b).all(axis=2))
    fa = np.where(unknown[..., None], 0.0, half_a)
    fb = np.where(unknown[..., None], 0.0, half_b)
    taps = gaussian_taps(sigma)

    def clip(x):
        return np.clip(x, 0.0, CLIP)

    au, bu = clip(fa), clip(fb)
    du = np.square(au - bu)
    variance = 0.25 * kappa * du  # of the chosen member, per pixel and channel (member 0 so far)
    bias = np.zeros_like(du)
    selection = np.zeros(du.shape[:2], dtype=np.uint8)
    image = None if full is None else full.copy()
    if bank is not None and len(bank) > 1:
        var_half = smooth(du, taps) * 0.5  # Var_u(half); member 0's score is D_0 = Delta_0 = du
        best_score = (var_half * (1.0 + 0.5 * kappa)).mean(axis=2)
        scale = smooth(0.5 * (au + bu).mean(axis=2), taps)
        floor = np.square(FLOOR * scale)
        own = np.square(fa - fb).mean(axis=2)  # unclipped, for the move limit
        noise = np.maximum(own, median3(own))
        for j in range(1, len(bank)):
            aj, bj = clip(bank.member(fa, j)), clip(bank.member(fb, j))
            dj = np.square(aj - bj)
            score = smooth(0.5 * (np.square(aj - bu) + np.square(bj - au)) - (0.5 - 0.25 * kappa) * dj,
                           taps).mean(axis=2)
            better = score < best_score - floor
            if full is not None and np.any(better):
                wide = bank.member(full, j)
                moved = np.square(wide - full).mean(axis=2)
                better &= moved <= VETO * VETO * (0.25 * kappa * noise + floor)
                image[better] = wide[better]
            if np.any(better):
                selection[better] = j
                best_score = np.where(better, score, best_score)
                variance = np.where(better[..., None], 0.25 * kappa * dj, variance)
                bias = np.where(better[..., None], (aj - au) * (bj - bu), bias)
    err2 = smooth(variance, taps) + np.maximum(smooth(bias, taps), 0.0)
    return ErrorMaps(selection, np.sqrt(np.maximum(err2, 0.0)).astype(np.float32), image)


def apply_selection(image: np.ndarray, selection: np.ndarray, bank: SupportBank,
                    channels: int = 3) -> np.ndarray:
    """``image`` (h, w, C) with each pixel's first ``channels`` channels from its bank member;
    pixels of member 0 are ``image``'s own values, bit for bit."""
    out = image.copy()
    for j in range(1, len(bank)):
        where = selection == j
        if np.any(where):
            wide = bank.member(image[:, :, :channels].astype(np.float64), j)
            out[where, :channels] = wide[where]
    return out


def apply_to_planes(planes: Dict[str, np.ndarray], selection: np.ndarray, bank: SupportBank) -> Dict[str, np.ndarray]:
    """The same selection for single-channel planes (colour passes' R, G, B): each its own
    member blur, member 0 untouched."""
    out = {}
    for name, plane in planes.items():
        out[name] = apply_selection(plane[:, :, None], selection, bank, channels=1)[:, :, 0]
    return out


def summary(metadata: dict) -> str:
    """', estimated RMSE 0.0123' (and the share of widened pixels) for a result line; '' when the
    film made no estimate."""
    text = ""
    if metadata.get("estimated_rmse") is not None:
        text += f", estimated RMSE {metadata['estimated_rmse']:.4g}"
    if metadata.get("support_widened") is not None:
        text += f", wider support in {metadata['support_widened']:.0%} of pixels"
    return text
