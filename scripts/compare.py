"""Compare subpixel patterns and reconstruction filters with Cycles' own sampling, against references.

    python scripts/compare.py blend/zone_plate.blend --patterns jittered,poisson-disk,best-candidate \\
        --filters box,gaussian,mitchell,lanczos,blackman-harris --subpasses 16 --samples 4 --out out/zp
    blender -b blend/fence.blend -P scripts/compare.py -- --resolution 320x240 --out out/fence

Each pattern is rendered once (K subpasses of N samples, cached) and re-filtered from the cache
with every filter.  A ``pattern@mode`` entry (``--patterns jittered,best-candidate@atlas,
poisson-disk@camera``; no suffix = ``shift``) renders that pattern's image-plane version through
the OSL offset camera instead: per-pixel renders have no subpass cache, so each is rendered once
per run and every filter is reconstructed from the same slots as they arrive.  Cycles' native render (Blackman-Harris 1.5 and box) at the same K·N samples
per pixel is the baseline.  The reference for a filter is a jittered render with many subpasses
(--reference-subpasses) reconstructed with that same filter, so each method is scored against
what its own filter converges to, not penalised for being sharper or softer.  Box and the
Cycles-compatible filters are also cross-checked against a high-sample native Cycles render.

Writes to --out: contact_sheet.png, crops.png (+ crops/), heatmaps.png, patterns.png, images/
(one PNG per method, through the scene's view transform), results.json and results.md.
Re-running with the same --cache renders nothing that was rendered before.  The .blend is never
modified.  User errors exit with status 2 and one message, no traceback.
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core import cli, filters, patterns  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

DEFAULT_PATTERNS = "jittered,poisson-disk,best-candidate"
DEFAULT_FILTERS = "box,gaussian,mitchell,lanczos,blackman-harris"
REFERENCE_PATTERN = "jittered"
# Cycles' native baselines: (label, Cycles filter type, Cycles width).
NATIVE = (("blackman-harris 1.5", "BLACKMAN_HARRIS", 1.5), ("box", "BOX", 1.0))
# Distinct from the tested renders' Cycles seed: a reference that shared their light-path noise
# would flatter them, its error would correlate with theirs.
REFERENCE_SEED_OFFSET = 7919
LUMA = np.array([0.2126, 0.7152, 0.0722])
SLUG = re.compile(r"[^a-z0-9.]+")


# -- arguments --------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    from addon.blender.render_modes import DEFAULT_MODE, MODE_NAMES  # imports no bpy

    p = argparse.ArgumentParser(prog="compare.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("blend", nargs="?", help="scene to open (omit when Blender already opened one)")
    cli.add_sampling_arguments(p)
    # One pattern and one filter make no comparison: these two are replaced by lists.
    p.set_defaults(pattern=None, filter=None)
    for action in p._actions:
        if action.dest in ("pattern", "filter"):
            action.help = argparse.SUPPRESS
    g = p.add_argument_group("comparison")
    g.add_argument("--patterns", default=DEFAULT_PATTERNS, help=f"comma-separated, each NAME or NAME@MODE, MODE one of {', '.join(MODE_NAMES)} "
                        f"(default {DEFAULT_MODE}; see render.py --mode) (default {DEFAULT_PATTERNS})")
    g.add_argument("--filters", default=DEFAULT_FILTERS, help=f"comma-separated (default {DEFAULT_FILTERS})")
    g.add_argument("--reference-subpasses", type=int, default=256, metavar="K",
                   help="subpasses of the jittered reference render (default 256)")
    g.add_argument("--reference-samples", type=int, default=None, metavar="N",
                   help="samples per reference subpass (default: --samples)")
    g.add_argument("--no-cross-check", action="store_true",
                   help="skip the high-sample native Cycles renders that cross-check the references")
    g.add_argument("--crop", metavar="X0,Y0,X1,Y1",
                   help="region to magnify, pixels, rows top-down (default: highest error variance)")
    g.add_argument("--crop-size", type=int, default=32, help="side of the automatic crop (default 32)")
    g.add_argument("--magnify", type=int, default=8, help="nearest-neighbour magnification of crops (default 8)")
    g = p.add_argument_group("scene and output")
    g.add_argument("--resolution", metavar="WxH", help="override the render resolution, e.g. 320x240")
    g.add_argument("--percentage", type=int, help="override the resolution percentage (1-10000)")
    g.add_argument("--out", default="compare_out", help="output folder (created; default compare_out)")
    g.add_argument("--cache", metavar="DIR", help="subpass and native render cache (default OUT/cache)")
    g.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


parse_names = cli.parse_names


MODE_SEP = "@"


@dataclass(frozen=True)
class Spec:
    """One tested pattern in one render mode (``best-candidate@atlas``)."""

    pattern: str
    mode: str

    @property
    def label(self) -> str:
        return self.pattern if self.mode == "shift" else f"{self.pattern}{MODE_SEP}{self.mode}"

    @property
    def per_pixel(self) -> bool:
        return self.mode != "shift"


def parse_methods(text: str) -> List[Spec]:
    """``--patterns`` entries ``pattern`` or ``pattern@mode``, each valid and once."""
    from addon.blender.render_modes import DEFAULT_MODE, MODE_NAMES  # imports no bpy
    from addon.core.image_plane_patterns import IMAGE_PLANE_PATTERNS

    entries = [n.strip() for n in (text or "").split(",") if n.strip()]
    if not entries:
        raise ValueError(f"--patterns {text!r} names no pattern")
    specs = []
    for entry in entries:
        name, sep, mode = entry.partition(MODE_SEP)
        name, mode = name.strip(), mode.strip() if sep else DEFAULT_MODE
        if name not in patterns.PATTERNS:
            raise ValueError(f"--patterns: {name!r} is not a pattern; choose one of {sorted(patterns.PATTERNS)}")
        if mode not in MODE_NAMES:
            raise ValueError(f"--patterns {entry!r}: {mode!r} is not a render mode; choose one of "
                             f"{list(MODE_NAMES)}")
        spec = Spec(name, mode)
        if spec.per_pixel and name not in IMAGE_PLANE_PATTERNS:
            raise ValueError(f"--patterns {entry!r}: pattern {name!r} has no image-plane version for mode "
                             f"{mode!r}; choose one of {list(IMAGE_PLANE_PATTERNS)}")
        specs.append(spec)
    labels = [s.label for s in specs]
    twice = sorted({n for n in labels if labels.count(n) > 1})
    if twice:
        raise ValueError(f"--patterns {text!r} names {twice[0]!r} twice")
    return specs


def check_modes_available(specs: Sequence[Spec], scene=None) -> None:
    """ValueError with ``mode_unavailable_reason`` when a per-pixel mode cannot run (here, on ``scene``)."""
    from addon.blender.render_modes import mode_unavailable_reason

    for spec in specs:
        if spec.per_pixel:
            reason = mode_unavailable_reason(scene, spec.mode)
            if reason:
                raise ValueError(f"--patterns {spec.label!r}: mode {spec.mode!r} is unavailable: {reason}")


def parse_crop(text: Optional[str], width: int, height: int) -> Optional[Tuple[int, int, int, int]]:
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*,\s*(\d+)\s*,\s*(\d+)\s*,\s*(\d+)\s*", text)
    if not m:
        raise ValueError(f"--crop {text!r} must be four integers x0,y0,x1,y1")
    x0, y0, x1, y1 = map(int, m.groups())
    if not (0 <= x0 < x1 <= width and 0 <= y0 < y1 <= height):
        raise ValueError(f"--crop {text!r} must satisfy 0 <= x0 < x1 <= {width} and 0 <= y0 < y1 <= {height}")
    return x0, y0, x1, y1


def check_args(args) -> None:
    if args.pattern is not None or args.filter is not None:
        raise ValueError("compare.py takes --patterns and --filters (comma-separated lists), "
                         "not --pattern/--filter")
    if not 1 <= args.reference_subpasses <= 4096:
        raise ValueError(f"--reference-subpasses {args.reference_subpasses!r} must be between 1 and 4096")
    if args.reference_samples is not None and args.reference_samples < 1:
        raise ValueError(f"--reference-samples {args.reference_samples!r} must be at least 1")
    if args.magnify < 1 or args.magnify > 64:
        raise ValueError(f"--magnify {args.magnify!r} must be between 1 and 64")
    if args.crop_size < 2:
        raise ValueError(f"--crop-size {args.crop_size!r} must be at least 2")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {args.out!r} exists and is not a folder")


def _args_for(args, registry, chosen: str):
    """A copy of ``args`` without the parameter flags of the other variants.

    ``cli.settings_from_args`` rightly rejects ``--lanczos-tau`` for a box filter; in a comparison
    such a flag applies to the variants that own it and is silent for the rest.
    """
    clean = copy.copy(args)
    for flag, users in cli._param_flags(registry).items():
        if chosen not in [u[0] for u in users]:
            setattr(clean, cli._dest(flag), None)
    return clean


def settings_for(args, pattern: str, filter_name: str, subpasses=None, samples=None):
    a = _args_for(_args_for(args, patterns.PATTERNS, pattern), filters.FILTERS, filter_name)
    a.subpasses = subpasses or args.subpasses
    a.samples = samples or args.samples
    return cli.settings_from_args(a, filter_name=filter_name, pattern=pattern)


def cycles_equivalent(f) -> Optional[Tuple[str, float]]:
    """The native Cycles (filter type, width) whose pixel filter is exactly ``f``, if any."""
    if f.name == "box" and f.radius == 0.5:
        return "BOX", 1.0
    if f.name in ("blackman-harris", "cycles-blackman-harris"):
        return "BLACKMAN_HARRIS", f.radius  # both are zero for |x| >= width
    if f.name == "cycles-gaussian":
        return "GAUSSIAN", f.params["cycles_width"]
    return None


# -- progress ---------------------------------------------------------------------------------
class Eta:
    """Progress over the whole comparison, in samples per pixel still to render.

    The rate is measured on what was actually rendered; cached work counts as done at no cost,
    so a re-run from the cache shows ETA 0 once it has found everything there.
    """

    def __init__(self, total_spp: int, quiet: bool):
        self.total = total_spp
        self.done = 0
        self.rendered_spp = 0
        self.rendered_seconds = 0.0
        self.quiet = quiet
        self.t0 = time.perf_counter()

    def advance(self, spp: int, seconds: Optional[float]) -> None:
        self.done += spp
        if seconds is not None:
            self.rendered_spp += spp
            self.rendered_seconds += seconds

    def eta(self) -> Optional[float]:
        left = max(self.total - self.done, 0)
        if left == 0:
            return 0.0
        if not self.rendered_spp:
            return None
        return left * self.rendered_seconds / self.rendered_spp

    def log(self, what: str) -> None:
        if self.quiet:
            return
        eta = self.eta()
        pct = 100.0 * self.done / self.total if self.total else 100.0
        eta_text = "?" if eta is None else f"{eta:.1f} s"
        print(f"[{pct:5.1f}%] {what}  elapsed {time.perf_counter() - self.t0:.1f} s  ETA {eta_text}", flush=True)


# -- rendering --------------------------------------------------------------------------------
@dataclass
class Method:
    name: str  # "pattern + filter" or "pattern@mode + filter", unique
    kind: str  # "custom" | "native" | "reference"
    pattern: Optional[str]
    filter: str
    pixels: np.ndarray  # float32 (H, W, 4), linear, rows top-down
    seconds: float  # what producing this image costs: rendering plus reconstruction
    render_seconds: float
    reconstruct_seconds: float
    rendered: int  # Cycles renders done in this run for it (subpasses or one native render)
    cached: int
    reference: str = ""  # name of the method it is scored against
    spp: int = 0
    extra: dict = field(default_factory=dict)
    mode: Optional[str] = "shift"  # render mode; None for Cycles' native renders
    series: str = ""  # the --patterns entry it belongs to (its contact-sheet row)

    @property
    def slug(self) -> str:
        return SLUG.sub("-", self.name.lower()).strip("-")


class TimingLog:
    """Render seconds of cached work, so a re-run from the cache still labels methods with the time
    they took to render (a cache hit costs nothing, which is not what the comparison is about)."""

    def __init__(self, folder: Path):
        self.path = folder / "timings.json"
        try:
            self.data = json.loads(self.path.read_text()) if self.path.is_file() else {}
        except ValueError:
            self.data = {}  # a damaged log only costs labels, never a wrong image

    def get(self, key: str) -> Optional[float]:
        value = self.data.get(key)
        return float(value) if isinstance(value, (int, float)) else None

    def put(self, key: str, seconds: float) -> None:
        self.data[key] = round(float(seconds), 4)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1, sort_keys=True))
        os.replace(tmp, self.path)


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:24]


class Renderer:
    """Renders (or loads) custom subpass renders and native Cycles renders, cached under one folder."""

    def __init__(self, scene, cache_dir: Path, eta: Eta):
        from addon.blender.scene_fingerprint import scene_fingerprint

        self.scene = scene
        self.cache_dir = cache_dir
        self.native_dir = cache_dir / "compare"
        self.native_dir.mkdir(parents=True, exist_ok=True)
        self.timings = TimingLog(self.native_dir)
        self.eta = eta
        self.fingerprint = scene_fingerprint
        self._fingerprints: Dict[int, str] = {}
        self.subpasses_rendered = 0
        self.subpasses_cached = 0
        self.native_rendered = 0
        self.native_cached = 0
        self.per_pixel_rendered = 0  # Cycles renders of the per-pixel modes (never cached)
        self.per_pixel_slots = 0
        r = scene.render
        self.size = (r.resolution_x * r.resolution_percentage // 100,
                     r.resolution_y * r.resolution_percentage // 100)

    def _scene_key(self) -> str:
        # The fingerprint walks the whole scene (~0.5 s); within a run only the Cycles seed changes.
        seed = self.scene.cycles.seed
        if seed not in self._fingerprints:
            self._fingerprints[seed] = self.fingerprint(self.scene)
        return self._fingerprints[seed]

    def custom(self, settings, label: str, refilter: bool) -> Tuple[object, float]:
        """One pattern with one filter; ``refilter`` reads the cache only.  -> (RenderOutput, render s)."""
        from addon.blender.subpass_renderer import render_blocking

        spp = settings.samples
        last = [time.perf_counter()]

        def progress(p):
            now = time.perf_counter()
            self.eta.advance(spp, None if p.from_cache else now - last[0])
            last[0] = now
            self.eta.log(f"{label}: subpass {p.subpass}/{p.total} {'cached' if p.from_cache else 'rendered'}")

        timing_key = _key("custom", self._scene_key(), self.scene.frame_current, self.size, settings.pattern,
                          settings.pattern_params, settings.seed, settings.subpasses, settings.samples)
        out = render_blocking(self.scene, settings, cache_dir=str(self.cache_dir), refilter_only=refilter,
                              progress=None if refilter else progress)
        self.subpasses_rendered += out.rendered
        self.subpasses_cached += out.cached if not refilter else 0
        if out.rendered:
            seconds = (out.timings["cycles"] + out.timings["exr_read"]) * settings.subpasses / out.rendered
            self.timings.put(timing_key, seconds)
        else:
            seconds = self.timings.get(timing_key)
        return out, (math.nan if seconds is None else seconds)

    def per_pixel(self, spec: Spec, settings_list: Sequence[SamplingSettings], label: str):
        """One per-pixel render of ``spec`` reconstructed with every filter of ``settings_list``.

        The renderer reconstructs the first filter; the slots stream into one more
        ``PerPixelAccumulator`` per other filter as they arrive, so no filter costs a render of
        its own.  -> (RenderOutput, [pixels], [reconstruct s], render s).
        """
        from addon.blender import per_pixel_renderer, render_modes
        from addon.core.reconstruct_per_pixel import PerPixelAccumulator

        first = settings_list[0]
        w, h = self.size
        offsets = per_pixel_renderer.slot_offsets(first, w, h)
        accs = [PerPixelAccumulator(h, w, 4, s.make_filter(), s.negative, alpha_channel=3)
                for s in settings_list[1:]]
        rec = [0.0] * len(accs)

        def on_slot(k, image):
            self.per_pixel_slots += 1
            for i, acc in enumerate(accs):
                t = time.perf_counter()
                acc.add(image, offsets.table(k), index=offsets.index_map())
                rec[i] += time.perf_counter() - t

        last = [time.perf_counter()]

        def progress(p):
            now = time.perf_counter()
            self.eta.advance(first.subpasses * first.samples / p.total, now - last[0])
            last[0] = now
            self.eta.log(f"{label}: render {p.subpass}/{p.total} rendered")

        # Mapped: one filter (box, Cycles' film) and no slots to stream.
        slots = {} if spec.mode == "mapped" else {"on_slot": on_slot}
        out = render_modes.get(spec.mode)(self.scene, first, offsets=offsets, progress=progress, **slots)
        self.per_pixel_rendered += out.rendered
        pixels = [out.pixels]
        for i, acc in enumerate(accs):
            t = time.perf_counter()
            pixels.append(np.asarray(acc.result(), dtype=np.float32))
            rec[i] += time.perf_counter() - t
        render_s = out.timings["cycles"] + out.timings["offsets"]
        return out, pixels, [out.timings["reconstruct"]] + rec, render_s

    def native(self, filter_type: str, width: float, samples: int, label: str) -> Tuple[np.ndarray, float, bool]:
        """Cycles' own render with its own pixel filter -> (pixels, render seconds, from cache)."""
        from addon.core import exr_io

        key = _key("native", self._scene_key(), self.scene.frame_current, self.size, filter_type,
                   float(width), int(samples))
        path = self.native_dir / f"native_{key}.exr"
        if path.is_file():
            pixels = exr_io.read_exr(path)[0][..., :4]
            self.native_cached += 1
            self.eta.advance(samples, None)
            self.eta.log(f"{label}: cached")
            seconds = self.timings.get(key)
            return pixels, (math.nan if seconds is None else seconds), True
        self.eta.log(f"{label}: rendering {samples} samples per pixel")
        pixels, seconds = render_native(self.scene, filter_type, width, samples)
        exr_io.write_exr(path, pixels, ("R", "G", "B", "A"), {"native_filter": filter_type,
                                                            "native_width": width, "samples": samples})
        self.timings.put(key, seconds)
        self.native_rendered += 1
        self.eta.advance(samples, seconds)
        self.eta.log(f"{label}: rendered in {seconds:.3f} s")
        return pixels, seconds, False


def render_native(scene, filter_type: str, width: float, samples: int) -> Tuple[np.ndarray, float]:
    """A plain Cycles render: denoiser, adaptive sampling and time limit off, read back as EXR."""
    import bpy

    from addon.blender.scene_state import SceneStateGuard
    from addon.blender.subpass_renderer import fast_temp_dir
    from addon.core import exr_io

    tmp = Path(fast_temp_dir()) / f"cs_compare_native_{os.getpid()}.exr"
    with SceneStateGuard(scene):
        c, r = scene.cycles, scene.render
        c.pixel_filter_type, c.filter_width, c.samples = filter_type, width, samples
        c.use_sample_subset = False
        c.sample_offset = 0
        c.use_adaptive_sampling = False
        c.use_denoising = False
        c.time_limit = 0.0
        for layer in scene.view_layers:
            layer.cycles.use_denoising = False
        # Same as the subpass renderer, so neither side pays for a scene re-sync the other skips.
        r.use_persistent_data = True
        r.use_compositing = r.use_sequencer = r.use_multiview = r.use_stamp = False
        r.use_single_layer = True
        r.use_border = False
        r.use_file_extension = False
        im = r.image_settings
        if hasattr(im, "media_type"):
            im.media_type = "IMAGE"
        im.file_format, im.color_depth, im.exr_codec, im.color_mode = "OPEN_EXR", "32", "NONE", "RGBA"
        im.color_management = "FOLLOW_SCENE"
        r.filepath = str(tmp)
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        seconds = time.perf_counter() - t
    try:
        pixels = exr_io.read_exr(tmp)[0][..., :4].copy()
    finally:
        if tmp.exists():
            tmp.unlink()
    return pixels, seconds


class ReferenceSeed:
    """``with ReferenceSeed(scene):`` renders with an independent Cycles seed, then restores it."""

    def __init__(self, scene):
        self.scene = scene

    def __enter__(self):
        self.seed = self.scene.cycles.seed
        self.scene.cycles.seed = self.seed + REFERENCE_SEED_OFFSET
        return self

    def __exit__(self, *exc):
        self.scene.cycles.seed = self.seed
        return False


# -- error measures ---------------------------------------------------------------------------
def error_stats(test: np.ndarray, ref: np.ndarray) -> Dict[str, float]:
    diff = test[..., :3].astype(np.float64) - ref[..., :3].astype(np.float64)
    rmse = float(np.sqrt(np.mean(diff ** 2)))
    mean = float(np.mean(np.abs(ref[..., :3])))
    return {"rmse": rmse, "max_error": float(np.max(np.abs(diff))),
            "relative_rmse": rmse / mean if mean > 0 else math.nan}


def error_luminance(test: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.abs(test[..., :3].astype(np.float64) - ref[..., :3]) @ LUMA


def flip_error(test_display: np.ndarray, ref_display: np.ndarray) -> Optional[float]:
    """Mean ꟻLIP (LDR) between the two view-transformed images, or None without flip-evaluator."""
    try:
        import flip_evaluator
    except ImportError:
        return None
    if ref_display.shape[0] < 2 or ref_display.shape[1] < 2:
        return None
    ref = np.ascontiguousarray(ref_display[..., :3], np.float32)
    test = np.ascontiguousarray(test_display[..., :3], np.float32)
    _, mean, _ = flip_evaluator.evaluate(ref, test, "LDR", applyMagma=False)
    return float(mean)


def auto_crop(errors: Sequence[np.ndarray], size: int) -> Tuple[int, int, int, int]:
    """The size×size window where the methods' errors differ most from each other.

    Per pixel, the variance across methods of the signed error luminance; summed over windows
    with an integral image.  That is where choosing a pattern or filter matters, which a window
    of merely high error (a firefly every method shares) would not show.
    """
    stack = np.stack(errors)
    var = stack.var(axis=0)
    h, w = var.shape
    sy, sx = min(size, h), min(size, w)
    integral = np.zeros((h + 1, w + 1))
    integral[1:, 1:] = var.cumsum(0).cumsum(1)
    sums = integral[sy:, sx:] - integral[:-sy, sx:] - integral[sy:, :-sx] + integral[:-sy, :-sx]
    y0, x0 = np.unravel_index(int(np.argmax(sums)), sums.shape)
    return int(x0), int(y0), int(x0 + sx), int(y0 + sy)


# -- pictures ---------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    return plt


def read_png(path: Path) -> np.ndarray:
    plt = _plt()
    return plt.imread(str(path)).astype(np.float32)


def magnify(image: np.ndarray, factor: int) -> np.ndarray:
    return np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)


def _label(m: Method) -> str:
    seconds = "time unknown (cached)" if not math.isfinite(m.seconds) else f"{m.seconds:.3g} s"
    text = f"{m.name}\n{seconds}  RMSE {m.extra['rmse']:.4g}"
    if m.extra.get("flip") is not None:  # plain F: matplotlib's default font has no ꟻ
        text += f"  FLIP {m.extra['flip']:.3f}"
    return text


def sheet(rows: List[List[Method]], images: Dict[str, np.ndarray], path: Path, title: str,
          crop=None, heat: Optional[Tuple[Dict[str, np.ndarray], float]] = None) -> Path:
    """One tile per method, a row per pattern (then natives, then references), each labelled."""
    plt = _plt()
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
            ax.set_title(_label(m), fontsize=7)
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

    plt = _plt()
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


# -- reports ----------------------------------------------------------------------------------
def method_row(m: Method, out: Path) -> dict:
    return {
        "method": m.name, "kind": m.kind, "pattern": m.pattern, "mode": m.mode, "filter": m.filter,
        "reference": m.reference, "samples_per_pixel": m.spp,
        "seconds": _num(m.seconds), "render_seconds": _num(m.render_seconds),
        "reconstruct_seconds": _num(m.reconstruct_seconds),
        "rendered": m.rendered, "cached": m.cached,
        **{k: _num(v) for k, v in m.extra.items() if k in ("rmse", "max_error", "relative_rmse", "display_rmse", "flip")},
        "png": str((out / "images" / f"{m.slug}.png").relative_to(out)),
        "crop_png": str((out / "crops" / f"{m.slug}.png").relative_to(out)),
        **{k: v for k, v in m.extra.items() if k in ("filter_spec", "atlas_group") and v is not None},
    }


def _num(v):
    if v is None:
        return None
    v = float(v)
    return round(v, 6) if math.isfinite(v) else None


def markdown(report: dict) -> str:
    s = report["settings"]
    lines = [
        f"# Sampling comparison: {report['scene']}",
        "",
        f"{s['resolution'][0]}×{s['resolution'][1]}, K = {s['subpasses']} subpasses × N = {s['samples']} "
        f"samples ({s['subpasses'] * s['samples']} per pixel), pattern seed {s['seed']}. "
        f"Reference: {report['reference']['pattern']}, K = {report['reference']['subpasses']} × "
        f"N = {report['reference']['samples']}, same filter as the method. RMSE and max error on "
        "linear RGB; display RMSE and ꟻLIP (LDR) on the view-transformed 8-bit images.",
        "",
        "| method | kind | seconds | RMSE | max error | display RMSE | ꟻLIP |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in report["methods"]:
        lines.append("| {} | {} | {} | {} | {} | {} | {} |".format(
            row["method"], row["kind"], _fmt(row["seconds"], ".3g"), _fmt(row["rmse"], ".4g"),
            _fmt(row["max_error"], ".4g"), _fmt(row["display_rmse"], ".4g"), _fmt(row.get("flip"), ".4f")))
    if report["cross_checks"]:
        lines += ["", "## References vs Cycles' native render", "",
                  "| filter | Cycles filter | samples | RMSE | relative RMSE | max error |",
                  "|---|---|---:|---:|---:|---:|"]
        for c in report["cross_checks"]:
            lines.append(f"| {c['filter']} | {c['cycles_filter']} {c['cycles_width']:g} | {c['samples']} | "
                         f"{_fmt(c['rmse'], '.4g')} | {_fmt(c['relative_rmse'], '.4g')} | {_fmt(c['max_error'], '.4g')} |")
    per_pixel = sorted({m for m in s.get("modes", {}).values() if m != "shift"})
    if per_pixel:
        lines += ["", "`pattern@" + "`, `pattern@".join(per_pixel) + "`: per-pixel offsets (the pattern's "
                  "image-plane version) through the OSL offset camera, rendered once and reconstructed "
                  "with every filter; no suffix: camera-shift subpasses (mode `shift`)."]
    lines += ["", f"Crop ({report['crop']['source']}): {report['crop']['box']}", ""]
    return "\n".join(lines)


def _fmt(v, spec: str) -> str:
    return "–" if v is None else format(v, spec)


# -- the comparison ---------------------------------------------------------------------------
class Comparison:
    def __init__(self, scene, args, out: Path, cache: Path):
        self.scene = scene
        self.args = args
        self.out = out
        self.specs = parse_methods(args.patterns)
        self.pattern_names = [spec.label for spec in self.specs]  # "best-candidate@atlas"
        self.filter_names = parse_names(args.filters, filters.FILTERS, "filter", "--filters")
        self.ref_samples = args.reference_samples or args.samples
        # Validate every combination before rendering anything.
        self.settings = {(spec.label, f): settings_for(args, spec.pattern, f)
                         for spec in self.specs for f in self.filter_names}
        self._check_mapped()
        self.ref_settings = {f: settings_for(args, REFERENCE_PATTERN, f, args.reference_subpasses, self.ref_samples)
                             for f in self.filter_names}
        self.native_ref_filter = {}  # native label -> filter name its error is measured against
        for label, ftype, width in NATIVE:
            match = next((f for f in self.filter_names
                          if cycles_equivalent(self.ref_settings[f].make_filter()) == (ftype, width)), None)
            if match is None:  # score the native baseline against its own filter all the same
                match = "box" if ftype == "BOX" else "cycles-blackman-harris"
                params = {} if ftype == "BOX" else {"cycles_width": width}
                # Not from the flags: --radius or --cycles-width are for the filters under test.
                self.ref_settings[match] = SamplingSettings(
                    pattern=REFERENCE_PATTERN, subpasses=args.reference_subpasses, samples=self.ref_samples,
                    seed=args.seed, filter=match, filter_params=params, negative=args.negative)
            self.native_ref_filter[label] = match
        self.cross = []
        if not args.no_cross_check:
            for f, s in self.ref_settings.items():
                eq = cycles_equivalent(s.make_filter())
                if eq is not None and eq not in [c[1] for c in self.cross]:
                    self.cross.append((f, eq))
        r = scene.render
        self.width = r.resolution_x * r.resolution_percentage // 100
        self.height = r.resolution_y * r.resolution_percentage // 100
        self.crop = parse_crop(args.crop, self.width, self.height)
        k, n, kr, nr = args.subpasses, args.samples, args.reference_subpasses, self.ref_samples
        total = kr * nr * (1 + len(self.cross)) + len(self.pattern_names) * k * n + len(NATIVE) * k * n
        self.eta = Eta(total, args.quiet)
        self.renderer = Renderer(scene, cache, self.eta)
        self.methods: List[Method] = []
        self.references: Dict[str, Method] = {}
        self.cross_checks: List[dict] = []

    # -- rendering passes ---------------------------------------------------------------------
    def run_references(self) -> None:
        with ReferenceSeed(self.scene):
            for i, (f, s) in enumerate(self.ref_settings.items()):
                out, render_s = self.renderer.custom(s, f"reference ({REFERENCE_PATTERN}, K={s.subpasses})", i > 0)
                m = self._method(f"reference + {f}", "reference", REFERENCE_PATTERN, f, out, render_s, s)
                m.reference = m.name
                self.references[f] = m
                self.methods.append(m)
            for f, (ftype, width) in self.cross:
                spp = self.args.reference_subpasses * self.ref_samples
                pixels, _, _ = self.renderer.native(ftype, width, spp, f"cross-check: Cycles {ftype} {width:g}")
                stats = error_stats(self.references[f].pixels, pixels)
                self.cross_checks.append({"filter": f, "cycles_filter": ftype, "cycles_width": width,
                                          "samples": spp, **{k: _num(v) for k, v in stats.items()}})
                self._say(f"cross-check {f} reference vs Cycles {ftype} {width:g} at {spp} spp: "
                          f"RMSE {stats['rmse']:.4g} (relative {stats['relative_rmse']:.3%}), "
                          f"max {stats['max_error']:.4g}")

    def _check_mapped(self) -> None:
        """Mode 'mapped' renders each filter without negative lobes on its own (Cycles' film
        averages importance-sampled samples) and skips the others; it needs at least one."""
        from addon.blender.render_modes import mapped_problem  # imports no bpy

        for spec in self.specs:
            if spec.mode != "mapped":
                continue
            names = self._filters_of(spec)
            if not names:
                raise ValueError(f"--patterns {spec.label!r}: mode 'mapped' takes filters without negative "
                                 f"lobes only, and --filters {self.args.filters!r} has none")
            problem = mapped_problem(self.settings[(spec.label, names[0])])
            if problem:
                raise ValueError(f"--patterns {spec.label!r}: {problem}")

    def _filters_of(self, spec: Spec) -> List[str]:
        if spec.mode != "mapped":
            return self.filter_names
        return [f for f in self.filter_names if filters.importance_problem(self.settings[(spec.label, f)].make_filter()) is None]

    def run_custom(self) -> None:
        for spec in self.specs:
            p = spec.label
            if spec.per_pixel:
                self._run_per_pixel(spec)
                continue
            for i, f in enumerate(self.filter_names):
                s = self.settings[(p, f)]
                out, render_s = self.renderer.custom(s, f"{p} (K={s.subpasses}, N={s.samples})", i > 0)
                m = self._method(f"{p} + {f}", "custom", spec.pattern, f, out, render_s, s)
                m.reference = self.references[f].name
                m.series = p
                self.methods.append(m)
            self.eta.log(f"{p}: re-filtered with {len(self.filter_names)} filters")

    def _run_per_pixel(self, spec: Spec) -> None:
        p = spec.label
        names = self._filters_of(spec)
        settings_list = [self.settings[(p, f)] for f in names]
        # Mapped: one render per filter (the filter shapes the samples); else one for all.
        groups = [[s] for s in settings_list] if spec.mode == "mapped" else [settings_list]
        rendered, done = 0, iter(names)
        for group in groups:
            s = group[0]
            out, images, rec, render_s = self.renderer.per_pixel(spec, group, f"{p} (K={s.subpasses}, N={s.samples})")
            rendered += out.rendered
            for i, (pixels, rec_s, sf) in enumerate(zip(images, rec, group)):
                f = next(done)
                m = Method(f"{p} + {f}", "custom", spec.pattern, f, pixels, render_s + rec_s, render_s, rec_s,
                           out.rendered if i == 0 else 0, 0, spp=sf.subpasses * sf.samples,
                           extra={"filter_spec": repr(sf.make_filter()),
                                  "atlas_group": out.metadata.get("atlas_group")},
                           mode=spec.mode, series=p)
                m.reference = self.references[f].name
                self.methods.append(m)
        skipped = [f for f in self.filter_names if f not in names]
        self.eta.log(f"{p}: {rendered} Cycles renders, {len(names)} filters"
                     + (f" (mode 'mapped' skips {', '.join(skipped)}: negative lobes)" if skipped else ""))

    def run_native(self) -> None:
        spp = self.args.subpasses * self.args.samples
        for label, ftype, width in NATIVE:
            pixels, seconds, cached = self.renderer.native(ftype, width, spp, f"Cycles native {label}")
            m = Method(f"cycles native {label}", "native", None, label, pixels, seconds, seconds, 0.0,
                       0 if cached else 1, 1 if cached else 0, spp=spp,
                       extra={"filter_spec": f"Cycles {ftype} width {width:g}"}, mode=None)
            m.reference = self.references[self.native_ref_filter[label]].name
            self.methods.append(m)

    def _method(self, name, kind, pattern, f, out, render_s, s) -> Method:
        rec = out.timings["reconstruct"] + out.timings["cache"]
        return Method(name, kind, pattern, f, out.pixels, render_s + rec, render_s, rec, out.rendered, out.cached,
                      spp=s.subpasses * s.samples, extra={"filter_spec": repr(s.make_filter())})

    # -- outputs ------------------------------------------------------------------------------
    def write_outputs(self) -> dict:
        from addon.blender.output import write_png_preview

        for sub in ("images", "crops"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        by_name = {m.name: m for m in self.methods}
        display = {}
        for m in self.methods:
            path = write_png_preview(self.scene, m.pixels, self.out / "images" / f"{m.slug}.png")
            display[m.name] = read_png(path)
        self.eta.log(f"wrote {len(self.methods)} images through the view transform "
                     f"{self.scene.view_settings.view_transform!r}")
        for m in self.methods:
            ref = by_name[m.reference]
            m.extra.update(error_stats(m.pixels, ref.pixels))
            m.extra["flip"] = flip_error(display[m.name], display[ref.name])
            # Linear RMSE of an HDR scene is all emitters; this one weighs pixels as they are seen.
            m.extra["display_rmse"] = float(np.sqrt(np.mean((display[m.name][..., :3] - display[ref.name][..., :3]) ** 2)))
        scored = [m for m in self.methods if m.kind != "reference"]
        signed = [(m.pixels[..., :3].astype(np.float64) - by_name[m.reference].pixels[..., :3]) @ LUMA for m in scored]
        source = "command line" if self.crop else "auto: highest error variance between methods"
        crop = self.crop or auto_crop(signed, self.args.crop_size)
        rows = self._rows()
        s = self.settings[(self.pattern_names[0], self.filter_names[0])]
        title = (f"{self.scene.name}: {self.width}×{self.height}, K={s.subpasses} × N={s.samples} "
                 f"= {s.subpasses * s.samples} spp; reference {REFERENCE_PATTERN} K={self.args.reference_subpasses}")
        files = {"contact_sheet": sheet(rows, display, self.out / "contact_sheet.png", title, crop=crop)}
        files["crops"] = self._crops(rows, display, crop, title)
        heat = {m.name: error_luminance(m.pixels, by_name[m.reference].pixels) for m in scored}
        vmax = float(np.percentile(np.concatenate([e.ravel() for e in heat.values()]), 99.5)) or 1e-6
        heat_rows = [[m for m in row if m.kind != "reference"] for row in rows]
        files["heatmaps"] = sheet([r for r in heat_rows if r], display, self.out / "heatmaps.png",
                                  title + " — |error| vs reference", heat=(heat, vmax))
        # One panel per pattern: the per-pixel modes use the same pattern's image-plane version.
        params = {}
        for spec in self.specs:
            params.setdefault(spec.pattern, self.settings[(spec.label, self.filter_names[0])].pattern_params)
        files["patterns"] = pattern_panel(list(params), self.args.subpasses, self.args.seed, params,
                                          self.out / "patterns.png")
        self.eta.log("wrote contact sheet, crops, heat maps and pattern panel")
        return self._report(crop, source, files)

    def _rows(self) -> List[List[Method]]:
        rows = [[m for m in self.methods if m.kind == "custom" and m.series == p] for p in self.pattern_names]
        rows.append([m for m in self.methods if m.kind == "native"])
        rows.append([m for m in self.methods if m.kind == "reference"])
        return rows

    def _crops(self, rows, display, crop, title) -> Path:
        plt = _plt()
        x0, y0, x1, y1 = crop
        crops = {}
        for name, img in display.items():
            crops[name] = magnify(img[y0:y1, x0:x1], self.args.magnify)
            m = next(m for m in self.methods if m.name == name)
            plt.imsave(str(self.out / "crops" / f"{m.slug}.png"), np.clip(crops[name], 0, 1))
        return sheet(rows, crops, self.out / "crops.png",
                     f"{title}\ncrop x {x0}–{x1}, y {y0}–{y1}, nearest-neighbour ×{self.args.magnify}")

    def _report(self, crop, source, files) -> dict:
        s = self.settings[(self.pattern_names[0], self.filter_names[0])]
        r = self.renderer
        return {
            "scene": self.scene.name,
            "blend": self.args.blend,
            "settings": {"resolution": [self.width, self.height], "subpasses": s.subpasses, "samples": s.samples,
                         "seed": s.seed, "patterns": self.pattern_names, "filters": self.filter_names,
                         "modes": {spec.label: spec.mode for spec in self.specs},
                         "view_transform": self.scene.view_settings.view_transform,
                         "cycles_seed": self.scene.cycles.seed},
            "reference": {"pattern": REFERENCE_PATTERN, "subpasses": self.args.reference_subpasses,
                          "samples": self.ref_samples,
                          "cycles_seed": self.scene.cycles.seed + REFERENCE_SEED_OFFSET},
            "methods": [method_row(m, self.out) for m in self.methods],
            "cross_checks": self.cross_checks,
            "crop": {"box": list(crop), "source": source, "magnify": self.args.magnify},
            "renders": {"subpasses_rendered": r.subpasses_rendered, "subpasses_cached": r.subpasses_cached,
                        "native_rendered": r.native_rendered, "native_cached": r.native_cached,
                        "per_pixel_rendered": r.per_pixel_rendered},
            "flip_available": any(m.extra.get("flip") is not None for m in self.methods),
            "files": {k: str(Path(v).relative_to(self.out)) for k, v in files.items()},
        }

    def _say(self, text: str) -> None:
        if not self.args.quiet:
            print(text, flush=True)


# -- scene loading ----------------------------------------------------------------------------

def run(args) -> dict:
    t0 = time.perf_counter()
    check_args(args)
    # Names and flags first: a typo should not wait for a scene to load.
    specs = parse_methods(args.patterns)
    parse_names(args.filters, filters.FILTERS, "filter", "--filters")
    check_modes_available(specs)
    out = Path(args.out)
    from addon.blender.scene_loading import apply_size_overrides, open_scene

    scene = open_scene(args.blend)
    apply_size_overrides(scene, args.resolution, args.percentage)
    scene.render.use_border = False  # every method is compared on the whole frame
    check_modes_available(specs, scene)  # what the OSL camera cannot reproduce of this camera
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else out / "cache"
    if cache.exists() and not cache.is_dir():
        raise ValueError(f"--cache {str(cache)!r} exists and is not a folder")
    comparison = Comparison(scene, args, out, cache)
    comparison.run_references()
    comparison.run_custom()
    comparison.run_native()
    report = comparison.write_outputs()
    report["total_seconds"] = round(time.perf_counter() - t0, 3)
    (out / "results.json").write_text(json.dumps(report, indent=1, allow_nan=False))
    (out / "results.md").write_text(markdown(report))
    return report


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(cli.script_argv(argv))
    try:
        report = run(args)
    except KeyboardInterrupt:
        print("compare.py: cancelled", file=sys.stderr)
        return 130
    except ValueError as exc:  # every user error in the project is a ValueError
        print(f"compare.py: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        r = report["renders"]
        print(f"wrote {args.out}: {len(report['methods'])} methods, {r['subpasses_rendered']} subpasses and "
              f"{r['native_rendered']} native renders rendered, "
              + (f"{r['per_pixel_rendered']} per-pixel renders, " if r["per_pixel_rendered"] else "")
              + f"{r['subpasses_cached']} subpasses and "
              f"{r['native_cached']} native renders from the cache ({report['total_seconds']:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    code = main()
    if code:
        sys.exit(code)
