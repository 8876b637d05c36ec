"""Calibration of the coils' gains and axis directions from a bench recording with known geometry.

As EM trackers are calibrated on a grid: the sensor is put at many known poses (q_source_m,
R_source_sensor) around the source, each cycle's field matrix M_i is measured, and the coil
parameters minimise sum_i || W (M_i - R_i^T S(q_i; gain, axes) diag(I_i)) ||^2 (scipy least_squares).

Parameters (9): per coil a gain g_k and a tilt of its axis, axis_k = Exp(a_k u_k + b_k v_k) e0_k with
(u_k, v_k) an orthonormal pair perpendicular to the nominal axis e0_k (two angles: the axis is a unit
vector). The sensor orientations R_i are taken as known (the reference system's), so the coil axes
are found in absolute terms; a common rotation of all three axes is observable here, unlike in a
self-calibration.

The result is a small JSON file (``save`` / ``load``) named by MagneticOptions.calibration_file.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from tracker.coil_model import CoilSet
from tracker.magnetic.options import MagneticOptions


@dataclass(frozen=True)
class BenchPose:
    """One cycle of the bench test: the measured field matrix and the known geometry."""

    m_sensor_T: np.ndarray  # (3, 3) column k = coil k's field at the sensor, sensor frame
    q_source_m: np.ndarray  # (3,)
    R_source_sensor: Rotation
    current_a: tuple[float, float, float] = (1.5, 1.5, 1.5)


@dataclass(frozen=True)
class CoilCalibration:
    gain: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) column k = unit axis of coil k, source frame
    residual_rms_T: float = float("nan")
    n_poses: int = 0
    param_std: np.ndarray | None = None  # (9,) 1-sigma of (g0, a0, b0, g1, a1, b1, g2, a2, b2)

    def coil_set(self, turns: int = 50, radius_m: float = 0.0275, model: str = "loop") -> CoilSet:
        return CoilSet(turns, radius_m, self.gain, self.axes, model)  # type: ignore[arg-type]

    def save(self, path: str | Path) -> None:
        doc = {
            "format": "tracker coil calibration v1",
            "gain": [float(g) for g in self.gain],
            "axes_columns": self.axes.T.tolist(),
            "residual_rms_T": self.residual_rms_T,
            "n_poses": self.n_poses,
        }
        Path(path).write_text(json.dumps(doc, indent=2) + "\n")

    @staticmethod
    def load(path: str | Path) -> CoilCalibration:
        p = Path(path)
        try:
            doc = json.loads(p.read_text())
            gain = np.asarray(doc["gain"], dtype=float)
            axes = np.asarray(doc["axes_columns"], dtype=float).T
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"coil calibration {p}: cannot read it ({exc})") from exc
        if gain.shape != (3,) or axes.shape != (3, 3) or not (np.all(np.isfinite(gain)) and np.all(
                np.isfinite(axes))):
            raise ValueError(f"coil calibration {p}: need 3 gains and 3 axis vectors of 3 finite numbers")
        if np.any(np.abs(gain - 1.0) > 0.5):
            raise ValueError(f"coil calibration {p}: gains {gain} are implausible (more than 50 % off)")
        rms = float(doc.get("residual_rms_T", "nan"))
        return CoilCalibration(gain, axes / np.linalg.norm(axes, axis=0), rms, int(doc.get("n_poses", 0)))


def coil_set_from_options(options: MagneticOptions) -> CoilSet:
    """The CoilSet the solver should use: nominal, or calibrated when options name a file."""
    if options.calibration_file is None:
        return CoilSet(options.coil_turns, options.coil_radius_m, model=options.coil_model)
    cal = CoilCalibration.load(options.calibration_file)
    return cal.coil_set(options.coil_turns, options.coil_radius_m, options.coil_model)


def _perp_basis(e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.eye(3)[int(np.argmin(np.abs(e)))]
    u = np.cross(e, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(e, u)


def calibrate(
    poses: Sequence[BenchPose],
    nominal: CoilSet | None = None,
    noise_T: float = 50e-9,
) -> CoilCalibration:
    """Gains and axes of the coils from bench poses (at least 3; a few dozen spread around the source)."""
    base = nominal or CoilSet()
    good = [p for p in poses if np.all(np.isfinite(p.m_sensor_T)) and np.all(np.isfinite(p.q_source_m))]
    if len(good) < 3:
        raise ValueError(f"coil calibration needs at least 3 finite bench poses, got {len(good)}")
    e0 = base.axes.copy()
    perp = [_perp_basis(e0[:, k]) for k in range(3)]
    q = np.array([p.q_source_m for p in good])
    rt = np.array([p.R_source_sensor.inv().as_matrix() for p in good])  # R^T per pose
    cur = np.array([p.current_a for p in good], dtype=float)
    meas = np.array([p.m_sensor_T for p in good])

    def coils_of(x):
        axes = np.empty((3, 3))
        for k in range(3):
            u, v = perp[k]
            axes[:, k] = Rotation.from_rotvec(x[3 * k + 1] * u + x[3 * k + 2] * v).apply(e0[:, k])
        return CoilSet(base.turns, base.radius_m, x[0::3], axes, base.model)

    def residual(x):
        s = coils_of(x).field_matrix_T(q, cur)  # (n, 3, 3)
        return ((rt @ s - meas) / noise_T).ravel()

    x0 = np.zeros(9)
    x0[0::3] = base.gain
    res = least_squares(residual, x0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
    coils = coils_of(res.x)
    rms = float(np.sqrt(np.mean((res.fun * noise_T) ** 2)))
    try:
        std = np.sqrt(np.diag(np.linalg.inv(res.jac.T @ res.jac)))
    except np.linalg.LinAlgError:
        std = None
    return CoilCalibration(coils.gain, coils.axes, rms, len(good), std)
