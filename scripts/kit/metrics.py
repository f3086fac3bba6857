"""Error measures of an image against a reference: one implementation of each.

Images are (H, W, C) arrays, linear RGB first (alpha and other channels are ignored), rows
top-down; differences are taken in float64.  ``errors`` computes several at once from one
difference image; FLIP compares view-transformed (display) images.
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Sequence

import numpy as np

LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 luminance weights
RELMSE_EPS = 1e-2  # relative MSE (x - r)^2 / (r^2 + eps): eps keeps black pixels from dominating


def difference(test: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """test - ref on RGB, float64."""
    return test[..., :3].astype(np.float64) - ref[..., :3].astype(np.float64)


def _rmse(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(d ** 2)))


def rmse(test: np.ndarray, ref: np.ndarray) -> float:
    """Root mean square error on linear RGB."""
    return _rmse(difference(test, ref))


def relative_rmse(test: np.ndarray, ref: np.ndarray) -> float:
    """RMSE over the reference's mean absolute value (NaN for a black reference)."""
    return _relative_rmse(_rmse(difference(test, ref)), ref)


def _relative_rmse(value: float, ref: np.ndarray) -> float:
    mean = float(np.mean(np.abs(ref[..., :3].astype(np.float64))))
    return value / mean if mean > 0 else math.nan


def relmse(test: np.ndarray, ref: np.ndarray, eps: float = RELMSE_EPS) -> float:
    """Relative MSE: the mean of (x - r)^2 / (r^2 + eps)."""
    return _relmse(difference(test, ref), ref, eps)


def _relmse(d: np.ndarray, ref: np.ndarray, eps: float = RELMSE_EPS) -> float:
    return float(np.mean(d ** 2 / (ref[..., :3].astype(np.float64) ** 2 + eps)))


def max_error(test: np.ndarray, ref: np.ndarray) -> float:
    """Largest absolute difference of any RGB value."""
    return float(np.max(np.abs(difference(test, ref))))


def rmse_compressed(test: np.ndarray, ref: np.ndarray) -> float:
    """RMSE of x / (1 + x) (negatives as 0): bounded, so a few HDR fireflies cannot stand for the
    whole image."""
    a = np.maximum(test[..., :3].astype(np.float64), 0.0)
    b = np.maximum(ref[..., :3].astype(np.float64), 0.0)
    return _rmse(a / (1 + a) - b / (1 + b))


def error_luminance(test: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """|test - ref| weighted to luminance, per pixel (a heat map)."""
    return np.abs(difference(test, ref)) @ LUMA


def spectrum_peak_db(err: np.ndarray) -> Optional[float]:
    """Strongest non-DC power of the (luminance) error over its median power, in dB.

    Noise has a flat spectrum (white noise of n bins peaks near 10·log10(ln n) ≈ 10 dB above the
    median); structured aliasing (moiré) concentrates in a few frequencies and peaks far higher.
    """
    if err.size < 16:
        return None
    p = np.abs(np.fft.fft2(err - err.mean())) ** 2
    p[0, 0] = 0.0
    flat = p.ravel()[1:]
    med = float(np.median(flat))
    if med <= 0.0:
        return None if float(flat.max()) <= 0.0 else 999.0
    return float(10.0 * math.log10(float(flat.max()) / med))


def aliasing_peak(err: np.ndarray) -> float:
    """The (luminance) error's strongest 2-D power over the median power at the same radius.

    Moiré is directional, so peaks are 2-D, each normalised by the median of its frequency ring
    (32 rings up to Nyquist); DC and the lowest ring (< 2 cycles per image) are excluded.
    A ratio, not dB; unlike ``spectrum_peak_db`` (one median for the whole spectrum), noise
    shaped by a smooth filter, strong at low frequencies, is not a peak here.
    """
    e = err - err.mean()
    p = np.abs(np.fft.fftshift(np.fft.fft2(e))) ** 2
    h, w = p.shape
    yy, xx = np.mgrid[0:h, 0:w]
    rr = np.hypot((yy - h // 2) / h, (xx - w // 2) / w)
    bins = np.minimum((rr * 2 * 32).astype(int), 32)
    med = np.array([np.median(p[bins == b]) if np.any(bins == b) else 1.0 for b in range(33)])
    ratio = p / np.maximum(med[bins], 1e-30)
    ratio[rr < 2.0 / min(h, w)] = 0.0
    return float(ratio.max())


def flip_available() -> bool:
    """Whether ꟻLIP can be computed (the flip-evaluator package is installed)."""
    try:
        import flip_evaluator  # noqa: F401
    except ImportError:
        return False
    return True


def flip(test_display: np.ndarray, ref_display: np.ndarray) -> Optional[float]:
    """Mean ꟻLIP (LDR) between two view-transformed images in [0, 1]; None without the
    flip-evaluator package or for an image less than 2 pixels on a side."""
    try:
        import flip_evaluator
    except ImportError:
        return None
    if ref_display.shape[0] < 2 or ref_display.shape[1] < 2:
        return None
    ref = np.ascontiguousarray(ref_display[..., :3], np.float32)
    test = np.ascontiguousarray(test_display[..., :3], np.float32)
    _, mean, _ = flip_evaluator.evaluate(ref, test, "LDR", applyMagma=False)
    return float(mean)


# The measures ``errors`` knows, each from (difference, reference).
_FROM_DIFFERENCE = {
    "rmse": lambda d, ref: _rmse(d),
    "relative_rmse": lambda d, ref: _relative_rmse(_rmse(d), ref),
    "relmse": _relmse,
    "max_error": lambda d, ref: float(np.max(np.abs(d))),
    "error_peak_db": lambda d, ref: spectrum_peak_db(d @ LUMA),
    "alias_peak": lambda d, ref: aliasing_peak(d @ LUMA),
}
NAMES = tuple(_FROM_DIFFERENCE)


def errors(test: np.ndarray, ref: np.ndarray, names: Sequence[str]) -> Dict[str, Optional[float]]:
    """{name: value} for each of ``names`` (from ``NAMES``), in that order, from one difference."""
    unknown = [n for n in names if n not in _FROM_DIFFERENCE]
    if unknown:
        raise KeyError(f"unknown error measure(s) {unknown}; known: {list(NAMES)}")
    d = difference(test, ref)
    return {n: _FROM_DIFFERENCE[n](d, ref) for n in names}
