import os
import sys
from pathlib import Path

import pytest

# The add-on is imported as the package ``addon`` from the repository root, the way scripts do.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# -- the version matrix (README "Supported Blender versions") --------------------------------
# `make test` runs the whole suite on bpy 5.0.1, then `pytest -m compat` on 4.2, 4.5 and 5.2.
# The subset is marked where the tests are: `pytestmark = pytest.mark.compat` in a file, or
# `@pytest.mark.compat` on one test.  It is every test that touches a Blender API which differs
# between versions: rendering (camera shift, sample subsets or 4.2's sample_offset, borders,
# persistent data), the subpass cache, the CLI (scripts/render.py and the extension's `-c custom_sampling` command), animations
# from the panel (Blender's frame range and Output options), render passes (those reconstructed
# and those the jobs turn off), the add-on's register/unregister, panel and operators, the scene
# checks and refusals, the shipped .blend files, and the built extension zip installed with that
# version's own extension tool.  Left out: the pure-NumPy core (patterns, filters,
# reconstruction, analysis: bpy is not involved; numpy 2 runs through the render tests on 5.2),
# the slow stress, farm, Dask, GUI, denoise, Cryptomatte and benchmark tests, and the per-pixel
# modes' quality tests (one OSL camera on 4.5+, the same code on every version).  The render log
# (Blender's output captured per render) is in it: each version prints its own lines (4.2's
# "Fra:" statistics, 5.x's CLOG prefix, 5.2's OCIO line at import).

# Tests of a feature some supported versions lack: skipped there, with the version named (a
# parametrized test: only its cases whose parameter is listed).  The feature's own refusal on
# those versions is tested in tests/blender/test_versions.py.
PER_PIXEL_MODES = {"mode": ("camera", "atlas", "mapped")}
SUBSETS = "sample subsets (cycles.use_sample_subset) are new in Blender 4.5"
CUSTOM_CAMERAS = "the per-pixel modes need custom (OSL) cameras, new in Blender 4.5"
NEEDS = {
    "tests/blender/test_profile.py::test_a_job_profiles_every_task_and_its_stages_add_up_to_its_timings":
        ((4, 5, 0), SUBSETS + " (the noise probe's two renders open the task list)"),
    "tests/blender/test_renderer.py::test_every_persistent_data_subpass_equals_a_fresh_render_of_its_subset":
        ((4, 5, 0), SUBSETS),
    "tests/blender/test_addon.py::test_noise_probe_from_the_panel_reports_one_sample_per_subpass":
        ((4, 5, 0), SUBSETS + " (the noise probe re-renders subpass 0's subset)"),
    "tests/blender/test_addon.py::test_the_panel_says_why_mapped_cannot_use_the_filter_or_counts":
        ((4, 5, 0), CUSTOM_CAMERAS),
    "tests/blender/test_addon.py::test_the_panel_greys_render_out_and_says_why": ((4, 5, 0), CUSTOM_CAMERAS),
    "tests/blender/test_addon.py::test_per_pixel_mode_errors_are_reported": ((4, 5, 0), CUSTOM_CAMERAS),
    "tests/blender/test_render_cache_and_cli.py::test_cli_per_pixel_modes_render_and_refuse_what_they_cannot_do":
        ((4, 5, 0), CUSTOM_CAMERAS),
    "tests/blender/test_scene_refusals.py::test_a_scene_the_mode_cannot_render_is_refused":
        ((4, 5, 0), CUSTOM_CAMERAS + " (there they are refused for that first)", PER_PIXEL_MODES),
}


def _matches(nodeid: str, prefix: str) -> bool:
    return nodeid == prefix or nodeid.startswith(prefix + "::") or nodeid.startswith(prefix + "[")


def pytest_ignore_collect(collection_path, config):
    """Under ``-m compat`` a test file without the mark is not even imported: the version venvs
    hold only what the subset needs (requirements-bpy*.txt, no hypothesis, scipy or Dask).  The
    file's text says whether it has the mark, so deciding imports nothing."""
    if config.option.markexpr != "compat" or collection_path.suffix != ".py" \
            or not collection_path.name.startswith("test_"):
        return None
    return None if "pytest.mark.compat" in collection_path.read_text() else True


def pytest_collection_modifyitems(config, items):
    version = _blender_version()
    for item in items:
        for prefix, (needed, why, *only) in NEEDS.items():
            if version is not None and version < needed and _matches(item.nodeid, prefix) \
                    and _has_params(item, only[0] if only else {}):
                item.add_marker(pytest.mark.skip(
                    reason=f"{why}; this is Blender {'.'.join(map(str, version))}"))


def _has_params(item, only: dict) -> bool:
    params = getattr(getattr(item, "callspec", None), "params", {})
    return all(params.get(name) in values for name, values in only.items())


def _blender_version():
    """bpy's version when the tests import it anyway; None without bpy (never imported here)."""
    bpy = sys.modules.get("bpy")
    return tuple(bpy.app.version) if bpy is not None else None


# bpy 4.2.23 crashes in its interpreter teardown (exit 139) once a PropertyGroup with an update
# callback has been registered, even after it was unregistered (measured with a one-property
# group; 4.5 crashes only while one is still registered, 5.0 and 5.2 exit 0).  The add-on tests register one, so on 4.2 the test process
# leaves after pytest has reported, with pytest's own exit status and without that teardown.
_EXIT = []


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    _EXIT.append(int(exitstatus))


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    version = _blender_version()
    if version is not None and version < (4, 5, 0) and _EXIT:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT[-1])


# -- the lit scene the signal and shared-cache tests render ---------------------------------------
@pytest.fixture(scope="module")
def lit_blend(tmp_path_factory):
    """The lit scene saved with two frames whose seeds differ (frame 2 is not frame 1 again)."""
    import scenes

    return scenes.saved_scene(tmp_path_factory.mktemp("scene") / "lit.blend", scenes.lit_scene, frame_end=2,
                              animated_seed=True)


@pytest.fixture(scope="module")
def lit_reference(lit_blend, request, tmp_path_factory):
    """Frames 1 and 2 of ``lit_blend`` rendered serially with the module's ``ARGS``, no cache: the
    image every interrupted, resumed or shared-cache run must reproduce."""
    from render_cli import serial_reference

    return serial_reference(lit_blend, request.module.ARGS, tmp_path_factory.mktemp("reference"))
