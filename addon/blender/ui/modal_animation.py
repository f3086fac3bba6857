"""The modal Render Animation: ``ModalRender``'s task loop, one frame's job after another.

Each frame is claimed from a ``FramePlan`` (skipped when Overwrite is off and its file exists, its
placeholder created when Placeholders is on), rendered by its own job exactly as the Render
button renders the current frame, delivered (its EXR written atomically over the placeholder, the
result image updated to it), and left (the scene restored) before the next frame's job is
entered.  Esc, ``custom_sampling.cancel`` and disabling the add-on stop it after the current
Cycles render like the single-frame render: the finished frames stay as they are, the unfinished
frame's placeholder is removed, and no half-written file is left (EXR writes are atomic).

Progress runs over the whole range (a skipped frame counts as done); the ETA is the current
frame's plus, for every later frame that would render, the mean time of the frames rendered so
far (the current frame's own estimate before the first one finishes).
"""
import time

from .. import writes
from .modal_render import ModalRender
from .result_image import deliver
from .status import STATUS, error_text, frame_prefix, progress_text


def animation_eta(p, frame_seconds, frames_left: int) -> float:
    """Seconds left in the animation: the current frame's ``p.eta`` plus ``frames_left`` frames at
    the mean of ``frame_seconds`` (the frames rendered so far), or at the current frame's own
    estimate (elapsed + ETA) before the first one has finished."""
    mean = sum(frame_seconds) / len(frame_seconds) if frame_seconds else p.elapsed + p.eta
    return p.eta + mean * frames_left


class NothingToRender(Exception):
    """Every frame of the range was skipped (Overwrite off, their files exist)."""


class ModalAnimation(ModalRender):
    """Render Animation's modal driver: ``start`` once, then ``modal`` per event, as ModalRender."""

    def __init__(self, op, context, req, plan):
        self.plan = plan
        self._req = req
        self._frame_t0 = time.perf_counter()
        self._frame_seconds = []  # wall time of each frame rendered, for the ETA
        frame = plan.claim()
        if frame is None:
            raise NothingToRender(plan.outcome())
        try:
            super().__init__(op, context, req, frame=frame)
        except BaseException:
            plan.release()
            raise
        self._out = str(plan.path(frame))

    def _prefix(self) -> str:
        frame = self.plan.current
        if frame is None:
            return ""
        return frame_prefix(frame, self.plan.position(frame), len(self.plan.frames))

    def _eta(self, p) -> float:
        return animation_eta(p, self._frame_seconds, self.plan.left_after_current())

    def _on_progress(self, p):
        plan = self.plan
        if plan.current is None:
            return
        done = plan.position(plan.current) - 1 + p.subpass / p.total
        STATUS.fraction = done / len(plan.frames)
        STATUS.text = self._prefix() + progress_text(p, self._mode, eta=self._eta(p))
        try:
            self._wm.progress_update(STATUS.fraction)
        except (AttributeError, ReferenceError):
            pass

    def _cancelled_text(self) -> str:
        job, frame = self.job, self.plan.current
        during = (f" during frame {frame}, after {len(job.done)} of {job.settings.subpasses} subpasses"
                  if frame is not None and job is not None else "")
        return f"Cancelled{during}; {self.plan.outcome()}; scene restored"

    def _finish(self, context):
        """The current frame's job has every task: deliver the frame, then enter the next one."""
        plan, frame = self.plan, self.plan.current
        self._restore_display(context)
        try:
            result = self.job.finish()
            writes.call(deliver, context, result, str(plan.path(frame)))
        except Exception as exc:  # noqa: BLE001 - see ModalRender.modal
            msg = error_text(exc)
            self._op.report({"ERROR"}, f"frame {frame}: {msg}")
            return self.close(context, f"Failed on frame {frame}: {msg}", cancelled=True)
        plan.finish(frame)
        now = time.perf_counter()
        self._frame_seconds.append(now - self._frame_t0)
        self._frame_t0 = now
        self._op.report({"INFO"}, f"Custom Sampling: frame {frame} saved {plan.path(frame)}")
        try:
            nxt = plan.claim()
        except Exception as exc:  # noqa: BLE001 - the placeholder could not be created
            return self._failed(context, exc)
        if nxt is None:
            text = f"{plan.outcome()} in {now - self._t0:.1f} s"
            self._op.report({"INFO"}, f"Custom Sampling: {text}; last saved {plan.path(frame)}")
            return self.close(context, f"Done: {text}", cancelled=False)
        old, self.job = self.job, None
        try:
            writes.call(old.__exit__, None, None, None)  # restores the scene before the next frame
            self.job = self._enter_job(self._req, nxt)
        except Exception as exc:  # noqa: BLE001
            return self._failed(context, exc)
        self._out = str(plan.path(nxt))
        # Hidden again (deliver showed the result the user's way): see ModalRender.start.
        view = context.preferences.view
        self._display = view.render_display_type
        view.render_display_type = "NONE"
        return {"PASS_THROUGH"}  # the next step names the new frame's first task in the status

    def _failed(self, context, exc):
        msg = error_text(exc)
        frame = self.plan.current
        self._op.report({"ERROR"}, msg)
        return self.close(context, f"Failed{f' on frame {frame}' if frame is not None else ''}: {msg}",
                          cancelled=True)

    def close(self, context, message, cancelled):
        """ModalRender.close, and the unfinished frame's placeholder removed."""
        try:
            self.plan.release()
        except OSError as exc:
            self._op.report({"WARNING"}, f"Custom Sampling could not remove a placeholder: {exc}")
        return super().close(context, message, cancelled)
