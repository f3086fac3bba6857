"""Dask farm costs on this machine: task overhead, what a task sends back, and speed-up.

    python scripts/bench_farm.py [--scene blend/interior.blend] [--resolution 160x120]
                                 [--subpasses 16] [--samples 2] [--out bench_out/farm]

A benchmark, not a test (one run of each, on whatever else the machine is doing).  Measures:

* per-task overhead on a local cluster: worker start, the round trip of an empty task (one at a
  time, and 200 at once), and opening the scene in a worker (first task vs cached);
* the transfer a task costs at 640x480 and 1920x1080: C float32 subpass images (16 B per pixel
  each, what farm/dask_render.py ships) against one frame-sized float64 partial-sum accumulator
  (fixed per task, larger by the filter's margin and its fallback arrays), with pickle's time;
* scripts/render.py serial against --workers 1 and 2 (frame time, cluster start excluded), the
  serial fraction f from the 1 -> 2 worker speed-up, and Amdahl's 1 / (f + (1 - f) / n).

Writes OUT/results.json and prints a table.
"""
from __future__ import annotations

import argparse
import json
import math
import pickle
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import kit.bootstrap  # noqa: F401  the repository root on sys.path
from kit.bootstrap import ROOT  # noqa: E402

RENDER = ROOT / "scripts" / "render.py"


def _noop():
    return None


def _open_scene_seconds(blend, resolution):
    """In a worker: (seconds to open the scene, seconds when it is already the cached one)."""
    from farm import dask_render

    dask_render._import_bpy()
    dask_render._OPEN_SCENE["key"] = None
    t = time.perf_counter()
    dask_render._scene(blend, resolution, None)
    first = time.perf_counter() - t
    t = time.perf_counter()
    dask_render._scene(blend, resolution, None)
    return first, time.perf_counter() - t


def overhead(blend, resolution):
    from distributed import Client

    from farm.dask_render import start_local_cluster

    t = time.perf_counter()
    cluster = start_local_cluster(1)
    client = Client(cluster, set_as_default=False)
    client.wait_for_workers(1)
    start = time.perf_counter() - t
    try:
        client.submit(_noop, pure=False).result()  # warm: the function is known to the worker
        trips = []
        for _ in range(50):
            t = time.perf_counter()
            client.submit(_noop, pure=False).result()
            trips.append(time.perf_counter() - t)
        t = time.perf_counter()
        client.gather(client.map(lambda i: None, range(200), pure=False))
        batch = (time.perf_counter() - t) / 200
        first, cached = client.submit(_open_scene_seconds, blend, resolution, pure=False).result()
    finally:
        client.close()
        cluster.close()
    return {"worker_start_s": start, "empty_task_round_trip_ms": 1e3 * statistics.median(trips),
            "empty_task_in_batch_of_200_ms": 1e3 * batch, "scene_open_s": first, "scene_cached_s": cached}


def transfer(chunk):
    """Bytes and pickle seconds: ``chunk`` float32 subpass images vs one float64 accumulator."""
    import numpy as np

    from addon.core.reconstruct import Accumulator
    from addon.core.settings import SamplingSettings

    out = {}
    for w, h in ((640, 480), (1920, 1080)):
        filt = SamplingSettings().make_filter()  # Mitchell, the default
        m = int(math.ceil(filt.radius))
        rng = np.random.default_rng(0)
        images = [(k, rng.random((h + 2 * m, w + 2 * m, 4), dtype=np.float32)) for k in range(chunk)]
        acc = Accumulator(h + 2 * m, w + 2 * m, 4, filt, negative="keep", alpha_channel=3)
        acc.add(images[0][1], (0.25, 0.75))
        row = {}
        for name, obj in (("images", images), ("partial_sums", acc)):
            t = time.perf_counter()
            blob = pickle.dumps(obj, protocol=5)
            row[name] = {"bytes": len(blob), "pickle_s": time.perf_counter() - t}
        row["images"]["bytes_per_pixel_per_subpass"] = row["images"]["bytes"] / (chunk * w * h)
        row["partial_sums"]["bytes_per_pixel"] = row["partial_sums"]["bytes"] / (w * h)
        row["break_even_subpasses_per_task"] = row["partial_sums"]["bytes"] / (row["images"]["bytes"] / chunk)
        out[f"{w}x{h}"] = row
    return out


def render_seconds(argv):
    """(frame seconds, process seconds, {task: seconds inside the worker}) of one render.py run."""
    t = time.perf_counter()
    p = subprocess.run([sys.executable, str(RENDER), *argv], capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t
    if p.returncode:
        raise SystemExit(f"bench_farm.py: render.py {' '.join(argv)} failed:\n{p.stderr}")
    frame = float(re.search(r"from cache, ([0-9.]+) s\)", p.stdout).group(1))
    tasks = {m.group(1): float(m.group(2))
             for m in re.finditer(r"dask task (\S+) done on pid \d+ \(([0-9.]+) s\)", p.stdout)}
    return frame, wall, tasks


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default=str(ROOT / "blend" / "interior.blend"))
    p.add_argument("--resolution", default="160x120")
    p.add_argument("--subpasses", type=int, default=16)
    p.add_argument("--samples", type=int, default=2)
    p.add_argument("--chunk-size", type=int, default=4)
    p.add_argument("--out", default=str(ROOT / "bench_out" / "farm"))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    blend = str(Path(args.scene).resolve())
    res = {"scene": args.scene, "resolution": args.resolution, "K": args.subpasses, "N": args.samples,
           "chunk_size": args.chunk_size}
    res["overhead"] = overhead(blend, args.resolution)
    res["transfer"] = transfer(args.chunk_size)
    base = [blend, "--resolution", args.resolution, "--subpasses", str(args.subpasses), "--samples",
            str(args.samples), "--out", str(out / "bench.exr")]
    runs = {"serial": render_seconds(base + ["--quiet"])}
    for n in (1, 2):
        runs[f"workers_{n}"] = render_seconds(base + ["--workers", str(n), "--chunk-size", str(args.chunk_size)])
    res["runs"] = {k: {"frame_s": f, "process_wall_s": w, "task_s": t} for k, (f, w, t) in runs.items()}
    serial, one, two = (runs[k][0] for k in ("serial", "workers_1", "workers_2"))
    s2 = one / two
    res["speedup_vs_serial"] = {"workers_1": serial / one, "workers_2": serial / two}
    res["speedup_2_vs_1_worker"] = s2
    # From two workers on these two cores (both Cycles instances want both cores), and clamped:
    res["serial_fraction_from_2_workers"] = min(1.0, max(0.0, 2.0 / s2 - 1.0))
    # The serial part of the 1-worker frame: the probe task (every chunk waits for its verdict)
    # and everything outside the render tasks (scheduling, transfer, the client's adds, the EXR).
    tasks = runs["workers_1"][2]
    probe = sum(v for k, v in tasks.items() if k.startswith("cs-probe"))
    parallel = sum(tasks.values()) - probe
    f = min(1.0, max(0.0, (one - parallel) / one))
    res["serial_fraction"] = f
    res["serial_fraction_parts_s"] = {"frame": one, "probe_task": probe, "other_tasks": parallel}
    res["amdahl_speedup"] = {str(n): 1.0 / (f + (1.0 - f) / n) for n in (8, 32, 128)}
    (out / "results.json").write_text(json.dumps(res, indent=2))

    o = res["overhead"]
    print(f"worker start {o['worker_start_s']:.2f} s; empty task round trip {o['empty_task_round_trip_ms']:.1f} ms "
          f"({o['empty_task_in_batch_of_200_ms']:.2f} ms each in a batch of 200); scene open in a worker "
          f"{o['scene_open_s']:.3f} s (cached {o['scene_cached_s'] * 1e3:.2f} ms)")
    print(f"{'frame':>10} {'images (C=' + str(args.chunk_size) + ')':>18} {'pickle':>8} {'partial sums':>14} "
          f"{'pickle':>8} {'break-even C':>13}")
    for size, row in res["transfer"].items():
        i, s = row["images"], row["partial_sums"]
        print(f"{size:>10} {i['bytes'] / 1e6:>15.1f} MB {i['pickle_s']:>7.3f}s {s['bytes'] / 1e6:>11.1f} MB "
              f"{s['pickle_s']:>7.3f}s {row['break_even_subpasses_per_task']:>13.1f}")
    print(f"{'run':>10} {'frame s':>8} {'process s':>10} {'speed-up':>9}")
    for k, (fr, wall, _) in runs.items():
        print(f"{k:>10} {fr:>8.2f} {wall:>10.2f} {serial / fr:>9.2f}")
    print(f"2 vs 1 worker on 2 cores {s2:.2f}x (serial fraction from it "
          f"{res['serial_fraction_from_2_workers']:.2f}); 1-worker frame {one:.2f} s = {parallel:.2f} s in chunk "
          f"tasks + {one - parallel:.2f} s serial (probe task {probe:.2f} s): f = {f:.2f}; Amdahl, one machine "
          f"per worker: " + ", ".join(f"{n} workers {v:.1f}x" for n, v in res["amdahl_speedup"].items()))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
