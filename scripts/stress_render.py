"""End-to-end numerical stress of the real pipeline: small Cycles renders at the edges of the range.

    python scripts/stress_render.py [--small] [--out DIR]

Cases (each a real Cycles render, tiny):
  hdr        highlights of 1e4-1e6 next to a 0.01 background, Mitchell and Lanczos, each negative-lobe
             policy (keep / clamp / compress), re-filtered from one cached render: negative pixels,
             ringing depth and overshoot above the brightest sample (compress's at most keep's and
             clamp's);
  firefly    a path-traced scene whose tiny, very bright light makes fireflies (indirect clamp off);
  nonfinite  a shader that computes inf and inf - inf (Cycles sanitises it), then NaN/+Inf/-Inf
             injected into the real subpass pixels by wrapping ``addon.core.exr_io.read_exr``
             (the renderer's reader) for the duration of the render: every bad sample must be
             counted and no output pixel may be non-finite;
  guard      a filter radius too narrow for a sparse pattern: Mitchell of radius 0.6 whose every
             tap is in its negative lobe (weight-sum guard), and a box of radius 0.3 no sample
             reaches (uncovered pixels);
  k1024      K = 1024 subpasses of an HDR scene; the float64 accumulator compared with the same
             separable accumulation done in float32 (and in float64, to validate it);
  extreme    1x1, 1x4096 and 4096x1 renders (through the resolution percentage, Blender's minimum
             size being 4): shapes, finiteness and orientation of a gradient;
  files      failures injected while writing: no temp file left, no half-written output, the
             previous output intact; a render that fails or is cancelled mid-way leaves no
             subpass temp file, restores the scene and keeps a valid cache.

Prints a table and writes results.json and table.md to --out.  Exit status 1 if any invariant
fails (findings about other parts are listed but do not fail the run); user errors exit 2.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

import kit.bootstrap  # noqa: F401  the repository root on sys.path
from addon.core import exr_io, filters  # noqa: E402
from addon.core.reconstruct import Accumulator  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402
from kit.bootstrap import ROOT  # noqa: E402

CASES = ("hdr", "firefly", "nonfinite", "guard", "k1024", "extreme", "files")
DARK = 0.01

SIZES = {
    "small": dict(hdr=(32, 24, 8, (1e4, 1e6)), firefly=(24, 18, 8), nonfinite=(16, 12, 4), guard=(16, 12),
                  k1024=(8, 6), extreme_k=2, files=(8, 6)),
    "full": dict(hdr=(64, 48, 16, (1e4, 1e5, 1e6)), firefly=(48, 36, 16), nonfinite=(48, 36, 16),
                 guard=(32, 24), k1024=(32, 24), extreme_k=4, files=(16, 12)),
}


# -- bookkeeping ------------------------------------------------------------------------------
@dataclass
class Row:
    case: str
    setting: str
    size: Tuple[int, int]
    k: int
    stats: Dict[str, float] = field(default_factory=dict)
    checks: Dict[str, bool] = field(default_factory=dict)
    note: str = ""
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(self.checks.values())

    def to_json(self) -> dict:
        return {"case": self.case, "setting": self.setting, "size": list(self.size), "k": self.k,
                "stats": {k: _num(v) for k, v in self.stats.items()}, "checks": self.checks,
                "ok": self.ok, "note": self.note, "seconds": round(self.seconds, 3)}


def _num(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else repr(v)  # a non-finite statistic is itself a failure to show
    return v


class Stress:
    def __init__(self, mode: str, out: Path, quiet: bool):
        self.mode, self.out, self.quiet = mode, out, quiet
        self.size = SIZES[mode]
        self.rows: List[Row] = []
        self.findings: List[str] = []
        self.work = Path(tempfile.mkdtemp(prefix="cs_stress_"))

    def add(self, row: Row) -> Row:
        self.rows.append(row)
        if not self.quiet:
            bad = [k for k, v in row.checks.items() if not v]
            print(f"  {row.case:9s} {row.setting:40s} {'ok' if not bad else 'FAILED ' + ','.join(bad)}", flush=True)
        return row

    def finding(self, text: str) -> None:
        if text not in self.findings:
            self.findings.append(text)


def image_stats(pixels: np.ndarray, sample_max: Optional[float] = None) -> Dict[str, float]:
    rgb = pixels[..., :3].astype(np.float64)
    s = {"finite": bool(np.isfinite(pixels).all()), "negative_pixels": int(np.count_nonzero((rgb < 0).any(axis=2))),
         "min": float(rgb.min()), "max": float(rgb.max())}
    if sample_max:
        s["overshoot"] = s["max"] / sample_max - 1.0  # above the brightest sample: only negative lobes do that
        s["ring_depth"] = min(s["min"], 0.0) / sample_max  # negative ring, as a fraction of the peak
    return s


def render_stats(out) -> Dict[str, float]:
    return {"nonfinite": out.stats["nonfinite_samples"], "guard": out.stats["guard_pixels"],
            "clamped": out.stats["clamped"]}


# -- scenes -----------------------------------------------------------------------------------
def hdr_scene(width, height, strength):
    """A 0.01 background with two emitters of ``strength``: a ~2 px square and a thin line."""
    import scene_kit as kit  # needs bpy: imported when a scene is built

    scene = kit.reset(width, height)
    scale = 8.0
    px = scale / max(width, height)
    kit.plane(40.0, kit.emission("dark", strength=DARK))
    kit.plane(2.0 * px, kit.emission("hot", strength=strength), location=(-1.0, 0.3, 0.01),
              rotation=(0, 0, 0.4))
    line = kit.plane(1.0, kit.emission("line", strength=strength), location=(1.2, -0.2, 0.01),
                     rotation=(0, 0, 1.1))
    line.scale = (0.4 * px, 3.0, 1.0)
    kit.ortho_camera(scene, scale)
    return scene


def firefly_scene(width, height):
    """A pure diffuse floor lit only through a mirror sphere by a small, very bright light (hidden
    from diffuse rays): all of its light is caustics, found by chance samples, i.e. fireflies."""
    import bpy
    import scene_kit as kit

    scene = kit.reset(width, height)
    c = scene.cycles
    c.max_bounces = 4
    c.sample_clamp_indirect = 0.0  # Blender's default clamp (10) would cut the fireflies off
    c.sample_clamp_direct = 0.0
    c.caustics_reflective = c.caustics_refractive = True
    c.blur_glossy = 0.0
    world = bpy.data.worlds.new("dim")
    if world.node_tree is None:
        world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.02
    scene.world = world
    bpy.ops.mesh.primitive_plane_add(size=10)
    floor = bpy.context.active_object
    diffuse = bpy.data.materials.new("Diffuse")
    if diffuse.node_tree is None:
        diffuse.use_nodes = True
    nt = diffuse.node_tree
    nt.nodes.clear()
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    floor.data.materials.append(diffuse)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1, location=(0, 0, 1), segments=24, ring_count=12)
    sphere = bpy.context.active_object
    mat = bpy.data.materials.new("Mirror")
    if mat.node_tree is None:
        mat.use_nodes = True
    p = mat.node_tree.nodes["Principled BSDF"]
    p.inputs["Metallic"].default_value = 1.0
    p.inputs["Roughness"].default_value = 0.2  # tried 0, 0.05, 0.2: 0.2 gives the most fireflies
    sphere.data.materials.append(mat)
    light = bpy.data.lights.new("Spark", "POINT")
    light.energy = 1.0e5
    light.shadow_soft_size = 0.05
    obj = bpy.data.objects.new("Spark", light)
    obj.location = (1.6, -1.2, 2.2)
    obj.visible_diffuse = False  # no direct light on the floor: only the caustic path is left
    scene.collection.objects.link(obj)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.location = (0, -6, 3)
    cam.rotation_euler = (1.15, 0, 0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return scene


def gradient_scene(width, height, percentage=100):
    """Emission (x + 50, y + 50, 0) in world units under an orthographic camera: each pixel's
    value is where it was sampled, so orientation and ordering can be checked."""
    def build(nt, emit):
        coord = nt.nodes.new("ShaderNodeTexCoord")
        sep = nt.nodes.new("ShaderNodeSeparateXYZ")
        comb = nt.nodes.new("ShaderNodeCombineXYZ")
        nt.links.new(coord.outputs["Object"], sep.inputs[0])
        for axis in ("X", "Y"):
            add = nt.nodes.new("ShaderNodeMath")
            add.operation = "ADD"
            add.inputs[1].default_value = 50.0
            nt.links.new(sep.outputs[axis], add.inputs[0])
            nt.links.new(add.outputs[0], comb.inputs[axis])
        nt.links.new(comb.outputs[0], emit.inputs["Color"])

    import scene_kit as kit

    scene = kit.reset(width, height, percentage)
    kit.plane(200.0, kit.emission("coords", build=build))
    kit.ortho_camera(scene, 8.0)
    return scene


def nonfinite_shader_scene(width, height):
    """Emission strength computed as 1e30·1e30 (inf in float32) minus itself (NaN)."""
    def build(nt, emit):
        mul = nt.nodes.new("ShaderNodeMath")
        mul.operation = "MULTIPLY"
        mul.inputs[0].default_value = mul.inputs[1].default_value = 1e30
        sub = nt.nodes.new("ShaderNodeMath")
        sub.operation = "SUBTRACT"
        nt.links.new(mul.outputs[0], sub.inputs[0])
        nt.links.new(mul.outputs[0], sub.inputs[1])
        nt.links.new(sub.outputs[0], emit.inputs["Strength"])

    import scene_kit as kit

    scene = kit.reset(width, height)
    kit.plane(40.0, kit.emission("dark", strength=0.5))
    kit.plane(3.0, kit.emission("nan", build=build), location=(0, 0, 0.01))
    kit.ortho_camera(scene, 8.0)
    return scene


# -- helpers ----------------------------------------------------------------------------------
def subpass_temp_files() -> List[str]:
    """The renderer's subpass temp EXRs of this process (``cs_<pid>_*``) still on disk."""
    from addon.blender.jobs import fast_temp_dir

    return sorted(p for p in os.listdir(fast_temp_dir()) if p.startswith(f"cs_{os.getpid()}_"))


def hidden_temp_files(folder: Path) -> List[str]:
    """Temp files of atomic writes (``.name.XXXX``) left in ``folder``, recursively."""
    if not folder.exists():
        return []
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*") if p.is_file())


@contextlib.contextmanager
def patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


@contextlib.contextmanager
def inject_reads(corrupt):
    """Wrap the renderer's EXR reader: ``corrupt(index, pixels)`` edits each subpass it reads."""
    original = exr_io.read_exr
    count = [0]

    def reader(path, *a, **kw):
        pixels, names, meta = original(path, *a, **kw)
        if Path(path).name.startswith("cs_"):
            pixels = np.array(pixels)
            corrupt(count[0], pixels)
            count[0] += 1
        return pixels, names, meta

    with patched(exr_io, "read_exr", reader):
        yield count


def naive_accumulate(subpasses, filt, h, w, dtype) -> Tuple[np.ndarray, np.ndarray]:
    """The separable weighted sum written plainly, in ``dtype`` throughout -> (image, weight sum).

    Pixel p = q + d receives g(dx + 0.5 - ox) g(dy + 0.5 - oy) L(q), the Accumulator's convention.
    """
    m = int(math.ceil(filt.radius)) + 1
    num = np.zeros((h + 2 * m, w + 2 * m, 4), dtype)
    wsum = np.zeros((h + 2 * m, w + 2 * m), dtype)
    d = np.arange(-m, m + 1)
    for image, (ox, oy) in subpasses:
        img = image.astype(dtype)
        gx = filt.evaluate(d + 0.5 - ox).astype(dtype)
        gy = filt.evaluate(d + 0.5 - oy).astype(dtype)
        for j, wy in zip(d, gy):
            if wy == 0:
                continue
            for i, wx in zip(d, gx):
                if wx == 0:
                    continue
                wgt = dtype(wy) * dtype(wx)
                num[m + j:m + j + h, m + i:m + i + w] += wgt * img
                wsum[m + j:m + j + h, m + i:m + i + w] += wgt
    num, wsum = num[m:m + h, m:m + w], wsum[m:m + h, m:m + w]
    with np.errstate(divide="ignore", invalid="ignore"):
        return num / wsum[..., None], wsum


def settings(**kw) -> SamplingSettings:
    base = dict(pattern="best-candidate", subpasses=4, samples=1, filter="mitchell")
    base.update(kw)
    return SamplingSettings(**base)


# -- cases ------------------------------------------------------------------------------------
def case_hdr(st: Stress) -> None:
    from addon.blender.jobs import render_frame

    w, h, k, strengths = st.size["hdr"]
    for strength in strengths:
        scene = hdr_scene(w, h, strength)
        cache = st.work / f"hdr_{strength:g}"
        peak = [0.0]

        def look(_, image):
            peak[0] = max(peak[0], float(np.max(image[..., :3])))

        t = time.perf_counter()
        render_frame("shift", scene, settings(subpasses=k), cache_dir=str(cache), on_subpass=look)
        render_s = time.perf_counter() - t
        for fname in ("mitchell", "lanczos"):
            keep_pixels = None
            results = {}
            for policy in ("keep", "clamp", "compress"):
                t = time.perf_counter()
                out = render_frame("shift", scene, settings(subpasses=k, filter=fname, negative=policy),
                                      cache_dir=str(cache), refilter_only=True)
                row = Row("hdr", f"{strength:.0e} {fname} {policy}", (w, h), k, seconds=time.perf_counter() - t)
                row.stats = {**image_stats(out.pixels, peak[0]), **render_stats(out),
                             "_sum": float(np.sum(out.pixels[..., :3], dtype=np.float64))}
                row.checks["finite"] = row.stats["finite"]
                row.checks["refilter rendered nothing"] = out.rendered == 0 and out.cached == k
                row.checks["no rejected samples"] = row.stats["nonfinite"] == 0
                if policy == "keep":
                    keep_pixels = out.pixels
                    # The scene must actually ring, or this case stresses nothing.
                    row.checks["negative lobes ring"] = row.stats["negative_pixels"] > 0
                else:
                    row.checks["no negative output"] = row.stats["min"] >= 0.0
                if policy == "clamp":
                    # Clamping changes exactly the values that were negative under 'keep'.
                    row.checks["clamped = negatives of keep"] = (
                        row.stats["clamped"] == int(np.count_nonzero(keep_pixels < 0)))
                results[policy] = row
            # Range compression is there to tame ringing: clamped to the range of the samples that
            # reach a pixel, it cannot overshoot the brightest one (before that clamp, rangeexpand
            # exponentiated the compressed-domain overshoot: Lanczos +359 % at 1e6, keep +9 %).
            over = {p: results[p].stats["overshoot"] for p in results}
            results["compress"].checks["overshoot <= keep and clamp"] = (
                over["compress"] <= min(over["keep"], over["clamp"]))
            keep_sum = float(np.sum(keep_pixels[..., :3], dtype=np.float64))
            for row in results.values():
                row.stats["energy_vs_keep"] = row.stats.pop("_sum") / keep_sum
                st.add(row)
            energy = results["compress"].stats["energy_vs_keep"]
            if abs(energy - 1.0) > 0.1:
                st.finding(f"negative='compress' does not conserve energy around HDR highlights: {fname}, peak "
                           f"{strength:.0e}: total RGB {energy:.2f}x that of keep (filtering in the log-like "
                           "compressed domain averages towards a geometric mean)")
        st.rows[-1].note = f"subpasses rendered once in {render_s:.2f} s, re-filtered from the cache"


def case_firefly(st: Stress) -> None:
    from addon.blender.jobs import render_frame

    w, h, k = st.size["firefly"]
    scene = firefly_scene(w, h)
    cache = st.work / "firefly"
    lum = []
    peak = [0.0]

    def look(_, image):
        lum.append(image[..., :3].astype(np.float64) @ [0.2126, 0.7152, 0.0722])
        peak[0] = max(peak[0], float(np.max(image[..., :3])))

    render_frame("shift", scene, settings(subpasses=k), cache_dir=str(cache), on_subpass=look)
    stack = np.stack(lum)
    med = float(np.median(stack))
    # A firefly is a sample far above its own pixel's other samples (a highlight is bright in all).
    flies = int(np.count_nonzero(stack > 20.0 * (np.median(stack, axis=0)[None] + med)))
    for fname, policy in (("mitchell", "keep"), ("lanczos", "keep"), ("lanczos", "clamp"), ("lanczos", "compress")):
        t = time.perf_counter()
        out = render_frame("shift", scene, settings(subpasses=k, filter=fname, negative=policy),
                              cache_dir=str(cache), refilter_only=True)
        row = Row("firefly", f"{fname} {policy}", (w, h), k, seconds=time.perf_counter() - t)
        row.stats = {**image_stats(out.pixels, peak[0]), **render_stats(out),
                     "firefly_samples": flies, "sample_max_over_median": float(stack.max()) / med if med > 0 else 0.0}
        row.checks["finite"] = row.stats["finite"]
        row.checks["fireflies present"] = flies > 0
        if policy != "keep":
            row.checks["no negative output"] = row.stats["min"] >= 0.0
        st.add(row)
    st.rows[-1].note = (f"{flies} firefly samples (luminance > 20x the pixel's median sample + the image "
                        f"median), brightest {row.stats['sample_max_over_median']:.3g}x the median")


def case_nonfinite(st: Stress) -> None:
    from addon.blender.jobs import render_frame

    from kit.jobs import render_job

    w, h, k = st.size["nonfinite"]
    # 1. A shader that computes inf and NaN: Cycles sanitises it before the film.
    scene = nonfinite_shader_scene(w, h)
    bad = [0]

    def count(_, image):
        bad[0] += int(np.count_nonzero(~np.isfinite(image)))

    t = time.perf_counter()
    out = render_frame("shift", scene, settings(subpasses=k, filter="lanczos"), on_subpass=count)
    row = Row("nonfinite", "shader inf and inf-inf, lanczos", (w, h), k, seconds=time.perf_counter() - t)
    row.stats = {**image_stats(out.pixels), **render_stats(out), "nonfinite_in_exr": bad[0]}
    row.checks["finite"] = row.stats["finite"]
    row.checks["rejections counted"] = row.stats["nonfinite"] == bad[0]
    row.note = "Cycles writes no non-finite value for a NaN/Inf shader" if bad[0] == 0 else ""
    st.add(row)

    # 2. Injected into the real subpasses as they are read.
    scene = gradient_scene(w, h)
    spots = [((0, 0), 0, np.nan), ((h // 2, w // 2), 1, np.inf), ((h - 1, w - 1), 2, -np.inf),
             ((1, w - 2), 3, np.nan)]

    def corrupt(i, px):
        for (y, x), c, v in spots:
            px[y, x, c] = v
        if i == 1:
            px[h // 3] = np.nan  # a whole row of one subpass
        px[h - 1, 0, :3] = np.inf  # the same pixel in every subpass: box has nothing left there

    expected = k * len(spots) + w + k
    for fname, policy in (("mitchell", "keep"), ("lanczos", "compress"), ("box", "keep")):
        t = time.perf_counter()
        with inject_reads(corrupt) as n_read:
            out, _, acc = render_job(scene, settings(subpasses=k, filter=fname, negative=policy))
        row = Row("nonfinite", f"injected NaN/+Inf/-Inf, {fname} {policy}", (w, h), k, seconds=time.perf_counter() - t)
        row.stats = {**image_stats(out.pixels), **render_stats(out), "injected": expected,
                     "uncovered": acc.uncovered_count}
        row.checks["finite"] = row.stats["finite"]
        row.checks["every subpass read through the injector"] = n_read[0] == k
        row.checks["every bad sample counted"] = row.stats["nonfinite"] == expected
        if fname == "box":
            # Its only samples were rejected: the pixel must be reported, and black.
            row.checks["uncovered pixel reported"] = acc.uncovered_count >= 1 and bool(acc.uncovered_mask()[h - 1, 0])
            row.checks["uncovered pixel is 0"] = bool(np.all(out.pixels[h - 1, 0] == 0))
            if "uncovered" not in out.stats:
                st.finding("RenderOutput.stats and the EXR metadata have no uncovered-pixel count: pixels "
                           "that no usable sample reaches are set to 0 silently (Accumulator.uncovered_count "
                           "has it; jobs.subpass_job.SubpassRender.finish does not pass it on)")
        st.add(row)


def case_guard(st: Stress) -> None:
    from kit.jobs import render_job

    w, h = st.size["guard"]
    scene = gradient_scene(w, h)
    # At radius 0.6 an offset on a pixel edge, x = 0, puts both horizontal taps (|x| = 0.5,
    # t = 1.67) in Mitchell's negative lobe and y = 0.5 one vertical tap at the centre: every
    # weight sum g(-0.5)·g(0) + g(0.5)·g(0) is negative, so every pixel takes the fallback.
    images = []
    t = time.perf_counter()
    out, _, acc = render_job(scene, settings(subpasses=1, filter="mitchell", radius=0.6), offsets=[(0.0, 0.5)],
                             on_image=lambda _, im: images.append(im))
    row = Row("guard", "mitchell r=0.6, one offset on a pixel edge", (w, h), 1, seconds=time.perf_counter() - t)
    row.stats = {**image_stats(out.pixels), **render_stats(out), "uncovered": acc.uncovered_count}
    row.checks["finite"] = row.stats["finite"]
    row.checks["every pixel guarded"] = row.stats["guard"] == w * h
    row.checks["stats = accumulator"] = row.stats["guard"] == acc.guard_count
    row.checks["fallback = own-square sample"] = bool(np.allclose(out.pixels, images[0], rtol=1e-6, atol=0))
    st.add(row)

    for pattern, k in (("random", 2), ("poisson-disk", 4)):
        t = time.perf_counter()
        out, _, acc = render_job(scene, settings(pattern=pattern, subpasses=k, filter="mitchell", radius=0.6))
        row = Row("guard", f"mitchell r=0.6, {pattern}", (w, h), k, seconds=time.perf_counter() - t)
        row.stats = {**image_stats(out.pixels), **render_stats(out), "uncovered": acc.uncovered_count}
        row.checks["finite"] = row.stats["finite"]
        row.checks["stats = accumulator"] = row.stats["guard"] == acc.guard_count
        row.checks["no pixel lost"] = acc.uncovered_count == 0
        lo, hi = float(np.min(out.pixels[..., :2])), float(np.max(out.pixels[..., :2]))
        row.note = f"guarded {row.stats['guard']} of {w * h} pixels; output range {lo:.3g}..{hi:.3g}"
        st.add(row)

    t = time.perf_counter()
    out, _, acc = render_job(scene, settings(subpasses=2, filter="box", radius=0.3),
                             offsets=[(0.05, 0.05), (0.9, 0.1)])
    row = Row("guard", "box r=0.3, no sample within reach", (w, h), 2, seconds=time.perf_counter() - t)
    row.stats = {**image_stats(out.pixels), **render_stats(out), "uncovered": acc.uncovered_count}
    row.checks["finite"] = row.stats["finite"]
    row.checks["every pixel uncovered"] = acc.uncovered_count == w * h
    row.checks["uncovered are 0"] = bool(np.all(out.pixels == 0))
    st.add(row)


def case_k1024(st: Stress) -> None:
    from kit.jobs import render_job

    w, h = st.size["k1024"]
    k = 1024
    scene = hdr_scene(w, h, 1e5)
    images = []
    t = time.perf_counter()
    out, times, acc = render_job(scene, settings(subpasses=k, filter="lanczos"),
                                 on_image=lambda _, im: images.append(im))
    offsets = settings(subpasses=k).offsets()
    row = Row("k1024", "render, lanczos", (w, h), k, seconds=time.perf_counter() - t)
    row.stats = {**image_stats(out.pixels), **render_stats(out),
                 "cycles_seconds_per_subpass": float(np.median([c for c, _ in times]))}
    row.checks["finite"] = row.stats["finite"]
    row.checks["all subpasses rendered"] = out.rendered == k and len(images) == k
    again = Accumulator(h, w, 4, filters.make("lanczos"), negative=acc.negative, alpha_channel=3)
    for image, o in zip(images, offsets):
        again.add(image, tuple(o))
    row.checks["deterministic (bit-identical re-accumulation)"] = bool(np.array_equal(again.result(), acc.result()))
    st.add(row)

    subpasses = list(zip(images, [tuple(o) for o in offsets]))
    for fname in ("gaussian", "mitchell", "lanczos"):
        f = filters.make(fname)
        t = time.perf_counter()
        a = Accumulator(h, w, 4, f, alpha_channel=3)
        for image, o in subpasses:
            a.add(image, o)
        ref = a.result(np.float64)
        ok = ~a.guard_mask() & ~a.uncovered_mask()
        n64, _ = naive_accumulate(subpasses, f, h, w, np.float64)
        n32, ws32 = naive_accumulate(subpasses, f, h, w, np.float32)
        scale = float(np.max(np.abs(ref[ok])))
        d64 = float(np.max(np.abs(n64[ok] - ref[ok]))) / scale
        d32 = np.abs(n32[ok].astype(np.float64) - ref[ok])
        rel = d32 / np.maximum(np.abs(ref[ok]), DARK)
        row = Row("k1024", f"float32 vs float64 accumulation, {fname}", (w, h), k, seconds=time.perf_counter() - t)
        row.stats = {"max_abs_diff_f32": float(d32.max()), "max_rel_diff_f32": float(rel.max()),
                     "max_diff_f32_over_peak": float(d32.max()) / scale, "max_diff_f64_over_peak": d64,
                     "finite": bool(np.isfinite(n32[ok]).all())}
        row.checks["float64 re-implementation agrees (< 1e-12 of peak)"] = d64 < 1e-12
        row.checks["float32 result finite"] = row.stats["finite"]
        st.add(row)


def case_extreme(st: Stress) -> None:
    from kit.jobs import render_job

    k = st.size["extreme_k"]
    # Blender's smallest resolution is 4 px: 1 px comes from the percentage (4 x 25 % = 1).
    for (rx, ry, pct) in ((4, 4, 25), (4, 16384, 25), (16384, 4, 25)):
        w, h = rx * pct // 100, ry * pct // 100
        scene = gradient_scene(rx, ry, pct)
        for fname in ("box", "lanczos"):
            t = time.perf_counter()
            out, _, acc = render_job(scene, settings(subpasses=k, filter=fname))
            row = Row("extreme", f"{w}x{h} {fname}", (w, h), k, seconds=time.perf_counter() - t)
            row.stats = {**image_stats(out.pixels), **render_stats(out), "uncovered": acc.uncovered_count}
            row.checks["finite"] = row.stats["finite"]
            row.checks["shape"] = out.pixels.shape == (h, w, 4)
            row.checks["no pixel lost"] = acc.uncovered_count == 0
            if fname == "box":
                red, green = out.pixels[..., 0].astype(np.float64), out.pixels[..., 1].astype(np.float64)
                row.checks["values in the scene's range"] = bool(
                    np.all((red > 45) & (red < 55) & (green > 45) & (green < 55)))
                if w > 1:
                    row.checks["x grows to the right"] = bool(np.all(np.diff(red[0]) > 0))
                if h > 1:
                    row.checks["y grows upwards (rows top-down)"] = bool(np.all(np.diff(green[:, 0]) < 0))
            st.add(row)


def case_files(st: Stress) -> None:
    import bpy
    import OpenEXR

    from addon.blender import output
    from addon.blender.jobs import RenderCancelled, render_frame
    from addon.core import subpass_cache

    w, h = st.size["files"]
    folder = st.out / "files"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    target = folder / "result.exr"
    good = np.random.default_rng(0).random((h, w, 4)).astype(np.float32)
    output.write_exr(target, good, {"case": "good"})
    before = target.read_bytes()

    real_file = OpenEXR.File

    class FailingFile:
        """OpenEXR.File whose write() leaves half a file behind, then fails."""

        def __init__(self, *a, **kw):
            self.inner = real_file(*a, **kw)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def write(self, path):
            self.inner.write(path)
            data = Path(path).read_bytes()
            Path(path).write_bytes(data[: len(data) // 2])
            raise self.error

    for label, error in (("OSError", OSError("disk full (injected)")), ("KeyboardInterrupt", KeyboardInterrupt())):
        FailingFile.error = error
        t = time.perf_counter()
        raised = None
        with patched(OpenEXR, "File", FailingFile):
            try:
                output.write_exr(target, good * 2, {"case": "failed"})
            except BaseException as exc:  # noqa: B036 - KeyboardInterrupt is the injected failure
                raised = exc
        row = Row("files", f"write_exr fails mid-write ({label})", (w, h), 0, seconds=time.perf_counter() - t)
        row.checks["error propagated"] = isinstance(raised, type(error))  # OSError: as exr_io.WriteError
        row.checks["no temp file left"] = not hidden_temp_files(folder)
        row.checks["previous output intact"] = target.read_bytes() == before
        row.checks["previous output readable"] = bool(np.array_equal(exr_io.read_exr(target)[0], good))
        row.stats = {"files_in_folder": len(list(folder.iterdir()))}
        st.add(row)

    scene = gradient_scene(w, h)
    png = folder / "preview.png"

    def fail_replace(*a, **kw):
        raise OSError("rename failed (injected)")

    t = time.perf_counter()
    raised = None
    with patched(output.os, "replace", fail_replace):
        try:
            output.write_png_preview(scene, good, png)
        except OSError as exc:
            raised = exc
    row = Row("files", "write_png_preview fails on rename", (w, h), 0, seconds=time.perf_counter() - t)
    row.checks["error propagated"] = raised is not None
    row.checks["no temp file left"] = not hidden_temp_files(folder)
    row.checks["no partial preview"] = not png.exists()
    st.add(row)

    # A render whose subpass 2 cannot be read: nothing of it may stay on disk, the scene comes back.
    def broken(i, px):
        if i == 2:
            raise exr_io.ExrError("injected: subpass 2 unreadable")

    cam = scene.camera.data
    before_state = (cam.shift_x, cam.shift_y, scene.cycles.pixel_filter_type, scene.cycles.filter_width,
                    scene.render.filepath, scene.cycles.samples)
    cache = st.work / "files_cache"
    for label in ("read error at subpass 2", "cancelled after 2 subpasses"):
        t = time.perf_counter()
        raised = None
        calls = [0]

        def cancel():
            calls[0] += 1
            return calls[0] > 2

        try:
            if label.startswith("read"):
                with inject_reads(broken):
                    render_frame("shift", scene, settings(subpasses=4), cache_dir=str(cache / "a"))
            else:
                render_frame("shift", scene, settings(subpasses=4), cache_dir=str(cache / "b"), cancel=cancel)
        except (exr_io.ExrError, RenderCancelled) as exc:
            raised = exc
        after = (cam.shift_x, cam.shift_y, scene.cycles.pixel_filter_type, scene.cycles.filter_width,
                 scene.render.filepath, scene.cycles.samples)
        sub = cache / ("a" if label.startswith("read") else "b")
        entries = subpass_cache.SubpassCache(sub).entries()
        cached = len(entries[0].available()) if entries else None
        row = Row("files", f"render: {label}", (w, h), 4, seconds=time.perf_counter() - t)
        row.stats = {"cached_subpasses": cached if cached is not None else 0}
        row.checks["error propagated"] = raised is not None
        row.checks["no subpass temp file left"] = not subpass_temp_files()
        row.checks["scene restored"] = after == before_state
        row.checks["no temp file in the cache"] = not hidden_temp_files(sub)
        row.checks["cache keeps the finished subpasses"] = cached == 2
        if cached == 2:
            # Those subpasses must be reusable: a re-run renders only what is missing.
            out = render_frame("shift", scene, settings(subpasses=4), cache_dir=str(sub))
            row.checks["re-run reuses the cache"] = out.cached == 2 and out.rendered == 2
            row.checks["re-run finite"] = bool(np.isfinite(out.pixels).all())
        st.add(row)

    # A subpass record's write failing half-way (its rename), after its EXR was published.
    sub = cache / "c"
    real_replace = os.replace

    def fail_record(src, dst, *a, **kw):
        if Path(dst).name.startswith("subpass_") and str(dst).endswith(".json"):
            raise OSError("rename failed (injected)")
        return real_replace(src, dst, *a, **kw)

    t = time.perf_counter()
    raised = None
    with patched(os, "replace", fail_record):  # exr_io.publish renames through os
        try:
            render_frame("shift", scene, settings(subpasses=2), cache_dir=str(sub))
        except OSError as exc:
            raised = exc
    left = hidden_temp_files(sub)
    row = Row("files", "cache record rename fails", (w, h), 2, seconds=time.perf_counter() - t)
    row.stats = {"temp_files_left": len(left)}
    row.checks["error propagated"] = raised is not None
    row.checks["no subpass temp file left"] = not subpass_temp_files()
    row.checks["no cached EXR without its record"] = not list(sub.glob("*/subpass_*.exr"))
    if left:
        st.finding(f"exr_io.write_atomic (a cache record) leaves its temp file behind when the write or the "
                   f"rename fails (found {left[0]!r})")
        row.note = "temp record left behind (see findings)"
    st.add(row)
    bpy.ops.wm.read_factory_settings(use_empty=True)


# -- report -----------------------------------------------------------------------------------
COLUMNS = (("case", 9), ("setting", 42), ("size", 9), ("K", 5), ("finite", 6), ("neg px", 6), ("min", 10),
           ("overshoot", 9), ("nonfin", 6), ("guard", 6), ("uncov", 5), ("clamped", 7), ("s", 6), ("ok", 4))


def _cell(v, spec=".3g") -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def table_rows(rows: Sequence[Row]) -> List[List[str]]:
    out = []
    for r in rows:
        s = r.stats
        out.append([r.case, r.setting, f"{r.size[0]}x{r.size[1]}", str(r.k), _cell(s.get("finite")),
                    _cell(s.get("negative_pixels")), _cell(s.get("min")), _cell(s.get("overshoot"), ".2%")
                    if s.get("overshoot") is not None else "–", _cell(s.get("nonfinite")), _cell(s.get("guard")),
                    _cell(s.get("uncovered")), _cell(s.get("clamped")), f"{r.seconds:.2f}",
                    "ok" if r.ok else "FAIL"])
    return out


def text_table(rows: Sequence[Row]) -> str:
    head = [c for c, _ in COLUMNS]
    body = table_rows(rows)
    widths = [max(wd, *(len(b[i]) for b in body)) if body else wd for i, (_, wd) in enumerate(COLUMNS)]
    fmt = lambda cells: "  ".join(c.ljust(wd) for c, wd in zip(cells, widths))  # noqa: E731
    return "\n".join([fmt(head), fmt(["-" * wd for wd in widths])] + [fmt(b) for b in body])


def markdown_table(rows: Sequence[Row], findings: Sequence[str], extra: Sequence[Row]) -> str:
    head = [c for c, _ in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(b) + " |" for b in table_rows(rows)]
    if extra:
        lines += ["", "float32 vs float64 accumulation (K = 1024, HDR scene):", "",
                  "| filter | max abs diff | max rel diff | max diff / peak |", "|---|---:|---:|---:|"]
        for r in extra:
            lines.append(f"| {r.setting.split(', ')[-1]} | {r.stats['max_abs_diff_f32']:.3g} | "
                         f"{r.stats['max_rel_diff_f32']:.3g} | {r.stats['max_diff_f32_over_peak']:.3g} |")
    fails = [f"{r.case} / {r.setting}: {', '.join(k for k, v in r.checks.items() if not v)}" for r in rows if not r.ok]
    lines += ["", "Failed invariants: " + ("none" if not fails else "; ".join(fails))]
    if findings:
        lines += ["", "Findings (other parts of the pipeline):", ""] + [f"- {f}" for f in findings]
    notes = [f"- {r.case} / {r.setting}: {r.note}" for r in rows if r.note]
    if notes:
        lines += ["", "Notes:", ""] + notes
    return "\n".join(lines) + "\n"


def run(mode: str, out: Path, cases: Sequence[str], quiet: bool) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    st = Stress(mode, out, quiet)
    t0 = time.perf_counter()
    try:
        for name in cases:
            if not quiet:
                print(f"{name}:", flush=True)
            with np.errstate(all="raise", under="ignore"):  # a stray overflow or 0/0 is a bug here
                globals()[f"case_{name}"](st)
    finally:
        shutil.rmtree(st.work, ignore_errors=True)
    accum = [r for r in st.rows if r.case == "k1024" and r.setting.startswith("float32")]
    main_rows = [r for r in st.rows if r not in accum]
    report = {"mode": mode, "cpu_count": os.cpu_count(), "seconds": time.perf_counter() - t0,
              "rows": [r.to_json() for r in st.rows], "findings": st.findings,
              "ok": all(r.ok for r in st.rows), "leftover_subpass_temp_files": subpass_temp_files()}
    report["ok"] = report["ok"] and not report["leftover_subpass_temp_files"]
    (out / "results.json").write_text(json.dumps(report, indent=1, allow_nan=False))
    md = markdown_table(main_rows, st.findings, accum)
    (out / "table.md").write_text(md)
    if not quiet:
        print()
        print(text_table(main_rows))
        print()
        print(md[md.index("float32"):] if accum else md)
        print(f"{len(st.rows)} rows, {'all invariants hold' if report['ok'] else 'INVARIANTS FAILED'} "
              f"({report['seconds']:.1f} s); wrote {out}")
    return report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="stress_render.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--small", action="store_true", help="tiny sizes for the test suite")
    p.add_argument("--out", default=str(ROOT / "bench_out" / "stress_render"), help="output folder")
    p.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    try:
        cases = [c.strip() for c in args.cases.split(",") if c.strip()]
        unknown = [c for c in cases if c not in CASES]
        if unknown or not cases:
            raise ValueError(f"--cases {args.cases!r}: {unknown or 'nothing'} is not a case; choose from {list(CASES)}")
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {args.out!r} exists and is not a folder")
        report = run("small" if args.small else "full", out, cases, args.quiet)
    except ValueError as exc:
        print(f"stress_render.py: error: {exc}", file=sys.stderr)
        return 2
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    import kit.cli

    kit.cli.main_exit(main)  # Blender's own lines hidden unless --verbose
