"""The ``tracker`` command line: discovers the sub-commands in :mod:`tracker.commands`."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import signal
import sys
from collections.abc import Sequence

from tracker import __version__, commands


def _command_modules(only: str | None = None) -> list:
    """The command modules; with ``only`` (a sub-command's name) just that one, if it exists.

    Why one: each command module imports what it needs (numpy, scipy, zenoh, the estimators), all of
    them 1.7 s of a core; ``tracker status``, run every few seconds by a monitoring check on a
    battery-powered PC, needs only its own (0.3 s)."""
    found = []
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or (only is not None and info.name != only.replace("-", "_")):
            continue
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        if hasattr(module, "NAME") and hasattr(module, "main") and only in (None, module.NAME):
            found.append(module)
    return found


def build_parser(modules: list | None = None) -> argparse.ArgumentParser:
    """The parser of ``modules`` (default: every command)."""
    parser = argparse.ArgumentParser(
        prog="tracker",
        description="Wearable magnetic-inertial 6-DOF tracker (Roetenberg et al. 2007, and beyond).",
    )
    parser.add_argument("--version", action="version", version=f"tracker {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _command_modules() if modules is None else modules:
        p = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_main=module.main)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    command = words[0] if words and not words[0].startswith("-") else None
    if command == "run" and argv is None:
        # the daemon: a SIGHUP (reload) while its modules load must not end it (the default action);
        # its handler takes over once it runs, and reads the configuration afresh anyway
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        modules = _command_modules(command) if command else []
        parser = build_parser(modules or None)  # not a command's name: all, for argparse's message
        args = parser.parse_args(words)
        if not getattr(args, "_main", None):
            parser.print_help()
            return 2
        return int(args._main(args) or 0)
    except KeyboardInterrupt:  # Ctrl-C, also while the modules load
        return 130
    except BrokenPipeError:
        # `tracker decode x | head`: the reader went away; not an error of ours.
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
