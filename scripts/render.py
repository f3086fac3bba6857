"""Render a scene with Custom Sampling: one Cycles subpass per pattern offset, then reconstruct.

    blender -b scene.blend -P scripts/render.py -- --pattern best-candidate --subpasses 16 --out out.exr
    python scripts/render.py scene.blend --filter lanczos --lanczos-tau 3 --out out.exr --png out.png

The .blend on disk is never modified; --resolution, --percentage and --frames change the loaded
scene in memory only.  User errors exit with status 2 and one message, no traceback.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core import cli  # noqa: E402


def script_argv(argv=None):
    """Arguments after '--' when run inside Blender (`blender -b f.blend -P render.py -- ...`)."""
    argv = sys.argv if argv is None else argv
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="render.py", description=__doc__.split("\n\n")[0])
    p.add_argument("blend", nargs="?", help="scene to open (omit when Blender already opened one)")
    cli.add_sampling_arguments(p)
    g = p.add_argument_group("scene and output")
    g.add_argument("--resolution", metavar="WxH", help="override the render resolution, e.g. 640x480")
    g.add_argument("--percentage", type=int, help="override the resolution percentage (1-10000)")
    g.add_argument("--frames", metavar="A-B", help="frame or inclusive frame range (default: current frame)")
    g.add_argument("--out", default="custom_sampling.exr",
                   help="output EXR; '#' runs become the frame number (default custom_sampling.exr)")
    g.add_argument("--png", help="also write a PNG preview through the scene's view transform")
    g.add_argument("--cache", metavar="DIR", help="subpass cache folder: reuse subpasses already rendered")
    g.add_argument("--refilter", action="store_true", help="reconstruct from the cache only; never render")
    g.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def open_scene(blend):
    import bpy

    if blend:
        path = Path(blend)
        if not path.is_file():
            raise ValueError(f"scene file {blend!r} does not exist")
        bpy.ops.wm.open_mainfile(filepath=str(path.resolve()))
    return bpy.context.scene


def apply_overrides(scene, args) -> None:
    r = scene.render
    if args.resolution:
        r.resolution_x, r.resolution_y = cli.parse_resolution(args.resolution)
    if args.percentage is not None:
        if not 1 <= args.percentage <= 10000:
            raise ValueError(f"--percentage {args.percentage!r} must be between 1 and 10000")
        r.resolution_percentage = args.percentage


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(script_argv(argv))
    try:
        settings = cli.settings_from_args(args)
        frames = cli.parse_frames(args.frames) if args.frames else None
        if args.refilter and not args.cache:
            raise ValueError("--refilter needs --cache DIR (the subpasses to re-filter)")
        from addon.blender.output import check_writable, frame_path, write_exr, write_png_preview
        from addon.blender.subpass_renderer import render_blocking

        scene = open_scene(args.blend)
        apply_overrides(scene, args)
        frames = frames or [scene.frame_current]
        many = len(frames) > 1
        for frame in frames:
            check_writable(frame_path(args.out, frame, many))
            if args.png:
                check_writable(frame_path(args.png, frame, many))

        def progress(p):
            if not args.quiet:
                src = "cached" if p.from_cache else "rendered"
                print(f"frame {p.frame} subpass {p.subpass}/{p.total} {src}  "
                      f"elapsed {p.elapsed:.2f} s  ETA {p.eta:.2f} s", flush=True)

        for frame in frames:
            t = time.perf_counter()
            out = render_blocking(scene, settings, cache_dir=args.cache, refilter_only=args.refilter,
                                  progress=progress, frame=frame)
            exr = write_exr(frame_path(args.out, frame, many), out.pixels, out.metadata)
            msg = f"wrote {exr}"
            if args.png:
                msg += f" and {write_png_preview(scene, out.pixels, frame_path(args.png, frame, many))}"
            print(f"{msg} ({out.rendered} rendered, {out.cached} from cache, "
                  f"{time.perf_counter() - t:.2f} s)", flush=True)
    except KeyboardInterrupt:
        print("render.py: cancelled; scene settings restored", file=sys.stderr)
        return 130
    except Exception as exc:
        from addon.blender.subpass_renderer import RenderCancelled

        if isinstance(exc, RenderCancelled):
            print(f"render.py: {exc}", file=sys.stderr)
            return 130
        if isinstance(exc, ValueError):  # every user error in the project is a ValueError
            print(f"render.py: error: {exc}", file=sys.stderr)
            return 2
        raise
    return 0


if __name__ == "__main__":
    code = main()
    if code:
        sys.exit(code)
