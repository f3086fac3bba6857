"""Placement 'filter' (core/placement.py) and the denoiser's input and ensemble (core/denoising.py),
in plain NumPy: subpasses sampled from analytic images, so every claim is checked against an
integral or against the same film fed unmoved subpasses."""
import math

import numpy as np
import pytest

from addon.core import denoising, filters, placement
from addon.core.film import Film, FilmGeometry, SubpassSample
from addon.core.patterns import generate

FILTERS = ("cycles-blackman-harris", "gaussian", "mitchell", "lanczos", "triangle", "box", "cycles-gaussian")


@pytest.mark.parametrize("name", FILTERS)
def test_moves_keep_the_offset_inside_the_pixel_and_the_support(name):
    f = filters.make(name)
    offsets = generate("best-candidate", 256, seed=3)
    spread = placement.spread(f, offsets)
    moves = spread - offsets
    assert np.allclose(moves, np.round(moves), rtol=0, atol=1e-9)
    assert np.allclose(np.mod(spread, 1.0), offsets)  # the splat sees the pattern's own offsets
    assert np.all(np.abs(spread - 0.5) <= f.radius + 1e-9)  # a move never leaves the support
    assert np.array_equal(moves[0], [0, 0])  # subpass 0: Cycles' sample 0, for Depth
    if f.radius > 0.5:
        assert np.any(moves != 0)
    else:
        assert not np.any(moves)


def test_every_filter_keeps_subpass_zero_in_its_pixel():
    """Wherever the pattern's first offset falls, v_0 = 0.5 draws no move."""
    u = np.linspace(0.0, 1.0, 2001, endpoint=False)
    for name in FILTERS:
        f = filters.make(name)
        for x in u:
            assert not placement.shifts(f, np.array([[x, 1.0 - x - 1e-9 if x > 0 else 0.0]])).any(), (name, x)


def _filtered_cosine(f, omega):
    """int g(x) cos(omega x) dx / int g(x) dx, by fine quadrature."""
    x = np.linspace(-f.radius, f.radius, 200001)
    g = f.evaluate(x)
    return float(np.sum(g * np.cos(omega * x)) / np.sum(g))


@pytest.mark.parametrize("name, tolerance", [("cycles-blackman-harris", 0.05), ("gaussian", 0.05), ("mitchell", 0.05),
                                             ("lanczos", 0.3)])
def test_own_pixel_mean_converges_to_the_filter_not_the_box(name, tolerance):
    """The own-pixel weighted mean of cos(w x) cos(w y) at the pixel centre converges to the
    filter's integral (negative lobes by signed weights), not to the box's.  ``tolerance``: of
    the filter's distance from the box, at 4096 subpasses; Lanczos' signed weights are the
    noisiest (0.86 to 0.87 of 0.863 with 40000 random offsets)."""
    f = filters.make(name)
    omega = 2.2  # about a third of the Nyquist frequency: the filters differ clearly here
    offsets = placement.spread(f, generate("best-candidate", 4096, seed=1))
    w = np.array([placement.own_weights(f, o) for o in offsets])
    d = offsets - 0.5
    values = np.cos(omega * d[:, 0]) * np.cos(omega * d[:, 1])
    estimate = float(np.sum(w * values) / np.sum(w))
    exact = _filtered_cosine(f, omega) ** 2
    box = _filtered_cosine(filters.make("box"), omega) ** 2
    assert abs(estimate - exact) < tolerance * abs(exact - box), (estimate, exact, box)
    assert np.ptp(np.abs(w)) < 0.6 * np.abs(w).max()  # near-equal weights: little variance lost


def _scene(x, y):
    """A smooth, detailed image of continuous position (pixels): what Cycles would sample."""
    return np.stack([0.5 + 0.4 * np.sin(0.9 * x) * np.cos(0.7 * y), 0.3 + 0.01 * x, 0.2 + 0.02 * y,
                     np.ones_like(x)], -1).astype(np.float32)


def _render(offset, h, w):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return _scene(xx + offset[0], yy + offset[1])


@pytest.mark.parametrize("name", ["cycles-blackman-harris", "mitchell"])
def test_a_moved_subpass_splats_where_an_unmoved_one_would(name):
    """Away from the frame's edge, a film fed filter-placed subpasses holds the same sums as one fed
    the same samples unmoved: the moves only say which render pixel took which sample."""
    f = filters.make(name)
    h, w = 20, 28
    geometry = FilmGeometry.whole_frame(w, h)
    offsets = generate("best-candidate", 16, seed=5)
    spread = placement.spread(f, offsets)
    moved, still = Film(geometry, f), Film(geometry, f)
    # The unmoved film sees a wider render (a margin of pixels) cut back to the frame: the same
    # sample positions q + o_k, with every pixel's neighbours present.
    for k, (o, s) in enumerate(zip(offsets, spread)):
        moved.add(SubpassSample(k, tuple(s), geometry.rect, _render(s, h, w)))
        still.add(SubpassSample(k, tuple(o), geometry.rect, _render(o, h, w)))
    m = placement.max_shift(f) + int(math.ceil(f.radius)) + 1
    a = moved.result().pixels[m:h - m, m:w - m]
    b = still.result().pixels[m:h - m, m:w - m]
    assert np.allclose(a, b, atol=2e-6, rtol=0)
    assert np.isfinite(moved.result().pixels).all()


def _denoise_input(f, offsets, h, w, noise=None):
    sensor = denoising.DenoiseInput("ViewLayer", f)
    rng = np.random.default_rng(0)
    for k, o in enumerate(offsets):
        image = _render(o, h, w)
        if noise:
            image[..., :3] += rng.normal(0, noise, image[..., :3].shape).astype(np.float32)
        planes = {n: np.full((h, w), 0.5, np.float32) for n in denoising.DenoiseInput.NAMES}
        sensor.add(SubpassSample(k, tuple(o), (0, 0, w, h), image, planes))
    return sensor


def test_the_denoiser_input_is_each_pixels_own_samples_filtered():
    f = filters.make("cycles-blackman-harris")
    h, w = 6, 8
    offsets = placement.spread(f, generate("best-candidate", 1024, seed=2))
    sensor = _denoise_input(f, offsets, h, w)
    got = sensor.result()
    assert got.shape == (h, w, 10)
    # Exact filtered value of the smooth image at each pixel centre, by quadrature.
    x = np.linspace(-f.radius, f.radius, 601)
    g = f.evaluate(x)
    gx, gy = np.meshgrid(g, g)
    weights = gx * gy / (gx * gy).sum()
    dx, dy = np.meshgrid(x, x)
    for q in ((2, 3), (4, 1)):
        exact = (weights[..., None] * _scene(q[1] + 0.5 + dx, q[0] + 0.5 + dy)).sum(axis=(0, 1))
        assert np.allclose(got[q][:4], exact, atol=4e-3)
    # Halves: A from even k, B from odd; their weights add up to the whole.
    a, b = sensor.result(0), sensor.result(1)
    assert sensor.counts == [512, 512]
    assert np.allclose((a + b) / 2, got, atol=5e-3)
    assert not np.allclose(a, b, atol=1e-6)


def test_a_rejected_sample_leaves_its_pixel_alone():
    f = filters.make("gaussian")
    sensor = denoising.DenoiseInput("ViewLayer", f)
    offsets = placement.spread(f, generate("best-candidate", 8, seed=0))
    for k, o in enumerate(offsets):
        image = np.full((4, 5, 4), 0.25, np.float32)
        if k == 3:
            image[1, 2, 0] = np.inf
        planes = {n: np.full((4, 5), 0.5, np.float32) for n in denoising.DenoiseInput.NAMES}
        sensor.add(SubpassSample(k, tuple(o), (0, 0, 5, 4), image, planes))
    assert np.allclose(sensor.result()[..., :4], 0.25)


def test_a_subpass_without_denoising_data_is_named():
    sensor = denoising.DenoiseInput("Layer 2", filters.make("gaussian"))
    with pytest.raises(ValueError, match="subpass 0 has no .*Denoising Albedo.*'Layer 2'"):
        sensor.add(SubpassSample(0, (0.5, 0.5), (0, 0, 2, 2), np.zeros((2, 2, 4), np.float32), {}))


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.random((h, w, 3))
    return np.repeat(np.repeat(t[::4, ::4], 4, 0), 4, 1)[:h, :w] * 0.8 + 0.1


def test_ensemble_trusts_a_denoiser_that_removes_noise():
    h, w = 40, 48
    truth = np.full((h, w, 3), 0.4)
    rng = np.random.default_rng(1)
    halves = [truth + rng.normal(0, 0.1, truth.shape) for _ in range(2)]
    den = [truth + rng.normal(0, 0.01, truth.shape) for _ in range(2)]
    weights = denoising.ensemble_weights(den, halves, halves)
    assert weights.shape == (h, w) and weights.dtype == np.float32
    assert weights.mean() > 0.9


def test_ensemble_keeps_the_reconstruction_where_the_denoiser_blurs():
    from addon.core.adaptive.estimate import smooth
    from addon.core.error import gaussian_taps

    h, w = 40, 48
    truth = _texture(h, w)
    rng = np.random.default_rng(2)
    halves = [truth + rng.normal(0, 0.01, truth.shape) for _ in range(2)]
    blurred = smooth(truth, gaussian_taps(2.0))
    weights = denoising.ensemble_weights([blurred, blurred], halves, halves)
    assert weights.mean() < 0.1
    out = denoising.blend(np.concatenate([halves[0], np.ones((h, w, 1))], -1),
                          np.concatenate([blurred, np.zeros((h, w, 1))], -1), weights)
    assert np.array_equal(out[..., 3], np.ones((h, w), np.float32))  # alpha from the reconstruction
    assert np.sqrt(np.mean((out[..., :3] - truth) ** 2)) < 0.5 * np.sqrt(np.mean((blurred - truth) ** 2))


def test_bad_placement_is_named():
    with pytest.raises(ValueError, match="placement='tile' is not a placement"):
        placement.check_placement("tile")
    with pytest.raises(ValueError, match=r"starts from offsets in \[0, 1\)"):
        placement.shifts(filters.make("gaussian"), np.array([[1.2, 0.3]]))
    from addon.core.settings import SamplingSettings

    with pytest.raises(ValueError, match="'tile'"):
        SamplingSettings(placement="tile")
    st = SamplingSettings(placement="filter", filter="mitchell", subpasses=8)
    assert st.reach() == 2.0 + 2
    assert st.to_metadata()["placement"] == "filter"
    assert "placement" not in SamplingSettings().to_metadata()
    assert np.allclose(np.mod(st.offsets(), 1.0), SamplingSettings(filter="mitchell", subpasses=8).offsets())
