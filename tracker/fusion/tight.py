"""Tightly coupled magnetic measurement: one coil pulse's field vector as its own filter update.

Why: the paper's 6-DOF fix treats three pulses 200 ms apart as simultaneous, which costs about
2 |v_rel| dt_pulse of position (magnetic.md section 3), and its position and orientation errors are
strongly correlated (section 2). Each pulse's field vector, applied at its own sample with the
filter's orientation, removes both: no motion within the measurement, and the gyroscope-carried
orientation makes the position about three times better determined. The hemisphere follows from the
state: the model is linearised at the predicted position, never solved from scratch.

Geometry (the pipeline's): the filter's position state is p' = p_sensor - p_source_imu in G. The coil
centre is at p_source_imu - R_GM r_lever, so the sensor relative to the coil centre is
    p = p' + R_GM r_lever        (G),     s = R_GM^T p = R_GM^T p' + r_lever   (source frame),
with R_GM the source orientation (source-to-global) and r_lever = source_imu_offset_m (source frame).
Measurement of coil k carrying current I_k (tesla, sensor frame, at the pulse's sample):
    z_k = R_GS^T R_GM B_k(s)
on the CoilSet's model (finite loops by default, per-coil gain and axis). R_GS is the filter's
orientation, with error dtheta in G: R_true = Exp(dtheta) R_GS.

Jacobian w.r.t. the core error state (dp, dv, dtheta, db_a, db_w), with w = R_GM B_k(s) (the field in
G) and J = dB_k/ds (CoilSet.field_and_jacobian_T):
    position:     s_true = s + R_GM^T dp                ->  dz/dp     = R_GS^T R_GM J R_GM^T
    orientation:  R_true^T = R_GS^T Exp(-dtheta) ~ R_GS^T (I - [dtheta x]),
                  -[dtheta x] w = [w x] dtheta           ->  dz/dtheta = R_GS^T [w x]
    v, b_a, b_w:  do not enter z                        ->  0
Source orientation error phi (R_GM,true = Exp(phi) R_GM), not a filter state, so it enters as noise.
p' is the filter's (measured by the two IMUs, not by R_GM), so only the coil centre's offset turns:
    s_true = R_GM^T Exp(-phi) (p' + Exp(phi) R_GM r) = R_GM^T Exp(-phi) p' + r ~ s + R_GM^T [p' x] phi
    z_true = R_GS^T Exp(phi) R_GM B(s_true) ~ z + R_GS^T (phi x w) + R_GS^T R_GM J R_GM^T [p' x] phi
                                                        ->  H_phi = R_GS^T (R_GM J R_GM^T [p' x] - [w x])
and R = cov(field) + H_phi (sigma_phi^2 I) H_phi^T + (relative_field_std |z|)^2 I.
Treating phi as white from pulse to pulse is an approximation (a source orientation error is slow, and
correlated with the gravity it leaks into a_net); it keeps the filter honest about the part of the
field's direction the source's orientation decides, which is what matters at one pulse.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from tracker.coil_model import CoilSet
from tracker.fusion.filter import (
    N_CORE,
    P_IDX,
    TH_IDX,
    V_IDX,
    FilterInputError,
    FusionFilter,
    NominalState,
    UpdateResult,
)
from tracker.fusion.gating import nis
from tracker.magnetic.demodulation import PulseField
from tracker.magnetic.options import MagneticOptions
from tracker.so3 import skew


@dataclass(frozen=True, slots=True)
class TightOptions:
    """Noise the per-pulse model adds on top of the demodulator's field covariance."""

    # Per-axis std of the source orientation error (rad, global rotation vector): VQF's ~1-2 deg.
    source_orientation_std_rad: float = math.radians(1.0)
    # Per-axis std of the model error as a fraction of |B| (coil gain and current calibration); 0: off.
    relative_field_std: float = 0.0

    def validate(self) -> None:
        for name in ("source_orientation_std_rad", "relative_field_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"tight options: {name} must be a non-negative number, got {value!r}")


class FieldModel(NamedTuple):
    """The predicted field of one coil and its Jacobians (all sensor frame, tesla)."""

    z_T: np.ndarray  # (3,) predicted field
    H_position: np.ndarray  # (3, 3) dz / dp'  (T / m)
    H_orientation: np.ndarray  # (3, 3) dz / dtheta, sensor orientation error (T / rad)
    H_source: np.ndarray  # (3, 3) dz / dphi, source orientation error (T / rad)


class PulseMeasurement(NamedTuple):
    """What FusionFilter.update_linear needs: innovation = field - predicted_T, H_core, R_T2."""

    predicted_T: np.ndarray  # (3,)
    H_core: np.ndarray  # (3, 15)
    R_T2: np.ndarray  # (3, 3)


def field_model(
    position_m: np.ndarray,
    R_global_sensor: np.ndarray,
    R_global_source: np.ndarray,
    r_lever_source_m: np.ndarray,
    coils: CoilSet,
    coil: int,
    current_a: float,
) -> FieldModel:
    """z = R_GS^T R_GM B_coil(R_GM^T p' + r_lever) and its Jacobians (module notes).

    position_m is the filter's p' (sensor minus source IMU, G). Raises FilterInputError when the
    prediction is not finite (the sensor at the coil's wire or centre).
    """
    p = np.asarray(position_m, dtype=float)
    R_gs = np.asarray(R_global_sensor, dtype=float)
    R_gm = np.asarray(R_global_source, dtype=float)
    r = np.asarray(r_lever_source_m, dtype=float)
    s = R_gm.T @ p + r
    b, J = coils.field_and_jacobian_T(s, coil, current_a)  # one loop evaluation for both
    # one sum instead of two isfinite scans: any inf or nan makes it non-finite (a finite field and
    # gradient are far below the float range, so the sum cannot overflow)
    if not math.isfinite(float(b.sum()) + float(J.sum())):
        raise FilterInputError(
            f"tight model: coil {coil} field not finite at s = {s.tolist()} m (source frame)"
        )
    R_sg = R_gs.T
    w = R_gm @ b
    H_p = R_sg @ (R_gm @ J @ R_gm.T)  # R_GS^T J_G, J_G = dB/dp in G
    H_th = R_sg @ skew(w)
    H_phi = H_p @ skew(p) - H_th  # R_GS^T (J_G [p' x] - [w x]), without forming J_G [p' x]
    return FieldModel(R_sg @ w, H_p, H_th, H_phi)


def pulse_current_a(field: PulseField, magnetic: MagneticOptions) -> float:
    """The current coil ``field.coil`` ran at: the board's measured one when reported (> 0) and
    ``magnetic.use_measured_current``, else the configured nominal current (the solver's rule)."""
    if magnetic.use_measured_current and field.current_a > 0:
        return float(field.current_a)
    return float(magnetic.nominal_current_a[field.coil])


def pulse_measurement(
    field: PulseField,
    nominal: NominalState,
    R_global_source,
    r_lever_source_m,
    coils: CoilSet,
    current_a: float,
    options: TightOptions | None = None,
) -> PulseMeasurement:
    """Predicted field, H_core (3 x 15) and R (3 x 3) of one pulse, linearised at ``nominal``.

    ``nominal`` is the filter's state at sample ``field.index`` (the pulse's middle), ``R_global_source``
    the source orientation R_GM there (3x3), ``current_a`` the coil's current (see pulse_current_a).
    Refuses (FilterInputError, naming what) an unusable or non-finite pulse and a bad current.
    """
    opts = options or TightOptions()
    opts.validate()
    where = f"pulse coil {field.coil} cycle {field.cycle} index {field.index}"
    if not field.ok:
        raise FilterInputError(f"tight model: {where} is not usable (flags {field.flags!r})")
    cov = np.asarray(field.cov_T2, dtype=float)
    if cov.shape != (3, 3) or not np.isfinite(cov).all():
        raise FilterInputError(f"tight model: {where} has no finite 3x3 field covariance")
    if not (math.isfinite(current_a) and current_a > 0):
        raise FilterInputError(f"tight model: {where}: current must be positive, got {current_a!r}")
    R_gm = np.asarray(R_global_source, dtype=float)
    if R_gm.shape != (3, 3) or not np.isfinite(R_gm).all():
        raise FilterInputError(f"tight model: {where}: R_global_source must be a finite 3x3 matrix")
    model = field_model(
        nominal.position_m,
        nominal.R_global_sensor,
        R_gm,
        np.asarray(r_lever_source_m, float),
        coils,
        field.coil,
        current_a,
    )
    H = np.zeros((3, N_CORE))
    H[:, P_IDX] = model.H_position
    H[:, TH_IDX] = model.H_orientation
    R = cov + cov.T
    R *= 0.5
    if opts.source_orientation_std_rad > 0:
        R += opts.source_orientation_std_rad**2 * (model.H_source @ model.H_source.T)
    if opts.relative_field_std > 0:
        z = model.z_T
        R.flat[::4] += (opts.relative_field_std * math.sqrt(float(z @ z))) ** 2  # the diagonal
    R_sym = R + R.T
    R_sym *= 0.5
    return PulseMeasurement(model.z_T, H, R_sym)


def apply_pulse(
    filt: FusionFilter,
    field: PulseField,
    R_global_source,
    r_lever_source_m,
    coils: CoilSet,
    current_a: float,
    options: TightOptions | None = None,
    gate_chi2: float | None = None,
    noise_scale: float = 1.0,
    hold_velocity: bool = False,
) -> UpdateResult:
    """Update ``filt`` (a FusionFilter at sample ``field.index``) with one pulse's field.

    gate_chi2: reject (without touching the filter) when the innovation's NIS exceeds it, e.g.
    gating.chi2_gate(3) = 11.34; the filter's own options.gate_probability applies as well.
    noise_scale: the pulse's R times this (a down-weighted pulse of a cycle that failed the gate).
    hold_velocity: the pulse corrects all but the velocity (FusionFilter.update_linear's hold).
    """
    m = pulse_measurement(field, filt.nominal, R_global_source, r_lever_source_m, coils, current_a, options)
    if noise_scale != 1.0:
        m = m._replace(R_T2=m.R_T2 * noise_scale)
    nu = np.asarray(field.field_T, dtype=float) - m.predicted_T
    if gate_chi2 is not None:
        P = filt.core_covariance
        value = nis(nu, m.H_core @ P @ m.H_core.T + m.R_T2)
        if value > gate_chi2:
            return UpdateResult(False, value, 3, f"chi-square gate: NIS {value:.3g} > {gate_chi2:g}")
    return filt.update_linear(nu, m.H_core, m.R_T2, hold=V_IDX if hold_velocity else None)
