"""Where a subpass's samples lie: inside every pixel ('pixel', the pattern's offsets as they
are) or spread over the filter's whole support ('filter'), which a denoiser needs.  Pure NumPy.

Why.  OIDN needs each pixel's own samples, with noise independent from pixel to pixel, and it
takes a pixel filter only when the samples are distributed as the filter (OIDN's documentation;
``core/denoising.py``).  A pattern offset o in [0, 1)^2 puts every pixel's sample inside its own
square, so a pixel's own samples can only ever make a box.  Placement 'filter' moves subpass k's
samples by a whole number of pixels n_k as well: render pixel q's sample lies at
q + 0.5 + u_k + n_k, u_k = o_k - 0.5, i.e. in pixel q + n_k at the same offset o_k.

* The splatted reconstruction stays what it was: every sample still lies at offset o_k inside
  some pixel, so the film adds the subpass shifted by n_k (``split``) and the positions inside
  the pixel are the pattern's, stratified as before.
* Per axis, n is drawn given u with probability P(n | u) = |g(u + n)| / rho(u),
  rho(u) = sum_m |g(u + m)|, so a render pixel's own sample has density |g(d)| / rho(d mod 1) at
  d = u + n.  Weighted by w = sign(g(d)) rho(u) (``own_weights``), the own-pixel mean
  sum_k w_k L_k(q) / sum_k w_k converges to the filtered image: E[w L] = int g(d) L(q + d) dd.
  rho is nearly flat for the usual filters (Blackman-Harris 1.5: 1.04 to 1.11; Mitchell 1.00 to
  1.14; Gaussian 0.95 to 0.99), so the weights cost almost no variance, unlike the
  filter's own values f(d) on offsets spread uniformly over the support (a quarter of the
  samples' worth for Blackman-Harris).  Negative lobes give negative weights, as pbrt-v4 weighs
  its samples.
* The draw of n is stratified jointly with u: on each axis v_k is the radical inverse (base 2 for
  x, 3 for y) of the rank of u_k among the K offsets, so that (u_k, v_k) is close to a Hammersley
  set, and n_k inverts the CDF of P(. | u_k) at v_k.  On step edges through a pixel (400 random
  ones, Blackman-Harris 1.5, best-candidate offsets) the own-pixel mean's RMS error was 0.056,
  0.030 and 0.0098 at K = 16, 32 and 256, against 0.082, 0.058 and 0.030 for v along an R2
  sequence, and 0.046, 0.030 and 0.0097 for offsets warped through the filter's inverse CDF
  (which would move the splat's offsets inside the pixel).  The v are rotated so that v_0 = 0.5:
  that gives n = 0 to subpass 0 for every filter here, and subpass 0 holds Cycles' sample 0,
  which the first-sample passes (Depth) read at the pixel centre.
"""
from __future__ import annotations

import math
from typing import Tuple

import numpy as np

PLACEMENTS = ("pixel", "filter")
DEFAULT_PLACEMENT = "pixel"
BASES = (2, 3)  # the radical inverses' bases of the x and y draws


def radical_inverse(i: np.ndarray, base: int) -> np.ndarray:
    """The digits of each non-negative integer mirrored about the point, in ``base``."""
    i = np.asarray(i, dtype=np.int64).copy()
    out = np.zeros(i.shape, dtype=np.float64)
    scale = 1.0
    while np.any(i > 0):
        scale /= base
        out += scale * (i % base)
        i //= base
    return out


def check_placement(value) -> str:
    if value not in PLACEMENTS:
        raise ValueError(f"placement={value!r} is not a placement; choose one of {list(PLACEMENTS)}")
    return value


def max_shift(filter_) -> int:
    """The largest whole-pixel move on an axis: u + n stays within the radius for |u| <= 0.5."""
    return max(0, int(math.ceil(filter_.radius - 0.5 - 1e-9)))


def _candidates(filter_, u: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(n, |g(u + n)|): (M,) shifts and (len(u), M) magnitudes."""
    s = max_shift(filter_)
    n = np.arange(-s, s + 1)
    return n, np.abs(filter_.evaluate(u[:, None] + n[None, :]))


def shifts(filter_, offsets) -> np.ndarray:
    """(K, 2) whole-pixel moves for (K, 2) pattern offsets in [0, 1)^2 (see the module docstring)."""
    offsets = np.asarray(offsets, dtype=np.float64)
    if offsets.ndim != 2 or offsets.shape[1] != 2:
        raise ValueError(f"offsets of shape {offsets.shape} are not (K, 2)")
    if offsets.size and (offsets.min() < 0.0 or offsets.max() >= 1.0):
        raise ValueError("placement 'filter' starts from offsets in [0, 1); "
                         f"these span [{offsets.min():.4g}, {offsets.max():.4g}]")
    out = np.zeros(offsets.shape, dtype=np.int64)
    if not len(offsets):
        return out
    for axis in (0, 1):
        rank = np.argsort(np.argsort(offsets[:, axis], kind="stable"), kind="stable")
        v = radical_inverse(rank, BASES[axis])
        v = np.mod(v - v[0] + 0.5, 1.0)
        n, mag = _candidates(filter_, offsets[:, axis] - 0.5)
        cdf = np.cumsum(mag, axis=1)
        total = cdf[:, -1:]
        pick = np.argmax((cdf >= v[:, None] * total) & (mag > 0), axis=1)  # never a move of weight 0
        # An offset on a half-open box's excluded edge has no move with weight: it stays (weight 0).
        out[:, axis] = np.where(total[:, 0] > 0, n[pick], 0)
    return out


def spread(filter_, offsets) -> np.ndarray:
    """Placement 'filter': the (K, 2) offsets moved by ``shifts`` (offsets beyond [0, 1))."""
    offsets = np.asarray(offsets, dtype=np.float64)
    return offsets + shifts(filter_, offsets)


def place(placement: str, filter_, offsets) -> np.ndarray:
    """The offsets a render of ``placement`` renders (a fresh array)."""
    if check_placement(placement) == "pixel":
        return np.array(offsets, dtype=np.float64)
    return spread(filter_, offsets)


def split(offset) -> Tuple[Tuple[int, int], Tuple[float, float]]:
    """An offset in pixels -> (its whole-pixel move, its offset in [0, 1)^2)."""
    ox, oy = float(offset[0]), float(offset[1])
    sx, sy = math.floor(ox), math.floor(oy)
    return (int(sx), int(sy)), (ox - sx, oy - sy)


def own_weights(filter_, offset) -> float:
    """The weight of a render pixel's own sample at ``offset`` (placement 'filter') in the
    own-pixel mean: per axis sign(g(d)) rho(u), d = offset - 0.5 and u its part in the pixel."""
    w = 1.0
    for value in (float(offset[0]), float(offset[1])):
        d = value - 0.5
        u = d - math.floor(d + 0.5)  # in [-0.5, 0.5)
        _, mag = _candidates(filter_, np.array([u]))
        g = float(filter_.evaluate(np.array([d]))[0])
        w *= math.copysign(float(mag.sum()), g) if g != 0.0 else 0.0
    return w


def move(shape, shift: Tuple[int, int]):
    """For an (h, w) frame and a whole-pixel ``shift``: (rows, columns) slices of the part of a
    subpass that stays on the frame, and the region (x0, y0, x1, y1) it lands on; None when the
    move leaves nothing on it."""
    h, w = shape[:2]
    sx, sy = shift
    c0, c1 = max(0, -sx), min(w, w - sx)
    r0, r1 = max(0, -sy), min(h, h - sy)
    if c0 >= c1 or r0 >= r1:
        return None
    return (slice(r0, r1), slice(c0, c1)), (c0 + sx, r0 + sy, c1 + sx, r1 + sy)


def landing(shape, offset):
    """Where a subpass at ``offset`` lands on its (h, w) frame: ((rows, columns) of it kept,
    region or None for the whole frame, offset in [0, 1)^2); None when nothing stays on it."""
    shift, inside = split(offset)
    if shift == (0, 0):
        return (slice(None), slice(None)), None, inside
    moved = move(shape, shift)
    return None if moved is None else (moved[0], moved[1], inside)
