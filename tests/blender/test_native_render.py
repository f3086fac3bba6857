"""kit.native: Cycles' own render, with persistent data on, never hands back a stale image.

Persistent data keeps the synced scene between renders (the subpass renderer uses it too, so
that both sides of a timing comparison skip the same re-sync).  It once returned the previous
image for a render that changed only the sample count; so each render here changes one
setting after a persistent render of the old one and must equal a fresh, non-persistent render
of the new one (and differ from the previous image).
"""
from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

from kit import native  # noqa: E402

FILTER = ("BLACKMAN_HARRIS", 1.5)


def fresh(scene, samples):
    """The same render without persistent data: Cycles syncs the scene from scratch."""
    return native._render(scene, *FILTER, samples, None, persistent=False).pixels


def check(scene, previous, samples):
    """A persistent render of the changed scene: new pixels, those of a fresh render."""
    image = native.render(scene, *FILTER, samples).pixels
    assert image.shape == (24, 32, 4) and np.isfinite(image).all()
    assert not np.array_equal(image, previous), "the previous image came back"
    assert np.array_equal(image, fresh(scene, samples))
    return image


def test_persistent_renders_equal_fresh_ones_when_one_setting_changes():
    pytest.importorskip("bpy")
    import scenes
    from addon.blender.jobs import render_frame
    from addon.core.camera_shift import offset_to_shift
    from addon.core.settings import SamplingSettings

    scene = scenes.lit_scene(32, 24)  # path traced: the samples and the seed show in the noise
    before = native.stale_rerenders
    previous = native.render(scene, *FILTER, 4).pixels

    previous = check(scene, previous, 8)  # only the sample count

    previous = native.render(scene, *FILTER, 8).pixels  # persistent again, at the old seed
    scene.cycles.seed += 1
    previous = check(scene, previous, 8)  # only the seed

    previous = native.render(scene, *FILTER, 8).pixels
    cam = scene.camera.data
    cam.shift_x, cam.shift_y = offset_to_shift((0.2, 0.8), 32, 24)
    previous = check(scene, previous, 8)  # only the camera shift (a subpixel offset)

    # After a subpass job (point filter, sample subsets, shifts; persistent data on), whose
    # last subpass is the image that must not come back; the scene is as before the job.
    subpasses = []
    render_frame("shift", scene, SamplingSettings(pattern="jittered", subpasses=2, samples=1, filter="box"),
                    on_subpass=lambda k, image: subpasses.append(np.array(image)))
    after_job = check(scene, subpasses[-1], 8)
    assert np.array_equal(after_job, previous)  # the same settings as the last native render
    assert native.stale_rerenders == before  # persistent data itself gave every image


def test_an_image_equal_to_the_previous_one_for_other_settings_is_rendered_again(monkeypatch, capsys):
    """The guard in ``render``: the same pixels back for different settings is the stale-image
    symptom, so that render is repeated without persistent data."""
    old, new = np.zeros((2, 2, 4), np.float32), np.ones((2, 2, 4), np.float32)
    images = iter([old, old, old, new])
    calls = []

    def fake_render(scene, filter_type, width, samples, seed, persistent, adaptive=None):
        calls.append((samples, persistent))
        return native.NativeRender(next(images), 0.5, 0.0)

    monkeypatch.setattr(native, "_render", fake_render)
    monkeypatch.setattr(native, "_previous", {"key": None, "digest": None})
    monkeypatch.setattr(native, "stale_rerenders", 0)
    scene = SimpleNamespace(name="s", frame_current=1, camera=None, cycles=SimpleNamespace(seed=0),
                            render=SimpleNamespace(resolution_x=2, resolution_y=2, resolution_percentage=100))
    native.render(scene, "BOX", 1.0, 1)
    native.render(scene, "BOX", 1.0, 1)  # the same settings: the same image is right
    out = native.render(scene, "BOX", 1.0, 4)  # new settings, old image: rendered again
    assert calls == [(1, True), (1, True), (4, True), (4, False)]
    assert out.pixels is new and native.stale_rerenders == 1
    assert "persistent data returned the previous image" in capsys.readouterr().err
