"""Whether Render would only re-filter: what the subpass cache holds for the panel's settings.

The Re-filter button's poll, the panel's cache line, the Render button (which re-filters at once
when everything is cached) and live re-filter ask on every redraw, and a scene fingerprint is too
slow for that, so the answer is memoised on the request and a generation counter that every
depsgraph update (any scene edit) bumps.
"""
import bpy

from ...core import capabilities
from ..jobs.cache_queries import cache_report, effective_settings, missing_subpasses
from .request import RenderRequest, is_per_pixel


class _CacheProbe:
    def __init__(self):
        self.generation = 0  # bumped on every depsgraph update (any scene edit)
        self._key = None
        self._answer = (False, "")
        self._report_key = None
        self._report = ""

    def invalidate(self):
        self.generation += 1

    def _request(self, context):
        """The panel's request (settings only: see ``RenderRequest.from_scene``) and its memo key."""
        req = RenderRequest.from_scene(context.scene, check=False)
        key = (req.scene.name, req.mode, repr(req.settings), repr(req.adaptive), req.noise_probe,
               req.scene.frame_current, req.cache, self.generation)
        return req, key

    def status(self, context):
        """(True, "") when every subpass of the current settings is cached, else (False, why)."""
        cs = context.scene.custom_sampling
        refused = capabilities.mode_refusal("refilter", cs.mode, panel=True)
        if refused:
            return False, f"{refused} (render again to change the filter)"
        if not cs.use_cache:
            return False, "Turn on Use Cache and render once: re-filtering reuses cached subpasses"
        try:
            req, key = self._request(context)
        except ValueError as exc:
            return False, str(exc)
        if key != self._key:
            self._key, self._answer = key, self._probe(req)
        return self._answer

    def report(self, context) -> str:
        """One line for the panel: what the cache holds for these settings, what would render."""
        cs = context.scene.custom_sampling
        if is_per_pixel(cs):
            return (f"Mode {cs.mode!r}: every render renders all {cs.subpasses} slots (no cache); "
                    "the UI waits until it is done")
        if not cs.use_cache:
            return ""
        try:
            req, key = self._request(context)
        except ValueError:
            return ""
        if key != self._report_key:
            self._report_key = key
            try:
                if req.adaptive is not None:
                    ok, why = self.status(context)
                    self._report = ("Adaptive render cached: filter changes re-filter without rendering"
                                    if ok else "Adaptive: the tiles decide; cached subpasses are reused")
                else:
                    text = cache_report(req.scene, req.settings, req.cache, req.noise_probe, req.switches).message()
                    self._report = text[0].upper() + text[1:]
            except (ValueError, OSError) as exc:
                self._report = str(exc)
        return self._report

    @staticmethod
    def _probe(req):
        scene, settings, cache_dir = req.scene, req.settings, req.cache
        try:
            if req.adaptive is not None:
                from ..jobs.adaptive_job import missing_renders

                eff = effective_settings(scene, settings, cache_dir, req.noise_probe)
                missing = missing_renders(scene, eff, req.adaptive, cache_dir)
                if missing is None:
                    return False, ("No adaptive render with these scene, sampling and adaptive settings "
                                   "is cached; render first")
                if missing:
                    return False, f"No valid cache: {missing} partial subpasses are gone; render first"
                return True, ""
            missing = missing_subpasses(scene, settings, cache_dir, req.noise_probe, req.switches)
        except (ValueError, OSError) as exc:
            return False, str(exc)
        if missing:
            return False, (f"No valid cache: {len(missing)} of {settings.subpasses} subpasses are not "
                           "cached for this scene, frame, pattern and samples; render first")
        return True, ""


PROBE = _CacheProbe()


def _on_depsgraph_update(*_args):
    PROBE.invalidate()


def register() -> None:
    if _on_depsgraph_update not in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.append(_on_depsgraph_update)


def unregister() -> None:
    while _on_depsgraph_update in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.remove(_on_depsgraph_update)
