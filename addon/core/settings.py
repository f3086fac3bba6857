"""What the user asked for: one validated record shared by the panel, the CLI and the renderer.

Validation happens here, at the boundary, so every entry point gets the same messages naming the
bad value; the renderer and the cache trust a ``SamplingSettings`` once it exists.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from typing import Any, Dict, Optional

from . import filters, patterns
from .placement import DEFAULT_PLACEMENT, check_placement, max_shift, place
from .reconstruct import NEGATIVE_POLICIES

MAX_SUBPASSES = 4096
MAX_SAMPLES = 1 << 16


def _positive_int(name: str, value: Any, maximum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name}={value!r} must be an integer")
    if not 1 <= value <= maximum:
        raise ValueError(f"{name}={value!r} must be between 1 and {maximum}")
    return int(value)


@dataclass(frozen=True)
class SamplingSettings:
    """Pattern, subpass and sample counts, seed and reconstruction filter of one render."""

    pattern: str = "best-candidate"
    subpasses: int = 16  # K: one Cycles render per pattern offset
    samples: int = 4  # N: Cycles samples per subpass
    seed: int = 0  # pattern seed; Cycles' own seed stays the scene's
    filter: str = "mitchell"
    radius: Optional[float] = None  # None: the filter's default (or Cycles width for cycles-*)
    filter_params: Dict[str, float] = field(default_factory=dict)
    pattern_params: Dict[str, float] = field(default_factory=dict)
    negative: str = "range"  # de-ring: no black holes next to highlights (docs/negative_lobes.md)
    adaptive_sampling: bool = False  # Cycles' own adaptive sampling inside each subpass
    support: str = "fixed"  # "auto": a wider filter support per pixel where the halves say so
    error_pass: bool = False  # write the estimated error as a pass named Error
    # "filter": each subpass also moves by whole pixels, so that every pixel's own samples cover
    # the filter's support (the denoiser's input, core/placement.py); jobs set it for --denoise.
    placement: str = DEFAULT_PLACEMENT

    def __post_init__(self):
        object.__setattr__(self, "subpasses", _positive_int("subpasses", self.subpasses, MAX_SUBPASSES))
        object.__setattr__(self, "samples", _positive_int("samples", self.samples, MAX_SAMPLES))
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral) or self.seed < 0:
            raise ValueError(f"seed={self.seed!r} must be a non-negative integer")
        if self.negative not in NEGATIVE_POLICIES:
            raise ValueError(
                f"negative={self.negative!r} is not a policy; choose one of {list(NEGATIVE_POLICIES)}"
            )
        from .error import check as check_error  # here: core/error imports the adaptive package

        check_error(self.support, self.error_pass, self.subpasses)  # ValueError naming the value
        check_placement(self.placement)
        # Building both once validates names and parameters with the registries' own messages.
        self.make_filter()
        patterns.generate(self.pattern, 1, seed=0, **self.pattern_params)

    @property
    def estimates_error(self) -> bool:
        """Whether the film keeps the two halves (--error-pass, --support auto)."""
        from .error import requested

        return requested(self.support, self.error_pass)

    def make_filter(self):
        return filters.make(self.filter, radius=self.radius, **self.filter_params)

    def offsets(self, cache_dir=None):
        """The K subpixel offsets, from the on-disk tile cache when the pattern was made before;
        under placement 'filter' moved by whole pixels (beyond [0, 1))."""
        from .pattern_cache import generate_cached

        offsets = generate_cached(self.pattern, self.subpasses, self.seed, cache_dir=cache_dir,
                                  **self.pattern_params)
        return offsets if self.placement == DEFAULT_PLACEMENT else place(self.placement, self.make_filter(), offsets)

    def reach(self) -> float:
        """How far (pixels) a rendered pixel's sample reaches: the filter's radius, plus the
        whole-pixel moves of placement 'filter'."""
        f = self.make_filter()
        return f.radius + (max_shift(f) if self.placement == "filter" else 0)

    def to_metadata(self) -> Dict[str, Any]:
        f = self.make_filter()
        return {
            "pattern": self.pattern,
            "pattern_params": dict(self.pattern_params),
            "seed": self.seed,
            "subpasses": self.subpasses,
            "samples_per_subpass": self.samples,
            "filter": f.name,
            "filter_radius": float(f.radius),
            "filter_params": {k: float(v) for k, v in f.params.items()},
            "negative": self.negative,
            "adaptive_sampling": self.adaptive_sampling,
            # Only when asked for: the metadata (and the digests of every other render) stay.
            **({"support": self.support} if self.support != "fixed" else {}),
            **({"error_pass": True} if self.error_pass else {}),
            **({"placement": self.placement} if self.placement != DEFAULT_PLACEMENT else {}),
        }
