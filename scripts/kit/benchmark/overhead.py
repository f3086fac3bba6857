"""Whole process against whole process: what custom sampling costs over native Cycles, and where.

``benchmark.py --overhead`` runs, per case (scene, size, K x N), a native Cycles process at K·N
samples (``kit/native_process.py``: Cycles' default Blackman-Harris 1.5, the scene's sampling
pattern) and ``scripts/render.py`` at K subpasses of N samples with Blackman-Harris 1.5
(``--filter cycles-blackman-harris --cycles-width 1.5``), alternating, --overhead-rounds times, so
that machine noise hits both alike.  The ratio of a round is ours over native, wall clock from
spawn to exit; the case's ratio is the median of its rounds.  Both processes write a profile of
the same stages (render.py's ``--profile``), and the report gives the medians per stage:

  start_and_imports, scene_open   the process before any render (both sides)
  pattern, probe                  ours only: offsets, the noise probe's renders
  setup, sync, trace, finish      per Cycles render: Python set-up, Cycles sync, path tracing,
                                  film and image write (summed over the subpasses)
  exr_read, cache, reconstruct    ours only, per subpass
  write                           the final EXR (native: inside ``finish``)
  other                           the rest of the wall time (process exit, our bookkeeping)

Equal time (path-traced cases, --overhead-reference-spp > 0): the last round's two images are
scored against a converged native Blackman-Harris 1.5 render (two processes at half the samples
under two other seeds, their mean; half the RMS difference of the halves is the reference's own
noise, taken out of every error), RMSE of x / (1 + x).  Native Cycles at our time would trace
S' = S (T_ours - F) / (T_native - F) samples, F its measured fixed cost (start, open, exit), and
its error falls as 1 / sqrt(samples), so the equal-time ratio is
RMSE_ours / (RMSE_native sqrt(S / S')).  References are kept in OUT/references/.

Writes OUT/overhead.json, OUT/overhead.md and OUT/profile.png.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np

from addon.core.cli import parse_resolution
from kit.bootstrap import ROOT
from kit.metrics import rmse_compressed

RENDER = ROOT / "scripts" / "render.py"
NATIVE = ROOT / "scripts" / "kit" / "native_process.py"
# The default cases: the path-traced interior and showroom at the two configurations, and
# an emission test card (N = 1: the noise probe would set it anyway).  1280x720 cases are given
# with --overhead-cases (one 64-spp interior render at 1280x720 takes minutes on 2 cores).
DEFAULT_CASES = ("interior:320x240:16x4", "interior:320x240:64x1", "showroom:320x240:16x4",
                 "checker_horizon:640x480:16x1")
NOISE_FREE_SCENES = ("checker_horizon", "fence", "text", "zone_plate", "flat_and_detail")  # emission test cards
OURS_STAGES = ("start_and_imports", "scene_open", "pattern", "probe", "setup", "sync", "trace", "finish",
               "exr_read", "cache", "reconstruct", "write", "other")


@dataclass(frozen=True)
class Case:
    scene: str
    width: int
    height: int
    k: int
    n: int

    @property
    def label(self) -> str:
        return f"{self.scene} {self.width}x{self.height} K={self.k}xN={self.n}"

    @property
    def blend(self) -> Path:
        return ROOT / "blend" / f"{self.scene}.blend"


def parse_cases(text: str) -> List[Case]:
    """'interior:320x240:16x4,...' -> cases; a ValueError naming the bad one."""
    cases = []
    for item in [t.strip() for t in text.split(",") if t.strip()]:
        parts = item.split(":")
        if len(parts) != 3:
            raise ValueError(f"--overhead-cases item {item!r} must be SCENE:WxH:KxN, e.g. interior:320x240:16x4")
        scene, size, kn = parts
        w, h = parse_resolution(size)
        try:
            k, n = (int(v) for v in kn.lower().split("x"))
        except ValueError:
            raise ValueError(f"--overhead-cases item {item!r}: {kn!r} is not KxN (e.g. 16x4)") from None
        if k < 1 or n < 1:
            raise ValueError(f"--overhead-cases item {item!r}: K and N must be at least 1")
        case = Case(scene, w, h, k, n)
        if not case.blend.is_file():
            raise ValueError(f"--overhead-cases item {item!r}: no scene {str(case.blend)!r}")
        cases.append(case)
    if not cases:
        raise ValueError(f"--overhead-cases {text!r} names no case")
    return cases


def _timed(cmd: Sequence[str]) -> float:
    t = time.perf_counter()
    proc = subprocess.run([str(c) for c in cmd], cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return seconds


def run_native(case: Case, tmp: Path, seed: int, samples=None, out_name="native.exr", cycles_seed=None) -> dict:
    prof = tmp / "native.json"
    extra = [] if cycles_seed is None else ["--seed", cycles_seed]
    wall = _timed([sys.executable, NATIVE, case.blend, "--resolution", f"{case.width}x{case.height}",
                   "--samples", samples or case.k * case.n, "--out", tmp / out_name, "--profile", prof, *extra])
    stages = json.loads(prof.read_text())["stages"]
    stages["other"] = wall - sum(v for v in stages.values() if v is not None)
    return {"wall": wall, "stages": stages}


def run_ours(case: Case, tmp: Path, seed: int) -> dict:
    prof = tmp / "ours.json"
    wall = _timed([sys.executable, RENDER, case.blend, "--resolution", f"{case.width}x{case.height}",
                   "--subpasses", case.k, "--samples", case.n, "--filter", "cycles-blackman-harris",
                   "--cycles-width", "1.5", "--seed", seed, "--out", tmp / "ours.exr", "--quiet",
                   "--profile", prof])
    data = json.loads(prof.read_text())
    frame = data["frames"][0]
    t = frame["timings"]
    stages = {"start_and_imports": data["stages"].get("start_and_imports") or 0.0,
              "scene_open": data["stages"].get("scene_open", 0.0)}
    for name in ("pattern", "probe", "setup", "sync", "trace", "finish", "exr_read", "cache", "reconstruct"):
        stages[name] = t.get(name, 0.0)
    stages["write"] = frame["write_seconds"]
    stages["other"] = wall - sum(stages.values())
    return {"wall": wall, "stages": stages, "tasks": len(frame["tasks"])}


def _median_stages(runs: List[dict]) -> Dict[str, float]:
    names = sorted({k for r in runs for k in r["stages"]})
    return {k: statistics.median(r["stages"].get(k) or 0.0 for r in runs) for k in names}


def compile_sources() -> None:
    """Byte-compile the add-on and the scripts first, as an installed extension has them after
    its first run: this machine sets PYTHONDONTWRITEBYTECODE, and compiling our modules from
    source on every start measured 210 ms of imports against 70 ms from bytecode."""
    import compileall

    for folder in ("addon", "scripts", "farm"):
        compileall.compile_dir(str(ROOT / folder), quiet=2)


REFERENCE_SEEDS = (7001, 7002)  # Cycles seeds of the two reference halves (the scenes use 0)


def _read(path: Path):
    from addon.core import exr_io

    return exr_io.read_exr(path)[0][..., :4].astype(np.float64)


def reference(case: Case, spp: int, folder: Path, log):
    """(mean of the two halves, the MSE of x / (1 + x) the mean's own noise adds), cached."""
    folder.mkdir(parents=True, exist_ok=True)
    halves = []
    for i, cycles_seed in enumerate(REFERENCE_SEEDS):
        path = folder / f"{case.scene}_{case.width}x{case.height}_{spp}spp_half{i}.exr"
        if not path.is_file():
            log(f"  reference half {i + 1}/2: native {spp // 2} spp")
            run_native(case, folder, 0, samples=spp // 2, out_name=path.name, cycles_seed=cycles_seed)
        halves.append(_read(path))
    a, b = halves
    noise = (rmse_compressed(a, b) / 2) ** 2  # the mean of two halves: (|a - b| / 2)^2
    return (a + b) / 2, noise


def equal_time(case: Case, row: dict, tmp: Path, spp: int, folder: Path, log) -> dict:
    ref, noise = reference(case, spp, folder, log)
    err = {side: float(np.sqrt(max(rmse_compressed(_read(tmp / f"{side}.exr"), ref) ** 2 - noise, 0.0)))
           for side in ("ours", "native")}
    nat = row["native_stages"]
    fixed = sum(nat.get(k) or 0.0 for k in ("start_and_imports", "scene_open", "other"))
    t_native, t_ours = statistics.median(row["native_wall"]), statistics.median(row["ours_wall"])
    samples = case.k * case.n
    s_equal = samples * (t_ours - fixed) / (t_native - fixed)
    native_at_equal_time = err["native"] * np.sqrt(samples / s_equal)
    return {"reference_spp": spp, "reference_noise_rmse_c": float(np.sqrt(noise)),
            "rmse_c_ours": err["ours"], "rmse_c_native": err["native"],
            "native_samples_at_equal_time": float(s_equal), "native_fixed_seconds": fixed,
            "rmse_c_native_at_equal_time": float(native_at_equal_time),
            "equal_samples_ratio": err["ours"] / err["native"],
            "equal_time_ratio": float(err["ours"] / native_at_equal_time)}


def run(cases: Sequence[Case], rounds: int, out: Path, log, seed: int = 0, reference_spp: int = 0) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    compile_sources()
    rows = []
    for case in cases:
        log(f"overhead: {case.label}, {rounds} rounds")
        natives, ours = [], []
        with tempfile.TemporaryDirectory(prefix="cs_overhead_") as tmp:
            tmp = Path(tmp)
            for i in range(rounds):
                # Alternate which side goes first, so a trend in the machine's load hits both.
                pair = (run_native, run_ours) if i % 2 == 0 else (run_ours, run_native)
                for fn in pair:
                    (natives if fn is run_native else ours).append(fn(case, tmp, seed))
                log(f"  round {i + 1}: native {natives[-1]['wall']:.2f} s, ours {ours[-1]['wall']:.2f} s, "
                    f"ratio {ours[-1]['wall'] / natives[-1]['wall']:.3f}")
            ratios = [o["wall"] / n["wall"] for o, n in zip(ours, natives)]
            row = {"case": case.label, "scene": case.scene, "resolution": [case.width, case.height],
                   "k": case.k, "n": case.n, "samples": case.k * case.n,
                   "native_wall": [r["wall"] for r in natives], "ours_wall": [r["wall"] for r in ours],
                   "ratios": ratios, "ratio_median": statistics.median(ratios),
                   "native_stages": _median_stages(natives), "ours_stages": _median_stages(ours),
                   "load_average": list(os.getloadavg())}
            if reference_spp and case.scene not in NOISE_FREE_SCENES:
                row["equal_time"] = equal_time(case, row, tmp, reference_spp, out / "references", log)
                log(f"  equal time: ours {row['equal_time']['equal_time_ratio']:.3f} of native's RMSE "
                    f"(equal samples {row['equal_time']['equal_samples_ratio']:.3f})")
        rows.append(row)
        write(rows, out)
    return {"rows": rows}


def write(rows: List[dict], out: Path) -> None:
    (out / "overhead.json").write_text(json.dumps({"rows": rows}, indent=1))
    lines = ["| case | native s | ours s | ours / native (rounds) |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {statistics.median(r['native_wall']):.2f} | {statistics.median(r['ours_wall']):.2f} "
                     f"| **{r['ratio_median']:.3f}** ({', '.join(f'{x:.3f}' for x in r['ratios'])}) |")
    lines += ["", "Seconds per stage (medians over the rounds; ours' per-subpass stages summed over the frame):", "",
              "| case | side | " + " | ".join(OURS_STAGES) + " |", "|---|---|" + "---|" * len(OURS_STAGES)]
    for r in rows:
        for side in ("native", "ours"):
            st = r[f"{side}_stages"]
            lines.append(f"| {r['case']} | {side} | " + " | ".join(
                f"{st[k]:.3f}" if k in st else "" for k in OURS_STAGES) + " |")
    eq = [r for r in rows if "equal_time" in r]
    if eq:
        lines += ["", "Equal time (RMSE of x / (1 + x) against a converged native Blackman-Harris 1.5 render, "
                  "its own noise taken out):", "",
                  "| case | reference spp | RMSE ours | RMSE native (K·N spp) | native spp at our time | "
                  "RMSE native at our time | ours / native, equal samples | ours / native, equal time |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in eq:
            e = r["equal_time"]
            lines.append(f"| {r['case']} | {e['reference_spp']} | {e['rmse_c_ours']:.5f} | {e['rmse_c_native']:.5f} | "
                         f"{e['native_samples_at_equal_time']:.1f} | {e['rmse_c_native_at_equal_time']:.5f} | "
                         f"{e['equal_samples_ratio']:.3f} | **{e['equal_time_ratio']:.3f}** |")
    (out / "overhead.md").write_text("\n".join(lines) + "\n")
    _plot(rows, out / "profile.png")


def _plot(rows: List[dict], path: Path) -> None:
    """Stacked stages per case and side: everything (left), and everything but path tracing
    (right), where the differences between the two sides are."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, bars = [], []
    for r in rows:
        for side in ("native", "ours"):
            labels.append(f"{r['case']}\n{side}")
            bars.append(r[f"{side}_stages"])
    fig, axes = plt.subplots(1, 2, figsize=(13, 0.55 * len(labels) + 2.2), sharey=True)
    cmap = plt.get_cmap("tab20")
    for ax, stages, title in ((axes[0], OURS_STAGES, "whole process"),
                              (axes[1], tuple(k for k in OURS_STAGES if k != "trace"), "all but path tracing")):
        for name in stages:
            j = OURS_STAGES.index(name)
            left = [sum(max(b.get(k) or 0.0, 0.0) for k in stages[:stages.index(name)]) for b in bars]
            ax.barh(range(len(bars)), [max(b.get(name) or 0.0, 0.0) for b in bars], left=left,
                    color=cmap(j), label=name if ax is axes[0] else None)
        ax.set_xlabel("seconds (median round)")
        ax.set_title(title)
    axes[0].set_yticks(range(len(labels)), labels, fontsize=7)
    axes[0].invert_yaxis()
    fig.suptitle("Whole process: where the time goes")
    fig.legend(fontsize=7, ncol=len(OURS_STAGES), loc="lower center")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
