"""Digests of a fixed set of renders, to show that a change to the code leaves every output alone.

    python scripts/output_digest.py --out out/digest > digest.json

Renders the main job (`scripts/demo.py`) and one small render per path through the code: camera
shift, adaptive, the per-pixel modes atlas and mapped, and a re-filter from the cache.  For each
output EXR it prints the SHA-256 of its pixels (float32, channel by channel) and of its metadata
minus the fields that are wall-clock times (a file's own SHA-256 would change with every run for
those alone).  Run it before and after a restructuring and compare the two JSON files.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from addon.core.exr_io import read_exr, read_planes  # noqa: E402

# Metadata that is measured from the run's own timings, not a property of the image: durations,
# and the adaptive planner's measured render overhead and partial-subpass worth.
TIME_FIELDS = ("seconds", "time", "elapsed", "overhead_pixels_used", "partial_worth_used")

RENDERS = {
    "shift": ["blend/interior.blend", "--subpasses", 8, "--samples", 2, "--filter", "mitchell",
              "--resolution", "64x48"],
    # Target 0 (exact): the default target lets the measured render overhead pick the rounds, so
    # the same command gives other pixels from run to run (seen at 00050cf: two schedules).
    "adaptive": ["blend/flat_and_detail.blend", "--subpasses", 16, "--samples", 1, "--adaptive", "--target-error", 0,
                 "--filter", "gaussian", "--resolution", "96x72"],
    "atlas": ["blend/checker_horizon.blend", "--mode", "atlas", "--subpasses", 8, "--samples", 1,
              "--filter", "lanczos", "--resolution", "64x48"],
    "mapped": ["blend/checker_horizon.blend", "--mode", "mapped", "--subpasses", 8, "--samples", 1,
               "--filter", "gaussian", "--resolution", "64x48"],
    "cached": ["blend/zone_plate.blend", "--subpasses", 8, "--samples", 1, "--filter", "box",
               "--resolution", "64x48", "--cache", "{out}/cache"],
    "refilter": ["blend/zone_plate.blend", "--subpasses", 8, "--samples", 1, "--filter", "lanczos",
                 "--resolution", "64x48", "--cache", "{out}/cache", "--refilter"],
    # Every kind of pass rule: first-sample data, colour divided by its hidden Color pass, and
    # Cryptomatte (ids, coverages and the merged manifest in the header).
    "passes": ["blend/interior.blend", "--subpasses", 4, "--samples", 2, "--filter", "blackman-harris",
               "--resolution", "48x36", "--passes", "depth,normal,diffuse-direct,emission",
               "--cryptomatte", "object", "--cache", "{out}/cache_passes"],
    "passes_refilter": ["blend/interior.blend", "--subpasses", 4, "--samples", 2, "--filter", "mitchell",
                        "--resolution", "48x36", "--passes", "depth,normal,diffuse-direct,emission",
                        "--cryptomatte", "object", "--cache", "{out}/cache_passes", "--refilter"],
    "denoise": ["blend/interior.blend", "--subpasses", 4, "--samples", 2, "--resolution", "48x36",
                "--denoise"],
}


def _timeless(value):
    if isinstance(value, dict):
        return {k: _timeless(v) for k, v in sorted(value.items())
                if not any(t in k.lower() for t in TIME_FIELDS)}
    if isinstance(value, list):
        return [_timeless(v) for v in value]
    return value


def _planes_digest(path: Path) -> str:
    """Every plane of a multilayer file (passes, Cryptomatte) and its header's string attributes."""
    planes, header = read_planes(path)
    h = hashlib.sha256()
    for name in sorted(planes):
        h.update(name.encode() + planes[name].astype("<f4").tobytes())
    for key in sorted(k for k, v in header.items() if k.startswith("cryptomatte/")):
        h.update(f"{key}={header[key]}".encode())
    return h.hexdigest()


def digest(path: Path) -> dict:
    pixels, channels, meta = read_exr(path)
    meta = {k: (json.loads(v) if isinstance(v, str) and v[:1] in "{[" else v) for k, v in meta.items()}
    return {
        "channels": list(channels), "shape": list(pixels.shape),
        "pixels": hashlib.sha256(pixels.astype("<f4").tobytes()).hexdigest(),
        "planes": _planes_digest(path),
        "metadata": hashlib.sha256(json.dumps(_timeless(meta), sort_keys=True, default=str)
                                   .encode()).hexdigest(),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "out" / "digest"))
    p.add_argument("--no-demo", action="store_true", help="skip the main job (about a minute)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {}
    for name, flags in RENDERS.items():
        exr = out / f"{name}.exr"
        cmd = [sys.executable, str(ROOT / "scripts" / "render.py"),
               *[str(f).format(out=out) for f in flags], "--out", str(exr), "--quiet"]
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        result[name] = digest(exr)
    if not args.no_demo:
        demo = out / "demo"
        subprocess.run([sys.executable, str(ROOT / "scripts" / "demo.py"), "--out", str(demo)],
                       check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        for exr in sorted(demo.rglob("*.exr")):
            if "cache" not in exr.relative_to(demo).parts:
                result[f"demo/{exr.relative_to(demo)}"] = digest(exr)
    json.dump(result, sys.stdout, indent=1, sort_keys=True)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
