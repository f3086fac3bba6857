"""What benchmark.py measures, from its flags: scenes (with their sizes and reference budgets),
patterns, filters, subpass counts K, repetitions."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

from addon.core import filters, patterns
from addon.core.cli import parse_names, parse_resolution
from addon.core.settings import MAX_SUBPASSES
from kit.bootstrap import ROOT

BLEND = ROOT / "blend"
KS = (1, 4, 16, 64)
# Emission-only test cards have no Monte Carlo noise: N > 1 samples at one offset would only
# resample the same point (the point filter is 0.0025 px wide), so they run N = 1.  The path-traced
# interior needs samples, and at 160x120 one sample per pixel costs it 40x what a test card does.
# The showroom (issue 20's heavier path-traced scene: glass, metals, depth of field) runs as the
# interior does.
FULL_SCENES = {
    "checker_horizon": dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512),
    "fence": dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512),
    "text": dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512),
    "zone_plate": dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512),
    "interior": dict(resolution=(80, 60), samples=4, ref_samples=1024, ref_subpasses=256),
    "showroom": dict(resolution=(80, 60), samples=4, ref_samples=1024, ref_subpasses=256),
}
OTHER_SCENE = dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512)
QUICK = dict(scenes=["checker_horizon"], patterns=["best-candidate", "jittered"],
             filters=["box", "blackman-harris", "mitchell"], ks=(1, 4),
             scene=dict(resolution=(32, 24), samples=1, ref_samples=256, ref_subpasses=64))


@dataclass
class ScenePlan:
    name: str
    path: Path
    resolution: Tuple[int, int]
    samples: int
    ref_samples: int  # total spp of the native reference (two halves)
    ref_subpasses: int  # total subpasses of the jittered reference (two halves)


@dataclass
class Plan:
    scenes: List[ScenePlan]
    patterns: List[str]
    filters: List[str]
    ks: Tuple[int, ...]
    repeats: int
    seed: int
    flip: bool
    quick: bool
    out: Path
    quiet: bool


def _names(text: Optional[str], registry, what: str, flag: str, default: Sequence[str]) -> List[str]:
    return list(default) if text is None else parse_names(text, registry, what, flag)


def make_plan(args) -> Plan:
    if args.quick:
        default_scenes, default_patterns, default_filters = QUICK["scenes"], QUICK["patterns"], QUICK["filters"]
    else:
        default_scenes = sorted(p.stem for p in BLEND.glob("*.blend"))
        default_patterns, default_filters = list(patterns.PATTERNS), list(filters.FILTERS)
    available = {p.stem: p for p in BLEND.glob("*.blend")}
    if not available:
        raise ValueError(f"no .blend scenes in {str(BLEND)!r} (run scripts/make_scenes.py --out blend/)")
    scene_names = _names(args.scenes, available, "scene", "--scenes", default_scenes)
    pattern_names = _names(args.patterns, patterns.PATTERNS, "pattern", "--patterns", default_patterns)
    filter_names = _names(args.filters, filters.FILTERS, "filter", "--filters", default_filters)
    if args.ks is None:
        ks = QUICK["ks"] if args.quick else KS
    else:
        try:
            ks = tuple(sorted({int(v) for v in args.ks.split(",") if v.strip()}))
        except ValueError:
            raise ValueError(f"--ks {args.ks!r} must be comma-separated integers") from None
        if not ks or ks[0] < 1 or ks[-1] > MAX_SUBPASSES:
            raise ValueError(f"--ks {args.ks!r} must name subpass counts between 1 and {MAX_SUBPASSES}")
    if args.repeats is None:
        args.repeats = 3 if args.quick else 5
    if args.repeats < 3:
        raise ValueError(f"--repeats {args.repeats!r} must be at least 3 (timings are medians of >= 3 runs)")
    for flag, value in (("--samples", args.samples), ("--reference-samples", args.reference_samples),
                        ("--reference-subpasses", args.reference_subpasses)):
        if value is not None and value < 2 - (flag == "--samples"):
            raise ValueError(f"{flag} {value!r} is too small")
    if args.reference_subpasses is not None and args.reference_subpasses > 2 * MAX_SUBPASSES:
        raise ValueError(f"--reference-subpasses {args.reference_subpasses!r} must be at most {2 * MAX_SUBPASSES}")
    resolution = parse_resolution(args.resolution) if args.resolution else None
    if resolution and min(resolution) < 4:
        # Blender would silently raise it to 4 and every row would name the wrong size.
        raise ValueError(f"--resolution {args.resolution!r}: Blender's smallest render size is 4x4")
    out = default_out(args)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} exists and is not a folder")
    scenes = []
    for name in scene_names:
        base = dict(QUICK["scene"] if args.quick else FULL_SCENES.get(name, OTHER_SCENE))
        if resolution:
            base["resolution"] = resolution
        for key in ("samples", "reference_samples", "reference_subpasses"):
            value = getattr(args, key)
            if value is not None:
                base[{"reference_samples": "ref_samples", "reference_subpasses": "ref_subpasses"}.get(key, key)] = value
        scenes.append(ScenePlan(name, available[name], **base))
    return Plan(scenes, pattern_names, filter_names, ks, args.repeats, args.seed, not args.no_flip,
                args.quick, out, args.quiet)




def default_out(args) -> Path:
    """--out, or bench_out/benchmark (bench_out/benchmark-quick with --quick)."""
    return Path(args.out) if args.out else ROOT / "bench_out" / ("benchmark-quick" if args.quick else "benchmark")
