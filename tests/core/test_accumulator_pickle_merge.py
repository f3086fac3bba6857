"""Partial accumulator state: pickle round trips are exact; merge() of partial accumulations."""
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

from addon.core.filters import make
from addon.core.reconstruct import _B, _C, NEGATIVE_POLICIES, Accumulator, rangecompress
from addon.core.reconstruct_per_pixel import PerPixelAccumulator

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from accumulator_cases import random_subpasses  # noqa: E402

# Larger than the borders, so that full frames take the structured (strips + constant) weight
# sums and regions and rejected samples the dense part.
H, W, C = 14, 19, 4
# Lanczos and Mitchell have negative lobes (fallback sums kept), Gaussian has none.
FILTERS = ("lanczos", "mitchell", "gaussian")
SETUPS = [(f, neg, alpha) for f in FILTERS for neg in NEGATIVE_POLICIES for alpha in (None, 3)]


def subpasses(seed, K=7):
    """Full frames and regions of HDR-ish values (0 to 1e4), with a NaN and an Inf sample."""
    return random_subpasses(seed, (H, W, C), K, nan_row=3)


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
    # Every sum at its full size: numerator (under compress and range also the samples' min and max),
    # weight sum and |w| sum (each a dense part and border strips smaller than the frame), box
    # sums and counts, the two masks; plus 4 KiB of pickle.
    values = 3 if negative in ("compress", "range") else 1
    arrays = 8 * (values * padded * C + 4 * padded + H * W * (C + 1))
    bound = arrays + 2 * H * W + 4096
    scratch = sum(a.nbytes for buffers in acc._buffers.values() for a in buffers[1:])
    assert scratch > bound - arrays  # so carrying them (or a second numerator) would fail
    size = len(pickle.dumps(acc))
    assert size <= bound, (size, bound)
    assert round_trip(acc)._buffers == {}


# -- merge -------------------------------------------------------------------------------------
def accumulate(make_acc, items, add):
    acc = make_acc()
    for item in items:
        add(acc, item)
    return acc


def add_subpass(acc, sub):
    acc.add(sub[0], sub[1], sub[2])


def add_slot(acc, slot):
    acc.add(slot[0], slot[1])


def merge_bound(serial, items):
    """The per-value bound of ``Accumulator.merge``'s docstring on |merged - serial|, with
    |r| <= (wabs / wsum) Lmax (as |numerator| <= wabs Lmax) and Lmax per channel over all
    usable samples; the compress slope is applied by the caller (it needs both results)."""
    u = 2.0**-53
    m = serial._margin
    per = 2 * m + 1 if isinstance(serial, Accumulator) else (2 * m + 1) ** 2
    n = len(items) * per
    gamma = n * u / (1 - n * u)
    lmax = merge_bound_lmax(serial, items)
    wsum = serial.weight_sum()
    if serial._fallback:
        w = serial._wabs
        wabs = serial._interior(w if isinstance(w, np.ndarray) else w.total())
    else:
        wabs = wsum
    divided = ~serial.guard_mask() & ~serial.uncovered_mask()
    ratio = np.ones_like(wsum)
    np.divide(wabs, wsum, out=ratio, where=divided)
    r = ratio[..., None] * lmax
    return 2 * gamma * ratio[..., None] * (lmax + r) + 2 * u * r


def merge_bound_lmax(acc, items):
    """Per channel, the largest |usable sample| as accumulated (range-compressed colour under
    'compress')."""
    lmax = np.zeros(acc.channels)
    for item in items:
        v = np.asarray(item[0], np.float64)
        ok = np.all(np.abs(v) <= np.finfo(np.float32).max, axis=2)
        lmax = np.maximum(lmax, np.abs(v[ok]).max(axis=0))
    if acc.negative == "compress":
        colour = np.arange(acc.channels) != acc.alpha_channel
        lmax[colour] = rangecompress(lmax[colour])
    return lmax


def check_merge_bound(merged, serial, items):
    """Assert |merged - serial| within the bound; returns (max diff / bound, max diff / Lmax)."""
    a, b = merged.result(np.float64), serial.result(np.float64)
    assert merged.nonfinite_count == serial.nonfinite_count
    assert np.array_equal(merged.guard_mask(), serial.guard_mask())
    assert np.array_equal(merged.uncovered_mask(), serial.uncovered_mask())
    bound = merge_bound(serial, items)
    if serial.negative == "compress":
        colour = np.arange(serial.channels) != serial.alpha_channel
        # The expansion's slope, largest at the larger of the two values (clamps after it only
        # shrink a difference).
        slope = np.maximum(1.0, (np.maximum(np.abs(a), np.abs(b)) + 1 / _C) / _B)
        bound = np.where(colour, bound * slope, bound)
    diff = np.abs(a - b)
    # 1.01: the factors 1 + O(m u) that the first-order bound leaves out.
    assert np.all(diff <= 1.01 * bound), float(np.max(diff / bound))
    if serial._fallback:
        # The box sums, whether or not a pixel takes the fallback: the same counts exactly, sums
        # of K values within 2 gamma(K - 1) count Lmax.
        (box_m, count_m), (box_s, count_s) = box_state(merged), box_state(serial)
        assert np.array_equal(count_m, count_s)
        k = len(items)
        lmax = merge_bound_lmax(serial, items)
        assert np.all(np.abs(box_m - box_s) <= 2 * k * 2.0**-53 * count_s[..., None] * lmax)
    return float(np.max(diff / bound)), float(np.max(diff))


def box_state(acc):
    """The fallback's (box sums, sample counts) of either accumulator."""
    if isinstance(acc, PerPixelAccumulator):
        return acc._box, acc._count
    count = np.full((H, W), float(acc._box_frames))
    return acc._box, count if acc._box_count is None else count + acc._box_count


GROUPINGS = [(6,), (4, 8), (2, 3, 11), (1, 7, 8), (3, 6, 9)]  # cut points: 2, 3 and 4 partials


def partials(make_acc, items, add, cuts):
    bounds = [0, *cuts, len(items)]
    return [accumulate(make_acc, items[a:b], add) for a, b in zip(bounds[:-1], bounds[1:])]

def merged_partials(new, items, add, cuts):
    """The partials of ``items`` split at ``cuts``, merged in order into the first."""
    parts = partials(new, items, add, cuts)
    for p in parts[1:]:
        parts[0].merge(p)
    return parts[0]


@pytest.mark.parametrize("name, negative, alpha", SETUPS)
def test_merged_partials_equal_the_serial_accumulation_within_the_bound(name, negative, alpha):
    subs = subpasses(100 + SETUPS.index((name, negative, alpha)), K=12)
    new = lambda: Accumulator(H, W, C, make(name), negative, alpha)  # noqa: E731
    serial = accumulate(new, subs, add_subpass)
    for cuts in GROUPINGS:
        merged = merged_partials(new, subs, add_subpass, cuts)
        assert merged.subpasses == serial.subpasses == 12
        check_merge_bound(merged, serial, subs)
    # A tree of merges, and a merged accumulator that goes on adding.
    a, b, c, d = partials(new, subs, add_subpass, (3, 6, 9))
    a.merge(b)
    c.merge(d)
    a.merge(c)
    check_merge_bound(a, serial, subs)
    head = partials(new, subs[:9], add_subpass, (4,))
    head[0].merge(head[1])
    for sub in subs[9:]:
        add_subpass(head[0], sub)
    check_merge_bound(head[0], serial, subs)


@pytest.mark.parametrize("negative", NEGATIVE_POLICIES)
def test_merged_partials_take_the_same_guard_fallback(negative):
    # Every pixel's own sample at its centre (Lanczos: weight 1, 0 on the neighbours), one of
    # them NaN, then ten strips of samples 1.4 px right of column 2's centres and 1.6 px left of
    # column 5's (weights -0.147 and -0.112): there the weight sum drops below the guard.
    rng = np.random.default_rng(5)
    first = (rng.random((H, W, C)) * 100).astype(np.float32)
    first[6, 2, 1] = np.nan
    subs = [(first, (0.5, 0.5), None)]
    subs += [((rng.random((H, 1, C)) * 1e4).astype(np.float32), (0.9, 0.5), (3, 0, 4, H))
             for _ in range(10)]
    new = lambda: Accumulator(H, W, C, make("lanczos"), negative, 3)  # noqa: E731
    serial = accumulate(new, subs, add_subpass)
    serial.result()
    assert serial.guard_count >= 2 * H - 1  # columns 2 and 5, less the rejected sample's pixel
    for cuts in [(1,), (4,), (1, 5), (2, 3, 9)]:
        merged = merged_partials(new, subs, add_subpass, cuts)
        check_merge_bound(merged, serial, subs)


@pytest.mark.parametrize("name, negative, alpha", SETUPS)
def test_per_pixel_merged_partials_equal_the_serial_accumulation_within_the_bound(
        name, negative, alpha):
    slots = per_pixel_slots(200 + SETUPS.index((name, negative, alpha)), K=8)
    new = lambda: PerPixelAccumulator(H, W, C, make(name), negative, alpha)  # noqa: E731
    serial = accumulate(new, slots, add_slot)
    for cuts in [(4,), (1, 6), (2, 3, 5)]:
        merged = merged_partials(new, slots, add_slot, cuts)
        assert merged.slots == serial.slots == 8
        check_merge_bound(merged, serial, slots)


@pytest.mark.parametrize("name, negative, alpha", SETUPS)
def test_merging_into_a_fresh_accumulator_copies_it_bit_for_bit(name, negative, alpha):
    subs = subpasses(300 + SETUPS.index((name, negative, alpha)))
    new = lambda: Accumulator(H, W, C, make(name), negative, alpha)  # noqa: E731
    other = accumulate(new, subs[:5], add_subpass)
    fresh = new()
    fresh.merge(other)
    assert observed(fresh) == observed(other)
    assert fresh.subpasses == other.subpasses
    # Both go on identically, and the copy shares no array with the original.
    for sub in subs[5:]:
        add_subpass(fresh, sub)
    assert observed(fresh) == observed(accumulate(new, subs, add_subpass))
    assert observed(other) == observed(accumulate(new, subs[:5], add_subpass))
    # Merging an empty one changes nothing either.
    before = observed(other)
    other.merge(new())
    assert observed(other) == before


@pytest.mark.parametrize("name", FILTERS)
def test_per_pixel_merging_into_a_fresh_accumulator_copies_it_bit_for_bit(name):
    slots = per_pixel_slots(7)
    new = lambda: PerPixelAccumulator(H, W, C, make(name), "compress", 3)  # noqa: E731
    other = accumulate(new, slots[:3], add_slot)
    fresh = new()
    fresh.merge(other)
    assert observed(fresh) == observed(other) and fresh.slots == 3
    for slot in slots[3:]:
        add_slot(fresh, slot)
    assert observed(fresh) == observed(accumulate(new, slots, add_slot))


@pytest.mark.parametrize("cls", [Accumulator, PerPixelAccumulator])
def test_merge_refuses_a_different_setup_naming_the_field(cls):
    acc = cls(4, 5, 3, make("lanczos"), "compress", 2)
    cases = [
        (cls(5, 5, 3, make("lanczos"), "compress", 2), "height differs, 4 here and 5"),
        (cls(4, 6, 3, make("lanczos"), "compress", 2), "width differs, 5 here and 6"),
        (cls(4, 5, 4, make("lanczos"), "compress", 2), "channels differs, 3 here and 4"),
        (cls(4, 5, 3, make("lanczos", 2.0), "compress", 2),
         r"filter differs, Lanczos\(radius=3.0, tau=3.0\) here and Lanczos\(radius=2.0, tau=3.0\)"),
        (cls(4, 5, 3, make("mitchell"), "compress", 2), r"filter differs, Lanczos.*Mitchell"),
        (cls(4, 5, 3, make("lanczos", tau=2.0), "compress", 2),
         r"filter differs, Lanczos\(radius=3.0, tau=3.0\) here and "
         r"Lanczos\(radius=3.0, tau=2.0\)"),
        (cls(4, 5, 3, make("lanczos", 3.00001), "compress", 2),
         r"filter differs, \{'name': 'lanczos', 'radius': 3.0, .* and \{.*'radius': 3.00001"),
        (cls(4, 5, 3, make("lanczos"), "clamp", 2),
         "negative differs, 'compress' here and 'clamp'"),
        (cls(4, 5, 3, make("lanczos"), "compress", None), "alpha_channel differs, 2 here and None"),
    ]
    for other, message in cases:
        with pytest.raises(ValueError, match=message):
            acc.merge(other)
    other_cls = PerPixelAccumulator if cls is Accumulator else Accumulator
    message = f"cannot merge a {other_cls.__name__} into a {cls.__name__}"
    with pytest.raises(ValueError, match=message):
        acc.merge(other_cls(4, 5, 3, make("lanczos"), "compress", 2))
    # An equal filter built separately is the same filter.
    acc.merge(cls(4, 5, 3, make("lanczos", 3.0), "compress", 2))
    assert acc.nonfinite_count == 0
