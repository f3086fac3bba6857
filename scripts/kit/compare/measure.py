"""What compare.py measures: each tested image (a ``Method``), its errors against the reference
of its own filter, and the crop where the methods disagree most."""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from kit import metrics

SLUG = re.compile(r"[^a-z0-9.]+")
# Linear RGB against the reference; compare.py's tables and results.json list these.
LINEAR_ERRORS = ("rmse", "max_error", "relative_rmse")


@dataclass
class Method:
    name: str  # "pattern + filter" or "pattern@mode + filter", unique
    kind: str  # "custom" | "native" | "reference"
    pattern: Optional[str]
    filter: str
    pixels: np.ndarray  # float32 (H, W, 4), linear, rows top-down
    seconds: float  # what producing this image costs: rendering plus reconstruction
    render_seconds: float
    reconstruct_seconds: float
    rendered: int  # Cycles renders done in this run for it (subpasses or one native render)
    cached: int
    reference: str = ""  # name of the method it is scored against
    spp: int = 0
    extra: dict = field(default_factory=dict)
    mode: Optional[str] = "shift"  # render mode; None for Cycles' native renders
    series: str = ""  # the --patterns entry it belongs to (its contact-sheet row)

    @property
    def slug(self) -> str:
        return SLUG.sub("-", self.name.lower()).strip("-")


def score(methods: Sequence[Method], display: Dict[str, np.ndarray]) -> None:
    """Each method's errors against its reference into ``extra``: linear RGB (``LINEAR_ERRORS``),
    and on the view-transformed images ``display`` (by method name) ꟻLIP and display RMSE."""
    by_name = {m.name: m for m in methods}
    for m in methods:
        ref = by_name[m.reference]
        m.extra.update(metrics.errors(m.pixels, ref.pixels, LINEAR_ERRORS))
        m.extra["flip"] = metrics.flip(display[m.name], display[ref.name])
        # Linear RMSE of an HDR scene is all emitters; this one weighs pixels as they are seen.
        m.extra["display_rmse"] = metrics.rmse(display[m.name], display[ref.name])


def signed_luminance_errors(methods: Sequence[Method], by_name: Dict[str, Method]) -> List[np.ndarray]:
    """Per method, (test - reference) weighted to luminance, signed: the input of ``auto_crop``."""
    return [metrics.difference(m.pixels, by_name[m.reference].pixels) @ metrics.LUMA for m in methods]


def auto_crop(errors: Sequence[np.ndarray], size: int) -> Tuple[int, int, int, int]:
    """The size×size window where the methods' errors differ most from each other.

    Per pixel, the variance across methods of the signed error luminance; summed over windows
    with an integral image.  That is where choosing a pattern or filter matters, which a window
    of merely high error (a firefly every method shares) would not show.
    """
    stack = np.stack(errors)
    var = stack.var(axis=0)
    h, w = var.shape
    sy, sx = min(size, h), min(size, w)
    integral = np.zeros((h + 1, w + 1))
    integral[1:, 1:] = var.cumsum(0).cumsum(1)
    sums = integral[sy:, sx:] - integral[:-sy, sx:] - integral[sy:, :-sx] + integral[:-sy, :-sx]
    y0, x0 = np.unravel_index(int(np.argmax(sums)), sums.shape)
    return int(x0), int(y0), int(x0 + sx), int(y0 + sy)


