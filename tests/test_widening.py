"""A state the pulses keep contradicting is widened when that covers the cycle's own fix, and restarted
from the fix only when it does not (PipelineOptions.widen_before_restart): near metal the fix is as
distorted as the pulses, far off the state the pulses' linearisation cannot bring it back."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tracker.evaluation.disturbance import DISTURBED_SCENARIO, with_ball_radius
from tracker.evaluation.table import pipeline_for_sim, records_of
from tracker.fusion.filter import FusionFilter
from tracker.pipeline import DEFAULT_METHOD, method_options
from tracker.replay import options_for_profile, pipeline_inputs
from tracker.simulation.generate import generate
from tracker.simulation.scenario import load_scenario
from tracker.smoothing import SmoothedRun


def _run(scenario, seed: int, profile: str, smooth: bool = False, **changes):
    """Position errors (m, after the first 2 s) and the segment's stats of one run of the default."""
    o = replace(options_for_profile(method_options(DEFAULT_METHOD), profile), **changes)
    res = generate(scenario, seed=seed, profile=profile, keep_internal=False)
    p = pipeline_for_sim(res, o)
    (name,) = p.segment_names.values()
    run = SmoothedRun(p) if smooth else None
    poses = []
    for item in pipeline_inputs(records_of(res)):
        poses += run.feed(item) if run is not None else p.feed(item)
    if run is not None:
        poses += run.finish()
    k = np.array([q.index for q in poses]) - int(res.index[0])
    e = np.linalg.norm(np.array([q.position_m for q in poses]) - res.relative_position_m(name)[k], axis=1)
    return e[k >= 2 * res.rate_hz], p.segment_stats()[name], poses


def _rms_mm(e) -> float:
    return float(np.sqrt(np.mean(e**2)) * 1e3)


@pytest.fixture(scope="module")
def near_a_5cm_ball():
    """The near-metal abduction with a 5 cm ball, seed 5 (where the arm comes closest): widened
    against restarted."""
    sc = with_ball_radius(load_scenario(DISTURBED_SCENARIO), 0.05)
    return {w: _run(sc, 5, "paper", widen_before_restart=w) for w in (True, False)}


def test_near_metal_the_contradicted_state_is_widened_not_replaced_by_the_distorted_fix(near_a_5cm_ball):
    """Restarted, the state 3 cm off was replaced by a fix 7 cm off and restarted again at once (58
    mm RMS, measured 2026-12-24); widened, it took the next good cycles (20 mm)."""
    e_w, stats_w, _ = near_a_5cm_ball[True]
    e_r, stats_r, _ = near_a_5cm_ball[False]
    assert stats_r.reinitialisations >= 2 and stats_r.widenings == 0
    assert stats_w.widenings >= 1 and stats_w.reinitialisations < stats_r.reinitialisations
    assert _rms_mm(e_w) < 0.6 * _rms_mm(e_r) and _rms_mm(e_w) < 30.0, (_rms_mm(e_w), _rms_mm(e_r))


def test_the_smoother_replays_the_widening(near_a_5cm_ball, monkeypatch):
    """The smoother's time-ordered filter (the one that stores its history) widens where the causal
    one did, by the same variances, so it runs the causal filter's model (measured 2026-12-24:
    smoothed 11.5 mm against the causal 20.2; replayed without the widening 10.4, a smoother of
    some other filter)."""
    calls = []
    real = FusionFilter.add_uncertainty

    def add_uncertainty(self, *a):
        if self._history is not None:
            calls.append(a)
        return real(self, *a)

    monkeypatch.setattr(FusionFilter, "add_uncertainty", add_uncertainty)
    sc = with_ball_radius(load_scenario(DISTURBED_SCENARIO), 0.05)
    e_s, stats_s, _ = _run(sc, 5, "paper", smooth=True)
    e_c, stats_c, _ = near_a_5cm_ball[True]
    o = options_for_profile(method_options(DEFAULT_METHOD), "paper")
    widen = (o.restart_position_std_m**2, o.restart_velocity_std_mps**2, o.restart_orientation_std_rad**2)
    assert stats_s.widenings == stats_c.widenings >= 1
    assert calls == [widen] * stats_c.widenings
    assert _rms_mm(e_s) < 0.75 * _rms_mm(e_c), (_rms_mm(e_s), _rms_mm(e_c))


def test_a_state_far_from_its_fix_still_restarts_from_it():
    """The datasheet profile's bench at 80 cm, seed 1: the state 2.8 m off its fix is no state to
    widen; it restarts as before, bit for bit (measured 2026-12-24: 545 mm RMS, never widened: 2.5 m
    with no restart at all)."""
    sc = load_scenario("bench")
    e_w, stats_w, poses_w = _run(sc, 1, "datasheet")
    _, stats_r, poses_r = _run(sc, 1, "datasheet", widen_before_restart=False)
    assert stats_w.reinitialisations == stats_r.reinitialisations >= 1 and stats_w.widenings == 0
    assert len(poses_w) == len(poses_r)
    for a, b in zip(poses_w, poses_r, strict=True):
        assert np.array_equal(a.position_m, b.position_m) and np.array_equal(a.covariance, b.covariance)


def test_widening_is_process_noise_to_the_smoother():
    """add_uncertainty leaves the step's filtered covariance in the history as it was and puts the
    widening into the next step's prediction: P_(k+1|k) = A (P_k + W) A^T + Q."""
    from tracker.fusion.options import FilterOptions

    f = FusionFilter(120.0, np.array([0.3, 0.1, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]),
                     options=FilterOptions(store_history=True))
    inputs = ((0.1, 0.2, 9.9), (0.01, -0.02, 0.03), (0.0, 0.0, 9.81))
    f.predict(*inputs)
    g = FusionFilter(120.0, np.array([0.3, 0.1, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]),
                     options=FilterOptions(store_history=True))
    g.predict(*inputs)
    P_k = f.core_covariance.copy()
    f.add_uncertainty(0.05**2, 0.3**2, 0.01)
    assert np.array_equal(f.history[-1].P_post, P_k)  # the step's filtered P as it was
    W = np.zeros_like(P_k)
    W[0:3, 0:3] = np.eye(3) * 0.05**2
    W[3:6, 3:6] = np.eye(3) * 0.3**2
    W[6:9, 6:9] = np.eye(3) * 0.01
    np.testing.assert_allclose(f.core_covariance, P_k + W, rtol=0, atol=0)
    f.predict(*inputs)
    g.predict(*inputs)
    A = f.history[-1].transition
    np.testing.assert_allclose(f.history[-1].P_prior - g.history[-1].P_prior, A @ W @ A.T, atol=1e-15)
    with pytest.raises(Exception, match="variances must be >= 0"):
        f.add_uncertainty(orientation_var_rad2=-1.0)
