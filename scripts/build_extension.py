"""Build the Blender extension zip: fetch the OpenEXR wheels the manifest lists, build, validate.

    python scripts/build_extension.py                    # -> build/extension/custom_sampling-0.2.0.zip
    python scripts/build_extension.py --offline          # reuse wheels already in addon/wheels/
    python scripts/build_extension.py --blender blender  # use `blender --command extension ...`

``addon/blender_manifest.toml`` is the one list of wheels: each file name there says which
(package, version, Python, platform) to ask pip for, so the manifest, the download and the zip
cannot disagree.  Wheels are downloaded with ``pip download --no-deps`` (Blender bundles numpy) into
``addon/wheels/`` and never committed.  Building and validating use Blender's own extension tool
(``bl_pkg``): by default its CLI script inside the ``bpy`` module, which needs no Blender binary.
Exit status 2 with one message on user errors (missing wheel on PyPI, bad manifest, no tool).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path
from typing import List, NamedTuple, Optional

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "addon"
MANIFEST = SOURCE / "blender_manifest.toml"
DEFAULT_OUT = ROOT / "build" / "extension"


class BuildError(Exception):
    """A problem the user can fix; printed as one line, exit status 2."""


class Wheel(NamedTuple):
    path: str  # as written in the manifest, e.g. "./wheels/openexr-3.5.3-cp311-...whl"
    distribution: str
    version: str
    python_tag: str
    abi_tag: str
    platform_tag: str

    @property
    def filename(self) -> str:
        return Path(self.path).name

    @property
    def python_version(self) -> str:
        """``cp311`` -> ``3.11``: what pip's ``--python-version`` expects."""
        digits = self.python_tag[2:]
        return f"{digits[0]}.{digits[1:]}"


_WHEEL_RE = re.compile(
    r"(?P<dist>[^-]+)-(?P<ver>[^-]+)(?:-\d[^-]*)?-(?P<py>[^-]+)-(?P<abi>[^-]+)-(?P<plat>[^-]+)\.whl"
)


def read_manifest(path: Path = MANIFEST) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise BuildError(f"cannot read manifest {str(path)!r}: {exc}") from exc


def manifest_wheels(manifest: dict) -> List[Wheel]:
    wheels = []
    for entry in manifest.get("wheels", []):
        m = _WHEEL_RE.fullmatch(Path(entry).name)
        if not m or not entry.startswith("./wheels/"):
            raise BuildError(f"manifest wheel {entry!r} is not './wheels/<name>-<ver>-<py>-<abi>-<platform>.whl'")
        if not m["py"].startswith("cp"):
            raise BuildError(f"manifest wheel {entry!r}: only CPython ('cp3xx') wheels are fetched")
        wheels.append(Wheel(entry, m["dist"], m["ver"], m["py"], m["abi"], m["plat"]))
    return wheels


def pinned_version(distribution: str) -> Optional[str]:
    """The version requirements.txt pins, so the extension ships what the tests ran against."""
    req = ROOT / "requirements.txt"
    if not req.is_file():
        return None
    for line in req.read_text().splitlines():
        m = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)\s*==\s*([^\s#;]+).*", line)
        if m and m[1].lower().replace("_", "-") == distribution.lower().replace("_", "-"):
            return m[2]
    return None


def _is_wheel(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.endswith(".dist-info/WHEEL") for n in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def fetch_wheels(wheels: List[Wheel], dest: Path, offline: bool = False, log=print) -> List[Path]:
    """Download every manifest wheel that is not already in ``dest``; return their paths."""
    dest.mkdir(parents=True, exist_ok=True)
    paths = []
    for w in wheels:
        target = dest / w.filename
        if target.is_file() and _is_wheel(target):
            log(f"have  {w.filename}")
            paths.append(target)
            continue
        if offline:
            raise BuildError(f"--offline but {str(target)!r} is missing; run once without --offline")
        log(f"fetch {w.filename}")
        cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check",
               "--no-deps", "--only-binary=:all:", "--dest", str(dest),
               "--python-version", w.python_version, "--implementation", "cp",
               "--abi", w.abi_tag, "--platform", w.platform_tag, f"{w.distribution}=={w.version}"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0 or not target.is_file():
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
            raise BuildError(
                f"pip could not fetch {w.filename} ({w.distribution}=={w.version} for "
                f"{w.python_tag}/{w.platform_tag}): {' | '.join(tail) or 'no file was saved'}"
            )
        paths.append(target)
    stray = sorted(p.name for p in dest.glob("*.whl") if p.name not in {w.filename for w in wheels})
    if stray:
        # A wheel in ./wheels/ that the manifest does not list would be zipped but never installed.
        raise BuildError(f"{str(dest)!r} holds wheels the manifest does not list: {stray}; delete them")
    return paths


def bl_pkg_command(blender: Optional[str]) -> List[str]:
    """The command prefix for Blender's extension tool: a Blender binary, or bpy's copy of the CLI."""
    if blender:
        return [blender, "--factory-startup", "--command", "extension"]
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("neither --blender nor the bpy module is available to run Blender's extension tool")
    found = sorted(Path(spec.submodule_search_locations[0]).glob(
        "*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise BuildError("the bpy module has no bl_pkg/cli/blender_ext.py (needs Blender 4.2+)")
    return [sys.executable, str(found[-1])]


def run_tool(prefix: List[str], args: List[str]) -> str:
    proc = subprocess.run(prefix + args, capture_output=True, text=True)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        raise BuildError(f"extension {args[0]} failed (exit {proc.returncode}): {out}")
    return out


def check_zip(zip_path: Path, manifest: dict) -> None:
    """Things bl_pkg does not check but an install needs."""
    with zipfile.ZipFile(zip_path) as z:
        names = set(z.namelist())
    needed = {"blender_manifest.toml", "__init__.py", "blender/__init__.py", "core/__init__.py"}
    needed |= {w[2:] for w in manifest.get("wheels", [])}
    missing = sorted(needed - names)
    if missing:
        raise BuildError(f"{str(zip_path)!r} lacks {missing}")
    junk = sorted(n for n in names if "__pycache__" in n or n.endswith(".pyc"))
    if junk:
        raise BuildError(f"{str(zip_path)!r} contains build junk: {junk[:5]}")


def build(out_dir: Path = DEFAULT_OUT, *, offline: bool = False, blender: Optional[str] = None,
          log=print) -> Path:
    manifest = read_manifest()
    wheels = manifest_wheels(manifest)
    for w in wheels:
        pin = pinned_version(w.distribution)
        if pin is not None and pin != w.version:
            raise BuildError(f"manifest ships {w.distribution} {w.version} but requirements.txt pins {pin}")
    fetch_wheels(wheels, SOURCE / "wheels", offline=offline, log=log)
    tool = bl_pkg_command(blender)
    run_tool(tool, ["validate", str(SOURCE)])
    out_dir.mkdir(parents=True, exist_ok=True)
    zip_path = out_dir / f"{manifest['id']}-{manifest['version']}.zip"
    if zip_path.exists():
        zip_path.unlink()
    log(run_tool(tool, ["build", "--source-dir", str(SOURCE), "--output-filepath", str(zip_path)]))
    run_tool(tool, ["validate", str(zip_path)])
    check_zip(zip_path, manifest)
    log(f"built and validated {zip_path} ({zip_path.stat().st_size / 1e6:.1f} MB, {len(wheels)} wheels)")
    return zip_path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--offline", action="store_true", help="never download; use wheels already in addon/wheels/")
    p.add_argument("--blender", help="a Blender 4.2+ executable to run `--command extension` with "
                                     "(default: the CLI script inside the bpy module)")
    p.add_argument("--json", action="store_true", help="print the zip path as JSON on the last line")
    args = p.parse_args(argv)
    try:
        zip_path = build(args.out, offline=args.offline, blender=args.blender)
    except BuildError as exc:
        print(f"build_extension.py: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"zip": str(zip_path)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
