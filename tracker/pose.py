"""The tracker's output record: one Pose per remote segment per IMU sample.

Frames: global G is X magnetic north, Y west, Z up. Quaternions are (w, x, y, z), sensor-to-global.
Position is the vector from the centre of the source to the sensor (paper Eq. 7), in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag

import numpy as np


class PoseFlags(IntFlag):
    NONE = 0
    PREDICTION_ONLY = 1  # no magnetic update has been applied yet, or the last is too old
    UPDATE_REJECTED = 2  # the last magnetic update failed its chi-square gate
    MAGNETIC_MISSING = 4  # a pulse cycle expected but not usable (pulses missing, saturated, coil failed)
    MAGNETIC_DISTURBANCE = 8  # a run of rejected updates: metal near the sensor or the source
    COMPASS_DISTURBED = 16  # earth field off its reference (norm or dip) at this MTx or the source's
    GAP = 32  # samples were missing before this one
    SENSOR_LOST = 64  # this segment's MTx delivers nothing
    SOURCE_LOST = 128  # the source MTx delivers nothing
    SMOOTHED = 256  # produced by the RTS backward pass, not causal


_FLAG_NAMES: dict[int, list[str]] = {}


def flag_names(flags: int) -> list[str]:
    """The names of the flags set in ``flags``, in PoseFlags' order (cached per value: a list shared
    by every caller, not to be changed)."""
    names = _FLAG_NAMES.get(flags)
    if names is None:
        names = [f.name for f in PoseFlags if f and f & flags]
        _FLAG_NAMES[flags] = names
    return names


@dataclass(frozen=True, slots=True)
class Pose:
    segment: str
    index: int  # sample index on the XM's clock (unwrapped)
    time_s: float  # index / rate_hz
    position_m: np.ndarray  # (3,) sensor relative to the source centre, global frame
    position_source_m: np.ndarray  # (3,) the same, in the source frame
    velocity_mps: np.ndarray  # (3,) relative velocity, global frame
    quat_global_sensor: np.ndarray  # (4,) w, x, y, z
    quat_global_source: np.ndarray  # (4,) w, x, y, z
    covariance: np.ndarray  # (6, 6) over (position m, orientation error rad as rotation vector), global
    since_magnetic_s: float = float("inf")  # time since the last accepted magnetic update
    innovation_nis: float = float("nan")  # last update's normalised innovation squared
    flags: PoseFlags = PoseFlags.NONE
    host_time_ns: int = 0  # receive time of the MTData this pose comes from (latency only)
