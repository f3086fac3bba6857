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
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from addon.core import filters, patterns  # noqa: E402
from addon.core.cli import parse_names, parse_resolution  # noqa: E402
from addon.core.settings import MAX_SUBPASSES, SamplingSettings  # noqa: E402

BLEND = ROOT / "blend"
KS = (1, 4, 16, 64)
# Emission-only test cards have no Monte Carlo noise: N > 1 samples at one offset would only
# resample the same point (the point filter is 0.0025 px wide), so they run N = 1.  The path-traced
# interior needs samples, and at 160x120 one sample per pixel costs it 40x what a test card does.
FULL_SCENES = {
    "checker_horizon": dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512),
    "fence": dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512),
    "text": dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512),
    "zone_plate": dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512),
    "interior": dict(resolution=(80, 60), samples=4, ref_samples=1024, ref_subpasses=256),
}
OTHER_SCENE = dict(resolution=(200, 150), samples=1, ref_samples=1024, ref_subpasses=512)
QUICK = dict(scenes=["checker_horizon"], patterns=["best-candidate", "jittered"],
             filters=["box", "blackman-harris", "mitchell"], ks=(1, 4),
             scene=dict(resolution=(32, 24), samples=1, ref_samples=256, ref_subpasses=64))
# The reference's pattern seeds, away from the tested seed, so no tested set is also a reference half.
REFERENCE_PATTERN_SEED = 1000
REFERENCE_PATTERN = "jittered"
RELMSE_EPS = 1e-2  # relative MSE (x - r)^2 / (r^2 + eps): eps keeps black pixels from dominating
LUMA = np.array([0.2126, 0.7152, 0.0722])
HEADLINE_NATIVE = ("blackman-harris 1.5", "box")


# -- plan -------------------------------------------------------------------------------------
@dataclass
class ScenePlan:
    name: str
    path: Path
    resolution: Tuple[int, int]
    samples: int
    ref_samples: int  # total spp of the native reference (two halves)
    ref_subpasses: int  # total subpasses of the jittered reference (two halves)


@dataclass
class Plan:
    scenes: List[ScenePlan]
    patterns: List[str]
    filters: List[str]
    ks: Tuple[int, ...]
    repeats: int
    seed: int
    flip: bool
    quick: bool
    out: Path
    quiet: bool


def _names(text: Optional[str], registry, what: str, flag: str, default: Sequence[str]) -> List[str]:
    return list(default) if text is None else parse_names(text, registry, what, flag)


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
    return p


def make_plan(args) -> Plan:
    if args.quick:
        default_scenes, default_patterns, default_filters = QUICK["scenes"], QUICK["patterns"], QUICK["filters"]
    else:
        default_scenes = sorted(p.stem for p in BLEND.glob("*.blend"))
        default_patterns, default_filters = list(patterns.PATTERNS), list(filters.FILTERS)
    available = {p.stem: p for p in BLEND.glob("*.blend")}
    if not available:
        raise ValueError(f"no .blend scenes in {str(BLEND)!r} (run scripts/make_scenes.py --out blend/)")
    scene_names = _names(args.scenes, available, "scene", "--scenes", default_scenes)
    pattern_names = _names(args.patterns, patterns.PATTERNS, "pattern", "--patterns", default_patterns)
    filter_names = _names(args.filters, filters.FILTERS, "filter", "--filters", default_filters)
    if args.ks is None:
        ks = QUICK["ks"] if args.quick else KS
    else:
        try:
            ks = tuple(sorted({int(v) for v in args.ks.split(",") if v.strip()}))
        except ValueError:
            raise ValueError(f"--ks {args.ks!r} must be comma-separated integers") from None
        if not ks or ks[0] < 1 or ks[-1] > MAX_SUBPASSES:
            raise ValueError(f"--ks {args.ks!r} must name subpass counts between 1 and {MAX_SUBPASSES}")
    if args.repeats is None:
        args.repeats = 3 if args.quick else 5
    if args.repeats < 3:
        raise ValueError(f"--repeats {args.repeats!r} must be at least 3 (timings are medians of >= 3 runs)")
    for flag, value in (("--samples", args.samples), ("--reference-samples", args.reference_samples),
                        ("--reference-subpasses", args.reference_subpasses)):
        if value is not None and value < 2 - (flag == "--samples"):
            raise ValueError(f"{flag} {value!r} is too small")
    if args.reference_subpasses is not None and args.reference_subpasses > 2 * MAX_SUBPASSES:
        raise ValueError(f"--reference-subpasses {args.reference_subpasses!r} must be at most {2 * MAX_SUBPASSES}")
    resolution = parse_resolution(args.resolution) if args.resolution else None
    if resolution and min(resolution) < 4:
        # Blender would silently raise it to 4 and every row would name the wrong size.
        raise ValueError(f"--resolution {args.resolution!r}: Blender's smallest render size is 4x4")
    out = Path(args.out) if args.out else ROOT / "bench_out" / ("benchmark-quick" if args.quick else "benchmark")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} exists and is not a folder")
    scenes = []
    for name in scene_names:
        base = dict(QUICK["scene"] if args.quick else FULL_SCENES.get(name, OTHER_SCENE))
        if resolution:
            base["resolution"] = resolution
        for key in ("samples", "reference_samples", "reference_subpasses"):
            value = getattr(args, key)
            if value is not None:
                base[{"reference_samples": "ref_samples", "reference_subpasses": "ref_subpasses"}.get(key, key)] = value
        scenes.append(ScenePlan(name, available[name], **base))
    return Plan(scenes, pattern_names, filter_names, ks, args.repeats, args.seed, not args.no_flip,
                args.quick, out, args.quiet)


# -- rendering --------------------------------------------------------------------------------
def render_job(scene, settings: SamplingSettings, offsets=None,
               on_image: Optional[Callable[[int, np.ndarray], None]] = None, cancel=None):
    """Render every subpass of one job like ``render_blocking`` does, timing each subpass.

    -> (RenderOutput, [(cycles seconds, EXR read seconds) per subpass], accumulator).  The
    engine's own accumulator runs with ``settings.filter``; callers reconstruct with their own.
    """
    import bpy

    from addon.blender.subpass_renderer import SubpassRender

    def keep(k, image):
        if on_image is not None:
            on_image(k, np.array(image, dtype=np.float32))  # the engine's buffer is not ours to keep

    times = []
    with SubpassRender(scene, settings, offsets=offsets, on_subpass=keep, cancel=cancel) as job:
        for k in job.pending():
            job.check_cancel()
            c0, r0 = job.timings["cycles"], job.timings["exr_read"]
            job.prepare(k)
            bpy.ops.render.render(write_still=True)
            job.collect(k)
            times.append((job.timings["cycles"] - c0, job.timings["exr_read"] - r0))
        out = job.finish()
        return out, times, job.accumulator


class SubpassTimes:
    """Per-subpass timings of a scene, as medians over every job.

    The first subpass of a job pays a one-off re-sync (the job switches the film to a point
    filter and sample subsets); a native render after a settings change pays its own one-off.
    Both are excluded from the per-method costs, steady state against steady state, and
    reported separately (``first_extra``).
    """

    def __init__(self):
        self.first: List[Tuple[float, float]] = []
        self.rest: List[Tuple[float, float]] = []

    def add(self, times: Sequence[Tuple[float, float]]) -> None:
        if times:
            self.first.append(times[0])
            self.rest.extend(times[1:])

    def _median(self, which: List[Tuple[float, float]], i: int) -> float:
        return statistics.median(t[i] for t in which)

    def cost(self, k: int) -> Tuple[float, float]:
        """(Cycles seconds, I/O seconds) of k steady-state subpasses."""
        rest = self.rest or self.first
        return k * self._median(rest, 0), k * self._median(rest, 1)

    def summary(self) -> dict:
        rest = self.rest or self.first
        return {"jobs": len(self.first), "subpasses": len(self.first) + len(self.rest),
                "first_cycles_median": self._median(self.first, 0), "cycles_median": self._median(rest, 0),
                "first_extra": self._median(self.first, 0) - self._median(rest, 0),
                "first_io_median": self._median(self.first, 1), "io_median": self._median(rest, 1)}


def native_render(scene, ftype: str, width: float, spp: int) -> Tuple[np.ndarray, float, float]:
    """Cycles' own render (compare.py's) -> (pixels, render seconds, I/O + restore seconds)."""
    from compare import render_native

    t = time.perf_counter()
    pixels, seconds = render_native(scene, ftype, width, spp)
    return pixels, seconds, time.perf_counter() - t - seconds


class CyclesSeed:
    """``with CyclesSeed(scene, offset):`` renders with the scene's Cycles seed + offset."""

    def __init__(self, scene, offset: int):
        self.scene, self.offset = scene, offset

    def __enter__(self):
        self.seed = self.scene.cycles.seed
        self.scene.cycles.seed = self.seed + self.offset
        return self

    def __exit__(self, *exc):
        self.scene.cycles.seed = self.seed
        return False


# -- error measures ---------------------------------------------------------------------------
def error_metrics(test: np.ndarray, ref: np.ndarray) -> Dict[str, float]:
    """RMSE, relative MSE and max error on linear RGB, and the error spectrum's peak."""
    x = test[..., :3].astype(np.float64)
    r = ref[..., :3].astype(np.float64)
    d = x - r
    return {
        "rmse": float(np.sqrt(np.mean(d ** 2))),
        "relmse": float(np.mean(d ** 2 / (r ** 2 + RELMSE_EPS))),
        "max_error": float(np.max(np.abs(d))),
        "error_peak_db": spectrum_peak_db(d @ LUMA),
    }


def spectrum_peak_db(err: np.ndarray) -> Optional[float]:
    """Strongest non-DC power of the error over its median power, in dB.

    Noise has a flat spectrum (white noise of n bins peaks near 10·log10(ln n) ≈ 10 dB above the
    median); structured aliasing (moiré) concentrates in a few frequencies and peaks far higher.
    """
    if err.size < 16:
        return None
    p = np.abs(np.fft.fft2(err - err.mean())) ** 2
    p[0, 0] = 0.0
    flat = p.ravel()[1:]
    med = float(np.median(flat))
    if med <= 0.0:
        return None if float(flat.max()) <= 0.0 else 999.0
    return float(10.0 * math.log10(float(flat.max()) / med))


class Display:
    """View-transformed (PNG, 8-bit) images for ꟻLIP, through the scene's colour management."""

    def __init__(self, scene, enabled: bool):
        self.scene = scene
        self.enabled = enabled and _flip_available()
        self.dir = tempfile.mkdtemp(prefix="cs_bench_png_")
        self.n = 0

    def image(self, pixels: np.ndarray) -> Optional[np.ndarray]:
        if not self.enabled:
            return None
        from addon.blender.output import write_png_preview
        from compare import read_png

        self.n += 1
        path = Path(self.dir) / f"m{self.n}.png"
        write_png_preview(self.scene, pixels, path)
        image = read_png(path)
        path.unlink()
        return image

    def flip(self, test: Optional[np.ndarray], ref: Optional[np.ndarray]) -> Optional[float]:
        if test is None or ref is None:
            return None
        from compare import flip_error

        return flip_error(test, ref)

    def close(self):
        try:
            os.rmdir(self.dir)
        except OSError:
            pass


def _flip_available() -> bool:
    try:
        import flip_evaluator  # noqa: F401
    except ImportError:
        return False
    return True


# -- one scene --------------------------------------------------------------------------------
@dataclass
class Reference:
    label: str
    kind: str  # "native" | "jittered"
    pixels: np.ndarray
    noise_rmse: float  # RMS error of the reference itself, from its two independent halves
    seconds: float
    display: Optional[np.ndarray] = None


@dataclass
class SceneRun:
    plan: ScenePlan
    rows: List[dict] = field(default_factory=list)
    references: Dict[str, Reference] = field(default_factory=dict)
    subpass_times: SubpassTimes = field(default_factory=SubpassTimes)
    seconds: float = 0.0
    native_first_render: float = 0.0  # median untimed 1-spp native render after a subpass job


def cycles_equivalent(f) -> Optional[Tuple[str, float]]:
    from compare import cycles_equivalent as eq

    return eq(f)


def native_baselines() -> List[Tuple[str, str, float]]:
    from compare import NATIVE

    return list(NATIVE)


def _filter_label(ftype: str, width: float) -> str:
    return f"native {ftype} {width:g}"


class SceneBench:
    def __init__(self, plan: Plan, sp: ScenePlan, log: Callable[[str], None]):
        import bpy

        self.plan, self.sp, self.log = plan, sp, log
        bpy.ops.wm.open_mainfile(filepath=str(sp.path.resolve()))
        self.scene = scene = bpy.context.scene
        r = scene.render
        r.resolution_x, r.resolution_y = sp.resolution
        r.resolution_percentage = 100
        r.use_border = False
        self.h, self.w = sp.resolution[1], sp.resolution[0]
        self.filters = {f: filters.make(f) for f in plan.filters}
        self.display = Display(scene, plan.flip)
        self.run = SceneRun(sp)

    # -- references ---------------------------------------------------------------------------
    def references(self) -> None:
        from compare import REFERENCE_SEED_OFFSET

        sp = self.sp
        natives = {}
        for name, f in self.filters.items():
            eq = cycles_equivalent(f)
            if eq is not None:
                natives.setdefault(eq, []).append(name)
        for label, ftype, width in native_baselines():  # the baselines are scored too
            natives.setdefault((ftype, width), [])
        for (ftype, width), names in natives.items():
            half = max(1, sp.ref_samples // 2)
            t = time.perf_counter()
            halves = []
            for i in range(2):
                with CyclesSeed(self.scene, REFERENCE_SEED_OFFSET + i):
                    halves.append(native_render(self.scene, ftype, width, half)[0].astype(np.float64))
            ref = self._reference(f"{_filter_label(ftype, width)}, {2 * half} spp", "native", halves,
                                  time.perf_counter() - t)
            self.run.references[_filter_label(ftype, width)] = ref
            for name in names:
                self.run.references[name] = ref
            self.log(f"reference {ref.label}: noise RMSE {ref.noise_rmse:.3g} ({ref.seconds:.1f} s)")
        others = [n for n in self.filters if n not in self.run.references]
        if others:
            self._jittered_reference(others)

    def _jittered_reference(self, names: List[str]) -> None:
        from addon.core.reconstruct import Accumulator
        from compare import REFERENCE_SEED_OFFSET

        sp = self.sp
        k = max(1, sp.ref_subpasses // 2)
        t = time.perf_counter()
        halves = {n: [] for n in names}
        for i in range(2):
            accs = {n: Accumulator(self.h, self.w, 4, self.filters[n], alpha_channel=3) for n in names}
            settings = SamplingSettings(pattern=REFERENCE_PATTERN, subpasses=k, samples=sp.samples,
                                        seed=REFERENCE_PATTERN_SEED + i, filter="box")
            offsets = settings.offsets()

            def add(j, image, accs=accs, offsets=offsets):
                for acc in accs.values():
                    acc.add(image, tuple(offsets[j]))

            with CyclesSeed(self.scene, REFERENCE_SEED_OFFSET + i):
                render_job(self.scene, settings, on_image=add)
            for n in names:
                halves[n].append(accs[n].result(np.float64))
        seconds = time.perf_counter() - t
        for n in names:
            ref = self._reference(f"{REFERENCE_PATTERN} K={2 * k} x N={sp.samples}, {n}", "jittered",
                                  halves[n], seconds)
            self.run.references[n] = ref
            self.log(f"reference {ref.label}: noise RMSE {ref.noise_rmse:.3g}")

    def _reference(self, label, kind, halves, seconds) -> Reference:
        a, b = halves
        pixels = ((a + b) / 2.0).astype(np.float32)
        noise = float(np.sqrt(np.mean((a[..., :3] - b[..., :3]) ** 2)) / 2.0)
        return Reference(label, kind, pixels, noise, seconds, self.display.image(pixels))

    # -- natives ------------------------------------------------------------------------------
    def natives_once(self, store: Dict[Tuple[str, int], dict], cold: List[float]) -> None:
        for label, ftype, width in native_baselines():
            # An untimed 1-spp render of the same filter absorbs the one-off re-sync after the
            # subpass job changed the film; changing only the sample count costs nothing extra.
            _, seconds, _ = native_render(self.scene, ftype, width, 1)
            cold.append(seconds)
            for k in self.plan.ks:
                spp = k * self.sp.samples
                pixels, seconds, io = native_render(self.scene, ftype, width, spp)
                entry = store.setdefault((label, spp), {"label": label, "ftype": ftype, "width": width,
                                                        "spp": spp, "k": k, "runs": [], "pixels": pixels})
                entry["runs"].append((seconds, io))

    # -- custom -------------------------------------------------------------------------------
    def jobs(self) -> List[Tuple[str, int, List[int]]]:
        jobs = []
        for p in self.plan.patterns:
            if patterns.PATTERNS[p].nested:
                jobs.append((p, max(self.plan.ks), list(self.plan.ks)))
            else:
                jobs.extend((p, k, [k]) for k in self.plan.ks)
        return jobs

    def custom_job(self, pattern: str, k_job: int, ks: List[int]) -> List[dict]:
        sp = self.sp
        settings = SamplingSettings(pattern=pattern, subpasses=k_job, samples=sp.samples, seed=self.plan.seed,
                                    filter="box")
        offsets = settings.offsets()
        images: List[np.ndarray] = []
        _, times, _ = render_job(self.scene, settings, on_image=lambda j, im: images.append(im))
        self.run.subpass_times.add(times)
        rows = []
        for name, f in self.filters.items():
            rec = self._reconstruct(f, images, offsets, ks)
            ref = self.run.references[name]
            for k in ks:
                image, seconds, counters = rec[k]
                row = {"scene": sp.name, "kind": "custom", "pattern": pattern, "filter": name,
                       "filter_spec": repr(f), "k": k, "n": sp.samples, "spp": k * sp.samples,
                       "resolution": list(sp.resolution), "job_subpasses": k_job,
                       "prefix_of_larger_job": k < k_job,
                       "cycles_seconds_measured": float(sum(t[0] for t in times[:k])),
                       "io_seconds_measured": float(sum(t[1] for t in times[:k])),
                       "reconstruct_seconds": seconds, "reconstruct_runs": rec["runs"][k],
                       **counters}
                rows.append(self._score(row, image, ref))
        return rows

    def _reconstruct(self, f, images, offsets, ks) -> dict:
        """Per K: (image, median seconds of adding K subpasses plus one result, counters)."""
        from addon.core.reconstruct import Accumulator

        runs: Dict[int, List[float]] = {k: [] for k in ks}
        out = {}
        for rep in range(self.plan.repeats):
            acc = Accumulator(self.h, self.w, 4, f, alpha_channel=3)
            spent = 0.0
            for j, image in enumerate(images):
                t = time.perf_counter()
                acc.add(image, tuple(offsets[j]))
                spent += time.perf_counter() - t
                if j + 1 in runs:
                    t = time.perf_counter()
                    result = acc.result()
                    runs[j + 1].append(spent + time.perf_counter() - t)
                    if rep == 0:
                        out[j + 1] = (result, {"nonfinite": acc.nonfinite_count, "guard": acc.guard_count,
                                               "clamped": acc.clamp_count, "uncovered": acc.uncovered_count})
        final = {k: (out[k][0], statistics.median(runs[k]), out[k][1]) for k in ks}
        final["runs"] = runs
        return final

    def _score(self, row: dict, image: np.ndarray, ref: Reference) -> dict:
        m = error_metrics(image, ref.pixels)
        row.update(m)
        row["reference"] = ref.label
        row["reference_noise_rmse"] = ref.noise_rmse
        row["rmse_debiased"] = math.sqrt(max(m["rmse"] ** 2 - ref.noise_rmse ** 2, 0.0))
        row["flip"] = self.display.flip(self.display.image(image), ref.display)
        row["finite"] = bool(np.isfinite(image).all())
        return row

    # -- the whole scene ----------------------------------------------------------------------
    def bench(self) -> SceneRun:
        t0 = time.perf_counter()
        sp, plan = self.sp, self.plan
        # Warm-up: the first render of a file syncs the scene and builds the BVH; both sides pay
        # that once per session, so neither timed run should.
        native_render(self.scene, "BOX", 1.0, 1)
        render_job(self.scene, SamplingSettings(pattern="random", subpasses=1, samples=1, filter="box"))
        self.references()
        jobs = self.jobs()
        # Native repetitions spread evenly between the subpass jobs: side by side in one run.
        slots = sorted({round(i * len(jobs) / (plan.repeats - 1)) for i in range(plan.repeats)})
        while len(slots) < plan.repeats:
            slots.append(len(jobs))
        native: Dict[Tuple[str, int], dict] = {}
        self.native_cold: List[float] = []
        custom_rows: List[dict] = []
        for i in range(len(jobs) + 1):
            for _ in range(slots.count(i)):
                self.natives_once(native, self.native_cold)
            if i < len(jobs):
                p, k_job, ks = jobs[i]
                custom_rows += self.custom_job(p, k_job, ks)
                self.log(f"{sp.name}: {p} K={k_job} done ({i + 1}/{len(jobs)} jobs, "
                         f"{time.perf_counter() - t0:.0f} s)")
        for row in custom_rows:
            cyc, io = self.run.subpass_times.cost(row["k"])
            row["seconds"] = {"cycles": cyc, "io": io, "reconstruct": row["reconstruct_seconds"],
                              "total": cyc + io + row["reconstruct_seconds"]}
            row["reconstruct_share"] = row["reconstruct_seconds"] / row["seconds"]["total"]
        for (label, spp), e in native.items():
            ref = self.run.references[_filter_label(e["ftype"], e["width"])]
            cyc = statistics.median(r[0] for r in e["runs"])
            io = statistics.median(r[1] for r in e["runs"])
            row = {"scene": sp.name, "kind": "native", "pattern": None, "filter": label,
                   "native_filter": [e["ftype"], e["width"]], "k": e["k"], "n": sp.samples, "spp": spp,
                   "resolution": list(sp.resolution),
                   "seconds": {"cycles": cyc, "io": io, "reconstruct": 0.0, "total": cyc + io},
                   "runs": [r[0] + r[1] for r in e["runs"]], "reconstruct_share": 0.0}
            self.run.rows.append(self._score(row, e["pixels"], ref))
        self.run.rows.extend(custom_rows)
        self.run.native_first_render = statistics.median(self.native_cold)
        self.run.seconds = time.perf_counter() - t0
        self.display.close()
        return self.run


# -- analysis ---------------------------------------------------------------------------------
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


def _native_for(filter_name: str) -> List[str]:
    """The native baselines whose Cycles filter is exactly ``filter_name`` at its defaults."""
    eq = cycles_equivalent(filters.make(filter_name))
    return [label for label, ftype, width in native_baselines() if (ftype, width) == eq]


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
        matching = _native_for(filt)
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
        filt = next((f for f in plan.filters if label in _native_for(f)), None)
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


# -- outputs ----------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def plot(rows: List[dict], refs: Dict[str, Dict[str, Reference]], plan: Plan, folder: Path) -> List[str]:
    plt = _plt()
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    colours = dict(zip(patterns.PATTERNS, ("#868e96", "#e8590c", "#1c7ed6", "#2f9e44", "#ae3ec9", "#c92a2a")))
    for sp in plan.scenes:
        for filt in plan.filters:
            fig, ax = plt.subplots(figsize=(6.4, 4.6))
            for p in plan.patterns:
                rs = sorted((r for r in rows if r["scene"] == sp.name and r["kind"] == "custom"
                             and r["pattern"] == p and r["filter"] == filt), key=lambda r: r["k"])
                if not rs:
                    continue
                ts, es = [r["seconds"]["total"] for r in rs], [r["rmse"] for r in rs]
                ax.plot(ts, es, "o-", color=colours.get(p), label=p, linewidth=1.2, markersize=4)
                for r in rs:
                    ax.annotate(f"K{r['k']}", (r["seconds"]["total"], r["rmse"]), fontsize=6,
                                xytext=(3, 3), textcoords="offset points", color=colours.get(p))
            for label in _native_for(filt):
                rs = sorted((r for r in rows if r["scene"] == sp.name and r["kind"] == "native"
                             and r["filter"] == label), key=lambda r: r["spp"])
                if rs:
                    ax.plot([r["seconds"]["total"] for r in rs], [r["rmse"] for r in rs], "s--", color="black",
                            label=f"Cycles native {label}", linewidth=1.4, markersize=4)
                    for r in rs:
                        ax.annotate(f"{r['spp']} spp", (r["seconds"]["total"], r["rmse"]), fontsize=6,
                                    xytext=(3, -9), textcoords="offset points")
            ref = refs.get(sp.name, {}).get(filt)
            if ref is not None and ref.noise_rmse > 0:
                ax.axhline(ref.noise_rmse, color="0.5", linestyle=":", linewidth=1.0,
                           label="reference's own noise")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("wall time a user pays (s): Cycles + EXR I/O + reconstruction")
            ax.set_ylabel("RMSE vs converged reference (linear RGB)")
            w, h = sp.resolution
            ax.set_title(f"{sp.name} {w}x{h}, filter {filt}, N = {sp.samples} spp/subpass\n"
                         f"reference: {ref.label if ref else '?'}", fontsize=8)
            ax.grid(True, which="both", linewidth=0.3, alpha=0.5)
            ax.legend(fontsize=7)
            fig.tight_layout()
            path = folder / f"{sp.name}_{filt}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(str(path))
    return written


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
                   and c["filter"] in _native_for(f)]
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


def write_report(plan: Plan, meta, rows, refs, scene_info, plots, seconds, complete: bool) -> dict:
    curves, equal = analyse(rows)
    report = {
        "meta": {"load_average_end": [round(v, 2) for v in os.getloadavg()], **meta},
        "complete": complete,
        "plan": {"scenes": scene_info, "patterns": plan.patterns, "filters": plan.filters, "ks": list(plan.ks),
                 "repeats": plan.repeats, "seed": plan.seed, "quick": plan.quick,
                 "relmse_eps": RELMSE_EPS, "native_baselines": [list(n) for n in native_baselines()]},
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
    _atomic_text(plan.out / "results.json", json.dumps(report, indent=1, allow_nan=False))
    _atomic_text(plan.out / "summary.md", markdown(report))
    _atomic_text(plan.out / "readme_snippet.md", readme_snippet(report))
    return report


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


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


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.reanalyse:
            out = Path(args.out) if args.out else ROOT / "bench_out" / ("benchmark-quick" if args.quick else "benchmark")
            reanalyse(out)
            return 0
        plan = make_plan(args)
        run(plan, argv)
    except KeyboardInterrupt:
        print("benchmark.py: cancelled", file=sys.stderr)
        return 130
    except ValueError as exc:  # every user error in the project is a ValueError
        print(f"benchmark.py: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
