"""Ctrl-C and SIGTERM for command-line renders, the way Blender users expect them.

* The first Ctrl-C (SIGINT) or SIGTERM asks the render to stop: ``requested()`` turns true and
  the render loop stops before its next subpass (the jobs' ``cancel`` callback), between frames
  and before the output is written (``check()``).  Every finished subpass is already in the cache
  (each is published atomically as it is rendered), so the same command resumes.  The exit status
  is 128 + the signal: 130 for Ctrl-C, 143 for SIGTERM.
* A second signal stops at once: one line, the temp files of writes in flight removed
  (``in_flight``), and ``os._exit``.  Nothing in the cache can be half-written (its files are
  renamed into place complete), so it stays valid.

Why not Python's KeyboardInterrupt: Blender prints and swallows one raised inside a callback it
calls (Cycles' ``engine.render`` is one), and the render goes on; a render of 80 subpasses then
ran to its end and exited 0.  Why a watcher thread: a Python-level handler runs only when the main
thread runs Python bytecode, and the main thread spends a render inside Cycles' C++ (which releases
the GIL).  ``signal.set_wakeup_fd`` has the C-level handler write the signal number to a pipe the
moment it arrives; the thread reads it and acts, whatever the main thread is doing.

This module imports no bpy.  Handlers can only be installed from the main thread; elsewhere
``handled()`` changes nothing (the panel's modal render has Esc, and a thread has no signals).
"""
from __future__ import annotations

import contextlib
import glob
import os
import shlex
import signal
import sys
import threading
from typing import Iterator, Optional, Set

SIGNALS = (signal.SIGINT, signal.SIGTERM)
NAMES = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}


def exit_status(signum: int) -> int:
    """The shell's convention: 128 + the signal number (130 Ctrl-C, 143 SIGTERM)."""
    return 128 + int(signum)


class Interrupted(Exception):
    """Raised by ``check()`` at a stopping point once a stop was asked for."""

    def __init__(self, signum: int, where: str = ""):
        self.signum = signum
        self.where = where
        super().__init__(f"{NAMES.get(signum, f'signal {signum}')}{' ' + where if where else ''}")

    @property
    def exit_status(self) -> int:
        return exit_status(self.signum)


class _State:
    def __init__(self):
        self.signum: Optional[int] = None  # the first signal of this run, None until one came
        self.count = 0
        self.prog = "render"
        self.terminal_fd: Optional[int] = None  # a copy of stderr as it was when handlers went in
        self.temps: Set[str] = set()  # temp files being written, removed by a hard stop
        self.lock = threading.Lock()
        self.active = False
        self.hint = "run the same command to resume"  # what a hard stop says was kept


STATE = _State()


def requested() -> bool:
    """True once the first SIGINT or SIGTERM of this run arrived (the jobs' ``cancel`` callback)."""
    return STATE.signum is not None


def signum() -> Optional[int]:
    return STATE.signum


def check(where: str = "") -> None:
    """Raise ``Interrupted`` if a stop was asked for; a no-op otherwise."""
    if STATE.signum is not None:
        raise Interrupted(STATE.signum, where)


@contextlib.contextmanager
def in_flight(path, prefix: bool = False) -> Iterator[None]:
    """``path`` is a temp file being written: a hard stop removes it (a clean exit, an error or the
    normal rename does so itself).  With ``prefix``, every file whose path starts with ``path``
    (a job's temporary subpass images, named by its tag)."""
    path = glob.escape(os.fspath(path)) + "*" if prefix else glob.escape(os.fspath(path))
    with STATE.lock:
        STATE.temps.add(path)
    try:
        yield
    finally:
        with STATE.lock:
            STATE.temps.discard(path)


def resume_command(argv=None) -> str:
    """The command that was run, as the user can paste it again: ``python scripts/render.py ...``
    for a script run by Python, Blender's own argv (``blender -b ... -P ...``) otherwise."""
    argv = list(sys.argv if argv is None else argv)
    if argv and argv[0].endswith(".py"):
        argv = ["python", *argv]
    return shlex.join(argv)


def _write_terminal(text: str) -> None:
    fd = STATE.terminal_fd if STATE.terminal_fd is not None else 2
    try:
        os.write(fd, (text + "\n").encode("utf-8", "replace"))
    except OSError:
        pass


def _is_tty() -> bool:
    try:
        return os.isatty(STATE.terminal_fd if STATE.terminal_fd is not None else 2)
    except OSError:
        return False


def _hard_stop(sig: int) -> None:
    with STATE.lock:
        temps = list(STATE.temps)
    for pattern in temps:
        for path in glob.glob(pattern):
            try:
                os.unlink(path)
            except OSError:
                pass
    _write_terminal(f"\r\x1b[K{STATE.prog}: {NAMES.get(sig, sig)} again: stopped at once; {STATE.hint}"
                    if _is_tty() else f"{STATE.prog}: {NAMES.get(sig, sig)} again: stopped at once; {STATE.hint}")
    os._exit(exit_status(sig))


def _on_signal(sig: int) -> None:
    with STATE.lock:
        STATE.count += 1
        first = STATE.count == 1
        if first and STATE.signum is None:
            STATE.signum = sig
    if not first:
        _hard_stop(sig)
    # The acknowledgement only where a person is waiting at a terminal: in logs and pipes the
    # stop's one line (what was kept, how to resume) says it all.
    if _is_tty():
        _write_terminal(f"\r\x1b[K{STATE.prog}: {NAMES.get(sig, sig)}: stopping after the current subpass "
                        f"({NAMES.get(sig, sig)} again to stop at once)")


def _watch(read_fd: int) -> None:
    while True:
        try:
            data = os.read(read_fd, 64)
        except InterruptedError:
            continue
        except OSError:
            return
        if not data:  # the write end was closed: handled() is over
            return
        for sig in data:
            if sig in SIGNALS:
                _on_signal(sig)


def _python_handler(signum, _frame) -> None:
    """The Python-level half, in the main thread: it makes ``requested()`` true before the main
    thread goes on, even when the watcher thread has not run yet (a loaded machine: the main
    thread left a blocking read and reached the output's write first).  It never counts the
    signal: the watcher counts each one once, and acts on it.  No lock: the main thread may hold
    it when the handler runs, and one assignment is atomic."""
    if STATE.signum is None:
        STATE.signum = signum


@contextlib.contextmanager
def handled(prog: str = "render", hint: Optional[str] = None) -> Iterator[_State]:
    """SIGINT and SIGTERM as this module describes, for the body; the previous handlers (and
    wakeup fd) come back afterwards.  ``hint`` is what a hard stop prints after "stopped at once"
    (what was kept, how to resume).  Nested or off the main thread it changes nothing."""
    if STATE.active or threading.current_thread() is not threading.main_thread():
        yield STATE
        return
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)  # the C handler must never block on a full pipe
    previous = {}
    try:
        terminal_fd = os.dup(2)
    except OSError:
        terminal_fd = None
    STATE.__init__()
    STATE.prog, STATE.terminal_fd, STATE.active = prog, terminal_fd, True
    if hint:
        STATE.hint = hint
    try:
        for sig in SIGNALS:
            previous[sig] = signal.signal(sig, _python_handler)
        old_wakeup = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    except (ValueError, OSError):  # no signals here (an embedded interpreter that forbids them)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        os.close(read_fd)
        os.close(write_fd)
        STATE.active = False
        yield STATE
        return
    watcher = threading.Thread(target=_watch, args=(read_fd,), name="custom-sampling-signals", daemon=True)
    watcher.start()
    try:
        yield STATE
    finally:
        signal.set_wakeup_fd(old_wakeup)
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        os.close(write_fd)
        watcher.join(timeout=5)
        os.close(read_fd)
        STATE.active = False
        if STATE.terminal_fd is not None:
            os.close(STATE.terminal_fd)
            STATE.terminal_fd = None
