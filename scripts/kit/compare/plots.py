"""compare.py's pictures: contact sheets (images, crops, error heat maps) with one labelled tile
per method, and the pattern panel (offsets and radial power)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from addon.core import patterns
from kit.plots import pyplot

from .measure import Method


def magnify(image: np.ndarray, factor: int) -> np.ndarray:
    return np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)


def _label(m: Method) -> str:
    seconds = "time unknown (cached)" if not math.isfinite(m.seconds) else f"{m.seconds:.3g} s"
    text = f"{m.name}\n{seconds}  RMSE {m.extra['rmse']:.4g}"
    if m.extra.get("flip") is not None:  # plain F: matplotlib's default font has no ꟻ
        text += f"  FLIP {m.extra['flip']:.3f}"
    return text


def sheet(rows: List[List[Method]], images: Dict[str, np.ndarray], path: Path, title: str,
          crop=None, heat: Optional[Tuple[Dict[str, np.ndarray], float]] = None,
          label: Callable[[Method], str] = _label) -> Path:
    """One tile per method, a row per pattern (then natives, then references), each labelled
    by ``label`` (default: name, seconds, RMSE, ꟻLIP)."""
    plt = pyplot()
    n_rows, n_cols = len(rows), max(len(r) for r in rows)
    sample = next(iter(images.values()))
    h, w = sample.shape[:2]
    tile_w = max(w / 100.0, 2.6)  # inches: native size at 100 dpi, never too small for labels
    tile_h = tile_w * h / w + 0.55
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(tile_w * n_cols + (1.0 if heat else 0), tile_h * n_rows + 0.5),
                             squeeze=False, dpi=100, layout="constrained")
    shown = None
    for i, row in enumerate(rows):
        for j in range(n_cols):
            ax = axes[i][j]
            ax.set_axis_off()
            if j >= len(row):
                continue
            m = row[j]
            if heat is not None:
                maps, vmax = heat
                shown = ax.imshow(maps[m.name], cmap="inferno", vmin=0.0, vmax=vmax, interpolation="nearest")
            else:
                ax.imshow(np.clip(images[m.name], 0, 1), interpolation="nearest")
                if crop is not None and m.kind == "reference":
                    x0, y0, x1, y1 = crop
                    ax.add_patch(plt.Rectangle((x0 - 0.5, y0 - 0.5), x1 - x0, y1 - y0, fill=False,
                                               edgecolor="#ff3030", linewidth=1.0))
            ax.set_title(label(m), fontsize=7)
    fig.suptitle(title, fontsize=9)
    if heat is not None and shown is not None:
        bar = fig.colorbar(shown, ax=axes.ravel().tolist(), shrink=0.8)
        bar.set_label(f"|error| luminance, linear (scale clipped at the 99.5th percentile, {heat[1]:.3g})",
                      fontsize=7)
    fig.savefig(str(path), dpi=100)
    plt.close(fig)
    return path


RADIAL_SETS = 16  # one K-point set has a periodogram too noisy to read; average a few seeds


def pattern_panel(names: Sequence[str], k: int, seed: int, pattern_params: Dict[str, Dict], path: Path) -> Path:
    """For each pattern: its K offsets (with the toroidal neighbours faint) and its radial power."""
    from addon.core import analysis

    plt = pyplot()
    fig, axes = plt.subplots(2, len(names), figsize=(3.0 * len(names), 6.2), squeeze=False, layout="constrained")
    for j, name in enumerate(names):
        pts = patterns.generate(name, k, seed=seed, **pattern_params[name])
        ax = axes[0][j]
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                if dx or dy:
                    ax.scatter(pts[:, 0] + dx, pts[:, 1] + dy, s=6, color="0.75", linewidths=0)
        ax.scatter(pts[:, 0], pts[:, 1], s=10, color="#d9480f", linewidths=0)
        ax.add_patch(plt.Rectangle((0, 0), 1, 1, fill=False, edgecolor="0.3"))
        ax.set_xlim(-0.25, 1.25)
        ax.set_ylim(1.25, -0.25)  # raster y down, like the offsets inside a pixel
        ax.set_aspect("equal")
        ax.set_xticks([0, 1])
        ax.set_yticks([0, 1])
        rho = analysis.relative_radius(pts) if len(pts) > 1 else math.nan
        ax.set_title(f"{name}, K = {k}\nrelative radius ρ = {rho:.3f}", fontsize=8)
        freq, power = radial_power(analysis, name, k, seed, pattern_params[name])
        ax = axes[1][j]
        ax.plot(freq, power, color="#1c7ed6", linewidth=1.0)
        ax.axhline(1.0, color="0.6", linewidth=0.6, linestyle="--")  # white noise
        ax.set_ylim(bottom=0.0)
        ax.set_xlabel("frequency (cycles per pixel)", fontsize=7)
        ax.set_ylabel("radially averaged power", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_title(f"mean of {RADIAL_SETS} sets of {k} points", fontsize=8)
    fig.savefig(str(path), dpi=100)
    plt.close(fig)
    return path


def radial_power(analysis, name: str, k: int, seed: int, params: Dict) -> Tuple[np.ndarray, np.ndarray]:
    sets = [patterns.generate(name, k, seed=seed + i, **params) for i in range(RADIAL_SETS)]
    freq, power = analysis.radial_power(sets)
    return np.asarray(freq), np.asarray(power)




def crop_sheet(methods: Sequence[Method], rows: List[List[Method]], display: Dict[str, np.ndarray],
               crop: Tuple[int, int, int, int], factor: int, out: Path, title: str,
               label: Callable[[Method], str] = _label) -> Path:
    """Every method's crop magnified, one PNG each in ``out``/crops/, and their contact sheet."""
    plt = pyplot()
    x0, y0, x1, y1 = crop
    crops = {}
    for name, img in display.items():
        crops[name] = magnify(img[y0:y1, x0:x1], factor)
        m = next(m for m in methods if m.name == name)
        plt.imsave(str(out / "crops" / f"{m.slug}.png"), np.clip(crops[name], 0, 1))
    return sheet(rows, crops, out / "crops.png",
                 f"{title}\ncrop x {x0}–{x1}, y {y0}–{y1}, nearest-neighbour ×{factor}", label=label)
