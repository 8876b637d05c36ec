"""``tracker record --out FILE``: run the devices and record every byte, without tracking or zenoh.

The devices run exactly as under ``tracker run`` (XM start-up, coil schedule armed on the XM's sample
clock), so ``tracker replay FILE`` later gives the poses a live run would have given.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

NAME = "record"
HELP = "record the devices' bytes into an MCAP file without tracking (replay it with tracker replay)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="FILE", help="the recording to write (.mcap)")
    parser.add_argument("--config", metavar="FILE", help="configuration file (default: the embedded default)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop cleanly after S seconds")


def main(args: argparse.Namespace) -> int:
    from tracker.commands.run import load, writable_directory
    from tracker.config import ConfigError

    try:
        cfg = load(args, "tracker record")
        out = Path(args.out)
        if out.is_dir():
            raise ConfigError("--out", "", f"{out} is a directory; name the file to write")
        writable_directory(out.parent, "--out", create=False)
    except ConfigError as exc:
        print(f"tracker record: {exc}", file=sys.stderr)
        return exc.exit_status
    from tracker.logs import configure_logging
    from tracker.service import Service

    configure_logging(cfg.logging.level, cfg.logging.format)
    service = Service(
        cfg,
        config_path=args.config,
        record_path=out,
        duration_s=args.duration,
        track=False,
        command="tracker record --out " + str(out),
    )
    status = asyncio.run(service.run())
    if status == 0 and service.recording_error:
        # recording is this command's whole job: a recording cut short (disk full) is a failure
        print(f"tracker record: the recording stopped: {service.recording_error}", file=sys.stderr)
        return 1
    return status
