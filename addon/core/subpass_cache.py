"""On-disk cache of rendered subpasses that many processes share: one EXR and one record per subpass.

An entry is keyed by a hash of everything that changes the subpass pixels (scene fingerprint,
frame, rendered region, pattern, seed, samples per subpass).  The subpass count K is *not* in the
key: subpass k is the same render whatever K is (Cycles' sample subset k·N..k·N+N), so raising K
with a progressive pattern reuses the first K and renders only the new ones.

Layout of an entry folder (format version 2)::

    entry.json                      identity: format, version, key, fields (written once)
    subpass_00003_<sha16>.exr       subpass 3's pixels, named by their content
    subpass_00003.json              subpass 3's record: file, offset, size, SHA-256

Every file is published atomically (``exr_io.published``: a temp file beside it, then a rename),
the EXR before its record, so a record only ever names a complete file.  Nothing is rewritten
whole: two processes storing different subpasses of one entry (a render farm on a shared disk)
both keep theirs, and ``available``/``has``/``load`` read the records from disk, so a process sees
what another stored.  Two processes storing the *same* subpass publish two files (Blender stamps
the date into each EXR, so their names differ) and the last record wins; neither is ever half
seen.  Every file is checked against its record (size, SHA-256) before use.  Damage - a record
that does not parse, a file missing, truncated or changed, an EXR without a record (a process
killed between the two writes) - is never used: ``has`` says no (size checks), ``load`` raises
``CorruptCacheFile`` (the hash), and ``damage`` describes it for a note; the renderer renders
such a subpass again, and storing it replaces the damaged files.  A process killed while writing
leaves at most a hidden temp file (``.subpass_...``), which no reader looks at.

Version 1 kept all records in one ``manifest.json`` rewritten on every store (the last writer's
subpasses won).  The key's hash has not changed, so a version-1 entry is the same folder; its
manifest is still read (never written), and a subpass stored again gets a version-2 record.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from .exr_io import ExrError, make_dirs, published, read_exr, read_planes, write_atomic

IDENTITY = "entry.json"
MANIFEST = "manifest.json"  # version 1: read only
FORMAT = "custom-sampling-subpass-cache"
VERSION = 2  # 2: one record per subpass and entry.json; 1: one manifest.json per entry
KEY_VERSION = 1  # hashed into the folder names; unchanged in version 2, so old entries are found


class CacheError(ValueError):
    """A cache entry that is corrupt, foreign, or does not match the current render."""


class CorruptCacheFile(CacheError):
    """A cached subpass whose file or record is damaged: render it again, never use it."""


def cache_key(fields: Mapping[str, Any]) -> str:
    blob = json.dumps({"format": FORMAT, "version": KEY_VERSION, **fields}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _record_name(index: int) -> str:
    return f"subpass_{index:05d}.json"


def _offset(offset) -> List[float]:
    return [float(offset[0]), float(offset[1])]


class SubpassCache:
    """A folder of cache entries, one subfolder per key."""

    def __init__(self, root):
        self.root = Path(root).expanduser()
        if self.root.exists() and not self.root.is_dir():
            raise CacheError(f"cache path {str(self.root)!r} exists and is not a folder")

    def __repr__(self):
        return f"SubpassCache({str(self.root)!r})"

    def entry(self, fields: Mapping[str, Any]) -> "CacheEntry":
        return CacheEntry(self.root / cache_key(fields), dict(fields))

    def entries(self) -> List["CacheEntry"]:
        """Every entry in the folder, opened from its own identity (or version-1 manifest)."""
        found = []
        for sub in sorted(self.root.iterdir()) if self.root.is_dir() else []:
            for name in (IDENTITY, MANIFEST):
                try:
                    fields = json.loads((sub / name).read_text())["fields"]
                except (OSError, ValueError, KeyError, TypeError):
                    continue
                if isinstance(fields, dict) and cache_key(fields) == sub.name:
                    found.append(CacheEntry(sub, fields))
                    break
        return found


class CacheEntry:
    """The subpasses of one (scene, frame, region, pattern, seed, N)."""

    def __init__(self, path: Path, fields: Dict[str, Any]):
        self.path = path
        self.fields = json.loads(json.dumps(fields, sort_keys=True))  # normalised like on disk
        self.key = path.name
        self._check_identity()
        self._legacy = self._legacy_records()
        self._valid: Dict[int, dict] = {}  # records seen whole with their file: has() re-reads no more

    def __repr__(self):
        return f"CacheEntry({str(self.path)!r}, subpasses={self.available()})"

    # -- identity -------------------------------------------------------------------------
    def _identity(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "key": self.key, "fields": self.fields}

    def _read_identity(self, file: Path, versions) -> Optional[dict]:
        """The parsed identity or manifest ``file``, None when absent; CacheError when foreign."""
        try:
            text = file.read_text()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise CacheError(f"cannot read cache file {str(file)!r}: {exc.strerror}") from exc
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise CacheError(f"cache file {str(file)!r} is not valid JSON: {exc}") from exc
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CacheError(f"{str(file)!r} is not a Custom Sampling subpass cache file")
        if data.get("version") not in versions:
            raise CacheError(
                f"cache {str(file)!r} has version {data.get('version')!r}; this add-on reads "
                f"versions {sorted(versions)}; delete the folder to re-render"
            )
        if data.get("key") != self.key or data.get("fields") != self.fields:
            raise CacheError(f"cache entry {str(self.path)!r} belongs to a different scene or render")
        return data

    def _check_identity(self) -> None:
        self._read_identity(self.path / IDENTITY, {VERSION})

    def _legacy_records(self) -> Dict[str, dict]:
        manifest = self._read_identity(self.path / MANIFEST, {1})
        subpasses = manifest.get("subpasses") if manifest else None
        return subpasses if isinstance(subpasses, dict) else {}

    # -- records --------------------------------------------------------------------------
    def _record(self, index: int):
        """(record or None, damage text or None) of subpass ``index``, read from disk."""
        file = self.path / _record_name(index)
        try:
            text = file.read_text()
        except FileNotFoundError:
            legacy = self._legacy.get(str(index))
            return (legacy, None) if self._well_formed(legacy, index, legacy=True) else (None, None)
        except OSError as exc:
            return None, f"record {str(file)!r} cannot be read ({exc.strerror})"
        try:
            rec = json.loads(text)
        except ValueError as exc:
            return None, f"record {str(file)!r} is not valid JSON ({exc})"
        if not self._well_formed(rec, index):
            return None, f"record {str(file)!r} is not a record of subpass {index} of this entry"
        return rec, None

    def _well_formed(self, rec, index: int, legacy: bool = False) -> bool:
        if not isinstance(rec, dict):
            return False
        if not legacy and (rec.get("format") != FORMAT or rec.get("key") != self.key
                           or rec.get("index") != index):
            return False
        name, offset = rec.get("file"), rec.get("offset")
        return (isinstance(name, str) and name == Path(name).name and name.endswith(".exr")
                and isinstance(offset, list) and len(offset) == 2
                and all(isinstance(v, (int, float)) for v in offset)
                and isinstance(rec.get("size"), int) and isinstance(rec.get("sha256"), str))

    def _file_damage(self, rec: dict) -> Optional[str]:
        """What is wrong with a record's file, judged by its size (cheap); None when it looks whole."""
        file = self.path / rec["file"]
        try:
            size = file.stat().st_size
        except FileNotFoundError:
            return f"file {str(file)!r} named by its record is missing"
        except OSError as exc:
            return f"file {str(file)!r} cannot be read ({exc.strerror})"
        if size != rec["size"]:
            return f"file {str(file)!r} is {size} bytes, its record says {rec['size']} (truncated or rewritten)"
        return None

    def _indices(self) -> List[int]:
        names = set()
        try:
            names = {n for n in os.listdir(self.path) if n.startswith("subpass_") and n.endswith(".json")}
        except FileNotFoundError:
            pass
        found = {int(n[8:-5]) for n in names if n[8:-5].isdigit()}
        return sorted(found | {int(k) for k in self._legacy if str(k).isdigit()})

    def available(self) -> List[int]:
        """Indices of the subpasses whose record and file are whole (any offset), from disk."""
        out = []
        for k in self._indices():
            rec, _ = self._record(k)
            if rec is not None and self._file_damage(rec) is None:
                out.append(k)
        return out

    def has(self, index: int, offset) -> bool:
        """A whole record of subpass ``index`` at ``offset`` whose file has the recorded size.

        The hash is checked by ``load`` only: this runs for every pending subpass on every
        progress line.  Records once found whole are remembered; absent ones are looked up again,
        since another process may store them meanwhile."""
        rec = self._valid.get(index)
        if rec is None:
            rec, _ = self._record(index)
            if rec is None or self._file_damage(rec) is not None:
                return False
            self._valid[index] = rec
        return rec["offset"] == _offset(offset)

    def damage(self, index: int) -> Optional[str]:
        """Why subpass ``index`` cannot be used although something of it is on disk; None when
        it is whole or simply absent.  The SHA-256 is ``load``'s to check."""
        rec, problem = self._record(index)
        if problem is not None:
            return problem
        if rec is not None:
            return self._file_damage(rec)
        orphans = sorted(self.path.glob(f"subpass_{index:05d}_*.exr"))
        if orphans:
            return f"file {str(orphans[0])!r} has no record (its write was interrupted)"
        return None

    def load(self, index: int, offset) -> np.ndarray:
        """Subpass ``index``'s pixels, checked against the record read now; ``CorruptCacheFile``
        naming the file when it is damaged, ``CacheError`` when absent or for another offset."""
        return self._load(index, offset, lambda file: read_exr(file)[0])

    def load_planes(self, index: int, offset):
        """Subpass ``index``'s every plane (a multilayer subpass with render passes) as
        ``exr_io.read_planes`` gives them: ({full channel name: (H, W)}, header); checked as in
        ``load``."""
        return self._load(index, offset, read_planes)

    def _load(self, index: int, offset, reader):
        self._valid.pop(index, None)
        rec, problem = self._record(index)
        if problem is not None:
            raise CorruptCacheFile(f"cached subpass {index}: {problem}")
        if rec is None:
            raise CacheError(f"subpass {index} is not in cache entry {str(self.path)!r}")
        if _offset(offset) != rec["offset"]:
            raise CacheError(
                f"cached subpass {index} was rendered at offset {rec['offset']}, not {list(offset)}"
            )
        file = self.path / rec["file"]
        problem = self._file_damage(rec)
        if problem is None and _sha256(file) != rec["sha256"]:
            problem = f"file {str(file)!r} does not match its record's SHA-256 (changed on disk)"
        if problem is not None:
            raise CorruptCacheFile(f"cached subpass {index}: {problem}")
        try:
            return reader(file)
        except ExrError as exc:  # hashed whole a moment ago: replaced meanwhile by another writer
            raise CorruptCacheFile(f"cached subpass {index}: {exc}") from exc

    # -- storing --------------------------------------------------------------------------
    def store_file(self, index: int, offset, exr_path) -> None:
        """Copy a rendered subpass EXR into the entry, then publish its record (file first).

        A failed write (disk full, read-only folder) raises ``exr_io.WriteError`` naming the file
        and leaves no temp file and no file without a record, so the entry stays as it was.
        """
        exr_path = Path(exr_path)
        sha, size = _sha256(exr_path), exr_path.stat().st_size
        name = f"subpass_{index:05d}_{sha[:16]}.exr"
        file, record = self.path / name, self.path / _record_name(index)
        make_dirs(self.path, "the subpass cache folder")
        if not (self.path / IDENTITY).is_file():
            # The same bytes from every writer, so racing writers publish the same file.
            write_atomic(self.path / IDENTITY, json.dumps(self._identity(), indent=1, sort_keys=True),
                         what="the subpass cache identity file")
        existed = file.exists()  # the same content stored before (then its record may name it)
        with published(file, what="the subpass cache file") as tmp:
            shutil.copyfile(exr_path, tmp)
        rec = {"format": FORMAT, "version": VERSION, "key": self.key, "index": index, "file": name,
               "offset": _offset(offset), "size": size, "sha256": sha}
        try:
            write_atomic(record, json.dumps(rec, indent=1, sort_keys=True), what="the subpass cache record")
        except BaseException:
            if not existed:
                file.unlink(missing_ok=True)  # a file without a record is not to be left behind
            raise
        self._valid[index] = rec
        self._sweep(index, keep=name)

    def _sweep(self, index: int, keep: str) -> None:
        """Remove subpass ``index``'s files no record names any more: an older store's, a damaged
        one's, one whose record a killed process never wrote, a version-1 file.  A process storing
        the same subpass at this very moment may lose its file; its record then reads as damage
        and the subpass is rendered again, never used."""
        for old in [*self.path.glob(f"subpass_{index:05d}_*.exr"), self.path / f"subpass_{index:05d}.exr"]:
            if old.name != keep:
                try:
                    old.unlink()
                except FileNotFoundError:
                    pass
