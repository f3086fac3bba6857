"""The error estimate: how far each tile's current value may still be from the converged one.

Each pixel keeps two running means: of its even- and of its odd-numbered subpass values, two
independent estimates from well-spread halves of the progressive pattern (``tiles.PixelStats``).
Their difference, filtered the way the reconstruction filter spreads a pixel's error into its
neighbours, squared, times 1/4 (the variance of the mean of both halves, for iid halves),
averaged over a tile, is the tile's estimated squared error.  This measures directly whether the
result still depends on which samples were taken - spatial (edges, texture, aliasing) and
path-tracing noise together.  The two are deliberately not separated: every subpass adds N
Cycles samples as well as a position, so a tile that is flat but noisy still gains from more
subpasses, and stopping it for being "only noise" would lose exactly the RMSE the user asked for.
A per-pixel spread of the values (an iid model) was tried first and rejected: for a stratified
pattern it stays put while the real error keeps falling, so tiles never stopped at useful
targets.  A target of 0 replaces the estimate with an exact test (``tiles.VariationMask``): a
tile stops only while no pixel within the filter's reach has ever taken two different values,
and the image then equals the uniform one.

The noise threshold (the default mode, ``noise_errors``) reads the same halves the way Cycles
reads its half buffer: per pixel, |full - half| summed over RGB over sqrt(intensity) (intensity
above 1: over the intensity), tested against 5x the threshold.  Full - half is half the halves'
difference, filtered as above.  A tile's value is the mean of its pixels' errors (a typical pixel
at the threshold, as Cycles stops a pixel once one check passes), or, where more, its worst 3x3
neighbourhood over NOISE_DETAIL_FACTOR: an isolated bright feature that the mean of a tile's
pixels dilutes (a sub-pixel emitter in a flat wall) keeps its tile sampling, while the worst of a
tile's pixel-to-pixel noise, smoothed 3x3, stays within that factor of its mean.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .rects import coarse_rects, mask_to_rects
from .settings import CYCLES_THRESHOLD_SCALE, NOISE_DETAIL_FACTOR, AdaptiveSettings
from .tiles import RGB, PixelStats, TileGrid, VariationMask, dilate


def smooth(a: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Separable convolution of an (h, w, ...) array with a centred odd 1-D kernel; at the edges
    the taps that fall outside are left out and the rest renormalised, as the reconstruction does
    at the frame edge.  Computed in the input's float type (float32 for the estimates: half the
    memory traffic, and the estimate needs no more).

    Shifted adds, not FFTs or running sums: a window of exact zeros stays exactly 0.
    """
    r = len(kernel) // 2
    src = np.asarray(a)
    if src.dtype not in (np.float32, np.float64):
        src = src.astype(np.float64)
    src = np.ascontiguousarray(src)  # every tap reads it: strided reads would cost each time
    for axis in (0, 1):
        n = src.shape[axis]
        out = src * src.dtype.type(kernel[r])
        tmp = np.empty_like(src)
        norm = np.full(n, kernel[r])
        for d in range(1, min(r, n - 1) + 1):
            lo = [slice(None)] * src.ndim
            hi = [slice(None)] * src.ndim
            lo[axis], hi[axis] = slice(d, None), slice(None, n - d)
            lo, hi = tuple(lo), tuple(hi)
            for dst, part, w in ((lo, hi, kernel[r - d]), (hi, lo, kernel[r + d])):
                t = tmp[dst]
                np.multiply(src[part], src.dtype.type(w), out=t)
                np.add(out[dst], t, out=out[dst])
            norm[d:] += kernel[r - d]
            norm[:n - d] += kernel[r + d]
        if not np.allclose(norm, 1.0, rtol=0, atol=0):
            shape = [1] * src.ndim
            shape[axis] = n
            inv = (1.0 / np.where(norm != 0, norm, 1.0)).astype(src.dtype).reshape(shape)
            np.multiply(out, inv, out=out)
        src = out
    return src


def pixel_kernel(filter_, reach: int) -> np.ndarray:
    """How much of a pixel's error reaches a neighbour d pixels away through the reconstruction
    filter: |f(d + 0.5 - o)| averaged over the sample offset o in [0, 1), for d = -reach..reach,
    summing to 1.  Averaged over offsets, not taken at o = 0.5, because a filter can be 0 at a
    whole-pixel distance it still reads (Mitchell at 2), and a flat tile beside an edge must see
    the edge's error there."""
    d = np.arange(-reach, reach + 1, dtype=np.float64)
    o = (np.arange(64) + 0.5) / 64
    k = np.abs(np.asarray(filter_.evaluate((d[:, None] + 0.5 - o[None, :]).ravel()), dtype=np.float64))
    k = k.reshape(len(d), len(o)).mean(axis=1)
    total = k.sum()
    return k / total if total > 0 else np.eye(1, len(d), reach).ravel()


def filter_reach(radius: float) -> int:
    """How many pixels away a filter of ``radius`` reads samples: |q - p| < radius + 0.5."""
    return max(0, math.ceil(radius + 0.5) - 1)



# Relative errors are taken against at least this value, so that black pixels do not take a
# relative budget whole (linear colour units; Cycles' noise threshold uses sqrt(I) below 1).
RELATIVE_FLOOR = 0.01


def metric_slope(mean: np.ndarray, metric: str) -> np.ndarray:
    """Per value, how much an error there counts in ``metric`` (``BUDGET_METRICS``)."""
    m = np.maximum(mean, 0.0)
    if metric == "compressed":
        return (1.0 / (1.0 + m) ** 2).astype(np.float32)
    if metric == "relative":
        return (1.0 / np.maximum(m, RELATIVE_FLOOR)).astype(np.float32)
    return np.ones_like(m, dtype=np.float32)


class ErrorEstimate:
    """Each tile's estimated RMS error, from the per-pixel record ``stats`` of its subpasses.

    ``stats`` is a ``PixelStats`` (the halves' means), or for a target of 0 the exact test's
    ``VariationMask`` (``exact``).  ``support`` is how far a pixel's estimate looks at its
    neighbours (the filter's reach, see ``filter_reach``), ``kernel`` how the filter spreads a
    pixel's error over them (``pixel_kernel``; a tent over the support when None).  The tiles,
    their counts and the round are the sampler's: they are passed in, never kept.
    """

    def __init__(self, grid: TileGrid, settings: AdaptiveSettings, support: int,
                 kernel: Optional[np.ndarray] = None):
        self.grid, self.settings, self.support = grid, settings, support
        if kernel is None:  # a tent over the support, when the caller does not give its filter's
            kernel = np.concatenate([np.arange(1, self.support + 2), np.arange(self.support, 0, -1)]).astype(float)
        kernel = np.asarray(kernel, dtype=np.float64)
        if kernel.ndim != 1 or len(kernel) != 2 * self.support + 1:
            raise ValueError(f"kernel of length {kernel.shape} must have 2 * support + 1 = "
                             f"{2 * self.support + 1} taps")
        self.kernel = kernel / kernel.sum()
        # The estimate (targets above 0) skips taps under 5 % of the centre: they move it by
        # about 1 % and cost two full-frame passes each (a target of 0 uses the exact test).
        keep = np.abs(self.kernel) >= 0.05 * abs(self.kernel[self.support])
        lo = int(np.argmax(keep))
        self.estimate_kernel = self.kernel[lo:len(self.kernel) - lo] / self.kernel[lo:len(self.kernel) - lo].sum()
        rx0, ry0, rx1, ry1 = grid.region
        # A target of 0 asks only "has anything within the filter's reach varied?": exactly, and
        # for a fraction of the estimate's cost (see ``VariationMask``); other targets and
        # budgets need the estimate.
        self.exact = settings.mode == "target" and settings.target_error == 0.0
        stats_class = VariationMask if self.exact else PixelStats
        self.stats = stats_class(ry1 - ry0, rx1 - rx0, RGB, stored=4)
        # Exact test only: tiles within reach of a pixel that has varied (sticky, never stop).
        self.varied_tiles = np.zeros(grid.shape, dtype=bool)
        self._tracked = None  # (round, tiles whose pixels the exact test still updates)
        self._estimated = np.zeros(grid.shape, dtype=bool)  # estimated at least once

    def tracked_tiles(self, active: np.ndarray, round_: int) -> np.ndarray:
        """Tiles whose pixels this round's values update: the active ones - and for the exact
        test, the tiles within the support of an active tile that has not varied yet, retired
        ones included (their border pixels are in its reach), but not the active tiles that
        have varied and nothing still undecided reads."""
        if not self.exact:
            return active
        if self._tracked is None or self._tracked[0] != round_:
            open_tiles = active & ~self.varied_tiles
            self._tracked = (round_, dilate(open_tiles, -(-self.support // self.grid.size)))
        return self._tracked[1]

    def candidates(self, active: np.ndarray, last_errors: np.ndarray, round_: int) -> np.ndarray:
        """Active tiles whose estimate can change a decision this round.

        With an error target, a tile last estimated above 4x the target cannot get below it by
        the next round (an estimate falls about as 1/sqrt(n), at best as 1/n), so it is only
        re-estimated every 4th round; a budget compares all tiles, so it estimates them all.
        """
        s = self.settings
        if s.mode == "budget" or round_ % 4 == 0:
            return active.copy()
        return active & (~self._estimated | ~(last_errors > 4.0 * s.stop_value))

    def tile_errors(self, active: np.ndarray, counts: np.ndarray, last_errors: np.ndarray,
                    round_: int) -> np.ndarray:
        """Estimated RMS error of each active tile's current estimate; retired tiles keep the
        estimate they retired with (``last_errors``; inf where it cannot be told yet)."""
        errors = last_errors.copy()
        want = self.candidates(active, last_errors, round_)
        if self.exact:
            errors[self.varied_tiles] = np.inf
            want &= ~self.varied_tiles  # varied for good: nothing to test
        if not want.any() or counts[active].min() < 2:
            return errors  # one value per pixel tells nothing about the error yet
        if self.exact:
            box = self.grid.tile_window(want)
            self._exact_errors(errors, want, box)
        else:
            # Rectangles of candidate tiles, not their bounding box: late in a frame the tiles
            # still sampling are a band and a block far apart (flat_and_detail at 1280x960: the
            # box was most of the frame, the estimate 0.85 s of a 3.9 s render).  Coarsened like
            # the planner's cover, so there are few; each is grown by the support on its own.
            for tx0, ty0, tx1, ty1 in coarse_rects(want, mask_to_rects):
                self._estimate_errors(errors, want, (ty0, tx0, ty1, tx1))
        self._estimated |= want
        return errors

    def _windows(self, box):
        """Pixel bounds of a block of tiles, and the same grown by the support (clipped), so
        that every pixel of the block sees all the neighbours its estimate reads."""
        g, sup = self.grid, self.support
        rx0, ry0, rx1, ry1 = g.region
        x0, y0, x1, y1 = g.pixel_window(*box)
        wx0, wy0 = max(0, x0 - sup), max(0, y0 - sup)
        wx1, wy1 = min(rx1 - rx0, x1 + sup), min(ry1 - ry0, y1 + sup)
        return (x0, y0, x1, y1), (wx0, wy0, wx1, wy1)

    def _exact_errors(self, errors: np.ndarray, want: np.ndarray, box) -> None:
        """Target 0: 0 where nothing within the filter's reach has varied, else inf."""
        (x0, y0, x1, y1), (wx0, wy0, wx1, wy1) = self._windows(box)
        ty0, tx0, ty1, tx1 = box
        sel = want[ty0:ty1, tx0:tx1]
        varied = dilate(self.stats.varied[wy0:wy1, wx0:wx1], self.support)[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0]
        hit = self.grid.reduce_any(varied) & sel
        block = errors[ty0:ty1, tx0:tx1]
        block[sel] = np.where(hit, np.inf, 0.0)[sel]
        self.varied_tiles[ty0:ty1, tx0:tx1] |= hit

    def _estimate_errors(self, errors: np.ndarray, want: np.ndarray, box) -> None:
        """The halves' estimate of the ``want`` tiles inside ``box`` (ty0, tx0, ty1, tx1)."""
        g = self.grid
        (x0, y0, x1, y1), (wx0, wy0, wx1, wy1) = self._windows(box)
        ty0, tx0, ty1, tx1 = box
        sel = want[ty0:ty1, tx0:tx1]
        diff = self.stats.difference((wx0, wy0, wx1, wy1))
        # Filter the halves' difference the way the reconstruction filters the samples, then
        # square: pixel-to-pixel errors (noise, fine aliasing) average out as they do in the
        # image, errors shared by neighbours do not, and a flat pixel next to an edge inherits
        # the part of the edge's error its filter reads.  Var(mean of n) = Var(A - B) na nb / n^2,
        # 1/4 for even n and just below for odd n; 1/4 is used (slightly cautious).
        d = smooth(diff, self.estimate_kernel)
        if self.settings.mode == "budget" and self.settings.metric != "linear":
            # The error a budget minimises: each value's difference times the metric's slope at
            # the pixel's filtered value (x / (1 + x): 1 / (1 + x)^2; relative: 1 / x).
            d *= metric_slope(smooth(self.stats.mean((wx0, wy0, wx1, wy1)), self.estimate_kernel),
                              self.settings.metric)
        if self.settings.mode == "noise":
            block = errors[ty0:ty1, tx0:tx1]
            block[sel] = self.noise_errors(d, (x0 - wx0, y0 - wy0, x1 - wx0, y1 - wy0),
                                           (wx0, wy0, wx1, wy1), g.pixels[ty0:ty1, tx0:tx1])[sel]
            return
        d *= d
        c = d.shape[-1]
        per_pixel = d[..., 0] if c == 1 else np.add(d[..., 0], d[..., 1])
        for i in range(2, c):
            per_pixel += d[..., i]
        per_pixel = per_pixel[y0 - wy0:y1 - wy0, x0 - wx0:x1 - wx0].astype(np.float64) * (0.25 / c)
        with np.errstate(invalid="ignore"):
            mse = g.reduce_sum(per_pixel) / g.pixels[ty0:ty1, tx0:tx1]
        block = errors[ty0:ty1, tx0:tx1]
        block[sel] = np.sqrt(mse)[sel]


    def noise_errors(self, d: np.ndarray, inner, window, pixels: np.ndarray) -> np.ndarray:
        """Cycles' noise measure of the tiles of ``inner`` (pixels of ``window``), in units of its
        threshold: ``d`` is the filtered halves' difference over ``window``, ``pixels`` the tiles'
        pixel counts.  See the module
        docstring; per pixel, with F the filtered mean and I = F.r + F.g + F.b:

            e = (|d.r| + |d.g| + |d.b|) / 2 / (1e-4 + (I if I > 1 else sqrt(I))) / 5
        """
        x0, y0, x1, y1 = inner
        full = smooth(self.stats.mean(window), self.estimate_kernel)
        intensity = np.maximum(full.sum(axis=-1), 0.0)
        norm = np.where(intensity > 1.0, intensity, np.sqrt(intensity)) + np.float32(1e-4)
        e = np.abs(d).sum(axis=-1) * np.float32(0.5 / CYCLES_THRESHOLD_SCALE) / norm
        # Worst neighbourhood: a 3x3 mean, so one pixel's noise alone does not decide.
        worst = smooth(e, np.full(3, 1.0 / 3.0))[y0:y1, x0:x1].astype(np.float64)
        e = e[y0:y1, x0:x1].astype(np.float64)
        g = self.grid
        with np.errstate(invalid="ignore"):
            mean = g.reduce_sum(e) / pixels
        return np.maximum(mean, g.reduce_max(worst) / NOISE_DETAIL_FACTOR)
