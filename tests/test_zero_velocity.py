"""Zero-velocity updates (PipelineOptions.zero_velocity): the stillness test and what it does to the poses."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tracker.evaluation.table import records_of, run_scenario
from tracker.fusion.stillness import _RESUM_EVERY, StillnessDetector, ZeroVelocityOptions
from tracker.pipeline import Pipeline, method_options
from tracker.replay import options_for_profile, run_records
from tracker.simulation.generate import generate

SIGMA_A = 0.011  # per-axis noise of one sample, the paper profile's MTx (m/s^2, rad/s)
SIGMA_W = math.radians(0.63)
G = (0.0, 0.0, 9.81)


def _direct(window):
    """The statistic written out over the window's samples (the detector keeps running sums)."""
    a = np.array([s[0] for s in window])
    w = np.array([s[1] for s in window]) - np.array([s[2] for s in window])
    return (((a - a.mean(axis=0)) ** 2).sum() / SIGMA_A**2 + (w**2).sum() / SIGMA_W**2) / len(window)


_vec = st.tuples(*[st.floats(-50, 50, allow_nan=False)] * 3)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(_vec, _vec, _vec, st.sampled_from([1, 1, 1, 1, 2])), min_size=1, max_size=60),
       st.integers(2, 9))
def test_the_running_statistic_is_the_windows_own(samples, window):
    det = StillnessDetector(window, SIGMA_A, SIGMA_W, threshold=10.0)
    held = []
    for acc, gyr, bias, steps in samples:
        still = det.update(acc, gyr, bias, steps)
        held = [] if steps != 1 else held
        held = (held + [(acc, gyr, bias)])[-window:]
        if len(held) < window:
            assert not still and det.statistic == math.inf
        else:
            want = _direct(held)
            assert det.statistic == pytest.approx(want, rel=1e-6, abs=1e-6 * (1 + 2500 / SIGMA_A**2))
            assert still == (det.statistic <= 10.0)


def _noise(rng, n, sigma):
    return rng.normal(0.0, sigma, (n, 3))


def _fraction_still(acc, gyr, bias=(0.0, 0.0, 0.0), window=30):
    det = StillnessDetector(window, SIGMA_A, SIGMA_W, threshold=10.0)
    flags, stats = [], []
    for a, w in zip(acc.tolist(), gyr.tolist(), strict=True):
        flags.append(det.update(a, w, bias))
        stats.append(det.statistic)
    return float(np.mean(flags[window:])), float(np.mean(stats[window:]))


def test_an_mtx_at_rest_is_still_and_one_turning_slowly_shaken_or_with_its_bias_ignored_is_not():
    rng = np.random.default_rng(0)
    n = 3000
    acc = np.array(G) + _noise(rng, n, SIGMA_A)
    gyr = _noise(rng, n, SIGMA_W)
    frac, mean_t = _fraction_still(acc, gyr)
    assert 5.5 < mean_t < 6.5  # 3 (W - 1) / W + 3 at rest
    assert frac > 0.99
    # a slow turn, 3 deg/s about one axis (a 40 cm arm: 2 cm/s)
    turning = gyr + np.array([0.0, 0.0, math.radians(3.0)])
    assert _fraction_still(acc, turning)[0] == 0.0
    # a shake, 0.2 m/s^2 at 2 Hz (16 mm/s of velocity)
    t = np.arange(n) / 120.0
    shaken = acc + 0.2 * np.sin(2 * math.pi * 2.0 * t)[:, None] * np.array([1.0, 0.0, 0.0])
    assert _fraction_still(shaken, gyr)[0] < 0.01
    # the gyro's bias is taken off before the test: a 1 deg/s bias known is rest, unknown is motion
    bias = (math.radians(1.0),) * 3
    biased = gyr + np.array(bias)
    assert _fraction_still(acc, biased, bias)[0] > 0.99
    assert _fraction_still(acc, biased)[0] < 0.01  # measured 0.004


def test_a_gap_or_a_lost_sample_empties_the_window():
    det = StillnessDetector(10, SIGMA_A, SIGMA_W, threshold=10.0)
    rest = (G, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert [det.update(*rest) for _ in range(10)][-1]
    assert not det.update(*rest, steps=3)  # a gap: the window starts again from this sample
    assert [det.update(*rest) for _ in range(9)] == [False] * 8 + [True]
    assert not det.update((math.nan, 0.0, 9.81), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert [det.update(*rest) for _ in range(10)] == [False] * 9 + [True]


def test_the_running_sums_are_re_summed_so_hours_do_not_drift():
    det = StillnessDetector(30, SIGMA_A, SIGMA_W, threshold=10.0)
    rng = np.random.default_rng(1)
    acc = np.array(G) + _noise(rng, 2 * _RESUM_EVERY + 50, SIGMA_A)
    window = []
    for a in acc.tolist():
        det.update(a, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        window = (window + [(a, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))])[-30:]
    assert det.statistic == pytest.approx(_direct(window), rel=1e-9)


@pytest.mark.parametrize("field,value", [("window_s", 0.0), ("threshold", -1.0),
                                         ("velocity_std_mps", math.nan), ("every_samples", 0)])
def test_bad_zero_velocity_options_are_refused_by_name(field, value):
    bad = replace(ZeroVelocityOptions(), **{field: value})
    options = replace(method_options("tight-still"), zero_velocity=bad)
    with pytest.raises(ValueError, match=f"zero_velocity.{field}"):
        Pipeline(1, {2: "arm"}, options)


@pytest.fixture(scope="module")
def abduction():
    return generate("arm_abduction", seed=5, profile="paper", keep_internal=False)


def test_zero_velocity_comes_only_while_both_mtx_are_still_and_stops_the_drift(abduction, monkeypatch):
    """Every sample the pipeline calls still has a true relative speed of a few mm/s at most; over a
    quarter of the abduction is (its holds and rests); the causal position error falls by a fifth."""
    still_at: set[int] = set()
    zero_velocity = Pipeline.zero_velocity

    def spy(self, filt, index, still):
        if still:
            still_at.add(index)
        return zero_velocity(self, filt, index, still)

    monkeypatch.setattr(Pipeline, "zero_velocity", spy)
    options = options_for_profile(method_options("tight-still"), "paper")
    (r_still,) = run_scenario("arm_abduction", 5, "paper", options)
    monkeypatch.undo()
    (r_moving,) = run_scenario("arm_abduction", 5, "paper", replace(options, zero_velocity=None))
    sim = abduction
    k = np.array(sorted(still_at)) - int(sim.index[0])
    v_rel = sim.truth[sim.imu_names[1]].velocity_mps - sim.truth["source"].velocity_mps
    speed = np.linalg.norm(v_rel[k], axis=1)
    assert 0.15 < len(k) / len(sim.index) < 0.4  # measured 0.30
    assert np.percentile(speed, 95) < 0.005 and speed.max() < 0.015  # m/s; measured 0.00004 and 0.0039
    assert r_still.position_rms_mm < 0.85 * r_moving.position_rms_mm  # measured 12.0 against 15.4 mm
    assert r_still.orientation_rms_deg < 1.05 * r_moving.orientation_rms_deg  # 1.13 against 1.11 deg


def test_the_walk_itself_is_never_still():
    """Walking: the source's MTx moves with the pelvis, so only the rests at the start and the end count."""
    sim = generate("arm_walking", seed=0, profile="paper", keep_internal=False)
    still_at: list[int] = []
    options = options_for_profile(method_options("tight-still"), "paper")
    pipeline = Pipeline(sim.dids[0], {sim.dids[1]: sim.imu_names[1]}, replace(
        options, source_imu_offset_m=tuple(sim.scenario.source.imu_offset_m),
        magnetic=replace(options.magnetic, hemisphere=sim.hemisphere)))
    zero_velocity = pipeline.zero_velocity
    def spy(filt, index, still):
        if still:
            still_at.append(index)
        return zero_velocity(filt, index, still)

    pipeline.zero_velocity = spy
    list(run_records(records_of(sim), pipeline))
    t = (np.array(still_at) - int(sim.index[0])) / sim.rate_hz
    v_rel = sim.truth[sim.imu_names[1]].velocity_mps - sim.truth["source"].velocity_mps
    speed = np.linalg.norm(v_rel, axis=1)
    assert len(t) > 0
    assert not np.any((t > 3.0) & (t < sim.t_s[-1] - sim.t_s[0] - 3.0))
    assert speed[np.array(still_at) - int(sim.index[0])].max() < 0.005


def test_the_smoother_replays_the_zero_velocity_updates(abduction):
    options = options_for_profile(method_options("tight-still"), "paper")
    (causal,) = run_scenario("arm_abduction", 5, "paper", options)
    (smoothed,) = run_scenario("arm_abduction", 5, "paper", options, smooth=True)
    without = replace(options, zero_velocity=None)
    (smoothed_without,) = run_scenario("arm_abduction", 5, "paper", without, smooth=True)
    assert smoothed.position_rms_mm < 0.7 * causal.position_rms_mm  # measured 7.40 against 12.0 mm
    # the smoother sees the whole recording: the still moments add little to it (7.40 against 7.51),
    # but had it left them out, its filter would part from the causal one it smooths
    assert smoothed.position_rms_mm < smoothed_without.position_rms_mm


def test_on_real_data_the_test_calls_still_only_what_the_optics_see_still(broad_dir):
    """BROAD (a real IMU by hand, optical ground truth): the test finds the dataset's rests and calls
    nothing still that the markers see move faster than the optical noise allows. Measured on the six
    trials: rests found 0.93-0.99, 10 still samples inside the dataset's movement flag (35 ms at a
    movement's edge, one trial), the marker's speed at still samples p95 0.9-3.1 mm/s, max 5-10."""
    from tracker.evaluation.broad import trial_files
    from tracker.evaluation.broad_stillness import stillness_trial

    results = [stillness_trial(p) for p in trial_files(broad_dir)]
    assert len(results) == 6
    for r in results:
        assert r.rest_found > 0.85, r
        assert r.still_while_moving <= 20, r
        assert r.speed_p95_mps < 0.005 and r.speed_max_mps < 0.015, r
