"""A planner is the one place that chooses a frame's samples (blender/jobs/planners.py).

A planner written outside the add-on, to its documented contract, drives the job: the job renders
the tasks it hands out, in its order, caches them, and asks it for the image.  Real Cycles.
"""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.blender.jobs.cycles_setup import PassInfo  # noqa: E402
from addon.blender.jobs.interface import Task  # noqa: E402
from addon.blender.jobs.planners import Planner  # noqa: E402
from addon.blender.jobs.subpass_job import SubpassRender  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402


class Backwards(Planner):
    """Every subpass, the last first: a planner that is not the uniform one."""

    def __init__(self):
        self.order = []

    def pending(self):
        return [k for k in range(self.job.settings.subpasses) if k not in self.job.done]

    def next_task(self):
        pending = self.pending()
        return Task(pending[-1], self.job.rect) if pending else None

    def deliver(self, task, image):
        self.order.append(task.subpass)
        self.job.add_subpass(task.subpass, image)

    def check_refilter(self, cache):
        if any(not cache.has(k) for k in self.pending()):
            raise jobs.RenderError("not cached")

    def report(self, from_cache):
        pass

    def final_image(self):
        return self.job.film.combined.result()


def test_a_planner_of_its_own_drives_the_job_and_fills_the_cache(tmp_path):
    scene = scenes.lit_scene(32, 24)
    st = SamplingSettings(subpasses=4, samples=2, filter="mitchell", radius=2.0)
    uniform = jobs.render_frame("shift", scene, st)
    planner = Backwards()
    with SubpassRender(scene, st, planner=planner, cache_dir=tmp_path) as job:
        out = jobs.run_blocking(job)
    assert planner.order == [3, 2, 1, 0] and out.rendered == 4
    # The same samples in another order: the same image up to the sums' rounding.
    assert np.allclose(out.pixels, uniform.pixels, atol=1e-6) and out.pixels.std() > 0
    # What it rendered is in the cache the uniform planner reads: a re-filter renders nothing
    # and, adding in index order, is the uniform render bit for bit.
    again = jobs.render_frame("shift", scene, st, cache_dir=tmp_path, refilter_only=True)
    assert again.rendered == 0 and np.array_equal(again.pixels, uniform.pixels)


def test_a_planner_and_a_farm_share_are_refused_together():
    scene = scenes.lit_scene(32, 24)
    with pytest.raises(jobs.RenderError, match=r"only=\[1\] is a share of a uniform render.*Backwards"):
        SubpassRender(scene, SamplingSettings(subpasses=4), planner=Backwards(), only=[1])


def test_the_denoise_sink_changes_nothing_until_the_job_starts_and_restores_it():
    scene = scenes.lit_scene(32, 24)
    layer = scene.view_layers[0]
    assert layer.cycles.denoising_store_passes is False
    job = jobs.make_job("shift", scene, SamplingSettings(subpasses=4), denoise="oidn")
    assert layer.cycles.denoising_store_passes is False  # built, not entered: the scene is the user's
    # ... but its cache key counts the switch as on, as a scene with it on reads.
    layer.cycles.denoising_store_passes = True
    assert job.pass_info.key() == PassInfo(scene).key() and "denoising_store_passes" in job.pass_info.switches
    layer.cycles.denoising_store_passes = False
    with job:
        assert layer.cycles.denoising_store_passes is True
        out = jobs.run_blocking(job)
    assert layer.cycles.denoising_store_passes is False
    assert out.metadata["denoise"]["denoiser"] == "oidn"
