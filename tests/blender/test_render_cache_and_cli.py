"""Subpass cache with real Cycles, and scripts/render.py end to end (subprocess, real files)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
from render_cli import assert_refused, run_cli  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.core import exr_io  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402
from addon.core.subpass_cache import CacheError, SubpassCache  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def settings(**kw):
    return SamplingSettings(**{"subpasses": 4, "samples": 1, "filter": "mitchell", **kw})


def test_refilter_from_cache_equals_a_fresh_render_bit_for_bit(tmp_path):
    scene = scenes.lit_scene(32, 24)
    fresh = jobs.render_frame("shift", scene, settings())
    first = jobs.render_frame("shift", scene, settings(), cache_dir=tmp_path)
    assert first.rendered == 4 and first.cached == 0
    assert np.array_equal(first.pixels, fresh.pixels)
    again = jobs.render_frame("shift", scene, settings(), cache_dir=tmp_path, refilter_only=True)
    assert again.rendered == 0 and again.cached == 4
    assert np.array_equal(again.pixels, fresh.pixels)
    # Another filter from the same subpasses: no Cycles call, a different image.
    lanczos = jobs.render_frame("shift", scene, settings(filter="lanczos"), cache_dir=tmp_path, refilter_only=True)
    assert lanczos.rendered == 0 and not np.array_equal(lanczos.pixels, fresh.pixels)


def test_raising_k_renders_only_the_new_subpasses_bit_for_bit(tmp_path):
    scene = scenes.lit_scene(32, 24)
    renders = []
    bpy.app.handlers.render_pre.append(lambda *a: renders.append(1))
    try:
        jobs.render_frame("shift", scene, settings(subpasses=16, pattern="best-candidate"), cache_dir=tmp_path)
        renders.clear()
        grown = jobs.render_frame("shift", scene, settings(subpasses=32, pattern="best-candidate"), cache_dir=tmp_path)
        assert len(renders) == 16 and grown.rendered == 16 and grown.cached == 16
    finally:
        bpy.app.handlers.render_pre.clear()
    at_once = jobs.render_frame("shift", scene, settings(subpasses=32, pattern="best-candidate"))
    assert np.array_equal(grown.pixels, at_once.pixels)


def test_a_changed_scene_never_uses_the_old_cache(tmp_path):
    scene = scenes.checker_scene()
    jobs.render_frame("shift", scene, settings(), cache_dir=tmp_path)
    bpy.data.materials["Checker"].node_tree.nodes["Checker Texture"].inputs["Scale"].default_value = 3.0
    with pytest.raises(jobs.RenderError, match="cannot re-filter"):
        jobs.render_frame("shift", scene, settings(), cache_dir=tmp_path, refilter_only=True)
    scene.render.resolution_x = 30
    with pytest.raises(jobs.RenderError, match="cannot re-filter"):
        jobs.render_frame("shift", scene, settings(), cache_dir=tmp_path, refilter_only=True)


def test_damaged_cached_subpasses_are_noted_by_file_and_rendered_again(tmp_path):
    """A cache damaged five ways: re-filtering refuses naming the damage, a render notes each
    damaged file and renders those subpasses again, bit for bit; nothing damaged is ever used."""
    scene = scenes.lit_scene(32, 24)
    first = jobs.render_frame("shift", scene, settings(subpasses=6), cache_dir=tmp_path)
    (entry,) = SubpassCache(tmp_path).entries()

    def exr(k):
        return entry.path / json.loads((entry.path / f"subpass_{k:05d}.json").read_text())["file"]

    files = {k: exr(k) for k in range(6)}
    data = bytearray(files[0].read_bytes())
    data[len(data) // 2] ^= 0x01  # same size: only the hash can tell
    files[0].write_bytes(bytes(data))
    size1 = files[1].stat().st_size  # compressed: each file its own size
    files[1].write_bytes(files[1].read_bytes()[:100])
    (entry.path / "subpass_00002.json").unlink()
    (entry.path / "subpass_00003.json").write_text("{")
    files[4].unlink()
    with pytest.raises(jobs.RenderError, match=r"lacks subpasses \[1, 2, 3, 4\].*; cached subpass 1: file "
                                             rf"'{files[1]}' is 100 bytes, its record says"):
        jobs.render_frame("shift", scene, settings(subpasses=6), cache_dir=tmp_path, refilter_only=True)
    again = jobs.render_frame("shift", scene, settings(subpasses=6), cache_dir=tmp_path)
    assert (again.rendered, again.cached) == (5, 1)
    assert np.array_equal(again.pixels, first.pixels)
    assert again.notes == [
        f"cached subpass 0: file '{files[0]}' does not match its record's SHA-256 (changed on disk); rendered again",
        f"cached subpass 1: file '{files[1]}' is 100 bytes, its record says {size1} "
        f"(truncated or rewritten); rendered again",
        f"cached subpass 2: file '{files[2]}' has no record (its write was interrupted); rendered again",
        f"cached subpass 3: record '{entry.path / 'subpass_00003.json'}' is not valid JSON (Expecting property "
        f"name enclosed in double quotes: line 1 column 2 (char 1)); rendered again",
        f"cached subpass 4: file '{files[4]}' named by its record is missing; rendered again",
    ]
    assert again.metadata["notes"] == again.notes
    # Re-filtering cannot render, so a changed file is its error (the size check passes it).
    changed = exr(5)
    changed.write_bytes(changed.read_bytes()[::-1])
    with pytest.raises(CacheError, match=f"cannot re-filter without rendering: cached subpass 5: file "
                                         f"'{changed}' does not match its record's SHA-256"):
        jobs.render_frame("shift", scene, settings(subpasses=6), cache_dir=tmp_path, refilter_only=True)


# -- the command line ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    return scenes.saved_scene(tmp_path_factory.mktemp("scene") / "checker.blend", scenes.checker_scene,
                              frame_end=2)


def test_cli_renders_exr_with_metadata_png_and_progress(blend, tmp_path):
    out, png = tmp_path / "out.exr", tmp_path / "out.png"
    p = run_cli(blend, "--pattern", "poisson-disk", "--subpasses", 4, "--samples", 1,
                "--filter", "lanczos", "--lanczos-tau", 2, "--radius", 2, "--resolution", "40x30",
                "--out", out, "--png", png, "--cache", tmp_path / "cache")
    assert p.returncode == 0, p.stderr
    assert p.stdout.count("ETA") == 4
    pixels, names, meta = exr_io.read_exr(out)
    assert pixels.shape == (30, 40, 4) and names == ("R", "G", "B", "A")
    assert meta["pattern"] == "poisson-disk" and meta["subpasses"] == 4
    assert meta["filter"] == "lanczos" and meta["filter_params"]["tau"] == 2.0
    assert meta["filter_radius"] == 2.0 and "addon_version" in meta and meta["render_seconds"] > 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --refilter with another filter reads the cache only.
    p = run_cli(blend, "--pattern", "poisson-disk", "--subpasses", 4, "--samples", 1, "--filter", "box",
                "--resolution", "40x30", "--out", tmp_path / "box.exr", "--cache", tmp_path / "cache",
                "--refilter")
    assert p.returncode == 0, p.stderr
    assert "0 rendered, 4 from cache" in p.stdout


def test_cli_frame_range_writes_one_file_per_frame(blend, tmp_path):
    p = run_cli(blend, "--subpasses", 2, "--samples", 1, "--frames", "1-2", "--out", tmp_path / "f_###.exr")
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in tmp_path.iterdir()) == ["f_001.exr", "f_002.exr"]
    assert exr_io.read_exr(tmp_path / "f_002.exr")[2]["frame"] == 2


@pytest.mark.parametrize("args, message", [
    (["--filter", "sinc"], "'sinc' is not a filter"),
    (["--pattern", "sobol"], "'sobol' is not a pattern"),
    (["--subpasses", "0"], "subpasses=0"),
    (["--samples", "-3"], "samples=-3"),
    (["--radius", "-1"], "radius"),
    (["--mitchell-b", "7"], "b=7"),
    (["--lanczos-tau", "2"], "--lanczos-tau does not apply to 'mitchell'"),
    (["--resolution", "640by480"], "'640by480'"),
    (["--frames", "5-2"], "'5-2'"),
    (["--refilter"], "--refilter needs --cache"),
    (["--out", "/nonexistent/folder/x.exr"], "does not exist"),
])
def test_cli_bad_input_exits_2_with_one_clear_message(blend, tmp_path, args, message):
    p = run_cli(blend, "--out", tmp_path / "x.exr", *args)
    assert_refused(p, message, tmp_path / "x.exr")


def test_cli_missing_blend_and_refilter_without_subpasses(tmp_path, blend):
    p = run_cli(tmp_path / "nope.blend")
    assert p.returncode == 2 and "does not exist" in p.stderr
    p = run_cli(blend, "--cache", tmp_path / "empty", "--refilter", "--out", tmp_path / "x.exr")
    assert p.returncode == 2 and "cannot re-filter" in p.stderr and not (tmp_path / "x.exr").exists()


def test_cli_per_pixel_modes_render_and_refuse_what_they_cannot_do(blend, tmp_path):
    cam, atlas = tmp_path / "camera.exr", tmp_path / "atlas.exr"
    for mode, out in (("camera", cam), ("atlas", atlas)):
        p = run_cli(blend, "--mode", mode, "--subpasses", 4, "--samples", 1, "--out", out, "--quiet")
        assert p.returncode == 0, p.stderr
    a, b = exr_io.read_exr(cam)[0], exr_io.read_exr(atlas)[0]
    assert a.shape == (24, 32, 4) and np.isfinite(a).all()
    np.testing.assert_allclose(a, b, atol=1e-5)  # same offsets, one render per slot vs one atlas
    p = run_cli(blend, "--mode", "camera", "--cache", tmp_path / "c", "--out", tmp_path / "x.exr")
    assert p.returncode == 2 and "mode 'camera' has no subpass cache (--cache)" in p.stderr
    # mapped: Cycles' film weighs every sample 1, so a filter with negative lobes is refused
    # before anything renders.
    p = run_cli(blend, "--mode", "mapped", "--subpasses", 4, "--out", tmp_path / "x.exr")
    assert_refused(p, "filter 'mitchell' has negative lobes", tmp_path / "x.exr")
    mapped, box = tmp_path / "mapped.exr", tmp_path / "box.exr"
    for mode, out in (("mapped", mapped), ("camera", box)):
        p = run_cli(blend, "--mode", mode, "--filter", "box", "--subpasses", 4, "--samples", 1, "--out", out,
                    "--quiet")
        assert p.returncode == 0, p.stderr
    m, b = exr_io.read_exr(mapped), exr_io.read_exr(box)
    assert m[2]["mode"] == "mapped" and m[2]["cycles_renders"] == 1
    np.testing.assert_allclose(m[0], b[0], atol=1e-5)  # one render vs four, the same box image


def test_a_render_leaves_the_scene_fingerprint_unchanged():
    """The cache key's hash must survive the render it keys: Blender 5.2 expands a single-value
    mesh attribute ("sharp_face") to an array during a render, and hashing that storage detail
    made every cache entry unreachable there."""
    from addon.blender.scene_fingerprint import scene_fingerprint
    scene = scenes.lit_scene(32, 24)
    before = scene_fingerprint(scene)
    jobs.render_frame("shift", scene, settings(subpasses=2))
    assert scene_fingerprint(scene) == before
