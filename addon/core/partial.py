"""Partial renders: the float64 sums of some of a frame's subpasses, in a file another machine can
merge (``scripts/render.py --only-subpasses A:B --partial P``, ``scripts/merge.py``).  Pure NumPy.

File format (version 1): one NumPy ``.npz`` archive (``np.savez``, uncompressed) that
``np.load(path, allow_pickle=False)`` reads; nothing in it is a pickle.  Its members:

* ``header.json`` -- uint8 array, UTF-8 JSON text: what the merge must check and what the final
  EXR needs (written by the caller, see ``addon/blender/partial_render.py``): ``format``
  (``"custom-sampling-partial"``), ``version`` (1), ``scene`` (the scene fingerprint), ``frame``,
  ``settings`` (pattern and its parameters, seed, subpasses K, samples_per_subpass N, filter, its
  radius and parameters, negative policy), ``subpasses`` (the sorted indices the file holds),
  ``size`` [W, H], ``rect`` [x0, y0, x1, y1] (the rendered rectangle, frame pixels, rows
  top-down), ``border`` [x0, y0, x1, y1], ``user_border``, ``user_crop`` and ``metadata`` (the
  EXR metadata a render of just these subpasses would have).
* ``state.json`` -- uint8 array, UTF-8 JSON: the accumulator's state (``Accumulator.__getstate__``)
  except its arrays: numbers, flags, the filter as ``{"__filter__": Filter.to_dict()}``, a nested
  weight sum as ``{"__weightsum__": {...}}``, and each array as ``{"__array__": MEMBER}``.
* ``acc/<field>`` and ``acc/<field>/<subfield>`` -- the arrays themselves (float64 numerator and
  weight sums, box-fallback sums, sample ranges, boolean masks), bit for bit.

Loading gives back an accumulator whose state equals the saved one exactly (floats go through
JSON as Python's shortest round-trip repr), so a merge of loaded partials is the merge of the
originals.  Files are written atomically (``exr_io.published``).
"""
from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import List, Tuple

import numpy as np

from . import exr_io, filters
from .film import FilmGeometry
from .reconstruct import Accumulator, _WeightSum

FORMAT = "custom-sampling-partial"
VERSION = 1


class PartialError(ValueError):
    """A file that is not a readable partial of this format, naming the file."""


def _flatten(state: dict, prefix: str, arrays: dict) -> dict:
    out = {}
    for key, value in state.items():
        member = f"{prefix}/{key}"
        if isinstance(value, np.ndarray):
            arrays[member] = value
            out[key] = {"__array__": member}
        elif isinstance(value, _WeightSum):
            out[key] = {"__weightsum__": _flatten(vars(value), member, arrays)}
        elif isinstance(value, filters.Filter):
            out[key] = {"__filter__": value.to_dict()}
        elif value is None or isinstance(value, (bool, str)):
            out[key] = value
        elif isinstance(value, (int, np.integer)):
            out[key] = int(value)
        elif isinstance(value, (float, np.floating)):
            out[key] = float(value)  # float64 either way; repr round-trips exactly
        elif isinstance(value, tuple) and all(isinstance(v, (int, np.integer)) for v in value):
            out[key] = {"__tuple__": [int(v) for v in value]}
        else:
            # A new kind of accumulator field must get a documented encoding, never a pickle.
            raise TypeError(f"accumulator field {member!r} of type {type(value).__name__} has no "
                            "partial-file encoding")
    return out


def _unflatten(data: dict, arrays) -> dict:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict) and "__array__" in value:
            out[key] = np.array(arrays[value["__array__"]])  # a writable copy, not the archive's
        elif isinstance(value, dict) and "__weightsum__" in value:
            ws = _WeightSum.__new__(_WeightSum)
            ws.__dict__.update(_unflatten(value["__weightsum__"], arrays))
            out[key] = ws
        elif isinstance(value, dict) and "__filter__" in value:
            out[key] = filters.from_dict(value["__filter__"])
        elif isinstance(value, dict) and "__tuple__" in value:
            out[key] = tuple(value["__tuple__"])
        else:
            out[key] = value
    return out


def _json_member(obj) -> np.ndarray:
    return np.frombuffer(json.dumps(obj, sort_keys=True).encode("utf-8"), dtype=np.uint8)


def save_partial(path, acc: Accumulator, header: dict) -> Path:
    """Write ``acc``'s sums and ``header`` (JSON-able) to ``path`` atomically; returns the path."""
    arrays: dict = {}
    state = _flatten(acc.__getstate__(), "acc", arrays)
    header = {**header, "format": FORMAT, "version": VERSION}
    members = {"header.json": _json_member(header), "state.json": _json_member(state), **arrays}
    path = Path(path)
    with exr_io.published(path, suffix=".npz", what="the partial") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **members)
    return path


def read_header(path) -> dict:
    """The JSON header of the partial at ``path`` (without loading the sums)."""
    return load_partial(path, header_only=True)[1]


def load_partial(path, header_only: bool = False) -> Tuple[Accumulator, dict]:
    """(accumulator, header) from a file ``save_partial`` wrote; PartialError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise PartialError(f"partial {str(path)!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(bytes(z["header.json"]).decode("utf-8"))
            if not isinstance(header, dict) or header.get("format") != FORMAT:
                raise PartialError(f"{str(path)!r} is not a custom-sampling partial")
            if header.get("version") != VERSION:
                raise PartialError(f"partial {str(path)!r} has format version {header.get('version')!r}; "
                                   f"this add-on reads version {VERSION}")
            if header_only:
                return None, header
            state = _unflatten(json.loads(bytes(z["state.json"]).decode("utf-8")), z)
    except PartialError:
        raise
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError, io.UnsupportedOperation) as exc:
        raise PartialError(f"cannot read partial {str(path)!r}: {exc}") from exc
    acc = Accumulator.__new__(Accumulator)
    acc.__setstate__(state)
    return acc, header


def index_runs(indices) -> List[Tuple[int, int]]:
    """Sorted indices (subpasses, frames) as runs of consecutive ones: [0, 1, 2, 5] -> [(0, 2), (5, 5)]."""
    runs: List[Tuple[int, int]] = []
    for k in sorted(set(int(k) for k in indices)):
        if runs and k == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], k)
        else:
            runs.append((k, k))
    return runs


def subpass_ranges(indices) -> str:
    """Sorted indices as half-open ranges in the flag's notation: [0, 1, 2, 5] -> '0:3, 5:6'."""
    return ", ".join(f"{a}:{b + 1}" for a, b in index_runs(indices))


def parse_subpass_range(text: str, subpasses: int) -> range:
    """``--only-subpasses A:B`` -> range(A, B), 0 <= A < B <= K; ValueError naming the value."""
    parts = (text or "").split(":")
    try:
        a, b = (int(p) for p in parts) if len(parts) == 2 else (None, None)
    except ValueError:
        a = b = None
    if a is None:
        raise ValueError(f"--only-subpasses {text!r} must look like A:B (subpasses A to B-1)")
    if not 0 <= a < b <= subpasses:
        raise ValueError(f"--only-subpasses {text!r} must satisfy 0 <= A < B <= K = {subpasses}")
    return range(a, b)


def crop(full: np.ndarray, header: dict, fill=0) -> np.ndarray:
    """The output image from the rendered rectangle (``FilmGeometry.crop``, the header's fields)."""
    return FilmGeometry.from_json(header).crop(full, fill)


# Header fields every partial of one frame must share (settings: pattern and its parameters, seed,
# K, N, filter, radius and parameters, negative policy); the versions too, since another Cycles
# or add-on may render another image.
MATCHED = ("scene", "frame", "settings", "size", "rect", "border", "user_border", "user_crop")
MATCHED_METADATA = ("addon_version", "blender_version", "noise_free", "requested_samples_per_subpass")


class Merged:
    """The sum of some partials: ``accumulator``, ``header`` (the first file's), ``missing``
    subpass indices, and ``metadata(stats)`` for the final EXR."""

    def __init__(self, accumulator, header, parts, missing):
        self.accumulator, self.header, self.parts, self.missing = accumulator, header, parts, missing

    def pixels(self) -> np.ndarray:
        return crop(self.accumulator.result(), self.header)

    def metadata(self) -> dict:
        """The keys of a single render's EXR metadata (``SubpassRender.finish``).  render_seconds,
        subpasses_rendered and subpasses_cached are sums over the partials (render_seconds is
        machine time, not wall time); the pixel counts come from the merged sums."""
        acc, first = self.accumulator, self.header["metadata"]
        metas = [h["metadata"] for _, h in self.parts]
        meta = dict(first)
        meta["render_seconds"] = round(sum(m["render_seconds"] for m in metas), 4)
        for key in ("subpasses_rendered", "subpasses_cached"):
            meta[key] = sum(m[key] for m in metas)
        meta.update({
            "nonfinite_samples": int(acc.nonfinite_count),
            "guard_pixels": int(acc.guard_count),
            "clamped": int(acc.clamp_count),
            "uncovered_pixels": int(acc.uncovered_count),
        })
        notes = []
        for m in metas:
            notes += [n for n in m.get("notes", []) if n not in notes]
        if self.missing:
            notes.append(f"merged without subpasses {subpass_ranges(self.missing)} "
                         f"(of K = {self.header['settings']['subpasses']})")
        meta.pop("notes", None)
        if notes:
            meta["notes"] = notes
        return meta


def merge_partials(paths, allow_missing: bool = False) -> Merged:
    """Add the partials at ``paths`` (in subpass order); ValueError naming the files when two do
    not match or hold a subpass twice, or naming the missing subpasses unless ``allow_missing``."""
    if not paths:
        raise ValueError("no partials to merge")
    headers = [(str(p), read_header(p)) for p in paths]
    ref_path, ref = headers[0]
    for path, h in headers[1:]:
        for field in MATCHED:
            if h.get(field) != ref.get(field):
                raise ValueError(f"cannot merge {ref_path!r} and {path!r}: {field} differs "
                                 f"({ref.get(field)!r} and {h.get(field)!r})")
        for field in MATCHED_METADATA:
            a, b = ref["metadata"].get(field), h["metadata"].get(field)
            if a != b:
                raise ValueError(f"cannot merge {ref_path!r} and {path!r}: {field} differs ({a!r} and {b!r})")
    for i, (pa, ha) in enumerate(headers):
        for pb, hb in headers[i + 1:]:
            both = set(ha["subpasses"]) & set(hb["subpasses"])
            if both:
                raise ValueError(f"partials {pa!r} and {pb!r} both hold subpasses {subpass_ranges(both)}")
    k = ref["settings"]["subpasses"]
    held = set().union(*(h["subpasses"] for _, h in headers))
    missing = sorted(set(range(k)) - held)
    if missing and not allow_missing:
        raise ValueError(f"the partials lack subpasses {subpass_ranges(missing)} of K = {k}; render them, "
                         "or pass --allow-missing to merge without them")
    headers.sort(key=lambda ph: min(ph[1]["subpasses"]))  # a fixed order: the serial one
    total = None
    for path, _ in headers:
        acc, _ = load_partial(path)
        if total is None:
            total = acc
        else:
            try:
                total.merge(acc)
            except ValueError as exc:
                raise ValueError(f"cannot merge {path!r}: {exc}") from None
    return Merged(total, headers[0][1], headers, missing)
