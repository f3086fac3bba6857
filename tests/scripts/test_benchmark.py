"""scripts/benchmark.py --quick on real Cycles: every expected field, finite values, honest times."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

import benchmark  # noqa: E402

ROW_NUMBERS = ("rmse", "relmse", "max_error", "rmse_debiased", "reference_noise_rmse")
SECONDS = ("cycles", "io", "reconstruct", "total")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    assert benchmark.main(["--quick", "--quiet", "--out", str(out)]) == 0
    return out, json.loads((out / "results.json").read_text())


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def test_meta_names_the_machine_and_commit(quick):
    _, report = quick
    meta = report["meta"]
    assert isinstance(meta["cpu_count"], int) and meta["cpu_count"] >= 1
    assert isinstance(meta["commit"], str) and meta["commit"]
    assert isinstance(meta["dirty"], bool)
    assert meta["blender"].startswith(bpy.app.version_string[:3])
    assert report["plan"]["repeats"] >= 3
    assert _finite(report["total_seconds"]) and report["total_seconds"] > 0


def test_one_row_per_method_and_k(quick):
    _, report = quick
    plan = report["plan"]
    rows = report["rows"]
    custom = {(r["pattern"], r["filter"], r["k"]) for r in rows if r["kind"] == "custom"}
    assert custom == {(p, f, k) for p in plan["patterns"] for f in plan["filters"] for k in plan["ks"]}
    native = {(r["filter"], r["k"]) for r in rows if r["kind"] == "native"}
    assert native == {(n[0], k) for n in plan["native_baselines"] for k in plan["ks"]}
    assert len(rows) == len(custom) + len(native)


def test_every_row_has_finite_errors_and_times(quick):
    _, report = quick
    for r in report["rows"]:
        for key in ROW_NUMBERS:
            assert _finite(r[key]) and r[key] >= 0, (r["kind"], r["filter"], key, r[key])
        assert r["rmse"] > 0  # a converged reference never equals a 1-4 spp render
        assert r["max_error"] >= r["rmse"]
        assert r["finite"] is True
        for key in SECONDS:
            assert _finite(r["seconds"][key]) and r["seconds"][key] >= 0, (key, r)
        s = r["seconds"]
        assert math.isclose(s["total"], s["cycles"] + s["io"] + s["reconstruct"], rel_tol=1e-9)
        assert s["cycles"] > 0 and s["total"] > 0
        assert r["spp"] == r["k"] * r["n"]
        if r.get("flip") is not None:
            assert 0 <= r["flip"] <= 1
        if r["kind"] == "native":
            assert len(r["runs"]) >= 3 and s["reconstruct"] == 0
        else:
            assert len(r["reconstruct_runs"]) >= 3
            assert 0 < r["reconstruct_share"] < 1
            assert r["nonfinite"] == 0 and r["uncovered"] == 0


def test_times_grow_with_k_and_errors_fall(quick):
    _, report = quick
    for c in report["curves"]:
        if c["kind"] == "custom":  # derived from per-subpass medians; natives are raw timings
            assert c["seconds"] == sorted(c["seconds"]), c
        assert c["rmse"][-1] < c["rmse"][0], c  # K = 4 beats K = 1 on an aliasing-heavy card
        assert _finite(c["slope_rmse_vs_spp"]) and c["slope_rmse_vs_spp"] < 0


def test_references_match_their_filters(quick):
    _, report = quick
    refs = {r["filter"]: r for r in report["references"]}
    assert refs["box"]["kind"] == "native" and refs["blackman-harris"]["kind"] == "native"
    assert refs["mitchell"]["kind"] == "jittered"  # no Cycles filter equals Mitchell
    for r in refs.values():
        assert _finite(r["noise_rmse"]) and r["noise_rmse"] >= 0
    for r in report["rows"]:
        assert r["reference_noise_rmse"] < r["rmse"]  # the reference is far better than any method


def test_equal_time_and_headline(quick):
    _, report = quick
    eq = report["equal_time"]
    plan = report["plan"]
    n_native = len(plan["native_baselines"]) * len(plan["ks"])
    assert len(eq) == len(plan["patterns"]) * len(plan["filters"]) * n_native
    same = [e for e in eq if e["same_filter"]]
    assert {e["filter"] for e in same} == {"box", "blackman-harris"}
    for e in same:
        assert _finite(e["rmse_ratio"]) and e["rmse_ratio"] > 0
        assert isinstance(e["extrapolated"], bool)
    h = report["headline"]
    for label in ("blackman-harris 1.5", "box"):
        med = h["subpass_overhead"][label]["median_over_scenes"]
        assert all(_finite(med[str(k)]) and med[str(k)] > 0 for k in plan["ks"])
        assert h["equal_time_rmse_ratio"][label]["per_scene"]
    share = h["reconstruction_share"]
    assert _finite(share["median"]) and 0 < share["median"] < 1


def test_plots_and_summaries_are_written(quick):
    out, report = quick
    plan = report["plan"]
    assert len(report["files"]["plots"]) == len(plan["scenes"]) * len(plan["filters"])
    for rel in report["files"]["plots"]:
        path = out / rel
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000
    summary = (out / "summary.md").read_text()
    for heading in ("## Subpass overhead", "## Equal-time RMSE vs native", "## Reconstruction share of wall time"):
        assert heading in summary
    snippet = (out / "readme_snippet.md").read_text()
    assert "scripts/benchmark.py --quick" in snippet and "Subpass overhead" in snippet


@pytest.mark.parametrize("argv, needle", [
    (["--scenes", "nosuch"], "'nosuch' is not a scene"),
    (["--patterns", "grid,grid"], "names a pattern twice"),
    (["--filters", "sinc"], "'sinc' is not a filter"),
    (["--ks", "1,x"], "--ks"),
    (["--repeats", "2"], "at least 3"),
    (["--resolution", "12"], "12"),
])
def test_user_errors_exit_2_with_one_message(argv, needle, capsys, tmp_path):
    assert benchmark.main(["--quick", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("benchmark.py: error:") and needle in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_the_path_traced_scenes_get_samples_per_subpass(tmp_path):
    """Plan only (nothing renders): the showroom and the interior need N > 1 samples per subpass,
    the emission-only test cards run N = 1."""
    from kit.benchmark.plan import make_plan

    args = benchmark.build_parser().parse_args(["--scenes", "showroom,interior,text", "--out", str(tmp_path / "o")])
    plan = {sp.name: sp for sp in make_plan(args).scenes}
    for name in ("showroom", "interior"):
        assert (plan[name].resolution, plan[name].samples, plan[name].ref_samples) == ((80, 60), 4, 1024)
        assert plan[name].path.name == f"{name}.blend"
    assert plan["text"].samples == 1


def test_reanalyse_rebuilds_the_report_without_rendering(quick, tmp_path):
    out, report = quick
    copy = tmp_path / "again"
    copy.mkdir()
    (copy / "results.json").write_text((out / "results.json").read_text())
    assert benchmark.main(["--reanalyse", "--out", str(copy)]) == 0
    again = json.loads((copy / "results.json").read_text())
    assert again["rows"] == report["rows"] and again["equal_time"] == report["equal_time"]
    assert again["headline"] == report["headline"]
    assert (copy / "summary.md").read_text() == (out / "summary.md").read_text()
    assert len(list((copy / "plots").glob("*.png"))) == len(report["files"]["plots"])


def test_reanalyse_without_results_is_a_user_error(capsys, tmp_path):
    assert benchmark.main(["--reanalyse", "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
