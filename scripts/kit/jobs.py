"""A subpass job rendered like ``render_blocking`` does, timed subpass by subpass."""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np


def render_job(scene, settings, offsets=None, on_image: Optional[Callable[[int, np.ndarray], None]] = None,
               cancel=None):
    """Render every subpass of one job, timing each.

    -> (RenderOutput, [(cycles seconds, EXR read seconds) per subpass], accumulator).  The
    engine's own accumulator runs with ``settings.filter``; callers reconstruct with their own
    from the copies ``on_image(k, image)`` receives.
    """
    import bpy

    from addon.blender.jobs import SubpassRender

    def keep(k, image):
        if on_image is not None:
            on_image(k, np.array(image, dtype=np.float32))  # the engine's buffer is not ours to keep

    times = []
    with SubpassRender(scene, settings, offsets=offsets, on_subpass=keep, cancel=cancel) as job:
        while (task := job.next_task()) is not None:  # no cache, no probe: one task per subpass
            job.check_cancel()
            c0, r0 = job.timings["cycles"], job.timings["exr_read"]
            job.prepare_task(task)
            bpy.ops.render.render(write_still=True)
            job.collect_task(task)
            times.append((job.timings["cycles"] - c0, job.timings["exr_read"] - r0))
        out = job.finish()
        return out, times, job.accumulator
