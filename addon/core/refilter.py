"""Re-filtering without Blender: the subpass cache is a source, and a new filter is a new film.

    cache entry  ->  SubpassSample per stored subpass, in subpass order  ->  Film(filter)  ->  EXR

The cache holds every input of the reconstruction: each subpass's pixels and offset (its record),
the frame's size and rendered rectangle and the passes (the entry's fields), and the output
border (the identity's ``film``).  So a re-filter is arithmetic on files, and gives bit for bit
what the renderer's own re-filter gives (``render.py --refilter``): the same samples, added to the
same film in the same order.  ``scripts/refilter.py`` is its command line.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from .film import (Film, FilmError, FilmGeometry, FilmResult, PassLayout, SubpassSample, frame_metadata,
                   multilayer_planes, split_layer_planes)
from .settings import SamplingSettings
from .subpass_cache import CacheEntry, CacheError, CorruptCacheFile, SubpassCache


class RefilterError(ValueError):
    """A cache or request that cannot be re-filtered; the message names the value and what to do."""


def _describe(entry: CacheEntry) -> str:
    f = entry.fields
    return (f"{entry.key[:12]} (frame {f.get('frame')}, {f.get('size', ['?', '?'])[0]}x{f.get('size', ['?', '?'])[1]}, "
            f"{len(entry.available())} subpasses, pattern {f.get('pattern')!r}, N = {f.get('samples')}"
            f"{', passes' if 'passes' in f else ''})")


def frame_entries(cache_dir) -> List[CacheEntry]:
    """The cache's entries of whole frames (the adaptive renders' tile entries have a region)."""
    root = Path(cache_dir).expanduser()
    if not root.is_dir():
        raise RefilterError(f"cache folder {str(root)!r} does not exist")
    try:
        return [e for e in SubpassCache(root).entries() if "region" not in e.fields]
    except CacheError as exc:
        raise RefilterError(str(exc)) from exc


def pick_entry(cache_dir, frame: Optional[int] = None, key: Optional[str] = None) -> CacheEntry:
    """The one entry of ``cache_dir`` that ``frame`` and ``key`` (a prefix of its folder name)
    select; RefilterError listing the candidates when none or several match."""
    entries = frame_entries(cache_dir)
    if not entries:
        raise RefilterError(f"cache folder {str(cache_dir)!r} holds no cached frame")
    found = [e for e in entries if (frame is None or e.fields.get("frame") == frame)
             and (key is None or e.key.startswith(key))]
    if len(found) == 1:
        return found[0]
    listed = "; ".join(_describe(e) for e in entries[:12])
    what = " and ".join(x for x in [f"frame {frame}" if frame is not None else "",
                                    f"entry {key!r}" if key else ""] if x)
    if not found:
        raise RefilterError(f"no cached frame of {str(cache_dir)!r} matches {what}; it holds: {listed}")
    raise RefilterError(f"cache folder {str(cache_dir)!r} holds {len(found)} frames"
                        f"{' matching ' + what if what else ''}: {listed}; choose one with --frame F "
                        "or --entry KEY (the start of its folder name)")


def entry_geometry(entry: CacheEntry) -> FilmGeometry:
    """The frame geometry an entry's subpasses belong to.  Entries written before the geometry
    was kept are re-filtered when they cover the whole frame (then there is no border)."""
    film = entry.description()
    try:
        if film is not None:
            return FilmGeometry.from_json(film)
        width, height = entry.fields["size"]
        if list(entry.fields["rect"]) == [0, 0, width, height]:
            return FilmGeometry.whole_frame(int(width), int(height))
    except (KeyError, TypeError, ValueError) as exc:
        raise RefilterError(f"cache entry {str(entry.path)!r} has no readable frame geometry: {exc}") from None
    raise RefilterError(f"cache entry {str(entry.path)!r} renders part of the frame ({entry.fields['rect']}) "
                        "and was written before its border was kept: re-filter it with render.py --refilter")


def check_reach(geometry: FilmGeometry, radius: float) -> None:
    """RefilterError when the filter reaches past the rendered rectangle at an edge of the border
    that is not the frame's edge (those pixels would miss neighbours that were never rendered)."""
    need = math.ceil(radius)
    (x0, y0, x1, y1), (bx0, by0, bx1, by1) = geometry.rect, geometry.border
    have = [bx0 - x0 if x0 > 0 else None, by0 - y0 if y0 > 0 else None,
            x1 - bx1 if x1 < geometry.width else None, y1 - by1 if y1 < geometry.height else None]
    short = [m for m in have if m is not None and m < need]
    if short:
        raise RefilterError(f"filter radius {radius:g} px needs {need} rendered pixels around the border "
                            f"{list(geometry.border)}; the cached subpasses have {min(short)}: render again "
                            "with this filter (render.py without --refilter)")


@dataclass
class Refiltered:
    result: FilmResult
    metadata: Dict[str, object]
    entry: CacheEntry

    def planes(self) -> Dict[str, np.ndarray]:
        """Every plane by its multilayer name, Combined first (for a render with passes)."""
        r = self.result
        return multilayer_planes(r.pixels, r.passes, r.view_layer)


def settings_for(entry: CacheEntry, subpasses: int, filter: str, radius: Optional[float] = None,
                 filter_params: Optional[dict] = None, negative: Optional[str] = None,
                 support: str = "fixed", error_pass: bool = False) -> SamplingSettings:
    """The settings of a re-filter of ``entry``: its pattern, seed and N, the new filter."""
    f = entry.fields
    return SamplingSettings(
        pattern=f["pattern"], pattern_params=dict(f.get("pattern_params", {})), seed=f["seed"],
        samples=f["samples"], subpasses=subpasses, adaptive_sampling=bool(f.get("adaptive", False)),
        filter=filter, radius=radius, filter_params=dict(filter_params or {}),
        negative=negative or SamplingSettings().negative, support=support, error_pass=error_pass)


def subpass_count(entry: CacheEntry, subpasses: Optional[int]) -> int:
    """K: ``subpasses``, or every subpass stored from 0 on; RefilterError naming what is missing."""
    available = entry.available()
    if subpasses is None:
        k = 0
        while k in available:
            k += 1
        if k == 0:
            raise RefilterError(f"cache entry {str(entry.path)!r} holds no subpass 0 "
                                f"(it holds {available[:8]})")
        return k
    missing = [k for k in range(subpasses) if k not in available]
    if missing:
        raise RefilterError(f"--subpasses {subpasses}: cache entry {str(entry.path)!r} lacks subpasses "
                            f"{missing[:8]}{'...' if len(missing) > 8 else ''}; it holds "
                            f"{len(available)}")
    return subpasses


def samples_of(entry: CacheEntry, subpasses: int, layout: Optional[PassLayout]):
    """The source: the entry's first ``subpasses`` subpasses as ``(sample, header)``, in order."""
    geometry_rect = tuple(entry.fields["rect"])
    for k in range(subpasses):
        offset = entry.offset(k)
        if offset is None:
            raise RefilterError(f"cached subpass {k} of {str(entry.path)!r} is gone or damaged")
        try:
            if layout is None:
                yield SubpassSample(k, offset, geometry_rect, entry.load(k, offset)[:, :, :4]), None
                continue
            planes, header = entry.load_planes(k, offset)
        except CorruptCacheFile as exc:
            raise RefilterError(f"cannot re-filter: cached subpass {k}: {exc}") from exc
        try:
            image, rest = split_layer_planes(planes, layout.layer)
        except FilmError as exc:
            raise RefilterError(f"cached subpass {k} of {str(entry.path)!r} {exc}") from None
        yield SubpassSample(k, offset, geometry_rect, image, rest), header


def refilter(entry: CacheEntry, settings: SamplingSettings, geometry: Optional[FilmGeometry] = None) -> Refiltered:
    """Reconstruct ``entry``'s first ``settings.subpasses`` subpasses with ``settings``' filter;
    ``geometry`` (the scene's, where there is one) replaces the geometry the entry recorded."""
    geometry = geometry or entry_geometry(entry)
    if tuple(entry.fields["rect"]) != geometry.rect:
        raise RefilterError(f"cache entry {str(entry.path)!r}: its rect {entry.fields['rect']} is not its "
                            f"film's {list(geometry.rect)}")
    filt = settings.make_filter()
    check_reach(geometry, filt.radius)
    layout = PassLayout.from_key(entry.fields["passes"]) if "passes" in entry.fields else None
    film = Film(geometry, filt, settings.negative, passes=layout, support=settings.support,
                error_pass=settings.error_pass)
    film.noise_free = (entry.description() or {}).get("noise_free")
    try:
        for sample, header in samples_of(entry, settings.subpasses, layout):
            if layout is not None:
                film.describe_file(list(sample.planes), header)
            film.add(sample)
        result = film.result()
    except FilmError as exc:
        raise RefilterError(f"cache entry {str(entry.path)!r}: {exc}") from exc
    metadata = frame_metadata(settings, result, geometry, frame=entry.fields.get("frame"), rendered=0,
                              cached=settings.subpasses, refiltered_from=str(entry.path))
    return Refiltered(result, metadata, entry)
