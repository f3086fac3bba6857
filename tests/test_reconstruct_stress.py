"""Hypothesis-driven stress of the reconstruction against the brute-force reference.

Degenerate patterns (all offsets equal, K = 1, offsets exactly 0, 0.5 and just below 1), radii
0.01-8, parameters at their extremes, values from 0 to 1e30 and float32 max, NaN/Inf injected;
floating-point errors raised and warnings turned into errors throughout.
"""
import warnings

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from addon.core.filters import FILTERS, make
from addon.core.reconstruct import FLOAT32_MAX, NEGATIVE_POLICIES, Accumulator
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
