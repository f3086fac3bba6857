"""Cryptomatte reconstruction (core/cryptomatte.py): hashes, coverage against brute force,
bounded slots, partials, and (below) real Cycles renders against Cycles' own Cryptomatte."""
from __future__ import annotations

import itertools
import json
import pickle

import numpy as np
import pytest

from addon.core import cryptomatte as cm
from addon.core.filters import make

RANKS_PER_LAYER = 2


# -- hashes ------------------------------------------------------------------------------------
def test_murmurhash3_reference_values():
    # MurmurHash3_x86_32 reference vectors (seed 0) from the algorithm's test suites.
    assert cm.murmurhash3_32(b"") == 0
    assert cm.murmurhash3_32("hello") == 0x248BFA47
    assert cm.murmurhash3_32("The quick brown fox jumps over the lazy dog") == 0x2E4FF723
    assert cm.murmurhash3_32(b"a") == 0x3C2569B2
    assert cm.murmurhash3_32(b"ab") == 0x9BBFD75F
    assert cm.murmurhash3_32(b"abc") == 0xB3DD93FA


def test_keys_and_ids_match_what_blender_writes():
    # Read from the header of a Cycles multilayer render (bpy 5.0.1; the same in 4.2 and 5.2);
    # the real-render test below checks them live.
    assert cm.layer_key("ViewLayer.CryptoObject") == "542cafa"
    assert cm.layer_key("ViewLayer.CryptoMaterial") == "c7dbf5e"
    assert cm.layer_key("ViewLayer.CryptoAsset") == "aa21542"
    assert cm.name_to_id("Red") == 0x6E1A9181
    assert cm.name_to_id("default_surface") == 0x78D05529


def test_ids_are_never_denormal_infinite_or_nan():
    found = 0
    for i in range(20000):
        h = cm.murmurhash3_32(f"n{i}")
        if (h >> 23) & 0xFF in (0, 255):
            bits = cm.name_to_id(f"n{i}")
            assert bits == h ^ (1 << 23)
            assert np.isfinite(cm.id_to_float(bits)) and abs(cm.id_to_float(bits)) > 1e-38
            found += 1
    assert found > 0  # about 2 in 256 hashes need the fix


# -- helpers -----------------------------------------------------------------------------------
def planes_from_labels(labels, ids, name="CryptoObject", levels=2, coverage=None):
    """One subpass's planes from an (h, w) label image (-1: background) with one id per pixel."""
    h, w = labels.shape
    bits = np.where(labels >= 0, np.asarray(ids, np.uint32)[np.maximum(labels, 0)], 0)
    cov = (labels >= 0).astype(np.float32) if coverage is None else coverage
    planes = {}
    zero = np.zeros((h, w), np.float32)
    for i, layer in enumerate(cm.layer_names(name, levels)):
        first = i == 0
        planes[f"{layer}.r"] = bits.astype(np.uint32).view(np.float32) if first else zero
        planes[f"{layer}.g"] = cov.astype(np.float32) if first else zero
        planes[f"{layer}.b"] = zero
        planes[f"{layer}.a"] = zero
    return planes


def mattes(out, name="CryptoObject", levels=2):
    """id bits -> (H, W) coverage summed over ranks."""
    result = {}
    for layer in cm.layer_names(name, levels):
        for ic, cc in (("r", "g"), ("b", "a")):
            bits, cov = out[f"{layer}.{ic}"].view(np.uint32), out[f"{layer}.{cc}"]
            for b in np.unique(bits[cov > 0]):
                result.setdefault(int(b), np.zeros(cov.shape))
                result[int(b)] += np.where(bits == b, cov, 0.0)
    return result


def brute_force(label_images, offsets, ids, filt, height, width):
    """Exact per-pixel coverage dicts with the non-negative part of the filter, by loops."""
    r = filt.radius
    num = {}
    den = np.zeros((height, width))
    for labels, (ox, oy) in zip(label_images, offsets):
        for qy, qx in itertools.product(range(height), range(width)):
            sx, sy = qx + ox, qy + oy
            for py in range(max(0, int(sy - r) - 1), min(height, int(sy + r) + 2)):
                gy = max(float(filt.evaluate(np.array([py + 0.5 - sy]))[0]), 0.0)
                if gy == 0:
                    continue
                for px in range(max(0, int(sx - r) - 1), min(width, int(sx + r) + 2)):
                    gx = max(float(filt.evaluate(np.array([px + 0.5 - sx]))[0]), 0.0)
                    wgt = gx * gy
                    den[py, px] += wgt
                    lab = labels[qy, qx]
                    if lab >= 0 and wgt > 0:
                        num.setdefault(int(ids[lab]), np.zeros((height, width)))[py, px] += wgt
    return {b: np.divide(v, den, out=np.zeros_like(v), where=den > 0) for b, v in num.items()}


IDS = [cm.name_to_id(f"object{i}") for i in range(12)]


def random_subpasses(rng, k, height, width, n_ids):
    labels = [rng.integers(-1, n_ids, size=(height, width)) for _ in range(k)]
    offsets = [tuple(float(v) for v in rng.random(2)) for _ in range(k)]
    return labels, offsets


# -- coverage ----------------------------------------------------------------------------------
@pytest.mark.parametrize("filter_name", ["cycles-blackman-harris", "mitchell", "lanczos", "box"])
def test_coverage_equals_brute_force_when_slots_suffice(filter_name):
    rng = np.random.default_rng(3)
    h, w, k = 7, 9, 5
    labels, offsets = random_subpasses(rng, k, h, w, 3)
    filt = make(filter_name)
    rec = cm.CryptomatteReconstructor("CryptoObject", 8, h, w, filt)  # 8 ranks, 10 slots > 3 ids
    for lab, off in zip(labels, offsets):
        rec.add(planes_from_labels(lab, IDS, levels=8), off)
    got = mattes(rec.result(), levels=8)
    want = brute_force(labels, offsets, IDS, filt, h, w)
    assert set(got) == {b for b, v in want.items() if v.any()}
    for b in want:
        np.testing.assert_allclose(got.get(b, 0.0), want[b], atol=1e-6, rtol=0)  # float32 out
    assert rec.overflow_count == 0 and rec.dropped_weight == 0.0


def test_ranks_are_sorted_and_empty_ranks_are_id_zero():
    rng = np.random.default_rng(4)
    h, w = 10, 12
    labels, offsets = random_subpasses(rng, 6, h, w, 4)
    rec = cm.CryptomatteReconstructor("CryptoMaterial", 6, h, w, "cycles-gaussian")
    for lab, off in zip(labels, offsets):
        rec.add(planes_from_labels(lab, IDS, "CryptoMaterial", 6), off)
    out = rec.result()
    assert sorted(out) == sorted(rec.inputs())
    covs = np.stack([out[f"CryptoMaterial{i // 2:02d}.{'ga'[i % 2]}"] for i in range(rec.ranks)])
    bits = np.stack([out[f"CryptoMaterial{i // 2:02d}.{'rb'[i % 2]}"].view(np.uint32)
                     for i in range(rec.ranks)])
    assert np.all(np.diff(covs, axis=0) <= 0)
    assert np.all((bits == 0) == (covs == 0))
    # Distinct ids per pixel among the non-empty ranks.
    for y, x in itertools.product(range(h), range(w)):
        b = bits[:, y, x][covs[:, y, x] > 0]
        assert len(set(b.tolist())) == b.size


def test_full_coverage_sums_to_one_and_background_is_left_out():
    h, w = 12, 16
    labels = np.zeros((h, w), int)
    labels[:, : w // 2] = 1  # two objects, no background
    rec = cm.CryptomatteReconstructor("CryptoObject", 2, h, w, "cycles-blackman-harris")
    offsets = [((i + 0.5) / 4, (j + 0.5) / 4) for i in range(4) for j in range(4)]
    for off in offsets:
        rec.add(planes_from_labels(labels, IDS), off)
    total = sum(mattes(rec.result()).values())
    np.testing.assert_allclose(total, 1.0, atol=1e-6)
    # A background third: coverage there is 0, beside it it falls below 1.
    labels[:, 10:] = -1
    rec = cm.CryptomatteReconstructor("CryptoObject", 2, h, w, "cycles-blackman-harris")
    for off in offsets:
        rec.add(planes_from_labels(labels, IDS), off)
    total = sum(mattes(rec.result()).values())
    # Blackman-Harris of width 1.5 reaches 1.5 px: columns 11 on see no object sample, 8 and
    # below no background sample.
    assert np.all(total[:, 11:] == 0)
    assert np.all(total[:, :9] > 1 - 1e-6)
    assert np.all((0.5 < total[:, 9]) & (total[:, 9] < 1)) and np.all(
        (0 < total[:, 10]) & (total[:, 10] < 0.5))


def test_box_filter_half_plane_is_the_fraction_of_offsets_left_of_the_edge():
    h, w, edge = 4, 8, 3.3
    ids = IDS[:2]
    grid = [((i + 0.5) / 8, (j + 0.5) / 8) for i in range(8) for j in range(8)]
    rec = cm.CryptomatteReconstructor("CryptoObject", 2, h, w, "box")
    for ox, oy in grid:
        x = np.arange(w) + ox
        labels = np.broadcast_to(np.where(x < edge, 0, 1), (h, w))
        rec.add(planes_from_labels(labels, ids), (ox, oy))
    got = mattes(rec.result())
    np.testing.assert_allclose(got[ids[0]][:, 3], 0.25, atol=1e-7)  # 0.3 of the column: 2 of 8
    np.testing.assert_allclose(got[ids[0]][:, :3], 1.0, atol=1e-7)
    np.testing.assert_allclose(got[ids[1]][:, 3], 0.75, atol=1e-7)


def test_partial_coverage_is_weighted():
    # A subpass pixel that saw an id in 40 % of its samples weighs 0.4.
    h, w = 5, 5
    labels = np.zeros((h, w), int)
    cov = np.full((h, w), 0.4, np.float32)
    rec = cm.CryptomatteReconstructor("CryptoObject", 2, h, w, "triangle")
    rec.add(planes_from_labels(labels, IDS, coverage=cov), (0.5, 0.5))
    np.testing.assert_allclose(mattes(rec.result())[IDS[0]], 0.4, atol=1e-7)


# -- bounded slots -----------------------------------------------------------------------------
def test_more_ids_than_slots_keeps_memory_bounded_and_loses_weight_only_there():
    rng = np.random.default_rng(5)
    h, w, k = 7, 9, 12
    labels, offsets = random_subpasses(rng, k, h, w, 12)
    labels[0][:, :3] = 0  # a left strip where one id dominates every subpass
    for lab in labels:
        lab[:, :3] = 0
    rec = cm.CryptomatteReconstructor("CryptoObject", 2, h, w, "cycles-blackman-harris")
    size = rec.nbytes()
    for lab, off in zip(labels, offsets):
        rec.add(planes_from_labels(lab, IDS), off)
    assert rec.nbytes() == size  # whatever K
    assert rec.slots == 4 and rec.overflow_count > 0 and rec.dropped_weight > 0
    out = rec.result()
    total = sum(mattes(out).values())
    assert np.all(total <= 1 + 1e-6)
    over = rec.overflow_mask()
    want = brute_force(labels, offsets, IDS, make("cycles-blackman-harris"), h, w)
    got = mattes(out)
    exact = ~over
    assert exact.any()
    for b in want:
        np.testing.assert_allclose(np.where(exact, got.get(b, 0.0), 0),
                                   np.where(exact, want[b], 0), atol=1e-6)
    # The dominant id keeps rank 0 wherever it dominates.
    dominant = want[IDS[0]] > 0.5
    assert np.all(out["CryptoObject00.r"].view(np.uint32)[dominant] == IDS[0])


# -- partials ----------------------------------------------------------------------------------
def _fed(labels, offsets, header=None, slots=None):
    h, w = labels[0].shape
    rec = cm.CryptomatteReconstructor("CryptoObject", 4, h, w, "mitchell", slots=slots)
    for lab, off in zip(labels, offsets):
        rec.add(planes_from_labels(lab, IDS, levels=4), off)
    if header:
        rec.add_header(header)
    return rec


def _same(a, b):
    ra, rb = a.result(), b.result()
    assert sorted(ra) == sorted(rb)
    for key in ra:
        assert ra[key].tobytes() == rb[key].tobytes(), key


def test_pickle_and_merge_into_fresh_are_exact():
    rng = np.random.default_rng(6)
    labels, offsets = random_subpasses(rng, 6, 8, 10, 5)
    rec = _fed(labels, offsets, {"cryptomatte/542cafa/manifest": '{"a":"0000abcd"}'})
    again = pickle.loads(pickle.dumps(rec))
    _same(rec, again)
    assert again.header() == rec.header()
    fresh = cm.CryptomatteReconstructor("CryptoObject", 4, 8, 10, "mitchell")
    fresh.merge(again)
    _same(rec, fresh)
    assert fresh.header() == rec.header() and fresh.subpasses == 6


def test_merge_of_partials_equals_one_run_without_overflow():
    rng = np.random.default_rng(7)
    labels, offsets = random_subpasses(rng, 8, 8, 10, 4)
    whole = _fed(labels, offsets, slots=12)
    a, b = _fed(labels[:5], offsets[:5], slots=12), _fed(labels[5:], offsets[5:], slots=12)
    a.merge(b)
    assert whole.overflow_count == 0 and a.overflow_count == 0
    got, want = mattes(a.result(), levels=4), mattes(whole.result(), levels=4)
    assert set(got) == set(want)
    for key in want:
        np.testing.assert_allclose(got[key], want[key], atol=1e-6)


def test_merge_refuses_another_setup():
    a = cm.CryptomatteReconstructor("CryptoObject", 4, 8, 10, "mitchell")
    for other, word in ((cm.CryptomatteReconstructor("CryptoAsset", 4, 8, 10, "mitchell"), "name"),
                        (cm.CryptomatteReconstructor("CryptoObject", 2, 8, 10, "mitchell"), "levels"),
                        (cm.CryptomatteReconstructor("CryptoObject", 4, 8, 10, "box"), "filter"),
                        (cm.CryptomatteReconstructor("CryptoObject", 4, 8, 11, "mitchell"), "width")):
        with pytest.raises(ValueError, match=word):
            a.merge(other)


# -- header ------------------------------------------------------------------------------------
def test_header_attributes_and_manifest_merge():
    rec = cm.CryptomatteReconstructor("CryptoObject", 2, 4, 4, "box", view_layer="Layer A")
    key = cm.layer_key("Layer A.CryptoObject")
    other = cm.layer_key("Layer A.CryptoMaterial")
    rec.add_header({f"cryptomatte/{key}/manifest": '{"Cube":"%08x"}' % cm.name_to_id("Cube"),
                    f"cryptomatte/{other}/manifest": '{"Mat":"%08x"}' % cm.name_to_id("Mat")})
    rec.add_header({f"cryptomatte/{key}/manifest": '{"Sphere":"%08x","Cube":"%08x"}'
                    % (cm.name_to_id("Sphere"), cm.name_to_id("Cube"))})
    head = rec.header()
    assert head == {
        f"cryptomatte/{key}/name": "Layer A.CryptoObject",
        f"cryptomatte/{key}/hash": "MurmurHash3_32",
        f"cryptomatte/{key}/conversion": "uint32_to_float32",
        f"cryptomatte/{key}/manifest": head[f"cryptomatte/{key}/manifest"],
    }
    assert json.loads(head[f"cryptomatte/{key}/manifest"]) == {
        "Cube": "%08x" % cm.name_to_id("Cube"), "Sphere": "%08x" % cm.name_to_id("Sphere")}
    with pytest.raises(ValueError, match="'Cube' is"):
        rec.add_header({f"cryptomatte/{key}/manifest": '{"Cube":"00000001"}'})
    with pytest.raises(ValueError, match="not a JSON object"):
        rec.add_header({f"cryptomatte/{key}/manifest": '["Cube"]'})


# -- bad input ---------------------------------------------------------------------------------
def test_bad_input_is_refused_with_the_value():
    with pytest.raises(ValueError, match="'CryptoThing' is not a Cryptomatte pass"):
        cm.CryptomatteReconstructor("CryptoThing", 2, 4, 4, "box")
    with pytest.raises(ValueError, match="levels=0"):
        cm.CryptomatteReconstructor("CryptoObject", 0, 4, 4, "box")
    with pytest.raises(ValueError, match="levels=17"):
        cm.CryptomatteReconstructor("CryptoObject", 17, 4, 4, "box")
    with pytest.raises(ValueError, match="slots=1"):
        cm.CryptomatteReconstructor("CryptoObject", 2, 4, 4, "box", slots=1)
    rec = cm.CryptomatteReconstructor("CryptoObject", 2, 4, 4, "box")
    planes = planes_from_labels(np.zeros((4, 4), int), IDS)
    with pytest.raises(ValueError, match="offset="):
        rec.add(planes, (1.0, 0.2))
    with pytest.raises(ValueError, match="lack 'CryptoObject00.b'"):
        rec.add({k: v for k, v in planes.items() if not k.endswith(".b")}, (0.5, 0.5))
    bad = dict(planes, **{"CryptoObject00.r": planes["CryptoObject00.r"].astype(np.float64)})
    with pytest.raises(ValueError, match="float32 bits"):
        rec.add(bad, (0.5, 0.5))
    with pytest.raises(ValueError, match="region="):
        rec.add(planes, (0.5, 0.5), region=(0, 0, 5, 4))
    assert rec.subpasses == 0
    # Upper-case channel letters (other writers) read the same.
    rec.add({k[:-1] + k[-1].upper(): v for k, v in planes.items()}, (0.5, 0.5))
    assert mattes(rec.result())[IDS[0]].min() == 1.0


def test_a_region_reaches_the_pixels_around_it():
    h, w = 10, 10
    rec = cm.CryptomatteReconstructor("CryptoObject", 2, h, w, "cycles-blackman-harris")
    labels = np.zeros((4, 4), int)
    rec.add(planes_from_labels(labels, IDS), (0.5, 0.5), region=(3, 3, 7, 7))
    cov = mattes(rec.result())[IDS[0]]
    assert np.all(cov[3:7, 3:7] == 1.0)  # every sample reaching them saw the id
    assert cov[2, 5] == 1.0 and cov[0, 5] == 0.0  # the first ring is reached, the third is not


# -- real Cycles renders -----------------------------------------------------------------------
# A 48x36 orthographic frame, 6 world units across (8 px per unit): an emissive backdrop square
# that leaves the frame's right part to the world (no id), and three overlapping shapes above it.
W, H, ORTHO = 48, 36, 6.0
BACKDROP = dict(size=4.0, location=(-0.9, 0.0, 0.0), angle=0.3)
K = 32  # subpasses of ours, 1 sample each, best-candidate
NATIVE_SPP = 4096
FILTER, CYCLES_FILTER, WIDTH = "cycles-blackman-harris", "BLACKMAN_HARRIS", 1.5
LEVELS = 3  # odd on purpose: Cycles writes ceil(3 / 2) = 2 layers, 4 ranks
OBJECTS = ("Backdrop", "Square", "Disc", "Tri", "Veil")
# Measured at K = 32 against 4096 spp (whose own noise is up to 0.5 / sqrt(4096) = 0.008 rms):
# worst pixel 0.033, worst per-object mean 0.00084 (K = 16: 0.069, 0.0011; K = 64: 0.026,
# 0.00064); see README "Cryptomatte".
MAX_DIFF, MEAN_DIFF = 0.06, 0.002


def crypto_scene(bpy, scene_kit):
    scene = scene_kit.reset(W, H)
    scene_kit.ortho_camera(scene, ORTHO)
    scene.cycles.max_bounces = 0
    b = BACKDROP
    back = scene_kit.plane(b["size"], scene_kit.emission("Back", (0.2, 0.2, 0.2, 1)),
                           location=b["location"], rotation=(0, 0, b["angle"]))
    back.name = "Backdrop"
    square = scene_kit.plane(2.0, scene_kit.emission("Red", (1, 0, 0, 1)), location=(0.4, 0.3, 1),
                             rotation=(0, 0, 0.6))
    square.name = "Square"
    for name, verts, radius, loc, colour in (("Disc", 48, 1.1, (1.3, -0.4, 2), (0, 0, 1, 1)),
                                             ("Tri", 3, 0.9, (-0.6, -0.5, 3), (0, 1, 0, 1))):
        bpy.ops.mesh.primitive_circle_add(vertices=verts, radius=radius, fill_type="NGON",
                                          location=loc, rotation=(0, 0, 0.2))
        obj = bpy.context.active_object
        obj.name = name
        obj.data.materials.append(scene_kit.emission(colour and name + "Mat", colour))
    # A half-transparent veil on top: Cycles gives it 0.5 and what lies under it the rest, so
    # the subpasses carry two ranks there.
    veil = scene_kit.emission("VeilMat", (1, 1, 0, 1))
    nodes, links = veil.node_tree.nodes, veil.node_tree.links
    mix, clear = nodes.new("ShaderNodeMixShader"), nodes.new("ShaderNodeBsdfTransparent")
    mix.inputs[0].default_value = 0.5
    out = next(n for n in nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    links.new(clear.outputs[0], mix.inputs[1])
    links.new(next(n for n in nodes if n.bl_idname == "ShaderNodeEmission").outputs[0], mix.inputs[2])
    links.new(mix.outputs[0], out.inputs["Surface"])
    scene_kit.plane(1.6, veil, location=(0.9, 0.9, 4), rotation=(0, 0, -0.4)).name = "Veil"
    layer = scene.view_layers[0]
    layer.use_pass_cryptomatte_object = True
    layer.use_pass_cryptomatte_material = True
    layer.pass_cryptomatte_depth = LEVELS
    return scene


def native_crypto(bpy, scene, path):
    """Cycles' own render of the scene (its Cryptomatte, filter as ours) as a multilayer EXR."""
    from addon.core import exr_io

    c, r = scene.cycles, scene.render
    c.pixel_filter_type, c.filter_width, c.samples = CYCLES_FILTER, WIDTH, NATIVE_SPP
    c.use_denoising = c.use_adaptive_sampling = False
    im = r.image_settings
    if hasattr(im, "media_type"):
        im.media_type = "MULTI_LAYER_IMAGE"
    im.file_format, im.color_depth, im.exr_codec = "OPEN_EXR_MULTILAYER", "32", "ZIP"
    r.use_file_extension = False
    r.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return exr_io.read_planes(path)


def fully_covered():
    """Pixels whose whole filter footprint (+-1.5 px) lies on the backdrop (every sample has an id)."""
    px = ORTHO / W
    y, x = np.mgrid[0:H, 0:W]
    wx, wy = (x + 0.5 - W / 2) * px, (H / 2 - y - 0.5) * px
    a = BACKDROP["angle"]
    dx, dy = wx - BACKDROP["location"][0], wy - BACKDROP["location"][1]
    u, v = dx * np.cos(a) + dy * np.sin(a), -dx * np.sin(a) + dy * np.cos(a)
    reach = WIDTH * np.sqrt(2) * px  # the footprint's corner
    return (np.abs(u) < BACKDROP["size"] / 2 - reach) & (np.abs(v) < BACKDROP["size"] / 2 - reach)


def file_mattes(planes, kind, prefix="ViewLayer."):
    return mattes({k[len(prefix):]: v for k, v in planes.items() if k.startswith(prefix + kind)},
                  kind, LEVELS)


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    bpy = pytest.importorskip("bpy")
    import scenes  # noqa: F401  (puts scripts/ on sys.path)
    import scene_kit
    from addon.blender import jobs, output
    from addon.core import exr_io
    from addon.core.settings import SamplingSettings

    folder = tmp_path_factory.mktemp("crypto")
    scene = crypto_scene(bpy, scene_kit)
    settings = SamplingSettings(subpasses=K, samples=1, filter=FILTER, pattern="best-candidate")
    out = jobs.render_frame("shift", scene, settings)
    ours_path = output.write_render(folder / "ours.exr", out)
    ours, ours_header = exr_io.read_planes(ours_path)
    native, native_header = native_crypto(bpy, scene, folder / "native.exr")
    return dict(out=out, path=ours_path, ours=ours, ours_header=ours_header, native=native,
                native_header=native_header)


def test_output_has_cycles_cryptomatte_layers(renders):
    crypto = lambda planes: sorted(n for n in planes if ".Crypto" in n)  # noqa: E731
    assert crypto(renders["ours"]) == crypto(renders["native"])
    assert "ViewLayer.CryptoObject01.a" in renders["ours"] and "ViewLayer.CryptoObject02.r" not in renders["ours"]
    for name in crypto(renders["ours"]):
        assert renders["ours"][name].dtype == np.float32


def test_header_and_manifest_match_cycles(renders):
    ours, native = renders["ours_header"], renders["native_header"]
    for kind in ("CryptoObject", "CryptoMaterial"):
        prefix = f"cryptomatte/{cm.layer_key('ViewLayer.' + kind)}/"
        for attr in ("name", "hash", "conversion"):
            assert ours[prefix + attr] == native[prefix + attr]
        assert json.loads(ours[prefix + "manifest"]) == json.loads(native[prefix + "manifest"])
    manifest = json.loads(ours[f"cryptomatte/{cm.layer_key('ViewLayer.CryptoObject')}/manifest"])
    assert sorted(manifest) == sorted(OBJECTS)
    assert all(int(manifest[n], 16) == cm.name_to_id(n) for n in OBJECTS)


@pytest.mark.parametrize("kind", ["CryptoObject", "CryptoMaterial"])
def test_mattes_agree_with_cycles_own_cryptomatte(renders, kind):
    ours, native = file_mattes(renders["ours"], kind), file_mattes(renders["native"], kind)
    assert set(ours) == set(native)
    inner = np.zeros((H, W), bool)
    inner[2:-2, 2:-2] = True  # Cycles' footprint reaches outside the frame, ours stops at it
    for bits in native:
        diff = np.abs(ours[bits] - native[bits])[inner]
        assert diff.max() <= MAX_DIFF and diff.mean() <= MEAN_DIFF, (kind, hex(bits), diff.max(), diff.mean())
        assert 0.0 <= ours[bits].min() and ours[bits].max() <= 1.0 + 1e-6
    if kind == "CryptoObject":  # the veil: half of every sample, in rank 0 or 1
        veil = ours[cm.name_to_id("Veil")]
        assert abs(veil.max() - 0.5) < 1e-6
        assert np.count_nonzero(renders["ours"]["ViewLayer.CryptoObject00.a"] > 0.3) > 50


def test_coverages_sum_to_one_where_fully_covered(renders):
    total = sum(file_mattes(renders["ours"], "CryptoObject").values())
    full = fully_covered()
    assert full.sum() > 300
    np.testing.assert_allclose(total[full], 1.0, atol=1e-5)
    assert total.max() <= 1.0 + 1e-5
    world = total < 1.0 - 1e-3  # some pixels see the world: their coverages sum to less
    assert world.sum() > 100


def test_blender_cryptomatte_node_picks_a_matte_from_our_file(renders, tmp_path):
    """Blender's own Cryptomatte node (source IMAGE) reads our file's layer and header, and its
    matte for an object is that object's coverage in the file."""
    bpy = pytest.importorskip("bpy")
    from addon.core import exr_io

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.render.resolution_x, scene.render.resolution_y = W, H
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    image = bpy.data.images.load(str(renders["path"]))
    if hasattr(scene, "compositing_node_group"):  # Blender 5: the compositor is a node group
        tree = bpy.data.node_groups.new("Crypto test", "CompositorNodeTree")
        scene.compositing_node_group = tree
        tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        sink = tree.nodes.new("NodeGroupOutput").inputs[0]
    else:  # 4.x: the scene's own tree and a Composite node
        scene.use_nodes = True
        tree = scene.node_tree
        tree.nodes.clear()
        sink = tree.nodes.new("CompositorNodeComposite").inputs["Image"]
    node = tree.nodes.new("CompositorNodeCryptomatteV2")
    node.source = "IMAGE"
    node.image = image
    assert node.layer_name == "ViewLayer.CryptoObject"  # from our header's name attribute
    node.matte_id = "Square,Tri"
    tree.links.new(node.outputs["Matte"], sink)
    scene.render.use_compositing = True
    im = scene.render.image_settings
    if hasattr(im, "media_type"):
        im.media_type = "IMAGE"
    im.file_format, im.color_depth, im.color_mode = "OPEN_EXR", "32", "RGBA"
    scene.render.use_file_extension = False
    scene.render.filepath = str(tmp_path / "matte.exr")
    bpy.ops.render.render(write_still=True)
    matte = exr_io.read_planes(tmp_path / "matte.exr")[0]["R"]
    ours = file_mattes(renders["ours"], "CryptoObject")
    want = ours[cm.name_to_id("Square")] + ours[cm.name_to_id("Tri")]
    assert want.sum() > 50
    np.testing.assert_allclose(matte, want, atol=1e-6)


def test_cached_subpasses_give_the_same_cryptomatte(tmp_path):
    """Ids are float32 bit patterns: a cache that stored them in half float or a lossy codec, or
    dropped the subpass headers (the manifests), would change the result.  Rendered into a cache,
    then loaded from it: the same planes bit for bit, the same header."""
    bpy = pytest.importorskip("bpy")
    import scenes  # noqa: F401
    import scene_kit
    from addon.blender import jobs

    from addon.core.settings import SamplingSettings

    settings = SamplingSettings(subpasses=8, samples=1, filter=FILTER, pattern="best-candidate")
    first = jobs.render_frame("shift", crypto_scene(bpy, scene_kit), settings, cache_dir=tmp_path)
    again = jobs.render_frame("shift", crypto_scene(bpy, scene_kit), settings, cache_dir=tmp_path)
    assert first.rendered == 8 and again.cached == 8 and again.rendered == 0
    crypto = sorted(n for n in first.passes if ".Crypto" in n)
    assert len(crypto) == 16 and crypto == sorted(n for n in again.passes if ".Crypto" in n)
    for name in crypto:
        assert first.passes[name].tobytes() == again.passes[name].tobytes(), name
    assert again.header == first.header
    assert sorted(json.loads(again.header[
        f"cryptomatte/{cm.layer_key('ViewLayer.CryptoObject')}/manifest"])) == sorted(OBJECTS)
