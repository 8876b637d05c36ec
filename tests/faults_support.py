"""Shared by tests/test_faults_*.py: an in-process daemon (tracker.service.Service) on the simulated
XM and coil board (ptys, the real drivers), zenoh on a free port, and helpers to wait for conditions."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import socket
import termios
import threading
import time
from collections.abc import Callable
from pathlib import Path

from firmware_protocol.xbus_messages import xm_baud_needed
from tracker.bench.daemon import SEGMENT_DIDS, SEGMENT_NAMES, free_port
from tracker.config import Config, DeviceId, load_config
from tracker.service import Service


def sim_config(tmp_path: Path, n_segments: int = 1, text: str = "") -> Config:
    """The embedded default (simulated devices) with zenoh on a free port; ``n_segments`` > 1 uses the
    rig's built-in ``walk`` scenario with that many remote MTx (as tracker.bench.daemon does)."""
    f = tmp_path / "faults.toml"
    f.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n[logging]\nlevel = "warning"\n' + text)
    cfg = load_config(f)
    if n_segments > 1:
        devices = dataclasses.replace(
            cfg.devices,
            expected_mtx=n_segments + 1,
            baud=xm_baud_needed(n_segments + 1, cfg.devices.rate_hz),
            segments={DeviceId(d): n for d, n in zip(SEGMENT_DIDS[:n_segments], SEGMENT_NAMES[:n_segments],
                                                      strict=True)},
        )
        cfg = dataclasses.replace(cfg, devices=devices,
                                  simulation=dataclasses.replace(cfg.simulation, scenario="walk"))
    return cfg


class Timed:
    """Every pose the service publishes, with the monotonic time it was handed to zenoh."""

    def __init__(self) -> None:
        self.poses: list = []
        self.times: list[float] = []

    def __call__(self, pose) -> None:
        self.poses.append(pose)
        self.times.append(time.monotonic())

    def segment(self, name: str) -> list:
        return [p for p in self.poses if p.segment == name]


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str,
               detail: Callable[[], str] | None = None) -> None:
    """:func:`wait_for` for a test without an event loop (zenoh's callbacks fill what it waits on):
    poll every 10 ms; AssertionError on timeout, with ``detail()`` appended (a daemon's stderr)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}"
                                 + (f"; {detail()}" if detail is not None else ""))
        time.sleep(0.01)


async def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll ``predicate`` every 10 ms; the monotonic time it became true. AssertionError on timeout."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        await asyncio.sleep(0.01)
    return time.monotonic()


async def started(svc: Service, timeout_s: float = 20.0) -> asyncio.Task:
    """Start ``svc.run()`` and wait until poses flow."""
    task = asyncio.get_running_loop().create_task(svc.run())
    try:
        await wait_for(lambda: svc.counters.poses > 0 or task.done(), timeout_s, "the first pose")
    except AssertionError:
        await stopped_anyway(svc, task)
        raise
    if task.done():
        raise AssertionError(f"the service ended early with {task.result()}")
    return task


async def stop(svc: Service, task: asyncio.Task) -> int:
    svc.request_stop("test")
    return await asyncio.wait_for(task, 10.0)


async def stopped_anyway(svc: Service, task: asyncio.Task) -> None:
    """After a failed wait: stop the service the way the daemon stops (its zenoh session closed), not by
    cancelling it. Why: a task cancelled and then cancelled again by asyncio.run's clean-up skipped the
    close, and zenoh's threads then kept the interpreter (and the whole pytest run) from exiting."""
    if task.done():
        return
    svc.request_stop("test failed")
    try:
        await asyncio.wait_for(asyncio.shield(task), 10.0)
    except BaseException:  # noqa: BLE001 (the test's own failure is what gets reported)
        task.cancel()


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class NotifySink:
    """systemd's side of sd_notify: a datagram socket at $NOTIFY_SOCKET that keeps every datagram with
    the monotonic time it arrived (a thread reads it). Use as a context manager."""

    def __init__(self, tmp_path: Path, monkeypatch, watchdog_usec: int | None = 5_000_000) -> None:
        address = str(tmp_path / "notify.sock")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(address)
        self._sock.settimeout(0.2)
        self.messages: list[tuple[float, list[str]]] = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        monkeypatch.setenv("NOTIFY_SOCKET", address)
        if watchdog_usec is None:
            monkeypatch.delenv("WATCHDOG_USEC", raising=False)
        else:
            monkeypatch.setenv("WATCHDOG_USEC", str(watchdog_usec))
        monkeypatch.delenv("WATCHDOG_PID", raising=False)

    def _receive(self) -> None:
        while not self._done.is_set():
            try:
                self.messages.append((time.monotonic(), self._sock.recv(4096).decode().split("\n")))
            except TimeoutError:
                continue

    def times_of(self, line: str) -> list[float]:
        """When each datagram that holds ``line`` (e.g. "WATCHDOG=1") arrived."""
        return [t for t, lines in list(self.messages) if line in lines]

    def __enter__(self) -> NotifySink:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        self._thread.join()
        self._sock.close()


def port_driver_that(monkeypatch, cstopb: str) -> None:
    """A serial port driver's answer to 2 stop bits, on a real pty (``termios.tcsetattr`` wrapped, for
    pyserial and everyone else in the process): "refuse" (tcsetattr fails with EINVAL, as some
    Bluetooth virtual ports), "ignore" (it succeeds but keeps 1: Linux's tcsetattr succeeds if any
    change took) or "all" (it refuses every setting)."""
    real = termios.tcsetattr

    def tcsetattr(fd, when, attrs):
        if cstopb == "all" or (cstopb == "refuse" and attrs[2] & termios.CSTOPB):
            raise termios.error(22, "Invalid argument")
        if cstopb == "ignore":
            attrs = [attrs[0], attrs[1], attrs[2] & ~termios.CSTOPB, *attrs[3:]]
        return real(fd, when, attrs)

    monkeypatch.setattr(termios, "tcsetattr", tcsetattr)
