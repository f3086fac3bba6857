"""What a command-line render prints: our progress lines, and Blender's own output kept out of the way.

Blender writes its own lines from C, straight to file descriptors 1 and 2: ``Read blend: '...'``
when a file opens, ``Saved: '<temp folder>/cs_..._00003.exr'`` after every subpass render (256
lines for K = 256) and whatever Cycles logs.  ``captured()`` runs a Blender call with those two
descriptors pointed at one reused temporary file (``os.dup2``; stdout and stderr share its offset,
so their lines stay in order), then restores them and reads what was written:

* every line goes to the ``--log FILE``, when one is open (ours go there too, through ``say``);
* Blender's error lines (``Error: ...``, ``ERROR ...``, ``FATAL``) are passed on to stderr, so an
  error Blender printed still reaches the user;
* with ``--verbose`` everything is passed on, as if nothing had been captured.

Python code keeps printing to the terminal while Blender's descriptors are captured:
``sys.stdout``/``sys.stderr`` are swapped for streams on saved copies of the terminal's
descriptors, so our own warnings, and Python tracebacks that Blender prints through
``sys.stderr`` (a failing render handler), are not hidden.

``say(text, kind)`` is how the command line prints: ``--quiet`` keeps only ``final`` (the
``Saved: '<output>'`` result line), ``warning`` and ``error``; the default adds ``progress``,
``info`` and ``note`` (what the user should know about the result: a noise-free scene, a damaged
cache entry rendered again, the adaptive summary).  Warnings and errors go to stderr, the rest to
stdout.  On a terminal the progress lines are one line rewritten in place (``\r``); anywhere else
(a pipe, a farm's log) each is a line of its own, as farm tools parse them.
``configured(...)`` sets the level for one command run.  This module imports no bpy (it is
pure Python), so the capture can also cover bpy's own import.  Without it (the background operator,
tests, ``jobs.render_frame`` from a script) the level is ``normal``: Blender's per-render lines
hidden, errors passed on.  The panel's modal render does not come here: it prints nothing per
render.

A temporary file rather than a pipe: a pipe needs a thread to drain it (a render printing more
than the pipe's 64 KiB would block on a full pipe otherwise), and ``scripts/bench_render_log.py``
measured both per capture; the numbers are in docs/command_line.md.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import io
import os
import re
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from typing import IO, Iterator, List, Optional

LEVELS = ("quiet", "normal", "verbose")
KINDS = ("progress", "info", "note", "warning", "error", "final")

# A Blender 4.2+ log line starts with "00:02.138  render           | "; older ones have no prefix.
_PREFIX = re.compile(r"^\s*(?:\d+:\d+\.\d+\s+\S+\s+\|\s*)?")
# Cycles: "ERROR Image file '/x.png' does not exist."; the render pipeline: "Render error (...)
# cannot save: '...'"; Blender's reports: "Error: ..."; a traceback's last line: "ValueError: ...".
_ERROR = re.compile(r"\b(?:error|fatal|critical)\b|^[A-Za-z_][\w.]*(?:Error|Exception):\s", re.IGNORECASE)
_NEVER_ERRORS = ("Saved:", "Read blend:", "Info:")  # they name files, whose names may say "error"
# Blender's and Cycles' warnings are not errors, whatever they contain: at every start without a
# GPU Cycles logs "WARNING CUEW initialization failed: Error opening the library".
_WARNINGS = re.compile(r"^(?:WARNING\b|Warning:)")


def is_error_line(line: str) -> bool:
    """True for the lines of Blender's output a user must see: errors, fatal messages and the
    exception line of a traceback.  ``Saved:``, ``Read blend:``, Cycles' statistics and warnings
    are not."""
    body = line[_PREFIX.match(line).end():]
    return not body.startswith(_NEVER_ERRORS) and not _WARNINGS.match(body) and bool(_ERROR.search(body))


def _message(line: str) -> str:
    """A line without its log timestamp: the same error from every render is passed on once."""
    return line[_PREFIX.match(line).end():]


@dataclass
class _State:
    level: str = "normal"
    log: Optional[IO[str]] = None
    depth: int = 0  # captured() nesting: only the outermost one redirects
    sessions: int = 0  # configured() nesting: only the outermost one sets the level and the log
    shown: set = field(default_factory=set)  # Blender's error messages passed on (once each)
    open_line: Optional[IO[str]] = None  # the terminal whose progress line is being rewritten


STATE = _State()


@contextlib.contextmanager
def configured(*, quiet: bool = False, verbose: bool = False, log: Optional[str] = None) -> Iterator[None]:
    """One command run's logging: ``--quiet``, ``--verbose`` (not both) and ``--log FILE`` (written
    fresh; a folder that does not exist is a ValueError naming it).  The previous state comes back
    afterwards.  Nested, it changes nothing: ``scripts/render.py`` opens the session before it
    imports bpy (whose import prints, 5.2: ``Using OCIO=...``), ``command_line.run`` again."""
    if STATE.sessions:
        STATE.sessions += 1
        try:
            yield
        finally:
            STATE.sessions -= 1
        return
    if quiet and verbose:
        raise ValueError("--quiet and --verbose contradict each other; give one")
    handle = None
    if log is not None:
        folder = os.path.dirname(os.path.abspath(log))
        if os.path.isdir(log):
            raise ValueError(f"--log {log!r} is a folder; name a file")
        if not os.path.isdir(folder):
            raise ValueError(f"--log {log!r}: folder {folder!r} does not exist")
        handle = open(log, "w", encoding="utf-8", errors="replace", buffering=1)
    saved = (STATE.level, STATE.log, STATE.shown)
    STATE.level = "quiet" if quiet else "verbose" if verbose else "normal"
    STATE.log, STATE.shown = handle, set()
    STATE.sessions += 1
    try:
        yield
    finally:
        STATE.sessions -= 1
        STATE.level, STATE.log, STATE.shown = saved
        if handle is not None:
            handle.close()


def say(text: str, kind: str = "info") -> None:
    """Print one of our lines: stdout, or stderr for warnings and errors; the log gets it always."""
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r} is not one of {KINDS}")
    if STATE.log is not None and not STATE.depth:  # during a capture the print below is logged
        STATE.log.write(text + "\n")
    if STATE.level == "quiet" and kind in ("progress", "info", "note"):
        return
    stream = sys.stderr if kind in ("warning", "error") else sys.stdout
    if kind == "progress" and _isatty(stream):
        # One line, rewritten in place; cleared to its end, as the new text may be shorter.
        stream.write("\r" + text + "\x1b[K")
        stream.flush()
        STATE.open_line = stream
        return
    end_progress_line()
    print(text, file=stream, flush=True)


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def end_progress_line() -> None:
    """Finish a progress line being rewritten on a terminal, so the next line starts below it."""
    stream, STATE.open_line = STATE.open_line, None
    if stream is not None:
        try:
            stream.write("\n")
            stream.flush()
        except (AttributeError, ValueError, OSError):
            pass


def silence_exit(verbose: bool = False) -> None:
    """Point descriptors 1 and 2 at /dev/null for the rest of the process, unless ``verbose``.

    For an entry point that has printed its last line: bpy's teardown, after it, prints Blender's
    memory report ("Error: Not freed memory blocks: 1, total unfreed memory 0.29 MB" after a
    denoised render: the compositor's, not ours), which is no error of the user's render.
    Python's own streams are flushed first."""
    end_progress_line()
    _flush(sys.stdout, sys.stderr)
    if verbose:
        return
    fflush = _libc_fflush()
    if fflush is not None:
        fflush()
    global _SILENCED
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        saved = os.dup(1), os.dup(2)
    except OSError:
        return
    os.dup2(null, 1)
    os.dup2(null, 2)
    os.close(null)
    if _SILENCED is None:
        _SILENCED = saved
    else:
        os.close(saved[0])
        os.close(saved[1])


_SILENCED = None  # the descriptors silence_exit replaced


def unsilence() -> None:
    """Undo ``silence_exit``: for a process that goes on after a command (a driver that runs
    several ``blender -c`` commands in one Blender, as tests do)."""
    global _SILENCED
    if _SILENCED is not None:
        os.dup2(_SILENCED[0], 1)
        os.dup2(_SILENCED[1], 2)
        os.close(_SILENCED[0])
        os.close(_SILENCED[1])
        _SILENCED = None


# -- the C-level capture ------------------------------------------------------------------------
def _libc_fflush():
    """``fflush(NULL)``: pushes what C stdio buffered (printf to a pipe is block-buffered) to the
    descriptor it was written for, before that descriptor is switched.  None where no C library
    can be loaded (then nothing is buffered there to lose: Blender's CLOG writes unbuffered)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        fflush = libc.fflush
    except Exception:  # noqa: BLE001  OSError, AttributeError; TypeError where CDLL(None) is not allowed
        return None
    fflush.argtypes = [ctypes.c_void_p]
    return lambda: fflush(None)


class _Capture:
    """The process's reused capture file (one ``ftruncate`` per render instead of a new file)."""

    def __init__(self):
        self.fflush = _libc_fflush()
        fd, path = tempfile.mkstemp(prefix="custom_sampling_log_", suffix=".txt")
        os.unlink(path)  # nothing is left behind, whatever ends the process
        self.fd = fd


_CAPTURE: Optional[_Capture] = None


def _capture() -> _Capture:
    global _CAPTURE
    if _CAPTURE is None:
        _CAPTURE = _Capture()
    return _CAPTURE


def _flush(*streams) -> None:
    for stream in streams:
        try:
            stream.flush()
        except (AttributeError, ValueError, OSError):
            pass


class _Tee(io.TextIOBase):
    """Python's prints during a capture: to where they went before (the terminal, through a saved
    copy of its descriptor), and to the log."""

    def __init__(self, stream, log):
        self.stream, self.log = stream, log

    def write(self, text):
        self.stream.write(text)
        if self.log is not None:
            self.log.write(text)
        return len(text)

    def flush(self):
        self.stream.flush()

    def fileno(self):
        return self.stream.fileno()

    @property
    def encoding(self):
        return getattr(self.stream, "encoding", "utf-8")

    def isatty(self):
        return self.stream.isatty()


def _writes_to(stream, fd: int) -> bool:
    try:
        return stream.fileno() == fd
    except (AttributeError, ValueError, OSError, io.UnsupportedOperation):
        return False


@contextlib.contextmanager
def captured(python_to_terminal: bool = True) -> Iterator[List[str]]:
    """Run the body with Blender's C-level stdout and stderr captured (see the module docstring);
    yields the list that receives the captured lines once the body ends (for tests and callers
    that want to look at them).  ``python_to_terminal=False`` captures Python's prints as well
    and leaves ``sys.stdout``/``sys.stderr`` alone: for an import, whose modules may keep a
    reference to the stream they find."""
    lines: List[str] = []
    if STATE.depth or (STATE.level == "verbose" and STATE.log is None):
        yield lines  # nested, or --verbose with nothing to log: Blender prints as it would
        return
    streams = sys.stdout, sys.stderr
    try:
        cap = _capture()
        out_copy = os.dup(1)
    except OSError:  # no descriptor 1 (a Windows GUI Blender): nothing of Blender's shows anyway
        yield lines
        return
    try:
        saved = out_copy, os.dup(2)
    except OSError:
        os.close(out_copy)
        yield lines
        return
    _flush(*streams)
    if cap.fflush is not None:
        cap.fflush()
    os.ftruncate(cap.fd, 0)
    os.lseek(cap.fd, 0, os.SEEK_SET)  # the offset 1 and 2 will share: truncating does not move it
    terminal = []
    for stream, fd, copy in zip(streams, (1, 2), saved):
        if python_to_terminal and _writes_to(stream, fd):  # it writes to the descriptor captured: its copy
            stream = io.TextIOWrapper(io.FileIO(copy, "w", closefd=False), encoding="utf-8",
                                      errors="replace", line_buffering=True)
        terminal.append(stream)
    os.dup2(cap.fd, 1)
    os.dup2(cap.fd, 2)
    if python_to_terminal:
        sys.stdout, sys.stderr = _Tee(terminal[0], STATE.log), _Tee(terminal[1], STATE.log)
    STATE.depth += 1
    try:
        yield lines
    finally:
        STATE.depth -= 1
        _flush(*(terminal if python_to_terminal else streams))
        sys.stdout, sys.stderr = streams
        if cap.fflush is not None:
            cap.fflush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])
        os.lseek(cap.fd, 0, os.SEEK_SET)
        chunks = []
        while True:  # os.read, not os.pread: Windows has no pread
            chunk = os.read(cap.fd, 1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
        lines.extend(b"".join(chunks).decode("utf-8", "replace").splitlines())
        _deliver(lines)


def _deliver(lines: List[str]) -> None:
    if not lines:
        return
    if STATE.log is not None:
        STATE.log.write("".join(line + "\n" for line in lines))
    if STATE.level == "verbose":  # with a log: Blender's lines after the call instead of during it
        end_progress_line()
        sys.stdout.write("".join(line + "\n" for line in lines))
        sys.stdout.flush()
        return
    shown = []
    for line in lines:
        if is_error_line(line) and _message(line) not in STATE.shown:
            STATE.shown.add(_message(line))  # the log keeps every repeat
            shown.append(line)
    if shown:
        end_progress_line()
        sys.stderr.write("".join(line + "\n" for line in shown))
        sys.stderr.flush()


# -- a whole process's terminal without Blender's lines (scripts that call Blender directly) ----
# Lines only Blender prints: its log prefix ("00:02.138  render  | "), and the unprefixed lines of
# Blender 4.2 and of bpy's import and exit.
_BLENDER_LINE = re.compile(r"^\s*\d+:\d+\.\d+\s+\S+\s+\||^(?:Saved: '|Read blend: |Info: |Fra:\d|Blender quit|"
                           r"Error: Not freed memory blocks|Using OCIO=|Color management: )")


def is_blender_line(line: str) -> bool:
    """True for a line of Blender's own (not ours, not a Python traceback) that --verbose shows."""
    return bool(_BLENDER_LINE.match(line))


def _pump(read_fd: int, write_fd: int) -> None:
    """Copy ``read_fd`` to ``write_fd`` line by line (a carriage return ends a piece too, so a
    progress line rewritten in place shows as it is written), dropping Blender's lines but its
    errors (not its exit memory report)."""
    pending = b""
    while True:
        try:
            chunk = os.read(read_fd, 1 << 16)
        except InterruptedError:
            continue
        except OSError:
            chunk = b""
        if chunk:
            *pieces, pending = re.split(rb"(?<=[\r\n])", pending + chunk)
        else:  # the end: what is left is a last line without its newline
            pieces, pending = ([pending] if pending else []), b""
        keep = []
        for piece in pieces:
            text = piece.decode("utf-8", "replace").rstrip("\r\n")
            if is_blender_line(text) and (not is_error_line(text) or "Not freed memory" in text):
                continue
            keep.append(piece)
        if keep:
            try:
                os.write(write_fd, b"".join(keep))
            except OSError:
                pass
        if not chunk:
            return


@contextlib.contextmanager
def blender_lines_hidden(verbose: bool = False) -> Iterator[None]:
    """For a whole script (``scripts/kit/cli.main_exit``): descriptors 1 and 2 go through a filter
    that drops Blender's own lines (``is_blender_line``) but its errors, for this process and the
    processes it starts; with ``verbose`` nothing changes.  On leaving, the filter is drained and
    1 and 2 point at /dev/null (``silence_exit``: Blender's exit report comes after)."""
    if verbose:
        yield
        return
    _flush(sys.stdout, sys.stderr)
    pumps = []
    try:
        for fd in (1, 2):
            original = os.dup(fd)
            read_fd, write_fd = os.pipe()
            os.dup2(write_fd, fd)
            os.close(write_fd)
            t = threading.Thread(target=_pump, args=(read_fd, original), daemon=True, name=f"blender-lines-{fd}")
            t.start()
            pumps.append((fd, original, read_fd, t))
    except OSError:
        pass
    try:
        yield
    finally:
        end_progress_line()
        _flush(sys.stdout, sys.stderr)
        fflush = _libc_fflush()
        if fflush is not None:
            fflush()
        null = os.open(os.devnull, os.O_WRONLY)
        for fd, original, read_fd, t in pumps:
            os.dup2(null, fd)  # the pipe's last write end in this process: the pump sees its end
        os.close(null)
        for fd, original, read_fd, t in pumps:
            t.join(timeout=10)
            os.close(read_fd)
            os.close(original)
