"""Subpixel offsets -> Blender camera shift (pure maths, verified against Cycles in tests).

Blender's ``shift_x``/``shift_y`` are fractions of the larger *fitted* sensor side.  With
F = W·pax when the sensor fit is horizontal (HORIZONTAL, or AUTO with W·pax ≥ H·pay) and H·pay
otherwise, moving the sample by (dx, dy) pixels needs ``shift = (dx·pax/F, dy·pay/F)``.  Blender's
+y is up; the project's pixel offsets are y-down (image rows top-down), hence the sign flip in
``offset_to_shift``.
"""
from __future__ import annotations

from typing import Tuple

SENSOR_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")


def effective_resolution(resolution_x: int, resolution_y: int, percentage: int) -> Tuple[int, int]:
    """Blender's integer render size: ``resolution * percentage / 100``, truncated like Blender."""
    return resolution_x * percentage // 100, resolution_y * percentage // 100


def fit_size(width: int, height: int, pixel_aspect_x: float, pixel_aspect_y: float, sensor_fit: str) -> float:
    """The frame side, in aspect-scaled pixels, that camera shift is a fraction of."""
    if sensor_fit not in SENSOR_FITS:
        raise ValueError(f"sensor_fit={sensor_fit!r} is not one of {list(SENSOR_FITS)}")
    horizontal = sensor_fit == "HORIZONTAL" or (
        sensor_fit == "AUTO" and width * pixel_aspect_x >= height * pixel_aspect_y
    )
    return width * pixel_aspect_x if horizontal else height * pixel_aspect_y


def pixel_shift(dx: float, dy_up: float, width: int, height: int, pixel_aspect_x: float = 1.0,
                pixel_aspect_y: float = 1.0, sensor_fit: str = "AUTO") -> Tuple[float, float]:
    """Camera shift that moves every sample by (dx right, dy_up up) pixels."""
    if width <= 0 or height <= 0:
        raise ValueError(f"resolution {width}x{height} must be positive")
    if pixel_aspect_x <= 0 or pixel_aspect_y <= 0:
        raise ValueError(f"pixel aspect {pixel_aspect_x}:{pixel_aspect_y} must be positive")
    f = fit_size(width, height, pixel_aspect_x, pixel_aspect_y, sensor_fit)
    return dx * pixel_aspect_x / f, dy_up * pixel_aspect_y / f


def offset_to_shift(offset, width: int, height: int, pixel_aspect_x: float = 1.0,
                    pixel_aspect_y: float = 1.0, sensor_fit: str = "AUTO") -> Tuple[float, float]:
    """Camera shift for a pattern offset (x right, y down in [0,1)², (0.5, 0.5) = pixel centre).

    Cycles samples the pixel centre under a point filter, so the shift moves that centre onto the
    requested position: (ox − 0.5) right and (oy − 0.5) *down*, i.e. (0.5 − oy) up.
    """
    ox, oy = float(offset[0]), float(offset[1])
    return pixel_shift(ox - 0.5, 0.5 - oy, width, height, pixel_aspect_x, pixel_aspect_y, sensor_fit)
