"""``tracker config``: validate a configuration file and print the effective configuration."""

from __future__ import annotations

import argparse
import sys

NAME = "config"
HELP = "validate a configuration file (exit 78 on errors) and print the effective configuration"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--check", metavar="FILE", default=None, help="the file to validate (default: the embedded default)"
    )
    parser.add_argument("--dump", action="store_true", help="print the effective configuration as TOML")


def main(args: argparse.Namespace) -> int:
    from tracker.config import ConfigError, dumps, load_config, xm_line
    from tracker.simrig import check_simulation

    try:
        cfg = load_config(args.check)
        check_simulation(cfg)  # what tracker run checks before it starts: the simulated bus, its rate
    except ConfigError as exc:
        print(f"tracker: {exc}", file=sys.stderr)
        return exc.exit_status
    if args.dump:
        sys.stdout.write(dumps(cfg))
    else:
        line = xm_line(cfg.devices)
        load = f"; the XM's line {100 * line[0] / line[1]:.0f} % of {line[1]} baud" if line else ""
        print(
            f"{cfg.source}: OK ({len(cfg.segment_names)} segments: {', '.join(cfg.segment_names)}; "
            f"{'simulated' if cfg.simulated else 'real'} devices{load})"
        )
    return 0
