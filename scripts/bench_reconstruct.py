"""Benchmark the streaming reconstruction against the memory-bound floor measured in the same run.

For each filter: seconds per ``Accumulator.add`` of an H x W x C float32 subpass, the total for K
subpasses (adds plus ``result()``), and the ratio to two floors, each timed right before the add
on the same image: reading the image once (``image.sum()``) and summing it into a float64
accumulator (``acc += image``, the least any float64 streaming reconstruction must do).  The
ratio uses CPU time, and the median of the per-subpass ratios, so that other processes on a shared
machine disturb it as little as possible.  Peak
memory (tracemalloc, which sees NumPy's buffers) is measured for two values of K to show that it
does not depend on K.  A third floor, '2 sums', adds the image to two float64 accumulators: a
filter with negative lobes keeps the box fallback's sums beside the numerator, the least its add
must do.  ``--previous`` also times the element-wise passes used before
(``reconstruct_reference.PreviousAccumulator``), add for add beside the current ones, and says how
far the two results lie apart.

    python scripts/bench_reconstruct.py            # 1920 x 1080 RGBA, K = 64, Mitchell 2, Lanczos 3
    python scripts/bench_reconstruct.py --previous --subpasses 8   # quick, before and after

Measured with ``--previous`` (defaults otherwise) on the project's shared 2-core machine, load
average 0.61 at the start, 1.86 at the end; add and result in CPU time, ratios as above:

    filter        passes        add      ratio  2 sums  peak K=16 and 64
    Mitchell r=2  element-wise   99.3 ms  7.5x   3.8x
                  einsum         76.4 ms  5.9x   3.0x    237 MiB (275 MiB before)
    Lanczos r=3   element-wise  119.3 ms  8.5x   4.3x
                  einsum         83.0 ms  5.8x   3.0x    238 MiB (275 MiB before)

(an earlier run of the same passes at load 0.75 to 0.89: Mitchell 6.0x to 4.6x, Lanczos 8.2x to
5.7x).  The results differ by at most 2e-15 (the samples are in [0, 1)) and the float32 images
are bit-identical.  The issue's target, 3x, is not reached: see "Speed" in docs/design.md.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path

import numpy as np  # noqa: E402

from addon.core.filters import make  # noqa: E402
from addon.core.reconstruct import NEGATIVE_POLICIES, Accumulator  # noqa: E402
from addon.core.reconstruct_reference import PreviousAccumulator  # noqa: E402
from addon.core.seeding import as_generator  # noqa: E402


def parse_filter(text):
    """'mitchell:2' -> ('mitchell', 2.0); 'cycles-gaussian' -> default size."""
    name, _, size = text.partition(":")
    return name, (float(size) if size else None)


def build(name, size):
    if name.startswith("cycles-"):
        return make(name) if size is None else make(name, cycles_width=size)
    return make(name, size)


class _Clock:
    """Wall and CPU seconds of a block (CPU time leaves out time other processes held the core)."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu


def time_filter(filt, pool, offsets, negative, classes):
    """Per subpass k, paired on the same image: read floor, accumulate floor, the two-sum floor
    (filters with negative lobes), then one add per accumulator class, back to back."""
    H, W, C = pool[0].shape
    accs = [cls(H, W, C, filt, negative=negative) for cls in classes]
    floor_total, floor_box = np.zeros((H, W, C)), np.zeros((H, W, C))
    keys = ["read", "accumulate", "two_sums"] + [f"add{i}" for i in range(len(accs))]
    times = {key: {"wall": [], "cpu": []} for key in keys}
    for k, offset in enumerate(offsets):
        image = pool[k % len(pool)]
        clocks = []
        with _Clock() as read:
            image.sum()
        clocks.append(read)
        with _Clock() as accumulate:
            np.add(floor_total, image, out=floor_total)
        clocks.append(accumulate)
        # A filter with negative lobes also keeps the box fallback's float64 sums: the least
        # it must do is two such accumulations.
        with _Clock() as two:
            np.add(floor_total, image, out=floor_total)
            if filt.negative_lobes:
                np.add(floor_box, image, out=floor_box)
        clocks.append(two)
        for acc in accs:
            with _Clock() as add:
                acc.add(image, offset)
            clocks.append(add)
        for key, clock in zip(keys, clocks):
            times[key]["wall"].append(clock.wall)
            times[key]["cpu"].append(clock.cpu)
    # result() three times per accumulator, taking turns (the first calls of a process also pay
    # for fresh pages): the median of each.
    clocks, images = [[] for _ in accs], [None] * len(accs)
    for _ in range(3):
        for i, acc in enumerate(accs):
            with _Clock() as result:
                images[i] = acc.result(np.float64)
            clocks[i].append(result)
    results = [({clock: statistics.median(getattr(c, clock) for c in cs)
                 for clock in ("wall", "cpu")}, image) for cs, image in zip(clocks, images)]
    return times, results


def peak_memory(filt, pool, offsets, negative):
    H, W, C = pool[0].shape
    tracemalloc.start()
    acc = Accumulator(H, W, C, filt, negative=negative)
    for k, offset in enumerate(offsets):
        acc.add(pool[k % len(pool)], offset)
    acc.result()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def plot(report, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = report["filters"]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    ax = axes[0]
    for run, colour in zip(runs, colours):
        ax.plot(np.array(run["add_seconds"]) * 1e3, color=colour, label=f"{run['label']} add")
        ax.plot(np.array(run["floor_accumulate_seconds"]) * 1e3, color=colour, ls="--",
                label="its floor: acc += image")
        ax.plot(np.array(run["floor_read_seconds"]) * 1e3, color=colour, ls=":",
                label="its floor: image.sum()")
    ax.set(xlabel="subpass k", ylabel="ms (wall)", title="time per add, floors timed beside it",
           ylim=(0, None))
    ax.legend(fontsize=7)

    ax = axes[1]
    x = np.arange(len(runs))
    medians = np.array([r["add_median_cpu_s"] for r in runs]) * 1e3
    floors = np.array([r["floor_accumulate_cpu_s"] for r in runs]) * 1e3
    ax.bar(x - 0.2, medians, 0.4, label="median add")
    ax.bar(x + 0.2, floors, 0.4, color="gray", label="floor: acc += image")
    ax.hlines(3 * floors, x - 0.4, x + 0.4, colors="tab:red", linestyles="--",
              label="target: 3 x floor")
    for i, run in enumerate(runs):
        ax.annotate(f"{run['ratio_accumulate']:.1f}x acc floor\n{run['ratio_read']:.0f}x read floor",
                    (x[i] - 0.2, medians[i]), ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, [r["label"] for r in runs])
    ax.set(ylabel="ms (CPU time, medians)", title="add vs the floor of the same run",
           ylim=(0, 1.3 * max(medians.max(), 3 * floors.max())))
    ax.legend(fontsize=8)

    ax = axes[2]
    ks = report["memory_subpasses"]
    measured = [(run, colour) for run, colour in zip(runs, colours) if "peak_mib" in run]
    for i, (run, colour) in enumerate(measured):
        peaks = [run["peak_mib"][str(k)] for k in ks]
        ax.plot(ks, peaks, "o-" if i == 0 else "s--", color=colour, label=run["label"],
                markersize=8 - 3 * i)
        for k, peak in zip(ks, peaks):
            ax.annotate(f"{peak:.0f}", (k, peak), textcoords="offset points",
                        xytext=(0, 6 + 12 * i), ha="center", fontsize=8, color=colour)
    ax.axhline(report["image_mib"], color="gray", ls=":", label="one float32 subpass")
    ax.set(xlabel="subpasses K", ylabel="peak MiB (tracemalloc)", title="peak memory vs K",
           ylim=(0, 1.25 * max(max(r["peak_mib"].values()) for r, _ in measured)))
    ax.legend(fontsize=8)
    fig.suptitle(f"{report['width']}x{report['height']}x{report['channels']} float32, "
                 f"K={report['subpasses']}, negative={report['negative']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=1920)
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--channels", type=int, default=4)
    parser.add_argument("--subpasses", type=int, default=64, help="K subpasses timed")
    parser.add_argument("--filters", nargs="+", default=["mitchell:2", "lanczos:3"],
                        help="name[:radius or Cycles width]")
    parser.add_argument("--memory-subpasses", type=int, nargs="+", default=[16, 64],
                        help="values of K for the peak memory runs")
    parser.add_argument("--negative", choices=NEGATIVE_POLICIES, default="keep")
    parser.add_argument("--pool", type=int, default=4,
                        help="distinct random images cycled through (memory of the benchmark "
                             "itself, not of the accumulator)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--previous", action="store_true",
                        help="also time the element-wise passes used before "
                             "(reconstruct_reference.PreviousAccumulator), add for add beside the "
                             "current ones, and compare the two results")
    parser.add_argument("--out", type=Path, default=Path("bench_out/reconstruct"))
    args = parser.parse_args(argv)

    rng = as_generator(args.seed)
    shape = (args.height, args.width, args.channels)
    pool = [rng.random(shape, dtype=np.float32) for _ in range(args.pool)]
    offsets = [tuple(float(v) for v in rng.random(2)) for _ in range(max(
        [args.subpasses] + args.memory_subpasses))]
    report = {"width": args.width, "height": args.height, "channels": args.channels,
              "subpasses": args.subpasses, "negative": args.negative,
              "memory_subpasses": args.memory_subpasses,
              "image_mib": pool[0].nbytes / 2**20, "filters": []}
    classes = [Accumulator] + ([PreviousAccumulator] if args.previous else [])
    for spec in args.filters:
        filt = build(*parse_filter(spec))
        times, results = time_filter(filt, pool, offsets[: args.subpasses], args.negative,
                                     classes)
        med = {key: {clock: statistics.median(v) for clock, v in t.items()}
               for key, t in times.items()}
        for i, cls in enumerate(classes):
            add = times[f"add{i}"]
            ratios = lambda floor: statistics.median(  # noqa: E731 - per-k paired ratios
                a / max(f, 1e-12) for a, f in zip(add["cpu"], times[floor]["cpu"]))
            result, image = results[i]
            run = {
                "filter": repr(filt),
                "implementation": "current" if cls is Accumulator else "previous",
                "label": f"{filt.name} r={filt.radius:g}" + ("" if i == 0 else " (previous)"),
                "add_seconds": add["wall"],
                "add_cpu_seconds": add["cpu"],
                "floor_accumulate_seconds": times["accumulate"]["wall"],
                "floor_read_seconds": times["read"]["wall"],
                "add_median_s": med[f"add{i}"]["wall"],
                "add_median_cpu_s": med[f"add{i}"]["cpu"],
                "add_mean_s": statistics.fmean(add["wall"]),
                "result_s": result["wall"],
                "result_cpu_s": result["cpu"],
                "total_s": sum(add["wall"]) + result["wall"],
                "floor_read_s": med["read"]["wall"],
                "floor_accumulate_s": med["accumulate"]["wall"],
                "floor_read_cpu_s": med["read"]["cpu"],
                "floor_accumulate_cpu_s": med["accumulate"]["cpu"],
                "floor_two_sums_cpu_s": med["two_sums"]["cpu"],
                "floor_total_s": sum(times["accumulate"]["wall"]),
                # Median over k of add / floor, both CPU time, measured back to back on image k.
                "ratio_accumulate": ratios("accumulate"),
                "ratio_read": ratios("read"),
                "ratio_two_sums": ratios("two_sums"),
                "ratio_accumulate_wall": med[f"add{i}"]["wall"] / med["accumulate"]["wall"],
            }
            if i == 0:
                run["peak_mib"] = {str(k): peak_memory(filt, pool, offsets[:k], args.negative)
                                   / 2**20 for k in args.memory_subpasses}
            else:
                current = results[0][1]
                scale = max(float(np.abs(p).max()) for p in pool)
                run["vs_current"] = {
                    "max_abs_diff": float(np.abs(image - current).max()),
                    "max_diff_over_largest_sample": float(np.abs(image - current).max()) / scale,
                    "float32_identical": bool(np.array_equal(image.astype(np.float32),
                                                             current.astype(np.float32))),
                }
            report["filters"].append(run)

    print(f"{args.width}x{args.height}x{args.channels} float32, K = {args.subpasses}, "
          f"negative = {args.negative}; one subpass = {report['image_mib']:.1f} MiB")
    header = (f"{'filter':<42} {'passes':>8} {'add median':>11} {'add cpu':>9} {'result':>7} "
              f"{'total':>7} {'floor acc':>10} {'ratio':>6} {'floor read':>11} {'ratio':>6} "
              f"{'2 sums':>6} "
              + " ".join(f"{'peak K=' + str(k):>11}" for k in args.memory_subpasses))
    print(header)
    print("-" * len(header))
    for run in report["filters"]:
        peaks = (" ".join(f"{run['peak_mib'][str(k)]:>8.0f}MiB" for k in args.memory_subpasses)
                 if "peak_mib" in run else "")
        print(f"{run['filter']:<42} {run['implementation']:>8} "
              f"{run['add_median_s'] * 1e3:>9.1f}ms "
              f"{run['add_median_cpu_s'] * 1e3:>7.1f}ms {run['result_s']:>6.2f}s "
              f"{run['total_s']:>6.2f}s {run['floor_accumulate_s'] * 1e3:>8.1f}ms "
              f"{run['ratio_accumulate']:>5.1f}x {run['floor_read_s'] * 1e3:>9.1f}ms "
              f"{run['ratio_read']:>5.1f}x {run['ratio_two_sums']:>5.1f}x " + peaks)
        if "vs_current" in run:
            v = run["vs_current"]
            print(f"{'':<42} {'':>8} vs current: max |diff| {v['max_abs_diff']:.3g} "
                  f"({v['max_diff_over_largest_sample']:.3g} of the largest sample), float32 "
                  f"result {'bit-identical' if v['float32_identical'] else 'differs'}")
    print("ratio = median over subpasses of add / floor in CPU time, each pair timed back to back "
          "on the same image (the machine is shared); '2 sums': the floor of two float64 "
          "accumulations (numerator and box fallback, for filters with negative lobes); the other "
          "columns are wall time, medians (result: of three calls).")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_reconstruct.json").write_text(json.dumps(report, indent=2))
    plot(report, args.out / "bench_reconstruct.png")
    print(f"wrote {args.out / 'bench_reconstruct.json'} and {args.out / 'bench_reconstruct.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
