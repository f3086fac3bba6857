#!/usr/bin/env python3
"""Benchmark every pattern against scipy's Poisson disk, in the same run.

    scripts/bench_patterns.py [--out bench_out/patterns] [--sizes 16 64 256 1024 4096]

For every pattern and N: generation seconds (best of --repeat runs) and rho; scipy.stats.qmc
PoissonDisk beside them (its rho is Euclidean: it does not tile; the radius is shrunk until it
reaches N points, and only the successful run is timed).  Also measured: the prefix rho of the
progressive patterns at the largest N, and best candidate's rho and time for several m (the
trade-off behind its default).  Writes bench_patterns.json and bench_patterns.png into --out
(keep bench_out/ out of git).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path

import numpy as np  # noqa: E402

from addon.core import analysis, patterns  # noqa: E402


def best_time(fn, repeat: int):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def scipy_poisson(n: int, seed: int):
    """(seconds, points, radius, tries) of scipy's PoissonDisk reaching n points."""
    from scipy.stats import qmc

    radius, tries = 0.76 * analysis.hex_spacing(n), 0
    while True:
        tries += 1
        engine = qmc.PoissonDisk(d=2, radius=radius, rng=np.random.default_rng(seed))
        t0 = time.perf_counter()
        pts = engine.random(n)
        seconds = time.perf_counter() - t0
        if len(pts) == n:
            return seconds, pts, radius, tries
        radius *= 0.97


def prefix_rho(points: np.ndarray) -> np.ndarray:
    """rho of every prefix: rho[k-1] for the first k points (k >= 2), toroidal."""
    n = len(points)
    near = np.full(n, np.inf)  # distance of point i to the points before it
    for s in range(1, n, 512):
        e = min(n, s + 512)
        d = np.abs(points[s:e, None, :] - points[None, :e, :])
        d = np.minimum(d, 1.0 - d)
        d2 = (d * d).sum(axis=2)
        d2[np.arange(e - s)[:, None] <= np.arange(e)[None, :] - s] = np.inf
        near[s:e] = np.sqrt(d2.min(axis=1))
    k = np.arange(1, n + 1)
    return np.minimum.accumulate(near) / np.sqrt(2.0 / (np.sqrt(3.0) * k))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("bench_out/patterns"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 64, 256, 1024, 4096])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per case (best is kept)")
    ap.add_argument("--m-values", type=int, nargs="*", default=[1, 4, 8, 16, 32, 64, 128, 256],
                    help="best-candidate m to compare at the largest size (none to skip)")
    ap.add_argument("--no-scipy", action="store_true", help="skip scipy's PoissonDisk")
    args = ap.parse_args(argv)
    try:
        if not args.sizes or min(args.sizes) < 2:
            raise ValueError(f"--sizes {args.sizes} must all be >= 2")
        if args.repeat < 1:
            raise ValueError(f"--repeat={args.repeat} must be >= 1")
        for m in args.m_values:
            patterns.make("best-candidate", m=m)
        patterns.make("best-candidate").generate(1, args.seed)  # validates the seed
    except ValueError as err:
        ap.error(str(err))

    rows = []
    for n in args.sizes:
        for name in patterns.PATTERNS:
            seconds, pts = best_time(lambda: patterns.generate(name, n, args.seed), args.repeat)
            rows.append({"pattern": name, "n": n, "seconds": seconds,
                         "rho": analysis.relative_radius(pts)})
            print(f"{name:15s} n={n:5d} {seconds:8.4f} s  rho={rows[-1]['rho']:.3f}", flush=True)
        if not args.no_scipy:
            seconds, pts, radius, tries = scipy_poisson(n, args.seed)
            rows.append({"pattern": "scipy-poisson-disk", "n": n, "seconds": seconds,
                         "rho": analysis.relative_radius(pts, toroidal=False),
                         "rho_toroidal": analysis.relative_radius(pts),
                         "radius": radius, "tries": tries})
            print(f"{'scipy PoissonDisk':15s} n={n:5d} {seconds:8.4f} s  rho={rows[-1]['rho']:.3f}"
                  f" (Euclidean; toroidal {rows[-1]['rho_toroidal']:.3f})", flush=True)

    by = {(r["pattern"], r["n"]): r for r in rows}
    ratios = {}
    if not args.no_scipy:
        for name in ("poisson-disk", "best-candidate"):
            # points per second relative to scipy's = scipy seconds / our seconds at equal N
            ratios[name] = {n: by[("scipy-poisson-disk", n)]["seconds"] / by[(name, n)]["seconds"]
                            for n in args.sizes}

    top = max(args.sizes)
    prefixes = {}
    for name in ("best-candidate", "poisson-disk", "halton", "random"):
        rho = prefix_rho(patterns.generate(name, top, args.seed))
        ks = [k for k in (16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384) if k <= top]
        prefixes[name] = {"min_from_16": float(rho[15:].min()) if top >= 16 else None,
                          "argmin_from_16": int(15 + rho[15:].argmin() + 1) if top >= 16 else None,
                          "min_from_64": float(rho[63:].min()) if top >= 64 else None,
                          "at": {k: float(rho[k - 1]) for k in ks}, "curve": rho[1:].tolist()}
        print(f"prefix rho {name:15s} min k>=16 {prefixes[name]['min_from_16']:.3f} "
              f"(k={prefixes[name]['argmin_from_16']}), min k>=64 {prefixes[name]['min_from_64']}",
              flush=True)

    msweep = []
    for m in args.m_values:
        seconds, pts = best_time(lambda: patterns.generate("best-candidate", top, args.seed, m=m),
                                 max(1, args.repeat - 1))
        rho = prefix_rho(pts)
        msweep.append({"m": m, "n": top, "seconds": seconds, "rho": float(rho[-1]),
                       "prefix_min_from_16": float(rho[15:].min()) if top >= 16 else None})
        print(f"best-candidate m={m:4d} n={top}: {seconds:.3f} s  rho={rho[-1]:.3f}", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    result = {"sizes": args.sizes, "seed": args.seed, "repeat": args.repeat, "rows": rows,
              "points_per_second_vs_scipy": ratios, "prefix_rho": prefixes,
              "best_candidate_m": msweep,
              "defaults": {name: patterns.make(name).params for name in patterns.PATTERNS}}
    (args.out / "bench_patterns.json").write_text(json.dumps(result, indent=1))
    plot(result, args.out / "bench_patterns.png")
    print(f"wrote {args.out / 'bench_patterns.json'} and {args.out / 'bench_patterns.png'}")
    return 0


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 9), layout="constrained")
    names = sorted({r["pattern"] for r in result["rows"]})
    for name in names:
        rs = [r for r in result["rows"] if r["pattern"] == name]
        style = dict(marker="o", linestyle="--" if name.startswith("scipy") else "-")
        ax[0, 0].loglog([r["n"] for r in rs], [max(r["seconds"], 1e-6) for r in rs], label=name, **style)
        ax[0, 1].semilogx([r["n"] for r in rs], [r["rho"] for r in rs], label=name, **style)
    ax[0, 0].set(title="generation time (best of runs)", xlabel="N", ylabel="seconds")
    ax[0, 1].set(title="relative radius ρ (scipy: Euclidean)", xlabel="N", ylabel="ρ", ylim=(0, 1))
    for a in ax[0]:
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    a = ax[1, 0]
    for name, pre in result["prefix_rho"].items():
        curve = pre["curve"]
        a.semilogx(np.arange(2, len(curve) + 2), curve, label=name, linewidth=0.8)
    a.axhline(0.70, color="0.5", linestyle=":", linewidth=0.8)
    a.set(title=f"ρ of every prefix of one N = {max(result['sizes'])} set", xlabel="prefix length k",
          ylabel="ρ of the first k points", ylim=(0, 1))
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    a = ax[1, 1]
    ms = result["best_candidate_m"]
    if ms:
        a.semilogx([r["m"] for r in ms], [r["rho"] for r in ms], "o-", label="ρ at N")
        a.semilogx([r["m"] for r in ms], [r["prefix_min_from_16"] for r in ms], "s-",
                   label="min prefix ρ, k ≥ 16")
        a.set(ylabel="ρ", xlabel="m (candidates per point placed)", ylim=(0.4, 0.85),
              title=f"best candidate, N = {ms[0]['n']}: quality and time against m")
        b = a.twinx()
        b.semilogx([r["m"] for r in ms], [r["seconds"] for r in ms], "^:", color="#d9480f", label="seconds")
        b.set_ylabel("seconds", color="#d9480f")
        a.legend(loc="lower right", fontsize=8)
        a.grid(True, which="both", alpha=0.3)
    fig.savefig(str(path), dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
