"""A segment that hangs from the source's body by one joint: its position from two orientations.

The thigh hangs from the hip, and the hip is fixed in the pelvis that carries the source; a rigid
trunk turns about the lumbosacral joint. Then the sensor's position relative to the coil centre is

    p = R_GM h + R_GS d

with h the joint in the source's frame and d the sensor in its own frame (m), both constant: given
the two orientations, the position follows without integrating anything. Neither vector is known
(the mounting), so both are fitted, by least squares over the filter's own corrected positions
(one per applied pulse cycle, after its pulses: what the magnetic measurements put there), with
exponential forgetting so that a sensor that slips is followed. Where the model does not hold (an
arm whose shoulder rides on a trunk that turns while walking, a hand on a bench) the fit's residual
says so, and the measurement is not made (PipelineOptions.joint).

The fit is linear: each observation gives three rows [R_GM R_GS] (3 x 6) x = p. Motion that excites
only some directions (a hip that only flexes) leaves the rest undetermined; the minimum-norm solution
(a pseudo-inverse with a relative cut-off) predicts the positions of that motion all the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tracker.fusion.filter import N_CORE, P_IDX, TH_IDX
from tracker.fusion.options import check_positive

_RCOND = 1e-6  # eigenvalues of the normal matrix below this fraction of the largest are taken as zero
# (singular values of the stacked rows below 1e-3 of the largest: the square root)
# Directions the motion must have excited before the model is used: a still sensor excites three
# (any h and d that add up to its one position fit it exactly, and say nothing of the next), one
# that turns about a single axis relative to the source five (the flexing hip, the abducting arm).
_MIN_RANK = 5


@dataclass(frozen=True)
class JointOptions:
    """The joint model and its position measurement (PipelineOptions.joint).

    min_cycles: cycles fitted before the measurement is made (15, 9 s: after 10, a hand's first
    movements on the bench passed for a joint in two runs of ten, and pulled the filter's orientation
    0.4 deg off). max_residual_m: the fit's RMS residual per axis above which the model is taken not
    to hold (the filter's own corrected positions scatter by 3-5 mm on the paper profile).
    noise_m: the measurement's noise per axis of G, m, on top of that residual (the orientations'
    errors times |h| and |d|, the fit's own). every_samples: made on every this many samples (the
    index a multiple of it). memory_cycles: the forgetting's time constant, in cycles (0.6 s each)."""

    min_cycles: int = 15
    max_residual_m: float = 0.008
    noise_m: float = 0.01
    every_samples: int = 12
    memory_cycles: float = 200.0

    def validate(self) -> None:
        check_positive("joint", self, ("max_residual_m", "noise_m", "memory_cycles"),
                       ("min_cycles", "every_samples"))


@dataclass(frozen=True, slots=True)
class JointGeometry:
    """The fitted model at some moment: h (source frame) and d (sensor frame), m, and the noise per
    axis of a position predicted from it, m."""

    h_m: tuple[float, float, float]
    d_m: tuple[float, float, float]
    std_m: float


class JointFit:
    """The running least-squares fit of h and d (normal equations with forgetting)."""

    def __init__(self, options: JointOptions) -> None:
        self.options = options
        self._keep = 1.0 - 1.0 / options.memory_cycles
        self._ata = np.zeros((6, 6))
        self._atb = np.zeros(6)
        self._btb = 0.0
        self._rows = 0.0  # the forgotten count of observations
        self.cycles = 0
        self.residual_m = math.inf  # RMS per axis over the fit
        self.rank = 0  # directions of (h, d) the motion so far has excited
        self.geometry: JointGeometry | None = None  # None while too few cycles or the model fails

    def add(self, R_global_source: np.ndarray, R_global_sensor: np.ndarray, p_coil_m: np.ndarray) -> None:
        """One corrected position (relative to the coil centre, in G) and the two orientations then."""
        A = np.concatenate([R_global_source, R_global_sensor], axis=1)  # (3, 6)
        p = np.asarray(p_coil_m, dtype=float)
        if not (np.isfinite(A).all() and np.isfinite(p).all()):
            return
        k = self._keep
        self._ata = k * self._ata + A.T @ A
        self._atb = k * self._atb + A.T @ p
        self._btb = k * self._btb + float(p @ p)
        self._rows = k * self._rows + 3.0
        self.cycles += 1
        self.geometry = self._solve()

    def _solve(self) -> JointGeometry | None:
        o = self.options
        x = np.linalg.pinv(self._ata, rcond=_RCOND, hermitian=True) @ self._atb
        eig = np.linalg.eigvalsh(self._ata)
        self.rank = int(np.count_nonzero(eig > _RCOND * eig[-1]))
        # sum |A x - b|^2 = b'b - 2 x'A'b + x'A'A x, over the (forgotten) rows
        sq = self._btb - 2.0 * float(x @ self._atb) + float(x @ self._ata @ x)
        self.residual_m = math.sqrt(max(sq, 0.0) / self._rows)
        if self.cycles < o.min_cycles or self.rank < _MIN_RANK or not (self.residual_m <= o.max_residual_m):
            return None
        return JointGeometry(tuple(x[:3].tolist()), tuple(x[3:].tolist()), o.noise_m + self.residual_m)


def joint_measurement(position_m, R_global_sensor: np.ndarray, R_global_source: np.ndarray,
                      geometry: JointGeometry, lever_source_m) -> tuple[np.ndarray, np.ndarray]:
    """(z, H_core) of the joint model for a filter at ``position_m`` (the sensor relative to the
    source's MTx, G) and ``R_global_sensor``: the model's p' = R_GM (h - r) + R_GS d against the
    filter's, r the source MTx's offset from the coil centre (source frame).

    With the filter's errors p = p^ + dp and R_GS = Exp(dtheta) R^ (global), R_GS d = R^ d + dtheta
    x (R^ d), so z = p'_model(R^) - p^ = dp + [R^ d]x dtheta: H = [I, 0, [R^ d]x, 0, 0]."""
    rd = np.dot(R_global_sensor, geometry.d_m)
    model = np.dot(R_global_source, np.subtract(geometry.h_m, lever_source_m)) + rd
    H = np.zeros((3, N_CORE))
    H[:, P_IDX] = np.eye(3)
    H[:, TH_IDX] = [[0.0, -rd[2], rd[1]], [rd[2], 0.0, -rd[0]], [-rd[1], rd[0], 0.0]]
    return model - np.asarray(position_m, dtype=float), H
