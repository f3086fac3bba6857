"""An OSL custom camera (Blender 4.5+) that places each pixel's ray at its own subpixel offset.

The shader floors Cycles' raster position to the pixel, reads that pixel's offset from a float
EXR (R = x right, G = y down, in [0, 1)) and rebuilds the ray of the user's camera through the
offset position: perspective (focal length, sensor size and fit, shift, clip start) or
orthographic, with depth of field from the shader's lens random numbers.  Every camera number is
computed here in Python and passed as a shader parameter, so that the shader does not depend on
which ``cam:*`` attributes a Cycles version provides.

Atlas: with ``frame_width`` W smaller than the render width, render column c is slot c // W,
frame column c % W: one render holds G slots side by side, each a full frame at its own offsets.

Mapped: one W-wide render whose samples take their slot from Cycles' lens random number
(``SLOT_FROM_SAMPLE``), optionally moved through a filter's inverse CDF (``tiled_shader_source``'s
``warp``): the film's average is then the filtered image, with no slots to reconstruct.

Checked on Blender 5.0.1, CPU: the custom camera works with SVM shading (no OSL shading system
needed), but the Python-side compile in Cycles' add-on imports ``oslquery`` from Blender's own
bundled site-packages, which the ``bpy`` module does not put on ``sys.path``: ``_ensure_oslquery``
adds it.
"""
from __future__ import annotations

import os
import sys
from typing import Optional

import numpy as np

from ..core.camera_shift import effective_resolution, fit_size

SHADER_NAME = "CustomSampling.OffsetCamera.osl"
TILED_OFFSETS = True  # the EXR's layout (OIIO tiles), not the tiled-offset shader below

SHADER_TEMPLATE = r"""
// Custom Sampling: Blender's camera, one ray per pixel at a per-pixel offset from an EXR.
shader offset_camera(
    string offsets = "",
    int frame_width = 1,
    int height = 1,
    int atlas_width = 1,
    int ortho = 0,
    float scale_x = 1.0,     // camera-plane units per aspect-scaled pixel (z = 1 for persp)
    float scale_y = 1.0,
    float shift_x = 0.0,     // user's shift, in camera-plane units
    float shift_y = 0.0,
    float clip_start = 0.1,
    int use_dof = 0,
    float aperture = 0.0,    // lens radius (scene units)
    float aperture_ratio = 1.0,
    float focus_distance = 10.0,
    output point position = 0.0,
    output vector direction = 0.0,
    output color throughput = 1.0)
{
    point r = camera_shader_raster_position();
    float cx = floor(r[0] * atlas_width);
    float cy_up = floor(r[1] * height);
    cx = clamp(cx, 0.0, atlas_width - 1.0);
    cy_up = clamp(cy_up, 0.0, height - 1.0);
    float row = height - 1.0 - cy_up;
    // OFFSET_LOOKUP: sets color o = (x right, y down, 0) of render pixel (cx, row)
    float px = mod(cx, frame_width);
    // Sample position in raster pixels, y up, from the frame's centre.
    float sx = px + o[0] - 0.5 * frame_width;
    float sy = cy_up + 1.0 - o[1] - 0.5 * height;
    float X = sx * scale_x + shift_x;
    float Y = sy * scale_y + shift_y;
    if (ortho) {
        position = point(X, Y, clip_start);
        direction = vector(0, 0, 1);
        if (use_dof) {
            point focus = point(X, Y, focus_distance);
            vector u = camera_shader_random_sample();
            float a = 2.0 * M_PI * u[0];
            float rad = aperture * sqrt(u[1]);
            position = point(X + rad * cos(a) / aperture_ratio, Y + rad * sin(a), 0.0);
            direction = normalize(focus - position);
            position += direction * (clip_start / direction[2]);
        }
    } else {
        vector d = normalize(vector(X, Y, 1.0));
        if (use_dof) {
            point focus = point(d * (focus_distance / d[2]));
            vector u = camera_shader_random_sample();
            float a = 2.0 * M_PI * u[0];
            float rad = aperture * sqrt(u[1]);
            point lens = point(rad * cos(a) / aperture_ratio, rad * sin(a), 0.0);
            d = normalize(focus - lens);
            position = lens + d * (clip_start / d[2]);
        } else {
            position = point(d * (clip_start / d[2]));
        }
        direction = d;
    }
}
"""

TEXTURE_LOOKUP = """    color o = texture(offsets, (cx + 0.5) / atlas_width, (row + 0.5) / height,
                      "interp", "closest", "wrap", "clamp");
"""
# Measured (320x240, 16 spp, checker_horizon): native 0.22 s, offset camera with the texture
# lookup 0.55 s, with a constant array 0.36 s: OIIO's texture() costs about 0.25 us a ray.
# The template's line that each version replaces with its own lookup.
_LOOKUP_LINE = "    // OFFSET_LOOKUP: sets color o = (x right, y down, 0) of render pixel (cx, row)\n"
assert _LOOKUP_LINE in SHADER_TEMPLATE
SHADER_SOURCE = SHADER_TEMPLATE.replace(_LOOKUP_LINE, TEXTURE_LOOKUP)


def _literal(values, fmt: str) -> str:
    return ",".join(fmt % v for v in np.asarray(values).ravel().tolist())


# Beyond this many constants the compile (0.15 s for 230k) and Cycles' JIT cost more per render
# than the texture lookup they replace; the renderer then uses the EXR texture.
MAX_SHADER_CONSTANTS = 1 << 17


def tiled_shader_constants(group: int, offsets) -> int:
    """How many constants ``tiled_shader_source`` compiles in for ``group`` slots of
    ``offsets`` (``TiledOffsets``)."""
    tiles, _, T = offsets.bank.shape[:3]
    return group * tiles * T * T * 2 + offsets.choice.size


# Mapped mode: which slot a sample takes, from Cycles' lens random number u0.  Over the first 2^m
# samples of a pixel, floor(u0 * G) takes each of 0..G-1 exactly once when G is a power of two
# dividing 2^m (a (0, m, 2)-net is stratified in each coordinate).  Measured on Blender 5.0.1, CPU:
# every pixel of a 64x48 frame, all three sampling patterns, K = 1 to 64, seeds 0 and 3, sample
# offsets 0, 8, 16, 48; not for K = 12 (1.4 % of the pixels).  What is left of u0 after the slot
# is uniform and uncorrelated with u1 (mean 0.500, correlation below 0.005), so it serves as the
# lens sample's first coordinate: depth of field keeps working.
SLOT_FROM_COLUMN = "    int g = int(cx) / frame_width;\n"
SLOT_FROM_SAMPLE = """    vector lens_u = camera_shader_random_sample();
    int g = min(int(floor(lens_u[0] * {G})), {G} - 1);
    lens_u[0] = lens_u[0] * {G} - g;
"""
_LENS_LINE = "vector u = camera_shader_random_sample();"
assert SHADER_TEMPLATE.count(_LENS_LINE) == 2  # the orthographic and the perspective lens
# The sample position from the offset: box (the offset inside the pixel), or warped by a filter's
# inverse CDF (``filters.inverse_cdf``, pixels from the centre; y down like the offset).
_POSITION_LINES = ("    float sx = px + o[0] - 0.5 * frame_width;\n"
                   "    float sy = cy_up + 1.0 - o[1] - 0.5 * height;\n")
assert _POSITION_LINES in SHADER_TEMPLATE
_WARPED_POSITION = """    float wx = o[0] * {n};
    float wy = o[1] * {n};
    int jx = min(int(wx), {n} - 1);
    int jy = min(int(wy), {n} - 1);
    float dx = FINV[jx] + (FINV[jx + 1] - FINV[jx]) * (wx - jx);
    float dy = FINV[jy] + (FINV[jy + 1] - FINV[jy]) * (wy - jy);
    float sx = px + 0.5 + dx - 0.5 * frame_width;
    float sy = cy_up + 0.5 - dy - 0.5 * height;
"""


def tiled_shader_source(bank, choice, shift, slot_from_sample: bool = False, warp=None) -> str:
    """The offset camera with the offsets compiled in as constant arrays, no texture lookup.

    ``bank`` (G, tiles, T, T, 2) holds the tiles of the G slots of one render (slot g is
    render columns g*W .. g*W + W - 1), ``choice`` (ny, nx) and ``shift`` (ny, nx, 2) say which
    tile, at which toroidal shift, covers tile position (ty, tx): the layout of
    ``image_plane_patterns.TiledOffsets``.  Columns past the G slots (padding) get 0.5.

    ``slot_from_sample``: the mapped mode - one W-wide render whose samples pick their slot
    from Cycles' lens random number (``SLOT_FROM_SAMPLE``), so that a pixel's G·n samples land
    n times on each of its G offsets.  ``warp`` (n + 1 values, ``filters.inverse_cdf``): each
    offset is moved through the filter's inverse CDF per axis, so that the film's plain mean is
    that filter's image (filter importance sampling)."""
    bank = np.asarray(bank, dtype=np.float32)
    G, tiles, T = bank.shape[:3]
    ny, nx = np.asarray(choice).shape
    # One int per tile position: (tile * T + sy) * T + sx.
    shift = np.asarray(shift)
    code = (np.asarray(choice) * T + shift[..., 1]) * T + shift[..., 0]
    # "%.9g" round-trips float32, so the shader's offsets equal the EXR path's bit for bit.
    lookup = f"""    float BANK[{bank.size}] = {{{_literal(bank, "%.9g")}}};
    int TILE_AT[{ny * nx}] = {{{_literal(code, "%d")}}};
    int ix = int(px);
    int iy = int(row);
{SLOT_FROM_SAMPLE.format(G=G) if slot_from_sample else SLOT_FROM_COLUMN}    color o = color(0.5, 0.5, 0.0);
    if (g < {G}) {{
        int c = TILE_AT[(iy / {T}) * {nx} + ix / {T}];
        int ly = (iy % {T} - (c / {T}) % {T} + {T}) % {T};
        int lx = (ix % {T} - c % {T} + {T}) % {T};
        int i = 2 * (((g * {tiles} + c / {T * T}) * {T} + ly) * {T} + lx);
        o = color(BANK[i], BANK[i + 1], 0.0);
    }}
"""
    src = SHADER_TEMPLATE.replace(_LOOKUP_LINE, "")
    if slot_from_sample:
        src = src.replace(_LENS_LINE, "vector u = lens_u;")
    if warp is not None:
        warp = np.asarray(warp, dtype=np.float32)
        n = len(warp) - 1
        lookup += f"    float FINV[{n + 1}] = {{{_literal(warp, '%.9g')}}};\n"
        src = src.replace(_POSITION_LINES, _WARPED_POSITION.format(n=n))
    # px is computed after the lookup in the texture version; the tiled one needs it first.
    marker = "    float px = mod(cx, frame_width);\n"
    return src.replace(marker, marker + lookup)


# Camera settings the OSL camera changes, restored exactly afterwards (type last on restore, so
# that the user's own custom shader, if any, comes back with its bytecode).
CAMERA_ATTRS = ("custom_mode", "custom_shader", "custom_filepath", "custom_bytecode",
                "custom_bytecode_hash", "type", "shift_x", "shift_y")


def custom_camera_unavailable() -> Optional[str]:
    """Why this Blender cannot render through an OSL custom camera, or None when it can."""
    import bpy

    if bpy.app.version < (4, 5, 0):
        return ("the per-pixel modes (camera, atlas, mapped) need custom cameras, new in Blender 4.5 "
                f"(this is Blender {bpy.app.version_string})")
    if "CUSTOM" not in bpy.types.Camera.bl_rna.properties["type"].enum_items.keys():
        return "this Blender build has no 'CUSTOM' camera type"
    return None


def unsupported_camera_features(scene) -> list:
    """Camera features the offset camera cannot reproduce, named for the error message."""
    cam = scene.camera.data
    bad = []
    if cam.type not in ("PERSP", "ORTHO"):
        bad.append(f"camera type {cam.type!r} (only 'PERSP' and 'ORTHO' are reproduced)")
    if cam.dof.use_dof and cam.dof.aperture_blades >= 3:
        bad.append(f"polygonal aperture (aperture_blades={cam.dof.aperture_blades})")
    if getattr(scene.cycles, "rolling_shutter_type", "NONE") != "NONE":
        bad.append(f"rolling shutter (rolling_shutter_type={scene.cycles.rolling_shutter_type!r})")
    if scene.render.use_motion_blur:
        bad.append("motion blur (render.use_motion_blur=True)")
    if scene.render.use_multiview:
        bad.append("stereoscopy / multiview (render.use_multiview=True)")
    return bad


def _focus_distance(scene) -> float:
    cam_obj = scene.camera
    dof = cam_obj.data.dof
    if dof.focus_object is not None:
        # Blender focuses on the plane through the object, along the camera's view axis.
        to = dof.focus_object.matrix_world.translation - cam_obj.matrix_world.translation
        axis = -cam_obj.matrix_world.col[2].xyz.normalized()
        return max(float(to.dot(axis)), 1e-6)
    return float(dof.focus_distance)


def camera_parameters(scene, frame_width: int, height: int, atlas_width: int, offsets_path) -> dict:
    """Shader parameters that reproduce ``scene.camera`` (see ``SHADER_SOURCE``)."""
    cam = scene.camera.data
    r = scene.render
    pax, pay = r.pixel_aspect_x, r.pixel_aspect_y
    fit = fit_size(frame_width, height, pax, pay, cam.sensor_fit)
    if cam.type == "ORTHO":
        extent = cam.ortho_scale
    else:
        # AUTO puts sensor_width along the larger side, whichever it is.
        sensor = cam.sensor_height if cam.sensor_fit == "VERTICAL" else cam.sensor_width
        extent = sensor / cam.lens
    params = {
        "offsets": str(offsets_path),
        "frame_width": int(frame_width),
        "height": int(height),
        "atlas_width": int(atlas_width),
        "ortho": int(cam.type == "ORTHO"),
        "scale_x": extent * pax / fit,
        "scale_y": extent * pay / fit,
        "shift_x": cam.shift_x * extent,
        "shift_y": cam.shift_y * extent,
        "clip_start": cam.clip_start,
        "use_dof": int(cam.dof.use_dof),
        "aperture": 0.0,
        "aperture_ratio": float(cam.dof.aperture_ratio) or 1.0,
        "focus_distance": _focus_distance(scene),
    }
    if cam.dof.use_dof:
        # Blender: lens radius = focal length / (2 f-stop), focal length in metres; for ortho
        # Cycles uses the same with the ortho scale's own units (aperture_size as synced).
        if cam.type == "ORTHO":
            params["aperture"] = 1e-3 * 50.0 / (2.0 * cam.dof.aperture_fstop)
        else:
            params["aperture"] = 1e-3 * cam.lens / (2.0 * cam.dof.aperture_fstop)
    return params


def write_offsets_exr(path, offsets_hw2, tiled: bool = TILED_OFFSETS) -> None:
    """Write (H, W, 2) offsets (x right, y down) as a float32 RGB EXR the shader reads.

    Uncompressed: ZIP on random floats costs more than it saves on tmpfs.  Tiled, because OIIO's
    texture cache reads a scanline file as one tile (the whole atlas) per thread."""
    import OpenEXR

    o = np.asarray(offsets_hw2, dtype=np.float32)
    h, w, _ = o.shape
    header = {"compression": OpenEXR.NO_COMPRESSION}
    if tiled:
        tiles = OpenEXR.TileDescription()
        tiles.xSize, tiles.ySize, tiles.mode = 64, 64, OpenEXR.ONE_LEVEL
        header.update({"type": OpenEXR.tiledimage, "tiles": tiles})
    else:
        header["type"] = OpenEXR.scanlineimage
    data = {"R": np.ascontiguousarray(o[..., 0]), "G": np.ascontiguousarray(o[..., 1]),
            "B": np.zeros((h, w), np.float32)}
    with OpenEXR.File(header, data) as f:
        f.write(str(path))


def _ensure_oslquery() -> None:
    try:
        import oslquery  # noqa: F401
        return
    except ImportError:
        pass
    import bpy

    site = os.path.join(bpy.utils.resource_path("LOCAL"), "python", "lib",
                        "python%d.%d" % sys.version_info[:2], "site-packages")
    if os.path.isdir(site) and site not in sys.path:
        sys.path.append(site)


class OffsetCamera:
    """``with OffsetCamera(scene, offsets_path, frame_width): ...`` turns the active camera into
    the offset camera and restores its type, shader and custom parameters exactly on exit."""

    def __init__(self, scene, offsets_path, frame_width: int, atlas_width: int,
                 source: str = SHADER_SOURCE):
        self.scene = scene
        self.offsets_path = offsets_path
        self.source = source
        self.frame_width = frame_width
        self.atlas_width = atlas_width
        self._text = None

    def __enter__(self):
        cam = self.scene.camera.data
        bad = unsupported_camera_features(self.scene)
        if bad:
            raise ValueError(f"camera {self.scene.camera.name!r}: the OSL camera of the per-pixel "
                             f"modes (camera, atlas, mapped) cannot reproduce: " + "; ".join(bad))
        r = self.scene.render
        _, h = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)
        self.params = camera_parameters(self.scene, self.frame_width, h, self.atlas_width,
                                        self.offsets_path)
        self._saved = [(a, getattr(cam, a)) for a in CAMERA_ATTRS]
        self._custom = {k: cam.cycles_custom[k] for k in cam.cycles_custom.keys()}
        try:
            self._apply(cam)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _apply(self, cam) -> None:
        import bpy

        _ensure_oslquery()
        self._text = bpy.data.texts.new(SHADER_NAME)
        self._text.write(self.source)
        # Measured: Cycles applies the camera shift to the custom camera's raster position too,
        # which would move the pixel lookup; the shader applies the user's shift itself.
        cam.shift_x = cam.shift_y = 0.0
        cam.type = "CUSTOM"
        cam.custom_mode = "INTERNAL"
        cam.custom_shader = self._text  # compiles and creates cycles_custom parameters
        if not cam.custom_bytecode:
            raise RuntimeError("the offset camera shader did not compile (see the console)")
        self._compiled_source = self.source
        for k, v in self.params.items():
            if k not in cam.cycles_custom.keys():
                raise RuntimeError(f"compiled camera shader lacks parameter {k!r}")
            cam.cycles_custom[k] = v

    def set_source(self, source: str) -> None:
        """Recompile the camera with another shader source (same parameters), e.g. the next
        render's ``tiled_shader_source``."""
        cam = self.scene.camera.data
        old_hash = cam.custom_bytecode_hash
        self.source = source
        self._text.clear()
        self._text.write(source)
        cam.custom_shader = self._text  # the assignment recompiles (Cycles' update callback)
        if cam.custom_bytecode_hash == old_hash and source != self._compiled_source:
            raise RuntimeError("the offset camera shader did not recompile (see the console)")
        self._compiled_source = source
        for k, v in self.params.items():  # recompiling keeps values of unchanged parameters
            if cam.cycles_custom[k] != v:
                cam.cycles_custom[k] = v
        cam.update_tag()

    def __exit__(self, exc_type, exc, tb):
        import bpy

        cam = self.scene.camera.data
        for k in list(cam.cycles_custom.keys()):
            del cam.cycles_custom[k]
        for k, v in self._custom.items():
            cam.cycles_custom[k] = v
        for attr, value in self._saved:
            if getattr(cam, attr) != value:
                setattr(cam, attr, value)
        if self._text is not None:
            bpy.data.texts.remove(self._text)
        return False

