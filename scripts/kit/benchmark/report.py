"""The benchmark's files: results.json (rows, curves, equal-time table, headline, the machine
and commit), summary.md and readme_snippet.md, each written atomically."""
from __future__ import annotations

import datetime
import json
import math
import os
import subprocess
import sys
from typing import Sequence

import numpy as np

from addon.core.exr_io import write_atomic
from kit import metrics, native
from kit.bootstrap import ROOT

from .analysis import HEADLINE_NATIVE, analyse, headline, native_for
from .plan import Plan


def _f(v, spec=".3g", none="–") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return format(v, spec)


def markdown(report: dict) -> str:
    meta, h, plan = report["meta"], report["headline"], report["plan"]
    ks = plan["ks"]
    lines = [
        "# Benchmark: run time against error",
        "",
        *([] if report.get("complete", True) else
          ["**Partial: the run stopped before every scene was measured; these are the scenes it finished.**", ""]),
        f"Command: `{meta['command']}`  ",
        f"Commit {meta['commit'][:12]}{' (uncommitted changes)' if meta['dirty'] else ''}, Blender "
        f"{meta['blender']}, {meta['cpu_count']} CPUs (load average {meta['load_average_start']} at start), "
        f"total {report['total_seconds']:.0f} s.",
        "",
        "Scenes: " + ", ".join(f"{s['name']} {s['resolution'][0]}×{s['resolution'][1]} N={s['samples']}"
                               for s in plan["scenes"]) + ".",
        f"Patterns: {', '.join(plan['patterns'])}. Filters: {', '.join(plan['filters'])}. K ∈ {ks}.",
        "",
        "**How times are counted.** A method's time is what a user pays for it: the Cycles time of its "
        "K subpasses + their EXR I/O + its reconstruction. Subpasses are rendered once per (pattern, K) "
        "job (nested patterns: one job of the largest K whose prefixes are exactly the smaller-K jobs) and "
        "every filter reconstructs from the same images, so per-method Cycles and I/O times are derived "
        "from the measured per-subpass times: K × the median steady-state subpass of the scene. "
        "Reconstruction and native renders: median of "
        f"{plan['repeats']} runs, natives interleaved with the subpass jobs. Cycles time includes "
        "Blender writing the EXR; I/O is reading it back. Steady state on both sides: the one-off "
        "re-sync that the first render after a settings change pays (the first subpass of a job; a "
        "native render after a subpass job, absorbed by an untimed 1-spp render) is excluded and "
        "listed under *One-off costs*.",
        "",
        "## Subpass overhead",
        "",
        "time(K subpasses × N, reconstructed) / time(native render of K·N spp), median over patterns.",
        "",
    ]
    for label, o in h["subpass_overhead"].items():
        lines += [f"Native {label} vs custom {o['filter']}:", "",
                  "| scene | " + " | ".join(f"K={k}" for k in ks) + " |",
                  "|---|" + "---:|" * len(ks)]
        for scene, per_k in o["per_scene"].items():
            lines.append(f"| {scene} | " + " | ".join(_f(per_k.get(str(k)), ".2f") for k in ks) + " |")
        lines.append("| **median** | " + " | ".join(_f(o["median_over_scenes"].get(str(k)), ".2f") for k in ks)
                     + " |")
        lines.append("")
    lines += ["## Equal-time RMSE vs native",
              "",
              "RMSE of each method interpolated (log-log, over its K) at the native render's time, divided by "
              "the native render's RMSE; < 1 means the custom method is more accurate for the same time. "
              "`*`: outside the method's measured time range (extrapolated from its two nearest K).",
              ""]
    for label, e in h["equal_time_rmse_ratio"].items():
        lines += [f"### Native {label}", ""]
        for scene, methods in e["per_scene"].items():
            spps = sorted({int(s) for m in methods.values() for s in m})
            lines += [f"{scene}:", "", "| filter \\| pattern | " + " | ".join(f"{s} spp" for s in spps) + " |",
                      "|---|" + "---:|" * len(spps)]
            for key, v in sorted(methods.items()):
                cells = []
                for s in spps:
                    c = v.get(str(s))
                    cells.append("–" if c is None or c["ratio"] is None else
                                 _f(c["ratio"], ".2f") + ("*" if c["extrapolated"] else ""))
                lines.append(f"| {key.replace('|', ' + ')} | " + " | ".join(cells) + " |")
            best = e["best_interpolated"].get(scene, {})
            if best:
                lines.append("| **best (interpolated)** | " + " | ".join(
                    (_f(best[str(s)]["ratio"], ".2f") + f" ({best[str(s)]['method'].split('|')[1]})")
                    if str(s) in best else "–" for s in spps) + " |")
            lines.append("")
        flips = e.get("best_interpolated_flip", {})
        if any(flips.values()):
            spps = sorted({int(s) for v in flips.values() for s in v})
            lines += [f"Equal-time ꟻLIP (LDR, view-transformed) / native {label}, best pattern (interpolated):", "",
                      "| scene | " + " | ".join(f"{s} spp" for s in spps) + " |", "|---|" + "---:|" * len(spps)]
            for scene, v in flips.items():
                lines.append(f"| {scene} | " + " | ".join(
                    (_f(v[str(s)]["ratio"], ".2f") + f" ({v[str(s)]['method'].split('|')[1]})") if str(s) in v else "–"
                    for s in spps) + " |")
            lines.append("")
    rs = h["reconstruction_share"]
    lines += ["## Reconstruction share of wall time", "",
              f"Median {_f(rs['median'], '.1%')}, max {_f(rs['max'], '.1%')} over all custom runs.", "",
              "| K | " + " | ".join(str(k) for k in ks) + " |", "|---|" + "---:|" * len(ks),
              "| median share | " + " | ".join(_f(rs["median_by_k"].get(str(k)), ".1%") for k in ks) + " |", "",
              "| filter | median share |", "|---|---:|"]
    lines += [f"| {f} | {_f(v, '.1%')} |" for f, v in rs["median_by_filter"].items()]
    lines += ["", "## Convergence slopes", "",
              "Least-squares slope of log RMSE against log spp (−0.5: plain Monte Carlo noise; steeper: "
              "stratification paying off on edges).", "",
              "| scene | filter | " + " | ".join(plan["patterns"]) + " | native |",
              "|---|---|" + "---:|" * (len(plan["patterns"]) + 1)]
    curves = report["curves"]
    for s in plan["scenes"]:
        for f in plan["filters"]:
            cells = []
            for p in plan["patterns"]:
                c = next((c for c in curves if c["scene"] == s["name"] and c["pattern"] == p and c["filter"] == f), None)
                cells.append(_f(c["slope_rmse_vs_spp"] if c else None, ".2f"))
            nat = [c for c in curves if c["scene"] == s["name"] and c["kind"] == "native"
                   and c["filter"] in native_for(f)]
            cells.append(_f(nat[0]["slope_rmse_vs_spp"], ".2f") if nat else "–")
            lines.append(f"| {s['name']} | {f} | " + " | ".join(cells) + " |")
    lines += ["", "## One-off costs (excluded above)", "",
              "| scene | steady subpass (s) | first subpass of a job (s) | native 1 spp after a job (s) |",
              "|---|---:|---:|---:|"]
    for s in plan["scenes"]:
        t = s["subpass_timing"]
        lines.append(f"| {s['name']} | {_f(t['cycles_median'], '.4f')} | {_f(t['first_cycles_median'], '.4f')} | "
                     f"{_f(s.get('native_first_1spp_render_median'), '.4f')} |")
    lines += ["", "## References", "", "| scene | filter | reference | its own noise RMSE | seconds |",
              "|---|---|---|---:|---:|"]
    for r in report["references"]:
        lines.append(f"| {r['scene']} | {r['filter']} | {r['label']} | {_f(r['noise_rmse'], '.3g')} | "
                     f"{_f(r['seconds'], '.1f')} |")
    lines.append("")
    return "\n".join(lines)


def readme_snippet(report: dict) -> str:
    meta, h, plan = report["meta"], report["headline"], report["plan"]
    kmax = str(max(plan["ks"]))
    o = h["subpass_overhead"]
    lines = ["### Benchmark: speed against accuracy", "",
             f"`{meta['command']}` ({report['total_seconds'] / 60:.0f} min on {meta['cpu_count']} shared CPU cores; "
             f"scenes " + ", ".join(f"{s['name']} {s['resolution'][0]}×{s['resolution'][1]}"
                                   for s in plan["scenes"]) + "). Times are what a user pays "
             "(Cycles + EXR I/O + reconstruction; steady state, from measured per-subpass medians); "
             "errors are RMSE against a converged reference of the same filter.", ""]
    for label in HEADLINE_NATIVE:
        if label in o:
            med = o[label]["median_over_scenes"]
            lines.append(f"- Subpass overhead vs native {label}: " + ", ".join(
                f"K={k} ×{_f(med.get(str(k)), '.2f')}" for k in plan["ks"]) + " (median over scenes).")
    for label in HEADLINE_NATIVE:
        e = h["equal_time_rmse_ratio"].get(label, {})
        per = e.get("best_interpolated", {})
        top = {s: v.get(str(max(int(x) for x in v))) for s, v in per.items() if v}
        if top:
            lines.append(f"- Equal-time RMSE / native {label} at the largest native spp (best pattern): " + ", ".join(
                f"{s} {_f(v['ratio'], '.2f')} ({v['method'].split('|')[1]})" for s, v in top.items() if v) + ".")
    for label in HEADLINE_NATIVE:
        per = h["equal_time_rmse_ratio"].get(label, {}).get("best_interpolated_flip", {})
        top = {s: v.get(str(max(int(x) for x in v))) for s, v in per.items() if v}
        if top:
            lines.append(f"- Same, ꟻLIP instead of RMSE, native {label}: " + ", ".join(
                f"{s} {_f(v['ratio'], '.2f')} ({v['method'].split('|')[1]})" for s, v in top.items() if v) + ".")
    rs = h["reconstruction_share"]
    lines.append(f"- Reconstruction share of wall time: median {_f(rs['median'], '.1%')}, "
                 f"max {_f(rs['max'], '.1%')}.")
    lines.append("")
    return "\n".join(lines)


def machine_meta(argv: Sequence[str]) -> dict:
    import bpy

    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {"cpu_count": os.cpu_count(), "commit": git("rev-parse", "HEAD") or "unknown",
            "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
            "blender": bpy.app.version_string, "python": sys.version.split()[0], "numpy": np.__version__,
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "load_average_start": load, "command": " ".join(["python", "scripts/benchmark.py", *argv])}


def _clean(v):
    """JSON without NaN: non-finite numbers become null (json's allow_nan=False checks the rest)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (np.floating, np.integer)):
        return _clean(v.item())
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v




def write_report(plan: Plan, meta, rows, refs, scene_info, plots, seconds, complete: bool) -> dict:
    curves, equal = analyse(rows)
    report = {
        "meta": {"load_average_end": [round(v, 2) for v in os.getloadavg()], **meta},
        "complete": complete,
        "plan": {"scenes": scene_info, "patterns": plan.patterns, "filters": plan.filters, "ks": list(plan.ks),
                 "repeats": plan.repeats, "seed": plan.seed, "quick": plan.quick,
                 "relmse_eps": metrics.RELMSE_EPS, "native_baselines": [list(n) for n in native.BASELINES]},
        "rows": rows,
        "curves": curves,
        "equal_time": equal,
        "references": [{"scene": s, "filter": f, "label": r.label, "kind": r.kind, "noise_rmse": r.noise_rmse,
                        "seconds": r.seconds} for s, rr in refs.items() for f, r in rr.items()
                       if not f.startswith("native ")],
        "headline": headline(rows, equal, plan),
        "files": {"plots": list(plots)},
        "total_seconds": seconds,
    }
    report = _clean(report)
    write_atomic(plan.out / "results.json", json.dumps(report, indent=1, allow_nan=False))
    write_atomic(plan.out / "summary.md", markdown(report))
    write_atomic(plan.out / "readme_snippet.md", readme_snippet(report))
    return report
