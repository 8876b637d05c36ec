"""A real zenoh publisher here, real subscribers (in another process, and here), real sockets.

Each test uses its own free loopback port (never 7447, which a running daemon may hold).
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh
from faults_support import wait_until

from tracker.client import PoseClient, parse_pose_key
from tracker.config import ZenohConfig, config_to_dict, load_config
from tracker.payloads import ENCODING_CDR, ENCODING_JSON, Status, decode_status
from tracker.pose import Pose, PoseFlags
from tracker.publisher import PublisherError, ZenohPublisher

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port != 7447:
            return port


def _cfg(port: int, **kw) -> ZenohConfig:
    return ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",), subject="t", **kw)


def _pose(segment: str, i: int, rate_hz: float = 120.0) -> Pose:
    rng = np.random.default_rng(i)
    q = rng.normal(size=4)
    return Pose(
        segment=segment, index=i, time_s=i / rate_hz, position_m=rng.normal(size=3) * 0.3,
        position_source_m=rng.normal(size=3), velocity_mps=rng.normal(size=3),
        quat_global_sensor=q / np.linalg.norm(q),
        quat_global_source=np.array([1.0, 0, 0, 0]), covariance=np.diag(rng.uniform(1e-5, 1e-3, 6)),
        since_magnetic_s=i * 0.01, innovation_nis=1.0, flags=PoseFlags(i % 4),
    )  # fmt: skip


def _wait(pred, timeout_s=15.0, what="condition"):
    wait_until(pred, timeout_s, what)


def test_subscriber_in_another_process_receives_every_pose_of_a_burst():
    port = free_port()
    segments = ["upper_arm", "forearm"]
    n_per_segment = 400
    with ZenohPublisher(_cfg(port), segments) as pub:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tracker", "sub", "wearable/t/*/pose",
             "--connect", f"tcp/127.0.0.1:{port}",
             "--count", str(n_per_segment * len(segments)), "--timeout", "60"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
        )  # fmt: skip
        try:
            _wait(lambda: all(pub.has_subscribers(s) for s in segments), 30, "the subscriber to match")
            sent = {}
            for i in range(n_per_segment):  # a burst at ~1 kHz per segment, 8x the daemon's 120 Hz
                for seg in segments:
                    p = _pose(seg, i)
                    assert pub.publish_pose(p)
                    sent[(seg, i)] = p
                time.sleep(0.001)  # unpaced, a loaded 2-core machine can overrun zenoh's queue (drop policy)
            out, err = proc.communicate(timeout=90)
        finally:
            proc.kill()
        assert proc.returncode == 0, err
        assert pub.stats.poses == {"upper_arm": n_per_segment, "forearm": n_per_segment, "source": 0}
    lines = [json.loads(line) for line in out.splitlines()]
    got = {(d["segment"], d["index"]): d for d in lines}
    assert len(lines) == len(sent) and set(got) == set(sent)
    for key, d in got.items():
        assert d["key"] == f"wearable/t/{key[0]}/pose"
        assert d["position_m"] == sent[key].position_m.tolist()
        assert d["quat_global_sensor"] == sent[key].quat_global_sensor.tolist()
        assert d["flags"] == int(sent[key].flags)
    # per key, zenoh keeps the order
    for seg in segments:
        idx = [d["index"] for d in lines if d["segment"] == seg]
        assert idx == sorted(idx)


def test_cdr_and_both_payloads_decode_by_encoding():
    port = free_port()
    with ZenohPublisher(_cfg(port, payload="both", frame_id="src", stamp_offset_ns=10**18), ["arm"]) as pub:
        with PoseClient([f"tcp/127.0.0.1:{port}"], "client") as client:
            q = client.subscribe_queue("wearable/t/arm/**")
            _wait(lambda: pub.has_subscribers("arm") and pub._pub_cdr["arm"].matching_status.matching)
            pub.publish_pose(_pose("arm", 7))
            a, b = sorted((q.get(timeout=10), q.get(timeout=10)), key=lambda r: r.key)
    assert (a.key, a.encoding, a.pose.index) == ("wearable/t/arm/pose", ENCODING_JSON, 7)
    assert (b.key, b.encoding, b.ros.frame_id) == ("wearable/t/arm/pose/cdr", ENCODING_CDR, "src")
    assert b.ros.stamp_ns == 10**18 + round(7 / 120 * 1e9)
    assert np.array_equal(a.position_m, b.position_m) and np.array_equal(
        a.quat_global_sensor, b.quat_global_sensor
    )
    assert np.array_equal(a.covariance, b.covariance)
    assert parse_pose_key(b.key) == ("t", "arm")


def test_a_client_takes_the_smoothed_stream_on_its_own_keys():
    """<prefix>/<subject>/<segment>/pose/smoothed[/cdr]: tracker sub and PoseClient read them (until
    2026-12-24 parse_pose_key took them for other keys and the client dropped them in silence)."""
    assert parse_pose_key("wearable/t/arm/pose/smoothed") == ("t", "arm")
    assert parse_pose_key("wearable/t/arm/pose/smoothed/cdr") == ("t", "arm")
    assert parse_pose_key("wearable/t/arm/status/smoothed") is None
    port = free_port()
    with ZenohPublisher(_cfg(port, payload="both"), ["arm"], smoothed=True) as pub:
        with PoseClient([f"tcp/127.0.0.1:{port}"], "client") as client:
            q = client.subscribe_queue("wearable/t/*/pose/smoothed/**")
            _wait(lambda: pub._pub_cdr_smoothed["arm"].matching_status.matching)
            pub.publish_pose(replace(_pose("arm", 9), flags=PoseFlags.SMOOTHED))
            got = sorted((q.get(timeout=10), q.get(timeout=10)), key=lambda r: r.key)
    assert [(r.key, r.segment) for r in got] == [("wearable/t/arm/pose/smoothed", "arm"),
                                                 ("wearable/t/arm/pose/smoothed/cdr", "arm")]
    assert got[0].pose.index == 9 and got[0].pose.flags & PoseFlags.SMOOTHED


def test_queryables_answer_on_their_own_keys():
    port = free_port()
    cfg = load_config()
    with ZenohPublisher(_cfg(port), ["arm"], config_json=config_to_dict(cfg)) as pub:
        status = Status(subject="t", state="streaming", index=120, time_s=1.0, devices={"xm": "streaming"})
        pub.publish_status(status)
        with PoseClient([f"tcp/127.0.0.1:{port}"], "client") as client:
            replies = client.get("wearable/t/*")
            assert [r[0] for r in replies] == ["wearable/t/config", "wearable/t/status"]
            assert client.status("wearable", "t") == status
            assert client.config("wearable", "t") == json.loads(json.dumps(config_to_dict(cfg)))
            pub.publish_status(Status(subject="t", state="stopping"))
            assert client.status("wearable", "t").state == "stopping"
        assert pub.stats.queries == 5 and pub.stats.status == 2  # wildcard (2), status, config, status


def test_liveliness_appears_and_disappears():
    port = free_port()
    pub = ZenohPublisher(_cfg(port), ["arm"])
    events: list[tuple[str, str]] = []
    lock = threading.Lock()
    with PoseClient([f"tcp/127.0.0.1:{port}"], "client") as client:

        def on_token(sample: zenoh.Sample) -> None:
            with lock:
                events.append(
                    (str(sample.key_expr), "put" if sample.kind == zenoh.SampleKind.PUT else "delete")
                )

        sub = client.session.liveliness().declare_subscriber("wearable/t/**", on_token, history=True)
        _wait(lambda: ("wearable/t/alive", "put") in events, what="the daemon token")
        pub.device_alive("xm", True)
        pub.device_alive("coil", True)
        _wait(lambda: ("wearable/t/devices/coil", "put") in events, what="the coil token")
        everything = ["wearable/t/alive", "wearable/t/devices/coil", "wearable/t/devices/xm"]
        _wait(lambda: client.alive("wearable/t/**") == everything, what="the liveliness query to list all")
        pub.device_alive("xm", False)
        _wait(lambda: ("wearable/t/devices/xm", "delete") in events, what="xm withdrawn")
        # a query racing the withdrawal can come back empty once: ask until the answer settles
        left = ["wearable/t/alive", "wearable/t/devices/coil"]
        _wait(lambda: client.alive("wearable/t/**") == left, what="the liveliness query without xm")
        pub.close()  # the router is gone too: the tokens vanish with it
        _wait(lambda: ("wearable/t/alive", "delete") in events, what="the daemon token withdrawn")
        assert ("wearable/t/devices/coil", "delete") in events
        sub.undeclare()
    assert not pub.publish_pose(_pose("arm", 0))  # closed: refused, not raised


def test_asyncio_client_gets_readings_in_the_loop():
    port = free_port()

    async def run() -> list:
        with (
            ZenohPublisher(_cfg(port), ["arm"]) as pub,
            PoseClient([f"tcp/127.0.0.1:{port}"], "client") as client,
        ):
            q = client.subscribe_asyncio("wearable/t/*/pose")
            while not pub.has_subscribers("arm"):
                await asyncio.sleep(0.02)
            loop_thread = threading.get_ident()
            for i in range(20):
                pub.publish_pose(_pose("arm", i))
            got = [await asyncio.wait_for(q.get(), 10) for _ in range(20)]
            assert threading.get_ident() == loop_thread
            return got

    got = asyncio.run(run())
    assert [r.pose.index for r in got] == list(range(20))


def test_port_in_use_is_a_clear_error_and_bad_segments_are_refused():
    port = free_port()
    with ZenohPublisher(_cfg(port), ["arm"]) as pub:
        with pytest.raises(
            PublisherError, match=rf"zenoh: cannot open a router session on tcp/127.0.0.1:{port}"
        ):
            ZenohPublisher(_cfg(port), ["arm"])
        with pytest.raises(ValueError, match="segment 'leg' was not declared"):
            pub.publish_pose(_pose("leg", 0))
    with pytest.raises(ValueError, match="must be letters"):
        ZenohPublisher(_cfg(free_port()), ["a/b"])


def test_undecodable_samples_are_counted_not_raised():
    port = free_port()
    with (
        ZenohPublisher(_cfg(port), ["arm"]) as pub,
        PoseClient([f"tcp/127.0.0.1:{port}"], "client") as client,
    ):
        q = client.subscribe_queue("wearable/t/**")
        _wait(lambda: pub.has_subscribers("arm"))
        pub.session.put("wearable/t/arm/pose", b"{not json", encoding=ENCODING_JSON)
        pub.session.put("wearable/t/arm/pose", b"\x00\x01\x00\x00short", encoding=ENCODING_CDR)
        pub.publish_status(Status(subject="t"))  # a non-pose key under the key expression: skipped
        pub.publish_pose(_pose("arm", 3))
        assert q.get(timeout=10).pose.index == 3
        _wait(lambda: client.decode_errors == 2, 5, "both bad samples counted")
        assert "CDR pose" in client.last_error
    assert decode_status(pub._status_payload).subject == "t"


def test_terminal_table_shows_position_attitude_and_flags():
    from tracker.client import decode_sample
    from tracker.commands.sub import _table
    from tracker.payloads import encode_pose_json

    q_yaw90 = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    p = Pose(
        "arm", 240, 2.0, np.array([0.1, -0.25, 0.5]), np.zeros(3), np.zeros(3), q_yaw90, q_yaw90,
        np.diag([1e-6, 1e-6, 1e-6, 0, 0, 0]), flags=PoseFlags.GAP,
    )  # fmt: skip
    r = decode_sample("wearable/t/arm/pose", encode_pose_json(p), ENCODING_JSON)
    row = _table({r.key: r}, {r.key: 120}, 1.0).splitlines()[1].split()
    assert row == ["wearable/t/arm/pose", "2.000", "0.100", "-0.250", "0.500", "90.0", "0.0", "0.0", "1.7",
                   "120.0", "GAP"]  # fmt: skip
