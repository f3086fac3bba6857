"""The noise probe's renders inside a camera-shift job (``noise_probe`` decides; this runs them).

Before the planner's first task the job hands out the probe's renders: subpass 0 at one sample
under two seeds, over a band of rows and then, if the band said nothing, over the whole frame.
Should the scene be noise-free, the whole-frame render under the user's seed is subpass 0 at
N = 1 (the "gift"): it is kept and delivered as subpass 0 without a second render.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

from .interface import Task
from .noise_probe import GIFT_PROBE, NoiseProbe, ProbeMemo


class ProbeStep:
    def __init__(self, job, enabled: bool):
        self.job = job
        self.enabled = bool(enabled)
        self.requested_samples = job.settings.samples
        self.probe = NoiseProbe(ProbeMemo(job.key, job.cache.cache_dir), job.rect)
        self._gift = None  # (path, image): probe render GIFT_PROBE, which is subpass 0 at N = 1

    def start(self) -> None:
        """Inside the job's scene guard: the remembered verdict, or the renders to do."""
        job = self.job
        if not self.enabled or job.settings.samples == 1:
            return
        if "use_sample_subset" not in job.scene.cycles.bl_rna.properties:
            return  # the probe needs sample subsets to reproduce subpass 0
        known = self.probe.start(job.refilter_only)
        if known is not None:
            job.set_noise_free(known)

    @property
    def running(self) -> bool:
        return bool(self.probe.todo)

    def next_task(self) -> Optional[Task]:
        if not self.probe.todo:
            return None
        probe = self.probe.todo[0]
        return Task(0, self.probe.task_rect(probe), probe=probe)

    def is_gift(self, task: Task) -> bool:
        return (self._gift is not None and task.probe < 0 and task.subpass == 0
                and tuple(task.rect) == tuple(self.job.rect))

    def take_gift(self):
        gift, self._gift = self._gift, None
        return gift

    def prepare(self, task: Task) -> Path:
        job = self.job
        job.ledger.stage_clock.mark()
        c = job.scene.cycles
        job.setup.apply_samples(subset=1)
        job.setup.set_camera(job.offsets[0])
        job.setup.set_border(task.rect)
        c.sample_offset = 0
        c.seed = self.probe.seed(task.probe, job.setup.user_seed)
        path = job.temps.probe_path(task.probe)
        job.scene.render.filepath = str(path)
        job.ledger.render_ready()
        return path

    def collect(self, task: Task) -> None:
        job, ledger = self.job, self.job.ledger
        stages = ledger.stage_clock.split()
        path = job.temps.probe_path(task.probe)
        image, planes = job.files.read(path, task)  # the probe's time is its render and read
        ledger.timings["probe"] += time.perf_counter() - ledger.started
        ledger.profile.append({"task": str(task), "rect": list(task.rect), **stages})
        if task.probe != GIFT_PROBE:
            path.unlink()  # the other probes' images (and passes) are never used
        noise_free = self.probe.collect(task.probe, image, planes)
        if noise_free is None:
            return
        job.scene.cycles.seed = job.setup.user_seed
        job.set_noise_free(noise_free)
        gift = job.temps.probe_path(GIFT_PROBE)
        first, first_planes = self.probe.take_first()
        if not noise_free:
            job.setup.apply_samples()
            if gift.exists():
                gift.unlink()
        else:
            self._gift = (gift, first)
            if first_planes is not None:
                job.keep_planes(0, first_planes)
        job.open_cache()
