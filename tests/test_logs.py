"""structlog setup: JSON lines in files and pipes, filtering, syslog prefix under journald, a real pty."""

from __future__ import annotations

import io
import json
import os

import pytest
import structlog

from tracker.logs import configure_logging, get_logger, under_journal


@pytest.fixture(autouse=True)
def _reset(monkeypatch):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    yield
    structlog.reset_defaults()


def _lines(path) -> list[bytes]:
    return path.read_bytes().splitlines()


def test_json_lines_and_level_filter(tmp_path):
    path = tmp_path / "log"
    with open(path, "wb") as f:
        assert configure_logging("info", "auto", f) == "json"  # a file is not a terminal
        log = get_logger("xm", port="/dev/ttyUSB0")
        log.debug("per-packet noise", n=1)
        log.info("state", state="streaming", rate_hz=120.0)
        log.warning("gap", samples=3)
    lines = _lines(path)
    assert len(lines) == 2
    first = json.loads(lines[0])
    assert first["event"] == "state" and first["level"] == "info" and first["logger"] == "xm"
    assert first["port"] == "/dev/ttyUSB0" and first["rate_hz"] == 120.0 and "timestamp" in first
    assert json.loads(lines[1])["level"] == "warning"


def test_syslog_priority_prefix_under_journald(tmp_path, monkeypatch):
    path = tmp_path / "journal"
    with open(path, "wb") as f:
        st = os.fstat(f.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        assert under_journal(f)
        configure_logging("debug", "auto", f)
        log = get_logger("svc")
        log.debug("d")
        log.info("i")
        log.warning("w")
        log.error("e")
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            log.exception("failed")
    lines = _lines(path)
    assert [line[:3] for line in lines] == [b"<7>", b"<6>", b"<4>", b"<3>", b"<3>"]
    assert "RuntimeError: boom" in json.loads(lines[-1][3:])["exception"]


def test_journal_stream_of_another_file_is_ignored(tmp_path, monkeypatch):
    other = tmp_path / "other"
    other.write_bytes(b"")
    st = os.stat(other)
    monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
    with open(tmp_path / "log", "wb") as f:
        assert not under_journal(f)
    monkeypatch.setenv("JOURNAL_STREAM", "garbage")
    assert not under_journal(io.BytesIO())


def test_pretty_console_on_a_real_terminal():
    master, slave = os.openpty()
    try:
        with os.fdopen(slave, "w", closefd=False) as tty:
            assert configure_logging("info", "auto", tty) == "console"
            get_logger("xm").info("streaming", devices=3)
            tty.flush()
        out = os.read(master, 65536).decode()
    finally:
        os.close(master)
        os.close(slave)
    assert "streaming" in out and "devices" in out and "\x1b[" in out  # coloured, not JSON
    with pytest.raises(json.JSONDecodeError):
        json.loads(out)
