"""Blender 5.2's native pixel jitter against the camera shift: sample positions, image error, speed.

    python scripts/study_pixel_jitter.py [--out bench_out/pixel_jitter] [--subpasses 64]
                                         [--position-subpasses 16] [--position-samples 16]
                                         [--speed-subpasses 8] [--repeats 3]

Needs bpy 5.2+ (``scene.cycles.use_pixel_jitter``).  Three ways to render a subpass at offset o:
- ``shift``: the renderer's way: camera shift by o, Gaussian filter of width 0.01, persistent data;
- ``override-fresh``: ``use_pixel_jitter`` with ``scene["override_pixel_jitter_sample"] =
  (-ox, oy - 1)`` (docs/pixel_jitter.md), persistent data off;
- ``override-persistent``: the same with persistent data on.
All use sample subsets (``samples = K*N``, ``sample_offset = k*N``) and a new output path per render.

1. Positions: an orthographic view of a plane whose emission is its own coordinates; every sample
   rendered alone (subset length 1), its position read from the pixel, against the offset.
2. Images: K subpasses of N = 1 reconstructed with the box filter against Cycles' own BOX render
   of many samples (the converged box-filtered image; half the RMS difference of its two halves
   is its own noise), on a sharp checkerboard and on a path-traced scene.  ``repeat`` renders the
   path-traced subpass 0 again at the end of the run: 0 means the same image.
3. Speed: a 330k-triangle path-traced scene, one sample per subpass, blocks of subpasses per
   method alternating over ``--repeats`` rounds (side by side, so machine load hits all alike);
   the median seconds per subpass render (Cycles and the EXR write) per method.
Writes ``results.json``.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the in-process test scenes

METHODS = ("shift", "override-fresh", "override-persistent")


class Renderer:
    """One scene rendered as subpasses by one of METHODS; a new EXR path for every render."""

    def __init__(self, scene, tmp: Path):
        from addon.blender.jobs import cycles_setup

        self.scene = scene
        self.tmp = tmp
        self.count = 0
        cycles_setup.apply_point_sampling(scene)
        c = scene.cycles
        c.use_sample_subset = True
        r = scene.render
        from addon.core.camera_shift import effective_resolution

        self.size = effective_resolution(r.resolution_x, r.resolution_y, r.resolution_percentage)

    def render(self, method: str, offset, subpasses: int, samples: int, index: int):
        """Subpass ``index`` of ``subpasses`` (``samples`` each) at ``offset``; (image, seconds)."""
        from addon.core import exr_io
        from addon.core.camera_shift import offset_to_shift

        import bpy

        s, c, r = self.scene, self.scene.cycles, self.scene.render
        cam = s.camera.data
        ox, oy = float(offset[0]), float(offset[1])
        c.samples, c.sample_subset_length, c.sample_offset = subpasses * samples, samples, index * samples
        if method == "shift":
            c.use_pixel_jitter = False
            r.use_persistent_data = True
            cam.shift_x, cam.shift_y = offset_to_shift((ox, oy), *self.size, r.pixel_aspect_x,
                                                       r.pixel_aspect_y, cam.sensor_fit)
        else:
            c.use_pixel_jitter = True
            r.use_persistent_data = method == "override-persistent"
            cam.shift_x = cam.shift_y = 0.0
            s["override_pixel_jitter_sample"] = (-ox, oy - 1.0)
        self.count += 1
        r.filepath = str(self.tmp / f"study_pixel_jitter_{self.count}.exr")
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        seconds = time.perf_counter() - t
        image = exr_io.read_exr(r.filepath)[0]
        Path(r.filepath).unlink()
        return image, seconds


def native_box(scene, samples: int, tmp: Path, seed: int):
    """Cycles' own BOX filter render (width 1): the converged box-filtered image."""
    from addon.core import exr_io

    import bpy

    from addon.blender.jobs import cycles_setup

    cycles_setup.apply_point_sampling(scene)  # EXR output, no denoiser, no adaptive sampling
    c, r = scene.cycles, scene.render
    c.use_pixel_jitter = False
    c.pixel_filter_type, c.filter_width = "BOX", 1.0
    c.use_sample_subset, c.samples, c.seed = False, samples, seed
    scene.camera.data.shift_x = scene.camera.data.shift_y = 0.0
    r.use_persistent_data = False
    r.filepath = str(tmp / f"study_pixel_jitter_native_{seed}.exr")
    bpy.ops.render.render(write_still=True)
    image = exr_io.read_exr(r.filepath)[0]
    Path(r.filepath).unlink()
    return image


def positions(img, width, height, scale):
    import scenes

    unit = scale / width
    x = (img[..., 0] - scenes.OFFSET) / unit + width / 2 - np.arange(width)[None, :]
    y = height / 2 - (img[..., 1] - scenes.OFFSET) / unit - np.arange(height)[:, None]
    return x, y


def study_positions(offsets, samples, tmp):
    import scenes

    w, h, scale = 64, 48, 12.8
    out = {}
    for method in METHODS:
        renderer = Renderer(scenes.coordinate_scene(w, h, ortho_scale=scale), tmp)
        errors = []
        for k, o in enumerate(offsets):
            for j in range(samples):  # sample j of subpass k alone: a subset of length 1
                img, _ = renderer.render(method, o, len(offsets) * samples, 1, k * samples + j)
                x, y = positions(img, w, h, scale)
                errors.append(np.hypot(x - o[0], y - o[1]).ravel())
        e = np.concatenate(errors)
        out[method] = {
            "samples_measured": int(e.size),
            "rms_px": float(np.sqrt(np.mean(e ** 2))),
            "max_px": float(e.max()),
            "p99_9_px": float(np.quantile(e, 0.999)),
            "fraction_over_0.01_px": float(np.mean(e > 0.01)),
            "fraction_over_0.1_px": float(np.mean(e > 0.1)),
        }
        print(f"positions {method}: {out[method]}", flush=True)
    return out


def rmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64)[..., :3] - np.asarray(b, np.float64)[..., :3]) ** 2)))


def study_images(offsets, tmp, reference_samples):
    import scenes

    from addon.core import filters
    from addon.core.reconstruct import Accumulator

    out = {}
    for name, make in (("checker", lambda: scenes.checker_scene(64, 48)),
                       ("lit", lambda: scenes.lit_scene(64, 48))):
        scene = make()
        half = reference_samples // 2
        ref_a = native_box(scene, half, tmp, seed=101)
        ref_b = native_box(scene, half, tmp, seed=202)
        reference = (ref_a.astype(np.float64) + ref_b) / 2
        entry = {"reference_samples": 2 * half, "reference_noise_rmse": rmse(ref_a, ref_b) / 2}
        images = {}
        for method in METHODS:
            scene = make()
            scene.cycles.seed = 0
            renderer = Renderer(scene, tmp)
            acc = Accumulator(48, 64, 4, filters.make("box"))
            first = None
            for k, o in enumerate(offsets):
                img, _ = renderer.render(method, o, len(offsets), 1, k)
                first = img if first is None else first
                acc.add(img, o)
            again, _ = renderer.render(method, offsets[0], len(offsets), 1, 0)
            images[method] = acc.result()
            entry[method] = {"rmse": rmse(images[method], reference),
                             "repeat_subpass0_rms_difference": rmse(again, first)}
        entry["shift_vs_override_fresh_rms_difference"] = rmse(images["shift"], images["override-fresh"])
        out[name] = entry
        print(f"images {name}: {entry}", flush=True)
    return out


def study_speed(subpasses, repeats, tmp):
    import bpy
    import scenes

    scene = scenes.lit_scene(64, 48)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=8, radius=0.8, location=(1.5, 0, 0.8))
    triangles = sum(len(o.data.polygons) for o in scene.objects if o.type == "MESH")
    renderer = Renderer(scene, tmp)
    rng = np.random.default_rng(0)
    offsets = rng.random((subpasses, 2))
    times = {m: [] for m in METHODS}
    for _ in range(repeats):
        for method in METHODS:
            renderer.render(method, offsets[0], subpasses, 1, 0)  # untimed: the switch re-syncs
            for k, o in enumerate(offsets):
                times[method].append(renderer.render(method, o, subpasses, 1, k)[1])
    med = {m: statistics.median(t) for m, t in times.items()}
    out = {"triangles": triangles, "resolution": "64x48", "samples_per_subpass": 1,
           "renders_per_method": len(times["shift"]),
           "median_seconds_per_subpass": med,
           "ratio_to_shift": {m: med[m] / med["shift"] for m in METHODS}}
    print(f"speed: {out}", flush=True)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "bench_out" / "pixel_jitter"))
    p.add_argument("--subpasses", type=int, default=64, help="K for the image study (N = 1)")
    p.add_argument("--position-subpasses", type=int, default=16)
    p.add_argument("--position-samples", type=int, default=16)
    p.add_argument("--reference-samples", type=int, default=2048)
    p.add_argument("--speed-subpasses", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    for name in ("subpasses", "position_subpasses", "position_samples", "speed_subpasses", "repeats"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.reference_samples < 2:
        p.error(f"--reference-samples must be at least 2, got {args.reference_samples}")
    import bpy

    if "use_pixel_jitter" not in bpy.context.scene.cycles.bl_rna.properties:
        p.error(f"Blender {bpy.app.version_string} has no scene.cycles.use_pixel_jitter (new in 5.2)")
    from addon.blender.jobs.cycles_setup import fast_temp_dir
    from addon.core import patterns

    tmp = Path(fast_temp_dir())
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    results = {
        "blender": bpy.app.version_string,
        "command": " ".join(["python", "scripts/study_pixel_jitter.py"] + list(argv if argv is not None else sys.argv[1:])),
        "positions": study_positions(patterns.generate("best-candidate", args.position_subpasses, seed=0),
                                     args.position_samples, tmp),
        "images": study_images(patterns.generate("best-candidate", args.subpasses, seed=0), tmp,
                               args.reference_samples),
        "speed": study_speed(args.speed_subpasses, args.repeats, tmp),
    }
    results["seconds"] = time.perf_counter() - started
    path = out_dir / "results.json"
    part = path.with_suffix(".json.part")
    part.write_text(json.dumps(results, indent=2) + "\n")
    part.replace(path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
