"""Exit codes of the scripts: 0 done, 2 a user error (one line, no traceback), 130 cancelled.

    @kit.cli.user_errors("compare.py")
    def main(argv=None) -> int:
        ...

    if __name__ == "__main__":
        kit.cli.main_exit(main)
"""
from __future__ import annotations

import functools
import sys
from typing import Callable


def user_errors(prog: str) -> Callable:
    """Decorate a script's ``main``: a ValueError (every user error in the project is one) returns
    2 after ``prog: error: message`` on stderr, Ctrl-C returns 130 after ``prog: cancelled``."""
    def wrap(main: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(main)
        def guarded(*args, **kwargs) -> int:
            try:
                return main(*args, **kwargs)
            except KeyboardInterrupt:
                print(f"{prog}: cancelled", file=sys.stderr)
                return 130
            except ValueError as exc:
                print(f"{prog}: error: {exc}", file=sys.stderr)
                return 2
        return guarded
    return wrap


def main_exit(main: Callable[[], int]) -> None:
    """Run ``main()`` and exit with its status, except 0: ``sys.exit(0)`` inside ``blender -b -P``
    would end Blender before it has processed the rest of its command line.  Blender's own lines
    are kept off the terminal (``render_log.blender_lines_hidden``) unless --verbose is given."""
    from addon.core import render_log

    # Blender's own lines (each render's "Saved:", the CUEW warning, its exit memory report)
    # stay off the terminal unless --verbose is among the arguments (or CUSTOM_SAMPLING_VERBOSE=1,
    # which make demo --verbose sets); its errors still show.
    import os

    verbose = "--verbose" in sys.argv or os.environ.get("CUSTOM_SAMPLING_VERBOSE") == "1"
    with render_log.blender_lines_hidden(verbose=verbose):
        try:
            code = main()
        except Exception:  # noqa: BLE001
            # Printed here, through the filter: once it is left, descriptors 1 and 2 point at
            # /dev/null, and the interpreter's own report of the exception would be lost.
            import traceback

            traceback.print_exc()
            code = 1
    if code:
        sys.exit(code)
