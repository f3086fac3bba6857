"""The capabilities table: one place says what combines with what, and every refusal quotes it."""
from __future__ import annotations

import itertools

import pytest

from addon.core import capabilities as cap
from addon.core import cli, modes


def test_every_mode_is_in_the_table_and_shift_has_every_feature():
    assert set(cap.MODES) == set(modes.MODE_NAMES)
    assert set(cap.MODES["shift"][0]) == set(cap.FEATURES)
    for mode in modes.PER_PIXEL_MODES:
        for name in cap.FEATURES:
            text = cap.mode_refusal(name, mode)
            assert text.startswith(f"mode {mode!r} has no {cap.FEATURES[name].what} ({cap.FEATURES[name].flag})")
            assert text.endswith("use mode 'shift'")


def test_conflicts_are_symmetric_and_name_both_flags_and_a_way_out():
    for a, b in itertools.permutations(cap.FEATURES, 2):
        assert cap.pair_refusal(a, b) == cap.pair_refusal(b, a)
    for c in cap.CONFLICTS:
        text = cap.refusal("shift", [c.a, c.b])
        fa, fb = cap.FEATURES[c.a], cap.FEATURES[c.b]
        assert fa.flag in text and fb.flag in text and c.why in text and text.endswith(c.instead)
        assert cap.check("shift", [c.a]) is None and cap.check("shift", [c.b]) is None
        with pytest.raises(cap.CapabilityError, match="do not combine"):
            cap.check("shift", [c.a, c.b])


def test_the_panel_and_the_command_line_say_the_same_words_but_the_name():
    for name, f in cap.FEATURES.items():
        cli_text, panel_text = cap.mode_refusal(name, "atlas"), cap.mode_refusal(name, "atlas", panel=True)
        assert cli_text.replace(f"({f.flag})", "") == panel_text.replace(f"({f.panel})", "")
        assert cap.short(panel_text) == f"mode 'atlas' has no {f.what} ({f.panel})"


def test_a_mode_refusal_comes_before_a_pair_and_bad_names_are_named():
    assert cap.refusal("camera", ["adaptive", "denoise"]).startswith("mode 'camera' has no adaptive")
    assert cap.refusal("shift", ["cache", "denoise", "adaptive"]).startswith("adaptive subpasses (--adaptive) and denoising (--denoise) do not combine")
    assert cap.refusal("shift", ["cache", "refilter", "noise_probe", "denoise", "passes"]) is None
    with pytest.raises(cap.CapabilityError, match="'gpu' is not a feature"):
        cap.refusal("shift", ["gpu"])
    with pytest.raises(cap.CapabilityError, match="'tiles' is not a render mode"):
        cap.refusal("tiles", ["cache"])


def test_the_command_line_refusals_are_the_tables():
    parser = cli.build_render_parser()
    args = parser.parse_args(["x.blend", "--mode", "atlas", "--only-subpasses", "0:4", "--partial", "p.npz"])
    with pytest.raises(ValueError) as err:
        cli.partial_range_from_args(args, cli.settings_from_args(args), None)
    assert str(err.value) == cap.refusal("atlas", ["partial"])
    args = parser.parse_args(["x.blend", "--only-subpasses", "0:4", "--partial", "p.npz", "--denoise"])
    with pytest.raises(ValueError) as err:
        cli.partial_range_from_args(args, cli.settings_from_args(args), None)
    assert str(err.value) == cap.refusal("shift", ["partial", "denoise"])
    args = parser.parse_args(["x.blend", "--only-subpasses", "0:4", "--partial", "p.npz", "--error-pass"])
    with pytest.raises(ValueError) as err:
        cli.partial_range_from_args(args, cli.settings_from_args(args), None)
    assert str(err.value) == cap.refusal("shift", ["partial", "error"])


def test_the_dask_flags_refuse_through_the_table():
    from farm import dask_cli

    parser = cli.build_render_parser(extensions=[cli.CommandExtension(dask_cli.add_arguments, None, None)])
    args = parser.parse_args(["x.blend", "--workers", "2", "--adaptive"])
    with pytest.raises(ValueError) as err:
        dask_cli.check_combination(args)
    assert str(err.value) == cap.refusal("shift", ["farm", "adaptive"])
    for flag in (["--error-pass"], ["--support", "auto"]):
        args = parser.parse_args(["x.blend", "--workers", "2", *flag])
        with pytest.raises(ValueError) as err:
            dask_cli.check_combination(args)
        assert str(err.value) == cap.refusal("shift", ["farm", flag[0].lstrip("-").split("-")[0]])
    args = parser.parse_args(["x.blend", "--workers", "2", "--mode", "camera"])
    with pytest.raises(ValueError) as err:
        dask_cli.check_combination(args)
    assert str(err.value) == cap.refusal("camera", ["farm"])


def test_what_a_mode_has_and_counts_comes_from_the_table():
    assert all(cap.has("shift", name) for name in cap.FEATURES)
    assert not any(cap.has("atlas", name) for name in cap.FEATURES)
    assert [cap.step_unit(m) for m in modes.MODE_NAMES] == ["Subpass", "Render", "Render", "Render"]
    with pytest.raises(cap.CapabilityError, match="'tiles' is not a render mode"):
        cap.step_unit("tiles")


def test_the_per_pixel_support_feeds_the_denoiser_and_the_error_pass_does_not():
    """--support auto gives the denoiser's blend its filtered image; the Error pass estimates the
    filtered image's error, not the denoised output's, so it is refused with --denoise."""
    assert cap.refusal("shift", ["support", "denoise"]) is None
    assert "the estimate is of the filtered image" in cap.refusal("shift", ["error", "denoise"])
    for other in ("adaptive", "partial", "farm"):
        assert cap.refusal("shift", ["support", other]) is not None
    from addon.core import error

    assert error.features("auto", True) == ["error", "support"]
    assert error.features("fixed", False) == []
