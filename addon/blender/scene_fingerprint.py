"""A hash of everything in a scene that changes rendered pixels, for the subpass cache key.

Hashing the .blend on disk is not enough: the panel renders unsaved edits and the CLI overrides
resolution and frame after loading.  So this walks the RNA of the data a render reads — render
and Cycles settings, the world, every renderable object with its data, modifiers and materials
(node trees included), node groups and images — and hashes mesh geometry in bulk with
``foreach_get``.  Settings the subpass renderer itself overrides (filter, samples, subset, output
format and path, border, camera shift) are left out: they are applied identically to every
subpass, and the render's own key fields (region, N, offsets) cover what varies.
"""
from __future__ import annotations

import hashlib
import os

import numpy as np

import bpy

# Overridden per subpass by the renderer, or display-only; hashing them would defeat the cache.
_SKIP_PROPS = {
    "rna_type", "filepath", "use_file_extension", "pixel_filter_type", "filter_width", "samples",
    "use_sample_subset", "sample_offset", "sample_subset_length", "use_border", "use_crop_to_border",
    "border_min_x", "border_max_x", "border_min_y", "border_max_y", "use_persistent_data",
    "use_compositing", "use_sequencer", "use_stamp", "preview_samples", "image_settings",
    "shift_x", "shift_y", "is_evaluated", "original", "users", "use_fake_user", "is_dirty",
    "session_uid", "tag", "is_runtime_data", "preview", "custom_sampling", "select",
    "is_editmode", "frame_current_final", "view_settings", "display_settings",
    "use_nodes",  # deprecated in 5.0 (always on); reading it warns
    # Blender 5.2: how an attribute is stored, not what it holds; a render expands a
    # single-value attribute ("sharp_face") to an array, which would change the hash.
    "storage_type",
    # Derived from location/rotation/scale/parent, and stale until the depsgraph evaluates;
    # the evaluated matrix_world is hashed explicitly instead.
    "matrix_world", "matrix_local", "matrix_basis", "matrix_parent_inverse", "bound_box",
}
_MAX_DEPTH = 3  # ID -> collection item -> nested struct: reaches node socket default values
_MAX_ITEMS = 512  # big collections (mesh elements) are hashed in bulk, not through RNA


def _hash_struct(h, struct, depth: int, ids: list) -> None:
    try:
        props = struct.bl_rna.properties
    except AttributeError:
        return
    for prop in props:
        ident = prop.identifier
        if ident in _SKIP_PROPS:
            continue
        try:
            value = getattr(struct, ident)
        except Exception:
            continue
        h.update(ident.encode())
        if prop.type == "POINTER":
            if value is None:
                h.update(b"None")
            elif isinstance(value, bpy.types.ID):
                h.update(repr((type(value).__name__, value.name_full)).encode())
                ids.append(value)
            elif depth > 0:
                _hash_struct(h, value, depth - 1, ids)
        elif prop.type == "COLLECTION":
            if depth <= 0 or len(value) > _MAX_ITEMS:
                h.update(str(len(value)).encode())
                continue
            for item in value:
                # Internal attributes (".select_vert", ...) can hold uninitialised memory.
                if str(getattr(item, "name", "")).startswith("."):
                    continue
                if isinstance(item, bpy.types.ID):
                    h.update(item.name_full.encode())
                    ids.append(item)
                else:
                    _hash_struct(h, item, depth - 1, ids)
        else:
            if prop.type == "ENUM" and prop.is_enum_flag:
                value = tuple(sorted(value))  # a set: its order follows the per-process hash seed
            elif getattr(prop, "is_array", False):
                try:
                    value = tuple(value)
                except TypeError:
                    pass
            h.update(repr(value).encode())


def _hash_mesh(h, mesh) -> None:
    for coll, attr, width, dtype in (
        (mesh.vertices, "co", 3, np.float32),
        (mesh.loops, "vertex_index", 1, np.int32),
        (mesh.polygons, "loop_start", 1, np.int32),
        (mesh.polygons, "material_index", 1, np.int32),
    ):
        buf = np.empty(len(coll) * width, dtype)
        coll.foreach_get(attr, buf)
        h.update(buf.tobytes())
    for layer in mesh.uv_layers:
        buf = np.empty(len(mesh.loops) * 2, np.float32)
        layer.data.foreach_get("uv", buf)
        h.update(buf.tobytes())


def _hash_image(h, image) -> None:
    if image.packed_file is not None:
        h.update(hashlib.sha256(image.packed_file.data).digest())
    elif image.filepath:
        path = bpy.path.abspath(image.filepath)
        h.update(path.encode())
        if os.path.isfile(path):
            st = os.stat(path)
            h.update(repr((st.st_size, st.st_mtime_ns)).encode())


def scene_fingerprint(scene, view_layer=None) -> str:
    """Hex digest of the scene data that affects a Cycles render of the current frame."""
    layer = view_layer or bpy.context.view_layer
    layer.update()  # evaluate the depsgraph so matrix_world is current, not stale
    h = hashlib.sha256()
    h.update(repr((bpy.app.version, scene.frame_current)).encode())
    h.update(layer.name.encode())
    pending = [scene]
    pending += [o for o in scene.objects if not o.hide_render]
    seen = set()
    while pending:
        block = pending.pop()
        key = (type(block).__name__, block.name_full)
        if key in seen:
            continue
        seen.add(key)
        h.update(repr(key).encode())
        found = []
        # A scene references every object and data-block; objects come in via the render list
        # above, so the scene's own struct is walked shallowly to keep the hash to what renders.
        _hash_struct(h, block, 1 if isinstance(block, bpy.types.Scene) else _MAX_DEPTH, found)
        if isinstance(block, bpy.types.Object):
            h.update(np.array(block.matrix_world, np.float64).tobytes())
        if isinstance(block, bpy.types.Mesh):
            _hash_mesh(h, block)
        if isinstance(block, bpy.types.Image):
            _hash_image(h, block)
        if isinstance(block, (bpy.types.Scene, bpy.types.Collection)):
            continue  # their object lists are already covered
        pending += [b for b in found if not isinstance(b, (bpy.types.Scene, bpy.types.Collection,
                                                           bpy.types.Screen, bpy.types.WindowManager))]
    return h.hexdigest()
