"""The client API without a daemon: real zenoh sessions in this process (a router on a free loopback
port, never 7447), foreign and malformed payloads on the pose keys, bounded queues, queries that
nobody answers, and ``tracker sub`` against that router.

Where the publisher is the client's own session, counts are exact: no transport between them that
could drop under congestion (zenoh still delivers on its own threads, so the tests wait for it)."""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh
from faults_support import wait_until

from tracker.bench.daemon import free_port
from tracker.client import (
    AsyncReadingQueue,
    PoseClient,
    Reading,
    ReadingQueue,
    decode_sample,
    session_config,
)
from tracker.payloads import ENCODING_CDR, ENCODING_JSON, CdrPoseEncoder, PayloadError, encode_pose_json
from tracker.pose import Pose

REPO = Path(__file__).resolve().parents[1]
KEY = "wearable/demo/upper_arm/pose"


def _pose(i: int) -> Pose:
    return Pose(
        "upper_arm", i, i / 120, np.array([0.1, 0.2, 0.3]), np.zeros(3), np.zeros(3),
        np.array([1.0, 0, 0, 0]), np.array([1.0, 0, 0, 0]), np.eye(6) * 1e-4,
    )  # fmt: skip


def _json(i: int) -> bytes:
    return encode_pose_json(_pose(i))


def _wait(pred, timeout_s: float = 30.0, what: str = "condition") -> None:
    wait_until(pred, timeout_s, what)


@pytest.fixture
def router():
    """A zenoh router on a free port: (session, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    s = zenoh.open(session_config(connect=(), mode="router", listen=(endpoint,)))
    yield s, endpoint
    s.close()


@pytest.fixture
def local():
    """One peer session that publishes and subscribes itself (exact delivery, see the docstring)."""
    s = zenoh.open(session_config(connect=(), mode="peer"))
    yield s
    s.close()


def _put(session: zenoh.Session, payload: bytes, encoding: str = ENCODING_JSON, key: str = KEY) -> None:
    session.put(key, payload, encoding=zenoh.Encoding(encoding))


# -- malformed and foreign payloads -------------------------------------------------------------------
def _good_cdr() -> bytes:
    return CdrPoseEncoder().encode(_pose(1))


def _with(field: str, raw: str) -> bytes:
    """The pose JSON with one field's value replaced by raw JSON text (e.g. an integer beyond float64)."""
    d = json.loads(_json(1))
    d[field] = "@@"
    return json.dumps(d).replace('"@@"', raw).encode()


FOREIGN = [
    (b"[" * 100_000, ENCODING_JSON, "nested too deeply"),  # RecursionError escaped the decoder
    (_with("time_s", "1" + "0" * 400), ENCODING_JSON, "time_s is out of float64 range"),  # OverflowError
    (_with("covariance", "[" + "1" * 400 + "," + ",".join(["0"] * 35) + "]"), ENCODING_JSON,
     r"covariance\[0\] is out of float64 range"),
    (_with("flags", "-1"), ENCODING_JSON, "flags must be within"),  # read as every flag set before
    (b'{"v": 1, "type": "status"}', ENCODING_JSON, "type is 'status'"),
    (b"not json", ENCODING_JSON, "not valid JSON"),
    (_good_cdr()[:100], ENCODING_CDR, "too short"),
    (b"\x00\x01\x00\x00" + b"\xff" * 20, ENCODING_CDR, "frame_id length"),
    (_json(1), "text/plain", "unknown encoding"),
    (_json(1), "zenoh/bytes", "unknown encoding"),  # a publisher that set no encoding
]  # fmt: skip


def test_foreign_payloads_on_a_pose_key_go_to_on_error_and_the_subscription_lives_on(router, capfd):
    """Each sample that is no pose: one on_error call naming the key and the problem, counted; none
    an exception on zenoh's thread (zenoh printed "callback error" and a traceback for the deep
    JSON); and the poses around them still arrive."""
    session, endpoint = router
    with PoseClient([endpoint], "client") as client:
        readings: list[Reading] = []
        errors: list[str] = []
        client.subscribe("wearable/**", readings.append, errors.append)
        pub = session.declare_publisher(KEY)
        _wait(lambda: pub.matching_status.matching, what="the client's subscription")
        _put(session, _json(0))
        for payload, encoding, _ in FOREIGN:
            _put(session, payload, encoding)
        _put(session, _good_cdr(), ENCODING_CDR)
        _put(session, _json(2))
        _put(session, b"not a pose", "text/plain", "wearable/demo/status")  # not a pose key: ignored
        _wait(lambda: len(readings) == 3, what="the poses after the foreign payloads")
        assert len(errors) == len(FOREIGN), errors
        for message, (_, _, expected) in zip(errors, FOREIGN, strict=True):
            assert message.startswith(f"{KEY}: ")
            assert re.search(expected, message), (expected, message)
        assert client.decode_errors == len(FOREIGN) and client.last_error == errors[-1]
        assert [r.encoding for r in readings] == [ENCODING_JSON, ENCODING_CDR, ENCODING_JSON]
        assert [r.pose.index for r in readings if r.pose] == [0, 2]
        pub.undeclare()
    err = capfd.readouterr().err
    assert "Traceback" not in err and "callback error" not in err, err


def test_decode_sample_names_the_key():
    with pytest.raises(PayloadError, match=f"^{KEY}: pose JSON: not valid JSON"):
        decode_sample(KEY, b"{", ENCODING_JSON)
    with pytest.raises(PayloadError, match="not a pose key"):
        decode_sample("wearable/demo/status", _json(1), ENCODING_JSON)


def test_a_reading_says_whether_it_is_from_the_smoothed_stream():
    """A CDR pose has no flags: the key tells the streams apart under ``.../pose/**``."""
    cdr = _good_cdr()
    assert not decode_sample(KEY, _json(1), ENCODING_JSON).smoothed
    assert not decode_sample(KEY + "/cdr", cdr, ENCODING_CDR).smoothed
    assert decode_sample(KEY + "/smoothed", _json(1), ENCODING_JSON).smoothed
    r = decode_sample(KEY + "/smoothed/cdr", cdr, ENCODING_CDR)
    assert r.smoothed and (r.subject, r.segment) == ("demo", "upper_arm")


# -- bounded queues ------------------------------------------------------------------------------------
def test_the_thread_queue_keeps_the_newest_and_counts_what_it_dropped(local):
    """A consumer that does not keep up: memory stays at maxsize readings (a SimpleQueue grew without
    end), the newest kept, the rest counted."""
    with PoseClient(session=local) as client:
        q = client.subscribe_queue(KEY, maxsize=50)
        assert isinstance(q, ReadingQueue)
        for i in range(500):
            _put(local, _json(i))
        _wait(lambda: q.dropped == 450, what="all 500 poses delivered")
        assert q.qsize() == 50
        got = []
        for _ in range(50):
            got.append(q.get_nowait().pose.index)
            q.task_done()
        assert got == list(range(450, 500))
        _bounded(q.join)  # the dropped ones count as done: join() does not wait for them forever


def test_the_asyncio_queue_is_bounded_while_the_loop_is_busy_and_the_consumer_slow(local):
    """Poses while the loop is blocked (the puts run on it) and nobody reads: at most maxsize readings
    wait in the queue and maxsize in the hand-over (not one call_soon_threadsafe per pose), the
    newest kept, every other one counted in ``dropped``."""
    n, maxsize = 3000, 100

    async def main() -> tuple[list[int], int, int]:
        with PoseClient(session=local) as client:
            q = client.subscribe_asyncio(KEY, maxsize=maxsize)
            assert isinstance(q, AsyncReadingQueue)
            loop = asyncio.get_running_loop()
            for i in range(n):  # blocks the loop: nothing is drained meanwhile
                _put(local, _json(i))
            # still blocking the loop: maxsize wait in the hand-over, the rest were dropped there
            _wait(lambda: q.dropped == n - maxsize, what="every pose delivered to the hand-over")
            assert q.qsize() == 0
            handles = len(getattr(loop, "_ready", ()))  # CPython's ready queue: the wake-ups waiting
            await asyncio.sleep(0)  # the one pending drain runs
            await asyncio.sleep(0)
            got = [q.get_nowait().pose.index for _ in range(q.qsize())]
            return got, q.dropped, handles

    got, dropped, handles = asyncio.run(main())
    assert got == list(range(n - maxsize, n))
    assert dropped == n - maxsize
    assert handles <= 2, handles  # one drain (3000 before the hand-over was bounded)


def test_readings_for_a_closed_loop_are_let_go_quietly(local, capfd):
    """The application's loop ended while the subscription is still declared: no exception on zenoh's
    thread, nothing kept, and close() still works."""
    loop = asyncio.new_event_loop()
    client = PoseClient(session=local)
    q = client.subscribe_asyncio(KEY, loop=loop, maxsize=10)
    loop.close()
    for i in range(20):
        _put(local, _json(i))
    _wait(lambda: q.loop_closed, what="a reading for the closed loop")
    assert q.qsize() == 0
    client.close()
    err = capfd.readouterr().err
    assert "Traceback" not in err and "callback error" not in err, err


def test_a_callback_that_raises_does_not_end_the_subscription(local):
    """zenoh catches what a user's callback raises (and prints it); the next pose still comes."""
    seen: list[int] = []

    def bad(reading: Reading) -> None:
        seen.append(reading.pose.index)
        raise RuntimeError("a bug in the application")

    with PoseClient(session=local) as client:
        client.subscribe(KEY, bad)
        _put(local, _json(1))
        _put(local, _json(2))
        _wait(lambda: len(seen) == 2, what="the second pose")
        assert seen == [1, 2]


# -- queries nobody answers ------------------------------------------------------------------------------
def _bounded(fn, timeout_s: float = 30.0):
    """fn() on a thread; its result, or an AssertionError if it has not returned within timeout_s."""
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    t.start()
    t.join(timeout_s)
    assert out, f"{fn} did not return within {timeout_s} s"
    return out[0]


def test_queries_without_a_daemon_end_with_a_clear_empty_result():
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    with PoseClient([endpoint], "peer") as client:
        assert _bounded(lambda: client.status(timeout_s=1.0)) is None
        assert _bounded(lambda: client.config(timeout_s=1.0)) is None
        assert _bounded(lambda: client.alive(timeout_s=1.0)) == []
        assert _bounded(lambda: client.get("wearable/**", timeout_s=1.0)) == []
    # client mode: no router, no session (at once)
    assert isinstance(_bounded(lambda: _raised(lambda: PoseClient([endpoint], "client"))), zenoh.ZError)


def _raised(fn) -> BaseException | None:
    try:
        fn()
    except BaseException as exc:  # noqa: BLE001 - handed to the test to check
        return exc
    return None


def test_answers_that_are_no_status_or_configuration_are_payload_errors(router):
    """A foreign queryable on the daemon's keys: PayloadError naming the key (config() raised
    json's JSONDecodeError; status's was already a PayloadError)."""
    session, endpoint = router

    def answer(query: zenoh.Query) -> None:
        query.reply(str(query.key_expr), b"{not json", encoding=zenoh.Encoding(ENCODING_JSON))

    qs = [session.declare_queryable(f"wearable/demo/{k}", answer) for k in ("status", "config")]
    try:
        with PoseClient([endpoint], "client") as client:
            with pytest.raises(PayloadError, match="status JSON: not valid JSON"):
                client.status()
            with pytest.raises(PayloadError, match="wearable/demo/config: the configuration is not valid"):
                client.config()
    finally:
        for q in qs:
            q.undeclare()


# -- tracker sub ---------------------------------------------------------------------------------------
def _sub(*argv: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "tracker", "sub", *argv], cwd=REPO,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _first_line(stream, timeout_s: float = 30.0) -> str:
    """The next line of a pipe, read on a thread so that the wait is bounded."""
    return _bounded(stream.readline, timeout_s)


def test_tracker_sub_says_at_once_that_the_key_carries_no_poses(router):
    """A subscription to a foreign stream printed nothing until it ended; now its first undecodable
    sample is on stderr while it runs, and the count at the end."""
    session, endpoint = router
    proc = _sub(KEY, "--connect", endpoint, "--mode", "client", "--count", "1")
    try:
        pub = session.declare_publisher(KEY, encoding=zenoh.Encoding(ENCODING_JSON))
        _wait(lambda: pub.matching_status.matching, what="tracker sub's subscription")
        pub.put(b"garbage")
        line = _first_line(proc.stderr)
        assert line.startswith(f"tracker sub: not a pose: {KEY}: pose JSON: not valid JSON"), line
        pub.put(_json(5))
        out, err = proc.communicate(timeout=30)
        pub.undeclare()
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert [json.loads(x)["index"] for x in out.splitlines()] == [5]
    assert "1 undecodable samples" in err


def test_tracker_sub_timeout_without_poses_exits_1_saying_so():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = _sub("--connect", endpoint, "--timeout", "1")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and out == ""
    assert "timeout: 0 of any poses received" in err
