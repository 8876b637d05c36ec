"""Adaptive actuation: fire a pulse cycle only when the position has become uncertain enough.

Why: the coils draw most of the body-worn system's power (3 x 1.5 A pulses per cycle). Schepers,
Roetenberg and Veltink (2010) fired the source only when the filter's predicted position uncertainty
exceeded a threshold and saved energy at a cost of accuracy (33 mm in their trials); the threshold is
the user's trade of battery life against accuracy.

The uncertainty measure is sqrt of the largest eigenvalue of the 3x3 position covariance (m): the
1-sigma error along the worst direction, so one badly observed axis is enough to fire
(``measure="max_eig"``, default). ``measure="trace"`` uses sqrt(trace), the RMS 3-D error. The caller
passes the covariance at the decision instant (e.g. the filter's now, or predicted to the cycle's
middle); min/max intervals bound the silence both ways (max None: no upper bound).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

Measure = Literal["max_eig", "trace"]


def position_sigma_m(position_covariance, measure: Measure = "max_eig") -> float:
    """The uncertainty the policy compares with its threshold (module notes), metres."""
    P = np.asarray(position_covariance, dtype=float)
    if P.shape != (3, 3) or not np.isfinite(P).all():
        raise ValueError(f"actuation: position_covariance must be a finite 3x3 matrix, got shape {P.shape}")
    if np.abs(P - P.T).max() > 1e-9 * max(1.0, float(np.abs(P).max())):
        raise ValueError("actuation: position_covariance is not symmetric")
    if measure == "max_eig":
        value = float(np.linalg.eigvalsh(0.5 * (P + P.T))[-1])
    elif measure == "trace":
        value = float(np.trace(P))
    else:
        raise ValueError(f"actuation: measure must be 'max_eig' or 'trace', got {measure!r}")
    return math.sqrt(max(value, 0.0))


class AdaptiveActuation:
    """Decides per pulse cycle whether the coils fire; counts fired and skipped cycles.

    Rules, in order, for cycle c (cycle numbers must increase): the first cycle asked fires (there is
    no fix yet); fewer than ``min_interval_cycles`` since the last fired cycle: skip; at least
    ``max_interval_cycles``: fire; otherwise fire iff position_sigma_m(P) > threshold_m.
    """

    def __init__(
        self,
        threshold_m: float,
        min_interval_cycles: int = 1,
        max_interval_cycles: int | None = None,
        measure: Measure = "max_eig",
    ) -> None:
        if not (isinstance(threshold_m, (int, float)) and math.isfinite(threshold_m) and threshold_m >= 0):
            raise ValueError(
                f"AdaptiveActuation: threshold_m must be a non-negative number, got {threshold_m!r}"
            )
        if not (isinstance(min_interval_cycles, int) and min_interval_cycles >= 1):
            raise ValueError(
                "AdaptiveActuation: min_interval_cycles must be a positive integer, "
                f"got {min_interval_cycles!r}"
            )
        if max_interval_cycles is not None and not (
            isinstance(max_interval_cycles, int) and max_interval_cycles >= min_interval_cycles
        ):
            raise ValueError(
                f"AdaptiveActuation: max_interval_cycles must be an integer >= min_interval_cycles "
                f"({min_interval_cycles}) or None, got {max_interval_cycles!r}"
            )
        if measure not in ("max_eig", "trace"):
            raise ValueError(f"AdaptiveActuation: measure must be 'max_eig' or 'trace', got {measure!r}")
        self.threshold_m = float(threshold_m)
        self.min_interval_cycles = min_interval_cycles
        self.max_interval_cycles = max_interval_cycles
        self.measure: Measure = measure
        self.fired = 0
        self.skipped = 0
        self.last_fired_cycle: int | None = None
        self._last_cycle: int | None = None
        self.last_sigma_m = float("nan")

    def should_fire(self, cycle: int, position_covariance) -> bool:
        """Whether cycle ``cycle`` fires, given the 3x3 position covariance (m^2) at the decision."""
        if not isinstance(cycle, (int, np.integer)):
            raise ValueError(f"AdaptiveActuation: cycle must be an integer, got {cycle!r}")
        cycle = int(cycle)
        if self._last_cycle is not None and cycle <= self._last_cycle:
            raise ValueError(f"AdaptiveActuation: cycle {cycle} does not follow cycle {self._last_cycle}")
        sigma = position_sigma_m(position_covariance, self.measure)
        self._last_cycle = cycle
        self.last_sigma_m = sigma
        if self.last_fired_cycle is None:
            fire = True
        else:
            since = cycle - self.last_fired_cycle
            if since < self.min_interval_cycles:
                fire = False
            elif self.max_interval_cycles is not None and since >= self.max_interval_cycles:
                fire = True
            else:
                fire = sigma > self.threshold_m
        if fire:
            self.fired += 1
            self.last_fired_cycle = cycle
        else:
            self.skipped += 1
        return fire

    @property
    def fired_fraction(self) -> float:
        """Fired / asked cycles (NaN before any): the pulse energy spent relative to always firing."""
        total = self.fired + self.skipped
        return self.fired / total if total else float("nan")
