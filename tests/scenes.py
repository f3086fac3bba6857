"""Tiny real Cycles scenes built in-process for the renderer tests (no files needed)."""
from __future__ import annotations

import sys
from pathlib import Path

import bpy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import scene_kit  # noqa: E402

OFFSET = 50.0  # keeps the coordinate-valued emission positive


def reset():
    return scene_kit.reset()


def coordinate_scene(width=40, height=24, ortho_scale=8.0):
    """Orthographic camera over a plane whose emission is (x + 50, y + 50, 0) in world units.

    A point sample's value is its own world position, so sampled positions can be checked
    against the analytic raster mapping to far below a pixel.
    """
    scene = reset()
    scene.render.resolution_x, scene.render.resolution_y = width, height

    def build(nt, emit):
        coord = nt.nodes.new("ShaderNodeTexCoord")
        sep = nt.nodes.new("ShaderNodeSeparateXYZ")
        add_x = nt.nodes.new("ShaderNodeMath")
        add_y = nt.nodes.new("ShaderNodeMath")
        comb = nt.nodes.new("ShaderNodeCombineXYZ")
        for node in (add_x, add_y):
            node.operation = "ADD"
            node.inputs[1].default_value = OFFSET
        nt.links.new(coord.outputs["Object"], sep.inputs[0])
        nt.links.new(sep.outputs["X"], add_x.inputs[0])
        nt.links.new(sep.outputs["Y"], add_y.inputs[0])
        nt.links.new(add_x.outputs[0], comb.inputs["X"])
        nt.links.new(add_y.outputs[0], comb.inputs["Y"])
        nt.links.new(comb.outputs[0], emit.inputs["Color"])

    scene_kit.plane(200.0, scene_kit.emission("Coordinates", build=build))
    scene_kit.ortho_camera(scene, ortho_scale)
    return scene


def checker_scene(width=32, height=24, ortho_scale=6.0, checker_scale=1.3):
    """Orthographic view of an emissive checkerboard rotated off the pixel grid (sharp edges)."""
    scene = reset()
    scene.render.resolution_x, scene.render.resolution_y = width, height

    def build(nt, emit):
        coord = nt.nodes.new("ShaderNodeTexCoord")
        checker = nt.nodes.new("ShaderNodeTexChecker")
        checker.inputs["Scale"].default_value = checker_scale
        checker.inputs["Color1"].default_value = (1, 1, 1, 1)
        checker.inputs["Color2"].default_value = (0, 0, 0, 1)
        nt.links.new(coord.outputs["Object"], checker.inputs["Vector"])
        nt.links.new(checker.outputs["Color"], emit.inputs["Color"])

    plane = scene_kit.plane(20.0, scene_kit.emission("Checker", build=build))
    plane.rotation_euler = (0, 0, 0.37)
    scene_kit.ortho_camera(scene, ortho_scale)
    return scene


def lit_scene(width=32, height=24):
    """A small path-traced scene (diffuse + glossy, area light) with real Monte Carlo noise."""
    scene = reset()
    scene.render.resolution_x, scene.render.resolution_y = width, height
    bpy.ops.mesh.primitive_plane_add(size=10)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1, location=(0, 0, 1), segments=16, ring_count=8)
    sphere = bpy.context.active_object
    mat = bpy.data.materials.new("Glossy")
    if mat.node_tree is None:  # Blender < 5.0 creates materials without nodes
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Roughness"].default_value = 0.2
    sphere.data.materials.append(mat)
    light = bpy.data.lights.new("Area", "AREA")
    light.energy = 500
    light_obj = bpy.data.objects.new("Area", light)
    light_obj.location = (2, -2, 4)
    scene.collection.objects.link(light_obj)
    cam_data = bpy.data.cameras.new("Camera")
    cam = bpy.data.objects.new("Camera", cam_data)
    cam.location = (0, -6, 3)
    cam.rotation_euler = (1.15, 0, 0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return scene


def saved_scene(path, make, width=32, height=24, frame_end=None, animated_seed=False):
    """``make(width, height)`` (one of the builders above) saved as ``path``; frames up to
    ``frame_end`` when given; ``animated_seed``: Cycles' seed changes per frame (frames differ,
    so an entry mixed up between them shows).  Returns the path, for the command-line tests'
    fixtures."""
    import bpy

    scene = make(width, height)
    if animated_seed:
        scene.cycles.use_animated_seed = True
    if frame_end is not None:
        scene.frame_end = frame_end
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path
