"""EXR I/O and the subpass cache (pure Python + OpenEXR, no Blender)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from addon.core import exr_io
from addon.core.camera_shift import effective_resolution, fit_size, offset_to_shift, pixel_shift
from addon.core.subpass_cache import CacheError, SubpassCache


def test_exr_round_trip_keeps_pixels_channel_order_and_metadata(tmp_path):
    rng = np.random.default_rng(0)
    pixels = rng.normal(size=(5, 7, 4)).astype(np.float32) * 1e6
    path = exr_io.write_exr(tmp_path / "a.exr", pixels, metadata={"filter": "mitchell", "k": 16})
    back, names, meta = exr_io.read_exr(path)
    assert names == ("R", "G", "B", "A")
    assert np.array_equal(back, pixels)
    assert meta == {"filter": "mitchell", "k": 16}
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]  # no temp file left


def test_exr_errors_name_the_file(tmp_path):
    with pytest.raises(exr_io.ExrError, match="does not exist"):
        exr_io.read_exr(tmp_path / "missing.exr")
    bad = tmp_path / "bad.exr"
    bad.write_bytes(b"not an exr at all")
    with pytest.raises(exr_io.ExrError, match="not an OpenEXR"):
        exr_io.read_exr(bad)
    with pytest.raises(exr_io.ExrError, match="does not exist"):
        exr_io.write_exr(tmp_path / "no" / "x.exr", np.zeros((2, 2, 4), np.float32))
    with pytest.raises(exr_io.ExrError, match="do not match"):
        exr_io.write_exr(tmp_path / "x.exr", np.zeros((2, 2, 3), np.float32))


def test_truncated_exr_is_a_clear_error(tmp_path):
    path = exr_io.write_exr(tmp_path / "t.exr", np.ones((64, 64, 4), np.float32))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(exr_io.ExrError, match="t.exr"):
        exr_io.read_exr(path)


# -- camera shift maths ----------------------------------------------------------------------
def test_square_pixels_shift_is_offset_over_the_larger_side():
    assert pixel_shift(1.0, 0.0, 640, 480) == (1 / 640, 0.0)
    assert pixel_shift(0.0, 1.0, 480, 640) == (0.0, 1 / 640)
    # y-down pattern offsets: a sample below the centre is a negative (downward) Blender shift.
    sx, sy = offset_to_shift((0.75, 0.75), 100, 50)
    assert sx == pytest.approx(0.25 / 100) and sy == pytest.approx(-0.25 / 100)


def test_fit_size_follows_sensor_fit_and_pixel_aspect():
    assert fit_size(100, 50, 1, 1, "AUTO") == 100
    assert fit_size(100, 50, 1, 3, "AUTO") == 150  # aspect-scaled height wins
    assert fit_size(100, 50, 1, 1, "VERTICAL") == 50
    with pytest.raises(ValueError, match="'DIAGONAL'"):
        fit_size(1, 1, 1, 1, "DIAGONAL")
    assert effective_resolution(1921, 1081, 50) == (960, 540)


# -- subpass cache -----------------------------------------------------------------------
def _subpass(tmp_path, value, name="s.exr"):
    return exr_io.write_exr(tmp_path / name, np.full((3, 4, 4), value, np.float32))


def test_cache_stores_and_loads_subpasses_by_index_and_offset(tmp_path):
    cache = SubpassCache(tmp_path / "cache")
    fields = {"scene": "abc", "pattern": "best-candidate", "seed": 1, "samples": 4}
    entry = cache.entry(fields)
    assert entry.available() == []
    entry.store_file(0, (0.25, 0.5), _subpass(tmp_path, 1.0))
    entry.store_file(1, (0.75, 0.125), _subpass(tmp_path, 2.0))
    again = cache.entry(dict(fields))
    assert again.available() == [0, 1]
    assert again.has(1, (0.75, 0.125)) and not again.has(1, (0.75, 0.126))
    assert np.all(again.load(1, (0.75, 0.125)) == 2.0)
    with pytest.raises(CacheError, match="offset"):
        again.load(1, (0.5, 0.5))
    assert cache.entry({**fields, "seed": 2}).available() == []


def test_corrupt_or_foreign_cache_files_are_refused(tmp_path):
    cache = SubpassCache(tmp_path / "cache")
    entry = cache.entry({"scene": "abc"})
    entry.store_file(0, (0.5, 0.5), _subpass(tmp_path, 1.0))
    file = entry.path / "subpass_00000.exr"
    data = bytearray(file.read_bytes())
    data[-1] ^= 0xFF
    file.write_bytes(bytes(data))
    with pytest.raises(CacheError, match="corrupt"):
        cache.entry({"scene": "abc"}).load(0, (0.5, 0.5))
    manifest = entry.path / "manifest.json"
    m = json.loads(manifest.read_text())
    m["fields"]["scene"] = "other"
    manifest.write_text(json.dumps(m))
    with pytest.raises(CacheError, match="different scene"):
        cache.entry({"scene": "abc"})
    manifest.write_text("{ not json")
    with pytest.raises(CacheError, match="not valid JSON"):
        cache.entry({"scene": "abc"})
    manifest.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(CacheError, match="not a Custom Sampling"):
        cache.entry({"scene": "abc"})
    (tmp_path / "afile").write_text("x")
    with pytest.raises(CacheError, match="not a folder"):
        SubpassCache(tmp_path / "afile")


def test_written_files_get_the_umask_default_mode(tmp_path):
    import os
    import stat

    mask = os.umask(0o022)
    try:
        path = exr_io.write_exr(tmp_path / "m.exr", np.zeros((2, 2, 4), np.float32))
        assert stat.S_IMODE(path.stat().st_mode) == 0o644
    finally:
        os.umask(mask)


def test_write_atomic_publishes_whole_files_and_leaves_nothing_on_failure(tmp_path, monkeypatch):
    """exr_io.published (behind write_exr, the cache's subpass copies and PNG previews) through
    write_atomic (the cache manifest, pattern cache, schedules, probe memo, subpass-count PNGs):
    bytes or text, the umask's mode, no temp file after a failed rename; with ``what``, the
    error names the file and what it is."""
    p = exr_io.write_atomic(tmp_path / "a.json", '{"k": 1}')
    assert p.read_text() == '{"k": 1}' and exr_io.write_atomic(tmp_path / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    mask = os.umask(0)
    os.umask(mask)
    assert (p.stat().st_mode & 0o777) == 0o666 & ~mask
    monkeypatch.setattr(exr_io.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("rename failed")))
    with pytest.raises(OSError, match="rename failed"):
        exr_io.write_atomic(tmp_path / "c.json", "x")
    with pytest.raises(exr_io.WriteError, match=f"^cannot write the memo '{tmp_path}/d.json': rename failed$"):
        exr_io.write_atomic(tmp_path / "d.json", "x", what="the memo")
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a.json", "b.bin"]
