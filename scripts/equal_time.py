"""Our subpass render against Cycles' default at equal time, on one scene, with sharper filters.

    python scripts/equal_time.py blend/dof_subject.blend --resolution 128x96 --subpasses 16 --samples 4 \\
        --filters cycles-blackman-harris,mitchell,lanczos --out out/equal_time

1. The reference, cached under --cache: a jittered subpass render of --reference-samples
   samples per pixel (other pattern and Cycles seeds than the tested renders), reconstructed with
   every filter, and with Cycles' Blackman-Harris 1.5 for Cycles' default; it is two independent
   halves, and half the RMS difference of the halves is its own noise, taken out of every error
   (√(RMSE² − noise²)) and reported.  --cycles-reference also renders Cycles' own reference for
   the filters Cycles has, which then becomes theirs, cross-checked against the jittered one.
2. Timed in this run, never from the cache, in this order: Cycles' default (Blackman-Harris 1.5,
   its default sampling pattern, Automatic) at K·N samples; our K subpasses of N samples
   (--pattern), reconstructed with every filter of --filters; Cycles' default again at the
   samples that fit our time at its measured rate, until a run is within 8 % of our time (at most
   four native runs).  Each timed render follows an untimed 1-sample render of its own kind.
   What is timed is the wall time of each whole render call: ours, its K Cycles renders, their
   EXR files written and read and its reconstruction; Cycles, its render call and its EXR
   written and read back.  Adaptive sampling and denoising are off on both sides.
3. The verdict: ours with the first filter against the native run nearest our time, RMSE of
   x/(1+x) (bounded, so a few HDR highlights do not stand for the image), one line.

Writes to --out: contact_sheet.png and crops.png (the verdict in their titles; the crop is where
the filters' references differ most: the detail a sharper filter keeps), images/ (a PNG per image
through the scene's view transform, an EXR of each of ours), crops/, results.json and results.md
(the verdict first).  Prints the verdict last.  User errors exit with status 2 and one message.
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # scripts/, for blender -P
import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path
import kit.cli  # noqa: E402
from kit.compare import options  # noqa: E402
from addon.core import cli  # noqa: E402

DEFAULT_FILTERS = "cycles-blackman-harris,mitchell,lanczos"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="equal_time.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("blend", nargs="?", help="scene to open (omit when Blender already opened one)")
    cli.add_sampling_arguments(p)
    p.set_defaults(filter=None)  # replaced by --filters
    for action in p._actions:
        if action.dest == "filter":
            action.help = argparse.SUPPRESS
    g = p.add_argument_group("comparison")
    g.add_argument("--filters", default=DEFAULT_FILTERS,
                   help=f"comma-separated; the first is the verdict's (default {DEFAULT_FILTERS})")
    g.add_argument("--reference-samples", type=int, default=256, metavar="S",
                   help="samples per pixel of each reference, in two halves (default 256)")
    g.add_argument("--cycles-reference", action="store_true",
                   help="also render Cycles' own reference (two halves of --reference-samples / 2) for the filters "
                        "Cycles has and the baseline, and cross-check it against the jittered one")
    options.add_crop_and_output_arguments(p, g, crop_default="where the filters' references differ most",
                                          example_size="128x96", default_out="equal_time_out",
                                          cache_help="reference cache",
                                          quiet_help="no progress lines (the verdict is still printed)")
    return p


def check_args(args) -> None:
    if args.filter is not None:
        raise ValueError("equal_time.py takes --filters (a comma-separated list), not --filter")
    if args.reference_samples < 2 * args.samples:
        raise ValueError(f"--reference-samples {args.reference_samples!r} must be at least twice "
                         f"--samples ({args.samples}): two halves of at least one subpass each")
    if args.reference_samples > 65536:
        raise ValueError(f"--reference-samples {args.reference_samples!r} must be at most 65536")
    if not 1 <= args.magnify <= 64:
        raise ValueError(f"--magnify {args.magnify!r} must be between 1 and 64")
    if args.crop_size < 2:
        raise ValueError(f"--crop-size {args.crop_size!r} must be at least 2")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"--out {args.out!r} exists and is not a folder")


@kit.cli.user_errors("equal_time.py")
def main(argv=None) -> int:
    from kit.compare import equal_time_run

    args = build_parser().parse_args(cli.script_argv(argv))
    check_args(args)
    report = equal_time_run.run(args)
    print(report["verdict"], flush=True)
    return 0


if __name__ == "__main__":
    kit.cli.main_exit(main)
