"""The per-sample fast paths the benchmarks led to (tracker/so3.py, tracker/fusion/filter.py) give scipy's
and numpy's numbers, so no pose changes by their use: quat_from_matrix against Rotation.from_matrix(...)
.as_quat bit for bit, on random rotations and at its branch edges (half turns, ties of the diagonal),
with the same sign; log_so3 against as_rotvec and the small Cholesky against numpy's, to rounding."""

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


def test_log_so3_equals_scipys_rotvec():
    """Xi's and the fix's orientation innovation: scipy's as_rotvec to rounding, small angles, random ones,
    and near a half turn (where the axis' sign is free: either answer is the same rotation)."""
    from tracker.so3 import log_so3

    rng = np.random.default_rng(11)
    rots = [Rotation.random(5000, random_state=3), Rotation.from_rotvec(rng.normal(size=(500, 3)) * 1e-5),
            Rotation.from_rotvec(rng.normal(size=(500, 3)) * 1e-3), Rotation.from_matrix(np.array(_edges()))]
    for r in rots:
        ref = r.as_rotvec()
        mine = np.array([log_so3(m) for m in r.as_matrix()])
        err = np.minimum(np.abs(mine - ref).max(axis=1), np.abs(mine + ref).max(axis=1))
        assert err.max() < 5e-15
        near_pi = np.linalg.norm(ref, axis=1) > np.pi - 1e-6
        assert np.abs(mine - ref).max(axis=1)[~near_pi].max() < 5e-15


def test_small_cholesky_inverse_matches_numpy_and_refuses_what_is_not_positive_definite():
    """The innovation covariance's factor on Python floats (filter._cholesky_inverse), against numpy's."""
    from tracker.fusion.filter import _cholesky_inverse

    rng = np.random.default_rng(4)
    for m in (1, 2, 3, 6, 7):
        for scale in (1.0, 1e-18):  # a field covariance in T^2 is ~1e-18
            a = rng.normal(size=(m, m))
            S = (a @ a.T + 0.1 * np.eye(m)) * scale
            L_inv = _cholesky_inverse(S)
            ref = np.linalg.inv(np.linalg.cholesky(S))
            # LAPACK's inverse leaves rounding noise (1e-17 of the largest entry, on AVX-512 machines) in
            # the upper triangle that is exactly 0 here: absolute tolerance on the matrix's scale
            np.testing.assert_allclose(L_inv, ref, rtol=1e-10, atol=1e-14 * np.abs(ref).max())
            np.testing.assert_allclose(L_inv.T @ L_inv, np.linalg.inv(S), rtol=1e-9)
    assert _cholesky_inverse(np.diag([1.0, -1.0, 1.0])) is None
    assert _cholesky_inverse(np.diag([1.0, 0.0, 1.0])) is None
    assert _cholesky_inverse(np.diag([1.0, np.nan, 1.0])) is None
    assert _cholesky_inverse(-np.eye(8)) is None
