"""A small client for applications: subscribe to pose keys, get typed readings, query status.

    from tracker.client import PoseClient
    with PoseClient() as client:                       # peer, connects to tcp/127.0.0.1:7447
        client.subscribe("wearable/*/*/pose", lambda r: print(r.segment, r.position_m))

From asyncio: ``queue = client.subscribe_asyncio(keyexpr)`` then ``reading = await queue.get()``.
zenoh calls back on its own threads; the readings are handed to the loop with
``loop.call_soon_threadsafe`` (a slow callback would hold up zenoh's thread, so callbacks here only
decode and hand over).

The queues are bounded and keep the newest readings: a consumer that falls behind loses the oldest
ones, counted in the queue's ``dropped`` (a tracker's consumer wants the current pose, and an
unbounded queue behind a stalled consumer grew by 1.6 kB per JSON pose without end). A payload that is no
pose goes to ``on_error`` with its key, never as an exception on zenoh's thread.
"""

from __future__ import annotations

import asyncio
import collections
import json
import queue
import threading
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
# readings a queue holds before it drops the oldest: ~1.2 s of seven segments at 120 Hz
DEFAULT_QUEUE_SIZE = 1024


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

    @property
    def smoothed(self) -> bool:
        """From the smoothed stream (``.../pose/smoothed[/cdr]``): a CDR pose carries no flags to say so."""
        parts = self.key.split("/")
        if parts[-1] == "cdr":
            parts.pop()
        return parts[-1] == "smoothed"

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
    """A Reading from one sample's key, payload and encoding; PayloadError, naming the key (a
    wildcard subscription spans many), if it is not a pose."""
    names = parse_pose_key(key)
    if names is None:
        raise PayloadError(f"{key}: not a pose key (<prefix>/<subject>/<segment>/pose)")
    subject, segment = names
    try:
        msg = decode_pose(payload, encoding)
    except PayloadError as exc:
        raise PayloadError(f"{key}: {exc}") from None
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


class ReadingQueue(queue.Queue):
    """A bounded thread-safe queue of readings that keeps the newest: ``put_latest`` drops the oldest
    when full and counts it in ``dropped``."""

    def __init__(self, maxsize: int = DEFAULT_QUEUE_SIZE):
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        super().__init__(maxsize)
        self.dropped = 0
        self._producer = threading.Lock()  # zenoh may call back on several threads

    def put_latest(self, item: Reading) -> None:
        with self._producer:
            while True:
                try:
                    self.put_nowait(item)
                    return
                except queue.Full:
                    try:
                        self.get_nowait()
                    except queue.Empty:  # the consumer took one meanwhile
                        continue
                    self.task_done()  # the dropped one is done, or join() would wait for it forever
                    self.dropped += 1


class AsyncReadingQueue(asyncio.Queue):
    """A bounded asyncio.Queue of readings that keeps the newest; ``dropped`` counts what a slow
    consumer lost (here and in the hand-over from zenoh's threads, bounded alike)."""

    def __init__(self, maxsize: int = DEFAULT_QUEUE_SIZE):
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        super().__init__(maxsize)
        self.dropped = 0
        self._lock = threading.Lock()  # dropped is counted on zenoh's threads and on the loop
        self._pending: collections.deque[Reading] = collections.deque()
        self._wake_pending = False
        self.loop_closed = False  # readings stop when the loop closed (the application is ending)

    def _from_thread(self, loop: asyncio.AbstractEventLoop, reading: Reading) -> None:
        """On zenoh's thread: into the pending buffer, and at most one call_soon_threadsafe in flight
        (one per reading piled up without bound in a loop that was blocked or stopped)."""
        if self.loop_closed:
            return
        with self._lock:
            if len(self._pending) >= self.maxsize:
                self._pending.popleft()
                self.dropped += 1
            self._pending.append(reading)
            if self._wake_pending:
                return
            self._wake_pending = True
        try:
            loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closed: the application is shutting down
            self.loop_closed = True

    def _drain(self) -> None:
        """On the loop: the pending readings into the queue, the oldest dropped when it is full."""
        with self._lock:
            self._wake_pending = False
            items = list(self._pending)
            self._pending.clear()
            for reading in items:
                if self.full():
                    self.get_nowait()
                    self.task_done()
                    self.dropped += 1
                self.put_nowait(reading)


class PoseClient:
    """Subscriptions and queries on one zenoh session (opened here unless one is handed in).

    ``mode="peer"`` (the default) waits for the daemon and connects when it appears; ``"client"``
    fails at once (zenoh.ZError) when no router is up. Both reconnect by themselves when the daemon
    restarts (about 2 s), and the subscriptions carry on."""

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
        self._lock = threading.Lock()
        self.decode_errors = 0
        self.last_error = ""

    def _callback(self, on_reading: Callable[[Reading], None], on_error: Callable[[str], None] | None):
        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.PUT or parse_pose_key(key) is None:
                return  # deletes and non-pose keys (status, config) under a broad key expression
            try:
                reading = decode_sample(key, sample.payload.to_bytes(), str(sample.encoding))
            except Exception as exc:  # noqa: BLE001 - PayloadError; anything else is a bad payload too
                message = str(exc) if isinstance(exc, PayloadError) else (
                    f"{key}: cannot decode ({type(exc).__name__}: {exc})")
                with self._lock:
                    self.decode_errors += 1
                    self.last_error = message
                if on_error is not None:
                    on_error(message)
                return
            on_reading(reading)

        return cb

    def subscribe(
        self,
        keyexpr: str = DEFAULT_KEYEXPR,
        on_reading: Callable[[Reading], None] = print,
        on_error: Callable[[str], None] | None = None,
    ) -> zenoh.Subscriber:
        """Call ``on_reading`` (on zenoh's thread: keep it short) for each pose under ``keyexpr``, and
        ``on_error`` with a message naming the key for each sample there that is no pose (counted in
        ``decode_errors`` either way)."""
        sub = self.session.declare_subscriber(keyexpr, self._callback(on_reading, on_error))
        self._subs.append(sub)
        return sub

    def subscribe_queue(
        self,
        keyexpr: str = DEFAULT_KEYEXPR,
        maxsize: int = DEFAULT_QUEUE_SIZE,
        on_error: Callable[[str], None] | None = None,
    ) -> ReadingQueue:
        """Readings into a thread-safe queue, for plain threaded programs; when the consumer falls
        ``maxsize`` behind, the oldest are dropped (``queue.dropped``)."""
        q = ReadingQueue(maxsize)
        self.subscribe(keyexpr, q.put_latest, on_error)
        return q

    def subscribe_asyncio(
        self,
        keyexpr: str = DEFAULT_KEYEXPR,
        loop: asyncio.AbstractEventLoop | None = None,
        maxsize: int = DEFAULT_QUEUE_SIZE,
        on_error: Callable[[str], None] | None = None,
    ) -> AsyncReadingQueue:
        """Readings into an asyncio.Queue of ``loop`` (default: the running one), via
        call_soon_threadsafe; bounded like :meth:`subscribe_queue` (``queue.dropped``). ``on_error``
        runs on zenoh's thread. Once the loop is closed, readings are let go without a word."""
        loop = loop or asyncio.get_running_loop()
        q = AsyncReadingQueue(maxsize)
        self.subscribe(keyexpr, lambda reading: q._from_thread(loop, reading), on_error)
        return q

    def get(self, selector: str, timeout_s: float = 2.0) -> list[tuple[str, bytes, str]]:
        """(key, payload, encoding) of every reply to ``selector`` (e.g. "wearable/demo/*"), sorted;
        empty when nothing answers within ``timeout_s`` (at once when no queryable matches)."""
        out = []
        for reply in self.session.get(selector, timeout=timeout_s):
            if reply.ok is not None:
                s = reply.ok
                out.append((str(s.key_expr), s.payload.to_bytes(), str(s.encoding)))
        return sorted(out)

    def status(
        self, prefix: str = "wearable", subject: str = "demo", timeout_s: float = 2.0
    ) -> Status | None:
        """The daemon's status; None when no daemon answers within ``timeout_s``, PayloadError when
        the answer is no status."""
        replies = self.get(f"{prefix}/{subject}/status", timeout_s)
        return decode_status(replies[0][1]) if replies else None

    def config(self, prefix: str = "wearable", subject: str = "demo", timeout_s: float = 2.0) -> dict | None:
        """The daemon's running configuration; None when no daemon answers within ``timeout_s``,
        PayloadError when the answer is no JSON object."""
        replies = [r for r in self.get(f"{prefix}/{subject}/config", timeout_s) if r[2] == ENCODING_JSON]
        if not replies:
            return None
        key, payload, _ = replies[0]
        try:
            doc = json.loads(payload)
        except (ValueError, RecursionError) as exc:
            raise PayloadError(f"{key}: the configuration is not valid JSON: {exc}") from None
        if not isinstance(doc, dict):
            raise PayloadError(f"{key}: the configuration is not a JSON object")
        return doc

    def alive(self, keyexpr: str = "wearable/**", timeout_s: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens now present under ``keyexpr`` (daemons and devices); empty
        when none answers within ``timeout_s``."""
        return sorted(
            str(r.ok.key_expr) for r in self.session.liveliness().get(keyexpr, timeout=timeout_s) if r.ok
        )

    def close(self) -> None:
        """Undeclare the subscriptions and close the session if it is ours (twice is harmless)."""
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
        if self._own:
            self.session.close()

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
