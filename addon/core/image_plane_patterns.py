"""Image-plane patterns: per-pixel offsets from a toroidal tile spanning T x T pixels.

Camera-shift subpasses give every pixel the same K offsets, a pattern with a one-pixel period.
Here a tile of T x T pixels holds K points per pixel that are well spaced *across pixels*, so the
error of neighbouring pixels decorrelates (aliasing turns into noise, the seed's pictures).

How pixels get their points: pixel-stratified, one point per pixel per round.  Each round k adds
to every pixel the candidate inside it farthest (toroidally) from every point placed so far.
Why stratified rather than "points fall where they fall": both render modes that consume the
offsets (OSL camera, atlas) shoot exactly one ray per pixel per slot, so slot k needs exactly one
offset per pixel; a pixel with a variable count would need a variable number of slots.  It keeps
progressiveness: the first k rounds are themselves a good pattern at k samples per pixel.

A round is placed in four phases by pixel parity: pixels of one phase are two pixels apart, so
they are placed together against all points of earlier phases (vectorised) at little cost in
spacing.  ``best-candidate`` keeps the farthest of ``m`` candidates (m grows with the round, like
Mitchell's best candidate grows with n); ``poisson-disk`` keeps the first candidate at least
r = 0.75 * hex spacing away and the farthest one when none is (so every pixel gets its point).

The image is covered with tiles; each tile position gets one of ``tiles`` independent tiles and a
random toroidal shift, so the T-pixel repetition does not itself make a peak in the spectrum
(``repetition_peak`` measures it).
"""
from __future__ import annotations

import numbers

import numpy as np

from .seeding import as_generator

IMAGE_PLANE_PATTERNS = ("best-candidate", "poisson-disk", "jittered", "random")
DEFAULT_TILE = None  # None: default_tile(k)
DEFAULT_TILES = 4
TILE_POINTS = 4096
TILE_VERSION = 1  # of make_tile's output for a given seed: raise it when the algorithm changes
MAX_SLOTS = 4096


def _check(name, value, lo, hi=None):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo or (
            hi is not None and value > hi):
        rng = f">= {lo}" if hi is None else f"between {lo} and {hi}"
        raise ValueError(f"{name}={value!r} must be an integer {rng}")
    return int(value)


def _check_pattern(name) -> None:
    if name not in IMAGE_PLANE_PATTERNS:
        raise ValueError(f"{name!r} is not an image-plane pattern; choose one of "
                         f"{list(IMAGE_PLANE_PATTERNS)}")


def default_tile(k: int) -> int:
    """pbrt-v2's rule: a tile of 4096 points spans 64 / sqrt(spp) pixels a side (even, >= 2).
    Why not one size for all k: generation costs O(T^2 k^2), so a fixed 32-pixel tile took 18 s
    at k = 64; with about 4096 points per tile it grows only like k (measured 0.26 s at k = 16,
    T = 16, and 1.0 s at k = 64, T = 8)."""
    k = _check("k", k, 1, MAX_SLOTS)
    return max(2, 2 * int(round(np.sqrt(TILE_POINTS / k) / 2)))


def _candidates(k: int) -> int:
    return int(min(64, 8 + 2 * k))


def _nearest_d2(cand, pts, px, py, T, reach):
    """Squared toroidal distance (in pixels) from cand (P, m, 2) of pixels (px, py) to the points
    pts (T, T, R, 2) (NaN = none) of the (2 reach + 1)^2 pixels around each."""
    best = np.full(cand.shape[:2], np.inf)
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            qx, qy = (px + dx) % T, (py + dy) % T
            q = pts[qy, qx]  # (P, R, 2) offsets inside pixel (qx, qy)
            # Unwrapped position of the neighbour pixel relative to (px, py): dx, dy.
            ddx = (dx + q[:, None, :, 0]) - cand[:, :, None, 0]
            ddy = (dy + q[:, None, :, 1]) - cand[:, :, None, 1]
            d2 = ddx * ddx + ddy * ddy
            d2 = np.where(np.isnan(d2), np.inf, d2)
            best = np.minimum(best, d2.min(axis=2))
    return best


def make_tile(name: str, k: int, tile: int = DEFAULT_TILE, seed=None) -> np.ndarray:
    """One toroidal tile: (k, T, T, 2) offsets in [0, 1)^2 (x right, y down), slot-major."""
    _check_pattern(name)
    k = _check("k", k, 1, MAX_SLOTS)
    T = default_tile(k) if tile is None else _check("tile", tile, 2)
    if T % 2:
        raise ValueError(f"tile={tile!r} must be even (the four parity phases must tile the torus)")
    rng = as_generator(seed)
    if name in ("jittered", "random"):
        # Independent uniform offsets per pixel and slot: per-pixel jitter with one sample per
        # pixel per slot ("jittered" = stratified by pixel; identical to random at this level).
        return rng.random((k, T, T, 2))
    pts = np.full((T, T, k, 2), np.nan)
    yy, xx = np.mgrid[0:T, 0:T]
    phases = [(xx % 2 == a) & (yy % 2 == b) for a in (0, 1) for b in (0, 1)]
    for r in range(k):
        # Within about 2 pixels lies the nearest point once each pixel has a few; early rounds
        # are sparse and look further.
        reach = 2 if r < 4 else 1
        order = rng.permutation(4)
        spacing = np.sqrt(2.0 / (np.sqrt(3.0) * (r + 1)))  # hex spacing at r + 1 points/px
        for ph in order:
            mask = phases[ph]
            px, py = xx[mask], yy[mask]
            m = _candidates(r)
            cand = rng.random((px.size, m, 2))
            d2 = _nearest_d2(cand, pts[:, :, :r + 1], px, py, T, reach)
            if name == "best-candidate":
                pick = np.argmax(d2, axis=1)
            else:
                ok = d2 >= (0.75 * spacing) ** 2
                first = np.argmax(ok, axis=1)
                pick = np.where(ok.any(axis=1), first, np.argmax(d2, axis=1))
            pts[py, px, r] = cand[np.arange(px.size), pick]
    return np.ascontiguousarray(pts.transpose(2, 0, 1, 3))


class TiledOffsets:
    """Per-pixel offsets (k, H, W, 2) kept as what they are made of: a bank of tiles
    ``bank`` (tiles, k, T, T, 2) and, per tile position (ty, tx), the tile it takes ``choice``
    (ny, nx) and its toroidal shift ``shift`` (ny, nx, 2) = (sx, sy).

    Pixel (x, y) of slot k has offset ``bank[c, k, (y % T - sy) % T, (x % T - sx) % T]`` with
    c, sx, sy those of its tile position.  Why keep this form: slot k has at most tiles * T * T
    distinct offsets, so the reconstruction evaluates the filter once per distinct offset
    (``table(k)`` + ``index_map()``) and the OSL camera reads them from a small constant array
    instead of a texture lookup per ray (the lookup was the camera's main cost).

    ``offsets[k]`` is slot k's dense (H, W, 2) map; ``np.asarray(offsets)`` the whole array."""

    def __init__(self, bank, choice, shift, width: int, height: int):
        self.bank = np.ascontiguousarray(bank, dtype=np.float64)
        self.choice = np.asarray(choice, dtype=np.int64)
        self.shift = np.asarray(shift, dtype=np.int64)
        self.width, self.height = int(width), int(height)
        n_tiles, k, T, T2, two = self.bank.shape
        if T != T2 or two != 2:
            raise ValueError(f"bank shape {self.bank.shape} must be (tiles, k, T, T, 2)")
        ny, nx = -(-self.height // T), -(-self.width // T)
        if self.choice.shape != (ny, nx) or self.shift.shape != (ny, nx, 2):
            raise ValueError(f"choice {self.choice.shape} / shift {self.shift.shape} must be "
                             f"{(ny, nx)} / {(ny, nx, 2)} for {self.width}x{self.height} px")
        self.tile = T
        self._index = None

    @property
    def shape(self):
        return (self.bank.shape[1], self.height, self.width, 2)

    def __len__(self) -> int:
        return self.bank.shape[1]

    def index_map(self) -> np.ndarray:
        """(H, W) row of each pixel in ``table(k)`` (the same for every slot)."""
        if self._index is None:
            T = self.tile
            yy, xx = np.mgrid[0:self.height, 0:self.width]
            ty, tx = yy // T, xx // T
            ly = (yy % T - self.shift[ty, tx, 1]) % T
            lx = (xx % T - self.shift[ty, tx, 0]) % T
            self._index = (self.choice[ty, tx] * T + ly) * T + lx
        return self._index

    def table(self, k: int) -> np.ndarray:
        """(tiles * T * T, 2) offsets of slot k, indexed by ``index_map()``."""
        return self.bank[:, k].reshape(-1, 2)

    def __getitem__(self, k) -> np.ndarray:
        if isinstance(k, slice):
            return np.stack([self[i] for i in range(*k.indices(len(self)))])
        k = int(k)
        if not -len(self) <= k < len(self):
            raise IndexError(f"slot {k} out of range for {len(self)} slots")
        return self.table(k % len(self))[self.index_map()]

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out if dtype is None else out.astype(dtype)


def tiled_offsets(name: str, width: int, height: int, k: int, seed=None, tile: int = DEFAULT_TILE,
                  tiles: int = DEFAULT_TILES, shift: bool = True, cache: bool = True,
                  cache_dir=None) -> TiledOffsets:
    """Per-pixel offsets for an image as ``TiledOffsets``: tiles of T x T pixels, each tile
    position taking one of ``tiles`` tiles at a random toroidal shift (``shift=False``,
    ``tiles=1``: plain repetition, for measurements).  With an int seed the bank of tiles comes
    from the pattern cache (``pattern_cache.cached_array``; ``cache=False`` regenerates it)."""
    _check_pattern(name)
    width = _check("width", width, 1)
    height = _check("height", height, 1)
    tiles = _check("tiles", tiles, 1, 64)
    k = _check("k", k, 1, MAX_SLOTS)
    T = default_tile(k) if tile is None else _check("tile", tile, 2)
    rng = as_generator(seed)
    # Two streams: the bank depends on (name, k, T, tiles, seed) only, so that an int seed's bank
    # can come from the on-disk cache; the layout depends on the image size too.
    bank_seed, layout_seed = (int(v) for v in rng.integers(0, 2**62, size=2))

    def make():
        g = np.random.default_rng(bank_seed)
        return np.stack([make_tile(name, k, T, g) for _ in range(tiles)])

    if isinstance(seed, numbers.Integral) and not isinstance(seed, bool) and cache:
        from .pattern_cache import cached_array

        bank = cached_array(f"image-plane-{name}", int(seed),
                            {"k": k, "tile": T, "tiles": tiles, "version": TILE_VERSION}, make,
                            cache_dir)
    else:
        bank = make()
    rng = np.random.default_rng(layout_seed)
    ny, nx = -(-height // T), -(-width // T)
    choice = np.zeros((ny, nx), np.int64)
    shifts = np.zeros((ny, nx, 2), np.int64)
    for ty in range(ny):
        for tx in range(nx):
            if tiles > 1:
                choice[ty, tx] = int(rng.integers(tiles))
            if shift:
                shifts[ty, tx] = [int(v) for v in rng.integers(T, size=2)]
    return TiledOffsets(bank, choice, shifts, width, height)


def pixel_offsets(name: str, width: int, height: int, k: int, seed=None, tile: int = DEFAULT_TILE,
                  tiles: int = DEFAULT_TILES, shift: bool = True) -> np.ndarray:
    """``tiled_offsets`` as a dense (k, H, W, 2) array."""
    return np.ascontiguousarray(np.asarray(tiled_offsets(name, width, height, k, seed, tile,
                                                         tiles, shift)))


def sample_positions(offsets_khw2) -> np.ndarray:
    """All sample positions in image pixels (x right, y down) as (k H W, 2)."""
    k, H, W, _ = offsets_khw2.shape
    yy, xx = np.mgrid[0:H, 0:W]
    return np.stack([(xx[None] + offsets_khw2[..., 0]).ravel(),
                     (yy[None] + offsets_khw2[..., 1]).ravel()], axis=1)


def min_spacing(offsets_khw2, toroidal_tile: int | None = None) -> float:
    """Smallest distance (pixels) between two samples; ``toroidal_tile``: treat the array as one
    torus of that size.  Brute force over 5x5-pixel neighbourhoods."""
    k, H, W, _ = offsets_khw2.shape
    pts = offsets_khw2.transpose(1, 2, 0, 3)  # (H, W, k, 2)
    best = np.inf
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            if toroidal_tile:
                q = np.roll(pts, (-dy, -dx), axis=(0, 1))
                a = pts
            else:
                y0, y1 = max(0, -dy), min(H, H - dy)
                x0, x1 = max(0, -dx), min(W, W - dx)
                a = pts[y0:y1, x0:x1]
                q = pts[y0 + dy:y1 + dy, x0 + dx:x1 + dx]
            ddx = dx + q[:, :, None, :, 0] - a[:, :, :, None, 0]
            ddy = dy + q[:, :, None, :, 1] - a[:, :, :, None, 1]
            d2 = ddx * ddx + ddy * ddy
            if dx == 0 and dy == 0:
                i = np.arange(k)
                d2[:, :, i, i] = np.inf
            best = min(best, float(d2.min()))
    return float(np.sqrt(best))


def repetition_peak(offsets_khw2, period: int) -> float:
    """Height of the spectral peak at the tile frequency: the sample-density periodogram
    |sum exp(-2 pi i f.x)|^2 / n at f = (1/T, 0), (0, 1/T), (1/T, 1/T) (max), divided by the
    mean over frequencies in the same radial band that are not multiples of 1/T.  About 1 for
    no periodicity; large when the tile repeats exactly."""
    p = sample_positions(offsets_khw2)
    n = len(p)
    H, W = offsets_khw2.shape[1:3]

    def power(fx, fy):
        ph = -2j * np.pi * (p[:, 0] * fx + p[:, 1] * fy)
        return float(np.abs(np.exp(ph).sum()) ** 2 / n)

    T = float(period)
    peak = max(power(1 / T, 0), power(0, 1 / T), power(1 / T, 1 / T))
    # Reference frequencies: same magnitude band, on the image's own frequency lattice but off
    # the 1/T lattice.
    rng = np.random.default_rng(0)
    ref = []
    for _ in range(24):
        a = rng.uniform(0, 2 * np.pi)
        fx, fy = np.cos(a) / T, np.sin(a) / T
        fx, fy = round(fx * W) / W, round(fy * H) / H
        if abs(fx * T - round(fx * T)) < 1e-9 and abs(fy * T - round(fy * T)) < 1e-9:
            continue
        ref.append(power(fx, fy))
    return peak / max(np.mean(ref), 1e-300)
