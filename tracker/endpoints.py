"""zenoh endpoint syntax, checked before a session opens.

Its own module, light to import: ``tracker status`` (a monitoring check, run every few seconds on a
battery-powered PC) checks its --connect endpoints without importing the configuration's modules
(numpy, scipy, the estimators: 1.7 s of a core).
"""

from __future__ import annotations

import argparse
import re

_ENDPOINT = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/([^#?]+)([#?].*)?")
_HOST_PORT = re.compile(r"(\[[0-9A-Fa-f:.%\w]+\]|[\w.\-]+):(\d{1,5})")


def endpoint_problem(endpoint: str) -> str | None:
    """What is wrong with a zenoh endpoint (``tcp/127.0.0.1:7447``, ``tcp/[::1]:7447``,
    ``unixsock-stream//run/x.sock``), or None. Checked here because zenoh refuses it only when the
    session opens, an exit that a service manager restarts for ever."""
    m = _ENDPOINT.fullmatch(endpoint)
    if m is None:
        return "is not like tcp/127.0.0.1:7447"
    if m.group(1) == "unixsock-stream":
        return None
    hp = _HOST_PORT.fullmatch(m.group(2))
    if hp is None:
        return "needs HOST:PORT after the protocol, like tcp/127.0.0.1:7447"
    if int(hp.group(2)) > 65535:
        return f"has port {hp.group(2)}, beyond 65535"
    return None


def endpoint_argument(text: str) -> str:
    """argparse ``type`` of a --connect / --listen endpoint: a usage error (exit 2) naming what is wrong."""
    problem = endpoint_problem(text)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"{text!r} {problem}")
    return text
