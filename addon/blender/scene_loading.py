"""Opening a .blend and applying the command line's size overrides, shared by the scripts.

The overrides change the loaded scene in memory only; nothing here saves the file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import bpy

from ..core.cli import parse_resolution


def open_scene(blend: Optional[str]):
    """Open ``blend`` (or keep the scene Blender already opened) and return the active scene."""
    if blend:
        path = Path(blend)
        if not path.is_file():
            raise ValueError(f"scene file {blend!r} does not exist")
        bpy.ops.wm.open_mainfile(filepath=str(path.resolve()))
    return bpy.context.scene


def apply_size_overrides(scene, resolution: Optional[str], percentage: Optional[int]) -> None:
    """``--resolution WxH`` and ``--percentage P``, validated with messages naming the value."""
    r = scene.render
    if resolution:
        r.resolution_x, r.resolution_y = parse_resolution(resolution)
    if percentage is not None:
        if not 1 <= percentage <= 10000:
            raise ValueError(f"--percentage {percentage!r} must be between 1 and 10000")
        r.resolution_percentage = percentage
