"""Re-filtering from the cache: now (the Re-filter button) or after an edit (Live Re-filter).

Changing the filter never needs a render.  ``refilter_now`` reconstructs the cached subpasses
with the panel's current filter; with Live Re-filter on, every reconstruction edit reaches
``LIVE.schedule`` through ``hooks.reconstruction_changed`` (connected in ``register``), which
re-filters after a short pause so that dragging a slider re-filters once, at the end.
"""
import time

import bpy

from ...core import capabilities
from ..jobs import RenderError, render_frame
from ..jobs.cache_queries import refilter_cached
from .. import writes
from . import hooks
from .cache_probe import PROBE
from .request import RenderRequest
from .result_image import RESULT_IMAGE, deliver, summary
from .status import STATUS, redraw

LIVE_REFILTER_DELAY = 0.3  # seconds of quiet after the last edit before re-filtering


def refilter_now(context) -> str:
    """Reconstruct from the cache with the current filter, deliver, and return the summary."""
    t0 = time.perf_counter()
    req = RenderRequest.from_scene(context.scene)
    refused = capabilities.mode_refusal("refilter", req.mode, panel=True)
    if refused:
        raise RenderError(refused)
    if req.cache is None:
        raise RenderError("re-filtering needs Use Cache (the subpasses to re-filter)")
    if req.adaptive is None and req.denoise is None:
        # cache -> film: the scene is only read.
        result = refilter_cached(req.scene, req.settings, req.cache, req.noise_probe)
    else:
        # The adaptive schedule and the denoiser live in their jobs.  Through the write gate: the
        # job sets the scene up as a render does (see writes.py).
        result = writes.call(lambda: render_frame("shift", req.scene, req.settings, refilter_only=True,
                                                  **req.kwargs()))
    writes.call(deliver, context, result, req.out)
    msg = summary(result, req.out, time.perf_counter() - t0)
    STATUS.reset(msg.replace("Custom Sampling: ", "Re-filtered: "))
    return msg


class _LiveRefilter:
    """A one-shot timer, restarted by every edit, so a slider drag re-filters once at the end."""

    def __init__(self):
        self.scene_name = None
        self.last_error = None

    def schedule(self, cs) -> bool:
        if not cs.live_refilter or STATUS.running or bpy.app.background:
            return False
        if bpy.data.images.get(RESULT_IMAGE) is None:
            return False  # nothing rendered yet, nothing to update
        self.cancel()
        scene = cs.id_data
        self.scene_name = scene.name if scene is not None else None
        bpy.app.timers.register(self.tick, first_interval=LIVE_REFILTER_DELAY)
        return True

    def cancel(self) -> None:
        if bpy.app.timers.is_registered(self.tick):
            bpy.app.timers.unregister(self.tick)

    def tick(self):
        """Re-filter now if the cache has every subpass; returns None (do not repeat)."""
        context = bpy.context
        if STATUS.running or context.scene is None or context.scene.name != self.scene_name:
            return None
        ok, _why = PROBE.status(context)
        if not ok:
            return None
        try:
            refilter_now(context)
            self.last_error = None
        except (ValueError, OSError, RuntimeError) as exc:
            self.last_error = str(exc)
            STATUS.reset(f"Re-filter failed: {exc}")
        redraw(context)
        return None


LIVE = _LiveRefilter()


def register() -> None:
    hooks.connect_reconstruction_changed(LIVE.schedule)


def unregister() -> None:
    hooks.disconnect_reconstruction_changed(LIVE.schedule)
    LIVE.cancel()
