"""Logging with structlog: pretty on a terminal, JSON lines otherwise, syslog priorities under journald.

Why this setup: the daemon logs state changes and periodic summaries (never a line per packet;
journald rate-limits a service to 10,000 lines per 30 s). ``make_filtering_bound_logger`` makes a
filtered-out debug call cost about 0.15 us, and rendering JSON straight to bytes about 5 us, far
cheaper than the standard logging module. Under systemd ($JOURNAL_STREAM names our stderr) each line
starts with ``<N>``, the syslog priority, so ``journalctl -p warning`` filters our lines.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from typing import IO, Any, Literal

import structlog

try:
    import orjson
except ImportError:  # pragma: no cover - depends on the installation
    orjson = None

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}
# syslog priorities (sd-daemon.h SD_DEBUG .. SD_CRIT)
_PRIORITY = {"debug": 7, "info": 6, "warning": 4, "warn": 4, "error": 3, "exception": 3, "critical": 2}


def under_journal(stream: IO) -> bool:
    """True when ``stream`` is the journal stream systemd connected us to ($JOURNAL_STREAM=dev:ino)."""
    value = os.environ.get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(x) for x in value.split(":"))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError, TypeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


def _dumps(event_dict: dict) -> bytes:
    if orjson is not None:
        return orjson.dumps(event_dict, default=str, option=orjson.OPT_SERIALIZE_NUMPY)
    return json.dumps(event_dict, default=str, separators=(",", ":")).encode()


class JsonLines:
    """The final processor: one JSON object per line as bytes, with ``<N>`` first under journald."""

    def __init__(self, syslog_prefix: bool):
        self.syslog_prefix = syslog_prefix

    def __call__(self, logger: Any, method_name: str, event_dict: dict) -> bytes:
        line = _dumps(event_dict)
        if self.syslog_prefix:
            return b"<%d>" % _PRIORITY.get(method_name, 6) + line
        return line


def configure_logging(
    level: Literal["debug", "info", "warning", "error"] = "info",
    fmt: Literal["auto", "console", "json"] = "auto",
    stream: IO | None = None,
) -> str:
    """Configure structlog for the whole process; returns the format chosen ("console" or "json")."""
    stream = sys.stderr if stream is None else stream
    journal = under_journal(stream)
    tty = hasattr(stream, "isatty") and stream.isatty()
    if fmt == "auto":
        fmt = "console" if tty and not journal else "json"
    processors: list = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    if fmt == "console":
        processors.append(structlog.dev.ConsoleRenderer(colors=tty))
        factory = structlog.PrintLoggerFactory(stream)
    else:
        processors += [structlog.processors.format_exc_info, JsonLines(syslog_prefix=journal)]
        factory = structlog.BytesLoggerFactory(getattr(stream, "buffer", stream))
    structlog.configure(
        processors=processors,
        wrapper_class=structlog.make_filtering_bound_logger(LEVELS[level]),
        logger_factory=factory,
        cache_logger_on_first_use=True,
    )
    return fmt


def get_logger(name: str, **context: Any) -> structlog.typing.FilteringBoundLogger:
    """A logger carrying ``logger=name`` and ``context`` on every line."""
    return structlog.get_logger().bind(logger=name, **context)
