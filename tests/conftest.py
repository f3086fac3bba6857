import sys
from pathlib import Path

# The add-on is imported as the package ``addon`` from the repository root, the way scripts do.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
