"""What identifies a frame's subpasses in the subpass cache.

``CacheKey`` reads the scene (its fingerprint, frame, size and rendered rectangle) without setting
anything up, so asking the cache something (``cache_queries``) costs a fingerprint and a few file
reads, never a job or a full-frame accumulator.  The subpass job keys its cache entry with it.
"""
from __future__ import annotations

from typing import Optional, Sequence

from ...core.render_log import captured
from ...core.settings import SamplingSettings
from ...core.subpass_cache import SubpassCache
from ..scene_fingerprint import scene_fingerprint
from .cycles_setup import FrameGeometry, PassInfo


class CacheKey:
    """The cache fields of (scene, frame, rendered rectangle, pattern, seed, N)."""

    def __init__(self, scene, settings: SamplingSettings, frame: Optional[int] = None,
                 geometry: Optional[FrameGeometry] = None, switches: Sequence[str] = ()):
        self.scene = scene
        self.settings = settings
        self.frame = scene.frame_current if frame is None else int(frame)
        self.geometry = geometry or FrameGeometry(scene, settings.reach())
        # Read now, before a job overrides settings: the passes are in each cached file, so a
        # change of them is a different entry.  No field without passes, so that entries cached
        # before passes existed are found again.
        # ``switches``: passes a sink turns on when the job starts (the denoiser's Denoising Data).
        self.passes = PassInfo(scene, switches=switches)
        self._fingerprint: Optional[str] = None

    def fingerprint(self) -> str:
        """The scene's hash, taken once (before any setting is overridden)."""
        if self._fingerprint is None:
            # Reading every Cycles property starts Cycles' device lists, which logs the CUEW
            # warning on a machine without CUDA: Blender's line, captured like a render's.
            with captured():
                self._fingerprint = scene_fingerprint(self.scene)
        return self._fingerprint

    def fields(self, settings: Optional[SamplingSettings] = None) -> dict:
        """The entry's fields; ``settings`` replaces the key's own (N = 1 after the noise probe)."""
        s = settings or self.settings
        g = self.geometry
        return {
            "scene": self.fingerprint(),
            "frame": self.frame,
            "size": [g.width, g.height],
            "rect": list(g.rect),
            "pattern": s.pattern, "pattern_params": dict(sorted(s.pattern_params.items())),
            "seed": s.seed, "samples": s.samples, "adaptive": s.adaptive_sampling,
            **({"passes": self.passes.key()} if self.passes else {}),
            # The moves are drawn by the filter, and the denoiser's weights need that filter.
            **({"placement": {"name": s.placement, "filter": s.make_filter().to_dict()}}
               if s.placement != "pixel" else {}),
        }

    def entry(self, cache_dir, settings: Optional[SamplingSettings] = None, noise_free: Optional[bool] = None,
              **extra):
        """The cache entry; ``noise_free`` (the probe's verdict, when known) is recorded beside the
        frame geometry, outside the key, for re-filters that have no scene (``--support auto``)."""
        film = self.geometry.film.to_json()
        if noise_free is not None:
            film["noise_free"] = bool(noise_free)
        return SubpassCache(cache_dir).entry({**self.fields(settings), **extra}, film=film)
