"""The Cycles seed of the references, away from the tested renders' seed."""
from __future__ import annotations

import contextlib

# A reference that shared the tested renders' light-path noise would flatter them: its error
# would correlate with theirs.  Added to the scene's Cycles seed for every reference render.
REFERENCE_SEED_OFFSET = 7919


@contextlib.contextmanager
def cycles_seed(scene, offset: int):
    """``with cycles_seed(scene, offset):`` renders with the scene's Cycles seed + ``offset``,
    then restores the seed (also on an error)."""
    seed = scene.cycles.seed
    scene.cycles.seed = seed + offset
    try:
        yield scene
    finally:
        scene.cycles.seed = seed
