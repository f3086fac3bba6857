"""Render some of a frame's subpasses and write their sums as a partial (``core/partial.py``),
for ``scripts/render.py --only-subpasses A:B --partial P``; ``scripts/merge.py`` adds partials.

Only mode 'shift' without adaptive tiles: there every subpass is one whole-rectangle render whose
sums add, whichever machine rendered it.  With ``cache_dir`` the subpasses also go to the cache
(the job stores them as usual), so a later ``--refilter`` works on a cache the partials filled.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from ..core import partial
from . import jobs
from .scene_state import SceneStateGuard


def render_partial(path, scene, settings, only: Sequence[int], *, frame=None, **kw) -> jobs.RenderOutput:
    """Render subpasses ``only`` of ``frame`` and write the partial to ``path`` (atomically);
    returns the job's output (its metadata is the one stored in the header)."""
    job = jobs.make_job("shift", scene, settings, only=list(only), frame=frame, **kw)
    # The scene's own fingerprint at that frame, as the job's cache key takes it: after the frame
    # is set (animated values change it) and before the job overrides any setting (its __enter__).
    with SceneStateGuard(scene):
        if scene.frame_current != job.frame:
            scene.frame_set(job.frame)
        fingerprint = job.fingerprint()
    with job:
        out = jobs.run_blocking(job)
        g = job.geometry
        header = {
            "scene": fingerprint,
            "frame": job.frame,
            # job.settings: N after the noise probe, the value the subpasses were rendered with.
            "settings": job.settings.to_metadata(),
            "subpasses": sorted(job.done),
            **g.film.to_json(),  # size, rect, border, user_border, user_crop
            "metadata": out.metadata,
        }
        partial.save_partial(Path(path), job.accumulator, header)
    return out
