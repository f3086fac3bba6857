"""The benchmark's analysis of its rows: convergence slopes, each method's error at the native
render's time (log-log interpolation over its K), and the headline numbers of the summary."""
from __future__ import annotations

import math
import statistics
from typing import Dict, List, Optional, Tuple

import numpy as np

from addon.core import filters
from kit import native

from .plan import Plan

HEADLINE_NATIVE = ("blackman-harris 1.5", "box")


def _fit_slope(xs, ys) -> Optional[float]:
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y > 0]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    a = np.array(pts)
    return float(np.polyfit(a[:, 0], a[:, 1], 1)[0])


def _loglog_at(ts, es, t) -> Tuple[Optional[float], bool]:
    """Error at time t on the piecewise log-log line through (ts, es); extrapolated flag."""
    pts = sorted((math.log(a), math.log(b)) for a, b in zip(ts, es) if a > 0 and b > 0)
    if not pts:
        return None, False
    if len(pts) == 1:
        return (math.exp(pts[0][1]), not math.isclose(pts[0][0], math.log(t)))
    x = math.log(t)
    xs = [p[0] for p in pts]
    extrapolated = x < xs[0] or x > xs[-1]
    if x <= xs[0]:
        (x0, y0), (x1, y1) = pts[0], pts[1]
    elif x >= xs[-1]:
        (x0, y0), (x1, y1) = pts[-2], pts[-1]
    else:
        i = next(i for i in range(1, len(xs)) if xs[i] >= x)
        (x0, y0), (x1, y1) = pts[i - 1], pts[i]
    y = y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return math.exp(y), extrapolated


def native_for(filter_name: str) -> List[str]:
    """The native baselines whose Cycles filter is exactly ``filter_name`` at its defaults."""
    eq = native.cycles_equivalent(filters.make(filter_name))
    return [label for label, ftype, width in native.BASELINES if (ftype, width) == eq]


def analyse(rows: List[dict]) -> Tuple[List[dict], List[dict]]:
    """-> (curves with convergence slopes, equal-time comparisons)."""
    curves, equal = [], []
    groups: Dict[tuple, List[dict]] = {}
    for r in rows:
        groups.setdefault((r["scene"], r["kind"], r["pattern"], r["filter"]), []).append(r)
    natives = [r for r in rows if r["kind"] == "native"]
    for (scene, kind, pattern, filt), rs in sorted(groups.items(), key=lambda kv: str(kv[0])):
        rs = sorted(rs, key=lambda r: r["spp"])
        curves.append({
            "scene": scene, "kind": kind, "pattern": pattern, "filter": filt,
            "spp": [r["spp"] for r in rs], "seconds": [r["seconds"]["total"] for r in rs],
            "rmse": [r["rmse"] for r in rs],
            "slope_rmse_vs_spp": _fit_slope([r["spp"] for r in rs], [r["rmse"] for r in rs]),
            "slope_rmse_vs_seconds": _fit_slope([r["seconds"]["total"] for r in rs], [r["rmse"] for r in rs]),
        })
        if kind != "custom":
            continue
        matching = native_for(filt)
        for nat in natives:
            if nat["scene"] != scene:
                continue
            t = nat["seconds"]["total"]
            e, extrapolated = _loglog_at([r["seconds"]["total"] for r in rs], [r["rmse"] for r in rs], t)
            same = nat["filter"] in matching
            flips = [r.get("flip") for r in rs]
            fl = None
            if nat.get("flip") and all(f is not None for f in flips):
                fl, _ = _loglog_at([r["seconds"]["total"] for r in rs], flips, t)
            equal.append({
                "scene": scene, "pattern": pattern, "filter": filt, "native": nat["filter"],
                "native_spp": nat["spp"], "native_seconds": t, "native_rmse": nat["rmse"],
                "rmse_at_native_time": e, "extrapolated": extrapolated, "same_filter": same,
                "rmse_ratio": (e / nat["rmse"]) if same and e is not None and nat["rmse"] > 0 else None,
                "native_flip": nat.get("flip"), "flip_at_native_time": fl,
                "flip_ratio": (fl / nat["flip"]) if same and fl is not None and nat.get("flip") else None,
            })
    return curves, equal


def _median(values) -> Optional[float]:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return statistics.median(v) if v else None


def headline(rows: List[dict], equal: List[dict], plan: Plan) -> dict:
    """The numbers the summary leads with (see summary.md for their definitions)."""
    ks = plan.ks
    overhead = {}
    for label in HEADLINE_NATIVE:
        filt = next((f for f in plan.filters if label in native_for(f)), None)
        per_scene = {}
        for sp in plan.scenes:
            per_k = {}
            for k in ks:
                nat = next((r for r in rows if r["scene"] == sp.name and r["kind"] == "native"
                            and r["filter"] == label and r["k"] == k), None)
                custom = [r["seconds"]["total"] for r in rows if r["scene"] == sp.name and r["kind"] == "custom"
                          and r["k"] == k and r["filter"] == (filt or "box")]
                if nat and custom:
                    per_k[str(k)] = statistics.median(custom) / nat["seconds"]["total"]
            per_scene[sp.name] = per_k
        overhead[label] = {"filter": filt or "box", "per_scene": per_scene,
                           "median_over_scenes": {str(k): _median(per_scene[s].get(str(k)) for s in per_scene)
                                                  for k in ks}}
    equal_time = {}
    for label in HEADLINE_NATIVE:
        sel = [e for e in equal if e["native"] == label and e["same_filter"]]
        table = {}
        for e in sel:
            key = f"{e['filter']}|{e['pattern']}"
            table.setdefault(e["scene"], {}).setdefault(key, {})[str(e["native_spp"])] = {
                "ratio": e["rmse_ratio"], "flip_ratio": e["flip_ratio"], "extrapolated": e["extrapolated"]}
        best, best_flip = {}, {}
        for scene, methods in table.items():
            spps = sorted({int(s) for m in methods.values() for s in m})
            best[scene], best_flip[scene] = {}, {}
            for spp in spps:
                for field_name, target in (("ratio", best), ("flip_ratio", best_flip)):
                    cands = [(v[str(spp)][field_name], key) for key, v in methods.items()
                             if str(spp) in v and v[str(spp)][field_name] is not None
                             and not v[str(spp)]["extrapolated"]]
                    if cands:
                        ratio, key = min(cands)
                        target[scene][str(spp)] = {"ratio": ratio, "method": key}
        equal_time[label] = {"per_scene": table, "best_interpolated": best, "best_interpolated_flip": best_flip}
    custom = [r for r in rows if r["kind"] == "custom"]
    shares = [r["reconstruct_share"] for r in custom]
    share_k = {str(k): _median(r["reconstruct_share"] for r in custom if r["k"] == k) for k in ks}
    share_filter = {f: _median(r["reconstruct_share"] for r in custom if r["filter"] == f) for f in plan.filters}
    return {"subpass_overhead": overhead, "equal_time_rmse_ratio": equal_time,
            "reconstruction_share": {"median": _median(shares), "max": max(shares) if shares else None,
                                     "median_by_k": share_k, "median_by_filter": share_filter}}
