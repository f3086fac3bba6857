"""Small scene-building steps shared by the in-process test scenes (tests/scenes.py), the stress
renders (scripts/stress_render.py) and the scene scripts (make_scenes.py, make_adaptive_scene.py):
an empty Cycles scene, node trees, emission materials, planes, an orthographic camera, and
saving.  Needs bpy."""
from __future__ import annotations

from pathlib import Path

import bpy


def reset(width=None, height=None, percentage: int = 100):
    """Factory settings with no objects; Cycles on the CPU, 1 sample, Standard view."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    if width is not None:
        scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = percentage
    scene.cycles.samples = 1
    scene.cycles.sampling_pattern = "TABULATED_SOBOL"  # 5.0.1's default; 4.2, 4.5, 5.2: blue noise
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    return scene


def cycles_scene(name: str, resolution, samples: int, view_transform: str = "Standard", max_bounces: int = 0):
    """The committed scenes' start: factory settings with no objects, Cycles on the CPU with
    ``samples`` fixed per pixel, persistent data, no denoising, frame 1."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.name = name
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y = resolution
    r.resolution_percentage = 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = False
    r.use_persistent_data = True
    c = scene.cycles
    c.device = "CPU"
    c.samples = samples
    c.preview_samples = min(samples, 16)
    c.use_adaptive_sampling = False  # every pixel gets the same samples: fair comparisons
    c.use_denoising = False
    c.use_preview_denoising = False
    c.seed = 0
    # Pinned: a fresh scene's default is Tabulated Sobol in bpy 5.0.1 but Automatic (blue noise)
    # in 4.2, 4.5 and 5.2, so the same script would otherwise save other noise per version.
    c.sampling_pattern = "TABULATED_SOBOL"
    c.max_bounces = max_bounces
    for layer in scene.view_layers:
        layer.cycles.use_denoising = False
    scene.view_settings.view_transform = view_transform
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.frame_start = scene.frame_end = scene.frame_current = 1
    return scene


def node_tree(block):
    """A material's or world's node tree.  Blender 5.0 gives new ones a tree; older versions need
    use_nodes (deprecated in 5.0, hence not set when the tree is already there)."""
    if block.node_tree is None:
        block.use_nodes = True
    return block.node_tree


def emission(name, colour=(1, 1, 1, 1), strength=1.0, build=None):
    """An emission material: camera rays end on it, so it renders with no path-tracing noise.
    ``build(node_tree, emission_node)`` may wire its inputs."""
    mat = bpy.data.materials.new(name)
    nt = node_tree(mat)
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    emit = nt.nodes.new("ShaderNodeEmission")
    emit.inputs["Color"].default_value = colour
    emit.inputs["Strength"].default_value = strength
    if build is not None:
        build(nt, emit)
    nt.links.new(emit.outputs["Emission"], out.inputs["Surface"])
    return mat


def plane(size, material, location=(0, 0, 0), rotation=(0, 0, 0)):
    bpy.ops.mesh.primitive_plane_add(size=size, location=location, rotation=rotation)
    obj = bpy.context.active_object
    obj.data.materials.append(material)
    return obj


def ortho_camera(scene, scale, height: float = 10.0):
    """The active camera: orthographic, ``scale`` world units across, looking down from z."""
    data = bpy.data.cameras.new("Camera")
    data.type = "ORTHO"
    data.ortho_scale = scale
    cam = bpy.data.objects.new("Camera", data)
    cam.location = (0, 0, height)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return cam


def math_node(nodes, links, op: str, *operands):
    """A Math node's output; each operand is a socket or a number (None leaves the input)."""
    node = nodes.new("ShaderNodeMath")
    node.operation = op
    for i, v in enumerate(operands):
        if v is None:
            continue
        if isinstance(v, (int, float)):
            node.inputs[i].default_value = v
        else:
            links.new(v, node.inputs[i])
    return node.outputs[0]


def zone_plate(nodes, links, k: float):
    """The socket of 0.5 + 0.5 sin(k r^2), r the distance from the object's origin."""
    coord = nodes.new("ShaderNodeTexCoord")
    r2 = nodes.new("ShaderNodeVectorMath")
    r2.operation = "DOT_PRODUCT"
    links.new(coord.outputs["Object"], r2.inputs[0])
    links.new(coord.outputs["Object"], r2.inputs[1])
    wave = math_node(nodes, links, "SINE", math_node(nodes, links, "MULTIPLY", r2.outputs["Value"], k))
    return math_node(nodes, links, "MULTIPLY_ADD", wave, 0.5, 0.5)


def colour_from(build):
    """An ``emission`` build step from ``build(nodes, links)``, which returns the colour socket."""
    if build is None:
        return None
    return lambda nt, emit: nt.links.new(build(nt.nodes, nt.links), emit.inputs["Color"])


def out_folder(value: str) -> Path:
    """The --out folder of a scene script, created; ValueError naming it if it is a file."""
    out = Path(value)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {value!r} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    return out


def wrote(path: Path) -> None:
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB)", flush=True)


def save_blend(path) -> None:
    """Save the open file as a committed scene: compressed (far below 1 MB) and with no
    ``.blend1`` backup left beside it."""
    bpy.context.preferences.filepaths.save_version = 0
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True, check_existing=False)
