"""Ctrl-C and SIGTERM sent to a real scripts/render.py process (addon/core/interrupts.py).

Each moment is held open by the process itself (tests/render_cli.py prints "pausing in ..." or
"publishing ..." and waits for a line on stdin), the signal is sent while it waits, and the
process is let go: so "inside a Cycles render" is inside Blender's render call, every time.
Checked each time: the exit status, the one line it prints, that the cache entry verifies (every
record's file hashes as recorded, no temp file left), and that the same command resumes to the
bits of an uninterrupted render.
"""
from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from render_cli import run_cli, same_bits, start_cli  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.core import exr_io, interrupts  # noqa: E402
from addon.core.subpass_cache import SubpassCache  # noqa: E402

K = 6
ARGS = ("--subpasses", K, "--samples", 1)
PROGRESS = re.compile(r"^Custom Sampling: Frame (\d+) \| Subpass (\d+)/(\d+) \| (rendered|cached)")


def verified(cache: Path, frame: int = 1):
    """The entry's stored subpasses, after checking each one's file against its record."""
    entries = [e for e in SubpassCache(cache).entries() if e.fields["frame"] == frame]
    if not entries:
        return []
    (entry,) = entries
    stored = entry.available()
    assert stored == list(range(len(stored))), stored
    for k in stored:
        assert entry.damage(k) is None, (k, entry.damage(k))
    temps = [p.name for p in cache.rglob(".*") if p.is_file() and ".users" not in p.parts]
    assert not temps, temps
    return stored


def stop_at(args, moment, sig=signal.SIGINT, twice=False, **pause):
    """Start render.py, wait for ``moment`` (a line prefix), send ``sig`` (twice: a second one at
    once), let it go on, and return (exit status, lines after the moment, lines before it)."""
    p = start_cli(*args, **pause)
    before = []
    for line in p.stdout:
        if line.startswith(moment):
            break
        before.append(line.rstrip("\n"))
    else:
        p.wait()
        pytest.fail(f"the render ended before {moment!r}: {before}")
    p.send_signal(sig)
    if twice:
        delivered(p.pid, sig)
        p.send_signal(sig)
    else:
        p.stdin.write("\n")
        p.stdin.flush()
    try:
        rest = p.stdout.read()
        p.wait(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    p.stdout.close()
    p.stdin.close()
    # The subpass being rendered at the moment still finishes and prints its progress line.
    return p.returncode, [line for line in rest.splitlines() if line.strip() and not PROGRESS.match(line)], before


def delivered(pid, sig, timeout=60.0):
    """Wait until ``sig`` is no longer pending for ``pid`` (/proc: ShdPnd and SigPnd): the kernel
    has handed it to the process, so a second one is a second signal, not merged into the first."""
    import time

    bit = 1 << (int(sig) - 1)
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
        if not any(int(fields[k].strip(), 16) & bit for k in ("ShdPnd", "SigPnd")):
            return
        time.sleep(0.01)
    pytest.fail(f"signal {sig} still pending for pid {pid} after {timeout} s")


def leftovers(pid):
    return list(Path(jobs.fast_temp_dir()).glob(f"cs_{pid}_*"))


def resume(args, out, lit_reference, frame=1):
    again = run_cli(*args)
    assert again.returncode == 0, again.stderr
    return same_bits(exr_io.read_exr(out)[0], lit_reference[frame]), again


@pytest.mark.parametrize("sig,status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_inside_a_cycles_render_stops_after_that_subpass(lit_blend, lit_reference, tmp_path, sig, status):
    cache, out = tmp_path / "cache", tmp_path / "out.exr"
    args = (lit_blend, *ARGS, "--cache", cache, "--out", out)
    code, rest, before = stop_at(args, "pausing in render 3", sig, pause_in_render=3)
    assert code == status, rest
    name = interrupts.NAMES[sig]
    # One line: what stopped it, what was kept, the command that resumes.  No traceback.
    assert len(rest) == 1 and not any("Traceback" in line for line in before), (before, rest)
    assert rest[0].startswith(f"render.py: stopped by {name} after 3 of {K} subpasses; ")
    assert f"kept in the cache '{cache}'" in rest[0] and "run the same command: python " in rest[0]
    assert str(out) in rest[0]  # the command names the output
    assert not out.exists()
    assert verified(cache) == [0, 1, 2]
    same, again = resume(args, out, lit_reference)
    assert same and "(3 rendered, 3 from cache" in again.stdout


def test_a_second_ctrl_c_stops_at_once_and_the_cache_stays_valid(lit_blend, lit_reference, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out.exr"
    args = (lit_blend, *ARGS, "--cache", cache, "--out", out)
    p = start_cli(*args, pause_in_render=4)
    for line in p.stdout:
        if line.startswith("pausing in render 4"):
            break
    # Held inside the render, the main thread never returns to Python: only the watcher can act.
    p.send_signal(signal.SIGINT)
    delivered(p.pid, signal.SIGINT)  # two at once would merge into one pending signal
    p.send_signal(signal.SIGINT)
    rest = p.stdout.read()
    assert p.wait(timeout=30) == 130, rest
    lines = [line for line in rest.splitlines() if line.strip()]
    assert len(lines) == 1 and "Ctrl-C again: stopped at once" in lines[0] and "Traceback" not in rest
    assert "run the same command" in lines[0]
    assert not leftovers(p.pid)  # its temporary subpass images are removed too
    assert verified(cache) == [0, 1, 2]
    assert not out.exists()
    assert resume(args, out, lit_reference)[0]


def test_a_stop_during_reconstruction_writes_nothing_and_keeps_every_subpass(lit_blend, lit_reference, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out.exr"
    args = (lit_blend, *ARGS, "--cache", cache, "--out", out)
    spec = "addon.blender.jobs.subpass_job:SubpassRender.finish"
    code, rest, _ = stop_at(args, f"pausing in {spec}", pause_in=[spec])
    assert code == 130 and len(rest) == 1 and "stopped by Ctrl-C" in rest[0], rest
    assert not out.exists()
    assert verified(cache) == list(range(K))
    same, again = resume(args, out, lit_reference)
    assert same and f"(0 rendered, {K} from cache" in again.stdout


def test_a_stop_during_the_exr_write_finishes_that_write_and_says_so(lit_blend, lit_reference, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out.exr"
    args = (lit_blend, *ARGS, "--cache", cache, "--out", out)
    code, rest, _ = stop_at(args, "publishing ", pause_before_publish="*/out.exr")
    assert code == 130, rest
    assert rest[0].startswith("Saved: ") and len(rest) == 2, rest
    assert f"the output '{out}' was written complete" in rest[1]
    assert same_bits(exr_io.read_exr(out)[0], lit_reference[1])  # complete, never half a file
    assert verified(cache) == list(range(K))


def test_a_stop_during_denoising_keeps_the_cache_and_resumes_to_the_same_image(lit_blend, tmp_path):
    cache, out, ref = tmp_path / "cache", tmp_path / "out.exr", tmp_path / "ref.exr"
    p = run_cli(lit_blend, *ARGS, "--denoise", "--out", ref, "--quiet")
    assert p.returncode == 0, p.stderr
    args = (lit_blend, *ARGS, "--denoise", "--cache", cache, "--out", out)
    spec = "addon.blender.denoise:denoise"
    code, rest, before = stop_at(args, f"pausing in {spec}", pause_in=[spec])
    assert code == 130 and len(rest) == 1 and "stopped by Ctrl-C" in rest[0], rest
    assert not any("Saved: '/" in line and "cs_denoise" in line for line in before + rest)
    assert not out.exists()
    assert verified(cache) == list(range(K))
    again = run_cli(*args)
    assert again.returncode == 0, again.stderr
    assert same_bits(exr_io.read_exr(out)[0], exr_io.read_exr(ref)[0])


def test_a_stop_between_frames_keeps_the_finished_frames_and_names_the_missing(lit_blend, lit_reference, tmp_path):
    cache = tmp_path / "cache"
    args = (lit_blend, *ARGS, "--frames", "1-2", "--cache", cache, "--out", tmp_path / "out_#.exr")
    code, rest, _ = stop_at(args, "publishing ", pause_before_publish="*/out_1.exr")
    assert code == 130, rest
    assert "frames written: 1; missing: 2" in rest[-1], rest
    assert same_bits(exr_io.read_exr(tmp_path / "out_1.exr")[0], lit_reference[1])
    assert not (tmp_path / "out_2.exr").exists()
    assert verified(cache, 1) == list(range(K)) and verified(cache, 2) == []
    again = run_cli(*args)
    assert again.returncode == 0, again.stderr
    assert same_bits(exr_io.read_exr(tmp_path / "out_2.exr")[0], lit_reference[2])


def test_without_a_cache_the_stop_says_nothing_was_kept(lit_blend, tmp_path):
    out = tmp_path / "out.exr"
    code, rest, _ = stop_at((lit_blend, *ARGS, "--out", out), "pausing in render 2", pause_in_render=2)
    assert code == 130 and len(rest) == 1, rest
    assert "no subpass was kept (no --cache DIR" in rest[0]
    assert not out.exists()


def test_blender_binary_style_argv_is_the_resume_command():
    assert interrupts.resume_command(["scripts/render.py", "a b.blend", "--out", "x.exr"]) == \
        "python scripts/render.py 'a b.blend' --out x.exr"
    assert interrupts.resume_command(["blender", "-b", "s.blend", "-P", "scripts/render.py", "--", "--quiet"]) == \
        "blender -b s.blend -P scripts/render.py -- --quiet"


def test_handlers_are_put_back_after_a_run():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with interrupts.handled("t"):
        assert signal.getsignal(signal.SIGINT) is not before[0]
        assert not interrupts.requested()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    code = subprocess.run([sys.executable, "-c", "import signal, os, sys; sys.path.insert(0, '.');"
                           "from addon.core import interrupts\n"
                           "with interrupts.handled('t'):\n"
                           "    os.kill(os.getpid(), signal.SIGTERM)\n"
                           "    import time; t = time.time()\n"
                           "    while not interrupts.requested() and time.time() - t < 10: time.sleep(0.01)\n"
                           "    sys.exit(interrupts.exit_status(interrupts.signum()) if interrupts.requested() else 1)"],
                          cwd=Path(__file__).resolve().parents[2], timeout=60).returncode
    assert code == 143


def test_a_stopped_farm_partial_writes_no_partial_and_keeps_its_subpasses(lit_blend, tmp_path):
    cache, part = tmp_path / "cache", tmp_path / "p_0.npz"
    args = (lit_blend, *ARGS, "--only-subpasses", "0:4", "--partial", part, "--cache", cache)
    code, rest, _ = stop_at(args, "pausing in render 2", signal.SIGTERM, pause_in_render=2)
    assert code == 143 and len(rest) == 1 and "stopped by SIGTERM after 2 of" in rest[0], rest
    assert not part.exists() and verified(cache) == [0, 1]
    again = run_cli(*args)
    assert again.returncode == 0 and part.is_file(), again.stderr
    assert "(partial: subpasses 0:4 of 6; 2 rendered, 2 from cache" in again.stdout
