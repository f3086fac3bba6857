"""The README's main job: what the add-on is for, measured in this run, in about a minute.

    python scripts/demo.py [--out out/demo]

1. A path-traced scene (blend/dof_subject.blend, 128×96) at equal time against Cycles' default
   (Blackman-Harris 1.5, its default sampling pattern), with scripts/equal_time.py: our 16
   best-candidate subpasses of 4 samples, reconstructed with Blackman-Harris 1.5 and with the
   sharper Mitchell and Lanczos filters Cycles lacks, against Cycles given the samples that fit
   the same time.  Contact sheet and crops (the verdict in their titles), results.md.
2. The honest second part: patterns and filters on the noise-free checker card (no Monte Carlo
   noise, so only pattern and filter matter), with scripts/compare.py; Cycles' own box filter
   is hard to beat there.
3. The best-candidate pattern and its spectrum, with scripts/patterns.py.

Each step runs in its own process, so each gets a fresh Blender.  --out/cache keeps the
references and the checker card's subpasses, so a second run is faster; the equal-time renders
are always rendered and timed again.  Prints the verdict line and where the files are.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import kit.bootstrap  # noqa: F401  the repository root on sys.path (addon.core.cli)

ROOT = Path(__file__).resolve().parents[1]
PATH_TRACED = "dof_subject.blend"
CARD = "checker_horizon.blend"
# The in-focus checkered sphere at 128x96, where the filters' sharpness shows (the automatic crop
# would pick the bokeh lights, where the references differ most, in Lanczos' ringing).
SPHERE_CROP = "26,40,58,72"


def sphere_crop(resolution: str) -> str:
    """SPHERE_CROP (for 128x96) scaled to another size of the scene."""
    from addon.core.cli import parse_resolution

    w, h = parse_resolution(resolution)
    x0, y0, x1, y1 = map(int, SPHERE_CROP.split(","))
    sx, sy = w / 128, h / 96
    box = [int(x0 * sx), int(y0 * sy), max(int(x1 * sx), int(x0 * sx) + 1), max(int(y1 * sy), int(y0 * sy) + 1)]
    return ",".join(map(str, box))


def _cpu() -> float:
    t = os.times()
    return t.children_user + t.children_system


LOG = None  # out/demo/demo.log: every step's own lines (Blender's too); --verbose shows them


def run(step: str, args, verbose: bool = False) -> None:
    """One step in its own process.  Its lines go to the log; the terminal gets one line per
    step (rewritten in place with the step's latest line when it is a terminal), and the log's
    tail if the step fails."""
    t, cpu = time.perf_counter(), _cpu()
    cmd = [sys.executable, *map(str, args)]
    tty = sys.stdout.isatty()
    with open(LOG, "a", encoding="utf-8") as log:
        log.write(f"\n== {step}: {' '.join(map(str, cmd))}\n")
        log.flush()
        # The steps keep Blender's own lines to themselves unless asked (scripts/kit/cli.py).
        env = {**os.environ, **({"CUSTOM_SAMPLING_VERBOSE": "1"} if verbose else {})}
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             errors="replace", env=env)
        tail = []
        for line in p.stdout:
            log.write(line)
            tail = (tail + [line.rstrip()])[-20:]
            if verbose:
                print(line, end="", flush=True)
            elif tty:
                print(f"\r\x1b[K{step}: {line.strip()[:100]}", end="", flush=True)
        code = p.wait()
    if tty and not verbose:
        print("\r\x1b[K", end="")
    if code:
        print(f"{step}: failed (exit {code}); the last lines of {LOG}:", file=sys.stderr)
        print("\n".join(tail), file=sys.stderr)
        raise SystemExit(code)
    # CPU time too: on a machine shared with other jobs, wall time says little about the step.
    print(f"{step}: {time.perf_counter() - t:.1f} s ({_cpu() - cpu:.1f} s of CPU)", flush=True)


def card_line(report: dict) -> str:
    """compare.py's result in one line: per reference filter, the methods from lowest RMSE up."""
    groups = {}
    for m in report["methods"]:
        if m["kind"] != "reference" and m.get("rmse") is not None:
            groups.setdefault(m["reference"], []).append(m)
    parts = []
    for ref, rows in groups.items():
        rows.sort(key=lambda m: m["rmse"])
        # "jittered + box" -> "jittered" under "box"; Cycles' own renders keep their name.
        names = [m["method"].split(" + ")[0] if m["kind"] == "custom" else m["method"] for m in rows]
        parts.append(f"{ref.replace('reference + ', '')}: "
                     + ", ".join(f"{n} {m['rmse']:.3f}" for n, m in zip(names, rows)))
    s = report["settings"]
    return (f"Checker card (no noise; {s['subpasses'] * s['samples']} spp; RMSE against each filter's own "
            "reference, lowest first): " + "; ".join(parts))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "out" / "demo"))
    p.add_argument("--resolution", default="128x96", help="path-traced scene's size (default 128x96)")
    p.add_argument("--card-resolution", default="160x120", help="checker card's size (default 160x120)")
    p.add_argument("--verbose", action="store_true", help="show every step's lines, Blender's too")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    global LOG
    LOG = out / "demo.log"
    LOG.write_text("")
    v = args.verbose
    blend = ROOT / "blend"
    missing = [n for n in (PATH_TRACED, CARD) if not (blend / n).is_file()]
    if missing:
        run("making demo scenes", [ROOT / "scripts" / "make_scenes.py", "--out", blend,
                                   "--only", ",".join(Path(n).stem for n in missing)], v)
    t0, cpu0 = time.perf_counter(), _cpu()
    cache = out / "cache"
    pt = out / "path_traced"
    run("path-traced scene at equal time against Cycles' default", [
        ROOT / "scripts" / "equal_time.py", blend / PATH_TRACED, "--pattern", "best-candidate",
        "--subpasses", 16, "--samples", 4, "--filters", "cycles-blackman-harris,mitchell,lanczos",
        "--reference-samples", 256, "--resolution", args.resolution, "--crop", sphere_crop(args.resolution),
        "--out", pt, "--cache", cache], v)
    card = out / "checker_card"
    run("checker card: patterns and filters without noise", [
        ROOT / "scripts" / "compare.py", blend / CARD, "--patterns", "jittered,best-candidate",
        "--filters", "box,mitchell,lanczos", "--subpasses", 16, "--samples", 1,
        "--reference-subpasses", 128, "--resolution", args.card_resolution,
        "--out", card, "--cache", cache], v)
    run("pattern and spectrum", [
        ROOT / "scripts" / "patterns.py", "--pattern", "best-candidate", "-n", 1024, "--seed", 0,
        "--plot", out / "best_candidate.png", "--json", out / "best_candidate.json"], v)
    print(f"\ndone in {time.perf_counter() - t0:.0f} s ({_cpu() - cpu0:.0f} s of CPU; load average "
          f"{os.getloadavg()[0]:.2f}); in {out}:")
    for f in (pt / "contact_sheet.png", pt / "crops.png", pt / "results.md", pt / "images",
              card / "contact_sheet.png", card / "crops.png", card / "heatmaps.png", card / "results.md",
              out / "best_candidate.png"):
        print(f"  {f.relative_to(out)}{'' if f.exists() else '  (missing!)'}")
    pt_report = json.loads((pt / "results.json").read_text())
    lines = [card_line(json.loads((card / "results.json").read_text())), pt_report["verdict"]]
    (out / "summary.md").write_text(
        f"# make demo\n\n**{lines[1]}.**\n\n{pt_report['equal_samples']}.\n\n"
        f"Path-traced scene: path_traced/results.md, contact_sheet.png, crops.png.\n\n{lines[0]}.\n\n"
        "Checker card: checker_card/results.md, contact_sheet.png, crops.png, heatmaps.png.\n")
    print(f"  summary.md, demo.log (every step's own lines)")
    print("\n" + lines[0] + "\n\n" + lines[1], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
