"""Render Animation (``custom_sampling.render_animation``) in background mode: real Cycles renders of
a tiny animated scene, real EXR files, Blender's Overwrite and Placeholders rules, and a
``blender -b``-style process that renders a saved .blend with its saved panel settings and is
interrupted mid-animation.  Esc in a window is tests/gui/drive.py's (test_gui.py)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
import addon  # noqa: E402
from addon.blender.animation import FramePlan  # noqa: E402
from addon.blender.scene_state import snapshot  # noqa: E402
from addon.blender.ui.result_image import RESULT_IMAGE  # noqa: E402
from addon.blender.ui.status import STATUS  # noqa: E402
from addon.core import exr_io  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def registered():
    addon.register()
    yield
    addon.unregister()


def animated_scene(tmp_path, frames=(1, 3), subpasses=2, samples=1):
    """The checkerboard turning between the first and last frame: every frame looks different."""
    scene = scenes.checker_scene(32, 24)
    plane = next(o for o in scene.objects if o.type == "MESH")
    for frame, angle in zip(frames, (0.37, 0.97)):
        plane.rotation_euler = (0, 0, angle)
        plane.keyframe_insert("rotation_euler", frame=frame)
    scene.frame_start, scene.frame_end, scene.frame_step = frames[0], frames[1], 1
    scene.frame_set(frames[0])
    cs = scene.custom_sampling
    cs.subpasses, cs.samples = subpasses, samples
    cs.use_cache = False  # every frame really renders (a single-frame render below is compared)
    cs.output_path = str(tmp_path / "frame_####.exr")
    return scene


def frame_file(tmp_path, frame):
    return tmp_path / f"frame_{frame:04d}.exr"


def exrs(folder):
    return sorted(p.name for p in Path(folder).iterdir() if p.suffix == ".exr" and p.is_file())


def read(path):
    pixels, _channels, meta = exr_io.read_exr(path)
    return pixels, meta


def test_writes_every_frame_of_the_range_by_its_step_with_its_number(registered, tmp_path):
    scene = animated_scene(tmp_path, frames=(1, 5))
    scene.frame_step = 2
    scene.frame_set(4)  # the user's frame, not in the range: put back afterwards
    before = snapshot(scene)
    assert bpy.ops.custom_sampling.render_animation() == {"FINISHED"}
    assert exrs(tmp_path) == ["frame_0001.exr", "frame_0003.exr", "frame_0005.exr"]
    assert snapshot(scene) == before and scene.frame_current == 4
    assert STATUS.text.startswith("Done: 3 of 3 frames rendered (1, 3, 5)"), STATUS.text
    images = {f: read(frame_file(tmp_path, f)) for f in (1, 3, 5)}
    assert [images[f][1]["frame"] for f in (1, 3, 5)] == [1, 3, 5]
    # The scene turns, so each frame's own picture is in its file: frame 3 is what the Render
    # button renders at frame 3, and not what it renders at frame 1 or 5.
    scene.frame_set(3)
    scene.custom_sampling.output_path = str(tmp_path / "single" / "still.exr")
    (tmp_path / "single").mkdir()
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    still, meta = read(tmp_path / "single" / "still.exr")
    assert meta["frame"] == 3
    np.testing.assert_allclose(images[3][0], still, atol=1e-6)
    for other in (1, 5):
        assert np.abs(images[other][0] - still).mean() > 0.05, other


def test_the_result_image_is_the_last_frame_and_a_path_without_hash_gets_numbers(registered, tmp_path):
    scene = animated_scene(tmp_path, frames=(7, 8))
    scene.custom_sampling.output_path = str(tmp_path / "shot.exr")
    assert bpy.ops.custom_sampling.render_animation("INVOKE_DEFAULT") == {"FINISHED"}  # no window: blocking
    # Without '#' the number goes before the extension, as scripts/render.py --frames names them.
    assert exrs(tmp_path) == ["shot_0007.exr", "shot_0008.exr"]
    last, _ = read(tmp_path / "shot_0008.exr")
    img = bpy.data.images[RESULT_IMAGE]
    shown = np.empty(len(img.pixels), np.float32)
    img.pixels.foreach_get(shown)
    np.testing.assert_array_equal(shown.reshape(24, 32, 4)[::-1], last)


def test_overwrite_off_skips_existing_frames_and_renders_the_missing_ones(registered, tmp_path):
    scene = animated_scene(tmp_path)
    scene.render.use_overwrite = False
    scene.render.use_placeholder = False
    existing = frame_file(tmp_path, 2)
    existing.write_bytes(b"frame 2 from an earlier render")
    os.utime(existing, (1_000_000_000, 1_000_000_000))
    assert bpy.ops.custom_sampling.render_animation() == {"FINISHED"}
    assert exrs(tmp_path) == ["frame_0001.exr", "frame_0002.exr", "frame_0003.exr"]
    assert existing.read_bytes() == b"frame 2 from an earlier render"
    assert existing.stat().st_mtime == 1_000_000_000
    assert [read(frame_file(tmp_path, f))[1]["frame"] for f in (1, 3)] == [1, 3]
    assert "2 of 3 frames rendered (1, 3), 1 skipped" in STATUS.text, STATUS.text
    # Nothing left to render: the operator says so and writes nothing.
    mtimes = {p: p.stat().st_mtime_ns for p in tmp_path.iterdir()}
    assert bpy.ops.custom_sampling.render_animation() == {"FINISHED"}
    assert "0 of 3 frames rendered, 3 skipped" in STATUS.text, STATUS.text
    assert {p: p.stat().st_mtime_ns for p in tmp_path.iterdir()} == mtimes
    # Overwrite on (Blender's default): every frame is rendered again, the old file replaced.
    scene.render.use_overwrite = True
    assert bpy.ops.custom_sampling.render_animation() == {"FINISHED"}
    assert read(existing)[1]["frame"] == 2


def test_placeholders_are_written_before_a_frame_and_another_instances_are_skipped(registered, tmp_path):
    scene = animated_scene(tmp_path)
    scene.render.use_overwrite = False
    scene.render.use_placeholder = True
    claimed = frame_file(tmp_path, 2)
    claimed.touch()  # another Blender instance is rendering frame 2: its empty placeholder
    seen = []

    def at_render(scn, *_args):  # every Cycles render of the animation: is the frame's file there?
        path = frame_file(tmp_path, scn.frame_current)
        seen.append((scn.frame_current, path.exists() and path.stat().st_size))

    bpy.app.handlers.render_pre.append(at_render)
    try:
        assert bpy.ops.custom_sampling.render_animation() == {"FINISHED"}
    finally:
        bpy.app.handlers.render_pre.remove(at_render)
    # Both subpasses of frames 1 and 3 rendered while an empty placeholder held the name.
    assert seen == [(1, 0), (1, 0), (3, 0), (3, 0)], seen
    assert claimed.stat().st_size == 0, "the other instance's placeholder was touched"
    assert all(frame_file(tmp_path, f).stat().st_size > 0 for f in (1, 3))
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")], "temp files left"


def test_frame_plan_removes_only_its_own_empty_placeholder(registered, tmp_path):
    scene = animated_scene(tmp_path)
    scene.render.use_overwrite, scene.render.use_placeholder = False, True
    plan = FramePlan(scene, str(tmp_path / "frame_####.exr"))
    assert plan.claim() == 1 and frame_file(tmp_path, 1).stat().st_size == 0
    plan.release()  # cancelled or failed: the placeholder goes
    assert not frame_file(tmp_path, 1).exists() and plan.current is None
    frame_file(tmp_path, 2).touch()  # another instance's placeholder: skipped, and kept
    assert plan.claim() == 3 and plan.skipped == [2]
    frame_file(tmp_path, 3).write_bytes(b"written")  # not empty any more: not ours to remove
    plan.release()
    assert frame_file(tmp_path, 2).stat().st_size == 0
    assert frame_file(tmp_path, 3).read_bytes() == b"written"
    assert plan.claim() is None and plan.finished == []
    # A finished frame's EXR replaced the placeholder: release() afterwards removes nothing.
    plan = FramePlan(scene, str(tmp_path / "other_#.exr"))
    assert plan.claim() == 1
    plan.finish(1)
    plan.release()
    assert (tmp_path / "other_1.exr").exists() and plan.finished == [1]


@pytest.mark.parametrize("change, message", [
    (lambda s, t: setattr(s.custom_sampling, "output_path", " "), "output path is empty"),
    (lambda s, t: (t / "frame_0002.exr").mkdir(), "is a folder, not a file"),
    (lambda s, t: setattr(s.custom_sampling, "output_path", str(t / "nope" / "f_#.exr")), "does not exist"),
])
def test_bad_ranges_and_outputs_are_refused_before_anything_renders(registered, tmp_path, change, message):
    scene = animated_scene(tmp_path)
    scene.render.use_placeholder = True
    change(scene, tmp_path)
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.custom_sampling.render_animation()
    assert exrs(tmp_path) == [] and STATUS.text.startswith("Failed"), STATUS.text
    assert not (tmp_path / "frame_0001.exr").exists(), "a placeholder was written"


BACKGROUND_SCRIPT = """
import signal, sys
sys.path.insert(0, {root!r})
signal.signal(signal.SIGINT, signal.default_int_handler)  # pytest may run us with SIGINT ignored
import bpy, addon
addon.register()
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
if sys.argv[2] == "interrupt":
    def at_render(scene, *_):
        if scene.frame_current == 2 and at_render.first:
            # Frame 2's first subpass: wait here (a signal does not end the wait) until the test
            # has pressed Ctrl+C, so that it lands inside frame 2 however loaded the machine is.
            at_render.first = False
            print("rendering frame 2", flush=True)
            sys.stdin.readline()
    at_render.first = True
    bpy.app.handlers.render_pre.append(at_render)
print("returned", bpy.ops.custom_sampling.render_animation(), flush=True)
"""


def test_background_process_renders_the_saved_settings_and_ctrl_c_keeps_finished_frames(registered, tmp_path):
    """A separate Python with bpy, the way ``blender -b shot.blend --python-expr`` runs it: the .blend's
    own panel settings (K, N, output '//frames/...', Placeholders), then Ctrl+C during frame 2."""
    scene = animated_scene(tmp_path, subpasses=4)
    scene.render.use_overwrite, scene.render.use_placeholder = False, True
    scene.custom_sampling.output_path = "//frames/f_###.exr"  # relative to the .blend
    blend = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    frames = tmp_path / "frames"
    frames.mkdir()
    script = BACKGROUND_SCRIPT.format(root=str(ROOT))

    proc = subprocess.Popen([sys.executable, "-c", script, str(blend), "interrupt"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines, finished = [], None
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("rendering frame 2"):
                finished = (frames / "f_001.exr").read_bytes()  # published before frame 2 began
                assert (frames / "f_002.exr").stat().st_size == 0, "frame 2's placeholder"
                proc.send_signal(signal.SIGINT)
                proc.stdin.write("go\n")
                proc.stdin.flush()
                break
        out = "".join(lines) + proc.communicate(timeout=120)[0]
    finally:
        proc.kill()
    assert "returned {'CANCELLED'}" in out, out[-3000:]
    assert "cancelled after 1 of 4 subpasses of frame 2" in out, out[-3000:]
    assert exrs(frames) == ["f_001.exr"], out[-3000:]  # frame 2's placeholder removed, no frame 3
    assert (frames / "f_001.exr").read_bytes() == finished
    assert not list(frames.glob(".*")), "a temp file was left"

    # Run again: frame 1 exists (Overwrite off) and is kept, frames 2 and 3 render.
    done = subprocess.run([sys.executable, "-c", script, str(blend), "all"], capture_output=True, text=True,
                          timeout=120)
    assert "returned {'FINISHED'}" in done.stdout, done.stdout[-3000:] + done.stderr[-3000:]
    assert "2 of 3 frames rendered (2-3), 1 skipped" in done.stdout, done.stdout[-3000:]
    assert exrs(frames) == ["f_001.exr", "f_002.exr", "f_003.exr"]
    assert (frames / "f_001.exr").read_bytes() == finished
    for f in (2, 3):
        pixels, meta = read(frames / f"f_{f:03d}.exr")
        assert meta["frame"] == f and meta["subpasses"] == 4 and pixels.shape == (24, 32, 4)
