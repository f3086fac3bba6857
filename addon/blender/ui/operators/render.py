"""``custom_sampling.render``: the Render button.

Two drivers over the same engine: ``execute`` renders with blocking renders (scripts, background
mode, tests) and ``invoke`` hands the request to the modal driver (``modal_render``), which
renders one task per step so the UI stays live and Esc can cancel.  When everything the current
settings need is cached (only the filter changed), ``invoke`` takes the blocking path as well:
it renders nothing, only loads the subpasses and re-filters, at once.

Background use: ``blender -b scene.blend --python-expr "import bpy; bpy.ops.custom_sampling.render()"``
calls ``execute`` (Python's operator calls are EXEC_DEFAULT; ``invoke`` also goes there when
``bpy.app.background``).  It renders with the panel settings saved in the scene, blocking
(``jobs.run_blocking``, where ``render_log`` keeps Blender's per-subpass lines out of the log), and
writes the EXR to the panel's Output path (``Scene.custom_sampling.output_path``; ``//`` is the
.blend's folder, a run of ``#`` the current frame).  It returns FINISHED, or CANCELLED with an
ERROR report, which bpy raises as RuntimeError naming the problem, so the script stops there.

No ``from __future__ import annotations``: Blender needs the operator properties evaluated.
"""
import time

import bpy
from bpy.types import Operator

from ...jobs import RenderCancelled
from .. import modal_render
from ..cache_probe import PROBE
from ..request import RenderRequest
from ..result_image import deliver, summary
from ..status import STATUS, progress_text
from .common import fail, poll_idle


class CUSTOMSAMPLING_OT_render(Operator):
    """Render one Cycles subpass per pattern offset, reconstruct with the chosen filter, save the EXR"""

    bl_idname = "custom_sampling.render"
    bl_label = "Render"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        return poll_idle(cls, context)

    def execute(self, context):
        t0 = time.perf_counter()
        wm = context.window_manager
        try:
            req = RenderRequest.from_scene(context.scene)
            STATUS.reset()
            if context.window is not None:
                wm.progress_begin(0, 1)

            def progress(p):
                STATUS.fraction = p.subpass / p.total
                STATUS.text = progress_text(p, req.mode)
                if context.window is not None:
                    wm.progress_update(p.subpass / p.total)

            try:
                result = req.render(progress=progress)
            finally:
                if context.window is not None:
                    wm.progress_end()
            deliver(context, result, req.out)
        except RenderCancelled as exc:
            STATUS.reset(f"Cancelled: {exc}")
            self.report({"WARNING"}, f"Custom Sampling {exc}; scene restored")
            return {"CANCELLED"}
        except (ValueError, OSError, RuntimeError) as exc:
            return fail(self, exc)
        finally:
            PROBE.invalidate()
        msg = summary(result, req.out, time.perf_counter() - t0)
        STATUS.reset(msg.replace("Custom Sampling: ", "Done: "))
        self.report({"INFO"}, msg)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        ok, _why = PROBE.status(context)
        if ok:
            # Everything is cached (only the filter changed): re-filter now, no render job.
            return self.execute(context)
        try:
            self._render = modal_render.ModalRender(self, context, RenderRequest.from_scene(context.scene))
        except (ValueError, OSError, RuntimeError) as exc:
            return fail(self, exc)
        return self._render.start(context)

    def modal(self, context, event):
        return self._render.modal(context, event)
