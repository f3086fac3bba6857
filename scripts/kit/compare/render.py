"""compare.py's renders: custom subpass renders (through the subpass cache), per-pixel renders
(every filter from one render's slots) and Cycles' native renders (cached as EXR), with progress
and an ETA over the whole comparison."""
from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from addon.core import exr_io
from addon.core.settings import SamplingSettings
from kit import native

from .options import Spec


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
        exr_io.write_atomic(self.path, json.dumps(self.data, indent=1, sort_keys=True))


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
        from addon.blender import jobs

        spp = settings.samples
        last = [time.perf_counter()]

        def progress(p):
            now = time.perf_counter()
            self.eta.advance(spp, None if p.from_cache else now - last[0])
            last[0] = now
            self.eta.log(f"{label}: subpass {p.subpass}/{p.total} {'cached' if p.from_cache else 'rendered'}")

        timing_key = _key("custom", self._scene_key(), self.scene.frame_current, self.size, settings.pattern,
                          settings.pattern_params, settings.seed, settings.subpasses, settings.samples)
        out = jobs.render_frame("shift", self.scene, settings, cache_dir=str(self.cache_dir), refilter_only=refilter,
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
        from addon.blender import jobs
        from addon.blender.jobs.per_pixel_job import slot_offsets
        from addon.core.reconstruct_per_pixel import PerPixelAccumulator

        first = settings_list[0]
        w, h = self.size
        offsets = slot_offsets(first, w, h)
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
        out = jobs.render_frame(spec.mode, self.scene, first, offsets=offsets, progress=progress, **slots)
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
        pixels, seconds, _ = native.render(self.scene, filter_type, width, samples)
        exr_io.write_exr(path, pixels, ("R", "G", "B", "A"), {"native_filter": filter_type,
                                                            "native_width": width, "samples": samples})
        self.timings.put(key, seconds)
        self.native_rendered += 1
        self.eta.advance(samples, seconds)
        self.eta.log(f"{label}: rendered in {seconds:.3f} s")
        return pixels, seconds, False
