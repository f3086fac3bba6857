"""scripts/compare.py on a tiny real Cycles render: every output, sane contents, cache reuse."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

import compare  # noqa: E402
from addon.core import filters  # noqa: E402
from kit.compare.measure import auto_crop  # noqa: E402
from kit.compare.options import Spec, parse_methods  # noqa: E402
from kit.compare.render import Eta, Renderer  # noqa: E402
from kit.native import cycles_equivalent  # noqa: E402
from kit.plots import read_png  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

SCENE = ROOT / "blend" / "checker_horizon.blend"
PATTERNS = ["jittered", "best-candidate"]
FILTERS = ["box", "mitchell"]
# --mitchell-b: a filter's own flag applies to that filter only, not to box.
TINY = ["--resolution", "32x24", "--subpasses", "2", "--samples", "1", "--reference-subpasses", "8",
        "--crop-size", "8", "--mitchell-b", "0.4", "--quiet"]


def run_compare(out: Path, cache: Path, *extra) -> dict:
    argv = ["compare.py", str(SCENE), "--patterns", ",".join(PATTERNS), "--filters", ",".join(FILTERS),
            "--out", str(out), "--cache", str(cache), *TINY, *extra]
    assert compare.main(argv) == 0
    return json.loads((out / "results.json").read_text())


class RenderCounter:
    """Counts Cycles render calls; persistent, because compare.py opens the .blend (which clears
    non-persistent handlers)."""

    def __init__(self):
        self.calls = 0

        @bpy.app.handlers.persistent
        def count(*_):
            self.calls += 1

        self.handler = count

    def __enter__(self):
        bpy.app.handlers.render_pre.append(self.handler)
        return self

    def __exit__(self, *exc):
        bpy.app.handlers.render_pre.remove(self.handler)


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("compare")
    with RenderCounter() as counter:
        report = run_compare(root / "out", root / "cache")
    return root, report, counter.calls


def test_it_writes_every_file(first_run):
    root, report, _ = first_run
    out = root / "out"
    for name in ("contact_sheet.png", "crops.png", "heatmaps.png", "patterns.png", "results.json", "results.md"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for row in report["methods"]:
        assert (out / row["png"]).is_file() and (out / row["crop_png"]).is_file()
    for key, path in report["files"].items():
        image = read_png(out / path)
        assert image.ndim == 3 and image.shape[0] > 100 and np.isfinite(image).all(), key
        assert image[..., :3].std() > 0.01, key  # not a blank figure


def test_every_method_is_present_and_labelled(first_run):
    _, report, _ = first_run
    rows = {r["method"]: r for r in report["methods"]}
    expected = {f"{p} + {f}" for p in PATTERNS for f in FILTERS}
    expected |= {"cycles native blackman-harris 1.5", "cycles native box"}
    expected |= {f"reference + {f}" for f in FILTERS}
    assert expected <= set(rows)
    # The native Blackman-Harris baseline brings its own reference filter along.
    assert "reference + cycles-blackman-harris" in rows
    for row in rows.values():
        assert row["kind"] in ("custom", "native", "reference")
        assert math.isfinite(row["rmse"]) and row["rmse"] >= 0
        assert math.isfinite(row["max_error"]) and row["max_error"] >= row["rmse"]
        assert row["reference"] in rows and rows[row["reference"]]["kind"] == "reference"
        assert row["seconds"] is not None and row["seconds"] > 0
    assert rows["best-candidate + mitchell"]["reference"] == "reference + mitchell"
    assert "b=0.4" in rows["best-candidate + mitchell"]["filter_spec"]
    assert "b=0.4" in rows["reference + mitchell"]["filter_spec"]
    assert rows["jittered + box"]["filter_spec"] == "Box(radius=0.5)"
    assert rows["cycles native box"]["reference"] == "reference + box"
    assert rows["cycles native box"]["samples_per_pixel"] == 2 * 1  # K·N
    assert rows["jittered + box"]["samples_per_pixel"] == 2


def test_a_reference_against_itself_has_zero_error(first_run):
    _, report, _ = first_run
    refs = [r for r in report["methods"] if r["kind"] == "reference"]
    assert refs
    for r in refs:
        assert r["rmse"] == 0 and r["max_error"] == 0 and r["display_rmse"] == 0
        assert r["flip"] in (None, 0.0)


def test_the_tested_methods_are_not_identical_to_their_reference(first_run):
    _, report, _ = first_run
    tested = [r for r in report["methods"] if r["kind"] != "reference"]
    assert all(r["rmse"] > 0 for r in tested)  # 2 spp on a checkerboard horizon cannot be exact


def test_references_are_cross_checked_against_native_cycles(first_run):
    _, report, _ = first_run
    checks = {(c["cycles_filter"], c["cycles_width"]): c for c in report["cross_checks"]}
    assert set(checks) == {("BOX", 1.0), ("BLACKMAN_HARRIS", 1.5)}
    for c in checks.values():
        assert c["samples"] == 8
        # Both are 8-sample estimates of the same filtered image: close, not equal.
        assert 0 < c["rmse"] < 0.15 and c["relative_rmse"] < 0.5


def test_markdown_table_lists_every_method(first_run):
    root, report, _ = first_run
    text = (root / "out" / "results.md").read_text()
    assert "| method | kind | seconds | RMSE | max error | display RMSE |" in text
    for row in report["methods"]:
        assert f"| {row['method']} | {row['kind']} |" in text


def test_crops_are_nearest_neighbour_magnified(first_run):
    root, report, _ = first_run
    x0, y0, x1, y1 = report["crop"]["box"]
    assert (x1 - x0, y1 - y0) == (8, 8) and 0 <= x0 and x1 <= 32 and 0 <= y0 and y1 <= 24
    row = next(r for r in report["methods"] if r["kind"] == "custom")
    crop = read_png(root / "out" / row["crop_png"])
    full = read_png(root / "out" / row["png"])
    assert crop.shape[:2] == (8 * 8, 8 * 8)
    np.testing.assert_allclose(crop[::8, ::8, :3], full[y0:y1, x0:x1, :3], atol=1 / 255)


def test_second_run_reuses_the_cache_and_renders_nothing(first_run, tmp_path):
    root, first, first_calls = first_run
    assert first["renders"]["subpasses_rendered"] > 0 and first_calls > 0
    with RenderCounter() as counter:
        second = run_compare(tmp_path / "again", root / "cache", "--crop", "4,4,12,12")
    assert counter.calls == 0
    assert second["renders"]["subpasses_rendered"] == 0 and second["renders"]["native_rendered"] == 0
    assert second["renders"]["native_cached"] == first["renders"]["native_rendered"]
    a = {r["method"]: r for r in first["methods"]}
    for row in second["methods"]:
        assert row["rmse"] == a[row["method"]]["rmse"]  # the same pixels from the cache
        assert row["render_seconds"] == pytest.approx(a[row["method"]]["render_seconds"], abs=1e-3)
    assert second["crop"] == {"box": [4, 4, 12, 12], "source": "command line", "magnify": 8}


def test_a_new_process_reuses_the_cache(tmp_path):
    """The cache must survive the process: two command-line runs, different hash seeds (Python
    randomises set order per process, which a scene fingerprint must not depend on)."""
    argv = [sys.executable, str(ROOT / "scripts" / "compare.py"), str(SCENE), "--patterns", "jittered",
            "--filters", "box", "--out", str(tmp_path / "out"), *TINY]
    reports = []
    for hash_seed in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        reports.append(json.loads((tmp_path / "out" / "results.json").read_text()))
    assert reports[0]["renders"]["subpasses_rendered"] > 0
    assert reports[1]["renders"] == {"subpasses_rendered": 0, "subpasses_cached": reports[0]["renders"]["subpasses_rendered"],
                                     "native_rendered": 0, "native_cached": reports[0]["renders"]["native_rendered"],
                                     "per_pixel_rendered": 0}


# -- user errors ---------------------------------------------------------------------------
@pytest.mark.parametrize("extra, message", [
    (["--patterns", "jittered,nope"], "'nope' is not a pattern"),
    (["--filters", "box,sinc"], "'sinc' is not a filter"),
    (["--pattern", "halton"], "takes --patterns and --filters"),
    (["--crop", "0,0,99,5"], "--crop '0,0,99,5' must satisfy"),
    (["--reference-subpasses", "0"], "--reference-subpasses 0"),
    (["--patterns", "jittered,best-candidate@bogus"], "'bogus' is not a render mode"),
    (["--patterns", "nope@atlas"], "'nope' is not a pattern"),
    (["--patterns", "grid@atlas"], "pattern 'grid' has no image-plane version for mode 'atlas'"),
    (["--patterns", "halton@camera"], "pattern 'halton' has no image-plane version for mode 'camera'"),
    (["--patterns", "best-candidate,best-candidate@shift"], "'best-candidate' twice"),
    (["--patterns", "best-candidate@mapped", "--filters", "mitchell,lanczos"], "without negative lobes only"),
    (["--patterns", "best-candidate@mapped", "--filters", "box", "--subpasses", "3"],
     "subpasses=3 must be a power of two"),
])
def test_bad_input_exits_2_with_one_message(extra, message, tmp_path, capsys):
    argv = ["compare.py", str(SCENE), "--out", str(tmp_path / "o"), *TINY, *extra]
    with RenderCounter() as counter:
        assert compare.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert counter.calls == 0


def test_per_pixel_method_without_custom_cameras_exits_2_with_the_reason(tmp_path, capsys, monkeypatch):
    from addon.blender import osl_camera

    reason = "Blender 4.4.0 has no custom cameras (needs 4.5 or newer)"
    monkeypatch.setattr(osl_camera, "custom_camera_unavailable", lambda: reason)
    argv = ["compare.py", str(SCENE), "--out", str(tmp_path / "o"), *TINY,
            "--patterns", "jittered,poisson-disk@camera"]
    with RenderCounter() as counter:
        assert compare.main(argv) == 2
    err = capsys.readouterr().err
    assert reason in err and "'poisson-disk@camera'" in err and len(err.strip().splitlines()) == 1
    assert counter.calls == 0


def test_parse_methods():
    specs = parse_methods("jittered, best-candidate@atlas,poisson-disk@camera,random@shift")
    assert [(s.pattern, s.mode, s.label) for s in specs] == [
        ("jittered", "shift", "jittered"), ("best-candidate", "atlas", "best-candidate@atlas"),
        ("poisson-disk", "camera", "poisson-disk@camera"), ("random", "shift", "random")]
    assert [s.per_pixel for s in specs] == [False, True, True, False]


# -- per-pixel methods (pattern@camera, pattern@atlas) ------------------------------------------
PER_PIXEL = ["jittered", "best-candidate@atlas", "poisson-disk@camera"]


@pytest.fixture(scope="module")
def per_pixel_run(tmp_path_factory):
    """One comparison with two per-pixel methods; records each per-pixel render call, its slot
    callbacks and the Cycles renders it made."""
    from addon.blender import jobs, osl_camera

    if osl_camera.custom_camera_unavailable() is not None:
        pytest.skip("no custom cameras in this Blender")
    root = tmp_path_factory.mktemp("compare_pp")
    calls = []
    mp = pytest.MonkeyPatch()
    real = jobs.render_frame

    def wrapper(mode, scene, settings, *, on_slot=None, **kw):
        if mode not in ("atlas", "camera"):  # the shift renders, and mapped (which has no slots)
            return real(mode, scene, settings, **kw)
        call = {"fn": mode, "slots": [], "filter": settings.filter}

        def count(k, image):
            call["slots"].append(k)
            on_slot(k, image)

        with RenderCounter() as counter:
            out = real(mode, scene, settings, on_slot=count, **kw)
        call["cycles_renders"] = counter.calls
        calls.append(call)
        return out

    mp.setattr(jobs, "render_frame", wrapper)
    try:
        argv = ["compare.py", str(SCENE), "--patterns", ",".join(PER_PIXEL), "--filters", ",".join(FILTERS),
                "--out", str(root / "out"), "--cache", str(root / "cache"), *TINY]
        assert compare.main(argv) == 0
    finally:
        mp.undo()
    return root, json.loads((root / "out" / "results.json").read_text()), calls


def test_per_pixel_methods_are_listed_with_their_mode(per_pixel_run):
    root, report, _ = per_pixel_run
    rows = {r["method"]: r for r in report["methods"]}
    assert report["settings"]["patterns"] == PER_PIXEL
    assert report["settings"]["modes"] == {"jittered": "shift", "best-candidate@atlas": "atlas",
                                           "poisson-disk@camera": "camera"}
    for label, pattern, mode in (("best-candidate@atlas", "best-candidate", "atlas"),
                                 ("poisson-disk@camera", "poisson-disk", "camera"),
                                 ("jittered", "jittered", "shift")):
        for f in FILTERS:
            row = rows[f"{label} + {f}"]
            assert (row["kind"], row["pattern"], row["mode"], row["filter"]) == ("custom", pattern, mode, f)
            assert row["reference"] == f"reference + {f}" and row["samples_per_pixel"] == 2
            assert math.isfinite(row["rmse"]) and 0 < row["rmse"] < 0.5
            assert (root / "out" / row["png"]).is_file()
    assert rows["cycles native box"]["mode"] is None and rows["reference + box"]["mode"] == "shift"
    assert "b=0.4" in rows["best-candidate@atlas + mitchell"]["filter_spec"]
    text = (root / "out" / "results.md").read_text()
    assert "| best-candidate@atlas + mitchell | custom |" in text and "`pattern@atlas`" in text
    assert (root / "out" / "contact_sheet.png").stat().st_size > 0


def test_per_pixel_methods_render_once_for_every_filter(per_pixel_run):
    root, report, calls = per_pixel_run
    K = 2
    assert sorted(c["fn"] for c in calls) == ["atlas", "camera"]
    for c in calls:
        assert sorted(c["slots"]) == list(range(K))  # each slot once, not once per filter
    by_fn = {c["fn"]: c for c in calls}
    assert by_fn["atlas"]["cycles_renders"] == 1  # both slots side by side
    assert by_fn["camera"]["cycles_renders"] == K
    assert report["renders"]["per_pixel_rendered"] == 1 + K
    rows = {r["method"]: r for r in report["methods"]}
    assert rows["best-candidate@atlas + box"]["rendered"] == 1
    assert rows["best-candidate@atlas + mitchell"]["rendered"] == 0
    # ... and yet the filters' images differ: each was reconstructed from the same slots.
    for label in ("best-candidate@atlas", "poisson-disk@camera"):
        box = read_png(root / "out" / rows[f"{label} + box"]["png"])
        mitchell = read_png(root / "out" / rows[f"{label} + mitchell"]["png"])
        assert np.abs(box[..., :3] - mitchell[..., :3]).max() > 2 / 255, label
        assert rows[f"{label} + box"]["rmse"] != rows[f"{label} + mitchell"]["rmse"]


def test_per_pixel_reconstruction_matches_the_renderers_own(tmp_path):
    """Renderer.per_pixel's accumulator for the render's own filter gives the renderer's pixels;
    the other filter comes from the same slots."""
    from addon.blender import osl_camera

    if osl_camera.custom_camera_unavailable() is not None:
        pytest.skip("no custom cameras in this Blender")
    import scenes

    scene = scenes.checker_scene(32, 24)
    renderer = Renderer(scene, tmp_path / "cache", Eta(4, quiet=True))
    settings = [SamplingSettings(pattern="best-candidate", subpasses=3, samples=1, filter=f) for f in FILTERS]
    out, images, rec, render_s = renderer.per_pixel(Spec("best-candidate", "atlas"), settings, "t")
    np.testing.assert_allclose(images[0], out.pixels, rtol=1e-6, atol=1e-7)
    assert images[1].shape == (24, 32, 4) and not np.allclose(images[0], images[1])
    assert renderer.per_pixel_slots == 3 and renderer.per_pixel_rendered == out.rendered == 1
    assert all(t > 0 for t in rec) and render_s > 0


def test_missing_scene_exits_2(tmp_path, capsys):
    assert compare.main(["compare.py", str(tmp_path / "none.blend"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err


# -- the pure helpers ----------------------------------------------------------------------
def test_auto_crop_finds_where_the_methods_disagree():
    rng = np.random.default_rng(0)
    base = rng.normal(0, 0.01, (40, 60))
    shared = base.copy()
    shared[0:10, 0:10] += 5.0  # a big error every method shares: not interesting
    a, b = shared.copy(), shared.copy()
    a[20:28, 30:38] += 1.0
    b[20:28, 30:38] -= 1.0
    assert auto_crop([a, b], 8) == (30, 20, 38, 28)


def test_auto_crop_clips_its_size_to_the_image():
    assert auto_crop([np.zeros((5, 7)), np.ones((5, 7))], 32) == (0, 0, 7, 5)


def test_cycles_equivalents():
    assert cycles_equivalent(filters.make("box")) == ("BOX", 1.0)
    assert cycles_equivalent(filters.make("blackman-harris")) == ("BLACKMAN_HARRIS", 1.5)
    assert cycles_equivalent(filters.make("cycles-gaussian", cycles_width=2.0)) == ("GAUSSIAN", 2.0)
    assert cycles_equivalent(filters.make("mitchell")) is None
    assert cycles_equivalent(filters.make("box", radius=1.0)) is None


def test_a_mapped_method_is_the_box_image_in_one_render(tmp_path):
    """pattern@mapped: one Cycles render per filter without negative lobes (Mitchell is
    skipped); its box image is the one the atlas reconstructs from its slots."""
    from addon.blender import osl_camera

    if osl_camera.custom_camera_unavailable() is not None:
        pytest.skip("no custom cameras in this Blender")
    argv = ["compare.py", str(SCENE), "--patterns", "best-candidate@mapped,best-candidate@atlas",
            "--filters", "box,mitchell", "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache"), *TINY]
    assert compare.main(argv) == 0
    report = json.loads((tmp_path / "out" / "results.json").read_text())
    rows = {r["method"]: r for r in report["methods"]}
    assert "best-candidate@mapped + box" in rows and "best-candidate@mapped + mitchell" not in rows
    mapped, atlas = rows["best-candidate@mapped + box"], rows["best-candidate@atlas + box"]
    assert mapped["mode"] == "mapped" and mapped["rendered"] == 1 and mapped["samples_per_pixel"] == 2
    assert report["renders"]["per_pixel_rendered"] == 2  # one each
    a = read_png(tmp_path / "out" / mapped["png"])
    b = read_png(tmp_path / "out" / atlas["png"])
    assert np.abs(a - b).max() <= 1 / 255 + 1e-6  # pure emission: the same samples
    assert abs(mapped["rmse"] - atlas["rmse"]) < 1e-4
