"""Build blend/flat_and_detail.blend: large flat regions and one detailed region, for adaptivity.

    python scripts/make_adaptive_scene.py [--out blend/]
    blender -b -P scripts/make_adaptive_scene.py -- --out blend/

An orthographic camera looks straight down on three emission-only planes: a flat backdrop, a
flat floor whose top edge is tilted 3 degrees off the pixel rows (one long anti-aliased edge),
and a small square panel carrying a zone plate 0.5 + 0.5 sin(k r^2) that reaches the Nyquist
limit at its corners (the detail: about 7 % of the frame).  Everything is emission, so the
render has no Monte Carlo noise and what more subpasses buy is spatial only: flat tiles are
exact after the first subpass, the panel and the edges need all of them.

Deterministic (fixed names, no randomness) and saved compressed, far below 1 MB.  Tests build it
in-process with ``build(resolution=(96, 72))``.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Iterable, Optional, Tuple

import bpy

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # scripts/, for blender -P
import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path
import kit.cli  # noqa: E402
import scene_kit  # noqa: E402
from addon.core import cli  # noqa: E402

NAME = "flat_and_detail"
DEFAULT_RESOLUTION = (640, 480)
ORTHO_SCALE = 4.0  # frame width in world units
PANEL = (0.95, 0.45, 0.45)  # centre x, centre y, half size: the detailed square, upper right
# sin(k r^2) has the local frequency k r / pi cycles per unit: this k puts the 640-px Nyquist
# limit (80 cycles per unit) at the panel's corners, r = half * sqrt 2.
ZONE_K = math.pi * (DEFAULT_RESOLUTION[0] / ORTHO_SCALE / 2) / (PANEL[2] * math.sqrt(2))


def _reset(resolution: Tuple[int, int]):
    # Emission values are display values in [0, 1]; Standard shows edges at full contrast.  Camera
    # rays end on emission: nothing to bounce.
    return scene_kit.cycles_scene(NAME, resolution, samples=16, view_transform="Standard", max_bounces=0)


def _emission(name: str, colour, build=None):
    """Emission-only; ``build(nodes, links)`` returns the socket feeding the colour."""
    return scene_kit.emission(name, colour, 1.0, scene_kit.colour_from(build))


def _quad(scene, name, half_w, half_h, location, material, rotation_z=0.0):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([(-half_w, -half_h, 0), (half_w, -half_h, 0), (half_w, half_h, 0), (-half_w, half_h, 0)],
                     [], [(0, 1, 2, 3)])
    mesh.update()
    # Selection attributes do not render and can hold uninitialised memory (Blender 5.0.1), which
    # would make identical builds hash apart.
    for attr in [a.name for a in mesh.attributes if a.name.startswith(".select_")]:
        mesh.attributes.remove(mesh.attributes[attr])
    mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    obj.location = location
    obj.rotation_euler = (0, 0, rotation_z)
    scene.collection.objects.link(obj)
    return obj



def build(resolution: Optional[Tuple[int, int]] = None):
    """Replace the open file with the scene and return it (in-process; nothing is saved)."""
    scene = _reset(tuple(resolution or DEFAULT_RESOLUTION))
    world = bpy.data.worlds.new(f"{NAME} world")
    nt = scene_kit.node_tree(world)
    nt.nodes.clear()
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    out = nt.nodes.new("ShaderNodeOutputWorld")
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    scene.world = world
    _quad(scene, "Backdrop", 4.0, 4.0, (0, 0, -0.02), _emission("Backdrop", (0.20, 0.24, 0.32, 1)))
    # The floor's top edge crosses the frame 3 degrees off the pixel rows, a third of the way up.
    _quad(scene, "Floor", 4.0, 2.0, (0, -2.0 - 0.5, -0.01), _emission("Floor", (0.62, 0.52, 0.40, 1)),
          rotation_z=math.radians(3.0))
    cx, cy, half = PANEL
    plate = _emission("Zone plate", (1, 1, 1, 1), lambda nodes, links: scene_kit.zone_plate(nodes, links, ZONE_K))
    _quad(scene, "Panel", half, half, (cx, cy, 0), plate)
    cam_data = bpy.data.cameras.new("Camera")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = ORTHO_SCALE
    cam = bpy.data.objects.new("Camera", cam_data)
    cam.location = (0, 0, 5)
    scene.collection.objects.link(cam)
    scene.camera = cam
    bpy.context.view_layer.update()
    return scene


def save(out_dir: Path) -> Path:
    build()
    path = out_dir.resolve() / f"{NAME}.blend"
    scene_kit.save_blend(path)
    return path


@kit.cli.user_errors("make_adaptive_scene.py")
def main(argv: Optional[Iterable[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="make_adaptive_scene.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "blend"),
                        help="folder for flat_and_detail.blend (default: the repository's blend/)")
    args = parser.parse_args(cli.script_argv(argv))
    scene_kit.wrote(save(scene_kit.out_folder(args.out)))
    return 0


if __name__ == "__main__":
    kit.cli.main_exit(main)
