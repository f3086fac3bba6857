"""OpenEXR read and atomic write for float images (rows top-down, shape (H, W, C)).

Blender's Render Result pixels are empty from Python, so every subpass goes through an EXR file;
this is the one place that knows the file format.  Writes are atomic (temp file in the same folder,
then ``os.replace``) so a failed or cancelled render never leaves a half-written image behind.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import tempfile
from pathlib import Path
from typing import Dict, Mapping, Sequence, Tuple

import numpy as np

from . import interrupts

# Canonical channel order: colour first, alpha last, the way every consumer indexes them.
_ORDER = {"R": 0, "G": 1, "B": 2, "A": 3, "Y": 4}
METADATA_PREFIX = "customSampling/"


class ExrError(ValueError):
    """A file that is missing, not an EXR, or not the image the caller expects."""


def publish(tmp, path) -> None:
    """Move a finished temp file onto ``path`` with the mode open() would give, atomically.

    mkstemp creates files 0600; without the chmod every render and cache file is owner-only.
    """
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)
    os.replace(tmp, path)


class WriteError(OSError, ValueError):
    """A file that could not be written (disk full, read-only or vanished folder), naming the file
    and what it is.  An OSError (``errno`` kept) and a ValueError: the user errors the scripts
    report in one line with exit status 2 are ValueErrors."""


# OpenEXR reports a failed write as a bare RuntimeError whose text ends in strerror.
_EXR_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG, errno.EIO)


def _reason(exc: BaseException) -> tuple:
    """(errno or None, the words for the user) of a failed write."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.errno, exc.strerror
    text = str(exc)
    for code in _EXR_ERRNOS:
        if os.strerror(code) in text:
            return code, os.strerror(code)
    return getattr(exc, "errno", None), text


@contextlib.contextmanager
def _naming(what, path):
    """Re-raise an OSError (or OpenEXR's RuntimeError) as a WriteError naming ``what`` and ``path``;
    nothing when ``what`` is None (callers that handle OSError themselves)."""
    if what is None:
        yield
        return
    try:
        yield
    except WriteError:
        raise
    except (OSError, RuntimeError) as exc:
        code, reason = _reason(exc)
        err = WriteError(f"cannot write {what} {str(path)!r}: {reason}")
        err.errno = code
        raise err from exc


def make_dirs(path, what: str) -> Path:
    """``mkdir -p`` whose failure is a WriteError naming ``what`` ("the subpass cache folder")."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        err = WriteError(f"cannot create {what} {str(path)!r}: {exc.strerror or exc}")
        err.errno = exc.errno
        raise err from exc
    return path


@contextlib.contextmanager
def published(path, suffix: str = "", what: str | None = None):
    """A temp file's path beside ``path`` to write: on a clean exit it becomes ``path``
    (``publish``), on an error it is removed, so readers never see half a file.

    With ``what`` ("the output EXR"), a failure to create, write or publish it is a
    ``WriteError`` naming ``what`` and ``path`` (not the temp file, which the user never sees).
    """
    path = Path(path)
    with _naming(what, path):
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix,
                                   dir=path.parent if str(path.parent) else ".")
        os.close(fd)
    try:
        with _naming(what, path), interrupts.in_flight(tmp):
            yield tmp
            publish(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_atomic(path, data, what: str | None = None) -> Path:
    """Write ``data`` (bytes, or str as UTF-8) to ``path`` through ``published``."""
    with published(path, what=what) as tmp:
        Path(tmp).write_bytes(data.encode() if isinstance(data, str) else data)
    return Path(path)


def _import_openexr():
    try:
        import OpenEXR
    except ImportError as exc:  # the add-on ships it as a wheel; say so instead of a bare traceback
        raise ExrError("the OpenEXR Python package is not installed (pip install OpenEXR)") from exc
    return OpenEXR


def _channel_key(name: str):
    base = name.rsplit(".", 1)[-1]
    return (_ORDER.get(base, 99), name)


def _exr_to_read(path):
    """(the OpenEXR module, ``path`` as str) for a file that exists and is an EXR; ExrError else."""
    OpenEXR = _import_openexr()
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ExrError(f"EXR file {path!r} does not exist")
    if not OpenEXR.isOpenExrFile(path):
        raise ExrError(f"{path!r} is not an OpenEXR file")
    return OpenEXR, path


def _decode_metadata(header) -> dict:
    """Our ``customSampling/`` header attributes, JSON-decoded (a value that is not JSON as is)."""
    metadata = {}
    for key, value in header.items():
        if isinstance(key, str) and key.startswith(METADATA_PREFIX):
            try:
                metadata[key[len(METADATA_PREFIX):]] = json.loads(value)
            except (TypeError, ValueError):
                metadata[key[len(METADATA_PREFIX):]] = value
    return metadata


def read_exr(path) -> Tuple[np.ndarray, Tuple[str, ...], Dict[str, object]]:
    """Read ``path`` -> (pixels float32 (H, W, C), channel names, custom-sampling metadata).

    Channels are ordered R, G, B, A (others after, by name).  Metadata written by ``write_exr``
    comes back decoded from JSON.
    """
    OpenEXR, path = _exr_to_read(path)
    try:
        # Grouped first: for a plain RGB(A) image (every subpass Cycles writes) OpenEXR hands back
        # one interleaved (H, W, C) array itself, 2.3x faster than stacking per-channel planes
        # (640x480 RGBA: 2.5 ms against 5.9 ms, the fastest of 20 reads each).
        with OpenEXR.File(path) as f:
            channels = f.channels()
            header = dict(f.header())  # copy: the live header is emptied when the file closes
            if len(channels) == 1:
                key, channel = next(iter(channels.items()))
                pixels = np.asarray(channel.pixels)
                if key in ("RGBA", "RGB") and pixels.ndim == 3 and pixels.shape[2] == len(key):
                    return pixels.astype(np.float32, copy=False), tuple(key), _decode_metadata(header)
        with OpenEXR.File(path, separate_channels=True) as f:
            channels = f.channels()
            names = tuple(sorted(channels, key=_channel_key))
            planes = [np.asarray(channels[n].pixels, dtype=np.float32) for n in names]
    except Exception as exc:  # truncated or corrupt files raise a bare RuntimeError in OpenEXR
        raise ExrError(f"cannot read EXR file {path!r}: {exc}") from exc
    pixels = np.stack(planes, axis=-1) if planes else np.zeros((0, 0, 0), np.float32)
    metadata = _decode_metadata(header)
    return pixels, names, metadata


def write_exr(
    path,
    pixels: np.ndarray,
    channel_names: Sequence[str] = ("R", "G", "B", "A"),
    metadata: Mapping[str, object] | None = None,
    what: str | None = None,
) -> Path:
    """Write float32 ``pixels`` (H, W, C) to ``path`` atomically, with JSON-encoded metadata;
    ``what`` as for ``published``."""
    OpenEXR = _import_openexr()
    pixels = np.asarray(pixels)
    if pixels.ndim != 3 or pixels.shape[2] != len(channel_names):
        raise ExrError(
            f"pixels of shape {pixels.shape} do not match channels {list(channel_names)}"
        )
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ExrError(f"output folder {str(folder)!r} does not exist")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for key, value in (metadata or {}).items():
        header[METADATA_PREFIX + key] = json.dumps(value, sort_keys=True)
    data = {
        name: np.ascontiguousarray(pixels[:, :, i], dtype=np.float32)
        for i, name in enumerate(channel_names)
    }
    with published(path, suffix=".tmp.exr", what=what) as tmp, OpenEXR.File(header, data) as f:
        f.write(tmp)
    return path


# -- multilayer EXR (render passes) ----------------------------------------------------------
# Blender writes this attribute into its multilayer files and looks for it when it opens one.
MULTILAYER_MARKER = ("BlenderMultiChannel", "Blender V2.55.1 and newer")


def read_planes(path) -> Tuple[Dict[str, np.ndarray], Dict[str, object]]:
    """Every channel of a (multilayer, possibly multi-part) EXR -> ({full channel name: (H, W)
    float32, rows top-down}, header).

    Blender 5 writes one part per pass ("ViewLayer.Depth" holding "ViewLayer.Depth.Z"), older
    Blender one part with every channel; both come back as one flat dict.  The header is the
    first part's with the other parts' attributes added where the first has none (Cryptomatte
    metadata is in the first); custom-sampling metadata is decoded as in ``read_exr`` under the
    key ``"metadata"``."""
    OpenEXR, path = _exr_to_read(path)
    planes: Dict[str, np.ndarray] = {}
    header: Dict[str, object] = {}
    try:
        with OpenEXR.File(path, separate_channels=True) as f:
            for part in f.parts:
                for key, value in dict(part.header).items():
                    header.setdefault(key, value)
                for name, channel in part.channels.items():
                    if name in planes:
                        raise ExrError(f"EXR file {path!r} has channel {name!r} twice")
                    planes[name] = np.asarray(channel.pixels, dtype=np.float32)
    except ExrError:
        raise
    except Exception as exc:  # truncated or corrupt files raise a bare RuntimeError in OpenEXR
        raise ExrError(f"cannot read EXR file {path!r}: {exc}") from exc
    metadata = _decode_metadata(header)
    header["metadata"] = metadata
    return planes, header


def write_multilayer_exr(path, planes: Mapping[str, np.ndarray], metadata: Mapping[str, object] | None = None,
                         *, header: Mapping[str, str] | None = None, half=(), what: str | None = None) -> Path:
    """Write ``planes`` (full Blender names "ViewLayer.Combined.R" -> (H, W)) as one single-part
    multilayer EXR at ``path``, atomically, ZIP-compressed, with JSON-encoded ``metadata`` (as
    ``write_exr``) and raw string ``header`` attributes (Cryptomatte's).  Channels named in
    ``half`` are stored as HALF, the others as FLOAT.

    Single part, with Blender's marker attribute: Blender (2.8 to 5.x), Nuke and OpenImageIO read
    layer.pass.channel names from it as they read a Cycles multilayer render."""
    OpenEXR = _import_openexr()
    if not planes:
        raise ExrError("a multilayer EXR needs at least one plane")
    shapes = {np.shape(p) for p in planes.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ExrError(f"planes must all be (H, W) of one size, got {sorted(shapes)}")
    bad = [n for n in planes if n.count(".") < 2]
    if bad:
        raise ExrError(f"plane names {bad[:4]} are not <layer>.<pass>.<channel>")
    unknown_half = sorted(set(half) - set(planes))
    if unknown_half:
        raise ExrError(f"half={unknown_half[:4]} names no plane")
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ExrError(f"output folder {str(folder)!r} does not exist")
    attrs: Dict[str, object] = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                                MULTILAYER_MARKER[0]: MULTILAYER_MARKER[1]}
    for key, value in (header or {}).items():
        if key in attrs:
            raise ExrError(f"header attribute {key!r} is set by the writer")
        attrs[key] = str(value)
    for key, value in (metadata or {}).items():
        attrs[METADATA_PREFIX + key] = json.dumps(value, sort_keys=True)
    half = set(half)
    data = {name: np.ascontiguousarray(p, dtype=np.float16 if name in half else np.float32)
            for name, p in planes.items()}
    with published(path, suffix=".tmp.exr", what=what) as tmp, OpenEXR.File(attrs, data) as f:
        f.write(tmp)
    return path
