"""A small client for applications: subscribe to pose keys, get typed readings, query status.

    from tracker.client import PoseClient
    with PoseClient() as client:                       # peer, connects to tcp/127.0.0.1:7447
        client.subscribe("wearable/*/*/pose", lambda r: print(r.segment, r.position_m))

From asyncio: ``queue = client.subscribe_asyncio(keyexpr)`` then ``reading = await queue.get()``.
zenoh calls back on its own threads; the readings are handed to the loop with
``loop.call_soon_threadsafe`` (a slow callback would hold up zenoh's thread, so callbacks here only
decode and hand over).
"""

from __future__ import annotations

import asyncio
import json
import queue
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import zenoh

from tracker.payloads import (
    ENCODING_JSON,
    PayloadError,
    RosPose,
    Status,
    decode_pose,
    decode_status,
    pose_to_json_dict,
)
from tracker.pose import Pose

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
DEFAULT_KEYEXPR = "wearable/*/*/pose"


@dataclass(frozen=True, slots=True)
class Reading:
    """One received pose, whatever its encoding. ``pose`` is the full record (JSON payloads only),
    ``ros`` the ROS message (CDR payloads only); the fields in between are common to both."""

    key: str
    subject: str | None
    segment: str
    encoding: str
    time_s: float  # JSON: sample-clock time; CDR: the header stamp (sample clock + configured offset)
    position_m: np.ndarray  # (3,) sensor relative to the source centre, global frame
    quat_global_sensor: np.ndarray  # (4,) w, x, y, z
    covariance: np.ndarray  # (6, 6) over position (m) and orientation error (rad)
    pose: Pose | None = None
    ros: RosPose | None = None

    def to_json_dict(self) -> dict:
        if self.pose is not None:
            return {"key": self.key, "subject": self.subject, **pose_to_json_dict(self.pose)}
        assert self.ros is not None
        return {
            "key": self.key,
            "subject": self.subject,
            "encoding": self.encoding,
            "segment": self.segment,
            "frame_id": self.ros.frame_id,
            "stamp_ns": self.ros.stamp_ns,
            "position_m": self.position_m.tolist(),
            "quat_global_sensor": self.quat_global_sensor.tolist(),
            "covariance": self.covariance.reshape(36).tolist(),
        }


def keyexpr_argument(text: str) -> str:
    """argparse ``type`` of a key expression: a usage error naming it (zenoh's ZError, with a path of
    its Rust sources, came as a traceback when the subscriber or query was made)."""
    import argparse

    try:
        zenoh.KeyExpr(text)
    except zenoh.ZError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a zenoh key expression (chunks separated by single '/', none empty, no "
            f"leading or trailing '/'; * and ** as wildcards)") from None
    return text


def non_negative(kind: type):
    """argparse ``type``: an int or float >= 0 (finite), else a usage error saying so."""
    import argparse
    import math

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(value) and value >= 0):
            raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
        return value

    return parse


def parse_pose_key(key: str) -> tuple[str | None, str] | None:
    """(subject, segment) of ``<prefix>/<subject>/<segment>/pose[/smoothed][/cdr]``, or None for other
    keys (the smoothed stream's keys are the causal ones plus ``/smoothed``: tracker.publisher)."""
    parts = key.split("/")
    if parts and parts[-1] == "cdr":
        parts = parts[:-1]
    if parts and parts[-1] == "smoothed":
        parts = parts[:-1]
    if len(parts) < 2 or parts[-1] != "pose":
        return None
    return (parts[-3] if len(parts) >= 3 else None), parts[-2]


def decode_sample(key: str, payload: bytes, encoding: str) -> Reading:
    """A Reading from one sample's key, payload and encoding; PayloadError if it is not a pose."""
    names = parse_pose_key(key)
    if names is None:
        raise PayloadError(f"{key}: not a pose key (<prefix>/<subject>/<segment>/pose)")
    subject, segment = names
    msg = decode_pose(payload, encoding)
    if isinstance(msg, Pose):
        return Reading(
            key, subject, msg.segment, encoding, msg.time_s, msg.position_m, msg.quat_global_sensor,
            msg.covariance, pose=msg,
        )  # fmt: skip
    return Reading(
        key, subject, segment, encoding, msg.stamp_ns * 1e-9, msg.position_m, msg.quat_wxyz, msg.covariance,
        ros=msg,
    )  # fmt: skip


def session_config(
    connect: Iterable[str] = DEFAULT_CONNECT, mode: str = "peer", listen: Iterable[str] = ()
) -> zenoh.Config:
    """An application's session: connect to the daemon's endpoint, no scouting."""
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(mode))
    zc.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode != "client":
        zc.insert_json5("listen/endpoints", json.dumps(list(listen)))
    zc.insert_json5("scouting/multicast/enabled", "false")
    zc.insert_json5("scouting/gossip/enabled", "false")
    return zc


class PoseClient:
    """Subscriptions and queries on one zenoh session (opened here unless one is handed in)."""

    def __init__(
        self,
        connect: Iterable[str] = DEFAULT_CONNECT,
        mode: str = "peer",
        *,
        session: zenoh.Session | None = None,
    ):
        self._own = session is None
        self.session = zenoh.open(session_config(connect, mode)) if session is None else session
        self._subs: list[zenoh.Subscriber] = []
        self.decode_errors = 0
        self.last_error = ""

    def _callback(self, on_reading: Callable[[Reading], None], on_error: Callable[[str], None] | None):
        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT or parse_pose_key(key) is None:
                return  # deletes and non-pose keys (status, config) under a broad key expression
            try:
                reading = decode_sample(key, sample.payload.to_bytes(), str(sample.encoding))
            except PayloadError as exc:
                self.decode_errors += 1
                self.last_error = str(exc)
                if on_error is not None:
                    on_error(str(exc))
                return
            on_reading(reading)

        return cb

    def subscribe(
        self,
        keyexpr: str = DEFAULT_KEYEXPR,
        on_reading: Callable[[Reading], None] = print,
        on_error: Callable[[str], None] | None = None,
    ) -> zenoh.Subscriber:
        """Call ``on_reading`` (on zenoh's thread) for each pose under ``keyexpr``."""
        sub = self.session.declare_subscriber(keyexpr, self._callback(on_reading, on_error))
        self._subs.append(sub)
        return sub

    def subscribe_queue(self, keyexpr: str = DEFAULT_KEYEXPR) -> queue.SimpleQueue[Reading]:
        """Readings into a thread-safe queue, for plain threaded programs."""
        q: queue.SimpleQueue[Reading] = queue.SimpleQueue()
        self.subscribe(keyexpr, q.put)
        return q

    def subscribe_asyncio(
        self, keyexpr: str = DEFAULT_KEYEXPR, loop: asyncio.AbstractEventLoop | None = None
    ) -> asyncio.Queue[Reading]:
        """Readings into an asyncio.Queue of ``loop`` (default: the running one), via call_soon_threadsafe."""
        loop = loop or asyncio.get_running_loop()
        q: asyncio.Queue[Reading] = asyncio.Queue()

        def hand_over(reading: Reading) -> None:
            try:
                loop.call_soon_threadsafe(q.put_nowait, reading)
            except RuntimeError:  # the loop is closed: the application is shutting down
                pass

        self.subscribe(keyexpr, hand_over)
        return q

    def get(self, selector: str, timeout_s: float = 2.0) -> list[tuple[str, bytes, str]]:
        """(key, payload, encoding) of every reply to ``selector`` (e.g. "wearable/demo/*")."""
        out = []
        for reply in self.session.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                s = reply.ok
                out.append((str(s.key_expr), s.payload.to_bytes(), str(s.encoding)))
        return sorted(out)

    def status(
        self, prefix: str = "wearable", subject: str = "demo", timeout_s: float = 2.0
    ) -> Status | None:
        replies = self.get(f"{prefix}/{subject}/status", timeout_s)
        return decode_status(replies[0][1]) if replies else None

    def config(self, prefix: str = "wearable", subject: str = "demo", timeout_s: float = 2.0) -> dict | None:
        replies = [r for r in self.get(f"{prefix}/{subject}/config", timeout_s) if r[2] == ENCODING_JSON]
        return json.loads(replies[0][1]) if replies else None

    def alive(self, keyexpr: str = "wearable/**", timeout_s: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens now present under ``keyexpr`` (daemons and devices)."""
        return sorted(
            str(r.ok.key_expr) for r in self.session.liveliness().get(keyexpr, timeout=timeout_s) if r.ok
        )

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        if self._own:
            self.session.close()

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
