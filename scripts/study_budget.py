"""How much of a tile allocation's gain the budget mode's estimate keeps, in work, not time.

    .venv/bin/python scripts/study_budget.py --out bench_out/budget_study

Per scene (160x120, Blackman-Harris 1.5, N = 4): 64 uniform subpasses and two references (64 x 4
jittered, two other Cycles seeds).  Each 16x16 tile's error curve MSE_t(n) of x / (1 + x) is
measured against the references (their own noise taken out) and fitted as a_t / n.  Then the
budget mode's sampler (``AdaptiveSampler`` with ``AdaptiveSettings(budget=B)``) is run over the
rendered subpasses, its rectangles cut from them, four ways: with its own estimate or with the
fitted a_t ("true"), and with a render's fixed cost of 0 or 1024 pixels.  Reported: the frame's
RMSE of x / (1 + x), the rendered pixel-subpasses a pixel, the renders, and the work gain: the
subpasses a uniform render needs for the same RMSE (interpolated on its prefixes) over the
rendered pixel-subpasses.  No time is measured, so the numbers do not depend on the machine's load.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import kit.bootstrap  # noqa: F401  the repository root on sys.path
from addon.blender import jobs  # noqa: E402
from addon.core import adaptive as ad  # noqa: E402
from addon.core.adaptive import retirement  # noqa: E402
from addon.core.reconstruct import Accumulator  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402
from bench_adaptive import open_scene  # noqa: E402
from kit.budget_bench import compress, tile_mean  # noqa: E402
from kit.seeds import REFERENCE_SEED_OFFSET, cycles_seed  # noqa: E402

K, N, RES = 64, 4, (160, 120)
BH = dict(filter="blackman-harris", radius=1.5)


def render_stack(scene):
    st = SamplingSettings(subpasses=K, samples=N, **BH)
    stack = []
    jobs.render_frame("shift", scene, st, on_subpass=lambda k, img: stack.append(img.copy()))
    refs = []
    for extra in (0, 7):
        with cycles_seed(scene, REFERENCE_SEED_OFFSET + extra):
            refs.append(jobs.render_frame("shift", scene, SamplingSettings(
                pattern="jittered", subpasses=K, samples=N, seed=1 + extra, **BH)).pixels)
    return st, np.stack(stack), refs


def study(name, st, stack, refs, budget):
    h, w = stack.shape[1:3]
    offsets, filt = st.offsets(), st.make_filter()
    ref = 0.5 * (refs[0] + refs[1])
    ref_noise = ((compress(refs[0]) - compress(refs[1])) ** 2).mean(axis=-1) / 4  # of the mean of two

    def mse_map(img):
        return ((compress(img) - compress(ref)) ** 2).mean(axis=-1) - ref_noise

    acc, prefix, tiles = Accumulator(h, w, 4, filt, alpha_channel=3), {}, {}
    for k in range(K):
        acc.add(stack[k], tuple(offsets[k]))
        if k + 1 in (4, 8, 12, 16, 20, 24, 32, 48, 64):
            m = mse_map(acc.result())
            prefix[k + 1] = float(np.sqrt(max(m.mean(), 0.0)))
            tiles[k + 1] = tile_mean(m)[0]
    ns = np.array([8, 16, 32, 64], float)
    fit = np.stack([tiles[int(n)] for n in ns])
    a_true = np.maximum((fit / ns[:, None]).sum(0) / (1 / ns ** 2).sum(), 1e-30)
    p = tile_mean(np.ones((h, w)))[1].astype(float)
    out = {"uniform_rmse_c": prefix, "oracle_measured": float((p * a_true).sum() * p.sum() / (p * np.sqrt(a_true)).sum() ** 2)}
    un = np.array(sorted(prefix), float)
    ue = np.array([prefix[int(n)] for n in un])
    for overhead in (0.0, 1024.0):
        for which in ("estimate", "true"):
            e, work, renders = run_budget(stack, offsets, filt, budget, overhead, a_true if which == "true" else None,
                                          lambda img: float(np.sqrt(max(mse_map(img).mean(), 0.0))))
            n_eq = float(np.exp(np.interp(-np.log(e), -np.log(ue), np.log(un))))
            out[f"{which}, overhead {overhead:g}"] = {"rmse_c": round(e, 6), "rendered_per_pixel": round(work, 3),
                                                      "renders": renders, "work_gain": round(n_eq / work, 3)}
            print(f"[{name}] B={budget:g} {which} a, overhead {overhead:g} px: RMSE_c {e:.5f}, {work:.2f} rendered "
                  f"a pixel, {renders} renders, work gain {n_eq / work:.3f}", flush=True)
    return out


def run_budget(stack, offsets, filt, budget, overhead, a_true, score):
    h, w = stack.shape[1:3]
    reach = ad.filter_reach(filt.radius)
    s = ad.AdaptiveSettings(budget=budget, overhead_pixels=overhead)
    sampler = ad.AdaptiveSampler(h, w, K, s, margin=max(3, reach), support=reach, kernel=ad.pixel_kernel(filt, reach))
    if a_true is not None:  # the same decisions, fed the fitted errors instead of the halves'
        policy, decide = sampler.retirement, sampler.retirement.decide
        a_grid = a_true.reshape(sampler.grid.shape)

        def true_decide(errors, counts, active, *args, **kw):
            true = np.sqrt(a_grid / np.maximum(counts, 1))
            return decide(np.where(np.isfinite(errors), true, errors), counts, active, *args, **kw)
        policy.decide = true_decide
    acc = ad.AdaptiveAccumulation(Accumulator(h, w, 4, filt, alpha_channel=3), sampler, offsets)
    renders = rendered = 0
    while not sampler.done:
        k = sampler.round
        for x0, y0, x1, y1 in sampler.plan():
            acc.add(k, (x0, y0, x1, y1), stack[k, y0:y1, x0:x1])
            renders += 1
            rendered += (x1 - x0) * (y1 - y0)
        acc.end_round(0.0)
    return score(acc.result()), rendered / (h * w), renders


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", default="interior,dof_subject,room_corner")
    p.add_argument("--budget", type=float, default=16.0)
    p.add_argument("--out", default=str(kit.bootstrap.ROOT / "bench_out" / "budget_study"))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"resolution": list(RES), "K": K, "N": N, "budget": args.budget, "scenes": {}}
    assert retirement.BudgetRetirement  # the policy studied
    for name in [n.strip() for n in args.scenes.split(",") if n.strip()]:
        st, stack, refs = render_stack(open_scene(name, RES))
        report["scenes"][name] = study(name, st, stack, refs, args.budget)
        (out / "results.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)
