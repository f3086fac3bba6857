"""Subpass overhead: K subpasses × N samples vs one native Cycles render of K·N samples.

    python scripts/bench_subpasses.py [--scene blend/interior.blend] [--resolution 640x480]
                                      [--ks 4,16,64] [--ns 1,4] [--repeats 3] [--out DIR]

Both are timed side by side in one run (alternating, median of --repeats), on the same loaded
scene with persistent data, so machine noise hits both alike.  The subpass time is split into
Cycles (render call), EXR read and reconstruction.  Writes results.json and overhead.png.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core import cli  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def native_render(bpy, scene, samples: int, path: str) -> float:
    c, r = scene.cycles, scene.render
    c.samples = samples
    c.use_sample_subset = False
    c.use_adaptive_sampling = False
    c.use_denoising = False
    # Off, as in a user's plain render: with it on, a render that changes only the sample count
    # was seen to return the previous image in 0.02 s instead of rendering.
    r.use_persistent_data = False
    r.use_compositing = False
    r.image_settings.file_format = "OPEN_EXR"
    r.image_settings.color_depth = "32"
    r.image_settings.exr_codec = "NONE"
    r.use_file_extension = False
    r.filepath = path
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return time.perf_counter() - t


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

    from addon.blender.subpass_renderer import fast_temp_dir, render_blocking
    from addon.core.settings import SamplingSettings

    bpy.ops.wm.open_mainfile(filepath=str(Path(args.scene).resolve()))
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = w, h
    scene.render.resolution_percentage = 100
    tmp = os.path.join(fast_temp_dir(), f"bench_native_{os.getpid()}.exr")
    native_render(bpy, scene, 1, tmp)  # warm-up: first sync and BVH build are paid once by both
    rows = []
    for n in ns:
        for k in ks:
            settings = SamplingSettings(pattern=args.pattern, subpasses=k, samples=n, filter=args.filter)
            nat, sub, parts = [], [], []
            for _ in range(args.repeats):
                nat.append(native_render(bpy, scene, k * n, tmp))
                t = time.perf_counter()
                out = render_blocking(scene, settings)
                sub.append(time.perf_counter() - t)
                parts.append(out.timings)
            med_nat, med_sub = statistics.median(nat), statistics.median(sub)
            share = {key: statistics.median(t[key] for t in parts) / med_sub
                     for key in ("cycles", "exr_read", "reconstruct")}
            row = {"k": k, "n": n, "total_samples": k * n, "native_seconds": med_nat,
                   "subpass_seconds": med_sub, "overhead_ratio": med_sub / med_nat,
                   "share": share, "native_runs": nat, "subpass_runs": sub}
            rows.append(row)
            print(f"K={k:3d} N={n}  native {med_nat:7.3f} s  subpasses {med_sub:7.3f} s  "
                  f"ratio {med_sub / med_nat:5.2f}  cycles {share['cycles']:.0%}  "
                  f"exr {share['exr_read']:.0%}  reconstruct {share['reconstruct']:.0%}", flush=True)
    if os.path.exists(tmp):
        os.unlink(tmp)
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
    sys.exit(main())
