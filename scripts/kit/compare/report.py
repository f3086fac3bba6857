"""compare.py's results.json (``build``, one row per method) and results.md (``markdown``)."""
from __future__ import annotations

import math
from pathlib import Path

from kit.seeds import REFERENCE_SEED_OFFSET

from .measure import LINEAR_ERRORS, Method
from .options import REFERENCE_PATTERN


def build(c, crop, source: str, files: dict) -> dict:
    """The report of the comparison ``c`` (a ``comparison.Comparison`` whose outputs are written)."""
    s = c.settings[(c.pattern_names[0], c.filter_names[0])]
    r = c.renderer
    return {
        "scene": c.scene.name,
        "blend": c.args.blend,
        "settings": {"resolution": [c.width, c.height], "subpasses": s.subpasses, "samples": s.samples,
                     "seed": s.seed, "patterns": c.pattern_names, "filters": c.filter_names,
                     "modes": {spec.label: spec.mode for spec in c.specs},
                     "view_transform": c.scene.view_settings.view_transform,
                     "cycles_seed": c.scene.cycles.seed},
        "reference": {"pattern": REFERENCE_PATTERN, "subpasses": c.args.reference_subpasses,
                      "samples": c.ref_samples,
                      "cycles_seed": c.scene.cycles.seed + REFERENCE_SEED_OFFSET},
        "methods": [method_row(m, c.out) for m in c.methods],
        "cross_checks": c.cross_checks,
        "crop": {"box": list(crop), "source": source, "magnify": c.args.magnify},
        "renders": {"subpasses_rendered": r.subpasses_rendered, "subpasses_cached": r.subpasses_cached,
                    "native_rendered": r.native_rendered, "native_cached": r.native_cached,
                    "per_pixel_rendered": r.per_pixel_rendered},
        "flip_available": any(m.extra.get("flip") is not None for m in c.methods),
        "files": {k: str(Path(v).relative_to(c.out)) for k, v in files.items()},
    }


def method_row(m: Method, out: Path) -> dict:
    return {
        "method": m.name, "kind": m.kind, "pattern": m.pattern, "mode": m.mode, "filter": m.filter,
        "reference": m.reference, "samples_per_pixel": m.spp,
        "seconds": json_number(m.seconds), "render_seconds": json_number(m.render_seconds),
        "reconstruct_seconds": json_number(m.reconstruct_seconds),
        "rendered": m.rendered, "cached": m.cached,
        **{k: json_number(v) for k, v in m.extra.items() if k in (*LINEAR_ERRORS, "display_rmse", "flip")},
        "png": str((out / "images" / f"{m.slug}.png").relative_to(out)),
        "crop_png": str((out / "crops" / f"{m.slug}.png").relative_to(out)),
        **{k: v for k, v in m.extra.items() if k in ("filter_spec", "atlas_group") and v is not None},
    }


def json_number(v):
    """A JSON number: rounded to 6 decimals, None for a missing or non-finite one."""
    if v is None:
        return None
    v = float(v)
    return round(v, 6) if math.isfinite(v) else None


def markdown(report: dict) -> str:
    s = report["settings"]
    lines = [
        f"# Sampling comparison: {report['scene']}",
        "",
        f"{s['resolution'][0]}×{s['resolution'][1]}, K = {s['subpasses']} subpasses × N = {s['samples']} "
        f"samples ({s['subpasses'] * s['samples']} per pixel), pattern seed {s['seed']}. "
        f"Reference: {report['reference']['pattern']}, K = {report['reference']['subpasses']} × "
        f"N = {report['reference']['samples']}, same filter as the method. RMSE and max error on "
        "linear RGB; display RMSE and ꟻLIP (LDR) on the view-transformed 8-bit images.",
        "",
        "| method | kind | seconds | RMSE | max error | display RMSE | ꟻLIP |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in report["methods"]:
        lines.append("| {} | {} | {} | {} | {} | {} | {} |".format(
            row["method"], row["kind"], _fmt(row["seconds"], ".3g"), _fmt(row["rmse"], ".4g"),
            _fmt(row["max_error"], ".4g"), _fmt(row["display_rmse"], ".4g"), _fmt(row.get("flip"), ".4f")))
    if report["cross_checks"]:
        lines += ["", "## References vs Cycles' native render", "",
                  "| filter | Cycles filter | samples | RMSE | relative RMSE | max error |",
                  "|---|---|---:|---:|---:|---:|"]
        for c in report["cross_checks"]:
            lines.append(f"| {c['filter']} | {c['cycles_filter']} {c['cycles_width']:g} | {c['samples']} | "
                         f"{_fmt(c['rmse'], '.4g')} | {_fmt(c['relative_rmse'], '.4g')} | {_fmt(c['max_error'], '.4g')} |")
    per_pixel = sorted({m for m in s.get("modes", {}).values() if m != "shift"})
    if per_pixel:
        lines += ["", "`pattern@" + "`, `pattern@".join(per_pixel) + "`: per-pixel offsets (the pattern's "
                  "image-plane version) through the OSL offset camera, rendered once and reconstructed "
                  "with every filter; no suffix: camera-shift subpasses (mode `shift`)."]
    lines += ["", f"Crop ({report['crop']['source']}): {report['crop']['box']}", ""]
    return "\n".join(lines)


def _fmt(v, spec: str) -> str:
    return "–" if v is None else format(v, spec)


