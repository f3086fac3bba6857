"""matplotlib for files only (never a window), and PNGs read back as float images."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    return plt


def read_png(path: Path) -> np.ndarray:
    """A PNG as float32 (H, W, C) in [0, 1], rows top-down."""
    return pyplot().imread(str(path)).astype(np.float32)
