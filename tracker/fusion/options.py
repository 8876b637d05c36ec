"""Settings of the fusion filter (paper Sec. II-D, II-E): every noise with its unit and meaning.

Defaults come from the MTx datasheet figures (reference/magnetic.md section 4) and from the paper's
own accuracies (Table I, Sec. IV); each line says which. All standard deviations are per axis.

The TOML table ``[filter]`` of the daemon's configuration maps onto this dataclass field by field.

Tuning note (measured on the analytic motion of tests/test_fusion_motion.py with exactly this noise, 60 s,
fixes every 600 ms): RMS 3-D position error 22 mm with these defaults against 9 mm for the fixes alone;
8 mm with no bias states and no gyroscope noise. Between fixes the inertial drift is set mostly by the
bias stabilities and the tilt uncertainty (1 deg of tilt = 0.17 m/s^2), so the filter beats the magnetic
fix only when those are small against the fix noise: tune them to the sensors, not to the datasheet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

MeasurementModel = Literal["eq18", "eq20", "eq21"]


def check_positive(prefix: str, options: object, numbers: tuple[str, ...],
                   integers: tuple[str, ...] = ()) -> None:
    """Refuse, by ``prefix.name``, a setting of ``options`` that must be a positive finite number
    (``numbers``) or a positive integer (``integers``)."""
    for name in numbers:
        v = getattr(options, name)
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise ValueError(f"{prefix}.{name} must be a positive number, got {v!r}")
    for name in integers:
        v = getattr(options, name)
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"{prefix}.{name} must be a positive integer, got {v!r}")


@dataclass(frozen=True, slots=True)
class FilterOptions:
    # --- which measurement model of the paper (Sec. II-E) ---------------------------------------------
    # eq18: position q and the magnetic orientation Psi; eq20: q and the per-IMU fused orientation Xi;
    # eq21 (the paper's implemented system): q and the R-weighted mean of Psi and Xi.
    measurement_model: MeasurementModel = "eq21"

    # --- process noise (white inputs, enter Q as density^2 * dt per step) ------------------------------
    acc_noise_density: float = 0.002  # m/s^2/sqrt(Hz): remote MTx accelerometer (datasheet, typ)
    source_acc_noise_density: float = 0.002  # m/s^2/sqrt(Hz): the source MTx's accelerometer
    gyr_noise_density: float = math.radians(0.1)  # rad/s/sqrt(Hz): remote MTx gyroscope (manual)

    # --- bias states: first-order Markov processes (Eq. 13, 14), beta = 1 / tau ----------------------
    # a_eps: bias of the measured relative acceleration a_net (global frame). It lumps both
    # accelerometers' biases and the gravity that leaks through the source's orientation error (1 deg
    # of tilt in Phi = 0.17 m/s^2), hence larger than one accelerometer's 0.02 m/s^2 (datasheet).
    acc_bias_stability: float = 0.1  # m/s^2: stationary standard deviation of a_eps
    acc_bias_tau_s: float = 10.0  # s: correlation time 1 / beta_a
    # omega_eps: bias of the remote gyroscope (sensor frame); datasheet bias stability about 1 deg/s.
    gyr_bias_stability: float = math.radians(1.0)  # rad/s: stationary standard deviation
    gyr_bias_tau_s: float = 100.0  # s: correlation time 1 / beta_omega

    # --- the magnetic 6-DOF fix and Xi: white errors (Eq. 15, 16), their variances are the R ---------
    # The paper's magnetic system alone: about 8 mm (7.2 mm in Fig. 6) and 5 deg; per axis / sqrt(3).
    mag_position_noise: float = 0.005  # m: per-axis std of the fix position q (used without a fix cov)
    mag_orientation_noise: float = math.radians(3.0)  # rad: per-axis std of Psi (rotation vector, global)
    # VQF on BROAD: about 2.4 deg total, i.e. about 1.4 deg per axis.
    xi_noise: float = math.radians(1.5)  # rad: per-axis std of the fused orientation Xi

    # --- initial covariance (standard deviations of the initial error state) -------------------------
    initial_position_std: float = 0.01  # m
    initial_velocity_std: float = 0.05  # m/s
    initial_orientation_std: float = math.radians(3.0)  # rad
    initial_acc_bias_std: float = 0.1  # m/s^2
    initial_gyr_bias_std: float = math.radians(1.0)  # rad/s

    # --- innovation gate --------------------------------------------------------------------------
    # an update whose NIS nu^T S^-1 nu lies above this quantile of the chi-square law of its own
    # degrees of freedom is rejected (0.99: 16.8 for a 6-DOF fix, 11.3 for a 3-vector). None: off,
    # as in the paper. (A single threshold, gate_chi2 until 2026-12-24, gated every kind of update
    # as if it had the fix's 6 degrees of freedom.)
    gate_probability: float | None = None

    # --- storage for a Rauch-Tung-Striebel smoother (issue 7) --------------------------------------
    store_history: bool = False  # keep per step: transition A, nominal and P before and after update
    # bounded ring: 60 s at 120 Hz, about 5 kB per step (the 15 core states; tracemalloc, 2026-12-24)
    history_max_steps: int = 7200

    def validate(self) -> None:
        """Refuse nonsense with the field's name: every noise finite and positive, model known."""
        if self.measurement_model not in ("eq18", "eq20", "eq21"):
            raise ValueError(
                f"filter options: measurement_model must be eq18, eq20 or eq21, "
                f"got {self.measurement_model!r}"
            )
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("measurement_model", "store_history", "gate_probability", "history_max_steps"):
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"filter options: {f.name} must be a positive number, got {value!r}")
        p = self.gate_probability
        if p is not None and not (isinstance(p, (int, float)) and 0.0 < p < 1.0):
            raise ValueError(f"filter options: gate_probability must lie in (0, 1) or be None, got {p!r}")
        if not (isinstance(self.history_max_steps, int) and self.history_max_steps >= 1):
            raise ValueError(
                f"filter options: history_max_steps must be >= 1, got {self.history_max_steps!r}"
            )

    @property
    def uses_xi(self) -> bool:
        """Eq. 19: the models comparing with Xi carry its error as three more states."""
        return self.measurement_model in ("eq20", "eq21")

    @property
    def n_states(self) -> int:
        return 24 if self.uses_xi else 21
