"""Draw the render's data flow (sources -> Film -> sinks) for docs/design.md.

    .venv/bin/python scripts/draw_flow.py --out docs/images/flow.png
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

SOURCES = [
    ("Cycles renderer", "blender/jobs/subpass_job.py\n(the only bpy source)"),
    ("Subpass cache", "blender/jobs/cache_source.py\ncore/refilter.py (no bpy)"),
    ("Farm partials", "core/partial.py\n(scripts/merge.py)"),
    ("Dask workers", "farm/dask_render.py"),
]
SINKS = [
    ("EXR / PNG writers", "blender/output.py, core/exr_io.py"),
    ("Denoiser", "blender/denoise.DenoiseSink"),
    ("Panel preview", "blender/ui/result_image.py"),
    ("Progress, stop line", "core/render_log.py\ncore/interrupts.py"),
]


def box(ax, x, y, w, h, title, text, colour):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02,rounding_size=0.04",
                                fc=colour, ec="#333333", lw=1.2))
    ax.text(x + w / 2, y + h * 0.66, title, ha="center", va="center", fontsize=11, weight="bold")
    ax.text(x + w / 2, y + h * 0.3, text, ha="center", va="center", fontsize=7.5, family="monospace")


def arrow(ax, a, b, label=None):
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle="-|>", mutation_scale=14, lw=1.2, color="#444444"))
    if label:
        ax.text((a[0] + b[0]) / 2, (a[1] + b[1]) / 2 + 0.08, label, ha="center", fontsize=8, style="italic")


def draw(out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(12, 6.2))
    ax.set_xlim(0, 12)
    ax.set_ylim(0, 6.2)
    ax.axis("off")
    w, h, gap = 3.0, 0.95, 0.35
    top = 5.0
    for i, (title, text) in enumerate(SOURCES):
        y = top - i * (h + gap)
        box(ax, 0.2, y, w, h, title, text, "#dbe9f6")
        arrow(ax, (0.2 + w, y + h / 2), (4.5, 3.0), "SubpassSample" if i == 0 else None)
    box(ax, 4.5, 1.6, 3.0, 2.8, "Film", "core/film.py  (pure NumPy)\n\nFilmGeometry: rect, border, crop\n"
        "Combined Accumulator\nPassSet: passes, Cryptomatte\nsensors: HalfImages, DenoiseInput\n"
        "stats: guard, clamp, uncovered", "#fde9c9")
    box(ax, 4.5, 4.75, 3.0, 0.95, "Planner", "blender/jobs/planners.py: uniform\nadaptive_job.AdaptivePlanner"
        "\n(noise probe first: probe_step.py)", "#f3e0f0")
    arrow(ax, (4.5, 5.2), (3.2, 5.45), "Task")
    for i, (title, text) in enumerate(SINKS):
        y = top - i * (h + gap)
        box(ax, 8.8, y, w, h, title, text, "#e2f3df")
        arrow(ax, (7.5, 3.0), (8.8, y + h / 2), "FilmResult" if i == 0 else None)
    box(ax, 4.5, 0.15, 3.0, 0.95, "Capabilities", "core/capabilities.py\nwhat combines with what", "#eeeeee")
    ax.text(6.0, 6.05, "sources  \u2192  Film  \u2192  sinks", ha="center", fontsize=14, weight="bold")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "images" / "flow.png"))
    args = p.parse_args(argv)
    print(draw(Path(args.out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
