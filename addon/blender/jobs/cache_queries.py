"""What the subpass cache holds for a render, asked without rendering or building a job: the
panel's Re-filter button and status line and the command line's cache report ask these."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import List

from ...core.settings import SamplingSettings
from .cache_key import CacheKey
from .cycles_setup import check_scene
from .noise_probe import ProbeMemo


def effective_settings(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False):
    """The settings a render would really use: N = 1 where a cached noise probe said so."""
    check_scene(scene)
    if not noise_probe or settings.samples == 1 or cache_dir is None:
        return settings
    if ProbeMemo(CacheKey(scene, settings), cache_dir).read():
        return dataclasses.replace(settings, samples=1)
    return settings


def missing_subpasses(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False) -> List[int]:
    """Indices of the subpasses a re-filter would still have to render (the scene is untouched)."""
    settings = effective_settings(scene, settings, cache_dir, noise_probe)
    entry = CacheKey(scene, settings).entry(cache_dir)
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


def cache_report(scene, settings: SamplingSettings, cache_dir, noise_probe: bool = False) -> CacheReport:
    """Which subpasses of ``settings`` are cached (the scene is untouched)."""
    from ...core import patterns

    settings = effective_settings(scene, settings, cache_dir, noise_probe)
    offsets = settings.offsets()
    entry = CacheKey(scene, settings).entry(cache_dir) if cache_dir is not None else None
    cached = [k for k in range(settings.subpasses) if entry is not None and entry.has(k, offsets[k])]
    stale = 0
    if entry is not None:
        stale = sum(1 for k in entry.available()
                    if k < settings.subpasses and not entry.has(k, offsets[k]))
    nested = bool(getattr(patterns.PATTERNS[settings.pattern], "nested", False))
    return CacheReport(len(cached), settings.subpasses, settings.pattern, nested, stale)
