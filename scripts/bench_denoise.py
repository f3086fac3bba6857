"""Denoised renders, ours against Cycles' own (issue 17, "what the user compares").

    .venv/bin/python scripts/bench_denoise.py [--size 160x120] [--n 16] [--k 16] [--ref-spp 512]
                                              [--scenes interior,spheres] [--out bench_out/denoise]

Per scene (blend/interior.blend, and "spheres", built here with scripts/make_scenes.py's helpers:
diffuse, glossy and glass spheres on a checker floor, an area light, depth of field):

* Cycles' own render at N spp with its own denoiser (OIDN, albedo + normal, prefilter ACCURATE,
  quality HIGH; the Blackman-Harris 1.5 pixel filter): one render gives both its Noisy Image and
  its denoised Combined.
* Ours at K subpasses x N/K samples = N spp, Blackman-Harris 1.5 reconstruction (the same filter),
  denoised with ``--denoise oidn`` (the same OIDN through Blender's compositor, same options).
  Mitchell and Lanczos-3 re-filter the same subpasses from the cache, and are denoised too.
* Equal time: Cycles at the samples it renders in the time ours took (Cycles' time per sample
  from the N-spp run), denoised the same way.
* References, never denoised, with a Cycles seed no test render uses: Blackman-Harris: Cycles'
  own render at --ref-spp as two halves of different seeds; Mitchell and Lanczos: ours at
  --ref-spp with that filter (K_ref = 64 subpasses).  Each reference's own noise is estimated and
  reported: for Cycles' one from its two halves, RMSE(a - b) / 2; for ours from the first half of
  its (progressive) subpasses, RMSE(ref(K/2) - ref(K)), which is the same quantity.  "rmse_c" is
  the RMSE with that noise taken out, sqrt(max(0, rmse^2 - noise^2)) (the two are independent).

RMSE on linear RGB and mean FLIP (LDR, sRGB-encoded, clipped) against the reference of the same
filter.  A method's time is what a user pays for it (Cycles, EXR I/O, reconstruction, denoising).
Writes results.json, results.md and errors.png under --out.  Everything runs in one process in
this order, so that all sides see the same machine load.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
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
from addon.core.settings import SamplingSettings  # noqa: E402
from kit import metrics  # noqa: E402
from kit.bootstrap import ROOT  # noqa: E402

BH = "cycles-blackman-harris"
FILTERS = (BH, "box", "mitchell", "lanczos")
REF_SEED = 7919  # the references' Cycles seed; test renders use the scene's (0)
REF_K = 64


# -- scenes ------------------------------------------------------------------------------------
def spheres_scene():
    """A second path-traced scene: diffuse, glossy and glass spheres on a checker floor under an
    area light, with depth of field (defocused regions make the albedo and normal noisy too)."""
    import make_scenes as ms

    scene = ms._reset("spheres", 64, "AgX", 8)
    ms._world(scene, lambda nodes, links: (0.05, 0.06, 0.08, 1.0))

    def checker(nodes, links):
        tex = nodes.new("ShaderNodeTexChecker")
        tex.inputs["Scale"].default_value = 8.0
        tex.inputs["Color1"].default_value = (0.8, 0.8, 0.78, 1)
        tex.inputs["Color2"].default_value = (0.1, 0.1, 0.12, 1)
        return tex.outputs["Color"]

    ms._object(scene, "Floor", ms._mesh("Floor", [(-6, -6, 0), (6, -6, 0), (6, 6, 0), (-6, 6, 0)], [(0, 1, 2, 3)]),
               material=ms._principled("Floor", roughness=0.35, build=checker))
    ms._sphere(scene, "Diffuse", (-1.3, 0.6, 0.6), 0.6, ms._principled("Orange", (0.8, 0.3, 0.05, 1), 0.9))
    ms._sphere(scene, "Metal", (0.1, 1.4, 0.7), 0.7, ms._principled("Metal", (0.9, 0.9, 0.9, 1), 0.25, 1.0))
    glass = ms._principled("Glass", (1, 1, 1, 1), 0.0)
    glass.node_tree.nodes["Principled BSDF"].inputs["Transmission Weight"].default_value = 1.0
    ms._sphere(scene, "Glass", (1.2, 0.0, 0.45), 0.45, glass)
    lamp = bpy.data.lights.new("Key", "AREA")
    lamp.energy, lamp.size = 400.0, 1.5
    ms._object(scene, "Key", lamp, (2.5, -2.0, 4.0), (math.radians(40), 0, math.radians(50)))
    cam = ms._camera(scene, (0.0, -5.0, 1.6), (math.radians(80), 0, 0), lens=40.0)
    cam.data.dof.use_dof = True
    cam.data.dof.focus_distance = 5.2
    cam.data.dof.aperture_fstop = 1.4
    bpy.context.view_layer.update()
    return scene


def load(name: str, size):
    if name == "spheres":
        scene = spheres_scene()
    else:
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
def ours(scene, filt: str, k: int, n: int, cache: str, refilter=False, denoise=True, seed=None):
    """Our render -> (noisy, denoised or None, seconds, denoise seconds, output)."""
    st = SamplingSettings(pattern="best-candidate", subpasses=k, samples=n, filter=filt)
    with saved((scene.cycles, "seed")):
        if seed is not None:
            scene.cycles.seed = seed
        t = time.perf_counter()
        out = jobs.render_frame("shift", scene, st, cache_dir=cache, refilter_only=refilter, noise_probe=False,
                                **({"denoise": "oidn"} if denoise else {}))
        seconds = time.perf_counter() - t
    if not denoise:
        return out.pixels, None, seconds, 0.0, out
    noisy = np.stack([out.passes[f"{out.view_layer}.{denoising.NOISY_PASS}.{c}"] for c in "RGBA"], -1)
    return noisy, out.pixels, seconds, out.timings["denoise"], out


# -- measures ----------------------------------------------------------------------------------
def display(img):
    x = np.clip(img[..., :3], 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def measure(test, ref, ref_noise):
    """``ref_noise``: (linear, x/(1+x)) RMSE of the reference's own noise."""
    e, tm = metrics.rmse(test, ref), metrics.rmse_compressed(test, ref)
    return {"rmse": round(e, 5), "rmse_c": round(math.sqrt(max(0.0, e * e - ref_noise[0] ** 2)), 5),
            "rmse_tm": round(tm, 5), "rmse_tm_c": round(math.sqrt(max(0.0, tm * tm - ref_noise[1] ** 2)), 5),
            "flip": None if (f := metrics.flip(display(test), display(ref))) is None else round(f, 4)}


def run_scene(name, args, log):
    size = tuple(int(v) for v in args.size.split("x"))
    scene = load(name, size)
    n, k = args.n, args.k
    if n % k:
        raise SystemExit(f"--n {n} is not a multiple of --k {k}")
    cache = tempfile.mkdtemp(prefix=f"cs_bench_denoise_{name}_")
    ref_cache = tempfile.mkdtemp(prefix=f"cs_bench_denoise_ref_{name}_")
    native(scene, 1)  # warm-up: scene sync and BVH, kept by persistent data for every later render
    rows, refs = [], {}

    # References first (their seed differs from every test render's).
    half = args.ref_spp // 2
    a, _, ta = native(scene, half, seed=REF_SEED)
    b, _, tb = native(scene, half, seed=REF_SEED + 1)
    refs[BH] = ((a + b) / 2, metrics.rmse(a, b) / 2, ta + tb, "Cycles, two halves",
                metrics.rmse_compressed(a, b) / 2)
    log(f"{name}: Cycles reference {args.ref_spp} spp in {ta + tb:.1f} s, noise {refs[BH][1]:.5f}")
    ref_n = args.ref_spp // REF_K
    for filt in FILTERS[1:]:
        if filt not in args.filters:
            continue
        full, _, t_full, _, _ = ours(scene, filt, REF_K, ref_n, ref_cache, refilter=bool(refs.get("_ours")),
                                     denoise=False, seed=REF_SEED)
        halfk, _, _, _, _ = ours(scene, filt, REF_K // 2, ref_n, ref_cache, refilter=True, denoise=False,
                                 seed=REF_SEED)
        refs[filt] = (full, metrics.rmse(halfk, full), t_full, f"ours, K={REF_K} x N={ref_n}",
                      metrics.rmse_compressed(halfk, full))
        refs["_ours"] = True
        log(f"{name}: {filt} reference in {t_full:.1f} s, noise {refs[filt][1]:.5f}")

    # Cycles at N, with its denoiser (one render: noisy and denoised), and without it (its time).
    c_noisy_only, _, t_c_plain = native(scene, n)
    c_noisy, c_den, t_c_den = native(scene, n, denoise=True)
    ref, noise = refs[BH][0], (refs[BH][1], refs[BH][4])
    rows.append(dict(scene=name, method="Cycles", filter="blackman-harris 1.5", spp=n, denoised=False,
                     seconds=round(t_c_plain, 3), **measure(c_noisy_only, ref, noise)))
    rows.append(dict(scene=name, method="Cycles", filter="blackman-harris 1.5", spp=n, denoised=True,
                     seconds=round(t_c_den, 3), **measure(c_den, ref, noise)))

    # Ours at K x N/K = N spp, then the other filters from the same subpasses.
    times, prefilter_rows = {}, []
    for i, filt in enumerate(f for f in FILTERS if f in args.filters):
        o_noisy, o_den, t_o, t_dn, out = ours(scene, filt, k, n // k, cache, refilter=i > 0)
        times[filt] = (t_o, t_dn)
        r_img, r_noise = refs[filt][0], (refs[filt][1], refs[filt][4])
        label = {BH: "blackman-harris 1.5", "box": "box", "mitchell": "mitchell", "lanczos": "lanczos 3"}[filt]
        how = "re-filtered from the cache" if i > 0 else "rendered"
        rows.append(dict(scene=name, method="ours", filter=label, spp=n, K=k, denoised=False,
                         seconds=round(t_o - t_dn, 3), note=how, **measure(o_noisy, r_img, r_noise)))
        rows.append(dict(scene=name, method="ours", filter=label, spp=n, K=k, denoised=True,
                         seconds=round(t_o, 3), note=how, **measure(o_den, r_img, r_noise)))
        albedo, normal = denoising.aux_images(out.passes, out.view_layer)
        if filt == BH:
            # What --denoise does not do, for the record: OIDN on the splatted reconstruction itself.
            t = time.perf_counter()
            d = dn.denoise(o_noisy, albedo, normal)
            rows.append(dict(scene=name, method="ours, OIDN on the filtered image", filter=label, spp=n, K=k,
                             denoised=True, seconds=round(t_o - t_dn + time.perf_counter() - t, 3),
                             note="not what --denoise does", **measure(d, r_img, r_noise)))
            t = time.perf_counter()
            dn.passthrough(o_noisy)
            route_s = time.perf_counter() - t
        if filt == "box":
            # The denoiser's own input (box Combined, albedo, normal): its prefilter options.
            for pf in denoising.PREFILTERS:
                t = time.perf_counter()
                d = dn.denoise(o_noisy, albedo, normal, prefilter=pf)
                prefilter_rows.append(dict(scene=name, prefilter=pf, seconds=round(time.perf_counter() - t, 3),
                                           against="box reference", **measure(d, r_img, r_noise)))
        log(f"{name}: ours {filt} {'rendered' if i == 0 else 'refiltered'} in {t_o:.1f} s (denoise {t_dn:.2f} s)")

    # Equal time: Cycles at the samples it renders in ours' (rendered, Blackman-Harris) time.
    t_ours = times[BH][0]
    per_spp = t_c_den / n
    n_eq = max(1, int(round(t_ours / per_spp)))
    e_noisy, e_den, t_e = native(scene, n_eq, denoise=True)
    rows.append(dict(scene=name, method="Cycles, equal time", filter="blackman-harris 1.5", spp=n_eq, denoised=False,
                     seconds=round(t_e, 3), **measure(e_noisy, ref, noise)))
    rows.append(dict(scene=name, method="Cycles, equal time", filter="blackman-harris 1.5", spp=n_eq, denoised=True,
                     seconds=round(t_e, 3), **measure(e_den, ref, noise)))
    log(f"{name}: Cycles at equal time: {n_eq} spp in {t_e:.1f} s")
    ref_info = {f: {"noise": round(v[1], 5), "noise_tm": round(v[4], 5), "seconds": round(v[2], 1), "how": v[3]}
                for f, v in refs.items()
                if not f.startswith("_")}
    # Images for the plot: crops of the Blackman-Harris ones.
    images = {"reference": refs[BH][0], "Cycles denoised": c_den, "ours denoised": None}
    return rows, prefilter_rows, ref_info, {"route_seconds": round(route_s, 3)}, images


def write_report(out_dir: Path, result: dict) -> None:
    lines = ["# Denoising: ours against Cycles' own", "",
             f"{result['size']}, N = {result['n']} spp (ours: K = {result['k']} x N' = {result['n'] // result['k']}), "
             f"references {result['ref_spp']} spp, never denoised.  rmse_c: RMSE with the reference's own noise "
             "taken out.  Times in seconds on the machine and load of the run.", ""]
    for scene, info in result["references"].items():
        lines.append(f"- {scene} references: " + "; ".join(f"{f}: {v['how']}, noise RMSE {v['noise']} "
                                                              f"(x/(1+x): {v['noise_tm']}), {v['seconds']} s"
                                                              for f, v in info.items()))
    lines += ["", "| scene | method | filter | spp | denoised | seconds | RMSE | RMSE_c | RMSE x/(1+x) | "
              "RMSE_c x/(1+x) | FLIP |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['scene']} | {r['method']} | {r['filter']} | {r['spp']} | {'yes' if r['denoised'] else 'no'} | "
                     f"{r['seconds']} | {r['rmse']} | {r['rmse_c']} | {r['rmse_tm']} | {r['rmse_tm_c']} | {r['flip']} |")
    lines += ["", "Prefilter of albedo and normal (the denoiser's input: ours, box reconstruction, against the box "
              "reference):", "", "| scene | prefilter | seconds | RMSE | RMSE_c | RMSE x/(1+x) | FLIP |",
              "|---|---|---|---|---|---|---|"]
    for r in result["prefilter"]:
        lines.append(f"| {r['scene']} | {r['prefilter']} | {r['seconds']} | {r['rmse']} | {r['rmse_c']} | "
                     f"{r['rmse_tm']} | {r['flip']} |")
    lines += ["", "Compositor route (pass-through, no Denoise node) seconds: "
              + ", ".join(f"{k}: {v['route_seconds']}" for k, v in result["route"].items())]
    (out_dir / "results.md").write_text("\n".join(lines) + "\n")


def plot(out_dir: Path, result: dict) -> None:
    from kit.plots import pyplot

    plt = pyplot()
    scenes_ = list(result["references"])
    fig, axes = plt.subplots(1, len(scenes_), figsize=(6 * len(scenes_), 4.2), squeeze=False)
    for ax, scene in zip(axes[0], scenes_):
        rows = [r for r in result["rows"] if r["scene"] == scene]
        labels = [f"{r['method']}\n{r['filter']}\n{r['spp']} spp" for r in rows if not r["denoised"]]
        rows = [r for r in rows if "filtered image" not in r["method"]]
        labels = [f"{r['method']}\n{r['filter']}\n{r['spp']} spp" for r in rows if not r["denoised"]]
        noisy = [r["rmse_tm_c"] for r in rows if not r["denoised"]]
        den = [r["rmse_tm_c"] for r in rows if r["denoised"]]
        x = np.arange(len(labels))
        ax.bar(x - 0.2, noisy, 0.4, label="not denoised")
        ax.bar(x + 0.2, den, 0.4, label="denoised (OIDN)")
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_ylabel("RMSE of x/(1+x) vs reference (its noise removed)")
        ax.set_title(f"{scene}, {result['size']}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "errors.png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_denoise.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="160x120")
    p.add_argument("--n", type=int, default=16, help="samples per pixel of the compared renders")
    p.add_argument("--k", type=int, default=16, help="our subpasses (N/K samples each)")
    p.add_argument("--ref-spp", type=int, default=512)
    p.add_argument("--scenes", default="interior,spheres")
    p.add_argument("--filters", default=",".join(FILTERS))
    p.add_argument("--out", default=str(ROOT / "bench_out" / "denoise"))
    from addon.core.cli import script_argv

    args = p.parse_args(script_argv(argv))
    args.filters = [f.strip() for f in args.filters.split(",")]
    if BH not in args.filters or "box" not in args.filters:
        raise SystemExit(f"--filters must include {BH} (the filter Cycles' own render uses) and box")
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", flush=True)

    result = {"size": args.size, "n": args.n, "k": args.k, "ref_spp": args.ref_spp, "blender": bpy.app.version_string,
              "rows": [], "prefilter": [], "references": {}, "route": {}}
    for name in [s.strip() for s in args.scenes.split(",")]:
        rows, pf, refs, route, _ = run_scene(name, args, log)
        result["rows"] += rows
        result["prefilter"] += pf
        result["references"][name] = refs
        result["route"][name] = route
        (out_dir / "results.json").write_text(json.dumps(result, indent=1))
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
