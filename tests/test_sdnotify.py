"""sd_notify against real unix datagram sockets (a path and an abstract name)."""

from __future__ import annotations

import os
import socket

import pytest

from tracker.sdnotify import Notifier, watchdog_interval_s


def _receiver(address: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + address[1:] if address.startswith("@") else address)
    s.settimeout(5)
    return s


@pytest.mark.parametrize("kind", ["path", "abstract"])
def test_messages_arrive_as_systemd_reads_them(tmp_path, monkeypatch, kind):
    address = str(tmp_path / "notify") if kind == "path" else f"@tracker-test-{os.getpid()}"
    rx = _receiver(address)
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    n = Notifier()
    assert n.enabled
    assert n.ready("streaming 3 MTx")
    assert rx.recv(4096) == b"READY=1\nSTATUS=streaming 3 MTx"
    assert n.watchdog() and rx.recv(4096) == b"WATCHDOG=1"
    assert n.status("coil board lost\nreopening") and rx.recv(4096) == b"STATUS=coil board lost reopening"
    assert n.stopping() and rx.recv(4096) == b"STOPPING=1"
    rx.close()
    if kind == "path":
        os.unlink(address)
    assert not n.watchdog()  # nobody listens any more: reported, not raised
    n.close()


def test_without_notify_socket_it_is_a_no_op(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready() and not n.watchdog()
    assert not Notifier("relative/name").enabled  # not a socket address systemd would give


def test_watchdog_interval(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "5000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_interval_s() == 2.5
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))  # meant for another process
    assert watchdog_interval_s() is None
    monkeypatch.delenv("WATCHDOG_USEC")
    assert watchdog_interval_s() is None
