"""The RTS smoother over the error-state filter's records: equal to the textbook RTS on a linear system,
better than the filter on a FusionFilter run, chunked equal to whole away from the chunk edges."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_fusion_motion import Motion, sample

from tracker.fusion import FilterOptions, FusionFilter, NominalState, StepRecord
from tracker.fusion.smoother import ChunkedSmoother, rts_smooth, smooth_chunked

# ---------------------------------------------------------------------------------------------------
# A linear Gaussian system in the filter's layout: constant-velocity position with an acceleration bias
# (p' = p + dt v, v' = v - dt b_a), position measured every MEAS_EVERY steps. The orientation and gyro
# bias states are present, driven by noise and never measured, so their estimates stay zero and the
# Exp of the injection is the identity: the system is linear, and the textbook RTS applies exactly.
# ---------------------------------------------------------------------------------------------------
DT = 0.01
MEAS_EVERY = 10


def linear_model():
    A = np.eye(15)
    A[0:3, 3:6] = DT * np.eye(3)
    A[3:6, 9:12] = -DT * np.eye(3)
    A[9:12, 9:12] = 0.999 * np.eye(3)
    A[12:15, 12:15] = 0.999 * np.eye(3)
    Q = np.diag(
        np.r_[np.full(3, 1e-8), np.full(3, 1e-4), np.full(3, 1e-6), np.full(3, 1e-5), np.full(3, 1e-7)]
    )
    H = np.zeros((3, 15))
    H[:, 0:3] = np.eye(3)
    R = (2e-3) ** 2 * np.eye(3)
    return A, Q, H, R


def nominal_of(x: np.ndarray) -> NominalState:
    return NominalState(
        x[0:3].copy(),
        x[3:6].copy(),
        Rotation.from_rotvec(x[6:9]).as_matrix(),
        x[9:12].copy(),
        x[12:15].copy(),
    )


def linear_run(n: int, seed: int = 1):
    """Plain numpy KF (full state) on simulated data; also the same run as error-state StepRecords."""
    A, Q, H, R = linear_model()
    rng = np.random.default_rng(seed)
    x_true = np.r_[0.1, 0.2, 0.3, 0.5, -0.2, 0.1, np.zeros(3), 0.05, -0.02, 0.03, np.zeros(3)]
    x = np.r_[x_true[:6] + rng.normal(0, 0.01, 6), np.zeros(9)]
    P = np.diag(
        np.r_[np.full(3, 1e-4), np.full(3, 1e-2), np.full(3, 1e-4), np.full(3, 1e-2), np.full(3, 1e-6)]
    )
    xs_f, Ps_f, xs_p, Ps_p, truth, records = [x.copy()], [P.copy()], [None], [None], [x_true.copy()], []
    records.append(StepRecord(0, None, nominal_of(x), P.copy(), nominal_of(x), P.copy(), None))
    for k in range(1, n):
        x_true = A @ x_true + rng.multivariate_normal(np.zeros(15), Q)
        x_pr = A @ x
        P_pr = A @ P @ A.T + Q
        x, P, corr = x_pr, P_pr, None
        if k % MEAS_EVERY == 0:
            z = H @ x_true + rng.multivariate_normal(np.zeros(3), R)
            S = H @ P_pr @ H.T + R
            K = P_pr @ H.T @ np.linalg.inv(S)
            corr = K @ (z - H @ x_pr)
            x = x_pr + corr
            IKH = np.eye(15) - K @ H
            P = IKH @ P_pr @ IKH.T + K @ R @ K.T
        xs_f.append(x.copy())
        Ps_f.append(P.copy())
        xs_p.append(x_pr)
        Ps_p.append(P_pr)
        truth.append(x_true.copy())
        records.append(StepRecord(k, A.copy(), nominal_of(x_pr), P_pr, nominal_of(x), P.copy(), corr))
    return xs_f, Ps_f, xs_p, Ps_p, np.array(truth), records


def textbook_rts(xs_f, Ps_f, xs_p, Ps_p):
    A = linear_model()[0]
    n = len(xs_f)
    xs, Ps = [None] * n, [None] * n
    xs[-1], Ps[-1] = xs_f[-1], Ps_f[-1]
    for k in range(n - 2, -1, -1):
        G = Ps_f[k] @ A.T @ np.linalg.inv(Ps_p[k + 1])
        xs[k] = xs_f[k] + G @ (xs[k + 1] - xs_p[k + 1])
        Ps[k] = Ps_f[k] + G @ (Ps[k + 1] - Ps_p[k + 1]) @ G.T
    return np.array(xs), np.array(Ps)


def smoothed_vector(s) -> np.ndarray:
    nom = s.nominal
    return np.r_[
        nom.position_m,
        nom.velocity_mps,
        Rotation.from_matrix(nom.R_global_sensor).as_rotvec(),
        nom.acc_bias_mps2,
        nom.gyr_bias_radps,
    ]


def test_equals_textbook_rts_on_a_linear_system():
    xs_f, Ps_f, xs_p, Ps_p, truth, records = linear_run(400)
    xs, Ps = textbook_rts(xs_f, Ps_f, xs_p, Ps_p)
    out = rts_smooth(records)
    assert [s.step for s in out] == list(range(400))
    ours = np.array([smoothed_vector(s) for s in out])
    np.testing.assert_allclose(ours, xs, atol=1e-12, rtol=1e-9)
    np.testing.assert_allclose(np.array([s.covariance for s in out]), Ps, atol=1e-15, rtol=1e-8)
    # and smoothing did something: it beats filtering on the truth here
    err_f = np.linalg.norm(np.array(xs_f)[:, 3:6] - truth[:, 3:6], axis=1)
    err_s = np.linalg.norm(ours[:, 3:6] - truth[:, 3:6], axis=1)
    assert np.sqrt(np.mean(err_s**2)) < 0.8 * np.sqrt(np.mean(err_f**2))
    np.testing.assert_allclose(out[7].pose_covariance, Ps[7][np.ix_([0, 1, 2, 6, 7, 8], [0, 1, 2, 6, 7, 8])])


# ---------------------------------------------------------------------------------------------------
# The real filter: noisy IMU and noisy fixes with the noise it assumes (seeded).
# ---------------------------------------------------------------------------------------------------
RATE_HZ = 120.0
FIX_EVERY = 72


@pytest.fixture(scope="module")
def filter_run():
    return make_filter_run()


def make_filter_run(seconds: float = 12.0):
    """Sensor of test_fusion_motion, constant biases, white IMU noise and fixes (q and Xi) every 600 ms."""
    n = int(seconds * RATE_HZ)
    s = sample(Motion(), RATE_HZ, n)
    opts = FilterOptions(measurement_model="eq20", store_history=True, history_max_steps=n + 10)
    rng = np.random.default_rng(7)
    root_dt = math.sqrt(1.0 / RATE_HZ)
    bw = np.radians([0.4, -0.3, 0.2])
    ba = np.array([0.04, -0.03, 0.02])
    gyr = s.gyr_sensor + bw + rng.normal(0, opts.gyr_noise_density / root_dt, (n + 1, 3))
    acc = s.acc_sensor + rng.normal(0, opts.acc_noise_density / root_dt, (n + 1, 3))
    f_src = s.f_source_global - ba + rng.normal(0, opts.source_acc_noise_density / root_dt, (n + 1, 3))
    flt = FusionFilter(
        RATE_HZ,
        s.p_rel[0] + rng.normal(0, opts.initial_position_std, 3),
        Rotation.from_rotvec(rng.normal(0, opts.initial_orientation_std, 3)).as_matrix() @ s.R[0].as_matrix(),
        velocity_mps=s.v_rel[0],
        options=opts,
    )
    filtered = np.empty((n, 3))
    for k in range(1, n + 1):
        flt.predict(acc[k], gyr[k], f_src[k])
        if k % FIX_EVERY == 0:
            q = s.p_rel[k] + rng.normal(0, opts.mag_position_noise, 3)
            xi = Rotation.from_rotvec(rng.normal(0, opts.xi_noise, 3)) * s.R[k]
            assert flt.update(q, None, xi.as_quat(scalar_first=True)).accepted
        filtered[k - 1] = flt.position_m
    records = flt.history
    assert [r.step for r in records] == list(range(1, n + 1))
    return s, filtered, records


def test_smoothed_positions_beat_filtered_on_a_filter_run(filter_run):
    s, filtered, records = filter_run
    out = rts_smooth(records)
    truth = s.p_rel[1:]
    smoothed = np.array([o.nominal.position_m for o in out])
    skip = slice(FIX_EVERY * 3, None)  # past the initial transient
    rms_f = np.sqrt(np.mean(np.sum((filtered[skip] - truth[skip]) ** 2, axis=1)))
    rms_s = np.sqrt(np.mean(np.sum((smoothed[skip] - truth[skip]) ** 2, axis=1)))
    assert rms_s < 0.7 * rms_f, (rms_s, rms_f)
    # the smoothed covariance is no larger than the filtered one, and means what it says (NEES ~ 3)
    for o, r in zip(out[::50], records[::50], strict=True):
        assert np.linalg.eigvalsh(r.P_post[:15, :15] - o.covariance).min() > -1e-12
    nees = [
        (o.nominal.position_m - p) @ np.linalg.solve(o.covariance[:3, :3], o.nominal.position_m - p)
        for o, p in zip(out[skip], truth[skip], strict=True)
    ]
    assert 1.0 < np.mean(nees) < 6.0, np.mean(nees)
    # orientation is smoothed too
    R_true = s.R[1:]
    ori_f = [
        (R_true[i] * Rotation.from_matrix(r.post.R_global_sensor).inv()).magnitude()
        for i, r in enumerate(records)
    ]
    ori_s = [
        (R_true[i] * Rotation.from_matrix(o.nominal.R_global_sensor).inv()).magnitude()
        for i, o in enumerate(out)
    ]
    assert np.mean(ori_s[skip]) < np.mean(ori_f[skip])


def test_chunked_equals_whole_away_from_chunk_edges(filter_run):
    """Every chunked step is at least ``lag`` steps from its pass's end; the truncation's effect decays
    with the lag (the bias states carry information over seconds: tau_a = 10 s) and is a tenth of the
    smoothed sigma at 6 s. The final pass, which reaches the true end, is exact."""
    _, _, records = filter_run
    whole_out = rts_smooth(records)
    whole = np.array([o.nominal.position_m for o in whole_out])
    sigma = math.sqrt(min(np.linalg.eigvalsh(o.covariance[:3, :3])[0] for o in whole_out))
    worst = {}
    for lag in (FIX_EVERY, 3 * FIX_EVERY, 10 * FIX_EVERY):
        chunked = list(smooth_chunked(records, window_steps=240, lag_steps=lag))
        assert [o.step for o in chunked] == [r.step for r in records]
        pos = np.array([o.nominal.position_m for o in chunked])
        worst[lag] = np.linalg.norm(pos - whole, axis=1).max()
        np.testing.assert_allclose(pos[-lag:], whole[-lag:], rtol=0, atol=1e-15)  # the exact final pass
    assert worst[FIX_EVERY] > worst[3 * FIX_EVERY] > worst[10 * FIX_EVERY]
    assert worst[10 * FIX_EVERY] < 0.15 * sigma, (worst, sigma)  # measured 0.10 sigma (0.34 mm)
    assert worst[FIX_EVERY] > 0.3 * sigma  # the check above can fail: a short lag is not the whole pass


def test_chunked_smoother_memory_and_emission():
    _, _, _, _, _, records = linear_run(100)
    sm = ChunkedSmoother(window_steps=20, lag_steps=15)
    emitted = []
    for r in records:
        emitted += sm.push(r)
        assert len(sm) < 35
        if emitted:
            assert emitted[-1].step <= r.step - 15  # at least lag steps of future behind each
    emitted += sm.flush()
    assert [e.step for e in emitted] == list(range(100)) and len(sm) == 0
    assert sm.flush() == []


def test_refuses_broken_records():
    _, _, _, _, _, records = linear_run(30)
    with pytest.raises(ValueError, match="consecutive"):
        rts_smooth(records[:5] + records[6:])
    broken = list(records)
    r = broken[10]
    broken[10] = StepRecord(r.step, None, r.prior, r.P_prior, r.post, r.P_post, r.correction)
    with pytest.raises(ValueError, match="no transition"):
        rts_smooth(broken)
    sm = ChunkedSmoother(5, 2)
    sm.push(records[3])
    with pytest.raises(ValueError, match="consecutive"):
        sm.push(records[3])
    with pytest.raises(ValueError, match="window_steps"):
        ChunkedSmoother(0, 1)
    assert rts_smooth([]) == []


def test_a_transition_over_several_steps_is_smoothed_through():
    """A record whose transition spans a gap (StepRecord.span; FusionFilter.predict_unknown_motion
    makes one) smooths like the same chain numbered step by step; a jump without a span is refused."""
    _, _, _, _, _, records = linear_run(40)
    jumped = records[:20] + [StepRecord(r.step + 9, r.transition, r.prior, r.P_prior, r.post, r.P_post,
                                        r.correction, span=10 if i == 20 else 1)
                             for i, r in enumerate(records[20:], start=20)]
    whole, through = rts_smooth(records), rts_smooth(jumped)
    assert [s.step for s in through] == [r.step for r in jumped]
    for a, b in zip(whole, through, strict=True):
        assert np.array_equal(a.error, b.error) and np.array_equal(a.covariance, b.covariance)
    with pytest.raises(ValueError, match="consecutive"):
        rts_smooth(records[:21] + jumped[21:])  # a jump of 10 with no span
    u = ((0.0, 0.0, 9.81), (0.0, 0.0, 0.0), (0.0, 0.0, 9.81))
    f = FusionFilter(120.0, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0], options=FilterOptions(store_history=True))
    for _ in range(5):
        f.predict(*u)
    f.predict_unknown_motion(50, *u, 1e-4, 0.0625, 1e-3)
    for _ in range(5):
        f.predict(*u)
    assert [r.step for r in f.history] == [1, 2, 3, 4, 5, 55, 56, 57, 58, 59, 60]
    assert [s.step for s in rts_smooth(f.history)] == [r.step for r in f.history]
