"""One scene of the benchmark: its references, the native baselines interleaved with the
subpass jobs, every filter reconstructed from each job's subpasses, and every row scored."""
from __future__ import annotations

import math
import os
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from addon.core import filters, patterns
from addon.core.settings import SamplingSettings
from kit import metrics, native
from kit.jobs import render_job
from kit.plots import read_png
from kit.seeds import REFERENCE_SEED_OFFSET, cycles_seed

from .plan import Plan, ScenePlan

# The reference's pattern seeds, away from the tested seed, so no tested set is also a reference half.
REFERENCE_PATTERN_SEED = 1000
REFERENCE_PATTERN = "jittered"
# What every row is scored with (kit.metrics), on linear RGB against its reference.
ROW_ERRORS = ("rmse", "relmse", "max_error", "error_peak_db")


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



class Display:
    """View-transformed (PNG, 8-bit) images for ꟻLIP, through the scene's colour management."""

    def __init__(self, scene, enabled: bool):
        self.scene = scene
        self.enabled = enabled and metrics.flip_available()
        self.dir = tempfile.mkdtemp(prefix="cs_bench_png_")
        self.n = 0

    def image(self, pixels: np.ndarray) -> Optional[np.ndarray]:
        if not self.enabled:
            return None
        from addon.blender.output import write_png_preview

        self.n += 1
        path = Path(self.dir) / f"m{self.n}.png"
        write_png_preview(self.scene, pixels, path)
        image = read_png(path)
        path.unlink()
        return image

    def flip(self, test: Optional[np.ndarray], ref: Optional[np.ndarray]) -> Optional[float]:
        if test is None or ref is None:
            return None
        return metrics.flip(test, ref)

    def close(self):
        try:
            os.rmdir(self.dir)
        except OSError:
            pass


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
        sp = self.sp
        natives = {}
        for name, f in self.filters.items():
            eq = native.cycles_equivalent(f)
            if eq is not None:
                natives.setdefault(eq, []).append(name)
        for label, ftype, width in native.BASELINES:  # the baselines are scored too
            natives.setdefault((ftype, width), [])
        for (ftype, width), names in natives.items():
            half = max(1, sp.ref_samples // 2)
            t = time.perf_counter()
            halves = []
            for i in range(2):
                with cycles_seed(self.scene, REFERENCE_SEED_OFFSET + i):
                    halves.append(native.render(self.scene, ftype, width, half).pixels.astype(np.float64))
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

            with cycles_seed(self.scene, REFERENCE_SEED_OFFSET + i):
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
        noise = metrics.rmse(a, b) / 2.0
        return Reference(label, kind, pixels, noise, seconds, self.display.image(pixels))

    # -- natives ------------------------------------------------------------------------------
    def natives_once(self, store: Dict[Tuple[str, int], dict], cold: List[float]) -> None:
        for label, ftype, width in native.BASELINES:
            # An untimed 1-spp render of the same filter absorbs the one-off re-sync after the
            # subpass job changed the film; changing only the sample count costs nothing extra.
            _, seconds, _ = native.render(self.scene, ftype, width, 1)
            cold.append(seconds)
            for k in self.plan.ks:
                spp = k * self.sp.samples
                pixels, seconds, io = native.render(self.scene, ftype, width, spp)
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
        m = metrics.errors(image, ref.pixels, ROW_ERRORS)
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
        native.render(self.scene, "BOX", 1.0, 1)
        render_job(self.scene, SamplingSettings(pattern="random", subpasses=1, samples=1, filter="box"))
        self.references()
        jobs = self.jobs()
        # Native repetitions spread evenly between the subpass jobs: side by side in one run.
        slots = sorted({round(i * len(jobs) / (plan.repeats - 1)) for i in range(plan.repeats)})
        while len(slots) < plan.repeats:
            slots.append(len(jobs))
        baselines: Dict[Tuple[str, int], dict] = {}
        self.native_cold: List[float] = []
        custom_rows: List[dict] = []
        for i in range(len(jobs) + 1):
            for _ in range(slots.count(i)):
                self.natives_once(baselines, self.native_cold)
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
        for (label, spp), e in baselines.items():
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


