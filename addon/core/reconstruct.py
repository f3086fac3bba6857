"""Streaming weighted-average reconstruction of subpass images.

    I(p) = sum_k sum_q f(p - (q + o_k)) L_k(q)  /  sum_k sum_q f(p - (q + o_k))

Conventions (shared by the whole project): images are (H, W, C) arrays with rows top-down; a
subpass offset (ox, oy) in [0, 1)^2 is the sample position inside every pixel's square, ox to the
right, oy down, (0.5, 0.5) the centre.  Subpass pixel q was sampled at (qx + ox, qy + oy) and
weighs f(px + 0.5 - qx - ox, py + 0.5 - qy - oy) in output pixel p.

Because every filter is separable, a subpass contributes the small kernel
hx[dx] * hy[dy] = g(dx + 0.5 - ox) * g(dy + 0.5 - oy) over integer taps d = p - q, applied as a row
pass then a column pass.  Numerator and weight sum are float64 and live for the whole run: memory
is O(image) whatever the number of subpasses.  Each pass is an np.einsum sum over a strided view,
element-wise multiply-adds in tap order (no BLAS), so the same inputs in the same order give
bit-identical output whatever the chunking (see ``Accumulator._filter_rows``).

Stability policy (each part is counted, see the ``Accumulator`` attributes):

* a sample with a NaN, an infinity or a value beyond float32's range in any channel gets zero
  weight in all channels (the float32 result could not hold it anyway);
* weight-sum guard: a pixel whose weight sum is not safely positive, sum w <= GUARD_RATIO *
  sum |w| (negative lobes cancelling, sparse or one-sided samples), is not divided; it falls back
  to the average of the samples inside its own square (the half-open box of radius 0.5), a
  non-negative estimate kept in a second accumulator.  This only exists for filters with
  negative lobes: for the others sum w = sum |w|.  A pixel whose sum |w| is below TINY_WEIGHT is
  uncovered: it gets 0 and is reported;
* negative output: ``keep``, ``clamp`` to >= 0, ``range`` (the default: a divided pixel whose
  colour leaves the range of the samples that reached it, which only the ringing of negative
  lobes does, takes the mean of its own samples, as the box fallback below; every other pixel
  is the filter's; so no black holes next to highlights; ``dering``; docs/negative_lobes.md
  compares the policies), or
  ``compress``: colour samples are range-
  compressed before filtering and expanded after (OpenImageIO's rangecompress/rangeexpand), which
  tames the ringing of negative lobes around HDR highlights; the result is then clamped to >= 0.
  The expansion is exponential (each 0.18 of compressed value is a factor e), so the overshoot
  that negative lobes add next to an edge comes out multiplied: Lanczos' 8.5 % of a 0.01 to 1e6
  step (3.0 compressed) is 0.26, i.e. 4x the brightest sample.  Under ``compress`` a divided
  pixel's colour is therefore clamped to the range of the samples that reached it (non-zero
  weight; the curve being monotonic, that is the compressed value clamped to the compressed
  samples' range), kept per pixel beside the sums: O(image) memory still.  Box-fallback pixels
  average their own samples and need no clamp.  Alpha is never compressed nor range-clamped.
"""
from __future__ import annotations

import math
import numbers
from typing import Optional, Tuple

import numpy as np

from .filters import Filter, make

NEGATIVE_POLICIES = ("keep", "clamp", "compress", "range")
# One line per policy, said wherever a policy is shown (the contact sheets, the panel's tooltips).
NEGATIVE_TEXT = {
    "keep": "negative lobes kept as they are (sharpest; may ring and go below 0)",
    "clamp": "negative pixels clamped to 0",
    "compress": "HDR samples range-compressed before filtering and expanded after",
    "range": "de-ring: a pixel that negative lobes push outside its samples' range takes its own samples' mean",
}
# The policies that keep each pixel's sample range and clamp a divided pixel to it.
RANGE_POLICIES = ("compress", "range")

# Below this ratio the division could amplify the numerator by more than 1/GUARD_RATIO = 1000x.
GUARD_RATIO = 1e-3
# Weights this small carry no information; products with sample values would be subnormal.
TINY_WEIGHT = 1e-200

FLOAT32_MAX = float(np.finfo(np.float32).max)
# The smallest float64 that rounds to inf in float32 (FLOAT32_MAX plus half an ulp, a tie that
# rounds to even, i.e. up).  Values below it round to FLOAT32_MAX anyway, so only values at or
# above it count as saturated; averages of float32-max samples do not, whatever their rounding.
FLOAT32_LIMIT = 2.0**128 - 2.0**103

# Under 'compress', a value that lies outside its pixel's sample range by less than this (relative
# to the range's magnitude) is clamped but not counted in clamp_count: equal samples average to a
# few ulp off their value, real ringing is percent-sized.
RANGE_SLACK = 1e-9

# OpenImageIO's rangecompress (coefficients "courtesy of Sony Pictures Imageworks"): identity up
# to the knee 0.18, then a + b log(1 + c |x|).  OIIO's float32 `a` leaves a 5e-6 step at the knee;
# `a` is re-derived here so that the curve is continuous and rangeexpand inverts it exactly.
_KNEE = 0.18
_B = 0.18351669609546661377
_C = 284.3577880859375
_A = _KNEE - _B * math.log1p(_C * _KNEE)


def rangecompress(x) -> np.ndarray:
    """OIIO-style range compression: identity for |x| <= 0.18, logarithmic above, odd."""
    x = np.asarray(x, dtype=np.float64)
    ax = np.abs(x)
    return np.where(ax > _KNEE, np.copysign(_A + _B * np.log1p(_C * ax), x), x)


def rangeexpand(y) -> np.ndarray:
    """Inverse of ``rangecompress`` (it overflows for |y| beyond about 130)."""
    y = np.asarray(y, dtype=np.float64)
    ay = np.abs(y)
    big = ay > _KNEE
    x = np.expm1((np.where(big, ay, _KNEE) - _A) / _B) / _C
    return np.where(big, np.copysign(x, y), y)


_YMAX = float(rangecompress(FLOAT32_LIMIT))


def _compress_inplace(v: np.ndarray) -> None:
    ax = np.abs(v)
    np.copyto(v, np.copysign(_A + _B * np.log1p(_C * ax), v), where=ax > _KNEE)


def colour_parts(a: np.ndarray, alpha_channel: Optional[int]) -> list:
    """Views of the colour channels of ``a`` (..., C): all of it, or the parts beside alpha."""
    c = alpha_channel
    return [a] if c is None else [a[..., :c], a[..., c + 1 :]]


def compress_colour(v: np.ndarray, alpha_channel: Optional[int]) -> None:
    """Range-compress the colour channels of samples ``v`` (..., C) in place; alpha is left as
    it is (the "compress" negative policy, before accumulation)."""
    for part in colour_parts(v, alpha_channel):
        _compress_inplace(part)


def _taps(filt: Filter, offsets, margin: int):
    """Per offset: (first tap d, weights g(d + 0.5 - offset)) trimmed of zeros, or None."""
    d = np.arange(-margin, margin + 1)
    weights = filt.evaluate((d + 0.5)[None, :] - np.asarray(offsets)[:, None])
    taps = []
    for w in weights:
        nz = np.flatnonzero(w)
        taps.append(None if nz.size == 0 else (int(d[nz[0]]), w[nz[0] : nz[-1] + 1]))
    return taps


def _as_int(name: str, value, minimum: int = 1, maximum: Optional[int] = None) -> int:
    if (isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum
            or (maximum is not None and value > maximum)):
        bound = f"in {minimum}..{maximum}" if maximum is not None else f">= {minimum}"
        raise ValueError(f"{name}={value!r} must be an integer {bound}")
    return int(value)


def check_region(region, width: int, height: int) -> Tuple[int, int, int, int]:
    """A region (x0, y0, x1, y1) of integers inside a width x height frame, the whole frame for
    None; ValueError naming it otherwise.  Shared by the colour and Cryptomatte reconstructors."""
    if region is None:
        return 0, 0, width, height
    try:
        x0, y0, x1, y1 = region
        ok = all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in region)
    except (TypeError, ValueError):
        ok = False
    if not ok or not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise ValueError(f"region={region!r} must be integers (x0, y0, x1, y1) with "
                         f"0 <= x0 < x1 <= {width} and 0 <= y0 < y1 <= {height}")
    return int(x0), int(y0), int(x1), int(y1)


def check_setup(height, width, channels, filter, negative, alpha_channel):
    """Validated (height, width, channels, Filter, negative, alpha_channel) of an accumulator
    (this one and ``reconstruct_per_pixel.PerPixelAccumulator``)."""
    height = _as_int("height", height)
    width = _as_int("width", width)
    channels = _as_int("channels", channels)
    if isinstance(filter, str):
        filter = make(filter)
    if not isinstance(filter, Filter):
        raise ValueError(f"filter={filter!r} must be a Filter (see filters.make) or its name")
    if negative not in NEGATIVE_POLICIES:
        raise ValueError(
            f"negative={negative!r} is not a negative policy; choose one of "
            f"{list(NEGATIVE_POLICIES)}"
        )
    if alpha_channel is not None:
        alpha_channel = _as_int("alpha_channel", alpha_channel, minimum=0)
        if alpha_channel >= channels:
            raise ValueError(f"alpha_channel={alpha_channel!r} must be < channels={channels}")
    return height, width, channels, filter, negative, alpha_channel


def check_mergeable(acc, other) -> None:
    """ValueError unless ``other`` is an accumulator of the class of ``acc`` with the same size,
    filter, negative policy and alpha channel, i.e. one whose sums can be added to those of acc."""
    if type(other) is not type(acc):
        raise ValueError(f"cannot merge a {type(other).__name__} into a {type(acc).__name__}")
    for name in ("height", "width", "channels", "filter", "negative", "alpha_channel"):
        mine, theirs = getattr(acc, name), getattr(other, name)
        # Filters compare by their description (name, radius, parameters: Filter.__eq__), not by
        # identity; repr rounds to 4 digits, so the message then shows the descriptions.
        if mine != theirs:
            if name == "filter" and repr(mine) == repr(theirs):
                mine, theirs = mine.to_dict(), theirs.to_dict()
            raise ValueError(f"cannot merge: {name} differs, {mine!r} here and {theirs!r} in the "
                             "other accumulator")


def setup_frame(acc, height, width, channels, filter, negative, alpha_channel):
    """Validate and set an accumulator's height, width, channels, filter, negative and
    alpha_channel, and its margin (the filter's reach + 1); returns the padded frame's
    (rows, columns).  Shared by this Accumulator and ``PerPixelAccumulator``."""
    (acc.height, acc.width, acc.channels, acc.filter, acc.negative,
     acc.alpha_channel) = check_setup(height, width, channels, filter, negative, alpha_channel)
    m = acc._margin = int(math.ceil(acc.filter.radius)) + 1
    return acc.height + 2 * m, acc.width + 2 * m


def finish_values(out: np.ndarray, negative: str, alpha_channel: Optional[int],
                  sample_range: Optional[Tuple[np.ndarray, np.ndarray]] = None):
    """The per-pixel tail of a result, in place: the negative policy (alpha left alone) and
    saturation to the float32 range.  Returns (out, how many values it changed).

    ``sample_range`` (``compress`` only): (lo, hi) like ``out``, the smallest and largest sample
    that reached each value, NaN where no clamp applies; the expanded colour is clamped to it."""
    if negative not in RANGE_POLICIES:
        # Most images have nothing to count: two reductions tell, instead of a mask of changes.
        lo, hi = out.min(), out.max()  # NaN: both comparisons below fail
        if (negative == "keep" or lo >= 0.0) and -FLOAT32_LIMIT < lo and hi < FLOAT32_LIMIT:
            if negative == "clamp":
                np.maximum(out, 0.0, out=out)  # turns -0.0 into 0.0, as below
            if not (-FLOAT32_MAX <= lo and hi <= FLOAT32_MAX):
                np.clip(out, -FLOAT32_MAX, FLOAT32_MAX, out=out)
            return out, 0
    return counted_finish_values(out, negative, alpha_channel, sample_range)


def dering(out: np.ndarray, good: np.ndarray, lo: np.ndarray, hi: np.ndarray, own_mean,
           alpha_channel: Optional[int]) -> int:
    """The ``range`` policy's first step, in place: a divided pixel (``good``) whose colour left
    the range [lo, hi] of the samples that reached it (the ringing of negative lobes: a black hole
    next to a highlight, an overshoot beside it) takes the mean of its own samples instead, the
    box fallback's estimate, which lies inside that range.  ``own_mean(ys, xs)`` gives those
    pixels' means and which of them have samples.  Returns how many pixels were replaced.  With a
    filter without negative lobes no divided pixel leaves its range, and nothing changes."""
    colour = [c for c in range(out.shape[-1]) if c != alpha_channel]
    v, lo, hi = out[..., colour], lo[..., colour], hi[..., colour]
    slack = RANGE_SLACK * np.fmax(np.abs(lo), np.abs(hi))
    with np.errstate(invalid="ignore"):
        outside = good & np.any((v > hi + slack) | (v < lo - slack), axis=-1)
    ys, xs = np.nonzero(outside)
    if not ys.size:
        return 0
    means, has = own_mean(ys, xs)
    out[ys[has], xs[has]] = means[has]
    return int(np.count_nonzero(has))


def counted_finish_values(out: np.ndarray, negative: str, alpha_channel: Optional[int],
                          sample_range: Optional[Tuple[np.ndarray, np.ndarray]] = None):
    """``finish_values`` without its shortcut: every value checked against a mask of changes."""
    changed = np.zeros(out.shape, dtype=bool)
    if negative in RANGE_POLICIES:
        colour, flags = colour_parts(out, alpha_channel), colour_parts(changed, alpha_channel)
        ranges = ([colour_parts(b, alpha_channel) for b in sample_range]
                  if sample_range is not None else [[None] * len(colour)] * 2)
        for v, f, lo, hi in zip(colour, flags, *ranges):
            if negative == "compress":
                f |= (v > _YMAX) | (v < -_YMAX)
                np.clip(v, -_YMAX, _YMAX, out=v)
                for r in range(0, len(v), 64):  # row blocks keep the temporaries small
                    v[r : r + 64] = rangeexpand(v[r : r + 64])
            if lo is not None:
                # fmin/fmax ignore a NaN bound, and comparisons with NaN are False.
                slack = RANGE_SLACK * np.fmax(np.abs(lo), np.abs(hi))
                f |= (v > hi + slack) | (v < lo - slack)
                np.fmin(v, hi, out=v)
                np.fmax(v, lo, out=v)
    if negative in ("clamp", "compress", "range"):
        changed |= out < 0.0
        np.maximum(out, 0.0, out=out)
    # Saturate so that the float32 result stays finite whatever the policy.
    changed |= (out >= FLOAT32_LIMIT) | (out <= -FLOAT32_LIMIT)
    np.clip(out, -FLOAT32_MAX, FLOAT32_MAX, out=out)
    return out, int(np.count_nonzero(changed))



def check_offset(offset) -> Tuple[float, float]:
    """A subpass's subpixel offset as two floats in [0, 1); ValueError naming it otherwise.
    Every reconstructor that takes an offset (colour, passes, Cryptomatte) checks it here."""
    try:
        ox, oy = (float(v) for v in offset)
        ok = not any(isinstance(v, bool) for v in offset)
    except (TypeError, ValueError):
        ok = False
    if not ok or not (0.0 <= ox < 1.0 and 0.0 <= oy < 1.0):
        raise ValueError(f"offset={offset!r} must be two numbers in [0, 1)")
    return ox, oy

class Accumulator:
    """Streaming reconstruction of an (H, W, C) image from subpasses (see the module docstring).

    ``add(image, offset, region=None)`` adds one subpass, ``result()`` gives the image and may be
    called at any time, as often as wanted.  Counters: ``subpasses``, ``nonfinite_count``
    (rejected samples, i.e. pixel-subpass pairs), and from the most recent ``result()``:
    ``guard_count`` / ``guard_mask()`` (pixels that took the box fallback), ``uncovered_count`` /
    ``uncovered_mask()`` (pixels with no usable estimate, set to 0) and ``clamp_count`` (values
    changed by the negative policy or by saturation to the float32 range; 'compress' range clamps
    count from RANGE_SLACK on).

    ``merge(other)`` adds the partial sums of another accumulator of the same setup (subpasses
    accumulated elsewhere, e.g. in another process and pickled): the result is that of one
    accumulator fed both sequences, up to the order of the float64 additions (bound in
    ``merge``), and merging into a fresh accumulator copies the other bit for bit.

    Against the element-wise passes used before (a multiply into a temporary and an add per tap,
    kept as ``reconstruct_reference.PreviousAccumulator``), the sums differ in the order of the
    float64 additions only (and, where NumPy's einsum fuses multiply and add, as on arm64, in
    the products' rounding): each element of the numerator is a sum of at most
    K (2m + 1) + 2m + 1 rounded terms before and K + 2 (2m + 1) now, both within
    n = (K + 2)(2m + 1).  A value then differs by at most merge's bound with that n,
    2 gamma(n) (wabs / wsum) (Lmax + |r|) + 2 u |r| (under 'compress' times the expansion's
    slope); box-fallback sums and sample ranges are unchanged bit for bit.
    ``tests/core/test_reconstruct_previous.py`` asserts it; on its cases (HDR values, regions,
    rejected samples) the largest difference is 1.3 % of the bound, and on the benchmark's
    1920 x 1080 images the float32 result is bit-identical.
    """

    # Bytes of padded row per chunk (8 rows of a 1920-pixel RGBA frame): of 128 KiB to 2 MiB,
    # 256 to 512 KiB ran fastest (scripts/bench_reconstruct.py); smaller chunks pay NumPy's cost
    # per call more often, larger ones spill out of the caches.
    _CHUNK_BYTES = 1 << 19
    # Chunks of rows the ring of row-pass rows holds before its last rows move to the top.
    _RING_CHUNKS = 2

    def __init__(
        self,
        height: int,
        width: int,
        channels: int,
        filter,
        negative: str = "keep",
        alpha_channel: Optional[int] = None,
        *,
        sums_dtype=np.float64,
        box_fallback: bool = True,
    ) -> None:
        # ``sums_dtype=float32`` and ``box_fallback=False`` make the light accumulator of an
        # estimate (``core/error.HalfImages``): half the memory, and no box sums for the few
        # pixels whose weights cancel (they read as uncovered, 0).
        # Outputs up to `margin` pixels outside the frame are accumulated and dropped: every
        # shifted slice then stays in bounds and the row pass runs on contiguous memory.
        shape = setup_frame(self, height, width, channels, filter, negative, alpha_channel)
        filter, m = self.filter, self._margin
        self._num = np.zeros(shape + (self.channels,), dtype=sums_dtype)
        self._wsum = _WeightSum(shape, 2 * m + 1)
        self._fallback = bool(filter.negative_lobes) and box_fallback
        if self._fallback:
            self._wabs = _WeightSum(shape, 2 * m + 1)
            self._box = np.zeros((self.height, self.width, self.channels))
            self._box_frames = 0  # full-frame subpasses without rejected samples
            self._box_count: Optional[np.ndarray] = None  # the others, allocated when needed
        self._range = self.negative in RANGE_POLICIES
        if self._range:
            # The smallest and largest sample each padded-frame value received with non-zero
            # weight (NaN: none yet), for the clamp of finish_values.
            self._lo = np.full(self._num.shape, np.nan)
            self._hi = np.full(self._num.shape, np.nan)
        self._derive()

        self.subpasses = 0
        self.nonfinite_count = 0
        self.guard_count = 0
        self.clamp_count = 0
        self.uncovered_count = 0
        self._guard_mask = np.zeros((self.height, self.width), dtype=bool)
        self._uncovered_mask = np.zeros((self.height, self.width), dtype=bool)

    def _derive(self) -> None:
        """The attributes that are not state: a view of the numerator and scratch buffers."""
        self._flat_num = self._num.reshape(self._num.shape[0], -1)  # a view: _num is contiguous
        self._buffers: dict = {}

    # Pickle would turn the view _flat_num into an independent copy, which later adds would
    # write instead of _num; the scratch buffers (often larger than the sums) are not state.
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_flat_num"], state["_buffers"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._derive()

    def __repr__(self) -> str:
        return (
            f"Accumulator({self.height}x{self.width}x{self.channels}, {self.filter!r}, "
            f"negative={self.negative!r}, subpasses={self.subpasses})"
        )

    # -- public API -------------------------------------------------------------------------
    def add(self, image, offset, region=None) -> None:
        """Add one subpass: ``image`` sampled at ``offset`` in every pixel of ``region``.

        ``region=(x0, y0, x1, y1)`` are half-open pixel bounds in the frame (x = columns,
        y = rows, top-down); ``image`` then has shape (y1 - y0, x1 - x0, channels).  Its samples
        reach every output pixel within the filter radius, also outside the region.
        """
        x0, y0, x1, y1 = check_region(region, self.width, self.height)
        image = self._check_image(image, y1 - y0, x1 - x0)
        ox, oy = check_offset(offset)
        # Underflow (tiny weights times tiny values) is expected; any other floating-point
        # condition would be a bug and is left to the caller's np.errstate.
        with np.errstate(under="ignore"):
            self._add(image, ox, oy, x0, y0)
        self.subpasses += 1

    def result(self, dtype=np.float32, region=None) -> np.ndarray:
        """The reconstructed (H, W, C) image (float32 by default; float64 for checks).

        With ``region=(x0, y0, x1, y1)`` only that window of it, bit-identical to the same window
        of the whole result (every step after the sums is per pixel) at the cost of the window;
        a windowed result leaves the counters and masks of the last whole ``result()`` alone.
        """
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype={dtype!r} must be float32 or float64")
        window = None if region is None else check_region(region, self.width, self.height)
        with np.errstate(under="ignore"):
            return self._result(window).astype(dtype, copy=False)  # a fresh array either way

    def merge(self, other: "Accumulator") -> None:
        """Add the partial sums of ``other`` into this accumulator (``other`` is left as it is).

        ``other`` must be an ``Accumulator`` with the same height, width and channels, an equal
        filter (the same name, radius and parameters), the same negative policy and alpha
        channel, or ValueError names the field and both values.  The counters ``subpasses`` and
        ``nonfinite_count`` add; the others come from the next ``result()``.

        Rounding.  Merging changes only the order of the additions: either way each element of
        each sum adds the same n terms, each computed the same way (one per subpass and column
        tap: n <= K (2m + 1) for K subpasses, m = ceil(radius) + 1).  Any order of adding n terms
        t lies within gamma(n - 1) sum|t| of the exact sum, gamma(k) = k u / (1 - k u),
        u = 2^-53 (Higham, Accuracy and Stability of Numerical Algorithms, 2nd ed., sec. 4.2), so
        the merged and the serial sums differ by at most 2 gamma(n - 1) sum|t|.  For the weight
        sum, sum|t| <= wabs = sum |w|; for the numerator, sum|t| <= wabs * Lmax, Lmax the largest
        |sample| that reaches the pixel (range-compressed under 'compress'), both up to factors
        1 + O(m u).  To first order a pixel r = numerator / wsum then differs by at most

            2 gamma(n - 1) (wabs / wsum) (Lmax + |r|) + 2 u |r|

        (wabs / wsum < 1 / GUARD_RATIO where the guard lets the division through), a pixel of the
        box fallback by 2 gamma(K - 1) Lmax + 2 u |r|, and under 'compress' the expansion
        multiplies the difference by its slope, at most max(1, (|r| + 1 / _C) / _B).  A pixel
        whose sums lie that close to a threshold (the guard ratio, TINY_WEIGHT) may take the other
        branch in one of the two.  The sample ranges of 'compress' merge exactly (min and max),
        and merging into a fresh accumulator is exact (0 + x = x).
        """
        check_mergeable(self, other)
        np.add(self._num, other._num, out=self._num)  # in place: _flat_num stays its view
        self._wsum.merge(other._wsum)
        if self._fallback:
            self._wabs.merge(other._wabs)
            np.add(self._box, other._box, out=self._box)
            self._box_frames += other._box_frames
            if other._box_count is not None:
                if self._box_count is None:
                    self._box_count = np.zeros((self.height, self.width))
                np.add(self._box_count, other._box_count, out=self._box_count)
        if self._range:
            np.fmin(self._lo, other._lo, out=self._lo)  # exact: no rounding to bound
            np.fmax(self._hi, other._hi, out=self._hi)
        self.subpasses += other.subpasses
        self.nonfinite_count += other.nonfinite_count

    def raw_sums(self, channels: slice = slice(None)):
        """(numerator, weight sum) over the frame, before any division or policy: a view of the
        numerator's ``channels`` (H, W, c) and a fresh (H, W) float64 weight sum.  Under
        'compress' the numerator sums range-compressed values."""
        return self._interior(self._num)[:, :, channels], self._interior(self._wsum.total())

    def sample_range(self, channels: slice = slice(None)):
        """(lowest, highest) sample that reached each pixel with non-zero weight, (H, W, c) views
        (NaN: none), under the policies that keep them ('range', 'compress'); else None."""
        if not self._range:
            return None
        return self._interior(self._lo)[:, :, channels], self._interior(self._hi)[:, :, channels]

    def weight_sum(self) -> np.ndarray:
        """A copy of the per-pixel weight sum (float64, (H, W)), e.g. to find thin coverage."""
        return self._interior(self._wsum.total()).copy()

    def guard_mask(self) -> np.ndarray:
        """Pixels that took the box fallback in the most recent ``result()``."""
        return self._guard_mask.copy()

    def uncovered_mask(self) -> np.ndarray:
        """Pixels with no usable estimate (set to 0) in the most recent ``result()``."""
        return self._uncovered_mask.copy()

    # -- validation -------------------------------------------------------------------------
    def _check_image(self, image, h: int, w: int) -> np.ndarray:
        image = np.asarray(image)
        if image.dtype not in (np.float32, np.float64):
            raise ValueError(f"image dtype {image.dtype} must be float32 or float64")
        if image.shape != (h, w, self.channels):
            what = "channel count" if image.shape[:2] == (h, w) and image.ndim == 3 else "shape"
            raise ValueError(
                f"image {what} differs: shape {image.shape}, expected {(h, w, self.channels)}"
            )
        return image


    # -- accumulation -----------------------------------------------------------------------
    def _add(self, image: np.ndarray, ox: float, oy: float, x0: int, y0: int) -> None:
        h, w, _ = image.shape
        valid = self._valid(image)
        tx, ty = _taps(self.filter, (ox, oy), self._margin)
        kernel = None if tx is None or ty is None else (tx, ty)
        if self._range and kernel is not None:
            self._add_range(image if valid is None else
                            np.where(valid[..., None], image, np.nan), x0, y0, kernel)
        if valid is not None:
            self.nonfinite_count += int(valid.size - np.count_nonzero(valid))
            image = np.where(valid[..., None], image, 0.0)
        self._filter_rows(
            image, x0, y0, kernel, self._flat_num, self.negative == "compress", self._fallback
        )
        if kernel is not None:
            self._add_weights(tx, ty, x0, y0, w, h, valid)
        if self._fallback:
            if valid is None and (h, w) == (self.height, self.width):
                self._box_frames += 1
            else:
                if self._box_count is None:
                    self._box_count = np.zeros((self.height, self.width))
                block = self._box_count[y0 : y0 + h, x0 : x0 + w]
                np.add(block, 1.0 if valid is None else valid, out=block)

    @staticmethod
    def _valid(image: np.ndarray) -> Optional[np.ndarray]:
        """None if every sample is usable, else the (h, w) mask of usable samples."""
        if image.dtype == np.float32:
            # One cheap pass: any NaN/Inf makes the sum non-finite (so can a huge finite
            # float32 sum, which only sends us to the exact check below).
            with np.errstate(over="ignore", invalid="ignore"):
                if np.isfinite(np.sum(image)):
                    return None
        ok = np.all(np.abs(image) <= FLOAT32_MAX, axis=2)
        return None if ok.all() else ok

    def _buffers_for(self, w: int, c: int):
        key = (w, c)
        if key not in self._buffers:
            if len(self._buffers) >= 4:  # regions of many widths must not pile up buffers
                self._buffers.pop(next(iter(self._buffers)))
            m = self._margin
            lw = (w + 2 * m) * c
            rows = int(max(1, min(64, self._CHUNK_BYTES // (8 * lw))))
            padded = np.zeros(2 * m * c + rows * lw)  # zero pads around every row, never written
            self._buffers[key] = (rows, padded) + self._pass_buffers(rows, lw)
        return self._buffers[key]

    def _pass_buffers(self, rows: int, lw: int):
        """The two passes' outputs for chunks of ``rows`` rows of ``lw`` values."""
        m = self._margin
        # Row-pass output, oldest row first: a chunk's column pass reads its own rows and the
        # last (taps - 1) <= 2m rows of the chunks before; those are moved to the top when the
        # ring is full, i.e. once every _RING_CHUNKS chunks.
        ring = np.empty((self._RING_CHUNKS * rows + 4 * m, lw))
        column = np.empty(max(rows, 2 * m) * lw)  # column-pass output (the last: < 2m rows)
        return ring, column

    def _load_chunk(self, chunk, src, x0, y0, compress, box) -> None:
        """Copy src rows (frame rows from y0, columns from x0) into the padded chunk as float64,
        range-compressed under ``compress``; with ``box``, add them to the box fallback's sums."""
        np.copyto(chunk, src)
        if compress:
            compress_colour(chunk, self.alpha_channel)
        if box:
            dst = self._box[y0 : y0 + len(chunk), x0 : x0 + chunk.shape[1]]
            np.add(dst, chunk, out=dst)

    def _filter_rows(self, src, x0, y0, kernel, flat_target, compress, box) -> None:
        """Add src (h, w, c) filtered by the kernel to flat_target, the padded frame as
        (rows, columns * c).

        Both passes are sums of shifted views (``_sum_of_shifts``: one np.einsum pass per tap
        instead of a multiply into a temporary and an add).  The row pass runs on a flat chunk: a
        tap d is a shift by d*c elements, and the zero pads (>= margin pixels wide) keep
        neighbouring rows apart.  The column pass gathers: every output row is the sum over the
        taps of the row-pass rows that reach it (the last rows of the chunk before are kept in a
        ring), and is added to the target, the only array in main memory, once.
        """
        h, w, c = src.shape
        m = self._margin
        lw = (w + 2 * m) * c
        rows, padded, ring, column = self._buffers_for(w, c)
        interior = padded[m * c : m * c + rows * lw].reshape(rows, w + 2 * m, c)[:, m : m + w]
        flat_ring = ring.reshape(-1)
        col = x0 * c  # chunk column j lands on padded frame column x0 + j
        if kernel is not None:
            (lo_x, hx), (lo_y, hy) = kernel
            nx, ny = len(hx), len(hy)
            # Row-pass output j is the sum over taps i of hx[i] * padded[(m - lo_x - i) * c + j]:
            # shift k of the sum is tap i = nx - 1 - k.
            start = (m - lo_x - nx + 1) * c
            hx, hy = hx[::-1].copy(), hy[::-1].copy()
            ring[: ny - 1] = 0.0  # the rows above the first input row
            top = ny - 1  # the ring row of the next input row
            out_row = y0 + m + lo_y  # the padded-frame row of the first output row
        for a in range(0, h, rows):
            s = min(rows, h - a)
            n = s * lw
            self._load_chunk(interior[:s], src[a : a + s], x0, y0 + a, compress, box)
            if kernel is None:
                continue
            if top + s > len(ring):
                ring[: ny - 1] = ring[top - ny + 1 : top]
                top = ny - 1
            _sum_of_shifts(padded, start, c, hx, n, flat_ring[top * lw : top * lw + n])
            top += s
            _sum_of_shifts(flat_ring, (top - s - ny + 1) * lw, lw, hy, n, column[:n])
            dst = flat_target[out_row + a : out_row + a + s, col : col + lw]
            np.add(dst, column[:n].reshape(s, lw), out=dst)
        if kernel is not None and ny > 1:
            # The last ny - 1 output rows: their taps past the last input row weigh zero rows.
            s = ny - 1
            if top + s > len(ring):
                ring[:s] = ring[top - s : top]
                top = s
            ring[top : top + s] = 0.0
            n = s * lw
            _sum_of_shifts(flat_ring, (top - s) * lw, lw, hy, n, column[:n])
            dst = flat_target[out_row + h : out_row + h + s, col : col + lw]
            np.add(dst, column[:n].reshape(s, lw), out=dst)

    def _add_range(self, src: np.ndarray, x0: int, y0: int, kernel) -> None:
        """Fold src (h, w, c; NaN: rejected) into the running min and max of the samples each
        value receives with non-zero weight.  Min and max over the product of the non-zero taps
        are separable: a row pass, then a column pass, in bands of rows."""
        (lo_x, hx), (lo_y, hy) = kernel
        h, w, c = src.shape
        m = self._margin
        xs, ys = np.flatnonzero(hx), np.flatnonzero(hy)
        span = w + len(hx) - 1  # padded columns m + x0 + lo_x ... that the band reaches
        col = m + x0 + lo_x
        rows = int(max(1, min(h, self._CHUNK_BYTES // (8 * span * c))))
        buffer = np.empty((rows, span, c))
        for a in range(0, h, rows):
            s = min(rows, h - a)
            reach = buffer[:s]
            for target, op in ((self._lo, np.fmin), (self._hi, np.fmax)):
                reach.fill(np.nan)
                for i in xs:
                    op(reach[:, i : i + w], src[a : a + s], out=reach[:, i : i + w])
                for j in ys:
                    r = m + y0 + a + lo_y + j
                    dst = target[r : r + s, col : col + span]
                    op(dst, reach, out=dst)

    def _add_weights(self, tx, ty, x0, y0, w, h, valid) -> None:
        """Weight sums of one subpass: separable, so an outer product of two 1-D sums."""
        m = self._margin
        (lo_x, hx), (lo_y, hy) = tx, ty
        full = (w, h) == (self.width, self.height)
        sums = [(self._wsum, hx, hy)]
        if self._fallback:
            sums.append((self._wabs, np.abs(hx), np.abs(hy)))
        for target, kx, ky in sums:
            if valid is not None:
                # Rejected samples weigh nothing: filter the indicator of the usable ones (not
                # the full sum minus the rejected, which would leave rounding where it is 0).
                usable = valid.astype(np.float64)[..., None]
                self._filter_rows(usable, x0, y0, ((lo_x, kx), (lo_y, ky)), target.dense(),
                                  False, False)
                continue
            wy = _tap_sums(target.shape[0], y0 + m + lo_y, h, ky)
            wx = _tap_sums(target.shape[1], x0 + m + lo_x, w, kx)
            target.add_outer(wy, wx, full)

    # -- result -----------------------------------------------------------------------------
    def _interior(self, a: np.ndarray) -> np.ndarray:
        m = self._margin
        return a[m : m + self.height, m : m + self.width]

    def _weights(self, window):
        """For the pixels of ``window`` (all when None): their rectangle, the padded frame's rows
        and columns of it, the weight sum, and which pixels are covered and safely divided."""
        m = self._margin
        x0, y0, x1, y1 = (0, 0, self.width, self.height) if window is None else window
        rows, cols = slice(m + y0, m + y1), slice(m + x0, m + x1)
        wsum = self._wsum.total((m + y0, m + y1, m + x0, m + x1))
        wabs = self._wabs.total((m + y0, m + y1, m + x0, m + x1)) if self._fallback else wsum
        covered = wabs >= TINY_WEIGHT
        return (x0, y0, x1, y1), rows, cols, wsum, covered, covered & (wsum > GUARD_RATIO * wabs)

    def _finish(self, out, good, fallback, rows, cols, window, finish=finish_values, deringed=0) -> np.ndarray:
        """The divided image's tail: the sample-range clamp, the negative policy and, for the
        whole frame, the masks and counts the result reports."""
        sample_range = None
        if self._range:  # only divided pixels can leave their samples' range
            sample_range = tuple(np.where(good[..., None], b[rows, cols], np.nan)
                                 for b in (self._lo, self._hi))
        out, clamped = finish(out, self.negative, self.alpha_channel, sample_range)
        if window is not None:
            return out
        self._guard_mask = fallback
        self._uncovered_mask = ~good & ~fallback
        self.guard_count = int(np.count_nonzero(fallback))
        self.uncovered_count = int(np.count_nonzero(self._uncovered_mask))
        self.clamp_count = clamped + deringed
        return out

    def _result(self, window: Optional[Tuple[int, int, int, int]] = None) -> np.ndarray:
        (x0, y0, x1, y1), rows, cols, wsum, covered, good = self._weights(window)
        h, w = y1 - y0, x1 - x0
        # Divide everywhere (a masked divide costs more), then set the few pixels that are not
        # good: 0, or the box fallback where it has samples (what their division gave, 0/0,
        # x/0 or an overflow past a tiny weight sum, is thrown away).
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            out = np.divide(self._num[rows, cols], wsum[..., None])
        flat = out.reshape(h * w, self.channels)
        bad = np.flatnonzero(~good)
        flat[bad] = 0.0
        fallback = np.zeros_like(good)
        if self._fallback and bad.size:
            ys, xs = np.divmod(bad, w)
            count = np.full(bad.size, float(self._box_frames))
            if self._box_count is not None:
                count += self._box_count[y0 + ys, x0 + xs]
            keep = covered.reshape(-1)[bad] & (count > 0)
            fallback.reshape(-1)[bad[keep]] = True
            flat[bad[keep]] = self._box[y0 + ys[keep], x0 + xs[keep]] / count[keep, None]
        return self._finish(out, good, fallback, rows, cols, window, deringed=self._dering(out, good, rows, cols))

    def _dering(self, out, good, rows, cols) -> int:
        """The ``range`` policy's replacement of ringing pixels (``dering``); their number."""
        if self.negative != "range" or not self._fallback:
            return 0
        y0, x0 = rows.start - self._margin, cols.start - self._margin

        def own_mean(ys, xs):
            count = np.full(ys.size, float(self._box_frames))
            if self._box_count is not None:
                count += self._box_count[y0 + ys, x0 + xs]
            with np.errstate(invalid="ignore", divide="ignore"):
                return self._box[y0 + ys, x0 + xs] / count[:, None], count > 0

        return dering(out, good, self._lo[rows, cols], self._hi[rows, cols], own_mean, self.alpha_channel)


def _sum_of_shifts(flat: np.ndarray, start: int, step: int, taps: np.ndarray, n: int,
                   out: np.ndarray) -> None:
    """out = the sum over k of taps[k] * flat[start + k step : start + k step + n].

    np.einsum adds the taps in order, each in one pass over the data (y <- y + v x, from
    y = 0): one pass per tap where a multiply into a temporary and an add take two.  One tap is a
    multiply (einsum's zeroing pass and its cost per call would be the larger part).
    """
    if len(taps) == 1:
        np.multiply(flat[start : start + n], taps[0], out=out)
        return
    item = flat.itemsize
    view = np.ndarray((len(taps), n), flat.dtype, flat, start * item, (step * item, item))
    # Fortran order: the taps outermost, each a pass over n (with the default order a
    # one-channel row view, whose two strides tie, would put the taps innermost and sum them in
    # another order).
    np.einsum("kn,k->n", view, taps, out=out, order="F")


def _tap_sums(length: int, start: int, n: int, taps: np.ndarray) -> np.ndarray:
    """1-D weight sum of n consecutive samples: taps[i] lands on [start + i, start + i + n).

    Element-wise adds in tap order (np.convolve may go through BLAS, whose rounding can depend
    on memory alignment), so every position in the middle gets the very same full tap sum.
    """
    out = np.zeros(length)
    for i, v in enumerate(taps):
        out[start + i : start + i + n] += v
    return out


class _WeightSum:
    """Sum over subpasses of weight maps wy (x) wx on the padded frame, at O(H + W) per subpass.

    For a full-frame subpass, wy equals its full tap sum sy more than ``border`` pixels from the
    ends (likewise wx), so the interior block only needs the scalar sum of sy * sx; the border
    strips are kept as direct products, so a pixel that no sample reaches stays exactly 0.  Other
    maps (regions, rejected samples) go to a dense array, allocated when first needed.
    """

    def __init__(self, shape: Tuple[int, int], border: int) -> None:
        self.shape = shape
        h, w = shape
        b = self._border = border
        self._structured = h > 2 * b and w > 2 * b
        self._const = 0.0
        if self._structured:
            self._top, self._bottom = np.zeros((b, w)), np.zeros((b, w))
            self._left, self._right = np.zeros((h - 2 * b, b)), np.zeros((h - 2 * b, b))
        self._dense: Optional[np.ndarray] = None

    def dense(self) -> np.ndarray:
        if self._dense is None:
            self._dense = np.zeros(self.shape)
        return self._dense

    def merge(self, other: "_WeightSum") -> None:
        """Add another sum over the same frame (the same shape and border) into this one."""
        self._const += other._const
        if self._structured:
            for mine, theirs in ((self._top, other._top), (self._bottom, other._bottom),
                                 (self._left, other._left), (self._right, other._right)):
                np.add(mine, theirs, out=mine)
        if other._dense is not None:
            np.add(self.dense(), other._dense, out=self._dense)

    def add_outer(self, wy: np.ndarray, wx: np.ndarray, full: bool) -> None:
        if full and self._structured:
            b = self._border
            self._const += wy[len(wy) // 2] * wx[len(wx) // 2]
            self._top += np.multiply.outer(wy[:b], wx)
            self._bottom += np.multiply.outer(wy[-b:], wx)
            self._left += np.multiply.outer(wy[b:-b], wx[:b])
            self._right += np.multiply.outer(wy[b:-b], wx[-b:])
            return
        dense = self.dense()
        rows, cols = np.flatnonzero(wy), np.flatnonzero(wx)
        if rows.size and cols.size:
            r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            block = dense[r0:r1, c0:c1]
            np.add(block, np.multiply.outer(wy[r0:r1], wx[c0:c1]), out=block)

    def total(self, window: Optional[Tuple[int, int, int, int]] = None) -> np.ndarray:
        """The summed map, or its window (r0, r1, c0, c1) of the padded frame: the same values."""
        if window is None:
            out = np.full(self.shape, self._const)
            if self._structured:
                b = self._border
                out[:b], out[-b:] = self._top, self._bottom
                out[b:-b, :b], out[b:-b, -b:] = self._left, self._right
            if self._dense is not None:
                out += self._dense
            return out
        r0, r1, c0, c1 = window
        out = np.full((r1 - r0, c1 - c0), self._const)
        if self._structured:
            h, w = self.shape
            b = self._border
            for strip, sr, sc in ((self._top, 0, 0), (self._bottom, h - b, 0),
                                  (self._left, b, 0), (self._right, b, w - b)):
                a0, a1 = max(r0, sr), min(r1, sr + strip.shape[0])
                b0, b1 = max(c0, sc), min(c1, sc + strip.shape[1])
                if a0 < a1 and b0 < b1:
                    out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = strip[a0 - sr:a1 - sr, b0 - sc:b1 - sc]
        if self._dense is not None:
            out += self._dense[r0:r1, c0:c1]
        return out
