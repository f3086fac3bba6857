"""Denoising: OIDN through Blender's compositor on each pixel's own filter-placed samples
(Combined, albedo and normal), and its blend with the filtered image.  Real Cycles renders, the
real compositor, real EXR files."""
from pathlib import Path

import numpy as np
import pytest

import bpy

from addon.blender import denoise as dn
from addon.blender import jobs
from addon.blender.jobs import RenderError
from addon.blender.scene_state import _owners
from addon.core import denoising
from addon.core.settings import SamplingSettings

import scenes

ROOT = Path(__file__).resolve().parents[2]
DATA = ("scenes", "images", "node_groups", "objects", "meshes", "materials", "worlds", "cameras", "lights", "texts")


def data_names():
    """What bpy.data holds, less "Render Result", which every Cycles render (ours too) leaves."""
    return {k: sorted(x.name for x in getattr(bpy.data, k) if getattr(x, "type", None) != "RENDER_RESULT")
            for k in DATA}


def scene_settings(scene):
    """Every setting the jobs save and restore (SceneStateGuard's list), plus the Denoising Data switch."""
    values = {f"{name}.{attr}": getattr(owner, attr) for name, owner, attrs in _owners(scene)
              for attr in attrs if hasattr(owner, attr)}
    values["denoising_store_passes"] = scene.view_layers[0].cycles.denoising_store_passes
    return values


def rmse(a, b):
    return float(np.sqrt(np.mean((a[..., :3].astype(np.float64) - b[..., :3]) ** 2)))


def test_compositor_route_is_exact_and_leaves_nothing():
    """The route in and out of the compositor (images, Image node, output, EXR) changes no value
    (colour space, alpha, orientation), and removes everything it made from bpy.data."""
    scenes.reset()
    h, w = 24, 40
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx / w, yy / h, 3.0 * (xx > 2 * yy), np.where(xx < 7, 0.25, 1.0)], -1).astype(np.float32)
    before = data_names()
    out = dn.passthrough(img)
    assert out.dtype == np.float32 and out.shape == img.shape
    assert np.array_equal(out, img)
    # Denoising a noisy copy of the same image: closer to the clean one, alpha untouched.
    rng = np.random.default_rng(1)
    noisy = img.copy()
    noisy[..., :3] += rng.normal(0, 0.2, (h, w, 3)).astype(np.float32)
    albedo = np.full((h, w, 3), 0.8, np.float32)
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = 1
    smooth = img.copy()
    smooth[..., 2] = 0.5  # no edge the albedo and normal do not explain
    noisy[..., 2] += 0.5 - img[..., 2]
    den = dn.denoise(noisy, albedo, normal)
    assert rmse(den, smooth) < 0.6 * rmse(noisy, smooth)
    assert np.array_equal(den[..., 3], noisy[..., 3])
    assert data_names() == before


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="'foo'.*'oidn'"):
        denoising.check_denoiser("foo")
    with pytest.raises(ValueError, match="'SHARP'"):
        denoising.check_prefilter("SHARP")
    img = np.zeros((4, 6, 4), np.float32)
    with pytest.raises(dn.DenoiseError, match="albedo is 5x4, the image 6x4"):
        dn.denoise(img, np.zeros((4, 5, 3), np.float32), np.zeros((4, 5, 3), np.float32))
    with pytest.raises(dn.DenoiseError, match="normal image needs an albedo"):
        dn.denoise(img, None, np.zeros((4, 6, 3), np.float32))
    bad = img.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(dn.DenoiseError, match="1 non-finite"):
        dn.denoise(bad)
    with pytest.raises(dn.DenoiseError, match="quality 'ULTRA' is not one of"):
        dn.denoise(img, quality="ULTRA")
    scene = scenes.lit_scene(16, 12)
    st = SamplingSettings(subpasses=2, samples=1)
    with pytest.raises(ValueError, match="'foo'"):
        jobs.make_job("shift", scene, st, denoise="foo")
    with pytest.raises(RenderError, match="mode 'atlas'"):
        jobs.make_job("atlas", scene, st, denoise="oidn")


@pytest.fixture(scope="module")
def noisy_scene_renders():
    """A tiny path-traced scene at low K: ours (Blackman-Harris 1.5) denoised, and Cycles'
    own converged, undenoised render with the same pixel filter as the reference."""
    from kit import native  # scripts/kit, on the path through tests/scenes.py

    scene = scenes.lit_scene(64, 48)
    scene.cycles.device = "CPU"
    settings = scene_settings(scene)
    st = SamplingSettings(pattern="best-candidate", subpasses=4, samples=2, filter="cycles-blackman-harris")
    before = data_names()
    out = jobs.render_frame("shift", scene, st, denoise="oidn", noise_probe=False)
    after = (data_names(), scene_settings(scene))
    ref = native.render(scene, "BLACKMAN_HARRIS", 1.5, 512, seed=91).pixels
    return dict(out=out, ref=ref, before=(before, settings), after=after, scene=scene)


def test_denoising_reduces_rmse_at_low_k(noisy_scene_renders):
    r = noisy_scene_renders
    out, ref = r["out"], r["ref"]
    layer = out.view_layer
    noisy = np.stack([out.passes[f"{layer}.Noisy Image.{c}"] for c in "RGBA"], -1)
    e_noisy, e_den = rmse(noisy, ref), rmse(out.pixels, ref)
    print(f"RMSE vs 512 spp: noisy {e_noisy:.4f}, denoised {e_den:.4f}")
    # Measured: 0.0657 -> 0.0387 (x0.59) in 5.0.1, 0.0696 -> 0.0566 (x0.81) in 4.2.23, whose
    # error here is mostly what no denoiser removes (without albedo and normal: x0.99).
    assert e_den < 0.85 * e_noisy
    assert out.metadata["denoise"]["denoiser"] == "oidn"
    assert out.metadata["denoise"]["prefilter"] == denoising.DEFAULT_PREFILTER
    assert "denoise" in out.timings
    for name, channels in ((denoising.ALBEDO_PASS, "RGB"), (denoising.NORMAL_PASS, "XYZ")):
        for c in channels:
            assert out.passes[f"{layer}.{name}.{c}"].shape == out.pixels.shape[:2]


def test_user_scene_and_blend_data_unchanged(noisy_scene_renders):
    r = noisy_scene_renders
    (data_before, settings_before), (data_after, settings_after) = r["before"], r["after"]
    assert settings_before["denoising_store_passes"] is False
    assert settings_after == settings_before
    assert data_after == data_before


def test_denoised_exr_has_cycles_layout(noisy_scene_renders, tmp_path):
    """Combined (denoised) and Noisy Image in one multilayer EXR, as a Cycles render with Denoising
    Data writes them; Blender itself loads it as a multilayer image."""
    from addon.blender.output import write_render
    from addon.core import exr_io

    out = r = noisy_scene_renders["out"]
    path = write_render(tmp_path / "d.exr", out)
    planes, _ = exr_io.read_planes(path)
    layer = r.view_layer
    assert np.array_equal(np.stack([planes[f"{layer}.Combined.{c}"] for c in "RGBA"], -1), out.pixels)
    assert {f"{layer}.Noisy Image.{c}" for c in "RGBA"} <= set(planes)
    img = bpy.data.images.load(str(path))
    try:
        img.size[:]  # reads the file: its type is known once it is read
        assert img.type == "MULTILAYER"
    finally:
        bpy.data.images.remove(img)


def test_refusals_before_rendering(tmp_path):
    scene = scenes.lit_scene(16, 12)
    st = SamplingSettings(subpasses=2, samples=1)
    from addon.core.adaptive import AdaptiveSettings

    with pytest.raises(RenderError, match="adaptive"):
        jobs.make_job("shift", scene, st, denoise="oidn", adaptive=AdaptiveSettings())
    assert scene.view_layers[0].cycles.denoising_store_passes is False


def test_command_line_denoise(tmp_path):
    """render.py --denoise writes one EXR with the denoised Combined and the Noisy Image; a bad
    denoiser or a mode without Denoising Data is refused, naming it, before anything is written."""
    from render_cli import assert_refused, run_cli
    from addon.core import exr_io

    blend = scenes.saved_scene(tmp_path / "lit.blend", scenes.lit_scene, 32, 24)
    out = tmp_path / "out.exr"
    assert_refused(run_cli(blend, "--denoise", "foo", "--out", out), "'foo' is not a denoiser", out)
    assert_refused(run_cli(blend, "--denoise", "--mode", "atlas", "--pattern", "best-candidate", "--out", out),
                   "mode 'atlas' has no denoising (--denoise)", out)
    p = run_cli(blend, "--subpasses", "2", "--samples", "1", "--no-noise-probe", "--denoise", "--out", out)
    assert p.returncode == 0, p.stderr
    planes, header = exr_io.read_planes(out)
    assert header["metadata"]["denoise"]["prefilter"] == "ACCURATE"
    assert {f"ViewLayer.{n}.{c}" for n in ("Combined", "Noisy Image") for c in "RGBA"} <= set(planes)
    assert not np.array_equal(planes["ViewLayer.Combined.R"], planes["ViewLayer.Noisy Image.R"])


def test_panel_denoise_checkbox(tmp_path):
    """The panel's Denoise checkbox: the Render button writes the denoised EXR with its Noisy
    Image, and the scene (Denoising Data switch included) is restored."""
    import addon
    from addon.blender.scene_state import snapshot
    from addon.core import exr_io

    addon.register()
    try:
        scene = scenes.lit_scene(32, 24)
        cs = scene.custom_sampling
        cs.subpasses, cs.samples, cs.noise_probe, cs.use_cache = 2, 1, False, False
        cs.output_path = str(tmp_path / "result.exr")
        cs.denoise = True
        before = snapshot(scene), scene.view_layers[0].cycles.denoising_store_passes
        assert bpy.ops.custom_sampling.render() == {"FINISHED"}
        assert (snapshot(scene), scene.view_layers[0].cycles.denoising_store_passes) == before
        planes, header = exr_io.read_planes(tmp_path / "result.exr")
        assert header["metadata"]["denoise"]["denoiser"] == "oidn"
        assert "ViewLayer.Noisy Image.R" in planes and "ViewLayer.Denoising Albedo.R" in planes
    finally:
        addon.unregister()


def test_a_half_float_cache_denoises_to_the_same_image_rendered_or_cached(tmp_path):
    """The denoiser's input is a film sensor, so it sees each subpass as the film does: its
    albedo rounded to half as the cache will give it back, whether rendered now or loaded."""
    scene = scenes.lit_scene(32, 24)
    st = SamplingSettings(subpasses=4, samples=2, filter="gaussian")
    from addon.core.subpass_cache import SubpassCache

    cache = SubpassCache(tmp_path / "cache", half=True)
    fresh = jobs.render_frame("shift", scene, st, cache_dir=cache, denoise="oidn")
    again = jobs.render_frame("shift", scene, st, cache_dir=cache, denoise="oidn")
    assert (fresh.rendered, again.cached) == (4, 4)
    assert fresh.pixels.tobytes() == again.pixels.tobytes()
    assert fresh.passes.keys() == again.passes.keys()
    for name in fresh.passes:
        assert fresh.passes[name].tobytes() == again.passes[name].tobytes(), name


@pytest.fixture(scope="module")
def checker_box():
    """The noise-free checker card's box reconstruction (what --denoise fed OIDN before)."""
    scene = scenes.checker_scene(48, 36, checker_scale=0.4)
    st = SamplingSettings(pattern="best-candidate", subpasses=64, samples=1, filter="box")
    return jobs.render_frame("shift", scene, st, noise_probe=False).pixels


@pytest.mark.parametrize("filt, margin", [("mitchell", 1.0), ("gaussian", 0.75), ("cycles-blackman-harris", 0.75)])
def test_denoised_checker_converges_to_its_own_filter(filt, margin, checker_box):
    """On the noise-free checker card (squares of about 9 px), OIDN's output alone is near the
    chosen filter's plain reconstruction (the Noisy Image) and farther from the box's, which is
    what it denoised before.  Measured, to its filter and to the box: Mitchell 0.029 and 0.032
    (Mitchell is nearly as sharp as the box: the two plain images are 0.024 apart), Gaussian
    0.023 and 0.040, Blackman-Harris 0.016 and 0.028."""
    scene = scenes.checker_scene(48, 36, checker_scale=0.4)
    st = SamplingSettings(pattern="best-candidate", subpasses=64, samples=1, filter=filt)
    out = jobs.render_frame("shift", scene, st, denoise="oidn-alone", noise_probe=False)
    noisy = np.stack([out.passes[f"{out.view_layer}.Noisy Image.{c}"] for c in "RGBA"], -1)
    e_own, e_box = rmse(out.pixels, noisy), rmse(out.pixels, checker_box)
    plain_to_box = rmse(noisy, checker_box)
    print(f"{filt}: denoised to its filter {e_own:.4f}, to the box {e_box:.4f} (filter to box {plain_to_box:.4f})")
    assert e_own < margin * e_box
    assert out.metadata["placement"] == "filter" and out.metadata["denoise"]["denoiser_calls"] == 1


def test_command_line_denoise_refilters_from_its_own_cache(tmp_path):
    """--denoise renders filter-placed subpasses under their own cache key; --refilter --denoise
    finds them (the cache report looks for the job's entry) and writes the same EXR, the
    ensemble's Denoise Weight pass with it."""
    from render_cli import run_cli
    from addon.core import exr_io

    blend = scenes.saved_scene(tmp_path / "lit.blend", scenes.lit_scene, 32, 24)
    cache = tmp_path / "cache"
    args = ["--subpasses", "4", "--samples", "1", "--no-noise-probe", "--denoise", "--cache", cache]
    first = run_cli(blend, *args, "--out", tmp_path / "a.exr")
    assert first.returncode == 0, first.stderr
    again = run_cli(blend, *args, "--refilter", "--out", tmp_path / "b.exr")
    assert again.returncode == 0, again.stderr
    a, header = exr_io.read_planes(tmp_path / "a.exr")
    b, _ = exr_io.read_planes(tmp_path / "b.exr")
    assert a.keys() == b.keys() and all(np.array_equal(a[n], b[n]) for n in a)
    weight = a["ViewLayer.Denoise Weight.V"]
    assert weight.min() >= 0 and weight.max() <= 1
    assert header["metadata"]["placement"] == "filter"
    assert header["metadata"]["denoise"]["denoiser_calls"] == 3
    assert header["metadata"]["denoise"]["half_quality"] == dn.HALF_QUALITY


def test_support_auto_gives_the_blend_its_filtered_image():
    """With --support auto the ensemble blends OIDN's image with the error-aware one: the
    Noisy Image is the film's image with its selection, and the result lies between the two."""
    scene = scenes.lit_scene(32, 24)
    st = SamplingSettings(subpasses=8, samples=1, filter="cycles-blackman-harris", support="auto")
    out = jobs.render_frame("shift", scene, st, denoise="oidn", noise_probe=False)
    layer = out.view_layer
    noisy = np.stack([out.passes[f"{layer}.Noisy Image.{c}"] for c in "RGBA"], -1)
    weight = out.passes[f"{layer}.{denoising.WEIGHT_PASS}.V"]
    alone = jobs.render_frame("shift", scene, st, denoise="oidn-alone", noise_probe=False)
    assert np.array_equal(alone.passes[f"{layer}.Noisy Image.R"], noisy[..., 0])  # same subpasses, same film
    blend = noisy[..., :3] + weight[..., None] * (alone.pixels[..., :3] - noisy[..., :3])
    assert np.allclose(out.pixels[..., :3], blend, atol=1e-5)
    assert "support_widened" in out.metadata and out.metadata["denoise"]["denoiser_calls"] == 3
    assert denoising.WEIGHT_PASS not in " ".join(alone.passes)


def test_filter_placement_is_refused_where_samples_are_placed_otherwise():
    from addon.core.adaptive import AdaptiveSettings

    scene = scenes.lit_scene(16, 12)
    st = SamplingSettings(subpasses=4, samples=1, placement="filter")
    with pytest.raises(RenderError, match="placement 'filter' moves uniform camera-shift subpasses; mode 'shift' "
                                          "with adaptive subpasses"):
        jobs.make_job("shift", scene, st, adaptive=AdaptiveSettings())
    with pytest.raises(RenderError, match="mode 'atlas' places its own samples"):
        jobs.make_job("atlas", scene, SamplingSettings(pattern="best-candidate", subpasses=4, placement="filter"))
