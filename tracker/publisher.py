"""Poses, status and liveliness on zenoh, for one subject's daemon.

Keys (``P`` = prefix, ``S`` = subject, both from the [zenoh] configuration):

- ``P/S/<segment>/pose``: one payload per pose (JSON, or CDR when payload = "cdr"); with payload =
  "both", JSON there and CDR on ``P/S/<segment>/pose/cdr``. ``P/S/source/pose``: the source's pose.
- ``P/S/<segment>/pose/smoothed`` (and ``.../smoothed/cdr`` likewise): the smoothed stream, when the
  service runs one ([tracking] smoothed_lag_s): poses flagged SMOOTHED, some time behind.
- ``P/S/status``: the status JSON, published at 1 Hz by the service, and answered by a queryable.
- ``P/S/config``: queryable answering the running configuration (JSON).
- liveliness tokens ``P/S/alive`` (the daemon) and ``P/S/devices/<device>`` (each device that streams).

Why this shape: ``put`` only queues (< 1 us), so publishing from the asyncio loop never blocks it; we
keep the default batched, non-express publisher because express with the drop policy lost 0.4-7 % of
messages in our measurement (reference/ecosystem.md). Queryables reply on their own concrete key so
that a wildcard query (``P/S/*``) gets one reply per queryable instead of collapsing them.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterable
from dataclasses import dataclass, field

import zenoh

from tracker.config import ZenohConfig, check_key_chunk
from tracker.payloads import (
    ENCODING_CDR,
    ENCODING_JSON,
    CdrPoseEncoder,
    Status,
    encode_pose_json,
    encode_status,
)
from tracker.pose import Pose, PoseFlags

SOURCE_SEGMENT = "source"


class PublisherError(RuntimeError):
    """zenoh could not be set up as configured (endpoint in use, bad locator, router absent)."""


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """The zenoh session configuration of the daemon: scouting off unless asked, timestamping on."""
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    if cfg.mode != "client":
        zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("scouting/gossip/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("timestamping/enabled", "true")  # needed by late-joiner caches (zenoh.ext)
    return zc


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as exc:
        where = ", ".join(cfg.listen or cfg.connect) or "no endpoint"
        raise PublisherError(f"zenoh: cannot open a {cfg.mode} session on {where}: {exc}") from None


@dataclass
class PublisherStats:
    poses: dict[str, int] = field(default_factory=dict)  # per segment
    bytes: int = 0
    status: int = 0
    smoothed: int = 0  # smoothed poses, all segments
    queries: int = 0
    errors: int = 0
    last_error: str = ""


class ZenohPublisher:
    """Publishes one subject's poses and status; see the module docstring for keys.

    ``segments`` are the remote segments' names; the source is always there too. ``devices`` name the
    liveliness tokens that :meth:`device_alive` may switch (e.g. "xm", "coil", "mtx-00300101").
    ``config_json`` answers the config queryable (tracker.config.config_to_dict of the running one).
    Call from one thread (the asyncio loop); the queryables run on zenoh's threads and only read.
    """

    def __init__(
        self,
        cfg: ZenohConfig,
        segments: Iterable[str],
        *,
        config_json: dict | None = None,
        session: zenoh.Session | None = None,
        smoothed: bool = False,
    ):
        self.cfg = cfg
        self.base = f"{cfg.prefix}/{cfg.subject}"
        self.stats = PublisherStats()
        self._own_session = session is None
        self._session = open_session(cfg) if session is None else session
        self._cdr = CdrPoseEncoder(cfg.frame_id, cfg.stamp_offset_ns)
        self._json = cfg.payload in ("json", "both")
        self._cdr_on = cfg.payload in ("cdr", "both")
        self._pub_json: dict[str, zenoh.Publisher] = {}
        self._pub_cdr: dict[str, zenoh.Publisher] = {}
        # the smoothed stream's, keyed by segment (the source has none)
        self._pub_json_smoothed: dict[str, zenoh.Publisher] = {}
        self._pub_cdr_smoothed: dict[str, zenoh.Publisher] = {}
        self._devices: dict[str, zenoh.LivelinessToken] = {}
        self._closed = False
        self._lock = threading.Lock()  # guards the closed flag against a concurrent close()
        self._status_payload = encode_status(Status(subject=cfg.subject))
        self._config_payload = json.dumps(config_json or {}, separators=(",", ":")).encode()
        s = self._session
        try:
            for seg in dict.fromkeys([*segments, SOURCE_SEGMENT]):
                check_key_chunk("segment", seg)
                key = self.pose_key(seg)
                self.stats.poses[seg] = 0
                if self._json:
                    self._pub_json[seg] = s.declare_publisher(key, encoding=zenoh.Encoding(ENCODING_JSON))
                if self._cdr_on:
                    ckey = key + "/cdr" if self._json else key
                    self._pub_cdr[seg] = s.declare_publisher(ckey, encoding=zenoh.Encoding(ENCODING_CDR))
                if smoothed and seg != SOURCE_SEGMENT:
                    skey = key + "/smoothed"
                    if self._json:
                        self._pub_json_smoothed[seg] = s.declare_publisher(
                            skey, encoding=zenoh.Encoding(ENCODING_JSON))
                    if self._cdr_on:
                        self._pub_cdr_smoothed[seg] = s.declare_publisher(
                            skey + "/cdr" if self._json else skey, encoding=zenoh.Encoding(ENCODING_CDR))
            self._pub_status = s.declare_publisher(self.status_key, encoding=zenoh.Encoding(ENCODING_JSON))
            self._q_status = s.declare_queryable(self.status_key, self._answer_status, complete=True)
            self._q_config = s.declare_queryable(self.config_key, self._answer_config, complete=True)
            self._alive = s.liveliness().declare_token(self.alive_key)
        except BaseException:
            self.close()
            raise

    # -- keys ----------------------------------------------------------------------------------------
    def pose_key(self, segment: str) -> str:
        return f"{self.base}/{segment}/pose"

    @property
    def status_key(self) -> str:
        return f"{self.base}/status"

    @property
    def config_key(self) -> str:
        return f"{self.base}/config"

    @property
    def alive_key(self) -> str:
        return f"{self.base}/alive"

    def device_key(self, device: str) -> str:
        return f"{self.base}/devices/{device}"

    @property
    def session(self) -> zenoh.Session:
        return self._session

    def has_subscribers(self, segment: str) -> bool:
        """Whether some subscriber (in any process) matches this segment's pose key."""
        pubs = self._pub_json if self._json else self._pub_cdr
        return bool(pubs[segment].matching_status.matching)

    # -- publishing ----------------------------------------------------------------------------------
    def publish_pose(self, pose: Pose) -> bool:
        """Queue one pose (JSON and/or CDR by configuration); never blocks. False if zenoh refused."""
        seg = pose.segment
        if seg not in self.stats.poses:
            raise ValueError(
                f"publish_pose: segment {seg!r} was not declared ({', '.join(self.stats.poses)})"
            )
        smoothed = bool(pose.flags & PoseFlags.SMOOTHED)
        pub_json, pub_cdr = ((self._pub_json_smoothed, self._pub_cdr_smoothed) if smoothed
                             else (self._pub_json, self._pub_cdr))
        if smoothed and seg not in (pub_json if self._json else pub_cdr):
            raise ValueError(f"publish_pose: no smoothed stream was declared for segment {seg!r}")
        if self._closed:
            return False
        try:
            n = 0
            if self._json:
                data = encode_pose_json(pose)
                pub_json[seg].put(data)
                n += len(data)
            if self._cdr_on:
                data = self._cdr.encode(pose)
                pub_cdr[seg].put(data)
                n += len(data)
        except Exception as exc:  # zenoh.ZError (session closing) or an unencodable pose
            self.stats.errors += 1
            self.stats.last_error = f"{seg}: {exc}"
            return False
        if smoothed:
            self.stats.smoothed += 1
        else:
            self.stats.poses[seg] += 1
        self.stats.bytes += n
        return True

    def publish_status(self, status: Status) -> bool:
        """Publish the status and make it the status queryable's answer."""
        data = encode_status(status)
        self._status_payload = data
        if self._closed:
            return False
        try:
            self._pub_status.put(data)
        except zenoh.ZError as exc:
            self.stats.errors += 1
            self.stats.last_error = f"status: {exc}"
            return False
        self.stats.status += 1
        self.stats.bytes += len(data)
        return True

    def set_config(self, config_json: dict) -> None:
        """The configuration the config queryable answers (after a reload)."""
        self._config_payload = json.dumps(config_json, separators=(",", ":")).encode()

    def device_alive(self, device: str, alive: bool) -> None:
        """Declare (alive) or withdraw the liveliness token ``P/S/devices/<device>``."""
        check_key_chunk("device", device)
        if alive and device not in self._devices and not self._closed:
            self._devices[device] = self._session.liveliness().declare_token(self.device_key(device))
        elif not alive and device in self._devices:
            self._devices.pop(device).undeclare()

    # -- queryables (zenoh's threads) ----------------------------------------------------------------
    def _answer_status(self, query: zenoh.Query) -> None:
        self._reply(query, self.status_key, self._status_payload)

    def _answer_config(self, query: zenoh.Query) -> None:
        self._reply(query, self.config_key, self._config_payload)

    def _reply(self, query: zenoh.Query, key: str, payload: bytes) -> None:
        self.stats.queries += 1
        try:
            query.reply(key, payload, encoding=zenoh.Encoding(ENCODING_JSON))
        except zenoh.ZError:  # the querier went away or the session is closing
            pass

    # -- shutdown ------------------------------------------------------------------------------------
    def close(self) -> None:
        """Withdraw liveliness (devices first, then the daemon), undeclare everything, close the session."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for name in list(self._devices):
            self._devices.pop(name).undeclare()
        for attr in ("_alive", "_q_status", "_q_config", "_pub_status"):
            obj = getattr(self, attr, None)
            if obj is not None:
                try:
                    obj.undeclare()
                except zenoh.ZError:
                    pass
        for pub in [*self._pub_json.values(), *self._pub_cdr.values(), *self._pub_json_smoothed.values(),
                    *self._pub_cdr_smoothed.values()]:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        if self._own_session:
            self._session.close()

    def __enter__(self) -> ZenohPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
