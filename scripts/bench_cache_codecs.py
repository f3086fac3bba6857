"""Subpass cache storage: size and speed of the EXR codecs on real path-traced subpasses.

    python scripts/bench_cache_codecs.py [--scene blend/interior.blend] [--resolution 640x480]
                                         [--samples 1] [--subpasses 3] [--repeats 3]
                                         [--half-k 16] [--out bench_out/cache_codecs]

Renders ``--subpasses`` point-sampled subpasses of the scene (sample subsets k·N..k·N+N, the
cache's own renders) twice: Combined only (the single-layer EXR the cache stores today) and with
passes (a multilayer EXR with Depth, Normal, Position, light passes, AO, denoising data and
Cryptomatte at three levels).  For every lossless codec it measures, side by side on the same
images:

- ``blender``: Blender writing the file itself (``image_settings.exr_codec``, the cost landing in
  every render): ``Render Result.save_render`` with each codec, the writer Cycles' output uses;
- ``python``: re-encoding on store with OpenEXR (float32 planes, and with the colour passes in half
  float by ``subpass_cache.half_channels``);

and reading each file back with OpenEXR (what every load from the cache pays), checking that the
planes come back bit-identical.  The lossy codecs (DWAA, DWAB, B44, PXR24 for float) are listed as
a note only.  It then renders ``--half-k`` subpasses through the real job twice, once into a
float32 cache and once into a half-float cache, and compares the reconstructed images (RMSE, max
relative error), and extrapolates the 256-subpass cache size at this resolution.  Writes
results.json and codecs.png to --out.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # scripts/, for blender -P
import kit.bootstrap  # noqa: F401,E402  the repository root on sys.path
from addon.core import cli  # noqa: E402
from kit.bootstrap import ROOT  # noqa: E402

LOSSLESS = ("NONE", "RLE", "ZIPS", "ZIP", "PIZ")  # Blender and OpenEXR both
PYTHON_ONLY = ("ZSTD", "HTJ2K32", "HTJ2K256")  # OpenEXR 3.4+, not in Blender's writer
LOSSY_NOTE = ("DWAA, DWAB and B44/B44A are lossy for half and float; PXR24 rounds float32 to 24 "
              "bits: none of them is a cache codec (the cache must give back what Cycles rendered)")


def median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def enable_passes(scene):
    """The passes a compositing artist typically enables, Cryptomatte at its default 6 levels
    (3 RGBA layers each)."""
    layer = scene.view_layers[0]
    for attr in ("use_pass_z", "use_pass_normal", "use_pass_position", "use_pass_mist",
                 "use_pass_diffuse_direct", "use_pass_diffuse_indirect", "use_pass_diffuse_color",
                 "use_pass_glossy_direct", "use_pass_glossy_indirect", "use_pass_glossy_color",
                 "use_pass_emit", "use_pass_environment", "use_pass_ambient_occlusion",
                 "use_pass_cryptomatte_object", "use_pass_cryptomatte_material",
                 "use_pass_cryptomatte_asset"):
            if hasattr(layer, attr):
                setattr(layer, attr, True)
    layer.cycles.denoising_store_passes = True
    layer.pass_cryptomatte_depth = 6
    im = scene.render.image_settings
    if hasattr(im, "media_type"):  # Blender 5.0+: multilayer is a media type of OPEN_EXR
        im.media_type = "MULTI_LAYER_IMAGE"  # its one format: OPEN_EXR_MULTILAYER
    else:
        im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = "32"


def read_all(OpenEXR, path):
    """Every channel of every part of ``path`` as stored (half stays half), and the parts."""
    from addon.core.subpass_cache import read_parts

    parts = read_parts(OpenEXR, path)
    return {n: p for _, planes, _ in parts for n, p in planes.items()}, parts


def bench_variant(name, scene, args, tmp, OpenEXR, np, subpass_cache):
    import bpy

    im = scene.render.image_settings
    renders, files = [], []
    for k in range(args.subpasses):
        scene.cycles.sample_offset = k * args.samples
        path = tmp / f"{name}_{k}.exr"
        scene.render.filepath = str(path)
        im.exr_codec = "NONE"
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        renders.append(time.perf_counter() - t)
        files.append(path)
    render_s = statistics.median(renders)
    result = bpy.data.images["Render Result"]
    last = files[-1]
    ref_planes, ref_parts = read_all(OpenEXR, last)
    channels = sorted(ref_planes)
    half = subpass_cache.half_channels({n: p.astype(np.float32) for n, p in ref_planes.items()})
    rows = []

    def read_s(path):
        return median_time(lambda: read_all(OpenEXR, path), args.repeats)

    def identical(path, expect_half=()):
        back, _ = read_all(OpenEXR, path)
        for n in channels:
            want = ref_planes[n].astype(np.float16) if n in expect_half else ref_planes[n]
            if back[n].dtype != want.dtype or back[n].tobytes() != want.tobytes():
                return False
        return True

    # Blender's writer, on the last subpass's Render Result (the writer Cycles' output uses).
    for codec in LOSSLESS:
        im.exr_codec = codec
        path = tmp / f"{name}_blender_{codec}.exr"
        write = median_time(lambda: result.save_render(filepath=str(path), scene=scene), args.repeats)
        rows.append({"codec": codec, "by": "blender", "precision": "float32",
                     "bytes": path.stat().st_size, "write_s": write, "read_s": read_s(path),
                     "lossless": identical(path)})
    im.exr_codec = "NONE"
    # OpenEXR from Python, re-encoding the planes Cycles wrote (what store would do).
    for precision in ("float32", "half-colour"):
        parts = [(h, {n: (p.astype(np.float16) if precision != "float32" and n in half else p)
                      for n, p in planes.items()}, pname) for h, planes, pname in ref_parts]
        for codec in LOSSLESS + PYTHON_ONLY:
            path = tmp / f"{name}_python_{precision}_{codec}.exr"

            def write():
                subpass_cache.write_parts(OpenEXR, path, parts, codec)
            try:
                w = median_time(write, args.repeats)
            except Exception as exc:  # a codec this OpenEXR cannot write for these types
                rows.append({"codec": codec, "by": "python", "precision": precision, "error": str(exc)})
                continue
            rows.append({"codec": codec, "by": "python", "precision": precision,
                         "bytes": path.stat().st_size, "write_s": w, "read_s": read_s(path),
                         "lossless": identical(path, half if precision != "float32" else ())})
    none = {r["by"] + r["precision"]: r for r in rows if r.get("codec") == "NONE"}
    base = none["blenderfloat32"]
    for r in rows:
        if "bytes" in r:
            r["ratio"] = r["bytes"] / base["bytes"]
            # What a subpass pays on top of today's uncompressed copy: its write (Blender's in the
            # render, or Python's re-encode on top of Blender's NONE write) and one read per load.
            extra_write = r["write_s"] - (base["write_s"] if r["by"] == "blender" else 0.0)
            r["extra_s_per_subpass"] = extra_write + r["read_s"] - base["read_s"]
            r["extra_fraction_of_render"] = r["extra_s_per_subpass"] / render_s
    return {"render_s": render_s, "renders_s": renders, "channels": channels,
            "half_channels": sorted(half), "rows": rows}


def half_effect(scene_path, args, np):
    """Reconstruct --half-k subpasses from a float32 cache and from a half-float cache (the real
    job, twice, Mitchell and Gaussian), and compare."""
    import bpy

    from addon.blender.jobs import render_frame
    from addon.core.settings import SamplingSettings
    from addon.core.subpass_cache import SubpassCache

    bpy.ops.wm.open_mainfile(filepath=str(Path(scene_path).resolve()))
    scene = bpy.context.scene
    w, h = cli.parse_resolution(args.resolution)
    scene.render.resolution_x, scene.render.resolution_y = w, h
    scene.render.resolution_percentage = 100
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for filt in ("gaussian", "mitchell"):
            settings = SamplingSettings(subpasses=args.half_k, samples=args.samples, filter=filt)
            got = {}
            for half in (False, True):
                cache = SubpassCache(Path(d) / ("half" if half else "float"), half=half)
                got[half] = render_frame("shift", scene, settings, cache_dir=cache)
            a = got[False].pixels[..., :3].astype(np.float64)
            b = got[True].pixels[..., :3].astype(np.float64)
            err = np.abs(b - a)
            big = np.abs(a) >= 2.0 ** -14  # half's normal range: below it the error is absolute
            rel = err[big] / np.abs(a[big])
            out[filt] = {
                "rmse": float(np.sqrt(np.mean(err ** 2))),
                "mean_value": float(np.mean(np.abs(a))),
                "max_abs": float(err.max()),
                "max_relative": float(rel.max()) if rel.size else 0.0,
                "p999_relative": float(np.quantile(rel, 0.999)) if rel.size else 0.0,
                "seconds_float": got[False].metadata["render_seconds"],
                "seconds_half": got[True].metadata["render_seconds"],
            }
    out["bound_per_sample"] = 2.0 ** -11
    return out


def plot(results, path):
    from kit import plots

    plt = plots.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, variant in zip(axes, ("combined", "passes")):
        v = results[variant]
        for r in v["rows"]:
            if "bytes" not in r:
                continue
            marker = {"blender": "o", "python": "s"}[r["by"]]
            colour = "tab:orange" if r["precision"] != "float32" else ("tab:blue" if r["by"] == "blender" else "tab:green")
            ax.scatter(r["extra_fraction_of_render"] * 100, r["bytes"] / 1e6, marker=marker, color=colour)
            ax.annotate(r["codec"], (r["extra_fraction_of_render"] * 100, r["bytes"] / 1e6),
                        fontsize=7, xytext=(3, 2), textcoords="offset points")
        ax.set_title(f"{variant}: {len(v['channels'])} channels, render {v['render_s']:.2f} s/subpass")
        ax.set_xlabel("extra time per subpass (write + one read) / render time, %")
        ax.set_ylabel("MB per subpass")
        ax.grid(alpha=0.3)
    axes[0].scatter([], [], marker="o", color="tab:blue", label="Blender writes (float32)")
    axes[0].scatter([], [], marker="s", color="tab:green", label="Python re-encode (float32)")
    axes[0].scatter([], [], marker="s", color="tab:orange", label="Python re-encode (colour in half)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default=str(ROOT / "blend" / "interior.blend"))
    p.add_argument("--resolution", default="640x480")
    p.add_argument("--samples", type=int, default=1, help="samples per subpass (N)")
    p.add_argument("--subpasses", type=int, default=3, help="subpasses rendered per variant")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--half-k", type=int, default=16, help="K of the half-float reconstruction test (0: skip)")
    p.add_argument("--out", default=str(ROOT / "bench_out" / "cache_codecs"))
    args = p.parse_args(argv)
    try:
        w, h = cli.parse_resolution(args.resolution)
        if not Path(args.scene).is_file():
            raise ValueError(f"scene {args.scene!r} does not exist (run scripts/make_scenes.py)")
    except ValueError as exc:
        p.error(str(exc))
    import bpy
    import numpy as np
    import OpenEXR

    from addon.blender.jobs.cycles_setup import apply_point_sampling
    from addon.core import subpass_cache

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {"scene": Path(args.scene).name, "resolution": [w, h], "samples": args.samples,
               "subpasses": args.subpasses, "repeats": args.repeats, "threads_note":
               f"{os.cpu_count()} CPUs on this machine", "lossy_note": LOSSY_NOTE}
    with tempfile.TemporaryDirectory(dir="/dev/shm" if os.path.isdir("/dev/shm") else None) as d:
        tmp = Path(d)
        for variant in ("combined", "passes"):
            bpy.ops.wm.open_mainfile(filepath=str(Path(args.scene).resolve()))
            scene = bpy.context.scene
            scene.render.resolution_x, scene.render.resolution_y = w, h
            scene.render.resolution_percentage = 100
            apply_point_sampling(scene)
            # As the job sets a subpass up (cycles_setup.apply_samples): subpass k of a K = 256
            # render is Cycles' sample subset k·N..k·N+N.
            if "use_sample_subset" in scene.cycles.bl_rna.properties:
                scene.cycles.samples = 256 * args.samples
                scene.cycles.use_sample_subset = True
                scene.cycles.sample_subset_length = args.samples
            else:
                scene.cycles.samples = args.samples
            if variant == "passes":
                enable_passes(scene)
            results[variant] = bench_variant(variant, scene, args, tmp, OpenEXR, np, subpass_cache)
            print(f"{variant}: render {results[variant]['render_s']:.2f} s/subpass", flush=True)
            for r in results[variant]["rows"]:
                if "bytes" in r:
                    print(f"  {r['by']:7s} {r['precision']:11s} {r['codec']:8s} {r['bytes'] / 1e6:7.2f} MB "
                          f"({r['ratio']:.3f}) write {r['write_s'] * 1e3:6.1f} ms read {r['read_s'] * 1e3:6.1f} ms "
                          f"extra {r['extra_fraction_of_render'] * 100:5.1f} % lossless={r['lossless']}", flush=True)
                else:
                    print(f"  {r['by']:7s} {r['precision']:11s} {r['codec']:8s} error: {r['error']}", flush=True)
    for variant in ("combined", "passes"):
        rows = {(r["by"], r["precision"], r["codec"]): r for r in results[variant]["rows"] if "bytes" in r}
        results[variant]["cache_256_bytes"] = {
            f"{by}/{prec}/{codec}": 256 * r["bytes"] for (by, prec, codec), r in rows.items()}
    if args.half_k:
        results["half_effect"] = half_effect(args.scene, args, np)
        print("half vs float reconstruction:", json.dumps(results["half_effect"], indent=1), flush=True)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    plot(results, out / "codecs.png")
    print(f"wrote {out / 'results.json'} and {out / 'codecs.png'}")
    return 0


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
