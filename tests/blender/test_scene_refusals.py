"""Scenes scripts/render.py cannot render as asked: one message, exit 2, no traceback, no output.

Every bad .blend is made here, in a tmp folder, from the checker scene with one thing broken
(or from its bytes, for the files Blender cannot read); each case runs the real CLI.  Missing
external files are the exception: Blender renders without them, so the render goes on and the
warning names each path.
"""
from __future__ import annotations

from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
from render_cli import assert_refused, run_cli  # noqa: E402
from addon.core import exr_io  # noqa: E402

FAST = ("--subpasses", 4, "--samples", 1, "--filter", "box", "--quiet")  # box: mapped can run it


def _save(path: Path, **kw) -> Path:
    bpy.ops.wm.save_as_mainfile(filepath=str(path), **kw)
    return path


def _no_camera(scene):
    scene.camera = None


EEVEE = "BLENDER_EEVEE" if bpy.app.version >= (5, 0, 0) else "BLENDER_EEVEE_NEXT"  # 4.2-4.5's name


def _eevee(scene):
    scene.render.engine = EEVEE


def _panoramic(scene):
    scene.camera.data.type = "PANO"


def _motion_blur(scene):
    scene.render.use_motion_blur = True  # shift renders it; the OSL camera cannot


def _tiny(scene):
    scene.render.resolution_x, scene.render.resolution_y = 40, 30
    scene.render.resolution_percentage = 1  # 0x0: RNA keeps each side >= 4, not the product


BREAKERS = {"no_camera": _no_camera, "eevee": _eevee, "pano": _panoramic, "motion_blur": _motion_blur,
            "tiny": _tiny}


def _layout(data: bytes):
    """(where the header's version digits are, their count, BHead size) of an uncompressed
    64-bit little-endian .blend: Blender 5 writes 'BLENDER17-01v0500' and 32-byte BHeads (code,
    sdna, old, len, nr: 4+4+8+8+8); 4.x writes 'BLENDER-v402' and 24-byte ones (4+4+8+4+4)."""
    if data.startswith(b"BLENDER17-01v"):
        return 13, 4, 32
    assert data.startswith(b"BLENDER-v"), data[:17]
    return 9, 3, 24


def _bump_header(data: bytes) -> bytes:
    """The header's version as the next major Blender: the file opens, with Blender's warning
    'File written by newer Blender binary ..., expect loss of data!'."""
    at, digits, _ = _layout(data)
    major = bpy.app.version[0] + 1
    return data[:at] + f"{major * 100:0{digits}d}".encode() + data[at + digits:]


def _bump_min_version(data: bytes) -> bytes:
    """FileGlobal.minversion (the oldest Blender that can read the file) as the next major:
    Blender refuses the file itself."""
    _, _, bhead = _layout(data)
    glob = data.index(b"GLOB", 12) + bhead
    at = glob + 6  # after subvstr[4] and subversion
    assert int.from_bytes(data[at:at + 2], "little") <= bpy.app.version_file[0] * 100 + 99
    major = bpy.app.version[0] + 1
    return data[:at] + (major * 100).to_bytes(2, "little") + data[at + 2:]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("refusals")
    out = {}
    for name, breaker in BREAKERS.items():
        scene = scenes.checker_scene(32, 24)
        breaker(scene)
        out[name] = _save(d / f"{name}.blend")
    scenes.checker_scene(32, 24)
    out["plain"] = _save(d / "plain.blend", compress=False)
    plain = out["plain"].read_bytes()
    out["newer_header"] = d / "newer_header.blend"
    out["newer_header"].write_bytes(_bump_header(plain))
    out["newer_min"] = d / "newer_min.blend"
    out["newer_min"].write_bytes(_bump_min_version(plain))
    out["truncated"] = d / "truncated.blend"
    out["truncated"].write_bytes(plain[:5000])
    out["empty"] = d / "empty.blend"
    out["empty"].write_bytes(b"")
    out["text"] = d / "text.blend"
    out["text"].write_text("not a scene\n")
    out["png"] = d / "png.blend"
    out["png"].write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64))
    out["folder"] = d / "folder.blend"
    out["folder"].mkdir()
    out["nothing"] = d / "nothing.blend"
    return out


NEXT = bpy.app.version[0] + 1
SUB = bpy.app.version_file[2]  # the patched file keeps this Blender's subversion
FILE_VERSION = ".".join(map(str, bpy.app.version_file))
CYCLES_MESSAGE = (f"scene 'Scene' renders with '{EEVEE}'; Custom Sampling renders with Cycles: "
                  "set Render Properties > Render Engine to Cycles (scene.render.engine = 'CYCLES')")
OSL_REFUSAL = "camera 'Camera': the OSL camera of the per-pixel modes (camera, atlas, mapped) cannot reproduce: "


@pytest.mark.parametrize("scene, mode, message", [
    ("no_camera", "shift", "scene 'Scene' has no active camera"),
    ("no_camera", "camera", "scene 'Scene' has no active camera object"),
    ("eevee", "shift", CYCLES_MESSAGE),
    ("eevee", "atlas", CYCLES_MESSAGE),
    ("pano", "shift", "camera 'Camera' is 'PANO'; subpixel shifts need a perspective or orthographic camera"),
    *[("pano", m, OSL_REFUSAL + "camera type 'PANO' (only 'PERSP' and 'ORTHO' are reproduced)")
      for m in ("camera", "atlas", "mapped")],
    ("motion_blur", "camera", OSL_REFUSAL + "motion blur (render.use_motion_blur=True)"),
    ("tiny", "shift", "render size 0x0 (40x30 at 1%) has no pixels"),
    ("tiny", "mapped", "render size 0x0 (40x30 at 1%) has no pixels"),
])
def test_a_scene_the_mode_cannot_render_is_refused(files, tmp_path, scene, mode, message):
    out = tmp_path / "x.exr"
    assert_refused(run_cli(files[scene], "--mode", mode, *FAST, "--out", out), message, out)


def test_motion_blur_is_fine_for_camera_shift_subpasses(files, tmp_path):
    # The refusal above is the OSL camera's limit, not the scene's: shift renders it.
    out = tmp_path / "x.exr"
    p = run_cli(files["motion_blur"], *FAST, "--subpasses", 2, "--out", out)
    assert p.returncode == 0, p.stderr
    assert exr_io.read_exr(out)[0].shape == (24, 32, 4)


@pytest.mark.parametrize("args, message", [
    (["--resolution", "0x10"], "--resolution '0x10' must look like 640x480 (positive integers)"),
    # Blender would clamp these to 4..65536 without a word.
    (["--resolution", "2x3"], "--resolution '2x3': Blender renders 4 to 65536 pixels a side"),
    (["--resolution", "70000x10"], "--resolution '70000x10': Blender renders 4 to 65536 pixels a side"),
    (["--percentage", "0"], "--percentage 0 must be between 1 and 10000"),
    (["--resolution", "40x30", "--percentage", "2"], "render size 0x0 (40x30 at 2%) has no pixels"),
])
def test_a_size_blender_cannot_render_is_refused(files, tmp_path, args, message):
    out = tmp_path / "x.exr"
    assert_refused(run_cli(files["plain"], *FAST, *args, "--out", out),
                   message, out)


@pytest.mark.parametrize("name, message", [
    ("nothing", "scene file {path!r} does not exist"),
    ("folder", "scene file {path!r} is a folder, not a .blend file"),
    ("empty", "scene file {path!r} is empty (0 bytes), not a .blend file"),
    ("text", "scene file {path!r} is not a .blend file (Blender {version}: File format is not supported)"),
    ("png", "scene file {path!r} is not a .blend file (Blender {version}: File format is not supported)"),
    ("truncated", "cannot open scene file {path!r} with Blender {version}: Failed to read blend file: "
                  "Missing DNA block"),
    # Blender refuses it (the file's minimum version is newer): its words, without the traceback.
    ("newer_min", "cannot open scene file {path!r} with Blender {version}: The file was saved by a newer "
                  f"version, open it with Blender {NEXT}.0 or later"),
    # Blender opens it, warning of data loss: refused, since the render would not be the saved scene.
    ("newer_header", f"scene file {{path!r}} was saved by Blender {NEXT}.0 (file {NEXT}.0.{SUB}), newer "
                     f"than this Blender {{version}} (file {FILE_VERSION}), which would drop what it "
                     f"cannot read (Blender warns 'expect loss of data'); render it with Blender "
                     f"{NEXT}.0 or newer"),
])
def test_a_file_blender_cannot_render_is_refused(files, tmp_path, name, message):
    out = tmp_path / "x.exr"
    path = str(files[name])
    expected = message.format(path=path, version=bpy.app.version_string)
    assert_refused(run_cli(path, *FAST, "--out", out), expected, out)


def test_missing_library_and_image_are_warned_about_by_path_and_the_render_goes_on(tmp_path):
    lib = tmp_path / "lib.blend"
    scenes.reset()
    bpy.ops.mesh.primitive_cube_add(size=1)
    bpy.context.active_object.name = "LibCube"
    _save(lib)
    scene = scenes.checker_scene(32, 24)
    with bpy.data.libraries.load(str(lib), link=True) as (_, linked):
        linked.objects = ["LibCube"]
    scene.collection.objects.link(linked.objects[0])
    image = bpy.data.images.new("Gone", 4, 4)
    image.source, image.filepath = "FILE", "//textures/gone.png"  # relative, like a user's texture
    bpy.data.materials["Checker"].node_tree.nodes.new("ShaderNodeTexImage").image = image
    blend = _save(tmp_path / "scene.blend")
    lib.unlink()
    out = tmp_path / "x.exr"
    p = run_cli(blend, *FAST, "--subpasses", 2, "--out", out)
    assert p.returncode == 0, p.stderr
    assert exr_io.read_exr(out)[0].shape == (24, 32, 4)
    where = tmp_path.resolve()  # Blender names paths from the resolved .blend
    lines = [line for line in p.stderr.splitlines() if line.startswith("warning: ")]
    assert lines == [
        f"warning: missing file {str(where / 'textures' / 'gone.png')!r} (image 'Gone'): "
        "rendering without it, as Blender does",
        f"warning: missing file {str(where / 'lib.blend')!r} (linked library 'lib.blend'): rendering without it, "
        "as Blender does",
    ], p.stderr
