"""The subpass files a job reads: the EXR Cycles wrote, and what the cache gives back.

Each becomes the Combined RGBA image and, when the frame renders passes, the other planes of the
rendered view layer (layer prefix stripped).  Every file's plane names and header are described to
the film (``Film.describe_file``), which builds its pass reconstructors from the first and merges
every Cryptomatte manifest.
"""
from __future__ import annotations

import glob
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ...core import exr_io
from ...core.film import Film, FilmError, split_layer_planes
from .interface import RenderError, Task

Planes = Optional[dict]


class SubpassFiles:
    """Reads a frame's subpass files for ``film``; ``layer`` is the rendered view layer's name
    when the frame has passes (multilayer files), None for Combined-only RGBA files."""

    def __init__(self, film: Film, layer: Optional[str]):
        self.film = film
        self.layer = layer

    def read(self, path: Path, task: Task) -> Tuple[np.ndarray, Planes]:
        """The image and planes Cycles wrote for ``task`` at ``path``; RenderError naming what is
        missing or the wrong size."""
        if not path.exists():
            raise RenderError(f"Cycles wrote no image for {task} (expected {str(path)!r})")
        if self.layer is not None:
            planes, header = exr_io.read_planes(path)
            return self.split(planes, header, task, f"the image Cycles wrote for {task}")
        image, _, _ = exr_io.read_exr(path)
        x0, y0, x1, y1 = task.rect
        if image.shape[:2] != (y1 - y0, x1 - x0) or image.shape[2] < 4:
            raise RenderError(
                f"{task} came back {image.shape[1]}x{image.shape[0]}x{image.shape[2]}, "
                f"expected {x1 - x0}x{y1 - y0} RGBA"
            )
        return image[:, :, :4], None

    def load(self, entry, k: int, offset, task: Task) -> Tuple[np.ndarray, Planes]:
        """Cached subpass ``k`` (CorruptCacheFile when its files are damaged)."""
        if self.layer is None:
            return entry.load(k, offset)[:, :, :4], None
        planes, header = entry.load_planes(k, offset)
        return self.split(planes, header, task, f"cached subpass {k}")

    def split(self, planes: dict, header: dict, task: Task, what: str) -> Tuple[np.ndarray, dict]:
        """A multilayer file's planes -> (Combined RGBA, the layer's other planes)."""
        try:
            image, rest = split_layer_planes(planes, self.layer)
        except FilmError as exc:
            raise RenderError(f"{what} {exc}") from exc
        x0, y0, x1, y1 = task.rect
        if image.shape[:2] != (y1 - y0, x1 - x0):
            raise RenderError(f"{what} is {image.shape[1]}x{image.shape[0]}, expected "
                              f"{x1 - x0}x{y1 - y0}")
        try:
            self.film.describe_file(list(rest), header)
        except FilmError as exc:
            raise RenderError(f"{what}: {exc}") from exc
        return image, rest


class TempImages:
    """The EXRs Cycles writes for one job, in a fast temporary folder, named by the job's tag.
    Entered, a hard stop (a second Ctrl-C) removes them; leaving removes them too."""

    def __init__(self, temp_dir, tag: str):
        self.dir = Path(temp_dir)
        self.tag = tag
        self._flight = None

    def named(self, name: str) -> Path:
        return self.dir / f"{self.tag}_{name}.exr"

    def path(self, k: int) -> Path:
        return self.named(f"{k:05d}")

    def probe_path(self, i: int) -> Path:
        return self.named(f"probe{i}")

    def __enter__(self) -> "TempImages":
        from ...core import interrupts

        self._flight = interrupts.in_flight(self.dir / self.tag, prefix=True)
        self._flight.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.remove()
        finally:
            flight, self._flight = self._flight, None
            if flight is not None:
                flight.__exit__(None, None, None)

    def remove(self) -> None:
        for p in self.dir.glob(f"{glob.escape(self.tag)}_*.exr"):
            p.unlink(missing_ok=True)
