"""Sampling patterns: N points on the unit torus [0, 1)², pure NumPy.

One entry point, ``generate(name, n, seed=None, **params)``, over one name -> class registry,
``PATTERNS``, that the Blender enum, the CLI and the core share.  Every pattern returns an (n, 2)
float64 array in [0, 1)²; distances are toroidal everywhere, so a pattern tiles the plane without
seams.  In the renderer a point (x, y) is the position inside the pixel square, x to the right,
y down; the patterns themselves know nothing about pixels.

Seeds follow the project convention (``None | int | numpy Generator``): an int gives bit-identical
output, a Generator is advanced in place.

Flags a caller can rely on:

- ``progressive``: every prefix of the output is itself a good pattern of its own size.
- ``nested``: ``generate(n, seed)`` equals ``generate(N, seed)[:n]`` for n <= N, so one long tile
  can serve every shorter request (the tile cache uses this).
- ``randomized``: the output depends on the seed (False for ``grid``).

The parts:

- ``basic``: the ``Pattern`` base class and grid, random, jittered and Halton;
- ``poisson_disk``: dart throwing at a radius chosen from n;
- ``best_candidate``: Mitchell's best candidate, exact, with its accelerator;
- ``torus``: wrapping, toroidal distance and the toroidal cell grid the last two share.
"""
from __future__ import annotations

import numpy as np

from ..registry import lookup
from .basic import Grid, Halton, Jittered, Pattern, Random, check_n, most_square_factors
from .best_candidate import BestCandidate
from .poisson_disk import RSA_JAMMING_COVERAGE, PoissonDisk, poisson_disk

__all__ = ["PATTERNS", "Pattern", "Grid", "Random", "Jittered", "Halton", "PoissonDisk", "BestCandidate",
           "RSA_JAMMING_COVERAGE", "check_n", "generate", "make", "most_square_factors", "poisson_disk"]

PATTERNS: dict[str, type] = {
    cls.name: cls for cls in (Grid, Random, Jittered, Halton, PoissonDisk, BestCandidate)
}


def make(name, **params) -> Pattern:
    """The pattern object registered as ``name``, with validated parameters."""
    return lookup(PATTERNS, name, "pattern")(**params)


def generate(name, n, seed=None, **params) -> np.ndarray:
    """(n, 2) float64 points in [0, 1)² of the pattern registered as ``name``."""
    return make(name, **params).generate(n, seed)
