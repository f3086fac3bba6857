"""Render a scene with Custom Sampling: one Cycles subpass per pattern offset, then reconstruct.

    blender -b scene.blend -P scripts/render.py -- --pattern best-candidate --subpasses 16 --out out.exr
    python scripts/render.py scene.blend --filter lanczos --lanczos-tau 3 --out out.exr --png out.png
    python scripts/render.py scene.blend --subpasses 64 --adaptive --target-error 0.005 --subpass-map n.png

The flags and the run logic are the add-on's (``addon/core/cli.py``, ``addon/blender/command_line.py``),
the same as the installed extension's ``blender -c custom_sampling render scene.blend [flags]``;
this script adds only the repository's Dask farm flags (``farm/dask_cli.py``: --dask, --workers),
which the extension does not ship.  ``python scripts/render.py --help`` lists every flag.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core import cli  # noqa: E402
from farm import dask_cli  # noqa: E402  flags only; imports no dask


def _farm_options(args):
    options = dask_cli.options_from_args(args)
    if options is not None:
        dask_cli.check_combination(args)
    return options


def _farm_backend(options, args, frames):
    from farm.dask_render import Backend  # imports distributed: only when --dask/--workers is given

    return Backend(options, args.blend, args.resolution, args.percentage, frames, quiet=args.quiet)


DASK = cli.CommandExtension(dask_cli.add_arguments, _farm_options, _farm_backend)


def build_parser():
    return cli.build_render_parser("render.py", extensions=[DASK])


def main(argv=None) -> int:
    args = build_parser().parse_args(cli.script_argv(argv))
    from addon.core import render_log  # imports no bpy

    try:
        session = render_log.configured(quiet=args.quiet, verbose=args.verbose, log=args.log)
    except (ValueError, OSError) as exc:
        print(f"render.py: error: {exc}", file=sys.stderr)
        return 2
    with session:  # run() finds it open and keeps it
        with render_log.captured(python_to_terminal=False):  # bpy prints as it loads (5.2: Using OCIO=)
            from addon.blender import command_line
        code = command_line.run(args, prog="render.py", extensions=[DASK])
    render_log.silence_exit(args.verbose)  # Blender's exit report; see docs/command_line.md
    return code


def _exit_without_bpy_teardown(code: int) -> None:
    """The bpy 4.2 and 4.5 modules can fail in Python's interpreter teardown after a finished
    render: measured with a scene holding a failing Python driver, 4.2 crashes (exit 139) and 4.5
    hangs (killed after 60 s; both also before the command line moved into the add-on), 5.0 and
    5.2 exit cleanly.  Everything is written and closed by now, so there it leaves with
    ``os._exit`` and the real status.  Inside a Blender binary (``blender -b -P``) Blender exits
    itself."""
    bpy = sys.modules.get("bpy")
    if bpy is not None and not bpy.app.binary_path and tuple(bpy.app.version) < (5, 0, 0):
        import os

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


if __name__ == "__main__":
    code = main()
    _exit_without_bpy_teardown(code)
    if code:
        sys.exit(code)
