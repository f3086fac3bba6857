"""Render, Re-filter and Preset operators.

``custom_sampling.render`` has two drivers over the same engine (``SubpassRender``, or
``AdaptiveRender`` when Adaptive is on): ``execute`` renders with blocking renders (scripts,
background mode, tests) and ``invoke`` starts a modal operator that renders one task (a subpass,
a partial subpass or a noise-probe render) per step with ``render.render('INVOKE_DEFAULT')`` so
the UI stays live and Esc can cancel.  Either way the scene is restored by the engine's context
manager, on success, error and cancel alike.

In the per-pixel modes (``camera``, ``atlas``: ``render_modes``) the render runs through the
OSL offset camera; its job (``per_pixel_renderer.PerPixelRender``) has the same task interface,
so the same modal loop steps through its Cycles renders with progress and Esc.  There is no
cache, re-filter, adaptive or noise probe there.

Changing the filter never renders: when everything the current settings need is cached, Render
re-filters at once instead of starting the modal job, and with Live Re-filter on, editing a
reconstruction setting re-filters by itself (debounced by a timer).

No ``from __future__ import annotations``: Blender needs the operator properties evaluated.
"""
import time

import numpy as np

import bpy
from bpy.props import EnumProperty
from bpy.types import Operator

from . import properties, render_modes
from .output import check_writable, write_exr
from .subpass_renderer import (RenderCancelled, RenderError, cache_report, check_scene, effective_settings,
                               missing_subpasses, render_blocking)

RESULT_IMAGE = "Custom Sampling Result"
COUNTS_IMAGE = "Custom Sampling Subpasses"  # adaptive renders: subpasses per pixel, as colours
LIVE_REFILTER_DELAY = 0.3  # seconds of quiet after the last edit before re-filtering
TIMER_STEP = 0.1  # seconds between modal steps; a subpass render is rarely shorter
# A render job that stops without a complete/cancel handler (should not happen) is given this
# long for the handler to arrive before its output is checked anyway.
HANDLER_GRACE = 2.0


# -- shared request/result steps ---------------------------------------------------------------
class Request:
    """Everything a render needs, validated before anything starts."""

    def __init__(self, context):
        scene = context.scene
        check_scene(scene)
        cs = scene.custom_sampling
        self.scene = scene
        self.mode = properties.to_mode(cs)
        self.settings = properties.to_settings(cs)
        problem = properties.mode_problem(scene)
        if problem:
            raise RenderError(problem)
        self.per_pixel = properties.is_per_pixel(cs)
        # Greyed out in the panel for the per-pixel modes: they do not apply there.
        self.adaptive = properties.to_adaptive(cs)
        self.noise_probe = bool(cs.noise_probe) and not self.per_pixel
        self.out = str(check_writable(properties.resolve_output(scene)))
        self.cache = None if self.per_pixel else properties.resolve_cache_dir(cs)

    def __repr__(self):
        return (f"Request({self.scene.name!r}, mode={self.mode!r}, {self.settings!r}, "
                f"adaptive={self.adaptive!r})")

    def kwargs(self) -> dict:
        if self.per_pixel:
            return {}
        return dict(adaptive=self.adaptive, cache_dir=self.cache, noise_probe=self.noise_probe)

    def render(self, **kw):
        """The blocking render of the chosen mode (``render_modes.get``)."""
        return render_modes.get(self.mode)(self.scene, self.settings, **self.kwargs(), **kw)


def _request(context):
    """(scene, settings, exr, cache) of the current request (see ``Request`` for the rest)."""
    req = Request(context)
    return req.scene, req.settings, req.out, req.cache


def store_result(pixels: np.ndarray):
    """Put the reconstruction into the float image "Custom Sampling Result" (created or reused)."""
    h, w = pixels.shape[:2]
    img = bpy.data.images.get(RESULT_IMAGE)
    if img is not None and (img.source != "GENERATED" or not img.is_float):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(RESULT_IMAGE, w, h, alpha=True, float_buffer=True)
    elif tuple(img.size) != (w, h):
        # Scaling keeps the same datablock, so Image Editors already showing it stay on it.
        img.scale(w, h)
    img.pixels.foreach_set(np.ascontiguousarray(pixels[::-1], np.float32).ravel())
    img.update()
    return img


def show_result(context, img) -> bool:
    """Show ``img`` in an Image Editor: the render view if open, else any; True when shown."""
    wm = context.window_manager
    editors = [(area, area.spaces.active) for win in wm.windows for area in win.screen.areas
               if area.type == "IMAGE_EDITOR"]
    if not editors and context.window is not None and not bpy.app.background:
        try:
            # Opens the render view the way the user's preferences say (new window by default).
            bpy.ops.render.view_show("INVOKE_DEFAULT")
        except RuntimeError:
            pass
        editors = [(area, area.spaces.active) for win in wm.windows for area in win.screen.areas
                   if area.type == "IMAGE_EDITOR"]
    if not editors:
        return False

    def rank(item):
        shown = item[1].image
        return 0 if shown is img else 1 if shown is not None and shown.type == "RENDER_RESULT" else 2

    area, space = min(editors, key=rank)
    space.image = img
    area.tag_redraw()
    return True


def store_counts(counts: np.ndarray, k_max: int):
    """Subpasses per pixel as the colour image "Custom Sampling Subpasses" (dark: few, bright: many)."""
    from .adaptive_renderer import count_colours

    rgba = count_colours(counts, k_max)
    h, w = counts.shape
    img = bpy.data.images.get(COUNTS_IMAGE)
    if img is not None and (img.source != "GENERATED" or not img.is_float or tuple(img.size) != (w, h)):
        bpy.data.images.remove(img)
        img = None
    if img is None:
        img = bpy.data.images.new(COUNTS_IMAGE, w, h, alpha=True, float_buffer=True)
    img.pixels.foreach_set(np.ascontiguousarray(rgba[::-1], np.float32).ravel())
    img.update()
    return img


def _deliver(context, scene, result, out_path: str):
    write_exr(out_path, result.pixels, result.metadata)
    img = store_result(result.pixels)
    if result.subpass_counts is not None:
        store_counts(result.subpass_counts, int(result.metadata.get("subpasses", 1)))
    show_result(context, img)
    return img


def _error_text(exc: Exception) -> str:
    """User errors (ValueError and friends) speak for themselves; anything else is a bug: name it."""
    if isinstance(exc, (ValueError, OSError, RuntimeError)):
        return str(exc)
    return f"internal error {type(exc).__name__}: {exc}"


def _summary(result, out_path: str, seconds: float) -> str:
    mode = result.metadata.get("mode", "shift")
    if mode != "shift":
        return (f"Custom Sampling: mode {mode!r}, {result.metadata.get('subpasses', '?')} per-pixel slots in "
                f"{result.rendered} Cycles renders, {seconds:.1f} s; saved {out_path}"
                + "".join(f"; {note}" for note in result.notes))
    what = "renders" if "adaptive" in result.metadata else "subpasses"
    text = (f"Custom Sampling: {result.rendered} {what} rendered, {result.cached} from cache, "
            f"{seconds:.1f} s; saved {out_path}")
    ad = result.metadata.get("adaptive")
    if ad:
        text += (f"; adaptive: {ad['mean_subpasses']:.1f} subpasses per pixel on average "
                 f"({ad['min_subpasses_got']}-{ad['max_subpasses_got']}, image {COUNTS_IMAGE!r})")
    for note in result.notes:
        text += f"; {note}"
    return text


def _format_eta(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    if seconds >= 3600:
        return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"
    return f"{seconds // 60}:{seconds % 60:02d}"


def progress_text(p, mode: str = "shift") -> str:
    if mode != "shift":  # Progress counts Cycles renders here (a render holds G slots in atlas)
        return f"Render {p.subpass} of {p.total} ({mode}), ETA {_format_eta(p.eta)}"
    src = " (cached)" if p.from_cache else ""
    return f"Subpass {p.subpass} of {p.total}{src}, ETA {_format_eta(p.eta)}"


def _task_text(job, task) -> str:
    if task.probe >= 0:
        return "Noise probe: is the scene deterministic?"
    if getattr(job, "mode", "shift") != "shift":
        return f"Render {task.subpass + 1} of {job.renders} ({job.mode}), rendering"
    return f"Subpass {len(job.done)} of {job.settings.subpasses}, rendering"


def _redraw_properties(context) -> None:
    wm = context.window_manager if context is not None else bpy.context.window_manager
    for win in wm.windows:
        for area in win.screen.areas:
            if area.type in {"PROPERTIES", "IMAGE_EDITOR"}:
                area.tag_redraw()


# -- render-job handlers: they only set flags (they may run on the render thread) -------------
class _RenderFlags:
    def __init__(self):
        self.complete = False
        self.cancelled = False

    def reset(self):
        self.complete = self.cancelled = False

    def __repr__(self):
        return f"_RenderFlags(complete={self.complete}, cancelled={self.cancelled})"


FLAGS = _RenderFlags()


def _on_render_complete(*_args):
    FLAGS.complete = True


def _on_render_cancel(*_args):
    FLAGS.cancelled = True


def _add_render_handlers():
    for lst, fn in ((bpy.app.handlers.render_complete, _on_render_complete),
                    (bpy.app.handlers.render_cancel, _on_render_cancel)):
        if fn not in lst:
            lst.append(fn)


def _remove_render_handlers():
    for lst, fn in ((bpy.app.handlers.render_complete, _on_render_complete),
                    (bpy.app.handlers.render_cancel, _on_render_cancel)):
        while fn in lst:
            lst.remove(fn)


def _render_job_running() -> bool:
    return bpy.app.is_job_running("RENDER")


def _scene_writable(scene) -> bool:
    """Blender refuses ID writes for a moment while it finishes a cancelled render job (seen on a
    loaded machine: AttributeError "Writing to ID classes in this context is not allowed")."""
    try:
        scene.render.filepath = scene.render.filepath
        return True
    except (AttributeError, ReferenceError):
        return False


def _restore_after_render_job(job, restore) -> None:
    """Call ``restore()`` (which leaves ``job``'s context and so restores the scene) once Blender's
    render job has really ended.  Restoring while Cycles still renders changes view-layer passes
    under the running engine: Blender then calls Cycles' ``update_render_passes`` from the main
    thread beside the render thread, and crashed in ``register_passes`` when the add-on was
    disabled mid-render.  The timer is persistent so that loading a file cannot drop the restore,
    and it keeps no reference to the operator, which may already be freed."""
    def tick():
        try:
            if _render_job_running() or not _scene_writable(job.scene):
                return 0.1
        except ReferenceError:  # the scene is gone (file loaded): nothing to restore
            return None
        try:
            restore()
        except Exception as exc:  # noqa: BLE001 - a timer must not raise into Blender
            print(f"Custom Sampling could not restore the scene: {exc}")
        _redraw_properties(None)
        return None

    bpy.app.timers.register(tick, first_interval=0.0, persistent=True)


def request_cancel(reason: str = "Cancelling after the current subpass...") -> bool:
    """Ask the running modal render to stop after its current Cycles render (the scene is then
    restored).  Esc in any Blender window, ``custom_sampling.cancel`` and scripts all end here.
    Returns False when no render is running."""
    op = CUSTOMSAMPLING_OT_render._active
    if op is None or op._closed:
        return False
    op._cancel = True
    properties.STATUS.text = reason
    _redraw_properties(None)
    return True


# -- Re-filter availability, memoised: a scene fingerprint is too slow for every redraw --------
class _CacheProbe:
    def __init__(self):
        self.generation = 0  # bumped on every depsgraph update (any scene edit)
        self._key = None
        self._answer = (False, "")
        self._report_key = None
        self._report = ""

    def invalidate(self):
        self.generation += 1

    def _request(self, context):
        scene = context.scene
        cs = scene.custom_sampling
        settings = properties.to_settings(cs)
        adaptive = properties.to_adaptive(cs)
        cache_dir = properties.resolve_cache_dir(cs)
        key = (scene.name, cs.mode, repr(settings), repr(adaptive), cs.noise_probe, scene.frame_current,
               cache_dir, self.generation)
        return scene, cs, settings, adaptive, cache_dir, key

    def status(self, context):
        """(True, "") when every subpass of the current settings is cached, else (False, why)."""
        cs = context.scene.custom_sampling
        if properties.is_per_pixel(cs):
            return False, (f"Re-filter needs mode 'shift': mode {cs.mode!r} keeps no subpass cache "
                           "(render again to change the filter)")
        if not cs.use_cache:
            return False, "Turn on Use Cache and render once: re-filtering reuses cached subpasses"
        try:
            scene, cs, settings, adaptive, cache_dir, key = self._request(context)
        except ValueError as exc:
            return False, str(exc)
        if key != self._key:
            self._key, self._answer = key, self._probe(scene, settings, cache_dir, adaptive, cs.noise_probe)
        return self._answer

    def report(self, context) -> str:
        """One line for the panel: what the cache holds for these settings, what would render."""
        cs = context.scene.custom_sampling
        if properties.is_per_pixel(cs):
            return (f"Mode {cs.mode!r}: every render renders all {cs.subpasses} slots (no cache); "
                    "the UI waits until it is done")
        if not cs.use_cache:
            return ""
        try:
            scene, cs, settings, adaptive, cache_dir, key = self._request(context)
        except ValueError:
            return ""
        if key != self._report_key:
            self._report_key = key
            try:
                if adaptive is not None:
                    ok, why = self.status(context)
                    self._report = ("Adaptive render cached: filter changes re-filter without rendering"
                                    if ok else "Adaptive: the tiles decide; cached subpasses are reused")
                else:
                    text = cache_report(scene, settings, cache_dir, cs.noise_probe).message()
                    self._report = text[0].upper() + text[1:]
            except (ValueError, OSError) as exc:
                self._report = str(exc)
        return self._report

    @staticmethod
    def _probe(scene, settings, cache_dir, adaptive=None, noise_probe=False):
        try:
            if adaptive is not None:
                from .adaptive_renderer import missing_renders

                eff = effective_settings(scene, settings, cache_dir, noise_probe)
                missing = missing_renders(scene, eff, adaptive, cache_dir)
                if missing is None:
                    return False, ("No adaptive render with these scene, sampling and adaptive settings "
                                   "is cached; render first")
                if missing:
                    return False, f"No valid cache: {missing} partial subpasses are gone; render first"
                return True, ""
            missing = missing_subpasses(scene, settings, cache_dir, noise_probe)
        except (ValueError, OSError) as exc:
            return False, str(exc)
        if missing:
            return False, (f"No valid cache: {len(missing)} of {settings.subpasses} subpasses are not "
                           "cached for this scene, frame, pattern and samples; render first")
        return True, ""


PROBE = _CacheProbe()


def _on_depsgraph_update(*_args):
    PROBE.invalidate()


def refilter_now(context) -> str:
    """Reconstruct from the cache with the current filter, deliver, and return the summary."""
    t0 = time.perf_counter()
    req = Request(context)
    if req.per_pixel:
        raise RenderError(f"re-filtering needs mode 'shift'; mode {req.mode!r} keeps no subpass cache")
    if req.cache is None:
        raise RenderError("re-filtering needs Use Cache (the subpasses to re-filter)")
    result = render_blocking(req.scene, req.settings, refilter_only=True, **req.kwargs())
    _deliver(context, req.scene, result, req.out)
    msg = _summary(result, req.out, time.perf_counter() - t0)
    properties.STATUS.reset(msg.replace("Custom Sampling: ", "Re-filtered: "))
    return msg


class _LiveRefilter:
    """A one-shot timer, restarted by every edit, so a slider drag re-filters once at the end."""

    def __init__(self):
        self.scene_name = None
        self.last_error = None

    def schedule(self, cs) -> bool:
        if not cs.live_refilter or properties.STATUS.running or bpy.app.background:
            return False
        if bpy.data.images.get(RESULT_IMAGE) is None:
            return False  # nothing rendered yet, nothing to update
        self.cancel()
        scene = cs.id_data
        self.scene_name = scene.name if scene is not None else None
        bpy.app.timers.register(self.tick, first_interval=LIVE_REFILTER_DELAY)
        return True

    def cancel(self) -> None:
        if bpy.app.timers.is_registered(self.tick):
            bpy.app.timers.unregister(self.tick)

    def tick(self):
        """Re-filter now if the cache has every subpass; returns None (do not repeat)."""
        context = bpy.context
        if properties.STATUS.running or context.scene is None or context.scene.name != self.scene_name:
            return None
        ok, _why = PROBE.status(context)
        if not ok:
            return None
        try:
            refilter_now(context)
            self.last_error = None
        except (ValueError, OSError, RuntimeError) as exc:
            self.last_error = str(exc)
            properties.STATUS.reset(f"Re-filter failed: {exc}")
        _redraw_properties(context)
        return None


LIVE = _LiveRefilter()


def schedule_live_refilter(cs) -> bool:
    return LIVE.schedule(cs)


# -- operators ---------------------------------------------------------------------------------
def _poll_message(cls, message):
    # Blender 3.0+ shows it in the greyed-out button's tooltip.
    if hasattr(cls, "poll_message_set"):
        cls.poll_message_set(message)


class CUSTOMSAMPLING_OT_render(Operator):
    """Render one Cycles subpass per pattern offset, reconstruct with the chosen filter, save the EXR"""

    bl_idname = "custom_sampling.render"
    bl_label = "Render"
    bl_options = {"REGISTER"}

    _active = None  # the running modal instance, so unregister can stop it

    @classmethod
    def poll(cls, context):
        if properties.STATUS.running:
            _poll_message(cls, "A Custom Sampling render is already running")
            return False
        return context.scene is not None

    # -- blocking path ---------------------------------------------------------------------
    def execute(self, context):
        t0 = time.perf_counter()
        wm = context.window_manager
        try:
            req = Request(context)
            properties.STATUS.reset()
            if context.window is not None:
                wm.progress_begin(0, 1)

            def progress(p):
                properties.STATUS.fraction = p.subpass / p.total
                properties.STATUS.text = progress_text(p, req.mode)
                if context.window is not None:
                    wm.progress_update(p.subpass / p.total)

            try:
                result = req.render(progress=progress)
            finally:
                if context.window is not None:
                    wm.progress_end()
            _deliver(context, req.scene, result, req.out)
        except RenderCancelled as exc:
            properties.STATUS.reset(f"Cancelled: {exc}")
            self.report({"WARNING"}, f"Custom Sampling {exc}; scene restored")
            return {"CANCELLED"}
        except (ValueError, OSError, RuntimeError) as exc:
            properties.STATUS.reset(f"Failed: {exc}")
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        finally:
            PROBE.invalidate()
        msg = _summary(result, req.out, time.perf_counter() - t0)
        properties.STATUS.reset(msg.replace("Custom Sampling: ", "Done: "))
        self.report({"INFO"}, msg)
        return {"FINISHED"}

    # -- modal path ------------------------------------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        ok, _why = PROBE.status(context)
        if ok:
            # Everything is cached (only the filter changed): re-filter now, no render job.
            return self.execute(context)
        try:
            req = Request(context)
            job = render_modes.make_job(req.mode, req.scene, req.settings, progress=self._on_progress,
                                        **req.kwargs())
            job.__enter__()
        except (ValueError, OSError, RuntimeError) as exc:
            properties.STATUS.reset(f"Failed: {exc}")
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        settings, out = req.settings, req.out
        self._job, self._out, self._t0 = job, out, time.perf_counter()
        # Without a render window per subpass, focus stays on this window, so Esc reaches Blender's
        # render job and this operator (a render window that takes the focus swallows it), and
        # hundreds of tiny renders do not flash a window.  Restored before the result is shown.
        view = context.preferences.view
        self._display = view.render_display_type
        view.render_display_type = "NONE"
        self._task = None  # the task whose render job is running
        self._stopped_at = None  # when the render job was first seen stopped without a handler
        self._cancel = False
        self._closed = False
        self._listening = {context.window.as_pointer()}  # this window's Esc reaches modal()
        self._wm = context.window_manager
        self._mode = req.mode
        wm = context.window_manager
        _add_render_handlers()
        self._timer = wm.event_timer_add(TIMER_STEP, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 1)
        properties.STATUS.reset()
        properties.STATUS.running = True
        self._set_status(context, f"Subpass 0 of {settings.subpasses}, starting (Esc to cancel)")
        CUSTOMSAMPLING_OT_render._active = self
        return {"RUNNING_MODAL"}

    def _on_progress(self, p):
        properties.STATUS.fraction = p.subpass / p.total
        properties.STATUS.text = progress_text(p, self._mode)
        try:
            self._wm.progress_update(p.subpass / p.total)
        except (AttributeError, ReferenceError):
            pass

    def _set_status(self, context, text):
        properties.STATUS.text = text
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(f"Custom Sampling: {text}" if text else None)
        _redraw_properties(context)

    def modal(self, context, event):
        if self._closed:
            # Opening the render view from inside modal() can get this handler called once more
            # after it returned FINISHED (seen in Blender 3.4); the work is done, just leave.
            return {"FINISHED"}
        if event.type == "ESC" and event.value == "PRESS":
            request_cancel()
            self._set_status(context, properties.STATUS.text)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            self._listen_in_every_window(context)
            return self._step(context)
        except RenderCancelled as exc:
            return self._close(context, f"{exc}; scene restored", cancelled=True)
        except Exception as exc:  # noqa: BLE001 - an escaping error would leak the timer and job
            msg = _error_text(exc)
            self.report({"ERROR"}, msg)
            return self._close(context, f"Failed: {msg}", cancelled=True)

    def _listen_in_every_window(self, context) -> None:
        """Esc must cancel from any window (the render window, a second main window), but this
        modal handler only sees the events of the window it was started in: every other window,
        including ones opened later, gets a small listener of its own."""
        for win in context.window_manager.windows:
            key = win.as_pointer()
            if key in self._listening:
                continue
            self._listening.add(key)
            with context.temp_override(window=win, screen=win.screen):
                bpy.ops.custom_sampling.cancel_listener("INVOKE_DEFAULT")

    def _render_finished(self) -> bool:
        if _render_job_running():
            self._stopped_at = None
            return False
        if FLAGS.complete or FLAGS.cancelled:
            return True
        now = time.perf_counter()
        if self._stopped_at is None:
            self._stopped_at = now
        return now - self._stopped_at > HANDLER_GRACE

    def _step(self, context):
        job = self._job
        if self._task is not None:
            if not self._render_finished():
                self._set_status(context, properties.STATUS.text)  # keeps the status bar up
                return {"PASS_THROUGH"}
            task, self._task = self._task, None
            if FLAGS.cancelled:
                # Esc in Blender's own render job cancels it; treat that as cancelling ours too.
                self._cancel = True
            else:
                job.collect_task(task)
                self._set_status(context, properties.STATUS.text)
        if self._cancel:
            return self._close(context, f"Cancelled after {len(job.done)} of {job.settings.subpasses} "
                                        "subpasses; scene restored", cancelled=True)
        deadline = time.perf_counter() + TIMER_STEP
        while True:
            task = job.next_task()
            if task is None:
                return self._finish(context)
            if not job.task_cached(task):
                break
            job.load_task(task)
            if time.perf_counter() > deadline:  # stay responsive while a big cache loads
                self._set_status(context, properties.STATUS.text)
                return {"PASS_THROUGH"}
        job.prepare_task(task)
        FLAGS.reset()
        self._stopped_at = None
        started = bpy.ops.render.render("INVOKE_DEFAULT", write_still=True, scene=job.scene.name)
        if "RUNNING_MODAL" not in started:
            raise RenderError(f"Blender did not start the render of {task} ({sorted(started)}); "
                              "is another render running?")
        self._task = task
        if task.probe >= 0 or not properties.STATUS.text.startswith(("Subpass", "Render")):
            self._set_status(context, _task_text(job, task))
        return {"PASS_THROUGH"}

    def _restore_display(self, context):
        if self._display is not None:
            context.preferences.view.render_display_type = self._display
            self._display = None

    def _finish(self, context):
        self._restore_display(context)
        try:
            result = self._job.finish()
            _deliver(context, self._job.scene, result, self._out)
        except Exception as exc:  # noqa: BLE001 - see modal()
            msg = _error_text(exc)
            self.report({"ERROR"}, msg)
            return self._close(context, f"Failed: {msg}", cancelled=True)
        msg = _summary(result, self._out, time.perf_counter() - self._t0)
        self.report({"INFO"}, msg)
        return self._close(context, msg.replace("Custom Sampling: ", "Done: "), cancelled=False)

    def _close(self, context, message, cancelled):
        """Leave the engine's context (restores the scene) and remove timer, handlers, progress."""
        if self._closed:
            return {"CANCELLED"} if cancelled else {"FINISHED"}
        self._closed = True
        wm = context.window_manager
        self._restore_display(context)
        job = self._job
        try:
            if _render_job_running() or not _scene_writable(job.scene):
                # Only when the add-on is disabled mid-render (stop_active): see
                # _restore_after_render_job.
                _restore_after_render_job(job, lambda: job.__exit__(None, None, None))
            else:
                job.__exit__(None, None, None)
        except Exception as exc:  # noqa: BLE001 - the user must hear that the scene was not restored
            self.report({"ERROR"}, f"Custom Sampling could not restore the scene: {exc}")
        finally:
            wm.event_timer_remove(self._timer)
            _remove_render_handlers()
            wm.progress_end()
            if getattr(context, "workspace", None) is not None:
                context.workspace.status_text_set(None)
            properties.STATUS.reset(message)
            PROBE.invalidate()
            if CUSTOMSAMPLING_OT_render._active is self:
                CUSTOMSAMPLING_OT_render._active = None
            _redraw_properties(context)
        if cancelled:
            self.report({"WARNING"}, f"Custom Sampling: {message}")
            return {"CANCELLED"}
        return {"FINISHED"}

    @classmethod
    def stop_active(cls):
        """Called from unregister: end a running modal render now (the scene is restored)."""
        op = cls._active
        if op is not None:
            try:
                op._close(bpy.context, "Stopped because the add-on was disabled", cancelled=True)
            except (ReferenceError, AttributeError, RuntimeError):
                pass
        cls._active = None


class CUSTOMSAMPLING_OT_refilter(Operator):
    """Reconstruct again from the cached subpasses with the current filter, without rendering"""

    bl_idname = "custom_sampling.refilter"
    bl_label = "Re-filter"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if context.scene is None or properties.STATUS.running:
            return False
        ok, why = PROBE.status(context)
        if not ok:
            _poll_message(cls, why)
        return ok

    def execute(self, context):
        try:
            msg = refilter_now(context)
        except (ValueError, OSError, RuntimeError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, msg)
        return {"FINISHED"}


class CUSTOMSAMPLING_OT_preset(Operator):
    """Set the reconstruction filter to a named preset"""

    bl_idname = "custom_sampling.preset"
    bl_label = "Filter Preset"
    bl_options = {"REGISTER", "UNDO"}

    preset: EnumProperty(name="Preset", items=properties.PRESET_ITEMS,
                         description="Filter, radius or width and parameters to apply")

    @classmethod
    def description(cls, context, props):
        return properties.PRESETS[props.preset][1] if props.preset in properties.PRESETS else cls.__doc__

    def execute(self, context):
        try:
            properties.apply_preset(context.scene.custom_sampling, self.preset)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}


class CUSTOMSAMPLING_OT_cancel(Operator):
    """Stop the running Custom Sampling render after its current subpass (the scene is restored)"""

    bl_idname = "custom_sampling.cancel"
    bl_label = "Cancel Render"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if CUSTOMSAMPLING_OT_render._active is None:
            _poll_message(cls, "No Custom Sampling render is running")
            return False
        return True

    def execute(self, context):
        if not request_cancel():
            self.report({"WARNING"}, "No Custom Sampling render is running")
            return {"CANCELLED"}
        return {"FINISHED"}


class CUSTOMSAMPLING_OT_cancel_listener(Operator):
    """Cancels the running Custom Sampling render on Esc in this window"""

    bl_idname = "custom_sampling.cancel_listener"
    bl_label = "Custom Sampling Esc Listener"
    bl_options = {"INTERNAL"}

    def invoke(self, context, event):
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        op = CUSTOMSAMPLING_OT_render._active
        if op is None or op._closed:
            # The render is over: leave, and let this event through.
            return {"FINISHED", "PASS_THROUGH"}
        if event.type == "ESC" and event.value == "PRESS":
            request_cancel()
            return {"RUNNING_MODAL"}  # Esc is ours while a render runs (not the image editor's)
        return {"PASS_THROUGH"}


def draw_status_bar(self, context):
    """A Cancel button in the status bar while a modal render runs."""
    if CUSTOMSAMPLING_OT_render._active is not None:
        self.layout.operator(CUSTOMSAMPLING_OT_cancel.bl_idname, text="Cancel Custom Sampling", icon="CANCEL")


classes = (CUSTOMSAMPLING_OT_render, CUSTOMSAMPLING_OT_refilter, CUSTOMSAMPLING_OT_preset,
           CUSTOMSAMPLING_OT_cancel, CUSTOMSAMPLING_OT_cancel_listener)


def register_handlers():
    if _on_depsgraph_update not in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.append(_on_depsgraph_update)
    if hasattr(bpy.types, "STATUSBAR_HT_header"):
        bpy.types.STATUSBAR_HT_header.append(draw_status_bar)


def unregister_handlers():
    LIVE.cancel()
    CUSTOMSAMPLING_OT_render.stop_active()
    if hasattr(bpy.types, "STATUSBAR_HT_header"):
        bpy.types.STATUSBAR_HT_header.remove(draw_status_bar)
    _remove_render_handlers()
    while _on_depsgraph_update in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.remove(_on_depsgraph_update)
