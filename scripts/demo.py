"""The README's main job: render the default demo scene and a small comparison sheet.

    python scripts/demo.py [--out out/demo] [--scene blend/checker_horizon.blend]

1. renders the scene with best-candidate offsets + Mitchell reconstruction (EXR + PNG);
2. compares a few patterns and filters against converged references (contact sheet, crops,
   error maps, results.md) with scripts/compare.py;
3. plots the best-candidate pattern and its spectrum with scripts/patterns.py.
Each step runs in its own process so each gets a fresh Blender.  Prints where the files are.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(step: str, args) -> None:
    print(f"== {step}", flush=True)
    t = time.perf_counter()
    subprocess.run([sys.executable, *map(str, args)], check=True, cwd=ROOT)
    print(f"== {step}: {time.perf_counter() - t:.1f} s", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "out" / "demo"))
    p.add_argument("--scene", default=str(ROOT / "blend" / "checker_horizon.blend"))
    p.add_argument("--resolution", default="640x480", help="main render size (default 640x480)")
    p.add_argument("--compare-resolution", default="240x180", help="comparison size (default 240x180)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene = Path(args.scene)
    if not scene.is_file():
        run("making demo scenes", [ROOT / "scripts" / "make_scenes.py", "--out", scene.parent])
    t0 = time.perf_counter()
    exr, png = out / "render.exr", out / "render.png"
    run("render: best-candidate + Mitchell, 16 subpasses", [
        ROOT / "scripts" / "render.py", scene, "--pattern", "best-candidate", "--filter", "mitchell",
        "--subpasses", 16, "--samples", 1, "--resolution", args.resolution, "--out", exr, "--png", png,
        "--cache", out / "cache"])
    run("comparison sheet", [
        ROOT / "scripts" / "compare.py", scene, "--patterns", "jittered,best-candidate",
        "--filters", "box,mitchell,lanczos", "--subpasses", 16, "--samples", 1,
        "--reference-subpasses", 256, "--resolution", args.compare_resolution,
        "--out", out / "compare", "--cache", out / "cache"])
    run("pattern and spectrum", [
        ROOT / "scripts" / "patterns.py", "--pattern", "best-candidate", "-n", 1024, "--seed", 0,
        "--plot", out / "best_candidate.png", "--json", out / "best_candidate.json"])
    print(f"\ndone in {time.perf_counter() - t0:.0f} s; files:")
    for f in (exr, png, out / "compare" / "contact_sheet.png", out / "compare" / "crops.png",
              out / "compare" / "heatmaps.png", out / "compare" / "results.md", out / "best_candidate.png"):
        print(f"  {f}{'' if f.exists() else '  (missing!)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
