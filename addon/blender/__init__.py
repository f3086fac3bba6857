"""The Blender layer: properties on ``Scene.custom_sampling``, operators, panels and previews.

``register``/``unregister`` are symmetric and repeatable: everything added here (classes, the
Scene property, preview images, app handlers, a running modal render and its timer) is removed
again, so disabling and re-enabling the add-on leaves nothing behind.
"""
import bpy

from . import operators, panels, previews, properties

classes = (properties.CustomSamplingSettings, *operators.classes, *panels.classes)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.custom_sampling = bpy.props.PointerProperty(
        type=properties.CustomSamplingSettings, name="Custom Sampling",
        description="Subpixel pattern, reconstruction filter and output of Custom Sampling renders",
    )
    previews.register()
    operators.register_handlers()


def unregister():
    operators.unregister_handlers()  # stops a running render first, which restores the scene
    previews.unregister()
    if hasattr(bpy.types.Scene, "custom_sampling"):
        del bpy.types.Scene.custom_sampling
    for cls in reversed(classes):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
    properties.STATUS.reset()
