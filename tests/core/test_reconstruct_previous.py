"""The einsum passes of ``Accumulator`` against the element-wise passes they replaced
(``reconstruct_reference.PreviousAccumulator``): within the bound stated in the ``Accumulator``
docstring, the same counters, masks and box sums; and chunking changes no bit."""
import sys
from pathlib import Path

import numpy as np
import pytest

from addon.core.filters import FILTERS, make
from addon.core.reconstruct import _B, _C, NEGATIVE_POLICIES, Accumulator, rangecompress
from addon.core.reconstruct_reference import PreviousAccumulator, compare, reconstruct_reference

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from accumulator_cases import random_subpasses  # noqa: E402

# Larger than the filters' borders, so that full frames take the structured weight sums.
H, W, C = 21, 26, 4
SETUPS = [(f, neg, alpha) for f in ("lanczos", "mitchell", "gaussian")
          for neg in NEGATIVE_POLICIES for alpha in (None, 3)]


def subpasses(seed, K=9):
    """Full frames and regions of HDR-ish values (0 to 1e4), with rejected samples."""
    return random_subpasses(seed, (H, W, C), K, nan_row=-2)


def chunked(rows):
    """An Accumulator whose chunks hold ``rows`` rows of an H x W x C subpass."""
    m_max = 4  # margin of the widest filter used here
    return type("Chunked", (Accumulator,), {"_CHUNK_BYTES": 8 * (W + 2 * m_max) * C * rows})


def accumulate(cls, name, negative, alpha, subs):
    acc = cls(H, W, C, make(name), negative, alpha)
    for image, offset, region in subs:
        acc.add(image, offset, region)
    return acc


def bound(acc, subs):
    """The docstring's per-value bound on |einsum passes - element-wise passes|:
    2 gamma(n) (wabs / wsum) (Lmax + |r|) + 2 u |r|, n = (K + 2)(2m + 1), |r| <= (wabs / wsum)
    Lmax, Lmax per channel over the usable samples (range-compressed colour under 'compress')."""
    u = 2.0**-53
    n = (len(subs) + 2) * (2 * acc._margin + 1)
    gamma = n * u / (1 - n * u)
    lmax = np.zeros(C)
    for image, _, _ in subs:
        v = np.asarray(image, np.float64)
        ok = np.all(np.abs(v) <= np.finfo(np.float32).max, axis=2)
        lmax = np.maximum(lmax, np.abs(v[ok]).max(axis=0))
    if acc.negative == "compress":
        colour = np.arange(C) != acc.alpha_channel
        lmax[colour] = rangecompress(lmax[colour])
    wsum = acc.weight_sum()
    wabs = acc._interior(acc._wabs.total()) if acc._fallback else wsum
    divided = ~acc.guard_mask() & ~acc.uncovered_mask()
    ratio = np.ones_like(wsum)
    np.divide(wabs, wsum, out=ratio, where=divided)
    r = ratio[..., None] * lmax
    return 2 * gamma * ratio[..., None] * (lmax + r) + 2 * u * r


@pytest.mark.parametrize("name, negative, alpha", SETUPS)
def test_einsum_passes_stay_within_the_bound_of_the_element_wise_passes(name, negative, alpha):
    subs = subpasses(SETUPS.index((name, negative, alpha)))
    new = accumulate(chunked(2), name, negative, alpha, subs)
    old = accumulate(PreviousAccumulator, name, negative, alpha, subs)
    a, b = new.result(np.float64), old.result(np.float64)
    for attr in ("nonfinite_count", "guard_count", "uncovered_count"):
        assert getattr(new, attr) == getattr(old, attr), attr
    assert np.array_equal(new.guard_mask(), old.guard_mask())
    assert np.array_equal(new.uncovered_mask(), old.uncovered_mask())
    limit = bound(old, subs)
    if negative == "compress":
        colour = np.arange(C) != alpha
        slope = np.maximum(1.0, (np.maximum(np.abs(a), np.abs(b)) + 1 / _C) / _B)
        limit = np.where(colour, limit * slope, limit)
    diff = np.abs(a - b)
    # 1.01: the factors 1 + O(m u) that the first-order bound leaves out.
    assert np.all(diff <= 1.01 * limit), float(np.max(diff / limit))
    if new._fallback:  # the box fallback's sums take the same additions in the same order
        assert np.array_equal(new._box, old._box)
        assert np.array_equal(new._box_count, old._box_count)
        assert new._box_frames == old._box_frames
    if new._range:  # min and max: exact either way
        assert np.array_equal(new._lo, old._lo, equal_nan=True)
        assert np.array_equal(new._hi, old._hi, equal_nan=True)


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_chunking_changes_no_bit(name):
    # Every output value is one einsum sum per pass, in tap order, whatever the chunk it lies
    # in: 1-row chunks (the ring of row-pass rows wraps every other chunk), 3 rows, one chunk.
    subs = subpasses(40 + sorted(FILTERS).index(name))
    results = [accumulate(chunked(rows), name, "compress", 3, subs) for rows in (1, 3, 64)]
    for acc in results[1:]:
        assert np.array_equal(acc._num, results[0]._num)
        assert np.array_equal(acc.result(np.float64), results[0].result(np.float64))


@pytest.mark.parametrize("rows", [1, 2, None])
@pytest.mark.parametrize("negative", NEGATIVE_POLICIES)
def test_chunked_passes_with_rejected_samples_match_the_reference(rows, negative):
    # Rejected samples near the bottom rows and in a region, filtered in chunks of 1 and 2 rows
    # (the ring wraps) or in one chunk: the brute-force double sum.
    rng = np.random.default_rng(rows or 0)
    image = rng.random((H, W, C)).astype(np.float32)
    image[H - 3, 7, 1] = np.nan
    image[H - 1, 0, 0] = -np.inf
    subs = [(image, (0.3, 0.8), None), (image[2:9, 3:20].copy(), (0.6, 0.1), (3, 2, 20, 9))]
    subs[1][0][5, 5, 2] = np.inf
    acc = Accumulator if rows is None else chunked(rows)  # None: the whole frame in one chunk
    acc = accumulate(acc, "lanczos", negative, 3, subs)
    assert acc.nonfinite_count == 3
    ref = reconstruct_reference(H, W, C, acc.filter, subs, negative, 3)
    diff = compare(acc, ref, subs)
    assert diff["deviation"] <= 1e-9 and diff["agree"], diff
    np.testing.assert_allclose(acc.weight_sum(), ref["weight_sum"], rtol=1e-12, atol=1e-300)


def awkward(seed, K=10):
    """Sparse regions only (pixels left uncovered), signed values (clamped), values up to 3e38
    (overshoots past the float32 range), and a pixel whose own sample is outweighed by 40 in
    its neighbour's negative lobe, 1.4 px away (guarded, under Lanczos and Mitchell)."""
    rng = np.random.default_rng(seed)
    subs = [(np.full((1, 1, C), 2.0, np.float32), (0.5, 0.5), (10, 10, 11, 11))]
    subs += [(np.full((1, 1, C), 100.0, np.float32), (0.9, 0.5), (11, 10, 12, 11))] * 40
    for k in range(K):
        x0, y0 = int(rng.integers(0, W - 2)), int(rng.integers(0, H - 2))
        size = 1 + int(rng.integers(0, 3 if k % 2 else 8))
        region = (x0, y0, min(W, x0 + size), min(H, y0 + int(rng.integers(1, 4))))
        h, w = region[3] - region[1], region[2] - region[0]
        scale = 2e38 if k == 3 else 10.0 ** int(rng.integers(0, 4))
        image = ((rng.random((h, w, C)) * 2 - 0.5) * scale).astype(np.float32)
        subs.append((image, (float(rng.random()), float(rng.random())), region))
    return subs


def as_previous(acc):
    """A PreviousAccumulator holding a copy of acc's sums."""
    previous = PreviousAccumulator.__new__(PreviousAccumulator)
    previous.__setstate__({k: (v.copy() if isinstance(v, np.ndarray) else v)
                           for k, v in acc.__getstate__().items()})
    return previous


@pytest.mark.parametrize("name, negative, alpha", SETUPS)
def test_result_of_the_same_sums_is_the_same_bits(name, negative, alpha):
    # result() divides everywhere and fixes the pixels that are not good by index, and counts
    # changes only when the extremes say there are some; the previous result() divided under a
    # mask and built a mask of changes.  Same sums in: the same bits out, and the same counts.
    seed = SETUPS.index((name, negative, alpha))
    for subs in (awkward(seed), subpasses(seed)):
        acc = accumulate(Accumulator, name, negative, alpha, subs)
        previous = as_previous(acc)
        for window in ((3, 2, 17, 11), None):  # the whole frame last: it sets the counters
            for dtype in (np.float64, np.float32):
                got = acc.result(dtype, region=window)
                assert got.tobytes() == previous.result(dtype, region=window).tobytes()
        for attr in ("guard_count", "uncovered_count", "clamp_count"):
            assert getattr(acc, attr) == getattr(previous, attr), attr
        assert np.array_equal(acc.guard_mask(), previous.guard_mask())
        assert np.array_equal(acc.uncovered_mask(), previous.uncovered_mask())


def test_the_awkward_cases_reach_every_branch_of_result():
    seen = {"guard": 0, "uncovered": 0, "clamp": 0}
    for name, negative, alpha in SETUPS:
        acc = accumulate(Accumulator, name, negative, alpha,
                         awkward(SETUPS.index((name, negative, alpha))))
        acc.result()
        seen["guard"] += acc.guard_count
        seen["uncovered"] += acc.uncovered_count
        seen["clamp"] += acc.clamp_count
    assert all(seen.values()), seen
