"""``tracker run``: the daemon. With no arguments, the embedded default: simulated devices, zenoh on loopback.

An invalid configuration stops it before any device is touched, with one line naming the file, the
key and the problem, and exit status 78 (EX_CONFIG, which the systemd unit does not restart).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys
import tempfile
from pathlib import Path

NAME = "run"
HELP = "run the tracker daemon (no --config: simulated devices, poses on zenoh at tcp/127.0.0.1:7447)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="configuration file (default: the embedded default)")
    parser.add_argument("--record", metavar="DIR", help="record every device byte (and the poses) into DIR")
    parser.add_argument("--duration", type=float, metavar="S", help="stop cleanly after S seconds")
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="zenoh listen endpoint instead of the configuration's (repeatable), e.g. tcp/127.0.0.1:7500",
    )


def load(args: argparse.Namespace, prog: str = "tracker run"):
    """The validated configuration with the command-line overrides, or ConfigError."""
    from tracker.config import ConfigError, load_config
    from tracker.simrig import check_simulation

    cfg = load_config(args.config)
    if getattr(args, "listen", None):
        try:
            zc = dataclasses.replace(cfg.zenoh, listen=tuple(args.listen))
        except ValueError as exc:
            raise ConfigError("--listen", "zenoh.listen", str(exc)) from None
        cfg = dataclasses.replace(cfg, zenoh=zc)
    check_simulation(cfg)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("--duration", "", f"{args.duration:g} s must be positive")
    if getattr(args, "record", None):
        writable_directory(Path(args.record), "--record")
    return cfg


def writable_directory(path: Path, option: str, create: bool = True) -> None:
    """Refuse, before any device opens, a recording place that cannot be written: a file where a
    directory is wanted, a directory that cannot be made or written in (a recording asked for on
    the command line that silently did not happen, while the run reported success). ConfigError
    names the option and the reason."""
    from tracker.config import ConfigError

    if path.exists() and not path.is_dir():
        raise ConfigError(option, "", f"{path} is not a directory")
    try:
        if create:
            path.mkdir(parents=True, exist_ok=True)
        elif not path.is_dir():
            raise ConfigError(option, "", f"directory {path} does not exist")
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ConfigError(option, "", f"cannot write in {path}: {exc.strerror or exc}") from None


def main(args: argparse.Namespace) -> int:
    from tracker.config import ConfigError  # here, not at the top: `tracker --help` imports every command

    try:
        cfg = load(args)
    except ConfigError as exc:
        print(f"tracker run: {exc}", file=sys.stderr)
        return exc.exit_status
    from tracker.logs import configure_logging
    from tracker.service import Service

    configure_logging(cfg.logging.level, cfg.logging.format)
    command = "tracker run" + "".join(f" {a}" for a in sys.argv[2:]) if len(sys.argv) > 1 else "tracker run"
    service = Service(
        cfg, config_path=args.config, record_dir=args.record, duration_s=args.duration, command=command,
        freeze_heap=True,
    )
    return asyncio.run(service.run())
