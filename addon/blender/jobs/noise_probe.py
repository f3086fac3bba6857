"""The noise probe: is a scene deterministic, so that one sample per subpass gives the image of N?

Before the first subpass, subpass 0 is rendered with one sample under two Cycles seeds.  Sample 0
of every pixel sits at the pixel centre whatever the seed, so the two images can only differ
through Monte Carlo noise (lights, BSDFs, lens, motion).  If they are bit-identical the scene is
deterministic (emission only, or shading without random sampling), one sample per subpass gives
the same image as N, and the render uses N = 1; the first probe image *is* subpass 0 of that
render and is kept.  A comparison of sample 0 against sample N (another subset) does not work:
the point filter's 0.0025 px jitter alone changed 75 % of the zone plate's pixels.

The verdict is remembered per (scene fingerprint, frame, rectangle, size) in the cache folder,
so a second render of the same scene and frame needs no probe.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import List, Optional

import numpy as np

from ...core import exr_io
from .cache_key import CacheKey

PROBE_MEMO = "noise_probe.json"  # in the cache folder: the probe's verdict per scene and frame
NOISE_FREE_NOTE = "noise-free scene: using 1 sample per subpass"


class ProbeMemo:
    """The probe's verdicts kept in the cache folder (a damaged memo only costs a new probe)."""

    def __init__(self, key: CacheKey, cache_dir):
        self.key = key
        self.path = None if cache_dir is None else Path(cache_dir).expanduser() / PROBE_MEMO

    def _memo_key(self) -> str:
        g = self.key.geometry
        blob = json.dumps({"scene": self.key.fingerprint(), "frame": self.key.frame, "rect": list(g.rect),
                           "size": [g.width, g.height], "version": 1}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:32]

    def _load(self) -> dict:
        try:
            memo = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return memo if isinstance(memo, dict) else {}

    def read(self) -> Optional[bool]:
        if self.path is None or not self.path.is_file():
            return None
        value = self._load().get(self._memo_key())
        return value if isinstance(value, bool) else None

    def write(self, noise_free: bool) -> None:
        if self.path is None:
            return
        exr_io.make_dirs(self.path.parent, "the subpass cache folder")
        memo = self._load() if self.path.is_file() else {}
        memo[self._memo_key()] = bool(noise_free)
        exr_io.write_atomic(self.path, json.dumps(memo, indent=1, sort_keys=True), what="the noise-probe memo")


class NoiseProbe:
    """The two probe renders of one job: which are left, their images, and the verdict."""

    def __init__(self, memo: ProbeMemo):
        self.memo = memo
        self.todo: List[int] = []
        self._images: List[np.ndarray] = []

    def start(self, refilter_only: bool) -> Optional[bool]:
        """The remembered verdict, or None: then the two renders are to do (never when
        re-filtering, which renders nothing, not even a probe)."""
        known = self.memo.read()
        if known is None and not refilter_only:
            self.todo = [0, 1]
        return known

    def seed(self, probe: int, user_seed: int) -> int:
        # Sample 0 sits at the pixel centre under every seed: only the random numbers differ.
        return user_seed if probe == 0 else (user_seed + 1) % (2**31 - 1)

    def collect(self, probe: int, image: np.ndarray) -> Optional[bool]:
        """Take probe render ``probe``; the verdict once both are in (remembered), else None."""
        self.todo.remove(probe)
        self._images.append(image)
        if self.todo:
            return None
        a, b = self._images
        self._images = []
        noise_free = bool(np.array_equal(a, b))
        self.memo.write(noise_free)
        return noise_free
