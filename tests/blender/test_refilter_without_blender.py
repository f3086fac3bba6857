"""scripts/refilter.py: the cache is a source of the film, and a re-filter needs no Blender.

Each test renders a tiny scene into a cache with scripts/render.py (real Cycles), then re-filters
it twice with another filter: ``render.py --refilter`` (the scene, bpy) and ``scripts/refilter.py``
in a process where ``import bpy`` fails.  The two must agree bit for bit, every plane.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from render_cli import ROOT, assert_refused, run_cli  # noqa: E402

from addon.core import exr_io  # noqa: E402
from addon.core.subpass_cache import IDENTITY, SubpassCache  # noqa: E402

REFILTER = ROOT / "scripts" / "refilter.py"
ARGS = ("--subpasses", 4, "--samples", 1)


@pytest.fixture(scope="module")
def no_bpy(tmp_path_factory):
    """A PYTHONPATH entry whose ``bpy`` refuses to import."""
    folder = tmp_path_factory.mktemp("no_bpy")
    (folder / "bpy").mkdir()
    (folder / "bpy" / "__init__.py").write_text('raise ImportError("bpy is not installed here")\n')
    return folder


def run_refilter(no_bpy, *args):
    return subprocess.run([sys.executable, str(REFILTER), *map(str, args)], capture_output=True, text=True,
                          timeout=120, env={"PYTHONPATH": str(no_bpy), "PATH": "/usr/bin:/bin"})


def bordered_scene(crop):
    def make(width, height):
        scene = scenes.lit_scene(width, height)
        r = scene.render
        r.use_border, r.use_crop_to_border = True, crop
        r.border_min_x, r.border_max_x, r.border_min_y, r.border_max_y = 0.25, 0.75, 0.2, 0.9
        return scene
    return make


def planes_of(path):
    planes, header = exr_io.read_planes(path)
    return planes, {k: v for k, v in header.items() if k.startswith("cryptomatte/")}


def assert_same_planes(a, b):
    (pa, ha), (pb, hb) = planes_of(a), planes_of(b)
    assert sorted(pa) == sorted(pb)
    for name in pa:
        assert pa[name].tobytes() == pb[name].tobytes(), name
    assert ha == hb


SCENES = {
    "whole frame, passes and Cryptomatte": (scenes.lit_scene, ("--passes", "depth,normal,diffuse-direct",
                                                              "--cryptomatte", "object")),
    "border, cropped": (bordered_scene(True), ()),
    "border on the full canvas": (bordered_scene(False), ()),
}


@pytest.mark.parametrize("name", list(SCENES))
def test_refilter_py_without_bpy_gives_what_render_py_refilter_gives(name, no_bpy, tmp_path):
    make, extra = SCENES[name]
    blend = scenes.saved_scene(tmp_path / "scene.blend", make, 48, 36)
    cache = tmp_path / "cache"
    p = run_cli(blend, *ARGS, *extra, "--filter", "gaussian", "--cache", cache, "--out", tmp_path / "first.exr")
    assert p.returncode == 0, p.stderr
    for filt in (("--filter", "lanczos", "--negative", "keep"), ("--filter", "mitchell", "--mitchell-b", 0.5)):
        ours, theirs = tmp_path / "refilter.exr", tmp_path / "render.exr"
        p = run_cli(blend, *ARGS, *extra, *filt, "--cache", cache, "--refilter", "--out", theirs)
        assert p.returncode == 0, p.stderr
        q = run_refilter(no_bpy, cache, *filt, "--out", ours, "--png", tmp_path / "preview.png")
        assert q.returncode == 0, q.stderr
        assert "wrote" in q.stdout and "4 subpasses" in q.stdout
        assert_same_planes(ours, theirs)
        shape = exr_io.read_exr(theirs)[0].shape
        assert shape[:2] == ((36, 48) if "full canvas" in name or "whole" in name else (25, 24)), shape
        meta = exr_io.read_exr(ours)[2]
        assert str(cache) in str(meta["refiltered_from"]) and str(meta["subpasses_cached"]) == "4"
    # Not the first render's image: the filter did change.
    assert not np.array_equal(exr_io.read_exr(ours)[0], exr_io.read_exr(tmp_path / "first.exr")[0])


@pytest.fixture(scope="module")
def two_frames(tmp_path_factory):
    """A cache with frames 1 and 2 of the lit scene, 4 subpasses each."""
    folder = tmp_path_factory.mktemp("two_frames")
    blend = scenes.saved_scene(folder / "lit.blend", scenes.lit_scene, 32, 24, frame_end=2, animated_seed=True)
    p = run_cli(blend, *ARGS, "--frames", "1-2", "--cache", folder / "cache", "--out", folder / "out_#.exr")
    assert p.returncode == 0, p.stderr
    return blend, folder / "cache"


def test_a_folder_of_two_frames_needs_frame_and_each_frame_matches(two_frames, no_bpy, tmp_path):
    blend, cache = two_frames
    out = tmp_path / "x.exr"
    q = run_refilter(no_bpy, cache, "--filter", "box", "--out", out)
    assert_refused(q, "holds 2 frames", out)
    assert "--frame F" in q.stderr and "frame 1" in q.stderr and "frame 2" in q.stderr
    for frame in (1, 2):
        q = run_refilter(no_bpy, cache, "--frame", frame, "--filter", "box", "--out", out)
        assert q.returncode == 0, q.stderr
        p = run_cli(blend, *ARGS, "--frames", str(frame), "--filter", "box", "--cache", cache, "--refilter",
                    "--out", tmp_path / "r.exr")
        assert p.returncode == 0, p.stderr
        assert_same_planes(out, tmp_path / "r.exr")


@pytest.mark.parametrize("args,message", [
    (("--frame", 7), "no cached frame of"),
    (("--frame", 1, "--subpasses", 9), "--subpasses 9: cache entry"),
    (("--frame", 1, "--filter", "no-such"), "'no-such' is not a filter"),
    (("--frame", 1, "--lanczos-tau", 2), "--lanczos-tau does not apply to 'mitchell'"),
])
def test_bad_requests_are_one_line_naming_the_value(two_frames, no_bpy, tmp_path, args, message):
    out = tmp_path / "x.exr"
    assert_refused(run_refilter(no_bpy, two_frames[1], *args, "--out", out), message, out)


def test_outputs_and_folders_that_cannot_be_written_or_read_are_refused(two_frames, no_bpy, tmp_path):
    cache = two_frames[1]
    png = tmp_path / "x.png"
    q = run_refilter(no_bpy, cache, "--frame", 1, "--out", png)
    assert_refused(q, "refilter.py writes .exr files", png)
    assert "render.py --refilter" in q.stderr
    out = tmp_path / "x.exr"
    assert_refused(run_refilter(no_bpy, tmp_path / "nothing", "--out", out), "does not exist", out)
    assert_refused(run_refilter(no_bpy, cache, "--frame", 1, "--out", tmp_path / "no" / "x.exr"),
                   "does not exist", tmp_path / "no" / "x.exr")


def test_an_entry_written_before_the_geometry_was_kept_still_refilters_a_whole_frame(two_frames, no_bpy, tmp_path):
    blend, cache = two_frames
    copy = tmp_path / "cache"
    subprocess.run(["cp", "-a", str(cache), str(copy)], check=True)
    for entry in SubpassCache(copy).entries():
        identity = json.loads((entry.path / IDENTITY).read_text())
        assert identity["film"]["size"] == [32, 24]
        del identity["film"]
        (entry.path / IDENTITY).write_text(json.dumps(identity))
    q = run_refilter(no_bpy, copy, "--frame", 2, "--filter", "gaussian", "--out", tmp_path / "old.exr")
    assert q.returncode == 0, q.stderr
    q = run_refilter(no_bpy, cache, "--frame", 2, "--filter", "gaussian", "--out", tmp_path / "new.exr")
    assert q.returncode == 0, q.stderr
    assert_same_planes(tmp_path / "old.exr", tmp_path / "new.exr")


def test_a_filter_wider_than_the_rendered_margin_around_a_border_is_refused(no_bpy, tmp_path):
    blend = scenes.saved_scene(tmp_path / "scene.blend", bordered_scene(True), 48, 36)
    cache, out = tmp_path / "cache", tmp_path / "x.exr"
    assert run_cli(blend, *ARGS, "--cache", cache, "--out", tmp_path / "first.exr").returncode == 0
    q = run_refilter(no_bpy, cache, "--filter", "gaussian", "--radius", 6, "--out", out)
    assert_refused(q, "filter radius 6 px needs 6 rendered pixels around the border", out)
