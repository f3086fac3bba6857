"""Benchmark "skip what a scene doesn't need": adaptive vs uniform at equal error, and the rest.

    python scripts/bench_adaptive.py                      # everything, ~7-10 minutes on 2 cores
    python scripts/bench_adaptive.py --scenes flat_and_detail,zone_plate --no-refilter

For every scene, side by side in one process:

* a converged reference (jittered, many subpasses; path-traced scenes under another Cycles seed,
  so its noise does not correlate with the tested renders'),
* a uniform render of --max-subpasses subpasses, timed subpass by subpass, so the uniform
  curve time(k), RMSE(k) is known for every k (each prefix of a progressive pattern *is* the
  uniform render with k subpasses),
* adaptive renders (K_max = --max-subpasses) over a sweep of error targets.

"Time to the uniform method's RMSE" compares the uniform time at K = --subpasses with the
cheapest adaptive run whose RMSE is at most the uniform RMSE there (and a log-log interpolation
between the two adaptive runs that bracket it).  The uniform render is timed twice, before and
after the adaptive runs, and the mean is used: the machine is shared, so both sides see the same
load.  The work ratio (pixel-subpasses) is reported too, since it does not depend on the load.

Also measured: the render-border strategies (one render per region, one bounding box, or the
cost model's choice) on the flat-and-detail scene; the noise probe on it (N = 4 requested); the
schedule under five pattern seeds (work, patience, wake-ups, equality with the uniform render);
re-filtering a 1920x1080, K = 16 render from the cache with three filters.

Writes bench_out/adaptive/results.json, results.md, curves.png and one subpass map per scene.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import kit.bootstrap  # noqa: F401  the repository root on sys.path
import bpy  # noqa: E402

from addon.blender import jobs  # noqa: E402
from addon.blender.jobs.adaptive_job import write_count_map  # noqa: E402
from addon.core.adaptive import AdaptiveSettings  # noqa: E402
from addon.core.reconstruct import Accumulator  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402
from kit.bootstrap import ROOT  # noqa: E402
from kit.metrics import rmse, rmse_compressed  # noqa: E402
from kit.plots import pyplot  # noqa: E402
from kit.seeds import REFERENCE_SEED_OFFSET, cycles_seed  # noqa: E402

# name -> (resolution, samples per subpass N, reference subpasses, reference N)
SCENES = {
    "flat_and_detail": ((640, 480), 1, 256, 1),
    "flat_and_detail@1280": ((1280, 960), 1, 64, 1),  # the same scene, bigger: less fixed cost per pixel
    "checker_horizon": ((640, 480), 1, 128, 1),
    "zone_plate": ((640, 480), 1, 128, 1),
    "fence": ((640, 480), 1, 128, 1),
    "text": ((640, 480), 1, 128, 1),
    "interior": ((128, 96), 4, 128, 4),
}
# --path-traced (issue 19): name -> resolution.  K = 16 subpasses of N = 4 samples (64 spp), the
# reference 64 subpasses of 4 (256 spp, jittered, another Cycles seed: its noise adds a quarter of
# the uniform render's variance to every measured error alike).  Blackman-Harris 1.5
# everywhere, ours and native.
PT_SCENES = {"interior": (160, 120), "room_corner": (160, 120), "dof_subject": (160, 120)}
PT_K, PT_N, PT_REF = 16, 4, 64
PT_THRESHOLDS = (0.01, 0.02, 0.04)  # ours; the default is 0.01.  Halved until one reaches the
PT_HALVINGS = 3                      # uniform error, doubled until one misses it (so that the two
                                     # runs around it are known), at most this many times each
PT_NATIVE_SAMPLES = (32, 64, 128)  # native, adaptive off; doubled while none reaches the uniform error
PT_NATIVE_THRESHOLDS = (0.01, 0.02, 0.04)  # native adaptive, halved and doubled likewise
PT_MAX = 4  # ours (K_max) and native adaptive render at most this many times the uniform samples
# Adaptive targets as multiples of the uniform render's RMSE at K, each with K_max = K and 2K.
# 0 stops only tiles whose estimate is exactly 0 (flat within the filter's reach): the image is
# then the uniform one wherever anything varies.
TARGET_FACTORS = (0.0, 0.5, 1.0, 2.0)
# "Equal error": at most this much above the uniform RMSE.  The tested renders share Cycles'
# noise only with themselves, so on a path-traced scene two renders of the same quality differ
# by a fraction of a percent; a strict <= would pick winners by that noise.
TOLERANCE = 0.01
# The chosen adaptive run and the uniform one are timed again, interleaved, this many times; the
# medians count (the machine is shared, a single pair can be off by a factor of 2 either way).
REPEATS = 3
# Also tried at target 0: the fast patience (a tile stops after 3 quiet subpasses, 7 beside
# detail) instead of the default (5 and 13), which can miss sub-pixel detail (text.blend).
FAST = {"patience": 2, "patience_near": 6}


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="bench_adaptive.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", help=f"comma-separated, from {sorted(SCENES)} (default all; with "
                                    f"--path-traced from {sorted(PT_SCENES)})")
    p.add_argument("--subpasses", type=int, default=16, metavar="K", help="uniform K to match (default 16)")
    p.add_argument("--max-subpasses", type=int, default=32, metavar="KMAX",
                   help="uniform curve length and adaptive K_max (default 32)")
    p.add_argument("--scale", type=float, default=1.0, help="multiply every scene's resolution")
    p.add_argument("--out", default=str(ROOT / "bench_out" / "adaptive"))
    p.add_argument("--no-refilter", action="store_true", help="skip the 1080p re-filter timing")
    p.add_argument("--no-strategies", action="store_true", help="skip the border-strategy comparison, the noise probe and the pattern-seed runs")
    p.add_argument("--estimate-only", action="store_true",
                   help="with --path-traced: only the estimated against measured per-tile error (estimates.png)")
    p.add_argument("--path-traced", action="store_true",
                   help=f"instead: the noise-threshold table on path-traced scenes {sorted(PT_SCENES)} against "
                        "uniform and native Cycles (adaptive off and on); writes into --out/path_traced")
    p.add_argument("--budget", action="store_true",
                   help=f"instead: the budget mode (--adaptive --budget) on {sorted(PT_SCENES)} against uniform and "
                        "Cycles' adaptive sampling, with each scene's oracle bounds; writes into --out/budget")
    args = p.parse_args(argv)
    known = PT_SCENES if args.path_traced or args.budget else SCENES
    names = [n.strip() for n in (args.scenes or ",".join(known)).split(",") if n.strip()]
    for n in names:
        if n not in known:
            p.error(f"--scenes: {n!r} is not one of {sorted(known)}")
    if not 1 <= args.subpasses <= args.max_subpasses:
        p.error(f"--subpasses {args.subpasses} must be between 1 and --max-subpasses {args.max_subpasses}")
    args.names = names
    return args


def open_scene(name, resolution):
    name = name.split("@")[0]
    if name == "flat_and_detail" and not (ROOT / "blend" / "flat_and_detail.blend").is_file():
        subprocess.run([sys.executable, str(ROOT / "scripts" / "make_adaptive_scene.py"), "--out",
                        str(ROOT / "blend")], check=True)
    bpy.ops.wm.open_mainfile(filepath=str(ROOT / "blend" / f"{name}.blend"))
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    return scene


def reference(scene, n_ref, samples, cache):
    s = SamplingSettings(pattern="jittered", subpasses=n_ref, samples=samples, seed=1)
    with cycles_seed(scene, REFERENCE_SEED_OFFSET):  # its Cycles noise must not be the tested renders'
        t = time.perf_counter()
        out = jobs.render_frame("shift", scene, s, cache_dir=cache)
        return out.pixels, time.perf_counter() - t


def uniform_curve(scene, settings, ref):
    """Time and RMSE of every prefix k of one uniform render (the timing excludes the scoring)."""
    times, images = [], []

    def progress(p):
        times.append(p.elapsed)

    t0 = time.perf_counter()
    out = jobs.render_frame("shift", scene, settings, progress=progress,
                             on_subpass=lambda k, img: images.append(img.copy()))
    total = time.perf_counter() - t0
    acc = Accumulator(*images[0].shape, settings.make_filter(), alpha_channel=3)
    offsets = settings.offsets()
    curve = []
    for k, img in enumerate(images):
        acc.add(img, tuple(offsets[k]))
        curve.append({"k": k + 1, "seconds": times[k], "rmse": rmse(acc.result(), ref)})
    # The set-up before the first subpass (fingerprint, settings) belongs to every k.
    setup = total - times[-1]
    for row in curve:
        row["seconds"] = round(row["seconds"] + setup, 4)
    return curve, out


def time_uniform(scene, settings):
    t = time.perf_counter()
    out = jobs.render_frame("shift", scene, settings)
    return time.perf_counter() - t, out


def adaptive_run(scene, settings, ad, ref):
    t = time.perf_counter()
    out = jobs.render_frame("shift", scene, settings, adaptive=ad)
    seconds = time.perf_counter() - t
    meta = out.metadata["adaptive"]
    return {"target_error": ad.target_error, "k_max": settings.subpasses, "seconds": round(seconds, 4),
            "rmse": rmse(out.pixels, ref), "rmse_compressed": rmse_compressed(out.pixels, ref),
            "work_fraction": meta["work_fraction"], "renders": meta["renders"],
            "mean_subpasses": meta["mean_subpasses"], "rounds": meta["rounds"]}, out


def equal_error(target, target_c, runs):
    """Cheapest adaptive run whose RMSE - linear and compressed - is at most the uniform one's
    (within TOLERANCE), and a log-log interpolation with the next cheaper run."""
    runs = sorted(runs, key=lambda r: r["seconds"])
    ok = [r for r in runs if r["rmse"] <= target * (1 + TOLERANCE)
          and r["rmse_compressed"] <= target_c * (1 + TOLERANCE)]
    if not ok:
        return None, None
    best = ok[0]
    cheaper = [r for r in runs if r["seconds"] < best["seconds"] and r["rmse"] > target]
    interp = best["seconds"]
    if cheaper:
        lo = cheaper[-1]
        a = (math.log(target) - math.log(lo["rmse"])) / (math.log(best["rmse"]) - math.log(lo["rmse"]))
        interp = math.exp(math.log(lo["seconds"]) + a * (math.log(best["seconds"]) - math.log(lo["seconds"])))
    return best, interp


def bench_scene(name, args, cache, out_dir):
    (w, h), n, n_ref, n_ref_samples = SCENES[name]
    res = (max(8, round(w * args.scale)), max(8, round(h * args.scale)))
    scene = open_scene(name, res)
    print(f"[{name}] {res[0]}x{res[1]}, N = {n}: reference ({n_ref} x {n_ref_samples})", flush=True)
    ref, ref_s = reference(scene, n_ref, n_ref_samples, cache)
    k, k_max = args.subpasses, args.max_subpasses
    long = SamplingSettings(subpasses=k_max, samples=n)
    at_k = SamplingSettings(subpasses=k, samples=n)
    curve, _ = uniform_curve(scene, long, ref)
    t_before, u_out = time_uniform(scene, at_k)
    target = rmse(u_out.pixels, ref)
    target_c = rmse_compressed(u_out.pixels, ref)
    print(f"[{name}] uniform K={k}: {t_before:.2f} s, RMSE {target:.5g} (compressed {target_c:.5g})", flush=True)
    runs, outs = [], {}
    variants = [(kk, f, "default") for kk in sorted({k, k_max}) for f in TARGET_FACTORS] + [(k, 0.0, "fast")]
    for kk, f, kind in variants:
        ad = AdaptiveSettings(target_error=target * f, **(FAST if kind == "fast" else {}))
        row, out = adaptive_run(scene, SamplingSettings(subpasses=kk, samples=n), ad, ref)
        row["factor"], row["settings"] = f, kind
        runs.append(row)
        outs[(kk, f, kind)] = out
        print(f"[{name}] adaptive{' (fast)' if kind == 'fast' else ''} K_max={kk} E = {ad.target_error:.4g}: {row['seconds']:.2f} s, "
              f"RMSE {row['rmse']:.5g} (compressed {row['rmse_compressed']:.5g}), "
              f"work {row['work_fraction'] * kk / k:.2f} of uniform K={k}", flush=True)
    t_after, _ = time_uniform(scene, at_k)
    t_uniform = 0.5 * (t_before + t_after)
    # The headline uses the default settings only; the fast run is reported beside it.
    best, interp = equal_error(target, target_c, [r for r in runs if r["settings"] == "default"])
    repeats = None
    if best is not None:
        # Re-time the pair, interleaved, and use the medians.
        chosen = AdaptiveSettings(target_error=best["target_error"])
        s_best = SamplingSettings(subpasses=best["k_max"], samples=n)
        ts_u, ts_a = [t_before, t_after], [best["seconds"]]
        for _ in range(REPEATS - 1):
            ts_a.append(adaptive_run(scene, s_best, chosen, ref)[0]["seconds"])
            ts_u.append(time_uniform(scene, at_k)[0])
        repeats = {"uniform_seconds": [round(t, 4) for t in ts_u], "adaptive_seconds": ts_a}
        t_uniform = float(np.median(ts_u))
        interp *= float(np.median(ts_a)) / best["seconds"]
        best = {**best, "seconds": float(np.median(ts_a))}
    result = {
        "resolution": list(res), "samples_per_subpass": n, "reference": {"subpasses": n_ref, "samples": n_ref_samples,
                                                                         "seconds": round(ref_s, 2)},
        "uniform_curve": curve, "uniform_k": k, "uniform_seconds": [round(t_before, 4), round(t_after, 4)],
        "uniform_rmse": target, "uniform_rmse_compressed": target_c, "tolerance": TOLERANCE, "adaptive": runs,
        "repeats": repeats,
    }
    if best is None:
        result["equal_error"] = None
        print(f"[{name}] no adaptive run reached RMSE {target:.5g}", flush=True)
    else:
        out = outs[(best["k_max"], best["factor"], best["settings"])]
        write_count_map(out_dir / f"{name}_subpasses.png", out.subpass_counts, best["k_max"])
        result["equal_error"] = {
            "rmse_target": target, "adaptive_rmse": best["rmse"], "adaptive_rmse_compressed": best["rmse_compressed"],
            "adaptive_seconds": best["seconds"],
            "adaptive_target_error": best["target_error"], "adaptive_settings": best["settings"],
            "interpolated_seconds": round(interp, 4),
            "speedup": round(t_uniform / best["seconds"], 3), "speedup_interpolated": round(t_uniform / interp, 3),
            "adaptive_k_max": best["k_max"], "work_ratio": round(k / (best["work_fraction"] * best["k_max"]), 3),
        }
        e = result["equal_error"]
        print(f"[{name}] equal RMSE (medians of {REPEATS}): uniform {t_uniform:.2f} s, adaptive {best['seconds']:.2f} s "
              f"-> {e['speedup']:.2f}x (interpolated {e['speedup_interpolated']:.2f}x, work {e['work_ratio']:.2f}x)",
              flush=True)
    return result


def bench_strategies(args):
    (w, h), n, *_ = SCENES["flat_and_detail"]
    scene = open_scene("flat_and_detail", (round(w * args.scale), round(h * args.scale)))
    s = SamplingSettings(subpasses=args.subpasses, samples=n)
    rows = {m: {"seconds": []} for m in ("regions", "bbox", "auto")}
    t_u, u = time_uniform(scene, s)
    uniform_s = [t_u]
    for _ in range(REPEATS):
        for merge in rows:
            t = time.perf_counter()
            out = jobs.render_frame("shift", scene, s, adaptive=AdaptiveSettings(target_error=0.0, merge=merge))
            rows[merge]["seconds"].append(round(time.perf_counter() - t, 4))
            meta = out.metadata["adaptive"]
            rows[merge].update({"renders": meta["renders"], "rendered_pixel_fraction": meta["rendered_pixel_fraction"],
                                "identical_to_uniform": bool(np.array_equal(out.pixels, u.pixels))})
        uniform_s.append(time_uniform(scene, s)[0])
    for merge, row in rows.items():
        row["median_seconds"] = float(np.median(row["seconds"]))
        print(f"[strategies] {merge}: {row['median_seconds']:.2f} s (median of {REPEATS}), {row['renders']} renders, "
              f"{row['rendered_pixel_fraction']:.2f} of the pixels", flush=True)
    return {"uniform_seconds": [round(t, 4) for t in uniform_s], "uniform_median_seconds": float(np.median(uniform_s)),
            "target_error": 0.0, **rows}


def bench_seeds(args, seeds=range(5)):
    """How much the schedule depends on the pattern's seed: flat_and_detail at both sizes, target
    0, one adaptive render per seed (work only; each is checked against that seed's uniform
    render, which target 0 must equal)."""
    rows = {}
    for name in ("flat_and_detail", "flat_and_detail@1280"):
        (w, h), n, *_ = SCENES[name]
        scene = open_scene(name, (round(w * args.scale), round(h * args.scale)))
        per_seed = []
        for seed in seeds:
            s = SamplingSettings(subpasses=args.subpasses, samples=n, seed=seed)
            with jobs.make_job("shift", scene, s, adaptive=AdaptiveSettings(target_error=0.0)) as job:
                out = jobs.run_blocking(job)
            u = jobs.render_frame("shift", scene, s)
            meta = out.metadata["adaptive"]
            per_seed.append({"seed": seed, "work_fraction": meta["work_fraction"],
                             "patience": job.planner.sampler.retirement.patience_now(),
                             "woke_after": job.planner.sampler.retirement.woke_after,
                             "woke_near_after": job.planner.sampler.retirement.woke_near_after,
                             "identical_to_uniform": bool(np.array_equal(out.pixels, u.pixels))})
        rows[name] = per_seed
        works = [r["work_fraction"] for r in per_seed]
        print(f"[seeds] {name}: work {min(works):.3f}-{max(works):.3f} of uniform over seeds {list(seeds)}, "
              f"identical to uniform: {all(r['identical_to_uniform'] for r in per_seed)}", flush=True)
    return rows


def bench_probe(args):
    (w, h), *_ = SCENES["flat_and_detail"]
    scene = open_scene("flat_and_detail", (round(w * args.scale), round(h * args.scale)))
    s = SamplingSettings(subpasses=args.subpasses, samples=4)
    t_off, off = time_uniform(scene, s)
    t = time.perf_counter()
    on = jobs.render_frame("shift", scene, s, noise_probe=True)
    t_on = time.perf_counter() - t
    print(f"[probe] N = 4 requested: {t_off:.2f} s without the probe, {t_on:.2f} s with it ({on.notes})", flush=True)
    return {"requested_samples": 4, "seconds_without": round(t_off, 4), "seconds_with": round(t_on, 4),
            "notes": on.notes, "max_abs_difference": float(np.abs(on.pixels - off.pixels).max())}


def bench_refilter(cache):
    """Render 1080p K = 16 into a fresh cache (a shared one could hold it from an earlier run,
    and then the "render" would be a cache load), then re-filter it with three filters."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="cs_refilter_") as fresh:
        return _bench_refilter(fresh)


def _bench_refilter(cache):
    scene = open_scene("checker_horizon", (1920, 1080))
    s = SamplingSettings(subpasses=16, samples=1)
    t = time.perf_counter()
    first = jobs.render_frame("shift", scene, s, cache_dir=cache)
    render_s = time.perf_counter() - t
    if first.rendered != s.subpasses:
        raise RuntimeError(f"the 1080p render rendered {first.rendered} of {s.subpasses} subpasses")
    rows = {"render_seconds": round(render_s, 3), "rendered": first.rendered}
    for f in ("mitchell", "lanczos", "gaussian"):
        t = time.perf_counter()
        out = jobs.render_frame("shift", scene, SamplingSettings(subpasses=16, samples=1, filter=f), cache_dir=cache,
                                 refilter_only=True)
        rows[f] = {"seconds": round(time.perf_counter() - t, 3),
                   "reconstruct": round(out.timings["reconstruct"], 3), "cache_read": round(out.timings["cache"], 3)}
        print(f"[refilter 1080p K=16] {f}: {rows[f]['seconds']:.2f} s (render was {render_s:.1f} s)", flush=True)
    return rows


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results)
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.8 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        r = results[name]
        c = r["uniform_curve"]
        ax.loglog([p["seconds"] for p in c], [p["rmse"] for p in c], "-o", ms=3, label="uniform (k = 1..)")
        a = sorted(r["adaptive"], key=lambda x: x["seconds"])
        ax.loglog([p["seconds"] for p in a], [p["rmse"] for p in a], "-s", ms=4, label="adaptive (target sweep)")
        ax.axhline(r["uniform_rmse"], color="grey", lw=0.8, ls="--", label=f"uniform K={r['uniform_k']} RMSE")
        e = r.get("equal_error")
        title = name
        if e:
            title += f": {e['speedup']:.2f}x at equal RMSE"
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("seconds")
        ax.set_ylabel("RMSE (linear RGB)")
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def markdown(report) -> str:
    lines = ["# Adaptive vs uniform at equal RMSE", "",
             f"Uniform K = {report['args']['subpasses']}; adaptive K_max = {report['args']['subpasses']} or "
             f"{report['args']['max_subpasses']}, targets 0, 0.5, 1, 2 x the uniform RMSE; the cheapest adaptive "
             f"run whose RMSE (linear and compressed) is within {TOLERANCE:.0%} of the uniform one counts.  "
             f"Times are wall-clock seconds on this machine, medians of {REPEATS} interleaved runs of the pair.", "",
             "| scene | size | N | uniform s | uniform RMSE | adaptive s | adaptive RMSE | run | speedup | interpolated | work ratio |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in report["scenes"].items():
        e = r["equal_error"]
        u = (float(np.median(r["repeats"]["uniform_seconds"])) if r.get("repeats")
             else sum(r["uniform_seconds"]) / 2)
        if e is None:
            lines.append(f"| {name} | {r['resolution'][0]}x{r['resolution'][1]} | {r['samples_per_subpass']} | {u:.2f} | "
                         f"{r['uniform_rmse']:.4g} | - | - | - | not reached | - | - |")
            continue
        lines.append(f"| {name} | {r['resolution'][0]}x{r['resolution'][1]} | {r['samples_per_subpass']} | {u:.2f} | "
                     f"{r['uniform_rmse']:.4g} | {e['adaptive_seconds']:.2f} | {e['adaptive_rmse']:.4g} | "
                     f"{e['adaptive_settings']} K={e['adaptive_k_max']} E={e['adaptive_target_error']:.3g} | "
                     f"{e['speedup']:.2f}x | {e['speedup_interpolated']:.2f}x | {e['work_ratio']:.2f}x |")
        fast = next((a for a in r["adaptive"] if a.get("settings") == "fast"), None)
        if fast is not None:
            u_rmse = r["uniform_rmse"]
            lines.append(f"| {name} (fast patience, target 0) | | | | | {fast['seconds']:.2f} | {fast['rmse']:.4g} "
                         f"({fast['rmse'] / u_rmse - 1:+.1%}) | fast K={fast['k_max']} E=0 | "
                         f"{u / fast['seconds']:.2f}x (single run) | | {r['uniform_k'] / (fast['work_fraction'] * fast['k_max']):.2f}x |")
    if "strategies" in report:
        s = report["strategies"]
        lines += ["", "## Render borders (flat_and_detail, target 0, K = 16)", "",
                  f"uniform: median {s['uniform_median_seconds']:.2f} s", "",
                  "| strategy | median seconds | renders | pixels rendered | = uniform |", "|---|---|---|---|---|"]
        for m in ("regions", "bbox", "auto"):
            lines.append(f"| {m} | {s[m]['median_seconds']:.2f} | {s[m]['renders']} | {s[m]['rendered_pixel_fraction']:.2f} | "
                         f"{s[m]['identical_to_uniform']} |")
    if "seeds" in report:
        lines += ["", "## Pattern seeds (target 0, K = 16: the schedule, and equality with that seed's uniform render)", "",
                  "| scene | seed | work | patience | woke after (away / beside detail) | = uniform |", "|---|---|---|---|---|---|"]
        for name, rows in report["seeds"].items():
            for r in rows:
                lines.append(f"| {name} | {r['seed']} | {r['work_fraction']:.3f} | {r['patience']} | "
                             f"{r['woke_after']} / {r['woke_near_after']} | {r['identical_to_uniform']} |")
    if "probe" in report:
        p = report["probe"]
        lines += ["", f"Noise probe (flat_and_detail, N = 4 asked): {p['seconds_without']:.2f} s without, "
                      f"{p['seconds_with']:.2f} s with; {p['notes']}"]
    if "refilter_1080p" in report:
        f = report["refilter_1080p"]
        lines += ["", f"Re-filter 1920x1080, K = 16 (render {f['render_seconds']:.1f} s): " + ", ".join(
            f"{k} {v['seconds']:.2f} s" for k, v in f.items() if isinstance(v, dict))]
    return "\n".join(lines) + "\n"


def _bracket(runs, key, target, limit):
    """The next threshold of a sweep, or none: half the smallest while no run reaches ``target``,
    twice the largest while every run does (the cheapest run must have a dearer-to-cheaper
    neighbour that misses, or the time to the target is only an upper bound)."""
    if len(runs) >= limit:
        return []
    if all(r["rmse_c"] > target for r in runs):
        return [min(r[key] for r in runs) / 2]
    if all(r["rmse_c"] <= target for r in runs):
        return [max(r[key] for r in runs) * 2]
    return []


def time_to(target, points):
    """Seconds to reach error ``target`` along ``points`` [(seconds, error)]: the cheapest point at
    or below it, log-log interpolated with the next cheaper point above it; None when none gets there."""
    pts = sorted(points)
    ok = [p for p in pts if p[1] <= target]
    if not ok:
        return None
    best = ok[0]
    above = [p for p in pts if p[0] < best[0] and p[1] > target]
    if not above or best[1] <= 0:
        return best[0]
    lo = above[-1]
    a = (math.log(target) - math.log(lo[1])) / (math.log(best[1]) - math.log(lo[1]))
    return math.exp(math.log(lo[0]) + a * (math.log(best[0]) - math.log(lo[0])))


def tile_estimates(images, settings, ref, tile_size=16):
    """Per tile of the uniform render made of ``images`` (its subpasses in order): the halves'
    estimated RMS error (``ErrorEstimate``, as the absolute target reads it) and the RMSE
    measured against ``ref``.  Returns (estimated, measured) over the tiles."""
    from addon.core.adaptive import filter_reach, pixel_kernel
    from addon.core.adaptive.estimate import ErrorEstimate
    from addon.core.adaptive.tiles import TileGrid

    h, w = images[0].shape[:2]
    f = settings.make_filter()
    reach = filter_reach(f.radius)
    grid = TileGrid(h, w, tile_size)
    est = ErrorEstimate(grid, AdaptiveSettings(target_error=1.0, tile_size=tile_size), reach, pixel_kernel(f, reach))
    acc = Accumulator(h, w, 4, f, alpha_channel=3)
    offsets = settings.offsets()
    for k, img in enumerate(images):
        est.stats.update(0, 0, img, np.ones((h, w), bool), k + 1)
        acc.add(img, tuple(offsets[k]))
    n = len(images)
    estimated = est.tile_errors(np.ones(grid.shape, bool), np.full(grid.shape, n), np.full(grid.shape, np.inf), 0)
    sq = ((acc.result()[..., :3].astype(np.float64) - ref[..., :3]) ** 2).mean(axis=-1)
    measured = np.sqrt(grid.reduce_sum(sq) / grid.pixels)
    return estimated.ravel(), measured.ravel()


def oracle_speedup(images, ref, tile_size=16, k_max_factor=None):
    """The most any tile-by-tile allocation of subpasses can gain over uniform at equal RMSE of
    x / (1 + x), knowing each tile's true noise: with v_t a tile's mean per-pixel variance of one
    subpass (the spread of the subpass images, weighted by the metric's slope 1 / (1 + x)^2 at
    the reference), uniform costs mean(v) / MSE and the best allocation (n_t in proportion to
    sqrt(v_t)) (mean sqrt(v))^2 / MSE, so the bound is mean(v) / (mean sqrt(v))^2.  The
    reconstruction filter scales every pixel's variance alike, so it cancels."""
    stack = np.stack([img[..., :3] for img in images]).astype(np.float64)
    slope = 1.0 / (1.0 + np.maximum(ref[..., :3].astype(np.float64), 0.0)) ** 2
    var = (stack.var(axis=0, ddof=1) * slope ** 2).mean(axis=-1)
    h, w = var.shape
    th, tw = -(-h // tile_size), -(-w // tile_size)
    padded = np.full((th * tile_size, tw * tile_size), np.nan)
    padded[:h, :w] = var
    v = np.nanmean(padded.reshape(th, tile_size, tw, tile_size), axis=(1, 3)).ravel()
    return float(v.mean() / np.sqrt(v).mean() ** 2)


def estimate_row(name, images, settings, ref, ref_spp):
    bound = oracle_speedup(images, ref)
    print(f"[{name}] the most a tile allocation could gain over uniform at equal RMSE_c: {bound:.3f}x", flush=True)
    est, meas = tile_estimates(images, settings, ref)
    # The reference's own noise adds ref_spp-th of the tested variance to every measurement.
    spp = settings.subpasses * settings.samples
    meas_clean = meas * math.sqrt(max(0.0, 1.0 - spp / ref_spp))
    lit = (est > 0) & (meas_clean > 0)
    ratio = float(np.sqrt((est ** 2).mean() / (meas_clean ** 2).mean()))
    corr = float(np.corrcoef(np.log(est[lit]), np.log(meas_clean[lit]))[0, 1]) if lit.sum() > 2 else None
    print(f"[{name}] estimate / measured RMS error over the tiles: {ratio:.3f}, log correlation {corr}", flush=True)
    return {"oracle_speedup_bound": round(bound, 4),
            "ratio_rms": round(ratio, 4), "log_correlation": None if corr is None else round(corr, 4),
            "estimated": [round(float(v), 6) for v in est], "measured": [round(float(v), 6) for v in meas_clean]}


def plot_estimates(rows, path):
    plt = pyplot()
    fig, axes = plt.subplots(1, len(rows), figsize=(4 * len(rows), 4), squeeze=False)
    for ax, (name, r) in zip(axes[0], rows.items()):
        e = r["estimate"]
        est, meas = np.array(e["estimated"]), np.array(e["measured"])
        ok = (est > 0) & (meas > 0)
        ax.loglog(meas[ok], est[ok], ".", ms=4)
        lo, hi = min(meas[ok].min(), est[ok].min()), max(meas[ok].max(), est[ok].max())
        ax.plot([lo, hi], [lo, hi], "k-", lw=0.5)
        ax.set_title(f"{name}: ratio {e['ratio_rms']:.2f}, corr {e['log_correlation']:.2f}", fontsize=9)
        ax.set_xlabel("measured tile RMSE"), ax.set_ylabel("estimated tile RMS error")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def bench_path_traced(name, args, out_dir):
    """Issue 19's table for one scene: time to the uniform render's error, four ways."""
    from kit import native

    res = tuple(max(8, round(v * args.scale)) for v in PT_SCENES[name])
    scene = open_scene(name, res)
    bh = dict(filter="blackman-harris", radius=1.5)
    print(f"[{name}] {res[0]}x{res[1]}: reference ({PT_REF} x {PT_N})", flush=True)
    with cycles_seed(scene, REFERENCE_SEED_OFFSET):
        ref = jobs.render_frame("shift", scene, SamplingSettings(pattern="jittered", subpasses=PT_REF,
                                                                 samples=PT_N, seed=1, **bh)).pixels
    err = rmse_compressed  # x / (1 + x): the interior's LEDs are thousands of times the walls
    row = {"resolution": list(res), "K": PT_K, "N": PT_N, "reference_spp": PT_REF * PT_N}
    uni = SamplingSettings(subpasses=PT_K, samples=PT_N, **bh)
    jobs.render_frame("shift", scene, SamplingSettings(subpasses=1, samples=1, **bh))  # warm-up
    t_u, u_out = time_uniform(scene, uni)
    images = []
    jobs.render_frame("shift", scene, uni, on_subpass=lambda k, img: images.append(img.copy()))
    row["estimate"] = estimate_row(name, images, uni, ref, PT_REF * PT_N)
    del images
    if args.estimate_only:
        return row
    target = err(u_out.pixels, ref)
    row["uniform"] = {"seconds": round(t_u, 3), "rmse_c": target, "rmse": rmse(u_out.pixels, ref)}
    print(f"[{name}] uniform K={PT_K} N={PT_N}: {t_u:.2f} s, RMSE_c {target:.5g}", flush=True)
    # Cycles' own adaptive sampling inside each subpass (settings.adaptive_sampling): the scene's
    # threshold, automatic minimum (64 samples at 0.01) - more than a subpass's N.
    t_in, in_out = time_uniform(scene, SamplingSettings(subpasses=PT_K, samples=PT_N, adaptive_sampling=True, **bh))
    row["uniform_cycles_adaptive_inside"] = {
        "seconds": round(t_in, 3), "rmse_c": err(in_out.pixels, ref),
        "identical_to_uniform": bool(np.array_equal(in_out.pixels, u_out.pixels)),
        "scene_threshold": scene.cycles.adaptive_threshold, "scene_min_samples": scene.cycles.adaptive_min_samples}
    ours, best_out = [], None
    k_max = PT_MAX * PT_K
    sweep = list(PT_THRESHOLDS)
    while sweep:
        t = sweep.pop(0)
        ad = AdaptiveSettings(noise_threshold=t)
        start = time.perf_counter()
        out = jobs.render_frame("shift", scene, SamplingSettings(subpasses=k_max, samples=PT_N, **bh), adaptive=ad)
        sec = time.perf_counter() - start
        meta = out.metadata["adaptive"]
        r = {"threshold": t, "k_max": k_max, "seconds": round(sec, 3), "rmse_c": err(out.pixels, ref),
             "work_vs_uniform_k": round(meta["work_fraction"] * PT_MAX, 4), "mean_subpasses": meta["mean_subpasses"],
             "max_subpasses_got": meta["max_subpasses_got"], "renders": meta["renders"]}
        ours.append(r)
        if r["rmse_c"] <= target and (best_out is None or sec < best_out[0]):
            best_out = (sec, out, t)
        print(f"[{name}] ours T={t}: {sec:.2f} s, RMSE_c {r['rmse_c']:.5g}, mean subpasses {r['mean_subpasses']}, "
              f"{r['renders']} renders", flush=True)
        if not sweep:
            sweep = _bracket(ours, "threshold", target, len(PT_THRESHOLDS) + PT_HALVINGS)
    if best_out is None:  # nothing reached the target: map the most accurate run
        best_out = (None, out, PT_THRESHOLDS[0])
    write_count_map(out_dir / f"{name}_subpasses.png", best_out[1].subpass_counts, k_max)
    row["ours"] = ours
    row["ours_map_threshold"] = best_out[2]
    # Native Cycles' own converged image (4x the uniform samples, another seed): how far the two
    # references differ is the bias between the pipelines, not noise (filter, frame edges).
    with cycles_seed(scene, REFERENCE_SEED_OFFSET):
        nref = native.render(scene, "BLACKMAN_HARRIS", 1.5, PT_REF * PT_N).pixels
    row["references_rmse_c"] = err(nref, ref)
    print(f"[{name}] native reference vs ours: RMSE_c {row['references_rmse_c']:.5g}", flush=True)
    # Both native sweeps go on, as ours does, until the uniform error is reached: doubling the
    # samples (adaptive off); halving the threshold until a run reaches it and doubling it until
    # one misses it (adaptive on, at most PT_MAX x the uniform samples, as ours).
    off, sweep = [], list(PT_NATIVE_SAMPLES)
    while sweep:
        spp = sweep.pop(0)
        n = native.render(scene, "BLACKMAN_HARRIS", 1.5, spp)
        off.append({"samples": spp, "seconds": round(n.seconds + n.io_seconds, 3), "rmse_c": err(n.pixels, ref),
                    "rmse_c_native_ref": err(n.pixels, nref)})
        print(f"[{name}] native {spp} spp: {off[-1]['seconds']:.2f} s, RMSE_c {off[-1]['rmse_c']:.5g} "
              f"(own ref {off[-1]['rmse_c_native_ref']:.5g})", flush=True)
        if not sweep and all(r["rmse_c"] > target for r in off) and len(off) < len(PT_NATIVE_SAMPLES) + PT_HALVINGS:
            sweep.append(2 * max(r["samples"] for r in off))  # more samples until one gets there
    on, sweep = [], list(PT_NATIVE_THRESHOLDS)
    max_spp = PT_MAX * PT_K * PT_N
    while sweep:
        t = sweep.pop(0)
        n = native.render(scene, "BLACKMAN_HARRIS", 1.5, max_spp, adaptive_threshold=t)
        on.append({"threshold": t, "max_samples": max_spp, "seconds": round(n.seconds + n.io_seconds, 3),
                   "rmse_c": err(n.pixels, ref), "rmse_c_native_ref": err(n.pixels, nref)})
        print(f"[{name}] native adaptive T={t}: {on[-1]['seconds']:.2f} s, RMSE_c {on[-1]['rmse_c']:.5g} "
              f"(own ref {on[-1]['rmse_c_native_ref']:.5g})", flush=True)
        if not sweep:
            sweep = _bracket(on, "threshold", target, len(PT_NATIVE_THRESHOLDS) + PT_HALVINGS)
    row["native_off"], row["native_adaptive"] = off, on
    tt = {"uniform": t_u,
          "ours": time_to(target, [(r["seconds"], r["rmse_c"]) for r in ours]),
          "native_off": time_to(target, [(r["seconds"], r["rmse_c"]) for r in off]),
          "native_adaptive": time_to(target, [(r["seconds"], r["rmse_c"]) for r in on]),
          # The same against native's own reference (its bias towards ours taken out).
          "native_off_own_ref": time_to(target, [(r["seconds"], r["rmse_c_native_ref"]) for r in off]),
          "native_adaptive_own_ref": time_to(target, [(r["seconds"], r["rmse_c_native_ref"]) for r in on])}
    row["time_to_uniform_error"] = {k: None if v is None else round(v, 3) for k, v in tt.items()}
    row["speedup_vs_uniform"] = {k: None if v is None else round(t_u / v, 3) for k, v in tt.items()}
    print(f"[{name}] time to the uniform error: {row['time_to_uniform_error']}", flush=True)
    return row


def plot_path_traced(rows, path):
    plt = pyplot()
    fig, axes = plt.subplots(1, len(rows), figsize=(5 * len(rows), 4), squeeze=False)
    for ax, (name, r) in zip(axes[0], rows.items()):
        ax.plot([r["uniform"]["seconds"]], [r["uniform"]["rmse_c"]], "ks", label=f"uniform K={r['K']}")
        for key, label, style in (("ours", "ours (noise threshold)", "o-"), ("native_off", "native, adaptive off", "^-"),
                                  ("native_adaptive", "native adaptive", "v-")):
            pts = sorted((p["seconds"], p["rmse_c"]) for p in r[key])
            ax.plot([p[0] for p in pts], [p[1] for p in pts], style, label=label)
        ax.axhline(r["uniform"]["rmse_c"], color="grey", lw=0.5)
        ax.set_xscale("log"), ax.set_yscale("log")
        ax.set_title(name), ax.set_xlabel("seconds"), ax.set_ylabel("RMSE of x/(1+x)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def markdown_path_traced(rows) -> str:
    lines = ["Seconds to the uniform render's RMSE (x/(1+x)) against our reference, speed-up over uniform in "
             "brackets; native also against its own reference (/).",
             "",
             "| scene | uniform s | ours s (x) | native off s (x) / own ref | native adaptive s (x) / own ref | "
             "references differ | Cycles adaptive inside subpasses |",
             "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        t, sp = r["time_to_uniform_error"], r["speedup_vs_uniform"]

        def cell(k):
            return "not reached" if t[k] is None else f"{t[k]:.2f} ({sp[k]:.2f}x)"
        inside = r["uniform_cycles_adaptive_inside"]
        lines.append(f"| {name} {r['resolution'][0]}x{r['resolution'][1]} | {t['uniform']:.2f} | {cell('ours')} | "
                     f"{cell('native_off')} / {cell('native_off_own_ref')} | {cell('native_adaptive')} / "
                     f"{cell('native_adaptive_own_ref')} | {r['references_rmse_c']:.4g} | {inside['seconds']:.2f} s, "
                     f"{'identical' if inside['identical_to_uniform'] else 'differs'} |")
    return "\n".join(lines) + "\n"


def main_path_traced(args) -> int:
    out = Path(args.out) / "path_traced"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    names = args.names
    report = {"blender": bpy.app.version_string, "scenes": {}}
    partial = out / ("estimates.json" if args.estimate_only else "results.json")
    for name in names:
        report["scenes"][name] = bench_path_traced(name, args, out)
        partial.write_text(json.dumps(report, indent=1))
    report["total_seconds"] = round(time.perf_counter() - t0, 1)
    plot_estimates(report["scenes"], out / "estimates.png")
    if args.estimate_only:
        (out / "estimates.json").write_text(json.dumps(report, indent=1))
        print(f"wrote {out / 'estimates.json'}, estimates.png ({report['total_seconds']:.0f} s)")
        return 0
    (out / "results.json").write_text(json.dumps(report, indent=1))
    (out / "results.md").write_text(markdown_path_traced(report["scenes"]))
    plot_path_traced(report["scenes"], out / "curves.png")
    print(markdown_path_traced(report["scenes"]))
    print(f"wrote {out / 'results.json'}, results.md, curves.png ({report['total_seconds']:.0f} s)")
    return 0


def main_budget(args) -> int:
    from kit import budget_bench, native

    out = Path(args.out) / "budget"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report = {"blender": bpy.app.version_string, "scale": args.scale, "scenes": {}}
    for name in args.names:
        res = tuple(max(8, round(v * args.scale)) for v in PT_SCENES[name])
        print(f"[{name}] {res[0]}x{res[1]}", flush=True)
        row = budget_bench.bench_scene(name, open_scene(name, res), args.subpasses, PT_N, time_to, _bracket, out, native)
        report["scenes"][name] = {"resolution": list(res), **row}
        (out / "results.json").write_text(json.dumps(report, indent=1))
    report["total_seconds"] = round(time.perf_counter() - t0, 1)
    (out / "results.json").write_text(json.dumps(report, indent=1))
    (out / "results.md").write_text(budget_bench.markdown(report["scenes"]))
    print(budget_bench.markdown(report["scenes"]))
    print(f"wrote {out / 'results.json'}, results.md, <scene>_budget.png ({report['total_seconds']:.0f} s)")
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.budget:
        return main_budget(args)
    if args.path_traced:
        return main_path_traced(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = out / "cache"
    t0 = time.perf_counter()
    report = {"args": {"subpasses": args.subpasses, "max_subpasses": args.max_subpasses, "scale": args.scale},
              "blender": bpy.app.version_string, "scenes": {}}
    for name in args.names:
        report["scenes"][name] = bench_scene(name, args, cache, out)
        (out / "results.json").write_text(json.dumps(report, indent=1))
    if not args.no_strategies:
        report["strategies"] = bench_strategies(args)
        report["probe"] = bench_probe(args)
        report["seeds"] = bench_seeds(args)
    if not args.no_refilter:
        report["refilter_1080p"] = bench_refilter(cache / "refilter")
    report["total_seconds"] = round(time.perf_counter() - t0, 1)
    (out / "results.json").write_text(json.dumps(report, indent=1))
    (out / "results.md").write_text(markdown(report))
    plot(report["scenes"], out / "curves.png")
    print(markdown(report))
    print(f"wrote {out / 'results.json'}, results.md, curves.png ({report['total_seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
