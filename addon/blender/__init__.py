"""The Blender layer: the user interface (``ui``: properties on ``Scene.custom_sampling``,
operators, panels and previews) over the render jobs (``jobs``: one per way of rendering a frame,
picked by ``jobs.make_job``).

``register``/``unregister`` are symmetric and repeatable: everything added here (classes, the
Scene property, preview images, app handlers, the live re-filter hook, the status bar button, a
running modal render and its timer) is removed again, so disabling and re-enabling the add-on
leaves nothing behind.
"""
import bpy

from .ui import cache_probe, live_refilter, modal_render, operators, panels, previews, properties, status
from .ui.operators import cancel
from . import command_line, writes

classes = (properties.CustomSamplingSettings, *operators.classes, *panels.classes)


def register():
    writes.register()
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.custom_sampling = bpy.props.PointerProperty(
        type=properties.CustomSamplingSettings, name="Custom Sampling",
        description="Subpixel pattern, reconstruction filter and output of Custom Sampling renders",
    )
    previews.register()
    cache_probe.register()
    cancel.register()
    live_refilter.register()
    command_line.register()  # blender -c custom_sampling (Blender 4.2+), removed by unregister


def unregister():
    # Through the write gate: Blender can be stuck refusing Python writes after a render (see
    # writes.py), and then unregister stopped half-way at deleting the Scene property.
    writes.call(_unregister)
    writes.unregister()


def _unregister():
    command_line.unregister()
    live_refilter.unregister()
    modal_render.stop_active()  # stops a running render first, which restores the scene
    cancel.unregister()
    cache_probe.unregister()
    previews.unregister()
    if hasattr(bpy.types.Scene, "custom_sampling"):
        del bpy.types.Scene.custom_sampling
    for cls in reversed(classes):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
    status.STATUS.reset()
