"""The error-aware film (core/error.py): halves, the Error pass and the per-pixel support.

Synthetic subpasses with a known truth: the same image for every subpass (the halves agree),
independent Gaussian noise (the error is known), and an HDR emitter beside a dim, noisy floor.
"""
from __future__ import annotations

import numpy as np
import pytest

from addon.core import error, filters, patterns
from addon.core.film import Film, FilmError, FilmGeometry, SubpassSample
from addon.core.settings import SamplingSettings

W, H, K = 48, 40, 16
GEOMETRY = FilmGeometry.whole_frame(W, H)
OFFSETS = patterns.generate("best-candidate", K, seed=0)


def film_of(images, support="fixed", error_pass=True, filter_name="cycles-blackman-harris", negative="range"):
    film = Film(GEOMETRY, filters.make(filter_name), negative, support=support, error_pass=error_pass)
    for k, image in enumerate(images):
        film.add(SubpassSample(k, tuple(OFFSETS[k]), GEOMETRY.rect, image))
    return film


def rgba(rgb):
    return np.concatenate([rgb, np.ones(rgb.shape[:2] + (1,))], axis=2).astype(np.float32)


def checker(size=4):
    """A noise-free checker card whose squares are whole pixels: every subpass sees the same."""
    y, x = np.mgrid[0:H, 0:W]
    on = ((x // size + y // size) % 2).astype(np.float64)
    return rgba(np.stack([0.05 + 0.8 * on, 0.1 + 0.5 * on, 0.9 - 0.7 * on], axis=2))


def noisy(sigma, seed=1, base=0.3):
    rng = np.random.default_rng(seed)
    return [rgba(base + sigma * rng.standard_normal((H, W, 3))) for _ in range(K)]


@pytest.mark.parametrize("filter_name", ["cycles-blackman-harris", "mitchell", "gaussian"])
@pytest.mark.parametrize("name", ["checker card", "flat sky"])
def test_where_the_halves_agree_auto_is_the_plain_reconstruction_bit_for_bit(name, filter_name):
    image = checker() if name == "checker card" else rgba(np.full((H, W, 3), 0.37))
    plain = film_of([image] * K, "fixed", False, filter_name).result()
    auto = film_of([image] * K, "auto", True, filter_name).result()
    assert auto.pixels.tobytes() == plain.pixels.tobytes()
    assert auto.support_share == 0.0 and not auto.selection.any()
    if name == "flat sky":  # the only error left is the float32 rounding of the half sums
        assert auto.estimated_rmse < 1e-6
    else:  # at the squares' edges the halves' offsets weigh the neighbours differently
        assert 0 < auto.estimated_rmse < 0.1


@pytest.mark.parametrize("negative", ["keep", "clamp", "compress", "range"])
def test_the_error_pass_predicts_the_error_of_iid_noise(negative):
    """For independent subpasses, Var(full) = Var(half) / 2; the estimate applies kappa on top.
    Under every negative policy: 'compress' keeps half B's own sums, the others derive them."""
    sigma = 0.05
    res = film_of(noisy(sigma), "fixed", negative=negative).result()
    truth = film_of([rgba(np.full((H, W, 3), 0.3))] * K, "fixed", False).result().pixels
    measured = float(np.sqrt(np.mean((res.pixels[..., :3].astype(float) - truth[..., :3]) ** 2)))
    ratio = res.estimated_rmse / measured
    assert ratio == pytest.approx(np.sqrt(error.stratification(K)), rel=0.15), (res.estimated_rmse, measured)
    e = np.stack([res.passes[f"ViewLayer.Error.{c}"] for c in "RGB"], axis=-1)
    assert e.shape == (H, W, 3) and e.dtype == np.float32 and np.isfinite(e).all()
    assert "Error" in res.pass_names


def test_auto_widens_the_support_where_only_noise_is_and_lowers_the_error():
    truth = film_of([rgba(np.full((H, W, 3), 0.3))] * K, "fixed", False).result().pixels[..., :3]
    plain = film_of(noisy(0.05), "fixed").result()
    auto = film_of(noisy(0.05), "auto").result()

    def rmse(p):
        return float(np.sqrt(np.mean((p[..., :3].astype(float) - truth) ** 2)))

    assert auto.support_share > 0.9
    assert rmse(auto.pixels) < 0.6 * rmse(plain.pixels)
    assert auto.estimated_rmse < plain.estimated_rmse
    # Alpha stays the plain reconstruction's.
    assert auto.pixels[..., 3].tobytes() == plain.pixels[..., 3].tobytes()


def test_an_hdr_emitter_stays_sharp_beside_a_noisy_dim_floor():
    rng = np.random.default_rng(3)
    images = []
    for _ in range(K):
        rgb = 1e-2 * (1 + 0.5 * rng.standard_normal((H, W, 3)))
        rgb[16:24, 20:28] = 1e6
        images.append(rgba(rgb))
    plain = film_of(images, "fixed").result()
    auto = film_of(images, "auto").result()
    ring = np.zeros((H, W), bool)
    ring[12:28, 16:32] = True
    ring[14:26, 18:30] = False  # pixels 2-4 px from the emitter: a widened support would leak it there
    assert np.all(auto.pixels[ring, :3] <= plain.pixels[ring, :3] * 1.01 + 1e-3)
    inside = auto.pixels[18:22, 22:26, :3]
    assert np.array_equal(inside, plain.pixels[18:22, 22:26, :3])
    far = np.ones((H, W), bool)
    far[8:32, 12:36] = False
    assert auto.selection[far].mean() > 0.5  # the floor's noise still gets the wider support
    assert np.isfinite(auto.pixels).all() and np.isfinite(auto.passes["ViewLayer.Error.R"]).all()


def test_nonfinite_samples_are_rejected_as_the_accumulator_rejects_them():
    images = noisy(0.05)
    images[3] = images[3].copy()
    images[3][5, 7, 0] = np.nan
    images[6] = images[6].copy()
    images[6][9, 9, :3] = np.inf
    res = film_of(images, "auto").result()
    assert res.stats["nonfinite_samples"] == 2
    assert np.isfinite(res.pixels).all()
    assert all(np.isfinite(res.passes[f"ViewLayer.Error.{c}"]).all() for c in "RGB")


def test_the_halves_cost_little_memory_beside_the_film():
    film = film_of(noisy(0.05)[:4], "auto")
    acc = film.combined
    film_bytes = sum(a.nbytes for a in (acc._num, getattr(acc, "_lo", np.empty(0)), getattr(acc, "_hi", np.empty(0)),
                                        getattr(acc, "_box", np.empty(0))))
    assert film.halves.nbytes() <= 0.5 * film_bytes
    # Under 'keep' with a filter without negative lobes, the film is its numerator alone.
    keep = film_of(noisy(0.05)[:4], "auto", filter_name="cycles-blackman-harris", negative="keep")
    assert keep.halves.nbytes() <= 0.5 * keep.combined._num.nbytes
    # Under 'compress' half B keeps its own sums (the film's are of compressed values).
    assert film_of(noisy(0.05)[:4], "auto", negative="compress").halves.b is not None


@pytest.mark.parametrize("kw,message", [
    (dict(subpasses=3, error_pass=True), "Error pass \\(--error-pass\\) needs at least 4 subpasses"),
    (dict(subpasses=2, support="auto"), "support 'auto' \\(--support auto\\) needs at least 4 subpasses"),
    (dict(subpasses=2, support="auto", error_pass=True), "subpasses=2"),
    (dict(support="wide"), "support='wide' is not a support"),
])
def test_bad_requests_name_the_value(kw, message):
    with pytest.raises(ValueError, match=message):
        SamplingSettings(**kw)


def test_a_film_with_too_few_subpasses_in_a_half_says_how_many():
    film = film_of(noisy(0.05)[:3], "auto")
    with pytest.raises(FilmError, match="two subpasses in each half; the film has 2 and 1"):
        film.result()
    with pytest.raises(FilmError, match="'sometimes' is not a support"):
        Film(GEOMETRY, filters.make("box"), support="sometimes")


def test_the_bank_widens_the_filter_and_starts_with_it():
    bank = error.SupportBank(filters.make("cycles-blackman-harris"))
    assert len(bank) == len(error.BANK_SCALES) and bank.taps[0] is None
    widths = [float(np.sqrt((t * (np.arange(len(t)) - len(t) // 2) ** 2).sum())) for t in bank.taps[1:]]
    assert widths == sorted(widths) and widths[0] > 0
    image = np.random.default_rng(0).random((H, W, 3))
    assert bank.member(image, 0) is image
    with pytest.raises(error.ErrorSetupError, match="must start at 1.0"):
        error.SupportBank(filters.make("box"), (1.5, 2.0))


def test_the_stratification_correction_follows_the_measured_table():
    table = dict(error.STRATIFICATION)
    for k, v in table.items():
        assert error.stratification(k) == pytest.approx(v)
    assert error.stratification(2) == table[4] and error.stratification(4096) == table[64]
    assert table[16] >= error.stratification(24) >= table[32]


def test_the_result_line_names_the_estimate():
    assert error.summary({"estimated_rmse": 0.0123, "support_widened": 0.5}) == \
        ", estimated RMSE 0.0123, wider support in 50% of pixels"
    assert error.summary({}) == ""


@pytest.mark.parametrize("filter_name", sorted(filters.FILTERS))
def test_stress_every_filter_with_hdr_edges_and_rejected_samples(filter_name):
    """Every filter, a 1e6 emitter beside a 1e-2 floor, NaN and Inf samples, floating-point
    errors raised: finite output, the emitter's dark neighbours stay dark and its footprint keeps
    its size (its edge pixels, whose halves disagree several times over, may move within that)."""
    rng = np.random.default_rng(sorted(filters.FILTERS).index(filter_name))
    images = []
    for k in range(K):
        rgb = 1e-2 * (1 + 0.5 * rng.standard_normal((H, W, 3)))
        rgb[16:24, 20:28] = 1e6
        rgb[rng.integers(H), rng.integers(W), rng.integers(3)] = (np.nan, np.inf, -np.inf)[k % 3]
        images.append(rgba(rgb))
    with np.errstate(over="raise", divide="raise", invalid="raise"):
        plain = film_of(images, "fixed", False, filter_name).result()
        auto = film_of(images, "auto", True, filter_name).result()
    assert np.isfinite(auto.pixels).all() and np.isfinite(auto.passes["ViewLayer.Error.G"]).all()
    dark = plain.pixels[..., :3] < 1.0
    leaked = dark & (auto.pixels[..., :3] > 2 * np.maximum(plain.pixels[..., :3], 0) + 0.05)
    assert not leaked.any(), int(leaked.sum())
    for level in (1e2, 1e4):
        assert np.count_nonzero(auto.pixels[..., 0] > level) == np.count_nonzero(plain.pixels[..., 0] > level)


def test_a_noise_free_film_keeps_the_filter_under_auto():
    """The noise probe's verdict: there the halves differ only by where their offsets fall."""
    plain = film_of(noisy(0.05), "fixed").result()
    film = film_of(noisy(0.05), "auto")
    film.noise_free = True
    auto = film.result()
    assert auto.pixels.tobytes() == plain.pixels.tobytes() and auto.support_share == 0.0
    assert auto.estimated_rmse == pytest.approx(plain.estimated_rmse)
