"""scripts/render.py on Dask distributed (--workers N, --dask ADDRESS): real schedulers and workers.

Every cluster here is real processes bound to 127.0.0.1: a LocalCluster that render.py (or this
test process) starts, or ``dask scheduler`` / ``dask worker`` subprocesses.  The renders are tiny
(32x24, K = 6, N = 2) and compared with a serial render.py run pixel for pixel (bit-identical:
the client adds the workers' subpass images in subpass order into the same Accumulator).

To act at a moment inside a task (kill the worker holding it, press Ctrl-C) without sleeping,
the workers get CUSTOM_SAMPLING_DASK_GATE=DIR: a task writes DIR/started-PID-K, then waits until
DIR/go exists (farm/dask_render.py, ``_test_gate``).
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from render_cli import ROOT, RENDER, run_cli  # noqa: E402

BLEND = ROOT / "blend" / "interior.blend"
SCENE = [str(BLEND), "--resolution", "32x24", "--subpasses", "6", "--samples", "2"]
DASK = Path(sys.executable).with_name("dask")


def wait_for(predicate, what, timeout=120.0):
    """Poll observable state; the timeout is a hang guard, never a timing assumption."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def pixels(path):
    sys.path.insert(0, str(ROOT))
    from addon.core import exr_io

    image, _, meta = exr_io.read_exr(path)
    return image, meta


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The serial render of frames 1 and 2 that every Dask render must equal."""
    out = tmp_path_factory.mktemp("serial")
    p = run_cli(*SCENE, "--frames", "1-2", "--quiet", "--out", out / "f#.exr")
    assert p.returncode == 0, p.stderr
    return {f: pixels(out / f"f{f}.exr")[0] for f in (1, 2)}


class Processes:
    """Subprocesses of one test, killed (by their own pids) at its end."""

    def __init__(self, tmp_path):
        self.tmp, self.procs = tmp_path, []

    def start(self, cmd, env=None, **kw):
        p = subprocess.Popen([str(c) for c in cmd], env={**os.environ, **(env or {})}, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, **kw)
        self.procs.append(p)
        return p

    def scheduler(self):
        f = self.tmp / "scheduler.json"
        # The scheduler unpickles the tasks, so it imports farm.dask_render too.
        self.start([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address",
                    "127.0.0.1:0", "--scheduler-file", f], env={"PYTHONPATH": str(ROOT)})
        import json

        return wait_for(lambda: f.exists() and f.stat().st_size and json.loads(f.read_text())["address"],
                        "the scheduler file")

    def worker(self, address, env=None, resources=True):
        cmd = [DASK, "worker", address, "--no-nanny", "--nthreads", "1", "--host", "127.0.0.1",
               "--dashboard-address", "127.0.0.1:0"]
        return self.start(cmd + (["--resources", "blender=1"] if resources else []),
                          env={"PYTHONPATH": str(ROOT), **(env or {})})

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=60)


@pytest.fixture
def procs(tmp_path):
    ps = Processes(tmp_path)
    yield ps
    ps.close()


def wait_workers(address, n):
    from distributed import Client

    with Client(address, timeout=60, set_as_default=False) as c:
        c.wait_for_workers(n, timeout=120)


# -- flags -------------------------------------------------------------------------------
def _args(**kw):
    base = dict(dask=None, workers=None, chunk_size=None, tls_ca_file=None, tls_cert=None, tls_key=None)
    return argparse.Namespace(**{**base, **kw})


def test_farm_flags_checked_and_tls_security_built(tmp_path):
    from farm import dask_cli

    assert dask_cli.options_from_args(_args()) is None
    for kw, message in [(dict(chunk_size=2), "--chunk-size 2 needs --dask"),
                        (dict(workers=0), "--workers 0 must be at least 1"),
                        (dict(workers=2, chunk_size=0), "--chunk-size 0 must be at least 1"),
                        (dict(dask="scheduler:8786"), "--dask 'scheduler:8786' must look like"),
                        (dict(dask="tcp://h:1", tls_cert="c.pem"), "needs a tls:// scheduler address"),
                        (dict(workers=2, tls_key="k.pem"), "--tls-key is for a remote tls://"),
                        (dict(dask="tls://h:1", tls_ca_file="ca.pem"), "needs --tls-cert too"),
                        (dict(dask="tls://h:1", tls_ca_file="ca", tls_cert="c", tls_key="k"), "'ca' is not a file")]:
        with pytest.raises(ValueError, match=message):
            dask_cli.options_from_args(_args(**kw))
    pems = {}
    for name in ("ca", "cert", "key"):
        pems[name] = tmp_path / f"{name}.pem"
        pems[name].write_text("not parsed until a connection is made\n")
    opts = dask_cli.options_from_args(_args(dask="tls://farm.example:8786", tls_ca_file=str(pems["ca"]),
                                            tls_cert=str(pems["cert"]), tls_key=str(pems["key"])))
    sec = opts.security()
    assert (sec.tls_ca_file, sec.tls_client_cert, sec.tls_client_key) == (str(pems["ca"]), str(pems["cert"]),
                                                                         str(pems["key"]))
    assert sec.require_encryption
    assert dask_cli.options_from_args(_args(dask="tcp://127.0.0.1:8786")).security() is None
    assert opts.chunk_size == dask_cli.DEFAULT_CHUNK_SIZE


def test_unreachable_scheduler_is_one_message(tmp_path):
    with socket.socket() as s:  # a port nothing listens on: bound, never listened
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
        out = tmp_path / "x.exr"
        p = run_cli(*SCENE, "--dask", address, "--out", out)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert f"cannot reach the Dask scheduler {address!r}" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()


# -- the two traps of workers spawned by a client that imported bpy -----------------------
def test_blender_script_folders_on_sys_path_break_bpy_until_cleaned():
    """A spawned worker inherits sys.path with Blender's script folders in front: the package bpy
    in scripts/modules shadows the real module.  Shown here in a plain subprocess, then fixed."""
    code = ("import sys, glob, importlib.util;"
            "root = importlib.util.find_spec('bpy').submodule_search_locations[0];"
            "sys.path[:0] = glob.glob(root + '/*/scripts/modules') + glob.glob(root + '/*/scripts/startup');"
            "{fix}"
            "import bpy; print('bpy', bpy.app.version_string)")
    broken = subprocess.run([sys.executable, "-c", code.format(fix="")], capture_output=True, text=True,
                            timeout=120)
    assert broken.returncode != 0 and "No module named '_bpy'" in broken.stderr, broken.stderr
    fixed = subprocess.run([sys.executable, "-c", code.format(
        fix="sys.path.insert(0, %r); from farm.dask_render import clean_sys_path; clean_sys_path();" % str(ROOT))],
        capture_output=True, text=True, timeout=120)
    assert fixed.returncode == 0 and "bpy 5.0" in fixed.stdout, fixed.stderr


def test_local_cluster_after_bpy_binds_only_localhost():
    """This process imports bpy first (a forked worker would die and hang, a spawned one without
    the sys.path clean-up could not import bpy); the workers still check in with bpy, and every
    listening socket of the scheduler, workers, nannies and dashboards is on 127.0.0.1."""
    import bpy  # noqa: F401  the trap's precondition
    import psutil
    from distributed import Client

    from farm.dask_render import check_workers, start_local_cluster

    with start_local_cluster(2) as cluster, Client(cluster, set_as_default=False) as client:
        assert check_workers(client, cluster.scheduler_address) == 2
        infos = client.run(os.getpid)
        me = psutil.Process()
        pids = {me.pid} | {c.pid for c in me.children(recursive=True)}
        assert set(infos.values()) <= pids
        listening = [(pid, c.laddr) for pid in pids for c in psutil.Process(pid).net_connections("inet")
                     if c.status == psutil.CONN_LISTEN]
        worker_ports = {(pid, addr.port) for pid, addr in listening if pid in infos.values()}
        # Each worker listens at least twice (its comm port and its dashboard); the scheduler too.
        assert len(worker_ports) >= 4 and len(listening) >= 6, listening
        assert all(addr.ip == "127.0.0.1" for _, addr in listening), listening


# -- renders ------------------------------------------------------------------------------
def test_workers_render_frames_bit_identical_to_serial(tmp_path, serial):
    p = run_cli(*SCENE, "--frames", "1-2", "--workers", "2", "--chunk-size", "2", "--out", tmp_path / "d#.exr")
    assert p.returncode == 0, p.stderr
    assert "ETA" in p.stdout and "dask: 2 worker(s) at tcp://127.0.0.1:" in p.stdout
    for f in (1, 2):
        image, meta = pixels(tmp_path / f"d{f}.exr")
        assert image.dtype == serial[f].dtype and np.array_equal(image, serial[f]), f
        assert meta["subpasses_rendered"] == 6 and meta["frame"] == f


def _markers(gate):
    return sorted(p.name for p in gate.glob("started-*"))


def test_killed_worker_task_is_retried_elsewhere(tmp_path, procs, serial):
    gate = tmp_path / "gate"
    gate.mkdir()
    address = procs.scheduler()
    workers = [procs.worker(address, env={"CUSTOM_SAMPLING_DASK_GATE": str(gate)}) for _ in range(2)]
    wait_workers(address, 2)
    out = tmp_path / "d.exr"
    render = procs.start([sys.executable, RENDER, *SCENE, "--frames", "1", "--dask", address, "--chunk-size", "2",
                          "--out", out])
    first = wait_for(lambda: _markers(gate) or render.poll() is not None, "a task to start")
    assert render.poll() is None, "render.py ended before any task started"
    first = first[0]
    _, pid, k = first.split("-")
    victim = next(w for w in workers if w.pid == int(pid))
    victim.kill()  # it holds task k, held at the gate: killed mid-task
    victim.wait(timeout=60)
    (gate / "go").touch()
    assert render.wait(timeout=300) == 0
    image, meta = pixels(out)
    assert np.array_equal(image, serial[1])
    # The killed task ran again, in the other worker.
    reran = [m for m in _markers(gate) if m.endswith(f"-{k}") and m != first]
    assert reran and all(int(m.split("-")[1]) != victim.pid for m in reran), _markers(gate)


def test_ctrl_c_cancels_and_writes_nothing(tmp_path):
    gate = tmp_path / "gate"
    gate.mkdir()
    out = tmp_path / "d.exr"
    # Ctrl-C as a terminal sends it.  A test run started in the background (`cmd &` in a script,
    # as CI may be) inherits SIGINT ignored, and Python then never raises KeyboardInterrupt: the
    # child gets the default disposition back, as in a terminal.
    render = subprocess.Popen([sys.executable, str(RENDER), *SCENE, "--workers", "1", "--out", str(out)],
                              env={**os.environ, "CUSTOM_SAMPLING_DASK_GATE": str(gate)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        wait_for(lambda: _markers(gate) or render.poll() is not None, "a task to start")
        assert render.poll() is None, render.communicate()
        render.send_signal(signal.SIGINT)
        _, err = render.communicate(timeout=120)
    finally:
        if render.poll() is None:
            render.kill()
    assert render.returncode == 130, err
    assert "stopped by Ctrl-C" in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob("*.exr*"))


def test_ctrl_c_at_a_terminal_stops_the_client_and_its_workers_quietly(tmp_path):
    """A terminal sends Ctrl-C to its whole process group: the client and the local cluster's
    worker processes at once.  One line, exit 130, no traceback from any of them."""
    gate = tmp_path / "gate"
    gate.mkdir()
    out = tmp_path / "d.exr"
    render = subprocess.Popen([sys.executable, str(RENDER), *SCENE, "--workers", "1", "--out", str(out)],
                              env={**os.environ, "CUSTOM_SAMPLING_DASK_GATE": str(gate)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        wait_for(lambda: _markers(gate) or render.poll() is not None, "a task to start")
        assert render.poll() is None, render.communicate()
        os.killpg(render.pid, signal.SIGINT)
        stdout, err = render.communicate(timeout=120)
    finally:
        if render.poll() is None:
            os.killpg(render.pid, signal.SIGKILL)
    assert render.returncode == 130, err
    assert err.strip().splitlines() == ["render.py: stopped by Ctrl-C; no subpass was kept (no --cache DIR; "
                                        "give one to make a render resumable)"], err
    assert "Traceback" not in stdout + err and "Read blend" not in stdout
    assert not out.exists()


def test_workers_without_bpy_or_of_another_version_refused(tmp_path, procs):
    # A worker whose Python has no bpy: a folder first on its path whose ``bpy`` fails to import,
    # as on a Python without bpy (installing a second venv would cost minutes).
    nobpy = tmp_path / "nobpy" / "bpy"
    nobpy.mkdir(parents=True)
    (nobpy / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'bpy'\")\n")
    # A worker with another add-on version: a copy of the add-on with its version changed.
    other = tmp_path / "other"
    shutil.copytree(ROOT / "addon", other / "addon", ignore=shutil.ignore_patterns("wheels", "__pycache__"))
    shutil.copytree(ROOT / "farm", other / "farm", ignore=shutil.ignore_patterns("__pycache__"))
    init = other / "addon" / "__init__.py"
    text = init.read_text()
    assert '"version": (' in text
    init.write_text(text.replace('"version": (', '"version": (99, ', 1))
    address = procs.scheduler()
    procs.worker(address, env={"PYTHONPATH": f"{nobpy.parent}{os.pathsep}{ROOT}"})
    procs.worker(address, env={"PYTHONPATH": str(other)})
    wait_workers(address, 2)
    out = tmp_path / "x.exr"
    p = run_cli(*SCENE, "--dask", address, "--out", out)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "cannot import bpy (ModuleNotFoundError: No module named 'bpy')" in p.stderr
    assert "version mismatch, addon 99." in p.stderr and address in p.stderr
    assert not out.exists()
