"""References for ``reconstruct.Accumulator``, for tests, ``scripts/stress.py`` and the benchmark.

A direct double sum over every sample and every output pixel, f evaluated in 2-D for each pair,
with the same stability policy written out independently.  O(K * (H W)^2): small images only.

``PreviousAccumulator``: the streaming accumulator as it was before its passes became sums over
strided views (commit 1bb3efa): element-wise multiply and add per tap, the column pass scattered
into the frame tap by tap, and ``result`` with masked divides and a mask of changed values.
``tests/core/test_reconstruct_previous.py`` bounds the difference of the two (and checks that the
results of the same sums are the same bits), ``scripts/bench_reconstruct.py --previous`` times
both side by side.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .reconstruct import (
    FLOAT32_LIMIT,
    FLOAT32_MAX,
    GUARD_RATIO,
    RANGE_SLACK,
    TINY_WEIGHT,
    Accumulator,
    counted_finish_values,
    rangecompress,
    rangeexpand,
)

_YMAX = float(rangecompress(FLOAT32_LIMIT))


def reconstruct_reference(height, width, channels, filt, subpasses, negative="keep",
                          alpha_channel=None):
    """Reconstruct from ``subpasses``, an iterable of (image, (ox, oy), region or None).

    Returns a dict: ``image`` (float64), ``raw`` (the image before the negative policy and
    saturation), ``range`` (lo, hi: the smallest and largest sample that reached each value with
    non-zero weight, +inf and -inf where none did), ``weight_sum``, ``guard_mask``,
    ``uncovered_mask``, ``nonfinite_count``, ``guard_count``, ``uncovered_count``,
    ``clamp_count``.
    """
    H, W, C = height, width, channels
    colour = np.array([c != alpha_channel for c in range(C)])
    wsum, wabs = np.zeros((H, W)), np.zeros((H, W))
    num = np.zeros((H, W, C))
    box, count = np.zeros((H, W, C)), np.zeros((H, W))
    lo, hi = np.full((H, W, C), np.inf), np.full((H, W, C), -np.inf)
    nonfinite = 0
    with np.errstate(under="ignore"):
        for image, (ox, oy), region in subpasses:
            x0, y0, x1, y1 = region if region is not None else (0, 0, W, H)
            values = np.array(image, dtype=np.float64)
            ok = np.all(np.abs(values) <= FLOAT32_MAX, axis=2)
            nonfinite += int(np.count_nonzero(~ok))
            values[~ok] = 0.0
            linear = values.copy()
            if negative == "compress":
                values[..., colour] = rangecompress(values[..., colour])
            # dx[p, q] = (p + 0.5) - (x0 + q + ox), the integer part first so that it is exact
            # (q + ox would round for offsets just below 1).
            dx = (np.arange(W)[:, None] - (x0 + np.arange(x1 - x0))[None, :] + 0.5) - ox
            dy = (np.arange(H)[:, None] - (y0 + np.arange(y1 - y0))[None, :] + 0.5) - oy
            # f for every (output row, output column, input row, input column)
            f = filt.evaluate(dx[None, :, None, :], dy[:, None, :, None]) * ok[None, None]
            # Reached: both 1-D factors non-zero (their product may underflow) and usable.
            reached = ((filt.evaluate(dx) != 0)[None, :, None, :]
                       & (filt.evaluate(dy) != 0)[:, None, :, None] & ok[None, None])[..., None]
            lo = np.minimum(lo, np.where(reached, linear[None, None], np.inf).min(axis=(2, 3)))
            hi = np.maximum(hi, np.where(reached, linear[None, None], -np.inf).max(axis=(2, 3)))
            wsum += f.sum(axis=(2, 3))
            wabs += np.abs(f).sum(axis=(2, 3))
            num += np.einsum("yxqr,qrc->yxc", f, values)
            box[y0:y1, x0:x1] += values
            count[y0:y1, x0:x1] += ok

        covered = wabs >= TINY_WEIGHT
        good = covered & (wsum > GUARD_RATIO * wabs)
        out = np.zeros((H, W, C))
        out[good] = num[good] / wsum[good][:, None]
        fallback = covered & ~good & (count > 0)
        if not filt.negative_lobes:
            fallback[:] = False
        out[fallback] = box[fallback] / count[fallback][:, None]
        uncovered = ~good & ~fallback
        raw = out.copy()
        deringed = 0
        if negative == "range" and filt.negative_lobes:
            # Brute force: every divided pixel outside its samples' range takes its own samples' mean.
            for yy, xx in zip(*np.nonzero(good)):
                v, a, b = out[yy, xx, colour], lo[yy, xx, colour], hi[yy, xx, colour]
                slack = RANGE_SLACK * np.maximum(np.abs(a), np.abs(b))
                if np.any((v > b + slack) | (v < a - slack)) and count[yy, xx] > 0:
                    out[yy, xx] = box[yy, xx] / count[yy, xx]
                    deringed += 1

        changed = np.zeros(out.shape, dtype=bool)
        if negative in ("compress", "range"):
            if negative == "compress":
                y = out[..., colour]
                changed[..., colour] |= np.abs(y) > _YMAX
                x = rangeexpand(np.clip(y, -_YMAX, _YMAX))
            else:
                x = out[..., colour].copy()
            # Divided pixels are clamped to the range of their samples; beyond the slack, counted.
            lo_c, hi_c, xg = lo[..., colour][good], hi[..., colour][good], x[good]
            slack = RANGE_SLACK * np.maximum(np.abs(lo_c), np.abs(hi_c))
            flags = changed[..., colour]
            flags[good] |= (xg > hi_c + slack) | (xg < lo_c - slack)
            changed[..., colour] = flags
            x[good] = np.clip(xg, lo_c, hi_c)
            out[..., colour] = x
        if negative in ("clamp", "compress", "range"):
            changed |= out < 0
            out = np.maximum(out, 0.0)
        changed |= np.abs(out) >= FLOAT32_LIMIT
        out = np.clip(out, -FLOAT32_MAX, FLOAT32_MAX)
    return {
        "image": out,
        "raw": raw,
        "range": (lo, hi),
        "weight_sum": wsum,
        "guard_mask": fallback,
        "uncovered_mask": uncovered,
        "nonfinite_count": nonfinite,
        "guard_count": int(fallback.sum()),
        "uncovered_count": int(uncovered.sum()),
        "clamp_count": int(changed.sum()) + deringed,
    }


def compare(acc, ref, subpasses, rel=1e-9, got=None):
    """How an ``Accumulator`` result differs from ``reconstruct_reference`` on the same input.

    ``deviation``: max |fast - reference| relative to the larger of the value and the largest
    usable sample (range expansion can make outputs far larger than the samples).  ``agree``:
    masks and counters equal, where a clamp count may differ only by values that sit within
    ``rel`` of a clamp threshold (0, the float32 limit, or under 'compress' the compression limit
    and the sample range plus its slack), whose side is decided by rounding.
    ``got``: the float64 result if already taken.
    """
    scale = max(
        float(np.max(np.where(np.abs(image) <= FLOAT32_MAX, np.abs(image), 0.0)))
        for image, _, _ in subpasses
    )
    got = acc.result(np.float64) if got is None else got
    expected = ref["image"]
    with np.errstate(under="ignore"):
        deviation = float(np.max(np.abs(got - expected) / np.maximum(np.abs(expected),
                                                                      max(scale, 1e-300))))
        raw = np.abs(ref["raw"])
        near = (raw <= rel * max(scale, 1e-300)) | (np.abs(raw / FLOAT32_LIMIT - 1) <= rel)
        near |= np.abs(raw / _YMAX - 1) <= rel
        if acc.negative == "compress":
            x = rangeexpand(np.clip(ref["raw"], -_YMAX, _YMAX))
            lo, hi = ref["range"]
            with np.errstate(invalid="ignore"):  # inf - inf where no sample reached
                mag = np.maximum(np.abs(lo), np.abs(hi))
                at_edge = np.zeros_like(near)
                for edge in (hi + RANGE_SLACK * mag, lo - RANGE_SLACK * mag):
                    at_edge |= np.abs(x - edge) <= rel * mag
            if acc.alpha_channel is not None:
                at_edge[..., acc.alpha_channel] = False  # alpha has no range clamp
            near |= at_edge
    agree = (
        np.array_equal(acc.guard_mask(), ref["guard_mask"])
        and np.array_equal(acc.uncovered_mask(), ref["uncovered_mask"])
        and all(getattr(acc, k) == ref[k]
                for k in ("nonfinite_count", "guard_count", "uncovered_count"))
        and abs(acc.clamp_count - ref["clamp_count"]) <= int(np.count_nonzero(near))
    )
    return {"deviation": deviation, "agree": agree, "scale": scale}


class PreviousAccumulator(Accumulator):
    """``Accumulator`` with the element-wise passes and the masked-divide result of commit 1bb3efa
    (see the module docstring); everything else (weights, ranges, merge) is the current code."""

    _CHUNK_BYTES = 1 << 20

    def _pass_buffers(self, rows: int, lw: int):
        return np.empty(rows * lw), np.empty(rows * lw)  # the row pass's sum and a temporary

    def _filter_rows(self, src, x0, y0, kernel, flat_target, compress, box) -> None:
        """Add src (h, w, c) filtered by the kernel to flat_target, the padded frame as
        (rows, columns * c)."""
        h, w, c = src.shape
        m = self._margin
        lw = (w + 2 * m) * c
        rows, padded, t, tmp = self._buffers_for(w, c)
        interior = padded[m * c : m * c + rows * lw].reshape(rows, w + 2 * m, c)[:, m : m + w]
        col = x0 * c  # chunk column j lands on padded frame column x0 + j
        for a in range(0, h, rows):
            s = min(rows, h - a)
            self._load_chunk(interior[:s], src[a : a + s], x0, y0 + a, compress, box)
            if kernel is None:
                continue
            (lo_x, hx), (lo_y, hy) = kernel
            n = s * lw
            # Row pass on the flat chunk: a tap d is a shift by d*c elements; the zero pads
            # (>= margin pixels wide) keep neighbouring rows from leaking into each other.
            first = True
            for i, v in enumerate(hx):
                if v == 0.0:
                    continue
                start = (m - lo_x - i) * c
                if first:
                    np.multiply(padded[start : start + n], v, out=t[:n])
                    first = False
                else:
                    np.multiply(padded[start : start + n], v, out=tmp[:n])
                    np.add(t[:n], tmp[:n], out=t[:n])
            # Column pass, scattered: input row a + r adds v * row to output row a + r + d.
            rowed, scaled = t[:n].reshape(s, lw), tmp[:n].reshape(s, lw)
            for i, v in enumerate(hy):
                if v == 0.0:
                    continue
                r = y0 + m + a + lo_y + i
                dst = flat_target[r : r + s, col : col + lw]
                np.multiply(rowed, v, out=scaled)
                np.add(dst, scaled, out=dst)

    def _result(self, window: Optional[Tuple[int, int, int, int]] = None) -> np.ndarray:
        (x0, y0, x1, y1), rows, cols, wsum, covered, good = self._weights(window)
        h, w = y1 - y0, x1 - x0
        out = np.zeros((h, w, self.channels))
        np.divide(self._num[rows, cols], wsum[..., None], out=out, where=good[..., None])
        fallback = np.zeros_like(good)
        if self._fallback:
            count = np.full((h, w), float(self._box_frames))
            if self._box_count is not None:
                count += self._box_count[y0:y1, x0:x1]
            fallback = covered & ~good & (count > 0)
            np.divide(self._box[y0:y1, x0:x1], count[..., None], out=out, where=fallback[..., None])
        return self._finish(out, good, fallback, rows, cols, window, finish=counted_finish_values,
                            deringed=self._dering(out, good, rows, cols))
