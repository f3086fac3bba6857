"""The error-aware film against the plain reconstruction and native Cycles (docs/error.md).

    .venv/bin/python scripts/bench_error.py [--size 320x240] [--k 16] [--n 4] [--ref-spp 2048]
        [--scenes room_corner,dof_subject,interior,showroom,fence,text,zone_plate,checker_horizon]
        [--out bench_out/error]

Per scene, in one process and in this order, so that both sides see the same machine load:

* Native Cycles, Blackman-Harris 1.5 (the same filter as ours), at K x N samples, after an
  untimed 1-sample render; timed: the render call and its EXR read back.  Native and ours
  alternate over --rounds rounds, and the times are each side's median.
* Ours: K subpasses of N samples (best candidate, the noise probe on as render.py runs it),
  Blackman-Harris 1.5, through the film:
  ``--support fixed`` (plain) and ``--support auto``, both from the same subpasses, with the
  Error pass.  Timed: the job (K Cycles renders, their EXRs, the reconstruction), plus the
  selection's own time (the auto result's time over the plain result's), which is also reported
  against the K renders' time.
* The reference: native Cycles at --ref-spp as two halves of different seeds (no tested render
  uses them).  Half their RMS difference is its noise; every RMSE here has it taken out,
  sqrt(max(0, rmse^2 - noise^2)), tile by tile too.

Errors on linear RGB clipped to [0, 4] (as the Error pass estimates them).  Equal-time RMSE:
ours / native x sqrt(our time / native time), i.e. native given our time at its 1/sqrt(t) rate.
Prediction: the Error pass's RMS against the measured RMSE of the image it describes, and the
correlation of both per 16x16 tile.  FLIP (LDR, sRGB-encoded clip) when flip-evaluator is
installed.  The times are in-process render calls on both sides, not whole processes (the
process start and scene load are the same for both and are left out).

Writes results.json, results.md and error_maps.png (per scene: plain error, auto error, Error
pass, selection) under --out.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

import kit.bootstrap  # noqa: F401  the repository root on sys.path
import bpy  # noqa: E402

from addon.core import error as core_error  # noqa: E402
from addon.core.film import Film, SubpassSample  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402
from addon.core.srgb_png import srgb_encode  # noqa: E402
from kit import metrics, native  # noqa: E402
from kit.bootstrap import ROOT  # noqa: E402
from kit.cli import main_exit, user_errors  # noqa: E402
from kit.jobs import render_job  # noqa: E402
from kit.plots import pyplot  # noqa: E402

FILTER = "cycles-blackman-harris"
PATH_TRACED = ("room_corner", "dof_subject", "interior", "showroom")
DETAIL = ("fence", "text", "zone_plate", "checker_horizon")
REF_SEEDS = (7919, 7927)
TILE = 16
TARGET = {"room_corner": 0.35, "dof_subject": 0.55, "interior": 0.55}


def clip(x):
    return np.clip(np.asarray(x, np.float64)[..., :3], 0.0, core_error.CLIP)


def tiles(a: np.ndarray) -> np.ndarray:
    h, w = a.shape[0] // TILE * TILE, a.shape[1] // TILE * TILE
    return a[:h, :w].reshape(h // TILE, TILE, w // TILE, TILE).mean(axis=(1, 3)).ravel()


def scores(image, ref, noise2):
    """(noise-corrected RMSE, per-pixel corrected squared error (h, w))."""
    e2 = np.square(clip(image) - ref).mean(axis=2) - noise2
    return math.sqrt(max(0.0, float(e2.mean()))), e2


def film_result(geometry, images, offsets, support, noise_free=None):
    film = Film(geometry, SamplingSettings(filter=FILTER).make_filter(), "range", support=support,
                error_pass=True)
    film.noise_free = noise_free  # the probe's verdict, as the renderer hands it to its film
    for k, image in enumerate(images):
        film.add(SubpassSample(k, tuple(offsets[k]), geometry.rect, image))
    t = time.perf_counter()
    result = film.result()
    return result, time.perf_counter() - t


def flip_of(image, ref):
    return metrics.flip(srgb_encode(np.clip(image[..., :3], 0, 1)), srgb_encode(np.clip(ref, 0, 1)))


def open_scene(name, size):
    bpy.ops.wm.open_mainfile(filepath=str(ROOT / "blend" / f"{name}.blend"))
    scene = bpy.context.scene
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = size[0], size[1], 100
    return scene


def timed_renders(scene, k, n, rounds):
    """Native at K x N and our K subpasses, alternated over ``rounds`` rounds (each side after
    an untimed 1-sample render of its kind): the images and the median times."""
    settings = SamplingSettings(subpasses=k, samples=n, filter=FILTER)
    t_native, t_ours, t_cycles = [], [], []
    for _ in range(rounds):
        native.reset_session(scene, "BLACKMAN_HARRIS", 1.5)
        t = time.perf_counter()
        nat = native.render(scene, "BLACKMAN_HARRIS", 1.5, k * n).pixels
        t_native.append(time.perf_counter() - t)
        render_job(scene, SamplingSettings(subpasses=1, samples=1, filter=FILTER))
        images = {}
        t = time.perf_counter()
        out, times, _ = render_job(scene, settings, on_image=lambda i, im: images.__setitem__(i, im),
                                   noise_probe=True)
        t_ours.append(time.perf_counter() - t)
        t_cycles.append(sum(c for c, _ in times))
    med = statistics.median
    return {"native": nat, "subpasses": np.stack([images[i] for i in range(k)]), "offsets": np.asarray(settings.offsets()),
            "t_native": med(t_native), "t_ours": med(t_ours), "t_cycles": med(t_cycles),
            "t_native_all": np.asarray(t_native), "t_ours_all": np.asarray(t_ours),
            "noise_free": bool(out.metadata.get("noise_free"))}


def render_scene(name, size, k, n, ref_spp, rounds):
    """The renders of one scene: native at K x N, our K subpasses, the two reference halves, the
    times.  A dict of arrays (saved by ``--keep`` so that the analysis can be re-run alone)."""
    scene = open_scene(name, size)
    out = timed_renders(scene, k, n, rounds)
    refs = [native.render(scene, "BLACKMAN_HARRIS", 1.5, ref_spp // 2, seed=s).pixels for s in REF_SEEDS]
    return {**out, "ref_a": refs[0], "ref_b": refs[1]}


def oracle(auto_film_bank, full, ref, sigma=core_error.SMOOTH_SIGMA):
    """The bank's oracle: per pixel the member nearest the reference (squared error smoothed as
    the selection smooths its scores), and its RMSE: what a perfect selection would reach."""
    from addon.core.adaptive.estimate import smooth

    taps = core_error.gaussian_taps(sigma)
    members = [auto_film_bank.member(full[..., :3].astype(np.float64), j) for j in range(len(auto_film_bank))]
    scores_ = np.stack([smooth(np.square(clip(m) - ref).mean(axis=2), taps) for m in members])
    pick = np.argmin(scores_, axis=0)
    return np.take_along_axis(np.stack(members), pick[None, ..., None], 0)[0]


def run_scene(name, renders):
    nat, offsets = renders["native"], renders["offsets"]
    t_native, t_ours, t_cycles = (float(renders[x]) for x in ("t_native", "t_ours", "t_cycles"))
    refs = [clip(renders["ref_a"]), clip(renders["ref_b"])]
    ref = 0.5 * (refs[0] + refs[1])
    noise2 = np.square(refs[0] - refs[1]).mean(axis=2) / 4.0

    from addon.core.film import FilmGeometry

    k = len(renders["subpasses"])
    geometry = FilmGeometry.whole_frame(nat.shape[1], nat.shape[0])
    stack = list(renders["subpasses"])
    plain, t_plain = film_result(geometry, stack, offsets, "fixed")
    noise_free = bool(renders.get("noise_free", False))
    auto, t_auto = film_result(geometry, stack, offsets, "auto", noise_free)
    t_select = max(0.0, t_auto - t_plain)
    row = {"scene": name, "t_native": t_native, "t_ours": t_ours, "t_cycles": t_cycles, "t_select": t_select,
           "select_share_of_render": t_select / t_cycles, "ref_noise": math.sqrt(float(noise2.mean())),
           "widened": auto.support_share, "noise_free": noise_free}
    maps = {}
    for label, res in (("plain", plain), ("auto", auto)):
        rm, e2 = scores(res.pixels, ref, noise2)
        pred = np.square(np.stack([res.passes[f"ViewLayer.Error.{c}"] for c in "RGB"], axis=-1)).mean(axis=2)
        corr = float(np.corrcoef(np.sqrt(np.maximum(tiles(pred), 0)), np.sqrt(np.maximum(tiles(e2), 0)))[0, 1])
        row[label] = {"rmse": rm, "predicted": res.estimated_rmse, "prediction_ratio": res.estimated_rmse / rm if rm else None,
                      "tile_correlation": corr, "flip": flip_of(res.pixels, ref)}
        maps[label] = (e2, pred)
    nrm, _ = scores(nat, ref, noise2)
    row["native"] = {"rmse": nrm, "flip": flip_of(nat, ref)}
    t_ours_auto = t_ours + t_select
    row["equal_time_plain"] = row["plain"]["rmse"] / nrm * math.sqrt(t_ours / t_native)
    row["equal_time_auto"] = row["auto"]["rmse"] / nrm * math.sqrt(t_ours_auto / t_native)
    row["auto_over_plain"] = row["auto"]["rmse"] / row["plain"]["rmse"]
    bank = core_error.SupportBank(SamplingSettings(filter=FILTER).make_filter())
    row["oracle_over_plain"] = scores(oracle(bank, plain.pixels, ref), ref, noise2)[0] / row["plain"]["rmse"]
    row["equal_time_oracle"] = row["oracle_over_plain"] * row["equal_time_plain"]
    return row, maps, auto


def write_maps(path, panels):
    plt = pyplot()
    fig, axes = plt.subplots(len(panels), 4, figsize=(12, 2.4 * len(panels)), squeeze=False)
    for ax_row, (name, maps, auto) in zip(axes, panels):
        (e_plain, _), (e_auto, pred) = maps["plain"], maps["auto"]
        top = np.percentile(np.sqrt(np.maximum(e_plain, 0)), 99) or 1.0
        for ax, img, title in zip(ax_row, (np.sqrt(np.maximum(e_plain, 0)), np.sqrt(np.maximum(e_auto, 0)),
                                           np.sqrt(pred)), ("plain: |error|", "auto: |error|", "Error pass (auto)")):
            ax.imshow(img, vmin=0, vmax=top, cmap="magma")
            ax.set_title(f"{name}: {title}", fontsize=8)
        ax_row[3].set_title(f"{name}: support chosen (0 = the filter's)", fontsize=8)
        chosen = auto.selection if auto.selection is not None else np.zeros(e_auto.shape, np.uint8)  # kept the filter
        ax_row[3].imshow(chosen, vmin=0, vmax=len(core_error.BANK_SCALES) - 1,
                         cmap="viridis")
        for ax in ax_row:
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def report(rows):
    lines = ["| scene | plain | auto | auto/plain | equal-time plain | equal-time auto (target) | predicted/measured "
             "plain, auto | tile corr plain, auto | selection / renders | FLIP plain, auto, native | bank oracle / plain "
             "(equal time) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, a = r["plain"], r["auto"]
        fl = ", ".join("-" if x is None else f"{x:.4f}" for x in (p["flip"], a["flip"], r["native"]["flip"]))
        lines.append(
            f"| {r['scene']} | {p['rmse']:.5f} | {a['rmse']:.5f} | {r['auto_over_plain']:.3f} | "
            f"{r['equal_time_plain']:.3f} | {r['equal_time_auto']:.3f} ({TARGET.get(r['scene'], '-')}) | "
            f"{p['prediction_ratio']:.3f}, {a['prediction_ratio']:.3f} | {p['tile_correlation']:.3f}, "
            f"{a['tile_correlation']:.3f} | {r['select_share_of_render']:.1%} | {fl} | "
            f"{r['oracle_over_plain']:.3f} ({r['equal_time_oracle']:.3f}) |")
    return "\n".join(lines)


@user_errors("bench_error.py")
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="320x240")
    p.add_argument("--k", type=int, default=16)
    p.add_argument("--n", type=int, default=4)
    p.add_argument("--ref-spp", type=int, default=2048)
    p.add_argument("--scenes", default=",".join(PATH_TRACED + DETAIL))
    p.add_argument("--out", default="bench_out/error")
    p.add_argument("--keep", action="store_true",
                   help="keep each scene's renders in OUT/renders/ and reuse them when they are there "
                        "(for re-running the analysis; the times are the kept run's)")
    p.add_argument("--rounds", type=int, default=3, help="alternated native/ours rounds; the times are medians")
    p.add_argument("--retime", action="store_true",
                   help="with --keep: render and time native and ours again (not the references), on a quiet machine")
    a = p.parse_args(argv)
    from addon.core.cli import parse_resolution

    size = parse_resolution(a.size)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, panels = [], []
    for name in [s for s in a.scenes.split(",") if s]:
        if not (ROOT / "blend" / f"{name}.blend").is_file():
            raise ValueError(f"--scenes: no blend/{name}.blend")
        t = time.perf_counter()
        kept = out / "renders" / f"{name}_{size[0]}x{size[1]}_k{a.k}n{a.n}_ref{a.ref_spp}.npz"
        if a.keep and kept.is_file():
            with np.load(kept) as f:
                renders = dict(f)
            if a.retime:
                renders.update(timed_renders(open_scene(name, size), a.k, a.n, a.rounds))
                np.savez(kept, **renders)
        else:
            renders = render_scene(name, size, a.k, a.n, a.ref_spp, a.rounds)
            if a.keep:
                kept.parent.mkdir(parents=True, exist_ok=True)
                np.savez(kept, **renders)
        row, maps, auto = run_scene(name, renders)
        row["bench_seconds"] = time.perf_counter() - t
        rows.append(row)
        panels.append((name, maps, auto))
        print(json.dumps(row), flush=True)
        (out / "results.json").write_text(json.dumps({"size": list(size), "k": a.k, "n": a.n, "ref_spp": a.ref_spp,
                                                      "rows": rows}, indent=1))
    table = report(rows)
    (out / "results.md").write_text(table + "\n")
    write_maps(out / "error_maps.png", panels)
    print(table)
    return 0


if __name__ == "__main__":
    main_exit(main)
