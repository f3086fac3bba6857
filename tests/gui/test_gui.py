"""The add-on in a real Blender window: Debian's ``blender`` (3.4) under Xvfb, installed legacy.

tests/gui/drive.py runs inside that Blender and does the clicking; this side sets up the display,
a throw-away user folder with the add-on installed as a legacy add-on, and the add-on's Python
dependencies for Blender's own Python, then asserts on what the driver recorded.  Screenshots are
kept in tests/artifacts/gui/ (not committed) so a person can look at them.

Blender runs with ``--enable-event-simulate``: the driver's key presses go through Blender's own
event queue into the window it names, so no test depends on the pointer, the focus or the load.

Skipped, with the reason, when Xvfb, ImageMagick's ``import`` or a ``blender`` binary are
missing (``apt-get install -y blender xvfb imagemagick``; CUSTOM_SAMPLING_GUI_BLENDER
picks another binary), or when numpy/OpenEXR cannot be installed for Blender's Python.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "tests" / "artifacts" / "gui"
DRIVER = ROOT / "tests" / "gui" / "drive.py"
PYDEPS_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "custom_sampling"
TIMEOUT = 420  # a hang guard only: the driver waits on the add-on and quits when done (a run took 190 s at load 16)


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.skip(f"{tool!r} is not installed (apt-get install -y blender xvfb imagemagick)")
    return path


def _blender_python(blender: str):
    """(Blender version string, its Python 'X.Y', whether it links a system libOpenEXR)."""
    code = "import sys, bpy; print('PYINFO', bpy.app.version_string, '%d.%d' % sys.version_info[:2])"
    try:
        out = subprocess.run([blender, "-b", "--factory-startup", "--python-expr", code],
                             capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"{blender!r} does not run: {exc}")
    m = re.search(r"PYINFO (\S+) (\d+\.\d+)", out.stdout)
    if not m:
        pytest.skip(f"{blender!r} did not report its Python: {out.stdout[-500:]} {out.stderr[-500:]}")
    ldd = subprocess.run(["ldd", os.path.realpath(blender)], capture_output=True, text=True)
    return m[1], m[2], "libOpenEXR" in ldd.stdout


def _pydeps(py_version: str) -> Path:
    """numpy and OpenEXR for Blender's Python, installed once into a cache folder with pip."""
    if py_version != f"{sys.version_info[0]}.{sys.version_info[1]}":
        pytest.skip(f"Blender's Python is {py_version}; this test installs its packages with Python "
                    f"{sys.version_info[0]}.{sys.version_info[1]} and needs the same version")
    target = PYDEPS_CACHE / f"blender-py{py_version}-deps"
    if not (target / "numpy").is_dir() or not list(target.glob("OpenEXR*.so")):
        req = [line.strip() for line in (ROOT / "requirements.txt").read_text().splitlines()
               if re.match(r"(numpy|OpenEXR)==", line.strip())]
        proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--target", str(target),
                               *req], capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            pytest.skip(f"cannot install {req} for Blender's Python: {proc.stderr.strip()[-400:]}")
    return target


def _install_legacy(user: Path) -> Path:
    dest = user / "scripts" / "addons" / "custom_sampling"
    shutil.copytree(ROOT / "addon", dest, ignore=shutil.ignore_patterns("__pycache__", "wheels", "*.pyc"))
    return dest


def _start_xvfb(xvfb: str):
    for num in range(97, 120):
        if Path(f"/tmp/.X11-unix/X{num}").exists() or Path(f"/tmp/.X{num}-lock").exists():
            continue
        proc = subprocess.Popen([xvfb, f":{num}", "-screen", "0", "1600x1000x24", "-nolisten", "tcp"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(50):
            if Path(f"/tmp/.X11-unix/X{num}").exists():
                return proc, f":{num}"
            if proc.poll() is not None:
                break
            time.sleep(0.1)
        proc.kill()
    pytest.skip("Xvfb did not start on any display :97-:119")


def _stop(proc):
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="module")
def gui_run(tmp_path_factory):
    xvfb = _need("Xvfb")
    _need("import")
    blender = os.environ.get("CUSTOM_SAMPLING_GUI_BLENDER") or _need("blender")
    version, py_version, system_exr = _blender_python(blender)
    deps = _pydeps(py_version)
    user = tmp_path_factory.mktemp("blender_user")
    _install_legacy(user)
    if ARTIFACTS.exists():
        shutil.rmtree(ARTIFACTS)
    ARTIFACTS.mkdir(parents=True)
    env = {**os.environ, "BLENDER_USER_SCRIPTS": str(user / "scripts"),
           "BLENDER_USER_CONFIG": str(user / "config"), "PYTHONPATH": str(deps),
           "CS_GUI_ARTIFACTS": str(ARTIFACTS)}
    if system_exr:
        # Debian's Blender links the system OpenEXR 3.1; the OpenEXR wheel carries 3.5 with the
        # same un-namespaced C symbols (exr_*), which then resolve to 3.1 and crash.  Preloading
        # the wheel's module makes one, newer, copy win for both (3.1's C++ layer calls the
        # backward-compatible 3.5 core).
        env["LD_PRELOAD"] = str(next(deps.glob("OpenEXR*.so")))
    xproc, display = _start_xvfb(xvfb)
    env["DISPLAY"] = display
    log = (ARTIFACTS / "blender.log").open("w")
    bproc = None
    try:
        bproc = subprocess.Popen([blender, "--factory-startup", "--window-geometry", "0", "0", "1400", "900",
                                  "--enable-event-simulate", "--python", str(DRIVER)], env=env, stdout=log, stderr=subprocess.STDOUT,
                                 cwd=user)
        try:
            bproc.wait(timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            pass
    finally:
        _stop(bproc)
        _stop(xproc)
        log.close()
    results_file = ARTIFACTS / "results.json"
    assert results_file.is_file(), "the driver wrote no results:\n" + (ARTIFACTS / "blender.log").read_text()[-4000:]
    results = json.loads(results_file.read_text())
    results["_version"] = version
    return results


def test_driver_ran_without_errors(gui_run):
    assert gui_run.get("done"), gui_run
    assert gui_run["errors"] == [], "\n".join(gui_run["errors"])
    assert gui_run["blender"].startswith(gui_run["_version"][:3])


def test_panel_is_registered_and_screenshots_show_something(gui_run):
    import matplotlib.image as mpimg

    assert gui_run["panel_registered"]
    names = [n for n in gui_run.get("screenshots", []) if n]
    assert {"01_panel.png", "02_progress.png", "03_cancelled.png", "04_result.png"} <= set(names)
    for name in names:
        img = mpimg.imread(ARTIFACTS / name)
        assert img.shape[0] >= 600 and img.shape[1] >= 800, name
        assert float(img[..., :3].std()) > 0.02, f"{name} is blank"


def test_the_write_gate_lifts_blenders_read_only_state(gui_run):
    # In a panel's draw Blender refuses scene writes; the add-on's gate (used for its scene
    # changes, which a render can leave refused for a long time) still writes.
    probe = gui_run["write_probe"]
    assert "not allowed" in probe["direct"], probe
    assert probe["gate"] == "written", probe


def test_modal_render_shows_progress(gui_run):
    assert gui_run["cancel_run_invoke"] == ["RUNNING_MODAL"]
    mid = gui_run["mid_render"]
    assert mid["running"] and mid["render_job"]
    assert 0 < mid["fraction"] < 1
    assert re.match(r"Subpass \d+ of 24.*ETA \d+:\d\d", mid["text"]), mid["text"]


def test_escape_cancels_and_restores_the_scene(gui_run):
    assert gui_run["escape"]["window"] == 0, gui_run["escape"]
    after = gui_run["after_cancel"]
    assert not after["running"] and not after["render_job"]
    assert after["text"].startswith("Cancelled"), after["text"]
    assert gui_run["after"] == gui_run["before"], "scene settings differ after the cancel"
    assert gui_run["display_after_cancel"] == gui_run["display_before"], "render display preference"
    assert gui_run["images_after_cancel"] == gui_run["images_before"]
    assert not gui_run["cancel_exr_exists"]


def test_full_render_shows_the_result_image(gui_run):
    full = gui_run["full"]
    assert gui_run["result"]["invoke"] == ["RUNNING_MODAL"]
    assert full["state"]["text"].startswith("Done"), full["state"]
    assert full["image"] == {"size": [96, 72], "is_float": True}
    assert full["shown_in_image_editor"], full["image_editors"]
    assert full["exr_exists"]
    assert full["scene_restored"]
    assert re.match(r"Done: 4 subpasses rendered, 0 from cache", full["state"]["text"]), full["state"]


@pytest.mark.parametrize("name", ["other_window", "operator"])
def test_escape_in_another_window_and_the_cancel_operator_cancel(gui_run, name):
    run = gui_run[name]
    assert run["invoke"] == ["RUNNING_MODAL"]
    assert run["at_cancel"]["running"] and run["at_cancel"]["fraction"] < 1, run
    if name == "other_window":
        # The render window the full run opened, not the window the render was started from.
        assert run["how"]["windows"] >= 2 and run["how"]["window"] != 0, run["how"]
    else:
        assert run["how"] == ["FINISHED"] and run["poll_running"] and not run["poll_idle"], run
    assert not run["after"]["running"] and not run["after"]["render_job"]
    assert run["after"]["text"].startswith("Cancelled"), run["after"]
    assert run["restored"], "scene settings differ after the cancel"
    assert not run["exr_exists"]


def test_escape_mid_animation_keeps_the_finished_frames(gui_run):
    anim = gui_run["animation"]
    assert anim["invoke"] == ["RUNNING_MODAL"]
    esc = anim["at_escape"]
    # Pressed in frame 2, frame 1 finished: its EXR written, frame 2's placeholder waiting.
    assert esc["finished"] == [1] and esc["current"] == 2, esc
    assert esc["frame_1"] is not None and esc["frame_1"][0] > 0, esc
    assert esc["frame_2"] is not None and esc["frame_2"][0] == 0, esc
    assert re.match(r"Frame 2 \(2 of 3\): Subpass \d of 4", esc["state"]["text"]), esc["state"]
    assert 0.333 <= esc["state"]["fraction"] < 0.667, esc["state"]  # frame 1 of 3 done
    assert any(re.match(r"Frame [12] \([12] of 3\): Subpass \d of 4, ETA \d+:\d\d$", t) for t in anim["texts"]), \
        anim["texts"]
    after = anim["after"]
    assert not after["running"] and not after["render_job"]
    assert after["text"].startswith("Cancelled during frame 2"), after["text"]
    assert "1 of 3 frames rendered (1)" in after["text"], after["text"]
    # Frame 1 untouched since Esc, frame 2 neither written nor left as a placeholder, no frame 3.
    assert anim["files"]["1"] == esc["frame_1"]
    assert anim["files"]["2"] is None and anim["files"]["3"] is None, anim["files"]
    assert anim["temp_files"] == []
    assert anim["restored"], "scene settings differ after the cancel"
    assert anim["display"] == gui_run["display_before"]
    assert anim["result_vs_frame_1"] == 0.0, "the result image is not the last finished frame"


def test_disabling_the_addon_mid_render_stops_it_and_leaves_nothing(gui_run):
    assert gui_run["disabled"]["invoke"] == ["RUNNING_MODAL"]
    d = gui_run["disable"]
    assert d["state_at_disable"]["running"]
    assert not d["scene_property"] and not d["panel_registered"]
    assert d["handlers"] == {name: [] for name in d["handlers"]}, d["handlers"]
    assert d["display"] == gui_run["display_before"]
    # Restored once Cycles' job has ended, never under it (that crashed Blender).
    assert d["scene_restored_after_job"]
    assert d["temp_files_left"] == []
    assert not d["exr_exists"]
