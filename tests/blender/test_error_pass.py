"""The Error pass and --support auto through real Cycles: render.py, the cache and refilter.py.

A tiny path-traced scene (real Monte Carlo noise) rendered once into a cache; every other image
is a re-filter of those subpasses, so the comparisons are of the same samples.
"""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import scenes  # noqa: E402
from render_cli import assert_refused, run_cli  # noqa: E402
from test_refilter_without_blender import assert_same_planes, no_bpy, run_refilter  # noqa: E402,F401

from addon.core import exr_io  # noqa: E402

ARGS = ("--subpasses", 8, "--samples", 1, "--filter", "cycles-blackman-harris", "--passes", "depth,diffuse-direct")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    folder = tmp_path_factory.mktemp("error_pass")
    blend = scenes.saved_scene(folder / "lit.blend", scenes.lit_scene, 48, 36)
    out = folder / "auto.exr"
    p = run_cli(blend, *ARGS, "--support", "auto", "--error-pass", "--cache", folder / "cache", "--out", out)
    assert p.returncode == 0, p.stderr
    return blend, folder / "cache", out, p.stdout + p.stderr


def planes(path):
    return exr_io.read_planes(path)[0]


def test_the_error_pass_is_written_printed_and_in_the_metadata(rendered):
    _, _, out, log = rendered
    pl = planes(out)
    layer = next(n.split(".")[0] for n in pl if n.endswith(".Combined.R"))
    error = np.stack([pl[f"{layer}.Error.{c}"] for c in "RGB"], axis=-1)
    assert error.shape == (36, 48, 3) and np.isfinite(error).all() and error.max() > 0
    meta = exr_io.read_exr(out)[2]
    estimate = float(meta["estimated_rmse"])
    assert estimate == pytest.approx(float(np.sqrt(np.mean(error.astype(np.float64) ** 2))), rel=1e-5)
    assert f"estimated RMSE {estimate:.4g}" in log
    assert "wider support in" in log and meta["support"] == "auto"
    assert "Error" in meta["passes"]


def test_auto_widens_colour_passes_and_leaves_data_passes_alone(rendered, tmp_path):
    blend, cache, auto, _ = rendered
    fixed = tmp_path / "fixed.exr"
    p = run_cli(blend, *ARGS, "--cache", cache, "--refilter", "--out", fixed)
    assert p.returncode == 0, p.stderr
    a, f = planes(auto), planes(fixed)
    assert "ViewLayer.Error.R" not in f and "estimated RMSE" not in p.stdout + p.stderr
    for name in f:
        if ".Depth." in name or name.endswith("Combined.A"):
            assert a[name].tobytes() == f[name].tobytes(), name
    assert float(exr_io.read_exr(auto)[2]["support_widened"]) > 0
    for pass_name in ("Combined", "Diffuse Direct"):
        name = next(n for n in f if f".{pass_name}.R" in n)
        assert not np.array_equal(a[name], f[name]), name


def test_refilter_py_gives_what_render_py_refilter_gives(rendered, no_bpy, tmp_path):  # noqa: F811
    blend, cache, _, _ = rendered
    opts = ("--filter", "mitchell", "--support", "auto", "--error-pass")
    theirs, ours = tmp_path / "render.exr", tmp_path / "refilter.exr"
    p = run_cli(blend, *ARGS[:4], "--passes", "depth,diffuse-direct", *opts, "--cache", cache, "--refilter",
                "--out", theirs)
    assert p.returncode == 0, p.stderr
    q = run_refilter(no_bpy, cache, *opts, "--out", ours)
    assert q.returncode == 0, q.stderr
    assert "estimated RMSE" in q.stdout
    assert_same_planes(ours, theirs)


@pytest.mark.parametrize("extra,message", [
    (("--subpasses", 3, "--error-pass"), "the Error pass (--error-pass) needs at least 4 subpasses"),
    (("--subpasses", 8, "--support", "auto", "--adaptive"), "do not combine: adaptive tiles give pixels"),
    (("--subpasses", 8, "--error-pass", "--mode", "atlas"), "mode 'atlas' has no error estimate"),
])
def test_refused_requests_say_why_and_write_nothing(rendered, tmp_path, extra, message):
    blend = rendered[0]
    out = tmp_path / "x.exr"
    assert_refused(run_cli(blend, "--samples", 1, *extra, "--out", out), message, out)


def test_a_noise_free_scene_keeps_the_filter_from_the_render_and_from_the_cache(no_bpy, tmp_path):  # noqa: F811
    blend = scenes.saved_scene(tmp_path / "checker.blend", scenes.checker_scene, 40, 30)
    args = ("--subpasses", 8, "--samples", 2, "--filter", "cycles-blackman-harris")
    fixed, auto, cached = tmp_path / "fixed.exr", tmp_path / "auto.exr", tmp_path / "cached.exr"
    p = run_cli(blend, *args, "--out", fixed)
    assert p.returncode == 0, p.stderr
    p = run_cli(blend, *args, "--support", "auto", "--cache", tmp_path / "cache", "--out", auto)
    assert p.returncode == 0, p.stderr
    assert "support 'auto' kept the filter: the noise probe found the scene noise-free" in p.stdout + p.stderr
    assert exr_io.read_exr(auto)[0].tobytes() == exr_io.read_exr(fixed)[0].tobytes()
    q = run_refilter(no_bpy, tmp_path / "cache", "--filter", "cycles-blackman-harris", "--support", "auto",
                     "--out", cached)
    assert q.returncode == 0, q.stderr
    assert "wider support in 0% of pixels" in q.stdout
    assert exr_io.read_exr(cached)[0].tobytes() == exr_io.read_exr(fixed)[0].tobytes()
