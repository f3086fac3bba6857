"""The Dask distributed backend of scripts/render.py (--dask ADDRESS, --workers N).

A task renders a chunk of one frame's subpasses in a worker process (``render_chunk``: the scene
opened once per worker process, ``SubpassRender(only=...)``) and returns the subpass images as
Cycles wrote them (float32).  The client adds them, in subpass order, to the Accumulator of an
ordinary ``SubpassRender`` of the same frame that renders nothing itself; so the sums see the same
images in the same order as a serial render and the image is bit-identical to it.  Frames are
tasks too: every frame's chunks are submitted at once, and frames are finished in order.

With the noise probe on (the default), subpass 0 of each frame is a task of its own that runs
the probe first, exactly as the serial render does; the frame's other chunks wait for its
verdict (noise-free: 1 sample per subpass).

Workers: one render at a time per process (Cycles in one process must not run twice at once):
tasks ask for the worker resource ``blender=1`` and take a process-wide lock as well, for a worker
started with several threads.  Local clusters are started with ``spawn`` (a worker forked from a
client that has imported bpy dies and hangs the run) and everything binds to 127.0.0.1.

This module is imported only with --dask/--workers, and by the workers that unpickle its tasks;
it imports bpy only inside tasks, after ``clean_sys_path``.
"""
from __future__ import annotations

import logging
import os
import re
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Dict, List, Optional

import dask
from distributed import Client, as_completed

from .dask_cli import CONNECT_TIMEOUT_S, FarmOptions

RETRIES = 2  # a task whose worker raised is run again; a worker that died is rescheduled by Dask
WORKER_WAIT_S = 30.0  # how long a remote scheduler may take to have a worker at all

# Blender's own script folders (bpy/5.0/scripts/modules holds a *package* named bpy, the Python
# half that needs the compiled _bpy): bpy puts them at the front of sys.path when imported, and a
# spawned worker inherits its parent's sys.path, so ``import bpy`` there finds that package first
# and fails with "No module named '_bpy'".
_BLENDER_SCRIPTS = re.compile(r"[/\\](bpy|blender)[/\\]\d+\.\d+[/\\]scripts([/\\]|$)")

_RENDER_LOCK = threading.Lock()
_OPEN_SCENE = {"key": None}


def clean_sys_path() -> List[str]:
    """Remove Blender's script folders from sys.path unless bpy is already imported here."""
    if "bpy" in sys.modules:
        return []
    gone = [p for p in sys.path if _BLENDER_SCRIPTS.search(p)]
    sys.path[:] = [p for p in sys.path if p not in gone]
    return gone


def _import_bpy():
    clean_sys_path()
    import bpy

    return bpy


# -- worker side -------------------------------------------------------------------------
def worker_versions() -> Dict[str, str]:
    """What this worker would render with; never raises (the client reports all the workers)."""
    info = {"pid": str(os.getpid())}
    try:
        from addon import __version__
        info["addon"] = __version__
    except Exception as exc:  # noqa: BLE001 - reported to the user, worker by worker
        info["error"] = f"cannot import the add-on ({type(exc).__name__}: {exc})"
        return info
    try:
        info["bpy"] = _import_bpy().app.version_string
    except Exception as exc:  # noqa: BLE001
        info["error"] = f"cannot import bpy ({type(exc).__name__}: {exc})"
    return info


def _scene(blend: str, resolution, percentage):
    """The worker's opened scene, reopened only when another file or size is asked for."""
    from addon.blender.scene_loading import apply_size_overrides, open_scene

    st = os.stat(blend)
    key = (blend, st.st_mtime_ns, st.st_size, resolution, percentage)
    if _OPEN_SCENE["key"] != key:
        _OPEN_SCENE["key"] = None
        from addon.core import render_log

        with render_log.captured():  # Blender's "Read blend:" line; its errors are passed on
            scene = open_scene(blend)
        apply_size_overrides(scene, resolution, percentage)
        _OPEN_SCENE.update(key=key, name=scene.name)
    bpy = sys.modules["bpy"]
    return bpy.data.scenes[_OPEN_SCENE["name"]]


def _test_gate(indices) -> None:
    """Tests only (CUSTOM_SAMPLING_DASK_GATE=DIR in the worker's environment): announce that this
    process holds a task, then wait until the test lets it go, so a test can kill a worker while
    it holds a task without guessing the moment."""
    gate = os.environ.get("CUSTOM_SAMPLING_DASK_GATE")
    if not gate:
        return
    (Path(gate) / f"started-{os.getpid()}-{indices[0]}").touch()
    deadline = time.monotonic() + 300  # a hang guard only
    while not (Path(gate) / "go").exists():
        if time.monotonic() > deadline:
            raise RuntimeError("test gate never opened")
        time.sleep(0.01)


def render_chunk(blend, resolution, percentage, settings, frame, indices, noise_probe=False, noise_free=None):
    """Render subpasses ``indices`` of ``frame``; their images (k, float32 array) in index order.

    ``noise_free`` is the frame's probe verdict (True: 1 sample per subpass); ``noise_probe``
    runs the probe here first (the chunk is then [0])."""
    import dataclasses

    _import_bpy()
    with _RENDER_LOCK:
        _test_gate(indices)
        t = time.perf_counter()
        from addon.blender import jobs

        if noise_free:
            settings = dataclasses.replace(settings, samples=1)
        images = []
        scene = _scene(blend, resolution, percentage)
        with jobs.SubpassRender(scene, settings, frame=frame, only=indices, noise_probe=noise_probe,
                                on_subpass=lambda k, im: images.append((k, im.copy()))) as job:
            jobs.run_blocking(job)
        return {"images": sorted(images, key=lambda x: x[0]), "noise_free": job.noise_free,
                "seconds": time.perf_counter() - t, "pid": os.getpid()}


def probe_verdict(result) -> Optional[bool]:
    return result["noise_free"]


# -- client side -------------------------------------------------------------------------
POLL_S = 0.05  # how often the wait for a task looks for a Ctrl-C
CLOSE_TIMEOUT_S = 10  # for closing the client and a local cluster; past it they are left to die


def _kill_workers(cluster) -> None:
    """Kill a local cluster's worker processes (the nannies in this process start them)."""
    import psutil

    procs = []
    for nanny in list(getattr(cluster, "workers", {}).values()):
        pid = getattr(nanny, "pid", None)
        if pid:
            try:
                proc = psutil.Process(pid)
                proc.kill()
                procs.append(proc)
            except psutil.Error:
                pass
    psutil.wait_procs(procs, timeout=CLOSE_TIMEOUT_S)


def start_local_cluster(n: int):
    """N spawned worker processes, one thread and one ``blender`` each, all on 127.0.0.1."""
    from distributed import LocalCluster

    # Forked workers of a client that imported bpy die and hang the run; spawn is Dask's default,
    # set here so a user's Dask config cannot turn it into fork.
    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn"}):
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                            scheduler_port=0, dashboard_address="127.0.0.1:0",
                            worker_dashboard_address="127.0.0.1:0", resources={"blender": 1},
                            silence_logs=logging.ERROR)


def connect(options: FarmOptions):
    """(client, cluster or None); ValueError naming the address when it cannot be reached."""
    if options.address is None:
        cluster = start_local_cluster(options.workers)
        return Client(cluster, set_as_default=True), cluster
    try:
        client = Client(options.address, timeout=CONNECT_TIMEOUT_S, security=options.security(),
                        set_as_default=True)
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"cannot reach the Dask scheduler {options.address!r} within "
                         f"{CONNECT_TIMEOUT_S:g} s ({type(exc).__name__}: {exc})") from None
    return client, None


def check_workers(client, address: str) -> int:
    """Refuse workers that cannot render what this client would: no ``blender`` resource, no bpy,
    another add-on or Blender version.  One message naming every bad worker; the worker count."""
    from addon import __version__

    import bpy

    try:
        client.wait_for_workers(1, timeout=WORKER_WAIT_S)
    except (TimeoutError, OSError):
        raise ValueError(f"no Dask worker joined the scheduler {address!r} within {WORKER_WAIT_S:g} s") from None
    workers = client.scheduler_info(n_workers=-1)["workers"]
    bad = [f"{w}: has no 'blender' resource (start it with --nthreads 1 --resources blender=1)"
           for w, info in workers.items() if not info.get("resources", {}).get("blender")]
    if not bad:
        futures = {w: client.submit(worker_versions, workers=[w], allow_other_workers=False, pure=False,
                                    resources={"blender": 1}, key=f"cs-versions-{uuid.uuid4().hex}")
                   for w in workers}
        want = {"addon": __version__, "bpy": bpy.app.version_string}
        for w, f in futures.items():
            try:
                info = f.result(timeout=120)
            except Exception as exc:  # noqa: BLE001 - e.g. the checkout is not on the worker's path
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                if "deserialization of the task graph" in first:
                    # Dask's scheduler unpickles the tasks itself, so it imports farm.dask_render too.
                    raise ValueError(f"the Dask scheduler {address!r} cannot unpickle this render's tasks: "
                                     f"start the scheduler and its workers with this checkout "
                                     f"({Path(__file__).resolve().parents[1]}) on PYTHONPATH") from None
                bad.append(f"{w}: cannot run the check ({type(exc).__name__}: {first}; start workers with "
                           f"this checkout on PYTHONPATH)")
                continue
            if "error" in info:
                bad.append(f"{w}: {info['error']}")
                continue
            diff = [f"{name} {info[name]} (this client: {want[name]})" for name in want if info[name] != want[name]]
            if diff:
                bad.append(f"{w}: version mismatch, " + ", ".join(diff))
    if bad:
        raise ValueError(f"Dask scheduler {address!r}: cannot render on " + "; ".join(bad))
    return len(workers)


class Backend:
    """A stand-in for ``jobs.render_frame`` that renders on Dask; use with ``with``.

    Every frame's tasks are submitted on the first call; each call returns its frame's output once
    all its subpasses are in (frames must be asked for in the order given)."""

    def __init__(self, options: FarmOptions, blend, resolution, percentage, frames, quiet=False):
        self.options = options
        self.blend = str(Path(blend).resolve()) if blend else None
        self.resolution, self.percentage = resolution, percentage
        self.frames = list(frames)
        self.quiet = quiet
        self.client = self.cluster = None
        self.futures = []  # the render tasks, in submission order
        self.helpers = []  # the probes' verdicts (tiny tasks the frame's chunks wait for)
        self._frame_of = {}  # task key -> frame
        self.results = {}  # frame -> {first index: result}
        self.chunks = {}  # frame -> [indices, ...]

    def __enter__(self):
        if self.blend is None:
            import bpy

            if not bpy.data.filepath:
                raise ValueError("--dask/--workers need a saved .blend file (workers open it themselves)")
            self.blend = str(Path(bpy.data.filepath).resolve())
        self.client, self.cluster = connect(self.options)
        try:
            where = self.options.address or self.cluster.scheduler_address
            self.n_workers = check_workers(self.client, where)
            self._say(f"dask: {self.n_workers} worker(s) at {where}"
                      + (f", dashboard {self.cluster.dashboard_link}" if self.cluster else ""))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        # render.py closes this from an ExitStack in `finally`, so no exception reaches here: what
        # tells an interrupted render is a task still pending or running.
        unfinished = any(not f.done() for f in self.futures + self.helpers)
        if self.client is not None:
            if self.futures:
                self.client.cancel(self.futures + self.helpers, force=True)  # Ctrl-C or an error: nothing keeps rendering
            try:
                self.client.close(timeout=CLOSE_TIMEOUT_S)
            except Exception:  # noqa: BLE001 - closing must not hide why we are leaving
                pass
        if self.cluster is not None:
            if unfinished:
                # A running task cannot be cancelled inside its worker, and a closing worker waits
                # for it (a whole chunk of Cycles renders): the local cluster's workers are this
                # process's own, so end them now (seen: Ctrl-C waited past 120 s under load).
                _kill_workers(self.cluster)
            try:
                self.cluster.close(timeout=CLOSE_TIMEOUT_S)
            except Exception:  # noqa: BLE001
                pass
        self.client = self.cluster = None
        return False

    def _say(self, text):
        if not self.quiet:
            print(text, flush=True)

    def _submit(self, settings, noise_probe: bool):
        K, size = settings.subpasses, self.options.chunk_size
        args = (self.blend, self.resolution, self.percentage, settings)
        common = dict(resources={"blender": 1}, retries=RETRIES, pure=False)
        tag = uuid.uuid4().hex[:8]
        probe = noise_probe and settings.samples > 1
        for frame in self.frames:
            verdict = None
            chunks = []
            if probe:
                f = self.client.submit(render_chunk, *args, frame, [0], True, key=f"cs-probe-{frame}-{tag}",
                                       **common)
                self.futures.append(f)
                self._frame_of[f.key] = frame
                verdict = self.client.submit(probe_verdict, f, pure=False, key=f"cs-verdict-{frame}-{tag}")
                self.helpers.append(verdict)
                chunks.append([0])
            rest = list(range(1 if probe else 0, K))
            for i in range(0, len(rest), size):
                part = rest[i:i + size]
                chunks.append(part)
                f = self.client.submit(render_chunk, *args, frame, part, False, verdict,
                                       key=f"cs-render-{frame}-{part[0]}-{part[-1]}-{tag}", **common)
                self.futures.append(f)
                self._frame_of[f.key] = frame
            self.chunks[frame] = chunks
            self.results[frame] = {}
        self._done = as_completed(self.futures)
        self._t0 = time.perf_counter()
        self._subpasses_done, self._subpasses_total = 0, K * len(self.frames)

    def __call__(self, mode, scene, settings, *, frame, noise_probe=True, **_):
        from addon.blender import jobs

        with jobs.SubpassRender(scene, settings, frame=frame, noise_probe=noise_probe) as job:
            # Workers send Combined images only: refuse passes before any worker renders.
            job.pass_info.refuse("the Dask farm backend", "render without --dask or --workers")
            if not self.futures:
                self._submit(settings, noise_probe)
            for first in [c[0] for c in self.chunks[frame]]:
                while first not in self.results[frame]:
                    self._collect_one()
                result = self.results[frame].pop(first)
                for k, image in result["images"]:
                    # The serial render's own adding step: same images, same order, same sums.
                    job.add_rendered_elsewhere(k, image, result["noise_free"])
            return job.finish()

    def _collect_one(self):
        from addon.core import interrupts

        # A first Ctrl-C or SIGTERM (addon/core/interrupts.py) stops the wait; leaving cancels
        # the unfinished tasks (__exit__).
        while not self._done.has_ready():
            interrupts.check("while the farm rendered")
            time.sleep(POLL_S)
        future = next(self._done)
        result = future.result()  # a worker's RenderError re-raises here (exit 2, its message)
        frame = self._frame_of[future.key]
        self.results[frame][result["images"][0][0]] = result
        self._subpasses_done += len(result["images"])
        elapsed = time.perf_counter() - self._t0
        left = self._subpasses_total - self._subpasses_done
        eta = elapsed / self._subpasses_done * left
        self._say(f"frame {frame} dask task {future.key.rsplit('-', 1)[0]} done on pid {result['pid']} "
                  f"({result['seconds']:.2f} s): {self._subpasses_done}/{self._subpasses_total} subpasses  "
                  f"elapsed {elapsed:.2f} s  ETA {eta:.2f} s")
