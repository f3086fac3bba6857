"""A small on-disk cache of generated patterns, so that repeated renders reuse a tile.

A pattern is stored per (name, n, seed, parameters, format version) as ``<stem>.npy`` (float64,
no pickle) beside ``<stem>.json`` holding the key and a SHA-256 of the array, both written to a
temporary file and moved into place (``exr_io.write_atomic``) so that readers never see half a file.
Only int seeds are cached: ``None`` or a Generator gives fresh output, which is generated and
returned directly.  A file that is missing, unreadable or does not match its sidecar is
regenerated and rewritten; a cache directory that cannot be written only costs the reuse.

For ``nested`` patterns (``generate(n) == generate(N)[:n]``: random, halton, best-candidate) a
cached longer tile with the same seed and parameters serves any shorter request.

The directory is ``$CUSTOM_SAMPLING_CACHE`` if set, else ``~/.cache/custom_sampling/patterns``.
"""
from __future__ import annotations

import hashlib
import json
import numbers
import os
import warnings
from pathlib import Path

import numpy as np

from .exr_io import write_atomic
from .patterns import PATTERNS, check_n
from .registry import lookup

FORMAT_VERSION = 2  # 2: sidecars record the array's shape
ENV_VAR = "CUSTOM_SAMPLING_CACHE"


def default_cache_dir() -> Path:
    """``$CUSTOM_SAMPLING_CACHE`` or ``~/.cache/custom_sampling/patterns``."""
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else Path.home() / ".cache" / "custom_sampling" / "patterns"


def _key(name: str, seed: int, params: dict) -> dict:
    return {"format_version": FORMAT_VERSION, "name": name, "seed": seed, "params": params}


def _stem_prefix(key: dict) -> str:
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return f"{key['name']}_s{key['seed']}_{digest}_n"



def _load(path: Path, key: dict, shape_ok=None) -> np.ndarray | None:
    """The cached float64 array at ``path`` if it and its sidecar are intact, match ``key`` and
    the sidecar's "shape" (and ``shape_ok(shape)`` when given)."""
    try:
        meta = json.loads(path.with_suffix(".json").read_text())
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or {k: meta.get(k) for k in key} != key:
        return None
    if (arr.dtype != np.float64 or meta.get("shape") != list(arr.shape)
            or (shape_ok is not None and not shape_ok(arr.shape))
            or meta.get("sha256") != hashlib.sha256(arr.tobytes()).hexdigest()):
        return None
    return arr


def _store(path: Path, arr: np.ndarray, key: dict) -> None:
    import io

    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    meta = dict(key, shape=list(arr.shape), sha256=hashlib.sha256(arr.tobytes()).hexdigest())
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, buf.getvalue())
    write_atomic(path.with_suffix(".json"), json.dumps(meta, sort_keys=True))


def generate_cached(name, n, seed, cache_dir=None, **params) -> np.ndarray:
    """``patterns.generate(name, n, seed, **params)``, read from the cache when it holds it."""
    pattern = lookup(PATTERNS, name, "pattern")(**params)
    n = check_n(n)
    if seed is None or isinstance(seed, np.random.Generator):
        return pattern.generate(n, seed)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed={seed!r} must be None, a non-negative int or a numpy Generator")
    key = _key(name, int(seed), pattern.params)
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    prefix = _stem_prefix(key)
    exact = folder / f"{prefix}{n}.npy"
    paths = [exact]
    if pattern.nested and folder.is_dir():
        longer = []
        for p in folder.glob(f"{prefix}*.npy"):
            size = p.stem[len(prefix):]
            if size.isdigit() and int(size) > n:
                longer.append((int(size), p))
        paths += [p for _, p in sorted(longer)]
    for path in paths:
        points = _load(path, key, lambda shape: len(shape) == 2 and shape[1] == 2)
        if points is not None and len(points) >= n:
            return points[:n].copy()
    points = pattern.generate(n, seed)
    try:
        _store(exact, points, key)
    except OSError as err:
        warnings.warn(f"pattern cache {folder} is not writable ({err}); not caching", stacklevel=2)
    return points


def cached_array(name: str, seed: int, params: dict, make, cache_dir=None) -> np.ndarray:
    """``make()`` (a float64 array that depends only on name, seed and params), read from the
    cache when an intact copy is there and stored otherwise: the image-plane tile banks, which
    take seconds to generate (2.7 s at K = 64)."""
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed={seed!r} must be a non-negative int to be cached")
    key = _key(name, int(seed), params)
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"{_stem_prefix(key)}array.npy"
    arr = _load(path, key)
    if arr is not None:
        return arr
    arr = np.ascontiguousarray(make(), dtype=np.float64)
    try:
        _store(path, arr, key)
    except OSError as err:
        warnings.warn(f"pattern cache {folder} is not writable ({err}); not caching", stacklevel=2)
    return arr


def clear_cache(cache_dir=None) -> int:
    """Delete the cached patterns in ``cache_dir`` (default: ``default_cache_dir()``); returns
    how many tiles were removed."""
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    removed = 0
    for p in folder.glob("*_s*_*_n*.npy") if folder.is_dir() else ():
        p.unlink(missing_ok=True)
        p.with_suffix(".json").unlink(missing_ok=True)
        removed += 1
    return removed
