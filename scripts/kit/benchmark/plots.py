"""The benchmark's plots: per scene and filter, error against the time a user pays (log-log)."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List

from addon.core import patterns
from kit.plots import pyplot

from .analysis import native_for
from .plan import Plan
from .scene import Reference


def plot(rows: List[dict], refs: Dict[str, Dict[str, Reference]], plan: Plan, folder: Path) -> List[str]:
    plt = pyplot()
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
            for label in native_for(filt):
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


