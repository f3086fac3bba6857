"""The installed extension's command line and the background operator, in real bpy processes.

``blender -c custom_sampling render scene.blend [flags]``: the add-on registers its handler with
``bpy.utils.register_cli_command``; Blender's ``-c`` (``bpy_cli_command_exec`` in Blender's
``bpy_cli_command.cc``) calls it with a list of the arguments after the command id, turns a
``SystemExit`` into its code, takes an int as the exit status and prints the traceback of
anything else.  The bpy module has no ``-c``, so the driver below (this file run as a script)
takes the handler from the real ``register_cli_command`` call the add-on makes and calls it the
way that C function does.

``blender -b scene.blend --python-expr "import bpy; bpy.ops.custom_sampling.render()"``: the
operator, called from Python in background mode, renders with the scene's saved panel settings.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FLAGS = ["--pattern", "poisson-disk", "--subpasses", "4", "--samples", "2", "--filter", "lanczos",
         "--lanczos-tau", "2", "--resolution", "40x30"]


def exec_like_blender(execute, argv) -> int:
    """``bpy_cli_command_exec``: execute(list of str); SystemExit -> its code; an int is the exit
    status, anything else (or an exception) is printed and fails with 1."""
    from addon.core import render_log

    try:
        result = execute(list(argv))
    except SystemExit as exc:
        result = exc.code
    except Exception:  # noqa: BLE001  Blender prints it (PyErr_Print) and exits 1
        traceback.print_exc()
        return 1
    finally:
        render_log.unsilence()  # Blender would exit here; this driver runs the next command
    if not isinstance(result, int):
        print(f"TypeError: Expected an int return value, not a {type(result).__name__}", file=sys.stderr)
        return 1
    return result


def _driver(calls) -> None:
    """Register the add-on, run each argv through its ``-c`` handler, unregister; print the exit
    statuses and whether unregister removed the command."""
    sys.path.insert(0, str(ROOT))
    import bpy

    real = bpy.utils.register_cli_command
    seen = {}

    def spy(cid, execute):
        handle = real(cid, execute)  # Blender's own registration; it accepts or refuses the callable
        seen[cid] = (execute, handle)
        return handle

    bpy.utils.register_cli_command = spy
    import addon

    addon.register()
    execute, handle = seen["custom_sampling"]
    for argv in calls:
        print(f"=== {argv[:1]}", flush=True)
        code = exec_like_blender(execute, argv)
        print(f"=== exit {code}", flush=True)
    addon.unregister()
    try:
        bpy.utils.unregister_cli_command(handle)
    except ValueError as exc:  # "The command has already been removed": unregister did it
        print(f"=== unregister: {exc}", flush=True)


def run_command(*calls):
    """The driver in a fresh bpy process; (exit statuses, merged output)."""
    p = subprocess.run([sys.executable, __file__, json.dumps([[str(a) for a in c] for c in calls])],
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stdout
    codes = [int(line.split()[-1]) for line in p.stdout.splitlines() if line.startswith("=== exit ")]
    return codes, p.stdout


# bpy 4.2.23 crashes in its interpreter teardown once the add-on was registered (exit 139, also
# after unregister; tests/conftest.py has the measurement): these bpy processes end with
# os._exit after flushing, as Blender's own -c exits without that teardown.
EXIT = "sys.stdout.flush(); sys.stderr.flush(); import os; os._exit(0)\n"

if __name__ == "__main__":
    _driver(json.loads(sys.argv[1]))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
from render_cli import run_cli  # noqa: E402
from addon.core import exr_io  # noqa: E402


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    return scenes.saved_scene(tmp_path_factory.mktemp("scene") / "checker.blend", scenes.checker_scene)


def bits(path):
    pixels = exr_io.read_exr(path)[0]
    return pixels.view(np.uint32)


def test_blender_command_renders_the_image_render_py_renders(blend, tmp_path):
    a, b = tmp_path / "render_py.exr", tmp_path / "command.exr"
    p = run_cli(blend, *FLAGS, "--out", a)
    assert p.returncode == 0, p.stderr
    codes, out = run_command(["render", blend, *FLAGS, "--out", b])
    assert codes == [0], out
    assert np.array_equal(bits(a), bits(b))  # bit-identical pixels
    assert exr_io.read_exr(b)[2]["filter_params"]["tau"] == 2.0
    saved = [line for line in out.splitlines() if line.startswith("Saved:")]
    assert len(saved) == 1 and saved[0].startswith(f"Saved: '{b}' (4 rendered, 0 from cache, "), out
    assert out.count("| Subpass ") == 4
    # add-on unregister removed the command: Blender refuses to remove it a second time.
    assert "=== unregister: The command has already been removed" in out


def test_blender_command_refuses_bad_input_and_lists_what_it_offers(blend, tmp_path):
    x = tmp_path / "x.exr"
    codes, out = run_command(["render", blend, "--filter", "sinc", "--out", x],
                             ["render", "--out", x],
                             ["render", blend, "--workers", "2", "--out", x],  # the repository's farm only
                             ["bogus"],
                             [],
                             ["info"],
                             ["render", "--help"])
    assert codes == [2, 2, 2, 2, 2, 0, 0], out
    assert "blender -c custom_sampling render: error: 'sinc' is not a filter" in out
    assert "render needs a .blend file" in out
    assert "unrecognized arguments: --workers 2" in out
    assert "invalid choice: 'bogus'" in out
    assert "patterns: " in out and "best-candidate" in out and "filters: " in out and "mitchell" in out
    assert "usage: blender -c custom_sampling render" in out and "--lanczos-tau" in out
    assert "Traceback" not in out and not x.exists()


# -- the background operator ----------------------------------------------------------------
PANEL = dict(pattern="poisson-disk", subpasses=4, samples=2, filter="lanczos", lanczos_tau=2.0)


def _saved_panel_scene(tmp_path, output_path):
    """A saved .blend whose Custom Sampling panel holds PANEL and ``output_path``, made in its own
    process with the add-on registered (the properties are saved with the scene)."""
    blend = tmp_path / "panel.blend"
    code = (f"import sys; sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'tests')!r}]\n"
            "import bpy, addon, scenes\n"
            "addon.register()\n"
            "scene = scenes.checker_scene(40, 30)\n"
            "cs = scene.custom_sampling\n"
            f"for k, v in {PANEL!r}.items(): setattr(cs, k, v)\n"
            "cs.use_cache = False\n"
            f"cs.output_path = {output_path!r}\n"
            f"bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})\n" + EXIT)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return blend


def _background_operator(blend):
    """What ``blender -b scene.blend --python-expr "...render()"`` does: the enabled add-on, the
    file opened, the operator called from Python (EXEC_DEFAULT, background mode)."""
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r})\n"
            "import bpy, addon\n"
            "addon.register()\n"
            f"bpy.ops.wm.open_mainfile(filepath={str(blend)!r})\n"
            "assert bpy.app.background\n"
            "try:\n"
            "    print('RESULT', bpy.ops.custom_sampling.render())\n"
            "except RuntimeError as exc:\n"
            "    print('OPERATOR ERROR', exc)\n" + EXIT)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_background_operator_renders_the_saved_panel_settings_to_the_output_path(tmp_path):
    blend = _saved_panel_scene(tmp_path, "//renders/panel_####.exr")
    (tmp_path / "renders").mkdir()
    p = _background_operator(blend)
    assert "RESULT {'FINISHED'}" in p.stdout, p.stdout + p.stderr
    out = tmp_path / "renders" / "panel_0001.exr"  # the panel's path, '//' = the .blend's folder
    _, _, meta = exr_io.read_exr(out)
    assert (meta["pattern"], meta["subpasses"], meta["requested_samples_per_subpass"], meta["filter"],
            meta["filter_params"]) == ("poisson-disk", 4, 2, "lanczos", {"tau": 2.0})
    # The same settings through the command line: the same image, bit for bit.
    ref = tmp_path / "ref.exr"
    r = run_cli(blend, "--pattern", "poisson-disk", "--subpasses", 4, "--samples", 2, "--filter", "lanczos",
                "--lanczos-tau", 2, "--out", ref)
    assert r.returncode == 0, r.stderr
    assert np.array_equal(bits(out), bits(ref))
    # Blender's per-subpass "Saved: '<temp>'" lines stay out of the background log.
    assert "Saved: '" not in p.stdout + p.stderr.replace(str(out), "")


def test_background_operator_reports_an_error_and_cancels(tmp_path):
    blend = _saved_panel_scene(tmp_path, "//missing_folder/x.exr")
    p = _background_operator(blend)
    assert "OPERATOR ERROR" in p.stdout and "missing_folder" in p.stdout, p.stdout + p.stderr
    assert "RESULT" not in p.stdout and not (tmp_path / "missing_folder").exists()
