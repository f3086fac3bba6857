"""Adaptive subpasses, the noise probe and the per-subpass Cycles settings, against real Cycles.

Tiny renders (<= 96x72, 1-4 samples).  The flat-and-detail scene is built in-process by
scripts/make_adaptive_scene.py, the same builder that writes blend/flat_and_detail.blend.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from render_cli import assert_refused, run_cli  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.blender.jobs import adaptive_job as ar  # noqa: E402
from addon.blender.jobs import noise_probe  # noqa: E402
from addon.blender.scene_state import snapshot, view_layer_pass_attrs  # noqa: E402
from addon.core import exr_io  # noqa: E402
from addon.core.adaptive import AdaptiveSettings  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import make_adaptive_scene  # noqa: E402

K = 8
# The fast patience settings: at K = 8 the default ones would let few tiles stop.
FAST = dict(patience=2, patience_near=6)
FIRST_STOP = max(AdaptiveSettings().min_subpasses, 1 + FAST["patience"])  # earliest stop


def flat_scene(w=96, h=72):
    return make_adaptive_scene.build((w, h))


def settings(**kw):
    return SamplingSettings(**{"subpasses": K, "samples": 1, "filter": "mitchell", **kw})


def adaptive(**kw):
    return AdaptiveSettings(**{"target_error": 0.0, "tile_size": 8, **FAST, **kw})


class RenderLog:
    """Every Cycles render's border (as frame pixels) and the settings that matter during it."""

    def __init__(self, scene):
        self.scene = scene
        self.renders = []

    def __enter__(self):
        bpy.app.handlers.render_pre.append(self._pre)
        return self

    def __exit__(self, *exc):
        bpy.app.handlers.render_pre.remove(self._pre)

    def _pre(self, *_args):
        r, c = self.scene.render, self.scene.cycles
        layer = self.scene.view_layers[0]
        self.renders.append({
            "border": jobs.border_rect(self.scene),
            "motion_blur": r.use_motion_blur, "dof": self.scene.camera.data.dof.use_dof,
            "layer_motion_blur": layer.use_motion_blur,
            "passes": {a: getattr(layer, a) for a in view_layer_pass_attrs(layer)},
            "combined": layer.use_pass_combined, "denoise": c.use_denoising,
            "compositing": r.use_compositing, "sequencer": r.use_sequencer,
            "persistent": r.use_persistent_data, "offset": c.sample_offset, "seed": c.seed,
            "subset": c.sample_subset_length,
        })


# -- adaptive = uniform where tiles stay active -------------------------------------------------
def test_adaptive_equals_uniform_wherever_every_tile_stayed_active(tmp_path):
    scene = flat_scene()
    uniform = jobs.render_frame("shift", scene, settings())
    with RenderLog(scene) as log:
        # "regions": at 96x72 the cost model would rather render whole frames (see the next test).
        out = jobs.render_frame("shift", scene, settings(), adaptive=adaptive(merge="regions"))
    counts = out.subpass_counts
    assert counts.shape == (72, 96) and counts.min() == FIRST_STOP and counts.max() == K
    assert 0.05 < (counts == K).mean() < 0.7, "the flat regions should stop, the detail should not"
    # Flat tiles with no detail within the filter's reach are exact after the first subpasses,
    # so at a zero target the whole adaptive image is the uniform one, bit for bit.
    np.testing.assert_array_equal(out.pixels, uniform.pixels)
    assert len(log.renders) == out.rendered >= K
    meta = out.metadata["adaptive"]
    assert meta["work_fraction"] < 0.8 and meta["min_subpasses_got"] == FIRST_STOP
    # The partial renders really were partial.
    borders = [r["border"] for r in log.renders]
    assert sum(b != (0, 0, 96, 72) for b in borders) > 0


def test_tiles_marked_done_get_no_further_samples_and_keep_their_prefix():
    scene = scenes.lit_scene(64, 48)  # path traced: tiles stop at different counts
    s = settings(samples=2)
    ad = adaptive(target_error=0.02, merge="regions")
    job_log = []
    with ar.adaptive_render(scene, s, ad) as job:
        while (task := job.next_task()) is not None:
            job_log.append((task, job.planner.sampler.active.copy()))
            job.prepare_task(task)
            bpy.ops.render.render(write_still=True)
            job.collect_task(task)
        out = job.finish()
        sampler = job.planner.sampler
    final = sampler.counts
    assert len(np.unique(final)) >= 2, np.unique(final)
    for task, active in job_log:
        needed = sampler.grid.pixel_mask(active, sampler.margin)
        x0, y0, x1, y1 = task.rect
        assert needed[y0:y1, x0:x1].all(), f"{task} rendered pixels that no active tile reads"
        assert not (active & (final <= task.subpass)).any()
    # Every pixel is the uniform render with its own number of subpasses (a prefix).
    for n in np.unique(out.subpass_counts):
        where = out.subpass_counts == n
        ref = jobs.render_frame("shift", scene, settings(samples=2, subpasses=int(n)))
        np.testing.assert_allclose(out.pixels[where], ref.pixels[where], rtol=1e-6, atol=1e-6)


def test_auto_renders_whole_frames_when_partial_rounds_would_not_pay():
    scene = flat_scene(48, 36)  # tiny: the fixed cost of each render outweighs the pixels saved
    with RenderLog(scene) as log:
        out = jobs.render_frame("shift", scene, settings(), adaptive=adaptive(overhead_pixels=4096.0))
    assert all(r["border"] == (0, 0, 48, 36) for r in log.renders) and len(log.renders) == K
    # The uniform fallback: while every round is the whole frame anyway, quiet tiles do not stop
    # (their next subpass costs nothing more), so nothing is stored or split and the render is
    # the uniform one, sample for sample.
    meta = out.metadata["adaptive"]
    assert meta["work_fraction"] == 1.0 and meta["min_subpasses_got"] == K
    np.testing.assert_array_equal(out.pixels, jobs.render_frame("shift", scene, settings()).pixels)


def test_measured_render_overhead_merges_small_renders():
    """The fixed cost per render comes from the frame's own partial renders."""
    scene = flat_scene()
    out = jobs.render_frame("shift", scene, settings(), adaptive=adaptive())
    used = out.metadata["adaptive"]["overhead_pixels_used"]
    assert used >= 1.0 and math.log2(used) == int(math.log2(used))  # a power of two: stable plans
    np.testing.assert_array_equal(out.pixels, jobs.render_frame("shift", scene, settings()).pixels)


def test_non_progressive_patterns_are_refused_for_adaptive():
    scene = flat_scene(32, 24)
    with pytest.raises(jobs.RenderError, match="'jittered' is not progressive"):
        jobs.render_frame("shift", scene, settings(pattern="jittered"), adaptive=adaptive())


# -- cache and re-filter ---------------------------------------------------------------------------
def test_adaptive_cache_refilters_without_rendering_and_shares_full_subpasses(tmp_path):
    scene = flat_scene()
    ad = adaptive(merge="regions")
    first = jobs.render_frame("shift", scene, settings(), adaptive=ad, cache_dir=tmp_path)
    assert first.rendered > 0 and first.cached == 0
    # Same filter: the schedule is replayed from the cache, bit for bit, nothing rendered.
    again = jobs.render_frame("shift", scene, settings(), adaptive=ad, cache_dir=tmp_path, refilter_only=True)
    assert again.rendered == 0 and again.metadata["adaptive"]["replayed"]
    np.testing.assert_array_equal(again.pixels, first.pixels)
    # Another filter re-filters the same samples: where all subpasses went, that is the uniform
    # render with that filter.
    lanczos = jobs.render_frame("shift", scene, settings(filter="lanczos"), adaptive=ad, cache_dir=tmp_path,
                                 refilter_only=True)
    assert lanczos.rendered == 0
    full = lanczos.subpass_counts == K
    ref = jobs.render_frame("shift", scene, settings(filter="lanczos"))
    np.testing.assert_allclose(lanczos.pixels[full], ref.pixels[full], atol=1e-6)
    # The full subpasses the adaptive render made are the uniform cache's too.
    uniform = jobs.render_frame("shift", scene, settings(), cache_dir=tmp_path)
    assert uniform.cached == FIRST_STOP and uniform.rendered == K - FIRST_STOP


def test_missing_renders_reads_the_cache_only(tmp_path):
    # The panel asks this on redraws: from the schedule and cache records, with no job built.
    scene = flat_scene(48, 36)
    ad = adaptive(merge="regions")
    assert ar.missing_renders(scene, settings(), ad, tmp_path) is None  # nothing cached yet
    first = jobs.render_frame("shift", scene, settings(), adaptive=ad, cache_dir=tmp_path)
    assert ar.missing_renders(scene, settings(), ad, tmp_path) == 0
    partial = sorted(tmp_path.rglob("subpass_*.json"))
    records = [p for p in partial if p.parent.name != jobs.CacheKey(scene, settings()).entry(tmp_path).path.name]
    assert records, "the adaptive render stored no partial subpasses"
    records[0].unlink()
    assert ar.missing_renders(scene, settings(), ad, tmp_path) == 1
    assert first.rendered > 0


def test_refilter_of_an_adaptive_render_that_was_never_made_is_an_error(tmp_path):
    scene = flat_scene(32, 24)
    with pytest.raises(jobs.RenderError, match="cannot re-filter"):
        jobs.render_frame("shift", scene, settings(), adaptive=adaptive(), cache_dir=tmp_path, refilter_only=True)


# -- noise probe -------------------------------------------------------------------------------------
def test_noise_probe_triggers_on_an_emission_only_scene(tmp_path):
    scene = scenes.checker_scene(32, 24)
    with RenderLog(scene) as log:
        out = jobs.render_frame("shift", scene, settings(samples=4), noise_probe=True, cache_dir=tmp_path)
    assert out.notes == [jobs.NOISE_FREE_NOTE]
    assert out.metadata["noise_free"] is True and out.metadata["samples_per_subpass"] == 1
    assert out.metadata["requested_samples_per_subpass"] == 4
    # Two probe renders (one sample, two seeds), then K - 1 subpasses: probe 1 *is* subpass 0.
    assert len(log.renders) == 2 + K - 1
    assert [r["seed"] for r in log.renders[:2]] == [scene.cycles.seed, scene.cycles.seed + 1]
    assert all(r["subset"] == 1 for r in log.renders)
    np.testing.assert_array_equal(out.pixels, jobs.render_frame("shift", scene, settings(samples=1)).pixels)
    # The verdict is remembered with the cache: the next render does not probe again.
    with RenderLog(scene) as log:
        again = jobs.render_frame("shift", scene, settings(samples=4), noise_probe=True, cache_dir=tmp_path)
    assert len(log.renders) == 0 and again.cached == K and again.notes == [jobs.NOISE_FREE_NOTE]
    assert jobs.missing_subpasses(scene, settings(samples=4), tmp_path, noise_probe=True) == []


def test_noise_probe_does_not_trigger_on_a_path_traced_scene():
    scene = scenes.lit_scene(32, 24)
    with RenderLog(scene) as log:
        out = jobs.render_frame("shift", scene, settings(samples=2, subpasses=4), noise_probe=True)
    assert out.notes == [] and out.metadata["noise_free"] is False
    assert out.metadata["samples_per_subpass"] == 2 and len(log.renders) == 2 + 4
    # The probe leaves no trace in the result.
    np.testing.assert_array_equal(out.pixels, jobs.render_frame("shift", scene, settings(samples=2, subpasses=4)).pixels)
    assert scene.cycles.seed == 0


def test_the_noise_probe_of_a_tall_frame_renders_a_band_first():
    # A path-traced frame of 64 rows or more: the two seeds already differ in the middle band of
    # rows, so the probe costs two renders of that band and never renders the whole frame.
    scene = scenes.lit_scene(48, 64)
    with RenderLog(scene) as log:
        out = jobs.render_frame("shift", scene, settings(samples=2, subpasses=4), noise_probe=True)
    assert out.metadata["noise_free"] is False and out.metadata["samples_per_subpass"] == 2
    band = noise_probe.band_rect((0, 0, 48, 64))
    assert band == (0, 28, 48, 36)
    assert [r["border"] for r in log.renders[:2]] == [band, band]
    assert [r["seed"] for r in log.renders[:2]] == [scene.cycles.seed, scene.cycles.seed + 1]
    assert len(log.renders) == 2 + 4 and all(r["border"] == (0, 0, 48, 64) for r in log.renders[2:])
    np.testing.assert_array_equal(out.pixels, jobs.render_frame("shift", scene, settings(samples=2, subpasses=4)).pixels)
    # Noise-free: the band's two images are identical, which proves nothing about the rest of the
    # frame, so the whole frame is probed too; its first image is subpass 0 at N = 1.
    card = scenes.checker_scene(48, 64)
    with RenderLog(card) as log:
        out = jobs.render_frame("shift", card, settings(samples=4), noise_probe=True)
    assert out.metadata["noise_free"] is True and out.metadata["samples_per_subpass"] == 1
    assert [r["border"] for r in log.renders[:4]] == [band, band, (0, 0, 48, 64), (0, 0, 48, 64)]
    assert len(log.renders) == 4 + K - 1
    np.testing.assert_array_equal(out.pixels, jobs.render_frame("shift", card, settings(samples=1)).pixels)


def test_noise_probe_with_adaptive_on_the_flat_and_detail_scene():
    scene = flat_scene(64, 48)
    out = jobs.render_frame("shift", scene, settings(samples=4), adaptive=adaptive(), noise_probe=True)
    assert out.notes == [jobs.NOISE_FREE_NOTE]
    ref = jobs.render_frame("shift", scene, settings(samples=1))
    np.testing.assert_array_equal(out.pixels, ref.pixels)


# -- no wasted Cycles work per subpass -----------------------------------------------------------------
@pytest.mark.compat
def test_unused_passes_denoising_and_compositing_are_off_while_motion_blur_and_dof_stay():
    scene = scenes.lit_scene(32, 24)
    layer = scene.view_layers[0]
    # EEVEE's passes, which Cycles never renders; the user's Cycles passes are rendered and
    # reconstructed (tests/blender/test_render_passes.py).
    for attr in ("use_pass_shadow", "use_pass_subsurface_direct", "use_pass_subsurface_color"):
        setattr(layer, attr, True)
    scene.render.use_motion_blur = True
    scene.camera.data.dof.use_dof = True
    scene.camera.data.dof.focus_distance = 6.0
    scene.cycles.use_denoising = True
    scene.render.use_compositing = True
    scene.render.use_persistent_data = False
    before = snapshot(scene)
    assert before["view_layers['ViewLayer'].use_pass_shadow"] is True  # the guard knows the passes
    with RenderLog(scene) as log:
        out = jobs.render_frame("shift", scene, settings(samples=1, subpasses=2))
    for r in log.renders:
        assert not any(r["passes"].values()), r["passes"]
        assert r["combined"] and r["motion_blur"] and r["dof"] and r["layer_motion_blur"]
        assert not r["denoise"] and not r["compositing"] and not r["sequencer"] and r["persistent"]
    assert snapshot(scene) == before
    # Combined does not depend on the other passes.
    for attr in ("use_pass_shadow", "use_pass_subsurface_direct", "use_pass_subsurface_color"):
        setattr(layer, attr, False)
    np.testing.assert_array_equal(jobs.render_frame("shift", scene, settings(samples=1, subpasses=2)).pixels, out.pixels)


# -- command line ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def flat_blend(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "flat.blend"
    flat_scene(64, 48)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def test_cli_adaptive_writes_the_subpass_map_and_refilters_from_the_cache(flat_blend, tmp_path):
    cache = tmp_path / "cache"
    common = [flat_blend, "--subpasses", K, "--samples", 4, "--adaptive", "--target-error", 0.001,
              "--tile-size", 8, "--patience", 2, "--patience-near", 6, "--cache", cache,
              # At this size "auto" renders whole frames, and then no tile stops (uniform fallback).
              "--merge", "regions"]
    p = run_cli(*common, "--out", tmp_path / "a.exr", "--subpass-map", tmp_path / "n.png")
    assert p.returncode == 0, p.stderr
    assert jobs.NOISE_FREE_NOTE in p.stdout and "subpasses per pixel on average" in p.stdout
    assert (tmp_path / "n.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = exr_io.read_exr(tmp_path / "a.exr")[2]
    assert meta["adaptive"]["mode"] == "target" and meta["noise_free"] is True
    p = run_cli(*common, "--filter", "gaussian", "--refilter", "--out", tmp_path / "b.exr",
                "--subpass-map", tmp_path / "n.exr")
    assert p.returncode == 0, p.stderr
    assert "0 rendered" in p.stdout and "replayed from the cache" in p.stdout
    counts, names, _ = exr_io.read_exr(tmp_path / "n.exr")
    assert names == ("Y",) and counts.min() == FIRST_STOP and counts.max() == K
    p = run_cli(flat_blend, "--subpasses", 4, "--samples", 1, "--adaptive", "--time-budget", 30,
                "--out", tmp_path / "c.exr", "--quiet")
    assert p.returncode == 0, p.stderr
    assert exr_io.read_exr(tmp_path / "c.exr")[2]["adaptive"]["time_budget"] == 30.0


@pytest.mark.parametrize("args, message", [
    (["--adaptive", "--target-error", "-1"], "--target-error -1.0 must be >= 0"),
    (["--adaptive", "--time-budget", "0"], "--time-budget 0.0 must be > 0"),
    (["--adaptive", "--target-error", "1", "--time-budget", "3"], "not allowed with"),
    (["--target-error", "0.1"], "--target-error needs --adaptive"),
    (["--adaptive", "--noise-threshold", "0"], "--noise-threshold 0.0 must be > 0"),
    (["--adaptive", "--noise-threshold", "0.01", "--target-error", "0"], "not allowed with"),
    (["--adaptive", "--merge", "union"], "--merge 'union'"),
    (["--adaptive", "--tile-size", "2"], "--tile-size 2"),
    (["--adaptive", "--min-subpasses", "1"], "--min-subpasses 1"),
    (["--adaptive", "--patience", "0"], "--patience 0"),
    (["--adaptive", "--pattern", "jittered"], "'jittered' is not progressive"),
    (["--budget", "8"], "--budget needs --adaptive"),
    (["--overhead-pixels", "8"], "--overhead-pixels needs --adaptive"),
    (["--adaptive", "--overhead-pixels", "-1"], "--overhead-pixels -1.0 must be >= 0"),
    (["--adaptive", "--budget", "0.5"], "--budget 0.5 is below one subpass a pixel; the smallest valid budget is 4"),
    (["--adaptive", "--budget", "3"], "--budget 3.0 is below the pilot of 4 subpasses every pixel gets first; the smallest valid budget is 4"),
    (["--adaptive", "--budget", "3", "--min-subpasses", "1"], "--min-subpasses 1"),
    (["--adaptive", "--budget", "8", "--subpasses", "4"], "a budget of 8 mean subpasses exceeds the 4 subpasses a pixel may get"),
    (["--adaptive", "--budget", "8", "--budget-metric", "psnr"], "--budget-metric 'psnr' is not a budget metric"),
    (["--adaptive", "--budget", "8", "--time-budget", "3"], "not allowed with"),
])
def test_cli_bad_adaptive_input_exits_2_with_one_line(flat_blend, tmp_path, args, message):
    p = run_cli(flat_blend, "--out", tmp_path / "x.exr", *args)
    assert_refused(p, message, tmp_path / "x.exr")


def test_cli_says_when_a_pattern_change_of_k_re_renders(flat_blend, tmp_path):
    cache = tmp_path / "cache"
    base = [flat_blend, "--samples", 1, "--cache", cache, "--out", tmp_path / "x.exr"]
    assert run_cli(*base, "--subpasses", 4).returncode == 0
    p = run_cli(*base, "--subpasses", 6)
    assert "4 of 6 subpasses cached" in p.stdout and "(2 rendered, 4 from cache" in p.stdout
    assert run_cli(*base, "--subpasses", 4, "--pattern", "jittered").returncode == 0
    p = run_cli(*base, "--subpasses", 6, "--pattern", "jittered")
    assert "'jittered' is not progressive" in p.stdout and "(6 rendered, 0 from cache" in p.stdout


def test_the_saved_scene_is_small_and_rebuilds_to_the_same_fingerprint():
    path = ROOT / "blend" / "flat_and_detail.blend"
    assert path.is_file() and path.stat().st_size < 1 << 20
    from addon.blender.scene_fingerprint import scene_fingerprint

    def tiny_render(scene):
        scene.render.resolution_x, scene.render.resolution_y = 32, 24
        return jobs.render_frame("shift", scene, settings(subpasses=2)).pixels

    bpy.ops.wm.open_mainfile(filepath=str(path))
    same_version = tuple(bpy.data.version[:2]) == tuple(bpy.app.version_file[:2])
    on_disk = scene_fingerprint(bpy.context.scene)
    on_disk_pixels = tiny_render(bpy.context.scene)
    built = make_adaptive_scene.build()
    if same_version:
        assert scene_fingerprint(built) == on_disk
    # Saved by bpy 4.2 (as every blend/ file): another version's versioning changes unrelated
    # settings, so the file must render what the script builds.
    np.testing.assert_array_equal(tiny_render(built), on_disk_pixels)


# -- the noise threshold on path-traced scenes ----------------------------------------------------------
def bh(**kw):
    return SamplingSettings(**{"subpasses": 16, "samples": 4, "filter": "blackman-harris", **kw})


def test_tiles_retire_on_a_path_traced_scene_at_the_default_noise_threshold():
    scene = scenes.lit_scene(64, 48)
    ad = AdaptiveSettings(tile_size=8, merge="regions", **FAST)  # Cycles' 0.01 threshold by default
    assert ad.mode == "noise" and ad.noise_threshold == 0.01
    out = jobs.render_frame("shift", scene, bh(), adaptive=ad)
    meta, counts = out.metadata["adaptive"], out.subpass_counts
    assert meta["mode"] == "noise" and meta["noise_threshold"] == 0.01
    assert counts.min() < 16 and counts.max() == 16 and meta["work_fraction"] < 0.9, meta
    # Every pixel is the uniform render with its own number of subpasses (a prefix).
    for n in np.unique(counts):
        where = counts == n
        ref = jobs.render_frame("shift", scene, bh(subpasses=int(n)))
        np.testing.assert_allclose(out.pixels[where], ref.pixels[where], rtol=1e-6, atol=1e-6)


def test_the_estimate_predicts_the_measured_error_of_a_path_traced_render():
    # Per tile, the halves' estimate of the RMS error of a uniform K-subpass render against the
    # RMSE measured from a reference of 16x the samples under another Cycles seed.  Their
    # means over the tiles agree within a factor of 1.5 (measured 1.27: the estimate is a little
    # cautious, see ``estimate``), and tile by tile they correlate (measured 0.95 in log).
    from addon.core.adaptive import filter_reach, pixel_kernel
    from addon.core.adaptive.estimate import ErrorEstimate
    from addon.core.adaptive.tiles import TileGrid

    scene = scenes.lit_scene(64, 48)
    s = bh(subpasses=8, samples=2)
    images = []
    out = jobs.render_frame("shift", scene, s, on_subpass=lambda k, img: images.append(img.copy()))
    scene.cycles.seed += 1000
    ref = jobs.render_frame("shift", scene, bh(pattern="jittered", subpasses=32, samples=8, seed=3)).pixels
    f = s.make_filter()
    reach = filter_reach(f.radius)
    grid = TileGrid(48, 64, 8)
    est = ErrorEstimate(grid, AdaptiveSettings(target_error=1.0), reach, pixel_kernel(f, reach))
    for k, img in enumerate(images):
        est.stats.update(0, 0, img, np.ones((48, 64), bool), k + 1)
    tiles = np.ones(grid.shape, bool)
    estimated = est.tile_errors(tiles, np.full(grid.shape, len(images)), np.full(grid.shape, np.inf), 0)
    sq = ((out.pixels[..., :3] - ref[..., :3]) ** 2).mean(axis=-1)
    # The reference's own noise (1/16 of the tested variance) is taken out of the measurement.
    measured = np.sqrt(grid.reduce_sum(sq) / grid.pixels * (1 - 1 / 16))
    ratio = float(np.sqrt((estimated ** 2).mean() / (measured ** 2).mean()))
    assert 1 / 1.5 < ratio < 1.5, f"estimated / measured RMS error = {ratio:.3f}"
    # And tile by tile the two go together: the noisy tiles are the ones estimated noisy.
    lit = (estimated > 0) & (measured > 0)  # the black sky is exact in both
    assert lit.mean() > 0.5
    assert np.corrcoef(np.log(estimated[lit]), np.log(measured[lit]))[0, 1] > 0.6


def wire_scene(w=64, h=48):
    """lit_scene with a short, thin, bright emissive wire on a flat, evenly lit part of the floor:
    about 0.15 px thick and 7 px long, so most subpass offsets miss it."""
    scene = scenes.lit_scene(w, h)
    bpy.ops.mesh.primitive_cylinder_add(radius=0.004, depth=0.4, location=(0.0, -1.5, 0.05),
                                        rotation=(0.0, math.pi / 2, 0.0), vertices=6)
    wire = bpy.context.active_object
    mat = bpy.data.materials.new("Wire")
    if mat.node_tree is None:  # Blender < 5.0 creates materials without nodes
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    nodes.clear()
    emit, out = nodes.new("ShaderNodeEmission"), nodes.new("ShaderNodeOutputMaterial")
    emit.inputs["Strength"].default_value = 200.0
    mat.node_tree.links.new(emit.outputs[0], out.inputs[0])
    wire.data.materials.append(mat)
    # Seen by the camera only: it must not light the floor around it.
    for ray in ("visible_diffuse", "visible_glossy", "visible_transmission", "visible_volume_scatter",
                "visible_shadow"):
        setattr(wire, ray, False)
    return scene


def test_a_thin_bright_sub_pixel_emitter_in_a_flat_tile_is_not_lost():
    scene = wire_scene()
    s = bh()
    uniform = jobs.render_frame("shift", scene, s)
    without = scenes.lit_scene(64, 48)
    plain = jobs.render_frame("shift", without, s).pixels
    scene = wire_scene()
    out = jobs.render_frame("shift", scene, s, adaptive=AdaptiveSettings(merge="regions", **FAST))
    # Where the wire is: pixels it brightens by more than 0.15 in the uniform render.
    wire = (uniform.pixels[..., :3] - plain[..., :3]).sum(axis=-1) > 0.15
    assert 3 < wire.sum() < 40, wire.sum()
    counts = out.subpass_counts
    assert counts.min() < 16, "the flat floor should have stopped somewhere"
    # The wire keeps sampling, and its energy is kept: the adaptive image there matches the
    # uniform one (measured: all 16 subpasses; the tile mean alone stopped it after 15, 6 % off).
    assert np.median(counts[wire]) == 16, counts[wire]
    got, want = out.pixels[wire][:, :3].sum(), uniform.pixels[wire][:, :3].sum()
    assert abs(got / want - 1) < 0.03, (got, want)


def test_a_budget_renders_its_mean_subpasses_where_the_error_is_and_replays_from_the_cache(tmp_path):
    scene = scenes.lit_scene(64, 48)
    path = tmp_path / "lit.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    # The fixed cost pinned and the merge fixed: measured, they follow the machine's load, and under
    # load the planner found a uniform share cheapest (the schedule then depends on timing alone).
    common = [path, "--samples", 2, "--adaptive", "--budget", 6, "--tile-size", 8, "--merge", "regions",
              "--overhead-pixels", 64, "--cache", tmp_path / "c"]
    p = run_cli(*common, "--out", tmp_path / "a.exr", "--subpass-map", tmp_path / "n.exr")
    assert p.returncode == 0, p.stderr
    image, _, meta = exr_io.read_exr(tmp_path / "a.exr")
    ad = meta["adaptive"]
    # Without --subpasses the most a pixel gets is 4x the budget; the pilot is 4.
    assert meta["subpasses"] == 24 and ad["mode"] == "budget" and ad["budget"] == 6.0 and ad["min_subpasses_got"] >= 4
    # What it rendered (margins included) is the budget, give or take the last round.
    assert 5.0 <= ad["rendered_pixel_fraction"] * 24 <= 7.0, ad
    counts = exr_io.read_exr(tmp_path / "n.exr")[0][..., 0]
    assert counts.max() > counts.min()  # not a uniform render
    # The schedule is kept: a re-filter replays it, renders nothing, and gives the same image.
    p = run_cli(*common, "--refilter", "--out", tmp_path / "b.exr")
    assert p.returncode == 0, p.stderr
    assert "0 rendered" in p.stdout and np.array_equal(exr_io.read_exr(tmp_path / "b.exr")[0], image)
