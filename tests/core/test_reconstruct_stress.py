"""Hypothesis-driven stress of the reconstruction against the brute-force reference.

Degenerate patterns (all offsets equal, K = 1, offsets exactly 0, 0.5 and just below 1), radii
0.01-8, parameters at their extremes, values from 0 to 1e30 and float32 max, NaN/Inf injected;
floating-point errors raised and warnings turned into errors throughout.  Then the negative
policies on HDR edges: 'compress' may not overshoot the brightest sample more than 'keep' and
'clamp' do, nor leave the range of the samples that reach a pixel.
"""
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from addon.core.filters import FILTERS, make
from addon.core.reconstruct import FLOAT32_MAX, NEGATIVE_POLICIES, Accumulator
from addon.core.reconstruct_per_pixel import PerPixelAccumulator
from addon.core.reconstruct_reference import compare, reconstruct_reference

NAMES = sorted(FILTERS)
EDGES = [0.0, 0.5, float(np.nextafter(1.0, 0.0)), float(np.nextafter(0.5, 0.0))]
SETTINGS = settings(max_examples=120, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@st.composite
def filters(draw):
    name = draw(st.sampled_from(NAMES))
    size = draw(st.one_of(st.sampled_from([0.01, 0.5, 1.0, 8.0]), st.floats(0.01, 8.0)))
    params = {
        p.name: draw(st.one_of(st.sampled_from([p.minimum, p.maximum]),
                               st.floats(p.minimum, p.maximum)))
        for p in FILTERS[name].parameters
        if p.name != "cycles_width"
    }
    if name.startswith("cycles-"):
        return make(name, cycles_width=size, **params)
    return make(name, size, **params)


offsets = st.tuples(st.one_of(st.sampled_from(EDGES), st.floats(0.0, 1.0, exclude_max=True)),
                    st.one_of(st.sampled_from(EDGES), st.floats(0.0, 1.0, exclude_max=True)))


@st.composite
def cases(draw):
    H, W, C = draw(st.integers(1, 6)), draw(st.integers(1, 6)), draw(st.integers(1, 4))
    K = draw(st.integers(1, 6))
    pattern = draw(st.sampled_from(["random", "equal", "single"]))
    if pattern == "single":
        K = 1
    first = draw(offsets)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    top = draw(st.sampled_from([1.0, 1e30, FLOAT32_MAX]))
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    subpasses = []
    for k in range(K):
        offset = first if pattern == "equal" or k == 0 else draw(offsets)
        region = None
        if draw(st.booleans()):
            x0, y0 = draw(st.integers(0, W - 1)), draw(st.integers(0, H - 1))
            region = (x0, y0, draw(st.integers(x0 + 1, W)), draw(st.integers(y0 + 1, H)))
        h, w = (H, W) if region is None else (region[3] - region[1], region[2] - region[0])
        values = (rng.random((h, w, C)) * np.where(rng.random((h, w, C)) < 0.2, top, 1.0))
        values = values.astype(dtype)
        for _ in range(draw(st.integers(0, 2))):
            index = tuple(int(rng.integers(n)) for n in values.shape)
            values[index] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        subpasses.append((values, offset, region))
    return {
        "shape": (H, W, C),
        "filter": draw(filters()),
        "negative": draw(st.sampled_from(NEGATIVE_POLICIES)),
        "alpha_channel": draw(st.sampled_from([None, C - 1])) if C > 1 else None,
        "subpasses": subpasses,
    }


def accumulate(case):
    H, W, C = case["shape"]
    acc = Accumulator(H, W, C, case["filter"], case["negative"], case["alpha_channel"])
    for image, offset, region in case["subpasses"]:
        acc.add(image, offset, region)
    return acc


@SETTINGS
@given(case=cases())
def test_matches_the_reference_and_stays_finite(case):
    H, W, C = case["shape"]
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        acc = accumulate(case)
        out = acc.result()
        ref = reconstruct_reference(H, W, C, case["filter"], case["subpasses"], case["negative"],
                                    case["alpha_channel"])
        diff = compare(acc, ref, case["subpasses"])
    assert out.dtype == np.float32 and np.all(np.isfinite(out))
    assert diff["deviation"] <= 1e-9, diff
    assert diff["agree"]
    expected_rejected = sum(int(np.count_nonzero(~np.all(np.abs(i) <= FLOAT32_MAX, axis=2)))
                            for i, _, _ in case["subpasses"])
    assert acc.nonfinite_count == expected_rejected
    if case["negative"] != "keep":
        assert np.all(out >= 0)
    if case["negative"] in ("compress", "range"):
        # Divided pixels' colour stays within the samples that reached them, to the bit.
        lo, hi = ref["range"]
        got = acc.result(np.float64)
        checked = ~(ref["guard_mask"] | ref["uncovered_mask"])[..., None] & (
            np.arange(C) != case["alpha_channel"])
        assert np.all(got[checked] <= hi[checked])
        assert np.all(got[checked] >= np.maximum(lo[checked], 0))


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(case=cases())
def test_same_inputs_give_bit_identical_output(case):
    first, second = accumulate(case), accumulate(case)
    assert np.array_equal(first.result(np.float64), second.result(np.float64))
    assert np.array_equal(first.guard_mask(), second.guard_mask())


@settings(max_examples=60, deadline=None)
@given(filt=filters(), offset=offsets, value=st.sampled_from([0.0, 1e-30, 0.5, 1e30, FLOAT32_MAX]))
def test_a_constant_image_stays_constant_wherever_covered(filt, offset, value):
    with np.errstate(all="raise"):
        acc = Accumulator(5, 6, 2, filt)
        acc.add(np.full((5, 6, 2), value, np.float32), offset)
        acc.add(np.full((5, 6, 2), value, np.float32), (0.5, 0.5))
        out = acc.result(np.float64)
    covered = ~acc.uncovered_mask()
    np.testing.assert_allclose(out[covered], np.float32(value), rtol=1e-12)
    assert np.all(out[~covered] == 0)


# -- HDR edges: the negative policies' overshoot -------------------------------------------------
DARK = 0.01


def hdr_edge_scene(x, y, strength, transparent):
    """Premultiplied RGBA at points (x, y) in pixels, the shapes of scripts/stress_render.py's hdr
    case: a rotated 2 px square, a 0.4 px line and a half-plane of ``strength`` on a 0.01
    background (transparent: colour 0 and alpha 0 there).  Point samples of hard edges, i.e.
    edges antialiased by the reconstruction across subpasses."""
    c, s = np.cos(0.4), np.sin(0.4)
    square = (np.abs(c * (x - 8) + s * (y - 8)) < 1) & (np.abs(c * (y - 8) - s * (x - 8)) < 1)
    line = np.abs(np.cos(1.1) * (x - 20) + np.sin(1.1) * (y - 12)) < 0.2
    hot = square | line | (x + 0.3 * y > 27)
    colour = np.where(hot, strength, 0.0 if transparent else DARK)
    alpha = np.where(hot, 1.0, 0.0 if transparent else 1.0)
    return np.stack([colour, 0.5 * colour, 0.25 * colour, alpha], axis=-1).astype(np.float32)


HDR_CASES = [(t, s, f) for t in (False, True) for s in (1e4, 1e6) for f in ("mitchell", "lanczos")]


def hdr_edge_overshoot(transparent, strength, fname, per_pixel, H=24, W=32, K=16):
    """{policy: (overshoot above the brightest sample, darkest colour relative to the scene's
    colour (1, 0.5, 0.25))} of one HDR edge case, 16 stratified subpasses (per_pixel: every pixel
    its own random offsets)."""
    rng = np.random.default_rng(int(strength) + 2 * transparent + 4 * per_pixel)
    qy, qx = np.mgrid[0:H, 0:W].astype(np.float64)
    slots = []
    for k in range(K):
        cell = np.array([k % 4, k // 4], np.float64)
        off = (cell + (rng.random((H, W, 2)) if per_pixel else rng.random(2))) / 4
        off = np.broadcast_to(off, (H, W, 2))
        slots.append((hdr_edge_scene(qx + off[..., 0], qy + off[..., 1], strength, transparent),
                      off))
    peak = max(float(image[..., :3].max()) for image, _ in slots)
    stats = {}
    for policy in NEGATIVE_POLICIES:
        if per_pixel:
            acc = PerPixelAccumulator(H, W, 4, make(fname), policy, alpha_channel=3)
            for image, off in slots:
                acc.add(image, off)
        else:
            acc = Accumulator(H, W, 4, make(fname), policy, alpha_channel=3)
            for image, off in slots:
                acc.add(image, tuple(off[0, 0]))
        with np.errstate(all="raise", under="ignore"):
            rgb = acc.result(np.float64)[..., :3]
        stats[policy] = (float(rgb.max()) / peak - 1.0, float((rgb / [1, 0.5, 0.25]).min()))
    return stats


@pytest.mark.parametrize("per_pixel", [False, True])
@pytest.mark.parametrize("transparent, strength, fname", HDR_CASES)
def test_compress_overshoots_hdr_edges_no_more_than_keep_and_clamp(transparent, strength, fname,
                                                                    per_pixel):
    stats = hdr_edge_overshoot(transparent, strength, fname, per_pixel)
    keep, clamp, compress = (stats[p][0] for p in ("keep", "clamp", "compress"))
    # The case rings (keep measured +1.4 to +1.9 % with Mitchell, +6.9 to +8.7 % with Lanczos),
    # or it stresses nothing.
    assert keep > 0.01 and clamp == keep
    # Range compression used to multiply that overshoot (measured +18 to +36 % with Mitchell, +125
    # to +316 % with Lanczos); clamped to the range of the samples that reach a pixel, it cannot
    # exceed the brightest one.
    assert compress <= min(keep, clamp) and compress <= 0.0
    # Nor ring below the background, which keep does (negative) and clamp cuts to 0 (1e-7: the
    # background's float32 rounding).
    assert stats["keep"][1] < 0 and stats["clamp"][1] == 0
    assert stats["compress"][1] >= (0.0 if transparent else DARK * (1 - 1e-7))


@pytest.mark.parametrize("fname", ["lanczos", "mitchell", "catmull-rom"])
def test_per_pixel_compress_stays_within_the_samples_that_reach(fname):
    # Brute force: sample q of slot k reaches pixel p when both 1-D weights of
    # f(p + 0.5 - q - o_k(q)) are non-zero and it is usable.
    rng = np.random.default_rng(21)
    H, W, C = 6, 7, 4
    filt = make(fname)
    acc = PerPixelAccumulator(H, W, C, filt, "compress", alpha_channel=3)
    shift, per = (cls(H, W, C, filt, "compress", 3) for cls in (Accumulator, PerPixelAccumulator))
    lo, hi = np.full((H, W, C), np.inf), np.full((H, W, C), -np.inf)
    py, px = np.mgrid[0:H, 0:W]
    for k in range(5):
        image = (rng.random((H, W, C)) * 10.0 ** rng.integers(-2, 6, (H, W, 1))).astype(np.float32)
        image[k, k, 0] = np.nan
        offsets = rng.random((H, W, 2))
        offsets[:, 2] = 0.5  # a column of Lanczos' zero weights at integer distances
        acc.add(image, offsets)
        constant = rng.random(2)
        shift.add(image, tuple(constant))
        per.add(image, np.broadcast_to(constant, (H, W, 2)))
        ok = np.all(np.isfinite(image), axis=2)
        for qy, qx in zip(*np.nonzero(ok)):
            reach = ((filt.evaluate(px + 0.5 - qx - offsets[qy, qx, 0]) != 0)
                     & (filt.evaluate(py + 0.5 - qy - offsets[qy, qx, 1]) != 0))
            lo[reach] = np.minimum(lo[reach], image[qy, qx])
            hi[reach] = np.maximum(hi[reach], image[qy, qx])
    # The kept range is exactly that (NaN where nothing reached), also where a pixel's own
    # neighbours sit at zero weight (offset 0.5 in column 2).
    reached = np.isfinite(lo)
    for kept, brute in ((acc._lo, lo), (acc._hi, hi)):
        kept = acc._interior(kept)
        assert np.array_equal(kept[reached], brute[reached]) and np.isnan(kept[~reached]).all()
    out = acc.result(np.float64)
    assert acc.clamp_count > 0  # the clamp had work to do
    divided = ~(acc.guard_mask() | acc.uncovered_mask())[..., None] & (np.arange(C) < 3)
    divided = np.broadcast_to(divided, out.shape)
    assert np.all(out[divided] <= hi[divided])
    assert np.all(out[divided] >= np.maximum(lo[divided], 0))
    # With one offset per slot it is Accumulator's result (the module docstring's 1e-12).
    a, b = shift.result(np.float64), per.result(np.float64)
    assert np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-3)) < 1e-12
