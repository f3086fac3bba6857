"""Real Cycles renders through the OSL offset camera (tiny images, few samples)."""
import functools

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from addon.blender import jobs, osl_camera  # noqa: E402
from addon.blender.jobs import per_pixel_job as ppr  # noqa: E402

render_camera_mode = functools.partial(jobs.render_frame, "camera")
render_atlas = functools.partial(jobs.render_frame, "atlas")
render_mapped = functools.partial(jobs.render_frame, "mapped")
from addon.blender.scene_state import snapshot  # noqa: E402
from addon.core import filters, image_plane_patterns as ipp  # noqa: E402
from addon.core.exr_io import read_exr  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

pytestmark = pytest.mark.skipif(osl_camera.custom_camera_unavailable() is not None,
                                reason="no custom cameras in this Blender")


def _native(scene, tmp_path, samples=1, seed=0, pixel_filter=("GAUSSIAN", 0.01)):
    """Blender's own camera under the same point filter, as the reference."""
    c, r = scene.cycles, scene.render
    c.pixel_filter_type, c.filter_width = pixel_filter
    c.samples, c.use_denoising, c.seed = samples, False, seed
    c.use_adaptive_sampling = False
    r.image_settings.file_format, r.image_settings.color_depth = "OPEN_EXR", "32"
    r.filepath = str(tmp_path / f"native_{seed}.exr")
    r.use_file_extension = False
    bpy.ops.render.render(write_still=True)
    return read_exr(r.filepath)[0][..., :4]


def _camera_state(scene):
    cam = scene.camera.data
    return ({a: getattr(cam, a) for a in osl_camera.CAMERA_ATTRS + ("shift_x", "lens")},
            dict(cam.cycles_custom.items()), len(bpy.data.texts))


def _slots(fn, scene, settings, offsets, **kw):
    got = {}
    out = fn(scene, settings, offsets=offsets, on_slot=lambda k, im: got.__setitem__(k, im.copy()),
             **kw)
    return out, got


@pytest.mark.parametrize("form", ["dense", "tiled"])
@pytest.mark.parametrize("fn,kw", [(render_camera_mode, {}), (render_atlas, {"group": 3}),
                                   (render_atlas, {"group": 2})])
def test_samples_land_on_per_pixel_offsets(fn, kw, form):
    # dense: offsets through the EXR texture; tiled: compiled into the shader (partial tiles at
    # the frame's edge, and with group 2 a padded slot in the second render).
    W, H = 16, 12
    scene = scenes.coordinate_scene(W, H)  # ortho scale 8: 0.5 world units per pixel
    if form == "dense":
        off = np.random.default_rng(0).random((3, H, W, 2))
    else:
        off = ipp.tiled_offsets("best-candidate", W, H, 3, seed=4, tile=8, tiles=2)
    before, cam_before = snapshot(scene), _camera_state(scene)
    _, got = _slots(fn, scene, SamplingSettings(subpasses=3, samples=1), off, **kw)
    off = np.asarray(off)
    assert snapshot(scene) == before and _camera_state(scene) == cam_before
    yy, xx = np.mgrid[0:H, 0:W]
    for k in range(3):
        ex = (xx + off[k, ..., 0] - W / 2) * 0.5 + scenes.OFFSET
        ey = (H / 2 - yy - off[k, ..., 1]) * 0.5 + scenes.OFFSET
        assert np.abs(got[k][..., 0] - ex).max() / 0.5 < 1e-4  # pixels
        assert np.abs(got[k][..., 1] - ey).max() / 0.5 < 1e-4


@pytest.mark.parametrize("setup", ["persp-auto", "persp-vertical-shift", "ortho-shift", "portrait"])
def test_centre_offsets_reproduce_blender_camera(setup, tmp_path):
    W, H = (12, 20) if setup == "portrait" else (20, 12)
    scene = scenes.coordinate_scene(W, H)
    cam = scene.camera.data
    if setup.startswith("persp") or setup == "portrait":
        cam.type, cam.lens, cam.clip_start = "PERSP", 35.0, 0.5
        scene.camera.rotation_euler = (0.3, 0.1, 0.2)
    if setup == "persp-vertical-shift":
        cam.sensor_fit, cam.sensor_height, cam.shift_x, cam.shift_y = "VERTICAL", 20.0, 0.07, -0.05
        scene.render.pixel_aspect_x = 1.25
    if setup == "ortho-shift":
        cam.shift_x, cam.shift_y = 0.1, 0.2
    native = _native(scene, tmp_path)
    _, got = _slots(render_camera_mode, scene, SamplingSettings(subpasses=1, samples=1),
                    np.full((1, H, W, 2), 0.5))
    # Emission = hit position: a 1e-3 world-unit match is far below a pixel here.
    assert np.abs(got[0][..., :3] - native[..., :3]).max() < 2e-3


def _dof_scene(focus_distance, fstop, W=32, H=24):
    """The checker seen at an angle through a perspective camera with depth of field."""
    scene = scenes.checker_scene(W, H)
    cam = scene.camera.data
    cam.type, cam.lens = "PERSP", 30.0
    cam.dof.use_dof, cam.dof.focus_distance, cam.dof.aperture_fstop = True, focus_distance, fstop
    scene.camera.location = (0, -4, 8)
    scene.camera.rotation_euler = (0.5, 0, 0)
    return scene, cam


def test_depth_of_field_matches_within_noise(tmp_path):
    W, H = 32, 24
    scene, cam = _dof_scene(6.0, 0.5, W, H)
    n = 32
    native_a = _native(scene, tmp_path, n, seed=1)
    native_b = _native(scene, tmp_path, n, seed=2)
    sharp = native_a.copy()
    cam.dof.use_dof = False
    sharp = _native(scene, tmp_path, n, seed=1)
    cam.dof.use_dof = True
    _, got = _slots(render_camera_mode, scene, SamplingSettings(subpasses=1, samples=n),
                    np.full((1, H, W, 2), 0.5))
    noise = np.abs(native_a - native_b)[..., :3].mean()
    diff = np.abs(got[0] - native_a)[..., :3].mean()
    blur = np.abs(sharp - native_a)[..., :3].mean()
    assert blur > 3 * noise  # the test can tell DOF from no DOF
    assert diff < 1.5 * noise + 1e-3


def test_render_camera_mode_reconstructs_and_atlas_agrees():
    W, H = 32, 24
    scene = scenes.checker_scene(W, H)
    st = SamplingSettings(pattern="best-candidate", subpasses=4, samples=1, filter="gaussian")
    cam_out = render_camera_mode(scene, st)
    atlas_out = render_atlas(scene, st, group=4)
    assert cam_out.rendered == 4 and atlas_out.rendered == 1
    assert cam_out.pixels.shape == (H, W, 4) and np.isfinite(cam_out.pixels).all()
    # The checker is pure emission, so both modes see the very same samples.
    assert np.abs(cam_out.pixels - atlas_out.pixels).max() < 1e-5
    # Reconstruction of a 0/1 checker: values inside [0, 1], edges anti-aliased (grey pixels).
    v = cam_out.pixels[..., 0]
    assert v.min() > -0.05 and v.max() < 1.05
    assert np.count_nonzero((v > 0.1) & (v < 0.9)) > W  # edges got intermediate values
    assert cam_out.metadata["mode"] == "camera" and atlas_out.metadata["mode"] == "atlas"
    # The default offsets are tiled (compiled into the shader); the same offsets as a dense map
    # go through the EXR texture and the dense accumulator path: the very same image.
    dense = np.asarray(ppr.slot_offsets(st, W, H))
    assert np.array_equal(render_atlas(scene, st, group=4, offsets=dense).pixels,
                          atlas_out.pixels)


def test_unsupported_camera_named_and_scene_restored():
    scene = scenes.coordinate_scene(8, 6)
    scene.camera.data.type = "PANO"
    before = snapshot(scene)
    with pytest.raises(ValueError, match="PANO"):
        render_camera_mode(scene, SamplingSettings(subpasses=1, samples=1))
    assert snapshot(scene) == before and scene.camera.data.type == "PANO"
    scene.camera.data.type = "ORTHO"
    scene.render.use_motion_blur = True
    with pytest.raises(ValueError, match="motion blur"):
        render_camera_mode(scene, SamplingSettings(subpasses=1, samples=1))


def test_render_modes_registry():
    assert set(jobs.MODE_NAMES) == {"shift", "camera", "atlas", "mapped"}
    scene = scenes.coordinate_scene(8, 6)
    assert jobs.mode_unavailable_reason(scene, "camera") is None
    assert jobs.mode_unavailable_reason(scene, "shift") is None
    with pytest.raises(ValueError, match="'warp'"):
        jobs.check_mode("warp")


@pytest.mark.parametrize("clip_start,clip_end", [(0.1, 5.0), (11.0, 100.0), (0.1, 100.0)])
def test_clipping_matches_blender(clip_start, clip_end, tmp_path):
    scene = scenes.coordinate_scene(8, 6)  # the plane is 10 units in front of the camera
    scene.camera.data.clip_start, scene.camera.data.clip_end = clip_start, clip_end
    native = _native(scene, tmp_path)
    _, got = _slots(render_camera_mode, scene, SamplingSettings(subpasses=1, samples=1),
                    np.full((1, 6, 8, 2), 0.5))
    assert np.abs(got[0] - native).max() < 1e-4


def test_render_frame_camera_runs_like_the_blocking_render():
    scene = scenes.checker_scene(16, 12)
    st = SamplingSettings(pattern="poisson-disk", subpasses=2, samples=1, filter="gaussian")
    scene.frame_end = 5
    out = jobs.render_frame("camera", scene, st, cache_dir=None, refilter_only=False, frame=3,
                                     noise_probe=False, progress=None)
    assert out.metadata["frame"] == 3 and scene.frame_current == 1
    with pytest.raises(ValueError, match="has no subpass cache"):
        jobs.render_frame("atlas", scene, st, cache_dir="/tmp/x")


def test_job_steps_like_the_modal_operator_and_cancel_restores(tmp_path):
    # The panel's modal operator drives jobs.make_job through next_task / prepare_task /
    # a Cycles render / collect_task; step it the same way here (blocking renders), then cancel.
    scene = scenes.checker_scene(16, 12)
    st = SamplingSettings(pattern="best-candidate", subpasses=3, samples=1, filter="gaussian")
    before, cam_before = snapshot(scene), _camera_state(scene)
    scene.cycles.tile_size = 16
    tiling = (scene.cycles.use_auto_tile, scene.cycles.tile_size, scene.render.resolution_x)
    seen = []
    with jobs.make_job("atlas", scene, st, group=2, temp_dir=tmp_path,
                               progress=seen.append) as job:
        assert job.renders == 2 and job.group == 2
        assert scene.render.resolution_x == 32
        while (task := job.next_task()) is not None:
            assert not job.task_cached(task)
            path = job.prepare_task(task)
            bpy.ops.render.render(write_still=True)
            assert path.exists()
            job.collect_task(task)
        out = job.finish()
    assert [p.subpass for p in seen] == [1, 2] and seen[-1].total == 2
    assert sorted(job.done) == [0, 1, 2] and out.rendered == 2
    assert np.array_equal(out.pixels, render_atlas(scene, st, group=2).pixels)
    assert snapshot(scene) == before and _camera_state(scene) == cam_before
    assert (scene.cycles.use_auto_tile, scene.cycles.tile_size, scene.render.resolution_x) == tiling
    assert not list(tmp_path.glob("cs_pp_*"))

    calls = []
    with pytest.raises(jobs.RenderCancelled, match="after 1 of 3 renders"):
        render_camera_mode(scene, st, temp_dir=tmp_path,
                               cancel=lambda: calls.append(1) or len(calls) > 1)
    assert snapshot(scene) == before and _camera_state(scene) == cam_before
    assert not list(tmp_path.glob("cs_pp_*"))
    with pytest.raises(ValueError, match="has no noise probe"):
        jobs.make_job("camera", scene, st, noise_probe=True)


def test_too_big_a_shader_falls_back_to_the_texture(monkeypatch):
    # Tiled offsets whose constants would exceed the limit go through the EXR texture instead of
    # the compiled shader: the same samples, so the same image.
    scene = scenes.checker_scene(24, 16)
    st = SamplingSettings(pattern="poisson-disk", subpasses=2, samples=1, filter="mitchell")
    compiled = render_atlas(scene, st, group=2)
    monkeypatch.setattr(ppr, "MAX_SHADER_CONSTANTS", 0)
    texture = render_atlas(scene, st, group=2)
    assert compiled.metadata["offsets_in_shader"] and not texture.metadata["offsets_in_shader"]
    assert np.array_equal(compiled.pixels, texture.pixels)


# -- mapped: one render, Cycles' samples placed on the slots ----------------------------------
@pytest.mark.parametrize("K,N,filt", [(4, 1, "box"), (16, 1, "box"), (4, 4, "box"), (16, 1, "gaussian"),
                                      (8, 2, "triangle")])
def test_mapped_samples_take_each_of_their_pixels_offsets(K, N, filt):
    """Emission = hit position, so a mapped pixel is the mean of the positions its K·N samples
    hit: the mean of its K offsets - each moved through the filter's inverse CDF unless the
    filter is the box - exactly when every offset got N samples."""
    W, H = 16, 12
    scene = scenes.coordinate_scene(W, H)  # 0.5 world units per pixel
    st = SamplingSettings(pattern="best-candidate", subpasses=K, samples=N, filter=filt, seed=2)
    before, cam_before = snapshot(scene), _camera_state(scene)
    out = render_mapped(scene, st)
    assert snapshot(scene) == before and _camera_state(scene) == cam_before
    assert out.rendered == 1 and out.metadata["mode"] == "mapped" and out.metadata["cycles_renders"] == 1
    assert out.metadata["mapped_sampling"] == ("box" if filt == "box" else "filter importance")
    off = np.asarray(ppr.slot_offsets(st, W, H))  # (K, H, W, 2)
    if filt != "box":  # the shader's table (float32) and its linear interpolation, in NumPy
        table = filters.inverse_cdf(st.make_filter()).astype(np.float32).astype(np.float64)
        n = len(table) - 1
        off = np.interp(off.astype(np.float32) * n, np.arange(n + 1), table) + 0.5
    off = off.mean(axis=0)  # (H, W, 2): where the pixel's samples land on average, from its corner
    yy, xx = np.mgrid[0:H, 0:W]
    ex = (xx + off[..., 0] - W / 2) * 0.5 + scenes.OFFSET
    ey = (H / 2 - yy - off[..., 1]) * 0.5 + scenes.OFFSET
    assert np.abs(out.pixels[..., 0] - ex).max() / 0.5 < 1e-4  # pixels
    assert np.abs(out.pixels[..., 1] - ey).max() / 0.5 < 1e-4
    # One offset short of every pixel (a slot taken twice) would be off by ~1/K px somewhere.
    spread = np.asarray(ppr.slot_offsets(st, W, H))[..., 0].std(axis=0).min()
    assert spread / K > 1e-3


def test_mapped_is_the_box_reconstruction_of_the_camera_mode():
    W, H = 32, 24
    scene = scenes.checker_scene(W, H)
    for K in (4, 16):
        st = SamplingSettings(pattern="poisson-disk", subpasses=K, samples=1, filter="box")
        slots = render_camera_mode(scene, st)
        mapped = render_mapped(scene, st)
        assert slots.rendered == K and mapped.rendered == 1
        # Pure emission: the very same samples, averaged by Cycles' film instead of ours.
        assert np.abs(slots.pixels - mapped.pixels).max() < 1e-6
        assert np.count_nonzero((mapped.pixels[..., 0] > 0.05) & (mapped.pixels[..., 0] < 0.95)) > W


def test_mapped_depth_of_field_matches_the_camera_mode_within_noise():
    """The lens sample is what is left of Cycles' lens number after the slot.  The camera mode
    puts the same samples on the same offsets with Cycles' own lens numbers, so two of its
    renders under other seeds differ by lens noise alone: the mapped render must be as close."""
    scene, cam = _dof_scene(3.0, 0.2)
    st = SamplingSettings(pattern="best-candidate", subpasses=16, samples=16, filter="box")
    runs = {}
    for seed in (1, 2):
        scene.cycles.seed = seed
        runs[seed] = render_camera_mode(scene, st).pixels
    mapped = render_mapped(scene, st).pixels
    cam.dof.use_dof = False
    sharp = render_camera_mode(scene, st).pixels
    noise = np.abs(runs[1] - runs[2])[..., :3].mean()
    assert np.abs(sharp - runs[1])[..., :3].mean() > 3 * noise  # the test can tell DOF from no DOF
    assert np.abs(mapped - runs[1])[..., :3].mean() < 1.5 * noise + 1e-3


@pytest.mark.parametrize("change,match", [
    (dict(filter="mitchell"), "filter 'mitchell' has negative lobes"),
    (dict(filter="lanczos"), "filter 'lanczos' has negative lobes"),
    (dict(subpasses=12), "subpasses=12"), (dict(samples=3), "samples=3")])
def test_mapped_refuses_what_the_film_cannot_average(change, match):
    scene = scenes.checker_scene(8, 6)
    before = snapshot(scene)
    st = SamplingSettings(**{"pattern": "best-candidate", "subpasses": 4, "samples": 1, "filter": "box", **change})
    with pytest.raises(ValueError, match=match):
        jobs.render_frame("mapped", scene, st)
    assert snapshot(scene) == before


def test_mapped_refuses_dense_offsets_and_slot_callbacks():
    scene = scenes.checker_scene(8, 6)
    st = SamplingSettings(pattern="best-candidate", subpasses=2, samples=1, filter="box")
    with pytest.raises(ValueError, match="dense offset map"):
        render_mapped(scene, st, offsets=np.full((2, 6, 8, 2), 0.5))
    with pytest.raises(ValueError, match="on_slot"):
        jobs.make_job("mapped", scene, st, on_slot=print)


def test_mapped_gaussian_converges_to_cycles_own_gaussian(tmp_path):
    """Our cycles-gaussian is Cycles' GAUSSIAN pixel filter: importance-sampled through the
    mapped camera at 64 spp it is as close to Cycles' 1024-spp render as Cycles' own 64 spp."""
    W, H = 32, 24
    scene = scenes.checker_scene(W, H)
    ref = _native(scene, tmp_path, 1024, seed=5, pixel_filter=("GAUSSIAN", 1.5))
    native = _native(scene, tmp_path, 64, seed=1, pixel_filter=("GAUSSIAN", 1.5))
    got = render_mapped(scene, SamplingSettings(pattern="best-candidate", subpasses=64, samples=1,
                                                    filter="cycles-gaussian")).pixels
    box = render_mapped(scene, SamplingSettings(pattern="best-candidate", subpasses=64, samples=1,
                                                    filter="box")).pixels
    rmse = lambda a: float(np.sqrt(np.mean((a[..., :3] - ref[..., :3]) ** 2)))  # noqa: E731
    assert rmse(got) < 1.5 * rmse(native) + 1e-3
    assert rmse(box) > 1.5 * rmse(got)  # the test can tell the Gaussian from the box


def test_mapped_undoes_a_scrambling_distance_for_its_render_only():
    """Tabulated Sobol with a scrambling distance below 1 breaks the slot permutation; mapped
    sets it to 1 for its render, says so, and puts the user's value back."""
    W, H = 16, 12
    scene = scenes.coordinate_scene(W, H)
    c = scene.cycles
    c.sampling_pattern, c.scrambling_distance, c.auto_scrambling_distance = "TABULATED_SOBOL", 0.2, False
    st = SamplingSettings(pattern="best-candidate", subpasses=4, samples=1, filter="box", seed=2)
    out = render_mapped(scene, st)
    off = np.asarray(ppr.slot_offsets(st, W, H)).mean(axis=0)
    xx = np.mgrid[0:H, 0:W][1]
    ex = (xx + off[..., 0] - W / 2) * 0.5 + scenes.OFFSET
    assert np.abs(out.pixels[..., 0] - ex).max() / 0.5 < 1e-4  # every pixel still got its 4 offsets
    assert (c.scrambling_distance, c.auto_scrambling_distance) == (pytest.approx(0.2), False)
    assert any("scrambling distance 0.2 set to 1" in n for n in out.notes) and out.metadata["notes"] == out.notes
    c.scrambling_distance = 1.0
    assert render_mapped(scene, st).notes == []
