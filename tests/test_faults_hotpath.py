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


def test_rotation_from_matrix_is_scipys_bit_for_bit():
    """A fix's rotation and the source's at a fix: Rotation.from_matrix's quaternion and matrix exactly,
    on rotations, on matrices a rounding away from orthonormal (the solver's Exp(x) R0), at the edges."""
    from tracker.so3 import rotation_from_matrix

    rng = np.random.default_rng(5)
    M = np.concatenate([Rotation.random(3000, random_state=8).as_matrix(), np.array(_edges())])
    M = np.concatenate([M, M[:3000] + rng.normal(size=(3000, 3, 3)) * 1e-13])
    for m in M:
        ref, mine = Rotation.from_matrix(m), rotation_from_matrix(m)
        assert np.array_equal(mine.as_quat(), ref.as_quat())
        assert np.array_equal(mine.as_matrix(), ref.as_matrix())


def test_np_dot_is_matmul_for_the_hot_paths_shapes():
    """The filter and the pipeline multiply with np.dot where @ costs more (tracker/fusion/filter.py):
    the same numbers for the shapes they use (3x3 by 3, 3x3 by 3x3, 15x15 products, m x 15)."""
    rng = np.random.default_rng(6)
    for _ in range(2000):
        R, v = rng.normal(size=(3, 3)), rng.normal(size=3)
        A, P, H = rng.normal(size=(15, 15)), rng.normal(size=(15, 15)), rng.normal(size=(6, 15))
        assert np.array_equal(np.dot(R, v), R @ v) and np.array_equal(np.dot(R.T, R), R.T @ R)
        assert np.array_equal(np.dot(np.dot(A, P), A.T), A @ P @ A.T)
        assert np.array_equal(np.dot(H, P), H @ P) and np.array_equal(np.dot(P, H.T), P @ H.T)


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
