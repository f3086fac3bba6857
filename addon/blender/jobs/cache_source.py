"""The subpass cache as a frame's source: what is on disk for a task, and where a render goes.

A task over the whole rendered rectangle is subpass k of the frame's entry (``CacheKey.entry``).
A task over a smaller rectangle (the adaptive planner's) is served by cropping the full subpass
when it is cached, since a border render with crop is bit-identical to that region of a full
render, and is otherwise keyed by its rectangle (the entry's fields plus ``region``).

Reading a cached image checks it: a damaged one (truncated, changed, record lost) is noted and
rendered again, never used; a re-filter cannot render, so there the damage is the error.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from ...core.subpass_cache import CorruptCacheFile, SubpassCache
from .cache_key import CacheKey
from .interface import RenderError, Task
from .render_ledger import RenderLedger
from .subpass_files import SubpassFiles


class CacheSource:
    def __init__(self, cache_dir, key: CacheKey, files: SubpassFiles, offsets: np.ndarray, ledger: RenderLedger,
                 notes: List[str], refilter_only: bool = False):
        self.cache_dir = cache_dir
        self.key = key
        self.files = files
        self.offsets = offsets
        self.ledger = ledger
        self.notes = notes  # the job's, which the command line prints
        self.refilter_only = refilter_only
        self.entry = None  # the frame's entry, once open
        self.regions: Dict[tuple, object] = {}
        self.eviction = None  # the size cap's EvictionReport after the frame
        self._fetched = None  # (task, image, planes): what ``cached`` read, for ``take``
        self._settings = None

    def open(self, settings, noise_free: Optional[bool] = None) -> None:
        self._settings = settings  # N = 1 after the noise probe: the region entries' too
        if self.cache_dir is not None:
            self.entry = self.key.entry(self.cache_dir, settings, noise_free=noise_free)
            self.entry.touch()

    # -- what is there --------------------------------------------------------------------
    def _is_full(self, task: Task) -> bool:
        return tuple(task.rect) == tuple(self.key.geometry.rect)

    def _region(self, rect):
        rect = tuple(rect)
        if rect not in self.regions:
            self.regions[rect] = self.key.entry(self.cache_dir, self._settings, region=list(rect))
        return self.regions[rect]

    def has(self, k: int) -> bool:
        """Whether subpass k over the whole rectangle looks cached (record and file size; the
        hash is checked on loading)."""
        return self.entry is not None and self.entry.has(k, self.offsets[k])

    def has_task(self, task: Task) -> bool:
        if self.entry is None:
            return False
        k = task.subpass
        return self.has(k) or (not self._is_full(task) and self._region(task.rect).has(k, self.offsets[k]))

    def _entry_for(self, task: Task):
        return self.entry if self._is_full(task) else self._region(task.rect)

    def _load(self, task: Task):
        """(image, planes) of ``task`` from the cache, None when not cached; CorruptCacheFile
        when damaged."""
        k = task.subpass
        if self.has(k):
            g = self.key.geometry
            image, planes = self.files.load(self.entry, k, self.offsets[k], Task(k, g.rect))
            if self._is_full(task):
                return image, planes
            x0, y0 = g.rect[:2]
            a, b, c, d = task.rect
            return image[b - y0:d - y0, a - x0:c - x0], None  # partial tasks carry no passes
        if self._is_full(task):
            return None
        entry = self._region(task.rect)
        return (entry.load(k, self.offsets[k])[:, :, :4], None) if entry.has(k, self.offsets[k]) else None

    def cached(self, task: Task) -> bool:
        """Whether ``task`` can be loaded; reads and checks it (``take`` then hands it over), so a
        damaged file answers False after a note, and is rendered again."""
        self._fetched = None
        found = self._fetch(task)
        if found is not None:
            self._fetched = (task, *found)
        return found is not None

    def take(self, task: Task):
        """(image, planes) that ``cached`` read for ``task``; RenderError when it is not cached."""
        fetched, self._fetched = self._fetched, None
        if fetched is not None and fetched[0] == task:
            return fetched[1], fetched[2]
        found = self._fetch(task)  # a caller that did not ask ``cached`` first
        if found is None:
            raise RenderError(f"{task} is not cached")
        return found

    def _fetch(self, task: Task):
        if self.entry is None:
            return None
        with self.ledger.timed("cache"):
            try:
                found = self._load(task)
                damage = None if found is not None else self._entry_for(task).damage(task.subpass)
            except CorruptCacheFile as exc:
                found, damage = None, str(exc)
        if damage is not None:
            text = damage if damage.startswith("cached subpass") else f"cached subpass {task.subpass}: {damage}"
            if self.refilter_only:
                raise CorruptCacheFile(f"cannot re-filter without rendering: {text}")
            self.notes.append(f"{text}; rendered again")
        return found

    def missing_text(self, missing) -> str:
        if self.entry is None:
            return "no cache folder was given"
        damaged = [f"cached subpass {k}: {d}" for k in missing[:3] if (d := self.entry.damage(k)) is not None]
        return (f"cache {str(self.entry.path)!r} lacks subpasses "
                f"{missing[:8]}{'...' if len(missing) > 8 else ''} for this scene and settings"
                + "".join(f"; {d}" for d in damaged))

    # -- what goes in ---------------------------------------------------------------------
    def store(self, task: Task, path: Path) -> None:
        """The EXR Cycles wrote for ``task`` into the cache (it is copied, ``path`` stays)."""
        if self.entry is not None:
            with self.ledger.timed("cache"):
                self._entry_for(task).store_file(task.subpass, self.offsets[task.subpass], path)

    def as_stored(self, image: np.ndarray) -> np.ndarray:
        """``image`` as the cache gives it back (colour in half float in a half-float cache), so a
        frame is the same image whether its subpasses were rendered now or loaded."""
        return image if self.entry is None else self.entry.as_stored(image)

    def trim(self) -> None:
        """After the frame: least recently used entries past the cache's size cap go, never this
        frame's; what went is noted (the command line prints notes) and in the metadata."""
        if self.cache_dir is None or SubpassCache(self.cache_dir).max_size is None:
            return
        keep = ([self.entry] if self.entry is not None else []) + list(self.regions.values())
        self.eviction = SubpassCache(self.cache_dir).trim(keep=keep)
        if self.eviction.evicted or self.eviction.over:
            self.notes.append(self.eviction.message())
