"""What differs between the supported Blender versions (4.2, 4.5, 5.0, 5.2), checked on each.

`make test` runs this file on every version of the matrix (it is in the `compat` subset).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
from render_cli import assert_refused, run_cli  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.blender.scene_state import snapshot  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "blend").glob("*.blend"))

def test_blender_is_a_supported_version():
    assert bpy.app.version[:2] in {(4, 2), (4, 5), (5, 0), (5, 2)}, bpy.app.version_string


def test_the_shipped_scenes_are_saved_in_the_format_blender_4_2_reads():
    """Blender 5.0 writes a new file header ('BLENDER17-01v0500') that 4.2 calls "not a blend
    file"; the scenes are saved by 4.2 (scripts/make_scenes.py under bpy 4.2.23), which every
    newer version reads.  Checked here so that a scene re-saved by 5.0 fails on 5.0 too."""
    import zstandard  # a dependency of the bpy wheel

    assert SHIPPED, "blend/ has no scenes"
    for path in SHIPPED:
        raw = path.read_bytes()
        if raw[:4] == b"\x28\xb5\x2f\xfd":  # zstd-compressed, as make_scenes saves them
            raw = zstandard.ZstdDecompressor().stream_reader(raw).read(12)
        assert raw[:7] == b"BLENDER" and raw[7:8] in (b"-", b"_") and raw[9:12].isdigit(), (path.name, raw[:17])
        assert int(raw[9:12]) <= 402, f"{path.name} saved by Blender {raw[9:12].decode()}; 4.2 cannot read it"


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_scene_loads_and_renders_a_tiny_frame(path):
    bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False)
    scene = bpy.context.scene
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 16, 12, 100
    out = jobs.render_frame("shift", scene, SamplingSettings(pattern="jittered", subpasses=2, samples=1,
                                                             filter="box"))
    assert out.pixels.shape == (12, 16, 4)
    assert np.isfinite(out.pixels).all() and out.pixels[..., :3].max() > 0, path.name


def test_subpasses_keep_the_users_sampling_pattern_and_layer_samples():
    """Blender 4.2 has no sample subsets; there the subpasses render with Tabulated Sobol and
    ignore the view layer's sample count, and the scene gets both back afterwards."""
    scene = scenes.lit_scene(16, 12)
    c = scene.cycles
    c.sampling_pattern, c.use_layer_samples = "AUTOMATIC", "USE"
    scene.view_layers[0].samples = 9
    before = snapshot(scene)
    st = SamplingSettings(pattern="jittered", subpasses=4, samples=2, filter="box")
    out = jobs.render_frame("shift", scene, st)
    assert snapshot(scene) == before
    assert (c.sampling_pattern, c.use_layer_samples) == ("AUTOMATIC", "USE")
    assert out.pixels.shape == (12, 16, 4)


@pytest.mark.skipif(bpy.app.version >= (4, 5, 0), reason="custom cameras exist from Blender 4.5 on")
@pytest.mark.parametrize("mode", ["camera", "atlas", "mapped"])
def test_the_per_pixel_modes_are_refused_with_the_version_named(tmp_path, mode):
    scene = scenes.checker_scene(16, 12)
    reason = jobs.mode_unavailable_reason(scene, mode)
    assert reason and "Blender 4.5" in reason and bpy.app.version_string in reason, reason
    blend = tmp_path / "checker.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    out = tmp_path / "out.exr"
    p = run_cli(blend, "--mode", mode, "--subpasses", 4, "--samples", 1, "--filter", "box", "--out", out)
    assert_refused(p, f"need custom cameras, new in Blender 4.5 (this is Blender {bpy.app.version_string})", out)


@pytest.mark.skipif(bpy.app.version < (4, 5, 0), reason="custom cameras are new in Blender 4.5")
def test_the_per_pixel_modes_are_available_from_4_5_on():
    scene = scenes.checker_scene(16, 12)
    assert jobs.mode_unavailable_reason(scene, "atlas") is None
