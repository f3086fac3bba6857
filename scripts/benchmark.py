"""Benchmark run time against error: every pattern × filter × K, and Cycles' native render.

    python scripts/benchmark.py [--quick] [--out DIR] [--scenes interior,text] [--resolution WxH]

For each scene in blend/ and each pattern, every K in --ks (1, 4, 16, 64) subpasses of N samples is
rendered by real Cycles and reconstructed with every filter; Cycles' native render (Blackman-Harris
1.5 and box) at the matching K·N samples is the baseline.  Each method is scored against a
converged reference of its own filter: a high-sample native render (two independent halves) for
box and the Cycles-compatible filters, a large-K jittered reconstruction (two independent halves)
otherwise; half the RMS difference of the halves is the reference's own noise, reported with it.

What a method costs is what a user pays for it: the Cycles time of its K subpasses plus their EXR
I/O plus its reconstruction: K times the median steady-state subpass of the scene (Cycles and I/O,
medians over every subpass it rendered), plus the median of --repeats reconstructions.  Native
renders run --repeats times, interleaved with the subpass jobs so machine noise hits both alike.
The one-off re-sync after a settings change (a job's first subpass; a native render after a job,
absorbed by an untimed 1-spp render) is left out on both sides and reported on its own.  Subpasses are rendered
once per (pattern, K) job and every filter reconstructs from the same images; nested patterns
(whose first K offsets are the K-point pattern) render one job of the largest K and use its
prefixes, which is exact: Cycles' sample subset 0..K·N of a larger job is bit-identical to a K·N
job (checked).  Other patterns (grid, jittered, poisson-disk) render a job per K.

Writes to --out: results.json (one row per run, the machine's CPU count and the commit),
plots/<scene>_<filter>.png (error against time, log-log), summary.md (headline ratios) and
readme_snippet.md.  User errors exit with status 2 and one message.

``--overhead`` measures instead what custom sampling costs over native Cycles, whole process
against whole process (K subpasses of N samples against one render of K·N, Blackman-Harris 1.5 on
both sides), with the profile of both per stage (kit/benchmark/overhead.py):

    python scripts/benchmark.py --overhead [--overhead-cases interior:320x240:16x4,...] [--overhead-rounds 3]

The parts (plan, scenes, analysis, plots, reports, overhead) are in scripts/kit/benchmark/.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import kit.bootstrap  # noqa: F401  the repository root on sys.path
import kit.cli
from kit.benchmark import overhead, runner
from kit.benchmark.plan import default_out, make_plan


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="benchmark.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="CI smoke run: checker_horizon at 32x24, 2 patterns, 3 filters, K in {1, 4}")
    p.add_argument("--out", default=None,
                   help="output folder (default bench_out/benchmark, or bench_out/benchmark-quick)")
    p.add_argument("--scenes", help="comma-separated scene names from blend/ (default: all)")
    p.add_argument("--patterns", help="comma-separated (default: every pattern)")
    p.add_argument("--filters", help="comma-separated (default: every filter)")
    p.add_argument("--ks", help="comma-separated subpass counts K (default 1,4,16,64)")
    p.add_argument("--resolution", metavar="WxH", help="one resolution for every scene (default per scene)")
    p.add_argument("--samples", type=int, metavar="N", help="samples per subpass for every scene (default per scene)")
    p.add_argument("--reference-samples", type=int, metavar="S",
                   help="total samples of a native reference, split in two halves (default per scene)")
    p.add_argument("--reference-subpasses", type=int, metavar="K",
                   help="total subpasses of the jittered reference, split in two halves (default per scene)")
    p.add_argument("--repeats", type=int, default=None,
                   help="timing repetitions, median kept (>= 3; default 5, --quick 3)")
    p.add_argument("--seed", type=int, default=0, help="pattern seed of the tested methods (default 0)")
    p.add_argument("--no-flip", action="store_true", help="skip ꟻLIP (it needs flip-evaluator)")
    p.add_argument("--reanalyse", action="store_true",
                   help="render nothing: recompute curves, equal-time tables, plots and summaries from "
                        "OUT/results.json (after a change to the analysis)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    o = p.add_argument_group("overhead (whole process against whole process, with the profile)")
    o.add_argument("--overhead", action="store_true",
                   help="measure the overhead over native Cycles and its profile instead (default out "
                        "bench_out/overhead)")
    o.add_argument("--overhead-cases", metavar="SCENE:WxH:KxN,...",
                   help="the cases (default " + ",".join(overhead.DEFAULT_CASES) + ")")
    o.add_argument("--overhead-rounds", type=int, default=3, metavar="R",
                   help="alternating native/ours rounds per case, median kept (default 3)")
    o.add_argument("--overhead-reference-spp", type=int, default=256, metavar="S",
                   help="samples of the converged native reference for the equal-time RMSE of the "
                        "path-traced cases, in two halves (default 256; 0: no equal-time RMSE)")
    return p



@kit.cli.user_errors("benchmark.py")
def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.overhead:
        if args.overhead_rounds < 1:
            raise ValueError(f"--overhead-rounds {args.overhead_rounds} must be at least 1")
        cases = overhead.parse_cases(args.overhead_cases or ",".join(overhead.DEFAULT_CASES))
        out = Path(args.out) if args.out else kit.bootstrap.ROOT / "bench_out" / "overhead"
        log = (lambda text: None) if args.quiet else (lambda text: print(text, flush=True))
        if args.overhead_reference_spp < 0 or args.overhead_reference_spp % 2:
            raise ValueError(f"--overhead-reference-spp {args.overhead_reference_spp} must be 0 or an even "
                             "number of samples (two halves)")
        overhead.run(cases, args.overhead_rounds, out, log, seed=args.seed,
                     reference_spp=args.overhead_reference_spp)
        print(f"wrote {out / 'overhead.md'}, overhead.json and profile.png")
        return 0
    if args.reanalyse:
        runner.reanalyse(default_out(args))
        return 0
    runner.run(make_plan(args), argv)
    return 0


if __name__ == "__main__":
    kit.cli.main_exit(main)
