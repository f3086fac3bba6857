"""Add partial renders (``render.py --only-subpasses A:B --partial P``) into the final EXR.

    python scripts/merge.py part_0.npz part_1.npz part_2.npz --out final.exr --png final.png

The partials must come from the same scene, frame, pattern and parameters, seed, K, N, filter and
parameters and negative policy, and hold disjoint subpasses; missing subpasses are refused unless
--allow-missing.  The EXR carries a single render's metadata (render_seconds: the partials' sum).
Needs no Blender: --png writes a plain sRGB preview (no view transform; addon/core/srgb_png.py).
User errors exit with status 2 and one message naming the files; nothing is written then.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core import exr_io, partial  # noqa: E402
from addon.core.srgb_png import write_srgb_png  # noqa: E402
from kit.cli import user_errors  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="merge.py", description=__doc__.split("\n\n")[0])
    p.add_argument("partials", nargs="+", metavar="PARTIAL", help="partial files (.npz) of one frame")
    p.add_argument("--out", required=True, help="the merged EXR")
    p.add_argument("--png", help="also a plain sRGB PNG preview (no view transform)")
    p.add_argument("--allow-missing", action="store_true",
                   help="merge even when some subpasses are in no partial (the EXR notes which)")
    return p


def _check_folder(path: str, what: str) -> None:
    folder = Path(path).parent
    if not folder.is_dir():
        raise ValueError(f"{what} folder {str(folder)!r} does not exist")


@user_errors("merge.py")  # a ValueError (PartialError, WriteError, ExrError): one line, exit 2
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _check_folder(args.out, "output")
    if args.png:
        _check_folder(args.png, "PNG preview")
    merged = partial.merge_partials(args.partials, allow_missing=args.allow_missing)
    pixels = merged.pixels()
    meta = merged.metadata()
    exr_io.write_exr(args.out, pixels, ("R", "G", "B", "A"), meta, what="the output EXR")
    msg = f"wrote {args.out}"
    if args.png:
        msg += f" and {write_srgb_png(args.png, pixels)}"
    k = merged.header["settings"]["subpasses"]
    if merged.missing:
        print(f"merge.py: warning: merged without subpasses {partial.subpass_ranges(merged.missing)} of K = {k}",
              file=sys.stderr)
    print(f"{msg} ({len(merged.parts)} partials, {k - len(merged.missing)} of {k} subpasses)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
