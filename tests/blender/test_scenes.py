"""The comparison scenes of scripts/make_scenes.py: deterministic, committed, small, and renderable."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

import make_scenes  # noqa: E402
from mathutils import Vector  # noqa: E402  (bpy's)
from addon.blender.scene_fingerprint import scene_fingerprint  # noqa: E402
from addon.core import exr_io  # noqa: E402

BLEND = ROOT / "blend"
NAMES = sorted(make_scenes.SCENES)
EMISSION_ONLY = ["checker_horizon", "fence", "text", "zone_plate"]
TINY = (32, 24)


def render(scene, path, samples=1, seed=0, point=True):
    """A native Cycles render read back from EXR (rows top-down).  ``point`` narrows the pixel
    filter so every sample lands (to 0.0025 px) where Cycles puts it, with sample 0 at the centre."""
    c, r = scene.cycles, scene.render
    c.samples, c.seed = samples, seed
    if point:
        c.pixel_filter_type, c.filter_width = "GAUSSIAN", 0.01
    im = r.image_settings
    if hasattr(im, "media_type"):  # Blender 5.0+
        im.media_type = "IMAGE"
    im.file_format, im.color_depth, im.exr_codec, im.color_mode = "OPEN_EXR", "32", "NONE", "RGBA"
    r.use_file_extension = False
    r.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return exr_io.read_exr(path)[0]


def open_blend(name):
    bpy.ops.wm.open_mainfile(filepath=str(BLEND / f"{name}.blend"))
    return bpy.context.scene


# -- the committed files -------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_committed_blend_is_small_and_matches_the_script(name, tmp_path):
    path = BLEND / f"{name}.blend"
    assert path.is_file(), f"run: python scripts/make_scenes.py --out blend/ --only {name}"
    assert path.stat().st_size < 1 << 20
    scene = make_scenes.build(name)
    built = scene_fingerprint(scene)
    scene.render.resolution_x, scene.render.resolution_y = TINY
    built_pixels = render(scene, tmp_path / "built.exr", samples=2, point=False)
    opened = open_blend(name)
    if tuple(bpy.data.version[:2]) == tuple(bpy.app.version_file[:2]):
        assert scene_fingerprint(opened) == built, (
            f"blend/{name}.blend is stale; regenerate it with scripts/make_scenes.py")
    # Saved by another Blender (bpy 4.2, README "Supported Blender versions"): its versioning
    # gives some unrelated settings other values, so the file must render what the script builds.
    opened.render.resolution_x, opened.render.resolution_y = TINY
    assert np.array_equal(render(opened, tmp_path / "opened.exr", samples=2, point=False), built_pixels), (
        f"blend/{name}.blend is stale; regenerate it with scripts/make_scenes.py under bpy 4.2")


@pytest.mark.parametrize("name", NAMES)
def test_scene_opens_and_renders_at_tiny_resolution(name, tmp_path):
    scene = open_blend(name)
    r, c = scene.render, scene.cycles
    assert (r.engine, c.device, c.use_denoising, r.film_transparent) == ("CYCLES", "CPU", False, False)
    assert not any(layer.cycles.use_denoising for layer in scene.view_layers)
    assert scene.view_settings.view_transform == make_scenes.SCENES[name][2]  # AgX for the path-traced ones
    assert (r.resolution_x, r.resolution_y, r.resolution_percentage) == (*make_scenes.DEFAULT_RESOLUTION, 100)
    assert scene.camera is not None and scene.camera.data.type in ("PERSP", "ORTHO")
    r.resolution_x, r.resolution_y = TINY
    pixels = render(scene, tmp_path / "tiny.exr", samples=2, point=False)
    assert pixels.shape == (TINY[1], TINY[0], 4)
    assert np.isfinite(pixels).all()
    assert np.all(pixels[..., 3] == 1.0)  # film is opaque: the sky/background is part of the image
    assert pixels[..., :3].std() > 0.05  # not blank


# -- determinism ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_building_twice_gives_the_same_scene_and_pixels(name, tmp_path):
    first = make_scenes.build(name, TINY, samples=2)
    fp1, px1 = scene_fingerprint(first), render(first, tmp_path / "a.exr", samples=2)
    second = make_scenes.build(name, TINY, samples=2)
    fp2, px2 = scene_fingerprint(second), render(second, tmp_path / "b.exr", samples=2)
    assert fp1 == fp2
    np.testing.assert_array_equal(px1, px2)


def test_build_rejects_an_unknown_scene_by_name():
    with pytest.raises(ValueError, match="'nope' is not a scene; choose one of"):
        make_scenes.build("nope")


# -- what each scene is for ----------------------------------------------------------------
@pytest.mark.parametrize("name", EMISSION_ONLY)
def test_emission_only_scenes_have_nothing_to_path_trace(name):
    """Camera rays end on emitters or the world: aliasing with no Monte Carlo noise."""
    scene = make_scenes.build(name, TINY)
    assert not [o for o in scene.objects if o.type == "LIGHT"]
    for mat in bpy.data.materials:
        out = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
        assert [link.from_node.bl_idname for link in out.inputs["Surface"].links] == ["ShaderNodeEmission"]
    assert scene.cycles.max_bounces == 0


@pytest.mark.parametrize("name, noisy", [("checker_horizon", False), ("fence", False), ("text", False),
                                         ("interior", True)])
def test_only_the_interior_changes_with_the_cycles_seed(name, noisy, tmp_path):
    # Point filter: the sample positions barely move with the seed, so only light paths change.
    scene = make_scenes.build(name, TINY)
    a = render(scene, tmp_path / "a.exr", samples=4, seed=0)
    b = render(scene, tmp_path / "b.exr", samples=4, seed=1)
    same = (np.abs(a - b).max(axis=-1) < 1e-4).mean()
    assert same < 0.1 if noisy else same > 0.9


def test_zone_plate_is_the_analytic_sin_of_r_squared(tmp_path):
    w, h = 64, 48
    scene = make_scenes.build("zone_plate", (w, h))
    pixels = render(scene, tmp_path / "zp.exr", samples=1)  # sample 0 sits on the pixel centre
    scale = scene.camera.data.ortho_scale / max(w, h)  # world units per pixel
    x = (np.arange(w) + 0.5 - w / 2) * scale
    y = (h / 2 - np.arange(h) - 0.5) * scale  # rows are top-down
    r2 = x[None, :] ** 2 + y[:, None] ** 2
    expected = 0.5 + 0.5 * np.sin(670.0 * r2)
    np.testing.assert_allclose(pixels[..., 0], expected, atol=2e-3)


def test_checker_horizon_shows_sky_above_and_both_squares_below(tmp_path):
    scene = make_scenes.build("checker_horizon", (48, 36))
    pixels = render(scene, tmp_path / "ch.exr", samples=1)
    np.testing.assert_allclose(pixels[0, :, :3], np.broadcast_to([0.55, 0.7, 0.95], (48, 3)), atol=1e-5)
    bottom = pixels[-8:, :, 0]
    assert (bottom > 0.85).mean() > 0.2 and (bottom < 0.05).mean() > 0.2


def test_text_is_pure_black_and_white(tmp_path):
    scene = make_scenes.build("text", (96, 72))
    pixels = render(scene, tmp_path / "text.exr", samples=1)[..., :3]
    assert np.isin(pixels, (0.0, 1.0)).all()  # point samples of black and white emitters
    assert 0.2 < pixels.mean() < 0.8


def test_fence_wires_cross_a_bright_sky(tmp_path):
    scene = make_scenes.build("fence", (96, 72))
    pixels = render(scene, tmp_path / "fence.exr", samples=1)
    sky = pixels[: 72 // 2, :, :3].mean(axis=-1)  # the upper half is sky crossed by wires and mast
    assert np.median(sky) > 0.5
    assert (sky < 0.2).sum() >= 10  # dark wire pixels against it


def test_interior_has_glossy_objects_and_tiny_bright_emitters():
    scene = make_scenes.build("interior")
    glossy = [m for m in bpy.data.materials if "Principled BSDF" in m.node_tree.nodes
              and m.node_tree.nodes["Principled BSDF"].inputs["Roughness"].default_value < 0.1]
    assert len(glossy) >= 3
    leds = [o for o in scene.objects if o.name.startswith("LED")]
    assert len(leds) >= 3
    for led in leds:  # about 1.5 px wide at 640x480 from the camera
        assert max(led.dimensions) < 0.02
        strength = led.active_material.node_tree.nodes["Emission"].inputs["Strength"].default_value
        assert strength >= 1000
    assert [o.type for o in scene.objects].count("LIGHT") >= 1


def test_detail_has_thin_lines_fine_texture_a_mirror_and_small_emitters(tmp_path):
    """What a denoiser blurs (issue 28): balusters under a pixel wide, floor tiles near the pixel
    pitch, a mirror that shows them again, and small bright emitters, under path tracing."""
    scene = make_scenes.build("detail", (160, 120))
    railing = scene.objects["Railing"]
    assert len(railing.data.polygons) > 300  # 60 balusters and the rail
    mirror = scene.objects["Mirror"].active_material.node_tree.nodes["Principled BSDF"]
    assert mirror.inputs["Metallic"].default_value == 1.0 and mirror.inputs["Roughness"].default_value == 0.0
    floor = scene.objects["Floor"].active_material.node_tree.nodes
    assert next(n for n in floor if n.bl_idname == "ShaderNodeTexChecker").inputs["Scale"].default_value >= 20
    assert len([o for o in scene.objects if o.name.startswith("LED")]) >= 4
    a = render(scene, tmp_path / "a.exr", samples=4, seed=0)
    b = render(scene, tmp_path / "b.exr", samples=4, seed=1)
    assert (np.abs(a - b).max(axis=-1) > 1e-3).mean() > 0.5  # Monte Carlo noise over most of it


def test_showroom_is_heavy_glossy_transmissive_and_out_of_focus_behind():
    """Issue 20's heavier scene: dozens of objects, a dozen+ materials (glass at several IORs,
    metals, a clear coat, textures), area, point and world light, depth of field."""
    scene = make_scenes.build("showroom")
    kinds = [o.type for o in scene.objects]
    assert kinds.count("MESH") >= 30
    lights = {o.data.type for o in scene.objects if o.type == "LIGHT"}
    assert {"AREA", "POINT"} <= lights
    assert scene.world is not None
    bsdfs = [m.node_tree.nodes["Principled BSDF"] for m in bpy.data.materials if "Principled BSDF" in m.node_tree.nodes]
    assert len(bsdfs) >= 12
    glass = {round(b.inputs["IOR"].default_value, 2) for b in bsdfs if b.inputs["Transmission Weight"].default_value == 1}
    assert len(glass) >= 3
    assert sum(b.inputs["Metallic"].default_value == 1 for b in bsdfs) >= 3
    assert any(b.inputs["Base Color"].is_linked for b in bsdfs)  # procedural textures
    # No tiny, strong emitter: the emissive lamps are faint, so 64 spp has no fireflies.
    for o in scene.objects:
        if o.type == "MESH" and "Emission" in o.active_material.node_tree.nodes:
            assert o.active_material.node_tree.nodes["Emission"].inputs["Strength"].default_value <= 50
    dof = scene.camera.data.dof
    assert dof.use_dof and dof.aperture_fstop <= 2.0
    # Focused on the glass ball in the middle row: its distance along the view axis.
    cam, ball = scene.camera, scene.objects["Glass ball"]
    forward = cam.matrix_world.to_3x3() @ Vector((0, 0, -1))
    assert abs((ball.matrix_world.translation - cam.matrix_world.translation).dot(forward) - dof.focus_distance) < 1e-4
    assert scene.cycles.max_bounces == make_scenes.SCENES["interior"][3]


# -- the command line ----------------------------------------------------------------------
def test_make_scenes_writes_only_the_named_scene(tmp_path, capsys):
    assert make_scenes.main(["make_scenes.py", "--out", str(tmp_path / "out"), "--only", "text"]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["text.blend"]
    assert "text.blend" in capsys.readouterr().out


def test_make_scenes_rejects_an_unknown_name_with_exit_2(tmp_path, capsys):
    assert make_scenes.main(["make_scenes.py", "--out", str(tmp_path), "--only", "text,nope"]) == 2
    err = capsys.readouterr().err
    assert "'nope' is not a scene" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())
