"""The subpass cache under real use: many processes at once, kill -9, full and read-only disks.

The renders are scripts/render.py (or the farm worker tests/cache_worker.py) in real subprocesses
on one 32x24 path-traced scene, 16 subpasses of 1 sample, compared bit for bit with one serial
uninterrupted render; the last tests inject failures into in-process renders.  Moments are picked
from the processes' own output (progress lines, a "ready" line, a "publishing" line), never by
waiting a while.
"""
from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from render_cli import ROOT, assert_refused, run_cli, same_bits, start_cli  # noqa: E402
from addon.blender import output  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.core import exr_io  # noqa: E402
from addon.core import subpass_cache  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402
from addon.core.subpass_cache import SubpassCache  # noqa: E402

K = 16
ARGS = ("--subpasses", K, "--samples", 1)  # 1 sample: no noise probe, so one kind of render
PROGRESS = re.compile(r"^Custom Sampling: Frame (\d+) \| Subpass (\d+)/(\d+) \| (rendered|cached)")
SUMMARY = re.compile(r"\((\d+) rendered, (\d+) from cache")


def counts(stdout: str):
    """(rendered, from cache) of each frame a render.py run wrote."""
    return [tuple(map(int, m)) for m in SUMMARY.findall(stdout)]


def hidden_files(folder):
    """Temp files (``.name.XXXXXX``) anywhere under ``folder``: what a failed write must not leave
    (an entry's ``.users`` use stamps are no temp files)."""
    return sorted(str(p) for p in folder.rglob(".*") if subpass_cache.USERS not in p.parts) \
        if folder.exists() else []


def the_entry(cache, frame=1):
    (entry,) = [e for e in SubpassCache(cache).entries() if e.fields["frame"] == frame]
    return entry


def visible_files(entry):
    return sorted(p.name for p in entry.path.iterdir() if not p.name.startswith("."))


# -- part 4: one cache folder, many processes --------------------------------------------------
FARMS = {
    # processes: (frame, subpasses); each frame's subsets are disjoint and cover all K.
    2: [(1, range(0, K, 2)), (1, range(1, K, 2))],
    4: [(1, range(0, K, 3)), (1, range(1, K, 3)), (1, range(2, K, 3)), (2, range(K))],
}


@pytest.mark.parametrize("workers", sorted(FARMS))
def test_processes_rendering_into_one_cache_folder_keep_every_subpass(lit_blend, lit_reference, tmp_path, workers):
    cache = tmp_path / "cache"
    procs = [subprocess.Popen([sys.executable, str(ROOT / "tests" / "cache_worker.py"), "--frame", str(frame),
                               "--only", ",".join(map(str, ks)), "--", str(lit_blend), *map(str, ARGS),
                               "--cache", str(cache)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for frame, ks in FARMS[workers]]
    for p in procs:  # every worker has its entry open before any stores
        for line in p.stdout:
            if line == "ready\n":
                break
        else:
            pytest.fail(f"a worker ended before it was ready: {p.wait()}")
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    logs = [p.communicate()[0] for p in procs]
    assert [p.returncode for p in procs] == [0] * workers, logs
    for (frame, ks), log in zip(FARMS[workers], logs):
        assert re.findall(r"^stored (\d+)$", log, re.M) == [str(k) for k in ks]
    expected = {frame: list(range(K)) for frame, _ in FARMS[workers]}
    found = {e.fields["frame"]: e.available() for e in SubpassCache(cache).entries()}
    assert found == expected, {f: f"{len(found.get(f, []))}/{K}" for f in expected}
    assert not hidden_files(cache)

    frames = sorted(expected)
    p = run_cli(lit_blend, *ARGS, "--cache", cache, "--refilter", "--frames", f"{frames[0]}-{frames[-1]}",
                "--out", tmp_path / "out_#.exr")
    assert p.returncode == 0, p.stderr
    assert counts(p.stdout) == [(0, K)] * len(frames)
    for f in frames:
        assert same_bits(exr_io.read_exr(tmp_path / f"out_{f}.exr")[0], lit_reference[f])

    if workers == 2:  # then damage two subpasses: noted by file, rendered again, never used
        entry = the_entry(cache)
        record = json.loads((entry.path / "subpass_00003.json").read_text())
        changed = entry.path / record["file"]
        data = bytearray(changed.read_bytes())
        data[len(data) // 2] ^= 0x01
        changed.write_bytes(bytes(data))
        lost = entry.path / json.loads((entry.path / "subpass_00006.json").read_text())["file"]
        (entry.path / "subpass_00006.json").unlink()
        p = run_cli(lit_blend, *ARGS, "--cache", cache, "--out", tmp_path / "again.exr")
        assert p.returncode == 0, p.stderr
        assert (f"cached subpass 3: file '{changed}' does not match its record's SHA-256 (changed on disk); "
                f"rendered again") in p.stdout
        assert f"cached subpass 6: file '{lost}' has no record (its write was interrupted); rendered again" in p.stdout
        assert counts(p.stdout) == [(2, K - 2)]
        assert same_bits(exr_io.read_exr(tmp_path / "again.exr")[0], lit_reference[1])
        assert the_entry(cache).available() == list(range(K)) and len(visible_files(entry)) == 1 + 2 * K


# -- part 5: kill -9 and run again ---------------------------------------------------------------
KILLS = [
    # One cache, the same command run again after each kill.  A progress line comes after its
    # subpass is rendered *and* stored, and the process goes on while the kill is on its way, so
    # a kill "after line n" lands somewhere after it.  Every run waits before it publishes its
    # output, so none can finish first however the machine schedules it; two runs are killed in
    # such a wait: between a subpass EXR and its record, and in the output write.
    "after progress line 1",
    "after progress line 4",
    "after progress line 7",
    "between an EXR and its record",
    "after progress line 13",
    "in the output write, before its rename",
]


def test_kill_9_at_six_moments_then_the_same_command_reuses_every_stored_subpass(lit_blend, lit_reference, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out.exr"
    command = (lit_blend, *ARGS, "--cache", cache, "--out", out)
    # An earlier complete output: after every kill the output path must still hold exactly it.
    exr_io.write_exr(out, np.zeros((24, 32, 4), np.float32), metadata={"earlier": True})
    earlier = out.read_bytes()
    stored, killed_temps = [], []
    for moment in KILLS:
        at_line = int(moment.split()[-1]) if moment.startswith("after") else None
        # Two subpasses past what is stored: a record this run is sure to write.
        record = f"*/subpass_{len(stored) + 2:05d}.json"
        pause = f"{record}|*/out.exr" if moment.startswith("between") else "*/out.exr"
        p = start_cli(*command, pause_before_publish=pause)
        sources, published = [], None
        for line in p.stdout:
            m = PROGRESS.match(line)
            if m:
                sources.append(m.group(4))
            if line.startswith("publishing "):
                published = line.split(" ", 1)[1].strip()
            if (m and int(m.group(2)) == at_line) or (at_line is None and published):
                break
        p.kill()
        p.wait()
        p.stdout.close()
        assert p.returncode == -signal.SIGKILL, f"the render ended before the moment '{moment}'"
        # Cycles' subpass EXR in the fast temp folder, which a killed process cannot remove.
        for left in Path(jobs.fast_temp_dir()).glob(f"cs_{p.pid}_*.exr"):
            killed_temps.append(left.name)
            left.unlink()
        # What the last kill left is reused, all of it, before anything renders.
        assert sources[:len(stored)] == ["cached"] * len(stored) and "cached" not in sources[len(stored):]
        assert out.read_bytes() == earlier
        entry = the_entry(cache)
        now = entry.available()
        assert now == list(range(len(now))) and len(now) >= len(sources), (moment, now, sources)
        if moment.startswith("between"):
            k = len(stored) + 2
            assert published == str(entry.path / f"subpass_{k:05d}.json")
            assert now == list(range(k)) and "has no record" in entry.damage(k)
        if moment.startswith("in the output"):
            assert published == str(out) and now == list(range(K))
        print(f"kill {moment}: {len(sources)} progress lines ({sources.count('cached')} cached), "
              f"{len(now)} subpasses stored")
        stored = now

    again = run_cli(*command)
    assert again.returncode == 0, again.stderr
    assert counts(again.stdout) == [(0, K)]
    assert same_bits(exr_io.read_exr(out)[0], lit_reference[1])
    # One record and one EXR per subpass: the file whose record a kill prevented is gone.
    assert the_entry(cache).available() == list(range(K)) and len(visible_files(entry)) == 1 + 2 * K
    print(f"leftover temp files: {[os.path.basename(f) for f in hidden_files(tmp_path)]}, "
          f"removed from the fast temp folder: {killed_temps}")


# -- part 6: disk full and read-only folders -----------------------------------------------------
@pytest.fixture
def tmpfs(tmp_path):
    """mount(name, size) -> a fresh tmpfs of ``size`` at tmp_path/name; skips where mounting is
    refused (not root, or a container without CAP_SYS_ADMIN)."""
    mounted = []

    def mount(name, size):
        folder = tmp_path / name
        folder.mkdir()
        p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                           capture_output=True, text=True)
        if p.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({(p.stderr or p.stdout).strip()}); the injected "
                        f"ENOSPC and chmod tests cover the error paths")
        mounted.append(folder)
        return folder

    yield mount
    for folder in reversed(mounted):
        subprocess.run(["umount", str(folder)], check=True)


def remount(folder, options):
    subprocess.run(["mount", "-o", f"remount,{options}", str(folder)], check=True)


def test_full_and_read_only_disks_are_one_error_naming_the_file_and_lose_nothing(lit_blend, lit_reference, tmpfs):
    """Real tmpfs mounts: the cache runs out of space mid-render, then turns read-only, then the
    output folder is full; each run ends in one line naming the file, exit 2, no temp file, and
    the next run reuses every subpass stored so far."""
    # 120 KiB: about 9 of the 16 subpasses (ZSTD-compressed, 5 KB each: two 4 KiB pages and a record page)
    cache, folder = tmpfs("cache", "120k"), tmpfs("out", "64k")
    out = folder / "out.exr"
    command = (lit_blend, *ARGS, "--cache", cache, "--out", out)

    p = run_cli(*command)
    m = re.search(r"^render\.py: error: cannot write the subpass cache (file|record) '(.+)': No space left on "
                  r"device$", p.stderr, re.M)
    assert m, p.stderr
    assert_refused(p, m.group(0), out)
    entry = the_entry(cache)
    stored = entry.available()
    assert m.group(2).startswith(f"{entry.path}/subpass_{len(stored):05d}") and 0 < len(stored) < K
    assert not hidden_files(cache) and not hidden_files(folder)
    assert len(visible_files(entry)) == 1 + 2 * len(stored)  # no EXR without its record
    for k in stored:  # whole: load checks the hash
        entry.load(k, json.loads((entry.path / f"subpass_{k:05d}.json").read_text())["offset"])
    files = visible_files(entry)

    remount(cache, "ro")
    p = run_cli(*command)
    remount(cache, "rw,size=2m")
    assert_refused(p, f"render.py: error: cannot write the subpass cache file '{entry.path}/"
                      f"subpass_{len(stored):05d}_", out)
    assert p.stderr.rstrip().endswith("': Read-only file system")
    assert visible_files(entry) == files and not hidden_files(cache)

    st = os.statvfs(folder)
    (folder / "filler").write_bytes(b"\0" * (st.f_bavail * st.f_frsize))  # not a byte left
    p = run_cli(*command)
    assert_refused(p, f"render.py: error: cannot write the output EXR '{out}': No space left on device", out)
    assert sorted(os.listdir(folder)) == ["filler"]
    assert entry.available() == list(range(K))  # the rest was rendered and stored before the write

    (folder / "filler").unlink()
    again = run_cli(*command)
    assert again.returncode == 0, again.stderr
    assert counts(again.stdout) == [(0, K)]
    assert same_bits(exr_io.read_exr(out)[0], lit_reference[1])
    print(f"cache full after {len(stored)} of {K} subpasses: {m.group(0)}")


def settings(**kw):
    return SamplingSettings(**{"subpasses": 4, "samples": 1, "filter": "mitchell", **kw})


def test_a_read_only_cache_folder_by_chmod_is_one_error_and_stays_as_it_was(tmp_path):
    """chmod 0555 on the entry folder mid-use (2 subpasses cached, 4 asked for), where chmod binds."""
    scene = scenes.lit_scene(32, 24)
    jobs.render_frame("shift", scene, settings(subpasses=2), cache_dir=tmp_path)
    entry = the_entry(tmp_path)
    files = visible_files(entry)
    entry.path.chmod(0o555)
    try:
        try:
            (entry.path / "probe").write_text("x")
        except PermissionError:
            pass
        else:
            (entry.path / "probe").unlink()
            pytest.skip("root with CAP_DAC_OVERRIDE writes through chmod 0555 (run under `setpriv "
                        "--bounding-set=-dac_override` to see this test bind); the read-only tmpfs test covers it")
        with pytest.raises(exr_io.WriteError, match=rf"^cannot write the subpass cache file "
                                                    rf"'{re.escape(str(entry.path))}/subpass_00002_[0-9a-f]{{16}}"
                                                    rf"\.exr': Permission denied$"):
            jobs.render_frame("shift", scene, settings(), cache_dir=tmp_path)
    finally:
        entry.path.chmod(0o755)
    assert visible_files(entry) == files and not hidden_files(tmp_path)
    again = jobs.render_frame("shift", scene, settings(), cache_dir=tmp_path)
    assert (again.rendered, again.cached) == (2, 2)


@pytest.mark.parametrize("failing", ["subpass cache file", "subpass cache record", "output EXR"])
def test_injected_disk_full_in_a_render_names_the_file_and_loses_nothing(tmp_path, monkeypatch, failing):
    """ENOSPC injected at one write of an in-process render (works without mounting anything)."""
    scene = scenes.lit_scene(32, 24)
    fresh = jobs.render_frame("shift", scene, settings())
    cache, out = tmp_path / "cache", tmp_path / "out.exr"
    real_replace, calls = os.replace, []

    def full(src, dst):
        dst = str(dst)
        hit = {"subpass cache file": dst.endswith(".exr") and "/subpass_" in dst,
               "subpass cache record": dst.endswith(".json") and "/subpass_" in dst,
               "output EXR": dst == str(out)}[failing]
        calls.append(hit)
        if hit and sum(calls) == 3 - 2 * (failing == "output EXR"):  # the third subpass, or the output
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_replace(src, dst)

    monkeypatch.setattr(exr_io.os, "replace", full)
    with pytest.raises(exr_io.WriteError) as info:
        result = jobs.render_frame("shift", scene, settings(), cache_dir=cache)
        output.write_exr(out, result.pixels, result.metadata)
    monkeypatch.undo()
    assert isinstance(info.value, ValueError) and info.value.errno == errno.ENOSPC
    entry = the_entry(cache)
    where = f"'{out}'" if failing == "output EXR" else f"'{entry.path}/subpass_00002"
    assert str(info.value).startswith(f"cannot write the {failing} {where}")
    assert str(info.value).endswith("': No space left on device")
    assert not hidden_files(tmp_path) and not out.exists()
    assert not [f for f in os.listdir(jobs.fast_temp_dir()) if f.startswith(f"cs_{os.getpid()}_")]
    stored = entry.available()
    assert stored == ([0, 1, 2, 3] if failing == "output EXR" else [0, 1])
    assert len(visible_files(entry)) == 1 + 2 * len(stored)
    again = jobs.render_frame("shift", scene, settings(), cache_dir=cache)
    assert (again.rendered, again.cached) == (4 - len(stored), len(stored))
    assert same_bits(again.pixels, fresh.pixels)
