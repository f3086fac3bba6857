"""Where a render's time goes: the StageClock's split of real Cycles renders, render.py --profile,
and the overhead benchmark's whole-process native baseline."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

import scenes  # noqa: E402
from render_cli import assert_refused, run_cli  # noqa: E402

import bpy  # noqa: E402

from addon.blender import jobs  # noqa: E402
from addon.blender.jobs.render_stages import STAGES, StageClock  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.compat
def test_the_stage_clock_splits_a_cycles_render_into_stages_that_sum_to_its_time():
    scene = scenes.lit_scene(32, 24)
    scene.cycles.samples = 4
    scene.render.filepath = str(Path(jobs.fast_temp_dir()) / "cs_stage_clock_test.exr")
    scene.render.use_file_extension = False
    scene.render.image_settings.file_format = "OPEN_EXR"
    import time

    with StageClock() as clock:
        clock.mark()
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        split = clock.split()
        total = time.perf_counter() - t
    Path(scene.render.filepath).unlink()
    assert set(split) == set(STAGES) and all(v >= 0 for v in split.values())
    # Cycles' status lines were read: path tracing is a stage of its own, not the whole call.
    assert 0 < split["trace"] < total and split["sync"] > 0
    assert sum(split.values()) == pytest.approx(total, abs=1e-3)
    # Left, the clock's handlers are gone.
    assert not any(getattr(h, "__qualname__", "").startswith("StageClock") for h in bpy.app.handlers.render_stats)


@pytest.mark.compat
def test_a_job_profiles_every_task_and_its_stages_add_up_to_its_timings():
    scene = scenes.lit_scene(32, 24)
    out = jobs.render_frame("shift", scene, SamplingSettings(subpasses=3, samples=2), noise_probe=True)
    tasks = out.profile
    assert [t["task"] for t in tasks] == ["noise probe 1/2 (frame)", "noise probe 2/2 (frame)",
                                          "subpass 0 over (0, 0, 32, 24)", "subpass 1 over (0, 0, 32, 24)",
                                          "subpass 2 over (0, 0, 32, 24)"]
    subpasses = tasks[2:]
    for stage in STAGES + ("exr_read", "cycles"):
        assert sum(t[stage] for t in subpasses) == pytest.approx(out.timings[stage], abs=1e-9)
    # The frame's reconstruction is the subpasses' adds and the final result().
    assert 0 < sum(t["reconstruct"] for t in subpasses) < out.timings["reconstruct"]
    assert all(t["trace"] > 0 for t in tasks)


@pytest.mark.compat
def test_render_py_profile_writes_the_process_stages_and_every_subpass(tmp_path):
    blend = ROOT / "blend" / "interior.blend"
    prof = tmp_path / "profile.json"
    p = run_cli(blend, "--subpasses", "2", "--samples", "2", "--resolution", "32x24", "--out",
                tmp_path / "o.exr", "--profile", prof, "--quiet")
    assert p.returncode == 0, p.stderr
    data = json.loads(prof.read_text())
    st = data["stages"]
    assert {"start_and_imports", "imports_and_checks", "scene_open", "total"} <= set(st)
    assert 0 < st["start_and_imports"] < st["total"]
    (frame,) = data["frames"]
    assert frame["subpasses_rendered"] == 2 and frame["write_seconds"] > 0
    assert [t["task"] for t in frame["tasks"]][-2:] == ["subpass 0 over (0, 0, 32, 24)", "subpass 1 over (0, 0, 32, 24)"]
    # The job's parts (the probe's whole renders, the subpasses' stages, reads and adds) lie inside
    # the frame's time, which lies inside the process's.
    inside = sum(frame["timings"][k] for k in STAGES + ("exr_read", "reconstruct", "cache", "probe", "pattern"))
    assert inside <= frame["render_seconds"] <= st["total"]


def test_an_unwritable_profile_path_is_refused_before_rendering(tmp_path):
    out = tmp_path / "o.exr"
    p = run_cli(ROOT / "blend" / "interior.blend", "--subpasses", "2", "--resolution", "32x24", "--out", out,
                "--profile", tmp_path / "missing" / "p.json")
    assert_refused(p, "does not exist", out)


def test_the_native_process_renders_and_profiles_the_baseline(tmp_path):
    prof, exr = tmp_path / "n.json", tmp_path / "n.exr"
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "kit" / "native_process.py"),
                        str(ROOT / "blend" / "interior.blend"), "--resolution", "32x24", "--samples", "2",
                        "--out", str(exr), "--profile", str(prof)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    st = json.loads(prof.read_text())["stages"]
    assert set(st) == {"start_and_imports", "scene_open", *STAGES} and st["trace"] > 0
    from addon.core import exr_io

    pixels = exr_io.read_exr(exr)[0]
    assert pixels.shape[:2] == (24, 32) and pixels[..., :3].max() > 0


def test_overhead_cases_are_checked_with_a_message_naming_the_case():
    from kit.benchmark.overhead import parse_cases

    (case,) = parse_cases("interior:320x240:16x4")
    assert (case.scene, case.width, case.height, case.k, case.n) == ("interior", 320, 240, 16, 4)
    for bad, message in (("interior:320x240", "SCENE:WxH:KxN"), ("interior:320x240:16", "is not KxN"),
                         ("interior:320x240:0x4", "at least 1"), ("nowhere:32x24:2x2", "no scene")):
        with pytest.raises(ValueError, match=message):
            parse_cases(bad)


# -- overlap: subpass k is added on a worker thread while Cycles renders k + 1 -------------------
def _render(scene, settings, overlap, **kw):
    with jobs.make_job("shift", scene, settings, **kw) as job:
        return jobs.run_blocking(job, overlap=overlap), job


def test_overlapped_adds_give_the_serial_image_bit_for_bit(tmp_path):
    scene = scenes.lit_scene(48, 36)
    st = SamplingSettings(subpasses=6, samples=2, filter="mitchell", radius=2.0)
    serial, _ = _render(scene, st, overlap=False)
    overlapped, job = _render(scene, st, overlap=True, cache_dir=tmp_path)
    assert job._overlapping() and not job._adds.started  # used, and shut down on leaving
    assert not _render(scene, st, overlap=False)[1]._overlapping()
    # By default only a GPU render overlaps: on the CPU the worker would take Cycles' cores.
    assert scene.cycles.device == "CPU" and not _render(scene, st, overlap=None)[1]._overlapping()
    assert np.array_equal(serial.pixels, overlapped.pixels)
    tasks = [t for t in overlapped.profile if t["task"].startswith("subpass")]
    assert len(tasks) == 6 and all(t["reconstruct"] > 0 and t["exr_read"] > 0 and t["cache"] > 0 for t in tasks)
    # The cache got every subpass from the worker thread: a re-filter renders nothing.
    again = jobs.render_frame("shift", scene, st, cache_dir=tmp_path, refilter_only=True)
    assert again.rendered == 0 and np.array_equal(again.pixels, serial.pixels)


def test_a_failed_read_while_overlapping_ends_the_render_and_leaves_nothing_behind():
    scene = scenes.lit_scene(32, 24)
    before = (scene.camera.data.shift_x, scene.cycles.samples, scene.render.filepath)
    st = SamplingSettings(subpasses=4, samples=1)
    with pytest.raises(jobs.RenderError, match="subpass 1 could not be read"):
        with jobs.make_job("shift", scene, st) as job:
            read = job._read

            def failing_read(path, task):
                if task.subpass == 1:
                    raise jobs.RenderError("subpass 1 could not be read")
                return read(path, task)

            job._read = failing_read
            jobs.run_blocking(job, overlap=True)
    assert (scene.camera.data.shift_x, scene.cycles.samples, scene.render.filepath) == before
    assert not list(Path(jobs.fast_temp_dir()).glob(f"{job.temps.tag}_*"))
