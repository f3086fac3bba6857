"""Render a scene with Custom Sampling: one Cycles subpass per pattern offset, then reconstruct.

    blender -b scene.blend -P scripts/render.py -- --pattern best-candidate --subpasses 16 --out out.exr
    python scripts/render.py scene.blend --filter lanczos --lanczos-tau 3 --out out.exr --png out.png
    python scripts/render.py scene.blend --subpasses 64 --adaptive --target-error 0.005 --subpass-map n.png

--adaptive renders the first subpasses everywhere, then later ones only over the tiles whose error
estimate is still above --target-error (or, with --time-budget, the tiles with the largest errors
until the time is spent); --subpass-map writes how many subpasses each pixel got.  With --cache,
changing only the filter re-filters without rendering (add --refilter to make sure nothing renders),
and a scene found to be noise-free renders one sample per subpass (--no-noise-probe turns that off).

The .blend on disk is never modified; --resolution, --percentage and --frames change the loaded
scene in memory only.  User errors exit with status 2 and one message, no traceback.
"""
from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core import cli  # noqa: E402
from farm import dask_cli  # noqa: E402  flags only; imports no dask
from addon.core.adaptive import (DEFAULT_MIN_SUBPASSES, DEFAULT_PATIENCE, DEFAULT_PATIENCE_NEAR,  # noqa: E402
                                 DEFAULT_TARGET_ERROR, DEFAULT_TILE_SIZE, MERGE_STRATEGIES, AdaptiveSettings)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="render.py", description=__doc__.split("\n\n")[0])
    p.add_argument("blend", nargs="?", help="scene to open (omit when Blender already opened one)")
    cli.add_sampling_arguments(p)
    dask_cli.add_arguments(p)
    from addon.core.modes import DEFAULT_MODE, MODE_NAMES  # imports no bpy

    p.add_argument("--mode", choices=MODE_NAMES, default=DEFAULT_MODE,
                   help="shift: camera-shift subpasses, the same offsets in every pixel (default, "
                        "works everywhere); camera: OSL camera with offsets varying per pixel, one "
                        "render per slot; atlas: the same with many slots side by side per render; "
                        "mapped: one ordinary render whose samples land on the slots, averaged by "
                        "Cycles (filters without negative lobes; subpasses and samples powers of two)")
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
    g.add_argument("--noise-probe", action=argparse.BooleanOptionalAction, default=True,
                   help="probe subpass 0 under two seeds; identical means noise-free: 1 sample per subpass "
                        "(default on)")
    a = p.add_argument_group("adaptive (render later subpasses only where tiles still need them)")
    a.add_argument("--adaptive", action="store_true", help="turn adaptive subpasses on")
    stop = a.add_mutually_exclusive_group()
    stop.add_argument("--target-error", type=float, metavar="E",
                      help=f"stop a tile when its estimated RMS error is below E (linear colour; "
                           f"default {DEFAULT_TARGET_ERROR})")
    stop.add_argument("--time-budget", type=float, metavar="SECONDS",
                      help="instead of a target: spend this long on the frame, worst tiles first")
    a.add_argument("--tile-size", type=int, default=DEFAULT_TILE_SIZE, metavar="PX",
                   help=f"tile side in pixels (default {DEFAULT_TILE_SIZE})")
    a.add_argument("--min-subpasses", type=int, default=DEFAULT_MIN_SUBPASSES, metavar="K0",
                   help=f"subpasses every pixel gets first (default {DEFAULT_MIN_SUBPASSES})")
    a.add_argument("--patience", type=int, default=DEFAULT_PATIENCE, metavar="R",
                   help=f"rounds in a row a tile must look done before it stops (default "
                        f"{DEFAULT_PATIENCE}; 2 is faster, and risks missing sub-pixel detail)")
    a.add_argument("--patience-near", type=int, default=DEFAULT_PATIENCE_NEAR, metavar="R",
                   help=f"the same for a tile next to one still sampling (default {DEFAULT_PATIENCE_NEAR})")
    a.add_argument("--merge", default="auto", metavar="HOW",
                   help=f"how tiles become render borders, one of {sorted(MERGE_STRATEGIES)} (default auto)")
    a.add_argument("--subpass-map", metavar="PATH",
                   help="write the subpasses each pixel got: .png as colours, else EXR (channel Y)")
    f = p.add_argument_group("partial renders (farms: scripts/merge.py adds the partials)")
    f.add_argument("--only-subpasses", metavar="A:B",
                   help="render only subpasses A..B-1 of the K; needs --partial")
    f.add_argument("--partial", metavar="PATH",
                   help="write those subpasses' float64 sums here (.npz, addon/core/partial.py) "
                        "instead of an EXR ('#' runs become the frame number); needs --only-subpasses")
    return p


def adaptive_from_args(args):
    """``AdaptiveSettings`` from the flags, None without --adaptive; ValueError naming a bad value."""
    given = [f for f in ("target_error", "time_budget", "subpass_map") if getattr(args, f) is not None]
    if not args.adaptive:
        if given:
            flag = "--" + given[0].replace("_", "-")
            raise ValueError(f"{flag} needs --adaptive")
        return None
    if args.tile_size < 4:
        raise ValueError(f"--tile-size {args.tile_size!r} must be at least 4 pixels")
    try:
        return AdaptiveSettings(target_error=args.target_error, time_budget=args.time_budget,
                                tile_size=args.tile_size, min_subpasses=args.min_subpasses,
                                patience=args.patience, patience_near=args.patience_near,
                                merge=args.merge)
    except ValueError as exc:
        text = str(exc)
        for field in ("target_error", "time_budget", "tile_size", "min_subpasses", "patience_near", "patience",
                      "merge"):
            text = text.replace(f"{field}=", f"--{field.replace('_', '-')} ")
        raise ValueError(text) from None


def partial_range_from_args(args, settings, adaptive):
    """range(A, B) of --only-subpasses A:B (None without it); ValueError naming a bad combination."""
    if (args.only_subpasses is None) != (args.partial is None):
        given, needed = (("--only-subpasses", "--partial PATH") if args.partial is None
                         else ("--partial", "--only-subpasses A:B"))
        raise ValueError(f"{given} needs {needed}")
    if args.partial is None:
        return None
    from addon.core.partial import parse_subpass_range

    only = parse_subpass_range(args.only_subpasses, settings.subpasses)
    # Adaptive tiles and the per-pixel modes do not split into independent subpass sums.
    if adaptive is not None or args.mode != "shift":
        raise ValueError("--partial renders uniform camera-shift subpasses only (--mode shift, no --adaptive)")
    for flag in ("png", "subpass_map"):
        if getattr(args, flag) is not None:
            raise ValueError(f"--{flag.replace('_', '-')} does not apply to --partial (a partial has no image; "
                             "scripts/merge.py writes the EXR and --png)")
    return only


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(cli.script_argv(argv))
    closing = contextlib.ExitStack()  # the Dask client and cluster, if any
    try:
        settings = cli.settings_from_args(args)
        adaptive = adaptive_from_args(args)
        farm_options = dask_cli.options_from_args(args)
        if farm_options is not None:
            dask_cli.check_combination(args)
        frames = cli.parse_frames(args.frames) if args.frames else None
        if args.refilter and not args.cache:
            raise ValueError("--refilter needs --cache DIR (the subpasses to re-filter)")
        only = partial_range_from_args(args, settings, adaptive)
        from addon.blender.output import check_writable, frame_path, write_png_preview, write_render
        from addon.blender import jobs

        if adaptive is not None:
            from addon.blender.jobs.adaptive_job import check_adaptive_pattern, write_count_map

            check_adaptive_pattern(settings.pattern)

        from addon.blender.scene_loading import apply_size_overrides, open_scene

        scene = open_scene(args.blend)
        apply_size_overrides(scene, args.resolution, args.percentage)
        frames = frames or [scene.frame_current]
        many = len(frames) > 1
        for frame in frames:
            if only is not None:  # a partial writes no EXR, PNG or map (refused above)
                check_writable(frame_path(args.partial, frame, many))
                continue
            check_writable(frame_path(args.out, frame, many))
            if args.png:
                check_writable(frame_path(args.png, frame, many))
            if args.subpass_map:
                check_writable(frame_path(args.subpass_map, frame, many))

        # In the per-pixel modes a step is one Cycles render of one (camera) or G (atlas) slots.
        unit = "subpass" if args.mode == "shift" else "render"

        def progress(p):
            if not args.quiet:
                src = "cached" if p.from_cache else "rendered"
                print(f"frame {p.frame} {unit} {p.subpass}/{p.total} {src}  "
                      f"elapsed {p.elapsed:.2f} s  ETA {p.eta:.2f} s", flush=True)

        render_frame = jobs.render_frame
        if farm_options is not None:  # imported only here: plain renders and the add-on never need dask
            from farm.dask_render import Backend

            render_frame = closing.enter_context(Backend(farm_options, args.blend, args.resolution,
                                                         args.percentage, frames, quiet=args.quiet))
        for frame in frames:
            t = time.perf_counter()
            if only is not None:
                from addon.blender.partial_render import render_partial

                path = frame_path(args.partial, frame, many)
                out = render_partial(path, scene, settings, only, frame=frame, cache_dir=args.cache,
                                     refilter_only=args.refilter, progress=progress,
                                     noise_probe=args.noise_probe)
                for note in out.notes:
                    print(note, flush=True)
                print(f"wrote partial {path} (subpasses {only.start}:{only.stop} of {settings.subpasses}; "
                      f"{out.rendered} rendered, {out.cached} from cache, {time.perf_counter() - t:.2f} s)",
                      flush=True)
                continue
            if args.cache and adaptive is None and not args.quiet and frame == scene.frame_current:
                print(f"cache: {jobs.cache_report(scene, settings, args.cache, args.noise_probe).message()}", flush=True)
            out = render_frame(args.mode, scene, settings, adaptive=adaptive, cache_dir=args.cache,
                               refilter_only=args.refilter, progress=progress, frame=frame,
                               # The probe picks N for camera-shift subpasses only.
                               noise_probe=args.noise_probe and args.mode == "shift")
            for note in out.notes:
                print(note, flush=True)
            exr = write_render(frame_path(args.out, frame, many), out)
            msg = f"wrote {exr}"
            if args.png:
                msg += f" and {write_png_preview(scene, out.pixels, frame_path(args.png, frame, many))}"
            if out.subpass_counts is not None:
                ad = out.metadata["adaptive"]
                print(f"adaptive: {ad['mean_subpasses']:.2f} subpasses per pixel on average "
                      f"(min {ad['min_subpasses_got']}, max {ad['max_subpasses_got']}), "
                      f"{ad['work_fraction']:.0%} of the uniform work"
                      f"{', replayed from the cache' if ad['replayed'] else ''}", flush=True)
                if args.subpass_map:
                    msg += " and " + str(write_count_map(frame_path(args.subpass_map, frame, many),
                                                         out.subpass_counts, settings.subpasses))
            print(f"{msg} ({out.rendered} rendered, {out.cached} from cache, "
                  f"{time.perf_counter() - t:.2f} s)", flush=True)
    except KeyboardInterrupt:
        print("render.py: cancelled; scene settings restored", file=sys.stderr)
        return 130
    except Exception as exc:
        from addon.blender.jobs import RenderCancelled

        if isinstance(exc, RenderCancelled):
            print(f"render.py: {exc}", file=sys.stderr)
            return 130
        if isinstance(exc, ValueError):  # every user error in the project is a ValueError
            print(f"render.py: error: {exc}", file=sys.stderr)
            return 2
        raise
    finally:
        closing.close()  # cancels unfinished Dask tasks (Ctrl-C, errors), stops a local cluster
    return 0


if __name__ == "__main__":
    code = main()
    if code:
        sys.exit(code)
