"""The benchmark's run: every scene of the plan in turn, the report rewritten after each (a run
stopped by a time limit still leaves what it measured); or ``reanalyse`` an earlier run."""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Dict, Sequence

from kit.bootstrap import ROOT

from .plan import Plan, ScenePlan
from .plots import plot
from .report import machine_meta, write_report
from .scene import Reference, SceneBench


def run(plan: Plan, argv: Sequence[str]) -> dict:
    t0 = time.perf_counter()
    meta = machine_meta(argv)

    def log(text):
        if not plan.quiet:
            print(f"[{time.perf_counter() - t0:7.1f} s] {text}", flush=True)

    plan.out.mkdir(parents=True, exist_ok=True)
    rows, refs, scene_info, plots, done = [], {}, [], [], []
    report = {}
    for sp in plan.scenes:
        log(f"scene {sp.name} {sp.resolution[0]}x{sp.resolution[1]}, N={sp.samples}")
        result = SceneBench(plan, sp, log).bench()
        rows += result.rows
        refs[sp.name] = result.references
        done.append(sp)
        scene_info.append({"name": sp.name, "blend": str(sp.path.relative_to(ROOT)), "resolution": list(sp.resolution),
                           "samples": sp.samples, "reference_samples": sp.ref_samples,
                           "reference_subpasses": sp.ref_subpasses, "seconds": result.seconds,
                           "subpass_timing": result.subpass_times.summary(),
                           "native_first_1spp_render_median": result.native_first_render})
        one = dataclasses.replace(plan, scenes=[sp])
        plots += [str(Path(p).relative_to(plan.out)) for p in plot(result.rows, refs, one, plan.out / "plots")]
        # Rewritten after every scene: a run stopped by a time limit still leaves what it measured.
        meta.pop("load_average_end", None)
        report = write_report(dataclasses.replace(plan, scenes=list(done)), meta, rows, refs, scene_info, plots,
                              time.perf_counter() - t0, complete=len(done) == len(plan.scenes))
        log(f"wrote {plan.out} ({len(rows)} rows, {len(done)}/{len(plan.scenes)} scenes)")
    return report



def reanalyse(out: Path) -> dict:
    path = out / "results.json"
    if not path.is_file():
        raise ValueError(f"--reanalyse: {str(path)!r} does not exist (run the benchmark first)")
    try:
        old = json.loads(path.read_text())
        p = old["plan"]
        scenes = [ScenePlan(s["name"], ROOT / s["blend"], tuple(s["resolution"]), s["samples"],
                            s["reference_samples"], s["reference_subpasses"]) for s in p["scenes"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--reanalyse: {str(path)!r} is not a benchmark results file ({exc!r})") from None
    plan = Plan(scenes, p["patterns"], p["filters"], tuple(p["ks"]), p["repeats"], p["seed"], True, p["quick"],
                out, True)
    refs: Dict[str, Dict[str, Reference]] = {}
    for r in old["references"]:
        refs.setdefault(r["scene"], {})[r["filter"]] = Reference(r["label"], r["kind"], None, r["noise_rmse"],
                                                                r["seconds"])
    plots = [str(Path(f).relative_to(out)) for f in plot(old["rows"], refs, plan, out / "plots")]
    return write_report(plan, old["meta"], old["rows"], refs, p["scenes"], plots, old["total_seconds"],
                        old.get("complete", True))

