"""The README's screenshots of the real panel: Debian's Blender in a real window under Xvfb.

    python scripts/panel_screenshots.py [--out docs/images]

Runs the window test (tests/gui/test_gui.py: tests/gui/drive.py clicks through the panel inside
Blender, which must be installed with Xvfb and ImageMagick: apt-get install blender xvfb xdotool
imagemagick) and copies the screenshots it takes: the panel, and the panel after a render with
the status bar's summary.  Exit status 2 when the test did not pass or took no picture.
"""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHOTS = {"01_panel.png": "panel.png", "04_result.png": "panel_result.png"}
# The test's screen is 1600x1000 with Blender's 1400x900 window 100 px down; ImageMagick crops it
# to the window and scales it to 75 %, for the README.
CROP = ["-crop", "1400x900+0+100", "+repage", "-resize", "75%"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "images"))
    args = p.parse_args(argv)
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/gui/test_gui.py",
                          "-k", "screenshots or result_image"], cwd=ROOT)
    artifacts = ROOT / "tests" / "artifacts" / "gui"
    missing = [name for name in SHOTS if not (artifacts / name).is_file()]
    if run.returncode or missing:
        print(f"panel_screenshots.py: error: the window test {'failed' if run.returncode else 'passed'}"
              f"{'; no ' + ', '.join(missing) if missing else ''} (see {artifacts})", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    convert = shutil.which("convert")
    for src, dst in SHOTS.items():
        if convert:
            subprocess.run([convert, str(artifacts / src), *CROP, str(out / dst)], check=True)
        else:
            shutil.copyfile(artifacts / src, out / dst)
        print(f"wrote {out / dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
