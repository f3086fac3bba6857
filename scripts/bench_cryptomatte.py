"""Benchmark Cryptomatte reconstruction: seconds and peak memory per subpass at 1920 x 1080.

Synthetic subpass planes of the real size and layout (what Cycles writes for ``levels``): a
frame of overlapping discs (objects), each with a material and an asset id, rank 0 dense, rank 1
where a disc is partly transparent (a band along every disc's rim, 0.3 / 0.7 coverage), the other
ranks empty, as point-sampled subpasses are.  Per subpass k, on the same machine and back to back:
the Combined RGBA ``Accumulator.add`` (the colour reconstruction) and the ``add`` of each
Cryptomatte kind.  The ratio uses CPU time and the median of per-subpass ratios, so other
processes on a shared machine disturb it as little as possible.  Peak memory (tracemalloc, which
sees NumPy's buffers) for Combined alone and Combined + the three kinds, at two values of K, shows
that it does not grow with K.

    python scripts/bench_cryptomatte.py     # 1920 x 1080, levels 3, K = 16, Blackman-Harris 1.5
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
import tracemalloc
from pathlib import Path

import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path

import numpy as np  # noqa: E402

from addon.core import cryptomatte as cm  # noqa: E402
from addon.core.filters import make  # noqa: E402
from addon.core.reconstruct import Accumulator  # noqa: E402
from addon.core.seeding import as_generator  # noqa: E402


class _Clock:
    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu


def synthetic_subpass(rng_scene, height, width, levels, offset, discs=60):
    """{kind: planes} and the RGBA image of one subpass of the disc scene, sampled at offset."""
    r = np.random.default_rng(rng_scene)  # the same scene for every offset
    cx, cy = r.uniform(0, width, discs), r.uniform(0, height, discs)
    rad = r.uniform(0.03, 0.25, discs) * height
    ox, oy = offset
    label = np.full((height, width), -1, np.int32)
    rim = np.zeros((height, width), bool)
    under = np.full((height, width), -1, np.int32)
    x = np.arange(width) + ox
    for i in range(discs):
        y0, y1 = max(0, int(cy[i] - rad[i]) - 1), min(height, int(cy[i] + rad[i]) + 2)
        y = np.arange(y0, y1)[:, None] + oy
        d2 = (x[None, :] - cx[i]) ** 2 + (y - cy[i]) ** 2
        inside = d2 < rad[i] ** 2
        band = inside & (d2 > (0.97 * rad[i]) ** 2)
        under[y0:y1][inside] = label[y0:y1][inside]
        label[y0:y1][inside] = i
        rim[y0:y1] = np.where(inside, band, rim[y0:y1])
    planes = {}
    kinds = {"CryptoObject": lambda i: f"disc{i}", "CryptoMaterial": lambda i: f"material{i % 9}",
             "CryptoAsset": lambda i: f"asset{i % 4}"}
    for kind, name in kinds.items():
        ids = np.array([cm.name_to_id(name(i)) for i in range(discs)] + [0], np.uint32)
        first = ids[label]  # label -1 picks the trailing 0
        second = np.where(rim, ids[under], 0).astype(np.uint32)
        cov0 = np.where(label >= 0, np.where(rim & (under >= 0), 0.7, 1.0), 0.0).astype(np.float32)
        cov1 = np.where(rim & (under >= 0), 0.3, 0.0).astype(np.float32)
        p = {}
        zero = np.zeros((height, width), np.float32)
        for n, layer in enumerate(cm.layer_names(kind, levels)):
            p[f"{layer}.r"] = first.view(np.float32) if n == 0 else zero
            p[f"{layer}.g"] = cov0 if n == 0 else zero
            p[f"{layer}.b"] = second.view(np.float32) if n == 0 else zero
            p[f"{layer}.a"] = cov1 if n == 0 else zero
        planes[kind] = p
    colour = np.random.default_rng(int(ox * 1e6)).random((height, width, 4), dtype=np.float32)
    return planes, colour


def run(pool, offsets, height, width, levels, filt, kinds, time_it=True):
    acc = Accumulator(height, width, 4, filt)
    recs = {k: cm.CryptomatteReconstructor(k, levels, height, width, filt) for k in kinds}
    times = {key: {"wall": [], "cpu": []} for key in ("Combined",) + tuple(kinds)}
    for k, offset in enumerate(offsets):
        planes, colour = pool[k % len(pool)]
        with _Clock() as c:
            acc.add(colour, offset)
        times["Combined"]["wall"].append(c.wall)
        times["Combined"]["cpu"].append(c.cpu)
        for kind, rec in recs.items():
            with _Clock() as c:
                rec.add(planes[kind], offset)
            times[kind]["wall"].append(c.wall)
            times[kind]["cpu"].append(c.cpu)
    results = {}
    with _Clock() as c:
        acc.result()
    results["Combined"] = c.wall
    for kind, rec in recs.items():
        with _Clock() as c:
            rec.result()
        results[kind] = c.wall
    return times, results, recs


def peak(pool, offsets, height, width, levels, filt, kinds):
    tracemalloc.start()
    run(pool, offsets, height, width, levels, filt, kinds)
    value = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return value


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--levels", type=int, default=3)
    parser.add_argument("--subpasses", type=int, default=16)
    parser.add_argument("--memory-subpasses", type=int, nargs="+", default=[4, 16])
    parser.add_argument("--filter", default="cycles-blackman-harris")
    parser.add_argument("--pool", type=int, default=4, help="distinct subpasses cycled through")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench_out/cryptomatte"))
    args = parser.parse_args(argv)

    filt = make(args.filter)
    rng = as_generator(args.seed)
    offsets = [tuple(float(v) for v in rng.random(2)) for _ in range(max(
        [args.subpasses] + args.memory_subpasses))]
    pool = [synthetic_subpass(args.seed, args.height, args.width, args.levels, offsets[i])
            for i in range(args.pool)]
    kinds = cm.CRYPTO_TYPES
    times, results, recs = run(pool, offsets[: args.subpasses], args.height, args.width,
                               args.levels, filt, kinds)
    edge = np.mean([np.count_nonzero(p["CryptoObject"]["CryptoObject00.b"].view(np.uint32))
                    for p, _ in pool]) / (args.height * args.width)
    report = {
        "width": args.width, "height": args.height, "levels": args.levels,
        "ranks": cm.ranks_for(args.levels), "slots": recs["CryptoObject"].slots,
        "subpasses": args.subpasses, "filter": repr(filt),
        "rank1_fraction": float(edge),
        "overflow_pixels": {k: r.overflow_count for k, r in recs.items()},
        "state_mib": {k: r.nbytes() / 2**20 for k, r in recs.items()},
        "passes": {},
    }
    for key, t in times.items():
        report["passes"][key] = {
            "add_seconds": t["wall"], "add_cpu_seconds": t["cpu"],
            "add_median_s": statistics.median(t["wall"]),
            "add_median_cpu_s": statistics.median(t["cpu"]),
            "result_s": results[key],
            "ratio_to_combined_cpu": statistics.median(
                a / max(b, 1e-12) for a, b in zip(t["cpu"], times["Combined"]["cpu"])),
        }
    report["peak_mib"] = {}
    for k in args.memory_subpasses:
        report["peak_mib"][str(k)] = {
            "Combined": peak(pool, offsets[:k], args.height, args.width, args.levels, filt, ()) / 2**20,
            "Combined+" + "+".join(kinds): peak(pool, offsets[:k], args.height, args.width,
                                               args.levels, filt, kinds) / 2**20,
        }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "bench_cryptomatte.json"
    path.write_text(json.dumps(report, indent=1))
    for key, r in report["passes"].items():
        print(f"{key:15s} add median {r['add_median_s']:.3f} s wall, {r['add_median_cpu_s']:.3f} s "
              f"CPU ({r['ratio_to_combined_cpu']:.2f}x Combined); result {r['result_s']:.3f} s")
    for k, v in report["peak_mib"].items():
        print(f"K={k}: peak " + ", ".join(f"{n} {m:.0f} MiB" for n, m in v.items()))
    print(f"state per kind {report['state_mib']['CryptoObject']:.0f} MiB, overflow pixels "
          f"{report['overflow_pixels']}; wrote {path}")


if __name__ == "__main__":
    main()
