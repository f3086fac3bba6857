"""What a newcomer sees from scripts/render.py: the lines it prints, the file it writes, its help.

Real render.py processes on a 32x24 scene; on a terminal through a real pseudo-terminal.
"""
from __future__ import annotations

import os
import pty
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from render_cli import RENDER, assert_refused, run_cli  # noqa: E402
from addon.core import exr_io  # noqa: E402

K = 4
FAST = ("--subpasses", K, "--samples", 1)


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "lit.blend"
    scenes.lit_scene(32, 24)
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def lines(text):
    return [line for line in text.splitlines() if line.strip()]


def test_default_prints_one_line_per_subpass_and_the_result_and_nothing_of_blenders(blend, tmp_path):
    p = run_cli(blend, *FAST, "--out", tmp_path / "a.exr")
    assert p.returncode == 0, p.stderr
    out = lines(p.stdout)
    assert len(out) == K + 1 and all(" | Subpass " in line for line in out[:K]), out
    assert out[-1].startswith(f"Saved: '{tmp_path / 'a.exr'}'")
    assert p.stderr == ""  # no CUEW warning, no memory report at exit


def test_quiet_prints_the_result_line_only_even_when_denoising(blend, tmp_path):
    for extra in ((), ("--denoise",), ("--cache", tmp_path / "c")):
        p = run_cli(blend, *FAST, *extra, "--out", tmp_path / "q.exr", "--quiet")
        assert p.returncode == 0, p.stderr
        assert len(lines(p.stdout)) == 1 and p.stdout.startswith("Saved: '"), (extra, p.stdout)
        assert p.stderr == "", (extra, p.stderr)  # "Saved: '.../cs_denoise_...'", "Not freed memory blocks"


def test_on_a_terminal_the_progress_is_one_line_rewritten_in_place(blend, tmp_path):
    pid, fd = pty.fork()
    if pid == 0:  # the child: render.py with the pseudo-terminal as its stdout and stderr
        os.execv(sys.executable, [sys.executable, str(RENDER), str(blend), *map(str, FAST),
                                  "--out", str(tmp_path / "t.exr")])
    chunks = []
    while True:
        try:
            data = os.read(fd, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    text = b"".join(chunks).decode()
    rows = [r for r in text.split("\r\n") if r]  # the terminal's line ends
    assert len(rows) == 2, rows  # the progress line, then the result
    shown = [part for part in rows[0].split("\r") if part]  # each rewrite of the line
    assert len(shown) == K and all(part.endswith("\x1b[K") for part in shown), shown
    assert [f"Subpass {k}/{K} | rendered" in part for k, part in enumerate(shown, 1)] == [True] * K
    assert rows[1].startswith("Saved: '")


MAGIC = {".png": b"\x89PNG", ".jpg": b"\xff\xd8\xff", ".jpeg": b"\xff\xd8\xff", ".tif": b"II*\x00",
         ".exr": b"\x76\x2f\x31\x01"}


def test_the_extension_picks_the_format(blend, tmp_path):
    cache = tmp_path / "cache"
    for ext, magic in MAGIC.items():
        out = tmp_path / f"x{ext}"
        p = run_cli(blend, *FAST, "--cache", cache, "--out", out, "--quiet")
        assert p.returncode == 0, p.stderr
        assert out.read_bytes()[:len(magic)] == magic, ext
    p = run_cli(blend, *FAST, "--cache", cache, "--out", tmp_path / "d.png", "--color-depth", "16", "--quiet")
    assert p.returncode == 0, p.stderr
    head = (tmp_path / "d.png").read_bytes()[:32]
    assert head[24] == 16  # IHDR bit depth
    assert (tmp_path / "x.png").read_bytes()[24] == 8


@pytest.mark.parametrize("flags,message", [
    (("--out", "{t}/x.pgn"), "--out '{t}/x.pgn' has extension '.pgn'; the extension picks the format, one of "
                              ".exr, .png, .jpg, .jpeg, .tif, .tiff"),
    (("--out", "{t}/x"), "has no extension"),
    (("--out", "{t}/x.jpg", "--color-depth", "16"), "--color-depth 16: JPEG is written with 8 bits, not 16"),
    (("--out", "{t}/x.png", "--passes", "depth"), "--passes and --cryptomatte go to an EXR"),
    (("--out", "{t}/x.exr", "--passes", "depth,dpth"), "--passes: 'dpth' is not a pass; choose from "),
    (("--out", "{t}/x.exr", "--cryptomatte", "objects"), "--cryptomatte: 'objects' is not a pass; choose from "
                                                         "object, material, asset"),
    (("--out", "{t}/x.exr", "--png", "{t}/p.jpg"), "--png '{t}/p.jpg' must end in .png"),
])
def test_bad_outputs_are_refused_before_anything_renders(blend, tmp_path, flags, message):
    t = str(tmp_path)
    p = run_cli(blend, *FAST, *(f.format(t=t) for f in flags))
    assert p.returncode == 2 and message.format(t=t) in p.stderr, p.stderr
    assert len(lines(p.stderr)) == 1 and " | Subpass " not in p.stdout
    assert not [f for f in tmp_path.iterdir()]


def test_passes_and_cryptomatte_from_the_command_line_leave_the_blend_alone(blend, tmp_path):
    before = blend.read_bytes()
    out = tmp_path / "p.exr"
    p = run_cli(blend, *FAST, "--out", out, "--passes", "Depth,normal,object-index", "--cryptomatte", "object",
                "--quiet")
    assert p.returncode == 0, p.stderr
    planes, _ = exr_io.read_planes(out)[:2]
    names = set(planes)
    for want in ("ViewLayer.Depth.Z", "ViewLayer.Normal.X", "ViewLayer.IndexOB.X", "ViewLayer.CryptoObject00.r"):
        alt = want.replace("IndexOB", "Object Index")
        assert want in names or alt in names, sorted(names)
    normal = np.stack([planes["ViewLayer.Normal." + c] for c in "XYZ"], -1)
    covered = np.linalg.norm(normal, axis=-1) > 0
    assert covered.any() and np.allclose(np.linalg.norm(normal[covered], axis=-1), 1, atol=1e-4)
    assert blend.read_bytes() == before


def test_help_shows_every_default():
    p = subprocess.run([sys.executable, str(RENDER), "--help"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0
    text = " ".join(p.stdout.split())
    for flag, default in (("--subpasses K", "(default: 16)"), ("--samples N", "(default: 4)"),
                          ("--filter FILTER", "(default: mitchell)"), ("--pattern PATTERN", "(default: best-candidate)"),
                          ("--out OUT", "(default: custom_sampling.exr)"), ("--mitchell-b MITCHELL_B", "default 0.333333"),
                          ("--negative {keep,clamp,compress,range}", "(default: range)")):
        start = text.index(flag + " ")
        end = min((text.find(" --", start + len(flag)) % (len(text) + 1)), len(text))
        assert default in text[start:end], (flag, text[start:end])


def test_refilter_of_too_few_cached_subpasses_says_one_true_thing(blend, tmp_path):
    cache = tmp_path / "c"
    p = run_cli(blend, *FAST, "--cache", cache, "--out", tmp_path / "a.exr", "--quiet")
    assert p.returncode == 0, p.stderr
    p = run_cli(blend, "--subpasses", 2 * K, "--samples", 1, "--cache", cache, "--refilter",
                "--out", tmp_path / "b.exr")
    assert_refused(p, f"--refilter cannot re-filter: only {K} of the {2 * K} subpasses are in the cache", tmp_path / "b.exr")
    assert "rendering the other" not in p.stdout + p.stderr and len(lines(p.stderr)) == 1
    assert f"or ask for --subpasses {K}" in p.stderr


def test_adaptive_with_passes_names_the_way_that_renders_them(blend, tmp_path):
    p = run_cli(blend, *FAST, "--adaptive", "--passes", "depth", "--out", tmp_path / "a.exr")
    assert_refused(p, "adaptive subpasses (--adaptive) reconstructs the Combined pass only", tmp_path / "a.exr")
    assert "render uniform subpasses (without --adaptive)" in p.stderr and "mode 'shift'" not in p.stderr
