"""Adaptive actuation: the policy's decisions, intervals, uncertainty measures, counts and refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracker.fusion.actuation import AdaptiveActuation, position_sigma_m

MM2 = 1e-6  # m^2 per mm^2


def growing_covariance(cycles_since_fire: int) -> np.ndarray:
    """A fix leaves (1 mm)^2 per axis; dead reckoning adds (1 mm)^2 per axis per cycle."""
    return (1.0 + cycles_since_fire) * MM2 * np.eye(3)


def test_fires_when_the_uncertainty_crosses_the_threshold():
    """sigma^2 = (1 + n) mm^2 after n silent cycles, threshold 2.5 mm: fires when 1 + n > 6.25, i.e. every
    6th cycle after the first; 60 cycles fire 10 times and skip 50."""
    policy = AdaptiveActuation(threshold_m=2.5e-3)
    assert math.isnan(policy.fired_fraction)
    last = None
    pattern = []
    for cycle in range(60):
        n = 0 if last is None else cycle - last
        fire = policy.should_fire(cycle, growing_covariance(n))
        pattern.append(fire)
        if fire:
            last = cycle
    assert [c for c, f in enumerate(pattern) if f] == list(range(0, 60, 6))
    assert (policy.fired, policy.skipped) == (10, 50)
    assert policy.fired_fraction == pytest.approx(1 / 6)
    assert policy.last_sigma_m == pytest.approx(math.sqrt(1 + 5) * 1e-3)


def test_first_cycle_fires_even_when_certain():
    policy = AdaptiveActuation(threshold_m=1.0)
    assert policy.should_fire(7, np.zeros((3, 3)))
    assert not policy.should_fire(8, np.zeros((3, 3)))
    assert policy.last_fired_cycle == 7


def test_min_and_max_intervals_bound_the_silence():
    eager = AdaptiveActuation(threshold_m=0.0, min_interval_cycles=3)  # would always fire
    fired = [c for c in range(12) if eager.should_fire(c, MM2 * np.eye(3))]
    assert fired == [0, 3, 6, 9]
    lazy = AdaptiveActuation(threshold_m=10.0, max_interval_cycles=5)  # would never fire after the first
    fired = [c for c in range(0, 24, 2) if lazy.should_fire(c, MM2 * np.eye(3))]  # every 2nd cycle asked
    assert fired == [0, 6, 12, 18]  # asked at 2 and 4: fewer than 5 since 0; at 6: 6 >= 5
    assert lazy.skipped == 8


def test_uncertainty_measures():
    P = np.diag([4.0, 1.0, 1.0]) * MM2
    assert position_sigma_m(P) == pytest.approx(2e-3)
    assert position_sigma_m(P, "trace") == pytest.approx(math.sqrt(6) * 1e-3)
    # rotating the covariance changes neither
    R = Rotation.from_rotvec([0.3, 0.2, -0.4]).as_matrix()
    assert position_sigma_m(R @ P @ R.T) == pytest.approx(2e-3)
    # a threshold between them: the worst axis says skip, the RMS 3-D error says fire
    by_eig = AdaptiveActuation(2.2e-3)
    by_trace = AdaptiveActuation(2.2e-3, measure="trace")
    for policy in (by_eig, by_trace):
        policy.should_fire(0, P)
    assert not by_eig.should_fire(1, P) and by_trace.should_fire(1, P)


def test_refusals():
    with pytest.raises(ValueError, match="threshold_m"):
        AdaptiveActuation(-1.0)
    with pytest.raises(ValueError, match="min_interval_cycles"):
        AdaptiveActuation(0.01, min_interval_cycles=0)
    with pytest.raises(ValueError, match="max_interval_cycles"):
        AdaptiveActuation(0.01, min_interval_cycles=4, max_interval_cycles=3)
    with pytest.raises(ValueError, match="measure"):
        AdaptiveActuation(0.01, measure="det")
    policy = AdaptiveActuation(0.01)
    policy.should_fire(3, np.eye(3) * MM2)
    with pytest.raises(ValueError, match="does not follow"):
        policy.should_fire(3, np.eye(3) * MM2)
    with pytest.raises(ValueError, match="3x3"):
        policy.should_fire(4, np.eye(2))
    with pytest.raises(ValueError, match="3x3"):
        policy.should_fire(4, np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="symmetric"):
        policy.should_fire(4, np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    assert (policy.fired, policy.skipped) == (1, 0)  # refused calls are not counted
