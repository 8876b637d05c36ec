"""The per-sample fast paths the benchmarks led to (tracker/fusion/filter.py) give scipy's numbers bit for
bit, so no pose changes by their use: quat_from_matrix against Rotation.from_matrix(...).as_quat, on
random rotations and at its branch edges (half turns, ties of the diagonal), with the same sign."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from tracker.fusion.filter import FusionFilter
from tracker.so3 import quat_from_matrix


def _edges() -> list[np.ndarray]:
    out = [np.eye(3)]
    for axis in np.eye(3):
        for angle in (np.pi, np.pi - 1e-9, np.pi + 1e-9, 2 * np.pi / 3, 1e-12):
            out.append(Rotation.from_rotvec(angle * axis).as_matrix())
    for v in ([1, 1, 0], [1, 1, 1], [0, 1, 1], [1, 0, 1]):  # diagonal ties
        out.append(Rotation.from_rotvec(np.pi * np.asarray(v, float) / np.linalg.norm(v)).as_matrix())
    return out


def test_quat_from_matrix_is_scipys_bit_for_bit():
    M = np.concatenate([Rotation.random(20000, random_state=7).as_matrix(), np.array(_edges())])
    ref = Rotation.from_matrix(M).as_quat(scalar_first=True)
    mine = np.array([quat_from_matrix(m) for m in M])
    assert np.array_equal(mine, ref)


def test_the_filter_reports_scipys_quaternion_and_covariance_block():
    q0 = Rotation.from_rotvec([0.3, -2.0, 1.0]).as_quat(scalar_first=True)
    f = FusionFilter(120.0, [0.3, 0.1, 0.2], q0)
    for k in range(50):
        f.predict([0.1, 0.2, 9.8], [0.5, -0.2, 0.3 + 0.01 * k], [0.0, 0.1, 9.81])
        ref = Rotation.from_matrix(f.R_global_sensor).as_quat(scalar_first=True)
        assert np.array_equal(f.quat_global_sensor, ref)
    idx = np.r_[0:3, 6:9]
    assert np.array_equal(f.pose_covariance, f.covariance[np.ix_(idx, idx)])
