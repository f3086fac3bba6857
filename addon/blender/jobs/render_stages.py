"""Where one Cycles render's time goes, read from Blender's own render callbacks.

A subpass costs more than its path tracing: Python sets the camera shift, border and samples;
Cycles syncs the scene (with persistent data only what changed); it traces; then Blender finishes
the film and writes the image file.  ``StageClock`` timestamps the callbacks Blender calls in every
version this add-on supports.  ``run_blocking`` enters a job's clock around its loop; the panel's
modal render never registers it (so disabling the add-on mid-render leaves no handler behind):

- ``render_pre``: the render job starts (Python set-up before it is the caller's ``mark``);
- ``render_stats``: Cycles' status line; the first one naming a sample (``Sample 0/4``) is the
  start of path tracing, ``Finished`` its end;
- the caller's ``split`` once the render call has returned (the image is then on disk).

Should a Blender word its status lines otherwise, path tracing is the whole render call and
sync and finish read 0: the profile loses detail, never the total.
"""
from __future__ import annotations

import time
from typing import Dict, Optional

import bpy

STAGES = ("setup", "sync", "trace", "finish")


class StageClock:
    """Stage times of the renders made while entered: ``mark()`` before a render call,
    ``split()`` after it returns gives {setup, sync, trace, finish} in seconds (they sum to the
    time since ``mark``)."""

    def __init__(self):
        self._marked: Optional[float] = None
        self._pre: Optional[float] = None
        self._first_sample: Optional[float] = None
        self._finished: Optional[float] = None
        # Plain functions (``persistent`` takes no bound methods), so a file load mid-render (never
        # done by this add-on, but by a user's script) does not drop them while a job holds the clock.
        def on_pre(*_args):
            self._on_pre()

        def on_stats(text=None, *_args):
            self._on_stats(text)

        self._handlers = ((bpy.app.handlers.render_pre, bpy.app.handlers.persistent(on_pre)),
                          (bpy.app.handlers.render_stats, bpy.app.handlers.persistent(on_stats)))

    def __enter__(self) -> "StageClock":
        for handlers, fn in self._handlers:
            handlers.append(fn)
        return self

    def __exit__(self, *exc) -> None:
        for handlers, fn in self._handlers:
            if fn in handlers:
                handlers.remove(fn)

    def _on_pre(self, *_args) -> None:
        self._pre = time.perf_counter()

    def _on_stats(self, text, *_args) -> None:
        now = time.perf_counter()
        if not isinstance(text, str):
            return
        if self._first_sample is None and "Sample " in text:
            self._first_sample = now
        elif text.rstrip().endswith("Finished"):
            self._finished = now

    def mark(self) -> None:
        """The caller's set-up of the next render starts now."""
        self._marked = time.perf_counter()
        self._pre = self._first_sample = self._finished = None

    def split(self) -> Dict[str, float]:
        """The stages of the render since ``mark``, ending now."""
        end = time.perf_counter()
        start = end if self._marked is None else self._marked
        pre = self._pre if self._pre is not None else start
        first = self._first_sample if self._first_sample is not None else pre
        finished = self._finished if self._finished is not None and self._finished >= first else end
        self._marked = None
        return {"setup": pre - start, "sync": first - pre, "trace": finished - first, "finish": end - finished}
