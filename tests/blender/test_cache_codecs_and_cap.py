"""Subpass cache storage (codec, half-float colour passes) and its size cap (LRU eviction).

Real OpenEXR files, real Cycles renders (small), a real second process; use times are set
explicitly on the stamps, never waited for.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from addon.core import subpass_cache as sc
from addon.core.exr_io import _import_openexr, write_exr
from addon.core.reconstruct import Accumulator
from addon.core.settings import SamplingSettings
from addon.core.subpass_cache import (CorruptCacheFile, EvictedEntry, SubpassCache, half_channels,
                                      parse_size, read_parts, write_parts)

ROOT = Path(__file__).resolve().parents[2]
OpenEXR = _import_openexr()
T0 = 1_700_000_000.0  # stamp times: explicit, far from now


def noisy(h=24, w=32, c=4, seed=0):
    """Path-tracer-like values: lognormal radiance over many octaves (alpha 1)."""
    rng = np.random.default_rng(seed)
    x = np.exp(rng.normal(-1.0, 3.0, size=(h, w, c))).astype(np.float32)
    if c >= 4:
        x[..., 3] = 1.0
    return x


def blender_like_exr(path, image, codec="NONE"):
    """A single-layer EXR as Cycles writes a subpass (R, G, B, A float32, uncompressed)."""
    planes = {n: np.ascontiguousarray(image[:, :, i]) for i, n in enumerate("RGBA")}
    header = {"type": OpenEXR.scanlineimage, "compression": OpenEXR.NO_COMPRESSION}
    write_parts(OpenEXR, path, [(header, planes, None)], codec)
    return path


def multilayer_exr(path, h=24, w=32, seed=1):
    """A Blender 5 style multi-part subpass: Combined, Depth, Normal, Cryptomatte (IDs as float
    bit patterns, some of them NaN-like), one part per pass."""
    rng = np.random.default_rng(seed)
    ids = rng.integers(0, 2 ** 32, size=(h, w), dtype=np.uint32).view(np.float32)
    passes = {
        "Combined": {c: noisy(h, w, 1, seed + i)[..., 0] for i, c in enumerate("RGBA")},
        "Depth": {"Z": (rng.random((h, w)) * 1e4 + 0.1).astype(np.float32)},
        "Normal": {c: rng.normal(size=(h, w)).astype(np.float32) for c in "XYZ"},
        "Diffuse Direct": {c: noisy(h, w, 1, seed + 9)[..., 0] for c in "RGB"},
        "CryptoObject00": {"R": ids, "G": rng.random((h, w)).astype(np.float32),
                           "B": np.roll(ids, 1), "A": rng.random((h, w)).astype(np.float32)},
    }
    parts = []
    for name, chans in passes.items():
        header = {"type": OpenEXR.scanlineimage, "compression": OpenEXR.NO_COMPRESSION,
                  "cryptomatte/abc1234/name": "ViewLayer.CryptoObject"}
        parts.append((header, {f"ViewLayer.{name}.{c}": p for c, p in chans.items()}, f"ViewLayer.{name}"))
    write_parts(OpenEXR, path, parts, "NONE")
    return {n: p for _, planes, _ in parts for n, p in planes.items()}


def stored_file(entry, index):
    rec = json.loads((entry.path / f"subpass_{index:05d}.json").read_text())
    return entry.path / rec["file"]


def planes_of(path):
    return {n: p for _, planes, _ in read_parts(OpenEXR, path) for n, p in planes.items()}


# -- codec -----------------------------------------------------------------------------------
def test_stored_subpass_is_compressed_and_float32_bit_identical(tmp_path):
    image = noisy()
    image[0, 0, 0], image[0, 1, 1], image[1, 0, 2] = np.nan, np.inf, 3e38  # kept as they are
    src = blender_like_exr(tmp_path / "cycles.exr", image)
    entry = SubpassCache(tmp_path / "cache").entry({"frame": 1})
    entry.store_file(0, (0.5, 0.5), src)
    file = stored_file(entry, 0)
    assert sc._file_compression(file) == sc.CODEC != "NONE"
    assert file.stat().st_size < src.stat().st_size
    back = entry.load(0, (0.5, 0.5))
    assert back.dtype == np.float32 and back.tobytes() == image.tobytes()
    # A file already in the cache's codec is copied byte for byte (no second encode).
    zipped = blender_like_exr(tmp_path / "zipped.exr", image, codec=sc.CODEC)
    entry.store_file(1, (0.25, 0.75), zipped)
    assert stored_file(entry, 1).read_bytes() == zipped.read_bytes()


def test_multilayer_subpass_keeps_every_part_plane_and_header(tmp_path):
    src = tmp_path / "ml.exr"
    planes = multilayer_exr(src)
    for half in (False, True):
        entry = SubpassCache(tmp_path / f"cache{half}", half=half).entry({"frame": 1})
        entry.store_file(0, (0.5, 0.5), src)
        file = stored_file(entry, 0)
        back = planes_of(file)
        assert sorted(back) == sorted(planes)
        for name, plane in planes.items():
            if half and (".Combined." in name or ".Diffuse Direct." in name):
                assert back[name].dtype == np.float16
                assert np.array_equal(back[name].astype(np.float32), sc.round_half(plane))
            else:  # IDs, depth, normals, coverage: float32, bit for bit
                assert back[name].dtype == np.float32 and back[name].tobytes() == plane.tobytes(), name
        headers = [h for h, _, _ in read_parts(OpenEXR, file)]
        assert all(h["cryptomatte/abc1234/name"] == "ViewLayer.CryptoObject" for h in headers)


# -- half float ------------------------------------------------------------------------------
def test_half_rule_picks_colour_passes_in_range_only():
    ok = noisy(4, 4, 1)[..., 0]
    hot = ok.copy()
    hot[0, 0] = 70000.0  # beyond half's range: this plane stays float
    planes = {"R": ok, "G": hot, "ViewLayer.Combined.B": ok, "ViewLayer.Depth.Z": ok,
              "ViewLayer.CryptoObject00.R": ok, "ViewLayer.IndexOB.X": ok, "ViewLayer.Position.X": ok,
              "ViewLayer.Normal.X": ok, "ViewLayer.Emission.R": ok, "ViewLayer.Combined_key.R": ok,
              "ViewLayer.myaov.R": ok, "ViewLayer.Combined.A": ok.astype(np.float16)}
    assert half_channels(planes) == {"R", "ViewLayer.Combined.B", "ViewLayer.Emission.R",
                                     "ViewLayer.Combined_key.R"}


def test_half_rounding_error_bound_per_value():
    x = np.exp(np.linspace(-40, np.log(65000.0), 200_001)).astype(np.float32)
    err = np.abs(sc.round_half(x).astype(np.float64) - x)
    normal = x >= 2.0 ** -14
    assert np.all(err[normal] <= sc.HALF_RELATIVE_ERROR * x[normal])
    assert np.all(err[~normal] <= sc.HALF_ABSOLUTE_ERROR)
    assert err[normal].max() / x[normal][np.argmax(err[normal] / x[normal])] > 0.9 * sc.HALF_RELATIVE_ERROR


def test_reconstruction_from_half_subpasses_is_within_the_bound():
    """K subpasses reconstructed with a non-negative filter: each pixel is a weighted mean, so its
    relative error is at most the per-sample bound (2^-11) where values are in half's normal range."""
    k, h, w = 8, 24, 32
    rng = np.random.default_rng(3)
    offsets = rng.random((k, 2))
    filt = SamplingSettings(filter="gaussian").make_filter()
    acc = {half: Accumulator(h, w, 4, filt, alpha_channel=3) for half in (False, True)}
    for i in range(k):
        image = noisy(h, w, 4, seed=10 + i)
        acc[False].add(image, tuple(offsets[i]))
        acc[True].add(sc.round_half(image), tuple(offsets[i]))
    a = acc[False].result().astype(np.float64)
    b = acc[True].result().astype(np.float64)
    rel = np.abs(b - a) / np.abs(a)
    assert rel.max() <= sc.HALF_RELATIVE_ERROR * (1 + 1e-4)
    assert rel.max() > 0  # it is rounded, and the test would see a wrong bound


def test_half_entries_have_their_own_key_and_float_keys_are_unchanged(tmp_path):
    fields = {"scene": "abc", "frame": 3}
    float_entry = SubpassCache(tmp_path).entry(fields)
    assert float_entry.key == sc.cache_key(fields)  # the key version-2 caches already use
    half_entry = SubpassCache(tmp_path, half=True).entry(fields)
    assert half_entry.key != float_entry.key and half_entry.fields["storage"] == sc.HALF_STORAGE
    image = noisy()
    assert float_entry.as_stored(image) is image
    assert np.array_equal(half_entry.as_stored(image), sc.round_half(image))


def test_old_uncompressed_entry_still_reads(tmp_path):
    """A version-2 entry stored by the previous add-on (uncompressed float32 copies, records
    without codec) reads as before."""
    image = noisy()
    entry = SubpassCache(tmp_path).entry({"frame": 1})
    entry.path.mkdir(parents=True)
    (entry.path / sc.IDENTITY).write_text(json.dumps(entry._identity()))
    src = blender_like_exr(tmp_path / "old.exr", image)
    sha, size = sc._sha256(src), src.stat().st_size
    name = f"subpass_00000_{sha[:16]}.exr"
    (entry.path / name).write_bytes(src.read_bytes())
    (entry.path / "subpass_00000.json").write_text(json.dumps(
        {"format": sc.FORMAT, "version": 2, "key": entry.key, "index": 0, "file": name,
         "offset": [0.5, 0.5], "size": size, "sha256": sha}))
    again = SubpassCache(tmp_path).entry({"frame": 1})
    assert again.has(0, (0.5, 0.5)) and again.load(0, (0.5, 0.5)).tobytes() == image.tobytes()


# -- size cap --------------------------------------------------------------------------------
def test_bad_sizes_are_refused_naming_the_value():
    assert parse_size("500M") == 500 * 2 ** 20 and parse_size("20G") == 20 * 2 ** 30
    assert parse_size("1.5GB") == 1_500_000_000 and parse_size("4096") == 4096
    for bad in ("20X", "", "-5G", "G", "1e9", "5 GiBs"):
        with pytest.raises(ValueError, match=f"cache size cap {bad!r} is not a size"):
            parse_size(bad)
    with pytest.raises(ValueError, match="'0M' must be more than 0 bytes"):
        parse_size("0M")
    with pytest.raises(ValueError, match="cache size cap -1 must be a positive"):
        SubpassCache("x", max_size=-1)


def fill(cache, frames, tmp_path):
    """One entry per frame with two stored subpasses; returns them."""
    src = blender_like_exr(tmp_path / "src.exr", noisy())
    entries = []
    for f in frames:
        e = cache.entry({"scene": "s", "frame": f})
        e.store_file(0, (0.5, 0.5), src)
        e.store_file(1, (0.25, 0.25), src)
        entries.append(e)
    return entries


def other_stamp(entry, name, when):
    stamp = entry.path / sc.USERS / name
    stamp.parent.mkdir(exist_ok=True)
    stamp.touch()
    os.utime(stamp, (when, when))


def test_trim_evicts_least_recently_used_until_under_the_cap_and_reports(tmp_path):
    cache = SubpassCache(tmp_path / "c")
    entries = fill(cache, [1, 2, 3, 4, 5], tmp_path)
    for i, e in enumerate(entries):  # used in the order 3, 1, 4, 2, 5 (oldest first)
        e.touch(now=T0 + [1, 3, 0, 2, 4][i])
    each = sc._folder_size(entries[0].path)
    assert all(sc._folder_size(e.path) == each for e in entries)
    assert cache.trim(max_size=5 * each, now=T0 + 10).evicted == []  # within the cap: nothing
    report = cache.trim(max_size=int(2.5 * each), keep=[entries[0]], now=T0 + 10)
    # Frame 3 (oldest) and 1 are the least recently used, but 1 is this process's frame: kept.
    assert [e["frame"] for e in report.evicted] == [3, 4, 2]
    assert report.before == 5 * each and report.after == 2 * each and not report.over
    assert [e["last_used"] for e in report.evicted] == [T0, T0 + 2, T0 + 3]
    assert sorted(e.fields["frame"] for e in cache.entries()) == [1, 5]
    assert "evicted 3 least recently used entries: frame 3" in report.message()
    log = [json.loads(line) for line in (cache.root / sc.EVICTIONS).read_text().splitlines()]
    assert [e["frame"] for e in log[-1]["evicted"]] == [3, 4, 2] and log[-1]["by"].endswith(str(os.getpid()))
    assert not list(cache.root.glob(sc.EVICTING + "*"))


def test_entries_in_use_by_other_live_processes_are_spared(tmp_path):
    cache = SubpassCache(tmp_path / "c")
    a, b, c, d = fill(cache, [1, 2, 3, 4], tmp_path)
    host = socket.gethostname()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    now = T0 + 100
    other_stamp(a, f"{host}-{os.getppid()}", now - 10)  # a live process, recently: in use
    other_stamp(b, f"{host}-{int(dead.stdout)}", now - 10)  # a process that has exited: free
    other_stamp(c, f"elsewhere.example-{os.getpid()}", now - 10)  # another machine, recently
    other_stamp(d, f"elsewhere.example-{os.getpid()}", now - 2 * sc.IN_USE_SECONDS)  # long ago
    report = cache.trim(max_size=1, now=now)
    assert sorted(e["frame"] for e in report.evicted) == [2, 4]
    assert sorted(report.in_use) == sorted([a.key, c.key]) and report.over
    assert "still over the cap: 2 entries in use are kept" in report.message()


def test_a_reader_of_an_evicted_entry_gets_a_miss_and_a_store_recreates_it(tmp_path):
    cache = SubpassCache(tmp_path / "c")
    (e,) = fill(cache, [1], tmp_path)
    reader = cache.entry({"scene": "s", "frame": 1})
    assert reader.has(0, (0.5, 0.5))  # remembered as whole
    assert e.evict()
    assert not e.evict()  # already gone: another evictor's rename fails cleanly
    with pytest.raises(EvictedEntry, match="was evicted"):
        reader.load(0, (0.5, 0.5))
    assert isinstance(EvictedEntry("x"), CorruptCacheFile)  # the job renders such a subpass again
    assert reader.available() == [] and reader.damage(0) is None
    src = blender_like_exr(tmp_path / "again.exr", noisy(seed=5))
    reader.store_file(0, (0.5, 0.5), src)
    assert reader.load(0, (0.5, 0.5)).tobytes() == noisy(seed=5).tobytes()


READER = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[1])
    from addon.core.subpass_cache import SubpassCache, CorruptCacheFile
    entry = SubpassCache(sys.argv[2]).entry({"scene": "s", "frame": 1})
    entry.load(0, (0.5, 0.5))
    print("loaded", flush=True)
    sys.stdin.readline()  # the parent evicts the entry now
    try:
        entry.load(1, (0.25, 0.25))
        print("loaded again")
    except CorruptCacheFile as exc:
        print("miss:", type(exc).__name__)
""")


def test_eviction_while_another_process_reads_is_a_clean_miss_there(tmp_path):
    cache = SubpassCache(tmp_path / "c")
    (e,) = fill(cache, [1], tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", READER, str(ROOT), str(cache.root)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "loaded"
    # The reader stamped the entry and is alive: a trim spares it ...
    assert cache.trim(max_size=1).evicted == []
    # ... but an entry can still go under a reader (a stamp seen too late): the reader must cope.
    assert e.evict()
    out, err = proc.communicate("go\n", timeout=60)
    assert proc.returncode == 0, err
    assert out.strip() == "miss: EvictedEntry"


# -- with Cycles -----------------------------------------------------------------------------
def test_cycles_half_cache_renders_the_same_image_fresh_and_cached_and_close_to_float(tmp_path):
    pytest.importorskip("bpy")
    import scenes
    from addon.blender import jobs

    scene = scenes.lit_scene(32, 24)
    s = SamplingSettings(subpasses=4, samples=1, filter="gaussian")
    full = jobs.render_frame("shift", scene, s, cache_dir=SubpassCache(tmp_path / "f"))
    half_cache = SubpassCache(tmp_path / "h", half=True)
    fresh = jobs.render_frame("shift", scene, s, cache_dir=half_cache)
    cached = jobs.render_frame("shift", scene, s, cache_dir=half_cache, refilter_only=True)
    assert fresh.rendered == 4 and cached.cached == 4
    assert np.array_equal(fresh.pixels, cached.pixels)
    a, b = full.pixels.astype(np.float64), fresh.pixels.astype(np.float64)
    big = np.abs(a) >= 2.0 ** -14
    assert not np.array_equal(a, b)
    assert np.all(np.abs(b - a)[big] <= sc.HALF_RELATIVE_ERROR * (1 + 1e-4) * np.abs(a[big]))


def test_cycles_size_cap_evicts_the_old_frame_and_it_renders_again_the_same(tmp_path):
    pytest.importorskip("bpy")
    import scenes
    from addon.blender import jobs

    scene = scenes.lit_scene(32, 24)
    s = SamplingSettings(subpasses=2, samples=1, filter="mitchell")
    cache = SubpassCache(tmp_path / "c", max_size=1)  # room for no frame but the one rendering
    first = jobs.render_frame("shift", scene, s, cache_dir=cache)
    assert first.metadata.get("cache_evicted") is None  # its own entry is never evicted
    scene.frame_set(2)
    second = jobs.render_frame("shift", scene, s, cache_dir=cache)
    evicted = second.metadata["cache_evicted"]["evicted"]
    assert [e["frame"] for e in evicted] == [1]
    assert any("evicted 1 least recently used entry: frame 1" in n for n in second.notes)
    scene.frame_set(1)
    again = jobs.render_frame("shift", scene, s, cache_dir=cache)
    assert again.rendered == 2 and again.cached == 0
    assert np.array_equal(again.pixels, first.pixels)


def test_render_py_cache_flags_refuse_bad_values_and_report_evictions(tmp_path):
    pytest.importorskip("bpy")
    import scenes
    from render_cli import assert_refused, run_cli

    blend = scenes.saved_scene(tmp_path / "s.blend", scenes.lit_scene, frame_end=2)
    out = tmp_path / "out_#.exr"
    p = run_cli(blend, "--cache", tmp_path / "c", "--cache-max-size", "20X", "--out", out)
    assert_refused(p, "cache size cap '20X' is not a size", tmp_path / "out_1.exr")
    p = run_cli(blend, "--cache-max-size", "1G", "--out", out)
    assert_refused(p, "--cache-max-size needs --cache DIR", tmp_path / "out_1.exr")
    p = run_cli(blend, "--cache", tmp_path / "c", "--cache-max-size", "1", "--cache-half",
                "--subpasses", "2", "--samples", "1", "--frames", "1-2", "--out", out)
    assert p.returncode == 0, p.stderr
    assert "evicted 1 least recently used entry: frame 1" in p.stdout
    log = [json.loads(line) for line in (tmp_path / "c" / sc.EVICTIONS).read_text().splitlines()]
    assert [[e["frame"] for e in rec["evicted"]] for rec in log] == [[1]]
    (entry,) = SubpassCache(tmp_path / "c").entries()
    assert entry.fields["frame"] == 2 and entry.fields["storage"] == sc.HALF_STORAGE


def test_cycles_passes_in_a_half_cache_keep_indices_and_depth_exact_and_render_the_same_cached(tmp_path):
    pytest.importorskip("bpy")
    import scenes
    from addon.blender import jobs

    scene = scenes.lit_scene(32, 24)
    layer = scene.view_layers[0]
    layer.use_pass_z = layer.use_pass_diffuse_color = layer.use_pass_object_index = True
    s = SamplingSettings(subpasses=4, samples=1, filter="gaussian")
    full = jobs.render_frame("shift", scene, s, cache_dir=SubpassCache(tmp_path / "f"))
    half_cache = SubpassCache(tmp_path / "h", half=True)
    fresh = jobs.render_frame("shift", scene, s, cache_dir=half_cache)
    cached = jobs.render_frame("shift", scene, s, cache_dir=half_cache, refilter_only=True)
    assert cached.cached == 4 and fresh.passes.keys() == cached.passes.keys() == full.passes.keys()
    for name in fresh.passes:
        assert np.array_equal(fresh.passes[name], cached.passes[name]), name
    (entry,) = half_cache.entries()
    stored = planes_of(stored_file(entry, 1))
    kinds = {n: p.dtype for n, p in stored.items()}
    assert {d for n, d in kinds.items() if ".Depth." in n or ".Object Index." in n or ".IndexOB." in n} \
        == {np.dtype(np.float32)}
    assert {d for n, d in kinds.items() if ".Combined." in n or "Diffuse Color" in n or ".DiffCol." in n} \
        == {np.dtype(np.float16)}
    for name in full.passes:
        if "Depth" in name or "Index" in name:  # never rounded: the same as from a float cache
            assert np.array_equal(fresh.passes[name], full.passes[name]), name
