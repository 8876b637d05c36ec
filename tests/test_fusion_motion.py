"""Analytic relative motions for the fusion-filter tests, and checks that they are what they claim.

A source moving on the body (sinusoids) and a remote sensor circling it while turning: positions,
accelerations and body angular rates in closed form, so the IMU readings are exact (no numerical
differentiation) and the filter's own integration is the only approximation in a noiseless test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

G_UP = np.array([0.0, 0.0, 9.81])  # specific force of a body at rest: -g, g pointing down


@dataclass(frozen=True)
class Motion:
    """Source on the lower back swaying; sensor circling it at ~0.4 m, tumbling (a waving arm)."""

    source_amp_m: tuple[float, float, float] = (0.05, 0.03, 0.02)
    source_rate_radps: tuple[float, float, float] = (1.3, 2.1, 2.9)
    centre_m: tuple[float, float, float] = (0.05, 0.05, 0.3)
    radius_m: float = 0.2
    circle_radps: float = 1.5
    bob_m: float = 0.05
    # Euler angles Z-Y-X (intrinsic): offset, amplitude, rate
    euler_offset_rad: tuple[float, float, float] = (0.3, -0.2, 0.1)
    euler_amp_rad: tuple[float, float, float] = (1.0, 0.5, 0.7)
    euler_rate_radps: tuple[float, float, float] = (0.9, 1.7, 2.3)

    def source(self, t: np.ndarray):
        """Source position and acceleration in G, (N, 3)."""
        a = np.array(self.source_amp_m)
        w = np.array(self.source_rate_radps)
        arg = np.outer(t, w)
        return a * np.sin(arg), -a * w**2 * np.sin(arg)

    def relative(self, t: np.ndarray):
        """Relative position, velocity, acceleration of the sensor w.r.t. the source, G, (N, 3)."""
        r, W, h = self.radius_m, self.circle_radps, self.bob_m
        c = np.array(self.centre_m)
        ct, st, s2 = np.cos(W * t), np.sin(W * t), np.sin(2 * W * t)
        c2 = np.cos(2 * W * t)
        p = c + np.column_stack((r * ct, r * st, h * s2))
        v = np.column_stack((-r * W * st, r * W * ct, 2 * W * h * c2))
        a = np.column_stack((-r * W**2 * ct, -r * W**2 * st, -4 * W**2 * h * s2))
        return p, v, a

    def euler(self, t: np.ndarray):
        off, amp, w = map(np.array, (self.euler_offset_rad, self.euler_amp_rad, self.euler_rate_radps))
        arg = np.outer(t, w)
        return off + amp * np.sin(arg), amp * w * np.cos(arg)

    def orientation(self, t: np.ndarray) -> Rotation:
        ang, _ = self.euler(t)
        return Rotation.from_euler("ZYX", ang)

    def body_rate(self, t: np.ndarray) -> np.ndarray:
        """w_S for R = Rz(a) Ry(b) Rx(c): R^T R' = [w x] gives
        w = Rx(c)^T Ry(b)^T (0, 0, a') + Rx(c)^T (0, b', 0) + (c', 0, 0)."""
        ang, rate = self.euler(t)
        ry = Rotation.from_euler("Y", ang[:, 1:2])
        rx = Rotation.from_euler("X", ang[:, 2:3])
        n = t.size
        za = np.column_stack((np.zeros(n), np.zeros(n), rate[:, 0]))
        yb = np.column_stack((np.zeros(n), rate[:, 1], np.zeros(n)))
        xc = np.column_stack((rate[:, 2], np.zeros(n), np.zeros(n)))
        return rx.inv().apply(ry.inv().apply(za)) + rx.inv().apply(yb) + xc


@dataclass
class Samples:
    """Exact readings at t_k = k / rate, k = 0 .. n."""

    t: np.ndarray
    p_rel: np.ndarray
    v_rel: np.ndarray
    R: Rotation
    acc_sensor: np.ndarray  # f_S, sensor frame
    gyr_sensor: np.ndarray  # w_S, sensor frame
    f_source_global: np.ndarray  # R_GM f_M = a_source + g_up


def sample(motion: Motion, rate_hz: float, n: int) -> Samples:
    t = np.arange(n + 1) / rate_hz
    _, a_src = motion.source(t)
    p, v, a_rel = motion.relative(t)
    R = motion.orientation(t)
    a_sensor = a_src + a_rel
    return Samples(
        t=t,
        p_rel=p,
        v_rel=v,
        R=R,
        acc_sensor=R.inv().apply(a_sensor + G_UP),
        gyr_sensor=motion.body_rate(t),
        f_source_global=a_src + G_UP,
    )


def test_body_rate_matches_orientation():
    """R(t + h) = R(t) Exp(w h) to second order: the closed-form rate is the orientation's."""
    m = Motion()
    t = np.linspace(0.0, 5.0, 11)
    h = 1e-5
    w = m.body_rate(t)
    R0, R1, Rm = m.orientation(t - h), m.orientation(t + h), m.orientation(t)
    w_fd = (R0.inv() * R1).as_rotvec() / (2 * h)
    np.testing.assert_allclose(Rm.apply(w), R0.apply(w_fd), atol=1e-6)


def test_derivatives_match_positions():
    m = Motion()
    t = np.linspace(0.0, 5.0, 11)
    h = 1e-4
    p0, _, _ = m.relative(t - h)
    p1, v, a = m.relative(t)
    p2, _, _ = m.relative(t + h)
    np.testing.assert_allclose((p2 - p0) / (2 * h), v, atol=1e-6)
    np.testing.assert_allclose((p2 - 2 * p1 + p0) / h**2, a, atol=1e-4)
    s0, _ = m.source(t - h)
    s1, a_s = m.source(t)
    s2, _ = m.source(t + h)
    np.testing.assert_allclose((s2 - 2 * s1 + s0) / h**2, a_s, atol=1e-4)
