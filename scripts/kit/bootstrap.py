"""The one place that puts the repository root (and scripts/) on ``sys.path``.

A script in scripts/ starts with::

    import kit.bootstrap  # noqa: F401  the repository root on sys.path

which works as it is under ``python scripts/x.py`` (Python puts scripts/ first on the path).
A script that also runs as ``blender -b -P scripts/x.py --`` has one line more before it, since
Blender runs it without putting its folder on the path::

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # scripts/, for blender -P
"""
from __future__ import annotations

import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1]
ROOT = SCRIPTS.parent

for _path in (str(SCRIPTS), str(ROOT)):  # ROOT ends up first: ``addon`` is the repository's
    if _path not in sys.path:
        sys.path.insert(0, _path)
