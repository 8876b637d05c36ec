"""Smooth rigid-body trajectories: timed keyframes + periodic components, with exact derivatives.

A body's pose relative to its parent frame is position q(t) (m) and orientation R(t) given by three
Euler angles. Every channel (3 position coordinates, 3 angles) is a piecewise quintic Hermite
polynomial through the keyframes: value, first and second derivative are matched at each keyframe,
so velocity and acceleration (and the angular rate and angular acceleration) are continuous. With the
keyframes' derivatives left at zero each segment is the minimum-jerk profile
``p0 + (p1 - p0) (10 s^3 - 15 s^4 + 6 s^5)``. Periodic components ``A E(t) sin(2 pi f t + phi)`` (gait)
are added on top, with a smooth-step envelope E so they fade in and out without a jump in acceleration.

Everything is differentiated analytically (no finite differences): the sensor models need the exact
acceleration and angular rate, and tests integrate them back.

Euler angles: ``euler_seq`` uses scipy's convention, upper case = intrinsic (rotating) axes, lower
case = extrinsic (fixed) axes; "ZYX" is yaw about Z, then pitch about the new Y, then roll about the
new X. R maps body coordinates to parent coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Kinematics:
    """Pose and derivatives of a frame at times t, all expressed in the reference (parent or global) frame.

    ``rotation`` maps the frame's coordinates to the reference frame; ``angular_rate_radps`` and
    ``angular_acc_radps2`` are in the reference frame (the body-frame rate is ``rotation.inv().apply(w)``).
    """

    t_s: np.ndarray  # (T,)
    position_m: np.ndarray  # (T, 3)
    velocity_mps: np.ndarray  # (T, 3)
    acceleration_mps2: np.ndarray  # (T, 3)
    rotation: Rotation  # T rotations
    angular_rate_radps: np.ndarray  # (T, 3)
    angular_acc_radps2: np.ndarray  # (T, 3)

    def angular_rate_body_radps(self) -> np.ndarray:
        return self.rotation.inv().apply(self.angular_rate_radps)

    def rotated(self, rot: Rotation) -> Kinematics:
        """The same motion seen from a reference frame rotated by ``rot`` (new = rot * old coordinates)."""
        return Kinematics(
            self.t_s,
            rot.apply(self.position_m),
            rot.apply(self.velocity_mps),
            rot.apply(self.acceleration_mps2),
            rot * self.rotation,
            rot.apply(self.angular_rate_radps),
            rot.apply(self.angular_acc_radps2),
        )


def compose(parent: Kinematics, child: Kinematics) -> Kinematics:
    """Kinematics of ``child`` (given relative to ``parent``) in the parent's reference frame.

    With r = R_P q (q the child's position in the parent frame):
        p = p_P + r
        v = v_P + w_P x r + R_P q'
        a = a_P + alpha_P x r + w_P x (w_P x r) + 2 w_P x (R_P q') + R_P q''
        R = R_P R_c,  w = w_P + R_P w_c,  alpha = alpha_P + w_P x (R_P w_c) + R_P alpha_c
    """
    R_P = parent.rotation
    w_P = parent.angular_rate_radps
    al_P = parent.angular_acc_radps2
    r = R_P.apply(child.position_m)
    v_rel = R_P.apply(child.velocity_mps)
    a_rel = R_P.apply(child.acceleration_mps2)
    w_c = R_P.apply(child.angular_rate_radps)
    al_c = R_P.apply(child.angular_acc_radps2)
    return Kinematics(
        parent.t_s,
        parent.position_m + r,
        parent.velocity_mps + np.cross(w_P, r) + v_rel,
        parent.acceleration_mps2
        + np.cross(al_P, r)
        + np.cross(w_P, np.cross(w_P, r))
        + 2.0 * np.cross(w_P, v_rel)
        + a_rel,
        R_P * child.rotation,
        w_P + w_c,
        al_P + np.cross(w_P, w_c) + al_c,
    )


def fixed(t_s: np.ndarray, position_m: np.ndarray, rotation: Rotation) -> Kinematics:
    """A frame rigidly fixed in its parent (a sensor mount, a lever arm)."""
    t = np.asarray(t_s, dtype=float)
    n = t.shape[0]
    zeros = np.zeros((n, 3))
    pos = np.broadcast_to(np.asarray(position_m, dtype=float), (n, 3)).copy()
    quat = np.broadcast_to(rotation.as_quat(), (n, 4))
    return Kinematics(t, pos, zeros, zeros.copy(), Rotation.from_quat(quat), zeros.copy(), zeros.copy())


def world(t_s: np.ndarray) -> Kinematics:
    return fixed(t_s, np.zeros(3), Rotation.identity())


@dataclass(frozen=True)
class Periodic:
    """``amplitude * E(t) * sin(2 pi frequency_hz t + phase_rad)`` added to one channel.

    ``quantity`` "position" (axis 0..2 of the parent frame, amplitude in m) or "orientation" (Euler
    angle 0..2 of the body's sequence, amplitude in rad). ``envelope_s`` (t0, t1, t2, t3): zero before
    t0, quintic smooth-step up to 1 at t1, 1 until t2, down to 0 at t3 (None: always 1).
    """

    quantity: str
    axis: int
    amplitude: float
    frequency_hz: float
    phase_rad: float = 0.0
    envelope_s: tuple[float, float, float, float] | None = None

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = 2.0 * np.pi * self.frequency_hz
        s, c = np.sin(w * t + self.phase_rad), np.cos(w * t + self.phase_rad)
        A = self.amplitude
        f0, f1, f2 = A * s, A * w * c, -A * w * w * s
        if self.envelope_s is None:
            return f0, f1, f2
        e0, e1, e2 = _envelope(t, self.envelope_s)
        # product rule: (E f)' = E' f + E f', (E f)'' = E'' f + 2 E' f' + E f''
        return e0 * f0, e1 * f0 + e0 * f1, e2 * f0 + 2.0 * e1 * f1 + e0 * f2


def _smoothstep(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """10u^3 - 15u^4 + 6u^5 on [0, 1] (flat first and second derivative at both ends), and derivatives."""
    u = np.clip(u, 0.0, 1.0)
    return (
        u**3 * (10.0 - 15.0 * u + 6.0 * u * u),
        30.0 * u * u * (1.0 - u) ** 2,
        60.0 * u * (1.0 - u) * (1.0 - 2.0 * u),
    )


def _envelope(t: np.ndarray, env: tuple[float, float, float, float]):
    t0, t1, t2, t3 = env
    up = _ramp(t, t0, t1)
    down = _ramp(t, t2, t3)
    # E = up * (1 - down)
    return (
        up[0] * (1.0 - down[0]),
        up[1] * (1.0 - down[0]) - up[0] * down[1],
        up[2] * (1.0 - down[0]) - 2.0 * up[1] * down[1] - up[0] * down[2],
    )


def _ramp(t: np.ndarray, ta: float, tb: float):
    if tb <= ta:  # a step (only allowed where nothing moves: the scenario checker enforces ta < tb)
        v = (t >= ta).astype(float)
        return v, np.zeros_like(v), np.zeros_like(v)
    h = tb - ta
    s0, s1, s2 = _smoothstep((t - ta) / h)
    return s0, s1 / h, s2 / (h * h)


@dataclass(frozen=True)
class Channels:
    """Per-keyframe values of the 6 channels (3 position, 3 Euler angles) and their derivatives.

    Shapes (n, 6); columns 0..2 position (m, m/s, m/s^2), 3..5 Euler angles (rad, rad/s, rad/s^2).
    NaN derivatives are filled in by ``Trajectory`` according to the interpolation mode.
    """

    t_s: np.ndarray
    value: np.ndarray
    d1: np.ndarray
    d2: np.ndarray


def _quintic_hermite(t, t0, h, p0, v0, a0, p1, v1, a1):
    """Quintic with p, p', p'' matching (p0, v0, a0) at t0 and (p1, v1, a1) at t0 + h; value, d1, d2.

    In s = (t - t0) / h with V = v h, A = a h^2 the coefficients of s^0..s^5 are
        p0, V0, A0 / 2,
        10 D - 6 V0 - 4 V1 - (3 A0 - A1) / 2,
        -15 D + 8 V0 + 7 V1 + (3 A0 - 2 A1) / 2,
        6 D - 3 (V0 + V1) - (A0 - A1) / 2,          D = p1 - p0.
    """
    s = (t - t0) / h
    D = p1 - p0
    V0, V1 = v0 * h, v1 * h
    A0, A1 = a0 * h * h, a1 * h * h
    c0, c1, c2 = p0, V0, 0.5 * A0
    c3 = 10 * D - 6 * V0 - 4 * V1 - 0.5 * (3 * A0 - A1)
    c4 = -15 * D + 8 * V0 + 7 * V1 + 0.5 * (3 * A0 - 2 * A1)
    c5 = 6 * D - 3 * (V0 + V1) - 0.5 * (A0 - A1)
    val = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
    ds = c1 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))
    dss = 2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))
    return val, ds / h, dss / (h * h)


@dataclass(frozen=True)
class Trajectory:
    """A body's motion relative to its parent: keyframes (interpolated) plus periodic components.

    ``interpolation``: "min_jerk" (unspecified keyframe derivatives are 0: the body comes to rest at
    every keyframe) or "through" (unspecified velocities from neighbouring keyframes, Catmull-Rom style,
    and accelerations from the second divided difference; zero at the first and last keyframe).
    Before the first keyframe and after the last the channel continues with that keyframe's velocity
    and acceleration (constant-acceleration extrapolation; holds still when they are 0).
    """

    channels: Channels
    euler_seq: str = "ZYX"
    periodic: tuple[Periodic, ...] = field(default_factory=tuple)
    interpolation: str = "min_jerk"

    def __post_init__(self) -> None:
        if self.interpolation not in ("min_jerk", "through"):
            raise ValueError(f"interpolation must be 'min_jerk' or 'through', not {self.interpolation!r}")
        t = np.asarray(self.channels.t_s, dtype=float)
        if t.ndim != 1 or t.size == 0 or np.any(np.diff(t) <= 0):
            raise ValueError("keyframe times must be strictly increasing")
        d1 = np.array(self.channels.d1, dtype=float)
        d2 = np.array(self.channels.d2, dtype=float)
        val = np.asarray(self.channels.value, dtype=float)
        auto1, auto2 = _auto_derivatives(t, val, self.interpolation)
        d1 = np.where(np.isnan(d1), auto1, d1)
        d2 = np.where(np.isnan(d2), auto2, d2)
        object.__setattr__(self, "_t", t)
        object.__setattr__(self, "_v", val)
        object.__setattr__(self, "_d1", d1)
        object.__setattr__(self, "_d2", d2)
        object.__setattr__(self, "_intrinsic", _intrinsic_axes(self.euler_seq))

    # -- the 6 scalar channels ------------------------------------------------------------------
    def channel_values(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(value, d1, d2), each (T, 6): position (m) and Euler angles (rad) with their derivatives."""
        t = np.asarray(t_s, dtype=float)
        kt, kv, k1, k2 = self._t, self._v, self._d1, self._d2
        T = t.shape[0]
        val = np.empty((T, 6))
        d1 = np.empty((T, 6))
        d2 = np.empty((T, 6))
        before = t < kt[0]
        after = t >= kt[-1]
        inside = ~(before | after)
        for mask, i in ((before, 0), (after, -1)):
            if np.any(mask):
                dt = (t[mask] - kt[i])[:, None]
                val[mask] = kv[i] + k1[i] * dt + 0.5 * k2[i] * dt * dt
                d1[mask] = k1[i] + k2[i] * dt
                d2[mask] = k2[i]
        if np.any(inside):
            ti = t[inside]
            seg = np.clip(np.searchsorted(kt, ti, side="right") - 1, 0, len(kt) - 2)
            h = (kt[seg + 1] - kt[seg])[:, None]
            v, a, b = _quintic_hermite(
                ti[:, None],
                kt[seg][:, None],
                h,
                kv[seg],
                k1[seg],
                k2[seg],
                kv[seg + 1],
                k1[seg + 1],
                k2[seg + 1],
            )
            val[inside], d1[inside], d2[inside] = v, a, b
        for p in self.periodic:
            col = p.axis + (3 if p.quantity == "orientation" else 0)
            f0, f1, f2 = p.evaluate(t)
            val[:, col] += f0
            d1[:, col] += f1
            d2[:, col] += f2
        return val, d1, d2

    def evaluate(self, t_s: np.ndarray) -> Kinematics:
        """Pose, velocity, acceleration, angular rate and angular acceleration relative to the parent."""
        t = np.asarray(t_s, dtype=float)
        val, d1, d2 = self.channel_values(t)
        axes_idx, order = self._intrinsic
        # R = E_1(b_1) E_2(b_2) E_3(b_3) for the intrinsic sequence (extrinsic ones reversed: ``order``).
        b0, b1, b2 = (val[:, 3 + j] for j in order)
        db = [d1[:, 3 + j] for j in order]
        ddb = [d2[:, 3 + j] for j in order]
        angles = [b0, b1, b2]
        # u_k = (E_1 ... E_{k-1}) e_k: the k-th rotation axis expressed in the parent frame.
        # w = sum_k b_k' u_k;  u_k' = w_{k-1} x u_k with w_{k-1} = sum_{j<k} b_j' u_j, so
        # alpha = sum_k (b_k'' u_k + b_k' w_{k-1} x u_k).
        if t.ndim != 1 or len(t) == 0:
            raise ValueError("Trajectory.evaluate needs a non-empty 1-D array of times")
        partial = Rotation.identity(len(t))
        w = np.zeros((len(t), 3))
        alpha = np.zeros((len(t), 3))
        for k in range(3):
            e = np.zeros(3)
            e[axes_idx[k]] = 1.0
            u = partial.apply(np.tile(e, (len(t), 1)))
            alpha += ddb[k][:, None] * u + db[k][:, None] * np.cross(w, u)
            w = w + db[k][:, None] * u
            partial = partial * Rotation.from_rotvec(angles[k][:, None] * e)
        rot = partial
        return Kinematics(t, val[:, :3], d1[:, :3], d2[:, :3], rot, w, alpha)


def _intrinsic_axes(seq: str) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """Axis indices of the equivalent intrinsic sequence and which Euler angle drives each.

    Intrinsic "ABC" (angles a, b, c): R = E_A(a) E_B(b) E_C(c). Extrinsic "abc" applies a about fixed
    a first, so R = E_C(c) E_B(b) E_A(a): the intrinsic sequence "CBA" with angles (c, b, a).
    """
    if len(seq) != 3 or not (seq.isupper() or seq.islower()) or any(ch.lower() not in AXES for ch in seq):
        raise ValueError(
            f"Euler sequence {seq!r} must be 3 letters of x, y, z, all upper (intrinsic) or lower"
        )
    if any(seq[i].lower() == seq[i + 1].lower() for i in range(2)):
        raise ValueError(f"Euler sequence {seq!r} repeats an axis in consecutive rotations")
    idx = tuple(AXES[ch.lower()] for ch in seq)
    if seq.isupper():
        return idx, (0, 1, 2)
    return (idx[2], idx[1], idx[0]), (2, 1, 0)


def _auto_derivatives(t: np.ndarray, val: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray]:
    n = len(t)
    d1 = np.zeros_like(val)
    d2 = np.zeros_like(val)
    if mode == "min_jerk" or n < 3:
        return d1, d2
    h0 = (t[1:-1] - t[:-2])[:, None]
    h1 = (t[2:] - t[1:-1])[:, None]
    s0 = (val[1:-1] - val[:-2]) / h0
    s1 = (val[2:] - val[1:-1]) / h1
    # central slope of the parabola through three keyframes, and its (constant) second derivative
    d1[1:-1] = (s0 * h1 + s1 * h0) / (h0 + h1)
    d2[1:-1] = 2.0 * (s1 - s0) / (h0 + h1)
    return d1, d2
