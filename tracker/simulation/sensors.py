"""The MTx model: what an Xsens MTx would output, given the ground-truth motion and field at its place.

Ideal signals, in the sensor frame S (R = R_W_S maps sensor to world coordinates):
    specific force  f_S = R^T (a_W - g_W),  g_W = (0, 0, -9.81) m/s^2   (at rest: f_S = R^T (0, 0, +9.81))
    angular rate    w_S = R^T w_W
    magnetic field  B_S = R^T B_W (earth + coils + disturbances), output in units of the earth field.

Then, per triad and in this order (the profile in profiles.py sets every figure):
    y = K x                scale (1 + s_i) and non-orthogonal axes n_i (drawn once per run)
    y = LPF(y)             first-order low-pass at the bandwidth, run at the internal rate
    y = y[sample instants] point sampling at 120 Hz
    y = y + b0 + b_walk    bias: constant per run + random walk
    y = y + noise          white, RMS per output sample
    y = quantise(y)        16 bit over [-range, range) (which also clips at the range)

The low-pass is the exact discretisation of y' = (x - y) / tau for an input linear between internal
steps (first-order hold), a = exp(-dt / tau):
    y_j = a y_(j-1) + b0 x_j + b1 x_(j-1),  b0 = 1 - tau (1 - a) / dt,  b1 = (1 - a) - b0,
started at rest on its first input. State (filters, bias walk) carries across chunks, so processing a
run in pieces gives the same samples as in one go; all randomness comes from the generators handed in.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter, lfilter_zi
from scipy.spatial.transform import Rotation

from tracker.simulation.profiles import NoiseProfile, TriadModel

GRAVITY_MPS2 = 9.81
GRAVITY_W_MPS2 = np.array([0.0, 0.0, -GRAVITY_MPS2])


def specific_force_S(acceleration_W_mps2: np.ndarray, R_W_S: Rotation) -> np.ndarray:
    """What an ideal accelerometer measures: f = R^T (a - g)."""
    return R_W_S.inv().apply(acceleration_W_mps2 - GRAVITY_W_MPS2)


def angular_rate_S(angular_rate_W_radps: np.ndarray, R_W_S: Rotation) -> np.ndarray:
    return R_W_S.inv().apply(angular_rate_W_radps)


class _Triad:
    """One sensor triad's per-run errors and running state."""

    def __init__(self, model: TriadModel, rng: np.random.Generator, dt_internal_s: float, dt_sample_s: float):
        self.model = model
        self.dt_sample_s = dt_sample_s
        scale = 1.0 + model.scale_sd * rng.standard_normal(3) if model.scale_sd > 0 else np.ones(3)
        axes = np.eye(3)
        if model.misalignment_sd_rad > 0:
            for i in range(3):
                tilt = model.misalignment_sd_rad * rng.standard_normal(3)
                tilt[i] = 0.0
                axes[i] = (axes[i] + tilt) / np.linalg.norm(axes[i] + tilt)
        self.K = scale[:, None] * axes  # row i: (1 + s_i) n_i
        self.bias0 = model.bias_sd * rng.standard_normal(3) if model.bias_sd > 0 else np.zeros(3)
        self.walk = np.zeros(3)
        self.zi: np.ndarray | None = None  # (1, 3) filter state, set on the first input
        if model.bandwidth_hz:
            tau = 1.0 / (2.0 * np.pi * model.bandwidth_hz)
            a = np.exp(-dt_internal_s / tau)
            b0 = 1.0 - tau * (1.0 - a) / dt_internal_s
            self.b = np.array([b0, (1.0 - a) - b0])
            self.a = np.array([1.0, -a])
        else:
            self.b = None

    def draw(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The random numbers of n output samples (bias-walk steps, white noise), drawn up front so the
        result does not depend on how the samples are later processed in pieces."""
        m = self.model
        walk = None
        if m.bias_walk > 0:
            walk = m.bias_walk * np.sqrt(self.dt_sample_s) * rng.standard_normal((n, 3))
        noise = m.noise_rms * rng.standard_normal((n, 3)) if m.noise_rms > 0 else None
        return walk, noise

    def process(
        self, x: np.ndarray, at: np.ndarray, draws: tuple[np.ndarray | None, np.ndarray | None]
    ) -> np.ndarray:
        """x: (J, 3) true signal at the internal rate; at: indices of the output samples in x; draws:
        this piece's rows of ``draw``. Consecutive calls continue the filter and the bias walk."""
        m = self.model
        y = x @ self.K.T
        if self.b is not None:
            if self.zi is None:
                self.zi = lfilter_zi(self.b, self.a)[:, None] * y[:1]
            y, self.zi = lfilter(self.b, self.a, y, axis=0, zi=self.zi)
        y = y[at]
        n = y.shape[0]
        steps, noise = draws
        if steps is not None and n:
            walk = self.walk + np.cumsum(steps, axis=0)
            self.walk = walk[-1]
        else:
            walk = self.walk
        y = y + self.bias0 + walk
        if noise is not None:
            y = y + noise
        lsb = m.lsb
        if lsb is None:
            return np.clip(y, -m.range, m.range)
        half = 2 ** (m.bits - 1)
        return np.clip(np.round(y / lsb), -half, half - 1) * lsb


class MtxModel:
    """One MTx. Per-run errors are drawn from ``rng`` at construction; ``process`` advances its state."""

    def __init__(
        self,
        profile: NoiseProfile,
        rng: np.random.Generator,
        dt_internal_s: float,
        dt_sample_s: float,
        earth_strength_T: float,
    ) -> None:
        self.profile = profile
        self.earth_strength_T = earth_strength_T
        self.acc = _Triad(profile.acc, rng, dt_internal_s, dt_sample_s)
        self.gyr = _Triad(profile.gyr, rng, dt_internal_s, dt_sample_s)
        self.mag = _Triad(profile.mag, rng, dt_internal_s, dt_sample_s)

    def draw(self, rng: np.random.Generator, n: int) -> dict[str, tuple]:
        """Random numbers of n samples, in a fixed order: accelerometer, gyroscope, magnetometer."""
        return {"acc": self.acc.draw(rng, n), "gyr": self.gyr.draw(rng, n), "mag": self.mag.draw(rng, n)}

    def process_inertial(
        self, f_S_mps2: np.ndarray, w_S_radps: np.ndarray, at: np.ndarray, draws: dict[str, tuple]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Internal-rate truth (J, 3) -> accelerometer (m/s^2) and gyroscope (rad/s) at samples ``at``."""
        return self.acc.process(f_S_mps2, at, draws["acc"]), self.gyr.process(w_S_radps, at, draws["gyr"])

    def process_mag(self, B_S_T: np.ndarray, at: np.ndarray, draws: tuple) -> np.ndarray:
        """Internal-rate field (J, 3) in tesla -> magnetometer samples in units of the earth field."""
        return self.mag.process(B_S_T, at, draws) / self.earth_strength_T
