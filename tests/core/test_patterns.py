"""Properties of addon.core.patterns, its tile cache and scripts/patterns.py.

One contract class runs over every registered pattern; the rest checks what each pattern
promises (Poisson-disk spacing, best-candidate prefixes and exactness, Halton stratification)
and the cache's keys, corruption handling and prefix serving.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import stats

from addon.core import pattern_cache, patterns
from addon.core.analysis import hex_spacing
from addon.core.patterns import best_candidate
from addon.core.patterns import PATTERNS, generate, make, most_square_factors, poisson_disk
from addon.core.registry import Parameter

ROOT = Path(__file__).resolve().parents[2]


def torus_distances(p: np.ndarray) -> np.ndarray:
    """All pairwise toroidal distances, brute force (independent of the code under test)."""
    d = np.abs(p[:, None, :] - p[None, :, :])
    d = np.minimum(d, 1.0 - d)
    out = np.sqrt((d**2).sum(axis=2))
    out[np.arange(len(p)), np.arange(len(p))] = np.inf
    return out


def prefix_rho(p: np.ndarray) -> np.ndarray:
    """rho of each prefix p[:k], k = 1..n (inf for k = 1), brute force."""
    d = torus_distances(p)
    d[np.triu_indices(len(p))] = np.inf  # keep the distance of each point to earlier ones
    k = np.arange(1, len(p) + 1)
    return np.minimum.accumulate(d.min(axis=1)) / np.sqrt(2 / (np.sqrt(3) * k))


@pytest.fixture(params=sorted(PATTERNS))
def name(request):
    return request.param


class TestPatternContract:
    @pytest.mark.parametrize("n", [0, 1, 2, 3, 7, 16, 100])
    def test_shape_dtype_and_bounds(self, name, n):
        p = generate(name, n, seed=1)
        assert p.shape == (n, 2) and p.dtype == np.float64
        assert np.isfinite(p).all() and (p >= 0).all() and (p < 1).all()

    def test_seed_none_gives_points(self, name):
        assert generate(name, 5).shape == (5, 2)

    def test_same_seed_is_bit_identical(self, name):
        assert generate(name, 64, seed=123).tobytes() == generate(name, 64, seed=123).tobytes()

    def test_seed_changes_output_unless_deterministic(self, name):
        differ = not np.array_equal(generate(name, 64, seed=1), generate(name, 64, seed=2))
        assert differ == PATTERNS[name].randomized

    def test_shared_generator_advances(self, name):
        g = np.random.default_rng(5)
        first, second = generate(name, 32, g), generate(name, 32, g)
        h = np.random.default_rng(5)
        assert np.array_equal(first, generate(name, 32, h))
        assert np.array_equal(second, generate(name, 32, h))
        assert np.array_equal(first, second) == (not PATTERNS[name].randomized)

    def test_nested_patterns_are_prefixes_of_longer_runs(self, name):
        if not PATTERNS[name].nested:
            pytest.skip(f"{name} is not nested")
        big = generate(name, 300, seed=9)
        for n in (1, 2, 17, 64, 65, 299):
            assert np.array_equal(generate(name, n, seed=9), big[:n]), n

    def test_registry_entry_describes_itself(self, name):
        cls = PATTERNS[name]
        assert cls.name == name
        assert isinstance(cls.label, str) and 0 < len(cls.label) <= 20
        assert isinstance(cls.description, str) and 0 < len(cls.description) <= 100
        assert "\n" not in cls.description
        assert all(isinstance(getattr(cls, f), bool) for f in ("progressive", "nested", "randomized"))
        assert not cls.nested or cls.progressive
        assert isinstance(cls.parameters, tuple)
        for p in cls.parameters:
            assert isinstance(p, Parameter) and p.description
            assert p.validate(p.default, name) == p.default

    def test_repr_is_readable(self, name):
        obj = make(name)
        text = repr(obj)
        assert text.startswith(type(obj).__name__ + "(")
        for p in PATTERNS[name].parameters:
            assert f"{p.name}={p.default!r}" in text

    @pytest.mark.parametrize("bad", [-1, 2.5, 3.0, "3", None, True])
    def test_bad_n_is_named(self, name, bad):
        with pytest.raises(ValueError, match=rf"n={bad!r} must be a non-negative integer"):
            generate(name, bad, seed=0)

    @pytest.mark.parametrize("bad", [-1, 1.5, "1"])
    def test_bad_seed_is_named(self, name, bad):
        with pytest.raises(ValueError, match="seed="):
            generate(name, 4, seed=bad)

    def test_unknown_parameter_lists_the_valid_ones(self, name):
        with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['bogus'\]"):
            generate(name, 4, seed=0, bogus=1)


@pytest.mark.parametrize("bad", ["foo", "", None, 3])
def test_unknown_pattern_lists_the_choices(bad):
    with pytest.raises(ValueError) as err:
        generate(bad, 4)
    assert f"{bad!r} is not a pattern; choose one of {sorted(PATTERNS)}" == str(err.value)


@given(st.integers(1, 5000))
def test_most_square_factors(n):
    rows, cols = most_square_factors(n)
    assert rows * cols == n and rows <= cols
    assert not any(n % d == 0 for d in range(rows + 1, math.isqrt(n) + 1))


@pytest.mark.parametrize("n", [12, 13, 64, 90])
def test_grid_and_jittered_put_one_point_in_each_cell(n):
    rows, cols = most_square_factors(n)
    for name in ("grid", "jittered"):
        p = generate(name, n, seed=4)
        cells = np.floor(p * [cols, rows]).astype(int)
        assert len({tuple(c) for c in cells}) == n
    g = generate("grid", n)
    assert np.allclose((g * [cols, rows]) % 1.0, 0.5)  # cell centres


@pytest.mark.parametrize("seed", [0, 1])
def test_halton_stays_stratified_after_scrambling(seed):
    """A digit permutation keeps the (0, 1)-sequence property of each coordinate: the first
    base^k points put one x (base 2) or y (base 3) in each interval of width base^-k."""
    p = generate("halton", 729, seed=seed)
    for k in range(1, 10):
        assert np.bincount((p[: 2**k, 0] * 2**k).astype(int), minlength=2**k).max() == 1
    for k in range(1, 7):
        assert np.bincount((p[: 3**k, 1] * 3**k).astype(int), minlength=3**k).max() == 1
    assert not np.array_equal(p, generate("halton", 729, seed=seed + 1))


# --- Poisson disk ---------------------------------------------------------------------------

@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 400), seed=st.integers(0, 2**32 - 1))
def test_poisson_disk_has_n_points_at_least_2r_apart(n, seed):
    p, r = poisson_disk(n, seed)
    assert p.shape == (n, 2) and 0 < r < 0.5
    if n > 1:
        assert torus_distances(p).min() >= 2 * r


def test_poisson_disk_records_its_radius():
    pattern = make("poisson-disk")
    p = pattern.generate(300, seed=3)
    assert torus_distances(p).min() >= 2 * pattern.last_radius > 0
    q, r = poisson_disk(300, 3)
    assert np.array_equal(p, q) and r == pattern.last_radius


@pytest.mark.parametrize("n", [256, 1024])
def test_poisson_disk_is_near_maximal(n):
    p = generate("poisson-disk", n, seed=0)
    d = torus_distances(p).min() if n <= 256 else None
    from addon.core.analysis import relative_radius

    assert relative_radius(p) >= 0.75
    if d is not None:
        assert d / hex_spacing(n) >= 0.75


def test_poisson_disk_keeps_the_insertion_order():
    """Dart throwing places its first darts anywhere: a prefix is spread over the whole torus
    (an order by cell would fill one region first)."""
    p = generate("poisson-disk", 1024, seed=2)[:128]
    quadrant = (p[:, 0] >= 0.5) * 2 + (p[:, 1] >= 0.5)
    counts = np.bincount(quadrant, minlength=4)
    assert counts.min() >= 16 and counts.max() <= 48


def test_poisson_disk_fixed_radius():
    p, r = poisson_disk(100, 3, radius=0.03)
    assert r == 0.03 and torus_distances(p).min() >= 0.06


@pytest.mark.parametrize("n, radius, why", [(150, 0.04, "not reachable"), (100, 0.1, "cannot be")])
def test_poisson_disk_unreachable_n_says_why(n, radius, why):
    with pytest.raises(ValueError, match=rf"n={n} .*{why}") as err:
        generate("poisson-disk", n, seed=1, radius=radius)
    assert "radius" in str(err.value)


@pytest.mark.parametrize("bad", [-0.1, 0.6, "x"])
def test_poisson_disk_bad_radius(bad):
    with pytest.raises(ValueError, match="radius"):
        generate("poisson-disk", 10, seed=1, radius=bad)


# --- Best candidate -------------------------------------------------------------------------

def test_best_candidate_prefixes_are_good_patterns():
    """pbrt-v2's grid shortcut left its early points random (prefix rho 0.25-0.45)."""
    rho = prefix_rho(generate("best-candidate", 1024, seed=0))
    assert rho[15:].min() >= 0.62
    assert rho[255:].min() >= 0.70
    assert rho[-1] >= 0.72


@pytest.mark.parametrize("bad", [0, -3, 1.5, "4"])
def test_best_candidate_m_must_be_a_positive_int(bad):
    with pytest.raises(ValueError, match=rf"best-candidate: m={bad!r} is (outside \[1, \d+\]|not)"):
        generate("best-candidate", 10, seed=0, m=bad)


def test_best_candidate_bounds_hold(monkeypatch):
    """Exactness rests on the raster of bounds: a cell's U (and a tight cell's sub-cell bounds)
    never under-estimate the nearest-point distance anywhere in it, a block's BU covers its
    cells, and a tight cell's list scores every location in it exactly.  Checked at random
    locations after some of the blocks of a run."""
    checked = []
    block = best_candidate._place_block
    rng = np.random.default_rng(0)

    def check(points, bounds, grid):
        x = rng.random((3000, 2))
        d = np.abs(x[:, None, :] - points[None, :, :])
        true = np.sqrt((np.minimum(d, 1.0 - d) ** 2).sum(axis=2).min(axis=1))
        ij = np.minimum((x * bounds.gr).astype(int), bounds.gr - 1)
        cell = ij[:, 1] * bounds.gr + ij[:, 0]
        assert (bounds.U[cell] >= true).all()
        blk = (ij[:, 1] // best_candidate._BLOCK) * bounds.nb + ij[:, 0] // best_candidate._BLOCK
        assert (bounds.BU[blk] >= bounds.U[cell]).all()
        s = best_candidate._SUB
        sij = np.minimum((x * bounds.gr * s).astype(int) - ij * s, s - 1)
        tight = bounds.tight[cell]
        assert tight.mean() > 0.2
        assert (bounds.sub[cell[tight], sij[tight, 1] * s + sij[tight, 0]] >= true[tight]).all()
        assert np.allclose(bounds.score(x[tight], cell[tight], grid), true[tight], rtol=0, atol=1e-12)

    def spy(pts, k0, steps, n, m, low, grid, bounds, rng_):
        out = block(pts, k0, steps, n, m, low, grid, bounds, rng_)
        if len(checked) % 6 == 0 or k0 + steps >= n:
            check(pts[: min(n, k0 + steps)], bounds, grid)
        checked.append(k0)
        return out

    monkeypatch.setattr(best_candidate, "_place_block", spy)
    generate("best-candidate", 700, seed=3, m=32)
    assert len(checked) > 20


def reference_best_candidate(n, m, rng):
    """Mitchell's algorithm as written: m·k fresh candidates per step, all scored."""
    p = np.empty((n, 2))
    p[0] = rng.random(2)
    for k in range(1, n):
        c = rng.random((m * k, 2))
        d = np.abs(c[:, None, :] - p[None, :k, :])
        d = np.minimum(d, 1.0 - d)
        p[k] = c[np.argmax((d**2).sum(axis=2).min(axis=1))]
    return p


def test_best_candidate_matches_mitchells_algorithm_in_distribution(monkeypatch):
    """The accelerated path draws only candidates that can win; the score of the point it
    places must have the same distribution as in the plain algorithm (two-sample KS on fixed
    seeds, so the test is deterministic).  Brute force is cut short to exercise the fast path
    from the fourth point, through its small, wrapping rasters."""
    monkeypatch.setattr(best_candidate, "_BRUTE_FORCE", 64)
    n, m, runs, ks = 30, 6, 100, (5, 15, 29)

    def scores(p):
        return [np.sqrt(np.min(np.sum(np.minimum(np.abs(p[:k] - p[k]), 1 - np.abs(p[:k] - p[k])) ** 2, 1)))
                for k in ks]

    fast = np.array([scores(generate("best-candidate", n, seed=s, m=m)) for s in range(runs)])
    ref = np.array([scores(reference_best_candidate(n, m, np.random.default_rng(10**6 + s)))
                    for s in range(runs)])
    for i in range(len(ks)):
        assert stats.ks_2samp(fast[:, i], ref[:, i]).pvalue > 0.01, ks[i]
    # the same test tells a weaker sampler apart: m / 3 candidates
    weak = np.array([scores(reference_best_candidate(n, m // 3, np.random.default_rng(s)))
                     for s in range(runs)])
    assert stats.ks_2samp(fast[:, 2], weak[:, 2]).pvalue < 0.01


# --- tile cache -----------------------------------------------------------------------------

def no_generation(monkeypatch):
    def fail(self, n, seed=None):
        raise AssertionError("generated instead of read from the cache")
    monkeypatch.setattr(patterns.Pattern, "generate", fail)


def test_cache_round_trip(tmp_path, monkeypatch):
    a = pattern_cache.generate_cached("best-candidate", 64, 3, cache_dir=tmp_path, m=8)
    assert np.array_equal(a, generate("best-candidate", 64, seed=3, m=8))
    assert len(list(tmp_path.glob("*.npy"))) == 1 and len(list(tmp_path.glob("*.json"))) == 1
    assert not list(tmp_path.glob("*.tmp"))
    no_generation(monkeypatch)
    b = pattern_cache.generate_cached("best-candidate", 64, 3, cache_dir=tmp_path, m=8)
    assert np.array_equal(a, b)
    b[:] = 0  # the caller owns its copy
    assert np.array_equal(a, pattern_cache.generate_cached("best-candidate", 64, 3, tmp_path, m=8))


def test_cache_key_holds_every_parameter(tmp_path):
    pattern_cache.generate_cached("best-candidate", 16, 1, tmp_path, m=4)
    pattern_cache.generate_cached("best-candidate", 16, 1, tmp_path, m=5)
    pattern_cache.generate_cached("best-candidate", 16, 2, tmp_path, m=4)
    pattern_cache.generate_cached("jittered", 16, 1, tmp_path)
    assert len(list(tmp_path.glob("*.npy"))) == 4
    default = PATTERNS["best-candidate"].parameters[0].default
    pattern_cache.generate_cached("best-candidate", 16, 1, tmp_path)
    pattern_cache.generate_cached("best-candidate", 16, 1, tmp_path, m=default)
    assert len(list(tmp_path.glob("*.npy"))) == 5


@pytest.mark.parametrize("damage", ["npy", "json", "checksum", "missing-json"])
def test_cache_regenerates_a_corrupt_tile(tmp_path, damage):
    good = pattern_cache.generate_cached("halton", 50, 7, tmp_path)
    npy = next(tmp_path.glob("*.npy"))
    side = npy.with_suffix(".json")
    if damage == "npy":
        npy.write_bytes(b"not a numpy file")
    elif damage == "json":
        side.write_text("{")
    elif damage == "checksum":
        np.save(npy, np.zeros((50, 2)))
    else:
        side.unlink()
    again = pattern_cache.generate_cached("halton", 50, 7, tmp_path)
    assert np.array_equal(again, good)
    assert np.array_equal(np.load(npy), good) and json.loads(side.read_text())["shape"] == [50, 2]


def test_cache_bypassed_without_an_int_seed(tmp_path):
    assert pattern_cache.generate_cached("random", 10, None, tmp_path).shape == (10, 2)
    g = np.random.default_rng(1)
    a = pattern_cache.generate_cached("random", 10, g, tmp_path)
    assert np.array_equal(a, np.random.default_rng(1).random((10, 2)))
    assert not list(tmp_path.iterdir())


def test_cache_serves_prefixes_of_nested_patterns_only(tmp_path, monkeypatch):
    long = pattern_cache.generate_cached("best-candidate", 200, 4, tmp_path)
    pattern_cache.generate_cached("poisson-disk", 200, 4, tmp_path)
    with monkeypatch.context() as mp:
        no_generation(mp)
        short = pattern_cache.generate_cached("best-candidate", 50, 4, tmp_path)
        with pytest.raises(AssertionError):
            pattern_cache.generate_cached("poisson-disk", 50, 4, tmp_path)  # radius depends on n
    assert np.array_equal(short, long[:50]) and np.array_equal(short, generate("best-candidate", 50, 4))


def test_cache_directory_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(pattern_cache.ENV_VAR, str(tmp_path / "c"))
    assert pattern_cache.default_cache_dir() == tmp_path / "c"
    pattern_cache.generate_cached("grid", 9, 0)
    assert len(list((tmp_path / "c").glob("*.npy"))) == 1
    assert pattern_cache.clear_cache() == 1 and not list((tmp_path / "c").iterdir())
    monkeypatch.delenv(pattern_cache.ENV_VAR)
    assert pattern_cache.default_cache_dir() == Path.home() / ".cache" / "custom_sampling" / "patterns"


@pytest.mark.parametrize("args, match", [(("foo", 4, 1), "is not a pattern"), (("grid", -1, 1), "n=-1"),
                                         (("grid", 4, -2), "seed=-2"), (("grid", 4, 1.5), "seed=1.5")])
def test_cache_rejects_bad_input(tmp_path, args, match):
    with pytest.raises(ValueError, match=match):
        pattern_cache.generate_cached(*args, cache_dir=tmp_path)


# --- scripts --------------------------------------------------------------------------------

def run_script(*args):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / args[0]), *map(str, args[1:])],
                          capture_output=True, text=True, timeout=120)


def test_patterns_script_writes_json_and_plot(tmp_path):
    out = run_script("patterns.py", "--pattern", "best-candidate", "-n", 64, "--seed", 2,
                     "--best-candidate-m", 8, "--json", tmp_path / "p.json", "--plot", tmp_path / "p.png")
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "p.json").read_text())
    assert report["params"] == {"m": 8} and report["n"] == 64
    assert report["rho"] > 0.6 and report["min_distance"] > 0 and 0 < report["discrepancy"] < 1
    assert report["seconds"] >= 0
    assert (tmp_path / "p.png").stat().st_size > 10_000


@pytest.mark.parametrize("args, message", [
    (("--pattern", "foo", "-n", 4), "'foo' is not a pattern"),
    (("--pattern", "grid", "-n", -1), "n=-1 must be a non-negative integer"),
    (("--pattern", "grid", "-n", 4, "--best-candidate-m", 3), "--best-candidate-m is for 'best-candidate'"),
])
def test_patterns_script_rejects_bad_input_in_one_line(args, message):
    out = run_script("patterns.py", *args)
    assert out.returncode == 2 and message in out.stderr and "Traceback" not in out.stderr


def test_bench_script_runs_small(tmp_path):
    out = run_script("bench_patterns.py", "--out", tmp_path, "--sizes", 16, 32, "--repeat", 1,
                     "--m-values", 4)
    assert out.returncode == 0, out.stderr
    result = json.loads((tmp_path / "bench_patterns.json").read_text())
    assert {r["pattern"] for r in result["rows"]} == set(PATTERNS) | {"scipy-poisson-disk"}
    assert set(result["points_per_second_vs_scipy"]) == {"poisson-disk", "best-candidate"}
    assert (tmp_path / "bench_patterns.png").stat().st_size > 10_000
