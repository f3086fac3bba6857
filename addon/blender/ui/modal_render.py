"""The modal render: steps a render job's tasks one Cycles render at a time, the UI staying live.

The Render button's operator (``operators/render.py``) hands its request to ``ModalRender``,
which enters the job of the chosen mode (``jobs.make_job``: ``SubpassRender``
with its planner, or ``PerPixelRender``, both with the same task interface) and, on a timer,
renders one task (a subpass, a partial subpass, a noise-probe render or a per-pixel slot render)
per step with ``render.render('INVOKE_DEFAULT')``; cached tasks are loaded in between.  Esc in any
window, ``custom_sampling.cancel`` and disabling the add-on stop it after the current Cycles
render (``request_cancel``, ``stop_active``).  Either way the scene is restored by leaving the
job's context, on success, error and cancel alike.
"""
import time

import bpy

from .. import jobs, writes
from ..jobs import RenderCancelled, RenderError
from .cache_probe import PROBE
from .result_image import deliver, summary
from .status import STATUS, error_text, progress_text, redraw, task_text

TIMER_STEP = 0.1  # seconds between modal steps; a subpass render is rarely shorter
# A render job that stops without a complete/cancel handler (should not happen) is given this
# long for the handler to arrive before its output is checked anyway.
HANDLER_GRACE = 2.0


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


def _restore_after_render_job(job, restore) -> None:
    """Call ``restore()`` (which leaves ``job``'s context and so restores the scene) once Blender's
    render job has really ended.  Restoring while Cycles still renders changes view-layer passes
    under the running engine: Blender then calls Cycles' ``update_render_passes`` from the main
    thread beside the render thread, and crashed in ``register_passes`` when the add-on was
    disabled mid-render.  The timer is persistent so that loading a file cannot drop the restore,
    and it keeps no reference to the operator, which may already be freed."""
    def tick():
        if _render_job_running():
            return 0.1
        try:
            job.scene.name
            writes.call(restore)
        except ReferenceError:  # the scene is gone (file loaded): nothing to restore
            pass
        except Exception as exc:  # noqa: BLE001 - a timer must not raise into Blender
            print(f"Custom Sampling could not restore the scene: {exc}")
        finally:
            writes.release()
        redraw(None)
        return None

    writes.hold()  # the add-on may be unregistered by the time this runs; the gate must stay
    bpy.app.timers.register(tick, first_interval=0.0, persistent=True)


def _listen(context, win) -> None:
    """Start ``custom_sampling.cancel_listener`` in ``win``, in front of its other handlers."""
    with context.temp_override(window=win, screen=win.screen):
        writes.call(bpy.ops.custom_sampling.cancel_listener, "INVOKE_DEFAULT")


def active():
    """The running modal render (a ``ModalRender``), or None."""
    return ModalRender._active


def request_cancel(reason: str = "Cancelling after the current subpass...") -> bool:
    """Ask the running modal render to stop after its current Cycles render (the scene is then
    restored).  Esc in any Blender window, ``custom_sampling.cancel`` and scripts all end here.
    Returns False when no render is running."""
    render = ModalRender._active
    if render is None or render.closed:
        return False
    render.cancel_requested = True
    STATUS.text = reason
    redraw(None)
    return True


def stop_active() -> None:
    """Called from unregister: end a running modal render now (the scene is restored) and drop
    the render handlers in any case."""
    render = ModalRender._active
    if render is not None:
        try:
            render.close(bpy.context, "Stopped because the add-on was disabled", cancelled=True)
        except (ReferenceError, AttributeError, RuntimeError):
            pass
    ModalRender._active = None
    _remove_render_handlers()


class ModalRender:
    """One modal render, driven by the modal operator ``op`` that started it: ``start`` once, then
    ``modal`` for each of the operator's events.  The report goes through ``op.report``."""

    _active = None  # the running instance, so that Esc, Cancel and unregister can stop it

    def __init__(self, op, context, req, frame=None):
        """Enter ``req``'s job for ``frame`` (default: the current frame; the scene is now set up
        for it); raises ValueError, OSError or RuntimeError when it cannot start, before anything
        else is set up."""
        self._op = op
        self._wm = context.window_manager
        self._mode = req.mode
        self.job = self._enter_job(req, frame)
        self._out, self._t0 = req.out, time.perf_counter()
        self._task = None  # the task whose render job is running
        self._stopped_at = None  # when the render job was first seen stopped without a handler
        self._display = None
        self._timer = None
        self.cancel_requested = False
        self.closed = False

    def _enter_job(self, req, frame=None):
        """The entered job that renders ``req`` at ``frame`` (Render Animation enters one per frame)."""
        kw = req.kwargs()
        if frame is not None:
            kw["frame"] = frame
        job = jobs.make_job(req.mode, req.scene, req.settings, progress=self._on_progress, **kw)
        writes.call(job.__enter__)
        return job

    def _prefix(self) -> str:
        """Put before every status text (Render Animation names the frame there)."""
        return ""

    def _cancelled_text(self) -> str:
        job = self.job
        return f"Cancelled after {len(job.done)} of {job.settings.subpasses} subpasses; scene restored"

    def start(self, context):
        """Set up timer, handlers and progress, and become the running render: RUNNING_MODAL."""
        # Without a render window per subpass, focus stays on this window, so Esc reaches Blender's
        # render job and this operator (a render window that takes the focus swallows it), and
        # hundreds of tiny renders do not flash a window.  Restored before the result is shown.
        view = context.preferences.view
        self._display = view.render_display_type
        view.render_display_type = "NONE"
        self._listening = {context.window.as_pointer()}  # this window's Esc reaches modal()
        wm = context.window_manager
        _add_render_handlers()
        self._timer = wm.event_timer_add(TIMER_STEP, window=context.window)
        wm.modal_handler_add(self._op)
        wm.progress_begin(0, 1)
        STATUS.reset()
        STATUS.running = True
        self._set_status(context, f"{self._prefix()}Subpass 0 of {self.job.settings.subpasses}, "
                                  "starting (Esc to cancel)")
        ModalRender._active = self
        return {"RUNNING_MODAL"}

    def _on_progress(self, p):
        STATUS.fraction = p.subpass / p.total
        STATUS.text = progress_text(p, self._mode)
        try:
            self._wm.progress_update(p.subpass / p.total)
        except (AttributeError, ReferenceError):
            pass

    def _set_status(self, context, text):
        STATUS.text = text
        ws = getattr(context, "workspace", None)
        if ws is not None:
            ws.status_text_set(f"Custom Sampling: {text}" if text else None)
        redraw(context)

    def modal(self, context, event):
        if self.closed:
            # Opening the render view from inside modal() can get this handler called once more
            # after it returned FINISHED (seen in Blender 3.4); the work is done, just leave.
            return {"FINISHED"}
        if event.type == "ESC" and event.value == "PRESS":
            request_cancel()
            self._set_status(context, STATUS.text)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            self._listen_in_every_window(context)
            return self._step(context)
        except RenderCancelled as exc:
            return self.close(context, f"{exc}; scene restored", cancelled=True)
        except Exception as exc:  # noqa: BLE001 - an escaping error would leak the timer and job
            msg = error_text(exc)
            self._op.report({"ERROR"}, msg)
            return self.close(context, f"Failed: {msg}", cancelled=True)

    def _listen_in_every_window(self, context) -> None:
        """Esc must cancel from any window (the render window, a second main window), but this
        modal handler only sees the events of the window it was started in: every other window,
        including ones opened later, gets a small listener of its own."""
        for win in context.window_manager.windows:
            key = win.as_pointer()
            if key in self._listening:
                continue
            self._listening.add(key)
            _listen(context, win)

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
        job = self.job
        if self._task is not None:
            if not self._render_finished():
                self._set_status(context, STATUS.text)  # keeps the status bar up
                return {"PASS_THROUGH"}
            task, self._task = self._task, None
            if FLAGS.cancelled:
                # Esc in Blender's own render job cancels it; treat that as cancelling ours too.
                self.cancel_requested = True
            else:
                writes.call(job.collect_task, task)
                self._set_status(context, STATUS.text)
        if self.cancel_requested:
            return self.close(context, self._cancelled_text(), cancelled=True)
        task = jobs.next_render(job, deadline=time.perf_counter() + TIMER_STEP, call=writes.call)
        if task is None:
            return self._finish(context)
        if task is jobs.PAUSE:  # stay responsive while a big cache loads
            self._set_status(context, STATUS.text)
            return {"PASS_THROUGH"}
        FLAGS.reset()
        self._stopped_at = None
        started = writes.call(bpy.ops.render.render, "INVOKE_DEFAULT", write_still=True, scene=job.scene.name)
        if "RUNNING_MODAL" not in started:
            raise RenderError(f"Blender did not start the render of {task} ({sorted(started)}); "
                              "is another render running?")
        # Blender's render operator put its own modal handler in front of ours, and it swallows
        # Esc while its job runs; a fresh listener in front of that one sees Esc first.  (A real
        # key press may also stop Blender's job, which render_cancel reports; a simulated one
        # does not, and under load most Esc presses land inside a render.)
        _listen(context, context.window)
        self._task = task
        prefix = self._prefix()
        if task.probe >= 0 or not STATUS.text.startswith((prefix + "Subpass", prefix + "Render")):
            self._set_status(context, prefix + task_text(job, task))
        return {"PASS_THROUGH"}

    def _restore_display(self, context):
        if self._display is not None:
            context.preferences.view.render_display_type = self._display
            self._display = None

    def _finish(self, context):
        self._restore_display(context)
        try:
            result = self.job.finish()
            writes.call(deliver, context, result, self._out)
        except Exception as exc:  # noqa: BLE001 - see modal()
            msg = error_text(exc)
            self._op.report({"ERROR"}, msg)
            return self.close(context, f"Failed: {msg}", cancelled=True)
        msg = summary(result, self._out, time.perf_counter() - self._t0)
        self._op.report({"INFO"}, msg)
        return self.close(context, msg.replace("Custom Sampling: ", "Done: "), cancelled=False)

    def close(self, context, message, cancelled):
        """Leave the engine's context (restores the scene) and remove timer, handlers, progress."""
        if self.closed:
            return {"CANCELLED"} if cancelled else {"FINISHED"}
        self.closed = True
        wm = context.window_manager
        self._restore_display(context)
        job = self.job
        try:
            if job is None:  # Render Animation between frames, the next one failed to start
                pass
            elif _render_job_running():
                # Only when the add-on is disabled mid-render (stop_active): see
                # _restore_after_render_job.
                _restore_after_render_job(job, lambda: job.__exit__(None, None, None))
            else:
                writes.call(job.__exit__, None, None, None)
        except Exception as exc:  # noqa: BLE001 - the user must hear that the scene was not restored
            self._op.report({"ERROR"}, f"Custom Sampling could not restore the scene: {exc}")
        finally:
            wm.event_timer_remove(self._timer)
            _remove_render_handlers()
            wm.progress_end()
            if getattr(context, "workspace", None) is not None:
                context.workspace.status_text_set(None)
            STATUS.reset(message)
            PROBE.invalidate()
            if ModalRender._active is self:
                ModalRender._active = None
            redraw(context)
        if cancelled:
            self._op.report({"WARNING"}, f"Custom Sampling: {message}")
            return {"CANCELLED"}
        return {"FINISHED"}
