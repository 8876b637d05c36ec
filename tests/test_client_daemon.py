"""The client API and ``tracker sub`` against a real daemon: ``python -m tracker run`` processes on
the embedded default (simulated devices) with zenoh on free loopback ports (never 7447).

A restarted daemon is told from the one before by its poses' ``host_time_ns``: CLOCK_MONOTONIC when
the MTData arrived, the same clock as this process's ``time.monotonic_ns()``."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from faults_support import wait_until

from tracker.bench.daemon import free_port
from tracker.client import PoseClient, Reading, ReadingQueue
from tracker.payloads import ENCODING_CDR, ENCODING_JSON
from tracker.pose import PoseFlags

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
SEGMENT_KEY = "wearable/demo/upper_arm/pose"


def _wait(pred, timeout_s: float = 60.0, what: str = "condition", daemon: Daemon | None = None) -> None:
    wait_until(pred, timeout_s, what, (lambda: f"daemon: {daemon.tail()}") if daemon else None)


class Daemon:
    """``tracker run`` on a config of its own (zenoh router on ``port``); start() again after stop()."""

    def __init__(self, tmp: Path, port: int, zenoh_extra: str = "", extra: str = ""):
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.config = tmp / f"daemon-{port}.toml"
        self.config.write_text(
            f'[zenoh]\nlisten = ["{self.endpoint}"]\n{zenoh_extra}[logging]\nformat = "json"\n{extra}'
        )
        self.proc: subprocess.Popen | None = None
        self.log = tmp / f"daemon-{port}.log"

    def start(self) -> None:
        with self.log.open("a") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "tracker", "run", "--config", str(self.config)],
                cwd=REPO, stdout=subprocess.DEVNULL, stderr=log,
            )  # fmt: skip

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def tail(self) -> str:
        return self.log.read_text()[-3000:] if self.log.exists() else ""


def _drain(q: ReadingQueue) -> list[Reading]:
    out = []
    while not q.empty():
        out.append(q.get_nowait())
    return out


class Lines:
    """A process's stdout lines, read on a thread (so that every wait on them is bounded)."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._t.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def json(self) -> list[dict]:
        return [json.loads(x) for x in list(self.lines)]


def _sub(*argv: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "tracker", "sub", *argv], cwd=REPO,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


# -- a daemon that restarts -------------------------------------------------------------------------------
def test_subscribers_started_before_the_daemon_get_poses_and_again_after_it_restarts(tmp_path):
    """A PoseClient in peer mode and ``tracker sub`` (peer) are up before the daemon; a client-mode
    PoseClient joins once it streams. The daemon stops (SIGTERM) and starts again on the same port:
    all three get the new daemon's poses with nothing done on their side; then Ctrl-C ends ``tracker
    sub`` cleanly, every line it wrote one whole JSON pose."""
    daemon = Daemon(tmp_path, free_port())
    peer = PoseClient([daemon.endpoint], "peer")
    q_peer = peer.subscribe_queue(SEGMENT_KEY, maxsize=100_000)
    sub = _sub(SEGMENT_KEY, "--connect", daemon.endpoint)
    lines = Lines(sub)
    client = None
    try:
        daemon.start()
        _wait(lambda: q_peer.qsize() >= 20 and len(lines.lines) >= 20, what="poses", daemon=daemon)
        client = PoseClient([daemon.endpoint], "client")
        q_client = client.subscribe_queue(SEGMENT_KEY, maxsize=100_000)
        _wait(lambda: q_client.qsize() >= 20, what="poses at the client-mode session")
        daemon.stop()
        t_restart = time.monotonic_ns()
        daemon.start()
        firsts = {"peer": _drain(q_peer), "client": _drain(q_client)}
        assert all(r.pose.host_time_ns < t_restart for rs in firsts.values() for r in rs)
        news: dict[str, list[Reading]] = {"peer": [], "client": []}

        def again() -> bool:
            news["peer"] += _drain(q_peer)
            news["client"] += _drain(q_client)
            sub_new = [d for d in lines.json() if d["host_time_ns"] > t_restart]
            return all(sum(r.pose.host_time_ns > t_restart for r in rs) >= 20 for rs in news.values()) and (
                len(sub_new) >= 20)

        _wait(again, what="poses of the restarted daemon", daemon=daemon)
        sub.send_signal(signal.SIGINT)
        _, err = sub.communicate(timeout=30)
        assert sub.returncode == 0 and "Traceback" not in err, err
        docs = lines.json()  # every line parses: whole lines, flushed one by one
        assert {d["key"] for d in docs} == {SEGMENT_KEY} and len(docs) == len(lines.lines)
        assert q_peer.dropped == 0 and q_client.dropped == 0
    finally:
        sub.kill()
        daemon.stop()
        peer.close()
        if client is not None:
            client.close()


# -- one daemon with every stream, for the rest ---------------------------------------------------------
@pytest.fixture(scope="module")
def daemon(tmp_path_factory) -> Iterator[Daemon]:
    """JSON and CDR (payload both), causal and smoothed; streaming when handed over."""
    d = Daemon(tmp_path_factory.mktemp("client-daemon"), free_port(), 'payload = "both"\n',
               "[tracking]\nsmoothed_lag_s = 0.3\n")
    d.start()
    try:
        with PoseClient([d.endpoint], "peer") as c:
            _wait(lambda: getattr(c.status(), "state", None) == "streaming", what="streaming", daemon=d)
        yield d
    finally:
        d.stop()


def test_cdr_and_smoothed_streams_decode_to_the_daemons_json_of_the_same_pose(daemon):
    """Causal and smoothed, each CDR reading equals the JSON reading of the same sample (stamp =
    round(time_s * 1e9)): position, orientation, covariance (NaN where the JSON has null), names."""
    with PoseClient([daemon.endpoint], "peer") as c:
        q = c.subscribe_queue("wearable/demo/upper_arm/pose/**", maxsize=100_000)
        got: list[Reading] = []

        def enough() -> bool:
            got.extend(_drain(q))
            return sum(r.key.endswith("/smoothed/cdr") for r in got) >= 60

        _wait(enough, what="smoothed CDR poses")
    assert {r.key for r in got} == {SEGMENT_KEY + s for s in ("", "/cdr", "/smoothed", "/smoothed/cdr")}
    for stream in ("", "/smoothed"):
        js = {round(r.pose.time_s * 1e9): r for r in got if r.key == SEGMENT_KEY + stream}
        cdr = [r for r in got if r.key == SEGMENT_KEY + stream + "/cdr"]
        pairs = [(js[r.ros.stamp_ns], r) for r in cdr if r.ros.stamp_ns in js]
        assert len(pairs) >= 50, (stream, len(pairs))
        for j, b in pairs:
            assert j.encoding == ENCODING_JSON and b.encoding == ENCODING_CDR
            assert (j.subject, j.segment, b.subject, b.segment) == ("demo", "upper_arm") * 2
            assert j.smoothed == b.smoothed == (stream == "/smoothed")
            assert bool(j.pose.flags & PoseFlags.SMOOTHED) == j.smoothed
            assert b.ros.frame_id == "wearable_source"
            for name in ("position_m", "quat_global_sensor", "covariance"):
                assert np.array_equal(getattr(j, name), getattr(b, name), equal_nan=True), name
            assert np.array_equal(b.ros.orientation_xyzw, j.quat_global_sensor[[1, 2, 3, 0]])
        # the smoothed stream's poses are the same samples as the causal ones, behind them
        idx = [j.pose.index for j, _ in pairs]
        assert idx == sorted(idx) and np.all(np.diff(idx) == 1)


def test_tracker_sub_piped_writes_count_json_lines(daemon):
    out = subprocess.run(
        [sys.executable, "-m", "tracker", "sub", "wearable/demo/*/pose/**", "--connect", daemon.endpoint,
         "--count", "40"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0 and out.stderr == "", out.stderr
    docs = [json.loads(x) for x in out.stdout.splitlines()]
    assert len(docs) == 40
    for d in docs:  # JSON and CDR readings, strict JSON (a NaN covariance as null)
        assert d["key"].startswith("wearable/demo/") and d["subject"] == "demo"
        assert len(d["position_m"]) == 3 and len(d["covariance"]) == 36
    assert any("stamp_ns" in d for d in docs) and any("index" in d for d in docs)


def test_tracker_sub_ends_quietly_when_its_reader_goes(daemon):
    """``tracker sub | head -1``: the pipe closes under it; exit 0, no traceback."""
    sub = _sub("--connect", daemon.endpoint)
    try:
        first = sub.stdout.readline()
        assert json.loads(first)["key"].endswith("/pose")
        sub.stdout.close()  # the reader goes: the next write gets EPIPE
        rc = sub.wait(timeout=30)
        err = sub.stderr.read()
    finally:
        sub.kill()
    assert rc == 0 and "Traceback" not in err and "Exception ignored" not in err, (rc, err)


def test_tracker_sub_timeout_without_count_ends_with_0_after_poses(daemon):
    """``--timeout S`` alone: S seconds of poses and exit 0 (it exited 1, "timeout: N of any poses
    received", after a run that got every pose)."""
    out = subprocess.run(
        [sys.executable, "-m", "tracker", "sub", "--connect", daemon.endpoint, "--timeout", "2"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert len(out.stdout.splitlines()) > 0 and "timeout" not in out.stderr


def _readme_examples() -> list[str]:
    text = README.read_text()
    section = text.split("## Subscribing from a program\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def test_readme_has_the_two_examples():
    examples = _readme_examples()
    assert len(examples) == 2 and all(len(e.strip().splitlines()) <= 16 for e in examples)


@pytest.mark.parametrize("which", [0, 1], ids=["threaded", "asyncio"])
def test_the_readmes_examples_run_against_a_daemon(daemon, which):
    """The code of README's "Subscribing from a program" as written, on this daemon's endpoint."""
    code = _readme_examples()[which].replace("tcp/127.0.0.1:7447", daemon.endpoint)
    assert daemon.endpoint in code
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    if which == 0:
        assert lines[0].startswith("daemon: ") and lines[0] != "daemon: no answer"
        assert lines[-1] == "dropped: 0"
        assert len(lines) == 12 and all(x.split()[0] in ("upper_arm", "source") for x in lines[1:-1])
    else:
        assert len(lines) == 10 and all(x.startswith(SEGMENT_KEY) for x in lines)
        assert {x.split()[1] for x in lines} <= {"True", "False"}


def test_tracker_sub_ended_by_sigterm_closes_and_says_so(daemon):
    """SIGTERM (a supervisor, `timeout`): whole lines, the session closed, exit 143 (128 + SIGTERM);
    it was killed mid-run with -15 before 2026-12-24."""
    sub = _sub("--connect", daemon.endpoint)
    try:
        first = sub.stdout.readline()
        assert json.loads(first)["key"].endswith("/pose")
        sub.send_signal(signal.SIGTERM)
        rest, err = sub.communicate(timeout=30)
    finally:
        sub.kill()
    assert sub.returncode == 143, (sub.returncode, err)
    assert "Traceback" not in err and all(json.loads(line) for line in rest.splitlines())
