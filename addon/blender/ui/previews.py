"""Small pictures of the chosen pattern (its points) and filter (its 1-D profile) for the panel.

Drawn with NumPy into RGBA arrays and handed to Blender as ``bpy.utils.previews`` images, which
the panel shows with ``template_icon``.  Previews, unlike ``bpy.data.images``, are never saved in
the .blend and do not clutter the image list.  A changed choice gets a *new* preview (a new icon
id) rather than new pixels in the old one, because Blender caches an icon's GPU texture by id and
would keep showing the old picture.

The drawing functions take plain arrays and import nothing from Blender, so they are testable
anywhere.
"""
from __future__ import annotations

import itertools
from typing import Callable, Dict, Optional, Tuple

import numpy as np

SIZE = 128  # pixels; shown at template_icon scale 6 (120 UI px at 1x)
BACKGROUND = (0.09, 0.09, 0.09, 1.0)
FRAME = (0.35, 0.35, 0.35, 1.0)
POINT = (1.0, 0.62, 0.22, 1.0)
POSITIVE = (0.30, 0.62, 1.0, 1.0)
NEGATIVE = (1.0, 0.32, 0.28, 1.0)
AXIS = (0.45, 0.45, 0.45, 1.0)


def _canvas(h: int, w: int) -> np.ndarray:
    img = np.empty((h, w, 4), np.float32)
    img[:] = BACKGROUND
    return img


def _blend(img: np.ndarray, mask: np.ndarray, colour) -> None:
    a = np.clip(mask, 0.0, 1.0)[..., None].astype(np.float32)
    img[:] = img * (1 - a) + np.asarray(colour, np.float32) * a


def draw_points(points, size: int = SIZE) -> np.ndarray:
    """The unit pixel square with one soft dot per offset; rows top-down, +y down like raster y."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    img = _canvas(size, size)
    edge = np.zeros((size, size), np.float32)
    edge[[0, -1], :] = edge[:, [0, -1]] = 1
    _blend(img, edge, FRAME)
    if len(pts) == 0:
        return img
    # Dots shrink with the count so 4096 points still read as a pattern, not a blob.
    radius = float(np.clip(0.28 * size / np.sqrt(len(pts)), 0.75, 3.5))
    reach = int(np.ceil(radius + 1))
    d = np.arange(-reach, reach + 1)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    centre = np.mod(pts, 1.0) * size  # continuous pixel coordinates of each dot
    base = np.floor(centre).astype(int)
    px = base[:, 0, None, None] + dx  # (N, m, m)
    py = base[:, 1, None, None] + dy
    dist = np.hypot(px + 0.5 - centre[:, 0, None, None], py + 0.5 - centre[:, 1, None, None])
    cover = np.clip(radius + 0.5 - dist, 0.0, 1.0)
    mask = np.zeros((size, size), np.float64)
    # Toroidal wrap: the pattern tiles the plane, so a dot at the edge shows on both sides.
    np.maximum.at(mask, (np.mod(py, size).ravel(), np.mod(px, size).ravel()), cover.ravel())
    _blend(img, mask, POINT)
    return img


def profile_extent(radius: float) -> float:
    """Half-width of the plotted x range: the support plus a margin, at least a pixel."""
    return max(float(radius), 0.5) * 1.1


def draw_profile(evaluate: Callable[[np.ndarray], np.ndarray], radius: float,
                 size: Tuple[int, int] = (SIZE, SIZE)) -> np.ndarray:
    """The 1-D profile g(x) over [-1.1 r, 1.1 r], normalised to its peak; negative lobes in red.

    Thin vertical ticks mark the pixel edges (x = ±0.5) so the width reads in pixels.
    """
    h, w = size
    img = _canvas(h, w)
    ext = profile_extent(radius)
    sub = 8  # curve samples per column, so narrow lobes are not missed
    xs = np.linspace(-ext, ext, w * sub)
    ys = np.asarray(evaluate(xs), np.float64).reshape(-1)
    ys = np.where(np.isfinite(ys), ys, 0.0)
    peak = float(np.max(np.abs(ys))) or 1.0
    ys = ys / peak
    low = min(float(ys.min()), 0.0)
    # Leave room below zero even for positive filters so every plot has the same baseline layout.
    bottom, top = min(low * 1.15, -0.15), 1.1
    rows = (top - ys) / (top - bottom) * (h - 1)  # top-down row of each sample
    zero_row = top / (top - bottom) * (h - 1)
    col_rows = rows.reshape(w, sub)
    lo, hi = col_rows.min(axis=1), col_rows.max(axis=1)
    # Join neighbouring columns so steep edges draw as continuous lines.
    lo = np.minimum(lo, np.minimum(np.r_[lo[:1], lo[:-1]], np.r_[lo[1:], lo[-1:]]))
    hi = np.maximum(hi, np.maximum(np.r_[hi[:1], hi[:-1]], np.r_[hi[1:], hi[-1:]]))
    r = np.arange(h)[:, None].astype(np.float64)
    mid = col_rows.mean(axis=1)[None, :]
    # Filled area between curve and axis, faint; then the curve itself.
    fill_pos = (r >= mid) & (r <= zero_row) & (mid < zero_row)
    fill_neg = (r <= mid) & (r >= zero_row) & (mid > zero_row)
    _blend(img, fill_pos * 0.25, POSITIVE)
    _blend(img, fill_neg * 0.30, NEGATIVE)
    axis = np.zeros((h, w), np.float32)
    axis[int(round(zero_row)), :] = 1
    for x in (-0.5, 0.0, 0.5):
        c = int(round((x + ext) / (2 * ext) * (w - 1)))
        axis[:, c] = np.maximum(axis[:, c], 0.5 if x else 0.35)
    _blend(img, axis, AXIS)
    line = np.clip(np.minimum(r - (lo[None, :] - 1.0), (hi[None, :] + 1.0) - r), 0.0, 1.0)
    neg = (mid > zero_row + 0.5)
    _blend(img, line * ~neg, POSITIVE)
    _blend(img, line * neg, NEGATIVE)
    return img


# -- Blender side -----------------------------------------------------------------------------
class PreviewSlots:
    """One current preview per slot ('pattern', 'filter'), rebuilt only when its key changes."""

    def __init__(self):
        self._collection = None
        self._current: Dict[str, Tuple[object, str, Optional[str]]] = {}  # slot -> (key, name, error)
        self._names = itertools.count()

    def __repr__(self):
        return f"PreviewSlots(open={self._collection is not None}, slots={sorted(self._current)})"

    def open(self) -> None:
        import bpy.utils.previews

        if self._collection is None:
            self._collection = bpy.utils.previews.new()

    def close(self) -> None:
        import bpy.utils.previews

        if self._collection is not None:
            bpy.utils.previews.remove(self._collection)
        self._collection = None
        self._current.clear()

    def icon(self, slot: str, key, make: Callable[[], np.ndarray]) -> Tuple[int, Optional[str]]:
        """(icon id, None) for the picture ``make()`` draws, or (0, message) when it raised."""
        if self._collection is None:
            return 0, "previews are not available (add-on not registered)"
        current = self._current.get(slot)
        if current is not None and current[0] == key:
            name, error = current[1], current[2]
            return (self._collection[name].icon_id if name else 0), error
        if current is not None and current[1]:
            del self._collection[current[1]]
        try:
            pixels = make()
        except (ValueError, ArithmeticError) as exc:
            self._current[slot] = (key, "", str(exc))
            return 0, str(exc)
        name = f"{slot}-{next(self._names)}"
        preview = self._collection.new(name)
        h, w = pixels.shape[:2]
        preview.image_size = (w, h)
        # Blender images are stored bottom-up.
        preview.image_pixels_float.foreach_set(np.ascontiguousarray(pixels[::-1], np.float32).ravel())
        self._current[slot] = (key, name, None)
        return preview.icon_id, None

    def pixels(self, slot: str) -> Optional[np.ndarray]:
        """The current preview's pixels, bottom-up RGBA as Blender holds them (for tests)."""
        current = self._current.get(slot)
        if self._collection is None or current is None or not current[1]:
            return None
        preview = self._collection[current[1]]
        w, h = preview.image_size
        buf = np.empty(w * h * 4, np.float32)
        preview.image_pixels_float.foreach_get(buf)
        return buf.reshape(h, w, 4)


SLOTS = PreviewSlots()


def _filter_key(cs):
    from .properties import uses_radius
    from .request import filter_params

    radius = round(cs.radius, 6) if uses_radius(cs.filter) else None
    return (cs.filter, radius, tuple(sorted((k, round(v, 6)) for k, v in filter_params(cs).items())))


def pattern_icon(cs) -> Tuple[int, Optional[str]]:
    from .request import pattern_params, to_settings

    key = (cs.pattern, cs.subpasses, cs.seed, tuple(sorted(pattern_params(cs).items())))
    return SLOTS.icon("pattern", key, lambda: draw_points(to_settings(cs).offsets()))


def filter_icon(cs) -> Tuple[int, Optional[str]]:
    from .request import to_settings

    def make():
        f = to_settings(cs).make_filter()
        return draw_profile(f.evaluate, f.radius)

    return SLOTS.icon("filter", _filter_key(cs), make)


def register() -> None:
    SLOTS.open()


def unregister() -> None:
    SLOTS.close()
