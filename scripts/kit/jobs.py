"""A subpass job rendered like ``render_blocking`` does, timed subpass by subpass."""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np


def render_job(scene, settings, offsets=None, on_image: Optional[Callable[[int, np.ndarray], None]] = None,
               cancel=None, noise_probe: bool = False):
    """Render every subpass of one job, timing each.

    -> (RenderOutput, [(cycles seconds, EXR read seconds) per subpass], accumulator).  The
    engine's own accumulator runs with ``settings.filter``; callers reconstruct with their own
    from the copies ``on_image(k, image)`` receives.
    """
    from addon.blender.jobs import SubpassRender, run_blocking

    def keep(k, image):
        if on_image is not None:
            on_image(k, np.array(image, dtype=np.float32))  # the engine's buffer is not ours to keep

    # The job's own loop, serial (no overlap: ``on_image`` sees every subpass as it is added);
    # no cache.  Without the probe every profile entry is one subpass's render; with it
    # (``noise_probe``, as render.py runs by default) the probe's renders have no "cycles" entry.
    with SubpassRender(scene, settings, offsets=offsets, on_subpass=keep, cancel=cancel,
                       noise_probe=noise_probe) as job:
        out = run_blocking(job, overlap=False)
        times = [(t["cycles"], t["exr_read"]) for t in out.profile if "cycles" in t]
        return out, times, job.accumulator
