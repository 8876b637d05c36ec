"""The hemisphere vote: which side of the source a sensor is on, from fixes against inertial motion."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from tracker.evaluation.table import records_of
from tracker.fusion.hemisphere import HemisphereVote, HemisphereVoteOptions
from tracker.pipeline import Pipeline, method_options
from tracker.replay import options_for_profile, run_records
from tracker.simulation.generate import generate

RATE_HZ = 120.0
CYCLE = 72  # samples between fixes (0.6 s)


def _swing(t_s: np.ndarray, amplitude_m: float = 0.1, period_s: float = 3.0):
    """A relative position swinging along x around (0.1, 0.2, 0.3) m, and its acceleration."""
    w = 2 * math.pi / period_s
    p = np.stack(
        [0.1 + amplitude_m * np.sin(w * t_s), 0.2 + 0 * t_s, 0.3 + 0.5 * amplitude_m * np.cos(w * t_s)], 1
    )
    a = np.stack(
        [-amplitude_m * w**2 * np.sin(w * t_s), 0 * t_s, -0.5 * amplitude_m * w**2 * np.cos(w * t_s)], 1
    )
    return p, a


def _run_vote(side: int, amplitude_m: float, fix_noise_m: float = 0.01, seed: int = 0, n_cycles: int = 40):
    """Fixes of the true relative position (side +1) or of its mirror image (side -1), with noise,
    against the exact inertial acceleration; the lever arm L of the source MTx is included."""
    rng = np.random.default_rng(seed)
    vote = HemisphereVote(RATE_HZ, history=200)
    n = n_cycles * CYCLE
    t = np.arange(n) / RATE_HZ
    p, a = _swing(t, amplitude_m)
    lever = np.array([0.0, 0.0, -0.07])  # the source MTx's place from the coil centre (held level)
    for k in range(n):
        vote.add_sample(k, a[k])  # the MTx-to-MTx vector p' = q - L; L constant here
        if k % CYCLE == 36:
            q_true = p[k] + lever  # coil centre to the sensor
            q = side * q_true + rng.normal(0.0, fix_noise_m, 3)
            vote.add_fix(k, q, lever, speed_mps=0.2)
            if vote.decision:
                return vote
    return vote


def test_fixes_on_the_true_side_decide_for_it():
    vote = _run_vote(+1, 0.1)
    assert vote.decision == 1 and vote.log_odds >= vote.options.log_odds


def test_mirrored_fixes_decide_for_the_other_side():
    vote = _run_vote(-1, 0.1)
    assert vote.decision == -1 and vote.log_odds <= -vote.options.log_odds


def test_a_still_sensor_gives_no_evidence_either_way():
    vote = _run_vote(-1, 0.0, n_cycles=50)
    assert vote.decision == 0 and abs(vote.log_odds) < 1.0 and vote.triples > 30


def test_one_wild_triple_cannot_decide():
    """Each triple's share of the log-odds is capped: a single outlier fix moves them by at most
    max_step in either direction."""
    vote = HemisphereVote(RATE_HZ, history=400, options=HemisphereVoteOptions(max_step=3.0))
    for k in range(300):
        vote.add_sample(k, (1.0, 0.0, 0.0))
    lever = (0.0, 0.0, 0.0)
    vote.add_fix(0, (0.1, 0.2, 0.3), lever)
    vote.add_fix(72, (0.1, 0.2, 0.3), lever)
    vote.add_fix(144, (5.0, 0.2, 0.3), lever)  # 5 m off
    assert vote.triples == 1 and abs(vote.log_odds) == pytest.approx(3.0) and vote.decision == 0


def test_a_fix_older_than_the_inertial_history_is_not_evidence():
    vote = HemisphereVote(RATE_HZ, history=50)
    for k in range(200):
        vote.add_sample(k, (0.0, 0.0, 0.0))
    vote.add_fix(10, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0))  # sample 10 left the 50-sample history
    assert vote._fixes == type(vote._fixes)() and vote.triples == 0


def _mirrored_run(scenario: str, seed: int, flip: int):
    res = generate(scenario, seed=seed, profile="paper", keep_internal=False)
    o = options_for_profile(method_options("tight-walk"), "paper")
    o = replace(
        o,
        source_imu_offset_m=tuple(res.scenario.source.imu_offset_m),
        magnetic=replace(o.magnetic, hemisphere=tuple(flip * h for h in res.hemisphere)),
    )
    pipeline = Pipeline(res.dids[0], {res.dids[1]: res.imu_names[1]}, o)
    poses = list(run_records(records_of(res), pipeline))
    ks = np.array([p.index for p in poses]) - int(res.index[0])
    err = np.linalg.norm(
        np.array([p.position_m for p in poses]) - res.relative_position_m(res.imu_names[1])[ks], axis=1
    )
    last_5_s = err[ks > ks[-1] - 5 * res.rate_hz]
    return pipeline.segment_stats()[res.imu_names[1]], float(np.sqrt(np.mean(last_5_s**2)))


@pytest.mark.slow
def test_a_segment_configured_on_the_wrong_side_is_found_on_the_right_one():
    """T1 flexion with the hemisphere configured upside down: without the vote the segment is
    mirrored to the end (1.0 m RMS, 9 restarts); with it, one flip and the last 5 s as on the right
    side (21 mm, as configured right). Configured right: no flip (none of 60 runs of the ten
    scenarios, seeds 0-5, flipped; README, Real hardware)."""
    stats, last_mm = _mirrored_run("t1_flexion", 0, -1)
    assert stats.hemisphere_flips == 1 and stats.hemisphere_sign == -1
    assert last_mm < 0.05, last_mm
    stats, last_mm = _mirrored_run("t1_flexion", 0, +1)
    assert stats.hemisphere_flips == 0 and stats.hemisphere_sign == 1 and last_mm < 0.05


def test_samples_of_a_vqf_that_does_not_know_its_gyro_bias_are_no_evidence():
    """The bench's hand never rests, its VQF's tilt is degrees off, and its inertial second
    differences 0.1-0.5 m: before this condition its vote flipped one run in ten to the wrong side."""
    vote = HemisphereVote(RATE_HZ, history=400)
    limit = vote.options.max_gyro_bias_sigma_radps
    lever = (0.0, 0.0, 0.0)
    for k in range(600):
        vote.add_sample(k, (1.0, 0.0, 0.0), gyro_bias_sigma_radps=2 * limit if k % 60 == 50 else 0.5 * limit)
        if k % 36 == 0:
            vote.add_fix(k, (0.1 * k / 36, 0.2, 0.3), lever)  # at most two fixes between bad samples
    assert vote.triples == 0 and vote.log_odds == 0.0
    vote.add_sample(600, (1.0, 0.0, 0.0), gyro_bias_sigma_radps=math.nan)  # unknown: not known
    assert len(vote._inertial) == 0
