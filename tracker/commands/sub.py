"""``tracker sub``: subscribe to poses and print them: a live table on a terminal, JSON lines when piped."""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import time

import numpy as np
import zenoh
from scipy.spatial.transform import Rotation

from tracker.client import DEFAULT_KEYEXPR, PoseClient, Reading, keyexpr_argument, non_negative
from tracker.endpoints import endpoint_argument
from tracker.pose import flag_names

NAME = "sub"
HELP = "subscribe to poses on zenoh and print them (live table on a terminal, JSON lines when piped)"
EX_UNAVAILABLE = 69


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("keyexpr", nargs="?", default=DEFAULT_KEYEXPR, type=keyexpr_argument,
                        help=f"default {DEFAULT_KEYEXPR}")
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", type=endpoint_argument,
        help="zenoh endpoint (default tcp/127.0.0.1:7447)"
    )
    parser.add_argument(
        "--mode", choices=("peer", "client"), default="peer", help="peer waits for the daemon"
    )
    parser.add_argument("--count", type=non_negative(int), default=0, metavar="N",
                        help="exit after N poses (0: run until interrupted)")
    parser.add_argument("--timeout", type=non_negative(float), default=0.0, metavar="S",
                        help="stop after S seconds (0: never); exit 1 if fewer than --count poses came "
                             "(without --count: none)")
    parser.add_argument("--json", action="store_true", help="JSON lines even on a terminal")


def _table(latest: dict[str, Reading], counts: dict[str, int], elapsed_s: float) -> str:
    lines = [
        "\x1b[H\x1b[2J"
        f"{'key':36} {'time_s':>10} {'x_m':>8} {'y_m':>8} {'z_m':>8} {'yaw':>7} {'pitch':>7} {'roll':>7}"
        f" {'sd_mm':>6} {'Hz':>6}  flags"
    ]
    for key in sorted(latest):
        r = latest[key]
        w, x, y, z = r.quat_global_sensor
        try:
            ypr = Rotation.from_quat([x, y, z, w]).as_euler("ZYX", degrees=True)
        except ValueError:  # a zero quaternion from a lost sensor
            ypr = (np.nan, np.nan, np.nan)
        sd_mm = 1e3 * np.sqrt(np.trace(r.covariance[:3, :3]))
        flags = ",".join(flag_names(r.pose.flags)) if r.pose else ""
        rate = counts[key] / elapsed_s if elapsed_s > 0 else 0.0
        p = r.position_m
        lines.append(
            f"{key[-36:]:36} {r.time_s:10.3f} {p[0]:8.3f} {p[1]:8.3f} {p[2]:8.3f} "
            f"{ypr[0]:7.1f} {ypr[1]:7.1f} {ypr[2]:7.1f} {sd_mm:6.1f} {rate:6.1f}  {flags}"
        )
    return "\n".join(lines) + "\n"


def _finite(v):
    if isinstance(v, float):
        return v if np.isfinite(v) else None
    if isinstance(v, list):
        return [_finite(x) for x in v]
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    return v


def _json_line(d: dict) -> str:
    """Strict JSON (a lost sensor's NaN becomes null)."""
    try:
        return json.dumps(d, separators=(",", ":"), allow_nan=False)
    except ValueError:
        return json.dumps(_finite(d), separators=(",", ":"), allow_nan=False)


QUEUE_SIZE = 10_000  # ~12 s of seven segments at 120 Hz behind a slow reader before the oldest go


def main(args: argparse.Namespace) -> int:
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    try:
        client = PoseClient(connect, args.mode)
    except zenoh.ZError as exc:
        print(
            f"tracker sub: cannot reach zenoh at {', '.join(connect)} ({args.mode} mode): {exc}",
            file=sys.stderr,
        )
        return EX_UNAVAILABLE
    as_table = sys.stdout.isatty() and not args.json
    first_error: list[str] = []

    def on_error(message: str) -> None:
        """The first payload that is no pose, at once (a subscription to a foreign stream printed
        nothing at all until it ended); the rest counted in the summary at the end."""
        if not first_error:
            first_error.append(message)
            print(f"tracker sub: not a pose: {message}", file=sys.stderr, flush=True)

    q = client.subscribe_queue(args.keyexpr, QUEUE_SIZE, on_error)
    terminated: list[int] = []

    def on_sigterm(signum, _frame) -> None:
        # as Ctrl-C: the session closed and the summary printed (a kill ended it mid-line, zenoh's
        # threads unclosed, exit -15); then 128 + 15, a shell's "ended by SIGTERM"
        terminated.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    start = time.monotonic()
    deadline = start + args.timeout if args.timeout > 0 else None
    latest: dict[str, Reading] = {}
    counts: dict[str, int] = {}
    n = 0
    rc = 0
    last_draw = 0.0
    out = sys.stdout
    try:
        while not args.count or n < args.count:
            # the deadline is checked before each get: a steady stream never leaves the queue empty
            if deadline is not None and time.monotonic() >= deadline:
                if n == 0 or (args.count and n < args.count):
                    print(
                        f"tracker sub: timeout: {n} of {args.count or 'any'} poses received", file=sys.stderr
                    )
                    rc = 1
                break
            wait = 0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic()))
            try:
                r = q.get(timeout=wait)
            except queue.Empty:
                continue
            n += 1
            if as_table:
                latest[r.key] = r
                counts[r.key] = counts.get(r.key, 0) + 1
                now = time.monotonic()
                if now - last_draw > 0.1:
                    out.write(_table(latest, counts, now - start))
                    out.flush()
                    last_draw = now
            else:
                out.write(_json_line(r.to_json_dict()) + "\n")
                out.flush()
    except KeyboardInterrupt:
        if terminated:
            rc = 128 + signal.SIGTERM
    finally:
        signal.signal(signal.SIGTERM, previous)
        client.close()
        if as_table and latest:  # the last state, not the one from up to 0.1 s before
            out.write(_table(latest, counts, time.monotonic() - start))
            out.flush()
        if client.decode_errors:
            print(
                f"tracker sub: {client.decode_errors} undecodable samples ({client.last_error})",
                file=sys.stderr,
            )
        if q.dropped:
            print(f"tracker sub: {q.dropped} poses dropped (the output was slower than the stream)",
                  file=sys.stderr)
    return rc
