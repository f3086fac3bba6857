"""The film: where subpasses become an image.  Pure NumPy; no bpy.

The render is one data flow::

    sources  ->  Film  ->  sinks

A *source* yields ``SubpassSample``s: the Cycles renderer (``blender/jobs``, the only bpy part),
the subpass cache (``core/refilter.py`` reads it without Blender), farm partials and Dask workers.
The ``Film`` takes the samples in any order and from any source, and owns everything that turns
them into pixels: the Combined ``Accumulator``, the ``PassSet`` of the other render passes
(Cryptomatte included), the frame's geometry (the rendered rectangle, the user's border) and the
per-pixel statistics.  Its ``result`` goes to the *sinks*: the EXR/PNG writers, the denoiser, the
panel's preview.  Sensors attached to the film (``attach``) see every sample too.

Contract for a source (in the style of pbrt-v4's ``Film::AddSample`` and Mitsuba's
``ImageBlock``): a sample covers the film's whole rendered rectangle (``FilmGeometry.rect``), its
``image`` is (h, w, 4) float32 RGBA with rows top-down, and its ``offset`` is the subpixel
position (x right, y down) inside every pixel's square.  Samples added in one order give the same
sums bit for bit whatever the source; ``describe_file`` is called once per file a source reads
(the Cryptomatte manifests in its header are merged in that order).

A film asked for an error estimate or a per-pixel support (``support``, ``error_pass``) keeps two
independent halves of the subpasses (``core/error.HalfImages``, attached like any sensor): the
halves are a function of k, so no source changes.  ``result`` then applies the selection and
adds the Error pass (``core/error.py`` says how both are estimated).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from . import error as core_error
from . import placement
from . import passes as core_passes
from .filters import Filter
from .reconstruct import Accumulator
from .reconstruct_per_pixel import PerPixelAccumulator

Rect = Tuple[int, int, int, int]


class FilmError(ValueError):
    """A sample or description the film cannot take; the message names the value."""


def _rect(value, what: str) -> Rect:
    try:
        x0, y0, x1, y1 = (int(v) for v in value)
    except (TypeError, ValueError):
        raise FilmError(f"{what} {value!r} must be four integers x0, y0, x1, y1") from None
    if not (0 <= x0 < x1 and 0 <= y0 < y1):
        raise FilmError(f"{what} {value!r} must satisfy 0 <= x0 < x1 and 0 <= y0 < y1")
    return x0, y0, x1, y1


@dataclass(frozen=True)
class FilmGeometry:
    """Where a frame's pixels are: its effective size, the rectangle the subpasses render (the
    output window grown by the filter's reach), and the output window itself (``border``), which
    is the whole frame unless the user set a render border.  Frame pixels, rows top-down."""

    width: int
    height: int
    rect: Rect
    border: Rect
    user_border: bool = False
    user_crop: bool = False

    def __post_init__(self):
        if not (isinstance(self.width, int) and isinstance(self.height, int) and self.width > 0 and self.height > 0):
            raise FilmError(f"film size {self.width!r}x{self.height!r} must be positive integers")
        rect, border = _rect(self.rect, "rendered rect"), _rect(self.border, "border")
        object.__setattr__(self, "rect", rect)
        object.__setattr__(self, "border", border)
        if rect[2] > self.width or rect[3] > self.height:
            raise FilmError(f"rendered rect {rect} lies outside the {self.width}x{self.height} frame")
        if not (rect[0] <= border[0] and rect[1] <= border[1] and border[2] <= rect[2] and border[3] <= rect[3]):
            raise FilmError(f"border {border} is not inside the rendered rect {rect}")

    @classmethod
    def whole_frame(cls, width: int, height: int) -> "FilmGeometry":
        return cls(width, height, (0, 0, width, height), (0, 0, width, height))

    @property
    def shape(self) -> Tuple[int, int]:
        """(rows, columns) of the rendered rectangle: the accumulators' size."""
        x0, y0, x1, y1 = self.rect
        return y1 - y0, x1 - x0

    def window(self) -> Tuple[slice, slice]:
        """(rows, columns) of the border window in an array over the rendered rectangle."""
        x0, y0, _, _ = self.rect
        bx0, by0, bx1, by1 = self.border
        return slice(by0 - y0, by1 - y0), slice(bx0 - x0, bx1 - x0)

    def crop(self, full: np.ndarray, fill=0) -> np.ndarray:
        """The output image from an array over the rendered rectangle: the border window, on a
        full-size canvas (``fill`` outside it) when the user's border does not crop."""
        bx0, by0, bx1, by1 = self.border
        pixels = full[self.window()]
        if self.user_border and not self.user_crop:
            canvas = np.full((self.height, self.width) + full.shape[2:], fill, full.dtype)
            canvas[by0:by1, bx0:bx1] = pixels
            pixels = canvas
        return np.ascontiguousarray(pixels)

    def to_json(self) -> dict:
        """The fields under the names the partial files' headers use."""
        return {"size": [self.width, self.height], "rect": list(self.rect), "border": list(self.border),
                "user_border": bool(self.user_border), "user_crop": bool(self.user_crop)}

    @classmethod
    def from_json(cls, data: Mapping) -> "FilmGeometry":
        try:
            width, height = (int(v) for v in data["size"])
            return cls(width, height, tuple(data["rect"]), tuple(data["border"]),
                       bool(data.get("user_border", False)), bool(data.get("user_crop", False)))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, FilmError):
                raise
            raise FilmError(f"film geometry {dict(data)!r} lacks size, rect or border: {exc}") from None


@dataclass(frozen=True)
class PassLayout:
    """The passes a frame renders besides Combined, as the film needs them: the view layer's name
    (the EXR's prefix), its shader AOVs and light groups (which name passes no rule knows), and
    the passes rendered only for a division (Diffuse Color for Diffuse Direct), kept out of the
    output."""

    layer: str
    aovs: Tuple[str, ...] = ()
    lightgroups: Tuple[str, ...] = ()
    hidden: Tuple[str, ...] = ()

    @classmethod
    def from_key(cls, key: Mapping) -> "PassLayout":
        """From the cache key's ``passes`` field (``PassInfo.key()``)."""
        try:
            switches = list(key["switches"])
            return cls(str(key["layer"]), tuple(str(a[0]) for a in key.get("aovs", ())),
                       tuple(str(g) for g in key.get("lightgroups", ())),
                       tuple(core_passes.SWITCH_NAMES[a] for a in core_passes.division_helpers(switches)))
        except (KeyError, TypeError, IndexError) as exc:
            raise FilmError(f"pass description {dict(key)!r} lacks {exc}") from None


@dataclass
class SubpassSample:
    """One subpass over the film's rendered rectangle, from whatever source.

    ``image``: (h, w, 4) float32 Combined RGBA, rows top-down.  ``planes``: the other passes'
    planes by "<pass>.<channel>" (view layer stripped), None when the frame renders Combined only.
    ``offset``: where in every pixel the sample lies; for a per-pixel film (the OSL camera's
    slots) an (h, w, 2) map of each pixel's own offset, or with ``index`` an (n, 2) table of
    offsets and each pixel's row in it (``PerPixelAccumulator.add``).
    """

    k: int
    offset: Tuple[float, float]
    rect: Rect
    image: np.ndarray
    planes: Optional[Mapping[str, np.ndarray]] = None
    index: Optional[np.ndarray] = None


@dataclass
class FilmResult:
    """What the film hands its sinks: the output window's pixels and passes (cropped by the
    geometry), the EXR header attributes the passes need, and the counts of odd samples."""

    pixels: np.ndarray  # float32 (H, W, 4)
    passes: Dict[str, np.ndarray]  # "<layer>.<pass>.<channel>" -> (H, W) float32; {} without passes
    header: Dict[str, str]
    stats: Dict[str, int]
    pass_names: List[str]  # the written passes, in the order of their specs
    view_layer: Optional[str] = None
    estimated_rmse: Optional[float] = None  # the Error pass's RMS over the output window
    support_share: Optional[float] = None  # --support auto: the share of pixels widened
    selection: Optional[np.ndarray] = None  # --support auto: (H, W) uint8 bank member, 0 = the filter's


def frame_metadata(settings, result: FilmResult, geometry: FilmGeometry, *, frame, rendered: int, cached: int,
                   **extra) -> Dict[str, object]:
    """The output EXR's metadata of a frame: the settings, what came from where, the output border
    (None without a user border), the film's pixel counts and written passes; ``extra`` (Blender's
    version, the seconds, the noise probe's verdict) goes in after them."""
    from .. import __version__

    meta = {**settings.to_metadata(), "addon_version": __version__, "frame": frame,
            "subpasses_rendered": rendered, "subpasses_cached": cached,
            "border": list(geometry.border) if geometry.user_border else None, **result.stats, **extra}
    if result.pass_names:
        meta["passes"] = list(result.pass_names)
    if result.estimated_rmse is not None:
        meta["estimated_rmse"] = result.estimated_rmse
    if result.support_share is not None:
        meta["support_widened"] = result.support_share
    return meta


def split_layer_planes(planes: Mapping[str, np.ndarray], layer: str):
    """A multilayer file's planes -> (Combined RGBA (h, w, 4), the layer's other planes with the
    layer prefix stripped).  FilmError naming the missing Combined channels."""
    prefix = layer + "."
    combined = [f"{prefix}Combined.{c}" for c in "RGBA"]
    missing = [c for c in combined if c not in planes]
    if missing:
        raise FilmError(f"has no {missing} (channels: {sorted(planes)[:8]}...)")
    rest = {n[len(prefix):]: p for n, p in planes.items()
            if n.startswith(prefix) and not n.startswith(prefix + "Combined.")}
    return np.stack([planes[c] for c in combined], axis=-1), rest


def multilayer_planes(pixels: np.ndarray, passes: Mapping[str, np.ndarray],
                      view_layer: Optional[str]) -> Dict[str, np.ndarray]:
    """Every plane of a frame by its full multilayer name, Combined first: what the EXR writer
    takes for a frame with passes."""
    layer = view_layer or "ViewLayer"
    out = {f"{layer}.Combined.{c}": np.ascontiguousarray(pixels[:, :, i]) for i, c in enumerate("RGBA")}
    out.update(passes)
    return out


class Film:
    """The accumulators of one frame.  ``add`` a ``SubpassSample`` at a time; ``result`` at the end.

    ``passes`` (a ``PassLayout``) makes the film reconstruct every pass of the view layer; the
    ``PassSet`` is built from the first file's planes (``describe_file``), since only a rendered
    file says which planes Cycles wrote (light groups, Cryptomatte levels)."""

    def __init__(self, geometry: FilmGeometry, filter: Filter, negative: str = "keep",
                 passes: Optional[PassLayout] = None, *, support: str = "fixed", error_pass: bool = False,
                 per_pixel: bool = False):
        self.geometry = geometry
        self.filter = filter
        self.negative = negative
        self.layout = passes
        # A per-pixel film takes samples whose offset differs from pixel to pixel (the OSL
        # camera's slots); it has no passes and no halves (the capabilities table says why).
        self.per_pixel = per_pixel
        if per_pixel and (passes is not None or core_error.requested(support, error_pass)):
            raise FilmError("a per-pixel film reconstructs Combined only, with the filter's fixed support")
        self.combined = self._sensors()
        self.passes: Optional[core_passes.PassSet] = None
        self.sensors: List = []  # more accumulators of every sample (``attach``)
        self.added: List[int] = []
        try:
            core_error.check(support, error_pass, core_error.MIN_SUBPASSES)
        except core_error.ErrorSetupError as exc:
            raise FilmError(str(exc)) from None
        self.support, self.error_pass = support, error_pass
        # The noise probe's verdict, from the source: on a noise-free scene the halves differ only
        # by where their offsets fall (3 to 66 times the whole's squared error, docs/error.md), so
        # support 'auto' keeps the filter there.
        self.noise_free: Optional[bool] = None
        self.halves: Optional[core_error.HalfImages] = None
        self.selection: Optional[np.ndarray] = None  # the last result's, over the rendered rectangle
        self.bank = core_error.SupportBank(filter) if support == "auto" else None
        self.estimates = core_error.requested(support, error_pass)
        if self.estimates:
            self.keep_halves()

    def __repr__(self):
        return (f"Film({self.geometry.width}x{self.geometry.height}, rect={self.geometry.rect}, "
                f"{self.filter!r}, samples={len(self.added)})")

    def _sensors(self) -> Accumulator:
        h, w = self.geometry.shape
        if self.per_pixel:
            return PerPixelAccumulator(h, w, 4, self.filter, negative=self.negative, alpha_channel=3)
        return Accumulator(h, w, 4, self.filter, negative=self.negative, alpha_channel=3)

    def keep_halves(self) -> core_error.HalfImages:
        """The two halves of the user's filter, kept from the next sample on (a sink that
        cross-validates, the denoiser's ensemble, asks for them before any sample comes)."""
        if self.per_pixel:
            raise FilmError("a per-pixel film keeps no halves")
        if self.halves is None:
            if self.added:
                raise FilmError(f"the halves must be kept from the first sample; {len(self.added)} came before")
            self.halves = core_error.HalfImages(self.combined)
            self.attach(self.halves)
        return self.halves

    def attach(self, sensor) -> None:
        """Give every later sample to ``sensor`` too: an object whose ``add(sample)`` accumulates
        it its own way (the denoiser's input, ``core/denoising.DenoiseInput``).  A sensor may
        raise FilmError naming what the sample lacks."""
        self.sensors.append(sensor)

    # -- taking samples -------------------------------------------------------------------
    def describe_file(self, plane_names: Sequence[str], header: Mapping[str, object]) -> None:
        """A source read a subpass file with these pass planes and EXR header: the first builds the
        pass reconstructors; every one's Cryptomatte manifest is merged.  FilmError names what the
        film cannot reconstruct."""
        if self.layout is None:
            return
        try:
            if self.passes is None:
                specs = core_passes.specs_from_planes(
                    sorted(plane_names), aovs=self.layout.aovs, lightgroups=self.layout.lightgroups,
                    header=header, layer=self.layout.layer)
                h, w = self.geometry.shape
                self.passes = core_passes.PassSet(specs, core_passes.PassSetup(h, w, self.filter, self.negative))
            self.passes.add_header(header)
        except core_passes.PassError as exc:
            raise FilmError(str(exc)) from exc

    def check(self, sample: SubpassSample) -> None:
        """FilmError when ``sample`` does not fit this film (its rectangle, shape or passes)."""
        if tuple(sample.rect) != self.geometry.rect:
            raise FilmError(f"subpass {sample.k} covers {tuple(sample.rect)}, the film {self.geometry.rect}")
        h, w = self.geometry.shape
        if sample.image.ndim != 3 or sample.image.shape[:2] != (h, w) or sample.image.shape[2] < 4:
            raise FilmError(f"subpass {sample.k} is {sample.image.shape}, the film needs ({h}, {w}, 4)")
        if self.layout is not None and (sample.planes is None or self.passes is None):
            raise FilmError(f"subpass {sample.k} came without its render passes (view layer "
                            f"{self.layout.layer!r})")

    def add(self, sample: SubpassSample) -> None:
        """Add one subpass to every accumulator.  Subpass 0 holds Cycles' sample 0, the only one
        that Depth and the other first-sample passes read.  An offset beyond [0, 1) (placement
        'filter') is a whole-pixel move plus an offset inside the pixel: the subpass lands moved,
        and what the move pushes off the rendered rectangle is dropped."""
        self.check(sample)
        if self.per_pixel:
            self.combined.add(sample.image[:, :, :4], sample.offset, index=sample.index)
        else:
            landed = placement.landing(sample.image.shape, sample.offset)
            if landed is not None:
                (rows, cols), region, offset = landed
                self.combined.add(sample.image[rows, cols, :4], offset, region=region)
                if self.layout is not None:
                    planes = sample.planes if region is None else {n: p[rows, cols] for n, p in sample.planes.items()}
                    try:
                        self.passes.add(planes, offset, first_sample=sample.k == 0, region=region)
                    except core_passes.PassError as exc:
                        raise FilmError(f"subpass {sample.k}: {exc}") from exc
        for sensor in self.sensors:
            sensor.add(sample)
        self.added.append(int(sample.k))

    # -- the result -------------------------------------------------------------------------
    def stats(self) -> Dict[str, int]:
        acc = self.combined
        return {
            "nonfinite_samples": int(acc.nonfinite_count),
            "guard_pixels": int(acc.guard_count),
            "clamped": int(acc.clamp_count),
            "uncovered_pixels": int(acc.uncovered_count),  # no sample reached them: they are 0
        }

    def pass_names(self) -> List[str]:
        if self.passes is None:
            return []
        hidden = set(self.layout.hidden)
        return [s.name for s in self.passes.specs if core_passes.canonical(s.name) not in hidden]

    def pass_planes(self, selection: Optional[np.ndarray] = None) -> Dict[str, np.ndarray]:
        """Every written pass plane by its full EXR name, cropped to the output window; with a
        support ``selection``, colour passes take it too (data passes keep the user's filter)."""
        if self.passes is None:
            return {}
        hidden = set(self.layout.hidden)
        planes = {name: plane for name, plane in sorted(self.passes.result().items())
                  if core_passes.canonical(core_passes.split_plane(name)[0]) not in hidden}
        if selection is not None:
            colour = {f"{s.name}.{c}" for s in self.passes.specs if s.kind == "colour" for c in "RGB"}
            planes.update(core_error.apply_to_planes({n: planes[n] for n in planes if n in colour},
                                                     selection, self.bank))
        return {f"{self.layout.layer}.{name}": self.geometry.crop(plane) for name, plane in planes.items()}

    def support_bank(self) -> Optional[core_error.SupportBank]:
        """The bank the selection chooses from: None for a fixed support or a noise-free scene."""
        return None if self.noise_free else self.bank

    def error_maps(self, full: Optional[np.ndarray] = None) -> Optional[core_error.ErrorMaps]:
        """The halves' selection and error over the rendered rectangle (None without halves);
        ``full``: the Combined image the selection will apply to."""
        if self.halves is None or not self.estimates:
            return None
        if min(self.halves.counts) < 2:
            raise FilmError(f"the error estimate needs two subpasses in each half; the film has "
                            f"{self.halves.counts[0]} and {self.halves.counts[1]}")
        kappa = core_error.stratification(sum(self.halves.counts))
        return core_error.estimate(*self.halves.images(), self.support_bank(), kappa,
                                   full=None if full is None else full[:, :, :3].astype(np.float64))

    def result(self, combined: Optional[np.ndarray] = None) -> FilmResult:
        """The output window's image; ``combined`` replaces the Combined accumulator's own result
        (over the rendered rectangle) where a planner reconstructs it another way."""
        full = self.combined.result() if combined is None else combined
        maps = self.error_maps(full)
        selection = None
        if maps is not None and self.support_bank() is not None:
            selection = self.selection = maps.selection
            full = full.copy()
            full[:, :, :3] = maps.image  # the widened pixels the estimate already blurred; the rest as they were
        passes = self.pass_planes(selection)
        names = self.pass_names()
        layer = self.layout.layer if self.layout is not None else None
        rmse = share = None
        if maps is not None:
            window = self.geometry.window()
            rmse = maps.rmse(window)
            # 0 for a noise-free scene: auto kept the filter there.
            share = maps.share(window) if self.bank is not None else None
        if maps is not None and self.error_pass:
            layer = layer or "ViewLayer"
            error = self.geometry.crop(maps.error)
            passes.update({f"{layer}.Error.{c}": np.ascontiguousarray(error[:, :, i]) for i, c in enumerate("RGB")})
            names.append("Error")
        return FilmResult(self.geometry.crop(full), passes,
                          self.passes.header() if self.passes is not None else {}, self.stats(),
                          names, layer, rmse, share,
                          self.geometry.crop(selection) if selection is not None else None)
