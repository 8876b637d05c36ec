"""The fusion filter (paper Eq. 5-21) on exact data: tracking, transition matrix, gaps, refusals, gate."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_fusion_motion import Motion, sample

from tracker.fusion import FilterInputError, FilterOptions, FusionFilter

RATE_HZ = 120.0
FIX_EVERY = 72  # 600 ms at 120 Hz, the paper's cycle
MODELS = ("eq18", "eq20", "eq21")


def quat(r: Rotation) -> np.ndarray:
    return r.as_quat(scalar_first=True)


def orientation_error_deg(R_true: Rotation, flt: FusionFilter) -> float:
    return math.degrees((R_true * Rotation.from_matrix(flt.R_global_sensor).inv()).magnitude())


@pytest.fixture(scope="module")
def motion_samples():
    return sample(Motion(), RATE_HZ, 2400)  # 20 s


@pytest.mark.parametrize("model", MODELS)
def test_tracks_exact_motion_and_learns_biases(model, motion_samples):
    """Sensor circling a swaying source, tumbling at up to ~90 deg/s; exact IMU readings except constant
    biases (gyroscope 0.5 deg/s, a_net 0.05 m/s^2) the filter must learn; exact fixes every 600 ms
    (configured as nearly exact); the filter starts 1.5 cm, 3 cm/s and 2 deg off."""
    s = motion_samples
    n = s.t.size - 1
    bw = np.radians([0.5, -0.3, 0.4])
    ba = np.array([0.05, -0.03, 0.02])
    gyr = s.gyr_sensor + bw
    f_src = s.f_source_global - ba  # a_net,measured = a_net,true + b_a
    opts = FilterOptions(
        measurement_model=model,
        mag_position_noise=2e-4,
        mag_orientation_noise=math.radians(0.05),
        xi_noise=math.radians(0.05),
    )
    R0 = Rotation.from_rotvec([0.02, -0.03, 0.01]) * s.R[0]
    flt = FusionFilter(
        RATE_HZ,
        s.p_rel[0] + [0.01, -0.01, 0.005],
        quat(R0),
        velocity_mps=s.v_rel[0] + [0.03, 0.0, -0.02],
        options=opts,
    )
    pos_err, ori_err = [], []
    for k in range(1, n + 1):
        flt.predict(s.acc_sensor[k], gyr[k], f_src[k])
        if k % FIX_EVERY == 0:
            qk = quat(s.R[k])
            result = flt.update(s.p_rel[k], qk, qk)
            assert result.accepted and result.dof == 6
        pos_err.append(np.linalg.norm(flt.position_m - s.p_rel[k]))
        ori_err.append(orientation_error_deg(s.R[k], flt))
    last = slice(-600, None)  # the last 5 s
    assert max(pos_err[last]) < 1.5e-3
    assert max(ori_err[last]) < 0.02
    assert np.abs(np.degrees(flt.gyr_bias_radps - bw)).max() < 0.02
    assert np.abs(flt.acc_bias_mps2 - ba).max() < 0.01
    assert np.linalg.norm(flt.velocity_mps - s.v_rel[n]) < 3e-3
    assert flt.steps_since_update == n % FIX_EVERY


def test_dead_reckoning_is_second_order(motion_samples):
    """Noiseless, no update, 0.6 s: the nominal integration's error falls 4x per doubling of the rate."""
    errors = []
    for rate in (120.0, 240.0):
        n = int(0.6 * rate)
        s = sample(Motion(), rate, n)
        flt = FusionFilter(rate, s.p_rel[0], quat(s.R[0]), velocity_mps=s.v_rel[0])
        for k in range(1, n + 1):
            flt.predict(s.acc_sensor[k], s.gyr_sensor[k], s.f_source_global[k])
        errors.append(np.linalg.norm(flt.position_m - s.p_rel[n]))
    assert errors[0] < 1e-3
    assert 3.0 < errors[0] / errors[1] < 5.0


def perturbed(flt: FusionFilter, dx: np.ndarray) -> FusionFilter:
    """A copy of the filter's nominal state moved by the error dx (true = nominal (+) dx)."""
    nom = flt.nominal
    return FusionFilter(
        flt.rate_hz,
        nom.position_m + dx[0:3],
        Rotation.from_rotvec(dx[6:9]).as_matrix() @ nom.R_global_sensor,
        velocity_mps=nom.velocity_mps + dx[3:6],
        acc_bias_mps2=nom.acc_bias_mps2 + dx[9:12],
        gyr_bias_radps=nom.gyr_bias_radps + dx[12:15],
        options=flt.options,
    )


def error_between(a: FusionFilter, b: FusionFilter) -> np.ndarray:
    """b = a (+) dx: the 15 core error states."""
    dth = Rotation.from_matrix(b.R_global_sensor @ a.R_global_sensor.T).as_rotvec()
    return np.r_[
        b.position_m - a.position_m,
        b.velocity_mps - a.velocity_mps,
        dth,
        b.acc_bias_mps2 - a.acc_bias_mps2,
        b.gyr_bias_radps - a.gyr_bias_radps,
    ]


def test_transition_matches_numerical_jacobian():
    """A (Eq. 17, with our global orientation error) against the nominal propagation differentiated
    numerically: perturb each error state, propagate both, compare. A = I + dt F is first order, so
    entries agree to O(dt^2 |F|^2) ~ 1e-3; a wrong sign in F_v,theta (dt g = 0.08) or F_theta,bw (dt R)
    would not."""
    acc = np.array([1.0, -2.0, 9.5])
    gyr = np.array([0.8, -0.5, 1.2])
    f_src = np.array([0.3, 0.2, 9.9])
    R0 = Rotation.from_euler("ZYX", [40.0, 25.0, -30.0], degrees=True)
    opts = FilterOptions(store_history=True, history_max_steps=4)
    base = FusionFilter(RATE_HZ, [0.2, 0.1, 0.3], quat(R0), velocity_mps=[0.1, -0.2, 0.05], options=opts)
    base_after = perturbed(base, np.zeros(15))
    base_after.predict(acc, gyr, f_src)
    eps = 1e-6
    J = np.zeros((15, 15))
    for i in range(15):
        dx = np.zeros(15)
        dx[i] = eps
        other = perturbed(base, dx)
        other.predict(acc, gyr, f_src)
        J[:, i] = error_between(base_after, other) / eps
    A = base_after.history[-1].transition[:15, :15]
    assert np.abs(J - A).max() < 2e-3
    # the entries that carry the physics are really there
    assert np.abs(A[3:6, 6:9]).max() > 0.05
    assert np.abs(A[6:9, 12:15]).max() > 0.005


def test_a_gap_of_unknown_motion_forgets_the_velocity_and_widens_position_and_orientation():
    """predict_unknown_motion: one step counted as the gap's, the nominal velocity zero and its error
    uncorrelated with the rest (the motion in the gap is unknown), position and orientation widened
    by the given variances; its stored step is the transition G A that a smoother runs through."""
    from tracker.fusion.filter import N_CORE, P_IDX, TH_IDX, V_IDX

    opts = FilterOptions(store_history=True)
    u = (np.array([0.3, -0.2, 9.7]), np.array([0.4, 0.1, -0.3]), np.array([0.1, 0.0, 9.8]))
    start = ([0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0])
    f = FusionFilter(RATE_HZ, *start, options=opts, velocity_mps=[0.2, 0.1, 0])
    for _ in range(5):
        f.predict(*u)
    ref = FusionFilter(RATE_HZ, *start, options=opts, velocity_mps=[0.2, 0.1, 0])
    for _ in range(6):
        ref.predict(*u)  # one step of the same inputs, before the forgetting
    p_before = ref.position_m
    f.predict_unknown_motion(50, *u, 0.01, 0.25, 0.03)
    assert f.step == 5 + 50
    assert np.array_equal(f.velocity_mps, np.zeros(3))
    assert np.array_equal(f.position_m, p_before)
    P, Pr = f.core_covariance, ref.core_covariance
    assert np.allclose(P[V_IDX, V_IDX], 0.25 * np.eye(3))
    mask = np.ones(N_CORE, dtype=bool)
    mask[V_IDX] = False
    assert np.all(P[V_IDX][:, mask] == 0.0)  # the velocity error knows nothing of the rest
    assert np.allclose(np.diag(P)[P_IDX], np.diag(Pr)[P_IDX] + 0.01)
    assert np.allclose(np.diag(P)[TH_IDX], np.diag(Pr)[TH_IDX] + 0.03)
    rec = f.history[-1]
    G = np.eye(N_CORE)
    G[V_IDX, V_IDX] = 0.0
    assert rec.step == f.step and np.array_equal(rec.P_prior, P)
    assert np.allclose(rec.transition, G @ ref.history[-1].transition)
    with pytest.raises(FilterInputError, match="variances"):
        f.predict_unknown_motion(2, *u, -1.0, 0.0, 0.0)
    with pytest.raises(FilterInputError, match="steps"):
        f.predict_unknown_motion(0, *u, 0.0, 0.0, 0.0)


def test_gap_bridging_equals_single_steps():
    opts = FilterOptions()
    u = (np.array([0.3, -0.2, 9.7]), np.array([0.4, 0.1, -0.3]), np.array([0.1, 0.0, 9.8]))
    u_before = (np.array([0.2, -0.1, 9.8]), np.array([0.5, 0.0, -0.2]), np.array([0.0, 0.1, 9.8]))
    a = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0], options=opts)
    b = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0], options=opts)
    a.predict(*u_before)
    b.predict(*u_before)
    a.predict(*u, steps=7)
    for _ in range(7):
        b.predict(*u)
    assert a.step == b.step == 8
    assert np.array_equal(a.position_m, b.position_m)
    assert np.array_equal(a.R_global_sensor, b.R_global_sensor)
    assert np.array_equal(a.covariance, b.covariance)
    # and the gap did something: the covariance grew
    assert np.trace(a.pose_covariance) > np.trace(
        FusionFilter(RATE_HZ, [0.3, 0, 0.2], [1, 0, 0, 0]).pose_covariance
    )


def test_a_copy_is_independent_of_the_original():
    """The pipeline snapshots a filter with copy.copy at every sample and re-propagates from there:
    predicting or updating either one afterwards must leave the other as it was."""
    import copy

    u = (np.array([0.3, -0.2, 9.7]), np.array([0.4, 0.1, -0.3]), np.array([0.1, 0.0, 9.8]))
    a = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0])
    a.predict(*u)
    b = copy.copy(a)
    snap_b = snapshot(b)
    a.predict(*u)
    a.update([0.31, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    a.add_uncertainty(1e-4, 1e-3)
    assert_unchanged(b, snap_b)
    b.predict(*u)
    c = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0])
    c.predict(*u)
    c.predict(*u)
    assert np.array_equal(b.position_m, c.position_m) and np.array_equal(b.covariance, c.covariance)
    # with a stored history too: each copy its own (they shared one deque until 2026-12-24)
    h = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0],
                     options=FilterOptions(store_history=True))
    h.predict(*u)
    g = copy.copy(h)
    g.predict(*u)
    g.update([0.31, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    assert [r.step for r in h.history] == [1] and h.history[0].correction is None
    assert [r.step for r in g.history] == [1, 2] and g.history[1].correction is not None


def snapshot(flt: FusionFilter):
    return (flt.position_m, flt.velocity_mps, flt.R_global_sensor, flt.covariance, flt.step)


def assert_unchanged(flt: FusionFilter, snap) -> None:
    for a, b in zip(snapshot(flt), snap, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize(
    "args, what",
    [
        (([np.nan, 0, 9.8], [0, 0, 0], [0, 0, 9.8]), "acc_sensor_mps2"),
        (([0, 0, 9.8], [0, np.inf, 0], [0, 0, 9.8]), "gyr_sensor_radps"),
        (([0, 0, 9.8], [0, 0, 0], [0, 0, np.nan]), "f_source_global_mps2"),
        (([0, 0, 9.8], [0, 0], [0, 0, 9.8]), "gyr_sensor_radps"),
    ],
)
def test_predict_refuses_bad_input(args, what):
    flt = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0])
    flt.predict([0, 0, 9.8], [0.1, 0, 0], [0, 0, 9.8])
    snap = snapshot(flt)
    with pytest.raises(FilterInputError, match=what):
        flt.predict(*args)
    assert_unchanged(flt, snap)
    with pytest.raises(FilterInputError, match="steps"):
        flt.predict([0, 0, 9.8], [0, 0, 0], [0, 0, 9.8], steps=0)


def test_update_refuses_bad_input():
    flt = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0])  # eq21
    flt.predict([0, 0, 9.8], [0.1, 0, 0], [0, 0, 9.8])
    snap = snapshot(flt)
    q = [1.0, 0.0, 0.0, 0.0]
    cases = [
        (lambda: flt.update([np.nan, 0, 0], q, q), "position_m"),
        (lambda: flt.update([0.3, 0, 0.2], [np.nan, 0, 0, 1], q), "quat_global_sensor_mag"),
        (lambda: flt.update([0.3, 0, 0.2], q, None), "Xi"),
        (lambda: flt.update([0.3, 0, 0.2], None, q), "Psi"),
        (lambda: flt.update([0.3, 0, 0.2], q, [2.0, 0, 0, 0]), "norm"),
        (lambda: flt.update([0.3, 0, 0.2], q, q, cov_mag=-np.eye(6)), "positive definite"),
        (lambda: flt.update([0.3, 0, 0.2], q, q, cov_mag=np.full((6, 6), np.nan)), "cov_mag"),
        (lambda: flt.update([0.3, 0, 0.2], q, q, cov_xi=np.eye(2)), "3x3"),
    ]
    for call, what in cases:
        with pytest.raises(FilterInputError, match=what):
            call()
        assert_unchanged(flt, snap)
    assert math.isnan(flt.last_nis)


def test_gate_rejects_outlier_and_keeps_state():
    q = [1.0, 0.0, 0.0, 0.0]
    gated = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], q, options=FilterOptions(gate_probability=0.99))
    gated.predict([0, 0, 9.81], [0, 0, 0], [0, 0, 9.81])
    snap = snapshot(gated)
    result = gated.update([0.8, 0.0, 0.2], q, q)  # 50 cm off: metal near the sensor
    assert not result.accepted and result.nis > 16.8 and "gate" in result.reason
    assert gated.last_accepted is False and gated.rejected_updates == 1
    assert gated.steps_since_update is None
    assert_unchanged(gated, snap)
    ok = gated.update([0.301, 0.0, 0.2], q, q)
    assert ok.accepted and gated.last_nis == ok.nis < 16.8
    # the paper's method: no gate, the same outlier is taken
    open_ = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], q)
    assert open_.update([0.8, 0.0, 0.2], q, q).accepted
    # a 3-vector is gated at its own 99 % (11.34), not the fix's 16.8: a position measurement 3.7
    # sigma off along each axis (NIS 14) is refused
    from tracker.fusion.filter import P_IDX
    H = np.zeros((3, 15))
    H[:, P_IDX] = np.eye(3)
    std = np.sqrt(np.diag(gated.covariance[P_IDX, P_IDX]) + 1e-4)
    off = gated.update_linear(std * math.sqrt(14.0 / 3.0), H, np.eye(3) * 1e-4)
    assert off.dof == 3 and 11.34 < off.nis < 16.8 and not off.accepted


@pytest.mark.parametrize("model", MODELS)
def test_static_update_matches_closed_form(model):
    """One update with zero innovation from the initial covariance: each axis is the scalar fusion of
    prior and measurement, so the posterior variances have a closed form (no cross terms at the start)."""
    opts = FilterOptions(measurement_model=model)
    flt = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0], options=opts)
    q = [1.0, 0.0, 0.0, 0.0]
    flt.update([0.3, 0.0, 0.2], q, q)
    var_p = 1.0 / (opts.initial_position_std**-2 + opts.mag_position_noise**-2)
    r_psi, r_xi = opts.mag_orientation_noise**2, opts.xi_noise**2
    r_ori = {"eq18": r_psi, "eq20": r_xi, "eq21": 1.0 / (1.0 / r_psi + 1.0 / r_xi)}[model]
    var_th = 1.0 / (opts.initial_orientation_std**-2 + 1.0 / r_ori)
    expect = np.diag([var_p] * 3 + [var_th] * 3)
    np.testing.assert_allclose(flt.pose_covariance, expect, rtol=1e-9, atol=1e-15)
    assert flt.n == (21 if model == "eq18" else 24)


def test_fix_covariance_is_used():
    """A fix that says its position is 10x worse moves the estimate 100x less (small gain regime)."""
    q = [1.0, 0.0, 0.0, 0.0]
    moves = []
    for scale in (1.0, 10.0):
        flt = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], q, options=FilterOptions(initial_position_std=0.001))
        cov = np.diag([(0.01 * scale) ** 2] * 3 + [math.radians(3.0) ** 2] * 3)
        flt.update([0.31, 0.0, 0.2], q, q, cov_mag=cov)
        moves.append(flt.position_m[0] - 0.3)
    assert moves[0] / moves[1] == pytest.approx(100.0, rel=0.02)


def test_covariance_stays_symmetric_psd(motion_samples):
    s = motion_samples
    flt = FusionFilter(RATE_HZ, s.p_rel[0], quat(s.R[0]), velocity_mps=s.v_rel[0])
    for k in range(1, 721):
        flt.predict(s.acc_sensor[k], s.gyr_sensor[k], s.f_source_global[k])
        if k % FIX_EVERY == 0:
            flt.update(s.p_rel[k], quat(s.R[k]), quat(s.R[k]))
            P = flt.covariance
            assert np.array_equal(P, P.T)
            assert np.linalg.eigvalsh(P[:15, :15]).min() > 0  # the white magnetic states: R_v = 0, singular
    R = flt.R_global_sensor
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12


def test_history_is_bounded_and_complete(motion_samples):
    s = motion_samples
    opts = FilterOptions(store_history=True, history_max_steps=100)
    flt = FusionFilter(RATE_HZ, s.p_rel[0], quat(s.R[0]), velocity_mps=s.v_rel[0], options=opts)
    for k in range(1, 151):
        flt.predict(s.acc_sensor[k], s.gyr_sensor[k], s.f_source_global[k])
        if k % FIX_EVERY == 0:
            flt.update(s.p_rel[k], quat(s.R[k]), quat(s.R[k]))
    hist = flt.history
    assert len(hist) == 100 and hist[0].step == 51 and hist[-1].step == 150
    for rec in hist:
        assert rec.transition.shape == (15, 15) and rec.P_prior.shape == (15, 15)
        if rec.step % FIX_EVERY == 0:
            assert rec.correction is not None
            assert np.trace(rec.P_post[:15, :15]) < np.trace(rec.P_prior[:15, :15])
            assert not np.array_equal(rec.post.position_m, rec.prior.position_m)
        else:
            assert rec.correction is None and rec.P_post is rec.P_prior
    # A_k links the stored covariances: P_prior(k) = A_k P_post(k-1) A_k^T + Q on the core states
    k = 60 - hist[0].step
    A = hist[k].transition[:15, :15]
    pred = A @ hist[k - 1].P_post[:15, :15] @ A.T
    Q = hist[k].P_prior[:15, :15] - pred
    assert np.abs(Q - np.diag(np.diag(Q))).max() < 1e-15
    assert np.diag(Q).min() >= 0
    assert FusionFilter(RATE_HZ, s.p_rel[0], quat(s.R[0])).history == ()


def test_reset_jacobian_matches_numerical():
    """The orientation reset map dth' = Log(Exp(dth) Exp(-dth_hat)), differentiated at dth = dth_hat."""
    from tracker.fusion.filter import reset_jacobian

    dth_hat = np.array([0.05, -0.08, 0.03])
    eps = 1e-7
    J = np.zeros((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        plus = (Rotation.from_rotvec(dth_hat + d) * Rotation.from_rotvec(-dth_hat)).as_rotvec()
        minus = (Rotation.from_rotvec(dth_hat - d) * Rotation.from_rotvec(-dth_hat)).as_rotvec()
        J[:, i] = (plus - minus) / (2 * eps)
    G = reset_jacobian(dth_hat)
    assert np.abs(J - G).max() < 2e-3  # exact up to third-order BCH terms, |dth_hat|^2 / 12
    assert np.abs(J - np.eye(3)).max() > 0.03  # and the term matters at this size


def test_hot_path_quaternion_matrix_and_cross_equal_scipy_and_numpy():
    from tracker.so3 import cross3, matrix_from_quat

    rng = np.random.default_rng(11)
    for q in list(Rotation.random(2000, random_state=3).as_quat(scalar_first=True)) + [
        np.array([1.0, 0, 0, 0]), np.array([0, 1.0, 0, 0]), np.array([0.5, 0.5, 0.5, 0.5]) * 1.001,
    ]:
        np.testing.assert_allclose(matrix_from_quat(q), Rotation.from_quat(q, scalar_first=True).as_matrix(),
                                   atol=2e-15, rtol=0)
    for a, b in rng.normal(size=(2000, 2, 3)) * 10.0:
        assert np.array_equal(cross3(a, b), np.cross(a, b))


def test_exp_so3_equals_scipy():
    from tracker.so3 import exp_so3

    rng = np.random.default_rng(5)
    for phi in [
        np.zeros(3),
        np.array([1e-6, -2e-6, 3e-7]),
        np.array([5e-5, 0.0, 5e-5]),
        *rng.normal(0, 1.0, (20, 3)),
    ]:
        np.testing.assert_allclose(exp_so3(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-15, rtol=0)


def test_update_linear_position_only_closed_form():
    """A position-only measurement through the general entry: per-axis scalar fusion again, and the
    same numbers as the fix update would give for position with the orientation left alone."""
    opts = FilterOptions()
    flt = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0], options=opts)
    H = np.zeros((3, 15))
    H[:, 0:3] = np.eye(3)
    r = 0.004**2
    result = flt.update_linear([0.002, -0.001, 0.0], H, r * np.eye(3))
    prior = opts.initial_position_std**2
    gain = prior / (prior + r)
    np.testing.assert_allclose(flt.position_m, [0.3 + gain * 0.002, -gain * 0.001, 0.2], atol=1e-15)
    np.testing.assert_allclose(np.diag(flt.pose_covariance)[:3], prior * r / (prior + r), rtol=1e-12)
    assert result.accepted and result.nis == pytest.approx((0.002**2 + 0.001**2) / (prior + r))
    with pytest.raises(FilterInputError, match="H_core"):
        flt.update_linear([0.0, 0.0, 0.0], np.zeros((3, 14)), np.eye(3))


def test_update_linear_holding_the_velocity_is_a_consider_update():
    """hold=V_IDX: after a predict has correlated position and velocity, a position measurement
    moves the position (by the same gain as without the hold) but not the velocity, and P is the
    Joseph form of that gain with its velocity rows zeroed: symmetric, positive definite, the
    velocity's own block unchanged by the measurement."""
    from tracker.fusion.filter import P_IDX, TH_IDX, V_IDX, reset_jacobian

    flt = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0])
    flt.predict([0.2, 0.0, 9.81], [0.0, 0.0, 0.0], [0.0, 0.0, 9.81], steps=24)
    H = np.zeros((3, 15))
    H[:, P_IDX] = np.eye(3)
    R = 0.004**2 * np.eye(3)
    z = np.array([0.002, -0.001, 0.003])
    free, held = copy.copy(flt), copy.copy(flt)
    P = flt.core_covariance
    assert abs(P[0, 3]) > 1e-9  # the predict correlated x with v_x
    free.update_linear(z, H, R)
    held.update_linear(z, H, R, hold=V_IDX)
    np.testing.assert_array_equal(held.velocity_mps, flt.velocity_mps)
    assert not np.allclose(free.velocity_mps, flt.velocity_mps)
    np.testing.assert_allclose(held.position_m, free.position_m, atol=1e-15)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    K[V_IDX, :] = 0.0
    IKH = np.eye(15) - K @ H
    G = np.eye(15)  # the orientation's reset after the injection (the update moves it by correlation)
    G[TH_IDX, TH_IDX] = reset_jacobian(K[TH_IDX] @ z)
    expected = G @ (IKH @ P @ IKH.T + K @ R @ K.T) @ G.T
    np.testing.assert_allclose(held.core_covariance, expected, rtol=1e-9, atol=1e-20)
    np.testing.assert_allclose(held.core_covariance[V_IDX, V_IDX], P[V_IDX, V_IDX], rtol=1e-12)
    assert np.linalg.eigvalsh(held.core_covariance).min() > 0


def test_pose_record():
    from tracker.pose import PoseFlags

    q_src = Rotation.from_euler("Z", 90, degrees=True)
    flt = FusionFilter(RATE_HZ, [0.3, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0])
    pose = flt.pose("upper_arm", 240, quat(q_src))
    assert pose.flags & PoseFlags.PREDICTION_ONLY and pose.since_magnetic_s == math.inf
    assert pose.time_s == 2.0 and pose.covariance.shape == (6, 6)
    np.testing.assert_allclose(pose.position_source_m, [0.0, -0.3, 0.2], atol=1e-15)
    flt.predict([0, 0, 9.81], [0, 0, 0], [0, 0, 9.81], steps=12)
    flt.update([0.3, 0.0, 0.2], [1, 0, 0, 0], [1, 0, 0, 0])
    flt.predict([0, 0, 9.81], [0, 0, 0], [0, 0, 9.81], steps=6)
    pose = flt.pose("upper_arm", 258, quat(q_src))
    assert pose.flags == PoseFlags.NONE and pose.since_magnetic_s == pytest.approx(0.05)
    assert pose.innovation_nis == flt.last_nis
