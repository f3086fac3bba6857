"""scripts/stress_render.py --small on real Cycles: every case runs and every invariant holds."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

import stress_render  # noqa: E402


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("stress")
    code = stress_render.main(["--small", "--quiet", "--out", str(out)])
    report = json.loads((out / "results.json").read_text())
    return code, report, out


def _rows(report, case):
    rows = [r for r in report["rows"] if r["case"] == case]
    assert rows, case
    return rows


def test_every_invariant_holds(small):
    code, report, out = small
    failed = [(r["case"], r["setting"], [k for k, v in r["checks"].items() if not v])
              for r in report["rows"] if not r["ok"]]
    assert failed == [] and report["ok"] and code == 0
    assert {r["case"] for r in report["rows"]} == set(stress_render.CASES)
    assert report["leftover_subpass_temp_files"] == []
    assert (out / "table.md").read_text().count("\n") > len(report["rows"])


def test_every_output_is_finite(small):
    _, report, _ = small
    for r in report["rows"]:
        if "finite" in r["stats"]:
            assert r["stats"]["finite"] is True, (r["case"], r["setting"])
        for key, v in r["stats"].items():
            assert not isinstance(v, str), (r["case"], r["setting"], key, v)  # non-finite stats are strings


def test_hdr_policies(small):
    _, report, _ = small
    rows = _rows(report, "hdr")
    assert len(rows) == 2 * 2 * 3  # two peaks, Mitchell and Lanczos, three policies
    for r in rows:
        policy = r["setting"].split()[-1]
        if policy == "keep":
            assert r["stats"]["negative_pixels"] > 0 and r["stats"]["clamped"] == 0
        else:
            assert r["stats"]["negative_pixels"] == 0 and r["stats"]["min"] >= 0 and r["stats"]["clamped"] > 0
        assert math.isfinite(r["stats"]["overshoot"])
    # Range compression may not overshoot the brightest sample more than keep or clamp do (it
    # did: +106 % and +173 % with Lanczos at these sizes, keep +6 %).
    over = {tuple(r["setting"].split()): r["stats"]["overshoot"] for r in rows}
    for peak, fname, policy in over:
        if policy == "compress":
            assert over[peak, fname, "compress"] <= min(over[peak, fname, "keep"],
                                                        over[peak, fname, "clamp"]), (peak, fname)


def test_fireflies_are_real(small):
    _, report, _ = small
    for r in _rows(report, "firefly"):
        assert r["stats"]["firefly_samples"] > 0 and r["stats"]["sample_max_over_median"] > 100


def test_nonfinite_samples_are_all_counted(small):
    _, report, _ = small
    rows = _rows(report, "nonfinite")
    injected = [r for r in rows if r["setting"].startswith("injected")]
    assert len(injected) == 3
    for r in injected:
        assert r["stats"]["nonfinite"] == r["stats"]["injected"] > 0
    shader = next(r for r in rows if r["setting"].startswith("shader"))
    assert shader["stats"]["nonfinite"] == shader["stats"]["nonfinite_in_exr"]


def test_guards_are_counted(small):
    _, report, _ = small
    rows = _rows(report, "guard")
    edge = next(r for r in rows if "pixel edge" in r["setting"])
    w, h = edge["size"]
    assert edge["stats"]["guard"] == w * h
    uncovered = next(r for r in rows if r["setting"].startswith("box"))
    assert uncovered["stats"]["uncovered"] == w * h and uncovered["stats"]["max"] == 0


def test_k1024_and_float32_accumulation(small):
    _, report, _ = small
    rows = _rows(report, "k1024")
    render = next(r for r in rows if r["setting"].startswith("render"))
    assert render["k"] == 1024
    acc = [r for r in rows if r["setting"].startswith("float32")]
    assert len(acc) == 3
    for r in acc:
        assert r["stats"]["max_diff_f64_over_peak"] < 1e-12
        # float32 accumulation of 1024 HDR subpasses loses digits, but not the image.
        assert 0 < r["stats"]["max_diff_f32_over_peak"] < 1e-4


def test_extreme_sizes(small):
    _, report, _ = small
    sizes = {tuple(r["size"]) for r in _rows(report, "extreme")}
    assert sizes == {(1, 1), (1, 4096), (4096, 1)}


def test_failed_writes_leave_nothing_behind(small):
    _, report, out = small
    rows = _rows(report, "files")
    assert len(rows) >= 6
    folder = out / "files"
    assert sorted(p.name for p in folder.iterdir()) == ["result.exr"]


def test_unknown_case_is_a_user_error(capsys, tmp_path):
    assert stress_render.main(["--small", "--cases", "hdr,nosuch", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("stress_render.py: error:") and "'nosuch'" in err and "\n" not in err
