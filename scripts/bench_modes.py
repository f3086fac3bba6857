"""Benchmark and evidence for the render modes (shift / camera / atlas / mapped) against native Cycles.

    .venv/bin/python scripts/bench_modes.py overhead [--size 640x480] [--k 1,4,16,64]
    .venv/bin/python scripts/bench_modes.py camera-floor [--scene interior --size 320x240]
    .venv/bin/python scripts/bench_modes.py evidence [--size 160x120] [--k 1,4,16] [--ref-spp 1024]

``overhead``: wall time of each mode for K slots x 1 sample against one native Cycles render of
K samples (same scene, persistent data on, a warm-up render first), as ratio = mode / native
(medians of --repeat interleaved rounds, untraced; mode 'mapped' with the box filter, the one its
film computes), each mode's time split (Cycles, offsets,
reconstruction), the offset generation time, and in separate traced runs the Python-side memory
peak (tracemalloc: accumulator, offsets, slot images) and the atlas film.

    .venv/bin/python scripts/bench_modes.py overhead --scene interior --size 320x240

``camera-floor``: a 3-line pinhole OSL camera against Blender's own camera, the cost of any OSL
camera per ray and per render (the floor under the per-pixel modes' overhead).

``evidence``: on checker_horizon and zone_plate, at K samples per pixel: image-plane best
candidate and Poisson disk (atlas mode), pixel-periodic best candidate (camera shift), per-pixel
jitter (atlas mode) and native Cycles (Blackman-Harris 1.5, the same filter we reconstruct with),
against a native reference at ``--ref-spp``; ``--filter box`` compares with Cycles' BOX instead,
``--per-pixel-mode mapped`` renders the image-plane patterns in one ordinary render each.  RMSE, mean FLIP (LDR) and the aliasing peak of the
error spectrum (max / median radial power of the luminance error).  Also the seed's side-by-side
(jitter vs best candidate at 1 and 4 samples/pixel).  Writes bench_out/modes/.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
import tracemalloc

import numpy as np

import kit.bootstrap  # noqa: F401  the repository root on sys.path
import bpy  # noqa: E402

from addon.blender import jobs  # noqa: E402
from addon.blender.jobs.per_pixel_job import slot_offsets  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402
from kit import metrics, native as cycles_native  # noqa: E402
from kit.bootstrap import ROOT  # noqa: E402

OUT = ROOT / "bench_out" / "modes"
FILTER = "cycles-blackman-harris"  # matches Cycles' default pixel filter, for the native runs


def load(name: str, size):
    bpy.ops.wm.open_mainfile(filepath=str(ROOT / "blend" / f"{name}.blend"))
    scene = bpy.context.scene
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.cycles.device = "CPU"
    return scene


# Our filter -> Cycles' pixel filter computing the same (the native runs and references).
NATIVE_FILTER = {"cycles-blackman-harris": ("BLACKMAN_HARRIS", 1.5), "box": ("BOX", 1.0)}


def native(scene, samples: int, seed: int = 0, filter_name: str = FILTER):
    """Cycles' own render (kit.native) with the pixel filter of ``filter_name``, Cycles seed
    ``seed`` -> (pixels, render seconds)."""
    out = cycles_native.render(scene, *NATIVE_FILTER[filter_name], samples, seed=seed)
    return out.pixels, out.seconds


def _box(settings: SamplingSettings) -> SamplingSettings:
    """Mode 'mapped' averages in Cycles' film: the box filter is the one it computes."""
    return dataclasses.replace(settings, filter="box", radius=None, filter_params={})


def run_mode(mode, scene, settings, trace=False, **kw):
    """(output, seconds, Python peak bytes or None).  Memory is traced only on request: tracemalloc
    slows Python-heavy code several-fold (measured: a shift render of the interior scene took
    2.7-3.9 s traced against 1.0 s untraced), so timed runs never trace."""
    if trace:
        tracemalloc.start()
    t = time.perf_counter()
    if mode == "shift":
        out = jobs.render_frame("shift", scene, settings, **kw)
    elif mode == "camera":
        out = jobs.render_frame("camera", scene, settings, **kw)
    elif mode == "mapped":
        out = jobs.render_frame("mapped", scene, _box(settings), **kw)
    else:
        out = jobs.render_frame("atlas", scene, settings, **kw)
    dt = time.perf_counter() - t
    peak = None
    if trace:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return out, dt, peak


def overhead(args):
    """Per K: native, every mode, native again (``--repeat`` rounds, interleaved, so that every
    side sees the same machine load); ratios of medians.  Then one traced run per mode for memory."""
    size = tuple(int(v) for v in args.size.split("x"))
    rows = []
    scene = load(args.scene, size)
    native(scene, 1)  # warm-up: scene sync and BVH once, as persistent data keeps them
    for k in args.k:
        st = SamplingSettings(pattern="best-candidate", subpasses=k, samples=1, filter=FILTER)
        # Offsets are generated outside the timing, and timed on their own.
        t = time.perf_counter()
        off = slot_offsets(st, *size)
        row = {"K": k, "offsets_s": round(time.perf_counter() - t, 3)}
        t_native, times, outs = [], {m: [] for m in args.modes}, {}
        for _ in range(args.repeat):
            t_native.append(native(scene, k)[1])
            for mode in args.modes:
                kw = {"offsets": off} if mode != "shift" else {}
                outs[mode], dt, _ = run_mode(mode, scene, st, **kw)
                times[mode].append(dt)
        t_native.append(native(scene, k)[1])
        row["native_s"] = round(float(np.median(t_native)), 3)
        for mode in args.modes:
            dt = float(np.median(times[mode]))
            row[f"{mode}_s"] = round(dt, 3)
            row[f"{mode}_ratio"] = round(dt / row["native_s"], 3)
            row[f"{mode}_renders"] = outs[mode].rendered
            row[f"{mode}_timings"] = {key: round(v, 3) for key, v in outs[mode].timings.items()}
            if mode == "atlas":
                g = outs[mode].metadata["atlas_group"]
                row["atlas_group"] = g
                row["atlas_film_MB"] = round(g * size[0] * size[1] * 4 * 4 / 2**20, 1)
            if not args.no_memory:
                kw = {"offsets": off} if mode != "shift" else {}
                _, _, peak = run_mode(mode, scene, st, trace=True, **kw)
                row[f"{mode}_py_peak_MB"] = round(peak / 2**20, 1)
        print(json.dumps(row), flush=True)
        rows.append(row)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"overhead_{args.scene}_{size[0]}x{size[1]}.json").write_text(json.dumps(rows, indent=1))


MINIMAL_CAMERA = r"""
shader minimal_camera(output point position = 0.0, output vector direction = 0.0,
                      output color throughput = 1.0)
{
    point r = camera_shader_raster_position();
    direction = normalize(vector((r[0] - 0.5) * 0.8, (r[1] - 0.5) * 0.6, 1.0));
    position = point(0.0);
}
"""


def camera_floor(args):
    """What any OSL camera costs: a 3-line pinhole shader against Blender's own camera at 1 and
    K spp (``--repeat`` interleaved rounds, medians) -> seconds per ray and per render."""
    from addon.blender.osl_camera import _ensure_oslquery

    size = tuple(int(v) for v in args.size.split("x"))
    scene = load(args.scene, size)
    cam = scene.camera.data
    native(scene, 1)  # warm-up
    _ensure_oslquery()
    text = bpy.data.texts.new("cs_bench_minimal_camera.osl")
    text.write(MINIMAL_CAMERA)
    k = args.k[-1]
    times = {}
    for _ in range(args.repeat):
        for which in ("native", "minimal OSL camera"):
            saved = [(a, getattr(cam, a)) for a in ("type", "custom_mode", "custom_shader")]
            if which != "native":
                cam.type, cam.custom_mode, cam.custom_shader = "CUSTOM", "INTERNAL", text
            try:
                for n in (1, k):
                    times.setdefault((which, n), []).append(native(scene, n)[1])
            finally:
                for a, v in reversed(saved):
                    setattr(cam, a, v)
    med = {key: float(np.median(v)) for key, v in times.items()}
    fixed = med[("minimal OSL camera", 1)] - med[("native", 1)]
    per_ray = ((med[("minimal OSL camera", k)] - med[("native", k)]) - fixed) / ((k - 1) * size[0] * size[1])
    row = {"scene": args.scene, "size": list(size), "K": k, "medians_s": {f"{w} {n} spp": round(v, 4) for (w, n), v in med.items()},
           "osl_camera_fixed_s": round(fixed, 4), "osl_camera_us_per_ray": round(per_ray * 1e6, 4),
           "native_us_per_ray": round(med[("native", k)] / (k * size[0] * size[1]) * 1e6, 4)}
    print(json.dumps(row), flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"camera_floor_{args.scene}_{size[0]}x{size[1]}.json").write_text(json.dumps(row, indent=1))


def display(img):
    x = np.clip(img[..., :3], 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def measure(test, ref):
    """RMSE, mean ꟻLIP (LDR, sRGB-encoded) and the aliasing peak of the error (kit.metrics)."""
    e = metrics.errors(test, ref, ("rmse", "alias_peak"))
    return {"rmse": e["rmse"], "flip": metrics.flip(display(test), display(ref)), "alias_peak": e["alias_peak"]}


def evidence(args):
    """The per-pixel patterns through ``--per-pixel-mode`` (atlas: slots reconstructed; mapped: one
    ordinary render each, importance-sampled) with ``--filter``, against Cycles' own filter."""
    size = tuple(int(v) for v in args.size.split("x"))
    OUT.mkdir(parents=True, exist_ok=True)
    per_pixel = args.per_pixel_mode
    results, images = [], {}
    for name in args.scenes:
        scene = load(name, size)
        ref, _ = native(scene, args.ref_spp, seed=977, filter_name=args.filter)
        for k in args.k:
            methods = {
                f"image-plane best-candidate ({per_pixel})": (per_pixel, "best-candidate"),
                f"image-plane poisson-disk ({per_pixel})": (per_pixel, "poisson-disk"),
                f"per-pixel jitter ({per_pixel})": (per_pixel, "jittered"),
                "pixel-periodic best-candidate (shift)": ("shift", "best-candidate"),
                "pixel-periodic jittered (shift)": ("shift", "jittered"),
            }
            for label, (mode, pattern) in methods.items():
                st = SamplingSettings(pattern=pattern, subpasses=k, samples=1, filter=args.filter)
                out, dt, _ = run_mode(mode, scene, st)
                m = measure(out.pixels, ref)
                images[(name, k, label)] = out.pixels
                results.append({"scene": name, "K": k, "filter": args.filter, "method": label,
                                "seconds": round(dt, 2), "cycles_renders": out.rendered, **m})
                print(json.dumps(results[-1]), flush=True)
            img, dt = native(scene, k, filter_name=args.filter)
            images[(name, k, "native Cycles")] = img
            results.append({"scene": name, "K": k, "filter": args.filter, "method": "native Cycles",
                            "seconds": round(dt, 2), "cycles_renders": 1, **measure(img, ref)})
            print(json.dumps(results[-1]), flush=True)
        images[(name, 0, "reference")] = ref
    suffix = ("" if args.filter == FILTER else f"_{args.filter}") + ("" if per_pixel == "atlas" else f"_{per_pixel}")
    (OUT / f"evidence{suffix}.json").write_text(json.dumps(results, indent=1))
    sheet(images, args, per_pixel, suffix)


def sheet(images, args, per_pixel="atlas", suffix=""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name in args.scenes:
        ks = [k for k in (1, 4) if k in args.k]
        cols = [f"per-pixel jitter ({per_pixel})", f"image-plane best-candidate ({per_pixel})",
                "pixel-periodic best-candidate (shift)", "native Cycles"]
        fig, axes = plt.subplots(len(ks), len(cols) + 1, figsize=(3.2 * (len(cols) + 1), 2.6 * len(ks)),
                                 squeeze=False)
        for i, k in enumerate(ks):
            for j, c in enumerate(cols):
                ax = axes[i, j]
                ax.imshow(display(images[(name, k, c)]), interpolation="nearest")
                ax.set_title(f"{c.split(' (')[0]}\n{k} sample{'s' if k > 1 else ''}/pixel", fontsize=8)
                ax.axis("off")
            axes[i, -1].imshow(display(images[(name, 0, "reference")]), interpolation="nearest")
            axes[i, -1].set_title("reference", fontsize=8)
            axes[i, -1].axis("off")
        fig.tight_layout()
        fig.savefig(OUT / f"sheet{suffix}_{name}.png", dpi=110)
        plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    o = sub.add_parser("overhead")
    o.add_argument("--scene", default="checker_horizon")
    o.add_argument("--size", default="640x480")
    o.add_argument("--k", type=lambda s: [int(v) for v in s.split(",")], default=[1, 4, 16, 64])
    o.add_argument("--modes", type=lambda s: s.split(","), default=["shift", "camera", "atlas", "mapped"])
    o.add_argument("--repeat", type=int, default=2, help="interleaved rounds per K (default 2)")
    o.add_argument("--no-memory", action="store_true", help="skip the traced memory runs")
    c = sub.add_parser("camera-floor", help="what any OSL camera costs per ray and per render")
    c.add_argument("--scene", default="checker_horizon")
    c.add_argument("--size", default="640x480")
    c.add_argument("--k", type=lambda s: [int(v) for v in s.split(",")], default=[16])
    c.add_argument("--repeat", type=int, default=2)
    e = sub.add_parser("evidence")
    e.add_argument("--scenes", type=lambda s: s.split(","), default=["checker_horizon", "zone_plate"])
    e.add_argument("--size", default="160x120")
    e.add_argument("--k", type=lambda s: [int(v) for v in s.split(",")], default=[1, 4, 16])
    e.add_argument("--ref-spp", type=int, default=1024)
    e.add_argument("--filter", choices=sorted(NATIVE_FILTER), default=FILTER,
                   help=f"reconstruction filter and the Cycles pixel filter compared with (default {FILTER})")
    e.add_argument("--per-pixel-mode", choices=["atlas", "mapped"], default="atlas",
                   help="how the image-plane patterns are rendered (default atlas)")
    args = p.parse_args(argv)
    {"overhead": overhead, "camera-floor": camera_floor, "evidence": evidence}[args.cmd](args)


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
