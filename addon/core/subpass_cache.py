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

Storage (``docs/cache.md`` has the measurements): a subpass file is stored ``CODEC``-compressed
(lossless: the float32 planes come back bit-identical) and, with ``SubpassCache(half=True)``, its
colour passes in half float (``half_channels``: never an ID, depth, position, normal or any data
pass, never a plane whose values do not fit half's range).  Every EXR says its own compression and
channel types, so readers need no version: uncompressed float32 files of older caches read as they
did.  Half-float entries have their own key (``"storage": "half-colour"`` in the fields; float
entries' keys are unchanged), so a float entry is never mixed with half subpasses, and the job
delivers each subpass it renders rounded as the cache will give it back (``as_stored``): a frame
renders to the same image whether its subpasses come from Cycles or from the cache.

Size cap (``SubpassCache(max_size=...)``, ``trim``): after a frame, whole entries (frames) go, least
recently used first, until the entries fit; ``EvictionReport`` says what went and is appended to
``evictions.jsonl`` in the cache folder.  Use is stamped per process (``.users/<host>-<pid>``, its
mtime the last use); an entry is spared while the trimming process says it uses it (``keep``) or
another live process stamped it within ``IN_USE_SECONDS``.  An entry is evicted by renaming its
folder away (atomic) before deleting it, so a reader of an evicted entry sees a cache miss
(``EvictedEntry``, a ``CorruptCacheFile``: the subpass is rendered again), never half an entry.
"""
from __future__ import annotations

import dataclasses
import errno
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Set, Tuple

import numpy as np

from . import interrupts
from .exr_io import (ExrError, WriteError, _naming, make_dirs, publish, published, read_exr, read_planes,
                     write_atomic)

IDENTITY = "entry.json"
MANIFEST = "manifest.json"  # version 1: read only
FORMAT = "custom-sampling-subpass-cache"
VERSION = 2  # 2: one record per subpass and entry.json; 1: one manifest.json per entry
KEY_VERSION = 1  # hashed into the folder names; unchanged in version 2, so old entries are found

# Lossless codec of the stored files, chosen by scripts/bench_cache_codecs.py (docs/cache.md): the
# smallest float32 files and among the fastest to write and read; OpenEXR 3.4+ (the add-on ships
# 3.5.3).  Blender's own writer has no ZSTD, so Cycles writes uncompressed to the fast temp folder
# and the store re-encodes.
CODEC = "ZSTD"
# Blender's multilayer pass names whose values are light (colour-like): stored in half float with
# SubpassCache(half=True).  Everything else - Depth, Mist, Position, Normal, UV, Vector, the
# Object/Material indices, Cryptomatte, shader AOVs (which may hold IDs) - stays float32.
# Blender 5 names passes in full ("Diffuse Direct"), Blender 4 short ("DiffDir").
HALF_PASSES = frozenset({
    "Combined", "Denoising Albedo", "Shadow Catcher",
    "Diffuse Direct", "Diffuse Indirect", "Diffuse Color", "Glossy Direct", "Glossy Indirect",
    "Glossy Color", "Transmission Direct", "Transmission Indirect", "Transmission Color",
    "Volume Direct", "Volume Indirect", "Emission", "Environment", "Ambient Occlusion",
    "DiffDir", "DiffInd", "DiffCol", "GlossDir", "GlossInd", "GlossCol", "TransDir", "TransInd",
    "TransCol", "VolumeDir", "VolumeInd", "Emit", "Env", "AO",
})
HALF_STORAGE = "half-colour"  # the key field of half-float entries
HALF_RELATIVE_ERROR = 2.0 ** -11  # round to nearest half: |x - half(x)| <= 2^-11 |x| for |x| >= 2^-14
HALF_ABSOLUTE_ERROR = 2.0 ** -25  # ... and <= 2^-25 below 2^-14 (half's subnormals)
USERS = ".users"  # per-process use stamps inside an entry
EVICTIONS = "evictions.jsonl"  # one JSON line per trim that evicted something
EVICTING = ".evicting-"  # an entry folder renamed away, being deleted
IN_USE_SECONDS = 3600.0  # another live process's stamp younger than this: the entry is in use


class CacheError(ValueError):
    """A cache entry that is corrupt, foreign, or does not match the current render."""


class CorruptCacheFile(CacheError):
    """A cached subpass whose file or record is damaged: render it again, never use it."""


class EvictedEntry(CorruptCacheFile):
    """A cached subpass whose entry was evicted (size cap) while this process used it: a miss."""


# -- storage encoding ------------------------------------------------------------------------
def pass_name(channel: str) -> str:
    """The pass of an EXR channel: "ViewLayer.Depth.Z" -> "Depth"; a single-layer file's
    "R"/"G"/"B"/"A" are Combined's."""
    parts = channel.split(".")
    return "Combined" if len(parts) == 1 else parts[-2]


def half_channels(planes: Mapping[str, np.ndarray]) -> Set[str]:
    """The channels stored in half float: float32 planes of colour passes (``HALF_PASSES``, light
    groups ``Combined_<group>``) whose every finite value stays finite in half (|x| < 65520), so
    rounding is the only change (``HALF_RELATIVE_ERROR``)."""
    out = set()
    for name, plane in planes.items():
        kind = pass_name(name)
        if kind not in HALF_PASSES and not kind.startswith("Combined_"):
            continue
        plane = np.asarray(plane)
        if plane.dtype != np.float32:
            continue
        with np.errstate(over="ignore"):
            if np.array_equal(np.isfinite(plane.astype(np.float16)), np.isfinite(plane)):
                out.add(name)
    return out


def round_half(plane: np.ndarray) -> np.ndarray:
    """``plane`` rounded to half float (nearest, ties to even) and back to float32: exactly what a
    half-float cache file gives back."""
    return np.asarray(plane, dtype=np.float32).astype(np.float16).astype(np.float32)


def _exr_compression(OpenEXR, codec: str):
    return getattr(OpenEXR, "NO_COMPRESSION" if codec == "NONE" else f"{codec}_COMPRESSION")


def read_parts(OpenEXR, path) -> List[Tuple[dict, Dict[str, np.ndarray], Optional[str]]]:
    """Every part of an EXR as (header, channels as stored - half stays half -, part name).
    Blender 5 writes a multilayer render as one part per pass; older ones as one part."""
    with OpenEXR.File(os.fspath(path), separate_channels=True) as f:
        parts = list(f.parts)
        return [(dict(q.header), {n: c.pixels.copy() for n, c in q.channels.items()},
                 q.name() if len(parts) > 1 else None) for q in parts]


def write_parts(OpenEXR, path, parts, codec: str) -> None:
    """Write ``read_parts``' parts to ``path`` with ``codec`` (one part: a single-part file)."""
    compression = _exr_compression(OpenEXR, codec)
    if len(parts) == 1:
        header, planes, _ = parts[0]
        with OpenEXR.File({**header, "compression": compression}, dict(planes)) as f:
            f.write(os.fspath(path))
        return
    # Copies: OpenEXR turns the arrays of the dicts it is given into Channel objects in place.
    out = [OpenEXR.Part({**h, "compression": compression}, dict(planes), name) for h, planes, name in parts]
    with OpenEXR.File(out) as f:
        f.write(os.fspath(path))


def encode_exr(src, dst, *, half: bool, codec: str = CODEC) -> List[str]:
    """Write ``src``'s parts, channels and headers to ``dst`` with ``codec``, colour passes in
    half when ``half`` (``half_channels``); returns the half channels.  ``dst`` is written in
    place (the caller publishes it)."""
    from .exr_io import _import_openexr

    OpenEXR = _import_openexr()
    try:
        parts = read_parts(OpenEXR, src)
    except Exception as exc:
        raise ExrError(f"cannot read EXR file {str(src)!r}: {exc}") from exc
    halves = set()
    for _, planes, _ in parts:
        part_halves = half_channels(planes) if half else set()
        for name in part_halves:
            planes[name] = planes[name].astype(np.float16)
        halves |= part_halves
    write_parts(OpenEXR, dst, parts, codec)
    return sorted(halves)


def _file_compression(path) -> Optional[str]:
    """The codec name of an EXR file's header ("NONE", "ZIP", ...), None when unreadable."""
    from .exr_io import _import_openexr

    OpenEXR = _import_openexr()
    try:
        with OpenEXR.File(os.fspath(path), header_only=True) as f:
            value = f.header().get("compression")
    except Exception:
        return None
    for name in dir(OpenEXR):
        if name.endswith("_COMPRESSION") and getattr(OpenEXR, name) == value:
            return "NONE" if name == "NO_COMPRESSION" else name[: -len("_COMPRESSION")]
    return None


# -- size cap --------------------------------------------------------------------------------
_UNITS = {"": 1, "b": 1, "k": 1024, "m": 1024 ** 2, "g": 1024 ** 3, "t": 1024 ** 4,
          "kib": 1024, "mib": 1024 ** 2, "gib": 1024 ** 3, "tib": 1024 ** 4,
          "kb": 1000, "mb": 1000 ** 2, "gb": 1000 ** 3, "tb": 1000 ** 4}


def parse_size(text) -> int:
    """Bytes of a size cap: "500M", "20G", "1.5T", "800MB" (K/M/G/T and KiB... are powers of 1024
    as in ``du -h``; KB/MB/GB/TB powers of 1000), or a number of bytes.  ValueError naming it."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([a-zA-Z]*)\s*", str(text))
    unit = m and m.group(2).lower()
    if not m or unit not in _UNITS:
        raise ValueError(f"cache size cap {str(text)!r} is not a size: give bytes or a number with "
                         "K, M, G or T (powers of 1024; KB, MB, GB, TB: of 1000), e.g. 500M or 20G")
    size = int(float(m.group(1)) * _UNITS[unit])
    if size <= 0:
        raise ValueError(f"cache size cap {str(text)!r} must be more than 0 bytes")
    return size


def format_size(n: int) -> str:
    for unit, scale in (("G", 1024 ** 3), ("M", 1024 ** 2), ("K", 1024)):
        if n >= scale:
            return f"{n / scale:.1f}{unit}"
    return f"{n}B"


def _user_stamp() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


def _pid_alive(pid: int) -> bool:
    if os.name == "nt":  # os.kill(pid, 0) terminates the process on Windows: trust the stamp's age
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    return True


@dataclasses.dataclass
class EvictionReport:
    """What ``SubpassCache.trim`` did: entries evicted (least recently used first) and spared."""
    cap: int
    before: int
    after: int
    evicted: List[dict] = dataclasses.field(default_factory=list)  # key, frame, bytes, last_used
    in_use: List[str] = dataclasses.field(default_factory=list)  # keys spared as in use

    @property
    def over(self) -> bool:
        return self.after > self.cap

    def message(self) -> str:
        size = f"{format_size(self.before)} over the {format_size(self.cap)} cap"
        if not self.evicted and not self.over:
            return f"cache: {format_size(self.before)} within its {format_size(self.cap)} cap"
        frames = ", ".join(f"frame {e['frame']} ({e['key'][:8]}, {format_size(e['bytes'])})"
                           for e in self.evicted)
        text = (f"cache: {size}: evicted {len(self.evicted)} least recently used "
                f"entr{'y' if len(self.evicted) == 1 else 'ies'}{': ' + frames if frames else ''}; "
                f"now {format_size(self.after)}")
        if self.over:
            text += f"; still over the cap: {len(self.in_use)} entries in use are kept"
        return text

    def to_json(self) -> dict:
        return {"cap": self.cap, "before": self.before, "after": self.after,
                "evicted": self.evicted, "in_use": self.in_use}


def _folder_size(path: Path) -> int:
    total = 0
    for folder, _, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(folder, name)).st_size
            except OSError:
                pass
    return total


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
    """A folder of cache entries, one subfolder per key, with its storage settings: ``half``
    (colour passes in half float) and ``max_size`` (bytes, None: no cap).

    Path-like (``os.fspath`` is the folder), so it goes wherever a cache folder is taken, and
    ``SubpassCache(other)`` keeps ``other``'s settings."""

    def __init__(self, root, *, half: Optional[bool] = None, max_size: Optional[int] = None):
        if isinstance(root, SubpassCache):
            half = root.half if half is None else half
            max_size = root.max_size if max_size is None else max_size
            root = root.root
        self.root = Path(root).expanduser()
        self.half = bool(half)
        if max_size is not None and (isinstance(max_size, bool) or not isinstance(max_size, int)
                                     or max_size <= 0):
            raise ValueError(f"cache size cap {max_size!r} must be a positive number of bytes")
        self.max_size = max_size
        if self.root.exists() and not self.root.is_dir():
            raise CacheError(f"cache path {str(self.root)!r} exists and is not a folder")

    def __repr__(self):
        extra = "".join([", half=True" if self.half else "",
                         f", max_size={self.max_size}" if self.max_size else ""])
        return f"SubpassCache({str(self.root)!r}{extra})"

    def __fspath__(self) -> str:
        return str(self.root)

    def __eq__(self, other):
        return (isinstance(other, SubpassCache) and (self.root, self.half, self.max_size)
                == (other.root, other.half, other.max_size))

    def __hash__(self):
        return hash((self.root, self.half, self.max_size))

    def entry(self, fields: Mapping[str, Any], film: Optional[Mapping[str, Any]] = None) -> "CacheEntry":
        """The entry of ``fields``; ``film`` (``FilmGeometry.to_json``) describes the frame the
        subpasses are of, for re-filtering without the scene (``core/refilter.py``)."""
        fields = dict(fields)
        if self.half:  # float entries keep the keys they always had
            fields["storage"] = HALF_STORAGE
        return CacheEntry(self.root / cache_key(fields), fields, half=self.half, film=film)

    def entries(self) -> List["CacheEntry"]:
        """Every entry in the folder, opened from its own identity (or version-1 manifest)."""
        found = []
        for sub in sorted(self.root.iterdir()) if self.root.is_dir() else []:
            if sub.name.startswith("."):
                continue
            for name in (IDENTITY, MANIFEST):
                try:
                    fields = json.loads((sub / name).read_text())["fields"]
                except (OSError, ValueError, KeyError, TypeError):
                    continue
                if isinstance(fields, dict) and cache_key(fields) == sub.name:
                    try:
                        found.append(CacheEntry(sub, fields, half=fields.get("storage") == HALF_STORAGE))
                    except CacheError:
                        continue
                    break
        return found

    # -- size cap -------------------------------------------------------------------------
    def size(self) -> int:
        """Bytes of every entry folder (what the cap counts; the small memo files beside them are
        not counted)."""
        return sum(_folder_size(e.path) for e in self.entries())

    def trim(self, keep: Iterable["CacheEntry"] = (), *, max_size: Optional[int] = None,
             now: Optional[float] = None, in_use_seconds: float = IN_USE_SECONDS) -> EvictionReport:
        """Evict whole entries, least recently used first, until the entries fit ``max_size``
        (default: the cache's own); never one in ``keep`` (this process's frame) nor one another
        live process used within ``in_use_seconds``.  The report is returned and, when something
        was evicted, appended to ``evictions.jsonl``."""
        cap = self.max_size if max_size is None else max_size
        if cap is None:
            raise ValueError(f"{self!r} has no size cap to trim to")
        now = time.time() if now is None else now
        self._remove_evicting()
        kept = {Path(e.path) for e in keep}
        sized = [(e, _folder_size(e.path)) for e in self.entries()]
        total = sum(size for _, size in sized)
        report = EvictionReport(cap=cap, before=total, after=total)
        if total <= cap:
            return report
        candidates = []
        for e, size in sized:
            if e.path in kept or e.in_use(now, in_use_seconds):
                report.in_use.append(e.key)
            else:
                candidates.append((e.last_used(), e.key, e, size))
        for last_used, key, e, size in sorted(candidates, key=lambda c: (c[0], c[1])):
            if report.after <= cap:
                break
            if e.evict():
                report.after -= size
                report.evicted.append({"key": key, "frame": e.fields.get("frame"), "bytes": size,
                                       "last_used": last_used})
        if report.evicted:
            self._record_eviction(report, now)
        return report

    def _record_eviction(self, report: EvictionReport, now: float) -> None:
        line = json.dumps({"time": now, "by": _user_stamp(), **report.to_json()}, sort_keys=True) + "\n"
        try:  # one write of one line with O_APPEND: lines of two processes never interleave
            fd = os.open(self.root / EVICTIONS, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
            try:
                os.write(fd, line.encode())
            finally:
                os.close(fd)
        except OSError:
            pass  # the report is still returned (and printed); the log is a convenience

    def _remove_evicting(self) -> None:
        """Delete what a trim killed mid-delete left renamed away."""
        for sub in self.root.glob(EVICTING + "*") if self.root.is_dir() else []:
            shutil.rmtree(sub, ignore_errors=True)


class CacheEntry:
    """The subpasses of one (scene, frame, region, pattern, seed, N)."""

    def __init__(self, path: Path, fields: Dict[str, Any], half: bool = False,
                 film: Optional[Mapping[str, Any]] = None):
        self.path = path
        self.fields = json.loads(json.dumps(fields, sort_keys=True))  # normalised like on disk
        # Not in the key: the first writer's frame geometry (its output border), written into
        # the identity beside the fields.  Entries written before it have none.
        self.film = None if film is None else json.loads(json.dumps(film, sort_keys=True))
        self.key = path.name
        self.half = half  # colour passes stored (and delivered, ``as_stored``) in half float
        self._check_identity()
        self._legacy = self._legacy_records()
        self._valid: Dict[int, dict] = {}  # records seen whole with their file: has() re-reads no more

    def __repr__(self):
        return f"CacheEntry({str(self.path)!r}, subpasses={self.available()})"

    # -- identity -------------------------------------------------------------------------
    def _identity(self) -> dict:
        out = {"format": FORMAT, "version": VERSION, "key": self.key, "fields": self.fields}
        if self.film is not None:
            out["film"] = self.film
        return out

    def description(self) -> Optional[dict]:
        """The frame geometry its identity file records (``entry(film=...)``), None when it
        records none (written before it was kept, or no subpass stored yet)."""
        identity = self._read_identity(self.path / IDENTITY, {VERSION})
        film = identity.get("film") if identity else None
        return film if isinstance(film, dict) else None

    def offset(self, index: int) -> Optional[Tuple[float, float]]:
        """The offset subpass ``index`` was stored with, None when it is not stored whole."""
        rec, _ = self._record(index)
        if rec is None or self._file_damage(rec) is not None:
            return None
        return float(rec["offset"][0]), float(rec["offset"][1])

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
            self._check_not_evicted(index)
            raise CacheError(f"subpass {index} is not in cache entry {str(self.path)!r}")
        if _offset(offset) != rec["offset"]:
            raise CacheError(
                f"cached subpass {index} was rendered at offset {rec['offset']}, not {list(offset)}"
            )
        file = self.path / rec["file"]
        problem = self._file_damage(rec)
        try:
            if problem is None and _sha256(file) != rec["sha256"]:
                problem = f"file {str(file)!r} does not match its record's SHA-256 (changed on disk)"
        except FileNotFoundError:
            self._check_not_evicted(index)
            problem = f"file {str(file)!r} named by its record is missing"
        if problem is not None:
            self._check_not_evicted(index)
            raise CorruptCacheFile(f"cached subpass {index}: {problem}")
        try:
            result = reader(file)
        except ExrError as exc:  # hashed whole a moment ago: replaced meanwhile by another writer
            self._check_not_evicted(index)
            raise CorruptCacheFile(f"cached subpass {index}: {exc}") from exc
        self.touch()
        return result

    def _check_not_evicted(self, index: int) -> None:
        """``EvictedEntry`` when the entry folder went (another process's size cap) under us."""
        if not self.path.is_dir():
            raise EvictedEntry(f"cached subpass {index}: cache entry {str(self.path)!r} was evicted "
                               "(size cap) while in use")

    # -- storage encoding -----------------------------------------------------------------
    def as_stored(self, image):
        """``image`` as this entry gives it back once stored: the colour channels rounded to half
        float in a half-float entry (the same planes ``half_channels`` picks), unchanged
        otherwise.  ``image``: an (H, W, C) RGBA... array of a single-layer subpass (Combined),
        or a mapping of full channel names to (H, W) planes."""
        if not self.half:
            return image
        if isinstance(image, Mapping):
            halves = half_channels(image)
            return {n: round_half(p) if n in halves else p for n, p in image.items()}
        image = np.asarray(image)
        names = [("R", "G", "B", "A")[c] if c < 4 else f"C{c}" for c in range(image.shape[2])]
        halves = half_channels({n: image[:, :, c] for c, n in enumerate(names)})
        out = image.copy()
        for c, n in enumerate(names):
            if n in halves:
                out[:, :, c] = round_half(image[:, :, c])
        return out

    # -- use stamps and eviction ----------------------------------------------------------
    def touch(self, now: Optional[float] = None) -> None:
        """Stamp this process's use of the entry (its mtime: the time of use); nothing when the
        entry is not on disk.  ``now`` sets the stamp's time (tests)."""
        if not self.path.is_dir():
            return
        stamp = self.path / USERS / _user_stamp()
        try:
            stamp.parent.mkdir(exist_ok=True)
            stamp.touch()
            if now is not None:
                os.utime(stamp, (now, now))
        except OSError:
            pass  # a read-only cache is still read; only its eviction order is coarser

    def _stamps(self) -> List[Tuple[str, float]]:
        try:
            with os.scandir(self.path / USERS) as it:
                return [(d.name, d.stat().st_mtime) for d in it if d.is_file()]
        except OSError:
            return []

    def last_used(self) -> float:
        """When a process last used the entry (its newest stamp; a cache without stamps, by its
        newest record or identity)."""
        times = [t for _, t in self._stamps()]
        if not times:
            try:
                with os.scandir(self.path) as it:
                    times = [d.stat().st_mtime for d in it if d.name.endswith(".json")]
            except OSError:
                times = []
        return max(times, default=0.0)

    def in_use(self, now: Optional[float] = None, in_use_seconds: float = IN_USE_SECONDS) -> bool:
        """Whether another process used the entry within ``in_use_seconds`` and may still (on
        this host: it is alive).  This process's own use is its caller's to say (``trim(keep)``)."""
        now = time.time() if now is None else now
        host, me = socket.gethostname(), _user_stamp()
        for name, stamp in self._stamps():
            if name == me or now - stamp > in_use_seconds:
                continue
            stamp_host, _, pid = name.rpartition("-")
            if stamp_host == host and pid.isdigit() and not _pid_alive(int(pid)):
                continue
            return True
        return False

    def evict(self) -> bool:
        """Remove the entry: renamed away first (atomic), then deleted, so no reader sees part
        of it.  False when it is already gone (another process evicted it)."""
        away = self.path.with_name(f"{EVICTING}{self.key}-{os.getpid()}-{time.monotonic_ns()}")
        try:
            os.rename(self.path, away)
        except FileNotFoundError:
            return False
        self._valid.clear()
        shutil.rmtree(away, ignore_errors=True)
        return True

    # -- storing --------------------------------------------------------------------------
    def store_file(self, index: int, offset, exr_path) -> None:
        """Store a rendered subpass EXR in the entry (``CODEC``, colour passes in half in a
        half-float entry: copied as it is when already so, else re-encoded), then publish its
        record (file first).

        A failed write (disk full, read-only folder) raises ``exr_io.WriteError`` naming the file
        and leaves no temp file and no file without a record, so the entry stays as it was.  An
        entry evicted under the store (another process's cap) is stored again once, afresh.
        """
        try:
            self._store_file(index, offset, Path(exr_path))
        except WriteError as exc:
            if exc.errno != errno.ENOENT:
                raise
            self._store_file(index, offset, Path(exr_path))

    def _store_file(self, index: int, offset, exr_path: Path) -> None:
        make_dirs(self.path, "the subpass cache folder")
        if not (self.path / IDENTITY).is_file():
            # The same bytes from every writer, so racing writers publish the same file.
            write_atomic(self.path / IDENTITY, json.dumps(self._identity(), indent=1, sort_keys=True),
                         what="the subpass cache identity file")
        if self.half or _file_compression(exr_path) != CODEC:
            # Encoded into a hidden temp file in the entry first: its hash names the file.
            what = "the subpass cache file"
            named = self.path / f"subpass_{index:05d}_<sha256>.exr"  # for errors: not hashed yet
            with _naming(what, named):
                fd, tmp = tempfile.mkstemp(prefix=f".subpass_{index:05d}.", suffix=".exr", dir=self.path)
                os.close(fd)
            try:
                with _naming(what, named), interrupts.in_flight(tmp):
                    encode_exr(exr_path, tmp, half=self.half)
                sha, size = _sha256(Path(tmp)), os.stat(tmp).st_size
                name = f"subpass_{index:05d}_{sha[:16]}.exr"
                file = self.path / name
                existed = file.exists()
                with _naming(what, file):
                    publish(tmp, file)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        else:  # already as stored: copied byte for byte
            sha, size = _sha256(exr_path), exr_path.stat().st_size
            name = f"subpass_{index:05d}_{sha[:16]}.exr"
            file = self.path / name
            existed = file.exists()  # the same content stored before (then its record may name it)
            with published(file, what="the subpass cache file") as tmp:
                shutil.copyfile(exr_path, tmp)
        record = self.path / _record_name(index)
        rec = {"format": FORMAT, "version": VERSION, "key": self.key, "index": index, "file": name,
               "offset": _offset(offset), "size": size, "sha256": sha, "codec": CODEC,
               "half": self.half}
        try:
            write_atomic(record, json.dumps(rec, indent=1, sort_keys=True), what="the subpass cache record")
        except BaseException:
            if not existed:
                file.unlink(missing_ok=True)  # a file without a record is not to be left behind
            raise
        self._valid[index] = rec
        self._sweep(index, keep=name)
        self.touch()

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
