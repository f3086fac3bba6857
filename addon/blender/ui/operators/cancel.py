"""Cancelling a running modal render: ``custom_sampling.cancel``, the Esc listener, the status bar.

The modal render's own handler only sees the events of the window it started in, and there
Blender's render operator puts a handler in front of it that swallows Esc while Cycles renders.
So the modal render starts ``custom_sampling.cancel_listener`` in every other window, and again in
its own window after each render starts; Esc there, the Cancel operator and the status bar's
button all end in ``modal_render.request_cancel``.
"""
import bpy
from bpy.types import Operator

from .. import modal_render
from .common import poll_message


class CUSTOMSAMPLING_OT_cancel(Operator):
    """Stop the running Custom Sampling render after its current subpass (the scene is restored)"""

    bl_idname = "custom_sampling.cancel"
    bl_label = "Cancel Render"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        if modal_render.active() is None:
            poll_message(cls, "No Custom Sampling render is running")
            return False
        return True

    def execute(self, context):
        if not modal_render.request_cancel():
            self.report({"WARNING"}, "No Custom Sampling render is running")
            return {"CANCELLED"}
        return {"FINISHED"}


_NEWEST = {}  # window pointer -> serial number of the newest listener started there


class CUSTOMSAMPLING_OT_cancel_listener(Operator):
    """Cancels the running Custom Sampling render on Esc in this window"""

    bl_idname = "custom_sampling.cancel_listener"
    bl_label = "Custom Sampling Esc Listener"
    bl_options = {"INTERNAL"}

    def invoke(self, context, event):
        # The newest listener of a window is in front of every other handler there; the older
        # ones leave at their next event, so one is started per subpass without piling up.
        self._window = context.window.as_pointer()
        self._serial = _NEWEST[self._window] = _NEWEST.get(self._window, 0) + 1
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        render = modal_render.active()
        if render is None or render.closed or _NEWEST.get(self._window) != self._serial:
            # The render is over, or a newer listener took over: leave, letting this event through.
            return {"FINISHED", "PASS_THROUGH"}
        if event.type == "ESC" and event.value == "PRESS":
            modal_render.request_cancel()
            return {"RUNNING_MODAL"}  # Esc is ours while a render runs (not the image editor's)
        return {"PASS_THROUGH"}


def draw_status_bar(self, context):
    """A Cancel button in the status bar while a modal render runs."""
    if modal_render.active() is not None:
        self.layout.operator(CUSTOMSAMPLING_OT_cancel.bl_idname, text="Cancel Custom Sampling", icon="CANCEL")


def register() -> None:
    if hasattr(bpy.types, "STATUSBAR_HT_header"):
        bpy.types.STATUSBAR_HT_header.append(draw_status_bar)


def unregister() -> None:
    if hasattr(bpy.types, "STATUSBAR_HT_header"):
        bpy.types.STATUSBAR_HT_header.remove(draw_status_bar)
