"""scripts/equal_time.py's run, in its order: references (cached), the timed renders (never
cached), the scores, the pictures and the reports.  The arithmetic (samples that fit a time, the
equal-time run, noise removal, the verdict) is in ``equal_time``."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from addon.core import exr_io, filters
from addon.core.cli import parse_names
from addon.core.reconstruct import NEGATIVE_TEXT
from addon.core.settings import SamplingSettings
from kit import metrics, native
from kit.jobs import render_job
from kit.plots import read_png
from kit.seeds import REFERENCE_SEED_OFFSET, cycles_seed

from . import equal_time as et
from . import plots
from .measure import Method, auto_crop
from .options import parse_crop, settings_for
from .render import Eta, Renderer

# Cycles' default pixel filter (Film panel) and sampling pattern: the baseline.
CYCLES_FILTER = ("BLACKMAN_HARRIS", 1.5)
CYCLES_NAME = "Cycles' default"
CYCLES_DETAIL = "Blackman-Harris 1.5, sampling pattern Automatic"
REFERENCE_PATTERN = "jittered"
REFERENCE_PATTERN_SEED = 1000  # away from the tested pattern seed, as in the benchmark
# The verdict's measure.  Path-traced scenes have highlights far above 1 (dof_subject's bokeh
# lights reach about 30): linear RMSE is then the error of a few pixels; x/(1+x) weighs every
# pixel, bounded.  Linear RMSE is reported beside it.
MEASURES = {"rmse_c": ("RMSE of x/(1+x)", metrics.rmse_compressed), "rmse": ("linear RMSE", metrics.rmse)}
VERDICT_MEASURE = "rmse_c"


@dataclass
class Reference:
    name: str
    kind: str  # "native" (Cycles' own render) | "jittered" (our subpasses, many)
    pixels: np.ndarray
    noise: Dict[str, float]  # per measure: the reference's own RMS error, from its two halves
    samples: int
    seconds: float  # rendering it (nan when it came from the cache)
    cached: bool


def filter_text(s: SamplingSettings) -> str:
    """'Blackman-Harris 1.5' for Cycles' own filters (by width), the filter's label otherwise."""
    f = s.make_filter()
    cls = filters.FILTERS[s.filter]
    if s.filter.startswith("cycles-"):
        return f"{cls.label[len('Cycles '):]} {f.params['cycles_width']:g}"
    return cls.label


class EqualTime:
    def __init__(self, scene, args, out: Path, cache: Path, log):
        self.scene, self.args, self.out, self.log = scene, args, out, log
        self.filter_names = parse_names(args.filters, filters.FILTERS, "filter", "--filters")
        self.settings = {f: settings_for(args, args.pattern, f) for f in self.filter_names}
        r = scene.render
        self.width = r.resolution_x * r.resolution_percentage // 100
        self.height = r.resolution_y * r.resolution_percentage // 100
        self.crop = parse_crop(args.crop, self.width, self.height)
        k, n = args.subpasses, args.samples
        self.spp = k * n
        self.ref_half = args.reference_samples // 2
        self.renderer = Renderer(scene, cache, Eta(2 * args.reference_samples + 4 * self.spp, args.quiet))
        self.references: Dict[str, Reference] = {}
        self.ref_of: Dict[str, str] = {}  # filter name (or "cycles") -> reference name
        self.cross_checks: List[dict] = []
        self.methods: List[Method] = []
        self.runs: List[et.NativeRun] = []

    # -- references ---------------------------------------------------------------------------
    def run_references(self) -> None:
        """One jittered subpass reference (two halves) reconstructed with every filter, and with
        Cycles' Blackman-Harris 1.5 for the baseline when no filter is that one; with
        --cycles-reference also Cycles' own render for the filters Cycles has, which then
        becomes their reference, cross-checked against the jittered one."""
        ref_settings = {f: self.settings[f] for f in self.filter_names}
        eq = {f: native.cycles_equivalent(s.make_filter()) for f, s in ref_settings.items()}
        base = next((f for f in self.filter_names if eq[f] == CYCLES_FILTER), None)
        if base is None:
            base = "cycles"
            ref_settings[base] = SamplingSettings(filter="cycles-blackman-harris",
                                                  filter_params={"cycles_width": CYCLES_FILTER[1]},
                                                  negative=self.args.negative)
            eq[base] = CYCLES_FILTER
        self.base = base
        k_half = max(1, self.ref_half // self.args.samples)
        images: Dict[str, list] = {key: [] for key in ref_settings}
        seconds, cached = 0.0, True
        for i in range(2):
            with cycles_seed(self.scene, REFERENCE_SEED_OFFSET + i):
                for j, (key, st) in enumerate(ref_settings.items()):
                    r = dataclasses.replace(st, pattern=REFERENCE_PATTERN, subpasses=k_half,
                                            seed=REFERENCE_PATTERN_SEED + i, pattern_params={})
                    out, sec = self.renderer.custom(r, f"reference ({REFERENCE_PATTERN} K={k_half} × "
                                                       f"N={r.samples}), half {i + 1}", j > 0)
                    images[key].append(out.pixels.astype(np.float64))
                    if j == 0:
                        seconds += sec
                        cached = cached and out.rendered == 0
        samples = 2 * k_half * self.args.samples
        jittered = {}
        for key, st in ref_settings.items():
            name = f"reference: {REFERENCE_PATTERN} + {filter_text(st)}"
            jittered[key] = self._reference(name, "jittered", images[key], samples, seconds, cached)
            self.ref_of[key] = name
        if not self.args.cycles_reference:
            return
        for ftype, width in dict.fromkeys(e for e in eq.values() if e):
            name = f"reference: Cycles {ftype.replace('_', '-').title()} {width:g}"
            halves, seconds, cached = [], 0.0, True
            for i in range(2):
                with cycles_seed(self.scene, REFERENCE_SEED_OFFSET + i):
                    pixels, sec, from_cache = self.renderer.native(ftype, width, self.ref_half, f"{name}, half {i + 1}")
                halves.append(pixels.astype(np.float64))
                seconds, cached = seconds + sec, cached and from_cache
            own = self._reference(name, "native", halves, 2 * self.ref_half, seconds, cached)
            for key in [k for k in ref_settings if eq[k] == (ftype, width)]:
                self.ref_of[key] = name
                self.cross_checks.append(self._cross_check(filter_text(ref_settings[key]), jittered[key], own))

    def _cross_check(self, filter_label: str, mine: "Reference", own: "Reference") -> dict:
        """The jittered reference against Cycles' own: what remains once both noises are out is
        a difference of the converged images."""
        row = {"filter": filter_label, "jittered_samples": mine.samples, "native_samples": own.samples}
        for key, (_, fn) in MEASURES.items():
            raw = fn(mine.pixels, own.pixels)
            row[key] = raw
            row[key + "_without_noise"] = et.without_noise(raw, math.hypot(mine.noise[key], own.noise[key]))
        self.log(f"cross-check {filter_label}: jittered reference against Cycles' own, {MEASURES['rmse_c'][0]} "
                 f"{row['rmse_c']:.4g}, {row['rmse_c_without_noise']:.4g} without both references' noise")
        return row

    def _reference(self, name, kind, halves, samples, seconds, cached) -> Reference:
        a, b = halves
        noise = {key: et.noise_rmse(a, b, fn) for key, (_, fn) in MEASURES.items()}
        ref = Reference(name, kind, ((a + b) / 2.0).astype(np.float32), noise, samples,
                        math.nan if cached else seconds, cached)
        self.references[name] = ref
        self.log(f"{name}: {samples} spp, own noise {MEASURES['rmse_c'][0]} {noise['rmse_c']:.4g}"
                 + (" (cached)" if cached else f" ({seconds:.1f} s)"))
        return ref

    # -- the timed renders --------------------------------------------------------------------
    def _native(self, samples: int) -> Tuple[np.ndarray, et.NativeRun]:
        t, cpu = time.perf_counter(), time.process_time()
        pixels = native.render(self.scene, *CYCLES_FILTER, samples,
                               sampling_pattern=native.DEFAULT_SAMPLING_PATTERN).pixels
        seconds, cpu = time.perf_counter() - t, time.process_time() - cpu
        return pixels, et.NativeRun(samples, seconds, cpu, self._error(pixels, self.ref_of[self.base]))

    def _error(self, pixels: np.ndarray, ref_name: str, key: str = VERDICT_MEASURE) -> float:
        ref = self.references[ref_name]
        return et.without_noise(MEASURES[key][1](pixels, ref.pixels), ref.noise[key])

    def _reset(self) -> None:
        native.reset_session(self.scene, *CYCLES_FILTER, sampling_pattern=native.DEFAULT_SAMPLING_PATTERN)

    def run_timed(self) -> None:
        """Cycles at K·N samples, ours, then Cycles at the samples that fit our time.

        Each timed render follows an untimed 1-sample render of its own kind, so neither pays
        the one-off re-sync after the other changed the film; the scene itself was synced by the
        references (or by the first warm-up).  Before each native one, Cycles' persistent state
        starts over (``native.reset_session``): under blue noise a render after a longer one is
        not the image a fresh render of that many samples gives.  Never from the cache: the
        times are this run's."""
        self._reset()
        natives: Dict[int, np.ndarray] = {}
        pixels, run = self._native(self.spp)
        natives[run.samples] = pixels
        self.runs.append(run)
        self.log(f"{CYCLES_NAME} at {run.samples} spp: {run.seconds:.2f} s, error {run.error:.4g}")
        ours = self._ours()
        t_ours = ours[0].seconds
        while (n := et.next_samples(self.runs, t_ours)) is not None:
            self._reset()
            pixels, run = self._native(n)
            natives[n] = pixels
            self.runs.append(run)
            self.log(f"{CYCLES_NAME} at {n} spp: {run.seconds:.2f} s, error {run.error:.4g} (ours {t_ours:.2f} s)")
        self.equal_time_run = et.equal_time_run(self.runs, t_ours)
        for run in sorted(self.runs, key=lambda r: r is not self.equal_time_run):  # the verdict's first
            tags = [t for t, hit in (("equal time", run is self.equal_time_run),
                                     ("equal samples", run.samples == self.spp)) if hit]
            if not tags:
                continue
            m = Method(f"{CYCLES_NAME}, {run.samples} spp", "native", None, self.base, natives[run.samples],
                       run.seconds, run.seconds, 0.0, 1, 0, reference=self.ref_of[self.base], spp=run.samples,
                       extra={"filter_spec": f"Cycles {CYCLES_FILTER[0]} width {CYCLES_FILTER[1]:g}, "
                                             f"sampling pattern {native.DEFAULT_SAMPLING_PATTERN}",
                              "role": ", ".join(tags), "cpu_seconds": run.cpu_seconds}, mode=None)
            self.methods.append(m)
        self.methods[:0] = ours

    def _ours(self) -> List[Method]:
        from addon.core.reconstruct import Accumulator

        first_name, others = self.filter_names[0], self.filter_names[1:]
        first = self.settings[first_name]
        offsets = first.offsets()
        accs = {f: Accumulator(self.height, self.width, 4, self.settings[f].make_filter(),
                               self.settings[f].negative, alpha_channel=3) for f in others}
        spent = {f: 0.0 for f in others}

        def add(k, image):
            for f, acc in accs.items():
                t = time.perf_counter()
                acc.add(image, tuple(offsets[k]))
                spent[f] += time.perf_counter() - t

        render_job(self.scene, SamplingSettings(pattern="random", subpasses=1, samples=1, filter="box"))
        t, cpu0 = time.perf_counter(), time.process_time()
        out, _, _ = render_job(self.scene, first, on_image=add)
        wall = time.perf_counter() - t - sum(spent.values())
        cpu = time.process_time() - cpu0 - sum(spent.values())
        recon = out.timings["reconstruct"]
        self.log(f"ours ({first.pattern}, K={first.subpasses} × N={first.samples}, {filter_text(first)}): "
                 f"{wall:.2f} s (Cycles {out.timings['cycles']:.2f} s, reconstruction {recon:.3f} s)")
        images = {first_name: (out.pixels, wall, recon)}
        for f, acc in accs.items():
            t = time.perf_counter()
            pixels = np.asarray(acc.result(), dtype=np.float32)
            spent[f] += time.perf_counter() - t
            images[f] = (pixels, wall - recon + spent[f], spent[f])
        methods = []
        for f, (pixels, seconds, rec) in images.items():
            s = self.settings[f]
            methods.append(Method(f"{s.pattern} + {filter_text(s)}", "custom", s.pattern, f, pixels, seconds,
                                  wall - recon, rec, s.subpasses, 0, reference=self.ref_of[f],
                                  spp=s.subpasses * s.samples,
                                  extra={"filter_spec": repr(s.make_filter()), "cpu_seconds": cpu - recon + rec}))
        return methods

    # -- scores and outputs -------------------------------------------------------------------
    def score(self) -> None:
        from addon.blender.output import write_png_preview

        for sub in ("images", "crops"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        ref_methods = [Method(r.name, "reference", REFERENCE_PATTERN if r.kind == "jittered" else None,
                              r.name, r.pixels, r.seconds, r.seconds, 0.0, 0, int(r.cached), reference=r.name,
                              spp=r.samples, mode=None) for r in self.references.values()]
        self.display = {}
        for m in self.methods + ref_methods:
            self.display[m.name] = read_png(write_png_preview(self.scene, m.pixels,
                                                              self.out / "images" / f"{m.slug}.png"))
        for m in self.methods:
            ref = self.references[m.reference]
            for key, (_, fn) in MEASURES.items():
                raw = fn(m.pixels, ref.pixels)
                m.extra[key + "_measured"] = raw
                m.extra[key] = et.without_noise(raw, ref.noise[key])
            m.extra["flip"] = metrics.flip(self.display[m.name], self.display[ref.name])
        for m in self.methods:
            if m.kind == "custom":  # the float image, for a closer look (ours only: Cycles' is Cycles')
                exr_io.write_exr(self.out / "images" / f"{m.slug}.exr", m.pixels, ("R", "G", "B", "A"),
                                 {"method": m.name, "filter_spec": m.extra["filter_spec"],
                                  "seconds": round(m.seconds, 4)})
        self.ref_methods = ref_methods

    def lines(self) -> Tuple[str, str]:
        """The verdict (equal time) and the equal-samples line."""
        ours = self.methods[0]
        cyc = next(m for m in self.methods if m.kind == "native" and "equal time" in m.extra["role"])
        same = next(m for m in self.methods if m.kind == "native" and "equal samples" in m.extra["role"])
        label = MEASURES[VERDICT_MEASURE][0]
        line = et.verdict(ours.name, ours.seconds, ours.extra[VERDICT_MEASURE], f"{CYCLES_DETAIL}",
                          cyc.spp, cyc.seconds, cyc.extra[VERDICT_MEASURE], label)
        # Where ours loses is said as plainly as where it wins: every other filter of ours whose
        # error (against its own filter's reference) is above Cycles' at equal time.
        worse = [m for m in self.methods[1:] if m.kind == ours.kind
                 and m.extra[VERDICT_MEASURE] > cyc.extra[VERDICT_MEASURE]]
        if worse:
            line += ("; ours loses with " + ", ".join(f"{m.name} ({m.extra[VERDICT_MEASURE]:.4g}, {m.seconds:.2f} s)"
                                                      for m in worse)
                     + f" against Cycles' {cyc.extra[VERDICT_MEASURE]:.4g}")
        same_line = (f"At equal samples ({self.spp} spp): {ours.extra[VERDICT_MEASURE] / same.extra[VERDICT_MEASURE]:.2f}× "
                     f"the error of {CYCLES_NAME} ({label} {ours.extra[VERDICT_MEASURE]:.4g} against "
                     f"{same.extra[VERDICT_MEASURE]:.4g}), in {ours.seconds / same.seconds:.2f}× its time "
                     f"({ours.seconds:.2f} s against {same.seconds:.2f} s)")
        return line, same_line

    def pick_crop(self) -> Tuple[Tuple[int, int, int, int], str]:
        if self.crop:
            return self.crop, "command line"
        refs = [self.display[self.ref_of[f]] for f in self.filter_names]
        if len(set(self.ref_of[f] for f in self.filter_names)) > 1:
            # Where the filters' converged images differ most: the detail a sharper filter keeps.
            lum = [r[..., :3] @ metrics.LUMA for r in refs]
            return auto_crop(lum, self.args.crop_size), "auto: where the filters' references differ most"
        errs = [metrics.difference(m.pixels, self.references[m.reference].pixels) @ metrics.LUMA
                for m in self.methods]
        return auto_crop(errs, self.args.crop_size), "auto: highest error variance between methods"

    def write_outputs(self, verdict: str) -> Tuple[dict, Tuple[int, int, int, int], str]:
        crop, source = self.pick_crop()
        custom = [m for m in self.methods if m.kind == "custom"]
        natives = [m for m in self.methods if m.kind == "native"]
        by_name = {r.name: r for r in self.ref_methods}
        wanted = list(dict.fromkeys([self.ref_of[m.filter] for m in custom] + [self.ref_of[self.base]]))
        rows = [custom, natives, [by_name[n] for n in wanted]]
        s = self.settings[self.filter_names[0]]
        title = "\n".join(textwrap.wrap(verdict, 110)) + (
            f"\n{self.scene.name}, {self.width}×{self.height}: ours K={s.subpasses} × N={s.samples}; "
            f"errors {MEASURES[VERDICT_MEASURE][0]} against each filter's reference, its own noise removed"
            f"\n{NEGATIVE_TEXT[s.negative]}")
        files = {"contact_sheet": plots.sheet(rows, self.display, self.out / "contact_sheet.png", title,
                                              crop=crop, label=self._label)}
        files["crops"] = plots.crop_sheet(self.methods + self.ref_methods, rows, self.display, crop,
                                          self.args.magnify, self.out, title, label=self._label)
        return files, crop, source

    def _label(self, m: Method) -> str:
        if m.kind == "reference":
            r = self.references[m.name]
            return (f"{m.name}\n{r.samples} spp, own noise {r.noise[VERDICT_MEASURE]:.4f}"
                    + (" (cached)" if r.cached else f", {r.seconds:.1f} s"))
        role = f"{m.extra['role']}: " if m.extra.get("role") else ""
        return f"{m.name}\n{role}{m.seconds:.2f} s, error {m.extra[VERDICT_MEASURE]:.4f}"


# -- reports ----------------------------------------------------------------------------------
def _num(v):
    if v is None:
        return None
    v = float(v)
    return round(v, 6) if math.isfinite(v) else None


def build_report(c: EqualTime, verdict: str, same: str, files: dict, crop, source, load) -> dict:
    s = c.settings[c.filter_names[0]]
    return {
        "scene": c.scene.name, "blend": c.args.blend, "verdict": verdict, "equal_samples": same,
        "settings": {"resolution": [c.width, c.height], "pattern": s.pattern, "subpasses": s.subpasses,
                     "samples": s.samples, "seed": s.seed, "filters": c.filter_names,
                     "scene_sampling_pattern": c.scene.cycles.sampling_pattern,
                     "cycles_sampling_pattern": native.DEFAULT_SAMPLING_PATTERN,
                     "cycles_filter": list(CYCLES_FILTER), "view_transform": c.scene.view_settings.view_transform},
        "timing": ("wall time of each whole render call in one process, each after an untimed 1-sample "
                   "render of its own kind; ours: its K Cycles renders, their EXR files written and read, "
                   "and its reconstruction; Cycles: its render call, its EXR written and read back"),
        "verdict_measure": MEASURES[VERDICT_MEASURE][0],
        "methods": [{"method": m.name, "kind": m.kind, "filter": m.filter, "role": m.extra.get("role"),
                     "filter_spec": m.extra.get("filter_spec"), "samples_per_pixel": m.spp,
                     "seconds": _num(m.seconds), "cpu_seconds": _num(m.extra.get("cpu_seconds")),
                     "reconstruct_seconds": _num(m.reconstruct_seconds),
                     "reference": m.reference,
                     **{k: _num(m.extra[k]) for k in ("rmse_c", "rmse_c_measured", "rmse", "rmse_measured")},
                     "flip": _num(m.extra.get("flip")), "png": f"images/{m.slug}.png",
                     "crop_png": f"crops/{m.slug}.png"} for m in c.methods],
        "native_runs": [{"samples": r.samples, "seconds": _num(r.seconds), "cpu_seconds": _num(r.cpu_seconds),
                         "rmse_c": _num(r.error), "equal_time": r is c.equal_time_run} for r in c.runs],
        "cycles_seconds_per_sample": _num(et.seconds_per_sample(c.runs)),
        "references": [{"name": r.name, "kind": r.kind, "samples": r.samples, "cached": r.cached,
                        "seconds": _num(r.seconds), **{f"noise_{k}": _num(v) for k, v in r.noise.items()}}
                       for r in c.references.values()],
        "cross_checks": [{k: (_num(v) if isinstance(v, float) else v) for k, v in x.items()}
                         for x in c.cross_checks],
        "crop": {"box": list(crop), "source": source, "magnify": c.args.magnify},
        "load_average": load,
        "files": {k: str(Path(v).relative_to(c.out)) for k, v in files.items()},
    }


def markdown(report: dict) -> str:
    s = report["settings"]
    lines = [f"# Equal time against Cycles: {report['scene']}", "", f"**{report['verdict']}.**", "",
             report["equal_samples"] + ".", "",
             f"{s['resolution'][0]}×{s['resolution'][1]}. Ours: {s['pattern']}, K = {s['subpasses']} subpasses × "
             f"N = {s['samples']} samples (the scene's sampling pattern, {s['scene_sampling_pattern']}). "
             f"{CYCLES_NAME}: {CYCLES_DETAIL} ({s['cycles_sampling_pattern']}). Adaptive sampling and "
             "denoising off on both sides.", "",
             f"Timed: {report['timing']}. Cycles' runs: "
             + ", ".join(f"{r['samples']} spp in {r['seconds']:.2f} s, error {_f(r['rmse_c'])}"
                         + (" (the equal-time run)" if r["equal_time"] else "") for r in report["native_runs"])
             + f" ({report['cycles_seconds_per_sample'] * 1000:.1f} ms per sample pooled), in that order; "
             "each run is tried at the samples that fit our time at the pooled rate until one takes 3 % "
             "less to 8 % more, and Cycles' equal-time result is its lowest error among the runs that "
             "took at most 8 % more than ours (its Automatic pattern is at its best at powers of two). "
             "Load average "
             f"(1 min) {report['load_average']['start']:.2f} at the start, {report['load_average']['end']:.2f} "
             "at the end; CPU seconds (the process, every thread) are less sensitive to other jobs on the "
             "machine and are reported only.", "",
             f"Errors against each filter's reference, its own noise removed (√(RMSE² − noise²)); "
             "measured: before the removal.", "",
             "| method | spp | seconds | CPU seconds | RMSE of x/(1+x) | measured | linear RMSE | measured | ꟻLIP | reference |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for m in report["methods"]:
        role = f" ({m['role']})" if m["role"] else ""
        lines.append(f"| {m['method']}{role} | {m['samples_per_pixel']} | {m['seconds']:.3f} | "
                     f"{_f(m['cpu_seconds'])} | {_f(m['rmse_c'])} | "
                     f"{_f(m['rmse_c_measured'])} | {_f(m['rmse'])} | {_f(m['rmse_measured'])} | "
                     f"{_f(m['flip'])} | {m['reference']} |")
    lines += ["", "| reference | kind | spp | own noise, x/(1+x) | own noise, linear | seconds |",
              "|---|---|---:|---:|---:|---:|"]
    for r in report["references"]:
        secs = "cached" if r["cached"] else f"{r['seconds']:.1f}"
        lines.append(f"| {r['name']} | {r['kind']} | {r['samples']} | {_f(r['noise_rmse_c'])} | "
                     f"{_f(r['noise_rmse'])} | {secs} |")
    for x in report["cross_checks"]:
        lines += ["", f"Cross-check: the jittered reference with {x['filter']} against Cycles' own "
                  f"{x['native_samples']}-spp render: RMSE of x/(1+x) {_f(x['rmse_c'])}, "
                  f"{_f(x['rmse_c_without_noise'])} without both references' noise (linear {_f(x['rmse'])}, "
                  f"{_f(x['rmse_without_noise'])})."]
    lines += ["", f"Crop ({report['crop']['source']}): {report['crop']['box']}", ""]
    return "\n".join(lines)


def _f(v) -> str:
    return "–" if v is None else f"{v:.4g}"


# -- the whole run ----------------------------------------------------------------------------
def run(args) -> dict:
    from addon.blender.scene_loading import apply_size_overrides, open_scene

    t0 = time.perf_counter()
    load_start = os.getloadavg()[0]
    parse_names(args.filters, filters.FILTERS, "filter", "--filters")  # a typo should not wait for Blender
    out = Path(args.out)
    scene = open_scene(args.blend)
    apply_size_overrides(scene, args.resolution, args.percentage)
    scene.render.use_border = False
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else out / "cache"
    if cache.exists() and not cache.is_dir():
        raise ValueError(f"--cache {str(cache)!r} exists and is not a folder")

    def log(text):
        if not args.quiet:
            print(text, flush=True)

    c = EqualTime(scene, args, out, cache, log)
    c.run_references()
    c.run_timed()
    c.score()
    verdict, same = c.lines()
    load = {"start": round(load_start, 2), "end": round(os.getloadavg()[0], 2)}
    files, crop, source = c.write_outputs(verdict)
    report = build_report(c, verdict, same, files, crop, source, load)
    report["total_seconds"] = round(time.perf_counter() - t0, 3)
    exr_io.write_atomic(out / "results.json", json.dumps(report, indent=1, allow_nan=False))
    exr_io.write_atomic(out / "results.md", markdown(report))
    return report
