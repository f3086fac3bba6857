"""Denoised renders, ours against Cycles' own denoised render (issue 28).

    .venv/bin/python scripts/bench_denoise.py [--size 160x120] [--spp 64] [--k 64] [--ref-spp 1024]
        [--scenes interior,dof_subject,room_corner,showroom,detail] [--hd] [--out bench_out/denoise]

Per scene (blend/<name>.blend), in one process and in this order, so every side sees the same load:

* Cycles at --spp with its own denoiser (OIDN, albedo + normal, prefilter ACCURATE, quality HIGH,
  the view layer's Denoising on), Blackman-Harris 1.5: its Noisy Image and its denoised Combined;
* ours at K = --k subpasses x --spp/K samples, cycles-blackman-harris 1.5 (the same filter),
  ``--denoise oidn``: the ensemble, whose Noisy Image is the plain reconstruction R.  From the
  same subpasses (the cache, no Cycles): ``oidn-alone`` (D: OIDN on the filter-placed input),
  and ``--support auto`` with the ensemble and alone (R_auto);
* equal time: Cycles + OIDN at the samples that fit ours' whole time (the render call with every
  subpass, the reconstruction and the three denoiser calls), from Cycles' time per sample at
  --spp;
* the reference: Cycles at --ref-spp, Blackman-Harris 1.5, a seed no compared render uses (last:
  see ``run_scene``);
* the oracle bounds, with knowledge of the reference: per pixel, the better of R and D (and of R,
  R_auto and D) by their squared errors smoothed over 2 px, as the issue measured them.

RMSE on linear values clipped at 4, and mean FLIP (LDR, sRGB-encoded, clipped).  --hd times one
1920x1080 frame of ours on room_corner at K = 4 x 1 (the denoiser's share of it).  Writes
results.json, results.md, errors.png and crops_<scene>.png (reference, Cycles + OIDN at equal
time, ours, D, R and the ensemble's weights side by side) under --out.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import kit.bootstrap  # noqa: F401  the repository root on sys.path
import bpy  # noqa: E402

from addon.blender import jobs  # noqa: E402
from addon.blender import denoise as dn  # noqa: E402
from addon.blender.jobs import fast_temp_dir  # noqa: E402
from addon.core import denoising, exr_io  # noqa: E402
from addon.core.adaptive.estimate import smooth  # noqa: E402
from addon.core.error import gaussian_taps  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402
from kit import metrics  # noqa: E402
from kit.bootstrap import ROOT  # noqa: E402

BH = "cycles-blackman-harris"
REF_SEED = 7919  # the reference's Cycles seed; compared renders use the scene's (0)
CLIP = 4.0
ORACLE_SIGMA = 2.0
SCENES = ("interior", "dof_subject", "room_corner", "showroom", "detail")
# Targets (issue 28): ours' ensemble against Cycles + OIDN at equal time.
TARGET = {"interior": 0.85, "dof_subject": 0.85, "showroom": 0.85, "detail": 0.85}
TARGET_DEFAULT = 1.0


def load(name: str, size):
    bpy.ops.wm.open_mainfile(filepath=str(ROOT / "blend" / f"{name}.blend"))
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.cycles.device = "CPU"
    scene.cycles.seed = 0
    return scene


# -- Cycles' own render, with or without its denoiser --------------------------------------------
@contextlib.contextmanager
def saved(*pairs):
    """Restore (owner, attribute) pairs on exit, in the order given (a format before its depth)."""
    values = [(o, a, getattr(o, a)) for o, a in pairs if hasattr(o, a)]
    try:
        yield
    finally:
        for o, a, v in values:
            if getattr(o, a) != v:
                setattr(o, a, v)


def native(scene, samples: int, seed: int = 0, denoise: bool = False):
    """Cycles' own render (Blackman-Harris 1.5) -> (noisy, denoised or None, seconds).  With
    ``denoise`` Cycles' OIDN runs with albedo + normal, ACCURATE, HIGH (its defaults) and the
    Denoising Data passes give the noisy image of the same render."""
    c, r, layer = scene.cycles, scene.render, scene.view_layers[0]
    im = r.image_settings
    tmp = Path(fast_temp_dir()) / f"cs_bench_denoise_{os.getpid()}.exr"
    with saved((c, "pixel_filter_type"), (c, "filter_width"), (c, "samples"), (c, "seed"),
               (c, "use_adaptive_sampling"), (c, "use_denoising"), (c, "denoiser"), (c, "denoising_input_passes"),
               (c, "denoising_prefilter"), (c, "denoising_quality"), (c, "use_sample_subset"), (c, "sample_offset"),
               (c, "time_limit"), (layer.cycles, "use_denoising"), (layer.cycles, "denoising_store_passes"),
               (r, "use_compositing"), (r, "use_sequencer"), (r, "filepath"), (r, "use_file_extension"),
               (r, "use_persistent_data"), (r, "use_border"), (im, "media_type"), (im, "file_format"),
               (im, "color_depth"), (im, "exr_codec")):
        c.pixel_filter_type, c.filter_width, c.samples, c.seed = "BLACKMAN_HARRIS", 1.5, samples, seed
        c.use_adaptive_sampling = False
        c.use_sample_subset = False
        c.sample_offset = 0
        c.time_limit = 0.0
        c.use_denoising = layer.cycles.use_denoising = layer.cycles.denoising_store_passes = denoise
        if denoise:
            c.denoiser, c.denoising_input_passes = "OPENIMAGEDENOISE", "RGB_ALBEDO_NORMAL"
            c.denoising_prefilter, c.denoising_quality = denoising.DEFAULT_PREFILTER, dn.QUALITY
        r.use_compositing = r.use_sequencer = r.use_border = False
        r.use_persistent_data = True
        r.use_file_extension = False
        r.filepath = str(tmp)
        if hasattr(im, "media_type"):
            im.media_type = "MULTI_LAYER_IMAGE"
        im.file_format, im.color_depth, im.exr_codec = "OPEN_EXR_MULTILAYER", "32", "NONE"
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        seconds = time.perf_counter() - t
    try:
        planes, _ = exr_io.read_planes(tmp)
    finally:
        tmp.unlink(missing_ok=True)
    name = layer.name

    def rgba(p):
        return np.stack([planes[f"{name}.{p}.{ch}"] for ch in "RGBA"], -1)

    if not denoise:
        return rgba("Combined"), None, seconds
    return rgba(denoising.NOISY_PASS), rgba("Combined"), seconds


# -- ours --------------------------------------------------------------------------------------
def ours(scene, k: int, n: int, cache: str, *, denoiser="oidn", support="fixed", refilter=False):
    """Our denoised render -> (result, Noisy Image, weights or None, seconds, output)."""
    st = SamplingSettings(pattern="best-candidate", subpasses=k, samples=n, filter=BH, support=support)
    t = time.perf_counter()
    out = jobs.render_frame("shift", scene, st, cache_dir=cache, refilter_only=refilter, noise_probe=False,
                            denoise=denoiser)
    seconds = time.perf_counter() - t
    layer = out.view_layer
    noisy = np.stack([out.passes[f"{layer}.{denoising.NOISY_PASS}.{c}"] for c in "RGBA"], -1)
    wname = f"{layer}.{denoising.WEIGHT_PASS}.{denoising.WEIGHT_CHANNELS[0]}"
    return out.pixels, noisy, out.passes.get(wname), seconds, out


# -- measures ----------------------------------------------------------------------------------
def clipped(img):
    return np.clip(np.asarray(img, np.float64)[..., :3], 0.0, CLIP)


def rmse(test, ref) -> float:
    return float(np.sqrt(np.mean((clipped(test) - clipped(ref)) ** 2)))


def display(img):
    x = np.clip(img[..., :3], 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def flip(test, ref):
    f = metrics.flip(display(test), display(ref))
    return None if f is None else round(f, 4)


def oracle(candidates, ref) -> float:
    """RMSE of the per-pixel choice, with knowledge of ``ref``, among ``candidates`` by their
    squared errors smoothed over ORACLE_SIGMA pixels."""
    taps = gaussian_taps(ORACLE_SIGMA)
    errs = [smooth(((clipped(c) - clipped(ref)) ** 2).mean(axis=2)[..., None], taps)[..., 0] for c in candidates]
    pick = np.argmin(np.stack(errs), axis=0)
    best = np.choose(pick[..., None], [clipped(c) for c in candidates])
    return rmse(best, ref)


def run_scene(name, args, log, out_dir):
    size = tuple(int(v) for v in args.size.split("x"))
    scene = load(name, size)
    spp, k = args.spp, args.k
    if spp % k:
        raise SystemExit(f"--spp {spp} is not a multiple of --k {k}")
    cache = tempfile.mkdtemp(prefix=f"cs_bench_denoise_{name}_")
    native(scene, 1)  # warm-up: scene sync and BVH, kept by persistent data for every later render
    c_noisy, c_den, t_c = native(scene, spp, denoise=True)
    log(f"{name}: Cycles + OIDN {spp} spp in {t_c:.1f} s")
    ens, rec, weights, t_o, out = ours(scene, k, spp // k, cache)
    log(f"{name}: ours K={k} x {spp // k}, ensemble, in {t_o:.1f} s (denoise {out.timings['denoise']:.2f} s)")
    alone, _, _, _, _ = ours(scene, k, spp // k, cache, denoiser="oidn-alone", refilter=True)
    ens_auto, rec_auto, _, _, _ = ours(scene, k, spp // k, cache, support="auto", refilter=True)
    n_eq = max(1, int(round(t_o / (t_c / spp))))
    e_noisy, e_den, t_e = native(scene, n_eq, denoise=True)
    log(f"{name}: Cycles + OIDN at equal time: {n_eq} spp in {t_e:.1f} s")
    # The reference last: after a render of many samples, a persistent session renders later ones
    # from another (as valid) realisation of Cycles' sequence than a fresh one does, so the compared
    # renders here are those a user's fresh session gives (measured: the same subpasses' RMSE
    # 0.0547 fresh, 0.0590 after the 1024-spp reference, on the interior at 160x120).
    ref, _, t_ref = native(scene, args.ref_spp, seed=REF_SEED)
    log(f"{name}: reference {args.ref_spp} spp in {t_ref:.1f} s")

    images = {"Cycles": c_noisy, "Cycles + OIDN": c_den, "Cycles equal time": e_noisy,
              "Cycles + OIDN equal time": e_den, "ours R (filtered)": rec, "ours D (OIDN alone)": alone,
              "ours ensemble": ens, "ours R auto": rec_auto, "ours ensemble, support auto": ens_auto}
    rows = {label: {"rmse": round(rmse(img, ref), 6), "flip": flip(img, ref)} for label, img in images.items()}
    bound = oracle([rec, alone], ref)
    bound3 = oracle([rec, rec_auto, alone], ref)
    c_eq = rows["Cycles + OIDN equal time"]["rmse"]
    best_input = min(rows["ours R (filtered)"]["rmse"], rows["ours D (OIDN alone)"]["rmse"])
    result = {"scene": name, "spp": spp, "k": k, "equal_time_spp": n_eq,
              "seconds": {"reference": round(t_ref, 2), "cycles_oidn": round(t_c, 2), "ours": round(t_o, 2),
                          "ours_denoise": round(out.timings["denoise"], 3), "cycles_equal_time": round(t_e, 2)},
              "rows": rows,
              "oracle": {"R or D": round(bound, 6), "R, R auto or D": round(bound3, 6)},
              "mean_weight": None if weights is None else round(float(weights.mean()), 4),
              "ratios": {
                  "ensemble / Cycles+OIDN, equal time": round(rows["ours ensemble"]["rmse"] / c_eq, 4),
                  "ensemble auto / Cycles+OIDN, equal time": round(rows["ours ensemble, support auto"]["rmse"] / c_eq, 4),
                  "ensemble / Cycles+OIDN, equal samples": round(rows["ours ensemble"]["rmse"]
                                                                 / rows["Cycles + OIDN"]["rmse"], 4),
                  "D / Cycles+OIDN, equal samples": round(rows["ours D (OIDN alone)"]["rmse"]
                                                          / rows["Cycles + OIDN"]["rmse"], 4),
                  "ensemble / better input": round(rows["ours ensemble"]["rmse"] / best_input, 4),
                  "oracle R or D / Cycles+OIDN, equal time": round(bound / c_eq, 4),
                  "oracle R, R auto or D / Cycles+OIDN, equal time": round(bound3 / c_eq, 4)},
              "target": TARGET.get(name, TARGET_DEFAULT)}
    crops(out_dir / f"crops_{name}.png", name, [("reference", ref), ("Cycles + OIDN, equal time", e_den),
                                                ("ours (ensemble)", ens), ("ours D: OIDN alone", alone),
                                                ("ours R: filtered", rec)], weights)
    return result


# -- report ------------------------------------------------------------------------------------
def crops(path: Path, name: str, panels, weights) -> None:
    from kit.plots import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, len(panels) + 1, figsize=(3.2 * (len(panels) + 1), 2.8))
    for ax, (label, img) in zip(axes, panels):
        ax.imshow(display(img), interpolation="nearest")
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    if weights is not None:
        axes[-1].imshow(weights, vmin=0, vmax=1, cmap="gray", interpolation="nearest")
    axes[-1].set_title("Denoise Weight (white: D)", fontsize=8)
    axes[-1].axis("off")
    fig.suptitle(name, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(out_dir: Path, result: dict) -> None:
    lines = ["# Denoising: ours against Cycles' own", "",
             f"{result['size']}, {result['spp']} spp (ours K = {result['k']} x {result['spp'] // result['k']}), "
             f"reference Cycles {result['ref_spp']} spp, Blackman-Harris 1.5 everywhere; RMSE of linear values "
             f"clipped at {CLIP:g}; Blender {result['blender']}; {result['seconds']} s in all.", "",
             "| scene | Cycles | Cycles + OIDN | ours R | ours D | ours ensemble | ours ensemble, auto | "
             "oracle R/D | oracle R/auto/D | Cycles + OIDN, equal time (spp) | ensemble / that | target |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in result["scenes"]:
        r = s["rows"]
        lines.append(
            f"| {s['scene']} | {r['Cycles']['rmse']:.5f} | {r['Cycles + OIDN']['rmse']:.5f} | "
            f"{r['ours R (filtered)']['rmse']:.5f} | {r['ours D (OIDN alone)']['rmse']:.5f} | "
            f"{r['ours ensemble']['rmse']:.5f} | {r['ours ensemble, support auto']['rmse']:.5f} | "
            f"{s['oracle']['R or D']:.5f} | {s['oracle']['R, R auto or D']:.5f} | "
            f"{r['Cycles + OIDN equal time']['rmse']:.5f} ({s['equal_time_spp']}) | "
            f"{s['ratios']['ensemble / Cycles+OIDN, equal time']:.3f} | <= {s['target']} |")
    lines += ["", "FLIP (lower is better):", "", "| scene | Cycles + OIDN | Cycles + OIDN, equal time | ours ensemble | "
              "ours ensemble, auto | ours D |", "|---|---|---|---|---|---|"]
    for s in result["scenes"]:
        r = s["rows"]
        lines.append(f"| {s['scene']} | {r['Cycles + OIDN']['flip']} | {r['Cycles + OIDN equal time']['flip']} | "
                     f"{r['ours ensemble']['flip']} | {r['ours ensemble, support auto']['flip']} | "
                     f"{r['ours D (OIDN alone)']['flip']} |")
    lines += ["", "Ratios:", ""]
    for s in result["scenes"]:
        lines.append(f"- {s['scene']}: " + "; ".join(f"{k} {v}" for k, v in s["ratios"].items())
                     + f"; seconds {s['seconds']}; mean weight {s['mean_weight']}")
    if result.get("hd"):
        hd = result["hd"]
        lines += ["", f"1920x1080 (room_corner, K = {hd['k']} x {hd['n']}): {hd['seconds']} s in all, of which "
                      f"denoising {hd['denoise_seconds']} s ({hd['denoiser_calls']} OIDN calls)."]
    (out_dir / "results.md").write_text("\n".join(lines) + "\n")


def plot(out_dir: Path, result: dict) -> None:
    from kit.plots import pyplot

    plt = pyplot()
    names = [s["scene"] for s in result["scenes"]]
    keys = ["Cycles + OIDN equal time", "ours R (filtered)", "ours D (OIDN alone)", "ours ensemble",
            "ours ensemble, support auto"]
    fig, ax = plt.subplots(figsize=(1.8 * len(names) + 3, 4))
    x = np.arange(len(names))
    width = 0.8 / (len(keys) + 1)
    for i, key in enumerate(keys):
        base = [s["rows"]["Cycles + OIDN equal time"]["rmse"] for s in result["scenes"]]
        ax.bar(x + i * width, [s["rows"][key]["rmse"] / b for s, b in zip(result["scenes"], base)], width, label=key)
    ax.bar(x + len(keys) * width, [s["ratios"]["oracle R, R auto or D / Cycles+OIDN, equal time"]
                                   for s in result["scenes"]], width, label="oracle R/auto/D", hatch="//")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(0.85, color="k", lw=0.8, ls="--")
    ax.set_xticks(x + 0.4, names)
    ax.set_ylabel("RMSE / Cycles + OIDN at equal time")
    ax.set_title(f"{result['size']}, {result['spp']} spp")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "errors.png", dpi=110)
    plt.close(fig)


def hd_timing(log) -> dict:
    scene = load("room_corner", (1920, 1080))
    st = SamplingSettings(pattern="best-candidate", subpasses=4, samples=1, filter=BH)
    t = time.perf_counter()
    out = jobs.render_frame("shift", scene, st, noise_probe=False, denoise="oidn")
    seconds = time.perf_counter() - t
    log(f"1080p: {seconds:.1f} s, denoise {out.timings['denoise']:.1f} s")
    return {"k": 4, "n": 1, "seconds": round(seconds, 2), "denoise_seconds": round(out.timings["denoise"], 2),
            "denoiser_calls": out.metadata["denoise"]["denoiser_calls"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_denoise.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="160x120")
    p.add_argument("--spp", type=int, default=64, help="samples per pixel of the compared renders")
    p.add_argument("--k", type=int, default=64, help="our subpasses (--spp/K samples each)")
    p.add_argument("--ref-spp", type=int, default=1024)
    p.add_argument("--scenes", default=",".join(SCENES))
    p.add_argument("--hd", action="store_true", help="also time one 1920x1080 frame")
    p.add_argument("--out", default=str(ROOT / "bench_out" / "denoise"))
    from addon.core.cli import script_argv

    args = p.parse_args(script_argv(argv))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", flush=True)

    result = {"size": args.size, "spp": args.spp, "k": args.k, "ref_spp": args.ref_spp,
              "blender": bpy.app.version_string, "scenes": []}
    for name in [s.strip() for s in args.scenes.split(",")]:
        result["scenes"].append(run_scene(name, args, log, out_dir))
        (out_dir / "results.json").write_text(json.dumps(result, indent=1))
    if args.hd:
        result["hd"] = hd_timing(log)
    result["seconds"] = round(time.perf_counter() - t0, 1)
    (out_dir / "results.json").write_text(json.dumps(result, indent=1))
    write_report(out_dir, result)
    plot(out_dir, result)
    print((out_dir / "results.md").read_text())
    log(f"wrote {out_dir}")
    return 0


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
