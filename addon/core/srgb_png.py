"""A plain sRGB PNG preview of a linear image, without Blender (``scripts/merge.py --png``).

Unlike ``addon/blender/output.write_png_preview`` it ignores the scene's view transform, look,
exposure and gamma (a merge machine may have no bpy): linear colour is clipped to [0, 1], encoded
with the sRGB curve (IEC 61966-2-1) and written 8-bit RGBA with straight alpha.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from . import exr_io


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    x = np.clip(np.nan_to_num(np.asarray(linear, np.float64), nan=0.0), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def png_bytes(pixels: np.ndarray) -> bytes:
    """8-bit RGBA PNG of (H, W, 4) linear float pixels, rows top-down."""
    h, w = pixels.shape[:2]
    rgba = np.empty((h, w, 4), np.uint8)
    rgba[..., :3] = np.round(srgb_encode(pixels[..., :3]) * 255)
    rgba[..., 3] = np.round(np.clip(np.nan_to_num(pixels[..., 3]), 0, 1) * 255)
    raw = b"".join(b"\x00" + row.tobytes() for row in rgba)  # filter type 0 per row

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0))
            + chunk(b"sRGB", b"\x00") + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def write_srgb_png(path, pixels: np.ndarray) -> Path:
    return exr_io.write_atomic(path, png_bytes(pixels), what="the PNG preview")
