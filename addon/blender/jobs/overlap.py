"""Adds on a worker thread: Cycles renders subpass k + 1 while subpass k is added to the film.

One add at a time, in the order submitted, so the sums are the serial ones bit for bit.  NumPy
releases the GIL in its loops and Cycles in its render, so the two overlap; measured worth it
only when Cycles renders on a GPU (``interface.run_blocking``).
"""
from __future__ import annotations

import time
from typing import Callable


class BackgroundAdds:
    def __init__(self):
        self._worker = None
        self._in_flight = None

    @property
    def started(self) -> bool:
        """Whether a worker thread is running (it is shut down on ``close``)."""
        return self._worker is not None

    def submit(self, add: Callable, *args) -> None:
        """Run ``add(*args)`` on the worker, after the add before it has finished."""
        self.drain()
        if self._worker is None:
            from concurrent.futures import ThreadPoolExecutor

            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="custom_sampling_add")
        self._in_flight = self._worker.submit(add, *args)

    def drain(self, raise_errors: bool = True) -> None:
        """Wait for the add in flight, re-raising what it raised (one subpass later than the
        serial loop would)."""
        future, self._in_flight = self._in_flight, None
        if future is None:
            return
        try:
            future.result()
        except BaseException:
            if raise_errors:
                raise

    def close(self) -> None:
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None


def add_timed(film, sample, timings: dict, entry: dict) -> None:
    """On the worker thread: NumPy only, while Cycles (which releases the GIL) traces the next
    subpass.  The main thread reads ``timings["reconstruct"]`` only after a drain."""
    t = time.perf_counter()
    film.add(sample)
    seconds = time.perf_counter() - t
    timings["reconstruct"] += seconds
    entry["reconstruct"] = seconds
