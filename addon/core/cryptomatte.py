"""Cryptomatte across subpasses: per-pixel (ID, coverage) ranks reconstructed with the filter.

What Cycles writes (checked with bpy 4.2, 4.5, 5.0 and 5.2): a view layer with Cryptomatte
Object / Material / Asset on and ``pass_cryptomatte_depth = D`` ("Levels", 2..16) gets
L = ceil(D / 2) RGBA layers per type, ``CryptoObject00`` .. ``CryptoObject<L-1>``, with lower-case
channels ``r g b a`` = (id, coverage, id, coverage): R = 2L ranks per pixel, sorted by coverage,
highest first.  An id is the float32 whose bits are the MurmurHash3_32 of the name with the
exponent kept off 0 and 255 (``name_to_id``); an empty rank is id 0 with coverage 0.  Coverage is
the fraction of the pixel's (filter-importance-sampled) samples that saw the id, so a fully
covered pixel's coverages sum to 1.  The header gets, per type, ``cryptomatte/<key>/name``
("ViewLayer.CryptoObject"), ``hash`` ("MurmurHash3_32"), ``conversion`` ("uint32_to_float32")
and ``manifest`` (JSON name -> 8-hex id), <key> the first 7 hex digits of the MurmurHash3_32 of
the name attribute (``layer_key``).

Reconstruction.  A subpass is a point-sampled render at one subpixel offset: its pixel q gives up
to R (id, c) pairs, each a sample of the id's indicator at q + offset.  Like colour, every pair
reaches the output pixels p within the filter radius with weight f(p - (q + o)) * c, and

    coverage(p, id) = sum_k sum_q f(p - q - o_k) c_k(q, id)  /  sum_k sum_q f(p - q - o_k)

where the denominator counts every sample (background ones too, which carry no id), the way
Cycles divides by the sample count.  Coverages are then in [0, 1] and sum to 1 (up to rounding)
where every sample saw some object.

Negative lobes.  A coverage must stay in [0, 1], so the weights are the non-negative part of the
filter's 1-D profile, max(g(x), 0) * max(g(y), 0): the main lobe.  (|g| would count a neighbour's
sample in the negative lobe as positive coverage and widen every matte by the lobe; clipping the
2-D product would give weight to the corners where both lobes are negative.)  For the filters
without negative lobes (box, triangle, Gaussian, the two Cycles filters) this is the filter.

Bounded memory.  Each pixel keeps S candidate slots (default S = R + 2): ids as uint32 bits and
float64 weights, (S, H + 2m, W + 2m) each, plus the separable weight sum of ``reconstruct``, so
memory is O(S x image) whatever K.  A contribution adds to the slot of its id; a new id takes an
empty slot; when all S are taken it replaces the lightest slot if it is heavier than that slot
(the evicted weight is lost), else it is dropped.  Every pixel whose footprint sees at most S
distinct ids over all subpasses is exact; the others (``overflow_mask()``, ``overflow_count``)
keep the heavy ids but lose some weight, so their coverages sum to less than 1.  Cycles itself
keeps exactly R slots and adds what does not fit to the last one.  ``result()`` sorts the slots
by weight (ties: lower slot first, as Cycles' sort) and writes the top R.
"""
from __future__ import annotations

import json
import math
import re
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from .filters import Filter, make
from .passes import CRYPTOMATTE, PassError, PassKind, PassReconstructor, register_kind, split_plane
from .reconstruct import TINY_WEIGHT, _taps, _WeightSum, _as_int, _tap_sums, check_offset, check_region

# Blender's three Cryptomatte kinds, as the pass names of a multilayer EXR (no view layer).
CRYPTO_TYPES = ("CryptoObject", "CryptoMaterial", "CryptoAsset")
# View layer property per kind (Blender's names), for the Blender layer and the docs.
VIEW_LAYER_PROPS = {
    "CryptoObject": "use_pass_cryptomatte_object",
    "CryptoMaterial": "use_pass_cryptomatte_material",
    "CryptoAsset": "use_pass_cryptomatte_asset",
}
# Blender's pass_cryptomatte_depth range ("Levels"); Cycles clamps to 16.
MIN_LEVELS, MAX_LEVELS = 1, 16
# Channels as Blender writes them (lower case; the same in 4.2, 4.5, 5.0 and 5.2).
CHANNELS = ("r", "g", "b", "a")
HASH_NAME = "MurmurHash3_32"
CONVERSION = "uint32_to_float32"
EXTRA_SLOTS = 2
RANKS_PER_LAYER = 2  # an RGBA layer holds two (id, coverage) pairs

_M32 = 0xFFFFFFFF


def _rotl32(x: int, r: int) -> int:
    return ((x << r) | (x >> (32 - r))) & _M32


def murmurhash3_32(data, seed: int = 0) -> int:
    """MurmurHash3_x86_32 of ``data`` (str as UTF-8, or bytes), the hash Cryptomatte uses."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    c1, c2 = 0xCC9E2D51, 0x1B873593
    h = seed & _M32
    n = len(data)
    for i in range(0, n - n % 4, 4):
        k = int.from_bytes(data[i : i + 4], "little")
        k = _rotl32((k * c1) & _M32, 15) * c2 & _M32
        h = (_rotl32(h ^ k, 13) * 5 + 0xE6546B64) & _M32
    tail = data[n - n % 4 :]
    k = 0
    for i in reversed(range(len(tail))):
        k = (k << 8) | tail[i]
    if tail:
        h ^= _rotl32((k * c1) & _M32, 15) * c2 & _M32
    h ^= n
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & _M32
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & _M32
    return h ^ (h >> 16)


def name_to_id(name) -> int:
    """The uint32 bits of a name's Cryptomatte id: its hash with the float32 exponent kept off
    0 and 255 (no denormal, infinity or NaN ids), the spec's uint32_to_float32."""
    h = murmurhash3_32(name)
    exponent = (h >> 23) & 0xFF
    return h ^ (1 << 23) if exponent in (0, 255) else h


def id_to_float(bits: int) -> float:
    return float(np.array([bits], dtype=np.uint32).view(np.float32)[0])


def layer_key(layer_name: str) -> str:
    """The <key> of ``cryptomatte/<key>/...``: the first 7 hex digits of the name's hash."""
    return f"{murmurhash3_32(layer_name):08x}"[:7]


def ranks_for(levels: int) -> int:
    """Ranks Cycles writes for ``levels`` (pass_cryptomatte_depth): two per RGBA layer."""
    return RANKS_PER_LAYER * math.ceil(levels / 2)


def layer_names(name: str, levels: int) -> Tuple[str, ...]:
    return tuple(f"{name}{i:02d}" for i in range(ranks_for(levels) // RANKS_PER_LAYER))


class CryptomatteReconstructor(PassReconstructor):
    """Reconstructs one Cryptomatte kind (``name`` in CRYPTO_TYPES) of one view layer.

    ``add(planes, offset, region=None)`` takes one subpass's ``<name>NN.<r|g|b|a>`` planes (see
    ``inputs()``; upper-case channel letters are accepted too), ``add_header(header)`` that
    subpass's EXR header (for the manifest), ``result()`` gives the output planes and
    ``header()`` the Cryptomatte attributes.  ``merge(other)`` adds another partial of the same
    setup (farm partials): merging into a fresh reconstructor copies it bit for bit; merging two
    partials equals one fed both sequences up to the order of float64 additions, except in
    pixels where the slots overflowed (their eviction depends on the order).
    """

    def __init__(self, name: str, levels: int, height: int, width: int, filter,
                 view_layer: str = "ViewLayer", slots: Optional[int] = None) -> None:
        if name not in CRYPTO_TYPES:
            raise ValueError(f"{name!r} is not a Cryptomatte pass; choose one of {list(CRYPTO_TYPES)}")
        if not isinstance(view_layer, str) or not view_layer:
            raise ValueError(f"view_layer={view_layer!r} must be a non-empty view layer name")
        self.name = name
        self.view_layer = view_layer
        self.levels = _as_int("levels", levels, MIN_LEVELS, MAX_LEVELS)
        self.ranks = ranks_for(self.levels)
        self.height = _as_int("height", height, 1)
        self.width = _as_int("width", width, 1)
        self.slots = self.ranks + EXTRA_SLOTS if slots is None else _as_int(
            "slots", slots, self.ranks)
        if isinstance(filter, str):
            filter = make(filter)
        if not isinstance(filter, Filter):
            raise ValueError(f"filter={filter!r} must be a Filter (see filters.make) or its name")
        self.filter = filter
        m = self._margin = int(math.ceil(filter.radius)) + 1
        self._shape = (self.height + 2 * m, self.width + 2 * m)
        n = self._shape[0] * self._shape[1]
        self._ids = np.zeros((self.slots, n), dtype=np.uint32)
        self._w = np.zeros((self.slots, n))
        self._wsum = _WeightSum(self._shape, 2 * m + 1)
        self._overflow = np.zeros(n, dtype=bool)
        self._manifest: Dict[str, str] = {}
        self.subpasses = 0
        self.dropped_weight = 0.0  # filter weight x coverage lost to full slots
        self.rejected_count = 0  # (pixel, rank) samples with a non-finite or negative coverage

    def __repr__(self) -> str:
        return (f"CryptomatteReconstructor({self.view_layer}.{self.name}, levels={self.levels}, "
                f"{self.height}x{self.width}, {self.filter!r}, slots={self.slots}, "
                f"subpasses={self.subpasses})")

    # -- the pass reconstructor interface ----------------------------------------------------
    def inputs(self) -> Tuple[str, ...]:
        return tuple(f"{layer}.{c}" for layer in layer_names(self.name, self.levels)
                     for c in CHANNELS)

    def add(self, planes: Mapping[str, np.ndarray], offset, region=None) -> None:
        """Add one subpass's planes (each (h, w) float32, rows top-down, over ``region`` =
        (x0, y0, x1, y1) of the frame, the whole frame by default) sampled at ``offset``."""
        x0, y0, x1, y1 = check_region(region, self.width, self.height)
        ox, oy = check_offset(offset)
        pairs = self._pairs(planes, y1 - y0, x1 - x0)
        tx, ty = (self._positive(t) for t in _taps(self.filter, (ox, oy), self._margin))
        with np.errstate(under="ignore"):
            if tx is not None and ty is not None:
                self._add(pairs, tx, ty, x0, y0, x1 - x0, y1 - y0)
        self.subpasses += 1

    def add_header(self, header: Mapping[str, object]) -> None:
        """Merge the manifest of a subpass's EXR header (Cycles writes one per kind) into ours.
        A header without our layer's attributes adds nothing; a name whose id differs from what
        an earlier subpass gave is an error (the files are not renders of one scene)."""
        prefix = f"cryptomatte/{layer_key(self.layer_name)}/"
        text = header.get(prefix + "manifest")
        if text is None:
            return
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        try:
            manifest = json.loads(text)
            ok = isinstance(manifest, dict) and all(
                isinstance(v, str) and re.fullmatch(r"[0-9a-fA-F]{8}", v) for v in manifest.values())
        except ValueError:
            ok = False
        if not ok:
            raise PassError(f"{prefix}manifest {str(text)[:80]!r} is not a JSON object of "
                             "name -> 8-hex-digit id")
        self._merge_manifest(manifest)

    def result(self, region=None) -> Dict[str, np.ndarray]:
        """``<name>NN.r/g/b/a`` -> (H, W) float32: ids (float32 bits) and coverages, R ranks
        sorted by coverage, highest first; empty ranks are id 0, coverage 0."""
        x0, y0, x1, y1 = check_region(region, self.width, self.height)
        m = self._margin
        hp, wp = self._shape
        h, w = y1 - y0, x1 - x0
        names = layer_names(self.name, self.levels)
        out = {f"{layer}.{c}": np.zeros((h, w), np.float32) for layer in names for c in CHANNELS}
        weights_all = self._w.reshape(self.slots, hp, wp)
        ids_all = self._ids.reshape(self.slots, hp, wp)
        cols = slice(m + x0, m + x1)
        for a0 in range(0, h, self._BAND_ROWS):  # bands keep the sort's temporaries small
            a1 = min(h, a0 + self._BAND_ROWS)
            rows = slice(m + y0 + a0, m + y0 + a1)
            wsum = self._wsum.total((rows.start, rows.stop, cols.start, cols.stop))
            weights, ids = weights_all[:, rows, cols], ids_all[:, rows, cols]
            # Stable: equal weights keep slot order (first come), as Cycles' sort does.
            order = np.argsort(-weights, axis=0, kind="stable")[: self.ranks]
            top_w = np.take_along_axis(weights, order, axis=0)
            top_id = np.take_along_axis(ids, order, axis=0)
            cov = np.zeros(top_w.shape)
            np.divide(top_w, wsum, out=cov, where=(wsum >= TINY_WEIGHT)[None])
            top_id[cov <= 0] = 0
            for rank in range(self.ranks):
                layer = names[rank // 2]
                id_c, cov_c = ("r", "g") if rank % 2 == 0 else ("b", "a")
                out[f"{layer}.{id_c}"][a0:a1] = top_id[rank].view(np.float32)
                out[f"{layer}.{cov_c}"][a0:a1] = cov[rank]
        return out

    def header(self) -> Dict[str, str]:
        prefix = f"cryptomatte/{layer_key(self.layer_name)}/"
        return {
            prefix + "name": self.layer_name,
            prefix + "hash": HASH_NAME,
            prefix + "conversion": CONVERSION,
            prefix + "manifest": json.dumps(self._manifest, separators=(",", ":")),
        }

    def merge(self, other: "CryptomatteReconstructor") -> None:
        """Add the partial of ``other`` (same kind, view layer, levels, size, filter, slots)."""
        if type(other) is not type(self):
            raise ValueError(f"cannot merge a {type(other).__name__} into a {type(self).__name__}")
        for attr in ("name", "view_layer", "levels", "height", "width", "filter", "slots"):
            if getattr(self, attr) != getattr(other, attr):
                raise ValueError(f"cannot merge: {attr} differs, {getattr(self, attr)!r} here and "
                                 f"{getattr(other, attr)!r} in the other reconstructor")
        everything = np.arange(self._ids.shape[1])
        for s in range(other.slots):  # slots fill in order: empties only at the end
            taken = other._w[s] > 0
            if not taken.any():
                break
            idx = everything[taken]
            self._insert(idx, other._ids[s, idx], other._w[s, idx])
        self._wsum.merge(other._wsum)
        np.logical_or(self._overflow, other._overflow, out=self._overflow)
        self._merge_manifest(other._manifest)
        self.subpasses += other.subpasses
        self.dropped_weight += other.dropped_weight
        self.rejected_count += other.rejected_count

    # -- reports -----------------------------------------------------------------------------
    @property
    def layer_name(self) -> str:
        return f"{self.view_layer}.{self.name}"

    @property
    def manifest(self) -> Dict[str, str]:
        return dict(self._manifest)

    def overflow_mask(self) -> np.ndarray:
        """(H, W) pixels whose footprint saw more distinct ids than slots (some weight lost)."""
        m = self._margin
        return self._overflow.reshape(self._shape)[m : m + self.height, m : m + self.width].copy()

    @property
    def overflow_count(self) -> int:
        return int(np.count_nonzero(self.overflow_mask()))

    def nbytes(self) -> int:
        """Bytes of state (the slots dominate: S x padded frame x 12 bytes)."""
        return int(self._ids.nbytes + self._w.nbytes + self._overflow.nbytes)

    # -- work --------------------------------------------------------------------------------
    @staticmethod
    def _positive(tap):
        """A filter's 1-D taps clipped to their non-negative part and trimmed, or None."""
        if tap is None:
            return None
        lo, w = tap
        w = np.maximum(w, 0.0)
        nz = np.flatnonzero(w)
        return None if nz.size == 0 else (lo + int(nz[0]), w[nz[0] : nz[-1] + 1])

    def _pairs(self, planes, h: int, w: int):
        """[(ids uint32 (h, w), coverage float64 (h, w))] per rank that has any coverage."""
        pairs = []
        for layer in layer_names(self.name, self.levels):
            for id_c, cov_c in (("r", "g"), ("b", "a")):
                idp, covp = (self._plane(planes, f"{layer}.{c}", h, w) for c in (id_c, cov_c))
                if not covp.any():  # most ranks past the first are empty almost everywhere
                    continue
                ids = idp.view(np.uint32)
                cov = covp.astype(np.float64)
                bad = ~(cov >= 0) | (cov == np.inf)  # NaN, negative, infinite
                if bad.any():
                    self.rejected_count += int(np.count_nonzero(bad & (ids != 0)))
                    cov[bad] = 0.0
                cov[ids == 0] = 0.0  # id 0 is Cycles' empty rank, never a name's id
                if cov.any():
                    pairs.append((ids, cov))
        return pairs

    @staticmethod
    def _plane(planes, key: str, h: int, w: int) -> np.ndarray:
        layer, c = key.rsplit(".", 1)
        a = planes.get(key)
        if a is None:
            a = planes.get(f"{layer}.{c.upper()}")
        if a is None:
            raise PassError(f"subpass planes lack {key!r} (have {sorted(planes)[:12]})")
        a = np.asarray(a)
        if a.dtype != np.float32 or a.shape != (h, w):
            raise PassError(f"plane {key!r} is {a.dtype} {a.shape}; Cryptomatte ids need the "
                             f"float32 bits Cycles wrote, shape {(h, w)}")
        return a

    # A rank whose pairs cover more than this fraction of the pixels goes through the dense
    # pass (one vectorised test against slot 0 per tap), a sparser one straight to _insert.
    _DENSE_FRACTION = 0.05

    def _add(self, pairs, tx, ty, x0: int, y0: int, width: int, height: int) -> None:
        (lo_x, hx), (lo_y, hy) = tx, ty
        m = self._margin
        hp, wp = self._shape
        for ids, cov in pairs:
            some = cov > 0
            if np.count_nonzero(some) > self._DENSE_FRACTION * some.size:
                self._add_dense(ids, cov, some, tx, ty, x0, y0)
                continue
            ys, xs = np.nonzero(some)
            nid, c = ids[ys, xs], cov[ys, xs]
            for i, vy in enumerate(hy):
                for j, vx in enumerate(hx):
                    if vy * vx > 0.0:
                        self._insert((m + y0 + lo_y + i + ys) * wp + (m + x0 + lo_x + j + xs),
                                     nid, c * (vy * vx))
        # The denominator counts every sample once, background ones (no pair) too.
        self._add_weights(tx, ty, x0, y0, width, height)

    # Target rows per band of the dense pass: keeps its temporaries to a few MB at any size.
    _BAND_ROWS = 128

    def _add_dense(self, ids, cov, some, tx, ty, x0, y0) -> None:
        """One dense rank.  A target pixel whose every tap sees the same id (inside an object)
        gets that id with the separably filtered coverage in one vectorised pass (against slot
        0, or claiming it when empty; the rest through _insert); a pixel whose taps see several
        ids (edges) takes them tap by tap through _insert."""
        (lo_x, hx), (lo_y, hy) = tx, ty
        m = self._margin
        hp, wp = self._shape
        ids0 = self._ids[0].reshape(hp, wp)
        w0 = self._w[0].reshape(hp, wp)
        h, w = ids.shape
        ny, nx = len(hy), len(hx)
        th, tw = h + ny - 1, w + nx - 1  # the block of targets the subpass reaches
        r0, c0 = m + y0 + lo_y, m + x0 + lo_x
        # Zero-padded sources: tap (i, j) of target (a, b) reads [a + ny-1 - i, b + nx-1 - j].
        src = np.zeros((h + 2 * (ny - 1), w + 2 * (nx - 1)), np.uint32)
        src[ny - 1 : ny - 1 + h, nx - 1 : nx - 1 + w] = np.where(some, ids, np.uint32(0))
        weight = np.zeros(src.shape)
        weight[ny - 1 : ny - 1 + h, nx - 1 : nx - 1 + w] = cov
        band = min(th, self._BAND_ROWS)
        # Scratch for one band (the row pass needs ny - 1 extra rows), reused band after band.
        lo, hi = np.empty((band + ny - 1, tw), np.uint32), np.empty((band + ny - 1, tw), np.uint32)
        row_w, tmp = np.empty((band + ny - 1, tw)), np.empty((band + ny - 1, tw))
        lo_b, hi_b = np.empty((band, tw), np.uint32), np.empty((band, tw), np.uint32)
        tot, uni, flag = np.empty((band, tw)), np.empty((band, tw), bool), np.empty((band, tw), bool)
        for a0 in range(0, th, band):
            a1 = min(th, a0 + band)
            n, rows = a1 - a0, slice(a0, a1 + ny - 1)
            lo_r, hi_r, rw, tp = lo[: n + ny - 1], hi[: n + ny - 1], row_w[: n + ny - 1], tmp[: n + ny - 1]
            np.copyto(lo_r, src[rows, 0:tw])
            np.copyto(hi_r, lo_r)
            np.multiply(weight[rows, 0:tw], hx[nx - 1], out=rw)
            for j in range(1, nx):
                shifted = src[rows, j : j + tw]
                np.minimum(lo_r, shifted, out=lo_r)
                np.maximum(hi_r, shifted, out=hi_r)
                np.multiply(weight[rows, j : j + tw], hx[nx - 1 - j], out=tp)
                rw += tp
            lb, hb, tt, uniform, f = lo_b[:n], hi_b[:n], tot[:n], uni[:n], flag[:n]
            np.copyto(lb, lo_r[:n])
            np.copyto(hb, hi_r[:n])
            np.multiply(rw[:n], hy[ny - 1], out=tt)
            for i in range(1, ny):
                np.minimum(lb, lo_r[i : i + n], out=lb)
                np.maximum(hb, hi_r[i : i + n], out=hb)
                np.multiply(rw[i : i + n], hy[ny - 1 - i], out=tp[:n])
                tt += tp[:n]
            np.equal(lb, hb, out=uniform)
            np.not_equal(hb, 0, out=f)
            uniform &= f
            np.greater(tt, 0.0, out=f)
            uniform &= f
            tid = ids0[r0 + a0 : r0 + a1, c0 : c0 + tw]
            twt = w0[r0 + a0 : r0 + a1, c0 : c0 + tw]
            hit = tid == hb
            hit &= uniform
            claim = twt == 0.0
            claim &= uniform
            np.add(twt, tt, out=twt, where=hit)
            np.copyto(tid, hb, where=claim)
            np.copyto(twt, tt, where=claim)
            hit |= claim
            np.logical_not(hit, out=hit)
            hit &= uniform  # uniform pixels that found neither their id nor an empty slot 0
            if hit.any():
                ra, rb = np.nonzero(hit)
                self._insert((r0 + a0 + ra) * wp + (c0 + rb), hb[hit], tt[hit])
            # Edges: every tap's (id, weight), summed per distinct id of the pixel, then inserted
            # one distinct id per pixel at a time (about two calls instead of one per tap).
            ea, eb = np.nonzero(lb != hb)
            if ea.size:
                self._insert_edges((r0 + a0 + ea) * wp + (c0 + eb), src, weight,
                                   a0 + ea + ny - 1, eb + nx - 1, hx, hy)

    def _insert_edges(self, idx, src, weight, sa, sb, hx, hy) -> None:
        """Targets ``idx`` (flat) whose tap (i, j) reads ``src``/``weight`` at
        [sa - i, sb - j]: their contributions grouped by id, then inserted."""
        taps = [(i, j, vy * vx) for i, vy in enumerate(hy) for j, vx in enumerate(hx) if vy * vx > 0]
        n, t = idx.size, len(taps)
        sid = np.empty((n, t), np.uint32)
        sw = np.empty((n, t))
        for k, (i, j, v) in enumerate(taps):
            sid[:, k] = src[sa - i, sb - j]
            np.multiply(weight[sa - i, sb - j], v, out=sw[:, k])
        order = np.argsort(sid, axis=1, kind="stable")
        sid = np.take_along_axis(sid, order, axis=1)
        sw = np.take_along_axis(sw, order, axis=1)
        start = np.ones((n, t), bool)
        np.not_equal(sid[:, 1:], sid[:, :-1], out=start[:, 1:])
        key = np.cumsum(start, axis=1) - 1 + (np.arange(n) * t)[:, None]
        gw = np.bincount(key.ravel(), weights=sw.ravel(), minlength=n * t).reshape(n, t)
        gid = np.zeros(n * t, np.uint32)
        gid[key.ravel()] = sid.ravel()
        gid = gid.reshape(n, t)
        for k in range(t):
            sel = (gid[:, k] != 0) & (gw[:, k] > 0)
            if sel.any():
                self._insert(idx[sel], gid[sel, k], gw[sel, k])

    def _insert(self, idx: np.ndarray, nid: np.ndarray, nw: np.ndarray) -> None:
        """Add weights ``nw`` of ids ``nid`` (never 0) to the slots of the distinct flat pixels
        ``idx``.  An empty slot holds id 0 (and weight 0), so an id match is a taken slot."""
        n_pix = self._ids.shape[1]
        sid = np.take(self._ids, idx, axis=1)
        match = sid == nid
        found = match.any(axis=0)
        if found.any():
            col = match.argmax(axis=0)[found]
            flat_w = self._w.reshape(-1)
            at = col * n_pix + idx[found]
            flat_w[at] += nw[found]
            if found.all():
                return
            new = ~found
            idx, nid, nw = idx[new], nid[new], nw[new]
        sw = np.take(self._w, idx, axis=1)
        empty = sw == 0
        has_empty = empty.any(axis=0)
        col = np.where(has_empty, empty.argmax(axis=0), sw.argmin(axis=0))
        lightest = np.where(has_empty, 0.0, sw[col, np.arange(col.size)])
        take = nw > lightest
        at = col[take] * n_pix + idx[take]
        self._ids.reshape(-1)[at] = nid[take]
        self._w.reshape(-1)[at] = nw[take]
        full = ~has_empty
        if full.any():
            self._overflow[idx[full]] = True
            self.dropped_weight += float(np.sum(np.where(take, lightest, nw)[full]))

    def _add_weights(self, tx, ty, x0, y0, w, h) -> None:
        m = self._margin
        (lo_x, hx), (lo_y, hy) = tx, ty
        full = (w, h) == (self.width, self.height)
        wy = _tap_sums(self._shape[0], y0 + m + lo_y, h, hy)
        wx = _tap_sums(self._shape[1], x0 + m + lo_x, w, hx)
        self._wsum.add_outer(wy, wx, full)

    def _merge_manifest(self, manifest: Mapping[str, str]) -> None:
        for key, value in manifest.items():
            value = value.lower()
            old = self._manifest.setdefault(key, value)
            if old != value:
                raise PassError(f"Cryptomatte manifest of {self.layer_name}: {key!r} is {old} in "
                                 f"one subpass and {value} in another")



def from_spec(specs, setup) -> CryptomatteReconstructor:
    """The ``passes`` registry's factory: one reconstructor for one ``PassSpec`` (one kind of
    one view layer).  Levels come from the planes (Cycles writes ceil(levels / 2) layers, so two
    per layer), the view layer from the ``cryptomatte/<key>/name`` attribute Cycles wrote
    ("ViewLayer.CryptoObject"), which also seeds the manifest."""
    (spec,) = specs
    layers = sorted({split_plane(p)[0] for p in spec.planes})
    levels = RANKS_PER_LAYER * len(layers)
    names = [v for k, v in spec.meta.items() if k.endswith("/name")]
    suffix = "." + spec.name
    if len(names) != 1 or not names[0].endswith(suffix) or len(names[0]) == len(suffix):
        raise PassError(f"pass {spec.name!r}: the subpass EXR has no (or no single) Cryptomatte "
                        f"name attribute cryptomatte/<key>/name = '<view layer>{suffix}' "
                        f"(found {names})")
    rec = CryptomatteReconstructor(spec.name, levels, setup.height, setup.width, setup.filter,
                                   view_layer=names[0][: -len(suffix)])
    if sorted(rec.inputs()) != sorted(spec.planes):
        raise PassError(f"pass {spec.name!r} has planes {sorted(spec.planes)[:8]}, expected "
                        f"{sorted(rec.inputs())[:8]} (Cycles' {len(layers)} layers of r g b a)")
    rec.add_header(spec.meta)
    return rec


# One reconstructor per kind (object, material, asset): each has its own ids, header and manifest.
register_kind(PassKind(CRYPTOMATTE, from_spec, grouped=False))
