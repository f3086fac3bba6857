"""Blender 5.2's native pixel jitter (``scene.cycles.use_pixel_jitter``) against real Cycles.

What it does was measured for docs/pixel_jitter.md; these tests keep checking the two facts the
renderer's choice rests on, and that a user's jitter setting cannot move our subpasses:
- with ``scene["override_pixel_jitter_sample"] = (jx, jy)`` every sample of a render sits at
  raster (x - jx, y - jy) (Blender rows bottom-up): our offset (ox, oy) is (-jx, 1 + jy), exactly,
  whatever the pixel filter;
- it re-hashes the seed with a count of the session's updates, so with persistent data the same
  subpass rendered twice in one session comes back with other noise.  That is why the renderer
  keeps the camera shift and switches the jitter off (cycles_setup.disable_native_pixel_jitter).
Older versions have no such property and skip.
"""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.core import exr_io  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

pytestmark = pytest.mark.skipif(
    "use_pixel_jitter" not in bpy.context.scene.cycles.bl_rna.properties,
    reason=f"scene.cycles.use_pixel_jitter is new in Blender 5.2 (this is {bpy.app.version_string})",
)

W, H, SCALE = 40, 24, 8.0
OFFSETS = [(0.1, 0.8), (0.93, 0.07), (0.5, 0.5)]


def positions(img):
    """Each pixel's sample position inside its square (x right, y down) from the coordinate scene."""
    unit = SCALE / W
    x = (img[..., 0] - scenes.OFFSET) / unit + W / 2 - np.arange(W)[None, :]
    y = H / 2 - (img[..., 1] - scenes.OFFSET) / unit - np.arange(H)[:, None]
    return x, y


def plain_render(scene, path):
    c, r = scene.cycles, scene.render
    c.use_denoising = c.use_adaptive_sampling = False
    r.image_settings.file_format, r.image_settings.color_depth = "OPEN_EXR", "32"
    r.use_file_extension = False
    r.filepath = str(path)  # an RNA write: an ID property change alone does not re-sync
    bpy.ops.render.render(write_still=True)
    return exr_io.read_exr(r.filepath)[0]


@pytest.mark.parametrize("pixel_filter", [("GAUSSIAN", 0.01), ("BLACKMAN_HARRIS", 1.5)])
def test_the_override_puts_every_sample_exactly_at_its_point(tmp_path, pixel_filter):
    scene = scenes.coordinate_scene(W, H, ortho_scale=SCALE)
    c = scene.cycles
    c.pixel_filter_type, c.filter_width = pixel_filter
    c.use_pixel_jitter = True
    scene.render.use_persistent_data = False
    c.samples = 16  # the mean of 16 samples: any spread of the filter would show
    for k, (ox, oy) in enumerate(OFFSETS):
        scene["override_pixel_jitter_sample"] = (-ox, oy - 1.0)
        x, y = positions(plain_render(scene, tmp_path / f"{k}.exr"))
        # 3e-4 px: float32 holds the coordinate emission to 2e-5 px, and 16 samples add up in
        # float32; the point filter (jitter off) put these means up to 0.1 px off (measured).
        assert np.abs(x - ox).max() < 3e-4 and np.abs(y - oy).max() < 3e-4, (ox, oy)


def test_with_persistent_data_the_same_subpass_renders_other_noise(tmp_path):
    """The reason the renderer does not use the override (docs/pixel_jitter.md)."""
    scene = scenes.lit_scene(24, 16)
    c, r = scene.cycles, scene.render
    c.samples, c.use_sample_subset, c.sample_subset_length = 8, True, 2
    c.sample_offset = 2
    scene["override_pixel_jitter_sample"] = (-0.5, -0.5)
    r.use_persistent_data = True
    for jitter in (False, True):
        c.use_pixel_jitter = jitter
        first = plain_render(scene, tmp_path / f"{jitter}a.exr")
        again = plain_render(scene, tmp_path / f"{jitter}b.exr")
        if jitter:
            assert not np.array_equal(first, again), "Cycles no longer re-seeds per update: revisit"
        else:
            assert np.array_equal(first, again)


def test_subpasses_keep_their_offsets_when_the_scene_has_pixel_jitter_on():
    """Left on, the jitter replaced the filter and moved samples 0.4-0.6 px off (measured)."""
    scene = scenes.coordinate_scene(W, H, ortho_scale=SCALE)
    scene.cycles.use_pixel_jitter = True
    scene["override_pixel_jitter_sample"] = (0.3, -0.2)
    got = []
    jobs.render_frame("shift", scene, SamplingSettings(subpasses=len(OFFSETS), samples=1, filter="box"),
                      offsets=np.array(OFFSETS), on_subpass=lambda k, img: got.append(img.copy()))
    for k, (ox, oy) in enumerate(OFFSETS):
        ex, ey = (np.abs(v - o) for v, o in zip(positions(got[k]), (ox, oy)))
        if k == 0:  # sample 0 sits at the filter centre: the shift alone
            assert ex.max() < 1e-3 and ey.max() < 1e-3, (ox, oy)
        # Later samples scatter by the point filter's ~0.008 px rms (test_renderer.py's bound).
        assert np.median(ex) < 0.02 and np.median(ey) < 0.02, (ox, oy)
    assert scene.cycles.use_pixel_jitter is True, "the user's setting comes back"
