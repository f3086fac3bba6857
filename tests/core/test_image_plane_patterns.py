"""Image-plane (per-pixel) patterns and the per-pixel reconstruction: pure NumPy, no Blender."""
import numpy as np
import pytest

from addon.core import image_plane_patterns as ip
from addon.core.filters import make
from addon.core.reconstruct import Accumulator
from addon.core.reconstruct_per_pixel import PerPixelAccumulator, reference_per_pixel


def _hex(k):
    return np.sqrt(2.0 / (np.sqrt(3.0) * k))


@pytest.mark.parametrize("name", ip.IMAGE_PLANE_PATTERNS)
def test_tile_contract(name):
    t = ip.make_tile(name, 3, tile=8, seed=5)
    assert t.shape == (3, 8, 8, 2)
    assert np.all((t >= 0) & (t < 1))
    assert np.array_equal(t, ip.make_tile(name, 3, tile=8, seed=5))  # same seed, same bits


@pytest.mark.parametrize("name", ["best-candidate", "poisson-disk"])
def test_spacing_beats_jitter_and_is_progressive(name):
    k = 4
    tile = ip.make_tile(name, k, tile=16, seed=1)
    jit = ip.make_tile("jittered", k, tile=16, seed=1)
    rho = ip.min_spacing(tile, toroidal_tile=16) / _hex(k)
    assert rho > 0.35
    assert rho > 5 * ip.min_spacing(jit, toroidal_tile=16) / _hex(k)
    # Every prefix of rounds is itself a well-spaced pattern (progressive).
    for j in (1, 2):
        assert ip.min_spacing(tile[:j], toroidal_tile=16) / _hex(j) > 0.3


def test_repetition_is_broken_by_shifts_and_tile_choice():
    plain = ip.pixel_offsets("best-candidate", 64, 64, 2, seed=0, tile=16, tiles=1, shift=False)
    mixed = ip.pixel_offsets("best-candidate", 64, 64, 2, seed=0, tile=16)
    assert ip.repetition_peak(plain, 16) > 1e3
    assert ip.repetition_peak(mixed, 16) < 10


def test_pixel_offsets_shape_and_errors():
    o = ip.pixel_offsets("poisson-disk", 20, 12, 2, seed=3, tile=8)
    assert o.shape == (2, 12, 20, 2)
    with pytest.raises(ValueError, match="'nope'"):
        ip.make_tile("nope", 1)
    with pytest.raises(ValueError, match="tile=7"):
        ip.make_tile("best-candidate", 1, tile=7)
    with pytest.raises(ValueError, match="k=0"):
        ip.make_tile("best-candidate", 0)


@pytest.mark.parametrize("filt", ["mitchell", "gaussian", "box", "lanczos"])
def test_constant_offsets_equal_accumulator(filt):
    rng = np.random.default_rng(0)
    H, W, C = 9, 11, 3
    f = make(filt)
    acc, per = Accumulator(H, W, C, f), PerPixelAccumulator(H, W, C, f)
    for o in rng.random((3, 2)):
        img = rng.random((H, W, C)).astype(np.float32)
        acc.add(img, tuple(o))
        per.add(img, np.broadcast_to(o, (H, W, 2)))
    a, b = acc.result(np.float64), per.result(np.float64)
    assert np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-3)) < 1e-12


@pytest.mark.parametrize("band_rows", [None, 1, 3])
@pytest.mark.parametrize("filt", ["mitchell", "triangle", "gaussian"])
def test_matches_brute_force(filt, band_rows, monkeypatch):
    # band_rows: the taps run band by band (for the cache); bands of 1 and 3 rows cross every
    # kind of band edge a 7-row frame has.
    rng = np.random.default_rng(1)
    H, W, C = 7, 8, 2
    f = make(filt)
    if band_rows is not None:
        monkeypatch.setattr(PerPixelAccumulator, "_BAND_BYTES", 8 * W * (C + 1) * band_rows)
    per = PerPixelAccumulator(H, W, C, f)
    slots = []
    for _ in range(3):
        img, off = rng.random((H, W, C)), rng.random((H, W, 2))
        per.add(img, off)
        slots.append((img, off))
    ref, wsum = reference_per_pixel(H, W, C, f, slots)
    assert np.allclose(per.result(np.float64), ref, rtol=1e-12, atol=1e-12)
    assert np.allclose(per.weight_sum(), wsum, rtol=1e-12)


def test_constant_image_stays_constant_and_nan_is_rejected():
    H, W = 6, 7
    per = PerPixelAccumulator(H, W, 1, "mitchell")
    offs = ip.pixel_offsets("best-candidate", W, H, 4, seed=2, tile=4)
    for k in range(4):
        img = np.full((H, W, 1), 2.5, np.float32)
        if k == 0:
            img[3, 3] = np.nan
        per.add(img, offs[k])
    out = per.result(np.float64)
    assert per.nonfinite_count == 1
    assert np.allclose(out, 2.5, rtol=1e-12)
    with pytest.raises(ValueError, match="offsets"):
        per.add(np.zeros((H, W, 1)), np.ones((H, W, 2)))


def test_tiled_offsets_index_reproduces_the_rolled_tiles():
    # The index form must give exactly the dense map that rolling each tile by its shift gives
    # (the renderer's OSL camera and the accumulator use the index form).
    t = ip.tiled_offsets("poisson-disk", 37, 21, 3, seed=5, tile=8, tiles=3)
    dense = np.asarray(t)
    assert dense.shape == t.shape == (3, 21, 37, 2)
    T = 8
    for ty in range(t.choice.shape[0]):
        for tx in range(t.choice.shape[1]):
            sx, sy = t.shift[ty, tx]
            rolled = np.roll(t.bank[t.choice[ty, tx]], (sy, sx), axis=(1, 2))
            want = rolled[:, :min(T, 21 - ty * T), :min(T, 37 - tx * T)]
            got = dense[:, ty * T:(ty + 1) * T, tx * T:(tx + 1) * T]
            assert np.array_equal(got, want)
    assert np.array_equal(t[2], dense[2]) and np.array_equal(t[-1], dense[2])
    with pytest.raises(IndexError):
        t[3]


@pytest.mark.parametrize("filt", ["mitchell", "cycles-blackman-harris", "lanczos"])
def test_indexed_add_equals_dense_add(filt):
    rng = np.random.default_rng(4)
    H, W, C = 20, 26, 4
    t = ip.tiled_offsets("best-candidate", W, H, 3, seed=1, tile=4, tiles=2)
    a = PerPixelAccumulator(H, W, C, filt, alpha_channel=3)
    b = PerPixelAccumulator(H, W, C, filt, alpha_channel=3)
    for k in range(3):
        img = rng.random((H, W, C)).astype(np.float32)
        if k == 1:
            img[5, 7, 0] = np.inf
        a.add(img, t.table(k), index=t.index_map())
        b.add(img, t[k])
    assert np.array_equal(a.result(np.float64), b.result(np.float64))
    assert a.nonfinite_count == b.nonfinite_count == 1


def test_indexed_add_rejects_bad_tables():
    per = PerPixelAccumulator(4, 5, 1, "gaussian")
    img = np.zeros((4, 5, 1))
    with pytest.raises(ValueError, match=r"offset table shape \(3,\)"):
        per.add(img, np.zeros(3), index=np.zeros((4, 5), int))
    with pytest.raises(ValueError, match="found 1.0"):
        per.add(img, np.ones((2, 2)), index=np.zeros((4, 5), int))
    with pytest.raises(ValueError, match=r"index values must lie in \[0, 2\); found 2"):
        per.add(img, np.zeros((2, 2)), index=np.full((4, 5), 2))
    with pytest.raises(ValueError, match="integer array of shape"):
        per.add(img, np.zeros((2, 2)), index=np.zeros((4, 5)))


def test_default_tile_follows_pbrt_rule():
    # About 4096 points per tile: 64 / sqrt(k) pixels a side, even.
    assert [ip.default_tile(k) for k in (1, 4, 16, 64, 256)] == [64, 32, 16, 8, 4]
    assert all(ip.default_tile(k) % 2 == 0 for k in range(1, 300))
    t = ip.tiled_offsets("best-candidate", 20, 10, 16, seed=0)
    assert t.tile == 16 and t.bank.shape == (ip.DEFAULT_TILES, 16, 16, 16, 2)
    with pytest.raises(ValueError, match="k=0"):
        ip.default_tile(0)


def test_tile_bank_comes_from_the_pattern_cache(tmp_path, monkeypatch):
    first = ip.tiled_offsets("best-candidate", 20, 12, 4, seed=7, tile=8, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("image-plane-best-candidate_s7_*array.npy"))) == 1

    def boom(*a, **k):
        raise AssertionError("make_tile called although the bank is cached")

    monkeypatch.setattr(ip, "make_tile", boom)
    again = ip.tiled_offsets("best-candidate", 20, 12, 4, seed=7, tile=8, cache_dir=tmp_path)
    assert np.array_equal(np.asarray(again), np.asarray(first))
    # Another image size reuses the bank (the layout is drawn separately).
    other = ip.tiled_offsets("best-candidate", 40, 30, 4, seed=7, tile=8, cache_dir=tmp_path)
    assert np.array_equal(other.bank, first.bank)
    monkeypatch.undo()
    fresh = ip.tiled_offsets("best-candidate", 20, 12, 4, seed=7, tile=8, cache=False)
    assert np.array_equal(np.asarray(fresh), np.asarray(first))  # the cache changes nothing
    # A damaged file is regenerated, not trusted.
    path = next(tmp_path.glob("*array.npy"))
    path.write_bytes(path.read_bytes()[:-8] + b"\0" * 8)
    repaired = ip.tiled_offsets("best-candidate", 20, 12, 4, seed=7, tile=8, cache_dir=tmp_path)
    assert np.array_equal(repaired.bank, first.bank)
    with pytest.raises(ValueError, match="'grid' is not an image-plane pattern"):
        ip.tiled_offsets("grid", 20, 12, 4, seed=7)
