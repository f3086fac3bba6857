"""The render command's run logic, shared by ``scripts/render.py`` and the installed extension's
``blender -c custom_sampling render scene.blend [flags]``.

The flags are ``core.cli.build_render_parser``'s (one definition for both); this module opens the
scene, checks every output before anything renders, renders each frame (``jobs.render_frame``, or
a ``CommandExtension``'s backend) and writes the EXR, the PNG and the subpass map.  User errors
(every one is a ValueError) end with exit status 2 and one message, Ctrl-C and a cancelled render
with 130; the scene on disk is never modified.
"""
from __future__ import annotations

import contextlib
import sys
import time
from typing import List, Optional, Sequence

from ..core import cli

# ``blender -c custom_sampling <command>``: the id Blender's ``-c`` looks up.
CLI_COMMAND_ID = "custom_sampling"


def main(argv: Optional[List[str]] = None, *, prog: str = "render.py",
         extensions: Sequence[cli.CommandExtension] = ()) -> int:
    """Parse ``argv`` (the command's own arguments) and render; the exit status."""
    parser = cli.build_render_parser(prog, extensions)
    args = parser.parse_args(argv)
    return run(args, prog=prog, extensions=extensions)


def run(args, *, prog: str = "render.py", extensions: Sequence[cli.CommandExtension] = ()) -> int:
    """Render what the parsed ``args`` ask for; the exit status (0, 2 for a user error, 130 cancelled)."""
    closing = contextlib.ExitStack()  # an extension's backend (the Dask client and cluster), if any
    try:
        _run(args, extensions, closing)
    except KeyboardInterrupt:
        print(f"{prog}: cancelled; scene settings restored", file=sys.stderr)
        return 130
    except Exception as exc:
        from .jobs import RenderCancelled

        if isinstance(exc, RenderCancelled):
            print(f"{prog}: {exc}", file=sys.stderr)
            return 130
        if isinstance(exc, ValueError):  # every user error in the project is a ValueError
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        raise
    finally:
        closing.close()  # cancels a backend's unfinished work (Ctrl-C, errors) and stops what it started
    return 0


def _run(args, extensions, closing: contextlib.ExitStack) -> None:
    settings = cli.settings_from_args(args)
    adaptive = cli.adaptive_from_args(args)
    backend = None  # (extension, options) of the one extension whose flags were given
    for ext in extensions:
        options = ext.options(args)
        if options is not None:
            backend = (ext, options)
    frames = cli.parse_frames(args.frames) if args.frames else None
    if args.refilter and not args.cache:
        raise ValueError("--refilter needs --cache DIR (the subpasses to re-filter)")
    cache = cli.cache_from_args(args)
    only = cli.partial_range_from_args(args, settings, adaptive)
    from . import jobs
    from .output import check_writable, frame_path, write_exr, write_png_preview

    if adaptive is not None:
        from .jobs.adaptive_job import check_adaptive_pattern, write_count_map

        check_adaptive_pattern(settings.pattern)

    from .scene_loading import apply_size_overrides, open_scene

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
    if backend is not None:  # imported only here: plain renders and the add-on never need it
        ext, options = backend
        render_frame = closing.enter_context(ext.backend(options, args, frames))
    for frame in frames:
        t = time.perf_counter()
        if only is not None:
            from .partial_render import render_partial

            path = frame_path(args.partial, frame, many)
            out = render_partial(path, scene, settings, only, frame=frame, cache_dir=cache,
                                 refilter_only=args.refilter, progress=progress,
                                 noise_probe=args.noise_probe)
            for note in out.notes:
                print(note, flush=True)
            print(f"wrote partial {path} (subpasses {only.start}:{only.stop} of {settings.subpasses}; "
                  f"{out.rendered} rendered, {out.cached} from cache, {time.perf_counter() - t:.2f} s)",
                  flush=True)
            continue
        if args.cache and adaptive is None and not args.quiet and frame == scene.frame_current:
            print(f"cache: {jobs.cache_report(scene, settings, cache, args.noise_probe).message()}", flush=True)
        out = render_frame(args.mode, scene, settings, adaptive=adaptive, cache_dir=cache,
                           refilter_only=args.refilter, progress=progress, frame=frame,
                           # The probe picks N for camera-shift subpasses only.
                           noise_probe=args.noise_probe and args.mode == "shift")
        for note in out.notes:
            print(note, flush=True)
        exr = write_exr(frame_path(args.out, frame, many), out.pixels, out.metadata)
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
