"""The budget mode's benchmark (``bench_adaptive.py --budget``): time to the uniform render's
error, against uniform and Cycles' adaptive sampling, with each scene's oracle bounds.

Per scene, in one run: a reference (jittered, another Cycles seed); one uniform render of
2 K subpasses whose every prefix gives the uniform time-to-error curve (its K-subpass error is
the target); budgets swept (B = K/2, 3K/4, K, each with at most 4 B subpasses a pixel, halved
or doubled until the target is bracketed); Cycles' adaptive sampling swept by threshold at
4x the uniform samples at most.  Seconds are in-process render calls (the scene open and the
process start are the same for every method): each budget run is timed ``rounds`` times, each
time beside a plain uniform render of K subpasses, and the medians are compared (the machine is
shared).  Errors are RMSE of x / (1 + x).

Two oracle bounds on the speed-up of any tile allocation at equal RMSE:
- "variance": issue 19's, from the spread of the K subpass images per 16x16 tile
  (``bench_adaptive.oracle_speedup``).  A point-sampled subpass at an emitter's edge swings with
  its offset, which the reconstruction averages out, so this counts offset-dependence as noise.
- "measured": each tile's own error curve, MSE_t(n) of the n-subpass reconstruction against the
  reference at n = K/4 .. 2K, fitted as a_t / n + b_t (b_t: the reference's noise and the bias);
  the best allocation of sum p_t n_t gains sum p a / (sum p sqrt(a))^2 over uniform.
"""
from __future__ import annotations

import math
import time

import numpy as np

from addon.blender import jobs
from addon.blender.jobs.adaptive_job import count_display_colours
from addon.core.adaptive import BUDGET_MAX_FACTOR, AdaptiveSettings
from addon.core.reconstruct import Accumulator
from addon.core.settings import SamplingSettings
from kit.metrics import rmse_compressed
from kit.plots import pyplot
from kit.seeds import REFERENCE_SEED_OFFSET, cycles_seed

TILE = 16


def compress(x):
    x = np.maximum(np.asarray(x[..., :3], np.float64), 0.0)
    return x / (1.0 + x)


def tile_mean(a, tile=TILE):
    h, w = a.shape
    th, tw = -(-h // tile), -(-w // tile)
    p = np.full((th * tile, tw * tile), np.nan)
    p[:h, :w] = a
    r = p.reshape(th, tile, tw, tile)
    return np.nanmean(r, axis=(1, 3)).ravel(), np.sum(~np.isnan(r), axis=(1, 3)).ravel()


def measured_oracle(images, offsets, filt, ref, ns):
    """(bound, a_t per tile): the best tile allocation's gain from each tile's fitted error curve."""
    acc = Accumulator(*images[0].shape, filt, alpha_channel=3)
    rows = {}
    cref = compress(ref)
    for k, img in enumerate(images):
        acc.add(img, tuple(offsets[k]))
        if k + 1 in ns:
            rows[k + 1] = tile_mean(((compress(acc.result()) - cref) ** 2).mean(axis=-1))[0]
    n = np.array(sorted(rows), float)
    m = np.stack([rows[int(v)] for v in n])  # (len(n), tiles)
    x = np.stack([1.0 / n, np.ones_like(n)], axis=1)
    coef, *_ = np.linalg.lstsq(x, m, rcond=None)
    a = np.maximum(coef[0], 1e-30)
    p = tile_mean(np.ones(images[0].shape[:2]))[1].astype(float)
    return float((p * a).sum() * p.sum() / (p * np.sqrt(a)).sum() ** 2), a


def uniform_curve(scene, settings, ref):
    times, images = [], []
    t0 = time.perf_counter()
    jobs.render_frame("shift", scene, settings, progress=lambda p: times.append(p.elapsed),
                      on_subpass=lambda k, img: images.append(img.copy()))
    setup = time.perf_counter() - t0 - times[-1]
    acc = Accumulator(*images[0].shape, settings.make_filter(), alpha_channel=3)
    curve = []
    for k, img in enumerate(images):
        acc.add(img, tuple(settings.offsets()[k]))
        curve.append({"k": k + 1, "seconds": round(times[k] + setup, 4), "rmse_c": rmse_compressed(acc.result(), ref)})
    return curve, images


def _next_budget(runs, target, limit):
    if len(runs) >= limit:
        return []
    if all(r["rmse_c"] > target for r in runs):
        return [max(r["budget"] for r in runs) * 1.5]
    if all(r["rmse_c"] <= target for r in runs):
        return [max(2.0, min(r["budget"] for r in runs) / 1.5)]
    return []


def bench_scene(name, scene, k, n, time_to, bracket, out_dir, native, rounds=3):
    bh = dict(filter="blackman-harris", radius=1.5)
    with cycles_seed(scene, REFERENCE_SEED_OFFSET):
        ref = jobs.render_frame("shift", scene, SamplingSettings(pattern="jittered", subpasses=4 * k, samples=n,
                                                                 seed=1, **bh)).pixels
    jobs.render_frame("shift", scene, SamplingSettings(subpasses=1, samples=1, **bh))  # warm-up
    uni = SamplingSettings(subpasses=2 * k, samples=n, **bh)
    curve, images = uniform_curve(scene, uni, ref)
    target = curve[k - 1]["rmse_c"]
    # The uniform time: a plain render of K subpasses, timed as ours are (the curve's render
    # also copies every subpass out, and its prefixes only give the shape of the curve); timed
    # again beside every budget run below, and the median taken: the machine is shared.
    uniform_times = []

    def time_uniform():
        t = time.perf_counter()
        plain = jobs.render_frame("shift", scene, SamplingSettings(subpasses=k, samples=n, **bh))
        uniform_times.append(time.perf_counter() - t)
        assert rmse_compressed(plain.pixels, ref) == target  # the same samples as the curve's K-th prefix

    time_uniform()
    from bench_adaptive import oracle_speedup

    row = {"K": k, "N": n, "target_rmse_c": target,
           "oracle_variance": round(oracle_speedup(images[:k], ref), 4)}
    row["oracle_measured"], a = measured_oracle(images, uni.offsets(), uni.make_filter(), ref,
                                                {k // 4, k // 2, k, 2 * k})
    row["oracle_measured"] = round(row["oracle_measured"], 4)
    row["uniform_curve"] = curve
    del images
    print(f"[{name}] uniform K={k}: {uniform_times[0]:.2f} s to RMSE_c {target:.5g}; oracle bounds: variance "
          f"{row['oracle_variance']:.3f}x, measured error curves {row['oracle_measured']:.3f}x", flush=True)
    ours, sweep, best = [], [k / 2, 3 * k / 4, float(k)], None
    while sweep:
        b = sweep.pop(0)
        kmax = BUDGET_MAX_FACTOR * math.ceil(b)
        secs = []
        for _ in range(rounds):  # each beside a uniform render: the medians are compared
            time_uniform()
            t = time.perf_counter()
            out = jobs.render_frame("shift", scene, SamplingSettings(subpasses=kmax, samples=n, **bh),
                                    adaptive=AdaptiveSettings(budget=b))
            secs.append(time.perf_counter() - t)
        sec = float(np.median(secs))
        meta = out.metadata["adaptive"]
        r = {"budget": round(b, 3), "k_max": kmax, "seconds": round(sec, 3), "seconds_each": [round(v, 3) for v in secs],
             "rmse_c": rmse_compressed(out.pixels, ref),
             "mean_subpasses": meta["mean_subpasses"], "rendered_pixel_subpasses": round(
                 meta["rendered_pixel_fraction"] * kmax, 3), "renders": meta["renders"], "rounds": meta["rounds"],
             "max_subpasses_got": meta["max_subpasses_got"]}
        ours.append(r)
        print(f"[{name}] budget {b:g} (K_max {kmax}): {sec:.2f} s, RMSE_c {r['rmse_c']:.5g}, mean {r['mean_subpasses']}, "
              f"max {r['max_subpasses_got']}, {r['renders']} renders in {r['rounds']} rounds", flush=True)
        if best is None or abs(math.log(r["rmse_c"] / target)) < abs(math.log(best[0]["rmse_c"] / target)):
            best = (r, out)
        if not sweep:
            sweep = _next_budget(ours, target, 6)
    row["ours"] = ours
    write_maps(out_dir / f"{name}_budget.png", best[1], ref, best[0])
    # Cycles' adaptive sampling, at most 4x the uniform samples, thresholds halved or doubled
    # until the target is bracketed.
    on, sweep = [], [0.01, 0.02, 0.04]
    while sweep:
        t = sweep.pop(0)
        nat = native.render(scene, "BLACKMAN_HARRIS", 1.5, 4 * k * n, adaptive_threshold=t)
        on.append({"threshold": t, "seconds": round(nat.seconds + nat.io_seconds, 3),
                   "rmse_c": rmse_compressed(nat.pixels, ref)})
        print(f"[{name}] Cycles adaptive T={t}: {on[-1]['seconds']:.2f} s, RMSE_c {on[-1]['rmse_c']:.5g}", flush=True)
        if not sweep:
            sweep = bracket(on, "threshold", target, 6)
    row["cycles_adaptive"] = on
    t_uniform = float(np.median(uniform_times))
    row["uniform_seconds"] = [round(v, 3) for v in uniform_times]
    t_ours = time_to(target, [(r["seconds"], r["rmse_c"]) for r in ours])
    t_nat = time_to(target, [(r["seconds"], r["rmse_c"]) for r in on])
    row["time_to_target"] = {"uniform": t_uniform, "ours": t_ours, "cycles_adaptive": t_nat}
    row["speedup_vs_uniform"] = None if t_ours is None else round(t_uniform / t_ours, 3)
    row["cycles_adaptive_speedup_vs_uniform"] = None if t_nat is None else round(t_uniform / t_nat, 3)
    row["target_speedup"] = round(1 + 0.8 * (row["oracle_measured"] - 1), 3)
    print(f"[{name}] time to the uniform error: {row['time_to_target']}; ours {row['speedup_vs_uniform']}x "
          f"(target {row['target_speedup']}x from the measured oracle), Cycles adaptive "
          f"{row['cycles_adaptive_speedup_vs_uniform']}x", flush=True)
    return row


def write_maps(path, out, ref, run):
    """The allocation (subpasses per pixel) beside the error it left (|x/(1+x) - ref|)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    axes[0].imshow(count_display_colours(out.subpass_counts, run["k_max"]), interpolation="nearest")
    axes[0].set_title(f"subpasses a pixel (budget {run['budget']:g}: mean {run['mean_subpasses']}, "
                      f"max {run['max_subpasses_got']})", fontsize=8)
    err = np.abs(compress(out.pixels) - compress(ref)).mean(axis=-1)
    im = axes[1].imshow(err, cmap="inferno", vmax=float(np.percentile(err, 99.5)), interpolation="nearest")
    axes[1].set_title(f"|x/(1+x) - reference|, RMSE_c {run['rmse_c']:.4g}", fontsize=8)
    fig.colorbar(im, ax=axes[1], fraction=0.035)
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(rows) -> str:
    lines = ["| scene | uniform s | ours s (x) | target x | Cycles adaptive s (x) | oracle: measured / variance |",
             "|---|---|---|---|---|---|"]
    for name, r in rows.items():
        t = r["time_to_target"]

        def cell(key, sp):
            return "not reached" if t[key] is None else f"{t[key]:.2f} ({sp:.2f}x)"
        lines.append(f"| {name} | {t['uniform']:.2f} | {cell('ours', r['speedup_vs_uniform'] or 0)} | "
                     f"{r['target_speedup']:.2f} | {cell('cycles_adaptive', r['cycles_adaptive_speedup_vs_uniform'] or 0)} | "
                     f"{r['oracle_measured']:.2f} / {r['oracle_variance']:.2f} |")
    return "\n".join(lines) + "\n"
