"""One module per ``tracker`` sub-command.

Each module defines ``NAME`` (the sub-command, e.g. ``"decode"``), ``HELP`` (one line),
``add_arguments(parser)`` and ``main(args) -> int``. ``tracker.cli`` discovers them, so adding a
command never touches a shared file.
"""

from __future__ import annotations

import os
from pathlib import Path


def output_file_problem(path: Path) -> str | None:
    """Why a results file (--json FILE) could not be written, told before the work that fills it
    (minutes of runs, then a traceback), or None: a directory, a missing folder, one not writable."""
    path = Path(path)
    if path.is_dir():
        return f"{path} is a directory; name the file to write"
    parent = path.parent
    if not parent.is_dir():
        return f"directory {parent} does not exist"
    existed = path.exists()
    try:  # the one test that answers (root passes os.access on /proc, whose files cannot be made)
        with open(path, "ab"):
            pass
    except OSError as exc:
        return f"{path} cannot be written: {exc.strerror or exc}"
    if not existed:
        os.unlink(path)
    return None
