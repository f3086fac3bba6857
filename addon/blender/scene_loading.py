"""Opening a .blend and applying the command line's size overrides, shared by the scripts.

The overrides change the loaded scene in memory only; nothing here saves the file.
"""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import List, Optional

import bpy

from ..core.cli import parse_resolution


def _blender_error(exc: Exception, path: str) -> str:
    """The essence of the error ``wm.open_mainfile`` raises, e.g. 'Error: Loading "/x.blend"
    failed: The file was saved by a newer version, open it with Blender 6.0 or later\\n' ->
    'The file was saved by a newer version, open it with Blender 6.0 or later'."""
    lines = []
    for line in str(exc).splitlines():  # one line per report; one message for the user
        line = re.sub(r"^(Error|Warning):\s*", "", line.strip())
        line = re.sub(r'^Loading ".*" failed:\s*', "", line)
        line = line.replace(f' in file "{path}"', "").replace(f" '{path}'", "")
        if line:
            lines.append(line)
    return "; ".join(lines)


def open_scene(blend: Optional[str]):
    """Open ``blend`` (or keep the scene Blender already opened) and return the active scene.

    A file Blender cannot read, or one saved by a newer Blender, is refused (ValueError);
    missing external files (linked libraries, images, ...) are warned about on stderr, one line
    naming each path, and the scene is returned: Blender renders such a scene without them too.
    """
    if blend:
        path = Path(blend)
        if path.is_dir():
            raise ValueError(f"scene file {blend!r} is a folder, not a .blend file")
        if not path.is_file():
            raise ValueError(f"scene file {blend!r} does not exist")
        if path.stat().st_size == 0:
            # Blender calls an empty file "File format is not supported", which hides the cause.
            raise ValueError(f"scene file {blend!r} is empty (0 bytes), not a .blend file")
        full = str(path.resolve())
        try:
            bpy.ops.wm.open_mainfile(filepath=full)
        except RuntimeError as exc:  # bpy turns the operator's error report into RuntimeError
            why, version = _blender_error(exc, full), bpy.app.version_string
            if "not supported" in why:  # Blender's words for a file without a .blend header
                raise ValueError(f"scene file {blend!r} is not a .blend file (Blender {version}: "
                                 f"{why})") from None
            raise ValueError(f"cannot open scene file {blend!r} with Blender {version}: {why}") from None
    check_file_version(blend or bpy.data.filepath)
    for line in missing_file_warnings():
        print(f"warning: {line}", file=sys.stderr, flush=True)
    return bpy.context.scene


def check_file_version(name: str) -> None:
    """Refuse a .blend saved by a newer Blender that this one still opens.

    Blender refuses a file only when it is older than the file's minimum version; a newer file
    that is not (say a 5.1 file in 5.0) opens with "File written by newer Blender binary, expect
    loss of data!" on the console: data the newer version added is dropped, so the scene would
    render differently from how it was saved, and a long render would look right but be wrong.
    A refusal naming both versions says what to do instead (render with a Blender as new)."""
    saved = tuple(bpy.data.version)  # (major, minor, file subversion), as bpy.app.version_file
    this = tuple(bpy.app.version_file)
    if saved > this:
        raise ValueError(
            f"scene file {name!r} was saved by Blender {saved[0]}.{saved[1]} (file "
            f"{'.'.join(map(str, saved))}), newer than this Blender {bpy.app.version_string} (file "
            f"{'.'.join(map(str, this))}), which would drop what it cannot read (Blender warns "
            f"'expect loss of data'); render it with Blender {saved[0]}.{saved[1]} or newer")


def missing_file_warnings() -> List[str]:
    """One line per external file the loaded .blend references that is not on disk.

    Blender renders without such a file (a missing image comes out magenta in Cycles, a missing
    library's data-blocks are left out) and only warns, so the render goes on; the line names the
    path and, where known, the data-block, as File > External Data > Report Missing Files does.
    """
    # packed=True skips packed files: they are inside the .blend, nothing on disk to miss.
    paths = bpy.utils.blend_paths(absolute=True, packed=True)
    owners = {}
    for kind, coll in (("linked library", bpy.data.libraries), ("image", bpy.data.images),
                       ("movie clip", bpy.data.movieclips), ("sound", bpy.data.sounds),
                       ("font", bpy.data.fonts), ("volume", bpy.data.volumes),
                       ("cache file", bpy.data.cache_files)):
        for block in coll:
            fp = getattr(block, "filepath", "")
            if fp:
                lib = getattr(block, "library", None)
                owners.setdefault(os.path.normpath(bpy.path.abspath(fp, library=lib)),
                                  f"{kind} {block.name!r}")
    lines = []
    for p in dict.fromkeys(paths):  # once each, in Blender's order
        # '<builtin>' is Blender's own font; '<UDIM>'-style tokens stand for many tile files
        # whose names only the image knows, so such a path cannot be checked as one file.
        if p == "<builtin>" or "<" in p or os.path.exists(p):
            continue
        owner = owners.get(os.path.normpath(p))
        lines.append(f"missing file {p!r}" + (f" ({owner})" if owner else "")
                     + ": rendering without it, as Blender does")
    return lines


def apply_size_overrides(scene, resolution: Optional[str], percentage: Optional[int]) -> None:
    """``--resolution WxH`` and ``--percentage P``, validated with messages naming the value."""
    r = scene.render
    if resolution:
        size = parse_resolution(resolution)
        # Blender clamps a side outside its range without a word (2x3 becomes 4x4).
        for axis, v in zip("xy", size):
            prop = r.bl_rna.properties[f"resolution_{axis}"]
            if not prop.hard_min <= v <= prop.hard_max:
                raise ValueError(f"--resolution {resolution!r}: Blender renders {prop.hard_min} to "
                                 f"{prop.hard_max} pixels a side (for a smaller image lower "
                                 f"--percentage, e.g. --resolution 40x30 --percentage 10)")
        r.resolution_x, r.resolution_y = size
    if percentage is not None:
        if not 1 <= percentage <= 10000:
            raise ValueError(f"--percentage {percentage!r} must be between 1 and 10000")
        r.resolution_percentage = percentage
