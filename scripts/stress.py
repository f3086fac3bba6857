"""Stress the reconstruction: many random small configurations against the brute-force reference.

Each case draws a filter (radius 0.01-8, parameters often at their extremes), a pattern of K <= 8
subpass offsets (random, all equal, K = 1, exactly on 0 and 0.5, stratified), optional regions,
sample values from 0 to 1e30 and float32 max (with NaN/Inf injected), a negative policy, an
alpha channel and a dtype.  Every case runs with floating-point errors raised and warnings as
errors; its output must be finite and match ``reconstruct_reference`` (masks and counters equal).

    python scripts/stress.py --cases 100000 --seed 0
"""
from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
import warnings
from pathlib import Path

import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path

import numpy as np  # noqa: E402

from addon.core.filters import FILTERS, make  # noqa: E402
from addon.core.reconstruct import FLOAT32_MAX, NEGATIVE_POLICIES, Accumulator  # noqa: E402
from addon.core.reconstruct_reference import compare, reconstruct_reference  # noqa: E402
from addon.core.seeding import as_generator  # noqa: E402

NAMES = sorted(FILTERS)
PATTERNS = ("random", "equal", "single", "boundary", "stratified")
VALUES = ("unit", "hdr", "float32-max", "zeros", "signed")


def _choice(rng, items):
    return items[int(rng.integers(len(items)))]


def random_filter(rng):
    name = _choice(rng, NAMES)
    cls = FILTERS[name]
    size = (_choice(rng, [0.01, 0.5, 1.0, 8.0]) if rng.random() < 0.25
            else float(np.exp(rng.uniform(np.log(0.01), np.log(8.0)))))
    params = {}
    for p in cls.parameters:
        if p.name == "cycles_width":
            continue
        u = rng.random()
        params[p.name] = p.minimum if u < 0.3 else p.maximum if u < 0.6 else float(
            rng.uniform(p.minimum, p.maximum))
    if name.startswith("cycles-"):
        return make(name, cycles_width=float(np.clip(size, 0.01, 10.0)), **params)
    return make(name, size, **params)


def random_offsets(rng, kind, K):
    if kind == "single":
        return [tuple(rng.random(2))]
    if kind == "equal":
        return [tuple(rng.random(2))] * K
    if kind == "boundary":
        edges = [0.0, 0.5, float(np.nextafter(1.0, 0.0)), float(np.nextafter(0.5, 0.0))]
        return [(_choice(rng, edges), _choice(rng, edges)) for _ in range(K)]
    if kind == "stratified":
        n = int(np.ceil(np.sqrt(K)))
        cells = rng.permutation(n * n)[:K]
        return [((c % n + rng.random()) / n, (c // n + rng.random()) / n) for c in cells]
    return [tuple(rng.random(2)) for _ in range(K)]


def random_values(rng, kind, shape, dtype):
    if kind == "zeros":
        values = np.zeros(shape)
    elif kind == "hdr":
        values = 10.0 ** rng.uniform(-3, 30, shape) * (rng.random(shape) < 0.9)
    elif kind == "float32-max":
        values = np.where(rng.random(shape) < 0.3, FLOAT32_MAX, rng.random(shape))
    elif kind == "signed":
        values = rng.normal(0, 1, shape) * 10.0 ** rng.uniform(-2, 6)
    else:
        values = rng.random(shape)
    return values.astype(dtype)


def random_case(rng):
    """One configuration: everything ``run_case`` needs, drawn from ``rng``."""
    H, W, C = (int(v) for v in rng.integers(1, 9, 3))
    kind = _choice(rng, PATTERNS)
    K = 1 if kind == "single" else int(rng.integers(1, 9))
    dtype = np.float32 if rng.random() < 0.7 else np.float64
    value_kind = _choice(rng, VALUES)
    subpasses = []
    for offset in random_offsets(rng, kind, K):
        region = None
        if rng.random() < 0.3:
            x0, y0 = int(rng.integers(0, W)), int(rng.integers(0, H))
            region = (x0, y0, int(rng.integers(x0 + 1, W + 1)), int(rng.integers(y0 + 1, H + 1)))
        h, w = (H, W) if region is None else (region[3] - region[1], region[2] - region[0])
        subpasses.append([random_values(rng, value_kind, (h, w, C), dtype), offset, region])
    if rng.random() < 0.3:
        for _ in range(int(rng.integers(1, 4))):
            image = subpasses[int(rng.integers(len(subpasses)))][0]
            index = tuple(int(rng.integers(n)) for n in image.shape)
            image[index] = _choice(rng, [np.nan, np.inf, -np.inf])
    return {
        "shape": (H, W, C),
        "filter": random_filter(rng),
        "negative": _choice(rng, NEGATIVE_POLICIES),
        "alpha_channel": C - 1 if C > 1 and rng.random() < 0.5 else None,
        "subpasses": subpasses,
        "pattern": kind,
        "values": value_kind,
    }


def run_case(case):
    """Run one case strictly; return the statistics that the table sums up."""
    H, W, C = case["shape"]
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        acc = Accumulator(H, W, C, case["filter"], case["negative"], case["alpha_channel"])
        for image, offset, region in case["subpasses"]:
            acc.add(image, offset, region)
        out = acc.result()  # the float32 cast itself raises if anything overflowed
        ref = reconstruct_reference(H, W, C, case["filter"], case["subpasses"], case["negative"],
                                    case["alpha_channel"])
        diff = compare(acc, ref, case["subpasses"], got=acc.result(np.float64))
    return {
        "subpasses": len(case["subpasses"]),
        "nonfinite": acc.nonfinite_count,
        "guard": acc.guard_count,
        "uncovered": acc.uncovered_count,
        "clamps": acc.clamp_count,
        "deviation": diff["deviation"],
        "mismatch": not diff["agree"],
        "nonfinite_output": not bool(np.all(np.isfinite(out))),
    }


COLUMNS = ("cases", "subpasses", "nonfinite", "guard", "uncovered", "clamps", "deviation",
           "mismatch", "failures")
HEADERS = ("cases", "subpasses", "NaN/Inf rejected", "guard hits", "uncovered px", "clamps",
           "max deviation", "mismatches", "failures")


def _empty():
    return {k: 0 for k in COLUMNS} | {"deviation": 0.0}


def _accumulate(row, stats):
    row["cases"] += 1
    for key in ("subpasses", "nonfinite", "guard", "uncovered", "clamps"):
        row[key] += stats[key]
    row["deviation"] = max(row["deviation"], stats["deviation"])
    row["mismatch"] += int(stats["mismatch"])
    row["failures"] += int(stats["nonfinite_output"])


def format_table(rows):
    lines = [" | ".join([f"{'filter':<24}"] + [f"{h:>16}" for h in HEADERS])]
    lines.append("-" * len(lines[0]))
    for name, row in rows.items():
        cells = [f"{row[k]:>16.2e}" if k == "deviation" else f"{row[k]:>16d}" for k in COLUMNS]
        lines.append(" | ".join([f"{name:<24}"] + cells))
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=100_000, help="number of random cases")
    parser.add_argument("--seed", type=int, default=0, help="seed of the case generator")
    parser.add_argument("--out", type=Path, default=Path("bench_out/stress"),
                        help="directory for stress.json")
    args = parser.parse_args(argv)

    rng = as_generator(args.seed)
    rows = {name: _empty() for name in NAMES}
    total = _empty()
    worst = {"deviation": -1.0}
    errors = []
    start = time.perf_counter()
    for index in range(args.cases):
        case = random_case(rng)
        name = case["filter"].name
        try:
            stats = run_case(case)
        except Exception:  # noqa: BLE001 - every escape is a failure to report
            rows[name]["cases"] += 1
            rows[name]["failures"] += 1
            total["cases"] += 1
            total["failures"] += 1
            if len(errors) < 5:
                errors.append({"case": index, "filter": repr(case["filter"]),
                               "traceback": traceback.format_exc()})
            continue
        _accumulate(rows[name], stats)
        _accumulate(total, stats)
        if stats["deviation"] > worst["deviation"]:
            worst = {"deviation": stats["deviation"], "case": index,
                     "filter": repr(case["filter"]), "shape": case["shape"],
                     "negative": case["negative"], "pattern": case["pattern"],
                     "values": case["values"]}
    elapsed = time.perf_counter() - start
    rows["total"] = total

    print(format_table(rows))
    print(f"\n{args.cases} cases in {elapsed:.1f} s ({1e3 * elapsed / max(args.cases, 1):.2f} ms "
          f"per case); worst deviation {worst['deviation']:.2e} in case {worst.get('case')} "
          f"({worst.get('filter')}, {worst.get('negative')}, {worst.get('pattern')}, "
          f"{worst.get('values')})")
    for error in errors:
        print(f"\ncase {error['case']} {error['filter']}:\n{error['traceback']}")
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"cases": args.cases, "seed": args.seed, "seconds": elapsed, "rows": rows,
              "worst": worst, "errors": errors}
    (args.out / "stress.json").write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out / 'stress.json'}")
    return 0 if total["failures"] == 0 and total["mismatch"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
