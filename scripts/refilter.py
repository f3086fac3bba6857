"""Re-filter cached subpasses with another filter, without Blender.

    python scripts/refilter.py CACHE_DIR --filter lanczos --lanczos-tau 3 --out frame.exr
    python scripts/refilter.py CACHE_DIR --frame 12 --filter gaussian --gaussian-sigma 0.4 --out f12.exr --png f12.png

Reads one frame's subpasses from a subpass cache (``render.py --cache DIR``) and reconstructs them
with the chosen filter: the same pixels, bit for bit, as ``render.py scene.blend --cache DIR
--refilter`` with that filter, since both add the same cached samples to the same film
(``addon/core/refilter.py``).  Needs no ``bpy``: it runs where Blender cannot be installed.
A folder with several frames needs --frame (or --entry, the start of the entry's folder name).
The EXR is multilayer with every cached pass when the frame has passes.  --png writes a plain sRGB
preview (no view transform; addon/core/srgb_png.py).  User errors exit with status 2 and one
message naming the value; nothing is written then.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core import cli, error, exr_io, refilter  # noqa: E402
from addon.core.srgb_png import write_srgb_png  # noqa: E402
from kit.cli import user_errors  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="refilter.py", description=__doc__.split("\n\n")[0],
                                formatter_class=cli.HelpFormatter)
    p.add_argument("cache", metavar="CACHE_DIR", help="the subpass cache folder (render.py --cache)")
    p.add_argument("--out", required=True, help="the re-filtered image (.exr)")
    p.add_argument("--png", help="also a plain sRGB PNG preview (no view transform)")
    p.add_argument("--frame", type=int, help="the cached frame to re-filter (default: the only one)")
    p.add_argument("--entry", help="the cache entry, by the start of its folder name (default: the only one)")
    p.add_argument("--subpasses", type=int, metavar="K",
                   help="use subpasses 0..K-1 (default: every subpass stored from 0 on)")
    cli.add_reconstruction_arguments(p)
    return p


def _check_out(path: str, flag: str, suffix: str) -> None:
    out = Path(path)
    if out.suffix.lower() != suffix:
        more = (" (PNG, JPEG and TIFF go through the scene's view transform, which needs Blender: "
                "use render.py --refilter, or --png here for a plain sRGB preview)" if suffix == ".exr" else "")
        raise ValueError(f"{flag} {path!r}: refilter.py writes {suffix} files{more}")
    if out.is_dir():
        raise ValueError(f"{flag} {path!r} is a folder, not a file")
    if not out.parent.is_dir():
        raise ValueError(f"{flag} {path!r}: folder {str(out.parent)!r} does not exist")


@user_errors("refilter.py")  # a ValueError (RefilterError, CacheError, WriteError): one line, exit 2
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _check_out(args.out, "--out", ".exr")
    if args.png:
        _check_out(args.png, "--png", ".png")
    name, radius, params = cli.filter_from_args(args)
    entry = refilter.pick_entry(args.cache, frame=args.frame, key=args.entry)
    k = refilter.subpass_count(entry, args.subpasses)
    settings = refilter.settings_for(entry, k, name, radius, params, args.negative,
                                     **cli.reconstruction_options(args))
    done = refilter.refilter(entry, settings)
    if done.result.passes:
        exr_io.write_multilayer_exr(args.out, done.planes(), done.metadata, header=done.result.header,
                                    what="the output EXR")
    else:
        exr_io.write_exr(args.out, done.result.pixels, ("R", "G", "B", "A"), done.metadata,
                         what="the output EXR")
    msg = f"wrote {args.out}"
    if args.png:
        msg += f" and {write_srgb_png(args.png, done.result.pixels)}"
    h, w = done.result.pixels.shape[:2]
    print(f"{msg} (frame {entry.fields.get('frame')}, {w}x{h}, {k} subpasses, "
          f"{settings.make_filter().name} filter{error.summary(done.metadata)})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
