"""What the subpass cache holds for a render, asked without rendering or building a job: the
panel's Re-filter button and status line and the command line's cache report ask these."""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import List, Optional, Sequence

from ...core import refilter
from ...core.settings import SamplingSettings
from .cache_key import CacheKey
from .cycles_setup import check_scene
from .interface import RenderError, RenderOutput
from .noise_probe import NOISE_FREE_NOTE, ProbeMemo


def effective_settings(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False,
                       key: Optional[CacheKey] = None):
    """The settings a render would really use: N = 1 where a cached noise probe said so.  ``key``
    (``CacheKey(scene, settings)``) spares a second scene fingerprint to a caller that has one."""
    check_scene(scene)
    if not noise_probe or settings.samples == 1 or cache_dir is None:
        return settings
    if ProbeMemo(key or CacheKey(scene, settings), cache_dir).read():
        return dataclasses.replace(settings, samples=1)
    return settings


def keyed(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False, switches: Sequence[str] = ()):
    """(the settings a render would really use, their ``CacheKey``): one key, so the scene is
    fingerprinted once (0.09 s each on the interior scene, measured); N only changes the entry's
    fields (``key.entry(cache_dir, used)``), not the rendered rectangle.  ``switches``: the passes a
    sink turns on (the denoiser's), which the job's key counts."""
    key = CacheKey(scene, settings, switches=switches)
    return effective_settings(scene, settings, cache_dir, noise_probe, key=key), key


def missing_subpasses(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False,
                      switches: Sequence[str] = ()) -> List[int]:
    """Indices of the subpasses a re-filter would still have to render (the scene is untouched)."""
    used, key = keyed(scene, settings, cache_dir, noise_probe, switches)
    return _missing(key.entry(cache_dir, used), used)


def _missing(entry, settings: SamplingSettings) -> List[int]:
    offsets = settings.offsets()
    return [k for k in range(settings.subpasses) if not entry.has(k, offsets[k])]


@dataclass(frozen=True)
class CacheReport:
    """What a render with these settings would take from the cache (uniform renders)."""

    cached: int
    total: int
    pattern: str
    progressive: bool  # nested: subpass k is the same whatever K, so raising K reuses the first K
    stale: int  # cached subpasses of another K whose offsets no longer match

    @property
    def to_render(self) -> int:
        return self.total - self.cached

    def message(self) -> str:
        if self.cached == self.total:
            return f"all {self.total} subpasses cached: filter changes re-filter without rendering"
        if not self.progressive and self.stale:
            return (f"pattern {self.pattern!r} is not progressive: its offsets change with the number "
                    f"of subpasses, so all {self.total} subpasses are rendered again "
                    f"({self.stale} cached ones were for another count)")
        if self.cached:
            return f"{self.cached} of {self.total} subpasses cached; the other {self.to_render} need rendering"
        if not self.progressive:
            return (f"pattern {self.pattern!r} is not progressive: changing the number of subpasses "
                    "later re-renders all of them")
        return "nothing cached yet; raising the subpass count later renders only the new subpasses"


def cache_report(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False,
                 switches: Sequence[str] = ()) -> CacheReport:
    """Which subpasses of ``settings`` are cached (the scene is untouched); ``switches`` as for
    ``keyed``."""
    from ...core import patterns

    settings, key = keyed(scene, settings, cache_dir, noise_probe, switches)
    offsets = settings.offsets()
    entry = key.entry(cache_dir, settings) if cache_dir is not None else None
    cached = [k for k in range(settings.subpasses) if entry is not None and entry.has(k, offsets[k])]
    stale = 0
    if entry is not None:
        stale = sum(1 for k in entry.available()
                    if k < settings.subpasses and not entry.has(k, offsets[k]))
    nested = bool(getattr(patterns.PATTERNS[settings.pattern], "nested", False))
    return CacheReport(len(cached), settings.subpasses, settings.pattern, nested, stale)


def refilter_cached(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False) -> RenderOutput:
    """The uniform frame of ``settings`` re-filtered from the cache alone (cache -> film): the
    scene is read for its key and geometry, never set up or rendered.  The pixels are those of a
    job's re-filter (``render_frame(..., refilter_only=True)``), bit for bit."""
    import bpy

    t0 = time.perf_counter()
    if cache_dir is None:
        raise RenderError("cannot re-filter without rendering: no cache folder was given")
    used, key = keyed(scene, settings, cache_dir, noise_probe)
    entry = key.entry(cache_dir, used)
    missing = _missing(entry, used)
    if missing:
        raise RenderError(f"cannot re-filter without rendering: cache {str(entry.path)!r} lacks subpasses "
                          f"{missing[:8]}{'...' if len(missing) > 8 else ''} for this scene and settings")
    try:
        done = refilter.refilter(entry, used, geometry=key.geometry.film)
    except refilter.RefilterError as exc:
        raise RenderError(str(exc)) from exc
    notes = [NOISE_FREE_NOTE] if used.samples != settings.samples else []
    seconds = time.perf_counter() - t0
    metadata = {**done.metadata, "blender_version": bpy.app.version_string, "render_seconds": round(seconds, 4)}
    metadata.pop("refiltered_from")
    if noise_probe:
        metadata["noise_free"] = bool(notes)
        metadata["requested_samples_per_subpass"] = settings.samples
    if notes:
        metadata["notes"] = notes
    r = done.result
    return RenderOutput(r.pixels, metadata, 0, used.subpasses, {"reconstruct": seconds}, r.stats, notes,
                        passes=r.passes, header=r.header, view_layer=r.view_layer)
