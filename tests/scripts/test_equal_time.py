"""scripts/equal_time.py: the equal-time arithmetic on its own, then a tiny real run (Cycles
through bpy, real files), and the demo's one-line summary of the checker card."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

from kit import metrics  # noqa: E402
from kit.compare import equal_time as et  # noqa: E402
from kit.compare.equal_time import NativeRun  # noqa: E402


# -- the arithmetic ---------------------------------------------------------------------------
def test_seconds_per_sample_pools_every_run():
    runs = [NativeRun(64, 3.2), NativeRun(80, 4.8)]
    assert et.seconds_per_sample(runs) == pytest.approx(8.0 / 144)
    assert et.samples_for(runs, 4.0) == round(4.0 * 144 / 8.0)  # 72
    assert et.samples_for([NativeRun(64, 3.2)], 0.001) == 1  # never below one sample


def test_fits_lets_cycles_run_a_little_longer_but_hardly_shorter():
    assert et.fits(NativeRun(64, 1.07), 1.0) and et.fits(NativeRun(64, 0.975), 1.0)
    assert not et.fits(NativeRun(64, 0.96), 1.0)  # 4 % less time for Cycles: too generous to us
    assert not et.fits(NativeRun(64, 1.09), 1.0)


def test_the_equal_time_run_is_cycles_best_run_within_our_time():
    runs = [NativeRun(64, 0.90, error=0.019), NativeRun(70, 1.02, error=0.021), NativeRun(90, 1.30, error=0.015)]
    # 64 spp (a power of two, where Cycles' blue noise is at its best) beats 70 spp in less time;
    # 90 spp would beat both but took 30 % more than ours.
    assert et.equal_time_run(runs, 1.0).samples == 64
    assert et.equal_time_run(runs, 1.0, longer=0.35).samples == 90
    assert et.equal_time_run(runs[:2] + [NativeRun(72, 1.079, error=0.018)], 1.0).samples == 72  # within 8 %
    # Every run took longer: the quickest, Cycles' benefit of the doubt.
    slow = [NativeRun(64, 1.5, error=0.01), NativeRun(32, 1.2, error=0.02)]
    assert et.equal_time_run(slow, 1.0).samples == 32
    with pytest.raises(ValueError, match="no error"):
        et.equal_time_run([NativeRun(64, 1.0)], 1.0)


def test_next_samples_stops_once_a_run_fits_and_otherwise_aims_at_the_pooled_rate():
    assert et.next_samples([NativeRun(64, 1.0)], 1.02) is None
    assert et.next_samples([NativeRun(64, 3.2)], 4.0) == 80  # 4.0 s at 0.05 s a sample
    # Pooled over both runs: 6.8 s / 144 samples, so 3.9 s is 83 samples.
    assert et.next_samples([NativeRun(64, 3.2), NativeRun(80, 3.6)], 3.9) == 83
    # At most MAX_NATIVE_TRIES runs.
    many = [NativeRun(10 * (i + 1), 0.1 * (i + 1)) for i in range(et.MAX_NATIVE_TRIES)]
    assert et.next_samples(many, 10.0) is None


def test_a_repeated_estimate_moves_one_sample_towards_the_missing_side():
    # 6.0 s / 120 samples: 4.0 s is 80 samples, already rendered.
    assert et.next_samples([NativeRun(80, 3.6), NativeRun(40, 2.4)], 4.0) == 81  # 80 ran short
    assert et.next_samples([NativeRun(80, 4.4), NativeRun(40, 1.6)], 4.0) == 79  # 80 ran long
    assert et.next_samples([NativeRun(1, 2.0)], 1.0) is None  # no count below one sample


def test_bad_runs_and_times_are_named():
    with pytest.raises(ValueError, match="no native run"):
        et.seconds_per_sample([])
    with pytest.raises(ValueError, match="samples=0"):
        et.seconds_per_sample([NativeRun(0, 1.0)])
    with pytest.raises(ValueError, match="nan"):
        et.samples_for([NativeRun(8, 1.0)], math.nan)
    with pytest.raises(ValueError, match="-1"):
        et.without_noise(-1.0, 0.0)


def test_noise_of_two_halves_is_taken_out_of_an_error():
    """A test image with a known error, scored against a noisy reference of two halves: the
    halves give the reference's noise, and removing it recovers the known error."""
    rng = np.random.default_rng(7)
    truth = rng.uniform(0.1, 0.9, (64, 64, 3))
    test = truth + rng.normal(0.0, 0.02, truth.shape)  # RMSE 0.02 against the truth
    a = truth + rng.normal(0.0, 0.03, truth.shape)  # halves: the mean has noise 0.03 / sqrt(2)
    b = truth + rng.normal(0.0, 0.03, truth.shape)
    noise = et.noise_rmse(a, b, metrics.rmse)
    assert noise == pytest.approx(0.03 / math.sqrt(2), rel=0.03)
    measured = metrics.rmse(test, (a + b) / 2)
    assert measured == pytest.approx(math.hypot(0.02, 0.03 / math.sqrt(2)), rel=0.03)
    assert et.without_noise(measured, noise) == pytest.approx(0.02, rel=0.05)
    assert et.without_noise(0.01, 0.02) == 0.0  # all noise


def test_verdict_says_who_won_and_by_how_much():
    line = et.verdict("best-candidate + Blackman-Harris 1.5", 2.31, 0.0120, "Blackman-Harris 1.5", 71, 2.35,
                      0.0200, "RMSE of x/(1+x)")
    assert line.startswith("At equal time (2.31 s; Cycles' best run in that time: 71 spp, 2.35 s)")
    assert "best-candidate + Blackman-Harris 1.5 wins: 0.60× the error of Cycles' default" in line
    assert "0.012 against 0.02" in line
    lost = et.verdict("ours", 1.0, 0.03, "BH", 64, 1.0, 0.02, "RMSE")
    assert "Cycles' default (BH) wins: ours has 1.50× its error" in lost
    assert "tie" in et.verdict("ours", 1.0, 0.0, "BH", 64, 1.0, 0.0, "RMSE")
    with pytest.raises(ValueError, match="cycles_error nan"):
        et.verdict("ours", 1.0, 0.01, "BH", 64, 1.0, math.nan, "RMSE")


def test_card_line_lists_each_filter_lowest_first():
    import demo

    report = {"settings": {"subpasses": 16, "samples": 1},
              "methods": [{"method": "reference + box", "kind": "reference", "reference": "reference + box", "rmse": 0.0},
                          {"method": "jittered + box", "kind": "custom", "reference": "reference + box", "rmse": 0.033},
                          {"method": "best-candidate + box", "kind": "custom", "reference": "reference + box", "rmse": 0.040},
                          {"method": "cycles native box", "kind": "native", "reference": "reference + box", "rmse": 0.029},
                          {"method": "jittered + mitchell", "kind": "custom", "reference": "reference + mitchell",
                           "rmse": 0.031}]}
    line = demo.card_line(report)
    assert line.endswith("box: cycles native box 0.029, jittered 0.033, best-candidate 0.040; mitchell: jittered 0.031")
    assert "16 spp" in line


# -- a tiny real run --------------------------------------------------------------------------
SCENE = ROOT / "blend" / "dof_subject.blend"
TINY = ["--resolution", "32x24", "--subpasses", "2", "--samples", "1", "--reference-samples", "8",
        "--filters", "cycles-blackman-harris,mitchell", "--crop-size", "8", "--quiet"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    pytest.importorskip("bpy")
    import equal_time

    root = tmp_path_factory.mktemp("equal_time")
    argv = ["equal_time.py", str(SCENE), "--out", str(root / "out"), "--cache", str(root / "cache"), *TINY]
    assert equal_time.main(argv) == 0
    first = json.loads((root / "out" / "results.json").read_text())
    assert equal_time.main(argv[:3] + [str(root / "again"), *argv[4:]]) == 0
    again = json.loads((root / "again" / "results.json").read_text())
    return root, first, again


def test_it_writes_every_file_with_the_verdict_first(tiny_run):
    root, report, _ = tiny_run
    out = root / "out"
    for name in ("contact_sheet.png", "crops.png", "results.json", "results.md"):
        assert (out / name).stat().st_size > 0, name
    for m in report["methods"]:
        assert (out / m["png"]).is_file() and (out / m["crop_png"]).is_file()
    assert (out / "images" / "best-candidate-blackman-harris-1.5.exr").is_file()
    md = (out / "results.md").read_text()
    assert md.splitlines()[2] == f"**{report['verdict']}.**"
    assert report["verdict"].startswith("At equal time (")


def test_the_verdict_compares_ours_with_the_equal_time_native_run(tiny_run):
    _, report, _ = tiny_run
    ours = report["methods"][0]
    assert ours["kind"] == "custom" and ours["filter"] == "cycles-blackman-harris" and ours["samples_per_pixel"] == 2
    runs = report["native_runs"]
    assert runs[0]["samples"] == 2 and 1 <= len(runs) <= et.MAX_NATIVE_TRIES  # equal samples first
    chosen = [r for r in runs if r["equal_time"]]
    assert len(chosen) == 1
    cycles = next(m for m in report["methods"] if m["kind"] == "native" and "equal time" in m["role"])
    assert cycles["samples_per_pixel"] == chosen[0]["samples"] and cycles["seconds"] == chosen[0]["seconds"]
    assert (f"At equal time ({ours['seconds']:.2f} s; Cycles' best run in that time: "
            f"{cycles['samples_per_pixel']} spp, {cycles['seconds']:.2f} s)") in report["verdict"]
    # Its best within our time (+8 %): no run in the budget had a lower error.
    budget = [r for r in runs if r["seconds"] <= ours["seconds"] * (1 + et.LONGER)]
    if budget:
        assert chosen[0]["rmse_c"] == min(r["rmse_c"] for r in budget)
    assert cycles["rmse_c"] == pytest.approx(chosen[0]["rmse_c"], abs=2e-6)
    ratio = ours["rmse_c"] / cycles["rmse_c"] if cycles["rmse_c"] else math.inf
    assert (f"{ratio:.2f}×" in report["verdict"]) or ("tie" in report["verdict"])
    # Both are scored against the same reference, Cycles' filter reconstructed from jittered subpasses.
    assert ours["reference"] == cycles["reference"] == "reference: jittered + Blackman-Harris 1.5"


def test_errors_have_the_reference_noise_taken_out(tiny_run):
    _, report, _ = tiny_run
    noise = {r["name"]: r for r in report["references"]}
    for m in report["methods"]:
        ref = noise[m["reference"]]
        assert ref["noise_rmse_c"] > 0 and ref["samples"] == 8
        assert m["rmse_c"] == pytest.approx(et.without_noise(m["rmse_c_measured"], ref["noise_rmse_c"]), abs=2e-6)
        assert m["rmse_c"] <= m["rmse_c_measured"]


def test_a_second_run_takes_the_reference_from_the_cache_and_times_again(tiny_run):
    _, first, again = tiny_run
    assert not any(r["cached"] for r in first["references"])
    assert all(r["cached"] for r in again["references"])
    assert [r["noise_rmse_c"] for r in again["references"]] == [r["noise_rmse_c"] for r in first["references"]]
    # The timed renders are rendered again (never from the cache), to the same pixels.
    assert again["methods"][0]["rmse_c_measured"] == first["methods"][0]["rmse_c_measured"]
    assert again["native_runs"][0]["samples"] == first["native_runs"][0]["samples"]


def test_native_render_restores_the_scenes_sampling_pattern():
    bpy = pytest.importorskip("bpy")
    from kit import native

    bpy.ops.wm.open_mainfile(filepath=str(SCENE))
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 16, 12, 100
    before = scene.cycles.sampling_pattern
    assert before != native.DEFAULT_SAMPLING_PATTERN  # the scenes pin Tabulated Sobol
    seen = []

    @bpy.app.handlers.persistent
    def pre(scene_, *_):
        seen.append(scene_.cycles.sampling_pattern)

    bpy.app.handlers.render_pre.append(pre)
    try:
        native.render(scene, "BLACKMAN_HARRIS", 1.5, 2, sampling_pattern=native.DEFAULT_SAMPLING_PATTERN)
    finally:
        bpy.app.handlers.render_pre.remove(pre)
    assert seen == [native.DEFAULT_SAMPLING_PATTERN]
    assert scene.cycles.sampling_pattern == before


@pytest.mark.parametrize("extra, message", [
    (["--filter", "box"], "takes --filters"),
    (["--reference-samples", "1"], "--reference-samples 1 must be at least twice --samples"),
    (["--filters", "box,nope"], "'nope' is not a filter"),
    (["--magnify", "0"], "--magnify 0"),
])
def test_bad_input_exits_2_with_one_message(extra, message, tmp_path, capsys):
    pytest.importorskip("bpy")
    import equal_time

    assert equal_time.main(["equal_time.py", str(SCENE), "--out", str(tmp_path / "o"), *TINY, *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_reset_session_gives_the_fresh_blue_noise_image_after_a_longer_render():
    """Cycles' default (blue noise) under persistent data keeps the longest render's sequence
    length; after ``reset_session`` a persistent render is the fresh one, bit for bit."""
    bpy = pytest.importorskip("bpy")
    from kit import native

    bpy.ops.wm.open_mainfile(filepath=str(SCENE))
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 16, 12, 100
    pattern = native.DEFAULT_SAMPLING_PATTERN
    fresh = native._render(scene, "BLACKMAN_HARRIS", 1.5, 16, None, persistent=False, pattern=pattern).pixels
    native.render(scene, "BLACKMAN_HARRIS", 1.5, 32, sampling_pattern=pattern)  # a longer one first
    native.reset_session(scene, "BLACKMAN_HARRIS", 1.5, sampling_pattern=pattern)
    after = native.render(scene, "BLACKMAN_HARRIS", 1.5, 16, sampling_pattern=pattern).pixels
    np.testing.assert_array_equal(after, fresh)


def test_the_demo_prints_at_most_40_lines_none_of_them_blenders(tmp_path):
    pytest.importorskip("bpy")
    import subprocess
    import sys

    from addon.core import render_log

    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "demo.py"), "--out", str(tmp_path / "demo"),
                        "--resolution", "32x24", "--card-resolution", "32x24"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    lines = (p.stdout + p.stderr).splitlines()
    assert len(lines) <= 40, lines
    assert not [line for line in lines if render_log.is_blender_line(line) or "CUEW" in line], lines
    assert any(line.startswith("At equal time (") for line in lines)
    assert any(line.startswith("Checker card (no noise") for line in lines)
    log = (tmp_path / "demo" / "demo.log").read_text()
    assert "Saved: '" in log or "Read blend" in log or "reference" in log  # the steps' own lines went there


def test_the_checker_sheets_verdict_says_where_ours_loses():
    from kit.compare.comparison import verdict
    from kit.compare.measure import Method

    def method(name, kind, rmse, seconds):
        m = Method.__new__(Method)
        m.name, m.kind, m.reference, m.seconds, m.extra = name, kind, "reference + box", seconds, {"rmse": rmse}
        return m

    line = verdict([method("jittered + box", "custom", 0.042, 0.19), method("cycles native box", "native", 0.034, 0.05)])
    assert line == ("jittered + box: HIGHER error than cycles native box (RMSE 0.042 against 0.034), "
                    "3.8x its time (0.19 s against 0.05 s)")
    line = verdict([method("jittered + box", "custom", 0.030, 0.19), method("cycles native box", "native", 0.034, 0.05)])
    assert line.startswith("jittered + box: lower error than cycles native box")
