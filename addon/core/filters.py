"""Pixel reconstruction filters: one small class per filter behind one interface.

Every filter is separable, ``f(x, y) = g(x) * g(y)``, with ``x, y`` in pixels from the sample to
the pixel centre, and is exactly 0 past its radius.  ``FILTERS`` maps the name used by the UI
enum, the CLI and the EXR metadata to the class; ``make(name, radius=None, **params)`` builds one.
The definitions follow pbrt-v4 (``filters.h``) except the two ``cycles-*`` filters, which copy
Cycles' ``scene/film.cpp`` so that a user can "match Cycles" for a given Cycles filter width.

Filters are not normalised (pbrt's convention): reconstruction divides by the weight sum, so only
the shape matters; ``integral()`` says what the 2-D integral is.
"""
from __future__ import annotations

import functools
import math
from typing import Any, Dict, Mapping, Optional

import numpy as np

from .registry import Parameter, lookup, validate_params

# Beyond this the per-subpass kernels get large and slow for no visible gain; it also keeps the
# accumulator's border margins bounded.
MAX_RADIUS = 64.0


def _fmt(value: float) -> str:
    text = f"{value:.4g}"
    return text + ".0" if text.lstrip("-").isdigit() else text


def _gauss_legendre(fn, breaks, nodes: int = 64) -> float:
    """Integral of the smooth pieces of ``fn`` between consecutive ``breaks``."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    total = 0.0
    for a, b in zip(breaks[:-1], breaks[1:]):
        if b > a:
            half = 0.5 * (b - a)
            total += half * float(np.dot(w, fn(half * x + 0.5 * (a + b))))
    return total


class Filter:
    """Interface shared by all filters (pbrt-v4: ``Radius()``, ``Evaluate()``, ``Integral()``)."""

    name: str = ""
    label: str = ""
    description: str = ""
    default_radius: float = 1.0
    parameters: tuple = ()
    # True where g can be negative for some radius/parameters: the accumulator then keeps the
    # extra sums its weight-sum guard needs.
    negative_lobes: bool = False
    separable: bool = True

    def __init__(self, radius: Any = None, **params: Any) -> None:
        self.params: Dict[str, float] = validate_params(self.name, self.parameters, params)
        self.radius: float = self._check_radius(self.default_radius if radius is None else radius)

    def _check_radius(self, radius: Any) -> float:
        if (
            isinstance(radius, bool)
            or not isinstance(radius, (int, float, np.integer, np.floating))
            or not math.isfinite(radius)
            or not 0.0 < radius <= MAX_RADIUS
        ):
            raise ValueError(
                f"{self.name}: radius={radius!r} must be a finite number in (0, {MAX_RADIUS}]"
            )
        return float(radius)

    # -- evaluation -------------------------------------------------------------------------
    def _inside(self, x: np.ndarray) -> np.ndarray:
        return np.abs(x) <= self.radius

    def _g(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _profile(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        # The shape is evaluated on the clipped argument only so that far-away x cannot overflow
        # a polynomial.
        r = self.radius
        return np.where(self._inside(x), self._g(np.maximum(np.minimum(x, r), -r)), 0.0)

    def evaluate(self, x, y=None) -> np.ndarray:
        """g(x), or f(x, y) = g(x) * g(y) when ``y`` is given; vectorised, broadcasting."""
        # Tiny Gaussian tails (and their products) underflowing to 0 are intended.
        with np.errstate(under="ignore"):
            gx = self._profile(x)
            return gx if y is None else gx * self._profile(y)

    def integral_1d(self) -> float:
        """Integral of the 1-D profile g over the real line."""
        r = self.radius
        return _gauss_legendre(self.evaluate, self._breaks(r))

    def _breaks(self, r: float) -> list:
        return [-r, 0.0, r]

    def integral(self) -> float:
        """Integral of the 2-D filter f(x, y) = g(x) g(y) over the plane: ``integral_1d() ** 2``."""
        return self.integral_1d() ** 2

    # -- description ------------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        """Everything needed to rebuild the filter (see ``from_dict``), e.g. for EXR metadata."""
        return {"name": self.name, "radius": self.radius, "params": dict(self.params)}

    def __repr__(self) -> str:
        parts = [f"radius={_fmt(self.radius)}"]
        parts += [f"{k}={_fmt(v)}" for k, v in self.params.items()]
        return f"{type(self).__name__}({', '.join(parts)})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Filter) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash((self.name, self.radius, tuple(sorted(self.params.items()))))


class Box(Filter):
    name = "box"
    label = "Box"
    description = "Every sample inside the pixel's square counts equally (no smoothing)."
    default_radius = 0.5

    def _inside(self, x):
        # Half-open (-r, r]: a sample on the edge between two pixels belongs to exactly one,
        # the one whose square [p, p + 1) contains it (x = centre - sample = +0.5 at its left edge).
        return (x > -self.radius) & (x <= self.radius)

    def _g(self, x):
        return np.ones_like(x)

    def integral_1d(self):
        return 2.0 * self.radius


class Triangle(Filter):
    name = "triangle"
    label = "Triangle"
    description = "Tent filter max(0, r - |x|): soft, with no negative lobes."
    default_radius = 1.0

    def _g(self, x):
        return self.radius - np.abs(x)

    def integral_1d(self):
        return self.radius**2


class Gaussian(Filter):
    name = "gaussian"
    label = "Gaussian"
    description = "pbrt-v4 Gaussian, shifted down so that it reaches 0 at the radius."
    default_radius = 1.5
    parameters = (
        Parameter("sigma", 0.5, 0.01, 16.0, "Standard deviation of the Gaussian in pixels."),
    )

    def _normal(self, x):
        s = self.params["sigma"]
        return np.exp(-0.5 * (x / s) ** 2) / (math.sqrt(2.0 * math.pi) * s)

    def _g(self, x):
        return np.maximum(self._normal(x) - self._normal(self.radius), 0.0)

    def integral_1d(self):
        s, r = self.params["sigma"], self.radius
        with np.errstate(under="ignore"):
            tail = float(self._normal(r))
        return math.erf(r / (s * math.sqrt(2.0))) - 2.0 * r * tail


def _mitchell_1d(t, b, c):
    t = np.abs(t)
    inner = ((12 - 9 * b - 6 * c) * t + (-18 + 12 * b + 6 * c)) * t * t + (6 - 2 * b)
    outer = (((-b - 6 * c) * t + (6 * b + 30 * c)) * t + (-12 * b - 48 * c)) * t + (8 * b + 24 * c)
    return np.where(t <= 1.0, inner, np.where(t <= 2.0, outer, 0.0)) / 6.0


class Mitchell(Filter):
    name = "mitchell"
    label = "Mitchell-Netravali"
    description = "Mitchell-Netravali cubic: sharp with a small ringing; B + 2C = 1 is suggested."
    default_radius = 2.0
    negative_lobes = True
    parameters = (
        Parameter("b", 1.0 / 3.0, 0.0, 1.0, "Mitchell-Netravali B: more blur as it grows."),
        Parameter("c", 1.0 / 3.0, 0.0, 1.0, "Mitchell-Netravali C: more ringing as it grows."),
    )

    def _inside(self, x):
        # The cubic is 0 at t = 2 analytically; strict so that rounding cannot leave -3e-16 there.
        return np.abs(x) < self.radius

    def _bc(self):
        return self.params["b"], self.params["c"]

    def _g(self, x):
        b, c = self._bc()
        return _mitchell_1d(2.0 * x / self.radius, b, c)

    def _breaks(self, r):
        return [-r, -r / 2, 0.0, r / 2, r]

    def integral_1d(self):
        # The cubic integrates to 1 over t in [-2, 2] for every B, C; x = r t / 2.
        return self.radius / 2.0


class CatmullRom(Mitchell):
    name = "catmull-rom"
    label = "Catmull-Rom"
    description = "Catmull-Rom spline (Mitchell B = 0, C = 1/2): sharper, rings more."
    parameters = ()

    def _bc(self):
        return 0.0, 0.5


class Lanczos(Filter):
    name = "lanczos"
    label = "Lanczos"
    description = "Windowed sinc sinc(x) sinc(x / tau): sharpest, with the strongest ringing."
    default_radius = 3.0
    negative_lobes = True
    parameters = (
        Parameter("tau", 3.0, 0.1, 16.0, "Width of the sinc window, in lobes."),
    )

    def _inside(self, x):
        return np.abs(x) < self.radius

    def _g(self, x):
        return np.sinc(x) * np.sinc(x / self.params["tau"])

    def _breaks(self, r):
        # Split at the zeros of both sincs so that each piece is smooth for Gauss-Legendre.
        tau = self.params["tau"]
        zeros = set(np.arange(1, math.floor(r) + 1, dtype=float))
        zeros |= set(tau * np.arange(1, math.floor(r / tau) + 1, dtype=float))
        half = sorted(z for z in zeros if z < r) + [r]
        return [-z for z in reversed(half)] + [0.0] + half


_BH = (0.35875, 0.48829, 0.14128, 0.01168)


def _blackman_harris(x, half_width):
    # Cycles' form, v = 2 pi (x / (2 w) + 1/2), so that the window peaks at x = 0.
    v = 2.0 * np.pi * (x / (2.0 * half_width) + 0.5)
    a0, a1, a2, a3 = _BH
    return a0 - a1 * np.cos(v) + a2 * np.cos(2.0 * v) - a3 * np.cos(3.0 * v)


class _BlackmanHarrisWindow:
    """The window over [-radius, radius], shared by ours and Cycles' (which differ only in how
    the radius is set)."""

    def _inside(self, x):
        return np.abs(x) < self.radius

    def _g(self, x):
        return _blackman_harris(x, self.radius)

    def integral_1d(self):
        # The cosines run over whole periods across [-r, r].
        return 2.0 * self.radius * _BH[0]


class BlackmanHarris(_BlackmanHarrisWindow, Filter):
    name = "blackman-harris"
    label = "Blackman-Harris"
    description = "Four-term Blackman-Harris window: smooth, nearly Gaussian, no negative lobes."
    default_radius = 1.5


class _CyclesFilter(Filter):
    """A Cycles filter: ``cycles_width`` (Cycles' "Width" in the Film panel) sets the radius."""

    width_to_radius: float = 1.0
    parameters = (
        Parameter(
            "cycles_width", 1.5, 0.01, 10.0, "Cycles' pixel filter width in pixels (Film panel)."
        ),
    )

    def __init__(self, radius: Any = None, **params: Any) -> None:
        if radius is not None:
            raise ValueError(
                f"{self.name}: radius={radius!r} cannot be set; it follows from cycles_width "
                f"(radius = {self.width_to_radius:g} x cycles_width), pass cycles_width instead"
            )
        self.params = validate_params(self.name, self.parameters, params)
        self.radius = self._check_radius(self.width_to_radius * self.params["cycles_width"])

    def __repr__(self) -> str:
        return f"{type(self).__name__}(cycles_width={_fmt(self.params['cycles_width'])})"


class CyclesGaussian(_CyclesFilter):
    name = "cycles-gaussian"
    label = "Cycles Gaussian"
    description = "Cycles' Gaussian for a Cycles filter width w: exp(-8 x^2 / w^2), cut at 1.5 w."
    # Cycles builds its table over width * 3 and evaluates exp(-2 (6 v / (3 w))^2).
    width_to_radius = 1.5

    def _g(self, x):
        return np.exp(-8.0 * (x / self.params["cycles_width"]) ** 2)

    def integral_1d(self):
        sigma = self.params["cycles_width"] / 4.0
        return sigma * math.sqrt(2.0 * math.pi) * math.erf(self.radius / (sigma * math.sqrt(2.0)))


class CyclesBlackmanHarris(_BlackmanHarrisWindow, _CyclesFilter):
    name = "cycles-blackman-harris"
    label = "Cycles Blackman-Harris"
    description = "Cycles' default Blackman-Harris for a Cycles filter width w, zero for |x| >= w."
    # Cycles builds its table over width * 2 and maps it onto the window's full period.
    width_to_radius = 1.0


FILTERS: Dict[str, type] = {
    cls.name: cls
    for cls in (
        Box,
        Triangle,
        Gaussian,
        Mitchell,
        CatmullRom,
        Lanczos,
        BlackmanHarris,
        CyclesGaussian,
        CyclesBlackmanHarris,
    )
}


def make(name: str, radius: Any = None, **params: Any) -> Filter:
    """Build the filter ``name`` with ``radius`` (None: its default) and its parameters."""
    return lookup(FILTERS, name, "filter")(radius, **params)


def from_dict(data: Mapping[str, Any]) -> Filter:
    """Inverse of ``Filter.to_dict()``; the radius of a ``cycles-*`` filter is re-derived."""
    cls = lookup(FILTERS, data.get("name"), "filter")
    params = dict(data.get("params", {}))
    if issubclass(cls, _CyclesFilter):
        return cls(**params)
    return cls(data.get("radius"), **params)


# Filter importance sampling (mode 'mapped'): where a sample lands for a uniform number u.
# Segments of the inverse CDF, linear between them.  The last segments stretch over thin tails:
# the sample variance comes out too large by 0.45 % for cycles-gaussian (cut at 6 sigma, where
# it is exp(-18)) and 0.05 % for Blackman-Harris; at 1024 segments it was 2.0 % and 0.28 %.
IMPORTANCE_TABLE_SIZE = 4096
_CDF_POINTS = 1 << 15  # the profile's samples for the CDF (trapezoids)


@functools.lru_cache(maxsize=32)
def _profile_grid(filter_: Filter):
    """(x, g(x)) on the CDF grid, read-only: both functions below need it, and the panel asks
    ``importance_problem`` on every redraw (filters are hashable by name, radius, parameters)."""
    x = np.linspace(-filter_.radius, filter_.radius, _CDF_POINTS + 1)
    g = filter_.evaluate(x)
    x.flags.writeable = g.flags.writeable = False
    return x, g


def importance_problem(filter_: Filter) -> Optional[str]:
    """Why ``filter_`` cannot be sampled by its own distribution, or None: it must be separable
    and nowhere negative (a sample's weight is then 1; Cycles' film cannot weigh one below 0)."""
    if not filter_.separable:
        return f"filter {filter_.name!r} is not separable"
    g = _profile_grid(filter_)[1]
    if g.min() < 0.0:
        return (f"filter {filter_.name!r} has negative lobes (minimum {g.min():.3g} of its profile), "
                f"which no sample distribution can stand for")
    return None


def inverse_cdf(filter_: Filter, n: int = IMPORTANCE_TABLE_SIZE) -> np.ndarray:
    """The 1-D profile's inverse CDF at u = 0, 1/n, ..., 1 (pixels from the pixel centre): a
    sample placed at (x(u1), y(u2)) for uniform u is distributed as the 2-D filter, so the plain
    mean of samples so placed is the filtered image (filter importance sampling, Ernst et al.
    2006 - what Cycles does with its own filters).  ValueError where ``importance_problem``
    says so."""
    problem = importance_problem(filter_)
    if problem:
        raise ValueError(problem)
    x, g = _profile_grid(filter_)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (g[1:] + g[:-1]))])
    cdf /= cdf[-1]
    return np.interp(np.linspace(0.0, 1.0, n + 1), cdf, x)
