"""Build the test scenes for comparing sampling patterns and filters, and save them to blend/.

    python scripts/make_scenes.py --out blend/ [--only zone_plate,text]
    blender -b -P scripts/make_scenes.py -- --out blend/

The committed files are saved by bpy 4.2.23 (``.venv-bpy4.2/bin/python scripts/make_scenes.py``,
made by ``make test``): Blender 5.0 writes a file header 4.2 cannot read, while 4.5, 5.0 and 5.2
all read 4.2's files (README, "Supported Blender versions").

Every scene is procedural (no image files), deterministic (fixed names, no unseeded randomness)
and small (saved compressed, well under 1 MB).  Tests build them in-process with
``build(name, resolution=(32, 24))``.

View transforms: the emission-only test cards (checker_horizon, zone_plate, fence, text) use
"Standard", because their emission values are meant as display values in [0, 1] and Standard maps
1.0 to white and 0.0 to black, so aliasing shows at its full contrast; AgX would turn white into
light grey and desaturate the sky.  ``interior`` has HDR emitters thousands of times brighter than
the walls and uses "AgX" (Blender's default), which rolls highlights off the way an artist expects
instead of clipping them flat.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import bpy
from mathutils import Vector

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # scripts/, for blender -P
import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path
import kit.cli  # noqa: E402
import scene_kit  # noqa: E402
from scene_kit import math_node  # noqa: E402
from addon.core import cli  # noqa: E402

DEFAULT_RESOLUTION = (640, 480)
Vec = Tuple[float, float, float]


# -- scene and render set-up ------------------------------------------------------------------
def _reset(name: str, samples: int, view_transform: str, max_bounces: int):
    return scene_kit.cycles_scene(name, DEFAULT_RESOLUTION, samples, view_transform, max_bounces)


def _world(scene, build: Callable) -> None:
    """World whose Background colour comes from ``build(nodes, links) -> colour socket``."""
    world = bpy.data.worlds.new(f"{scene.name} world")
    nt = scene_kit.node_tree(world)
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputWorld")
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.inputs["Strength"].default_value = 1.0
    colour = build(nt.nodes, nt.links)
    if isinstance(colour, tuple):
        bg.inputs["Color"].default_value = colour
    else:
        nt.links.new(colour, bg.inputs["Color"])
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    scene.world = world


def _emission(name: str, build: Optional[Callable] = None, colour=(1, 1, 1, 1), strength=1.0):
    """Emission-only material; ``build(nodes, links)`` returns the socket feeding the colour,
    without it the colour is flat."""
    return scene_kit.emission(name, colour, strength, scene_kit.colour_from(build))


def _principled(name: str, colour=(0.8, 0.8, 0.8, 1), roughness=0.5, metallic=0.0,
                build: Optional[Callable] = None, inputs: Optional[Dict[str, float]] = None):
    """Principled BSDF; ``build(nodes, links)`` may return a socket for the base colour;
    ``inputs`` sets other inputs by name ("Transmission Weight", "IOR", "Coat Weight", ...)."""
    mat = bpy.data.materials.new(name)
    bsdf = scene_kit.node_tree(mat).nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = colour
    bsdf.inputs["Roughness"].default_value = roughness
    bsdf.inputs["Metallic"].default_value = metallic
    for key, value in (inputs or {}).items():
        if key not in bsdf.inputs:
            raise ValueError(f"{key!r} is not an input of the Principled BSDF in Blender {bpy.app.version_string}")
        bsdf.inputs[key].default_value = value
    if build is not None:
        mat.node_tree.links.new(build(mat.node_tree.nodes, mat.node_tree.links), bsdf.inputs["Base Color"])
    return mat


def _object(scene, name: str, data, location: Vec = (0, 0, 0), rotation: Vec = (0, 0, 0), material=None):
    obj = bpy.data.objects.new(name, data)
    obj.location = location
    obj.rotation_euler = rotation
    if material is not None:
        data.materials.append(material)
    scene.collection.objects.link(obj)
    return obj


def _mesh(name: str, verts: Sequence[Vec], faces: Sequence[Sequence[int]], smooth=False):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([tuple(v) for v in verts], [], [tuple(f) for f in faces])
    mesh.update()
    # Selection state does not render, and Blender 5.0.1's from_pydata leaves `.select_edge`
    # typed INT32_2D over uninitialised memory, which made identical builds fingerprint apart.
    for attr in [a.name for a in mesh.attributes if a.name.startswith(".select_")]:
        mesh.attributes.remove(mesh.attributes[attr])
    if smooth:
        mesh.shade_smooth()
    return mesh


def _camera(scene, location: Vec, rotation: Vec, lens=50.0, ortho_scale=None, clip_end=1000.0):
    data = bpy.data.cameras.new("Camera")
    if ortho_scale is not None:
        data.type = "ORTHO"
        data.ortho_scale = ortho_scale
    else:
        data.lens = lens
    data.sensor_fit = "AUTO"
    data.clip_start = 0.05
    data.clip_end = clip_end
    cam = _object(scene, "Camera", data, location, rotation)
    scene.camera = cam
    return cam


# -- geometry helpers -------------------------------------------------------------------------
class MeshBuilder:
    """Collects many boxes and tubes into one mesh (one object keeps the file and sync small)."""

    def __init__(self):
        self.verts: List[Vec] = []
        self.faces: List[Tuple[int, ...]] = []

    def box(self, lo: Vec, hi: Vec) -> None:
        base = len(self.verts)
        self.verts += [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        for f in ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)):
            self.faces.append(tuple(base + i for i in f))

    def quad(self, corners: Sequence[Vec]) -> None:
        base = len(self.verts)
        self.verts += list(corners)
        self.faces.append(tuple(range(base, base + len(corners))))

    def frame_2d(self, x0: float, y0: float, x1: float, y1: float, width: float, z: float) -> None:
        """A rectangular outline (UI border) of line ``width``, lying in the plane ``z``."""
        w = width
        self.quad([(x0, y0, z), (x1, y0, z), (x1, y0 + w, z), (x0, y0 + w, z)])
        self.quad([(x0, y1 - w, z), (x1, y1 - w, z), (x1, y1, z), (x0, y1, z)])
        self.quad([(x0, y0 + w, z), (x0 + w, y0 + w, z), (x0 + w, y1 - w, z), (x0, y1 - w, z)])
        self.quad([(x1 - w, y0 + w, z), (x1, y0 + w, z), (x1, y1 - w, z), (x1 - w, y1 - w, z)])

    def tube(self, points: Sequence[Vec], radius: float, sides: int = 6) -> None:
        """A round tube along a polyline; rings are perpendicular to each segment's direction."""
        base = len(self.verts)
        for i, p in enumerate(points):
            a = points[max(i - 1, 0)]
            b = points[min(i + 1, len(points) - 1)]
            d = _normalise(tuple(bb - aa for aa, bb in zip(a, b)))
            u = _normalise(_cross(d, (0.0, 0.0, 1.0) if abs(d[2]) < 0.9 else (1.0, 0.0, 0.0)))
            v = _cross(d, u)
            for s in range(sides):
                t = 2 * math.pi * s / sides
                c, sn = math.cos(t) * radius, math.sin(t) * radius
                self.verts.append(tuple(p[j] + c * u[j] + sn * v[j] for j in range(3)))
        for i in range(len(points) - 1):
            for s in range(sides):
                a, b = base + i * sides + s, base + i * sides + (s + 1) % sides
                self.faces.append((a, b, b + sides, a + sides))

    def mesh(self, name: str, smooth=False):
        return _mesh(name, self.verts, self.faces, smooth)


def _normalise(v: Vec) -> Vec:
    n = math.sqrt(sum(x * x for x in v)) or 1.0
    return tuple(x / n for x in v)


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


# -- the scenes -------------------------------------------------------------------------------
def _object_checker(scale: float, colour1, colour2) -> Callable:
    """A material builder: a checker texture of ``scale`` in object space (its colour socket)."""
    def build(nodes, links):
        coord = nodes.new("ShaderNodeTexCoord")
        tex = nodes.new("ShaderNodeTexChecker")
        tex.inputs["Scale"].default_value = scale
        tex.inputs["Color1"].default_value = colour1
        tex.inputs["Color2"].default_value = colour2
        links.new(coord.outputs["Object"], tex.inputs["Vector"])
        return tex.outputs["Color"]
    return build


def _object_noise(scale: float, detail: float, colour1, colour2) -> Callable:
    """A material builder: noise of ``scale`` and ``detail`` in object space through a colour ramp
    from ``colour1`` to ``colour2`` (its colour socket)."""
    def build(nodes, links):
        coord = nodes.new("ShaderNodeTexCoord")
        noise = nodes.new("ShaderNodeTexNoise")
        noise.inputs["Scale"].default_value = scale
        noise.inputs["Detail"].default_value = detail
        links.new(coord.outputs["Object"], noise.inputs["Vector"])
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.color_ramp.elements[0].color = colour1
        ramp.color_ramp.elements[1].color = colour2
        links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
        return ramp.outputs["Color"]
    return build


def checker_horizon(scene) -> None:
    """An emissive checkerboard plane receding to the horizon under a flat sky."""
    _world(scene, lambda nodes, links: (0.55, 0.7, 0.95, 1.0))

    checker = _object_checker(1.0, (0.9, 0.9, 0.9, 1), (0.02, 0.02, 0.02, 1))  # one-metre squares

    size = 4000.0  # far enough that the board meets the sky at the horizon, not at an edge
    plane = _mesh("Checkerboard", [(-size, -size, 0), (size, -size, 0), (size, size, 0), (-size, size, 0)],
                  [(0, 1, 2, 3)])
    # Rotated off the camera axis so the squares' edges run diagonally across the pixel grid.
    _object(scene, "Checkerboard", plane, rotation=(0, 0, math.radians(20)),
            material=_emission("Checker", checker))
    _camera(scene, (0.3, -2.0, 1.6), (math.radians(80), 0, 0), lens=35.0, clip_end=10000.0)


def zone_plate(scene, k: float = 670.0) -> None:
    """An emissive zone plate 0.5 + 0.5 sin(k r²) seen straight on by an orthographic camera.

    The local frequency k·r/π reaches the 640-px Nyquist limit at r = 0.75 (the top and bottom
    edges, 240 px from the centre), so the corners carry up to 1.7× Nyquist: aliasing shows as
    phantom ring centres whose strength depends on the pattern and the filter.
    """
    _world(scene, lambda nodes, links: (0.0, 0.0, 0.0, 1.0))

    mat = _emission("Zone plate", lambda nodes, links: scene_kit.zone_plate(nodes, links, k))
    plane = _mesh("Zone plate", [(-2, -2, 0), (2, -2, 0), (2, 2, 0), (-2, 2, 0)], [(0, 1, 2, 3)])
    _object(scene, "Zone plate", plane, material=mat)
    _camera(scene, (0, 0, 5), (0, 0, 0), ortho_scale=2.0)


def _fake_lit(name: str, colour: Vec, light: Vec = (0.4, -0.5, 0.75), ambient=0.3):
    """Emission that imitates a sunlit diffuse surface from the shading normal: shaded, noise-free."""
    def build(nodes, links):
        geo = nodes.new("ShaderNodeNewGeometry")
        dot = nodes.new("ShaderNodeVectorMath")
        dot.operation = "DOT_PRODUCT"
        links.new(geo.outputs["Normal"], dot.inputs[0])
        dot.inputs[1].default_value = _normalise(light)
        lit = math_node(nodes, links, "MAXIMUM", dot.outputs["Value"], 0.0)
        shade = math_node(nodes, links, "MULTIPLY_ADD", lit, 1.0 - ambient)
        shade.node.inputs[2].default_value = ambient
        mix = nodes.new("ShaderNodeMix")
        mix.data_type = "RGBA"
        mix.blend_type = "MULTIPLY"
        mix.inputs["Factor"].default_value = 1.0
        mix.inputs["A"].default_value = (*colour, 1.0)
        links.new(shade, mix.inputs["B"])
        return mix.outputs["Result"]
    return _emission(name, build)


def _sky_gradient(nodes, links):
    """Bright near the horizon, deeper blue overhead (ray direction z from Generated coordinates)."""
    coord = nodes.new("ShaderNodeTexCoord")
    sep = nodes.new("ShaderNodeSeparateXYZ")
    links.new(coord.outputs["Generated"], sep.inputs[0])
    ramp = nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].position = 0.0
    ramp.color_ramp.elements[0].color = (0.95, 0.97, 1.0, 1)
    ramp.color_ramp.elements[1].position = 0.6
    ramp.color_ramp.elements[1].color = (0.35, 0.55, 0.95, 1)
    links.new(sep.outputs["Z"], ramp.inputs["Fac"])
    return ramp.outputs["Color"]


def _catenary(x0: float, x1: float, y: float, z: float, sag: float, n=40) -> List[Vec]:
    xm, half = (x0 + x1) / 2, (x1 - x0) / 2
    return [(x, y, z - sag * (1 - ((x - xm) / half) ** 2)) for x in
            (x0 + (x1 - x0) * i / (n - 1) for i in range(n))]


def fence(scene) -> None:
    """A railing with thin balusters receding along a path, power lines and a lattice mast, all
    against a bright sky: sub-pixel geometry that aliases into moiré and broken lines."""
    _world(scene, _sky_gradient)
    ground = _mesh("Ground", [(-500, -500, 0), (500, -500, 0), (500, 500, 0), (-500, 500, 0)], [(0, 1, 2, 3)])
    _object(scene, "Ground", ground, material=_emission("Ground", colour=(0.16, 0.2, 0.08, 1)))

    rail = MeshBuilder()
    x = -1.2  # the railing runs along +y, left of the camera
    for i in range(41):  # posts every 2 m
        y = 2.0 * i
        rail.box((x - 0.04, y - 0.04, 0.0), (x + 0.04, y + 0.04, 1.05))
    for z in (1.0, 0.5):
        rail.box((x - 0.03, 0.0, z - 0.025), (x + 0.03, 80.0, z + 0.025))
    for i in range(400):  # balusters every 0.2 m: they converge to sub-pixel spacing with distance
        y = 0.1 + 0.2 * i
        rail.tube([(x, y, 0.0), (x, y, 1.0)], 0.008, sides=4)
    _object(scene, "Railing", rail.mesh("Railing", smooth=True), material=_fake_lit("Painted metal", (0.08, 0.09, 0.1)))

    wires = MeshBuilder()
    for j, (z, sag) in enumerate(((7.0, 0.9), (7.6, 1.0), (8.2, 1.1), (9.0, 0.6))):
        wires.tube(_catenary(-40.0, 40.0, 25.0 + 0.7 * j, z, sag), 0.012)
    mast_x, mast_y, top = 6.0, 25.0, 10.0
    legs = [(mast_x + dx, mast_y + dy) for dx, dy in ((-0.4, -0.4), (0.4, -0.4), (0.4, 0.4), (-0.4, 0.4))]
    for lx, ly in legs:
        wires.tube([(lx, ly, 0.0), (lx, ly, top)], 0.03)
    for level in range(10):  # cross-braced lattice, each brace a thin diagonal
        z0, z1 = level * top / 10, (level + 1) * top / 10
        for a in range(4):
            (ax, ay), (bx, by) = legs[a], legs[(a + 1) % 4]
            wires.tube([(ax, ay, z0), (bx, by, z1)], 0.012, sides=4)
            wires.tube([(bx, by, z0), (ax, ay, z1)], 0.012, sides=4)
    _object(scene, "Wires and mast", wires.mesh("Wires and mast", smooth=True),
            material=_fake_lit("Dark steel", (0.05, 0.05, 0.06)))
    # Eye below the rail top, so the far railing and its balusters stand against the sky.
    _camera(scene, (0.0, -3.0, 0.55), (math.radians(99), 0, math.radians(-10)), lens=28.0)


def interior(scene) -> None:
    """A path-traced room: textured walls and floor, glossy and metallic objects, an area light,
    and tiny very bright emitters (a few pixels wide or less) that make fireflies and filter ringing."""
    _world(scene, lambda nodes, links: (0.02, 0.02, 0.025, 1.0))
    c = scene.cycles
    c.diffuse_bounces, c.glossy_bounces, c.transmission_bounces = 2, 4, 2
    c.transparent_max_bounces = 4
    # Caustics from the tiny emitters off the glossy floor never converge in a reference render.
    c.caustics_reflective = False
    c.caustics_refractive = False

    def bricks(nodes, links):
        coord = nodes.new("ShaderNodeTexCoord")
        tex = nodes.new("ShaderNodeTexBrick")
        tex.inputs["Scale"].default_value = 3.0
        tex.inputs["Color1"].default_value = (0.55, 0.25, 0.15, 1)
        tex.inputs["Color2"].default_value = (0.4, 0.18, 0.1, 1)
        tex.inputs["Mortar"].default_value = (0.75, 0.72, 0.68, 1)
        # The brick texture is 2-D in x, y; the back wall lies in x, z.
        sep = nodes.new("ShaderNodeSeparateXYZ")
        swap = nodes.new("ShaderNodeCombineXYZ")
        links.new(coord.outputs["Object"], sep.inputs[0])
        links.new(sep.outputs["X"], swap.inputs["X"])
        links.new(sep.outputs["Z"], swap.inputs["Y"])
        links.new(swap.outputs[0], tex.inputs["Vector"])
        return tex.outputs["Color"]

    floor_checker = _object_checker(2.0, (0.7, 0.68, 0.62, 1), (0.08, 0.08, 0.09, 1))

    plaster = _object_noise(4.0, 6.0, (0.55, 0.6, 0.65, 1), (0.8, 0.8, 0.75, 1))

    w, d, h = 3.0, 3.0, 2.8  # half width, half depth, height
    room = [
        ("Floor", [(-w, -d, 0), (w, -d, 0), (w, d, 0), (-w, d, 0)], _principled("Tiles", roughness=0.25, build=floor_checker)),
        ("Ceiling", [(-w, -d, h), (-w, d, h), (w, d, h), (w, -d, h)], _principled("Ceiling", (0.8, 0.8, 0.8, 1), 0.8)),
        ("Back wall", [(-w, d, 0), (w, d, 0), (w, d, h), (-w, d, h)], _principled("Bricks", roughness=0.7, build=bricks)),
        ("Left wall", [(-w, -d, 0), (-w, d, 0), (-w, d, h), (-w, -d, h)], _principled("Plaster", roughness=0.6, build=plaster)),
        ("Right wall", [(w, d, 0), (w, -d, 0), (w, -d, h), (w, d, h)], _principled("Plaster right", roughness=0.6, build=plaster)),
        ("Front wall", [(w, -d, 0), (-w, -d, 0), (-w, -d, h), (w, -d, h)], _principled("Front", (0.6, 0.6, 0.6, 1), 0.8)),
    ]
    for name, verts, mat in room:
        _object(scene, name, _mesh(name, verts, [(0, 1, 2, 3)]), material=mat)

    table = MeshBuilder()
    table.box((-0.9, 0.6, 0.7), (0.9, 1.6, 0.76))
    for lx, ly in ((-0.85, 0.65), (0.8, 0.65), (-0.85, 1.5), (0.8, 1.5)):
        table.box((lx, ly, 0.0), (lx + 0.05, ly + 0.05, 0.7))
    _object(scene, "Table", table.mesh("Table"), material=_principled("Varnished wood", (0.25, 0.12, 0.05, 1), 0.15))

    _sphere(scene, "Chrome ball", (-0.35, 1.0, 0.96), 0.2, _principled("Chrome", (0.95, 0.95, 0.95, 1), 0.03, 1.0))
    _sphere(scene, "Red ball", (0.3, 1.2, 0.91), 0.15, _principled("Red lacquer", (0.6, 0.03, 0.02, 1), 0.08))
    cube = MeshBuilder()
    cube.box((-0.12, -0.12, -0.12), (0.12, 0.12, 0.12))
    _object(scene, "Black cube", cube.mesh("Black cube"), (0.55, 0.85, 0.88), (0, 0, math.radians(30)),
            _principled("Black gloss", (0.02, 0.02, 0.02, 1), 0.02))

    lamp = bpy.data.lights.new("Ceiling light", "AREA")
    lamp.energy = 60.0
    lamp.size = 0.8
    _object(scene, "Ceiling light", lamp, (0.0, 0.3, h - 0.01))
    # Tiny, very bright emitters: LEDs on the back wall and the table, a few mm wide.
    for i, (loc, colour) in enumerate((((-1.6, d - 0.02, 1.6), (1.0, 0.2, 0.1, 1)),
                                       ((-1.5, d - 0.02, 1.6), (0.2, 1.0, 0.2, 1)),
                                       ((1.4, d - 0.02, 2.0), (0.3, 0.5, 1.0, 1)),
                                       ((0.0, 0.7, 0.78), (1.0, 0.9, 0.7, 1)))):
        _sphere(scene, f"LED {i}", loc, 0.008, _emission(f"LED {i}", colour=colour, strength=3000.0), 8, 4)
    _camera(scene, (0.4, -1.3, 1.45), (math.radians(74), 0, math.radians(6)), lens=26.0)


def room_corner(scene) -> None:
    """A wide, evenly lit room (issue 19's "large easy regions"): bare matte walls, floor and
    ceiling under a big soft ceiling panel, and one detailed corner (a bookshelf of thin boards
    and small glossy objects, a wire bundle, a chrome ball) that holds almost all the noise and
    edges.  Path-traced (AgX), 2 diffuse bounces."""
    _world(scene, lambda nodes, links: (0.03, 0.03, 0.035, 1.0))
    c = scene.cycles
    c.diffuse_bounces, c.glossy_bounces, c.transmission_bounces = 2, 2, 2
    c.caustics_reflective = c.caustics_refractive = False
    w, d, h = 5.0, 4.0, 3.0
    matte = _principled("Matte white", (0.75, 0.75, 0.72, 1), 0.9)
    room = MeshBuilder()
    for quad in ([(-w, -d, 0), (w, -d, 0), (w, d, 0), (-w, d, 0)], [(-w, -d, h), (-w, d, h), (w, d, h), (w, -d, h)],
                 [(-w, d, 0), (w, d, 0), (w, d, h), (-w, d, h)], [(-w, -d, 0), (-w, d, 0), (-w, d, h), (-w, -d, h)],
                 [(w, d, 0), (w, -d, 0), (w, -d, h), (w, d, h)], [(w, -d, 0), (-w, -d, 0), (-w, -d, h), (w, -d, h)]):
        room.quad(quad)
    _object(scene, "Room", room.mesh("Room"), material=matte)
    panel = bpy.data.lights.new("Ceiling panel", "AREA")
    panel.shape, panel.size, panel.size_y, panel.energy = "RECTANGLE", 6.0, 5.0, 120.0
    _object(scene, "Ceiling panel", panel, (0.0, 0.0, h - 0.01))
    # The detailed corner, back right: a shelf of thin boards with rows of small books.
    shelf = MeshBuilder()
    x0, x1, y = 3.2, 4.9, d - 0.35
    for i in range(6):
        z = 0.3 + 0.38 * i
        shelf.box((x0, y, z), (x1, d, z + 0.02))
        for j in range(14):
            bx = x0 + 0.05 + 0.115 * j
            shelf.box((bx, y + 0.03, z + 0.02), (bx + 0.05 + 0.03 * ((i * 7 + j * 3) % 3), d - 0.02, z + 0.2 + 0.04 * ((i + j) % 4)))
    for x in (x0, x1 - 0.02):
        shelf.box((x, y, 0.0), (x + 0.02, d, 2.6))
    _object(scene, "Shelf", shelf.mesh("Shelf"), material=_principled("Lacquer", (0.5, 0.12, 0.05, 1), 0.2))
    wires = MeshBuilder()
    for i in range(8):
        wires.tube(_catenary(x0 - 0.9, x0 - 0.1, d - 0.1 - 0.05 * i, 2.4 - 0.1 * i, 0.5 + 0.05 * i), 0.006)
    _object(scene, "Wires", wires.mesh("Wires"), material=_principled("Black rubber", (0.02, 0.02, 0.02, 1), 0.4))
    _sphere(scene, "Chrome ball", (x0 - 0.5, d - 0.6, 0.35), 0.35, _principled("Chrome", (0.95, 0.95, 0.95, 1), 0.05, 1.0))
    _camera(scene, (-2.0, -3.6, 1.6), (math.radians(84), 0, math.radians(-18)), lens=18.0)


def detail(scene) -> None:
    """Fine detail under path tracing (issue 28's denoising test): a railing of thin balusters
    against a bright window, a floor of fine checker tiles, a rough textured wall, a mirror that
    shows the railing again, and a strip of small bright emitters.  Where a denoiser blurs:
    lines a pixel wide or less, texture near the pixel pitch, and the reflection of both."""
    _world(scene, lambda nodes, links: (0.35, 0.4, 0.5, 1.0))
    c = scene.cycles
    c.diffuse_bounces, c.glossy_bounces, c.transmission_bounces = 2, 3, 2
    c.caustics_reflective = c.caustics_refractive = False
    w, d, h = 3.0, 3.0, 2.6
    room = MeshBuilder()
    for quad in ([(-w, -d, h), (-w, d, h), (w, d, h), (w, -d, h)],
                 [(-w, -d, 0), (-w, d, 0), (-w, d, h), (-w, -d, h)],
                 [(w, -d, 0), (-w, -d, 0), (-w, -d, h), (w, -d, h)]):
        room.quad(quad)
    _object(scene, "Room", room.mesh("Room"), material=_principled("Matte", (0.7, 0.7, 0.68, 1), 0.9))
    _object(scene, "Floor", _mesh("Floor", [(-w, -d, 0), (w, -d, 0), (w, d, 0), (-w, d, 0)], [(0, 1, 2, 3)]),
            material=_principled("Fine tiles", roughness=0.4,
                                 build=_object_checker(24.0, (0.75, 0.72, 0.66, 1), (0.12, 0.1, 0.1, 1))))

    stone = _object_noise(40.0, 8.0, (0.15, 0.13, 0.12, 1), (0.75, 0.7, 0.62, 1))

    # The back wall has a wide window (open to the sky) behind the railing.
    wall = MeshBuilder()
    wall.quad([(-w, d, 0), (w, d, 0), (w, d, 0.9), (-w, d, 0.9)])
    wall.quad([(-w, d, 2.1), (w, d, 2.1), (w, d, h), (-w, d, h)])
    wall.quad([(-w, d, 0.9), (-1.6, d, 0.9), (-1.6, d, 2.1), (-w, d, 2.1)])
    _object(scene, "Back wall", wall.mesh("Back wall"), material=_principled("Stone", roughness=0.8, build=stone))
    rail = MeshBuilder()
    y = d - 0.4
    rail.box((-1.6, y, 0.98), (w, y + 0.02, 1.0))
    for i in range(60):
        x = -1.55 + 0.075 * i
        rail.box((x, y, 0.0), (x + 0.008, y + 0.008, 0.98))
    _object(scene, "Railing", rail.mesh("Railing"), material=_principled("Dark metal", (0.03, 0.03, 0.035, 1), 0.3, 1.0))
    mirror = MeshBuilder()
    mirror.box((w - 0.05, -1.6, 0.3), (w - 0.02, 0.9, 2.2))
    _object(scene, "Mirror", mirror.mesh("Mirror"), material=_principled("Mirror", (0.95, 0.95, 0.95, 1), 0.0, 1.0))
    lamp = bpy.data.lights.new("Ceiling light", "AREA")
    lamp.energy, lamp.size = 80.0, 1.0
    _object(scene, "Ceiling light", lamp, (0.0, 0.0, h - 0.01))
    for i in range(6):
        _sphere(scene, f"LED {i}", (-2.2 + 0.12 * i, d - 0.05, 2.3), 0.006,
                _emission(f"LED {i}", colour=(1.0, 0.85, 0.6, 1), strength=4000.0), 8, 4)
    _camera(scene, (-1.2, -2.4, 1.3), (math.radians(84), 0, math.radians(-24)), lens=24.0)


def dof_subject(scene) -> None:
    """A sharp subject in front of a far, out-of-focus background (depth of field, f/1.4): a
    textured ball and a cube at the focus distance, behind them a brick wall with small bright
    lamps that blur into large, smooth bokeh discs.  Path-traced (AgX)."""
    _world(scene, lambda nodes, links: (0.05, 0.06, 0.08, 1.0))
    c = scene.cycles
    c.diffuse_bounces, c.glossy_bounces, c.transmission_bounces = 2, 2, 2
    c.caustics_reflective = c.caustics_refractive = False

    def checker(nodes, links):
        tex = nodes.new("ShaderNodeTexChecker")
        tex.inputs["Scale"].default_value = 12.0
        tex.inputs["Color1"].default_value = (0.8, 0.75, 0.6, 1)
        tex.inputs["Color2"].default_value = (0.1, 0.1, 0.12, 1)
        return tex.outputs["Color"]

    def bricks(nodes, links):
        coord = nodes.new("ShaderNodeTexCoord")
        sep, swap = nodes.new("ShaderNodeSeparateXYZ"), nodes.new("ShaderNodeCombineXYZ")
        links.new(coord.outputs["Object"], sep.inputs[0])
        links.new(sep.outputs["X"], swap.inputs["X"])
        links.new(sep.outputs["Z"], swap.inputs["Y"])
        tex = nodes.new("ShaderNodeTexBrick")
        tex.inputs["Scale"].default_value = 1.5
        links.new(swap.outputs[0], tex.inputs["Vector"])
        return tex.outputs["Color"]

    ground = MeshBuilder()
    ground.quad([(-30, -5, 0), (30, -5, 0), (30, 30, 0), (-30, 30, 0)])
    _object(scene, "Ground", ground.mesh("Ground"), material=_principled("Ground", (0.3, 0.3, 0.3, 1), 0.7))
    wall = MeshBuilder()
    wall.quad([(-30, 25, 0), (30, 25, 0), (30, 25, 15), (-30, 25, 15)])
    _object(scene, "Wall", wall.mesh("Wall"), material=_principled("Bricks", roughness=0.8, build=bricks))
    _sphere(scene, "Ball", (-0.25, 0.0, 0.35), 0.35, _principled("Checker ball", roughness=0.3, build=checker))
    cube = MeshBuilder()
    cube.box((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2))
    _object(scene, "Cube", cube.mesh("Cube"), (0.45, 0.15, 0.2), (0, 0, math.radians(25)),
            _principled("Blue gloss", (0.05, 0.1, 0.5, 1), 0.1))
    for i in range(7):
        _sphere(scene, f"Lamp {i}", (-9.0 + 3.0 * i, 24.8, 2.5 + 1.5 * (i % 3)), 0.06,
                _emission(f"Lamp {i}", colour=(1.0, 0.8, 0.5, 1), strength=200.0), 8, 4)
    key = bpy.data.lights.new("Key", "AREA")
    key.size, key.energy = 2.0, 300.0
    _object(scene, "Key", key, (-1.5, -2.5, 3.0), (math.radians(45), 0, math.radians(-30)))
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy, sun.angle = 2.0, math.radians(5)
    _object(scene, "Sun", sun, (0, 0, 10), (math.radians(50), 0, math.radians(160)))
    cam = _camera(scene, (0.0, -3.0, 0.6), (math.radians(85), 0, 0), lens=50.0)
    cam.data.dof.use_dof = True
    cam.data.dof.focus_distance = 3.0
    cam.data.dof.aperture_fstop = 1.4


def showroom(scene) -> None:
    """The performance profile's heavier path-traced scene (issue 20): 43 objects and twenty
    materials in a dark room with a glossy checker floor and a textured back wall.  Polished,
    rough and coloured metals, clear, frosted and tinted glass at four IORs, a clear-coated cube,
    diffuse paint, and noise, wave and Voronoi textures; three area lights, two point lights, a
    dim sky and a row of faint lamps on the wall.  An 85 mm lens at f/1.4 focused on the middle
    row (4.8 m) blurs the foreground and the wall.  Path-traced (AgX), 8 bounces as the interior.

    Every light is large (area lights of 1-2.5 m, point lights of 0.15-0.2 m radius) and the
    wall lamps are faint (strength 20): no tiny, strong emitter to throw fireflies at 64 spp.
    Caustics are off, as in the interior."""
    _world(scene, _dim_sky)
    # A textured world gets an importance map; Automatic sized it so that building it took 1.2 s of
    # every 32x24 render (0.04 s with this map), and a smooth gradient needs no finer one.
    scene.world.cycles.sampling_method = "MANUAL"
    scene.world.cycles.sample_map_resolution = 256
    c = scene.cycles
    # Glass needs two transmission bounces per sphere it crosses; rays through a glass ball and
    # the tinted glass behind it need more.
    c.diffuse_bounces, c.glossy_bounces, c.transmission_bounces = 3, 4, 8
    c.transparent_max_bounces = 4
    c.caustics_reflective = c.caustics_refractive = False

    def aim(location: Vec, target: Vec) -> Vec:
        """The Euler rotation that points a light's (or camera's) -Z axis from location at target."""
        return tuple((Vector(target) - Vector(location)).to_track_quat("-Z", "Y").to_euler())

    # -- materials -----------------------------------------------------------------------------
    checker = _object_checker(4.0, (0.75, 0.72, 0.66, 1), (0.1, 0.1, 0.11, 1))

    def ramped(tex_type: str, colours, **values):
        """A procedural texture in object space through a two-colour ramp."""
        def build(nodes, links):
            coord = nodes.new("ShaderNodeTexCoord")
            tex = nodes.new(tex_type)
            for key, value in values.items():
                tex.inputs[key].default_value = value
            links.new(coord.outputs["Object"], tex.inputs["Vector"])
            ramp = nodes.new("ShaderNodeValToRGB")
            ramp.color_ramp.elements[0].color, ramp.color_ramp.elements[1].color = colours
            links.new(tex.outputs[0], ramp.inputs["Fac"])
            return ramp.outputs["Color"]
        return build

    glass = {"Transmission Weight": 1.0}
    m = {
        "tiles": _principled("Polished tiles", roughness=0.2, build=checker),
        "wall": _principled("Wave plaster", roughness=0.8, build=ramped(
            "ShaderNodeTexWave", ((0.35, 0.3, 0.28, 1), (0.6, 0.55, 0.5, 1)), Scale=1.5, Distortion=4.0)),
        "plinth": _principled("White plinth", (0.8, 0.8, 0.78, 1), 0.6),
        "charcoal": _principled("Charcoal paint", (0.12, 0.12, 0.13, 1), 0.7),
        "chrome": _principled("Chrome", (0.95, 0.95, 0.95, 1), 0.02, 1.0),
        "gold": _principled("Rough gold", (1.0, 0.72, 0.3, 1), 0.35, 1.0),
        "copper": _principled("Copper", (0.95, 0.5, 0.35, 1), 0.12, 1.0),
        "steel": _principled("Brushed steel", (0.6, 0.6, 0.62, 1), 0.3, 1.0, inputs={"Anisotropic": 0.8}),
        "glass": _principled("Clear glass", (1, 1, 1, 1), 0.0, inputs={**glass, "IOR": 1.5}),
        "frosted": _principled("Frosted glass", (0.9, 0.95, 1.0, 1), 0.25, inputs={**glass, "IOR": 1.45}),
        "water": _principled("Water glass", (0.55, 0.8, 0.9, 1), 0.02, inputs={**glass, "IOR": 1.33}),
        "amber": _principled("Amber glass", (0.9, 0.5, 0.15, 1), 0.05, inputs={**glass, "IOR": 1.6}),
        "red": _principled("Red clay", (0.55, 0.08, 0.05, 1), 0.9),
        "yellow": _principled("Yellow paint", (0.8, 0.6, 0.1, 1), 0.5),
        "rubber": _principled("Green rubber", (0.05, 0.25, 0.08, 1), 0.7),
        "coat": _principled("Blue clear coat", (0.05, 0.12, 0.5, 1), 0.4,
                            inputs={"Coat Weight": 1.0, "Coat Roughness": 0.03}),
        "black": _principled("Black gloss", (0.02, 0.02, 0.02, 1), 0.05),
        "marble": _principled("Noise marble", roughness=0.15, build=ramped(
            "ShaderNodeTexNoise", ((0.2, 0.22, 0.25, 1), (0.9, 0.9, 0.88, 1)), Scale=6.0, Detail=8.0)),
        "voronoi": _principled("Voronoi tiles", roughness=0.4, build=ramped(
            "ShaderNodeTexVoronoi", ((0.6, 0.25, 0.05, 1), (0.95, 0.8, 0.5, 1)), Scale=8.0)),
        "lamp": _emission("Wall lamp", colour=(1.0, 0.75, 0.45, 1), strength=20.0),
    }

    def ball(name, location, radius, material):
        # 48 x 24: smooth glass silhouettes, and more than 512 vertices and faces, which the
        # subpass cache's scene fingerprint hashes in bulk instead of element by element through
        # RNA (with 32 x 16 spheres, fingerprinting this scene took 1.9 s, rendering it at the
        # tests' 32x24 0.05 s).
        return _sphere(scene, name, location, radius, material, 48, 24)

    def box(name, lo, hi, material, location=(0, 0, 0), turn=0.0):
        b = MeshBuilder()
        b.box(lo, hi)
        return _object(scene, name, b.mesh(name), location, (0, 0, math.radians(turn)), material)

    # -- the room: floor, walls, ceiling -------------------------------------------------------
    box("Floor", (-8, -6, -0.01), (8, 8, 0.0), m["tiles"])
    box("Wall", (-8, 7.0, 0.0), (8, 7.2, 4.0), m["wall"])
    # Out of frame: a ceiling and side walls keep diffuse paths bouncing, as in a room (they
    # took the CPU time of a 160x120, 16 spp render from 0.89x the interior's to 1.08x); the
    # front, behind the camera, stays open to the sky.
    box("Ceiling", (-3.2, -6, 3.4), (3.2, 7.0, 3.5), m["charcoal"])
    box("Left wall", (-3.3, -6, 0.0), (-3.2, 7.0, 3.5), m["charcoal"])
    box("Right wall", (3.2, -6, 0.0), (3.3, 7.0, 3.5), m["charcoal"])
    # Faint lamps along the wall, bokeh discs behind the focus plane.  Instances of one mesh, as
    # are the columns below: the fingerprint hashes a shared mesh once (small meshes are walked
    # element by element, 0.045 s each).
    lamp = _sphere(scene, "Wall lamp 0", (-2.4, 6.95, 0.5), 0.04, m["lamp"], 12, 6).data
    lamp.name = "Wall lamp"
    for i in range(1, 7):
        _object(scene, f"Wall lamp {i}", lamp, (-2.4 + 0.8 * i, 6.95, 0.5 + 0.25 * (i % 2)))

    # -- the middle row, in focus (4.8 m from the camera) -----------------------------------------
    box("Plinth", (-0.2, -0.2, 0.0), (0.2, 0.2, 0.1), m["plinth"])
    focus = ball("Glass ball", (0.0, 0.0, 0.26), 0.16, m["glass"])
    ball("Chrome ball", (-0.72, 0.05, 0.14), 0.14, m["chrome"])
    ball("Gold ball", (-0.38, -0.08, 0.12), 0.12, m["gold"])
    ball("Clay ball", (0.38, -0.05, 0.12), 0.12, m["red"])
    box("Coated cube", (-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), m["coat"], (0.7, 0.05, 0.0), 30)
    _cylinder(scene, "Frosted cylinder", (-0.5, 0.35, 0.0), 0.08, 0.35, m["frosted"])
    _cylinder(scene, "Amber cylinder", (0.5, 0.35, 0.0), 0.06, 0.25, m["amber"])
    _torus(scene, "Copper ring", (0.2, 0.3, 0.03), 0.12, 0.03, m["copper"])
    box("Marble block", (-0.12, -0.08, 0.0), (0.12, 0.08, 0.12), m["marble"], (-0.15, 0.4, 0.0), -15)

    # -- the foreground, out of focus (3.4-3.7 m) -----------------------------------------------
    _torus(scene, "Glass ring", (-0.35, -1.3, 0.1), 0.08, 0.02, m["glass"], rotation=(math.radians(90), 0, 0.4))
    ball("Copper bead", (0.3, -1.4, 0.05), 0.05, m["copper"])
    snake = MeshBuilder()
    snake.tube([(0.05 + 0.06 * i, -1.1 + 0.04 * math.sin(i), 0.015) for i in range(8)], 0.015, sides=8)
    _object(scene, "Rubber tube", snake.mesh("Rubber tube", smooth=True), material=m["rubber"])

    # -- the background, out of focus (6-12 m) -------------------------------------------------
    column = _cylinder(scene, "Column 0", (-1.3, 2.8, 0.0), 0.1, 1.3, m["marble"]).data
    column.name = "Column"
    for i, (x, mat) in enumerate(((-1.3, "marble"), (-0.5, "steel"), (0.5, "black"), (1.3, "steel"))):
        obj = scene.objects[f"Column {i}"] if i == 0 else _object(scene, f"Column {i}", column, (x, 2.8, 0.0))
        obj.material_slots[0].link = "OBJECT"  # one mesh, a material per column
        obj.material_slots[0].material = m[mat]
    ball("Big copper ball", (-1.4, 4.6, 0.35), 0.35, m["copper"])
    ball("Water ball", (0.1, 4.0, 0.3), 0.3, m["water"])
    ball("Yellow ball", (1.1, 4.8, 0.4), 0.4, m["yellow"])
    spring = MeshBuilder()
    spring.tube([(0.12 * math.cos(t / 6), 0.12 * math.sin(t / 6), 0.02 + 0.008 * t) for t in range(96)], 0.015)
    _object(scene, "Copper spring", spring.mesh("Copper spring", smooth=True), (0.95, 1.8, 0.0), material=m["copper"])
    box("Crate", (-0.2, -0.2, 0.0), (0.2, 0.2, 0.4), m["voronoi"], (-1.1, 1.8, 0.0), 20)
    box("Crate lid", (-0.15, -0.15, 0.4), (0.15, 0.15, 0.6), m["black"], (-1.1, 1.8, 0.0), 35)
    box("Glass pane", (-0.25, -0.01, 0.0), (0.25, 0.01, 0.7), m["frosted"], (-0.5, 1.5, 0.0), 25)
    box("Step", (-2.0, -0.3, 0.0), (2.0, 0.3, 0.15), m["plinth"], (0.0, 6.4, 0.0))

    # -- lights ----------------------------------------------------------------------------------
    def light(name, kind, location, energy, colour=(1, 1, 1), target=(0, 0, 0.2), **settings):
        data = bpy.data.lights.new(name, kind)
        data.energy, data.color = energy, colour
        for key, value in settings.items():
            setattr(data, key, value)
        return _object(scene, name, data, location, aim(location, target))

    light("Key", "AREA", (-2.0, -2.0, 2.8), 150.0, (1.0, 0.95, 0.9), shape="RECTANGLE", size=1.5, size_y=1.0)
    light("Fill", "AREA", (3.0, -1.0, 2.0), 60.0, (0.8, 0.9, 1.0), shape="DISK", size=2.5)
    light("Rim", "AREA", (0.0, 5.5, 3.2), 250.0, target=(0, 1.0, 0.0), shape="SQUARE", size=2.0)
    light("Warm point", "POINT", (-1.6, 2.2, 1.6), 80.0, (1.0, 0.6, 0.3), shadow_soft_size=0.2)
    light("Cool point", "POINT", (1.7, 3.6, 1.2), 80.0, (0.4, 0.7, 1.0), shadow_soft_size=0.15)

    # -- camera: the glass ball on its plinth in focus --------------------------------------------
    cam = _camera(scene, (0.0, -4.8, 0.8), (math.radians(83), 0, 0), lens=85.0)
    # From the rotation, not matrix_world: a new object's matrix is stale until the depsgraph updates.
    forward = cam.rotation_euler.to_matrix() @ Vector((0.0, 0.0, -1.0))
    cam.data.dof.use_dof = True
    # Cycles focuses on a plane: the focus distance is measured along the view axis.
    cam.data.dof.focus_distance = (Vector(focus.location) - cam.location).dot(forward)
    cam.data.dof.aperture_fstop = 1.4


def _dim_sky(nodes, links):
    """A dim sky for the showroom's world light: a little brighter at the horizon than overhead."""
    coord = nodes.new("ShaderNodeTexCoord")
    sep = nodes.new("ShaderNodeSeparateXYZ")
    links.new(coord.outputs["Generated"], sep.inputs[0])
    ramp = nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].color = (0.12, 0.12, 0.14, 1)
    ramp.color_ramp.elements[1].position = 0.8
    ramp.color_ramp.elements[1].color = (0.03, 0.04, 0.08, 1)
    links.new(sep.outputs["Z"], ramp.inputs["Fac"])
    return ramp.outputs["Color"]


def _cylinder(scene, name: str, base: Vec, radius: float, height: float, material, segments=24):
    """A closed upright cylinder standing on ``base``; the caps have their own vertices, so
    smooth shading rounds the side and leaves the caps flat."""
    ring = [(radius * math.cos(2 * math.pi * j / segments), radius * math.sin(2 * math.pi * j / segments))
            for j in range(segments)]
    verts = [(x, y, z) for z in (0.0, height) for x, y in ring]  # the side
    verts += [(x, y, z) for z in (0.0, height) for x, y in ring]  # the caps
    faces = [(j, (j + 1) % segments, segments + (j + 1) % segments, segments + j) for j in range(segments)]
    faces.append(tuple(reversed(range(2 * segments, 3 * segments))))  # bottom faces down
    faces.append(tuple(range(3 * segments, 4 * segments)))
    return _object(scene, name, _mesh(name, verts, faces, smooth=True), base, material=material)


def _torus(scene, name: str, location: Vec, major: float, minor: float, material, rotation: Vec = (0, 0, 0),
           segments=48, sides=12):
    """A closed torus around the local z axis (no seam, unlike a tube along a closed polyline)."""
    verts = []
    for i in range(segments):
        u = 2 * math.pi * i / segments
        for j in range(sides):
            v = 2 * math.pi * j / sides
            r = major + minor * math.cos(v)
            verts.append((r * math.cos(u), r * math.sin(u), minor * math.sin(v)))
    faces = [(i * sides + j, ((i + 1) % segments) * sides + j, ((i + 1) % segments) * sides + (j + 1) % sides,
              i * sides + (j + 1) % sides) for i in range(segments) for j in range(sides)]
    return _object(scene, name, _mesh(name, verts, faces, smooth=True), location, rotation, material)


def _sphere(scene, name: str, location: Vec, radius: float, material, segments=32, rings=16):
    verts = [(0.0, 0.0, radius)]
    for i in range(1, rings):
        t = math.pi * i / rings
        for j in range(segments):
            p = 2 * math.pi * j / segments
            verts.append((radius * math.sin(t) * math.cos(p), radius * math.sin(t) * math.sin(p), radius * math.cos(t)))
    verts.append((0.0, 0.0, -radius))
    faces = [(0, 1 + j, 1 + (j + 1) % segments) for j in range(segments)]
    for i in range(rings - 2):
        a, b = 1 + i * segments, 1 + (i + 1) * segments
        faces += [(a + j, b + j, b + (j + 1) % segments, a + (j + 1) % segments) for j in range(segments)]
    last = len(verts) - 1
    a = 1 + (rings - 2) * segments
    faces += [(a + (j + 1) % segments, a + j, last) for j in range(segments)]
    return _object(scene, name, _mesh(name, verts, faces, smooth=True), location, material=material)


def text(scene) -> None:
    """High-contrast text and UI-like edges, white on black and black on white, seen straight on."""
    _world(scene, lambda nodes, links: (0.0, 0.0, 0.0, 1.0))
    white = _emission("White", colour=(1, 1, 1, 1))
    black = _emission("Black", colour=(0, 0, 0, 1))

    def label(name, body, location, size, material, rotation=0.0):
        curve = bpy.data.curves.new(name, "FONT")
        curve.body = body
        curve.size = size
        curve.space_line = 1.1
        curve.align_x = "LEFT"
        return _object(scene, name, curve, location, (0, 0, rotation), material)

    # Left half: white on black, large to small, one line slightly rotated off the pixel grid.
    label("Title", "Custom Sampling", (-3.8, 2.2, 0.01), 0.55, white)
    label("Body", "The quick brown fox jumps\nover the lazy dog 0123456789\nAaBbCcGgQqRrSs @#%&", (-3.8, 1.3, 0.01), 0.22, white)
    label("Small", "tiny type: il1| IIll11 ,.;:\"'`", (-3.8, 0.2, 0.01), 0.13, white)
    label("Rotated", "Rotated 3 degrees: WWW MMM", (-3.8, -0.5, 0.01), 0.2, white, math.radians(3))

    # Right half: a light "dialog" with dark text, thin borders, check boxes and a slider.
    panel = MeshBuilder()
    panel.quad([(0.4, -2.6, 0.0), (3.8, -2.6, 0.0), (3.8, 2.6, 0.0), (0.4, 2.6, 0.0)])
    _object(scene, "Dialog", panel.mesh("Dialog"), material=white)
    ui = MeshBuilder()
    ui.frame_2d(0.6, -2.4, 3.6, 2.4, 0.02, 0.01)  # about 1.6 px at 640x480
    for i in range(4):
        y = 1.2 - 0.55 * i
        ui.frame_2d(0.8, y, 1.05, y + 0.25, 0.015, 0.01)
        if i % 2 == 0:  # a tick mark in every other check box
            ui.quad([(0.86, y + 0.06, 0.01), (0.99, y + 0.06, 0.01), (0.99, y + 0.19, 0.01), (0.86, y + 0.19, 0.01)])
    ui.quad([(0.8, -1.3, 0.01), (3.4, -1.3, 0.01), (3.4, -1.27, 0.01), (0.8, -1.27, 0.01)])  # slider track
    ui.frame_2d(2.0, -1.45, 2.15, -1.12, 0.015, 0.01)  # slider handle
    ui.frame_2d(0.8, -2.2, 2.0, -1.75, 0.02, 0.01)  # buttons
    ui.frame_2d(2.2, -2.2, 3.4, -1.75, 0.02, 0.01)
    for i in range(12):  # ~1 px hairlines 17.1 px apart at 640x480: each next one 0.1 px further off-grid
        x = 0.8 + 0.21375 * i
        ui.quad([(x, 1.55, 0.01), (x + 0.012, 1.55, 0.01), (x + 0.012, 1.95, 0.01), (x, 1.95, 0.01)])
    _object(scene, "Widgets", ui.mesh("Widgets"), material=black)
    label("Dialog title", "Sampling options", (0.8, 2.05, 0.02), 0.2, black)
    for i, word in enumerate(("Best candidate", "Poisson disk", "Jittered", "Halton")):
        label(f"Option {i}", word, (1.2, 1.25 - 0.55 * i, 0.02), 0.18, black)
    label("Slider label", "Filter radius 1.5 px", (0.8, -1.05, 0.02), 0.14, black)
    label("OK", "Render", (1.05, -2.08, 0.02), 0.2, black)
    label("Cancel", "Cancel", (2.45, -2.08, 0.02), 0.2, black)
    _camera(scene, (0, 0, 5), (0, 0, 0), ortho_scale=8.0)


# name -> (builder, default samples, view transform, max bounces)
SCENES: Dict[str, Tuple[Callable, int, str, int]] = {
    "checker_horizon": (checker_horizon, 16, "Standard", 0),
    "zone_plate": (zone_plate, 16, "Standard", 0),
    "fence": (fence, 16, "Standard", 0),
    "interior": (interior, 128, "AgX", 8),
    "text": (text, 16, "Standard", 0),
    # Path-traced scenes for adaptive sampling (scripts/bench_adaptive.py, issue 19).
    "room_corner": (room_corner, 128, "AgX", 4),
    "dof_subject": (dof_subject, 128, "AgX", 4),
    # The performance profile's heavier path-traced scene (issue 20): 8 bounces as the interior.
    "showroom": (showroom, 128, "AgX", 8),
    # Thin lines, fine texture and a mirror under path tracing (scripts/bench_denoise.py, issue 28).
    "detail": (detail, 128, "AgX", 6),
}


def build(name: str, resolution: Optional[Tuple[int, int]] = None, samples: Optional[int] = None):
    """Replace the open file with scene ``name`` and return it (in-process; nothing is saved)."""
    if name not in SCENES:
        raise ValueError(f"{name!r} is not a scene; choose one of {sorted(SCENES)}")
    builder, default_samples, view, bounces = SCENES[name]
    scene = _reset(name, samples or default_samples, view, bounces)
    builder(scene)
    if resolution is not None:
        scene.render.resolution_x, scene.render.resolution_y = resolution
    bpy.context.view_layer.update()
    return scene


def save(name: str, out_dir: Path) -> Path:
    build(name)
    path = out_dir.resolve() / f"{name}.blend"
    scene_kit.save_blend(path)  # nothing to remap: the scenes use no image files
    return path


# -- command line -----------------------------------------------------------------------------
def parse_only(text: Optional[str]) -> List[str]:
    """--only's scene names (all when it is not given)."""
    return cli.parse_names(text, SCENES, "scene", "--only") if text else list(SCENES)


@kit.cli.user_errors("make_scenes.py")
def main(argv: Optional[Iterable[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="make_scenes.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="blend", help="folder for the .blend files (default blend/)")
    parser.add_argument("--only", metavar="NAME[,NAME]", help=f"build only these, from {sorted(SCENES)}")
    args = parser.parse_args(cli.script_argv(argv))
    names = parse_only(args.only)
    out = scene_kit.out_folder(args.out)
    for name in names:
        scene_kit.wrote(save(name, out))
    return 0


if __name__ == "__main__":
    kit.cli.main_exit(main)
