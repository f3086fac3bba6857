"""``custom_sampling.preset``: Reconstruction > Presets (the table is ``presets.PRESETS``).

No ``from __future__ import annotations``: Blender needs the operator properties evaluated.
"""
from bpy.props import EnumProperty
from bpy.types import Operator

from ..presets import PRESET_ITEMS, PRESETS, apply_preset


class CUSTOMSAMPLING_OT_preset(Operator):
    """Set the reconstruction filter to a named preset"""

    bl_idname = "custom_sampling.preset"
    bl_label = "Filter Preset"
    bl_options = {"REGISTER", "UNDO"}

    preset: EnumProperty(name="Preset", items=PRESET_ITEMS,
                         description="Filter, radius or width and parameters to apply")

    @classmethod
    def description(cls, context, props):
        return PRESETS[props.preset][1] if props.preset in PRESETS else cls.__doc__

    def execute(self, context):
        try:
            apply_preset(context.scene.custom_sampling, self.preset)
        except ValueError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return {"FINISHED"}
