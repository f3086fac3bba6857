"""The comparison itself, in its order: references, the tested patterns, Cycles' native
baselines, then the scores and every output file."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Dict, List

import numpy as np

from addon.core import filters
from addon.core.cli import parse_names
from addon.core.reconstruct import NEGATIVE_TEXT
from addon.core.settings import SamplingSettings
from kit import metrics, native
from kit.plots import read_png
from kit.seeds import REFERENCE_SEED_OFFSET, cycles_seed

from . import measure, plots, report
from .measure import Method
from .options import REFERENCE_PATTERN, Spec, check_modes_available, parse_crop, parse_methods, settings_for
from .render import Eta, Renderer


class Comparison:
    def __init__(self, scene, args, out: Path, cache: Path):
        self.scene = scene
        self.args = args
        self.out = out
        self.specs = parse_methods(args.patterns)
        self.pattern_names = [spec.label for spec in self.specs]  # "best-candidate@atlas"
        self.filter_names = parse_names(args.filters, filters.FILTERS, "filter", "--filters")
        self.ref_samples = args.reference_samples or args.samples
        # Validate every combination before rendering anything.
        self.settings = {(spec.label, f): settings_for(args, spec.pattern, f)
                         for spec in self.specs for f in self.filter_names}
        self._check_mapped()
        self.ref_settings = {f: settings_for(args, REFERENCE_PATTERN, f, args.reference_subpasses, self.ref_samples)
                             for f in self.filter_names}
        self.native_ref_filter = {}  # native label -> filter name its error is measured against
        for label, ftype, width in native.BASELINES:
            match = next((f for f in self.filter_names
                          if native.cycles_equivalent(self.ref_settings[f].make_filter()) == (ftype, width)), None)
            if match is None:  # score the native baseline against its own filter all the same
                match = "box" if ftype == "BOX" else "cycles-blackman-harris"
                params = {} if ftype == "BOX" else {"cycles_width": width}
                # Not from the flags: --radius or --cycles-width are for the filters under test.
                self.ref_settings[match] = SamplingSettings(
                    pattern=REFERENCE_PATTERN, subpasses=args.reference_subpasses, samples=self.ref_samples,
                    seed=args.seed, filter=match, filter_params=params, negative=args.negative)
            self.native_ref_filter[label] = match
        self.cross = []
        if not args.no_cross_check:
            for f, s in self.ref_settings.items():
                eq = native.cycles_equivalent(s.make_filter())
                if eq is not None and eq not in [c[1] for c in self.cross]:
                    self.cross.append((f, eq))
        r = scene.render
        self.width = r.resolution_x * r.resolution_percentage // 100
        self.height = r.resolution_y * r.resolution_percentage // 100
        self.crop = parse_crop(args.crop, self.width, self.height)
        k, n, kr, nr = args.subpasses, args.samples, args.reference_subpasses, self.ref_samples
        total = kr * nr * (1 + len(self.cross)) + len(self.pattern_names) * k * n + len(native.BASELINES) * k * n
        self.eta = Eta(total, args.quiet)
        self.renderer = Renderer(scene, cache, self.eta)
        self.methods: List[Method] = []
        self.references: Dict[str, Method] = {}
        self.cross_checks: List[dict] = []

    # -- rendering passes ---------------------------------------------------------------------
    def run_references(self) -> None:
        with cycles_seed(self.scene, REFERENCE_SEED_OFFSET):
            for i, (f, s) in enumerate(self.ref_settings.items()):
                out, render_s = self.renderer.custom(s, f"reference ({REFERENCE_PATTERN}, K={s.subpasses})", i > 0)
                m = self._method(f"reference + {f}", "reference", REFERENCE_PATTERN, f, out, render_s, s)
                m.reference = m.name
                self.references[f] = m
                self.methods.append(m)
            for f, (ftype, width) in self.cross:
                spp = self.args.reference_subpasses * self.ref_samples
                pixels, _, _ = self.renderer.native(ftype, width, spp, f"cross-check: Cycles {ftype} {width:g}")
                stats = metrics.errors(self.references[f].pixels, pixels, measure.LINEAR_ERRORS)
                self.cross_checks.append({"filter": f, "cycles_filter": ftype, "cycles_width": width,
                                          "samples": spp, **{k: report.json_number(v) for k, v in stats.items()}})
                self._say(f"cross-check {f} reference vs Cycles {ftype} {width:g} at {spp} spp: "
                          f"RMSE {stats['rmse']:.4g} (relative {stats['relative_rmse']:.3%}), "
                          f"max {stats['max_error']:.4g}")

    def _check_mapped(self) -> None:
        """Mode 'mapped' renders each filter without negative lobes on its own (Cycles' film
        averages importance-sampled samples) and skips the others; it needs at least one."""
        from addon.core.modes import mapped_problem  # imports no bpy

        for spec in self.specs:
            if spec.mode != "mapped":
                continue
            names = self._filters_of(spec)
            if not names:
                raise ValueError(f"--patterns {spec.label!r}: mode 'mapped' takes filters without negative "
                                 f"lobes only, and --filters {self.args.filters!r} has none")
            problem = mapped_problem(self.settings[(spec.label, names[0])])
            if problem:
                raise ValueError(f"--patterns {spec.label!r}: {problem}")

    def _filters_of(self, spec: Spec) -> List[str]:
        if spec.mode != "mapped":
            return self.filter_names
        return [f for f in self.filter_names if filters.importance_problem(self.settings[(spec.label, f)].make_filter()) is None]

    def run_custom(self) -> None:
        for spec in self.specs:
            p = spec.label
            if spec.per_pixel:
                self._run_per_pixel(spec)
                continue
            for i, f in enumerate(self.filter_names):
                s = self.settings[(p, f)]
                out, render_s = self.renderer.custom(s, f"{p} (K={s.subpasses}, N={s.samples})", i > 0)
                m = self._method(f"{p} + {f}", "custom", spec.pattern, f, out, render_s, s)
                m.reference = self.references[f].name
                m.series = p
                self.methods.append(m)
            self.eta.log(f"{p}: re-filtered with {len(self.filter_names)} filters")

    def _run_per_pixel(self, spec: Spec) -> None:
        p = spec.label
        names = self._filters_of(spec)
        settings_list = [self.settings[(p, f)] for f in names]
        # Mapped: one render per filter (the filter shapes the samples); else one for all.
        groups = [[s] for s in settings_list] if spec.mode == "mapped" else [settings_list]
        rendered, done = 0, iter(names)
        for group in groups:
            s = group[0]
            out, images, rec, render_s = self.renderer.per_pixel(spec, group, f"{p} (K={s.subpasses}, N={s.samples})")
            rendered += out.rendered
            for i, (pixels, rec_s, sf) in enumerate(zip(images, rec, group)):
                f = next(done)
                m = Method(f"{p} + {f}", "custom", spec.pattern, f, pixels, render_s + rec_s, render_s, rec_s,
                           out.rendered if i == 0 else 0, 0, spp=sf.subpasses * sf.samples,
                           extra={"filter_spec": repr(sf.make_filter()),
                                  "atlas_group": out.metadata.get("atlas_group")},
                           mode=spec.mode, series=p)
                m.reference = self.references[f].name
                self.methods.append(m)
        skipped = [f for f in self.filter_names if f not in names]
        self.eta.log(f"{p}: {rendered} Cycles renders, {len(names)} filters"
                     + (f" (mode 'mapped' skips {', '.join(skipped)}: negative lobes)" if skipped else ""))

    def run_native(self) -> None:
        spp = self.args.subpasses * self.args.samples
        for label, ftype, width in native.BASELINES:
            pixels, seconds, cached = self.renderer.native(ftype, width, spp, f"Cycles native {label}")
            m = Method(f"cycles native {label}", "native", None, label, pixels, seconds, seconds, 0.0,
                       0 if cached else 1, 1 if cached else 0, spp=spp,
                       extra={"filter_spec": f"Cycles {ftype} width {width:g}"}, mode=None)
            m.reference = self.references[self.native_ref_filter[label]].name
            self.methods.append(m)

    def _method(self, name, kind, pattern, f, out, render_s, s) -> Method:
        rec = out.timings["reconstruct"] + out.timings["cache"]
        return Method(name, kind, pattern, f, out.pixels, render_s + rec, render_s, rec, out.rendered, out.cached,
                      spp=s.subpasses * s.samples, extra={"filter_spec": repr(s.make_filter())})

    # -- outputs ------------------------------------------------------------------------------
    def write_outputs(self) -> dict:
        from addon.blender.output import write_png_preview

        for sub in ("images", "crops"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        by_name = {m.name: m for m in self.methods}
        display = {}
        for m in self.methods:
            path = write_png_preview(self.scene, m.pixels, self.out / "images" / f"{m.slug}.png")
            display[m.name] = read_png(path)
        self.eta.log(f"wrote {len(self.methods)} images through the view transform "
                     f"{self.scene.view_settings.view_transform!r}")
        measure.score(self.methods, display)
        scored = [m for m in self.methods if m.kind != "reference"]
        signed = measure.signed_luminance_errors(scored, by_name)
        source = "command line" if self.crop else "auto: highest error variance between methods"
        crop = self.crop or measure.auto_crop(signed, self.args.crop_size)
        rows = self._rows()
        s = self.settings[(self.pattern_names[0], self.filter_names[0])]
        title = (f"{self.scene.name}: {self.width}×{self.height}, K={s.subpasses} × N={s.samples} "
                 f"= {s.subpasses * s.samples} spp; reference {REFERENCE_PATTERN} K={self.args.reference_subpasses}")
        title = verdict(scored) + "\n" + title + "\n" + NEGATIVE_TEXT[s.negative]
        files = {"contact_sheet": plots.sheet(rows, display, self.out / "contact_sheet.png", title, crop=crop)}
        files["crops"] = plots.crop_sheet(self.methods, rows, display, crop, self.args.magnify, self.out, title)
        heat = {m.name: metrics.error_luminance(m.pixels, by_name[m.reference].pixels) for m in scored}
        vmax = float(np.percentile(np.concatenate([e.ravel() for e in heat.values()]), 99.5)) or 1e-6
        heat_rows = [[m for m in row if m.kind != "reference"] for row in rows]
        files["heatmaps"] = plots.sheet([r for r in heat_rows if r], display, self.out / "heatmaps.png",
                                        title + " — |error| vs reference", heat=(heat, vmax))
        # One panel per pattern: the per-pixel modes use the same pattern's image-plane version.
        params = {}
        for spec in self.specs:
            params.setdefault(spec.pattern, self.settings[(spec.label, self.filter_names[0])].pattern_params)
        files["patterns"] = plots.pattern_panel(list(params), self.args.subpasses, self.args.seed, params,
                                                self.out / "patterns.png")
        self.eta.log("wrote contact sheet, crops, heat maps and pattern panel")
        return report.build(self, crop, source, files)

    def _rows(self) -> List[List[Method]]:
        rows = [[m for m in self.methods if m.kind == "custom" and m.series == p] for p in self.pattern_names]
        rows.append([m for m in self.methods if m.kind == "native"])
        rows.append([m for m in self.methods if m.kind == "reference"])
        return rows

    def _say(self, text: str) -> None:
        if not self.args.quiet:
            print(text, flush=True)


# -- the whole run ----------------------------------------------------------------------------
def run(args) -> dict:
    """The comparison ``args`` (compare.py's, checked) ask for; writes every file -> the report."""
    t0 = time.perf_counter()
    # Names and flags first: a typo should not wait for a scene to load.
    specs = parse_methods(args.patterns)
    parse_names(args.filters, filters.FILTERS, "filter", "--filters")
    check_modes_available(specs)
    out = Path(args.out)
    from addon.blender.scene_loading import apply_size_overrides, open_scene

    scene = open_scene(args.blend)
    apply_size_overrides(scene, args.resolution, args.percentage)
    scene.render.use_border = False  # every method is compared on the whole frame
    check_modes_available(specs, scene)  # what the OSL camera cannot reproduce of this camera
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else out / "cache"
    if cache.exists() and not cache.is_dir():
        raise ValueError(f"--cache {str(cache)!r} exists and is not a folder")
    comparison = Comparison(scene, args, out, cache)
    comparison.run_references()
    comparison.run_custom()
    comparison.run_native()
    result = comparison.write_outputs()
    result["total_seconds"] = round(time.perf_counter() - t0, 3)
    (out / "results.json").write_text(json.dumps(result, indent=1, allow_nan=False))
    (out / "results.md").write_text(report.markdown(result))
    return result




def verdict(scored) -> str:
    """One line per reference filter that Cycles also renders natively: ours (the lowest error of
    our methods) against Cycles' own, in error and in time, saying which one wins each."""
    parts = []
    groups = {}
    for m in scored:
        groups.setdefault(m.reference, []).append(m)
    for ref, rows in groups.items():
        native = [m for m in rows if m.kind == "native"]
        ours = sorted((m for m in rows if m.kind == "custom"), key=lambda m: m.extra["rmse"])
        if not native or not ours:
            continue
        n, o = native[0], ours[0]
        err = "lower error" if o.extra["rmse"] < n.extra["rmse"] else "HIGHER error"
        speed = o.seconds / n.seconds if n.seconds > 0 else float("inf")
        parts.append(f"{o.name}: {err} than {n.name} (RMSE {o.extra['rmse']:.3f} against "
                     f"{n.extra['rmse']:.3f}), {speed:.1f}x its time ({o.seconds:.2f} s against {n.seconds:.2f} s)")
    return "\n".join(parts) if parts else "no Cycles render of the same filter to compare with"
