"""Consistency of the fusion filter: with exactly the noise it assumes, the covariance it publishes means
what it says (Bar-Shalom's NEES and NIS tests), per measurement model of the paper.

Data: the analytic motion of test_fusion_motion plus, drawn with seeded generators, white accelerometer
and gyroscope noise at the configured densities, Markov biases with the configured stabilities and
correlation times, an initial error drawn from the initial covariance, and magnetic fixes and Xi with the
configured per-axis noise. Checked:
- NEES of the 6-DOF pose error, averaged over M runs, inside the two-sided 99 % chi-square band at
  (almost) every checkpoint, and its grand mean near 6;
- NIS of the updates, averaged over all runs and updates (innovations of a consistent filter are white,
  so these are independent), inside its 99 % band.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation
from test_fusion_motion import Motion, sample

from tracker.fusion import FilterOptions, FusionFilter

RATE_HZ = 120.0
DT = 1.0 / RATE_HZ
DURATION_S = 6.0
RUNS = 30
FIX_EVERY = 72
CHECK_EVERY = 12
N = int(DURATION_S * RATE_HZ)
SAMPLES = sample(Motion(), RATE_HZ, N)


def markov(rng: np.random.Generator, sigma: float, tau_s: float) -> np.ndarray:
    """(N + 1, 3) first-order Markov process, stationary std sigma: the filter's own bias model."""
    d = math.exp(-DT / tau_s)
    w = rng.normal(0.0, sigma * math.sqrt(1.0 - d * d), (N, 3))
    b = np.empty((N + 1, 3))
    b[0] = rng.normal(0.0, sigma, 3)
    for k in range(N):
        b[k + 1] = d * b[k] + w[k]
    return b


def run(opts: FilterOptions, seed: int, told: FilterOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One Monte-Carlo run, noise drawn as ``opts`` says, the filter configured with ``told`` (default:
    the same): NEES at every CHECK_EVERY-th sample, NIS at every update."""
    rng = np.random.default_rng(seed)
    s = SAMPLES
    root_dt = math.sqrt(DT)
    bw = markov(rng, opts.gyr_bias_stability, opts.gyr_bias_tau_s)
    ba = markov(rng, opts.acc_bias_stability, opts.acc_bias_tau_s)
    gyr = s.gyr_sensor + bw + rng.normal(0.0, opts.gyr_noise_density / root_dt, (N + 1, 3))
    acc = s.acc_sensor + rng.normal(0.0, opts.acc_noise_density / root_dt, (N + 1, 3))
    # a_net,measured = a_net,true + b_a: the bias rides on the source's specific force here
    f_src = s.f_source_global - ba + rng.normal(0.0, opts.source_acc_noise_density / root_dt, (N + 1, 3))
    # the filter starts at the truth minus an error drawn from its initial covariance; its bias
    # estimates start at zero, whose error (the true bias) has the stationary std = the initial std
    R0 = Rotation.from_rotvec(rng.normal(0.0, opts.initial_orientation_std, 3)) * s.R[0]
    flt = FusionFilter(
        RATE_HZ,
        s.p_rel[0] + rng.normal(0.0, opts.initial_position_std, 3),
        R0.as_quat(scalar_first=True),
        velocity_mps=s.v_rel[0] + rng.normal(0.0, opts.initial_velocity_std, 3),
        options=told or opts,
    )
    nees, nis = [], []
    for k in range(1, N + 1):
        flt.predict(acc[k], gyr[k], f_src[k])
        if k % FIX_EVERY == 0:
            q_fix = s.p_rel[k] + rng.normal(0.0, opts.mag_position_noise, 3)
            psi = Rotation.from_rotvec(rng.normal(0.0, opts.mag_orientation_noise, 3)) * s.R[k]
            xi = Rotation.from_rotvec(rng.normal(0.0, opts.xi_noise, 3)) * s.R[k]
            nis.append(flt.update(q_fix, psi.as_quat(scalar_first=True), xi.as_quat(scalar_first=True)).nis)
        if k % CHECK_EVERY == 0:
            e_th = Rotation.from_matrix(s.R[k].as_matrix() @ flt.R_global_sensor.T).as_rotvec()
            e = np.r_[s.p_rel[k] - flt.position_m, e_th]
            nees.append(float(e @ np.linalg.solve(flt.pose_covariance, e)))
    return np.array(nees), np.array(nis)


@pytest.mark.parametrize("model", ["eq18", "eq20", "eq21"])
def test_nees_and_nis_consistent(model):
    opts = FilterOptions(measurement_model=model)
    results = [run(opts, 1000 + i) for i in range(RUNS)]
    nees = np.mean([r[0] for r in results], axis=0)  # per checkpoint, over runs
    lo, hi = stats.chi2.ppf([0.005, 0.995], 6 * RUNS) / RUNS
    inside = np.mean((nees > lo) & (nees < hi))
    assert inside >= 0.95, f"NEES inside [{lo:.2f}, {hi:.2f}] at {inside:.0%} of checkpoints: {nees.round(1)}"
    assert 5.0 < nees.mean() < 7.0
    nis = np.concatenate([r[1] for r in results])
    lo, hi = stats.chi2.ppf([0.005, 0.995], 6 * nis.size) / nis.size
    assert lo < nis.mean() < hi, f"mean NIS {nis.mean():.2f} outside [{lo:.2f}, {hi:.2f}]"


def test_nees_detects_an_overconfident_filter():
    """The check can fail: the same kind of data through a filter that believes the gyroscope 10x and
    the fixes 3x better than they are gives a NEES far above its band."""
    drawn = FilterOptions(measurement_model="eq21")
    told = dataclasses.replace(
        drawn,
        gyr_noise_density=drawn.gyr_noise_density / 10,
        mag_position_noise=drawn.mag_position_noise / 3,
        mag_orientation_noise=drawn.mag_orientation_noise / 3,
        xi_noise=drawn.xi_noise / 3,
    )
    runs = 10
    consistent = np.mean([run(drawn, 2000 + i)[0] for i in range(runs)])
    over = np.mean([run(drawn, 2000 + i, told)[0] for i in range(runs)])
    assert 4.5 < consistent < 7.5
    assert over > 20.0
