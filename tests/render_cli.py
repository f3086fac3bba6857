"""scripts/render.py as the user runs it: a subprocess, and the check for a refused input."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "render.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def assert_refused(p, message, out: Path) -> None:
    """Exit 2 with ``message`` and no traceback, and nothing written at ``out``."""
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert message in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()
