"""Partial accumulator state: pickle round trips are exact; merge() of partial accumulations."""
import pickle

import numpy as np
import pytest

from addon.core.filters import make
from addon.core.reconstruct import NEGATIVE_POLICIES, Accumulator
from addon.core.reconstruct_per_pixel import PerPixelAccumulator

# Larger than the borders, so that full frames take the structured (strips + constant) weight
# sums and regions and rejected samples the dense part.
H, W, C = 14, 19, 4
# Lanczos and Mitchell have negative lobes (fallback sums kept), Gaussian has none.
FILTERS = ("lanczos", "mitchell", "gaussian")
SETUPS = [(f, neg, alpha) for f in FILTERS for neg in NEGATIVE_POLICIES for alpha in (None, 3)]


def subpasses(seed, K=7):
    """Full frames and regions of HDR-ish values (0 to 1e4), with a NaN and an Inf sample."""
    rng = np.random.default_rng(seed)
    subs = []
    for k in range(K):
        region = None
        if k % 3 == 2:
            x0, y0 = int(rng.integers(0, W - 3)), int(rng.integers(0, H - 3))
            region = (x0, y0, int(rng.integers(x0 + 1, W + 1)), int(rng.integers(y0 + 1, H + 1)))
        h, w = (H, W) if region is None else (region[3] - region[1], region[2] - region[0])
        image = (rng.random((h, w, C)) * 10.0 ** rng.integers(0, 5, (h, w, 1))).astype(np.float32)
        if k == 1:
            image[3, 4, 0] = np.nan  # a rejected sample: the weight sums go dense
        if k == 4:
            image[0, 0, 2] = np.inf
        subs.append((image, (float(rng.random()), float(rng.random())), region))
    return subs


def per_pixel_slots(seed, K=5):
    rng = np.random.default_rng(seed)
    slots = []
    for k in range(K):
        image = (rng.random((H, W, C)) * 10.0 ** rng.integers(0, 5, (H, W, 1))).astype(np.float32)
        if k == 1:
            image[3, 4, 1] = np.nan
        slots.append((image, rng.random((H, W, 2))))
    return slots


def observed(acc):
    """Everything a caller can see after result(): the image bits, counters and masks."""
    out = acc.result(np.float64)
    return (out.tobytes(), acc.result().tobytes(), acc.guard_mask().tobytes(),
            acc.uncovered_mask().tobytes(), acc.weight_sum().tobytes(), acc.nonfinite_count,
            acc.guard_count, acc.uncovered_count, acc.clamp_count)


def round_trip(acc):
    return pickle.loads(pickle.dumps(acc))


# -- pickling ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name, negative, alpha", SETUPS)
def test_pickle_round_trip_at_every_point_is_bit_identical(name, negative, alpha):
    subs = subpasses(SETUPS.index((name, negative, alpha)))
    serial = Accumulator(H, W, C, make(name), negative, alpha)
    for image, offset, region in subs:
        serial.add(image, offset, region)
    expected = observed(serial)
    assert serial._wsum._dense is not None  # the dense weight path was taken
    if make(name).negative_lobes:
        assert serial._box_count is not None  # and the fallback's per-pixel counts
    for cut in range(len(subs) + 1):
        acc = Accumulator(H, W, C, make(name), negative, alpha)
        for image, offset, region in subs[:cut]:
            acc.add(image, offset, region)
        if cut % 2:
            acc.result()  # a result taken before pickling changes nothing either
        copy = round_trip(acc)
        for image, offset, region in subs[cut:]:
            copy.add(image, offset, region)
        assert copy.subpasses == len(subs)
        assert observed(copy) == expected, cut


@pytest.mark.parametrize("name, negative, alpha", SETUPS)
def test_per_pixel_pickle_round_trip_at_every_point_is_bit_identical(name, negative, alpha):
    slots = per_pixel_slots(SETUPS.index((name, negative, alpha)))
    serial = PerPixelAccumulator(H, W, C, make(name), negative, alpha)
    for image, offsets in slots:
        serial.add(image, offsets)
    expected = observed(serial)
    for cut in range(len(slots) + 1):
        acc = PerPixelAccumulator(H, W, C, make(name), negative, alpha)
        for image, offsets in slots[:cut]:
            acc.add(image, offsets)
        copy = round_trip(acc)
        for image, offsets in slots[cut:]:
            copy.add(image, offsets)
        assert copy.slots == len(slots)
        assert observed(copy) == expected, cut


@pytest.mark.parametrize("negative", NEGATIVE_POLICIES)
def test_pickle_carries_the_sums_but_not_the_scratch_buffers(negative):
    acc = Accumulator(H, W, C, make("lanczos"), negative, 3)
    for image, offset, region in subpasses(1):
        acc.add(image, offset, region)
    m = acc._margin
    padded = (H + 2 * m) * (W + 2 * m)
    # Every sum at its full size: numerator, weight sum and |w| sum (each a dense part and border
    # strips smaller than the frame), box sums and counts, the two masks; plus 4 KiB of pickle.
    arrays = 8 * (padded * C + 4 * padded + H * W * (C + 1))
    bound = arrays + 2 * H * W + 4096
    scratch = sum(a.nbytes for buffers in acc._buffers.values() for a in buffers[1:])
    assert scratch > bound - arrays  # so carrying them (or a second numerator) would fail
    size = len(pickle.dumps(acc))
    assert size <= bound, (size, bound)
    assert round_trip(acc)._buffers == {}
