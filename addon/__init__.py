"""Custom Sampling for Cycles.

Renders one Cycles subpass per subpixel offset of a chosen pattern and reconstructs the image with a
chosen filter.  This file stays importable without ``bpy`` so the pure-NumPy core (``.core``) is
testable in plain Python; the Blender layer is imported inside ``register()``.
"""

bl_info = {
    "name": "Custom Sampling",
    "author": "Custom Sampling developers",
    "version": (0, 2, 0),
    "blender": (3, 4, 0),
    "location": "Properties > Render > Custom Sampling",
    "description": "Best-candidate and Poisson-disk subpixel patterns with custom reconstruction filters",
    "category": "Render",
}

__version__ = ".".join(str(v) for v in bl_info["version"])


def register():
    from . import blender

    blender.register()


def unregister():
    from . import blender

    blender.unregister()
