"""EXR I/O and the subpass cache (pure Python + OpenEXR, no Blender)."""
from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

from addon.core import exr_io, subpass_cache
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


def _files(entry):
    return sorted(f.name for f in entry.path.iterdir())


def test_foreign_or_unreadable_cache_identity_is_refused(tmp_path):
    cache = SubpassCache(tmp_path / "cache")
    entry = cache.entry({"scene": "abc"})
    entry.store_file(0, (0.5, 0.5), _subpass(tmp_path, 1.0))
    identity = entry.path / subpass_cache.IDENTITY
    m = json.loads(identity.read_text())
    assert m["version"] == subpass_cache.VERSION == 2 and m["fields"] == {"scene": "abc"}
    for text, message in ((json.dumps({**m, "fields": {"scene": "other"}}), "different scene"),
                          ("{ not json", "not valid JSON"),
                          (json.dumps({"format": "something else"}), "not a Custom Sampling"),
                          (json.dumps({**m, "version": 3}), "has version 3")):
        identity.write_text(text)
        with pytest.raises(CacheError, match=message):
            cache.entry({"scene": "abc"})
    (tmp_path / "afile").write_text("x")
    with pytest.raises(CacheError, match="not a folder"):
        SubpassCache(tmp_path / "afile")


def test_damaged_subpasses_are_never_used_and_named_then_replaced_by_a_new_store(tmp_path):
    """Each way a subpass can be damaged on disk, and the leftovers of a process killed mid-write."""
    cache = SubpassCache(tmp_path / "cache")
    fields = {"scene": "abc"}
    entry = cache.entry(fields)
    for k in range(6):
        entry.store_file(k, (0.5, 0.5), _subpass(tmp_path, float(k)))
    exr = {k: entry.path / json.loads((entry.path / f"subpass_{k:05d}.json").read_text())["file"]
           for k in range(6)}
    data = bytearray(exr[0].read_bytes())
    data[-1] ^= 0xFF  # same size: only the hash can tell
    exr[0].write_bytes(bytes(data))
    exr[1].write_bytes(exr[1].read_bytes()[:100])  # truncated
    (entry.path / "subpass_00002.json").unlink()  # killed between the EXR and its record
    (entry.path / "subpass_00003.json").write_text('{"format": "custom-sampl')  # half a record
    exr[4].unlink()
    # What a process killed while copying subpass 6 leaves: a hidden temp file, never read.
    (entry.path / ".subpass_00006_0123456789abcdef.exr.k1ll3d").write_bytes(b"\x76\x2f\x31\x01half")
    again = cache.entry(fields)
    assert again.available() == [0, 5] and again.has(0, (0.5, 0.5)) and not again.has(6, (0.5, 0.5))
    with pytest.raises(subpass_cache.CorruptCacheFile, match=f"{exr[0].name}.*SHA-256"):
        again.load(0, (0.5, 0.5))
    assert [again.has(k, (0.5, 0.5)) for k in (1, 2, 3, 4)] == [False] * 4
    assert f"{exr[1].name}' is 100 bytes, its record says" in again.damage(1)
    assert f"{exr[2].name}' has no record" in again.damage(2)
    assert "subpass_00003.json' is not valid JSON" in again.damage(3)
    assert f"{exr[4].name}' named by its record is missing" in again.damage(4)
    assert again.damage(5) is None and again.damage(6) is None and again.damage(7) is None
    assert np.all(again.load(5, (0.5, 0.5)) == 5.0)
    for k in range(5):  # what the renderer does with them: render and store again
        again.store_file(k, (0.5, 0.5), _subpass(tmp_path, 10.0 + k, name=f"new{k}.exr"))
    fresh = cache.entry(fields)
    assert fresh.available() == list(range(6))
    assert [float(fresh.load(k, (0.5, 0.5))[0, 0, 0]) for k in range(6)] == [10, 11, 12, 13, 14, 5]
    # The damaged files went with their new stores: one record and one EXR per subpass.
    visible = [n for n in _files(fresh) if not n.startswith(".")]
    assert len(visible) == 1 + 2 * 6 and subpass_cache.IDENTITY in visible


def test_two_writers_of_one_entry_keep_each_others_subpasses(tmp_path):
    """Two processes with the same entry open store different subpasses (a farm on one disk).
    Version 1 rewrote one manifest from memory on every store: only the last writer's stayed."""
    fields = {"scene": "abc", "frame": 1}
    a, b = SubpassCache(tmp_path).entry(fields), SubpassCache(tmp_path).entry(fields)
    for k in range(4):
        (a if k % 2 else b).store_file(k, (k / 4, 0.5), _subpass(tmp_path, float(k)))
    assert a.available() == b.available() == [0, 1, 2, 3]
    assert a.has(0, (0.0, 0.5)) and b.has(3, (0.75, 0.5)) and float(a.load(2, (0.5, 0.5))[0, 0, 0]) == 2.0
    assert [e.fields for e in SubpassCache(tmp_path).entries()] == [fields]


def test_a_version_1_entry_is_still_read_and_grows_version_2_records(tmp_path):
    fields = {"scene": "abc"}
    folder = tmp_path / subpass_cache.cache_key(fields)
    folder.mkdir()
    old = _subpass(tmp_path, 7.0)
    (folder / "subpass_00000.exr").write_bytes(old.read_bytes())
    manifest = {"format": subpass_cache.FORMAT, "version": 1, "key": folder.name, "fields": fields,
                "subpasses": {"0": {"file": "subpass_00000.exr", "offset": [0.5, 0.5],
                                    "size": old.stat().st_size, "sha256": subpass_cache._sha256(old)}}}
    (folder / subpass_cache.MANIFEST).write_text(json.dumps(manifest))
    entry = SubpassCache(tmp_path).entry(fields)
    assert entry.available() == [0] and np.all(entry.load(0, (0.5, 0.5)) == 7.0)
    entry.store_file(1, (0.25, 0.25), _subpass(tmp_path, 8.0))
    entry.store_file(0, (0.5, 0.5), _subpass(tmp_path, 9.0))  # a new record replaces the old one
    again = SubpassCache(tmp_path).entry(fields)
    assert again.available() == [0, 1] and float(again.load(0, (0.5, 0.5))[0, 0, 0]) == 9.0
    assert "subpass_00000.exr" not in _files(again)  # the version-1 file no record names
    assert json.loads((folder / subpass_cache.MANIFEST).read_text()) == manifest  # never written
    (folder / subpass_cache.MANIFEST).write_text(json.dumps({**manifest, "fields": {"scene": "x"}}))
    with pytest.raises(CacheError, match="different scene"):
        SubpassCache(tmp_path).entry(fields)


@pytest.mark.parametrize("step", ["identity", "file", "record"])
def test_a_failed_cache_write_names_the_file_and_leaves_the_entry_as_it_was(tmp_path, monkeypatch, step):
    """Disk full at each of store_file's three writes: a WriteError (a ValueError for the scripts'
    exit status 2, an OSError with its errno) naming the file; no temp file, no EXR without a
    record, and the earlier subpasses still whole."""
    cache = SubpassCache(tmp_path / "cache")
    entry = cache.entry({"scene": "abc"})
    if step != "identity":
        entry.store_file(0, (0.5, 0.5), _subpass(tmp_path, 1.0))
    before = _files(entry) if step != "identity" else []
    target = {"identity": subpass_cache.IDENTITY, "file": ".exr", "record": "subpass_00001.json"}[step]
    real_replace = os.replace

    def full(src, dst):
        if str(dst).endswith(target):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_replace(src, dst)

    src = _subpass(tmp_path, 2.0)
    monkeypatch.setattr(exr_io.os, "replace", full)
    with pytest.raises(exr_io.WriteError) as info:
        entry.store_file(1, (0.25, 0.5), src)
    what = {"identity": "identity file", "file": "file", "record": "record"}[step]
    assert str(info.value).startswith(f"cannot write the subpass cache {what} '{entry.path}/")
    assert str(info.value).endswith("': No space left on device")
    assert info.value.errno == errno.ENOSPC and isinstance(info.value, ValueError)
    assert (_files(entry) if entry.path.exists() else []) == before
    monkeypatch.undo()
    again = cache.entry({"scene": "abc"})
    assert again.available() == ([] if step == "identity" else [0])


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
    write_atomic (the cache records, pattern cache, schedules, probe memo, subpass-count PNGs):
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
