"""The add-on's Blender layer (properties, operators, previews) in the bpy module, on tiny scenes."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

import scenes  # noqa: E402
import addon  # noqa: E402
from addon.blender.ui import (cache_probe, hooks, live_refilter, modal_render, operators,  # noqa: E402
                             presets, previews, properties, request, result_image, status)
from addon.blender.scene_state import snapshot  # noqa: E402
from addon.core import exr_io, filters, patterns  # noqa: E402
from addon.core.reconstruct import NEGATIVE_POLICIES  # noqa: E402
from addon.core.settings import SamplingSettings  # noqa: E402

OUR_CLASSES = ("CustomSamplingSettings", "CUSTOMSAMPLING_OT_render", "CUSTOMSAMPLING_OT_render_animation",
               "CUSTOMSAMPLING_OT_refilter",
               "CUSTOMSAMPLING_OT_preset", "CUSTOMSAMPLING_OT_cancel", "CUSTOMSAMPLING_OT_cancel_listener",
               "CUSTOMSAMPLING_PT_render", "CUSTOMSAMPLING_PT_pattern",
               "CUSTOMSAMPLING_PT_reconstruction", "CUSTOMSAMPLING_PT_output")
HANDLER_LISTS = ("render_complete", "render_cancel", "depsgraph_update_post", "load_post",
                 "frame_change_post", "render_pre", "render_post")


def _ours(fn) -> bool:
    return getattr(fn, "__module__", "").startswith("addon.")


def _our_handlers():
    return {name: [f for f in getattr(bpy.app.handlers, name) if _ours(f)] for name in HANDLER_LISTS}


def _registered_names():
    from addon import blender

    return {cls.__name__ for cls in blender.classes if cls.is_registered}


def _operator_exists(name) -> bool:
    try:
        getattr(bpy.ops.custom_sampling, name).get_rna_type()
    except KeyError:
        return False
    return True


@pytest.fixture(scope="module")
def registered():
    addon.register()
    yield
    addon.unregister()


@pytest.fixture
def scene(registered, tmp_path):
    scene = scenes.checker_scene(32, 24)
    cs = scene.custom_sampling
    cs.subpasses, cs.samples = 4, 1
    cs.output_path = str(tmp_path / "result.exr")
    cs.cache_dir = str(tmp_path / "cache")
    return scene


# -- register / unregister ---------------------------------------------------------------------
def test_register_and_unregister_twice_leave_nothing_behind():
    assert not hasattr(bpy.types.Scene, "custom_sampling")
    before = _our_handlers()
    for _ in range(2):
        addon.register()
        assert _registered_names() == set(OUR_CLASSES)
        assert all(_operator_exists(n) for n in ("render", "refilter", "preset"))
        assert hasattr(bpy.context.scene, "custom_sampling")
        assert bpy.ops.custom_sampling.render.poll()
        assert previews.SLOTS._collection is not None
        assert _our_handlers()["depsgraph_update_post"], "the cache probe's handler is missing"
        addon.unregister()
        assert not hasattr(bpy.types.Scene, "custom_sampling")
        assert _registered_names() == set()
        assert not any(_operator_exists(n) for n in ("render", "refilter", "preset"))
        assert _our_handlers() == before == {name: [] for name in HANDLER_LISTS}
        assert previews.SLOTS._collection is None
        assert modal_render.active() is None
        assert not status.STATUS.running
        assert hooks._RECONSTRUCTION_CHANGED == [], "live re-filter still listens"


def test_the_package_root_imports_without_bpy():
    # Blender's add-on list reads bl_info without register(); the core is tested in plain Python.
    code = ("import sys; sys.modules['bpy'] = None; import addon; "
            "assert addon.bl_info['name'] == 'Custom Sampling'; "
            "assert addon.bl_info['blender'] <= (3, 4, 0); print('ok')")
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


# -- properties ---------------------------------------------------------------------------------
def _props():
    rna = properties.CustomSamplingSettings.bl_rna
    return {p.identifier: p for p in rna.properties if p.identifier not in ("rna_type", "name")}


def test_every_property_has_a_description_limits_and_a_sane_default(registered):
    props = _props()
    for ident, p in props.items():
        assert p.description.strip(), f"{ident} has no description"
        if p.type in ("INT", "FLOAT"):
            assert math.isfinite(p.hard_min) and math.isfinite(p.hard_max), ident
            assert p.hard_min <= p.default <= p.hard_max, ident
        elif p.type == "ENUM":
            assert p.default in p.enum_items.keys(), ident


def test_defaults_are_the_core_defaults(registered):
    # A new scene: the current one may carry settings an earlier test in this process made.
    scene = bpy.data.scenes.new("custom_sampling_defaults")
    try:
        cs = scene.custom_sampling
        core = SamplingSettings()
        got = request.to_settings(cs)
        for field in ("pattern", "subpasses", "samples", "seed", "filter", "negative"):
            assert getattr(got, field) == getattr(core, field), field
        assert cs.radius == pytest.approx(filters.FILTERS[core.filter].default_radius)
        assert got.make_filter().params == pytest.approx(core.make_filter().params, abs=1e-6)
        assert cs.use_cache is True
        assert cs.output_path.startswith("//") and cs.output_path.endswith(".exr")
    finally:
        bpy.data.scenes.remove(scene)


def test_limits_match_the_core_and_assignments_are_clamped(registered):
    from addon.core.settings import MAX_SAMPLES, MAX_SUBPASSES

    props = _props()
    assert (props["subpasses"].hard_min, props["subpasses"].hard_max) == (1, MAX_SUBPASSES)
    assert (props["samples"].hard_min, props["samples"].hard_max) == (1, MAX_SAMPLES)
    assert props["seed"].hard_min == 0
    assert props["radius"].hard_max == pytest.approx(filters.MAX_RADIUS)
    cs = bpy.context.scene.custom_sampling
    cs.subpasses = 10**6
    assert cs.subpasses == MAX_SUBPASSES
    cs.subpasses = 16
    for registry, table in ((filters.FILTERS, properties.FILTER_PARAMS),
                            (patterns.PATTERNS, properties.PATTERN_PARAMS)):
        for owner, cls in registry.items():
            by_name = dict(table.get(owner, []))
            for par in cls.parameters:
                p = props[by_name[par.name]]
                assert p.hard_min == pytest.approx(max(par.minimum, -1e6), rel=1e-6), (owner, par.name)
                assert p.hard_max == pytest.approx(min(par.maximum, 1e6), rel=1e-6), (owner, par.name)
                assert p.default == pytest.approx(par.default, rel=1e-6), (owner, par.name)
                assert p.description == par.description


def test_enum_items_match_the_core_registries(registered):
    props = _props()
    for ident, registry in (("pattern", patterns.PATTERNS), ("filter", filters.FILTERS)):
        items = props[ident].enum_items
        assert list(items.keys()) == list(registry), ident
        for name, cls in registry.items():
            assert items[name].name == cls.label
            assert items[name].description == cls.description
    assert list(props["negative"].enum_items.keys()) == list(NEGATIVE_POLICIES)


def test_only_the_chosen_filters_parameters_map_to_properties():
    table = {name: [p for p, _ in pairs] for name, pairs in properties.FILTER_PARAMS.items()}
    assert table["mitchell"] == ["b", "c"]
    assert table["lanczos"] == ["tau"]
    assert table["gaussian"] == ["sigma"]
    for name in ("cycles-gaussian", "cycles-blackman-harris"):
        assert table[name] == ["cycles_width"]
        assert not properties.uses_radius(name)
    assert "box" not in table and properties.uses_radius("box")


def test_choosing_a_filter_resets_its_radius_and_settings_follow(registered):
    cs = bpy.context.scene.custom_sampling
    cs.filter = "lanczos"
    assert cs.radius == pytest.approx(3.0)
    cs.lanczos_tau = 2.0
    s = request.to_settings(cs)
    assert (s.filter, s.radius, s.filter_params) == ("lanczos", pytest.approx(3.0), {"tau": 2.0})
    cs.filter = "box"
    assert cs.radius == pytest.approx(0.5)
    cs.filter = "cycles-gaussian"
    cs.cycles_width = 2.0
    s = request.to_settings(cs)
    assert s.radius is None and s.make_filter().radius == pytest.approx(3.0)
    cs.filter = "lanczos"
    assert cs.lanczos_tau == pytest.approx(2.0), "switching filters lost the user's tau"
    request.from_settings(cs, SamplingSettings())
    assert request.to_settings(cs).filter == SamplingSettings().filter


def test_reconstruction_edits_are_announced_through_the_hook(registered):
    # The properties do not import live re-filter: it listens on the hook from register() on.
    assert hooks._RECONSTRUCTION_CHANGED == [live_refilter.LIVE.schedule]
    cs = bpy.context.scene.custom_sampling
    cs.filter, cs.negative = "lanczos", "keep"
    seen = []

    def spy(settings):
        seen.append(settings.as_pointer())

    hooks.connect_reconstruction_changed(spy)
    try:
        cs.negative = "clamp"
        cs.lanczos_tau = 2.5
        cs.subpasses += 1  # not a reconstruction setting: it needs a render
    finally:
        hooks.disconnect_reconstruction_changed(spy)
    assert seen == [cs.as_pointer()] * 2
    cs.negative = "keep"
    assert len(seen) == 2, "a disconnected listener was still called"


@pytest.mark.parametrize("preset, filter_name, radius, params", [
    ("MATCH_CYCLES", "cycles-blackman-harris", None, {"cycles_width": 1.5}),
    ("SHARP", "mitchell", 2.0, {"b": 1 / 3, "c": 1 / 3}),
    ("CRISP", "lanczos", 3.0, {"tau": 3.0}),
    ("SMOOTH", "gaussian", 1.5, {"sigma": 0.5}),
])
def test_presets(registered, preset, filter_name, radius, params):
    cs = bpy.context.scene.custom_sampling
    cs.filter, cs.radius = "triangle", 5.0
    assert bpy.ops.custom_sampling.preset(preset=preset) == {"FINISHED"}
    s = request.to_settings(cs)
    assert s.filter == filter_name
    assert s.radius == (None if radius is None else pytest.approx(radius))
    assert s.filter_params == pytest.approx(params, abs=1e-6)
    assert set(presets.PRESETS) == {"MATCH_CYCLES", "SHARP", "CRISP", "SMOOTH"}


def test_panels_show_only_for_cycles(scene):
    assert all(cls.poll(bpy.context) for cls in panels.classes)
    scene.render.engine = "BLENDER_WORKBENCH"
    assert not any(cls.poll(bpy.context) for cls in panels.classes)
    assert {cls.bl_parent_id for cls in panels.classes[1:]} == {"CUSTOMSAMPLING_PT_render"}
    assert [cls.bl_label for cls in panels.classes[1:]] == ["Pattern", "Reconstruction", "Output"]
    assert all((cls.bl_space_type, cls.bl_context) == ("PROPERTIES", "render") for cls in panels.classes)


# -- previews -----------------------------------------------------------------------------------
def test_pattern_drawing_puts_a_dot_at_each_offset():
    img = previews.draw_points([[0.25, 0.75]], size=64)
    assert img.shape == (64, 64, 4)
    lit = np.argwhere(img[..., 0] > 0.9)  # POINT is orange: red near 1, the background is dark
    assert len(lit) > 0
    cy, cx = lit.mean(axis=0)
    assert (cx, cy) == pytest.approx((16, 48), abs=1.0)  # x right, y down like raster rows


def test_profile_drawing_shows_negative_lobes_only_where_the_filter_has_them():
    def red(img):
        return np.sum((img[..., 0] > 0.8) & (img[..., 2] < 0.5))

    lanczos = filters.make("lanczos")
    gauss = filters.make("gaussian")
    assert red(previews.draw_profile(lanczos.evaluate, lanczos.radius)) > 0
    assert red(previews.draw_profile(gauss.evaluate, gauss.radius)) == 0


def test_previews_follow_the_choice(registered):
    cs = bpy.context.scene.custom_sampling
    cs.subpasses, cs.seed, cs.filter = 16, 0, "mitchell"
    previews.pattern_icon(cs)
    previews.filter_icon(cs)
    first_pattern = previews.SLOTS.pixels("pattern").copy()
    first_filter = previews.SLOTS.pixels("filter").copy()
    assert first_pattern.shape == (previews.SIZE, previews.SIZE, 4)
    # Previews hold 8-bit pixels.
    np.testing.assert_allclose(first_pattern[::-1], previews.draw_points(request.to_settings(cs).offsets()),
                               atol=0.6 / 255)
    previews.pattern_icon(cs)  # unchanged choice: same picture, no rebuild
    np.testing.assert_array_equal(previews.SLOTS.pixels("pattern"), first_pattern)
    cs.seed = 7
    previews.pattern_icon(cs)
    assert not np.array_equal(previews.SLOTS.pixels("pattern"), first_pattern)
    cs.filter = "lanczos"
    previews.filter_icon(cs)
    assert not np.array_equal(previews.SLOTS.pixels("filter"), first_filter)
    assert len(previews.SLOTS._collection) == 2, "old previews were not released"


# -- operators ----------------------------------------------------------------------------------
def test_render_operator_exec_renders_the_image_and_the_exr(scene, tmp_path):
    before = snapshot(scene)
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    assert snapshot(scene) == before, "the scene was not restored"
    img = bpy.data.images[result_image.RESULT_IMAGE]
    assert img.is_float and tuple(img.size) == (32, 24)
    pixels, channels, meta = exr_io.read_exr(tmp_path / "result.exr")
    assert pixels.shape == (24, 32, 4) and channels[:4] == ("R", "G", "B", "A")
    flat = np.empty(32 * 24 * 4, np.float32)
    img.pixels.foreach_get(flat)
    np.testing.assert_allclose(flat.reshape(24, 32, 4)[::-1], pixels, atol=1e-6)
    assert 0.05 < float(pixels[..., :3].mean()) < 0.95  # a checkerboard, not black or white
    assert meta["subpasses"] == 4 and meta["filter"] == "mitchell"
    assert status.STATUS.text.startswith("Done") and not status.STATUS.running


def test_the_panels_error_pass_and_support_reach_the_exr_the_image_and_the_status(scene, tmp_path):
    cs = scene.custom_sampling
    cs.support, cs.error_pass = "auto", True
    settings = request.to_settings(cs)
    assert (settings.support, settings.error_pass) == ("auto", True)
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    planes = exr_io.read_planes(tmp_path / "result.exr")[0]
    error = np.stack([planes[f"ViewLayer.Error.{c}"] for c in "RGB"], axis=-1)
    img = bpy.data.images[result_image.ERROR_IMAGE]
    flat = np.empty(32 * 24 * 4, np.float32)
    img.pixels.foreach_get(flat)
    np.testing.assert_array_equal(flat.reshape(24, 32, 4)[::-1, :, :3], error)
    assert "; estimated RMSE " in status.STATUS.text and result_image.ERROR_IMAGE in status.STATUS.text
    cs.subpasses = 3  # no two halves of two: refused with the count, nothing rendered
    with pytest.raises(RuntimeError, match="need at least 4 subpasses .*; subpasses=3"):
        bpy.ops.custom_sampling.render()


def test_refilter_is_greyed_out_without_a_cache_and_instant_with_one(scene, tmp_path):
    cs = scene.custom_sampling
    assert not bpy.ops.custom_sampling.refilter.poll()
    ok, why = cache_probe.PROBE.status(bpy.context)
    assert not ok and "render first" in why
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    assert bpy.ops.custom_sampling.refilter.poll()
    cs.filter = "gaussian"
    before = snapshot(scene)
    assert bpy.ops.custom_sampling.refilter() == {"FINISHED"}
    assert snapshot(scene) == before
    _, _, meta = exr_io.read_exr(tmp_path / "result.exr")
    assert meta["filter"] == "gaussian"
    assert meta["subpasses_rendered"] == 0 and meta["subpasses_cached"] == 4
    # cache -> film, as the renderer's own re-filter gives it, bit for bit
    req = request.RenderRequest.from_scene(scene)
    job = jobs.render_frame("shift", scene, req.settings, refilter_only=True, **req.kwargs())
    assert job.pixels.tobytes() == exr_io.read_exr(tmp_path / "result.exr")[0].tobytes()
    cs.seed = 3  # other offsets: nothing cached for them
    assert not bpy.ops.custom_sampling.refilter.poll()
    cs.use_cache = False
    ok, why = cache_probe.PROBE.status(bpy.context)
    assert not ok and "Use Cache" in why


def _break_no_camera(scene, tmp_path):
    scene.camera = None


def _break_panoramic(scene, tmp_path):
    scene.camera.data.type = "PANO"


def _break_engine(scene, tmp_path):
    scene.render.engine = "BLENDER_WORKBENCH"


def _break_missing_folder(scene, tmp_path):
    scene.custom_sampling.output_path = str(tmp_path / "no" / "such" / "folder" / "x.exr")


def _break_output_is_folder(scene, tmp_path):
    scene.custom_sampling.output_path = str(tmp_path)


def _break_relative_unsaved(scene, tmp_path):
    scene.custom_sampling.output_path = "//result.exr"


@pytest.mark.parametrize("breaker, message", [
    (_break_no_camera, "no active camera"),
    (_break_panoramic, "PANO"),
    (_break_engine, "CYCLES"),
    (_break_missing_folder, "does not exist"),
    (_break_output_is_folder, "is a folder"),
    (_break_relative_unsaved, "not saved"),
])
def test_errors_are_reported_and_cancel_cleanly(scene, tmp_path, breaker, message):
    breaker(scene, tmp_path)
    before = snapshot(scene)
    images = set(bpy.data.images.keys())
    # A report({'ERROR'}) makes bpy.ops raise with the message; the operator returned CANCELLED.
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.custom_sampling.render()
    assert snapshot(scene) == before
    assert set(bpy.data.images.keys()) == images
    assert not (tmp_path / "result.exr").exists()
    assert modal_render.active() is None and not status.STATUS.running
    assert status.STATUS.text.startswith("Failed") and message in status.STATUS.text


def test_invoke_without_a_window_falls_back_to_the_blocking_render(scene, tmp_path):
    assert bpy.ops.custom_sampling.render("INVOKE_DEFAULT") == {"FINISHED"}
    assert (tmp_path / "result.exr").is_file()
    assert _our_handlers()["render_complete"] == [], "the modal path's handlers leaked"


# -- skipping what the scene does not need ---------------------------------------------------------
def test_the_panel_says_what_the_cache_holds_and_when_a_pattern_re_renders(scene):
    cs = scene.custom_sampling
    ctx = bpy.context
    assert cache_probe.PROBE.report(ctx).startswith("Nothing cached yet")
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    assert cache_probe.PROBE.report(ctx) == "All 4 subpasses cached: filter changes re-filter without rendering"
    cs.subpasses = 6  # best-candidate is progressive: the first 4 are reused
    cache_probe.PROBE.invalidate()
    assert cache_probe.PROBE.report(ctx) == "4 of 6 subpasses cached; the other 2 need rendering"
    cs.pattern, cs.subpasses = "jittered", 4
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    cs.subpasses = 6
    cache_probe.PROBE.invalidate()
    assert "'jittered' is not progressive" in cache_probe.PROBE.report(ctx)


def test_adaptive_render_from_the_panel_makes_the_subpass_image_and_refilters(scene, tmp_path):
    cs = scene.custom_sampling
    cs.use_adaptive, cs.target_error, cs.tile_size, cs.subpasses = True, 0.0, 8, 6
    assert request.to_adaptive(cs).mode == "noise"  # the panel's default: Cycles' noise threshold
    cs.adaptive_mode = "TARGET"
    cs.patience, cs.patience_near = 2, 6
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    assert "adaptive:" in status.STATUS.text
    counts = bpy.data.images[result_image.COUNTS_IMAGE]
    assert tuple(counts.size) == (32, 24)
    _, _, meta = exr_io.read_exr(tmp_path / "result.exr")
    assert meta["adaptive"]["mode"] == "target" and meta["adaptive"]["tile_size"] == 8
    cache_probe.PROBE.invalidate()
    assert bpy.ops.custom_sampling.refilter.poll()
    cs.filter = "gaussian"
    assert bpy.ops.custom_sampling.refilter() == {"FINISHED"}
    _, _, meta = exr_io.read_exr(tmp_path / "result.exr")
    assert meta["filter"] == "gaussian" and meta["adaptive"]["replayed"] and meta["subpasses_rendered"] == 0
    cs.adaptive_mode = "BUDGET"
    assert request.to_adaptive(cs).time_budget == pytest.approx(cs.time_budget)
    # Budget: mean subpasses; First Subpasses left at its default gives the budget's own pilot.
    cs.adaptive_mode, cs.budget, cs.budget_metric = "SUBPASS_BUDGET", 6.0, "RELATIVE"
    ad = request.to_adaptive(cs)
    assert (ad.budget, ad.metric, ad.min_subpasses, ad.time_budget) == (6.0, "relative", 4, None)
    cs.min_subpasses = 3
    assert request.to_adaptive(cs).min_subpasses == 3
    cs.budget = 2.0
    with pytest.raises(ValueError, match="Budget 2.0 is below the pilot of 3 .* a smaller First Subpasses"):
        request.to_adaptive(cs)
    cs.budget, cs.min_subpasses = 6.0, 2
    cs.pattern = "jittered"
    with pytest.raises(RuntimeError, match="not progressive"):
        bpy.ops.custom_sampling.render()


def test_live_refilter_reconstructs_from_the_cache_after_a_filter_edit(scene, tmp_path):
    cs = scene.custom_sampling
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    cs.filter = "lanczos"  # background mode: the timer is not started, so tick it by hand
    live_refilter.LIVE.scene_name = scene.name
    assert live_refilter.LIVE.tick() is None and live_refilter.LIVE.last_error is None
    _, _, meta = exr_io.read_exr(tmp_path / "result.exr")
    assert meta["filter"] == "lanczos" and meta["subpasses_rendered"] == 0
    assert status.STATUS.text.startswith("Re-filtered")


def test_noise_probe_from_the_panel_reports_one_sample_per_subpass(scene, tmp_path):
    cs = scene.custom_sampling
    cs.samples = 4  # the checker scene is emission only
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    assert "noise-free scene: using 1 sample per subpass" in status.STATUS.text
    _, _, meta = exr_io.read_exr(tmp_path / "result.exr")
    assert meta["samples_per_subpass"] == 1 and meta["noise_free"] is True
    cs.noise_probe = False
    cs.use_cache = False
    assert bpy.ops.custom_sampling.render() == {"FINISHED"}
    assert exr_io.read_exr(tmp_path / "result.exr")[2]["samples_per_subpass"] == 4


# -- render modes (shift / camera / atlas) ----------------------------------------------------
from addon.blender import jobs, osl_camera  # noqa: E402
from addon.core import modes  # noqa: E402
from addon.blender.ui import panels  # noqa: E402
from addon.core.image_plane_patterns import IMAGE_PLANE_PATTERNS  # noqa: E402

needs_custom_cameras = pytest.mark.skipif(osl_camera.custom_camera_unavailable() is not None,
                                          reason="no custom cameras in this Blender")


class FakeLayout:
    """Records what a panel's draw() asks for; ``prop`` checks the property exists."""

    def __init__(self, log, parent=None):
        self.log, self.parent = log, parent
        self.enabled = self.active = True
        self.scale_y = 1.0
        self.use_property_split = self.use_property_decorate = False

    def greyed(self) -> bool:
        node = self
        while node is not None:
            if not node.enabled:
                return True
            node = node.parent
        return False

    def inactive(self) -> bool:
        node = self
        while node is not None:
            if not node.active or not node.enabled:
                return True
            node = node.parent
        return False

    def _child(self, *_a, **_kw):
        return FakeLayout(self.log, self)

    row = column = box = split = _child

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, f"panel draws unknown property {name!r}"
        self.log.append(("prop", name, self))

    def operator(self, idname, **kw):
        self.log.append(("operator", idname, self))

    def label(self, text="", icon="NONE", **kw):
        self.log.append(("label", text, icon, self))

    def operator_menu_enum(self, *a, **kw):
        self.log.append(("menu", a[0], self))

    def template_icon(self, **kw):
        self.log.append(("icon", kw.get("icon_value"), self))

    def progress(self, **kw):
        self.log.append(("progress", kw.get("text"), self))


def _draw_all(context):
    from types import SimpleNamespace

    log = []
    for cls in panels.classes:
        cls.draw(SimpleNamespace(layout=FakeLayout(log)), context)
    return log


def _entry(log, kind, name):
    return next(e for e in log if e[0] == kind and e[1] == name)


def _errors(log):
    return [e[1] for e in log if e[0] == "label" and e[2] == "ERROR"]


def test_mode_property_comes_from_the_modes_registry(registered):
    p = _props()["mode"]
    assert tuple(p.enum_items.keys()) == modes.MODE_NAMES
    assert p.default == modes.DEFAULT_MODE
    for item in p.enum_items:
        assert item.name and item.description.strip(), item.identifier
    assert len({item.description for item in p.enum_items}) == len(modes.MODE_NAMES)
    assert request.to_mode(bpy.context.scene.custom_sampling) == modes.DEFAULT_MODE


@pytest.mark.parametrize("mode", modes.MODE_NAMES)
def test_every_panel_draws_in_every_mode(scene, mode):
    cs = scene.custom_sampling
    cs.mode = mode
    if mode == "mapped":
        cs.filter = "box"  # the one filter Cycles' film computes
    log = _draw_all(bpy.context)
    render_btn = _entry(log, "operator", operators.CUSTOMSAMPLING_OT_render.bl_idname)[2]
    _entry(log, "prop", "mode")
    reason = jobs.mode_unavailable_reason(scene, mode)
    assert render_btn.greyed() == (reason is not None)
    if reason is None:
        assert _errors(log) == []
    per_pixel = mode != "shift"
    for name in ("use_adaptive", "noise_probe", "use_cache", "cache_dir", "live_refilter"):
        expected = per_pixel or (name == "cache_dir" and not cs.use_cache)
        assert _entry(log, "prop", name)[2].inactive() == expected, (mode, name)
    infos = [e[1] for e in log if e[0] == "label" and e[2] == "INFO"]
    assert any(f"mode {mode!r} has no adaptive subpasses (Adaptive)" == t for t in infos) == per_pixel
    assert any(f"mode {mode!r} has no subpass cache (Use Cache)" == t for t in infos) == per_pixel


def test_the_panel_says_why_mapped_cannot_use_the_filter_or_counts(scene):
    cs = scene.custom_sampling
    cs.mode, cs.pattern, cs.filter = "mapped", "best-candidate", "mitchell"
    log = _draw_all(bpy.context)
    assert _entry(log, "operator", operators.CUSTOMSAMPLING_OT_render.bl_idname)[2].greyed()
    assert any("filter 'mitchell' has negative lobes" in t.lower() for t in _errors(log))
    cs.filter, cs.subpasses = "box", 12
    log = _draw_all(bpy.context)
    assert any("subpasses=12" in t.lower() for t in _errors(log))
    cs.subpasses = 8
    log = _draw_all(bpy.context)
    assert _errors(log) == [] or jobs.mode_unavailable_reason(scene, "mapped") is not None


@pytest.mark.parametrize("mode", ["camera", "atlas", "mapped"])
def test_the_panel_greys_render_out_and_says_why(scene, mode):
    cs = scene.custom_sampling
    cs.mode, cs.pattern = mode, "grid"
    assert "grid" not in IMAGE_PLANE_PATTERNS
    log = _draw_all(bpy.context)
    assert _entry(log, "operator", operators.CUSTOMSAMPLING_OT_render.bl_idname)[2].greyed()
    assert any("'grid'" in t and "image-plane" in t for t in _errors(log))
    cs.pattern = "best-candidate"
    scene.render.use_motion_blur = True  # something the OSL camera cannot reproduce
    log = _draw_all(bpy.context)
    assert _entry(log, "operator", operators.CUSTOMSAMPLING_OT_render.bl_idname)[2].greyed()
    assert any("motion blur" in t for t in _errors(log))
    cs.mode = "shift"  # the same scene is fine with camera-shift subpasses
    log = _draw_all(bpy.context)
    assert not _entry(log, "operator", operators.CUSTOMSAMPLING_OT_render.bl_idname)[2].greyed()
    assert _errors(log) == []


@needs_custom_cameras
@pytest.mark.parametrize("mode", ["camera", "atlas", "mapped"])
def test_render_operator_renders_in_the_per_pixel_modes(scene, tmp_path, mode):
    cs = scene.custom_sampling
    cs.mode, cs.pattern = mode, "best-candidate"
    if mode == "mapped":
        cs.filter = "box"
    cs.use_adaptive = True  # greyed out in these modes: ignored, not an error
    before = snapshot(scene)
    assert bpy.ops.custom_sampling.render("INVOKE_DEFAULT") == {"FINISHED"}
    assert snapshot(scene) == before, "the scene was not restored"
    img = bpy.data.images[result_image.RESULT_IMAGE]
    assert img.is_float and tuple(img.size) == (32, 24)
    pixels, _, meta = exr_io.read_exr(tmp_path / "result.exr")
    assert pixels.shape == (24, 32, 4) and np.isfinite(pixels).all()
    assert 0.05 < float(pixels[..., :3].mean()) < 0.95
    assert meta["mode"] == mode and meta["subpasses"] == 4 and "adaptive" not in meta
    assert meta["cycles_renders"] == (4 if mode == "camera" else 1)  # atlas: 4 slots side by side
    assert status.STATUS.text.startswith("Done") and f"mode {mode!r}" in status.STATUS.text
    assert not (tmp_path / "cache").exists(), "the per-pixel modes keep no subpass cache"
    # No cache to re-filter from: Re-filter is greyed out and says why.
    assert not bpy.ops.custom_sampling.refilter.poll()
    ok, why = cache_probe.PROBE.status(bpy.context)
    assert not ok and "mode 'shift'" in why and repr(mode) in why


def _break_pattern_without_image_plane_version(scene, tmp_path):
    scene.custom_sampling.pattern = "grid"


def _break_motion_blur(scene, tmp_path):
    scene.render.use_motion_blur = True


@pytest.mark.parametrize("breaker, message", [
    (_break_pattern_without_image_plane_version, "pattern 'grid' has no image-plane version"),
    (_break_motion_blur, "motion blur"),
    (_break_no_camera, "no active camera"),
])
def test_per_pixel_mode_errors_are_reported(scene, tmp_path, breaker, message):
    scene.custom_sampling.mode = "camera"
    breaker(scene, tmp_path)
    before = snapshot(scene)
    with pytest.raises(RuntimeError, match=message):
        bpy.ops.custom_sampling.render()
    assert snapshot(scene) == before
    assert not (tmp_path / "result.exr").exists()
    assert status.STATUS.text.startswith("Failed") and message in status.STATUS.text
