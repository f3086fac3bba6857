"""``custom_sampling.render_animation``: the Render Animation button.

Renders frame_start..frame_end by frame_step, one EXR per frame at the panel's Output path with
the frame number for ``#`` (``animation``), following Blender's Output options Overwrite and
Placeholders.  Like ``custom_sampling.render`` it has two drivers over the same frames: ``invoke``
in a window hands them to the modal driver (``modal_animation``: the UI stays live, Esc cancels
after the current subpass); ``execute`` (scripts, ``blender -b`` with
``bpy.ops.custom_sampling.render_animation()``, no window) renders them with blocking renders,
with the scene's saved panel settings, and reports an error as an operator error.

No ``from __future__ import annotations``: Blender needs the operator properties evaluated.
"""
import signal
import threading
import time

import bpy
from bpy.types import Operator

from ...animation import FramePlan
from ...jobs import RenderCancelled
from ..cache_probe import PROBE
from ..modal_animation import ModalAnimation, NothingToRender, animation_eta
from ..request import RenderRequest, resolve_output_template
from ..result_image import deliver
from ..status import STATUS, frame_prefix, progress_text
from .common import fail, poll_idle


class _CtrlC:
    """In background mode (``blender -b``, the bpy module) the first Ctrl+C stops the animation
    after the current subpass, as Esc does in a window: the finished frames stay, the unfinished
    frame's placeholder goes.  A KeyboardInterrupt cannot do it: Blender prints and swallows one
    raised in a Python callback it calls (an app handler, Cycles' render), and the render goes on.
    So the handler only sets a flag, which the job checks before each subpass.  A second Ctrl+C
    raises KeyboardInterrupt as usual.  The previous handler is put back after."""

    def __init__(self):
        self.pressed = False
        self._previous = None

    def __enter__(self):
        if bpy.app.background and threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, _signum, _frame):
        if self.pressed:
            raise KeyboardInterrupt
        self.pressed = True
        print("Custom Sampling: Ctrl+C, stopping after the current subpass (again to stop at once)",
              flush=True)

    def __exit__(self, *_exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        return False


def _plan(scene):
    """The request and the frames; ValueError (naming the value) when it cannot render."""
    req = RenderRequest.from_scene(scene)
    return req, FramePlan(scene, resolve_output_template(scene))


class CUSTOMSAMPLING_OT_render_animation(Operator):
    """Render the scene's frame range with Custom Sampling: one EXR per frame at the Output path ('#' is the frame number), skipping existing files when Overwrite is off"""

    bl_idname = "custom_sampling.render_animation"
    bl_label = "Render Animation"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        return poll_idle(cls, context)

    def execute(self, context):
        t0 = time.perf_counter()
        wm = context.window_manager
        window = context.window is not None
        try:
            req, plan = _plan(context.scene)
        except (ValueError, OSError, RuntimeError) as exc:
            return fail(self, exc)
        STATUS.reset()
        if window:
            wm.progress_begin(0, 1)
        try:
            with _CtrlC() as ctrl_c:
                self._render_frames(context, req, plan, ctrl_c)
            last = plan.path(plan.finished[-1]) if plan.finished else None
        except RenderCancelled as exc:
            STATUS.reset(f"Cancelled: {exc}; {plan.outcome()}")
            self.report({"WARNING"}, f"Custom Sampling {exc}; {plan.outcome()}; scene restored")
            return {"CANCELLED"}
        except (ValueError, OSError, RuntimeError) as exc:
            return fail(self, exc, f" ({plan.outcome()})")
        finally:
            if window:
                wm.progress_end()
            PROBE.invalidate()
        text = f"{plan.outcome()} in {time.perf_counter() - t0:.1f} s"
        STATUS.reset(f"Done: {text}")
        self.report({"INFO"}, f"Custom Sampling: {text}" + (f"; last saved {last}" if last else ""))
        return {"FINISHED"}

    def _render_frames(self, context, req, plan, ctrl_c):
        """Every frame of ``plan`` with blocking renders; an exception leaves no placeholder."""
        wm = context.window_manager
        window = context.window is not None
        frame_seconds = []  # of the frames rendered, for the ETA
        while not ctrl_c.pressed and (frame := plan.claim()) is not None:
            t_frame = time.perf_counter()
            prefix = frame_prefix(frame, plan.position(frame), len(plan.frames))

            def progress(p, prefix=prefix, position=plan.position(frame)):
                STATUS.fraction = (position - 1 + p.subpass / p.total) / len(plan.frames)
                eta = animation_eta(p, frame_seconds, plan.left_after_current())
                STATUS.text = prefix + progress_text(p, req.mode, eta=eta)
                if window:
                    wm.progress_update(STATUS.fraction)

            try:
                result = req.render(progress=progress, frame=frame, cancel=lambda: ctrl_c.pressed)
                deliver(context, result, str(plan.path(frame)))
            except RenderCancelled as exc:
                plan.release()
                raise RenderCancelled(f"{exc} of frame {frame}") from exc
            except BaseException:
                plan.release()  # the unfinished frame's placeholder goes, whatever stopped it
                raise
            plan.finish(frame)
            frame_seconds.append(time.perf_counter() - t_frame)
            self.report({"INFO"}, f"Custom Sampling: frame {frame} saved {plan.path(frame)}")
        if ctrl_c.pressed and plan.left_after_current():
            raise RenderCancelled("cancelled by Ctrl+C between frames")

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            req, plan = _plan(context.scene)
            self._render = ModalAnimation(self, context, req, plan)
        except NothingToRender as exc:
            STATUS.reset(f"Done: {exc}")
            self.report({"INFO"}, f"Custom Sampling: {exc}")
            return {"FINISHED"}
        except (ValueError, OSError, RuntimeError) as exc:
            return fail(self, exc)
        return self._render.start(context)

    def modal(self, context, event):
        return self._render.modal(context, event)
