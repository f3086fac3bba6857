"""The render command's run logic, shared by ``scripts/render.py`` and the installed extension's
``blender -c custom_sampling render scene.blend [flags]``.

The flags are ``core.cli.build_render_parser``'s (one definition for both); this module opens the
scene, checks every output before anything renders, renders each frame (``jobs.render_frame``, or
a ``CommandExtension``'s backend) and writes the EXR, the PNG and the subpass map.  User errors
(every one is a ValueError) end with exit status 2 and one message, Ctrl-C and a cancelled render
with 130; the scene on disk is never modified.

What it prints goes through ``render_log``: one progress line per subpass in the shape farm tools
parse (``Custom Sampling: Frame 1 | Subpass 3/16 | rendered | elapsed 0.52 s | ETA 1.20 s``), notes
and warnings, and one ``Saved: '<output>' (...)`` line per frame; Blender's own lines (``Read
blend``, the ``Saved:`` of every subpass's temporary image) are captured (``--verbose`` shows them,
``--log FILE`` keeps them) and its errors passed on.

``blender_command`` is what ``bpy.utils.register_cli_command`` gives Blender (``register`` does it
in Blender 4.2+): ``blender -c custom_sampling render scene.blend [flags]`` and ``... info``.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import time
from typing import List, Optional, Sequence

from ..core import capabilities, cli, interrupts
from ..core import error as core_error
from ..core import render_log
from ..core.render_log import say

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
        log = render_log.configured(quiet=args.quiet, verbose=args.verbose, log=args.log)
    except (ValueError, OSError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    done = _Written()
    with log, interrupts.handled(prog, hint=_kept_hint(args)):
        try:
            _run(args, extensions, closing, done)
        except KeyboardInterrupt:  # only where no handler could be installed (not the main thread)
            say(f"{prog}: cancelled; scene settings restored", "error")
            return 130
        except Exception as exc:
            from .jobs import RenderCancelled

            if isinstance(exc, (RenderCancelled, interrupts.Interrupted)):
                say(stop_line(prog, exc, args, done), "error")
                return interrupts.exit_status(interrupts.signum() or signal.SIGINT)
            if isinstance(exc, ValueError):  # every user error in the project is a ValueError
                say(f"{prog}: error: {exc}", "error")
                return 2
            raise
        finally:
            closing.close()  # cancels a backend's unfinished work (Ctrl-C, errors) and stops what it started
    return 0


class _Written:
    """The frames a run has written so far, and those it was asked for: what a stop reports."""

    def __init__(self):
        self.frames: List[int] = []
        self.wanted: List[int] = []
        self.paths: List[str] = []


def _kept_in_cache(args) -> Optional[str]:
    """What a stop keeps with --cache, and the command that resumes; None without a cache."""
    if not getattr(args, "cache", None):
        return None
    return (f"finished subpasses are kept in the cache {os.path.abspath(args.cache)!r}; to resume, run the "
            f"same command: {interrupts.resume_command()}")


def _kept_hint(args) -> str:
    return _kept_in_cache(args) or "nothing is kept without --cache DIR (give one to make a render resumable)"


def _frames_text(frames: Sequence[int]) -> str:
    """1-3, 7, 9-10 (--frames notation)"""
    from ..core.partial import index_runs

    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in index_runs(frames))


def stop_line(prog: str, exc: Exception, args, done: _Written) -> str:
    """The one line a stopped render prints: what stopped it, what was kept, how to resume."""
    sig = interrupts.signum()
    what = interrupts.NAMES.get(sig, "a cancel") if sig is not None else "a cancel"
    parts = [f"{prog}: stopped by {what}"]
    detail = str(exc)
    if detail.startswith("cancelled "):  # the job's "cancelled after 7 of 80 subpasses"
        parts[0] += " " + detail[len("cancelled "):]
    if len(done.wanted) > 1:
        missing = [f for f in done.wanted if f not in done.frames]
        parts.append(f"frames written: {_frames_text(done.frames) or 'none'}; missing: "
                     f"{_frames_text(missing) or 'none'}")
    elif done.frames:
        parts.append(f"the output {done.paths[-1]!r} was written complete")
    kept = _kept_in_cache(args)
    if kept:
        parts.append(kept)
    elif not done.frames or len(done.wanted) > 1:
        parts.append("no subpass was kept (no --cache DIR; give one to make a render resumable)")
    return "; ".join(parts)


def progress_line(p, unit: str = "Subpass") -> str:
    """One render's progress line: ``Custom Sampling: Frame 1 | Subpass 3/16 | rendered | ...``.
    ``Subpass i/n`` is the token a farm manager's progress parser looks for (Deadline reads
    Blender's ``Sample i/n`` the same way); ``unit`` is ``Render`` in the per-pixel modes."""
    src = "cached" if p.from_cache else "rendered"
    return (f"Custom Sampling: Frame {p.frame} | {unit} {p.subpass}/{p.total} | {src} | "
            f"elapsed {p.elapsed:.2f} s | ETA {p.eta:.2f} s")


def process_age() -> Optional[float]:
    """Seconds since this process started (Linux /proc), None where that cannot be read: the
    profile's "start and imports" is the interpreter, bpy and this add-on loading."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


class Profile:
    """What ``--profile FILE`` writes: the process's stages, and per frame the job's timings and
    its per-task stages (``RenderOutput.profile``)."""

    def __init__(self, path):
        self.path = path
        age = process_age()
        self.started = time.perf_counter() - (age or 0.0)
        self.stages = {"start_and_imports": age}
        self.frames = []

    def stage(self, name: str, since: float) -> float:
        now = time.perf_counter()
        self.stages[name] = self.stages.get(name, 0.0) + now - since
        return now

    def frame(self, frame: int, out, render_seconds: float, write_seconds: float) -> None:
        self.frames.append({"frame": frame, "render_seconds": render_seconds, "write_seconds": write_seconds,
                            "subpasses_rendered": out.rendered, "subpasses_cached": out.cached,
                            "timings": dict(out.timings), "tasks": list(out.profile)})

    def write(self) -> None:
        import json

        from ..core import exr_io

        self.stages["total"] = time.perf_counter() - self.started
        exr_io.write_atomic(self.path, json.dumps({"stages": self.stages, "frames": self.frames}, indent=1),
                            what="the --profile file")


def _run(args, extensions, closing: contextlib.ExitStack, done: _Written) -> None:
    profile = Profile(args.profile) if getattr(args, "profile", None) else None
    t_imports = time.perf_counter()
    settings = cli.settings_from_args(args)
    adaptive = cli.adaptive_from_args(args)
    outputs = cli.outputs_from_args(args)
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
    from .output import check_writable, frame_path, write_output, write_png_preview

    if adaptive is not None:
        from .jobs.adaptive_job import check_adaptive_pattern, write_count_map

        check_adaptive_pattern(settings.pattern)

    from .scene_loading import apply_size_overrides, open_scene

    if profile is not None:
        t_open = profile.stage("imports_and_checks", t_imports)
    with render_log.captured():  # Blender's "Read blend: ..." line
        scene = open_scene(args.blend)
    if profile is not None:
        profile.stage("scene_open", t_open)
    apply_size_overrides(scene, args.resolution, args.percentage)
    if outputs.switches:  # --passes, --cryptomatte: on the loaded scene only
        from .jobs.cycles_setup import enable_passes

        enable_passes(scene, outputs.switches)
    frames = frames or [scene.frame_current]
    done.wanted = list(frames)
    many = len(frames) > 1
    if profile is not None:
        check_writable(profile.path)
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
    unit = capabilities.step_unit(args.mode)

    def progress(p):
        say(progress_line(p, unit), "progress")

    render_frame = jobs.render_frame
    extra = {}
    switches = ()
    if args.denoise is not None:
        if backend is not None:
            capabilities.check(args.mode, ["denoise", "farm"])
        extra["denoise"] = args.denoise
        from .denoise import job_key

        settings, switches = job_key(settings, args.denoise)  # the cache report below finds the job's entry
    if backend is not None:  # imported only here: plain renders and the add-on never need it
        ext, options = backend
        render_frame = closing.enter_context(ext.backend(options, args, frames))
    for frame in frames:
        interrupts.check("between frames")
        t = time.perf_counter()
        if only is not None:
            from .partial_render import render_partial

            path = frame_path(args.partial, frame, many)
            out = render_partial(path, scene, settings, only, frame=frame, cache_dir=cache,
                                 refilter_only=args.refilter, progress=progress,
                                 noise_probe=args.noise_probe, cancel=interrupts.requested)
            done.frames.append(frame)
            done.paths.append(os.path.abspath(path))
            for note in out.notes:
                say(note, "note")
            say(f"Saved: '{os.path.abspath(path)}' (partial: subpasses {only.start}:{only.stop} of {settings.subpasses}; "
                f"{out.rendered} rendered, {out.cached} from cache, {time.perf_counter() - t:.2f} s)", "final")
            continue
        if args.cache and adaptive is None and (args.refilter or not args.quiet) and frame == scene.frame_current:
            with render_log.captured():  # Cycles may start its devices here (the CUEW warning)
                report = jobs.cache_report(scene, settings, cache, args.noise_probe, switches)
            if args.refilter and report.to_render:
                raise ValueError(f"--refilter cannot re-filter: only {report.cached} of the {report.total} subpasses are in the "
                                 f"cache {os.path.abspath(args.cache)!r}; drop --refilter to render the other "
                                 f"{report.to_render}" + (f", or ask for --subpasses {report.cached}"
                                                          if report.cached and report.progressive else ""))
            say(f"cache: {report.message()}", "info")
        out = render_frame(args.mode, scene, settings, adaptive=adaptive, cache_dir=cache,
                           refilter_only=args.refilter, progress=progress, frame=frame,
                           noise_probe=args.noise_probe and capabilities.has(args.mode, "noise_probe"),
                           cancel=interrupts.requested, **extra)
        interrupts.check("before the output was written")
        t_write = time.perf_counter()
        for note in out.notes:
            say(note, "note")
        if out.passes and not outputs.fmt.is_exr:
            say(f"note: --out {args.out!r} is {outputs.fmt.label}, which holds the image only; the passes "
                f"go to an .exr --out", "note")
        exr = write_output(scene, out, frame_path(args.out, frame, many), outputs.fmt, outputs.depth)
        if profile is not None:
            profile.frame(frame, out, t_write - t, time.perf_counter() - t_write)
        # One Saved: line per frame, naming the output (the first quoted path: what farm tools read).
        msg = f"Saved: '{os.path.abspath(exr)}'"
        if args.png:
            with render_log.captured():  # the preview goes through Blender's image writer
                png = write_png_preview(scene, out.pixels, frame_path(args.png, frame, many))
            msg += f", PNG '{os.path.abspath(png)}'"
        if out.subpass_counts is not None:
            ad = out.metadata["adaptive"]
            say(f"adaptive: {ad['mean_subpasses']:.2f} subpasses per pixel on average "
                f"(min {ad['min_subpasses_got']}, max {ad['max_subpasses_got']}), "
                f"{ad['work_fraction']:.0%} of the uniform work"
                f"{', replayed from the cache' if ad['replayed'] else ''}", "note")
            if args.subpass_map:
                msg += ", subpass map '" + str(write_count_map(frame_path(args.subpass_map, frame, many),
                                                                out.subpass_counts, settings.subpasses)) + "'"
        say(f"{msg} ({out.rendered} rendered, {out.cached} from cache, {time.perf_counter() - t:.2f} s"
            f"{core_error.summary(out.metadata)})", "final")
        done.frames.append(frame)
        done.paths.append(os.path.abspath(exr))
    if profile is not None:
        profile.write()
    # A stop asked for while the last frame was written: that frame is complete, and the exit
    # status still says the run was stopped (a shell loop around it must stop too).
    interrupts.check("after the last frame")


# -- blender -c custom_sampling ... (the installed extension's command line) -------------------
COMMAND_PROG = f"blender -c {CLI_COMMAND_ID}"


def build_command_parser() -> argparse.ArgumentParser:
    """``blender -c custom_sampling {render,info}``: ``render`` takes scripts/render.py's flags (the
    same ``cli.add_render_arguments``), less the repository's farm flags."""
    p = argparse.ArgumentParser(prog=COMMAND_PROG, description="Custom Sampling from Blender's command line.")
    sub = p.add_subparsers(dest="command", required=True, metavar="{render,info}")
    r = sub.add_parser("render", help=cli.RENDER_DESCRIPTION, description=cli.RENDER_DESCRIPTION,
                       epilog=cli.RENDER_EPILOG, formatter_class=cli.HelpFormatter)
    cli.add_render_arguments(r)
    sub.add_parser("info", help="the add-on's version, Blender's, and the patterns, filters and modes")
    return p


def blender_command(argv: List[str]) -> int:
    """The handler Blender calls for ``blender -c custom_sampling ...`` with the arguments after the
    command id; returns the exit status (Blender's ``-c`` exits with it)."""
    parser = build_command_parser()
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as exc:  # --help (0) and argparse's usage errors (2): Blender's exit status
        return exc.code if isinstance(exc.code, int) else 2
    if args.command == "info":
        return _info()
    prog = f"{COMMAND_PROG} render"
    if args.blend is None:  # -c starts Blender without a file: there is no scene of the user's yet
        print(f"{prog}: error: render needs a .blend file: {prog} scene.blend [flags]", file=sys.stderr)
        return 2
    code = run(args, prog=prog)
    render_log.silence_exit(args.verbose)  # Blender exits next; its memory report is not the user's
    return code


def _info() -> int:
    import bpy

    from .. import __version__
    from ..core import filters, patterns
    from ..core.modes import MODE_NAMES
    from .jobs import mode_unavailable_reason

    say(f"Custom Sampling {__version__} in Blender {bpy.app.version_string}", "final")
    say(f"patterns: {', '.join(sorted(patterns.PATTERNS))}", "final")
    say(f"filters: {', '.join(sorted(filters.FILTERS))}", "final")
    for mode in MODE_NAMES:
        why = mode_unavailable_reason(None, mode)
        say(f"mode {mode}: {'available' if why is None else 'unavailable: ' + why}", "final")
    return 0


_HANDLE = None  # what register_cli_command returned; unregister passes it back


def register() -> None:
    """Register ``blender -c custom_sampling`` (Blender 4.2+; older ones have no ``-c``)."""
    global _HANDLE
    import bpy

    if _HANDLE is None and hasattr(bpy.utils, "register_cli_command"):
        _HANDLE = bpy.utils.register_cli_command(CLI_COMMAND_ID, blender_command)


def unregister() -> None:
    global _HANDLE
    if _HANDLE is not None:
        import bpy

        handle, _HANDLE = _HANDLE, None
        bpy.utils.unregister_cli_command(handle)
