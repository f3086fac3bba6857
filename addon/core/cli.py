"""Command-line flags generated from the pattern and filter registries (shared by all scripts).

A filter parameter ``p`` of filter ``f`` becomes ``--f-p`` (``--mitchell-b``, ``--lanczos-tau``,
``--gaussian-sigma``); the Cycles-compatible filters share one ``--cycles-width``.  Adding a
parameter to a registry class adds its flag here with no other edit.
"""
from __future__ import annotations

import argparse
import re
import sys
from typing import Dict, List, Optional, Tuple

from . import filters, patterns
from .reconstruct import NEGATIVE_POLICIES
from .settings import SamplingSettings


def script_argv(argv=None) -> List[str]:
    """The script's own arguments: those after '--' when Blender runs it
    (``blender -b scene.blend -P scripts/render.py -- ...``), else ``argv[1:]`` (plain python)."""
    argv = sys.argv if argv is None else list(argv)
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def _flag(owner: str, param: str) -> str:
    if param == "cycles_width":
        return "--cycles-width"
    return f"--{owner}-{param.replace('_', '-')}"


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def _param_flags(registry) -> Dict[str, List[Tuple[str, str, object]]]:
    """flag -> [(variant name, parameter name, Parameter)] (one flag may serve several variants)."""
    table: Dict[str, list] = {}
    for name, cls in registry.items():
        for p in cls.parameters:
            table.setdefault(_flag(name, p.name), []).append((name, p.name, p))
    return table


def add_sampling_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("sampling")
    g.add_argument("--pattern", default="best-candidate",
                   help=f"subpixel pattern, one of {sorted(patterns.PATTERNS)} (default best-candidate)")
    g.add_argument("--subpasses", type=int, default=16, metavar="K", help="number of subpasses (pattern offsets)")
    g.add_argument("--samples", type=int, default=4, metavar="N", help="Cycles samples per subpass")
    g.add_argument("--seed", type=int, default=0, help="pattern seed (Cycles' own seed is the scene's)")
    for flag, users in _param_flags(patterns.PATTERNS).items():
        p = users[0][2]
        g.add_argument(flag, type=p.kind, default=None, help=f"{p.description} ({', '.join(u[0] for u in users)})")
    g = parser.add_argument_group("reconstruction")
    g.add_argument("--filter", default="mitchell", help=f"reconstruction filter, one of {sorted(filters.FILTERS)}")
    g.add_argument("--radius", type=float, default=None, help="filter radius in pixels (default: the filter's own)")
    for flag, users in _param_flags(filters.FILTERS).items():
        p = users[0][2]
        g.add_argument(flag, type=p.kind, default=None, help=f"{p.description} ({', '.join(u[0] for u in users)})")
    g.add_argument("--negative", default="keep", choices=list(NEGATIVE_POLICIES),
                   help="what to do with negative lobes' output: keep, clamp to >= 0, or range-compress")


def _collect(args, registry, chosen: str) -> Dict[str, float]:
    params = {}
    for flag, users in _param_flags(registry).items():
        value = getattr(args, _dest(flag), None)
        if value is None:
            continue
        owners = [u for u in users if u[0] == chosen]
        if not owners:
            raise ValueError(f"{flag} does not apply to {chosen!r}; it is for {[u[0] for u in users]}")
        params[owners[0][1]] = value
    return params


def settings_from_args(args, filter_name: Optional[str] = None, pattern: Optional[str] = None) -> SamplingSettings:
    """Build validated settings; ValueError (naming the value) on any bad flag."""
    filter_name = filter_name or args.filter
    pattern = pattern or args.pattern
    if filter_name not in filters.FILTERS:
        raise ValueError(f"{filter_name!r} is not a filter; choose one of {sorted(filters.FILTERS)}")
    if pattern not in patterns.PATTERNS:
        raise ValueError(f"{pattern!r} is not a pattern; choose one of {sorted(patterns.PATTERNS)}")
    return SamplingSettings(
        pattern=pattern, subpasses=args.subpasses, samples=args.samples, seed=args.seed,
        filter=filter_name, radius=args.radius,
        filter_params=_collect(args, filters.FILTERS, filter_name),
        pattern_params=_collect(args, patterns.PATTERNS, pattern),
        negative=args.negative,
    )


def parse_resolution(text: str) -> Tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ValueError(f"--resolution {text!r} must look like 640x480 (positive integers)")
    return int(m.group(1)), int(m.group(2))


def parse_frames(text: str) -> List[int]:
    m = re.fullmatch(r"\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*)?", text or "")
    if not m:
        raise ValueError(f"--frames {text!r} must be a frame (7) or an inclusive range (1-24)")
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) is not None else a
    if b < a:
        raise ValueError(f"--frames {text!r}: the range ends before it starts")
    return list(range(a, b + 1))


def parse_names(text: str, registry, what: str, flag: str) -> List[str]:
    """A comma-separated list of registry names (``--patterns a,b``), each valid and once."""
    names = [n.strip() for n in (text or "").split(",") if n.strip()]
    if not names:
        raise ValueError(f"{flag} {text!r} names no {what}")
    for n in names:
        if n not in registry:
            raise ValueError(f"{flag}: {n!r} is not a {what}; choose one of {sorted(registry)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{flag} {text!r} names a {what} twice")
    return names
