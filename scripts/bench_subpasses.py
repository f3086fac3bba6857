"""Subpass overhead: K subpasses × N samples vs one native Cycles render of K·N samples.

    python scripts/bench_subpasses.py [--scene blend/interior.blend] [--resolution 640x480]
                                      [--ks 4,16,64] [--ns 1,4] [--repeats 3] [--out DIR]

Both are timed side by side in one run (alternating, median of --repeats), on the same loaded
scene with persistent data (the native render is kit.native's, with the scene's pixel filter),
so machine noise hits both alike.  The subpass time is split into
Cycles (render call), EXR read and reconstruction.  The subpass job runs twice per repeat: with
subpass k added on a worker thread while Cycles renders k + 1 (blocking renders do it when Cycles
renders on a GPU) and with that overlap off (the serial loop), so the overlap's gain is measured
side by side too.  Writes
results.json and overhead.png.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import kit.bootstrap  # noqa: F401  the repository root on sys.path
from addon.core import cli  # noqa: E402
from kit import native  # noqa: E402
from kit.bootstrap import ROOT  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default=str(ROOT / "blend" / "interior.blend"))
    p.add_argument("--resolution", default="640x480")
    p.add_argument("--ks", default="4,16,64")
    p.add_argument("--ns", default="1,4")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--pattern", default="best-candidate")
    p.add_argument("--filter", default="mitchell")
    p.add_argument("--out", default=str(ROOT / "bench_out" / "subpasses"))
    args = p.parse_args(argv)
    try:
        w, h = cli.parse_resolution(args.resolution)
        ks = [int(v) for v in args.ks.split(",")]
        ns = [int(v) for v in args.ns.split(",")]
        if not Path(args.scene).is_file():
            raise ValueError(f"scene {args.scene!r} does not exist (run scripts/make_scenes.py)")
    except ValueError as exc:
        p.error(str(exc))
    import bpy

    from addon.blender.jobs import make_job, run_blocking
    from addon.core.settings import SamplingSettings

    bpy.ops.wm.open_mainfile(filepath=str(Path(args.scene).resolve()))
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = w, h
    scene.render.resolution_percentage = 100
    pixel_filter = scene.cycles.pixel_filter_type, scene.cycles.filter_width

    def native_seconds(samples: int) -> float:
        return native.render(scene, *pixel_filter, samples).seconds

    native_seconds(1)  # warm-up: first sync and BVH build are paid once by both
    rows = []
    for n in ns:
        for k in ks:
            settings = SamplingSettings(pattern=args.pattern, subpasses=k, samples=n, filter=args.filter)
            nat, sub, serial, parts = [], [], [], []
            for i in range(args.repeats):
                nat.append(native_seconds(k * n))
                for overlap in ((True, False) if i % 2 == 0 else (False, True)):
                    t = time.perf_counter()
                    with make_job("shift", scene, settings) as job:
                        out = run_blocking(job, overlap=overlap)  # explicit: on the CPU too
                    (sub if overlap else serial).append(time.perf_counter() - t)
                    if overlap:
                        parts.append(out.timings)
            med_nat, med_sub = statistics.median(nat), statistics.median(sub)
            med_serial = statistics.median(serial)
            share = {key: statistics.median(t[key] for t in parts) / med_sub
                     for key in ("cycles", "exr_read", "reconstruct")}
            row = {"k": k, "n": n, "total_samples": k * n, "native_seconds": med_nat,
                   "subpass_seconds": med_sub, "overhead_ratio": med_sub / med_nat,
                   "serial_seconds": med_serial, "serial_overhead_ratio": med_serial / med_nat,
                   "overlap_over_serial": [a / b for a, b in zip(sub, serial)],
                   "share": share, "native_runs": nat, "subpass_runs": sub, "serial_runs": serial}
            rows.append(row)
            print(f"K={k:3d} N={n}  native {med_nat:7.3f} s  subpasses {med_sub:7.3f} s  "
                  f"ratio {med_sub / med_nat:5.3f} (serial {med_serial / med_nat:5.3f}, overlap/serial paired "
                  f"{statistics.median(row['overlap_over_serial']):.3f})  cycles {share['cycles']:.0%}  "
                  f"exr {share['exr_read']:.0%}  reconstruct {share['reconstruct']:.0%}", flush=True)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"scene": args.scene, "resolution": [w, h], "repeats": args.repeats, "cpu_count": os.cpu_count(),
            "pattern": args.pattern, "filter": args.filter, "blender": bpy.app.version_string}
    (out_dir / "results.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for n in ns:
        sel = [r for r in rows if r["n"] == n]
        ax.plot([r["k"] for r in sel], [r["overhead_ratio"] for r in sel], "o-", label=f"N = {n} spp/subpass")
    ax.axhline(1.1, color="grey", ls="--", label="target 1.10")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("subpasses K")
    ax.set_ylabel("time(K subpasses) / time(native K·N spp)")
    ax.set_title(f"Subpass overhead, {Path(args.scene).stem} {w}x{h}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "overhead.png", dpi=120)
    print(f"wrote {out_dir / 'results.json'} and {out_dir / 'overhead.png'}")
    return 0


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
