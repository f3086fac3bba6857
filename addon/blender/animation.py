"""Render Animation's frames: the scene's frame range and step, one EXR per frame, and Blender's
own Output options (Properties > Output > Output: Overwrite, Placeholders) with Blender's rules.

The files are the panel's Output path (``Scene.custom_sampling.output_path``, the EXR the Render
button writes) with the frame number in it: a run of ``#`` becomes the zero-padded frame number,
and a path without ``#`` gets ``_0001`` before its extension, as ``scripts/render.py --frames``
names them (``output.frame_path``).  The scene's own output path and file format
(``scene.render.filepath``, ``image_settings``) are not used: a Custom Sampling frame is always
the float EXR the panel names.

Blender's animation loop (``RE_RenderAnim``) decides per frame, just before rendering it:

* Overwrite off: a frame whose file exists (a finished frame, or another instance's empty
  placeholder) is skipped.
* Placeholders on: an empty file is created before the frame renders, so other Blender instances
  rendering the same range with Overwrite off skip it; the finished EXR replaces it atomically
  (``exr_io.published``).  When the render is cancelled or fails, the unfinished frame's
  placeholder is removed.

Two differences from Blender, both so that instances sharing a range cannot collide: the
placeholder is created with ``O_EXCL``, so of two instances reaching a frame at the same moment
only one renders it (Blender checks, then touches); and only a placeholder this render created,
and that is still empty, is removed (Blender removes any empty file at the frame's path).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, List, Optional

from ..core.exr_io import WriteError
from .output import check_writable, frame_path


def animation_frames(scene) -> List[int]:
    """frame_start..frame_end (inclusive) by frame_step, as Blender's Render Animation renders."""
    start, end, step = int(scene.frame_start), int(scene.frame_end), int(scene.frame_step)
    if step < 1:
        raise ValueError(f"frame step {step}: it must be 1 or more")
    if end < start:
        raise ValueError(f"frame range {start}-{end}: the end frame is before the start frame")
    return list(range(start, end + 1, step))


class FramePlan:
    """The frames of one Render Animation, claimed one at a time (``claim``), each then either
    ``finished`` (its EXR written) or ``release``d (cancelled or failed: its placeholder goes).

    Which frames are skipped is decided when a frame's turn comes, not up front, so frames that
    another instance finished or claimed in the meantime are skipped too."""

    def __init__(self, scene, template: str):
        """``template``: the absolute output path, ``#`` runs for the frame number.  Every frame's
        path is checked for writability now, before anything renders (``OutputError``)."""
        self.frames = animation_frames(scene)
        self.overwrite = bool(scene.render.use_overwrite)
        self.placeholders = bool(scene.render.use_placeholder)
        self.paths: Dict[int, Path] = {f: check_writable(frame_path(template, f, many_frames=True))
                                       for f in self.frames}
        self.skipped: List[int] = []
        self.finished: List[int] = []
        self.current: Optional[int] = None  # the frame claimed and not yet finished or released
        self._next = 0  # index into frames of the next frame to look at
        self._placeholder: Optional[Path] = None  # the empty file this plan created for current

    def __repr__(self):
        return (f"FramePlan(frames={self.frames[0]}..{self.frames[-1]} ({len(self.frames)}), "
                f"overwrite={self.overwrite}, placeholders={self.placeholders}, current={self.current}, "
                f"finished={self.finished}, skipped={self.skipped})")

    def path(self, frame: int) -> Path:
        return self.paths[frame]

    def _skip(self, path: Path) -> bool:
        return not self.overwrite and path.exists()

    def claim(self) -> Optional[int]:
        """The next frame to render, its placeholder created when Placeholders is on; None when
        every frame left is done or skipped."""
        if self.current is not None:
            raise RuntimeError(f"frame {self.current} is still claimed")
        while self._next < len(self.frames):
            frame = self.frames[self._next]
            self._next += 1
            path = self.paths[frame]
            if self._skip(path):
                self.skipped.append(frame)
                continue
            if self.placeholders:
                try:
                    os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
                    self._placeholder = path
                except FileExistsError:
                    if not self.overwrite:  # another instance claimed it since the check above
                        self.skipped.append(frame)
                        continue
                    # Overwrite on: Blender renders over an existing file and touches nothing.
                except OSError as exc:
                    raise WriteError(f"cannot create the placeholder {str(path)!r} for frame {frame}: "
                                     f"{exc.strerror or exc}") from exc
            self.current = frame
            return frame
        return None

    def finish(self, frame: int) -> None:
        """``frame``'s EXR is written (it replaced the placeholder)."""
        if frame != self.current:
            raise RuntimeError(f"frame {frame} is not the claimed frame {self.current}")
        self.finished.append(frame)
        self.current = self._placeholder = None

    def release(self) -> None:
        """The claimed frame did not finish: remove its placeholder, if this plan created it and it
        is still empty (a finished EXR is never empty).  Safe to call when nothing is claimed."""
        placeholder, self._placeholder, self.current = self._placeholder, None, None
        if placeholder is None:
            return
        try:
            if placeholder.stat().st_size == 0:
                placeholder.unlink()
        except FileNotFoundError:
            pass

    def position(self, frame: int) -> int:
        """1-based place of ``frame`` in the range."""
        return self.frames.index(frame) + 1

    def left_after_current(self) -> int:
        """Frames after the current one that would render if their turn came now (for the ETA)."""
        return sum(1 for f in self.frames[self._next:] if not self._skip(self.paths[f]))

    def outcome(self) -> str:
        """What the animation did, for the report: frames rendered and skipped."""
        text = f"{len(self.finished)} of {len(self.frames)} frames rendered"
        if self.finished:
            text += f" ({_ranges(self.finished)})"
        if self.skipped:
            why = "exist or are claimed" if self.placeholders else "exist"
            text += f", {len(self.skipped)} skipped because their files {why} (Overwrite is off)"
        return text


def _ranges(frames: List[int]) -> str:
    """[1, 2, 3, 7] -> '1-3, 7' (at most a few runs, then '...')."""
    runs, start, prev = [], frames[0], frames[0]
    for f in frames[1:] + [None]:
        if f is not None and f == prev + 1:
            prev = f
            continue
        runs.append(f"{start}" if start == prev else f"{start}-{prev}")
        if f is not None:
            start = prev = f
    return ", ".join(runs[:6]) + (", ..." if len(runs) > 6 else "")
