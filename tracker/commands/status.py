"""``tracker status``: ask the running daemons for their status and print it, for people and scripts.

The daemon answers ``<prefix>/<subject>/status`` (a read-only queryable) with its latest 1 Hz status
from zenoh's own thread, so a daemon whose loop hangs still answers, with an ever older status: on
the same host (every endpoint a loopback or Unix socket) the status's age is checked too. The exit
status makes it a health check: 0 every daemon that answered streams with a fresh status, 1 one does
not (starting, degraded, stopping, stale, or an answer that is no status), 69 none answered.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import zenoh

from tracker.client import DEFAULT_CONNECT, PoseClient, keyexpr_argument, non_negative
from tracker.endpoints import endpoint_argument
from tracker.payloads import PayloadError, Status, decode_status, status_to_json_dict

NAME = "status"
HELP = "ask the running daemons for their status (exit 0 streaming, 1 not streaming, 69 no answer)"
EX_UNAVAILABLE = 69
STALE_AFTER_S = 3.0  # the daemon refreshes its status every second


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("subject", nargs="?", default="*", help="the daemon's [zenoh] subject (default: all)")
    parser.add_argument("--prefix", default="wearable", help="the daemons' [zenoh] prefix (default wearable)")
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT", type=endpoint_argument,
        help="zenoh endpoint (default tcp/127.0.0.1:7447)"
    )
    parser.add_argument(
        "--mode", choices=("client", "peer"), default="client",
        help="client (default): the daemon is a router, as configured by default; fails at once without one",
    )
    parser.add_argument("--timeout", type=non_negative(float), default=2.0, metavar="S",
                        help="wait S seconds for answers")
    parser.add_argument("--json", action="store_true", help="one JSON object per daemon (with its key)")


def same_host(endpoints: list[str]) -> bool:
    """Whether every endpoint is on this machine, so that the daemon's CLOCK_MONOTONIC is ours."""
    for endpoint in endpoints:
        proto, _, address = endpoint.partition("/")
        if proto.startswith("unixsock"):
            continue
        host = address.split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
        if not (host in ("localhost", "::1") or host.startswith("127.")):
            return False
    return True


def problems(status: Status, age_s: float | None) -> list[str]:
    """What makes this status not a healthy, streaming daemon (empty if nothing)."""
    out = []
    if status.state != "streaming":
        out.append(f"state {status.state}")
    if age_s is not None and age_s > STALE_AFTER_S:
        out.append(f"stale: the daemon last updated its status {age_s:.1f} s ago (its loop may hang)")
    return out


def _pairs(d: dict, unit: str = "", fmt: str = "{}") -> str:
    return ", ".join(f"{k} {fmt.format(v)}{unit}" for k, v in d.items()) or "none"


def summary(key: str, status: Status, age_s: float | None) -> str:
    age = f"; status {age_s:.1f} s old" if age_s is not None else ""
    lines = [
        f"{key}: {status.state} (sample {status.index}, {status.time_s:.2f} s{age})",
        f"  devices    {_pairs(status.devices)}",
        f"  rates      {_pairs(status.rates_hz, ' Hz', '{:.1f}')}",
        f"  battery    {'-' if status.battery_v is None else f'{status.battery_v:.2f} V'}",
        f"  faults     {'; '.join(status.faults) or 'none'}",
        f"  recording  {status.recording or 'off'}",
        f"  counters   {_pairs(status.counters)}",
    ]
    lines += [f"  PROBLEM    {p}" for p in problems(status, age_s)]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    connect = args.connect or list(DEFAULT_CONNECT)
    selector = f"{args.prefix}/{args.subject}/status"
    try:
        keyexpr_argument(selector)
    except argparse.ArgumentTypeError as exc:
        print(f"tracker status: prefix {args.prefix!r} and subject {args.subject!r} make no key: {exc}",
              file=sys.stderr)
        return 2
    where = f"{', '.join(connect)} ({args.mode} mode)"
    try:
        client = PoseClient(connect, args.mode)
    except zenoh.ZError as exc:
        print(f"tracker status: cannot reach zenoh at {where}: {exc}", file=sys.stderr)
        return EX_UNAVAILABLE
    try:
        replies = client.get(selector, args.timeout)
    finally:
        client.close()
    now_ns = time.monotonic_ns()
    if not replies:
        print(f"tracker status: no daemon answered {selector} at {where} within {args.timeout:g} s",
              file=sys.stderr)
        return EX_UNAVAILABLE
    local = same_host(connect)
    rc = 0
    for key, payload, _encoding in replies:
        try:
            status = decode_status(payload)
        except PayloadError as exc:
            print(f"tracker status: {key}: the answer is not a status ({exc})", file=sys.stderr)
            rc = 1
            continue
        age_s = (now_ns - status.host_time_ns) / 1e9 if local and status.host_time_ns > 0 else None
        found = problems(status, age_s)
        rc = rc or int(bool(found))
        if args.json:
            d = {"key": key, **status_to_json_dict(status)}
            if age_s is not None:
                d["age_s"] = round(age_s, 3)
            d["problems"] = found
            print(json.dumps(d, separators=(",", ":")))
        else:
            print(summary(key, status, age_s))
    return rc
