"""What capturing Blender's C-level output costs per render: a reused temp file vs a pipe + thread.

    python scripts/bench_render_log.py [--iterations 2000] [--renders 32] [--out DIR]

Micro: each way wraps the same C-level writes one Cycles subpass render makes in Blender 5.0 (one
``Saved: '<temp>'`` log line, ~90 bytes, through ``write(2)``, plus a ``printf`` left in C stdio's
buffer), alternating in rounds so machine noise hits all alike; the cost is the median per
capture minus the uncaptured writes' median.  The ways:

* ``tempfile``: ``render_log.captured()`` as shipped (dup2 to one reused temp file, fflush, read);
* ``pipe``: dup2 to a pipe drained by a thread (what a pipe needs so a chatty render cannot fill
  it and block), joined at the end of each capture;

Real: ``--renders`` tiny Cycles renders (32x24, 1 sample, written like a subpass), alternately with
and without ``render_log.captured()``: the median render time either way, for scale.
Writes results.json and render_log.png.
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import ctypes.util
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import kit.bootstrap  # noqa: F401  the repository root on sys.path
from kit.bootstrap import ROOT  # noqa: E402

LIBC = ctypes.CDLL(ctypes.util.find_library("c") or None)
LINE = b"00:02.138  render           | Saved: '/dev/shm/cs_16361_7f37db58bb90_00000.exr'\n"


def blender_like_writes():
    os.write(1, LINE)
    LIBC.printf(b"Fra:1 | Sample 1/1\n")


@contextlib.contextmanager
def pipe_capture():
    """The alternative: fds 1 and 2 into a pipe, a thread draining it until the write end closes."""
    sys.stdout.flush()
    sys.stderr.flush()
    LIBC.fflush(None)
    r, w = os.pipe()
    chunks = []

    def drain():
        while True:
            data = os.read(r, 65536)
            if not data:
                return
            chunks.append(data)

    t = threading.Thread(target=drain, daemon=True)
    t.start()
    saved = os.dup(1), os.dup(2)
    os.dup2(w, 1)
    os.dup2(w, 2)
    os.close(w)
    try:
        yield chunks
    finally:
        LIBC.fflush(None)
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])
        t.join()  # EOF once 1 and 2 no longer hold the write end
        os.close(r)
        chunks[:] = b"".join(chunks).decode("utf-8", "replace").splitlines()


def timed(fn, n):
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iterations", type=int, default=2000)
    p.add_argument("--renders", type=int, default=32)
    p.add_argument("--out", default=str(ROOT / "bench_out" / "render_log"))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import bpy

    from addon.core import render_log

    sink = os.open(os.devnull, os.O_WRONLY)  # the "terminal": where uncaptured writes go
    real = os.dup(1), os.dup(2)
    os.dup2(sink, 1)
    os.dup2(sink, 2)

    def with_tempfile():
        with render_log.captured():
            blender_like_writes()

    def with_pipe():
        with pipe_capture():
            blender_like_writes()

    ways = {"none": blender_like_writes, "tempfile": with_tempfile, "pipe": with_pipe}
    samples = {k: [] for k in ways}
    try:
        rounds = 20
        for _ in range(rounds):
            for name, fn in ways.items():
                samples[name] += timed(fn, max(1, args.iterations // rounds))
        # Real renders, for scale.
        sys.path.insert(0, str(ROOT / "tests"))
        import scenes

        scene = scenes.checker_scene(32, 24)
        scene.cycles.samples = 1
        scene.render.use_persistent_data = True  # as the subpass jobs render
        scene.render.filepath = os.path.join(tempfile.mkdtemp(), "r.exr")
        scene.render.image_settings.file_format = "OPEN_EXR"
        bpy.ops.render.render(write_still=True)  # warm-up: kernels, persistent data
        renders = {"plain": [], "captured": []}
        for _ in range(args.renders):
            t = time.perf_counter()
            bpy.ops.render.render(write_still=True)
            renders["plain"].append(time.perf_counter() - t)
            t = time.perf_counter()
            with render_log.captured():
                bpy.ops.render.render(write_still=True)
            renders["captured"].append(time.perf_counter() - t)
    finally:
        os.dup2(real[0], 1)
        os.dup2(real[1], 2)
    base = statistics.median(samples["none"])
    result = {
        "iterations_per_way": len(samples["none"]),
        "median_ms": {k: statistics.median(v) * 1e3 for k, v in samples.items()},
        "overhead_ms_per_capture": {k: (statistics.median(v) - base) * 1e3 for k, v in samples.items() if k != "none"},
        "render_median_ms": {k: statistics.median(v) * 1e3 for k, v in renders.items()},
        "renders_each": args.renders,
        "blender": bpy.app.version_string,
    }
    (out / "results.json").write_text(json.dumps(result, indent=1))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3))
        names = list(result["overhead_ms_per_capture"])
        ax.bar(names, [result["overhead_ms_per_capture"][n] for n in names])
        ax.set_ylabel("ms per render (median)")
        ax.set_title(f"capture overhead; a 32x24 render takes {result['render_median_ms']['plain']:.0f} ms")
        fig.tight_layout()
        fig.savefig(out / "render_log.png", dpi=100)
    except ImportError:
        pass
    print(json.dumps(result, indent=1))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
