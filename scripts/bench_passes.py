"""Benchmark render-pass reconstruction: Combined + 8 passes against Combined alone.

Feeds synthetic subpass planes of the real size (1920 x 1080 float32) to the reconstructors the
subpass job uses (``reconstruct.Accumulator`` for Combined RGBA, ``passes.PassSet`` for the rest),
so it measures reconstruction, not Cycles.  Per configuration and K: seconds per subpass (wall and
CPU; CPU leaves out time other processes held the core), the ``result()`` time, and peak memory
(tracemalloc, which sees NumPy's buffers, in a second run of the same adds; plus the child's
peak RSS).  Each configuration runs in its own process so that peaks do not mix.  K is given twice
(default 4 and 16) to show that memory does not depend on K.

The 8 passes cover every filtered kind: Diffuse Direct/Color and Glossy Direct/Color (colour,
with the Direct / Color division), Ambient Occlusion (colour), Mist (positive part), Normal
(filtered, renormalised), Depth (subpass 0's sample).  With ``--crypto`` it adds CryptoObject at
3 levels (Blender's Levels: 2 RGBA layers), planes of scripts/bench_cryptomatte.py's disc scene
(point-sampled subpasses: rank 0 dense, rank 1 on transparent rims, the rest empty) with the
header Cycles writes.

    python scripts/bench_passes.py                   # 1920x1080, K = 4 and 16, Mitchell
    python scripts/bench_passes.py --size 320x180 --ks 2,4   # quick check
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import kit.bootstrap  # noqa: F401  the repository root on sys.path

import numpy as np  # noqa: E402

from addon.core import cryptomatte, passes  # noqa: E402
from addon.core.filters import make  # noqa: E402
from addon.core.patterns import generate  # noqa: E402
from addon.core.reconstruct import Accumulator  # noqa: E402

EIGHT = {
    "Diffuse Direct": "RGB", "Diffuse Color": "RGB", "Glossy Direct": "RGB", "Glossy Color": "RGB",
    "Ambient Occlusion": "RGB", "Mist": "Z", "Normal": "XYZ", "Depth": "Z",
}


def plane_names(config: str):
    names = [] if config == "combined" else [f"{p}.{c}" for p, cs in EIGHT.items() for c in cs]
    if config == "passes+crypto":
        names += [f"{layer}.{c}" for layer in cryptomatte.layer_names("CryptoObject", CRYPTO_LEVELS)
                  for c in "rgba"]
    return names


CRYPTO_LEVELS = 3
CRYPTO_HEADER = {f"cryptomatte/{cryptomatte.layer_key('ViewLayer.CryptoObject')}/{k}": v for k, v in (
    ("name", "ViewLayer.CryptoObject"), ("hash", "MurmurHash3_32"), ("conversion", "uint32_to_float32"),
    ("manifest", "{}"))}


def make_planes(names, h, w, rng):
    """One subpass's planes: plausible values per kind (normals unit, IDs as hashes, ranks)."""
    out = {}
    for n in names:
        p, c = passes.split_plane(n)
        if p.startswith("Crypto"):
            continue  # run_child adds the disc scene's planes
        elif p == "Depth":
            out[n] = (5 + rng.random((h, w), dtype=np.float32)).astype(np.float32)
        else:
            out[n] = rng.random((h, w), dtype=np.float32)
    return out


def run_child(config, k, h, w, filter_name, negative, trace):
    rng = np.random.default_rng(1)
    filt = make(filter_name)
    offsets = generate("best-candidate", k, seed=0)
    names = plane_names(config)
    # Two pre-made subpasses, used in turn: generating data is no part of the timing.
    pool = [(rng.random((h, w, 4), dtype=np.float32), make_planes(names, h, w, rng)) for _ in range(2)]
    if any(n.startswith("Crypto") for n in names):
        from bench_cryptomatte import synthetic_subpass

        for i, (_, planes) in enumerate(pool):
            planes.update(synthetic_subpass(0, h, w, CRYPTO_LEVELS, tuple(offsets[i]))[0]["CryptoObject"])
    if trace:
        tracemalloc.start()
    t0 = time.perf_counter()
    combined = Accumulator(h, w, 4, filt, negative=negative, alpha_channel=3)
    pass_set = None
    if names:
        specs = passes.specs_from_planes(names, header=CRYPTO_HEADER, layer="ViewLayer")
        pass_set = passes.PassSet(specs, passes.PassSetup(h, w, filt, negative))
    setup_s = time.perf_counter() - t0
    wall, cpu = [], []
    for i, offset in enumerate(offsets):
        image, planes = pool[i % 2]
        t, c = time.perf_counter(), time.process_time()
        combined.add(image, tuple(offset))
        if pass_set is not None:
            pass_set.add(planes, tuple(offset), first_sample=i == 0)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    t = time.perf_counter()
    combined.result()
    if pass_set is not None:
        pass_set.result()
    result_s = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1] if trace else None
    if trace:
        tracemalloc.stop()
    return {"config": config, "K": k, "size": [w, h], "filter": filter_name, "negative": negative,
            "planes": 4 + len(names), "setup_seconds": setup_s, "add_wall_seconds": wall,
            "add_cpu_seconds": cpu, "result_seconds": result_s, "tracemalloc_peak_bytes": peak,
            "maxrss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}


def child_main(args):
    timed = run_child(args.config, args.k, args.h, args.w, args.filter, args.negative, trace=False)
    traced = run_child(args.config, args.k, args.h, args.w, args.filter, args.negative, trace=True)
    timed["tracemalloc_peak_bytes"] = traced["tracemalloc_peak_bytes"]
    timed["maxrss_bytes"] = traced["maxrss_bytes"]
    print(json.dumps(timed))


def plot(report, path):
    from kit.plots import pyplot

    plt = pyplot()
    runs = report["runs"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    configs = sorted({r["config"] for r in runs}, key=lambda c: len(plane_names(c)))
    ks = sorted({r["K"] for r in runs})
    width = 0.8 / len(ks)
    for j, k in enumerate(ks):
        sel = [next(r for r in runs if r["config"] == c and r["K"] == k) for c in configs]
        x = np.arange(len(configs)) + j * width
        axes[0].bar(x, [np.median(r["add_cpu_seconds"]) for r in sel], width, label=f"K = {k}")
        axes[1].bar(x, [r["tracemalloc_peak_bytes"] / 2**20 for r in sel], width, label=f"K = {k}")
    for ax, title in zip(axes, ("reconstruction per subpass (median CPU s)", "peak memory (MiB, tracemalloc)")):
        ax.set_xticks(np.arange(len(configs)) + width * (len(ks) - 1) / 2)
        ax.set_xticklabels([f"{c}\n({4 + len(plane_names(c))} planes)" for c in configs])
        ax.set_title(title)
        ax.legend()
    w, h = runs[0]["size"]
    fig.suptitle(f"render-pass reconstruction, {w}x{h}, {runs[0]['filter']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--ks", default="4,16", help="subpass counts, comma-separated")
    ap.add_argument("--filter", default="mitchell")
    ap.add_argument("--negative", default="keep")
    ap.add_argument("--crypto", action="store_true", help="also Combined + 8 passes + CryptoObject (3 levels)")
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--k", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.w, args.h = (int(v) for v in args.size.lower().split("x"))
    if args.child:
        child_main(args)
        return
    configs = ["combined", "passes"]
    if args.crypto:
        if passes.missing_reason("cryptomatte"):
            raise SystemExit(f"--crypto: {passes.missing_reason('cryptomatte')}")
        configs.append("passes+crypto")
    runs = []
    for config in configs:
        for k in (int(v) for v in args.ks.split(",")):
            cmd = [sys.executable, __file__, "--child", "--config", config, "--k", str(k),
                   "--size", args.size, "--filter", args.filter, "--negative", args.negative]
            run = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
            runs.append(run)
            print(f"{config:14s} K={k:3d} planes={run['planes']:3d}: "
                  f"{np.median(run['add_cpu_seconds']):.3f} s CPU/subpass "
                  f"({np.median(run['add_wall_seconds']):.3f} s wall), result {run['result_seconds']:.2f} s, "
                  f"peak {run['tracemalloc_peak_bytes'] / 2**20:.0f} MiB traced, "
                  f"{run['maxrss_bytes'] / 2**20:.0f} MiB RSS", flush=True)
    base = {r["K"]: r for r in runs if r["config"] == "combined"}
    summary = []
    for r in runs:
        b = base[r["K"]]
        summary.append({"config": r["config"], "K": r["K"], "planes": r["planes"],
                        "seconds_per_subpass_cpu": float(np.median(r["add_cpu_seconds"])),
                        "time_ratio_to_combined": float(np.median(r["add_cpu_seconds"]) / np.median(b["add_cpu_seconds"])),
                        "peak_mib": r["tracemalloc_peak_bytes"] / 2**20,
                        "memory_ratio_to_combined": r["tracemalloc_peak_bytes"] / b["tracemalloc_peak_bytes"]})
    report = {"size": [args.w, args.h], "filter": args.filter, "negative": args.negative,
              "crypto": args.crypto, "summary": summary, "runs": runs}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_passes.json").write_text(json.dumps(report, indent=1))
    plot(report, args.out / "bench_passes.png")
    print(f"wrote {args.out / 'bench_passes.json'} and {args.out / 'bench_passes.png'}")


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
