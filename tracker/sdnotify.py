"""systemd's readiness protocol (sd_notify): a datagram to $NOTIFY_SOCKET, no library needed.

The daemon sends READY=1 once it serves (zenoh up; the devices may still be awaited), WATCHDOG=1 from
its processing loop while streaming (so a stuck pipeline, not just a stuck process, trips WatchdogSec)
and from its status loop while a device is awaited, STATUS=<one line> on state changes and STOPPING=1
on shutdown. Without $NOTIFY_SOCKET (not under systemd) every call is a cheap no-op.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, address: str | None = None):
        address = os.environ.get("NOTIFY_SOCKET") if address is None else address
        self._sock: socket.socket | None = None
        self._addr = None
        if address and address[0] in "@/":
            # a leading '@' names a Linux abstract socket: its first byte is NUL on the wire
            self._addr = "\0" + address[1:] if address[0] == "@" else address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=value`` lines in one datagram; False when not under systemd or if it failed."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto("\n".join(assignments).encode(), self._addr)
            return True
        except OSError:  # systemd gone (shutdown) or socket full: never take the daemon down for it
            return False

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify("STATUS=" + text.replace("\n", " "))

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_interval_s() -> float | None:
    """Half of systemd's WatchdogSec for this process (ping at least this often), or None if unset."""
    usec, pid = os.environ.get("WATCHDOG_USEC"), os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return int(usec) / 2e6
    except ValueError:
        return None
