"""kit.metrics: the scripts' error measures, on small arrays with known answers."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

from kit import metrics  # noqa: E402


def images():
    rng = np.random.default_rng(1)
    ref = rng.uniform(0.2, 1.0, (12, 16, 4)).astype(np.float32)
    test = ref.copy()
    test[..., :3] += 0.1
    test[..., 3] = 5.0  # alpha is not an error
    return test, ref


def test_rmse_max_and_relative_errors():
    test, ref = images()
    assert metrics.rmse(test, ref) == pytest.approx(0.1, rel=1e-5)
    assert metrics.max_error(test, ref) == pytest.approx(0.1, rel=1e-5)
    assert metrics.relative_rmse(test, ref) == pytest.approx(0.1 / np.abs(ref[..., :3]).mean(), rel=1e-5)
    r = ref[..., :3].astype(np.float64)
    expected = np.mean(0.1 ** 2 / (r ** 2 + metrics.RELMSE_EPS))
    assert metrics.relmse(test, ref) == pytest.approx(expected, rel=1e-5)
    assert math.isnan(metrics.relative_rmse(test, np.zeros_like(ref)))
    assert metrics.rmse(ref, ref) == 0.0


def test_errors_computes_the_asked_measures_in_order():
    test, ref = images()
    names = ("max_error", "rmse", "relative_rmse", "relmse")
    got = metrics.errors(test, ref, names)
    assert list(got) == list(names)
    assert got == {"max_error": metrics.max_error(test, ref), "rmse": metrics.rmse(test, ref),
                   "relative_rmse": metrics.relative_rmse(test, ref), "relmse": metrics.relmse(test, ref)}
    with pytest.raises(KeyError, match="nope"):
        metrics.errors(test, ref, ("rmse", "nope"))


def test_compressed_rmse_is_bounded_by_a_firefly():
    ref = np.zeros((4, 4, 3))
    test = ref.copy()
    test[0, 0] = 1e6
    assert metrics.rmse(test, ref) > 1e5
    assert 0 < metrics.rmse_compressed(test, ref) <= 1.0


def test_error_luminance_weighs_rgb_to_one():
    test, ref = np.ones((3, 5, 4)), np.zeros((3, 5, 4))
    assert metrics.error_luminance(test, ref) == pytest.approx(np.ones((3, 5)))


def aliased_and_noise(h=48, w=64):
    y, x = np.mgrid[0:h, 0:w]
    moire = np.sin(2 * np.pi * (0.31 * x + 0.12 * y))
    noise = np.random.default_rng(2).normal(0, 1, (h, w))
    return moire, noise


def test_spectrum_peak_tells_aliasing_from_noise():
    moire, noise = aliased_and_noise()
    assert metrics.spectrum_peak_db(moire) > 40.0
    assert 3.0 < metrics.spectrum_peak_db(noise) < 20.0
    assert metrics.spectrum_peak_db(np.zeros((8, 8))) is None
    assert metrics.spectrum_peak_db(np.ones((3, 3))) is None  # too small to say
    assert metrics.errors(np.dstack([moire] * 3), np.zeros((48, 64, 3)), ("error_peak_db",))["error_peak_db"] \
        == pytest.approx(metrics.spectrum_peak_db(moire))


def test_aliasing_peak_tells_aliasing_from_noise():
    moire, noise = aliased_and_noise()
    assert metrics.aliasing_peak(moire) > 100 * metrics.aliasing_peak(noise)
    assert metrics.aliasing_peak(noise) < 30


def test_flip():
    if not metrics.flip_available():
        assert metrics.flip(np.zeros((4, 4, 3)), np.zeros((4, 4, 3))) is None
        pytest.skip("flip-evaluator is not installed")
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 1, (16, 16, 3)).astype(np.float32)
    assert metrics.flip(a, a) == pytest.approx(0.0, abs=1e-6)
    assert 0.0 < metrics.flip(1 - a, a) <= 1.0
    assert metrics.flip(a[:1], a[:1]) is None  # one row: nothing to compare
