"""Rotation helpers for the per-sample hot path, on Python floats.

scipy's Rotation is the project's rotation algebra; it spends tens of microseconds on checks and
broadcasting for a single rotation, which the daemon would pay several times per sensor and sample.
These do the same arithmetic for one 3-vector or one 3x3 matrix (each tested against scipy or numpy
to rounding, most bit for bit). Used by the fusion filter, the pipeline and the magnetic solver.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def skew(v: np.ndarray) -> np.ndarray:
    """[v x]: skew(v) @ u == cross(v, u)."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector phi (Rodrigues), for the per-sample hot path only.

    It equals scipy's Rotation.from_rotvec(phi).as_matrix() to rounding (tested) at a quarter of its
    cost, which the daemon pays once per sensor per sample.
    """
    return np.array(exp_so3_rows(float(phi[0]), float(phi[1]), float(phi[2])))


def exp_so3_rows(x: float, y: float, z: float) -> tuple[tuple[float, float, float], ...]:
    """:func:`exp_so3` of (x, y, z) as three row tuples of Python floats (no array).

    R = I + a [phi x] + b [phi x]^2 with a = sin(t) / t, b = (1 - cos t) / t^2, t = |phi|; Taylor
    series below t = 1e-4 (a = 1 - t^2/6, b = 1/2 - t^2/24, error < 1e-17).
    """
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:
        a = 1.0 - t2 / 6.0
        b = 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t2
    return (
        (1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y),
        (b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x),
        (b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)),
    )


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix, for the per-pose hot path only.

    Scipy's own algorithm (Rotation.from_matrix of an orthonormal matrix, then as_quat(scalar_first=
    True)) on Python floats: of the four candidates 4 w^2 = 1 + tr and 4 q_i^2 = 1 - tr + 2 R_ii take
    the largest (argmax of (R00, R11, R22, tr), the first on ties: no cancellation), build the other
    components from the off-diagonal sums and differences, and divide by the norm summed in scipy's
    order (x, y, z, w). The result is bit-identical to scipy's (tested on 10^5 random rotations and
    the branch edges) at 1/15 of its cost: scipy spends ~50 us on checks for one matrix, and the daemon
    converts one per pose. R must be orthonormal (the filter keeps it so; no check here); an array or
    three row tuples of floats (the filter's own form).
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist() if isinstance(R, np.ndarray) else R
    tr = r00 + r11 + r22
    c, best = 0, r00  # argmax of (R00, R11, R22, tr), the first on ties (max() with a key, unrolled)
    if r11 > best:
        c, best = 1, r11
    if r22 > best:
        c, best = 2, r22
    if tr > best:
        c = 3
    if c == 3:
        w, x, y, z = 1.0 + tr, r21 - r12, r02 - r20, r10 - r01
    elif c == 0:
        x, y, z, w = 1.0 - tr + 2.0 * r00, r10 + r01, r20 + r02, r21 - r12
    elif c == 1:
        y, z, x, w = 1.0 - tr + 2.0 * r11, r21 + r12, r01 + r10, r02 - r20
    else:
        z, x, y, w = 1.0 - tr + 2.0 * r22, r02 + r20, r12 + r21, r10 - r01
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return np.array([w / n, x / n, y / n, z / n])


def rotation_from_matrix(R: np.ndarray) -> Rotation:
    """scipy's ``Rotation.from_matrix(R)`` for one matrix, bit for bit (tested), at a fifth of its
    ~60 us: :func:`quat_from_matrix` is its quaternion, normalised as scipy does, so the Rotation is
    built from it without normalising again. For the per-cycle path (a fix's rotation, the source's
    at that fix); R as for quat_from_matrix."""
    w, x, y, z = quat_from_matrix(R).tolist()
    return Rotation(np.array([x, y, z, w]), normalize=False, copy=False)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (the inverse of :func:`exp_so3`), for the update path.

    Scipy's Rotation.from_matrix(R).as_rotvec() on Python floats: the quaternion of
    :func:`quat_from_matrix` (scipy's own), its sign made w >= 0, angle = 2 atan2(|v|, w) (accurate near
    0 and pi), rotvec = angle / sin(angle / 2) v, with scipy's series 2 + a^2/12 + 7 a^4/2880 below
    1e-3 rad. The same to rounding (tested) at a fortieth of scipy's ~200 us. R must be orthonormal.
    """
    w, x, y, z = quat_from_matrix(R).tolist()
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    angle = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(0.5 * angle)
    return np.array([scale * x, scale * y, scale * z])


def matrix_from_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), for the per-sample hot path only.

    The standard product form on Python floats after normalising; scipy's Rotation.from_quat(...)
    .as_matrix() gives the same matrix to rounding (tested) at a twentieth of its cost, which the
    daemon pays once per sample for the source's orientation.
    """
    w, x, y, z = q_wxyz.tolist() if isinstance(q_wxyz, np.ndarray) else (float(c) for c in q_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors on Python floats: numpy's cross costs ~25 us for one pair (it handles
    broadcasting and axes), this a microsecond; the same products and differences as numpy's."""
    a0, a1, a2 = a.tolist() if isinstance(a, np.ndarray) else (float(v) for v in a)
    b0, b1, b2 = b.tolist() if isinstance(b, np.ndarray) else (float(v) for v in b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
