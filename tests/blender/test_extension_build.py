"""Packaging: the manifest, the wheel list, and a built zip installed with Blender's own tooling.

The manifest checks run offline.  ``test_built_zip_installs_and_enables`` needs the OpenEXR wheels:
it reuses those already in ``addon/wheels/`` and otherwise fetches them from PyPI; it is skipped
with the reason when the index cannot be reached, or when CUSTOM_SAMPLING_SKIP_NETWORK=1.
"""
from __future__ import annotations

import ast
import importlib.util
import json
import os
import re
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

pytestmark = pytest.mark.compat  # also run on Blender 4.2, 4.5 and 5.2 (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[2]
MANIFEST = ROOT / "addon" / "blender_manifest.toml"
BUILD = ROOT / "scripts" / "build_extension.py"

sys.path.insert(0, str(ROOT / "scripts"))
import build_extension  # noqa: E402


def _bl_info() -> dict:
    tree = ast.parse((ROOT / "addon" / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "bl_info" for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError("addon/__init__.py has no bl_info")


def _bl_pkg():
    """Blender's extension CLI module, loaded from the bpy module without importing bpy."""
    prefix = build_extension.bl_pkg_command(None)
    spec = importlib.util.spec_from_file_location("blender_ext", prefix[-1])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return prefix, mod


def test_manifest_fields():
    m = tomllib.loads(MANIFEST.read_text())
    assert m["schema_version"] == "1.0.0"
    assert m["id"] == "custom_sampling"
    assert m["type"] == "add-on"
    assert m["blender_version_min"] == "4.2.0"
    assert m["license"] and all(x.startswith("SPDX:") for x in m["license"])
    assert len(m["tagline"]) <= 64 and m["tagline"][-1] not in ".!?"
    assert set(m["permissions"]) == {"files"}
    info = _bl_info()
    assert m["version"] == ".".join(map(str, info["version"])), "manifest and bl_info versions differ"
    assert m["name"] == info["name"]


def test_manifest_wheels_cover_every_platform_for_blender_4_2_to_5_0_and_5_1():
    _, blender_ext = _bl_pkg()
    m = tomllib.loads(MANIFEST.read_text())
    wheels = build_extension.manifest_wheels(m)
    assert {w.distribution.lower() for w in wheels} == {"openexr"}
    pinned = build_extension.pinned_version("OpenEXR")
    assert {w.version for w in wheels} == {pinned}, "ship the OpenEXR the tests run against"
    for platform in m["platforms"]:
        for py in ("cp311", "cp313"):
            hits = [w for w in wheels if w.python_tag == py
                    and platform in blender_ext.blender_platforms_from_wheel_platform(w.platform_tag)]
            assert len(hits) == 1, f"{platform} {py}: {hits}"
    assert not any("numpy" in w.filename for w in wheels), "Blender bundles numpy"


def test_source_manifest_validates_with_blenders_tool():
    prefix, _ = _bl_pkg()
    out = subprocess.run(prefix + ["validate", str(ROOT / "addon")], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def _network_skip_reason(message: str):
    network = ("Could not find a version", "No matching distribution", "Network", "connection",
               "Connection", "resolve", "timed out", "Temporary failure", "HTTPSConnection")
    return message if any(s in message for s in network) else None


INSTALL_SCRIPT = textwrap.dedent(r"""
    import json, sys
    import bpy, addon_utils

    zip_path = sys.argv[-1]
    result = {"user": bpy.utils.resource_path("USER")}
    result["install"] = sorted(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True))
    module = "bl_ext.user_default.custom_sampling"
    result["enabled"] = list(addon_utils.check(module))
    result["scene_property"] = hasattr(bpy.types.Scene, "custom_sampling")
    result["render_op"] = bool(bpy.ops.custom_sampling.render.poll())
    addon_utils.disable(module)
    result["after_disable"] = hasattr(bpy.types.Scene, "custom_sampling")
    print("RESULT " + json.dumps(result), flush=True)
    if bpy.app.version < (4, 5, 0):  # bpy 4.2's teardown crashes after any PropertyGroup with
        import os                   # an update callback was registered (tests/conftest.py)
        os._exit(0)
""")

WHEEL_SCRIPT = textwrap.dedent(r"""
    import sys
    site = sys.argv[-1]
    sys.path.insert(0, site)
    import numpy as np, OpenEXR, tempfile, os
    assert OpenEXR.__file__.startswith(site), OpenEXR.__file__
    path = os.path.join(tempfile.mkdtemp(), "t.exr")
    px = np.arange(12, dtype=np.float32).reshape(2, 2, 3)
    with OpenEXR.File({"type": OpenEXR.scanlineimage}, {"RGB": px}) as f:
        f.write(path)
    with OpenEXR.File(path) as f:
        assert np.array_equal(f.channels()["RGB"].pixels, px)
    print("WHEEL OK")
""")


def test_built_zip_installs_and_enables(tmp_path):
    if os.environ.get("CUSTOM_SAMPLING_SKIP_NETWORK") == "1":
        pytest.skip("CUSTOM_SAMPLING_SKIP_NETWORK=1: not fetching the OpenEXR wheels from PyPI")
    out_dir = tmp_path / "dist"
    proc = subprocess.run([sys.executable, str(BUILD), "--out", str(out_dir), "--json"],
                          capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        reason = _network_skip_reason(proc.stderr)
        if reason:
            pytest.skip(f"cannot fetch the OpenEXR wheels (PyPI unreachable?): {reason.strip()}")
        pytest.fail(proc.stdout + proc.stderr)
    zip_path = Path(json.loads(proc.stdout.strip().splitlines()[-1])["zip"])
    assert zip_path.is_file() and zip_path.name == "custom_sampling-0.2.0.zip"

    # Install into a throw-away Blender user directory, never the real one.
    user = tmp_path / "user"
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user)}
    proc = subprocess.run([sys.executable, "-c", INSTALL_SCRIPT, str(zip_path)], capture_output=True,
                          text=True, timeout=180, env=env, cwd=tmp_path)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    result = json.loads(lines[-1][len("RESULT "):])
    assert Path(result["user"]) == user
    assert result["install"] == ["FINISHED"]
    assert result["enabled"] == [True, True]
    assert result["scene_property"] and result["render_op"]
    assert result["after_disable"] is False
    installed = user / "extensions" / "user_default" / "custom_sampling"
    assert (installed / "blender_manifest.toml").is_file()
    # bl_pkg packs subfolders: the UI package and its operators/ are installed too.
    assert (installed / "blender" / "ui" / "operators" / "render.py").is_file()
    # Blender installs the wheel matching this Python and platform into the shared site-packages.
    site = user / "extensions" / ".local" / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    assert list(site.glob("OpenEXR*.so")) or list(site.glob("OpenEXR*.pyd")), sorted(p.name for p in site.iterdir())
    proc = subprocess.run([sys.executable, "-c", WHEEL_SCRIPT, str(site)], capture_output=True, text=True,
                          timeout=60)
    assert "WHEEL OK" in proc.stdout, proc.stderr


def test_build_rejects_a_stray_wheel(tmp_path):
    wheels = build_extension.manifest_wheels(tomllib.loads(MANIFEST.read_text()))
    dest = tmp_path / "wheels"
    dest.mkdir()
    (dest / "numpy-1.26.4-cp311-cp311-manylinux_2_28_x86_64.whl").write_bytes(b"")
    with pytest.raises(build_extension.BuildError, match="does not list"):
        build_extension.fetch_wheels([], dest, offline=True, log=lambda *_: None)
    with pytest.raises(build_extension.BuildError, match="--offline"):
        build_extension.fetch_wheels(wheels[:1], dest, offline=True, log=lambda *_: None)
    assert re.fullmatch(r"\d+\.\d+", wheels[0].python_version)
