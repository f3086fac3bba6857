"""What compare.py's flags ask for: the tested methods (``pattern`` or ``pattern@mode``), the
crop, and one ``SamplingSettings`` per pattern and filter."""
from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

from addon.core import cli, filters, patterns

DEFAULT_PATTERNS = "jittered,poisson-disk,best-candidate"
DEFAULT_FILTERS = "box,gaussian,mitchell,lanczos,blackman-harris"
REFERENCE_PATTERN = "jittered"

MODE_SEP = "@"


@dataclass(frozen=True)
class Spec:
    """One tested pattern in one render mode (``best-candidate@atlas``)."""

    pattern: str
    mode: str

    @property
    def label(self) -> str:
        return self.pattern if self.mode == "shift" else f"{self.pattern}{MODE_SEP}{self.mode}"

    @property
    def per_pixel(self) -> bool:
        return self.mode != "shift"


def parse_methods(text: str) -> List[Spec]:
    """``--patterns`` entries ``pattern`` or ``pattern@mode``, each valid and once."""
    from addon.core.modes import DEFAULT_MODE, MODE_NAMES  # imports no bpy
    from addon.core.image_plane_patterns import IMAGE_PLANE_PATTERNS

    entries = [n.strip() for n in (text or "").split(",") if n.strip()]
    if not entries:
        raise ValueError(f"--patterns {text!r} names no pattern")
    specs = []
    for entry in entries:
        name, sep, mode = entry.partition(MODE_SEP)
        name, mode = name.strip(), mode.strip() if sep else DEFAULT_MODE
        if name not in patterns.PATTERNS:
            raise ValueError(f"--patterns: {name!r} is not a pattern; choose one of {sorted(patterns.PATTERNS)}")
        if mode not in MODE_NAMES:
            raise ValueError(f"--patterns {entry!r}: {mode!r} is not a render mode; choose one of "
                             f"{list(MODE_NAMES)}")
        spec = Spec(name, mode)
        if spec.per_pixel and name not in IMAGE_PLANE_PATTERNS:
            raise ValueError(f"--patterns {entry!r}: pattern {name!r} has no image-plane version for mode "
                             f"{mode!r}; choose one of {list(IMAGE_PLANE_PATTERNS)}")
        specs.append(spec)
    labels = [s.label for s in specs]
    twice = sorted({n for n in labels if labels.count(n) > 1})
    if twice:
        raise ValueError(f"--patterns {text!r} names {twice[0]!r} twice")
    return specs


def check_modes_available(specs: Sequence[Spec], scene=None) -> None:
    """ValueError with ``mode_unavailable_reason`` when a per-pixel mode cannot run (here, on ``scene``)."""
    from addon.blender.jobs import mode_unavailable_reason

    for spec in specs:
        if spec.per_pixel:
            reason = mode_unavailable_reason(scene, spec.mode)
            if reason:
                raise ValueError(f"--patterns {spec.label!r}: mode {spec.mode!r} is unavailable: {reason}")


def add_crop_and_output_arguments(p, group, *, crop_default: str, example_size: str, default_out: str,
                                  cache_help: str, quiet_help: str) -> None:
    """The crop flags (into ``group``) and the scene-size and output flags (a group of their own
    on parser ``p``) that compare.py and equal_time.py share; parse_crop reads --crop."""
    group.add_argument("--crop", metavar="X0,Y0,X1,Y1",
                       help=f"region to magnify, pixels, rows top-down (default: {crop_default})")
    group.add_argument("--crop-size", type=int, default=32, help="side of the automatic crop (default 32)")
    group.add_argument("--magnify", type=int, default=8,
                       help="nearest-neighbour magnification of crops (default 8)")
    g = p.add_argument_group("scene and output")
    g.add_argument("--resolution", metavar="WxH", help=f"override the render resolution, e.g. {example_size}")
    g.add_argument("--percentage", type=int, help="override the resolution percentage (1-10000)")
    g.add_argument("--out", default=default_out, help=f"output folder (created; default {default_out})")
    g.add_argument("--cache", metavar="DIR", help=f"{cache_help} (default OUT/cache)")
    g.add_argument("--quiet", action="store_true", help=quiet_help)


def parse_crop(text: Optional[str], width: int, height: int) -> Optional[Tuple[int, int, int, int]]:
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*,\s*(\d+)\s*,\s*(\d+)\s*,\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"--crop {text!r} must be four integers x0,y0,x1,y1")
    x0, y0, x1, y1 = map(int, m.groups())
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise ValueError(f"--crop {text!r} must satisfy 0 <= x0 < x1 <= {width} and 0 <= y0 < y1 <= {height}")
    return x0, y0, x1, y1


def _args_for(args, registry, chosen: str):
    """A copy of ``args`` without the parameter flags of the other variants.

    ``cli.settings_from_args`` rightly rejects ``--lanczos-tau`` for a box filter; in a comparison
    such a flag applies to the variants that own it and is silent for the rest.
    """
    clean = copy.copy(args)
    for flag, users in cli._param_flags(registry).items():
        if chosen not in [u[0] for u in users]:
            setattr(clean, cli._dest(flag), None)
    return clean


def settings_for(args, pattern: str, filter_name: str, subpasses=None, samples=None):
    a = _args_for(_args_for(args, patterns.PATTERNS, pattern), filters.FILTERS, filter_name)
    a.subpasses = subpasses or args.subpasses
    a.samples = samples or args.samples
    return cli.settings_from_args(a, filter_name=filter_name, pattern=pattern)


