"""The one seed convention of the project: ``None | int | numpy.random.Generator``.

Normalised once at each public entry point.  An int gives bit-identical output on every run; a
Generator is used (and advanced) in place so that callers can draw several sets from one stream;
None draws fresh OS entropy.
"""
from __future__ import annotations

import numbers

import numpy as np

Seed = "None | int | numpy.random.Generator"


def as_generator(seed) -> np.random.Generator:
    """Return a Generator for ``seed`` or raise ValueError naming the bad value."""
    if seed is None:
        return np.random.default_rng()
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, numbers.Integral) and not isinstance(seed, bool):
        if seed < 0:
            raise ValueError(f"seed={seed!r} must be a non-negative integer")
        return np.random.default_rng(int(seed))
    raise ValueError(f"seed={seed!r} must be None, a non-negative int or a numpy Generator")
