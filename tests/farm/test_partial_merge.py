"""Partial renders (render.py --only-subpasses A:B --partial P) and scripts/merge.py, with real
Cycles renders and real processes: the merge of any grouping equals the serial render."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from render_cli import assert_refused, run_cli  # noqa: E402
from addon.blender import jobs  # noqa: E402
from addon.blender.partial_render import render_partial  # noqa: E402
from addon.core import exr_io, filters, partial  # noqa: E402
from addon.core.reconstruct import GUARD_RATIO, Accumulator  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MERGE = ROOT / "scripts" / "merge.py"
K = 6
GROUPINGS = {"one": [(0, 6)], "two": [(0, 3), (3, 6)], "three-uneven": [(0, 1), (1, 4), (4, 6)]}


def settings(**kw):
    return SamplingSettings(**{"subpasses": K, "samples": 2, "filter": "mitchell", **kw})


def run_merge(*args):
    return subprocess.run([sys.executable, str(MERGE), *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def merge_bound(acc: Accumulator, serial: np.ndarray, lmax: float) -> np.ndarray:
    """Accumulator.merge's first-order bound per value, with wabs / wsum < 1 / GUARD_RATIO (what
    the guard lets through) and Lmax the largest |sample| in the frame; it also covers the box
    fallback's 2 gamma(K - 1) Lmax + 2 u |r|."""
    u = 2.0 ** -53
    m = int(np.ceil(acc.filter.radius)) + 1
    n = K * (2 * m + 1)
    gamma = (n - 1) * u / (1 - (n - 1) * u)
    return 2 * gamma / GUARD_RATIO * (lmax + np.abs(serial)) + 2 * u * np.abs(serial)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """The serial render of the noisy lit scene and the partials of every grouping (in process)."""
    folder = tmp_path_factory.mktemp("partials")
    scene = scenes.lit_scene(32, 24)
    images = []
    with jobs.make_job("shift", scene, settings(), on_subpass=lambda k, im: images.append(im)) as job:
        serial = jobs.run_blocking(job)
        serial_acc = job.accumulator
    files = {}
    for name, ranges in GROUPINGS.items():
        files[name] = []
        for a, b in ranges:
            path = folder / f"{name}_{a}_{b}.npz"
            render_partial(path, scene, settings(), range(a, b))
            files[name].append(path)
    other_seed = folder / "seed1_3_6.npz"
    render_partial(other_seed, scene, settings(seed=1), range(3, 6))
    lmax = float(max(np.abs(im).max() for im in images))
    return {"serial": serial, "acc": serial_acc, "files": files, "seed1": other_seed, "lmax": lmax,
            "folder": folder}


def test_partial_file_round_trips_the_accumulator_exactly(tmp_path):
    rng = np.random.default_rng(3)
    for name, negative in (("mitchell", "keep"), ("lanczos", "compress"), ("box", "clamp")):
        acc = Accumulator(12, 10, 4, filters.make(name), negative=negative, alpha_channel=3)
        for _ in range(3):
            acc.add(rng.random((12, 10, 4)), tuple(rng.random(2)))
        acc.add(rng.random((4, 5, 4)), (0.25, 0.5), region=(2, 3, 7, 7))  # fills the dense weight sum
        path = partial.save_partial(tmp_path / f"{name}.npz", acc, {"note": name})
        back, header = partial.load_partial(path)
        assert header["note"] == name and header["format"] == partial.FORMAT
        assert back.subpasses == 4 and back.filter == acc.filter
        assert np.array_equal(back.result(np.float64), acc.result(np.float64))
        with np.load(path, allow_pickle=False) as z:  # nothing in it needs pickle
            assert all(z[m].dtype != object for m in z.files)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(partial.PartialError, match="cannot read partial .*junk.npz"):
        partial.load_partial(tmp_path / "junk.npz")


@pytest.mark.parametrize("grouping", list(GROUPINGS))
def test_partials_merge_to_the_serial_render(rendered, grouping):
    merged = partial.merge_partials(rendered["files"][grouping])
    serial = rendered["acc"].result(np.float64)
    got = merged.accumulator.result(np.float64)
    diff = np.abs(got - serial)
    bound = merge_bound(rendered["acc"], serial, rendered["lmax"])
    assert (diff <= bound).all()
    # Measured on this scene (float64 diff; float32 output): see the commit message.
    print(f"{grouping}: max float64 difference {diff.max():.3g} (bound {bound.min():.3g}..{bound.max():.3g}), "
          f"float32 identical: {np.array_equal(merged.pixels(), rendered['serial'].pixels)}")
    assert np.array_equal(merged.pixels(), rendered["serial"].pixels)
    meta = merged.metadata()
    assert set(meta) == set(rendered["serial"].metadata)
    assert meta["subpasses_rendered"] == K and meta["render_seconds"] > 0


def test_merge_cli_writes_the_serial_exr_and_refuses_bad_sets(rendered, tmp_path):
    out, png = tmp_path / "final.exr", tmp_path / "final.png"
    two = rendered["files"]["two"]
    three = rendered["files"]["three-uneven"]
    p = run_merge(*three, "--out", out, "--png", png)
    assert p.returncode == 0, p.stderr
    pixels, _, meta = exr_io.read_exr(out)
    assert np.array_equal(pixels, rendered["serial"].pixels)
    assert set(meta) == set(rendered["serial"].metadata) and meta["subpasses"] == K
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    bad = tmp_path / "bad.exr"
    p = run_merge(two[0], three[1], "--out", bad)  # 0:3 and 1:4
    assert_refused(p, f"partials '{two[0]}' and '{three[1]}' both hold subpasses 1:3", bad)
    p = run_merge(three[0], three[2], "--out", bad)
    assert_refused(p, "the partials lack subpasses 1:4 of K = 6", bad)
    p = run_merge(two[0], rendered["seed1"], "--out", bad)
    assert_refused(p, f"cannot merge '{two[0]}' and '{rendered['seed1']}': settings differs", bad)
    assert "'seed': 0" in p.stderr and "'seed': 1" in p.stderr
    p = run_merge(three[0], tmp_path / "nope.npz", "--out", bad)
    assert_refused(p, "does not exist", bad)

    p = run_merge(three[0], three[2], "--out", bad, "--allow-missing")
    assert p.returncode == 0 and "merged without subpasses 1:4 of K = 6" in p.stderr
    assert exr_io.read_exr(bad)[2]["notes"][-1] == "merged without subpasses 1:4 (of K = 6)"


@pytest.fixture(scope="module")
def blend(tmp_path_factory):
    return scenes.saved_scene(tmp_path_factory.mktemp("scene") / "lit.blend", scenes.lit_scene, frame_end=2)


def test_cli_partials_per_frame_fill_the_cache_for_refilter(blend, tmp_path):
    cache = tmp_path / "cache"
    common = ["--subpasses", 4, "--samples", 2, "--frames", "1-2", "--cache", cache, "--quiet"]
    for a, b in ((0, 1), (1, 4)):
        p = run_cli(blend, *common, "--only-subpasses", f"{a}:{b}", "--partial", tmp_path / f"p{a}_##.npz")
        assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in tmp_path.glob("*.npz")) == ["p0_01.npz", "p0_02.npz", "p1_01.npz", "p1_02.npz"]
    assert partial.read_header(tmp_path / "p1_02.npz")["frame"] == 2
    p = run_cli(blend, *common, "--refilter", "--out", tmp_path / "serial_#.exr")
    assert p.returncode == 0, p.stderr
    for f in (1, 2):
        p = run_merge(tmp_path / f"p0_{f:02d}.npz", tmp_path / f"p1_{f:02d}.npz", "--out", tmp_path / f"m{f}.exr")
        assert p.returncode == 0, p.stderr
        merged, _, meta = exr_io.read_exr(tmp_path / f"m{f}.exr")
        serial, _, ref = exr_io.read_exr(tmp_path / f"serial_{f}.exr")
        assert np.array_equal(merged, serial) and meta["frame"] == f and set(meta) == set(ref)


@pytest.mark.parametrize("args, message", [
    (["--only-subpasses", "0:2"], "--only-subpasses needs --partial PATH"),
    (["--partial", "p.npz"], "--partial needs --only-subpasses A:B"),
    (["--only-subpasses", "2:9", "--partial", "p.npz"], "--only-subpasses '2:9' must satisfy 0 <= A < B <= K = 4"),
    (["--only-subpasses", "two", "--partial", "p.npz"], "--only-subpasses 'two' must look like A:B"),
    (["--only-subpasses", "0:2", "--partial", "p.npz", "--adaptive"], "adaptive subpasses (--adaptive) and farm partial render (--partial) do not combine"),
])
def test_cli_refuses_bad_partial_flags(blend, tmp_path, args, message):
    p = run_cli(blend, "--subpasses", 4, *[a.replace("p.npz", str(tmp_path / "p.npz")) for a in args])
    assert_refused(p, message, tmp_path / "p.npz")
