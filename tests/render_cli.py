"""scripts/render.py as the user runs it: a subprocess, and the check for a refused input.

Run as a script (``start_cli(..., pause_before_publish=GLOBS)`` does), this file runs render.py
with one change: just before ``exr_io.publish`` renames a finished temp file onto a path matching
one of the '|'-separated GLOBS, it prints ``publishing PATH`` and waits for a line on stdin.
That is the one moment of a write a test cannot otherwise catch from outside: a kill -9 there is
a kill during that write (the temp file complete, the rename not done).
"""
import fnmatch
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RENDER = ROOT / "scripts" / "render.py"


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, str(RENDER), *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def start_cli(*args, pause_before_publish=None, pause_in=(), pause_in_render=None):
    """render.py running, stdout and stderr merged and read line by line (progress lines are
    flushed as they happen), stdin a pipe: for tests that act at a moment of the render.

    ``pause_in`` names functions ("addon.blender.denoise:denoise", "module:Class.method"): at
    each call the process prints ``pausing in NAME`` and waits for a line on stdin.
    ``pause_in_render=n`` does the same inside the n-th Cycles render (1-based), from Blender's
    ``render_pre`` handler, so the pause is within the render call."""
    cmd = [sys.executable, str(RENDER), *map(str, args)]
    if pause_before_publish is not None or pause_in or pause_in_render is not None:
        cmd[1:1] = [__file__, str(pause_before_publish or ""), "|".join(pause_in), str(pause_in_render or 0)]
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, bufsize=1)


def _pause(name):
    print(f"pausing in {name}", flush=True)
    sys.stdin.readline()


def _wrap(spec):
    import functools
    import importlib

    module, _, qual = spec.partition(":")
    owner = importlib.import_module(module)
    *path, attr = qual.split(".")
    for part in path:
        owner = getattr(owner, part)
    real = getattr(owner, attr)

    @functools.wraps(real)
    def paused(*a, **kw):
        _pause(spec)
        return real(*a, **kw)

    setattr(owner, attr, paused)


def serial_reference(blend, args, folder: Path, frames=(1, 2)):
    """``frames`` rendered serially, no cache, with ``args``: {frame: pixels}, the image every
    interrupted, shared or resumed run must reproduce bit for bit."""
    from addon.core import exr_io

    p = run_cli(blend, *args, "--frames", f"{frames[0]}-{frames[-1]}", "--out", folder / "ref_#.exr", "--quiet")
    assert p.returncode == 0, p.stderr
    return {f: exr_io.read_exr(folder / f"ref_{f}.exr")[0] for f in frames}


def same_bits(a, b) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a.view(np.uint32), b.view(np.uint32))


def assert_refused(p, message, out: Path) -> None:
    """Exit 2 with ``message`` and no traceback, and nothing written at ``out``."""
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert message in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


if __name__ == "__main__":
    pattern, calls, render_n, script, *argv = sys.argv[1:]
    sys.path.insert(0, str(ROOT))
    from addon.core import exr_io

    real_publish = exr_io.publish

    def paused_publish(tmp, path):
        if pattern and any(fnmatch.fnmatch(str(path), p) for p in pattern.split("|")):
            print(f"publishing {path}", flush=True)
            sys.stdin.readline()
        real_publish(tmp, path)

    exr_io.publish = paused_publish  # published() looks it up at each call
    for spec in filter(None, calls.split("|")):
        _wrap(spec)
    if int(render_n):
        import bpy

        renders = []

        @bpy.app.handlers.persistent  # render.py opens the .blend, which clears the others
        def pre(*_):
            renders.append(1)
            if len(renders) == int(render_n):
                _pause(f"render {render_n}")

        bpy.app.handlers.render_pre.append(pre)
    sys.argv = [script, *argv]
    runpy.run_path(script, run_name="__main__")
