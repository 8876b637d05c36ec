"""Rejecting what does not fit: chi-square gates, a magnetic-disturbance monitor, an earth-field check.

Why: a fix or pulse distorted by metal near the sensor or the source is not noise the filter knows of;
taking it bends the state. The joint chi-square test of the innovation (nu^T S^-1 nu against the 99 %
quantile for its degrees of freedom, magnetic.md section 5) rejects single outliers; a run of them
means a disturbance, which the pose quality must show (PoseFlags.MAGNETIC_DISTURBANCE) while the
filter keeps predicting. (The compass is checked apart from this, by each MTx's VQF on its pulse-off
samples: OrientationEstimator.compass_disturbed, PoseFlags.COMPASS_DISTURBED.)

Frames: global G is X north, Y west, Z up; R_GS maps sensor-frame vectors into G.
"""

from __future__ import annotations

import math
from collections import deque
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

DEFAULT_GATE_PROBABILITY = 0.99


@lru_cache(maxsize=64)
def chi2_gate(dof: int, probability: float = DEFAULT_GATE_PROBABILITY) -> float:
    """The NIS threshold for ``dof`` degrees of freedom: chi2.ppf(probability, dof).

    99 %: 6.63 (1 dof), 11.34 (3), 16.81 (6). A consistent filter rejects 1 - probability of its
    good updates.
    """
    if not (isinstance(dof, int) and dof >= 1):
        raise ValueError(f"chi2_gate: dof must be a positive integer, got {dof!r}")
    if not (0.0 < probability < 1.0):
        raise ValueError(f"chi2_gate: probability must be in (0, 1), got {probability!r}")
    return float(chi2.ppf(probability, dof))


def nis(innovation, S) -> float:
    """Normalised innovation squared nu^T S^-1 nu, via the Cholesky factor of S (|L^-1 nu|^2).

    Raises ValueError if the shapes disagree or S is not positive definite.
    """
    nu = np.asarray(innovation, dtype=float).reshape(-1)
    S_a = np.asarray(S, dtype=float)
    if S_a.shape != (nu.size, nu.size):
        raise ValueError(f"nis: S must be {nu.size}x{nu.size} for a {nu.size}-vector, got {S_a.shape}")
    if not (np.isfinite(nu).all() and np.isfinite(S_a).all()):
        raise ValueError("nis: innovation or S not finite")
    try:
        L = np.linalg.cholesky(0.5 * (S_a + S_a.T))
    except np.linalg.LinAlgError:
        raise ValueError("nis: S is not positive definite") from None
    y = np.linalg.solve(L, nu)
    return float(y @ y)


def joint_gate_excess(
    nis_values,
    dofs,
    probability: float = DEFAULT_GATE_PROBABILITY,
    per_update_probability: float | None = 0.999,
) -> float:
    """How far a group of sequential updates (e.g. one cycle's three pulses) is from passing as a whole:
    the largest ratio of a test's statistic to its threshold, so the group passes when it is at most 1
    (inf for a NIS that is not finite and non-negative). A soft gate scales a rejected group's noise by
    it; taking the largest keeps that scale above 1 for a group the per-update test alone rejects.

    Why: one pulse's 3-vector can partly be explained by a position or orientation error, so a field
    distorted by metal passes a per-pulse gate now and then, and one such pulse bends the state. The
    stacked measurement cannot hide so easily. Its joint NIS needs no stacking: applied sequentially
    to a consistent filter, the innovations are independent (the prediction-error decomposition), so
    sum(nis_i) is chi-square with sum(dof_i) degrees of freedom. The tests: the sum against
    chi2_gate(sum dofs, probability) and, against one gross outlier diluted by good ones, every nis_i
    against chi2_gate(dof_i, per_update_probability) (None: no per-update test). False alarms of a
    consistent filter: about 1 % + n x 0.1 %.
    """
    values = [float(v) for v in nis_values]
    dof_list = [int(d) for d in dofs]
    if len(values) != len(dof_list) or not values:
        raise ValueError(f"joint_gate: need one dof per NIS value, got {len(values)} and {len(dof_list)}")
    if not all(math.isfinite(v) and v >= 0 for v in values):
        return math.inf
    excess = sum(values) / chi2_gate(sum(dof_list), probability)
    if per_update_probability is not None:
        excess = max(excess, *(v / chi2_gate(d, per_update_probability)
                               for v, d in zip(values, dof_list, strict=True)))
    return excess


def joint_gate(
    nis_values,
    dofs,
    probability: float = DEFAULT_GATE_PROBABILITY,
    per_update_probability: float | None = 0.999,
) -> bool:
    """Whether a group of sequential updates passes as a whole (:func:`joint_gate_excess` at most 1)."""
    return joint_gate_excess(nis_values, dofs, probability, per_update_probability) <= 1.0


class DisturbanceMonitor:
    """Raises a "magnetic disturbance" flag on ``reject_count`` rejections among the last ``window``
    updates; clears it after ``clear_after`` consecutive accepted updates.

    One gate rejection in a hundred is what a 99 % gate does to clean data; several close together are
    not chance (3 or more rejections among 15 cycles: P = 4.2e-4 for a consistent filter; the flag,
    raised by the rejection that completes such a window, comes up 7.9e-5 times per cycle, a false alarm
    every 2.1 hours at 1.67 Hz: 2e6 cycles of a simulated 1 % gate). The window is 15 cycles (9 s) and
    not 5 because metal passed by a moving arm distorts one cycle per pass, and a filter that keeps
    tracking through it (soft gating) sees those rejections a few cycles apart, not in a row (arm
    abduction past a steel ball: one every 5-6 cycles). The flag is raised only by a rejection, so the
    old rejections still inside the window cannot re-raise it after it cleared.
    """

    def __init__(self, reject_count: int = 3, window: int = 15, clear_after: int = 3) -> None:
        for name, value in (("reject_count", reject_count), ("window", window), ("clear_after", clear_after)):
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"DisturbanceMonitor: {name} must be a positive integer, got {value!r}")
        if reject_count > window:
            raise ValueError(f"DisturbanceMonitor: reject_count {reject_count} exceeds window {window}")
        self.reject_count, self.window, self.clear_after = reject_count, window, clear_after
        self._recent: deque[bool] = deque(maxlen=window)  # True = rejected
        self._run_accepted = 0
        self.disturbed = False
        self.accepted = 0  # updates accepted in total
        self.rejected = 0  # updates rejected in total
        self.raised = 0  # times the flag went up
        self.rejected_while_disturbed = 0

    def record(self, accepted: bool) -> bool:
        """Count one update's outcome; returns whether the disturbance flag is up afterwards."""
        accepted = bool(accepted)
        self._recent.append(not accepted)
        if accepted:
            self.accepted += 1
            self._run_accepted += 1
            if self.disturbed and self._run_accepted >= self.clear_after:
                self.disturbed = False
        else:
            self.rejected += 1
            self._run_accepted = 0
            if self.disturbed:
                self.rejected_while_disturbed += 1
            elif sum(self._recent) >= self.reject_count:
                self.disturbed = True
                self.raised += 1
        return self.disturbed

    def reset(self) -> None:
        """Forget the recent history (e.g. when the segment's filter restarts); totals are kept."""
        self._recent.clear()
        self._run_accepted = 0
        self.disturbed = False
