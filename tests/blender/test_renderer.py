"""The Cycles subpass renderer against real Cycles (bpy 5.0.1, CPU), on tiny scenes."""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.blender.jobs import subpass_files, subpass_job  # noqa: E402
from addon.blender.scene_state import snapshot  # noqa: E402
from addon.core import exr_io  # noqa: E402
from addon.core.camera_shift import fit_size  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402


def render(scene, offsets=None, **kw):
    opts = {k: kw.pop(k) for k in list(kw) if k in (
        "cache_dir", "refilter_only", "progress", "cancel", "on_subpass", "frame")}
    n = len(offsets) if offsets is not None else kw.pop("subpasses", 4)
    settings = SamplingSettings(subpasses=n, **{"samples": 1, "filter": "box", **kw})
    return jobs.render_frame("shift", scene, settings, offsets=offsets, **opts)


def native(scene, filter_type, width, samples):
    """Cycles' own render of the same scene, denoiser off, read back through EXR."""
    c, r = scene.cycles, scene.render
    c.pixel_filter_type, c.filter_width, c.samples = filter_type, width, samples
    c.use_denoising = False
    c.use_adaptive_sampling = False
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    r.use_file_extension = False
    r.filepath = "/dev/shm/custom_sampling_native_test.exr"
    bpy.ops.render.render(write_still=True)
    return exr_io.read_exr(r.filepath)[0]


# -- camera shift --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "width, height, aspect, fit, percentage",
    [(40, 24, (1, 1), "AUTO", 100), (24, 40, (2, 1), "VERTICAL", 100), (50, 30, (1, 2), "HORIZONTAL", 60)],
)
def test_sampled_positions_match_the_analytic_raster_mapping(width, height, aspect, fit, percentage):
    scene = scenes.coordinate_scene(width, height, ortho_scale=8.0)
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = aspect
    scene.render.resolution_percentage = percentage
    cam = scene.camera.data
    cam.sensor_fit = fit
    cam.shift_x, cam.shift_y = 0.05, -0.03  # the user's own shift must be kept
    user_shift = (cam.shift_x, cam.shift_y)  # as stored (float32)
    offsets = np.array([[0.5, 0.5], [0.1, 0.8], [0.93, 0.07], [0.0, 0.0]])
    w, h = width * percentage // 100, height * percentage // 100
    pax, pay = aspect
    f = fit_size(w, h, pax, pay, fit)
    s = cam.ortho_scale
    px = np.arange(w)[None, :]
    py = np.arange(h)[:, None]

    def errors(img, ox, oy):
        x = (px + ox - w / 2) * s * pax / f + 0.05 * s
        y = (h / 2 - (py + oy)) * s * pay / f - 0.03 * s
        return (np.abs(img[..., 0] - scenes.OFFSET - x) / (s * pax / f),
                np.abs(img[..., 1] - scenes.OFFSET - y) / (s * pay / f))

    # Cycles puts sample 0 of a pixel exactly at the filter centre, so a one-subpass render
    # (sample 0 only) shows the shift itself, free of the point filter's own scatter.
    for ox, oy in offsets:
        got = []
        render(scene, np.array([[ox, oy]]), on_subpass=lambda k, img: got.append(img.copy()))
        ex, ey = errors(got[0], ox, oy)
        assert ex.max() < 1e-3 and ey.max() < 1e-3, ((ox, oy), ex.max(), ey.max())
    # Later samples scatter around the offset (measured rms ~0.008 px under Cycles' narrowest
    # Gaussian), without bias: the mean error over the frame stays far below 1e-3 px.
    got = []
    render(scene, offsets, on_subpass=lambda k, img: got.append(img.copy()))
    for k, (ox, oy) in enumerate(offsets):
        ex, ey = errors(got[k], ox, oy)
        assert np.median(ex) < 0.02 and np.median(ey) < 0.02, (k, np.median(ex), np.median(ey))
    assert (cam.shift_x, cam.shift_y) == user_shift


# -- decorrelated subpasses ----------------------------------------------------------------
def test_subpasses_at_the_centre_average_to_cycles_own_render():
    scene = scenes.lit_scene(32, 24)
    subs = []
    out = render(scene, np.full((4, 2), 0.5), samples=2, on_subpass=lambda k, img: subs.append(img.copy()))
    assert not np.array_equal(subs[0], subs[1]), "subpasses repeat the same noise"
    reference = native(scene, "GAUSSIAN", 0.01, 8)
    np.testing.assert_allclose(out.pixels, reference, atol=2e-5)
    np.testing.assert_allclose(np.mean(subs, axis=0), reference, atol=2e-5)


# -- independent reference: Cycles' BOX filter ---------------------------------------------
def test_box_from_64_jittered_subpasses_matches_cycles_box_filter():
    scene = scenes.checker_scene(32, 24)
    out = render(scene, subpasses=64, pattern="jittered", seed=3)
    reference = native(scene, "BOX", 1.0, 1024)
    err = np.abs(out.pixels[..., :3] - reference[..., :3])
    # 64 jittered samples of a straight edge: the box integral is off by at most a few 1e-2.
    print(f"box vs Cycles BOX 1024 spp: mean |err| {err.mean():.4f}, max {err.max():.4f}")
    assert err.mean() < 0.01 and err.max() < 0.12, (err.mean(), err.max())
    # The test can fail: squeezing the same samples into the top-left quarter of each pixel
    # (a wrong shift scale) is clearly detected.
    offsets = SamplingSettings(subpasses=64, pattern="jittered", seed=3).offsets()
    squeezed = render(scene, offsets * 0.5)
    assert np.abs(squeezed.pixels[..., :3] - reference[..., :3]).mean() > 2 * err.mean()


# -- scene-state guard ---------------------------------------------------------------------
class Boom(RuntimeError):
    pass


def _raise(*_a, **_k):
    raise Boom("injected")


@pytest.mark.parametrize("stage", ["progress", "cancel", "read_exr", "accumulate", "subpass_callback"])
def test_every_touched_setting_is_restored_after_a_failure(stage, monkeypatch):
    scene = scenes.lit_scene(32, 24)
    scene.render.use_border = True
    scene.render.border_min_x, scene.render.border_max_x = 0.1, 0.7
    scene.cycles.samples, scene.cycles.seed = 37, 5
    scene.render.filepath = "//user_output_"
    before = snapshot(scene)
    kwargs = {}
    if stage == "progress":
        calls = []
        kwargs["progress"] = lambda p: calls.append(p) or (len(calls) == 2 and _raise())
    elif stage == "cancel":
        kwargs["cancel"] = iter([False, False, True, True]).__next__
    elif stage == "read_exr":
        monkeypatch.setattr(subpass_files.exr_io, "read_exr", _raise)
    elif stage == "accumulate":
        monkeypatch.setattr(subpass_job.Accumulator, "add", _raise)
    else:
        kwargs["on_subpass"] = _raise
    expected = jobs.RenderCancelled if stage == "cancel" else Boom
    with pytest.raises(expected):
        render(scene, subpasses=4, **kwargs)
    after = snapshot(scene)
    assert after == before
    assert not list(Path(jobs.fast_temp_dir()).glob(f"cs_{os.getpid()}_*.exr")), "temp files left"


def test_restored_after_success_and_blend_on_disk_untouched(tmp_path):
    scene = scenes.checker_scene()
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    digest = hashlib.sha256(blend.read_bytes()).hexdigest()
    scene = bpy.context.scene
    before = snapshot(scene)
    render(scene, subpasses=2)
    assert snapshot(scene) == before
    assert hashlib.sha256(blend.read_bytes()).hexdigest() == digest


# -- bad scenes ----------------------------------------------------------------------------
def test_panoramic_camera_and_wrong_engine_are_refused():
    scene = scenes.checker_scene()
    scene.camera.data.type = "PANO"
    with pytest.raises(jobs.RenderError, match="PANO"):
        render(scene)
    scene.camera.data.type = "ORTHO"
    scene.render.engine = "BLENDER_WORKBENCH"
    with pytest.raises(jobs.RenderError, match="CYCLES"):
        render(scene)
    scene.render.engine = "CYCLES"
    scene.camera = None
    with pytest.raises(jobs.RenderError, match="no active camera"):
        render(scene)


# -- border, alpha -------------------------------------------------------------------------
@pytest.mark.parametrize("crop", [True, False])
def test_border_render_equals_that_region_of_the_full_render(crop):
    scene = scenes.checker_scene(48, 36)
    full = render(scene, subpasses=4, filter="mitchell", pattern="best-candidate").pixels
    scene.render.use_border = True
    scene.render.use_crop_to_border = crop
    scene.render.border_min_x, scene.render.border_max_x = 0.21, 0.74
    scene.render.border_min_y, scene.render.border_max_y = 0.3, 0.9
    x0, y0, x1, y1 = jobs.border_rect(scene)
    assert (x0, x1) == (int(np.float32(0.21) * np.float32(48)), int(np.float32(0.74) * np.float32(48)))
    part = render(scene, subpasses=4, filter="mitchell", pattern="best-candidate").pixels
    if crop:
        assert part.shape == (y1 - y0, x1 - x0, 4)
        np.testing.assert_allclose(part, full[y0:y1, x0:x1], atol=1e-6)
    else:
        assert part.shape == full.shape
        np.testing.assert_allclose(part[y0:y1, x0:x1], full[y0:y1, x0:x1], atol=1e-6)
        assert not part[:y0].any() and not part[:, :x0].any()


def test_film_transparency_reconstructs_alpha():
    scene = scenes.lit_scene(32, 24)
    bpy.data.objects["Plane"].hide_render = True
    scene.render.film_transparent = True
    out = render(scene, subpasses=8, pattern="jittered", filter="box")
    alpha = out.pixels[..., 3]
    assert out.stats["uncovered_pixels"] == 0 and out.metadata["uncovered_pixels"] == 0
    assert alpha.min() == 0.0 and alpha.max() == pytest.approx(1.0)
    assert ((alpha > 0.05) & (alpha < 0.95)).any(), "edge pixels should have fractional coverage"


def test_every_persistent_data_subpass_equals_a_fresh_render_of_its_subset():
    """Persistent data must not hand back stale pixels: with it on, a render that changed only
    ``sample_offset`` was seen to return the previous image, so compare each subpass with a
    fresh (non-persistent) Cycles render of the same shift and sample subset."""
    from addon.core.camera_shift import offset_to_shift

    scene = scenes.lit_scene(48, 36)
    offsets = np.array([[0.5, 0.5], [0.3, 0.7], [0.3, 0.7], [0.9, 0.1]])
    subs = []
    render(scene, offsets, samples=2, on_subpass=lambda k, img: subs.append(img.copy()))
    c, r, cam = scene.cycles, scene.render, scene.camera.data
    c.pixel_filter_type, c.filter_width = "GAUSSIAN", 0.01
    c.samples, c.use_sample_subset, c.sample_subset_length = 8, True, 2
    r.use_persistent_data = False
    for k, o in enumerate(offsets):
        cam.shift_x, cam.shift_y = offset_to_shift(o, 48, 36)
        c.sample_offset = 2 * k
        fresh = native(scene, "GAUSSIAN", 0.01, 8)
        assert np.array_equal(subs[k], fresh), k
    assert not np.array_equal(subs[1], subs[2]), "same offset, different subset: noise must differ"


def test_a_view_layer_sample_count_does_not_replace_the_subpass_samples():
    """view_layer.samples overrides the scene's count in a plain render (measured: 256 spp
    instead of 1); the subpasses' sample subsets keep it out, so the render is unchanged."""

    scene = scenes.lit_scene(24, 16)  # path traced: the sample count shows in the noise
    st = SamplingSettings(pattern="jittered", subpasses=2, samples=1, filter="box")
    plain = jobs.render_frame("shift", scene, st).pixels
    scene.view_layers[0].samples = 9
    before = snapshot(scene)
    overridden = jobs.render_frame("shift", scene, st).pixels
    assert snapshot(scene) == before and scene.cycles.use_layer_samples == "USE"
    assert np.array_equal(plain, overridden)
