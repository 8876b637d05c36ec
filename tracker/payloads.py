"""What goes on the wire: pose payloads (JSON, ROS 2 CDR), the status payload, and their decoders.

JSON pose, schema version 1 (``"v": 1``; one object per pose, UTF-8)::

    {"v": 1, "type": "pose",
     "frame": "global:x=north,y=west,z=up",  # the global frame G every vector below is in
     "segment": "upper_arm",
     "index": 1234,               # sample index on the Xbus Master's clock (unwrapped 16-bit counter)
     "time_s": 10.283333,         # index / rate_hz: sample-clock seconds, not the host clock
     "position_m": [x, y, z],     # sensor relative to the source centre, in G, metres (paper Eq. 7)
     "position_source_m": [x, y, z],     # the same vector in the source's frame, metres
     "velocity_mps": [x, y, z],   # relative velocity, in G, m/s
     "quat_global_sensor": [w, x, y, z], # sensor-to-global orientation of the segment's MTx
     "quat_global_source": [w, x, y, z], # sensor-to-global orientation of the source's MTx
     "covariance": [36 numbers],  # 6x6 row-major over (position x, y, z in m; orientation error as a
                                  #   rotation vector x, y, z in rad, global), i.e. m^2, m rad, rad^2
     "since_magnetic_s": 0.25,    # s since the last accepted magnetic update; null: none yet
     "innovation_nis": 3.1,       # the last update's normalised innovation squared; null: none
     "flags": 0, "flag_names": [],# tracker.pose.PoseFlags, as a number and as names
     "host_time_ns": 0}           # CLOCK_MONOTONIC when the MTData arrived (latency measurement only)

Non-finite numbers (which JSON cannot carry) are written as null and read back as NaN, except
``since_magnetic_s`` whose null reads back as infinity.

CDR pose: ROS 2 ``geometry_msgs/msg/PoseWithCovarianceStamped``, so ROS 2 nodes receive it through
zenoh-bridge-ros2dds unchanged. Header stamp = sample-clock time + a configured offset (ns), frame_id
configured (origin at the source centre, axes of G); orientation is the sensor's (x, y, z, w).
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field

import numpy as np

from tracker.pose import Pose, PoseFlags, flag_names

JSON_VERSION = 1
FRAME = "global:x=north,y=west,z=up"
ENCODING_JSON = "application/json"
ROS_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
ENCODING_CDR = f"application/cdr;{ROS_TYPE}"
# rmw_zenoh's type hash of PoseWithCovarianceStamped (for keys <domain>/<topic>/<type>/<hash>)
ROS_TYPE_HASH = "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"


class PayloadError(ValueError):
    """A payload that is not what it claims to be (truncated, wrong version, wrong types)."""


# ----------------------------------------------------------------------------------------------------
# JSON
# ----------------------------------------------------------------------------------------------------

def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _clean(values: list) -> list:
    return [v if math.isfinite(v) else None for v in values]


def pose_to_json_dict(pose: Pose) -> dict:
    flags = int(pose.flags)
    return {
        "v": JSON_VERSION,
        "type": "pose",
        "frame": FRAME,
        "segment": pose.segment,
        "index": int(pose.index),
        "time_s": float(pose.time_s),
        "position_m": np.asarray(pose.position_m, dtype=float).tolist(),
        "position_source_m": np.asarray(pose.position_source_m, dtype=float).tolist(),
        "velocity_mps": np.asarray(pose.velocity_mps, dtype=float).tolist(),
        "quat_global_sensor": np.asarray(pose.quat_global_sensor, dtype=float).tolist(),
        "quat_global_source": np.asarray(pose.quat_global_source, dtype=float).tolist(),
        "covariance": np.asarray(pose.covariance, dtype=float).reshape(36).tolist(),
        "since_magnetic_s": _finite_or_none(float(pose.since_magnetic_s)),
        "innovation_nis": _finite_or_none(float(pose.innovation_nis)),
        "flags": flags,
        "flag_names": flag_names(flags),
        "host_time_ns": int(pose.host_time_ns),
    }


_ARRAY_KEYS = (
    "position_m",
    "position_source_m",
    "velocity_mps",
    "quat_global_sensor",
    "quat_global_source",
    "covariance",
)


def encode_pose_json_stdlib(pose: Pose) -> bytes:
    """One pose as compact JSON with the standard library (about 26 us, 16 of them float repr)."""
    d = pose_to_json_dict(pose)
    try:
        return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:  # a NaN or inf in an array: rare (lost sensor), so checked only on failure
        for k in _ARRAY_KEYS:
            d[k] = _clean(d[k])
        return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()


def _encode_pose_json_orjson(pose: Pose) -> bytes:
    """The same document through orjson (about 3 us): numpy arrays directly, NaN and inf as null."""
    flags = int(pose.flags)
    f8 = np.float64
    return orjson.dumps(
        {
            "v": JSON_VERSION,
            "type": "pose",
            "frame": FRAME,
            "segment": pose.segment,
            "index": int(pose.index),
            "time_s": float(pose.time_s),
            "position_m": np.ascontiguousarray(pose.position_m, dtype=f8),
            "position_source_m": np.ascontiguousarray(pose.position_source_m, dtype=f8),
            "velocity_mps": np.ascontiguousarray(pose.velocity_mps, dtype=f8),
            "quat_global_sensor": np.ascontiguousarray(pose.quat_global_sensor, dtype=f8),
            "quat_global_source": np.ascontiguousarray(pose.quat_global_source, dtype=f8),
            "covariance": np.ascontiguousarray(pose.covariance, dtype=f8).reshape(36),
            "since_magnetic_s": _finite_or_none(float(pose.since_magnetic_s)),
            "innovation_nis": _finite_or_none(float(pose.innovation_nis)),
            "flags": flags,
            "flag_names": flag_names(flags),
            "host_time_ns": int(pose.host_time_ns),
        },
        option=orjson.OPT_SERIALIZE_NUMPY,
    )


try:  # orjson, when installed, is 9x faster; both write the same values (float text may differ: 1e-5)
    import orjson
except ImportError:  # pragma: no cover - depends on the installation
    orjson = None
encode_pose_json = _encode_pose_json_orjson if orjson is not None else encode_pose_json_stdlib
encode_pose_json.__doc__ = "One pose as compact JSON (the schema in the module docstring)."


def _array(d: dict, key: str, n: int) -> np.ndarray:
    v = d.get(key)
    if not isinstance(v, list) or len(v) != n:
        raise PayloadError(f"pose JSON: {key} must be an array of {n} numbers")
    out = np.empty(n)
    for i, x in enumerate(v):
        if x is None:
            out[i] = math.nan
        elif isinstance(x, (int, float)) and not isinstance(x, bool):
            try:
                out[i] = x
            except OverflowError:  # an integer literal beyond float64 (1e400 as digits)
                raise PayloadError(f"pose JSON: {key}[{i}] is out of float64 range") from None
        else:
            raise PayloadError(f"pose JSON: {key}[{i}] is not a number: {x!r}")
    return out


def _number(d: dict, key: str, null: float) -> float:
    v = d.get(key, null)
    if v is None:
        return null
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PayloadError(f"pose JSON: {key} is not a number: {v!r}")
    try:
        return float(v)
    except OverflowError:  # an integer literal beyond float64
        raise PayloadError(f"pose JSON: {key} is out of float64 range") from None


def _integer(d: dict, key: str) -> int:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise PayloadError(f"pose JSON: {key} must be an integer, got {v!r}")
    return v


def pose_from_json_dict(d: dict) -> Pose:
    if not isinstance(d, dict):
        raise PayloadError("pose JSON: not an object")
    if d.get("v") != JSON_VERSION:
        raise PayloadError(
            f"pose JSON: unsupported version {d.get('v')!r} (this reader knows {JSON_VERSION})"
        )
    if d.get("type") != "pose":
        raise PayloadError(f"pose JSON: type is {d.get('type')!r}, not 'pose'")
    segment = d.get("segment")
    if not isinstance(segment, str):
        raise PayloadError("pose JSON: segment must be a string")
    flag_value = _integer(d, "flags")
    # IntFlag read -1 as every flag set (511); bits beyond 16 would be no state either, and each
    # distinct value stays in flag_names' cache: room for new flags, not for garbage
    if not 0 <= flag_value < 1 << 16:
        raise PayloadError(f"pose JSON: flags must be within 0..65535, got {flag_value}")
    try:
        flags = PoseFlags(flag_value)
    except ValueError as exc:
        raise PayloadError(f"pose JSON: flags: {exc}") from None
    return Pose(
        segment=segment,
        index=_integer(d, "index"),
        time_s=_number(d, "time_s", math.nan),
        position_m=_array(d, "position_m", 3),
        position_source_m=_array(d, "position_source_m", 3),
        velocity_mps=_array(d, "velocity_mps", 3),
        quat_global_sensor=_array(d, "quat_global_sensor", 4),
        quat_global_source=_array(d, "quat_global_source", 4),
        covariance=_array(d, "covariance", 36).reshape(6, 6),
        since_magnetic_s=_number(d, "since_magnetic_s", math.inf),
        innovation_nis=_number(d, "innovation_nis", math.nan),
        flags=flags,
        host_time_ns=_integer(d, "host_time_ns") if "host_time_ns" in d else 0,
    )


def _loads(data: bytes | bytearray | memoryview | str, what: str):
    """json.loads, any failure a PayloadError: deep nesting (``[[[[...``) raises RecursionError,
    which is no ValueError, and reached a subscriber's zenoh callback as a traceback."""
    try:
        return json.loads(bytes(data) if not isinstance(data, str) else data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise PayloadError(f"{what}: not valid JSON: {exc}") from None
    except RecursionError:
        raise PayloadError(f"{what}: not valid JSON: nested too deeply") from None


def decode_pose_json(data: bytes | bytearray | memoryview | str) -> Pose:
    """The inverse of :func:`encode_pose_json`; PayloadError (never anything else) on bad input."""
    return pose_from_json_dict(_loads(data, "pose JSON"))


# ----------------------------------------------------------------------------------------------------
# CDR: geometry_msgs/msg/PoseWithCovarianceStamped
# ----------------------------------------------------------------------------------------------------
# Layout (XCDR1 little endian, encapsulation header 00 01 00 00; alignment counted from after it):
#   0  int32   header.stamp.sec
#   4  uint32  header.stamp.nanosec
#   8  uint32  len(frame_id) + 1        then frame_id bytes and a NUL
#   .. pad with zeros to a multiple of 8 (the next member is float64)
#      float64 x 3   pose.pose.position x, y, z
#      float64 x 4   pose.pose.orientation x, y, z, w
#      float64 x 36  pose.covariance, row-major over (x, y, z, rot x, rot y, rot z)

_CDR_LE = b"\x00\x01\x00\x00"
_NS = 1_000_000_000
_STAMP = struct.Struct("<iI")
_POSE7 = struct.Struct("<7d")


@dataclass(frozen=True, slots=True)
class RosPose:
    """A decoded PoseWithCovarianceStamped (ROS field order; ``orientation_xyzw`` as ROS has it)."""

    stamp_sec: int
    stamp_nanosec: int
    frame_id: str
    position_m: np.ndarray  # (3,)
    orientation_xyzw: np.ndarray  # (4,)
    covariance: np.ndarray  # (6, 6)

    @property
    def stamp_ns(self) -> int:
        return self.stamp_sec * _NS + self.stamp_nanosec

    @property
    def quat_wxyz(self) -> np.ndarray:
        x, y, z, w = self.orientation_xyzw
        return np.array([w, x, y, z])


class CdrPoseEncoder:
    """Encodes Poses for one frame_id and stamp offset; the string part is built once."""

    def __init__(self, frame_id: str = "wearable_source", stamp_offset_ns: int = 0):
        fid = frame_id.encode("utf-8")
        if b"\x00" in fid:
            raise ValueError("frame_id must not contain NUL")
        self.frame_id = frame_id
        self.stamp_offset_ns = int(stamp_offset_ns)
        body = struct.pack("<I", len(fid) + 1) + fid + b"\x00"
        offset = _STAMP.size + len(body)  # relative to the end of the encapsulation header
        self._string = body + b"\x00" * (-offset % 8)

    def stamp(self, time_s: float) -> tuple[int, int]:
        """(sec, nanosec) of sample-clock time ``time_s`` plus the offset, in integer nanoseconds."""
        ns = round(time_s * 1e9) + self.stamp_offset_ns
        sec, nsec = divmod(ns, _NS)
        if not -(2**31) <= sec < 2**31:
            raise PayloadError(f"stamp {ns} ns does not fit ROS's int32 seconds")
        return sec, nsec

    def encode(self, pose: Pose) -> bytes:
        p = pose.position_m
        w, x, y, z = pose.quat_global_sensor
        cov = np.ascontiguousarray(pose.covariance, dtype="<f8")
        if cov.shape != (6, 6):
            raise PayloadError(f"covariance of {pose.segment} has shape {cov.shape}, not (6, 6)")
        return b"".join(
            (
                _CDR_LE,
                _STAMP.pack(*self.stamp(pose.time_s)),
                self._string,
                _POSE7.pack(p[0], p[1], p[2], x, y, z, w),
                cov.tobytes(),
            )
        )


def encode_pose_cdr(pose: Pose, frame_id: str = "wearable_source", stamp_offset_ns: int = 0) -> bytes:
    return CdrPoseEncoder(frame_id, stamp_offset_ns).encode(pose)


def decode_pose_cdr(data: bytes | bytearray | memoryview) -> RosPose:
    """Read a CDR PoseWithCovarianceStamped (little or big endian); PayloadError on bad input."""
    buf = bytes(data)
    if len(buf) < 4 + 12:
        raise PayloadError(f"CDR pose: {len(buf)} bytes is too short")
    if buf[0] != 0 or buf[1] not in (0, 1):
        raise PayloadError(f"CDR pose: encapsulation {buf[:4].hex()} is not plain CDR (00 00 or 00 01)")
    e = "<" if buf[1] == 1 else ">"
    body = memoryview(buf)[4:]
    sec, nsec, n = struct.unpack_from(e + "iII", body, 0)
    if n == 0 or 12 + n > len(body):
        raise PayloadError(f"CDR pose: frame_id length {n} runs past the end ({len(body)} bytes of body)")
    raw = bytes(body[12 : 12 + n])
    if raw[-1] != 0:
        raise PayloadError("CDR pose: frame_id is not NUL-terminated")
    try:
        frame_id = raw[:-1].decode("utf-8")
    except UnicodeDecodeError:
        raise PayloadError("CDR pose: frame_id is not UTF-8") from None
    start = 12 + n
    start += -start % 8
    if len(body) < start + 43 * 8:
        raise PayloadError(f"CDR pose: {len(buf)} bytes is too short for pose and covariance")
    values = np.frombuffer(body, dtype=e + "f8", count=43, offset=start).astype(float)
    if nsec >= _NS:
        raise PayloadError(f"CDR pose: nanosec {nsec} is not below 1e9")
    return RosPose(
        sec, nsec, frame_id, values[0:3].copy(), values[3:7].copy(), values[7:].reshape(6, 6).copy()
    )


# ----------------------------------------------------------------------------------------------------
# Status (JSON)
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Status:
    """The 1 Hz status of one subject's daemon: its state, each device's state, rates, counters."""

    subject: str
    state: str = "starting"  # starting | streaming | degraded | stopping
    index: int = 0  # last sample index seen
    time_s: float = 0.0  # its sample-clock time
    # device name -> state: xm/coil "opening", "configuring", "streaming"/"armed", "lost", "down",
    # "stopped"; an MTx "streaming", "lost" (the XM streams without it), "stale" (the XM does not
    # stream: no word from it), "absent" (never seen)
    devices: dict[str, str] = field(default_factory=dict)
    rates_hz: dict[str, float] = field(default_factory=dict)  # measured: "mtdata", "poses", "pulses" ...
    counters: dict[str, int] = field(default_factory=dict)  # gaps, checksum failures, rejected updates ...
    battery_v: float | None = None  # coil board battery
    # human-readable, each once: first what holds now (a device down, a coil open or silent), shown
    # until it clears; then fault events of the last 60 s (service.FAULT_SHOWN_S), newest first
    faults: tuple[str, ...] = ()
    recording: str | None = None  # current recording file, or why recording stopped
    host_time_ns: int = 0


def status_to_json_dict(status: Status) -> dict:
    """The status document (JSON values; non-finite numbers as None)."""
    return {
        "v": JSON_VERSION,
        "type": "status",
        "subject": status.subject,
        "state": status.state,
        "index": int(status.index),
        "time_s": _finite_or_none(float(status.time_s)),
        "devices": dict(status.devices),
        "rates_hz": {k: _finite_or_none(float(v)) for k, v in status.rates_hz.items()},
        "counters": {k: int(v) for k, v in status.counters.items()},
        "battery_v": None if status.battery_v is None else _finite_or_none(float(status.battery_v)),
        "faults": list(status.faults),
        "recording": status.recording,
        "host_time_ns": int(status.host_time_ns),
    }


def encode_status(status: Status) -> bytes:
    return json.dumps(status_to_json_dict(status), separators=(",", ":"), allow_nan=False).encode()


def decode_status(data: bytes | bytearray | memoryview | str) -> Status:
    d = _loads(data, "status JSON")
    if not isinstance(d, dict) or d.get("type") != "status" or d.get("v") != JSON_VERSION:
        raise PayloadError("status JSON: not a version-1 status object")
    try:
        return Status(
            subject=str(d["subject"]),
            state=str(d["state"]),
            index=int(d["index"]),
            time_s=math.nan if d["time_s"] is None else float(d["time_s"]),
            devices={str(k): str(v) for k, v in d["devices"].items()},
            rates_hz={str(k): math.nan if v is None else float(v) for k, v in d["rates_hz"].items()},
            counters={str(k): int(v) for k, v in d["counters"].items()},
            battery_v=None if d.get("battery_v") is None else float(d["battery_v"]),
            faults=tuple(str(f) for f in d.get("faults", ())),
            recording=_optional_str(d.get("recording"), "recording"),
            host_time_ns=int(d.get("host_time_ns", 0)),
        )
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as exc:
        # OverflowError: float() of an integer literal beyond float64 (no ValueError)
        raise PayloadError(f"status JSON: bad or missing field: {exc}") from None


def _optional_str(v: object, name: str) -> str | None:
    """A string field that may be null (a list there was taken as the recording's name)."""
    if v is not None and not isinstance(v, str):
        raise TypeError(f"{name} must be a string or null, got {v!r}")
    return v


def decode_pose(data: bytes | bytearray | memoryview, encoding: str) -> Pose | RosPose:
    """Decode by zenoh encoding string: a Pose from JSON, a RosPose from CDR."""
    if encoding.startswith(ENCODING_JSON):
        return decode_pose_json(data)
    if encoding.startswith("application/cdr"):
        return decode_pose_cdr(data)
    raise PayloadError(f"pose payload of unknown encoding {encoding!r}")


def _benchmark(n: int = 20000) -> dict[str, float]:
    """Microseconds per call of each encoder and decoder on one pose (``python -m tracker.payloads``)."""
    import timeit

    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    pose = Pose(
        "upper_arm", 123456, 123456 / 120, rng.normal(size=3), rng.normal(size=3), rng.normal(size=3),
        q / np.linalg.norm(q), np.array([1.0, 0, 0, 0]), np.diag(rng.uniform(1e-5, 1e-3, 6)), 0.3, 2.1,
    )  # fmt: skip
    cdr = CdrPoseEncoder("wearable_source", 1_700_000_000 * _NS)
    j, c = encode_pose_json(pose), cdr.encode(pose)
    cases = {
        f"encode_pose_json ({'orjson' if orjson else 'stdlib'})": lambda: encode_pose_json(pose),
        "encode_pose_json_stdlib": lambda: encode_pose_json_stdlib(pose),
        "CdrPoseEncoder.encode": lambda: cdr.encode(pose),
        "decode_pose_json": lambda: decode_pose_json(j),
        "decode_pose_cdr": lambda: decode_pose_cdr(c),
    }
    return {name: min(timeit.repeat(f, number=n, repeat=5)) / n * 1e6 for name, f in cases.items()}


if __name__ == "__main__":
    for name, us in _benchmark().items():
        print(f"{name:36} {us:6.2f} us")
