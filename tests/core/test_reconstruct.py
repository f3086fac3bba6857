"""Accumulator properties: exactness against a brute-force double sum, stability policy, API."""
import tracemalloc

import numpy as np
import pytest

from addon.core.filters import FILTERS, make
from addon.core.reconstruct import (
    FLOAT32_MAX,
    GUARD_RATIO,
    NEGATIVE_POLICIES,
    Accumulator,
    rangecompress,
    rangeexpand,
)
from addon.core.reconstruct_reference import compare, reconstruct_reference

NAMES = sorted(FILTERS)
NON_NEGATIVE = [n for n in NAMES if not FILTERS[n].negative_lobes]


def random_subpasses(rng, H, W, C, K, regions=False, dtype=np.float32, scale=1.0):
    subs = []
    for k in range(K):
        region = None
        if regions and k % 3 == 2:
            x0, y0 = int(rng.integers(0, W)), int(rng.integers(0, H))
            region = (x0, y0, int(rng.integers(x0 + 1, W + 1)), int(rng.integers(y0 + 1, H + 1)))
        h, w = (H, W) if region is None else (region[3] - region[1], region[2] - region[0])
        image = (rng.random((h, w, C)) * scale).astype(dtype)
        subs.append((image, (float(rng.random()), float(rng.random())), region))
    return subs


def run(H, W, C, filt, subs, **kw):
    acc = Accumulator(H, W, C, filt, **kw)
    for image, offset, region in subs:
        acc.add(image, offset, region)
    return acc


def assert_matches_reference(acc, subs, rel=1e-9):
    ref = reconstruct_reference(
        acc.height, acc.width, acc.channels, acc.filter, subs, acc.negative, acc.alpha_channel
    )
    diff = compare(acc, ref, subs)
    assert diff["deviation"] <= rel, diff
    assert diff["agree"]
    np.testing.assert_allclose(acc.weight_sum(), ref["weight_sum"], rtol=1e-12, atol=1e-300)
    return ref


# -- conventions -------------------------------------------------------------------------------
def test_box_at_pixel_centres_is_the_identity():
    rng = np.random.default_rng(0)
    image = rng.random((5, 7, 4), dtype=np.float32)
    acc = Accumulator(5, 7, 4, make("box"))
    acc.add(image, (0.5, 0.5))
    assert np.array_equal(acc.result(), image)
    assert acc.result().dtype == np.float32


def test_offsets_are_x_right_and_y_down():
    image = np.zeros((5, 5, 1), dtype=np.float32)
    image[2, 2] = 1.0
    for offset, neighbour in [((0.9, 0.5), (2, 3)), ((0.5, 0.9), (3, 2)),
                              ((0.1, 0.5), (2, 1)), ((0.5, 0.1), (1, 2))]:
        acc = Accumulator(5, 5, 1, make("triangle"))
        acc.add(image, offset)
        acc.add(np.zeros_like(image), (0.5, 0.5))
        out = acc.result(np.float64)[..., 0]
        # The sample is 0.4 px from its own pixel's centre (w 0.6) and 0.6 px from the
        # neighbour's (w 0.4); both weight sums are 2 (one zero sample at the centre, two of the
        # shifted subpass).
        assert out[2, 2] == pytest.approx(0.3, rel=1e-15)
        assert out[neighbour] == pytest.approx(0.2, rel=1e-15)
        others = np.ones_like(out, dtype=bool)
        others[neighbour] = others[2, 2] = False
        assert np.all(out[others] == 0)


def test_box_sample_on_a_pixel_edge_goes_to_the_pixel_whose_square_holds_it():
    image = np.zeros((3, 3, 1))
    image[1, 1] = 1.0
    acc = Accumulator(3, 3, 1, make("box"))
    acc.add(image, (0.0, 0.0))  # sample exactly on the top-left corner of pixel (1, 1)
    out = acc.result(np.float64)[..., 0]
    assert out[1, 1] == 1.0 and out.sum() == 1.0


def test_three_by_three_against_hand_computed_triangle_weights():
    a = np.arange(9, dtype=np.float64).reshape(3, 3, 1) + 1.0
    b = 10.0 * a
    acc = Accumulator(3, 3, 1, make("triangle"))  # g(x) = max(0, 1 - |x|)
    acc.add(a, (0.5, 0.5))
    acc.add(b, (0.25, 0.5))
    out = acc.result(np.float64)[..., 0]
    # Centre pixel (1.5, 1.5): a[1,1] at distance 0 (w 1); b samples at x = q + 0.25, y = q + 0.5:
    # b[1,1] at dx = 0.25 (w 0.75), b[1,2] at dx = -0.75 (w 0.25), b[1,0] at dx = 1.25 (w 0).
    centre = (1 * a[1, 1, 0] + 0.75 * b[1, 1, 0] + 0.25 * b[1, 2, 0]) / (1 + 0.75 + 0.25)
    # Corner (0.5, 0.5): a[0,0] (w 1), b[0,0] at dx = 0.25 (w 0.75), b[0,1] at -0.75 (w 0.25).
    corner = (a[0, 0, 0] + 0.75 * b[0, 0, 0] + 0.25 * b[0, 1, 0]) / 2.0
    # Right edge (2.5, 1.5): a[1,2] (w 1), b[1,2] at dx = 0.25 (w 0.75), b[1,1] at 1.25 (w 0);
    # the sample that would weigh 0.25 lies past the border, so the sum is only 1.75.
    edge = (a[1, 2, 0] + 0.75 * b[1, 2, 0]) / 1.75
    assert out[1, 1] == pytest.approx(centre, rel=1e-15)
    assert out[0, 0] == pytest.approx(corner, rel=1e-15)
    assert out[1, 2] == pytest.approx(edge, rel=1e-15)
    assert acc.weight_sum()[1, 1] == pytest.approx(2.0, rel=1e-15)
    assert acc.weight_sum()[0, 0] == pytest.approx(2.0, rel=1e-15)
    assert acc.weight_sum()[1, 2] == pytest.approx(1.75, rel=1e-15)


# -- exactness ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("negative", NEGATIVE_POLICIES)
def test_fast_path_equals_brute_force(name, negative):
    rng = np.random.default_rng(abs(hash((name, negative))) % 2**32)
    for trial in range(3):
        H, W, C = (int(v) for v in rng.integers(1, 9, 3))
        filt = make(name) if trial == 0 else (
            make(name, cycles_width=float(rng.uniform(0.2, 3))) if name.startswith("cycles")
            else make(name, float(rng.uniform(0.2, 4))))
        subs = random_subpasses(rng, H, W, C, int(rng.integers(1, 7)), regions=True)
        alpha = C - 1 if C > 1 else None
        acc = run(H, W, C, filt, subs, negative=negative, alpha_channel=alpha)
        assert_matches_reference(acc, subs)


@pytest.mark.parametrize("name", NAMES)
def test_fast_path_on_frames_larger_than_the_borders(name):
    # Large enough for the O(H + W) weight-sum path; the others are dense.
    rng = np.random.default_rng(7)
    subs = random_subpasses(rng, 14, 19, 2, 5, regions=True)
    acc = run(14, 19, 2, make(name), subs)
    assert acc._wsum._structured
    assert_matches_reference(acc, subs)


@pytest.mark.parametrize("name", NAMES)
def test_constant_image_is_reproduced(name):
    rng = np.random.default_rng(3)
    for filt in (make(name), make(name, cycles_width=0.7) if name.startswith("cycles")
                 else make(name, 0.8)):
        for value in (0.37, 1e-20, 123456.0, 3e30):
            H, W, C = 9, 11, 3
            acc = Accumulator(H, W, C, filt)
            for k in range(6):
                acc.add(np.full((H, W, C), value, np.float64), tuple(rng.random(2)))
            acc.add(np.full((3, 4, C), value), tuple(rng.random(2)), region=(2, 1, 6, 4))
            out = acc.result(np.float64)
            covered = ~acc.uncovered_mask()
            assert covered.any()
            np.testing.assert_allclose(out[covered], value, rtol=1e-12)
            assert np.all(out[~covered] == 0)


def test_constant_hdr_image_survives_range_compression():
    acc = Accumulator(6, 6, 4, make("lanczos"), negative="compress", alpha_channel=3)
    rng = np.random.default_rng(1)
    for k in range(5):
        acc.add(np.full((6, 6, 4), 5000.0), tuple(rng.random(2)))
    out = acc.result(np.float64)
    # Colour is clamped to the samples' range [5000, 5000]: exact, and the few-ulp moves of that
    # clamp are not counted as changes; alpha is filtered as it is.
    assert np.all(out[..., :3] == 5000.0) and acc.clamp_count == 0
    np.testing.assert_allclose(out[..., 3], 5000.0, rtol=1e-12)


@pytest.mark.parametrize("name", NON_NEGATIVE)
def test_non_negative_filters_stay_within_the_samples_that_reach(name):
    rng = np.random.default_rng(11)
    H, W, C = 6, 7, 2
    filt = make(name)
    subs = random_subpasses(rng, H, W, C, 5, regions=True, scale=100.0)
    out = run(H, W, C, filt, subs).result(np.float64)
    lo = np.full((H, W, C), np.inf)
    hi = np.full((H, W, C), -np.inf)
    for image, (ox, oy), region in subs:
        x0, y0 = (0, 0) if region is None else region[:2]
        for qy in range(image.shape[0]):
            for qx in range(image.shape[1]):
                w = filt.evaluate(np.arange(W) + 0.5 - (x0 + qx + ox),
                                  (np.arange(H) + 0.5 - (y0 + qy + oy))[:, None])
                reach = w != 0
                lo[reach] = np.minimum(lo[reach], image[qy, qx])
                hi[reach] = np.maximum(hi[reach], image[qy, qx])
    reached = np.isfinite(lo)
    assert np.all(out[reached] >= lo[reached] * (1 - 1e-12))
    assert np.all(out[reached] <= hi[reached] * (1 + 1e-12))


# -- streaming ---------------------------------------------------------------------------------
def test_result_is_not_destructive_and_accumulation_is_deterministic():
    rng = np.random.default_rng(5)
    subs = random_subpasses(rng, 23, 31, 4, 8, regions=True)
    first = Accumulator(23, 31, 4, make("mitchell"))
    for i, (image, offset, region) in enumerate(subs):
        first.add(image, offset, region)
        if i % 3 == 0:
            first.result()
    second = run(23, 31, 4, make("mitchell"), subs)
    assert np.array_equal(first.result(), second.result())
    assert np.array_equal(first.result(np.float64), second.result(np.float64))
    assert first.subpasses == second.subpasses == 8


def test_memory_does_not_grow_with_the_number_of_subpasses():
    rng = np.random.default_rng(2)
    image = rng.random((64, 96, 4), dtype=np.float32)

    def peak(K):
        tracemalloc.start()
        acc = Accumulator(64, 96, 4, make("lanczos"))
        for k in range(K):
            acc.add(image, (k / K, (k * 0.618) % 1.0))
        acc.result()
        size = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return size

    small, large = peak(2), peak(24)
    assert large <= small * 1.05 + 64 * 1024


def test_float32_and_float64_inputs_agree():
    rng = np.random.default_rng(4)
    image = rng.random((5, 6, 3), dtype=np.float32)
    a = Accumulator(5, 6, 3, make("gaussian"))
    b = Accumulator(5, 6, 3, make("gaussian"))
    a.add(image, (0.2, 0.7))
    b.add(image.astype(np.float64), (0.2, 0.7))
    assert np.array_equal(a.result(np.float64), b.result(np.float64))


def test_alpha_uses_the_colour_weights_and_is_never_compressed():
    rng = np.random.default_rng(8)
    subs = random_subpasses(rng, 7, 8, 4, 5, scale=40.0)
    rgba = run(7, 8, 4, make("lanczos"), subs, negative="compress", alpha_channel=3)
    alone = run(7, 8, 1, make("lanczos"), [(i[..., 3:], o, r) for i, o, r in subs],
                negative="clamp")
    assert np.array_equal(rgba.result(np.float64)[..., 3], alone.result(np.float64)[..., 0])
    assert_matches_reference(rgba, subs)


def test_samples_outside_a_region_reach_pixels_outside_it():
    acc = Accumulator(1, 6, 1, make("triangle", 1.5))
    acc.add(np.ones((1, 1, 1)), (0.5, 0.5), region=(2, 0, 3, 1))
    acc.result()
    assert (~acc.uncovered_mask()).tolist() == [[False, True, True, True, False, False]]
    # g(dx) * g(dy) with g(0) = 1.5 and g(+-1) = 0.5.
    assert acc.weight_sum()[0].tolist() == [0.0, 0.75, 2.25, 0.75, 0.0, 0.0]


# -- stability policy --------------------------------------------------------------------------
def test_nonfinite_samples_get_zero_weight_and_are_counted():
    rng = np.random.default_rng(9)
    subs = random_subpasses(rng, 6, 6, 3, 4, regions=True)
    subs[0][0][1, 2, 0] = np.nan
    subs[1][0][0, 0, 2] = np.inf
    subs[1][0][0, 0, 1] = -np.inf  # same sample: counted once
    subs[2][0][-1, -1, 1] = -np.inf
    acc = run(6, 6, 3, make("mitchell"), subs)
    with np.errstate(all="raise"):
        out = acc.result()
    assert np.all(np.isfinite(out))
    assert acc.nonfinite_count == 3
    ref = assert_matches_reference(acc, subs)
    # Same as never having had those samples: their weight and value are both gone.
    clean = [(np.nan_to_num(i, nan=0, posinf=0, neginf=0), o, r) for i, o, r in subs]
    assert np.allclose(ref["image"], acc.result(np.float64))
    assert not np.allclose(reconstruct_reference(6, 6, 3, make("mitchell"), clean)["weight_sum"],
                           acc.weight_sum())


def test_values_beyond_float32_range_are_rejected_in_float64_input():
    image = np.ones((3, 3, 1))
    image[1, 1] = 1e39
    acc = Accumulator(3, 3, 1, make("box"))
    acc.add(image, (0.5, 0.5))
    assert acc.nonfinite_count == 1
    assert acc.result()[1, 1, 0] == 0 and acc.uncovered_mask()[1, 1]


def test_guard_falls_back_to_the_pixel_own_samples():
    # Pixel 2 of a 1 x 8 strip: its own sample (weight 1), then seven samples 1.4 px away in
    # Lanczos' negative lobe (weight -0.147 each) drive the weight sum below zero.
    filt = make("lanczos")
    acc = Accumulator(1, 8, 1, filt)
    acc.add(np.full((1, 8, 1), 2.0), (0.5, 0.5))
    for _ in range(7):
        acc.add(np.full((1, 1, 1), 100.0), (0.9, 0.5), region=(3, 0, 4, 1))
    out = acc.result(np.float64)[0, :, 0]
    assert acc.weight_sum()[0, 2] < GUARD_RATIO
    assert acc.guard_mask()[0].tolist() == [False, False, True, False, False, False, False, False]
    assert acc.guard_count == 1 and out[2] == 2.0
    assert np.all(np.isfinite(out))
    assert_matches_reference(acc, [(np.full((1, 8, 1), 2.0), (0.5, 0.5), None)]
                             + [(np.full((1, 1, 1), 100.0), (0.9, 0.5), (3, 0, 4, 1))] * 7)


def test_guard_without_own_samples_leaves_the_pixel_uncovered():
    acc = Accumulator(1, 8, 1, make("lanczos"))
    acc.add(np.full((1, 1, 1), 5.0), (0.9, 0.5), region=(3, 0, 4, 1))
    out = acc.result()
    assert acc.uncovered_mask()[0, 2] and out[0, 2, 0] == 0 and acc.guard_count == 0


@pytest.mark.parametrize("name", NON_NEGATIVE)
def test_guard_never_fires_for_non_negative_filters(name):
    rng = np.random.default_rng(12)
    subs = random_subpasses(rng, 8, 8, 1, 6, regions=True)
    acc = run(8, 8, 1, make(name), subs)
    acc.result()
    assert acc.guard_count == 0 and not acc.guard_mask().any()


def test_narrow_radius_leaves_pixels_uncovered_with_zero():
    acc = Accumulator(4, 5, 2, make("gaussian", 0.01))
    acc.add(np.ones((4, 5, 2)), (0.2, 0.2))
    out = acc.result()
    assert acc.uncovered_count == 20 and acc.uncovered_mask().all() and np.all(out == 0)


def highlight_case(negative):
    image = np.full((1, 16, 3), 0.5)
    image[0, 8] = 1e4
    acc = Accumulator(1, 16, 3, make("lanczos"), negative=negative)
    for k in range(4):
        acc.add(image, (0.125 + k / 4, 0.5))
    return acc, acc.result(np.float64)[0, :, 0]


def test_negative_policies():
    keep_acc, keep = highlight_case("keep")
    assert keep.min() < -50 and keep_acc.clamp_count == 0
    clamp_acc, clamp = highlight_case("clamp")
    assert clamp.min() == 0.0 and clamp_acc.clamp_count == 3 * np.count_nonzero(keep < 0)
    np.testing.assert_array_equal(clamp, np.maximum(keep, 0))
    compress_acc, compressed = highlight_case("compress")
    assert compressed.min() >= 0.0
    # Ringing next to the highlight is tamed: the dark neighbours stay close to 0.5.
    ring = np.r_[0:6, 11:16]
    assert np.abs(compressed[ring] - 0.5).max() < 0.1 * np.abs(keep[ring] - 0.5).max()
    with pytest.raises(ValueError, match="negative='wrap'"):
        Accumulator(2, 2, 1, make("box"), negative="wrap")


def test_compress_stays_within_the_samples_that_reach_each_pixel():
    acc, compressed = highlight_case("compress")
    # Samples 0.5 and 1e4: neither above the highlight nor below the background.
    assert compressed.max() <= 1e4 and compressed.min() == 0.5
    assert acc.clamp_count > 0  # the ringing it cut off is counted
    # A windowed result clamps with the window's ranges: the same bits as the whole.
    rng = np.random.default_rng(13)
    subs = random_subpasses(rng, 12, 15, 4, 7, regions=True, scale=1e5)
    acc = run(12, 15, 4, make("lanczos"), subs, negative="compress", alpha_channel=3)
    whole = acc.result(np.float64)
    assert np.array_equal(acc.result(np.float64, region=(3, 2, 11, 9)), whole[2:9, 3:11])
    assert_matches_reference(acc, subs)


def test_saturation_keeps_float32_output_finite():
    # Pixel 2: a float32-max sample of weight 1, then six lobe samples of weight -0.147 each:
    # the weight sum 0.12 passes the guard and the quotient overflows float32.
    acc = Accumulator(1, 8, 1, make("lanczos"))
    acc.add(np.full((1, 1, 1), FLOAT32_MAX, np.float32), (0.5, 0.5), region=(2, 0, 3, 1))
    for _ in range(6):
        acc.add(np.zeros((1, 1, 1), np.float32), (0.9, 0.5), region=(3, 0, 4, 1))
    with np.errstate(all="raise"):
        out = acc.result()
    assert out[0, 2, 0] == np.float32(FLOAT32_MAX) and np.all(np.isfinite(out))
    assert acc.clamp_count >= 1 and acc.guard_count == 0


def test_range_compression_curve():
    x = np.concatenate([-np.logspace(-45, 38.5, 2000), [0.0], np.logspace(-45, 38.5, 2000)])
    y = rangecompress(x)
    assert np.all(np.diff(y[x.argsort()]) >= 0)
    np.testing.assert_allclose(rangeexpand(y), x, rtol=1e-13)
    small = np.abs(x) <= 0.18
    assert np.array_equal(y[small], x[small])
    # OIIO's float coefficients, knee step aside.
    big = x[x > 1]
    oiio = -0.54576885700225830078 + 0.18351669609546661377 * np.log(284.3577880859375 * big + 1)
    np.testing.assert_allclose(rangecompress(big), oiio, atol=1e-5)
    assert abs(rangecompress(0.18 + 1e-12) - 0.18) < 1e-11


# -- bad input ---------------------------------------------------------------------------------
def test_bad_input_raises_naming_the_value():
    acc = Accumulator(4, 5, 3, make("box"))
    good = np.zeros((4, 5, 3), np.float32)
    with pytest.raises(ValueError, match="'nope' is not a filter"):
        Accumulator(4, 5, 3, "nope")
    with pytest.raises(ValueError, match=r"shape \(5, 4, 3\)"):
        acc.add(np.zeros((5, 4, 3)), (0.5, 0.5))
    with pytest.raises(ValueError, match=r"channel count differs: shape \(4, 5, 4\)"):
        acc.add(np.zeros((4, 5, 4)), (0.5, 0.5))
    with pytest.raises(ValueError, match="dtype int64"):
        acc.add(np.zeros((4, 5, 3), np.int64), (0.5, 0.5))
    for offset in [(1.0, 0.5), (-0.1, 0.5), (0.5, float("nan")), (0.5,), "ab", None]:
        with pytest.raises(ValueError, match="offset="):
            acc.add(good, offset)
    for region in [(0, 0, 6, 4), (2, 2, 2, 3), (0, 0, 5), (0.5, 0, 5, 4), (-1, 0, 4, 4)]:
        with pytest.raises(ValueError, match="region="):
            acc.add(good, (0.5, 0.5), region)
    with pytest.raises(ValueError, match=r"shape \(4, 5, 3\), expected \(2, 2, 3\)"):
        acc.add(good, (0.5, 0.5), region=(1, 1, 3, 3))
    for kw in [dict(height=0), dict(width=2.5), dict(channels=-1)]:
        args = {**dict(height=2, width=2, channels=1), **kw}
        with pytest.raises(ValueError, match=next(iter(kw))):
            Accumulator(args["height"], args["width"], args["channels"], make("box"))
    with pytest.raises(ValueError, match="alpha_channel=3"):
        Accumulator(2, 2, 3, make("box"), alpha_channel=3)
    with pytest.raises(ValueError, match="radius=0"):
        Accumulator(2, 2, 3, make("box", 0))
    assert acc.subpasses == 0 and "Box(radius=0.5)" in repr(acc)
