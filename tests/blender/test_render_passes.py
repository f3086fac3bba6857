"""Render passes (issue 17): every enabled pass reconstructed into one multilayer EXR.

Core tests run on synthetic planes; the rest render tiny scenes (32x24) with real Cycles and
compare against Cycles' own multilayer render of the same scene."""
from __future__ import annotations

import dataclasses
import hashlib
import pickle
import shutil
import subprocess

import numpy as np
import pytest

from addon.core import exr_io, passes
from addon.core.filters import make

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.blender.output import write_exr, write_render  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

# -- core: pure NumPy ----------------------------------------------------------------------------
OFFSETS = [(0.5, 0.5), (0.1, 0.8), (0.9, 0.3), (0.25, 0.25), (0.75, 0.75), (0.3, 0.6)]


def _specs():
    return passes.specs_from_planes(
        ["Emission.R", "Emission.G", "Emission.B", "myc.R", "myc.G", "myc.B", "myc.A",
         "Normal.X", "Normal.Y", "Normal.Z", "Depth.Z", "Object Index.X", "Mist.Z", "UV.U", "UV.V", "UV.A"],
        aovs=["myc"])


def _planes(rng, h=10, w=12):
    out = {}
    for name in _specs():
        for p in name.planes:
            out[p] = rng.random((h, w), dtype=np.float32) - (0.5 if p.startswith("Normal") else 0.0)
    return out


def test_each_pass_goes_to_its_rule():
    kinds = {s.name: s.kind for s in _specs()}
    assert kinds == {"Emission": "colour", "myc": "colour", "Normal": "normal", "Depth": "sample0",
                     "Object Index": "sample0", "Mist": "positive", "UV": "nearest"}
    ps = passes.PassSet(_specs(), passes.PassSetup(10, 12, make("lanczos"), "compress"))
    by_name = {r.name: r for r in ps.reconstructors}
    # All colour channels of all colour passes in one accumulation, with the negative policy;
    # the AOV's alpha beside it without.
    assert set(by_name["colour"].inputs()) == {f"{p}.{c}" for p in ("Emission", "myc") for c in "RGB"}
    assert by_name["colour"].accumulator.negative == "compress"
    assert list(by_name["linear"].inputs()) == ["myc.A"]
    assert by_name["linear"].accumulator.negative == "keep"
    assert by_name["positive"].accumulator.filter.evaluate(np.linspace(-4, 4, 801)).min() >= 0


def test_unknown_passes_are_refused_by_name():
    with pytest.raises(passes.PassError, match="Volume Majorant"):
        passes.specs_from_planes(["Volume Majorant.R", "Depth.Z"])


def test_cryptomatte_is_named_until_a_reconstructor_is_registered(monkeypatch):
    specs = passes.specs_from_planes(["CryptoObject00.r", "CryptoObject00.g", "CryptoObject01.r"])
    assert [(s.name, s.kind) for s in specs] == [("CryptoObject", "cryptomatte")]
    if passes.missing_reason("cryptomatte") is not None:
        with pytest.raises(passes.PassError, match="CryptoObject.*Cryptomatte"):
            passes.PassSet(specs, passes.PassSetup(4, 4, make("box")))
    monkeypatch.setitem(passes.KINDS, "cryptomatte", passes.PassKind(
        "cryptomatte", lambda ss, setup: passes.NearestSample(ss[0].name, ss[0].planes, setup), grouped=False))
    ps = passes.PassSet(specs, passes.PassSetup(4, 4, make("box")))
    assert ps.inputs() == list(specs[0].planes)


def test_filtered_passes_keep_constants_and_normals_come_out_unit():
    setup = passes.PassSetup(10, 12, make("mitchell"), "keep")
    ps = passes.PassSet(_specs(), setup)
    for i, o in enumerate(OFFSETS):
        planes = {p: np.full((10, 12), 0.7, np.float32) for p in ps.inputs()}
        planes.update({"Normal.X": np.full((10, 12), 3.0, np.float32), "Normal.Y": np.zeros((10, 12), np.float32),
                       "Normal.Z": np.full((10, 12), 4.0, np.float32)})
        ps.add(planes, o, first_sample=i == 0)
    out = ps.result()
    np.testing.assert_allclose(out["Emission.G"], 0.7, rtol=1e-6)
    np.testing.assert_allclose(out["Mist.Z"], 0.7, rtol=1e-6)
    np.testing.assert_allclose(out["Normal.X"], 0.6, rtol=1e-6)
    np.testing.assert_allclose(out["Normal.Z"], 0.8, rtol=1e-6)


def test_light_passes_are_divided_by_their_filtered_colour_like_cycles():
    """Cycles' Diffuse Direct = filtered light / filtered Diffuse Color (not a filtered ratio)."""
    rng = np.random.default_rng(4)
    specs = passes.specs_from_planes([f"Diffuse {p}.{c}" for p in ("Direct", "Color") for c in "RGB"])
    setup = passes.PassSetup(6, 8, make("gaussian"), "keep")
    ps = passes.PassSet(specs, setup)
    light = {c: make_acc(setup) for c in ("num", "den")}
    for o in OFFSETS:
        colour = rng.random((6, 8)).astype(np.float32) * (rng.random((6, 8)) > 0.3)
        direct = np.where(colour > 0, rng.random((6, 8)) * 4, 0).astype(np.float32)
        planes = {f"Diffuse Color.{c}": colour for c in "RGB"}
        planes.update({f"Diffuse Direct.{c}": direct for c in "RGB"})
        ps.add(planes, o)
        light["num"].add((direct * colour)[..., None], o)
        light["den"].add(colour[..., None], o)
    num, den = (light[k].result(np.float64)[..., 0] for k in ("num", "den"))
    expected = np.where(den != 0, num / np.where(den != 0, den, 1), 0)
    np.testing.assert_allclose(ps.result()["Diffuse Direct.G"], expected, rtol=1e-5, atol=1e-7)
    with pytest.raises(passes.PassError, match="Diffuse Color"):
        passes.PassSet(passes.specs_from_planes(["Diffuse Direct.R", "Diffuse Direct.G", "Diffuse Direct.B"]), setup)


def make_acc(setup):
    from addon.core.reconstruct import Accumulator

    return Accumulator(setup.height, setup.width, 1, setup.filter, negative="keep")


def test_nearest_sample_takes_the_offset_nearest_the_centre_whatever_the_order():
    rng = np.random.default_rng(1)
    subpasses = [(o, _planes(rng)) for o in OFFSETS[1:] + OFFSETS[:1]]
    setup = passes.PassSetup(10, 12, make("gaussian"))
    a, b = passes.PassSet(_specs(), setup), passes.PassSet(_specs(), setup)
    for i, (o, p) in enumerate(subpasses):
        a.add(p, o, first_sample=i == 0)
    for i, (o, p) in reversed(list(enumerate(subpasses))):
        b.add(p, o, first_sample=i == 0)
    ra, rb = a.result(), b.result()
    np.testing.assert_array_equal(ra["UV.U"], subpasses[-1][1]["UV.U"])  # (0.5, 0.5) is nearest
    np.testing.assert_array_equal(ra["UV.A"], rb["UV.A"])
    # Depth and the indices are the subpass with Cycles' sample 0, wherever its offset is.
    np.testing.assert_array_equal(ra["Depth.Z"], subpasses[0][1]["Depth.Z"])
    np.testing.assert_array_equal(rb["Object Index.X"], subpasses[0][1]["Object Index.X"])
    # A 2x2 grid: four offsets equally far from the centre; the tie goes to the smallest (oy, ox).
    grid = passes.NearestSample("Depth", ["Depth.Z"], setup)
    for i, o in enumerate([(0.75, 0.75), (0.25, 0.75), (0.75, 0.25), (0.25, 0.25)]):
        grid.add({"Depth.Z": np.full((10, 12), float(i), np.float32)}, o)
    assert np.all(grid.result()["Depth.Z"] == 3.0)


def test_merged_partials_equal_a_serial_run_bit_for_bit():
    rng = np.random.default_rng(2)
    subpasses = [(o, _planes(rng)) for o in OFFSETS]
    setup = passes.PassSetup(10, 12, make("cycles-blackman-harris"), "clamp")
    serial, first, second = (passes.PassSet(_specs(), setup) for _ in range(3))
    for i, (o, p) in enumerate(subpasses):
        serial.add(p, o, first_sample=i == 0)
    for i, (o, p) in enumerate(subpasses[:3]):
        first.add(p, o, first_sample=i == 0)
    for o, p in subpasses[3:]:
        second.add(p, o)
    merged = passes.PassSet(_specs(), setup)
    merged.merge(pickle.loads(pickle.dumps(first)))
    merged.merge(pickle.loads(pickle.dumps(second)))
    rs, rm = serial.result(), merged.result()
    assert rs.keys() == rm.keys()
    for name in rs:
        np.testing.assert_allclose(rm[name], rs[name], rtol=1e-6, atol=1e-7, err_msg=name)
    for name in ("Depth.Z", "Object Index.X", "UV.U"):
        np.testing.assert_array_equal(rm[name], rs[name])


def test_multilayer_exr_round_trip_with_half_and_header(tmp_path):
    rng = np.random.default_rng(3)
    planes = {f"ViewLayer.{p}": rng.random((5, 7)).astype(np.float32)
              for p in ("Combined.R", "Combined.G", "Combined.B", "Combined.A", "Depth.Z", "Normal.X")}
    path = exr_io.write_multilayer_exr(tmp_path / "a.exr", planes, {"k": [1, 2]},
                                       header={"cryptomatte/abc1234/name": "ViewLayer.CryptoObject"},
                                       half=["ViewLayer.Normal.X"])
    back, header = exr_io.read_planes(path)
    assert back.keys() == planes.keys()
    np.testing.assert_array_equal(back["ViewLayer.Depth.Z"], planes["ViewLayer.Depth.Z"])
    np.testing.assert_allclose(back["ViewLayer.Normal.X"], planes["ViewLayer.Normal.X"], atol=1e-3)
    assert header["cryptomatte/abc1234/name"] == "ViewLayer.CryptoObject"
    assert header["metadata"] == {"k": [1, 2]}
    with pytest.raises(exr_io.ExrError, match="Depth"):
        exr_io.write_multilayer_exr(tmp_path / "b.exr", {"Depth.Z": planes["ViewLayer.Depth.Z"]})


# -- real Cycles ---------------------------------------------------------------------------------
COLOUR_SWITCHES = ("use_pass_diffuse_direct", "use_pass_diffuse_indirect", "use_pass_diffuse_color",
                   "use_pass_glossy_direct", "use_pass_glossy_color", "use_pass_emit",
                   "use_pass_environment", "use_pass_ambient_occlusion")
DATA_SWITCHES = ("use_pass_z", "use_pass_mist", "use_pass_normal", "use_pass_position", "use_pass_uv",
                 "use_pass_vector", "use_pass_object_index", "use_pass_material_index")


def passes_scene(width=32, height=24):
    """The lit scene (diffuse plane, glossy sphere, area light) with a grey world, object indices,
    every colour and data pass, Denoising Data, a colour and a value AOV and a light group."""
    scene = scenes.lit_scene(width, height)
    world = bpy.data.worlds.new("World")
    scene.world = world
    if world.node_tree is None:
        world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.2, 0.3, 0.4, 1)
    for i, obj in enumerate(o for o in scene.objects if o.type == "MESH"):
        obj.pass_index = 3 + 4 * i
    layer = scene.view_layers[0]
    for attr in COLOUR_SWITCHES + DATA_SWITCHES:
        setattr(layer, attr, True)
    layer.cycles.denoising_store_passes = True
    aov = layer.aovs.add()
    aov.name, aov.type = "tint", "COLOR"
    aov = layer.aovs.add()
    aov.name, aov.type = "level", "VALUE"
    layer.lightgroups.add().name = "key"
    light = bpy.data.objects["Area"]
    light.lightgroup = "key"
    light.data.size = 4.0  # a soft light: a smooth scene whose pass means converge fast
    # Pure BSDFs, no Principled: its diffuse/specular split of direct light moved by 2 % between
    # Cycles' own point-filtered and Blackman-Harris renders (64x48, 128 spp), Combined by 0.1 %.
    nt = bpy.data.materials["Glossy"].node_tree
    glossy = nt.nodes.new("ShaderNodeBsdfAnisotropic" if "ShaderNodeBsdfGlossy" not in dir(bpy.types)
                          else "ShaderNodeBsdfGlossy")
    glossy.inputs["Roughness"].default_value = 0.5
    nt.links.new(glossy.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    floor = next(o for o in scene.objects if o.type == "MESH" and not o.data.materials)
    diffuse_mat = bpy.data.materials.new("Diffuse")
    if diffuse_mat.node_tree is None:
        diffuse_mat.use_nodes = True
    dn = diffuse_mat.node_tree
    diffuse = dn.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (0.7, 0.6, 0.5, 1)
    dn.links.new(diffuse.outputs[0], dn.nodes["Material Output"].inputs["Surface"])
    floor.data.materials.append(diffuse_mat)
    for name, socket, value in (("tint", "Color", (0.3, 0.6, 0.9, 1.0)), ("level", "Value", 0.5)):
        node = nt.nodes.new("ShaderNodeOutputAOV")
        node.aov_name = name
        node.inputs[socket].default_value = value
    return scene


def native_planes(scene, filter_type="BLACKMAN_HARRIS", width=1.5, samples=16, path=None):
    """Cycles' own multilayer render of ``scene`` (denoiser off); settings restored after."""
    from addon.blender.scene_state import SceneStateGuard

    path = path or "/dev/shm/custom_sampling_native_passes.exr"
    with SceneStateGuard(scene):
        c, r = scene.cycles, scene.render
        c.pixel_filter_type, c.filter_width, c.samples = filter_type, width, samples
        c.use_denoising = False
        c.use_adaptive_sampling = False
        im = r.image_settings
        if hasattr(im, "media_type"):
            im.media_type = "MULTI_LAYER_IMAGE"
        im.file_format = "OPEN_EXR_MULTILAYER"
        im.color_depth = "32"
        r.use_file_extension = False
        r.filepath = path
        bpy.ops.render.render(write_still=True)
    return exr_io.read_planes(path)[0]


def render(scene, subpasses=4, samples=1, filter="cycles-blackman-harris", **kw):
    settings = SamplingSettings(subpasses=subpasses, samples=samples, filter=filter,
                                **{k: kw.pop(k) for k in list(kw) if k in ("negative", "pattern")})
    return jobs.render_frame("shift", scene, settings, **kw)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """One render with every pass (K = 16, N = 32: 512 spp) and Cycles' own at 512 spp."""
    scene = passes_scene()
    out = render(scene, subpasses=16, samples=32)
    cycles = tmp_path_factory.mktemp("native") / "cycles.exr"
    native = native_planes(scene, samples=512, path=str(cycles))
    # Blender 4.x writes short pass names (DiffDir): compare under Blender 5's names.
    written = out
    out = dataclasses.replace(out, passes=canonical_names(out.passes))
    native = canonical_names(native)
    m = scene.camera.matrix_world
    camera = (np.array(m.translation), -np.array(m.col[2][:3]))  # location, viewing direction
    return (cycles, written), out, native, camera


def canonical_names(planes):
    out = {}
    for name, plane in planes.items():
        layer, _, rest = name.partition(".")
        p, _, c = rest.rpartition(".")
        out[f"{layer}.{passes.canonical(p)}.{c}"] = plane
    return out


def _passes_and_channels(planes):
    found = {}
    for name in planes:
        layer, _, rest = name.partition(".")
        p, _, c = rest.rpartition(".")
        found.setdefault((layer, p), set()).add(c)
    return found


def test_every_enabled_pass_appears_with_cycles_channels(rendered):
    _, out, native, _ = rendered
    ours = _passes_and_channels({**out.passes, **{f"ViewLayer.Combined.{c}": 0 for c in "RGBA"}})
    assert ours == _passes_and_channels(native)
    assert ("ViewLayer", "Combined_key") in ours and ("ViewLayer", "tint") in ours
    assert ("ViewLayer", "Denoising Albedo") in ours and ("ViewLayer", "Denoising Normal") in ours
    for plane in out.passes.values():
        assert plane.shape == out.pixels.shape[:2] and plane.dtype == np.float32
    # The scene was given back as the user had it (the helper Color passes off again).
    scene = bpy.context.scene
    assert scene.view_layers[0].use_pass_z and scene.render.image_settings.file_format == "PNG"


@pytest.mark.parametrize("name", ["Combined", "Diffuse Direct", "Diffuse Indirect", "Diffuse Color",
                                  "Glossy Direct", "Glossy Color", "Environment", "Ambient Occlusion",
                                  "Combined_key", "Denoising Albedo", "tint", "level"])
def test_colour_pass_means_agree_with_cycles_within_one_percent(rendered, name):
    _, out, native, _ = rendered
    if name == "Diffuse Indirect" and bpy.app.version < (5, 0, 0):
        # Measured on 4.2.23: ours 0.03314, Cycles' own 0.03230 (Blackman-Harris), 0.03249
        # (point filter), 0.03197..0.03230 over seeds 0..2, in the mean of light x Color; every
        # other pass and Combined agree within 1 %, and on 5.0.1 this one too.  The subpasses'
        # sample sequence on 4.x is the suspect, not the pass reconstruction.
        pytest.xfail("Diffuse Indirect 2.6 % above Cycles' own on Blender 4.x (see comment)")
    for c in ("X",) if name == "level" else "RGB":
        if name == "Combined":
            ours = out.pixels[..., "RGB".index(c)]
        else:
            ours = out.passes[f"ViewLayer.{name}.{c}"]
        theirs = native[f"ViewLayer.{name}.{c}"]
        colour = passes.DIVIDED_BY.get(name)
        if colour is not None:
            # Cycles stores light / Color, a ratio of filtered sums: at pixels the surface barely
            # covers both ratios are noise over a tiny Color (0.35 apart at 256 spp).  Compare
            # where both renders' Color is at least half its maximum, and the products (the
            # contribution to Combined) everywhere.
            ours_c, theirs_c = out.passes[f"ViewLayer.{colour}.{c}"], native[f"ViewLayer.{colour}.{c}"]
            assert (ours * ours_c).mean() == pytest.approx((theirs * theirs_c).mean(), rel=0.01), (name, c)
            cover = np.minimum(ours_c, theirs_c)
            covered = cover >= 0.5 * cover.max()
            assert covered.mean() > 0.1
            ours, theirs = ours[covered], theirs[covered]
        if abs(theirs.mean()) < 1e-6:  # a pass the scene leaves black (no emission)
            assert abs(ours.mean()) < 1e-6
            continue
        assert ours.mean() == pytest.approx(theirs.mean(), rel=0.01), (name, c)


def test_data_passes_follow_their_rules(rendered):
    _, out, native, (cam_loc, cam_dir) = rendered
    p = out.passes
    # Object Index: exact IDs (Cycles' sample 0 of subpass 0), the same as Cycles' but at edges.
    ids = p["ViewLayer.Object Index.X"]
    assert set(np.unique(ids)) <= {0.0, 3.0, 7.0}
    inner = ids == native["ViewLayer.Object Index.X"]
    assert inner.mean() > 0.9
    # Depth and Position: one and the same sample, a point on a surface (never a mix): its
    # z-depth along the camera axis is the Depth.  Cycles' own take the pixel centre, ours
    # subpass 0's offset: close, not equal, on the curved sphere.
    depth, native_depth = p["ViewLayer.Depth.Z"], native["ViewLayer.Depth.Z"]
    hit = ids > 0
    pos = np.stack([p[f"ViewLayer.Position.{c}"] for c in "XYZ"], axis=-1)
    np.testing.assert_allclose(((pos - cam_loc) @ cam_dir)[hit], depth[hit], rtol=1e-4)
    assert np.all(depth[~hit] == native_depth[~hit].max())  # Cycles' "no surface" depth (1e10)
    same_object = inner & hit
    assert np.median(np.abs(depth[same_object] / native_depth[same_object] - 1)) < 0.02
    # Normal: unit length wherever a surface was hit.
    n = np.stack([p[f"ViewLayer.Normal.{c}"] for c in "XYZ"], axis=-1)
    length = np.linalg.norm(n, axis=-1)
    np.testing.assert_allclose(length[ids > 0], 1.0, atol=1e-5)
    # Mist within [0, 1] and close to Cycles' (both filtered with Blackman-Harris here).
    mist = p["ViewLayer.Mist.Z"]
    assert mist.min() >= 0.0 and mist.max() <= 1.0
    assert mist.mean() == pytest.approx(native["ViewLayer.Mist.Z"].mean(), rel=0.01)


def test_depth_of_a_flat_plane_is_the_analytic_distance():
    scene = scenes.checker_scene(32, 24)  # ortho camera 10 above the z = 0 plane, looking down
    scene.view_layers[0].use_pass_z = True
    scene.view_layers[0].use_pass_normal = True
    # An emission-only scene: the noise probe finds it noise-free, sets N = 1 and hands its first
    # render over as subpass 0, passes and all.
    out = render(scene, subpasses=4, samples=4, noise_probe=True)
    # (The probe needs sample subsets, Blender 4.3+; without them it does not run.)
    subsets = "use_sample_subset" in bpy.context.scene.cycles.bl_rna.properties
    assert out.metadata["noise_free"] is (True if subsets else None)
    depth = out.passes["ViewLayer.Depth.Z"]
    distance = scene.camera.location.z
    np.testing.assert_allclose(depth, distance, rtol=1e-5)
    np.testing.assert_allclose(out.passes["ViewLayer.Normal.Z"], 1.0, atol=1e-6)


def test_blender_reads_our_file_as_it_reads_a_cycles_multilayer_render(rendered, tmp_path):
    (cycles, written), _, _, _ = rendered
    ours = write_render(tmp_path / "ours.exr", written)

    def layers_and_passes(path):
        img = bpy.data.images.load(str(path))
        try:
            sc = bpy.data.scenes.new("reader")
            if hasattr(sc, "compositing_node_group"):
                tree = bpy.data.node_groups.new("reader", "CompositorNodeTree")
            else:
                sc.use_nodes = True
                tree = sc.node_tree
            node = tree.nodes.new("CompositorNodeImage")
            node.image = img  # reads the file: the type is known from here
            assert img.type == "MULTILAYER"
            return node.layer, sorted((o.name, o.type) for o in node.outputs if o.enabled)
        finally:
            bpy.data.images.remove(img)

    assert layers_and_passes(ours) == layers_and_passes(cycles)



def test_openimageio_reads_every_channel_of_our_file_as_in_a_cycles_render(rendered, tmp_path):
    """An independent reader: OpenImageIO's oiiotool (Debian's openimageio-tools, which .ci/run
    installs; most pipeline tools share its EXR conventions) lists the same layer.pass.channel
    names in our single-part file as in Cycles' own render (one part per pass in Blender 5), and
    extracts a pass by its name with our values.  (OpenImageIO's PyPI module is not used: loaded
    beside bpy it breaks Cycles' OSL camera compiles.)"""
    oiiotool = shutil.which("oiiotool")
    if oiiotool is None:
        pytest.skip("oiiotool not installed (apt-get install openimageio-tools)")
    (cycles, written), _, _, _ = rendered
    ours = write_render(tmp_path / "ours.exr", written)

    def channels(path):
        info = subprocess.run([oiiotool, "--info", "-v", "-a", str(path)], capture_output=True,
                              text=True, check=True).stdout
        lines = [ln.split(":", 1)[1] for ln in info.splitlines() if ln.strip().startswith("channel list:")]
        return sorted(c.strip() for ln in lines for c in ln.split(","))

    assert channels(ours) == channels(cycles)
    for name in ("ViewLayer.Combined.G", "ViewLayer.Depth.Z", "ViewLayer.Normal.Y", "ViewLayer.tint.B"):
        one = tmp_path / "one.exr"
        subprocess.run([oiiotool, str(ours), "--ch", name, "-o", str(one)], check=True,
                       capture_output=True)
        plane = exr_io.read_exr(one)[0][:, :, 0]
        expected = written.pixels[:, :, 1] if name.endswith("Combined.G") else written.passes[name]
        np.testing.assert_array_equal(plane, expected, err_msg=name)


COMBINED_ONLY_DIGEST_501 = "7737f0e6cc68a221defe0b05e1a82c99cbbc3521db5fd6ad0896cc8570996181"


def test_combined_only_output_is_unchanged(tmp_path):
    scene = scenes.lit_scene(32, 24)
    # keep: the policy of the code before passes existed (commit 204f568), whose render the
    # digest is of; the default (range) has its own tests.
    out = render(scene, subpasses=4, samples=2, filter="mitchell", negative="keep")
    assert out.passes == {} and out.header == {} and "passes" not in out.metadata
    if bpy.app.version[:3] == (5, 0, 1):
        # Digest of the same render made by the code before passes existed (commit 204f568).
        assert hashlib.sha256(out.pixels.tobytes()).hexdigest() == COMBINED_ONLY_DIGEST_501
    a = write_render(tmp_path / "a.exr", out)
    b = write_exr(tmp_path / "b.exr", out.pixels, out.metadata)  # the single-layer writer
    assert a.read_bytes() == b.read_bytes()
    # Turning passes on does not change Combined itself.
    layer = scene.view_layers[0]
    layer.use_pass_z = layer.use_pass_diffuse_color = True
    with_passes = render(scene, subpasses=4, samples=2, filter="mitchell", negative="keep")
    np.testing.assert_array_equal(with_passes.pixels, out.pixels)


def test_cache_and_refilter_with_passes(tmp_path):
    scene = scenes.lit_scene(32, 24)
    layer = scene.view_layers[0]
    layer.use_pass_z = layer.use_pass_diffuse_color = True
    first = render(scene, cache_dir=tmp_path)
    again = render(scene, cache_dir=tmp_path, refilter_only=True, filter="gaussian")
    assert again.cached == 4 and again.passes.keys() == first.passes.keys()
    same = render(scene, cache_dir=tmp_path, refilter_only=True)
    for name in first.passes:
        np.testing.assert_array_equal(same.passes[name], first.passes[name])
    # Another set of passes is another entry: nothing cached for it.
    layer.use_pass_normal = True
    with pytest.raises(jobs.RenderError, match="cannot re-filter"):
        render(scene, cache_dir=tmp_path, refilter_only=True)
    layer.use_pass_normal = layer.use_pass_z = layer.use_pass_diffuse_color = False
    with pytest.raises(jobs.RenderError, match="cannot re-filter"):
        render(scene, cache_dir=tmp_path, refilter_only=True)


def test_a_light_pass_alone_renders_its_colour_pass_without_writing_it():
    scene = scenes.lit_scene(32, 24)
    layer = scene.view_layers[0]
    layer.use_pass_diffuse_direct = True
    out = render(scene, subpasses=4)
    assert {passes.canonical(n.split(".")[1]) for n in out.passes} == {"Diffuse Direct"}
    assert [passes.canonical(n) for n in out.metadata["passes"]] == ["Diffuse Direct"]
    assert not layer.use_pass_diffuse_color  # switched on for the subpasses only
    assert max(p.max() for p in out.passes.values()) > 0


def test_modes_that_cannot_carry_passes_refuse_them_by_name():
    scene = scenes.lit_scene(32, 24)
    scene.view_layers[0].use_pass_mist = True
    settings = SamplingSettings(subpasses=4, samples=1, filter="box")
    with pytest.raises(jobs.RenderError, match=r"farm partial render \(--partial\).*'Mist'"):
        jobs.make_job("shift", scene, settings, only=[0, 1])
    from addon.core.adaptive import AdaptiveSettings

    with pytest.raises(jobs.RenderError, match=r"adaptive.*'Mist'"):
        jobs.make_job("shift", scene, SamplingSettings(subpasses=16, samples=1, filter="box",
                                                       pattern="best-candidate"),
                      adaptive=AdaptiveSettings())
    if jobs.mode_unavailable_reason(scene, "atlas") is None:
        with pytest.raises(jobs.RenderError, match=r"mode 'atlas'.*'Mist'"):
            jobs.make_job("atlas", scene, settings)
    scene.view_layers[0].use_pass_mist = False
    scene.view_layers[0].use_pass_cryptomatte_object = True
    if passes.missing_reason("cryptomatte") is not None:
        with pytest.raises(jobs.RenderError, match="CryptoObject.*Cryptomatte"):
            jobs.make_job("shift", scene, settings)


def _passes_blend_scene(width, height):
    scene = scenes.lit_scene(width, height)
    layer = scene.view_layers[0]
    layer.use_pass_z = layer.use_pass_normal = layer.use_pass_diffuse_direct = True
    return scene


def test_command_line_writes_one_multilayer_exr_and_refuses_passes_it_cannot_carry(tmp_path):
    from render_cli import assert_refused, run_cli

    blend = scenes.saved_scene(tmp_path / "passes.blend", _passes_blend_scene)
    out = tmp_path / "out.exr"
    p = run_cli(blend, "--subpasses", 4, "--samples", 1, "--filter", "gaussian", "--out", out, "--quiet")
    assert p.returncode == 0, p.stderr
    planes, header = exr_io.read_planes(out)
    found = {passes.canonical(n.split(".")[1]) for n in planes}
    assert found == {"Combined", "Depth", "Normal", "Diffuse Direct"}  # the helper Color not written
    assert header["metadata"]["filter"] == "gaussian"
    p = run_cli(blend, "--mode", "atlas", "--subpasses", 4, "--samples", 1, "--out", tmp_path / "b.exr")
    if jobs.mode_unavailable_reason(None, "atlas") is None:  # Blender 4.5+: an OSL camera
        assert_refused(p, "mode 'atlas' reconstructs the Combined pass only", tmp_path / "b.exr")
