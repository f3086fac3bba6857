"""Filter properties (pbrt filters_test.cpp style): support, integral, anchors, registry."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from addon.core import filters
from addon.core.filters import FILTERS, from_dict, make

NAMES = sorted(FILTERS)
CYCLES = [n for n in NAMES if n.startswith("cycles-")]
RADII = [0.01, 0.3, 0.5, 1.0, 1.5, 2.0, 2.7, 8.0]


def build(name, size, **params):
    """`size` is the radius, or the Cycles width for cycles-* filters."""
    if name in CYCLES:
        return make(name, cycles_width=size, **params)
    return make(name, size, **params)


def extreme_params(name):
    """Every corner of the parameter box, plus the defaults."""
    params = FILTERS[name].parameters
    combos = [{}]
    for p in params:
        if p.name == "cycles_width":
            continue
        combos = [dict(c, **{p.name: v}) for c in combos for v in (p.minimum, p.maximum)]
    return combos + [{}]


def test_registry_names_and_metadata():
    assert NAMES == sorted(
        [
            "box", "triangle", "gaussian", "mitchell", "catmull-rom", "lanczos",
            "blackman-harris", "cycles-gaussian", "cycles-blackman-harris",
        ]
    )
    for name, cls in FILTERS.items():
        assert cls.name == name
        assert cls.label and cls.description.endswith(".")
        f = make(name)
        assert f.separable
        assert set(f.params) == {p.name for p in cls.parameters}
        if name not in CYCLES:
            assert f.radius == cls.default_radius
    assert make("mitchell").params == pytest.approx({"b": 1 / 3, "c": 1 / 3})
    assert make("lanczos").radius == 3.0 and make("lanczos").params == {"tau": 3.0}
    assert make("gaussian").params == {"sigma": 0.5} and make("gaussian").radius == 1.5


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("size", RADII)
def test_zero_past_the_radius(name, size):
    for params in extreme_params(name):
        f = build(name, size, **params)
        r = f.radius
        past = np.array([np.nextafter(r, np.inf), r * (1 + 1e-12), r + 1e-9, r + 0.5, 2 * r,
                         r + 10, 1e6, 1e300, np.inf])
        assert np.all(f.evaluate(past) == 0.0), (f, past)
        assert np.all(f.evaluate(-past) == 0.0), (f, -past)
        assert np.all(f.evaluate(past, 0.0) == 0.0) and np.all(f.evaluate(0.0, -past) == 0.0)
        inside = np.linspace(-r, r, 101)[1:-1]
        assert np.all(np.isfinite(f.evaluate(inside)))


def test_box_is_half_open_and_counts_an_edge_sample_once():
    box = make("box")
    # x = pixel centre - sample: +0.5 is a sample on the pixel's left/top edge, inside its
    # square [p, p + 1); -0.5 is the right/bottom edge, which belongs to the next pixel.
    assert box.evaluate(0.5) == 1.0 and box.evaluate(-0.5) == 0.0
    for x in [0.5, -0.5, 0.0, 0.25, 0.49999999]:
        shifts = x + np.arange(-3, 4)
        assert box.evaluate(shifts).sum() == 1.0


@pytest.mark.parametrize("name", NAMES)
def test_integral_matches_quadrature(name):
    for size in (0.3, 1.0, 1.5, 2.7):
        for params in extreme_params(name):
            f = build(name, size, **params)
            r = f.radius
            breaks = sorted({-r, -r / 2, 0.0, r / 2, r} | set(np.arange(-math.floor(r), math.floor(r) + 1.0)))
            numeric = sum(
                quad(lambda x: float(f.evaluate(x)), a, b, limit=200, epsabs=1e-14)[0]
                for a, b in zip(breaks[:-1], breaks[1:])
            )
            assert f.integral_1d() == pytest.approx(numeric, rel=1e-9, abs=1e-12), f
            assert f.integral() == pytest.approx(f.integral_1d() ** 2, rel=1e-15)


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(NAMES),
    x=st.floats(-10, 10),
    y=st.floats(-10, 10),
)
def test_two_d_is_the_product_of_one_d(name, x, y):
    f = make(name)
    assert f.evaluate(x, y) == f.evaluate(x) * f.evaluate(y)
    grid = f.evaluate(np.array([x, y])[:, None], np.array([y, x])[None, :])
    assert grid.shape == (2, 2)


@settings(max_examples=80, deadline=None)
@given(
    b=st.floats(0.0, 1.0),
    radius=st.floats(0.05, 8.0),
    x=st.floats(0.0, 1.0),
    y=st.floats(0.0, 1.0),
)
def test_mitchell_with_b_plus_2c_equal_1_sums_to_a_constant_on_a_lattice(b, radius, x, y):
    # The cubic lives on t = 2 x / r, so the matching lattice spacing is r / 2.
    f = make("mitchell", radius, b=b, c=(1.0 - b) / 2.0)
    step = radius / 2.0
    k = np.arange(-4, 5)
    assert f.evaluate(step * (x + k)).sum() == pytest.approx(1.0, abs=1e-12)
    total = f.evaluate(step * (x + k)[:, None], step * (y + k)[None, :]).sum()
    assert total == pytest.approx(1.0, abs=1e-12)


def test_anchor_values_from_the_design_notes():
    mitchell, lanczos = make("mitchell"), make("lanczos")
    x = np.linspace(0, 3, 300001)
    assert mitchell.evaluate(x).min() == pytest.approx(-0.0363, abs=1e-4)
    assert x[np.argmin(mitchell.evaluate(x))] == pytest.approx(1.43, abs=0.01)
    assert lanczos.evaluate(x).min() == pytest.approx(-0.147, abs=1e-3)
    assert x[np.argmin(lanczos.evaluate(x))] == pytest.approx(1.37, abs=0.01)
    # Step overshoot of the continuous step response.
    for name, overshoot in [("mitchell", 0.0175), ("catmull-rom", 0.042), ("lanczos", 0.073)]:
        f = make(name)
        xs = np.linspace(-f.radius, f.radius, 200001)
        cumulative = np.cumsum(f.evaluate(xs))
        assert cumulative.max() / cumulative[-1] - 1 == pytest.approx(overshoot, abs=5e-4)
    assert make("catmull-rom").evaluate(x) == pytest.approx(make("mitchell", b=0, c=0.5).evaluate(x))


def test_gaussian_is_pbrt_v4():
    f = make("gaussian", 1.5, sigma=0.5)
    normal = lambda v: math.exp(-v * v / (2 * 0.25)) / math.sqrt(2 * math.pi * 0.25)
    for v in [0.0, 0.3, -1.1, 1.49]:
        assert f.evaluate(v) == pytest.approx(normal(v) - normal(1.5), rel=1e-14)


def cycles_gaussian(v, width):  # Cycles scene/film.cpp, called with width * 3
    v *= 6.0 / width
    return math.exp(-2.0 * v * v)


def cycles_blackman_harris(v, width):  # Cycles scene/film.cpp, called with width * 2
    v = 2 * math.pi * (v / width + 0.5)
    return 0.35875 - 0.48829 * math.cos(v) + 0.14128 * math.cos(2 * v) - 0.01168 * math.cos(3 * v)


@pytest.mark.parametrize("width", [0.01, 0.5, 1.0, 1.5, 3.7, 10.0])
def test_cycles_filters_transcribe_cycles(width):
    g = make("cycles-gaussian", cycles_width=width)
    bh = make("cycles-blackman-harris", cycles_width=width)
    assert g.radius == pytest.approx(1.5 * width) and bh.radius == pytest.approx(width)
    for v in np.linspace(-1.5 * width, 1.5 * width, 37):
        assert g.evaluate(v) == pytest.approx(cycles_gaussian(v, 3 * width), rel=1e-12, abs=1e-300)
    for v in np.linspace(-width, width, 37)[1:-1]:
        assert bh.evaluate(v) == pytest.approx(cycles_blackman_harris(v, 2 * width), rel=1e-12)
    # Cycles' width w is sigma = w / 4 and, for Blackman-Harris, the same window as radius w.
    assert g.evaluate(width / 4) == pytest.approx(math.exp(-0.5), rel=1e-12)
    plain = make("blackman-harris", width)
    xs = np.linspace(-2 * width, 2 * width, 101)
    assert np.array_equal(bh.evaluate(xs), plain.evaluate(xs))


@pytest.mark.parametrize("name", [n for n in NAMES if not FILTERS[n].negative_lobes])
def test_filters_declared_non_negative_are(name):
    for size in RADII:
        for params in extreme_params(name):
            f = build(name, size, **params)
            xs = np.linspace(-f.radius, f.radius, 20001)
            assert f.evaluate(xs).min() >= 0.0


def test_filters_declared_with_negative_lobes_have_them():
    for name in [n for n in NAMES if FILTERS[n].negative_lobes]:
        f = make(name)
        assert f.evaluate(np.linspace(-f.radius, f.radius, 20001)).min() < 0.0


def test_repr_and_round_trip():
    assert repr(make("mitchell")) == "Mitchell(radius=2.0, b=0.3333, c=0.3333)"
    assert repr(make("box")) == "Box(radius=0.5)"
    assert repr(make("lanczos", 4, tau=2)) == "Lanczos(radius=4.0, tau=2.0)"
    assert repr(make("cycles-gaussian", cycles_width=1.5)) == "CyclesGaussian(cycles_width=1.5)"
    for name in NAMES:
        for params in extreme_params(name):
            f = build(name, 1.25, **params)
            data = f.to_dict()
            assert data["name"] == name and data["radius"] == f.radius
            again = from_dict(data)
            assert again == f and repr(again) == repr(f)
            xs = np.linspace(-3, 3, 61)
            assert np.array_equal(again.evaluate(xs), f.evaluate(xs))


@pytest.mark.parametrize("radius", [0, -1, -0.0, float("nan"), float("inf"), True, "2", 65])
def test_bad_radius_raises_naming_it(radius):
    with pytest.raises(ValueError, match="radius="):
        make("mitchell", radius)


def test_bad_names_and_parameters_raise():
    with pytest.raises(ValueError, match=r"'sinc' is not a filter; choose one of \['blackman-harris'"):
        make("sinc")
    with pytest.raises(ValueError, match="b=2"):
        make("mitchell", b=2)
    with pytest.raises(ValueError, match="unknown parameter"):
        make("box", sigma=1)
    with pytest.raises(ValueError, match="cycles_width"):
        make("cycles-gaussian", radius=2.0)
    with pytest.raises(ValueError, match="cycles_width=0"):
        make("cycles-blackman-harris", cycles_width=0)
    with pytest.raises(ValueError, match="not a filter"):
        from_dict({"name": "nope", "params": {}})


def test_evaluate_is_quiet_under_strict_floating_point():
    with np.errstate(all="raise"):
        for name in NAMES:
            for params in extreme_params(name):
                f = build(name, 8.0 if name not in CYCLES else 5.0, **params)
                xs = np.concatenate([np.linspace(-20, 20, 4001), [1e300, -1e300, 0.0]])
                assert np.all(np.isfinite(f.evaluate(xs, xs[::-1])))
                f.integral()


def test_module_exports():
    assert filters.make is make and "mitchell" in filters.FILTERS


# -- filter importance sampling (mode 'mapped') ------------------------------------------------
@pytest.mark.parametrize("name", ["box", "triangle", "gaussian", "blackman-harris", "cycles-gaussian",
                                  "cycles-blackman-harris"])
def test_inverse_cdf_turns_uniform_numbers_into_the_filter(name):
    """Uniform u through the table (linear between entries, as the shader does) is distributed
    as the filter's 1-D profile, from -r to r."""
    f = filters.make(name)
    table = filters.inverse_cdf(f)
    n = len(table) - 1
    assert table[0] == pytest.approx(-f.radius, abs=1e-6) and table[-1] == pytest.approx(f.radius, abs=1e-6)
    assert np.all(np.diff(table) >= 0)
    u = (np.arange(400_000) + 0.5) / 400_000
    x = np.interp(u * n, np.arange(n + 1), table)
    hist, edges = np.histogram(x, bins=48, range=(-f.radius, f.radius), density=True)
    mid = 0.5 * (edges[1:] + edges[:-1])
    g = f.evaluate(mid) / f.integral_1d()
    assert np.abs(hist - g).max() < 0.01 * g.max()
    # The mean of the profile is 0 and its variance the filter's: the sample spread is right.
    var = np.trapz(np.linspace(-f.radius, f.radius, 20001) ** 2 * f.evaluate(np.linspace(-f.radius, f.radius, 20001)),
                   np.linspace(-f.radius, f.radius, 20001)) / f.integral_1d()
    assert abs(x.mean()) < 1e-4 and x.var() == pytest.approx(var, rel=5e-3)  # linear segments: 0.3 % at worst


def test_the_box_inverse_cdf_is_the_offset_itself():
    table = filters.inverse_cdf(filters.make("box"))
    np.testing.assert_allclose(table, np.linspace(-0.5, 0.5, len(table)), atol=1e-4)


@pytest.mark.parametrize("name,minimum", [("mitchell", "-0.0363"), ("lanczos", "-0.147"), ("catmull-rom", "-0.0")])
def test_filters_with_negative_lobes_cannot_be_importance_sampled(name, minimum):
    f = filters.make(name)
    assert filters.importance_problem(f) is not None
    with pytest.raises(ValueError, match=f"filter '{name}' has negative lobes \\(minimum {minimum}"):
        filters.inverse_cdf(f)
    # A Mitchell with B = 1, C = 0 is the cubic B-spline: no negative lobes, so it can be.
    assert filters.importance_problem(filters.make("mitchell", b=1.0, c=0.0)) is None
