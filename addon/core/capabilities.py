"""What combines with what: the render modes' features in one table, and the pairs that do not mix.

Every refusal of a mode or a combination comes from here, in the same words on the command line
(with the flag) and in the panel (with its label), like the filter and pattern registries give
their flags and enums.  A new feature is one ``Feature`` row (and its ``CONFLICTS``); a new mode
names the features it has in ``MODES``.  Pure; no bpy.  For example ``refusal("atlas",
["denoise"])`` is "mode 'atlas' has no denoising (--denoise): the per-pixel modes ...; use mode
'shift'", and the panel shows its first clause with the panel's label.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Iterable, Optional, Tuple


class CapabilityError(ValueError):
    """A mode or a combination of features that cannot render together; the message says why."""


@dataclass(frozen=True)
class Feature:
    name: str
    what: str  # the noun phrase of every message ("denoising", "adaptive subpasses")
    flag: str  # the command line's flag
    panel: str  # the panel's label


FEATURES: Dict[str, Feature] = {f.name: f for f in (
    Feature("adaptive", "adaptive subpasses", "--adaptive", "Adaptive"),
    Feature("denoise", "denoising", "--denoise", "Denoise"),
    Feature("passes", "render passes", "--passes/--cryptomatte", "View Layer passes"),
    Feature("cache", "subpass cache", "--cache", "Use Cache"),
    Feature("refilter", "re-filtering", "--refilter", "Re-filter"),
    Feature("noise_probe", "noise probe", "--noise-probe", "Noise Probe"),
    Feature("partial", "farm partial render", "--partial", "--partial"),
    Feature("farm", "Dask farm", "--dask/--workers", "--dask"),
    Feature("error", "error estimate", "--error-pass", "Error Pass"),
    Feature("support", "per-pixel support", "--support auto", "Support"),
)}

# The features of each mode, and why a mode lacks the others.
PER_PIXEL_WHY = ("the per-pixel modes render offset slots through the OSL camera, not camera-shift subpasses, "
                 "and reconstruct the Combined pass only")
MODES: Dict[str, Tuple[Tuple[str, ...], str]] = {
    "shift": (tuple(FEATURES), ""),
    "camera": ((), PER_PIXEL_WHY),
    "atlas": ((), PER_PIXEL_WHY),
    "mapped": ((), PER_PIXEL_WHY),
}
# What one step of a mode's progress counts: a subpass, or a Cycles render of per-pixel slots
# (one slot in camera, G in atlas, all of them in mapped).
STEP_UNITS = {"shift": "Subpass", "camera": "Render", "atlas": "Render", "mapped": "Render"}


@dataclass(frozen=True)
class Conflict:
    a: str
    b: str
    why: str
    instead: str


CONFLICTS = (
    Conflict("adaptive", "denoise", "adaptive tiles do not reconstruct the Denoising Albedo and Normal passes the "
             "denoiser needs", "denoise a uniform render (without --adaptive)"),
    Conflict("adaptive", "passes", "adaptive tiles reconstruct the Combined pass only",
             "render uniform subpasses (without --adaptive)"),
    Conflict("adaptive", "partial", "adaptive tiles do not split into independent subpass sums",
             "render the adaptive frame whole"),
    Conflict("adaptive", "farm", "the farm hands out whole subpasses, not adaptive tiles", "render on one machine"),
    Conflict("passes", "partial", "a partial holds the Combined sums only", "render the frame whole (without --partial)"),
    Conflict("passes", "farm", "the farm's tasks send back the Combined pass only", "render on one machine"),
    Conflict("denoise", "farm", "the farm's tasks do not carry the Denoising Data passes", "render on one machine"),
    Conflict("denoise", "partial", "a partial has no image (scripts/merge.py writes it)",
             "denoise the merged frame's render"),
    Conflict("cache", "farm", "the Dask workers keep no shared subpass cache", "render without --dask/--workers"),
    Conflict("refilter", "farm", "re-filtering renders nothing, so it needs no farm", "drop --dask/--workers"),
    Conflict("partial", "farm", "a Dask farm splits the frame itself", "use one or the other"),
    Conflict("error", "denoise", "the estimate is of the filtered image, not of the denoiser's output",
             "drop --denoise, or the error estimate"),
    # The Error pass and the per-pixel support both need the two halves of the subpasses.
    *(c for feature, uniform in (("error", "estimate the error of"), ("support", "choose supports for")) for c in (
        Conflict(feature, "adaptive", "adaptive tiles give pixels different numbers of subpasses, and their halves "
                 "no longer match", f"{uniform} a uniform render (without --adaptive)"),
        Conflict(feature, "partial", "a partial holds the sums of the whole subpasses, not of their two halves",
                 "render the frame whole (without --partial), or re-filter its cache"),
        Conflict(feature, "farm", "the farm sends back the sums of all subpasses, not of their two halves",
                 "render on one machine"))),
)
_CONFLICTS = {frozenset((c.a, c.b)): c for c in CONFLICTS}


def feature(name: str) -> Feature:
    try:
        return FEATURES[name]
    except KeyError:
        raise CapabilityError(f"{name!r} is not a feature; one of {sorted(FEATURES)}") from None


def _mode(mode: str) -> Tuple[Tuple[str, ...], str]:
    try:
        return MODES[mode]
    except KeyError:
        raise CapabilityError(f"{mode!r} is not a render mode; choose one of {list(MODES)}") from None


def _named(f: Feature, panel: bool) -> str:
    return f"{f.what} ({f.panel})" if panel else f"{f.what} ({f.flag})"


def mode_refusal(name: str, mode: str, panel: bool = False) -> Optional[str]:
    """Why feature ``name`` does not work in ``mode``, or None."""
    f = feature(name)
    has, why = _mode(mode)
    if name in has:
        return None
    modes = [m for m, (features, _) in MODES.items() if name in features]
    return f"mode {mode!r} has no {_named(f, panel)}: {why}; use mode {' or '.join(map(repr, modes))}"


def short(text: str) -> str:
    """A refusal's first clause, for a panel label ("mode 'atlas' has no denoising (Denoise)")."""
    return text.split(": ", 1)[0]


def has(mode: str, name: str) -> bool:
    """Whether ``mode`` has feature ``name``."""
    feature(name)
    return name in _mode(mode)[0]


def step_unit(mode: str) -> str:
    _mode(mode)
    return STEP_UNITS[mode]


def conflict(a: str, b: str) -> Optional[Conflict]:
    feature(a), feature(b)
    return _CONFLICTS.get(frozenset((a, b)))


def pair_refusal(a: str, b: str, panel: bool = False) -> Optional[str]:
    """Why features ``a`` and ``b`` do not combine, or None."""
    c = conflict(a, b)
    if c is None:
        return None
    return (f"{_named(feature(c.a), panel)} and {_named(feature(c.b), panel)} do not combine: {c.why}; "
            f"{c.instead}")


def refusal(mode: str, features: Iterable[str], panel: bool = False) -> Optional[str]:
    """The first reason ``features`` cannot render together in ``mode``, or None."""
    wanted = [n for n in dict.fromkeys(features)]
    for name in wanted:
        text = mode_refusal(name, mode, panel)
        if text:
            return text
    for i, a in enumerate(wanted):
        for b in wanted[i + 1:]:
            text = pair_refusal(a, b, panel)
            if text:
                return text
    return None


def check(mode: str, features: Iterable[str]) -> None:
    """CapabilityError (the command line's words) when ``features`` cannot render in ``mode``."""
    text = refusal(mode, features)
    if text:
        raise CapabilityError(text)


def passes_refusal(other: str) -> Tuple[str, str]:
    """(where, instead) for a refusal that names the enabled passes (``PassInfo.refuse``): where
    passes meet ``other``, a mode or a feature, that renders Combined only."""
    if other in MODES:
        return f"mode {other!r}", "render in mode 'shift'"
    c = conflict("passes", other)
    if c is None:
        raise CapabilityError(f"render passes combine with {other!r}")
    return _named(feature(other), False), c.instead
