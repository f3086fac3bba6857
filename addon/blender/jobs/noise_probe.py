"""The noise probe: is a scene deterministic, so that one sample per subpass gives the image of N?

Before the first subpass, subpass 0 is rendered with one sample under two Cycles seeds.  Sample 0
of every pixel sits at the pixel centre whatever the seed, so the two images can only differ
through Monte Carlo noise (lights, BSDFs, lens, motion).  If they are bit-identical the scene is
deterministic (emission only, or shading without random sampling), one sample per subpass gives
the same image as N, and the render uses N = 1; the first probe image *is* subpass 0 of that
render and is kept.  A comparison of sample 0 against sample N (another subset) does not work:
the point filter's 0.0025 px jitter alone changed 75 % of the zone plate's pixels.

The probe renders a band of rows first.  In a path-traced scene the two seeds differ somewhere
in any band that shows a lit surface, and the verdict "noisy" costs two one-sample renders of a
sixteenth of the frame instead of two of the whole frame (on the interior at K = 16 x N = 4 the
whole-frame probe was 2/64 of the frame's path tracing).  Only if the band's two images are
identical (noise-free scenes, or a band of plain background) does the probe render the whole
frame under the two seeds, which decides; its first image is then subpass 0 at N = 1.  Frames
under ``BAND_MIN_ROWS`` rows probe the whole frame at once: there a band would save little.

The verdict is remembered per (scene fingerprint, frame, rectangle, size) in the cache folder,
so a second render of the same scene and frame needs no probe.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np

from ...core import exr_io
from .cache_key import CacheKey

PROBE_MEMO = "noise_probe.json"  # in the cache folder: the probe's verdict per scene and frame
NOISE_FREE_NOTE = "noise-free scene: using 1 sample per subpass"
BAND_MIN_ROWS = 64  # frames this tall or taller probe a band of rows first
BAND_FRACTION = 16  # the band is 1/16 of the rows, at least 8
# Probe renders: 0 and 1 are the band under the two seeds, 2 and 3 the whole frame.
BAND_PROBES, FRAME_PROBES = (0, 1), (2, 3)
GIFT_PROBE = 2  # the whole frame under the user's seed: subpass 0 at N = 1


def band_rect(rect) -> Optional[Tuple[int, int, int, int]]:
    """The middle rows of ``rect`` (x0, y0, x1, y1) that the probe renders first, or None when
    ``rect`` is too short for a band to pay."""
    x0, y0, x1, y1 = (int(v) for v in rect)
    h = y1 - y0
    if h < BAND_MIN_ROWS:
        return None
    rows = max(8, -(-h // BAND_FRACTION))
    top = y0 + (h - rows) // 2
    return (x0, top, x1, top + rows)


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
    """The probe renders of one job (two for the band, then two for the whole frame if the band
    said nothing): which are left, their images, and the verdict."""

    def __init__(self, memo: ProbeMemo, rect):
        self.memo = memo
        self.rect = tuple(int(v) for v in rect)
        self.band = band_rect(self.rect)
        self.todo: List[int] = []
        self._images: List[np.ndarray] = []
        self._first = (None, None)  # GIFT_PROBE's (image, pass planes): subpass 0 at N = 1

    def start(self, refilter_only: bool) -> Optional[bool]:
        """The remembered verdict, or None: then the renders are to do (never when re-filtering,
        which renders nothing, not even a probe)."""
        known = self.memo.read()
        if known is None and not refilter_only:
            self.todo = list(BAND_PROBES if self.band is not None else FRAME_PROBES)
        return known

    def take_first(self):
        """(image, pass planes) of GIFT_PROBE, which is subpass 0 itself should the scene be
        noise-free, handed over once; (None, None) when it was not rendered."""
        first, self._first = self._first, (None, None)
        return first

    def task_rect(self, probe: int) -> Tuple[int, int, int, int]:
        return self.band if probe in BAND_PROBES else self.rect

    def seed(self, probe: int, user_seed: int) -> int:
        # Sample 0 sits at the pixel centre under every seed: only the random numbers differ.
        return user_seed if probe % 2 == 0 else (user_seed + 1) % (2**31 - 1)

    def collect(self, probe: int, image: np.ndarray, planes=None) -> Optional[bool]:
        """Take probe render ``probe`` (and its pass planes); the verdict once it is known
        (remembered), else None."""
        self.todo.remove(probe)
        if probe == GIFT_PROBE:
            self._first = (image, planes)
        self._images.append(image)
        if self.todo:
            return None
        a, b = self._images
        self._images = []
        same = bool(np.array_equal(a, b))
        if same and probe in BAND_PROBES:
            self.todo = list(FRAME_PROBES)  # a quiet band proves nothing about the rest
            return None
        self.memo.write(same)
        return same
