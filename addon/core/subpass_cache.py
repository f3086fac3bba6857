"""On-disk cache of rendered subpasses: one EXR per subpass plus a JSON manifest (no pickle).

An entry is keyed by a hash of everything that changes the subpass pixels (scene fingerprint,
frame, rendered region, pattern, seed, samples per subpass).  The subpass count K is *not* in the
key: subpass k is the same render whatever K is (Cycles' sample subset k·N..k·N+N), so raising K
with a progressive pattern reuses the first K and renders only the new ones.  Every file is
checked against the manifest (offset, size, SHA-256) before use; a mismatch is an error, never a
silent reuse.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any, Dict, List, Mapping

import numpy as np

from .exr_io import published, read_exr, write_atomic

MANIFEST = "manifest.json"
FORMAT = "custom-sampling-subpass-cache"
VERSION = 1


class CacheError(ValueError):
    """A cache entry that is corrupt, foreign, or does not match the current render."""


def cache_key(fields: Mapping[str, Any]) -> str:
    blob = json.dumps({"format": FORMAT, "version": VERSION, **fields}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()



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


class CacheEntry:
    """The subpasses of one (scene, frame, region, pattern, seed, N)."""

    def __init__(self, path: Path, fields: Dict[str, Any]):
        self.path = path
        self.fields = json.loads(json.dumps(fields, sort_keys=True))  # normalised like on disk
        self.key = path.name
        self.manifest = self._load_manifest()

    def __repr__(self):
        return f"CacheEntry({str(self.path)!r}, subpasses={self.available()})"

    def _load_manifest(self) -> Dict[str, Any]:
        file = self.path / MANIFEST
        if not file.exists():
            return {"format": FORMAT, "version": VERSION, "key": self.key,
                    "fields": self.fields, "subpasses": {}}
        try:
            manifest = json.loads(file.read_text())
        except (OSError, ValueError) as exc:
            raise CacheError(f"cache manifest {str(file)!r} is not valid JSON: {exc}") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise CacheError(f"{str(file)!r} is not a Custom Sampling subpass cache manifest")
        if manifest.get("version") != VERSION:
            raise CacheError(
                f"cache {str(file)!r} has version {manifest.get('version')!r}; this add-on reads "
                f"version {VERSION}; delete the folder to re-render"
            )
        if manifest.get("key") != self.key or manifest.get("fields") != self.fields:
            raise CacheError(f"cache entry {str(self.path)!r} belongs to a different scene or render")
        return manifest

    def available(self) -> List[int]:
        return sorted(int(k) for k in self.manifest["subpasses"])

    def has(self, index: int, offset) -> bool:
        rec = self.manifest["subpasses"].get(str(index))
        return rec is not None and rec["offset"] == [float(offset[0]), float(offset[1])]

    def load(self, index: int, offset) -> np.ndarray:
        rec = self.manifest["subpasses"].get(str(index))
        if rec is None:
            raise CacheError(f"subpass {index} is not in cache entry {str(self.path)!r}")
        if list(map(float, offset)) != rec["offset"]:
            raise CacheError(
                f"cached subpass {index} was rendered at offset {rec['offset']}, not {list(offset)}"
            )
        file = self.path / rec["file"]
        if not file.is_file() or file.stat().st_size != rec["size"] or _sha256(file) != rec["sha256"]:
            raise CacheError(f"cached subpass file {str(file)!r} is missing or corrupt")
        pixels, _, _ = read_exr(file)
        return pixels

    def store_file(self, index: int, offset, exr_path) -> None:
        """Copy a rendered subpass EXR into the entry, then record it (file first, manifest last)."""
        self.path.mkdir(parents=True, exist_ok=True)
        name = f"subpass_{index:05d}.exr"
        file = self.path / name
        with published(file) as tmp:
            shutil.copyfile(exr_path, tmp)
        self.manifest["subpasses"][str(index)] = {
            "file": name, "offset": [float(offset[0]), float(offset[1])],
            "size": file.stat().st_size, "sha256": _sha256(file),
        }
        write_atomic(self.path / MANIFEST, json.dumps(self.manifest, indent=1, sort_keys=True))
