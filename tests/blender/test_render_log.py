"""Quiet, useful logs: scripts/render.py as a real subprocess on a tiny scene (K = 4), and the capture
of Blender's C-level output (addon/core/render_log.py) in this process."""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import re
import subprocess
import sys

import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
from render_cli import RENDER, ROOT, run_cli  # noqa: E402
from addon.core import render_log  # noqa: E402

FAST = ("--subpasses", 4, "--samples", 1)
PROGRESS = re.compile(r"^Custom Sampling: Frame 1 \| Subpass (\d+)/4 \| rendered \| elapsed [0-9.]+ s \| ETA [0-9.]+ s$")
MISSING = "/nonexistent/custom_sampling_missing_texture.png"


def _broken_scene(width, height):
    """The checker scene with two faults Blender prints about: a driver whose Python expression
    fails (every version prints "Error in PyDriver: ..." when the file opens) and an image texture
    whose file does not exist (Cycles 4.5+ prints "ERROR Image file ... does not exist." at the
    first render; 4.2's Cycles prints nothing for it)."""
    scene = scenes.checker_scene(width, height)
    nt = bpy.data.materials["Checker"].node_tree
    img = bpy.data.images.new("missing", 4, 4)
    img.source, img.filepath = "FILE", MISSING
    node = nt.nodes.new("ShaderNodeTexImage")
    node.image = img
    out = next(n for n in nt.nodes if n.type == "OUTPUT_MATERIAL")
    nt.links.new(node.outputs[0], out.inputs[0])
    plane = next(o for o in scene.objects if o.type == "MESH")
    driver = plane.driver_add("location", 2).driver
    driver.type, driver.expression = "SCRIPTED", "undefined_name_of_the_test + 0"
    return scene


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    return scenes.saved_scene(tmp_path_factory.mktemp("scene") / "checker.blend", scenes.checker_scene)


@pytest.fixture(scope="module")
def broken(tmp_path_factory):
    return scenes.saved_scene(tmp_path_factory.mktemp("scene") / "broken.blend", _broken_scene)


def _saved(text):
    return [line for line in text.splitlines() if "Saved:" in line]


def test_quiet_prints_only_the_final_saved_line(blend, tmp_path):
    out = tmp_path / "q.exr"
    p = run_cli(blend, *FAST, "--out", out, "--quiet")
    assert p.returncode == 0, p.stderr
    (line,) = p.stdout.splitlines()  # none of Blender's per-subpass Saved: lines, no progress
    assert line.startswith(f"Saved: '{out}' (4 rendered, 0 from cache, ") and p.stderr == ""


def test_default_prints_subpass_progress_and_one_saved_line_naming_the_output(blend, tmp_path):
    out = tmp_path / "d.exr"
    p = run_cli(blend, *FAST, "--out", "d.exr", cwd=tmp_path)  # a relative --out is named absolute
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert [int(PROGRESS.match(line).group(1)) for line in lines[:-1]] == [1, 2, 3, 4], p.stdout
    assert _saved(p.stdout) == [lines[-1]] and lines[-1].startswith(f"Saved: '{out}' (4 rendered")
    assert "Read blend" not in p.stdout and p.stderr == ""


def test_log_file_keeps_blenders_lines_and_ours_in_order(blend, tmp_path):
    log, out = tmp_path / "render.log", tmp_path / "l.exr"
    p = run_cli(blend, *FAST, "--out", out, "--quiet", "--log", log)
    assert p.returncode == 0, p.stderr
    assert len(p.stdout.splitlines()) == 1
    text = log.read_text()
    assert "Read blend" in text and str(blend) in text
    lines = text.splitlines()
    temp = [i for i, line in enumerate(lines) if "Saved: '" in line and str(out) not in line]
    ours = [i for i, line in enumerate(lines) if PROGRESS.match(line)]
    assert len(temp) == len(ours) == 4
    assert all(t < o for t, o in zip(temp, ours))  # each render's Saved: before its progress line
    assert lines[-1].startswith(f"Saved: '{out}'")


def test_verbose_shows_blenders_own_lines(blend, tmp_path):
    p = run_cli(blend, *FAST, "--out", tmp_path / "v.exr", "--verbose")
    assert p.returncode == 0, p.stderr
    assert "Read blend" in p.stdout + p.stderr and len(_saved(p.stdout + p.stderr)) == 5


def test_errors_blender_prints_reach_the_user(broken, tmp_path):
    log = tmp_path / "e.log"
    for flags in (["--log", log], ["--quiet"]):
        p = run_cli(broken, *FAST, "--out", tmp_path / "e.exr", *flags)
        assert p.returncode == 0, p.stderr
        errors = [line for line in p.stderr.splitlines() if render_log.is_error_line(line)]
        assert "Error in PyDriver: expression failed: undefined_name_of_the_test + 0" in errors, p.stderr
        assert len(errors) == len(set(errors)), p.stderr  # each message once
        assert f"{MISSING}" in p.stderr  # and our own warning about the missing file
        assert "Saved: '" not in p.stderr and "Read blend" not in p.stdout + p.stderr
        if log in flags:  # every error line Blender printed (the log has them all) reached the terminal
            logged = {render_log._message(x) for x in log.read_text().splitlines() if render_log.is_error_line(x)}
            assert logged == {render_log._message(x) for x in errors}, p.stderr


def test_a_python_traceback_during_a_render_reaches_the_user(blend, tmp_path):
    """A failing render handler: Blender prints its traceback (PyErr_Print) while the render's
    output is captured; it reaches the terminal, once per render."""
    code = ("import os, sys, runpy\n"
            # This wrapper's own bpy import (5.2 prints "Using OCIO=..." then) is not render.py's.
            "fd = os.dup(1); os.dup2(os.open(os.devnull, os.O_WRONLY), 1)\n"
            "import bpy\n"
            "os.dup2(fd, 1)\n"
            "from bpy.app.handlers import persistent\n"
            "@persistent\n"
            "def boom(*_):\n"
            "    raise RuntimeError('boom from a render handler')\n"
            "bpy.app.handlers.render_post.append(boom)\n"
            f"sys.argv = [{str(RENDER)!r}, *sys.argv[1:]]\n"
            f"runpy.run_path({str(RENDER)!r}, run_name='__main__')\n"
            "bpy.app.handlers.render_post.remove(boom)\n")
    p = subprocess.run([sys.executable, "-c", code, str(blend), *map(str, FAST), "--out", str(tmp_path / "t.exr"),
                        "--quiet"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert p.stderr.count("Traceback (most recent call last)") == 4
    assert p.stderr.count("RuntimeError: boom from a render handler") == 4
    assert len(p.stdout.splitlines()) == 1


# -- the capture itself, in this process ---------------------------------------------------------
def test_capture_takes_c_level_writes_buffered_ones_included(capfd):
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
    with render_log.captured() as lines:
        os.write(1, b"written to fd 1\n")
        os.write(2, b"Error: written to fd 2\n")
        libc.printf(b"printf, block-buffered when stdout is not a terminal\n")
        print("ours, through Python")
    out, err = capfd.readouterr()
    assert lines == ["written to fd 1", "Error: written to fd 2",
                     "printf, block-buffered when stdout is not a terminal"]
    assert out == "ours, through Python\n"  # Python's prints still reach the terminal
    assert err == "Error: written to fd 2\n"  # the error line is passed on
    libc.fflush(None)
    assert capfd.readouterr() == ("", "")  # nothing captured leaks out later


def test_the_same_error_from_many_renders_is_passed_on_once_and_logged_each_time(capfd, tmp_path):
    log = tmp_path / "x.log"
    with render_log.configured(log=str(log)):
        for stamp in ("00:01.100", "00:01.200"):
            with render_log.captured():
                os.write(2, f"{stamp}  cycles | ERROR Image file '/x.png' does not exist.\n".encode())
    assert capfd.readouterr().err == "00:01.100  cycles | ERROR Image file '/x.png' does not exist.\n"
    assert log.read_text().count("does not exist") == 2


def test_log_flags_are_checked(tmp_path):
    with pytest.raises(ValueError, match="contradict"):
        with render_log.configured(quiet=True, verbose=True):
            pass
    with pytest.raises(ValueError, match=f"folder '{tmp_path / 'no'}' does not exist"):
        with render_log.configured(log=str(tmp_path / "no" / "x.log")):
            pass


@pytest.mark.parametrize("line, error", [
    ("00:01.965  cycles           | ERROR Image file '/x.png' does not exist.", True),
    ("Render error (No such file or directory) cannot save: '/x/y.png'", True),
    ("Error: Cannot read file '/x.blend'", True),
    ("RuntimeError: boom", True),
    ("00:02.612  render           | Saved: '/tmp/error_renders/r.png'", False),
    ('00:02.023  blend            | Read blend: "/tmp/errors.blend"', False),
    ("Fra:1 Mem:13.41M (Peak 13.41M) | Time:00:00.03 | Sample 1/4", False),
    ("Warning: something harmless", False),
])
def test_error_lines_are_told_from_the_rest(line, error):
    assert render_log.is_error_line(line) is error


def test_a_scripts_whole_process_hides_blenders_lines_but_its_errors(tmp_path):
    """render_log.blender_lines_hidden (scripts/kit/cli.main_exit): for the process and its
    children, at the descriptor level, Blender's own lines go, ours and Blender's errors stay."""
    code = (
        "import os, subprocess, sys\n"
        "sys.path.insert(0, '.')\n"
        "from addon.core import render_log\n"
        "with render_log.blender_lines_hidden(verbose=len(sys.argv) > 1):\n"
        "    print('ours 1', flush=True)\n"
        "    os.write(1, b\"00:00.521  blend  | Read blend: '/x.blend'\\n\")\n"
        "    os.write(2, b\"Saved: '/dev/shm/cs_1_2_00000.exr'\\n\")\n"
        "    os.write(2, b'00:00.8  cycles  | WARNING CUEW initialization failed: Error opening the library\\n')\n"
        "    os.write(2, b\"Error: Cannot save '/nope/x.png'\\n\")\n"
        "    subprocess.run([sys.executable, '-c', \"import os; os.write(1, b'Saved: \\\\'/tmp/child.exr\\\\'\\\\nchild 2\\\\n')\"])\n"
        "    sys.stdout.write('\\rprogress 1'); sys.stdout.write('\\rprogress 2\\n'); sys.stdout.flush()\n"
        "os.write(2, b'Error: Not freed memory blocks: 1, total unfreed memory 0.29 MB\\n')\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120, cwd=ROOT)  # bytes: \r stays
    assert p.returncode == 0, p.stderr
    assert p.stdout == b"ours 1\nchild 2\n\rprogress 1\rprogress 2\n", p.stdout
    assert p.stderr == b"Error: Cannot save '/nope/x.png'\n", p.stderr
    loud = subprocess.run([sys.executable, "-c", code, "verbose"], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    assert "Read blend" in loud.stdout and "CUEW" in loud.stderr and "Not freed" in loud.stderr


def test_a_scripts_unexpected_exception_still_reaches_the_terminal():
    """After blender_lines_hidden, descriptors 1 and 2 point at /dev/null (Blender's exit report
    comes then): main_exit prints the traceback of a bug inside the filter, and exits 1."""
    code = ("import sys; sys.path.insert(0, 'scripts')\n"
            "import kit.bootstrap\n"
            "from kit.cli import main_exit\n"
            "def main():\n"
            "    raise TypeError('a bug, not a user error')\n"
            "main_exit(main)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 1
    assert "Traceback" in p.stderr and "TypeError: a bug, not a user error" in p.stderr, p.stderr
