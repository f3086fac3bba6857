"""Planners: what a frame renders next, and how each rendered or cached subpass enters the film.

The job (``subpass_job.SubpassRender``) is the loop around them: it runs the noise probe first,
asks the planner for tasks, renders or loads each, and hands it back through ``deliver``.  A new
way of choosing samples (a budget, a probe of its own) is a planner, not a new job.

Subclass contract (``Planner``):

* ``bind(job)`` is called once, at the end of the job's ``__init__``; it raises ``RenderError``
  for what the planner refuses (passes over partial rectangles, a pattern it cannot stop early).
* ``opened(cache)`` is called when the cache source is open (after the noise probe); a planner
  may take earlier decisions from it (the adaptive schedule a re-filter replays).
* ``next_task()`` returns the next ``Task`` or None, None only when ``final_image`` can run.  It
  may depend on what was delivered so far, and must return the same task until it is delivered.
* ``deliver(task, image)`` takes the task's image (as the cache stores it) in the order the
  tasks were handed out.  Where ``overlappable`` is True, ``deliver`` has no effect outside the
  film, and the job may run the film's add on a worker thread while Cycles renders the next task.
* ``pending()``: the subpass indices still to come; ``check_refilter(cache)`` raises
  ``RenderError`` when the cache alone cannot give the frame; ``report(from_cache)`` calls the
  progress callback; ``final_image()``, ``subpass_counts()`` and ``metadata()`` are the result.
"""
from __future__ import annotations

import abc
from typing import List, Optional, Sequence

import numpy as np

from .interface import RenderError, Task


class Planner(abc.ABC):
    overlappable = False
    partial = False  # renders a share of the frame's subpasses (a farm task's): passes refused
    job = None

    def bind(self, job) -> None:
        self.job = job

    def opened(self, cache) -> None:
        pass

    @abc.abstractmethod
    def next_task(self) -> Optional[Task]:
        ...

    @abc.abstractmethod
    def deliver(self, task: Task, image: np.ndarray) -> None:
        ...

    @abc.abstractmethod
    def pending(self) -> List[int]:
        ...

    @abc.abstractmethod
    def check_refilter(self, cache) -> None:
        ...

    @abc.abstractmethod
    def report(self, from_cache: bool) -> None:
        ...

    @abc.abstractmethod
    def final_image(self) -> np.ndarray:
        ...

    def subpass_counts(self) -> Optional[np.ndarray]:
        return None

    def metadata(self) -> dict:
        return {}


class UniformPlanner(Planner):
    """Every subpass over the whole rendered rectangle, in index order; ``only`` (subpass
    indices) renders just those, a farm task's share of a frame, whose film then holds partial
    sums."""

    overlappable = True

    def __init__(self, subpasses: int, only: Optional[Sequence[int]] = None):
        self.subpasses = int(subpasses)
        self.only = None if only is None else sorted(set(int(k) for k in only))
        if self.only is not None and not all(0 <= k < self.subpasses for k in self.only):
            raise RenderError(f"only={list(only)!r}: subpass indices must be in 0..{self.subpasses - 1}")
        self.partial = self.only is not None

    def wanted(self) -> List[int]:
        return list(range(self.subpasses)) if self.only is None else list(self.only)

    def pending(self) -> List[int]:
        done = set(self.job.done)
        return [k for k in self.wanted() if k not in done]

    def next_task(self) -> Optional[Task]:
        pending = self.pending()
        return Task(pending[0], self.job.rect) if pending else None

    def deliver(self, task: Task, image: np.ndarray) -> None:
        self.job.add_subpass(task.subpass, image)

    def check_refilter(self, cache) -> None:
        missing = [k for k in self.wanted() if not cache.has(k)]
        if missing:
            raise RenderError(f"cannot re-filter without rendering: {cache.missing_text(missing)}")

    def report(self, from_cache: bool) -> None:
        job = self.job
        left = [k for k in self.pending() if not job.cache.has(k)]
        job.ledger.report(len(job.done), len(self.wanted()), job.ledger.mean_render() * len(left), job.frame,
                          from_cache)

    def final_image(self) -> np.ndarray:
        if self.pending():
            raise RenderError(f"subpasses {self.pending()[:8]} were not rendered")
        return self.job.film.combined.result()
