"""Command-line flags generated from the pattern and filter registries (shared by all scripts), and
the one definition of the render command's flags.

A filter parameter ``p`` of filter ``f`` becomes ``--f-p`` (``--mitchell-b``, ``--lanczos-tau``,
``--gaussian-sigma``); the Cycles-compatible filters share one ``--cycles-width``.  Adding a
parameter to a registry class adds its flag here with no other edit.

The render command (``build_render_parser``) is the same for ``scripts/render.py`` and the installed
extension's ``blender -c custom_sampling render``; its run logic, which needs bpy, is
``addon/blender/command_line.py``.  A caller adds flags and a render backend of its own through a
``CommandExtension`` (``scripts/render.py`` adds the repository's Dask farm, which the extension
does not ship).  This module imports no bpy, so a bad flag is refused before Blender loads.
"""
from __future__ import annotations

import argparse
import math
import re
import sys
from dataclasses import dataclass
from typing import Callable, ContextManager, Dict, List, Optional, Sequence, Tuple

from . import capabilities, error, filters, patterns
from .adaptive import (BUDGET_MAX_FACTOR, BUDGET_METRICS, DEFAULT_BUDGET_METRIC, DEFAULT_BUDGET_PILOT,
                       DEFAULT_MIN_SUBPASSES, DEFAULT_NOISE_THRESHOLD, DEFAULT_PATIENCE, DEFAULT_PATIENCE_NEAR, DEFAULT_TARGET_ERROR,
                       DEFAULT_TILE_SIZE, MERGE_STRATEGIES, AdaptiveSettings)
from .reconstruct import NEGATIVE_POLICIES
from .settings import SamplingSettings

DEFAULTS = SamplingSettings()  # the flags' defaults are the settings' own

RENDER_DESCRIPTION = ("Render a scene with Custom Sampling: one Cycles subpass per pattern offset, "
                      "then reconstruct.")
RENDER_EPILOG = """\
--adaptive renders the first subpasses everywhere, then later ones only over the tiles whose noise
is still above --noise-threshold (Cycles' relative threshold, default 0.01; or an absolute
--target-error, 0 for noise-free scenes); or, with --budget B (mean subpasses a pixel) or
--time-budget S, over the tiles whose share of the budget the frame's error wants them to have;
--subpass-map writes how many subpasses each pixel got.  With --cache,
changing only the filter re-filters without rendering (add --refilter to make sure nothing renders),
and a scene found to be noise-free renders one sample per subpass (--no-noise-probe turns that off).

The .blend on disk is never modified; --resolution, --percentage and --frames change the loaded
scene in memory only.  User errors exit with status 2 and one message, no traceback.
"""


def script_argv(argv=None) -> List[str]:
    """The script's own arguments: those after '--' when Blender runs it
    (``blender -b scene.blend -P scripts/render.py -- ...``), else ``argv[1:]`` (plain python)."""
    argv = sys.argv if argv is None else list(argv)
    if "--" in argv:
        return argv[argv.index("--") + 1:]
    return argv[1:]


def _flag(owner: str, param: str) -> str:
    if param == "cycles_width":
        return "--cycles-width"
    return f"--{owner}-{param.replace('_', '-')}"


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def _param_flags(registry) -> Dict[str, List[Tuple[str, str, object]]]:
    """flag -> [(variant name, parameter name, Parameter)] (one flag may serve several variants)."""
    table: Dict[str, list] = {}
    for name, cls in registry.items():
        for p in cls.parameters:
            table.setdefault(_flag(name, p.name), []).append((name, p.name, p))
    return table


def _param_help(users) -> str:
    """A registry parameter's help, with its default per variant ("default 0.333 for mitchell")."""
    defaults = sorted({f"{p.default:g}" for _, _, p in users})
    if len(defaults) == 1:
        default = f"default {defaults[0]}"
    else:
        default = "default " + ", ".join(f"{p.default:g} for {name}" for name, _, p in users)
    return f"{users[0][2].description} ({', '.join(u[0] for u in users)}; {default})"


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every optional flag's help ends with its default, unless the help already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.default is argparse.SUPPRESS or not action.option_strings or action.required
                or "default" in text):
            return text
        if action.default is None:
            shown = "none"
        elif action.default is False:
            shown = "off"
        elif action.default is True:
            shown = "on"
        else:
            shown = str(action.default)
        return f"{text} (default: {shown})".replace("%", "%%")


def add_sampling_arguments(parser: argparse.ArgumentParser, budget: bool = False) -> None:
    """The sampling flags; with ``budget`` (the render command, which has --budget) --subpasses
    defaults to None, resolved by ``subpasses_from_args``."""
    g = parser.add_argument_group("sampling")
    g.add_argument("--pattern", default=DEFAULTS.pattern,
                   help=f"subpixel pattern, one of {sorted(patterns.PATTERNS)}")
    if budget:
        g.add_argument("--subpasses", type=int, default=None, metavar="K",
                       help=f"number of subpasses, the pattern's offsets (default: {DEFAULTS.subpasses}); under a "
                            f"budget (--budget B) the most any pixel gets, {BUDGET_MAX_FACTOR} B unless given")
    else:
        g.add_argument("--subpasses", type=int, default=DEFAULTS.subpasses, metavar="K",
                       help="number of subpasses (pattern offsets)")
    g.add_argument("--samples", type=int, default=DEFAULTS.samples, metavar="N", help="Cycles samples per subpass")
    g.add_argument("--seed", type=int, default=DEFAULTS.seed, help="pattern seed (Cycles' own seed is the scene's)")
    for flag, users in _param_flags(patterns.PATTERNS).items():
        g.add_argument(flag, type=users[0][2].kind, default=None, help=_param_help(users))
    add_reconstruction_arguments(parser)


def add_reconstruction_arguments(parser: argparse.ArgumentParser) -> None:
    """The filter flags alone (scripts/refilter.py takes these and nothing about sampling)."""
    g = parser.add_argument_group("reconstruction")
    g.add_argument("--filter", default=DEFAULTS.filter, help=f"reconstruction filter, one of {sorted(filters.FILTERS)}")
    g.add_argument("--radius", type=float, default=None, help="filter radius in pixels (default: the filter's own)")
    for flag, users in _param_flags(filters.FILTERS).items():
        g.add_argument(flag, type=users[0][2].kind, default=None, help=_param_help(users))
    g.add_argument("--negative", default=DEFAULTS.negative, choices=list(NEGATIVE_POLICIES),
                   help="what to do with negative lobes' output: keep, clamp to >= 0, compress (range-compress "
                        "HDR samples), or range (a pixel pushed outside its samples' range takes their mean: no black "
                        "holes next to highlights)")
    g.add_argument("--support", default=DEFAULTS.support, choices=list(error.SUPPORTS),
                   help="; ".join(f"{k}: {v}" for k, v in error.SUPPORT_HELP.items())
                        + f" (both need --subpasses >= {error.MIN_SUBPASSES}; docs/error.md)")
    g.add_argument("--error-pass", action="store_true", default=DEFAULTS.error_pass,
                   help="write the estimated RMS error of the image (values clipped to [0, 4]) as a pass "
                        "named Error, from two halves of the subpasses; its RMS is printed with the result")


def reconstruction_options(args) -> Dict[str, object]:
    """The --support and --error-pass of ``args``, as SamplingSettings fields."""
    return {"support": getattr(args, "support", DEFAULTS.support),
            "error_pass": bool(getattr(args, "error_pass", DEFAULTS.error_pass))}


def _collect(args, registry, chosen: str) -> Dict[str, float]:
    params = {}
    for flag, users in _param_flags(registry).items():
        value = getattr(args, _dest(flag), None)
        if value is None:
            continue
        owners = [u for u in users if u[0] == chosen]
        if not owners:
            raise ValueError(f"{flag} does not apply to {chosen!r}; it is for {[u[0] for u in users]}")
        params[owners[0][1]] = value
    return params


def filter_from_args(args, filter_name: Optional[str] = None) -> Tuple[str, Optional[float], Dict[str, float]]:
    """(filter, radius, its parameters) from the reconstruction flags; ValueError naming the value."""
    filter_name = filter_name or args.filter
    if filter_name not in filters.FILTERS:
        raise ValueError(f"{filter_name!r} is not a filter; choose one of {sorted(filters.FILTERS)}")
    return filter_name, args.radius, _collect(args, filters.FILTERS, filter_name)


def settings_from_args(args, filter_name: Optional[str] = None, pattern: Optional[str] = None) -> SamplingSettings:
    """Build validated settings; ValueError (naming the value) on any bad flag."""
    filter_name, radius, filter_params = filter_from_args(args, filter_name)
    pattern = pattern or args.pattern
    if pattern not in patterns.PATTERNS:
        raise ValueError(f"{pattern!r} is not a pattern; choose one of {sorted(patterns.PATTERNS)}")
    return SamplingSettings(
        pattern=pattern, subpasses=subpasses_from_args(args), samples=args.samples, seed=args.seed,
        filter=filter_name, radius=radius, filter_params=filter_params,
        pattern_params=_collect(args, patterns.PATTERNS, pattern),
        negative=args.negative, **reconstruction_options(args),
    )


def subpasses_from_args(args) -> int:
    """--subpasses, or without it the default: 4x the budget under --budget (the most a pixel
    gets), else ``SamplingSettings``'s."""
    if getattr(args, "subpasses", None) is not None:
        return args.subpasses
    budget = getattr(args, "budget", None)
    if getattr(args, "adaptive", False) and isinstance(budget, (int, float)) and math.isfinite(budget) and budget >= 1:
        return BUDGET_MAX_FACTOR * math.ceil(budget)
    return DEFAULTS.subpasses


def parse_resolution(text: str) -> Tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ValueError(f"--resolution {text!r} must look like 640x480 (positive integers)")
    return int(m.group(1)), int(m.group(2))


def parse_frames(text: str) -> List[int]:
    m = re.fullmatch(r"\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*)?", text or "")
    if not m:
        raise ValueError(f"--frames {text!r} must be a frame (7) or an inclusive range (1-24)")
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) is not None else a
    if b < a:
        raise ValueError(f"--frames {text!r}: the range ends before it starts")
    return list(range(a, b + 1))


def parse_names(text: str, registry, what: str, flag: str) -> List[str]:
    """A comma-separated list of registry names (``--patterns a,b``), each valid and once."""
    names = [n.strip() for n in (text or "").split(",") if n.strip()]
    if not names:
        raise ValueError(f"{flag} {text!r} names no {what}")
    for n in names:
        if n not in registry:
            raise ValueError(f"{flag}: {n!r} is not a {what}; choose one of {sorted(registry)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{flag} {text!r} names a {what} twice")
    return names


# -- the render command ------------------------------------------------------------------------
@dataclass(frozen=True)
class CommandExtension:
    """Flags and a render backend a caller adds to the render command.

    ``add_arguments(parser)`` adds the flags.  ``options(args)`` checks them (ValueError naming the
    value) and returns the backend's options, or None when none of its flags is given: then the
    frames render in this process as always.  ``backend(options, args, frames)`` is a context
    manager that yields the ``render_frame`` replacement (the signature of
    ``addon.blender.jobs.render_frame``) and releases what it started on exit (error and Ctrl-C
    included).  ``scripts/render.py`` adds the Dask farm this way; the extension adds none.
    """

    add_arguments: Callable[[argparse.ArgumentParser], None]
    options: Callable[[argparse.Namespace], Optional[object]] = lambda args: None
    backend: Optional[Callable[[object, argparse.Namespace, List[int]], ContextManager]] = None


def add_render_arguments(p: argparse.ArgumentParser, extensions: Sequence[CommandExtension] = ()) -> None:
    """The render command's flags on ``p`` (an own parser or a ``render`` subcommand's)."""
    p.add_argument("blend", nargs="?", help="scene to open (omit when Blender already opened one)")
    add_sampling_arguments(p, budget=True)
    for ext in extensions:
        ext.add_arguments(p)
    from .modes import DEFAULT_MODE, MODE_NAMES

    p.add_argument("--mode", choices=MODE_NAMES, default=DEFAULT_MODE,
                   help="shift: camera-shift subpasses, the same offsets in every pixel (default, "
                        "works everywhere); camera: OSL camera with offsets varying per pixel, one "
                        "render per slot; atlas: the same with many slots side by side per render; "
                        "mapped: one ordinary render whose samples land on the slots, averaged by "
                        "Cycles (filters without negative lobes; subpasses and samples powers of two)")
    g = p.add_argument_group("scene and output")
    g.add_argument("--resolution", metavar="WxH", help="override the render resolution, e.g. 640x480 (default: the scene's)")
    g.add_argument("--percentage", type=int, help="override the resolution percentage, 1-10000 (default: the scene's)")
    g.add_argument("--frames", metavar="A-B", help="frame or inclusive frame range (default: current frame)")
    from .output_formats import choices

    g.add_argument("--out", default="custom_sampling.exr",
                   help=f"output image; its extension picks the format ({choices()}): .exr is float, "
                        "multilayer with passes, the others go through the scene's view transform; "
                        "'#' runs become the frame number")
    g.add_argument("--color-depth", choices=("8", "16"), default=None,
                   help="bits per channel of a .png or .tif --out (default 8)")
    g.add_argument("--png", help="also write a PNG preview through the scene's view transform (default: none)")
    g.add_argument("--passes", metavar="NAMES",
                   help="turn on these view-layer passes for this render, comma-separated, as Blender "
                        "names them (depth,normal,mist,diffuse-direct,denoising-data,...); the .blend "
                        "is not changed; they go to the .exr (default: the passes the .blend enables)")
    g.add_argument("--cryptomatte", metavar="KINDS",
                   help="turn on Cryptomatte passes: object, material and/or asset, comma-separated "
                        "(default: those the .blend enables)")
    g.add_argument("--cache", metavar="DIR", help="subpass cache folder: reuse subpasses already rendered")
    g.add_argument("--refilter", action="store_true", help="reconstruct from the cache only; never render")
    g.add_argument("--cache-max-size", metavar="SIZE",
                   help="cap the cache folder at SIZE (500M, 20G; K/M/G/T are powers of 1024): after "
                        "each frame the least recently used frames are evicted, never one in use")
    g.add_argument("--cache-half", action="store_true",
                   help="store colour passes in half float in the cache (about half the size; "
                        "error at most 2^-11 relative per subpass); IDs, depth and data stay float")
    g.add_argument("--noise-probe", action=argparse.BooleanOptionalAction, default=True,
                   help="probe subpass 0 under two seeds; identical means noise-free: 1 sample per subpass "
                        "(default on)")
    from .denoising import DEFAULT_DENOISER, DENOISERS

    g.add_argument("--denoise", nargs="?", const=DEFAULT_DENOISER, default=None, type=_denoiser,
                   metavar="DENOISER",
                   help=f"denoise the result ({', '.join(f'{k}: {v}' for k, v in DENOISERS.items())}; "
                        f"default {DEFAULT_DENOISER}) with albedo and normal from the Denoising Data passes, "
                        "turned on for the subpasses, which move by whole pixels so that each pixel's own "
                        "samples cover the filter; the EXR's Combined is the result, Noisy Image the "
                        "filtered image and Denoise Weight the blend's weight (mode shift, no --adaptive; "
                        "docs/denoise.md)")
    lg = p.add_argument_group("log (Blender's own per-render lines are kept out of the terminal; its errors are not)")
    loud = lg.add_mutually_exclusive_group()
    loud.add_argument("--quiet", action="store_true",
                      help="print only each frame's result line ('Saved: ...'), warnings and errors")
    loud.add_argument("--verbose", action="store_true",
                      help="also print Blender's and Cycles' own lines (Read blend, each subpass's Saved:, ...)")
    lg.add_argument("--log", metavar="FILE",
                    help="write everything to FILE: our lines and Blender's, whatever --quiet says")
    lg.add_argument("--profile", metavar="FILE",
                    help="write where the time went, as JSON: process start and imports, scene open, "
                         "pattern, noise probe, per subpass Python set-up, Cycles sync, path tracing, "
                         "film and image write, EXR read, cache and reconstruction, and the final write")
    a = p.add_argument_group("adaptive (render later subpasses only where tiles still need them)")
    a.add_argument("--adaptive", action="store_true", help="turn adaptive subpasses on")
    stop = a.add_mutually_exclusive_group()
    stop.add_argument("--noise-threshold", type=float, metavar="T",
                      help=f"stop a tile when its noise, relative to its brightness, is below T: Cycles' "
                           f"adaptive threshold, so 0.01 means about what it means there (the default, "
                           f"{DEFAULT_NOISE_THRESHOLD})")
    stop.add_argument("--target-error", type=float, metavar="E",
                      help=f"instead: stop a tile when its estimated RMS error is below E (absolute, linear "
                           f"colour, e.g. {DEFAULT_TARGET_ERROR}); 0 is the exact test for noise-free scenes: "
                           f"a tile stops only where no pixel has changed")
    stop.add_argument("--budget", type=float, metavar="B",
                      help=f"instead of a threshold: B subpasses a pixel on average, shared between the tiles "
                           f"as the frame's error wants after a pilot of --min-subpasses; --subpasses is then "
                           f"the most any pixel gets (default {BUDGET_MAX_FACTOR} B)")
    stop.add_argument("--time-budget", type=float, metavar="SECONDS",
                      help="instead of a threshold: spend this long on the frame, shared the same way")
    a.add_argument("--budget-metric", default=DEFAULT_BUDGET_METRIC, metavar="M",
                   help=f"the error a budget minimises, one of {sorted(BUDGET_METRICS)} (default "
                        f"{DEFAULT_BUDGET_METRIC}: x / (1 + x), so that emitters do not take it all)")
    a.add_argument("--tile-size", type=int, default=DEFAULT_TILE_SIZE, metavar="PX",
                   help=f"tile side in pixels (default {DEFAULT_TILE_SIZE})")
    a.add_argument("--min-subpasses", type=int, default=None, metavar="K0",
                   help=f"subpasses every pixel gets first (default {DEFAULT_MIN_SUBPASSES}; a budget's pilot, "
                        f"default {DEFAULT_BUDGET_PILOT})")
    a.add_argument("--patience", type=int, default=DEFAULT_PATIENCE, metavar="R",
                   help=f"rounds in a row a tile must look done before it stops (default "
                        f"{DEFAULT_PATIENCE}; 2 is faster, and risks missing sub-pixel detail)")
    a.add_argument("--patience-near", type=int, default=DEFAULT_PATIENCE_NEAR, metavar="R",
                   help=f"the same for a tile next to one still sampling (default {DEFAULT_PATIENCE_NEAR})")
    a.add_argument("--merge", default="auto", metavar="HOW",
                   help=f"how tiles become render borders, one of {sorted(MERGE_STRATEGIES)} (default auto)")
    a.add_argument("--overhead-pixels", type=float, default=None, metavar="PX",
                   help="one Cycles render's fixed cost in pixels' worth, which the planner otherwise measures "
                        "on the frame: fixed, with a --merge other than auto, the schedule is the same on every "
                        "machine and under any load")
    a.add_argument("--subpass-map", metavar="PATH",
                   help="write the subpasses each pixel got: .png as colours, else EXR (channel Y)")
    f = p.add_argument_group("partial renders (farms: scripts/merge.py adds the partials)")
    f.add_argument("--only-subpasses", metavar="A:B",
                   help="render only subpasses A..B-1 of the K; needs --partial")
    f.add_argument("--partial", metavar="PATH",
                   help="write those subpasses' float64 sums here (.npz, addon/core/partial.py) "
                        "instead of an EXR ('#' runs become the frame number); needs --only-subpasses")


def build_render_parser(prog: str = "render.py",
                        extensions: Sequence[CommandExtension] = ()) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=RENDER_DESCRIPTION, epilog=RENDER_EPILOG,
                                formatter_class=HelpFormatter)
    add_render_arguments(p, extensions)
    return p


def cache_from_args(args):
    """The ``SubpassCache`` of --cache, --cache-max-size and --cache-half, or None without
    --cache; ValueError naming a bad size, or a cache flag given without --cache."""
    from .subpass_cache import SubpassCache, parse_size

    if not getattr(args, "cache", None):
        for flag, value in (("--cache-max-size", getattr(args, "cache_max_size", None)),
                            ("--cache-half", getattr(args, "cache_half", False))):
            if value:
                raise ValueError(f"{flag} needs --cache DIR (the cache folder it applies to)")
        return None
    size = getattr(args, "cache_max_size", None)
    return SubpassCache(args.cache, half=getattr(args, "cache_half", False),
                        max_size=None if size is None else parse_size(size))


def adaptive_from_args(args):
    """``AdaptiveSettings`` from the flags, None without --adaptive; ValueError naming a bad value."""
    given = [f for f in ("noise_threshold", "target_error", "time_budget", "budget", "subpass_map", "overhead_pixels")
             if getattr(args, f, None) is not None]
    if getattr(args, "budget_metric", DEFAULT_BUDGET_METRIC) != DEFAULT_BUDGET_METRIC:
        given.append("budget_metric")
    if not args.adaptive:
        if given:
            flag = "--" + given[0].replace("_", "-")
            raise ValueError(f"{flag} needs --adaptive")
        return None
    if args.tile_size < 4:
        raise ValueError(f"--tile-size {args.tile_size!r} must be at least 4 pixels")
    try:
        return AdaptiveSettings(noise_threshold=getattr(args, "noise_threshold", None),
                                target_error=args.target_error, time_budget=args.time_budget,
                                budget=args.budget, metric=args.budget_metric,
                                tile_size=args.tile_size, min_subpasses=args.min_subpasses,
                                patience=args.patience, patience_near=args.patience_near,
                                merge=args.merge, overhead_pixels=getattr(args, "overhead_pixels", None))
    except ValueError as exc:
        text = str(exc)
        for field in ("noise_threshold", "target_error", "time_budget", "budget", "tile_size", "min_subpasses",
                      "patience_near", "patience", "merge", "overhead_pixels"):
            text = text.replace(f"{field}=", f"--{field.replace('_', '-')} ")
        text = text.replace("metric=", "--budget-metric ").replace("a smaller min_subpasses", "a smaller --min-subpasses")
        raise ValueError(text) from None


def _denoiser(value: str) -> str:
    from .denoising import DENOISERS, check_denoiser

    try:
        return check_denoiser(value)
    except ValueError:
        hint = " (put the .blend before --denoise)" if value.endswith(".blend") else ""
        raise argparse.ArgumentTypeError(f"{value!r} is not a denoiser; choose one of {sorted(DENOISERS)}"
                                         f"{hint}") from None


def partial_range_from_args(args, settings, adaptive):
    """range(A, B) of --only-subpasses A:B (None without it); ValueError naming a bad combination."""
    if (args.only_subpasses is None) != (args.partial is None):
        given, needed = (("--only-subpasses", "--partial PATH") if args.partial is None
                         else ("--partial", "--only-subpasses A:B"))
        raise ValueError(f"{given} needs {needed}")
    if args.partial is None:
        return None
    from .partial import parse_subpass_range

    only = parse_subpass_range(args.only_subpasses, settings.subpasses)
    capabilities.check(args.mode, ["partial"] + (["adaptive"] if adaptive is not None else [])
                       + (["denoise"] if getattr(args, "denoise", None) is not None else [])
                       + error.features(settings.support, settings.error_pass))
    for flag in ("png", "subpass_map"):
        if getattr(args, flag, None) is not None:
            raise ValueError(f"--{flag.replace('_', '-')} does not apply to --partial (a partial has no image; "
                             "scripts/merge.py writes the EXR and --png)")
    return only


@dataclass(frozen=True)
class Outputs:
    """What --out, --png, --color-depth, --passes and --cryptomatte ask for, checked."""

    fmt: object  # output_formats.ImageFormat of --out
    depth: str  # its colour depth ("32" for EXR)
    switches: Tuple[str, ...]  # view-layer pass switches to turn on


def outputs_from_args(args) -> Outputs:
    """Check the output flags before anything renders; ValueError naming the value."""
    from . import passes
    from .output_formats import output_format

    switches = []
    if getattr(args, "passes", None) is not None:
        switches += passes.parse_pass_names(args.passes, "--passes")
    if getattr(args, "cryptomatte", None) is not None:
        switches += passes.parse_crypto_kinds(args.cryptomatte, "--cryptomatte")
    if getattr(args, "partial", None) is not None:  # a partial is no image: --out is not written
        if getattr(args, "color_depth", None) is not None:
            raise ValueError("--color-depth does not apply to --partial (scripts/merge.py writes the image)")
        return Outputs(None, "32", tuple(switches))
    fmt = output_format(args.out, "--out")
    depth = fmt.depth(getattr(args, "color_depth", None), "--color-depth")
    if switches and not fmt.is_exr:
        raise ValueError(f"--passes and --cryptomatte go to an EXR, but --out {args.out!r} is {fmt.label}, "
                         f"which holds the image only; write an .exr (add --png for a preview)")
    if getattr(args, "png", None) is not None and output_format(args.png, "--png").name != "PNG":
        raise ValueError(f"--png {args.png!r} must end in .png (for other formats, --out picks the format)")
    return Outputs(fmt, depth, tuple(switches))
