"""``custom_sampling.refilter``: reconstruct from the cached subpasses with the current filter."""
from bpy.types import Operator

from ..cache_probe import PROBE
from ..live_refilter import refilter_now
from ..status import STATUS
from .common import poll_message


class CUSTOMSAMPLING_OT_refilter(Operator):
    """Reconstruct again from the cached subpasses with the current filter, without rendering"""

    bl_idname = "custom_sampling.refilter"
    bl_label = "Re-filter"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if context.scene is None or STATUS.running:
            return False
        ok, why = PROBE.status(context)
        if not ok:
            poll_message(cls, why)
        return ok

    def execute(self, context):
        try:
            msg = refilter_now(context)
        except (ValueError, OSError, RuntimeError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, msg)
        return {"FINISHED"}
