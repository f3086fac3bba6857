"""Which negative-lobe policy a user wants by default: keep, clamp or compress, measured.

    python scripts/bench_negative.py [--blend blend/dof_subject.blend] [--out bench_out/negative]

Renders the scene once (16 subpasses x 4 samples) and once as a reference (64 x 4), both through
the subpass cache, then re-filters both with each sharp filter under each policy.  Per case:
the pixels that come out black (no channel above 0: the "holes" next to highlights),
and the RMSE of x/(1+x) against the reference of the same filter kept as it is (the unbiased
target) and against the reference under the same policy.  Writes results.json and results.md.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import kit.bootstrap  # noqa: F401  the repository root on sys.path
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ("keep", "clamp", "compress", "range")
FILTERS = ("lanczos", "mitchell", "cycles-blackman-harris")


def render(blend, out, cache, k, policy, filt, resolution):
    cmd = [sys.executable, str(ROOT / "scripts" / "render.py"), str(blend), "--resolution", resolution,
           "--subpasses", str(k), "--samples", "4", "--filter", filt, "--negative", policy,
           "--cache", str(cache), "--out", str(out), "--quiet"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    from addon.core import exr_io

    return exr_io.read_exr(out)[0][..., :3].astype(np.float64)


def rmse(a, b):
    t = lambda x: x / (1 + np.abs(x))  # noqa: E731  x/(1+x), odd so negative values count
    return float(np.sqrt(np.mean((t(a) - t(b)) ** 2)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--blend", default=str(ROOT / "blend" / "dof_subject.blend"))
    p.add_argument("--resolution", default="128x96")
    p.add_argument("--out", default=str(ROOT / "bench_out" / "negative"))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for filt in FILTERS:
            ref_keep = render(args.blend, tmp / "r.exr", tmp / "ref", 64, "keep", filt, args.resolution)
            for policy in POLICIES:
                img = render(args.blend, tmp / "i.exr", tmp / "img", 16, policy, filt, args.resolution)
                ref = render(args.blend, tmp / "r.exr", tmp / "ref", 64, policy, filt, args.resolution)
                rows.append({"filter": filt, "policy": policy,
                             # Shown black: no channel above 0 (a clamped hole is 0, as black).
                             "black_pixels": int((img.max(axis=-1) <= 0).sum()),
                             "black_pixels_reference": int((ref.max(axis=-1) <= 0).sum()),
                             "pixels": int(img.shape[0] * img.shape[1]),
                             "rmse_vs_keep_reference": rmse(img, ref_keep),
                             "rmse_vs_own_reference": rmse(img, ref)})
                print(rows[-1], flush=True)
    (out / "results.json").write_text(json.dumps({"blend": args.blend, "resolution": args.resolution,
                                                  "rows": rows}, indent=1))
    lines = ["| filter | policy | black pixels (16x4) | black pixels (64x4) | RMSE vs keep reference "
             "| RMSE vs own reference |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['filter']} | {r['policy']} | {r['black_pixels']} of {r['pixels']} | "
                     f"{r['black_pixels_reference']} | {r['rmse_vs_keep_reference']:.5f} | "
                     f"{r['rmse_vs_own_reference']:.5f} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
