"""The operators behind the panel's buttons, one file each; ``classes`` in registration order.

Operators stay thin: they check, call what does the work (``request``, ``modal_render``,
``modal_animation``, ``live_refilter``, ``presets``) and report.
"""
from .cancel import CUSTOMSAMPLING_OT_cancel, CUSTOMSAMPLING_OT_cancel_listener
from .preset import CUSTOMSAMPLING_OT_preset
from .refilter import CUSTOMSAMPLING_OT_refilter
from .render import CUSTOMSAMPLING_OT_render
from .render_animation import CUSTOMSAMPLING_OT_render_animation

classes = (CUSTOMSAMPLING_OT_render, CUSTOMSAMPLING_OT_render_animation, CUSTOMSAMPLING_OT_refilter,
           CUSTOMSAMPLING_OT_preset, CUSTOMSAMPLING_OT_cancel, CUSTOMSAMPLING_OT_cancel_listener)
