"""Compare subpixel patterns and reconstruction filters with Cycles' own sampling, against references.

    python scripts/compare.py blend/zone_plate.blend --patterns jittered,poisson-disk,best-candidate \\
        --filters box,gaussian,mitchell,lanczos,blackman-harris --subpasses 16 --samples 4 --out out/zp
    blender -b blend/fence.blend -P scripts/compare.py -- --resolution 320x240 --out out/fence

Each pattern is rendered once (K subpasses of N samples, cached) and re-filtered from the cache
with every filter.  A ``pattern@mode`` entry (``--patterns jittered,best-candidate@atlas,
poisson-disk@camera``; no suffix = ``shift``) renders that pattern's image-plane version through
the OSL offset camera instead: per-pixel renders have no subpass cache, so each is rendered once
per run and every filter is reconstructed from the same slots as they arrive.  Cycles' native render (Blackman-Harris 1.5 and box) at the same K·N samples
per pixel is the baseline.  The reference for a filter is a jittered render with many subpasses
(--reference-subpasses) reconstructed with that same filter, so each method is scored against
what its own filter converges to, not penalised for being sharper or softer.  Box and the
Cycles-compatible filters are also cross-checked against a high-sample native Cycles render.

Writes to --out: contact_sheet.png, crops.png (+ crops/), heatmaps.png, patterns.png, images/
(one PNG per method, through the scene's view transform), results.json and results.md.
Re-running with the same --cache renders nothing that was rendered before.  The .blend is never
modified.  User errors exit with status 2 and one message, no traceback.

The parts (renders, measures, pictures, reports) are in scripts/kit/compare/.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # scripts/, for blender -P
import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path
import kit.cli  # noqa: E402
from addon.core import cli  # noqa: E402
from kit.compare import comparison, options  # noqa: E402
from kit.compare.options import DEFAULT_FILTERS, DEFAULT_PATTERNS  # noqa: E402


# -- arguments --------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    from addon.core.modes import DEFAULT_MODE, MODE_NAMES  # imports no bpy

    p = argparse.ArgumentParser(prog="compare.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("blend", nargs="?", help="scene to open (omit when Blender already opened one)")
    cli.add_sampling_arguments(p)
    # One pattern and one filter make no comparison: these two are replaced by lists.
    p.set_defaults(pattern=None, filter=None)
    for action in p._actions:
        if action.dest in ("pattern", "filter"):
            action.help = argparse.SUPPRESS
    g = p.add_argument_group("comparison")
    g.add_argument("--patterns", default=DEFAULT_PATTERNS, help=f"comma-separated, each NAME or NAME@MODE, MODE one of {', '.join(MODE_NAMES)} "
                        f"(default {DEFAULT_MODE}; see render.py --mode) (default {DEFAULT_PATTERNS})")
    g.add_argument("--filters", default=DEFAULT_FILTERS, help=f"comma-separated (default {DEFAULT_FILTERS})")
    g.add_argument("--reference-subpasses", type=int, default=256, metavar="K",
                   help="subpasses of the jittered reference render (default 256)")
    g.add_argument("--reference-samples", type=int, default=None, metavar="N",
                   help="samples per reference subpass (default: --samples)")
    g.add_argument("--no-cross-check", action="store_true",
                   help="skip the high-sample native Cycles renders that cross-check the references")
    options.add_crop_and_output_arguments(p, g, crop_default="highest error variance", example_size="320x240",
                                          default_out="compare_out", cache_help="subpass and native render cache",
                                          quiet_help="no progress lines")
    return p


def check_args(args) -> None:
    if args.pattern is not None or args.filter is not None:
        raise ValueError("compare.py takes --patterns and --filters (comma-separated lists), "
                         "not --pattern/--filter")
    if not 1 <= args.reference_subpasses <= 4096:
        raise ValueError(f"--reference-subpasses {args.reference_subpasses!r} must be between 1 and 4096")
    if args.reference_samples is not None and args.reference_samples < 1:
        raise ValueError(f"--reference-samples {args.reference_samples!r} must be at least 1")
    if args.magnify < 1 or args.magnify > 64:
        raise ValueError(f"--magnify {args.magnify!r} must be between 1 and 64")
    if args.crop_size < 2:
        raise ValueError(f"--crop-size {args.crop_size!r} must be at least 2")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {args.out!r} exists and is not a folder")



@kit.cli.user_errors("compare.py")
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(cli.script_argv(argv))
    check_args(args)
    report = comparison.run(args)
    if not args.quiet:
        r = report["renders"]
        print(f"wrote {args.out}: {len(report['methods'])} methods, {r['subpasses_rendered']} subpasses and "
              f"{r['native_rendered']} native renders rendered, "
              + (f"{r['per_pixel_rendered']} per-pixel renders, " if r["per_pixel_rendered"] else "")
              + f"{r['subpasses_cached']} subpasses and "
              f"{r['native_cached']} native renders from the cache ({report['total_seconds']:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    kit.cli.main_exit(main)
