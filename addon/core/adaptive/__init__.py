"""Spatial adaptivity: which tiles still need subpasses, and which rectangles to render for them.

Pure NumPy (no ``bpy``): the Blender layer renders the rectangles this package asks for and hands
the pixels back.  Round k renders subpass k of the progressive pattern over the tiles still
active.  Tiles only ever leave the active set, so every pixel sees a prefix 0..n-1 of the
pattern: its reconstruction is exactly the uniform one with n subpasses (``accumulation`` says
why).

The parts, in the order of a tile's life:

- ``settings``: what the user asks for (a noise threshold, an error target or a budget, tile size, patience,
  merge strategy), validated once, with the defaults and the measurements behind them.
- ``tiles``: the frame cut into tiles (``TileGrid``), and per pixel what its subpasses have shown.
- ``planner``: each round, the rectangles that render the active tiles and every pixel they
  read, built from the covers, cost model and merge strategies of ``rects``.
- ``estimate``: after the round, each active tile's estimated error (``ErrorEstimate``).
- ``retirement``: which tiles may stop: patience under a target, measured from the frame's own
  wake-ups, or a budget's share (``allocation``: the least MSE for the budget).
- ``sampler``: ``AdaptiveSampler`` runs the rounds with these; a tile allowed to stop retires
  when the next plan is partial.  ``ReplaySampler`` repeats a recorded schedule.
- ``accumulation``: ``AdaptiveAccumulation`` adds the rendered pixels and keeps each retired
  tile at the value it retired with.

The names below are what the renderer, the panel and the CLI use.
"""
from .accumulation import AdaptiveAccumulation
from .estimate import filter_reach, pixel_kernel
from .rects import rect_area
from .sampler import AdaptiveSampler, ReplaySampler, RoundReport
from .settings import (BUDGET_MAX_FACTOR, BUDGET_METRICS, DEFAULT_BUDGET_METRIC, DEFAULT_BUDGET_PILOT,
                       DEFAULT_MIN_SUBPASSES, DEFAULT_NOISE_THRESHOLD, DEFAULT_OVERHEAD_PIXELS, DEFAULT_PATIENCE, DEFAULT_PATIENCE_MIN,
                       DEFAULT_PATIENCE_NEAR, DEFAULT_TARGET_ERROR, DEFAULT_TILE_SIZE, MAX_TILE_SIZE,
                       MERGE_STRATEGIES, RENDER_OVERHEAD_SECONDS, AdaptiveSettings, overhead_pixels)

__all__ = ["BUDGET_MAX_FACTOR", "BUDGET_METRICS", "DEFAULT_BUDGET_METRIC", "DEFAULT_BUDGET_PILOT",
           "AdaptiveAccumulation", "AdaptiveSampler", "AdaptiveSettings", "DEFAULT_MIN_SUBPASSES",
           "DEFAULT_NOISE_THRESHOLD", "DEFAULT_OVERHEAD_PIXELS", "DEFAULT_PATIENCE", "DEFAULT_PATIENCE_MIN", "DEFAULT_PATIENCE_NEAR",
           "DEFAULT_TARGET_ERROR", "DEFAULT_TILE_SIZE", "MAX_TILE_SIZE", "MERGE_STRATEGIES",
           "RENDER_OVERHEAD_SECONDS", "ReplaySampler", "RoundReport", "filter_reach", "overhead_pixels",
           "pixel_kernel", "rect_area"]
