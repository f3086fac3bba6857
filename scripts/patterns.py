#!/usr/bin/env python3
"""Generate one sampling pattern and show what it is made of.

    scripts/patterns.py --pattern best-candidate -n 1024 --seed 0 --plot out.png --json out.json

The figure holds the points (y down, as offsets inside a pixel), the 2-D periodogram, the
radially averaged power and the anisotropy; the JSON holds rho, min_distance, the star
discrepancy and the generation time.  Pattern parameters are flags named --<pattern>-<param>
(e.g. --best-candidate-m 32, --poisson-disk-radius 0.01), as in the other scripts.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import kit.bootstrap  # noqa: E402,F401  the repository root on sys.path

import numpy as np  # noqa: E402

from addon.core import analysis, patterns  # noqa: E402


def param_flags():
    """{flag: (pattern name, Parameter)} for every parameter of every registered pattern."""
    return {f"--{name}-{p.name.replace('_', '-')}": (name, p)
            for name, cls in patterns.PATTERNS.items() for p in cls.parameters}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pattern", required=True, help=f"one of {sorted(patterns.PATTERNS)}")
    ap.add_argument("-n", type=int, required=True, help="number of points")
    ap.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    ap.add_argument("--plot", type=Path, help="write the figure (PNG) here")
    ap.add_argument("--json", type=Path, help="write the measures (JSON) here")
    ap.add_argument("--kmax", type=int, help="largest periodogram frequency (default 2.5·sqrt(n))")
    for flag, (name, p) in param_flags().items():
        ap.add_argument(flag, type=p.kind, dest=flag[2:].replace("-", "_"), metavar=p.name.upper(),
                        help=f"{p.description} ({name}; default {p.default:g})")
    return ap


def chosen_params(args) -> dict:
    params = {}
    for flag, (name, p) in param_flags().items():
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is None:
            continue
        if name != args.pattern:
            raise ValueError(f"{flag} is for {name!r}, not {args.pattern!r}")
        params[p.name] = value
    return params


def measure(name: str, n: int, seed: int, params: dict, kmax: int | None) -> tuple[dict, np.ndarray]:
    pattern = patterns.make(name, **params)
    t0 = time.perf_counter()
    points = pattern.generate(n, seed)
    seconds = time.perf_counter() - t0
    report = {"pattern": name, "n": n, "seed": seed, "params": pattern.params,
              "seconds": seconds, "rho": None, "min_distance": None,
              "discrepancy": analysis.star_discrepancy(points),
              "discrepancy_exact": n <= 4096}
    if n >= 2:
        report["min_distance"] = analysis.min_distance(points)
        report["rho"] = report["min_distance"] / analysis.hex_spacing(n)
    if getattr(pattern, "last_radius", None) is not None:
        report["radius"] = pattern.last_radius
    report["kmax"] = kmax or analysis.default_kmax(max(n, 1))
    return report, points


def plot(points: np.ndarray, report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n, kmax = len(points), report["kmax"]
    fig, ax = plt.subplots(2, 2, figsize=(10, 9), layout="constrained")
    rho = "n/a" if report["rho"] is None else f"{report['rho']:.3f}"
    fig.suptitle(f"{report['pattern']} {report['params'] or ''}, n = {n}, seed {report['seed']}: "
                 f"ρ = {rho}, D* = {report['discrepancy']:.4f}, {report['seconds']:.3f} s")
    a = ax[0, 0]
    a.scatter(points[:, 0], points[:, 1], s=max(0.5, min(12.0, 3000.0 / max(n, 1))), color="k",
              linewidths=0)
    a.set(xlim=(0, 1), ylim=(1, 0), aspect="equal", title="points (x right, y down)")
    if n:
        freqs, power = analysis.periodogram(points, kmax)
        shown = power.copy()
        shown[kmax, kmax] = np.nan  # the DC term is N: it would flatten the colour scale
        a = ax[0, 1]
        im = a.imshow(10 * np.log10(shown), extent=(-kmax - 0.5, kmax + 0.5, kmax + 0.5, -kmax - 0.5),
                      cmap="magma", vmin=-20, vmax=10)
        fig.colorbar(im, ax=a, label="power (dB)")
        a.set(title="periodogram |Σ exp(−2πi ω·x)|² / N", xlabel="ωx", ylabel="ωy")
        radius, mean, aniso = analysis.radial_spectrum(freqs, power)
        spacing = 1.0 / analysis.hex_spacing(n) if n > 1 else None
        for a, y, title, ref in ((ax[1, 0], mean, "radially averaged power", 1.0),
                                 (ax[1, 1], aniso, "anisotropy (variance / mean²)", 0.0)):
            a.plot(radius, y, color="#1c7ed6", linewidth=1.0)
            a.axhline(ref, color="0.5", linewidth=0.7, linestyle="--")
            if spacing:
                a.axvline(spacing, color="#d9480f", linewidth=0.7, linestyle=":",
                          label="1 / hexagonal spacing")
                a.legend(fontsize=8)
            a.set(title=title, xlabel="frequency |ω| (cycles per unit)")
        ax[1, 0].set_ylabel("power (white noise = 1)")
        ax[1, 1].set_ylabel("dB (one isotropic set ≈ 0)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(str(path), dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        if args.kmax is not None and args.kmax < 1:
            raise ValueError(f"--kmax={args.kmax} must be a positive integer")
        report, points = measure(args.pattern, args.n, args.seed, chosen_params(args), args.kmax)
    except ValueError as err:
        ap.error(str(err))
    rho = "n/a" if report["rho"] is None else f"{report['rho']:.4f}"
    print(f"{args.pattern} n={args.n} seed={args.seed} {report['params']}: rho={rho} "
          f"D*={report['discrepancy']:.5f} in {report['seconds']:.3f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2, allow_nan=False,
                                        default=lambda v: None if math.isnan(v) else v))
    if args.plot:
        plot(points, report, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
