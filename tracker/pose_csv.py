"""Poses as CSV, for spreadsheets, MATLAB and pandas: one row per pose, the unit in each column's name.

The columns are the JSON pose's (tracker.payloads) flattened, frames as there (global: X north, Y
west, Z up; quaternions w, x, y, z, sensor-to-global), except the 6x6 covariance: its six standard
deviations (the square roots of its diagonal) stand in for it, the full matrix stays in the JSON.
Floats are written as Python's repr, which reads back to the same double; NaN and infinity (no
magnetic update yet, a lost sensor) as an empty field. Flag names are joined by ``|``.
"""

from __future__ import annotations

import csv
import math
from typing import TextIO

from tracker.pose import Pose, flag_names

COLUMNS = (
    "segment", "index", "time_s",
    "x_m", "y_m", "z_m",  # relative position, global frame
    "x_source_m", "y_source_m", "z_source_m",  # the same in the source's frame
    "vx_mps", "vy_mps", "vz_mps",
    "qw", "qx", "qy", "qz",  # sensor orientation
    "source_qw", "source_qx", "source_qy", "source_qz",
    "sd_x_m", "sd_y_m", "sd_z_m",  # position standard deviations, global frame
    "sd_rx_rad", "sd_ry_rad", "sd_rz_rad",  # orientation error, global rotation vector
    "since_magnetic_s", "innovation_nis", "flags", "flag_names",
)  # fmt: skip


def _number(x) -> str:
    x = float(x)
    return repr(x) if math.isfinite(x) else ""


def pose_row(pose: Pose) -> list[str]:
    """One pose's fields in the order of COLUMNS."""
    cov = pose.covariance
    sds = [math.sqrt(v) if v >= 0 else math.nan for v in (float(cov[i][i]) for i in range(6))]
    flags = int(pose.flags)
    return [
        pose.segment, str(int(pose.index)), _number(pose.time_s),
        *map(_number, (*pose.position_m, *pose.position_source_m, *pose.velocity_mps)),
        *map(_number, (*pose.quat_global_sensor, *pose.quat_global_source, *sds)),
        _number(pose.since_magnetic_s), _number(pose.innovation_nis),
        str(flags), "|".join(flag_names(flags)),
    ]  # fmt: skip


class PoseCsvWriter:
    """Writes the header, then one row per :meth:`write`."""

    def __init__(self, stream: TextIO):
        self._writer = csv.writer(stream, lineterminator="\n")
        # the csv module quotes a field with the row terminator's characters only, and readers end a
        # row at a bare CR too: a segment name with one is quoted (with the whole row)
        self._quoted = csv.writer(stream, lineterminator="\n", quoting=csv.QUOTE_ALL)
        self._writer.writerow(COLUMNS)

    def write(self, pose: Pose) -> None:
        row = pose_row(pose)
        (self._quoted if "\r" in row[0] else self._writer).writerow(row)
