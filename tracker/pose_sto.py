"""Orientations as an OpenSim storage file (.sto, ``DataType=Quaternion``), for OpenSense.

OpenSense (OpenSim's IMU inverse kinematics) reads one orientation per IMU per row: a header ending in
``endheader``, a ``time`` column, then one column per IMU whose cell is the quaternion ``w,x,y,z``
(sensor to world). Here the columns are ``source`` (the source MTx, on the pelvis: OpenSense's usual
base IMU) and the segments, named as configured (``tracker replay`` leaves out those whose MTx is not
on the recording's bus); OpenSense maps a column to a body by the name
``<body>_imu``, so name the segments so (``humerus_r_imu``) or rename the columns.

The world is the tracker's global frame (X north, Y west, Z up); OpenSim's is Y up, which the IMU
Placer's ``sensor_to_opensim_rotations`` of ``-1.5707963267948966 0 0`` (-90 deg about X) turns it
into. A row is written once every column has a pose of that sample; a sample some segment has no
pose of (not started yet, its MTx lost) is left out and counted in ``rows_skipped``, since OpenSense
takes no empty cell. Floats are Python's repr, which reads back to the same double.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TextIO

from tracker.pose import Pose

SOURCE_COLUMN = "source"


class PoseStoWriter:
    """Writes the header, then a row per sample as soon as every column has its pose (:meth:`write`).
    The poses of each column must come in sample order (the pipeline's, or the smoother's)."""

    def __init__(self, stream: TextIO, segments: Sequence[str], rate_hz: float):
        names = [SOURCE_COLUMN, *segments]
        bad = [n for n in names if not n or any(c in n for c in "\t\r\n,")]
        if bad or len(set(names)) != len(names):
            raise ValueError(f"OpenSim .sto: column names must be distinct, non-empty, without tabs, "
                             f"line breaks or commas: {names!r}")
        self._stream = stream
        self._segments = tuple(segments)
        self._pending: dict[int, dict[str, str]] = {}  # sample index -> column -> "w,x,y,z"
        self._last: dict[str, int] = {}  # segment -> index of its last pose
        self.rows = 0
        self.rows_skipped = 0
        stream.write(f"DataRate={rate_hz:.6f}\nDataType=Quaternion\nversion=3\nOpenSimVersion=4.5\n"
                     f"endheader\ntime\t" + "\t".join(names) + "\n")

    def write(self, pose: Pose) -> None:
        if pose.segment not in self._segments:
            return  # a pose of something not configured as a column (the source's own stream)
        index = int(pose.index)
        row = self._pending.get(index)
        if row is None:
            row = self._pending[index] = {"time": repr(float(pose.time_s)),
                                          SOURCE_COLUMN: _quat(pose.quat_global_source)}
        row[pose.segment] = _quat(pose.quat_global_sensor)
        self._last[pose.segment] = index
        if len(row) == len(self._segments) + 2:
            # complete: every earlier pending row lacks a segment that has moved past it for good
            for k in sorted(self._pending):
                if k > index:
                    break
                done = self._pending.pop(k)
                if k == index:
                    self._write_row(done)
                else:
                    self.rows_skipped += 1
        else:
            self._drop_unreachable()

    def close(self) -> None:
        """The rows still incomplete at the end of the stream are left out (counted)."""
        self.rows_skipped += len(self._pending)
        self._pending.clear()

    def _drop_unreachable(self) -> None:
        # a row can still complete only if every segment missing from it has not passed its sample
        if len(self._last) < len(self._segments):
            return
        floor = min(self._last.values())
        for k in [k for k in self._pending if k < floor]:
            del self._pending[k]
            self.rows_skipped += 1

    def _write_row(self, row: dict[str, str]) -> None:
        self._stream.write("\t".join([row["time"], row[SOURCE_COLUMN], *(row[s] for s in self._segments)])
                           + "\n")
        self.rows += 1


def _quat(q) -> str:
    return ",".join(repr(float(c)) for c in q)
