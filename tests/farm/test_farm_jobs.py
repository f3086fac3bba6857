"""The farm job types: the Flamenco job type's task graph under Node (tests/farm/flamenco_harness.js
stands in for the Manager's author/frameChunker/path), the same command lines run for real, and
`openjd run` of the Open Job Description template; both merged results equal a serial render."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from render_cli import run_cli  # noqa: E402
from addon.core import exr_io  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
JOB_TYPE = ROOT / "farm" / "flamenco" / "custom_sampling.js"
HARNESS = ROOT / "tests" / "farm" / "flamenco_harness.js"
TEMPLATE = ROOT / "farm" / "openjd" / "custom_sampling.yaml"
OPENJD = Path(sys.executable).with_name("openjd")
SAMPLING = {"pattern": "best-candidate", "seed": 0, "filter": "mitchell", "radius": 0, "negative": "keep",
            "subpasses": 4, "samples": 2}
SAMPLING_ARGS = ["--pattern", "best-candidate", "--seed", "0", "--subpasses", "4", "--samples", "2",
                 "--filter", "mitchell", "--negative", "keep"]


def compile_flamenco(**settings):
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the Flamenco job type is JavaScript")
    job = {**SAMPLING, "frames": "1", "chunk_size": 2, "extra_args": "", "python": "python3", **settings}
    p = subprocess.run(["node", str(HARNESS), str(JOB_TYPE), json.dumps(job)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    return scenes.saved_scene(tmp_path_factory.mktemp("scene") / "lit.blend", scenes.lit_scene)


@pytest.fixture(scope="module")
def serial(blend, tmp_path_factory):
    """The serial render of frame 1 with the same flags, through render.py."""
    out = tmp_path_factory.mktemp("serial") / "serial.exr"
    p = run_cli(blend, *SAMPLING_ARGS, "--frames", "1", "--quiet", "--out", out)
    assert p.returncode == 0, p.stderr
    return exr_io.read_exr(out)


def test_flamenco_task_graph():
    graph = compile_flamenco(frames="1-2", subpasses=5, chunk_size=2, output_path="/out/cs_####.exr",
                             scripts_dir="/cs/scripts", blendfile="/shots/a.blend", extra_args="--mitchell-b 0.5")
    assert graph["label"] == "Custom Sampling"
    assert {"frames", "pattern", "filter", "subpasses", "samples", "chunk_size", "output_path",
            "scripts_dir", "blendfile"} <= set(graph["settings"])
    tasks = {t["name"]: t for t in graph["tasks"]}
    # Per frame: chunks 0:2, 2:4, 4:5 of K = 5, then the merge.
    assert list(tasks) == ["render-1-0-2", "render-1-2-4", "render-1-4-5", "merge-1",
                           "render-2-0-2", "render-2-2-4", "render-2-4-5", "merge-2"]
    for f in (1, 2):
        assert tasks[f"merge-{f}"]["dependencies"] == [f"render-{f}-0-2", f"render-{f}-2-4", f"render-{f}-4-5"]
        assert all(tasks[f"render-{f}-{c}"]["dependencies"] == [] for c in ("0-2", "2-4", "4-5"))
    assert tasks["render-2-4-5"]["type"] == "blender" and tasks["merge-2"]["type"] == "misc"
    assert tasks["render-2-4-5"]["commands"] == [{"name": "blender-render", "parameters": {
        "exe": "{blender}", "exeArgs": "{blenderArgs}", "argsBefore": [], "blendfile": "/shots/a.blend",
        "args": ["--python", "/cs/scripts/render.py", "--", "--pattern", "best-candidate", "--seed", "0",
                 "--subpasses", "5", "--samples", "2", "--filter", "mitchell", "--negative", "keep",
                 "--mitchell-b", "0.5", "--frames", "2", "--only-subpasses", "4:5",
                 "--partial", "/out/cs_0002_subpasses_4-5.npz", "--quiet"]}}]
    assert tasks["merge-2"]["commands"] == [{"name": "exec", "parameters": {
        "exe": "python3",
        "args": ["/cs/scripts/merge.py", "/out/cs_0002_subpasses_0-2.npz", "/out/cs_0002_subpasses_2-4.npz",
                 "/out/cs_0002_subpasses_4-5.npz", "--out", "/out/cs_0002.exr"]}}]


def test_flamenco_commands_render_the_serial_image(blend, serial, tmp_path):
    graph = compile_flamenco(output_path=str(tmp_path / "cs_####.exr"), scripts_dir=str(ROOT / "scripts"),
                             blendfile=str(blend), python=sys.executable)
    assert [t["name"] for t in graph["tasks"]] == ["render-1-0-2", "render-1-2-4", "merge-1"]
    for task in graph["tasks"]:  # in order: each task after the ones it depends on
        (cmd,) = task["commands"]
        params = cmd["parameters"]
        if cmd["name"] == "blender-render":
            # What the Worker runs is `blender -b -y BLEND --python render.py -- ARGS`; here render.py
            # runs in this venv's Python with the bpy module, the .blend as its first argument.
            args = params["args"]
            assert args[:3] == ["--python", str(ROOT / "scripts" / "render.py"), "--"]
            argv = [sys.executable, args[1], params["blendfile"], *args[3:]]
        else:
            argv = [params["exe"], *params["args"]]
        p = subprocess.run(argv, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, (task["name"], p.stderr)
    pixels, _, meta = exr_io.read_exr(tmp_path / "cs_0001.exr")
    assert np.array_equal(pixels, serial[0]) and set(meta) == set(serial[2])


def test_openjd_template_renders_the_serial_image(blend, serial, tmp_path):
    if not OPENJD.exists():
        pytest.skip("openjd-cli is not installed (pip install -r requirements-farm.txt)")
    (tmp_path / "parts").mkdir()
    params = {"SceneFile": blend, "ScriptsDir": ROOT / "scripts", "PartialsDir": tmp_path / "parts",
              "OutputFile": tmp_path / "frame_##.exr", "Frames": "1", "Subpasses": 4, "Samples": 2,
              "ChunkSize": 3, "Renderer": sys.executable, "Python": sys.executable}
    cmd = [str(OPENJD), "run", str(TEMPLATE), "--step", "Merge", "--run-dependencies"]
    for key, value in params.items():
        cmd += ["-p", f"{key}={value}"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "Session ended successfully" in p.stdout
    # Chunks 0:3 and 3:4; ChunkStart runs 0, 3 (the range ends at K = 4, not a chunk start).
    assert sorted(f.name for f in (tmp_path / "parts").iterdir()) == [
        "frame_000001_subpasses_000000.npz", "frame_000001_subpasses_000003.npz"]
    pixels, _, meta = exr_io.read_exr(tmp_path / "frame_01.exr")
    assert np.array_equal(pixels, serial[0]) and set(meta) == set(serial[2])
