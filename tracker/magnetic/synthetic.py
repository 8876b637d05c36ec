"""A synthetic recording of one sensor near the source: magnetometer and gyroscope samples and the
pulse events, for the magnetic tests and ``tracker eval-magnetic``. Not the project's simulator
(tracker/simulation): just the physics the demodulation must undo, computed independently of it.

The coil currents come from PulseSchedule.currents_at (the board's waveform), the field from
CoilSet, and the magnetometer's first-order lag is integrated on a fine grid (``oversample`` steps per
sample, the switch instants on the grid) with the exact first-order-hold update
    y(t+h) = e^(-h/tau) y + (1 - e^(-h/tau)) x(t) + (x(t+h) - x(t)) (1 - tau/h (1 - e^(-h/tau))),
then sampled, given Gaussian noise, normalised by the earth field and clipped at the range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter, lfilter_zi
from scipy.spatial.transform import Rotation

from drivers.samples import PulseEvent, PulseSchedule, rise_mean_factor
from tracker.coil_model import CoilSet

EARTH_GLOBAL_T = 48.9e-6 * np.array([np.cos(np.radians(67.3)), 0.0, -np.sin(np.radians(67.3))])


@dataclass
class SyntheticRecording:
    index: np.ndarray  # (n,)
    gyr_radps: np.ndarray  # (n, 3)
    mag_norm: np.ndarray  # (n, 3)
    events: list[PulseEvent]
    R_source_sensor: Rotation  # (n,) the true orientation at each sample


def static_sensor_recording(
    q_source_m: np.ndarray,
    R_source_sensor: Rotation,
    coils: CoilSet,
    n_cycles: int = 1,
    schedule: PulseSchedule | None = None,
    start_index: int = 60,
    mag_noise_T: float = 0.0,
    gyr_noise_radps: float = 0.0,
    lag_tau_s: float = 1.0 / (2 * np.pi * 10.0),
    rise_tau_s: float = 0.5e-3,
    omega_sensor_radps: np.ndarray | None = None,
    earth_source_T: np.ndarray = EARTH_GLOBAL_T,
    earth_norm_T: float = 48.9e-6,
    saturation_norm: float = 1.53,
    rng: np.random.Generator | None = None,
    oversample: int = 160,
    tail_s: float = 0.4,
) -> SyntheticRecording:
    """A sensor at fixed ``q_source_m`` (optionally turning at ``omega_sensor_radps`` in its own frame)
    while the coils fire ``n_cycles`` cycles; samples from ``start_index - 0.2 s`` to ``tail_s`` after."""
    sched = schedule or PulseSchedule()
    rate = sched.rate_hz
    rng = rng if rng is not None else np.random.default_rng(0)
    first = start_index - int(0.2 * rate)
    last = start_index + n_cycles * sched.period_samples + int(tail_s * rate)
    idx = np.arange(first, last + 1)
    h = 1.0 / (rate * oversample)
    t_fine = np.arange(first * oversample, last * oversample + 1) * h
    omega = np.zeros(3) if omega_sensor_radps is None else np.asarray(omega_sensor_radps, dtype=float)
    rot_fine = R_source_sensor * Rotation.from_rotvec(np.outer(t_fine - t_fine[0], omega))
    cur = sched.currents_at(start_index, t_fine, rise_tau_s=rise_tau_s, n_cycles=n_cycles)
    s = coils.field_matrix_T(np.asarray(q_source_m, dtype=float), (1.0, 1.0, 1.0))  # per ampere
    b_source = earth_source_T + cur @ s.T  # (n_fine, 3)
    x = rot_fine.inv().apply(b_source)  # sensor frame
    if lag_tau_s > 0:
        e = np.exp(-h / lag_tau_s)
        c1 = 1.0 - e
        c2 = 1.0 - lag_tau_s / h * (1.0 - e)
        # y_j = e y_(j-1) + c2 x_j + (c1 - c2) x_(j-1), started in steady state on x_0
        b_coef, a_coef = [c2, c1 - c2], [1.0, -e]
        zi = lfilter_zi(b_coef, a_coef)[:, None] * x[0]
        y, _ = lfilter(b_coef, a_coef, x, axis=0, zi=zi)
    else:
        y = x
    mag_T = y[::oversample] + rng.normal(scale=mag_noise_T, size=(len(idx), 3)) if mag_noise_T > 0 else y[
        ::oversample
    ]
    mag_norm = np.clip(mag_T / earth_norm_T, -saturation_norm, saturation_norm)
    gyr = np.broadcast_to(omega, (len(idx), 3)).copy()
    if gyr_noise_radps > 0:
        gyr += rng.normal(scale=gyr_noise_radps, size=gyr.shape)
    events = []
    for c in range(n_cycles):
        for slot, coil in enumerate(sched.order):
            st = sched.pulse_start(start_index, c, slot)
            # the board reports the mean current over the on-time (COIL_PROTOCOL.md, PULSE_ENDED)
            mean_a = sched.current_a[coil] * rise_mean_factor(sched.pulse_s, rise_tau_s)
            events.append(PulseEvent(coil, c, slot, st, st + sched.pulse_samples, sched.pulse_s, mean_a))
    return SyntheticRecording(idx, gyr, mag_norm, events, rot_fine[::oversample])
