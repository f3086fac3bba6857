"""The ``Pattern`` base class and the simple patterns: grid, random, jittered and Halton.

``Pattern.generate`` checks n, normalises the seed and wraps the points onto [0, 1)²; a pattern
implements only ``_generate``.  The two blue-noise patterns have modules of their own
(``poisson_disk``, ``best_candidate``).
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from ..registry import validate_params
from ..seeding import as_generator
from .torus import wrap


def check_n(n) -> int:
    """``n`` as an int, or ValueError naming it."""
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
        raise ValueError(f"n={n!r} must be a non-negative integer")
    return int(n)


def most_square_factors(n: int) -> tuple[int, int]:
    """(rows, cols) with rows * cols = n, rows the largest divisor of n not above sqrt(n)."""
    rows = math.isqrt(n)
    while n % rows:
        rows -= 1
    return rows, n // rows


class Pattern:
    """Base class: ``generate`` validates and normalises the seed, ``_generate`` does the work."""

    name = ""
    label = ""
    description = ""
    progressive = False
    nested = False
    randomized = True
    parameters: tuple = ()

    def __init__(self, **params):
        self.params = validate_params(self.name, self.parameters, params)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.items())
        return f"{type(self).__name__}({args})"

    def generate(self, n, seed=None) -> np.ndarray:
        """(n, 2) float64 points in [0, 1)²; the seed convention is in the package docstring."""
        n = check_n(n)
        rng = as_generator(seed)
        if n == 0:
            return np.empty((0, 2))
        points = np.asarray(self._generate(n, rng), dtype=np.float64)
        assert points.shape == (n, 2), (self, points.shape)
        return wrap(points)

    def _generate(self, n: int, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError


class Grid(Pattern):
    """Cell centres of a rows × cols grid, n = rows·cols with rows the largest divisor of n not
    above √n (so a prime n gives a single row), ordered row by row from the top.  Ignores the
    seed: the classic regular sampler that aliases."""

    name, label = "grid", "Grid"
    description = "Regular grid of cell centres, the most square rows x cols factorisation of n"
    randomized = False

    def _generate(self, n, rng):
        rows, cols = most_square_factors(n)
        j, i = np.divmod(np.arange(n), cols)
        return np.column_stack([(i + 0.5) / cols, (j + 0.5) / rows])


class Random(Pattern):
    """Independent uniform points (white noise)."""

    name, label = "random", "Random"
    description = "Independent uniform random points (white noise)"
    progressive = nested = True

    def _generate(self, n, rng):
        return rng.random((n, 2))


class Jittered(Pattern):
    """One uniform point in each cell of the same rows × cols grid as ``grid`` (largest divisor
    of n not above √n as rows), ordered row by row from the top."""

    name, label = "jittered", "Jittered"
    description = "One random point in each cell of the most square rows x cols grid"

    def _generate(self, n, rng):
        rows, cols = most_square_factors(n)
        j, i = np.divmod(np.arange(n), cols)
        u = rng.random((n, 2))
        return np.column_stack([(i + u[:, 0]) / cols, (j + u[:, 1]) / rows])


class Halton(Pattern):
    """Halton sequence in bases 2 and 3, scrambled by an independent random permutation of the
    digits at each digit position (random digit permutation, as scipy's ``qmc.Halton``).  The
    permutations cover every digit down to float64 resolution and do not depend on n, so the
    output is nested."""

    name, label = "halton", "Halton"
    description = "Scrambled Halton sequence in bases 2 and 3, a low-discrepancy baseline"
    progressive = nested = True

    def _generate(self, n, rng):
        out = np.empty((n, 2))
        for axis, base in enumerate((2, 3)):
            digits = math.ceil(53 * math.log(2) / math.log(base))
            perm = np.argsort(rng.random((digits, base)), axis=1)
            index = np.arange(n)
            value = np.zeros(n)
            scale = 1.0
            for k in range(digits):
                scale /= base
                index, digit = np.divmod(index, base)
                value += perm[k, digit] * scale
            out[:, axis] = value
        return out
