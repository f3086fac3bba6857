"""Equal time against Cycles, the arithmetic of scripts/equal_time.py (no bpy, so it is tested on
its own): how many native samples fit a measured time, which native run is the equal-time one,
errors with the reference's own noise removed, and the one-line verdict.

Cycles' equal-time result is its best run within our time, not simply the run nearest it:
Cycles' default sampling pattern (Automatic, blue noise) is at its best at powers of two.  On
dof_subject at 128x96 it measured an error of 0.0192 at 64 spp against 0.0202-0.0210 at 62, 63,
65, 66 and 68 spp, so a user with that time would render 64 spp, and so does the verdict."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

# Native runs are tried until one took from SHORTER less to LONGER more than our time (lopsided on
# purpose: Cycles may get a little more time than ours but hardly less), at most MAX_NATIVE_TRIES
# runs in all, the equal-sample run included.  Every run that took at most LONGER more than our
# time is within the budget.
SHORTER, LONGER = 0.03, 0.08
MAX_NATIVE_TRIES = 4


@dataclass(frozen=True)
class NativeRun:
    samples: int
    seconds: float  # wall time of the whole native render call (Cycles, its EXR written and read)
    cpu_seconds: float = math.nan  # the process's CPU time over the same call (every thread), reported only
    error: float = math.nan  # its error against the reference (the verdict's measure)


def check_runs(runs: Sequence[NativeRun]) -> None:
    if not runs:
        raise ValueError("no native run to estimate Cycles' time per sample from")
    for r in runs:
        if r.samples < 1 or not (math.isfinite(r.seconds) and r.seconds > 0):
            raise ValueError(f"native run {r!r}: samples must be >= 1 and seconds finite and > 0")


def seconds_per_sample(runs: Sequence[NativeRun]) -> float:
    """Cycles' measured cost per sample: every native run's seconds over every run's samples.

    Pooled over the runs, so one run slowed by another job on the machine moves the estimate
    less; the fixed cost of a render is folded in, which is right near the runs' sample counts
    (where the equal-time count lies) and only there."""
    check_runs(runs)
    return sum(r.seconds for r in runs) / sum(r.samples for r in runs)


def samples_for(runs: Sequence[NativeRun], seconds: float) -> int:
    """The native sample count that fits ``seconds`` at the runs' measured rate (at least 1)."""
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"target time {seconds!r} must be finite and > 0")
    return max(1, int(round(seconds / seconds_per_sample(runs))))


def fits(run: NativeRun, seconds: float, shorter: float = SHORTER, longer: float = LONGER) -> bool:
    """Whether ``run`` took ``seconds``: from ``shorter`` less to ``longer`` more (fractions)."""
    return -shorter <= run.seconds / seconds - 1.0 <= longer


def equal_time_run(runs: Sequence[NativeRun], seconds: float, longer: float = LONGER) -> NativeRun:
    """Cycles' result at our time ``seconds``: the run with the lowest error among those within
    the budget (at most ``longer`` more than ``seconds``), fewer seconds on a tie.  When every run
    took longer, Cycles gets the benefit of the doubt: the quickest of them."""
    check_runs(runs)
    for r in runs:
        if not math.isfinite(r.error):
            raise ValueError(f"native run {r!r} has no error to compare")
    within = [r for r in runs if r.seconds <= seconds * (1.0 + longer)]
    if within:
        return min(within, key=lambda r: (r.error, r.seconds))
    return min(runs, key=lambda r: r.seconds)


def next_samples(runs: Sequence[NativeRun], seconds: float, max_tries: int = MAX_NATIVE_TRIES) -> Optional[int]:
    """The next native sample count to render so that one run takes ``seconds``, or None when a
    run already fits it (``fits``) or ``max_tries`` runs were made.  An estimate that repeats a
    count already rendered moves one sample the way that count missed; None when that one was
    rendered too (the machine's noise is off then, not the count)."""
    check_runs(runs)
    if any(fits(r, seconds) for r in runs) or len(runs) >= max_tries:
        return None
    n = samples_for(runs, seconds)
    done = {r.samples: r for r in runs}  # the latest run of each count
    if n in done:
        n = n + 1 if done[n].seconds < seconds else n - 1
    return None if n < 1 or n in done else n


def noise_rmse(half_a: np.ndarray, half_b: np.ndarray, measure) -> float:
    """The RMS error of the mean of two independent halves of a reference under ``measure``
    (test, ref) -> RMSE: half the RMS difference of the halves (each half has twice the mean's
    variance, and their difference the sum of both)."""
    return measure(half_a, half_b) / 2.0


def without_noise(rmse: float, noise: float) -> float:
    """An RMSE against a noisy reference with the reference's own independent noise taken out:
    sqrt(rmse^2 - noise^2), 0 when the noise explains it all."""
    if not (rmse >= 0 and noise >= 0):
        raise ValueError(f"rmse {rmse!r} and noise {noise!r} must be >= 0")
    return math.sqrt(max(rmse * rmse - noise * noise, 0.0))


def verdict(ours: str, ours_seconds: float, ours_error: float, cycles: str, cycles_samples: int,
            cycles_seconds: float, cycles_error: float, measure: str) -> str:
    """One line: who won at equal time and by how much, with both measured times."""
    for name, v in (("ours_error", ours_error), ("cycles_error", cycles_error)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} {v!r} must be finite and >= 0")
    head = (f"At equal time ({ours_seconds:.2f} s; Cycles' best run in that time: {cycles_samples} spp, "
            f"{cycles_seconds:.2f} s)")
    errors = f"{measure} {ours_error:.4g} against {cycles_error:.4g}"
    if cycles_error == 0 and ours_error == 0:
        return f"{head}, {ours} and Cycles' default ({cycles}) tie: {errors}"
    if ours_error <= cycles_error:
        ratio = ours_error / cycles_error
        return f"{head}, {ours} wins: {ratio:.2f}× the error of Cycles' default ({cycles}), {errors}"
    ratio = math.inf if not cycles_error else ours_error / cycles_error
    return f"{head}, Cycles' default ({cycles}) wins: {ours} has {ratio:.2f}× its error, {errors}"
