"""Pose payloads: CDR byte-identical to rosbags' reference serializer, JSON round trip, garbage safety."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tracker.payloads import (
    ENCODING_CDR,
    ENCODING_JSON,
    CdrPoseEncoder,
    PayloadError,
    RosPose,
    Status,
    decode_pose,
    decode_pose_cdr,
    decode_pose_json,
    decode_status,
    encode_pose_json,
    encode_pose_json_stdlib,
    encode_status,
)
from tracker.pose import Pose, PoseFlags

rosbags_typesys = pytest.importorskip("rosbags.typesys")
TYPESTORE = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_HUMBLE)
T = TYPESTORE.types

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
vec3 = st.lists(finite, min_size=3, max_size=3)


@st.composite
def poses(draw, finite_only=False):
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-6 else np.array([1.0, 0, 0, 0])
    cov = np.array(draw(st.lists(finite, min_size=36, max_size=36))).reshape(6, 6)
    # JSON carries "none yet" as null: inf for since_magnetic_s, NaN for innovation_nis (documented)
    since = st.sampled_from([math.inf, 0.0]) | finite if not finite_only else st.just(0.25)
    nis = st.sampled_from([math.nan, 0.0]) | finite if not finite_only else st.just(0.25)
    return Pose(
        segment=draw(st.text("abcdefghijklmnopqrstuvwxyz_0123456789", min_size=1, max_size=12)),
        index=draw(st.integers(0, 2**40)),
        time_s=draw(st.floats(0, 2e6)),
        position_m=np.array(draw(vec3)),
        position_source_m=np.array(draw(vec3)),
        velocity_mps=np.array(draw(vec3)),
        quat_global_sensor=q,
        quat_global_source=q[[0, 2, 1, 3]],
        covariance=cov,
        since_magnetic_s=draw(since),
        innovation_nis=draw(nis),
        flags=PoseFlags(draw(st.integers(0, 511))),
        host_time_ns=draw(st.integers(0, 2**63 - 1)),
    )


def _reference_cdr(pose: Pose, frame_id: str, offset_ns: int) -> bytes:
    ns = round(pose.time_s * 1e9) + offset_ns
    w, x, y, z = pose.quat_global_sensor
    msg = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame_id
        ),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](
                    x=pose.position_m[0], y=pose.position_m[1], z=pose.position_m[2]
                ),
                orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
            ),
            covariance=np.asarray(pose.covariance, dtype=np.float64).reshape(36),
        ),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, "geometry_msgs/msg/PoseWithCovarianceStamped"))


@given(pose=poses(), frame_id=st.text(max_size=20), offset_ns=st.integers(0, 1_800_000_000 * 10**9))
def test_cdr_is_byte_identical_to_rosbags(pose, frame_id, offset_ns):
    frame_id = frame_id.replace("\x00", "")
    ours = CdrPoseEncoder(frame_id, offset_ns).encode(pose)
    assert ours == _reference_cdr(pose, frame_id, offset_ns)
    back = decode_pose_cdr(ours)
    assert back.frame_id == frame_id
    assert back.stamp_ns == round(pose.time_s * 1e9) + offset_ns
    assert np.array_equal(back.position_m, pose.position_m)
    assert np.array_equal(back.quat_wxyz, pose.quat_global_sensor)
    assert np.array_equal(back.covariance, pose.covariance)
    # and rosbags reads ours
    ref = TYPESTORE.deserialize_cdr(ours, "geometry_msgs/msg/PoseWithCovarianceStamped")
    assert ref.header.frame_id == frame_id and ref.pose.pose.orientation.w == pose.quat_global_sensor[0]


def test_cdr_big_endian_reads_too():
    msg = TYPESTORE.deserialize_cdr(
        CdrPoseEncoder("f").encode(_pose()), "geometry_msgs/msg/PoseWithCovarianceStamped"
    )
    be = bytes(
        TYPESTORE.serialize_cdr(msg, "geometry_msgs/msg/PoseWithCovarianceStamped", little_endian=False)
    )
    assert be[:2] == b"\x00\x00"
    got = decode_pose_cdr(be)
    assert got.frame_id == "f" and np.array_equal(got.position_m, _pose().position_m)


def _pose(**kw) -> Pose:
    base = dict(
        segment="upper_arm",
        index=1234,
        time_s=1234 / 120,
        position_m=np.array([0.1, -0.2, 0.3]),
        position_source_m=np.array([0.3, 0.1, -0.2]),
        velocity_mps=np.array([0.01, 0.0, -0.02]),
        quat_global_sensor=np.array([0.5, 0.5, -0.5, 0.5]),
        quat_global_source=np.array([1.0, 0, 0, 0]),
        covariance=np.diag([1e-4, 1e-4, 2e-4, 1e-3, 1e-3, 3e-3]),
    )
    base.update(kw)
    return Pose(**base)


def _same(a: Pose, b: Pose) -> bool:
    for name in Pose.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not np.array_equal(x, y, equal_nan=True):
                return False
        elif isinstance(x, float) and math.isnan(x):
            if not math.isnan(y):
                return False
        elif x != y:
            return False
    return True


@pytest.mark.parametrize("encode", [encode_pose_json, encode_pose_json_stdlib], ids=["fast", "stdlib"])
@given(pose=poses())
def test_json_round_trip_is_exact(encode, pose):
    data = encode(pose)
    d = json.loads(data)  # strict JSON: no NaN/Infinity tokens
    assert d["v"] == 1 and d["type"] == "pose" and d["frame"] == "global:x=north,y=west,z=up"
    assert d["flag_names"] == [f.name for f in PoseFlags if f and f & pose.flags]
    assert _same(decode_pose_json(data), pose)
    assert _same(decode_pose(data, ENCODING_JSON), pose)


@pytest.mark.parametrize("encode", [encode_pose_json, encode_pose_json_stdlib], ids=["fast", "stdlib"])
def test_json_schema_fields_and_non_finite_values(encode):
    cov = np.full((6, 6), np.nan)
    cov[0, 0] = np.inf
    p = _pose(covariance=cov, flags=PoseFlags.SENSOR_LOST | PoseFlags.GAP)
    d = json.loads(encode(p))
    assert set(d) == {
        "v",
        "type",
        "frame",
        "segment",
        "index",
        "time_s",
        "position_m",
        "position_source_m",
        "velocity_mps",
        "quat_global_sensor",
        "quat_global_source",
        "covariance",
        "since_magnetic_s",
        "innovation_nis",
        "flags",
        "flag_names",
        "host_time_ns",
    }
    assert d["covariance"] == [None] * 36 and d["since_magnetic_s"] is None and d["innovation_nis"] is None
    assert d["flag_names"] == ["GAP", "SENSOR_LOST"] and d["quat_global_sensor"] == [0.5, 0.5, -0.5, 0.5]
    back = decode_pose_json(json.dumps(d))
    assert back.since_magnetic_s == math.inf and math.isnan(back.innovation_nis)
    assert np.isnan(back.covariance).all()


@pytest.mark.parametrize(
    "bad, message",
    [
        (b"", "not valid JSON"),
        (b"\xff\xfe", "not valid JSON"),
        (b"[1, 2]", "not an object"),
        (b'{"v": 2, "type": "pose"}', "unsupported version 2"),
        (b'{"v": 1, "type": "status"}', "type is 'status'"),
        (b'{"v": 1, "type": "pose", "segment": "a", "index": 1.5, "flags": 0}', "index must be an integer"),
    ],
)
def test_bad_json_gives_payload_error(bad, message):
    with pytest.raises(PayloadError, match=message):
        decode_pose_json(bad)


def test_json_field_errors_name_the_field():
    d = json.loads(encode_pose_json(_pose()))
    d["position_m"] = [1, 2]
    with pytest.raises(PayloadError, match="position_m must be an array of 3"):
        decode_pose_json(json.dumps(d))
    d["position_m"] = [1, "x", 2]
    with pytest.raises(PayloadError, match=r"position_m\[1\] is not a number"):
        decode_pose_json(json.dumps(d))


@given(st.binary(max_size=500))
def test_garbage_never_crashes_the_decoders(data):
    for decode in (decode_pose_cdr, decode_pose_json, decode_status):
        try:
            decode(data)
        except PayloadError:
            pass


@given(pose=poses(finite_only=True), cut=st.integers(0, 370))
def test_truncated_cdr_is_a_payload_error(pose, cut):
    data = CdrPoseEncoder("wearable_source").encode(pose)
    if cut >= len(data):
        assert isinstance(decode_pose(data, ENCODING_CDR), RosPose)
        return
    with pytest.raises(PayloadError):
        decode_pose_cdr(data[:cut])


def test_cdr_stamp_and_layout():
    enc = CdrPoseEncoder("ab", stamp_offset_ns=1_700_000_000 * 10**9 + 999_999_999)
    data = enc.encode(_pose(time_s=0.5))
    assert data[:4] == b"\x00\x01\x00\x00"
    assert len(data) == 4 + 8 + 4 + 3 + 1 + 43 * 8  # "ab\0", then padding to 8 counted after the header
    got = decode_pose_cdr(data)
    assert (got.stamp_sec, got.stamp_nanosec) == (1_700_000_001, 499_999_999)
    with pytest.raises(PayloadError, match="int32"):
        CdrPoseEncoder("x", stamp_offset_ns=2**31 * 10**9).encode(_pose())


def test_status_round_trip():
    s = Status(
        subject="demo",
        state="degraded",
        index=99,
        time_s=0.825,
        devices={"xm": "streaming", "coil": "lost"},
        rates_hz={"mtdata": 119.9, "poses": math.nan},
        counters={"gaps": 2},
        battery_v=7.4,
        faults=("coil: OPEN_COIL on Z",),
        recording="/var/lib/x.mcap",
        host_time_ns=5,
    )
    back = decode_status(encode_status(s))
    assert math.isnan(back.rates_hz["poses"])
    assert back == Status(**{**s.__dict__, "rates_hz": back.rates_hz}) and back.rates_hz["mtdata"] == 119.9
    with pytest.raises(PayloadError):
        decode_status(b'{"v": 1, "type": "status"}')


def test_unknown_encoding_is_a_payload_error():
    with pytest.raises(PayloadError, match="unknown encoding"):
        decode_pose(b"{}", "text/plain")


def _pose_json_with(field: str, raw: str) -> bytes:
    """The pose JSON with one field's value replaced by raw JSON text (integers beyond float64)."""
    d = json.loads(encode_pose_json(_pose()))
    d[field] = "@@"
    return json.dumps(d).replace('"@@"', raw).encode()


@pytest.mark.parametrize(
    "bad, message",
    [
        (b"[" * 100_000, "nested too deeply"),  # RecursionError, no ValueError, got out before
        (b'{"a":' * 100_000, "nested too deeply"),
        (_pose_json_with("time_s", "1" + "0" * 400), "time_s is out of float64 range"),  # OverflowError
        (_pose_json_with("innovation_nis", "9" * 400), "innovation_nis is out of float64 range"),
        (_pose_json_with("position_m", f"[{'1' * 400}, 0, 0]"), r"position_m\[0\] is out of float64 range"),
        (_pose_json_with("flags", "-1"), "flags must be within 0..65535, got -1"),  # read as 511
        (_pose_json_with("flags", str(1 << 16)), "flags must be within"),
    ],
    ids=["deep-array", "deep-object", "time_s-1e400", "nis-1e400", "position-1e400", "flags-1", "flags-2^16"],
)
def test_hostile_pose_json_is_a_payload_error(bad, message):
    """What json.loads accepts but a pose cannot be: PayloadError, never RecursionError or
    OverflowError (which reached a subscriber's zenoh callback as a traceback), nor a state."""
    with pytest.raises(PayloadError, match=message):
        decode_pose_json(bad)


@pytest.mark.parametrize(
    "field, raw",
    [("time_s", "1" + "0" * 400), ("battery_v", "1" + "0" * 400),
     ("rates_hz", '{"mtdata": 1' + "0" * 400 + "}"), ("recording", "[1]")],
    ids=["time_s", "battery_v", "rates_hz", "recording"],
)  # fmt: skip
def test_hostile_status_json_is_a_payload_error(field, raw):
    d = json.loads(encode_status(Status(subject="demo")))
    d[field] = "@@"
    with pytest.raises(PayloadError, match="status JSON: bad or missing field"):
        decode_status(json.dumps(d).replace('"@@"', raw))
    with pytest.raises(PayloadError, match="nested too deeply"):
        decode_status(b"[" * 100_000)


def test_unknown_flags_within_16_bits_still_read():
    """A newer daemon's flag is kept as its bit (forward compatible), the known ones by name."""
    d = json.loads(encode_pose_json(_pose(flags=PoseFlags.GAP)))
    d["flags"] = int(PoseFlags.GAP) | 1 << 12
    assert decode_pose_json(json.dumps(d)).flags == int(PoseFlags.GAP) | 1 << 12
