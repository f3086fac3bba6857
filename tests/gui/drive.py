"""Runs inside a real Blender window (Debian's 3.4 under Xvfb), started by tests/gui/test_gui.py.

A timer-driven script: it shows Properties > Render with the Custom Sampling panel, starts the
modal render the way the Render button does (INVOKE_DEFAULT in the window's context), presses Esc
in the middle of the render, checks that the scene came back unchanged, then lets a second render
run to the end and checks the result image.  Two more renders are cancelled by Esc in the render
window (another window than the one that started the render) and by ``custom_sampling.cancel``,
a Render Animation by Esc in its second frame, and a last render by disabling the add-on
mid-render.

Blender runs with ``--enable-event-simulate``: it ignores the X server's input, and Esc is a real
event put into the chosen window's queue with ``Window.event_simulate``, handled by the same
handlers a key press reaches.  So nothing depends on where the pointer is, which window has the
focus, or how loaded the machine is; every wait is on the add-on's own state (deadlines only turn
a hang into a recorded error).  Screenshots
of the whole X screen (all Blender windows) go to $CS_GUI_ARTIFACTS; every observation goes to
results.json there, which the pytest side asserts on.  The script never raises into Blender:
errors are recorded and Blender quits, so a failure cannot leave a window hanging.
"""
import json
import os
import subprocess
import time
import traceback

import addon_utils
import bpy

ART = os.environ["CS_GUI_ARTIFACTS"]
DISPLAY = os.environ["DISPLAY"]
MODULE = "custom_sampling"
# Helper tools must not inherit the OpenEXR preload that test_gui.py gives Blender itself.
TOOL_ENV = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
RESULTS = {"blender": bpy.app.version_string, "steps": [], "progress": [], "errors": []}
# Now, while Blender parses its arguments: the first-run splash opens after this script has run,
# and on a loaded machine it could open after a step had pressed Esc to close it, then swallow
# the Esc meant for the render.
bpy.context.preferences.view.show_splash = False
T0 = time.monotonic()


def log(msg, **data):
    entry = {"t": round(time.monotonic() - T0, 2), "msg": msg, **data}
    RESULTS["steps"].append(entry)
    print("[gui-drive]", json.dumps(entry, default=str), flush=True)


def save_results():
    with open(os.path.join(ART, "results.json"), "w") as f:
        json.dump(RESULTS, f, indent=1, default=str)


def screenshot(name):
    path = os.path.join(ART, name)
    # The whole X screen: the render window Blender opens is a separate X window.
    proc = subprocess.run(["import", "-display", DISPLAY, "-window", "root", path],
                          capture_output=True, text=True, timeout=30, env=TOOL_ENV)
    ok = proc.returncode == 0 and os.path.isfile(path)
    if not ok:
        try:  # Blender's own screenshot of the main window as a fallback
            with bpy.context.temp_override(**ui_context()):
                bpy.ops.screen.screenshot(filepath=path)
            ok = os.path.isfile(path)
        except Exception as exc:  # noqa: BLE001
            RESULTS["errors"].append(f"screenshot {name}: {proc.stderr.strip()} / {exc}")
    RESULTS.setdefault("screenshots", []).append(name if ok else None)
    log("screenshot", name=name, ok=ok)


def main_window():
    return bpy.context.window_manager.windows[0]


def properties_area():
    win = main_window()
    areas = [a for a in win.screen.areas if a.type == "PROPERTIES"]
    return win, max(areas, key=lambda a: a.width * a.height)


def ui_context():
    win, area = properties_area()
    region = next(r for r in area.regions if r.type == "WINDOW")
    return {"window": win, "screen": win.screen, "area": area, "region": region}


def press_escape(win):
    """Esc pressed and released in ``win``, through Blender's own event queue."""
    win.event_simulate(type="ESC", value="PRESS")
    win.event_simulate(type="ESC", value="RELEASE")
    return {"window": window_index(win), "windows": len(bpy.context.window_manager.windows)}


def window_index(win):
    return [w.as_pointer() for w in bpy.context.window_manager.windows].index(win.as_pointer())


def cs_state():
    cs = bpy.context.scene.custom_sampling
    return {"running": cs.is_rendering, "fraction": round(cs.progress, 4), "text": cs.progress_text,
            "render_job": bpy.app.is_job_running("RENDER")}


_SNAPSHOT = []  # the add-on's own snapshot function, kept so it outlives disabling the add-on


def snapshot():
    if not _SNAPSHOT:
        from custom_sampling.blender.scene_state import snapshot as snap

        _SNAPSHOT.append(snap)
    return {k: repr(v) for k, v in _SNAPSHOT[0](bpy.context.scene).items()}


def our_handlers():
    lists = ("render_complete", "render_cancel", "depsgraph_update_post", "load_post", "render_pre")
    return {name: [f.__module__ for f in getattr(bpy.app.handlers, name)
                   if getattr(f, "__module__", "").startswith(MODULE)] for name in lists}


def temp_subpasses():
    shm = "/dev/shm" if os.path.isdir("/dev/shm") else "/tmp"
    return sorted(f for f in os.listdir(shm) if f.startswith(f"cs_{os.getpid()}_"))


def image_editors_showing(name):
    found = []
    for win in bpy.context.window_manager.windows:
        for area in win.screen.areas:
            if area.type == "IMAGE_EDITOR" and area.spaces.active.image is not None:
                found.append(area.spaces.active.image.name)
    return name in found, found


# -- steps: each returns the delay before the next one, or a (delay, same step) retry -------------
def step_setup():
    mod = addon_utils.enable(MODULE, default_set=True)
    log("enabled add-on", module=getattr(mod, "__file__", None))
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.render.resolution_x, scene.render.resolution_y = 96, 72
    scene.render.resolution_percentage = 100
    scene.cycles.samples = 4
    cs = scene.custom_sampling
    cs.output_path = os.path.join(ART, "cancelled.exr")
    cs.cache_dir = os.path.join(ART, "cache")
    cs.subpasses, cs.samples = 24, 32  # slow enough per subpass that Esc lands mid-render
    cs.filter = "lanczos"  # the preview then shows a negative lobe
    # Turn the big 3D viewport into a Properties editor on the Render tab, so the panel is large.
    win = main_window()
    view3d = max((a for a in win.screen.areas if a.type == "VIEW_3D"), key=lambda a: a.width * a.height)
    view3d.type = "PROPERTIES"  # its tabs exist once it has been drawn: see step_render_tab
    for area in win.screen.areas:
        area.tag_redraw()
    RESULTS["has_sample_subset"] = hasattr(scene.cycles, "use_sample_subset")
    RESULTS["panel_registered"] = hasattr(bpy.types, "CUSTOMSAMPLING_PT_render")
    return 1.5


def step_render_tab():
    for area in main_window().screen.areas:
        if area.type == "PROPERTIES":
            area.spaces.active.context = "RENDER"
            area.tag_redraw()
    return 1.0


def step_full_area():
    # Maximise the Properties editor (Ctrl+Space) so the whole Custom Sampling panel fits.
    with bpy.context.temp_override(**ui_context()):
        op(bpy.ops.screen.screen_full_area)
    return 1.0


def step_scroll_to_panel():
    # Our panel comes after Cycles' own: scroll to the end of the region.
    ctx = ui_context()
    with bpy.context.temp_override(**ctx):
        for _ in range(100):
            op(bpy.ops.view2d.scroll_down, deltax=0, deltay=40)
    ctx["area"].tag_redraw()
    return 1.0


class CS_PT_write_probe(bpy.types.Panel):
    """Tries a scene write directly and through the add-on's write gate, in a draw callback."""
    bl_space_type, bl_region_type, bl_context, bl_label = "PROPERTIES", "WINDOW", "render", "Write probe"

    def draw(self, context):
        from custom_sampling.blender import writes

        scene, out = context.scene, {}
        try:
            scene.render.filepath = scene.render.filepath
            out["direct"] = "written"
        except AttributeError as exc:
            out["direct"] = str(exc)
        try:
            writes.call(setattr, scene.render, "filepath", scene.render.filepath)
            out["gate"] = "written"
        except AttributeError as exc:
            out["gate"] = str(exc)
        RESULTS.setdefault("write_probe", out)
        self.layout.label(text="probe")


def step_write_probe():
    if "write_probe" not in RESULTS:
        if "probe_deadline" not in STATE:
            bpy.utils.register_class(CS_PT_write_probe)
            STATE["probe_deadline"] = time.monotonic() + 60
        for area in main_window().screen.areas:
            area.tag_redraw()
        if time.monotonic() > STATE["probe_deadline"]:
            RESULTS["errors"].append("the write-probe panel was never drawn")
            return 0.0
        return RETRY(0.1)
    bpy.utils.unregister_class(CS_PT_write_probe)
    return 0.2


def step_panel_screenshot():
    screenshot("01_panel.png")
    RESULTS["before"] = snapshot()
    RESULTS["display_before"] = bpy.context.preferences.view.render_display_type
    RESULTS["images_before"] = sorted(bpy.data.images.keys())
    return 0.2


def step_start_cancel_run():
    with bpy.context.temp_override(**ui_context()):
        ret = op(bpy.ops.custom_sampling.render, "INVOKE_DEFAULT")
    log("invoked render", ret=sorted(ret), state=cs_state())
    RESULTS["cancel_run_invoke"] = sorted(ret)
    STATE["deadline"] = time.monotonic() + 60
    return 0.2


def step_wait_mid_render():
    s = cs_state()
    RESULTS["progress"].append(s)
    cs = bpy.context.scene.custom_sampling
    done = round(s["fraction"] * cs.subpasses)
    if s["running"] and done >= 2 and s["render_job"]:
        screenshot("02_progress.png")
        RESULTS["mid_render"] = s
        return 0.0
    if not s["running"] and time.monotonic() > STATE["deadline"] - 55:
        RESULTS["errors"].append(f"render stopped before it could be cancelled: {s}")
        return 0.0
    if time.monotonic() > STATE["deadline"]:
        RESULTS["errors"].append("timed out waiting for the render to reach subpass 2")
        return 0.0
    return RETRY(0.05)


def step_press_escape():
    # Inside a Cycles render (where Blender's render operator swallows Esc unless the add-on's
    # listener is in front of it), in the main window: the one the render was started from.
    s = cs_state()
    if s["running"] and not s["render_job"]:
        return RETRY(0.005)
    RESULTS["escape"] = {**press_escape(main_window()), "state": cs_state()}
    log("pressed Esc", **RESULTS["escape"])
    STATE["deadline"] = time.monotonic() + 60
    return 0.2


def wait_for_stop(what):
    """While the render runs: a retry, or past the step's deadline an error (``what`` did not
    happen) and 0.0; None once it has stopped."""
    s = cs_state()
    RESULTS["progress"].append(s)
    if not (s["running"] or s["render_job"]):
        return None
    if time.monotonic() > STATE["deadline"]:
        RESULTS["errors"].append(f"{what} before the deadline: {s}")
        return 0.0
    return RETRY(0.1)


def step_wait_cancelled():
    waiting = wait_for_stop("Esc did not stop the render")
    if waiting is not None:
        return waiting
    s = cs_state()
    RESULTS["after_cancel"] = s
    RESULTS["after"] = snapshot()
    RESULTS["display_after_cancel"] = bpy.context.preferences.view.render_display_type
    RESULTS["images_after_cancel"] = sorted(bpy.data.images.keys())
    RESULTS["cancel_exr_exists"] = os.path.exists(os.path.join(ART, "cancelled.exr"))
    log("cancelled", state=s)
    return 1.0


def step_cancel_screenshot():
    screenshot("03_cancelled.png")
    return 0.2


def op(operator, *args, **kwargs):
    """Call an operator through the add-on's write gate: in Blender's stuck read-only state (see
    the add-on's writes.py) Python operator calls are refused as scene writes are."""
    from custom_sampling.blender import writes

    return writes.call(operator, *args, **kwargs)


def set_settings(**values):
    """Set Custom Sampling settings through the add-on's write gate: after a render Blender can
    stay in its read-only state, refusing the driver's writes as it refuses the add-on's."""
    from custom_sampling.blender import writes

    cs = bpy.context.scene.custom_sampling
    writes.call(lambda: [setattr(cs, k, v) for k, v in values.items()])


def start_render(name, seconds=60, **settings):
    """Set ``settings`` and start the modal render as the Render button does; RESULTS[name]
    holds the scene before it and what invoke returned."""
    set_settings(output_path=os.path.join(ART, f"{name}.exr"), **settings)
    RESULTS[name] = {"before": snapshot()}
    with bpy.context.temp_override(**ui_context()):
        RESULTS[name]["invoke"] = sorted(op(bpy.ops.custom_sampling.render, "INVOKE_DEFAULT"))
    if RESULTS[name]["invoke"] != ["RUNNING_MODAL"]:  # what the cache held, to see why
        cache = os.path.join(ART, "cache")
        RESULTS[name]["cache"] = {d: sorted(os.listdir(os.path.join(cache, d)))
                                  for d in (os.listdir(cache) if os.path.isdir(cache) else [])}
        RESULTS[name]["settings"] = {k: getattr(bpy.context.scene.custom_sampling, k)
                                     for k in ("seed", "subpasses", "samples", "pattern", "noise_probe")}
        try:
            RESULTS[name]["entries"] = [open(os.path.join(cache, d, "entry.json")).read() for d in RESULTS[name]["cache"]
                                        if os.path.isfile(os.path.join(cache, d, "entry.json"))]
        except OSError as exc:
            RESULTS[name]["entries"] = str(exc)
    log(f"invoked {name} render", ret=RESULTS[name]["invoke"])
    STATE["deadline"] = time.monotonic() + seconds
    return 0.3


def step_start_full_run():
    # Other offsets than the cancelled run (seed 1), so nothing comes from its cache.
    return start_render("result", seconds=90, subpasses=4, samples=2, seed=1)


def step_wait_full():
    waiting = wait_for_stop("the full render did not finish")
    if waiting is not None:
        return waiting
    s = cs_state()
    img = bpy.data.images.get("Custom Sampling Result")
    shown, editors = image_editors_showing("Custom Sampling Result")
    RESULTS["full"] = {
        "state": s, "image": None if img is None else {"size": list(img.size), "is_float": img.is_float},
        "shown_in_image_editor": shown, "image_editors": editors,
        "exr_exists": os.path.exists(os.path.join(ART, "result.exr")),
        "scene_restored": snapshot() == RESULTS["before"],
    }
    log("full render done", **RESULTS["full"])
    for win in bpy.context.window_manager.windows:
        for area in win.screen.areas:
            area.tag_redraw()
    return 1.5


def step_result_screenshot():
    screenshot("04_result.png")
    return 0.0


def _start_cancellable(name, seed):
    return start_render(name, subpasses=24, samples=32, seed=seed)


def wait_until_running(name):
    """Until the render runs (a subpass done, a Cycles job going): a retry, or past the step's
    deadline an error and 0.0; None once it runs."""
    s = cs_state()
    if s["running"] and s["render_job"] and s["fraction"] > 0:
        return None
    if time.monotonic() > STATE["deadline"]:
        RESULTS["errors"].append(f"the {name} render never got going: {s}")
        return 0.0
    return RETRY(0.05)


def _cancel_when_running(name, cancel):
    """Once the render runs (a subpass done, a Cycles job going), cancel it with ``cancel()``."""
    waiting = wait_until_running(name)
    if waiting is not None:
        return waiting
    RESULTS[name]["at_cancel"] = cs_state()
    RESULTS[name]["how"] = cancel()
    log(f"cancelled {name}", how=RESULTS[name]["how"])
    STATE["deadline"] = time.monotonic() + 60
    return 0.2


def _wait_cancelled(name):
    waiting = wait_for_stop(f"the {name} render did not stop")
    if waiting is not None:
        return waiting
    s = cs_state()
    RESULTS[name].update(after=s, restored=snapshot() == RESULTS[name]["before"],
                         exr_exists=os.path.exists(os.path.join(ART, f"{name}.exr")))
    log(f"{name} stopped", **RESULTS[name])
    return 0.2


def step_start_other_window_run():
    return _start_cancellable("other_window", 3)


def step_escape_in_other_window():
    # The render window the full run opened: a window other than the one that started this render.
    def cancel():
        others = [w for w in bpy.context.window_manager.windows if w.as_pointer() != main_window().as_pointer()]
        if not others:
            RESULTS["errors"].append("no second window to press Esc in")
            return None
        return press_escape(others[0])
    return _cancel_when_running("other_window", cancel)


def step_wait_other_window():
    return _wait_cancelled("other_window")


def step_start_operator_run():
    return _start_cancellable("operator", 4)


def step_cancel_operator():
    def cancel():
        RESULTS["operator"]["poll_running"] = bpy.ops.custom_sampling.cancel.poll()
        return sorted(op(bpy.ops.custom_sampling.cancel))
    return _cancel_when_running("operator", cancel)


def step_wait_operator():
    r = _wait_cancelled("operator")
    if not isinstance(r, RETRY):
        RESULTS["operator"]["poll_idle"] = bpy.ops.custom_sampling.cancel.poll()
    return r


ANIM_K = 4  # subpasses per frame of the animation run


def anim_file(frame):
    return os.path.join(ART, f"anim_{frame:04d}.exr")


def file_state(path):
    """(size, mtime in ns, a hash of the bytes) of ``path``, or None when there is no file."""
    import hashlib

    if not os.path.isfile(path):
        return None
    st = os.stat(path)
    with open(path, "rb") as f:
        return [st.st_size, st.st_mtime_ns, hashlib.sha256(f.read()).hexdigest()]


def step_start_animation():
    # Frames 1-3 with Placeholders on: Esc in frame 2 must leave frame 1 and no frame 2 file.
    from custom_sampling.blender import writes

    scene = bpy.context.scene

    def frames():
        scene.frame_start, scene.frame_end, scene.frame_step = 1, 3, 1
        scene.render.use_overwrite, scene.render.use_placeholder = True, True
    writes.call(frames)
    set_settings(output_path=os.path.join(ART, "anim_####.exr"), subpasses=ANIM_K, samples=2, seed=5)
    RESULTS["animation"] = {"before": snapshot(), "texts": []}
    with bpy.context.temp_override(**ui_context()):
        RESULTS["animation"]["invoke"] = sorted(op(bpy.ops.custom_sampling.render_animation, "INVOKE_DEFAULT"))
    log("invoked the animation", ret=RESULTS["animation"]["invoke"])
    STATE["deadline"] = time.monotonic() + 90
    return 0.05


def step_escape_during_frame_2():
    """Esc as soon as frame 1 is finished and frame 2's Cycles renders run (early in frame 2)."""
    from custom_sampling.blender.ui import modal_render

    anim = RESULTS["animation"]
    render = modal_render.active()
    plan = getattr(render, "plan", None)
    s = cs_state()
    if s["text"] not in anim["texts"][-1:]:
        anim["texts"].append(s["text"])
    if plan is not None and plan.finished == [1] and plan.current == 2 and s["render_job"]:
        anim["at_escape"] = {"state": s, "finished": list(plan.finished), "current": plan.current,
                             "done_in_frame": len(render.job.done), "frame_1": file_state(anim_file(1)),
                             "frame_2": file_state(anim_file(2))}
        anim["escape"] = press_escape(main_window())
        log("pressed Esc in frame 2", **anim["at_escape"])
        STATE["deadline"] = time.monotonic() + 60
        return 0.2
    if plan is not None and (plan.current or 0) > 2 or (render is None and time.monotonic() > STATE["deadline"] - 85):
        RESULTS["errors"].append(f"the animation got past frame 2 before Esc could be pressed: {s}, {plan}")
        return 0.0
    if time.monotonic() > STATE["deadline"]:
        RESULTS["errors"].append(f"the animation never reached frame 2: {s}, {plan}")
        return 0.0
    return RETRY(0.02)


def step_wait_animation_cancelled():
    waiting = wait_for_stop("Esc did not stop the animation")
    if waiting is not None:
        return waiting
    import numpy as np
    from custom_sampling.core import exr_io

    anim = RESULTS["animation"]
    img = bpy.data.images.get("Custom Sampling Result")
    diff = None
    if img is not None and os.path.isfile(anim_file(1)):
        frame_1 = exr_io.read_exr(anim_file(1))[0]
        shown = np.empty(len(img.pixels), np.float32)
        img.pixels.foreach_get(shown)
        if shown.size == frame_1.size:
            diff = float(np.abs(shown.reshape(frame_1.shape)[::-1] - frame_1).max())
    anim.update(after=cs_state(), restored=snapshot() == anim["before"],
                files={f: file_state(anim_file(f)) for f in (1, 2, 3)},
                temp_files=sorted(f for f in os.listdir(ART) if f.startswith(".anim_")),
                result_vs_frame_1=diff, display=bpy.context.preferences.view.render_display_type)
    log("animation stopped", **{k: v for k, v in anim.items() if k != "before"})
    return 0.2


def step_start_disable_run():
    return _start_cancellable("disabled", 2)


def step_disable_mid_render():
    waiting = wait_until_running("disable")
    if waiting is not None:
        return waiting
    s = cs_state()
    # Disable inside Blender's read-only state (Cycles' render callback running on the render
    # thread), the moment that left the add-on half unregistered, when this Blender shows it.
    scene = bpy.context.scene
    try:
        scene.render.filepath = scene.render.filepath
        readonly = False
    except AttributeError:
        readonly = True
    tries = STATE["readonly_tries"] = STATE.get("readonly_tries", 0) + 1
    if not readonly and tries < 400 and s["fraction"] < 0.5:
        return RETRY(0.005)
    # Disabling the add-on mid-render must stop it, restore the scene and leave nothing behind.
    addon_utils.disable(MODULE, default_set=True)
    RESULTS["disable"] = {
        "state_at_disable": s,
        "scene_property": hasattr(bpy.types.Scene, "custom_sampling"),
        "panel_registered": hasattr(bpy.types, "CUSTOMSAMPLING_PT_render"),
        "handlers": our_handlers(),
        "display": bpy.context.preferences.view.render_display_type,
        "render_job_at_disable": bpy.app.is_job_running("RENDER"),
        "readonly_at_disable": readonly, "tries": tries,
    }
    log("disabled mid-render", **RESULTS["disable"])
    STATE["deadline"] = time.monotonic() + 60
    return 0.2


def step_wait_job_gone():
    # The add-on restores the scene only once Cycles' job has ended (restoring view-layer passes
    # under a running render crashed Blender): wait for both.
    if bpy.app.is_job_running("RENDER") or snapshot() != RESULTS["disabled"]["before"]:
        if time.monotonic() > STATE["deadline"]:
            RESULTS["errors"].append("the render job never ended, or the scene was not restored, "
                                     "after disabling")
            return 0.0
        return RETRY(0.1)
    RESULTS["disable"]["temp_files_left"] = temp_subpasses()
    RESULTS["disable"]["scene_restored_after_job"] = snapshot() == RESULTS["disabled"]["before"]
    RESULTS["disable"]["exr_exists"] = os.path.exists(os.path.join(ART, "disabled.exr"))
    return 0.0


class RETRY(float):
    """A delay that repeats the current step."""


STEPS = [step_setup, step_render_tab, step_full_area, step_scroll_to_panel, step_write_probe, step_panel_screenshot, step_start_cancel_run,
         step_wait_mid_render, step_press_escape, step_wait_cancelled, step_cancel_screenshot,
         step_start_full_run, step_wait_full, step_result_screenshot,
         step_start_other_window_run, step_escape_in_other_window, step_wait_other_window,
         step_start_operator_run, step_cancel_operator, step_wait_operator,
         step_start_animation, step_escape_during_frame_2, step_wait_animation_cancelled, step_start_disable_run,
         step_disable_mid_render, step_wait_job_gone]
STATE = {"i": 0, "deadline": 0.0}


def tick():
    try:
        if STATE["i"] >= len(STEPS):
            return finish()
        step = STEPS[STATE["i"]]
        delay = step()
        if not isinstance(delay, RETRY):
            STATE["i"] += 1
        if RESULTS["errors"] and not isinstance(delay, RETRY):
            # Keep going only for screenshots of what went wrong, then stop.
            if step.__name__ not in ("step_cancel_screenshot", "step_result_screenshot"):
                screenshot(f"error_after_{step.__name__}.png")
            return finish()
        return max(float(delay), 0.01)
    except Exception:  # noqa: BLE001 - recorded, then Blender quits
        RESULTS["errors"].append(traceback.format_exc())
        return finish()


def finish():
    RESULTS["done"] = True
    save_results()
    def quit_blender():
        try:
            bpy.ops.wm.quit_blender()
        except RuntimeError:  # the read-only state, after the add-on (and its gate) is gone
            os._exit(0)

    bpy.app.timers.register(quit_blender, first_interval=0.5)
    return None


bpy.app.timers.register(tick, first_interval=2.0)
