"""The film's per-pixel kind: the OSL camera's slots enter through Film.add like any sample."""
from __future__ import annotations

import numpy as np
import pytest

from addon.core.film import Film, FilmError, FilmGeometry, PassLayout, SubpassSample
from addon.core.filters import make as make_filter
from addon.core.reconstruct_per_pixel import PerPixelAccumulator


def _slots(h, w, k, seed=3):
    rng = np.random.default_rng(seed)
    return [(rng.random((h, w, 4)).astype(np.float32), rng.random((h, w, 2))) for _ in range(k)]


@pytest.mark.parametrize("name", ["box", "gaussian", "mitchell", "lanczos"])
def test_a_per_pixel_film_is_its_accumulator_bit_for_bit(name):
    h, w = 12, 16
    f = make_filter(name)
    film = Film(FilmGeometry.whole_frame(w, h), f, "keep", per_pixel=True)
    acc = PerPixelAccumulator(h, w, 4, f, "keep", alpha_channel=3)
    table = np.array([[0.1, 0.2], [0.7, 0.4], [0.5, 0.9]])
    index = np.arange(h * w).reshape(h, w) % 3
    for k, (image, offsets) in enumerate(_slots(h, w, 4)):
        if k % 2:  # a dense map, then a table with an index
            film.add(SubpassSample(k, offsets, (0, 0, w, h), image))
            acc.add(image, offsets)
        else:
            film.add(SubpassSample(k, table, (0, 0, w, h), image, index=index))
            acc.add(image, table, index=index)
    result = film.result()
    assert np.array_equal(result.pixels, acc.result()) and result.pixels.std() > 0
    assert result.stats["uncovered_pixels"] == acc.uncovered_count and film.added == [0, 1, 2, 3]


def test_a_per_pixel_film_refuses_passes_halves_and_a_wrong_slot():
    g, f = FilmGeometry.whole_frame(8, 6), make_filter("gaussian")
    with pytest.raises(FilmError, match="per-pixel film reconstructs Combined only"):
        Film(g, f, per_pixel=True, error_pass=True)
    with pytest.raises(FilmError, match="per-pixel film reconstructs Combined only"):
        Film(g, f, per_pixel=True, passes=PassLayout("ViewLayer"))
    film = Film(g, f, per_pixel=True)
    with pytest.raises(FilmError, match=r"subpass 0 is \(6, 7, 4\), the film needs \(6, 8, 4\)"):
        film.add(SubpassSample(0, np.full((6, 7, 2), 0.5), (0, 0, 8, 6), np.zeros((6, 7, 4), np.float32)))
