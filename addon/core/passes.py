"""Reconstruction of a view layer's render passes across subpasses (pure NumPy, no bpy).

Every subpass that renders passes writes one multilayer EXR; ``exr_io.read_planes`` gives its
planes by full name (``"ViewLayer.Depth.Z"``), the job strips the view layer and hands the rest
(``"Depth.Z"``) to a ``PassSet``, which routes each pass to the reconstructor of its kind.
Combined itself stays in the job's own ``reconstruct.Accumulator`` (so that a render without
passes is exactly what it was before passes existed); everything else is here.

The rule per pass (``RULES`` by Blender pass name; light groups ``Combined_<group>`` and shader
AOVs are colour; ``kind_of`` decides)::

    kind      filter                        negative policy  passes
    colour    the chosen filter, the same   the user's       Diffuse/Glossy/Transmission
              weights as Combined                            Direct/Indirect/Color, Volume
                                                             Direct/Indirect, Emission,
                                                             Environment, Ambient Occlusion,
                                                             Shadow Catcher, Noisy Image,
                                                             Noisy Shadow Catcher, Denoising
                                                             (Specular) Albedo, light groups,
                                                             AOVs
    linear    the chosen filter             keep             the A channel of colour passes
                                                             (AOV colour, Noisy Image), Denoising
                                                             Normal
    normal    the chosen filter, then       keep             Normal
              renormalised to unit length
    positive  the chosen filter's positive  keep             Mist, Denoising Roughness
              part (max(f, 0))
    sample0   Cycles' sample 0, i.e. the    none             Depth, Position, Object Index,
              subpass that renders it                        Material Index
    nearest   the sample nearest the pixel  none             UV, Vector, Denoising Depth
              centre
    cryptomatte  the reconstructor registered for it (``register_kind``), else refused

Why (and how that differs from Cycles' own film, Blender 5.0 ``kernel/film``; "filtered" there
means: accumulated over all of a pixel's samples, which Cycles scatters by importance-sampling its
pixel filter, then divided by the sample count):

* colour: linear radiance, reconstructed exactly like Combined (one weight computation and one
  accumulation over all colour channels of all colour passes together).  Cycles filters them
  with its pixel filter like Combined.  Diffuse, Glossy and Transmission Direct/Indirect are
  stored by Cycles as light *divided by* their Color pass, both filtered first (Blender's
  convention: Color x (Direct + Indirect) is the contribution; ``film_get_pass_pixel_divide_even_
  color``), i.e. a ratio of filtered sums.  We do the same: each subpass's Direct x Color is
  filtered, and divided by the filtered Color at the end (0 where that is 0, as Cycles).  Filtering
  the ratio instead measured 2.8 % low against Cycles' Blackman-Harris render in the Diffuse
  Direct mean of the test scene (32x24, 256 spp).  The job renders the Color pass for this even
  when the user did not enable it, and leaves it out of the output then.
* Normal: Cycles filters it and does not renormalise (edge pixels come out shorter than 1); we
  filter and renormalise, so every covered pixel is a unit normal (what relighting tools expect);
  a pixel whose filtered normal is zero (no surface, or exactly opposite normals) stays 0.
  Denoising Normal is left as Cycles has it (filtered, not renormalised): OIDN wants it so.
* Mist: Cycles filters it (non-negative weights: its filters are).  A negative lobe would put a
  pixel's mist outside [0, 1], so it takes the positive part of the chosen filter; with a
  non-negative filter that is the chosen filter.
* Depth, Position, Object/Material Index: Cycles writes them at sample 0 only (the absolute sample
  index, ``film_write_data_passes``: ``sample == 0``), and does not divide them by the sample
  count; sample 0 sits at the exact pixel centre.  Subpass k renders Cycles' samples k*N to
  k*N + N - 1 (sample subsets), so only subpass 0 has these passes at all (measured, Blender
  5.0.1: the others hold 0, Depth 1e10, everywhere).  We therefore take subpass 0's values: one
  point sample per pixel, at subpass 0's offset instead of the pixel centre, which is where ours
  differs from Cycles (a different side of an edge in the pixels an edge crosses between the two
  positions).  Both never mix two surfaces: averaging an index is meaningless, averaging depth
  or position across an edge gives a point on no surface.
* UV, Vector, Denoising Depth: Cycles writes them every sample and filters them; we take the
  sample nearest the pixel centre over all subpasses (in camera-shift mode the subpass whose
  offset is nearest (0.5, 0.5), within 0.5/sqrt(K) px of the centre for a well-spread pattern): a
  filtered UV across a seam or a filtered motion vector across an edge belongs to neither side.
  At edges ours is therefore one side's value where Cycles' is a mix.

Ties in "nearest" (a 2x2 grid has four offsets equally far from the centre) go to the smallest
(distance, oy, ox), so the result does not depend on the order subpasses arrive in, and
``merge`` of farm partials equals a serial run bit for bit.

The interface (``PassReconstructor``) is the contract of notes/CONTRACT_PASSES.md, refined: a
reconstructor may stand for several passes of one kind (``name`` is then the kind, ``inputs``
lists all its planes), because one accumulation over all colour channels is cheaper than one per
pass.  A kind registers a factory with ``register_kind``: ``factory(specs, setup)`` for the list
of ``PassSpec`` of that kind (one call per spec where ``grouped`` is False) returns one
``PassReconstructor``; ``setup`` is a ``PassSetup`` (size, filter, negative policy).  Two
optional hooks beyond the contract: a reconstructor with ``wants_first_sample = True`` gets
``add(planes, offset, first_sample=...)`` (True for the subpass that renders Cycles' sample 0),
and one with ``add_header(header)`` sees every subpass's EXR header (Cryptomatte's manifests).
The job calls ``PassSet.add``/``add_header``/``result``/``header``; partial sums merge with
``PassSet.merge`` (pickle-exact), although the farm paths refuse passes for now.
"""
from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .filters import Filter
from .reconstruct import Accumulator

# -- pass kinds ------------------------------------------------------------------------------
COLOUR, LINEAR, NORMAL, POSITIVE, NEAREST, SAMPLE0, CRYPTOMATTE = (
    "colour", "linear", "normal", "positive", "nearest", "sample0", "cryptomatte")

_COLOUR_NAMES = tuple(f"{a} {b}" for a in ("Diffuse", "Glossy", "Transmission")
                      for b in ("Direct", "Indirect", "Color")) + (
    "Volume Direct", "Volume Indirect", "Emission", "Environment", "Ambient Occlusion",
    "Shadow Catcher", "Noisy Image", "Noisy Shadow Catcher", "Denoising Albedo",
    "Denoising Specular Albedo",  # Blender 5.2's Denoising Data
)
RULES: Dict[str, str] = {
    **{n: COLOUR for n in _COLOUR_NAMES},
    "Denoising Normal": LINEAR,
    "Normal": NORMAL,
    "Mist": POSITIVE,
    "Denoising Roughness": POSITIVE,  # Blender 5.2's Denoising Data: a roughness in [0, 1]
    "Depth": SAMPLE0, "Position": SAMPLE0, "Object Index": SAMPLE0, "Material Index": SAMPLE0,
    "UV": NEAREST, "Vector": NEAREST, "Denoising Depth": NEAREST,
}
# Blender 4.2 and 4.5 name passes in EXRs by their short RE_PASSNAME_* codes; Blender 5.0+
# by the names above.  Both map to one rule, and the output keeps the name Cycles wrote.
ALIASES = {
    "AO": "Ambient Occlusion", "Emit": "Emission", "Env": "Environment",
    "IndexOB": "Object Index", "IndexMA": "Material Index",
    "VolumeDir": "Volume Direct", "VolumeInd": "Volume Indirect",
    **{f"{short}{b[:3]}": f"{long} {b}" for short, long in (("Diff", "Diffuse"), ("Gloss", "Glossy"),
                                                          ("Trans", "Transmission"))
       for b in ("Direct", "Indirect", "Color")},
}
RULES.update({short: RULES[long] for short, long in ALIASES.items()})


SWITCH_NAMES = {
    "use_pass_z": "Depth", "use_pass_vector": "Vector", "use_pass_position": "Position",
    "use_pass_normal": "Normal", "use_pass_uv": "UV", "use_pass_mist": "Mist",
    "use_pass_object_index": "Object Index", "use_pass_material_index": "Material Index",
    "use_pass_ambient_occlusion": "Ambient Occlusion", "use_pass_emit": "Emission",
    "use_pass_environment": "Environment",
    **{f"use_pass_{a}_{b}": f"{a.title()} {b.title()}" for a in ("diffuse", "glossy", "transmission")
       for b in ("direct", "indirect", "color")},
    "use_pass_cryptomatte_object": "CryptoObject", "use_pass_cryptomatte_material": "CryptoMaterial",
    "use_pass_cryptomatte_asset": "CryptoAsset", "use_pass_grease_pencil": "Grease Pencil",
    "use_pass_volume_direct": "Volume Direct", "use_pass_volume_indirect": "Volume Indirect",
    "use_pass_shadow_catcher": "Shadow Catcher", "denoising_store_passes": "Denoising Data",
    "pass_debug_sample_count": "Debug Sample Count", "pass_render_time": "Render Time",
}
# What ``--passes`` turns on, by the names above in any case, spaces or hyphens ("depth",
# "diffuse-direct"); Cryptomatte has ``--cryptomatte``, and the rest are no image passes.
USER_PASSES = {name: attr for attr, name in SWITCH_NAMES.items()
               if not name.startswith("Crypto") and name not in ("Grease Pencil", "Debug Sample Count", "Render Time")}
CRYPTO_KINDS = {"object": "use_pass_cryptomatte_object", "material": "use_pass_cryptomatte_material",
                "asset": "use_pass_cryptomatte_asset"}


def _key(name: str) -> str:
    return " ".join(name.replace("-", " ").replace("_", " ").lower().split())


def parse_pass_names(text: str, flag: str = "--passes") -> List[str]:
    """``--passes depth,normal`` -> the view-layer switches to turn on, in the order given;
    ValueError naming an unknown pass and listing the choices."""
    table = {_key(n): a for n, a in USER_PASSES.items()}
    table.update({"z": "use_pass_z", "emit": "use_pass_emit", "ao": "use_pass_ambient_occlusion"})
    return _parse(text, table, flag, sorted(USER_PASSES))


def parse_crypto_kinds(text: str, flag: str = "--cryptomatte") -> List[str]:
    """``--cryptomatte object,material`` -> the Cryptomatte switches to turn on."""
    return _parse(text, CRYPTO_KINDS, flag, list(CRYPTO_KINDS))


def _parse(text: str, table: Dict[str, str], flag: str, names: List[str]) -> List[str]:
    out = []
    items = [t.strip() for t in (text or "").split(",") if t.strip()]
    if not items:
        raise ValueError(f"{flag} {text!r} names no pass; choose from {', '.join(names)}")
    for item in items:
        attr = table.get(_key(item))
        if attr is None:
            raise ValueError(f"{flag}: {item!r} is not a pass; choose from {', '.join(names)}")
        if attr not in out:
            out.append(attr)
    return out


def division_helpers(switches: Sequence[str]) -> List[str]:
    """The switches a frame renders besides the user's ``switches``: the Color pass of every
    enabled Direct/Indirect light pass, which Cycles divides by it (the colour rule here does the
    same).  Rendered and used, never written."""
    out = []
    for family in ("diffuse", "glossy", "transmission"):
        light = any(f"use_pass_{family}_{b}" in switches for b in ("direct", "indirect"))
        colour = f"use_pass_{family}_color"
        if light and colour not in switches:
            out.append(colour)
    return out


def canonical(pass_name: str) -> str:
    """Blender 5's name of a pass ("DiffDir" -> "Diffuse Direct"); others unchanged."""
    return ALIASES.get(pass_name, pass_name)
# The channels a colour pass filters as colour; any other channel of it (A) is "linear".
COLOUR_CHANNELS = ("R", "G", "B", "X")
CRYPTO_PREFIXES = ("CryptoObject", "CryptoMaterial", "CryptoAsset")


class PassError(ValueError):
    """A pass that cannot be reconstructed (unknown, or its kind has no reconstructor here)."""


@dataclass(frozen=True)
class PassSpec:
    """One Blender pass as it appears in a subpass EXR (view layer stripped).

    ``name``: "Depth", "Combined_key" (light group), "CryptoObject" (all its levels);
    ``planes``: its "<pass>.<channel>" planes ("Depth.Z"; "CryptoObject00.r" ... for Cryptomatte);
    ``kind``: one of the registered kinds; ``meta``: extra facts for the reconstructor (for
    Cryptomatte the subpass EXR's ``cryptomatte/<hash>/...`` header entries of this pass)."""

    name: str
    planes: Tuple[str, ...]
    kind: str
    meta: Mapping[str, str] = field(default_factory=dict)


def kind_of(pass_name: str, aovs: Sequence[str] = (), lightgroups: Sequence[str] = ()) -> Optional[str]:
    """The kind of Blender pass ``pass_name``, None when it has no rule (then it is refused).

    ``aovs`` and ``lightgroups``: the view layer's shader AOV and light group names (their passes
    are named by the user)."""
    if pass_name in aovs:
        return COLOUR
    if pass_name.startswith("Combined_") and pass_name[len("Combined_"):] in lightgroups:
        return COLOUR
    for prefix in CRYPTO_PREFIXES:
        if pass_name == prefix:
            return CRYPTOMATTE
    return RULES.get(pass_name)


def split_plane(plane: str) -> Tuple[str, str]:
    """"Depth.Z" -> ("Depth", "Z"); a Cryptomatte level "CryptoObject00.r" -> ("CryptoObject", ..).
    The pass is everything before the last dot (AOV names may contain dots)."""
    pass_name, _, channel = plane.rpartition(".")
    if not pass_name:
        raise PassError(f"plane {plane!r} is not named <pass>.<channel>")
    return pass_name, channel


def crypto_pass(pass_name: str) -> Optional[str]:
    """"CryptoObject00" -> "CryptoObject"; None for other passes."""
    for prefix in CRYPTO_PREFIXES:
        rest = pass_name[len(prefix):]
        if pass_name.startswith(prefix) and len(rest) == 2 and rest.isdigit():
            return prefix
    return None


def specs_from_planes(planes: Sequence[str], aovs: Sequence[str] = (), lightgroups: Sequence[str] = (),
                      header: Optional[Mapping[str, object]] = None, layer: str = "") -> List[PassSpec]:
    """The ``PassSpec`` list of a subpass's planes (view layer stripped), Combined excluded.

    PassError names every pass without a rule.  ``header`` (the subpass EXR's) gives Cryptomatte
    passes their ``cryptomatte/<hash>/*`` entries (those whose name is ``<layer>.<pass>``)."""
    grouped: Dict[str, List[str]] = {}
    for plane in planes:
        pass_name, _ = split_plane(plane)
        if pass_name == "Combined":
            continue
        grouped.setdefault(crypto_pass(pass_name) or pass_name, []).append(plane)
    specs, unknown = [], []
    for name in sorted(grouped):
        kind = kind_of(name, aovs, lightgroups)
        if kind is None:
            unknown.append(name)
            continue
        meta = {}
        if kind == CRYPTOMATTE and header:
            meta = _crypto_meta(header, f"{layer}.{name}" if layer else name)
        specs.append(PassSpec(name, tuple(sorted(grouped[name])), kind, meta))
    if unknown:
        raise PassError(f"no reconstruction rule for pass(es) {unknown}; known: {sorted(RULES)}, "
                        f"light groups, shader AOVs and Cryptomatte")
    return specs


def _crypto_meta(header: Mapping[str, object], full_name: str) -> Dict[str, str]:
    out: Dict[str, str] = {}
    for key, value in header.items():
        if isinstance(key, str) and key.startswith("cryptomatte/") and key.endswith("/name") \
                and value == full_name:
            prefix = key[: -len("name")]
            out.update({k: str(v) for k, v in header.items() if isinstance(k, str) and k.startswith(prefix)})
    return out


# -- the interface ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PassSetup:
    """What every reconstructor of one frame shares: the accumulator's rect and the filter."""

    height: int
    width: int
    filter: Filter
    negative: str = "keep"


class PassReconstructor(abc.ABC):
    """Reconstructs one Blender render pass (or several of one kind) across subpasses."""

    name: str = ""

    @abc.abstractmethod
    def inputs(self) -> Sequence[str]:
        """The "<pass>.<channel>" planes it reads from each subpass (view layer stripped)."""

    @abc.abstractmethod
    def add(self, planes: Mapping[str, np.ndarray], offset: Tuple[float, float], region=None) -> None:
        """One subpass: each plane (h, w) float32, rows top-down, over the accumulator's rect, or
        over ``region`` of it (a subpass moved by whole pixels, ``core/placement.py``);
        ``offset`` the subpass's subpixel offset in pixels, as ``Accumulator.add`` takes it."""

    @abc.abstractmethod
    def result(self) -> Dict[str, np.ndarray]:
        """"<pass>.<channel>" -> (h, w) float32 over the accumulator's rect."""

    def header(self) -> Dict[str, str]:
        """Extra EXR header string attributes (Cryptomatte metadata)."""
        return {}

    @abc.abstractmethod
    def merge(self, other: "PassReconstructor") -> None:
        """Add the partial state of ``other`` (the same setup, other subpasses)."""

    def __repr__(self):
        return f"{type(self).__name__}({self.name!r}, {len(self.inputs())} planes)"


def _stack(planes: Mapping[str, np.ndarray], names: Sequence[str]) -> np.ndarray:
    """(h, w, C) of the named planes: a channels-last view of a (C, h, w) stack.  Stacking along
    the first axis copies whole planes; interleaving them (axis=-1) took a third of the time of
    adding 20 planes (1920x1080 halved, Mitchell), and the accumulator reads rows in chunks anyway."""
    missing = [n for n in names if n not in planes]
    if missing:
        raise PassError(f"subpass lacks plane(s) {missing[:6]}")
    return np.stack([np.asarray(planes[n], dtype=np.float32) for n in names]).transpose(1, 2, 0)


class FilteredPasses(PassReconstructor):
    """Planes filtered together by one ``Accumulator`` (one weight computation for all)."""

    def __init__(self, name: str, planes: Sequence[str], setup: PassSetup, filter: Filter,
                 negative: str, renormalise: Sequence[Sequence[str]] = (),
                 ratios: Sequence[Tuple[str, str]] = ()):
        self.name = name
        self._planes = tuple(planes)
        self.setup = setup
        self.accumulator = Accumulator(setup.height, setup.width, len(self._planes), filter,
                                       negative=negative)
        # Groups of planes (a Normal's X, Y, Z) scaled to unit length after filtering.
        index = {p: i for i, p in enumerate(self._planes)}
        self._unit = [tuple(index[p] for p in group) for group in renormalise]
        # (numerator, denominator) planes: numerator x denominator is filtered, then divided by
        # the filtered denominator (Cycles' Direct/Indirect light over Color).
        self._ratios = [(index[a], index[b]) for a, b in ratios]

    def inputs(self) -> Sequence[str]:
        return self._planes

    def add(self, planes, offset, region=None) -> None:
        if self._ratios:
            planes = dict(planes)
            for a, b in self._ratios:
                pa, pb = self._planes[a], self._planes[b]
                planes[pa] = np.asarray(planes[pa], np.float32) * np.asarray(planes[pb], np.float32)
        self.accumulator.add(_stack(planes, self._planes), tuple(offset), region)

    def result(self) -> Dict[str, np.ndarray]:
        out = self.accumulator.result(np.float64)
        for a, b in self._ratios:
            den = out[..., b]
            out[..., a] = np.where(den != 0, out[..., a] / np.where(den != 0, den, 1.0), 0.0)
        for group in self._unit:
            v = out[..., list(group)]
            norm = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
            out[..., list(group)] = np.where(norm > 0, v / np.where(norm > 0, norm, 1.0), 0.0)
        out = out.astype(np.float32)
        return {p: np.ascontiguousarray(out[..., i]) for i, p in enumerate(self._planes)}

    def merge(self, other) -> None:
        if type(other) is not type(self) or other._planes != self._planes:
            raise ValueError(f"cannot merge {other!r} into {self!r}")
        self.accumulator.merge(other.accumulator)


class NearestSample(PassReconstructor):
    """Per pixel, the value of the sample nearest the pixel centre over all subpasses.

    In camera-shift mode subpass pixel q was sampled at q + offset, and the own pixel's sample is
    always at least as near p's centre as a neighbour's (|o - 0.5| <= 0.5 <= |o + d - 0.5| for
    d = +-1), so the nearest sample is the own pixel's in the subpass whose offset is nearest
    (0.5, 0.5).  Kept per pixel anyway: (distance, oy, ox) of the best so far, so that adds over
    regions and merges in any order give the same answer."""

    def __init__(self, name: str, planes: Sequence[str], setup: PassSetup):
        self.name = name
        self._planes = tuple(planes)
        self.setup = setup
        h, w = setup.height, setup.width
        self._key = np.full((3, h, w), np.inf)  # distance, oy, ox of the sample kept
        self._value = np.zeros((len(self._planes), h, w), np.float32)
        self.subpasses = 0

    def inputs(self) -> Sequence[str]:
        return self._planes

    def add(self, planes, offset, region=None) -> None:
        ox, oy = (float(v) for v in offset)
        x0, y0, x1, y1 = region or (0, 0, self.setup.width, self.setup.height)
        key = (math.hypot(ox - 0.5, oy - 0.5), oy, ox)
        cur = self._key[:, y0:y1, x0:x1]
        better = _lex_less(key, cur)
        if better.any():
            for i, p in enumerate(self._planes):
                if p not in planes:
                    raise PassError(f"subpass lacks plane {p!r}")
                np.copyto(self._value[i, y0:y1, x0:x1], np.asarray(planes[p], np.float32), where=better)
            for i, k in enumerate(key):
                np.copyto(cur[i], k, where=better)
        self.subpasses += 1

    def result(self) -> Dict[str, np.ndarray]:
        return {p: self._value[i].copy() for i, p in enumerate(self._planes)}

    def merge(self, other) -> None:
        if type(other) is not type(self) or other._planes != self._planes:
            raise ValueError(f"cannot merge {other!r} into {self!r}")
        better = _lex_less(other._key, self._key)
        np.copyto(self._value, other._value, where=better[None])
        np.copyto(self._key, other._key, where=better[None])
        self.subpasses += other.subpasses


class FirstSample(PassReconstructor):
    """The planes of the subpass that renders Cycles' sample 0 (``add(..., first_sample=True)``),
    for the passes Cycles writes at sample 0 only (see the module docstring)."""

    wants_first_sample = True

    def __init__(self, name: str, planes: Sequence[str], setup: PassSetup):
        self.name = name
        self._planes = tuple(planes)
        self.setup = setup
        self._value: Optional[np.ndarray] = None

    def inputs(self) -> Sequence[str]:
        return self._planes

    def add(self, planes, offset, first_sample: bool = False, region=None) -> None:
        if first_sample:
            if region is not None:  # core/placement.py never moves subpass 0
                raise PassError(f"subpass 0 is moved to {region}: the first-sample passes need it where rendered")
            self._value = _stack(planes, self._planes)

    def result(self) -> Dict[str, np.ndarray]:
        if self._value is None:
            raise PassError(f"passes {sorted({split_plane(p)[0] for p in self._planes})} come from "
                            f"Cycles' sample 0, i.e. subpass 0, which was not added")
        return {p: np.ascontiguousarray(self._value[..., i]) for i, p in enumerate(self._planes)}

    def merge(self, other) -> None:
        if type(other) is not type(self) or other._planes != self._planes:
            raise ValueError(f"cannot merge {other!r} into {self!r}")
        if other._value is not None:
            if self._value is not None:
                raise ValueError("cannot merge: both partials hold Cycles' sample 0")
            self._value = other._value.copy()


def _lex_less(a, b: np.ndarray) -> np.ndarray:
    """Where (a0, a1, a2) < (b0, b1, b2) lexicographically; ``a`` scalars or arrays like ``b[i]``."""
    less = a[0] < b[0]
    tie = a[0] == b[0]
    less |= tie & (a[1] < b[1])
    tie &= a[1] == b[1]
    less |= tie & (a[2] < b[2])
    return less


class PositivePart(Filter):
    """max(g, 0) of another filter: the non-negative filter of Mist and Position."""

    name = "positive-part"
    label = "Positive part"

    def __init__(self, base: Filter):  # noqa: D107 - no parameters of its own
        self.base = base
        self.params = {}
        self.radius = base.radius
        self.negative_lobes = False

    def _g(self, x):
        return np.maximum(self.base._g(x), 0.0)

    def _inside(self, x):
        return self.base._inside(x)

    def to_dict(self):
        return {"name": self.name, "radius": self.radius, "params": {}, "base": self.base.to_dict()}

    def __repr__(self):
        return f"PositivePart({self.base!r})"

    def __eq__(self, other):
        return isinstance(other, Filter) and self.to_dict() == other.to_dict()

    def __hash__(self):
        return hash(("positive-part", hash(self.base)))


def non_negative(filter_: Filter) -> Filter:
    """``filter_`` itself when it has no negative lobes, else its positive part."""
    return PositivePart(filter_) if filter_.negative_lobes else filter_


# -- the registry ----------------------------------------------------------------------------
Factory = Callable[[List[PassSpec], PassSetup], PassReconstructor]


@dataclass(frozen=True)
class PassKind:
    name: str
    factory: Optional[Factory]  # None: known but not reconstructed here (the message says why)
    grouped: bool = True  # one reconstructor for all specs of the kind (else one per spec)
    missing: str = ""


# Light passes that Cycles divides by a Color pass (see the module docstring).
DIVIDED_BY = {f"{a} {b}": f"{a} Color" for a in ("Diffuse", "Glossy", "Transmission")
              for b in ("Direct", "Indirect")}


def _colour(specs, setup):
    planes = [p for s in specs for p in s.planes if split_plane(p)[1] in COLOUR_CHANNELS]
    present = set(planes)
    ratios = []
    names = {canonical(split_plane(p)[0]): split_plane(p)[0] for p in planes}  # as Cycles wrote them
    for p in planes:
        pass_name, channel = split_plane(p)
        colour = DIVIDED_BY.get(canonical(pass_name))
        if colour is not None:
            colour = names.get(colour, colour)
            if f"{colour}.{channel}" not in present:
                raise PassError(f"pass {pass_name!r} needs its {colour!r} pass in the subpass "
                                f"(Cycles divides it by that): plane {colour}.{channel} is missing")
            ratios.append((p, f"{colour}.{channel}"))
    return FilteredPasses(COLOUR, planes, setup, setup.filter, setup.negative, ratios=ratios)


def _linear(specs, setup):
    return FilteredPasses(LINEAR, [p for s in specs for p in s.planes], setup, setup.filter, "keep")


def _normal(specs, setup):
    return FilteredPasses(NORMAL, [p for s in specs for p in s.planes], setup, setup.filter, "keep",
                          renormalise=[s.planes for s in specs])


def _positive(specs, setup):
    return FilteredPasses(POSITIVE, [p for s in specs for p in s.planes], setup,
                          non_negative(setup.filter), "keep")


def _nearest(specs, setup):
    return NearestSample(NEAREST, [p for s in specs for p in s.planes], setup)


def _sample0(specs, setup):
    return FirstSample(SAMPLE0, [p for s in specs for p in s.planes], setup)


KINDS: Dict[str, PassKind] = {
    COLOUR: PassKind(COLOUR, _colour),
    LINEAR: PassKind(LINEAR, _linear),
    NORMAL: PassKind(NORMAL, _normal),
    POSITIVE: PassKind(POSITIVE, _positive),
    NEAREST: PassKind(NEAREST, _nearest),
    SAMPLE0: PassKind(SAMPLE0, _sample0),
    CRYPTOMATTE: PassKind(CRYPTOMATTE, None, grouped=False,
                          missing="Cryptomatte is not reconstructed in this version; switch the "
                                  "Cryptomatte passes off (View Layer Properties > Passes > Cryptomatte)"),
}


def register_kind(kind: PassKind) -> None:
    """Install (or replace) the reconstructor factory of a kind; core/cryptomatte.py registers
    ``cryptomatte`` when it is imported."""
    KINDS[kind.name] = kind


def _load_optional_kinds() -> None:
    """Import the modules that register kinds of their own (absent ones are simply not there)."""
    import importlib

    try:
        importlib.import_module(f"{__package__}.cryptomatte")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__package__}.cryptomatte":
            raise


def missing_reason(kind: str) -> Optional[str]:
    """Why passes of ``kind`` cannot be reconstructed, None when they can."""
    _load_optional_kinds()
    k = KINDS.get(kind)
    if k is None:
        return f"no reconstructor for pass kind {kind!r}"
    return None if k.factory is not None else k.missing


def colour_split(spec: PassSpec) -> Tuple[Tuple[str, ...], Tuple[str, ...]]:
    """(colour planes, other planes) of a colour pass: its A channel is filtered as linear."""
    colour = tuple(p for p in spec.planes if split_plane(p)[1] in COLOUR_CHANNELS)
    return colour, tuple(p for p in spec.planes if p not in colour)


class PassSet:
    """Every pass of a frame but Combined, routed to one reconstructor per kind (see the module
    docstring); the job's single object for passes: ``add`` per subpass, ``result`` at the end."""

    def __init__(self, specs: Sequence[PassSpec], setup: PassSetup):
        _load_optional_kinds()
        self.specs = list(specs)
        self.setup = setup
        by_kind: Dict[str, List[PassSpec]] = {}
        for spec in self.specs:
            if spec.kind == COLOUR:
                colour, other = colour_split(spec)
                if other:  # an AOV colour's A is no colour: no negative policy, no compression
                    by_kind.setdefault(LINEAR, []).append(PassSpec(spec.name, other, LINEAR))
                if not colour:
                    continue
            by_kind.setdefault(spec.kind, []).append(spec)
        refused = [(s.name, missing_reason(k)) for k, ss in by_kind.items() if missing_reason(k) for s in ss]
        if refused:
            raise PassError("; ".join(f"pass {n!r} cannot be reconstructed: {why}" for n, why in refused))
        self.reconstructors: List[PassReconstructor] = []
        for kind in sorted(by_kind):
            k = KINDS[kind]
            groups = [by_kind[kind]] if k.grouped else [[s] for s in by_kind[kind]]
            for group in groups:
                self.reconstructors.append(k.factory(group, setup))
        self.subpasses = 0

    def __repr__(self):
        return f"PassSet({[s.name for s in self.specs]}, subpasses={self.subpasses})"

    def inputs(self) -> List[str]:
        return [p for r in self.reconstructors for p in r.inputs()]

    def add(self, planes: Mapping[str, np.ndarray], offset, first_sample: bool = False, region=None) -> None:
        """One subpass; ``first_sample``: it renders Cycles' sample 0 (subpass 0); ``region``:
        where its planes land (None: the whole rectangle)."""
        for r in self.reconstructors:
            if getattr(r, "wants_first_sample", False):
                r.add(planes, offset, first_sample=first_sample, region=region)
            else:
                r.add(planes, offset, region)
        self.subpasses += 1

    def add_header(self, header: Mapping[str, object]) -> None:
        """One subpass's EXR header, for the reconstructors that read it (Cryptomatte merges the
        manifests Cycles wrote; an object may first appear in a later subpass)."""
        for r in self.reconstructors:
            if hasattr(r, "add_header"):
                r.add_header(header)

    def result(self) -> Dict[str, np.ndarray]:
        out: Dict[str, np.ndarray] = {}
        for r in self.reconstructors:
            out.update(r.result())
        return out

    def header(self) -> Dict[str, str]:
        out: Dict[str, str] = {}
        for r in self.reconstructors:
            out.update(r.header())
        return out

    def merge(self, other: "PassSet") -> None:
        if [s.name for s in other.specs] != [s.name for s in self.specs]:
            raise ValueError(f"cannot merge {other!r} into {self!r}: different passes")
        for mine, theirs in zip(self.reconstructors, other.reconstructors):
            mine.merge(theirs)
        self.subpasses += other.subpasses
