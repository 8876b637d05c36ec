"""The joint model (PipelineOptions.joint, tracker.fusion.joint): its fit, its Jacobian, what it does."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracker.evaluation.table import run_scenario
from tracker.fusion.filter import FusionFilter
from tracker.fusion.joint import JointFit, JointGeometry, JointOptions, joint_measurement
from tracker.pipeline import Pipeline, method_options
from tracker.replay import options_for_profile

H_M = np.array([-0.13, -0.09, -0.05])  # a hip in the source's frame
D_M = np.array([0.06, -0.02, -0.36])  # a thigh sensor in its own frame


def _observations(n, rng, sensor_axes=None, noise_m=0.0):
    for _ in range(n):
        R_m = Rotation.from_rotvec(rng.normal(0, 0.1, 3)).as_matrix()
        turn = rng.normal(0, 0.5, 3) if sensor_axes is None else sensor_axes * rng.normal(0, 0.5)
        R_s = R_m @ Rotation.from_rotvec(turn).as_matrix()
        yield R_m, R_s, R_m @ H_M + R_s @ D_M + rng.normal(0, noise_m, 3)


def test_the_fit_finds_the_joint_and_says_when_the_model_holds():
    rng = np.random.default_rng(0)
    fit = JointFit(JointOptions(min_cycles=10))
    for k, (R_m, R_s, p) in enumerate(_observations(30, rng, noise_m=0.002)):
        fit.add(R_m, R_s, p)
        assert (fit.geometry is None) == (k + 1 < 10)
    g = fit.geometry
    assert np.allclose(g.h_m, H_M, atol=0.003) and np.allclose(g.d_m, D_M, atol=0.003)
    assert 0.001 < fit.residual_m < 0.003  # the noise, 2 mm per axis
    assert g.std_m == pytest.approx(0.01 + fit.residual_m)
    # positions that no joint explains (a free hand): the residual is large, the model is off
    free = JointFit(JointOptions(min_cycles=10))
    for R_m, R_s, _p in _observations(30, rng):
        free.add(R_m, R_s, rng.normal(0, 0.2, 3))
    assert free.residual_m > 0.05 and free.geometry is None
    # a sensor that has not turned relative to the source shows nothing of the joint: not used
    rest = JointFit(JointOptions(min_cycles=10))
    R_m, R_s, p = next(_observations(1, rng))
    for _ in range(30):
        rest.add(R_m, R_s, p + rng.normal(0, 0.002, 3))
    assert rest.rank == 3 and rest.residual_m < 0.003 and rest.geometry is None
    # a non-finite observation is left out, not taken in
    fit.add(np.full((3, 3), np.nan), np.eye(3), np.zeros(3))
    assert fit.cycles == 30


def test_a_joint_that_only_flexes_is_still_predicted():
    """A hip that turns about one axis leaves h and d along it undetermined (only their sum shows);
    the minimum-norm fit predicts the positions of that motion all the same."""
    rng = np.random.default_rng(1)
    axis = np.array([0.0, 1.0, 0.0])
    fit = JointFit(JointOptions(min_cycles=5))
    for R_m, R_s, p in _observations(40, rng, sensor_axes=axis):
        fit.add(R_m, R_s, p)
    g = fit.geometry
    assert fit.residual_m < 1e-6  # the sums' rounding
    for R_m, R_s, p in _observations(10, rng, sensor_axes=axis):
        assert np.allclose(R_m @ np.array(g.h_m) + R_s @ np.array(g.d_m), p, atol=1e-6)


def test_the_fit_forgets_a_sensor_that_slipped():
    rng = np.random.default_rng(2)
    fit = JointFit(JointOptions(min_cycles=5, memory_cycles=20.0, max_residual_m=1.0))
    for R_m, R_s, p in _observations(100, rng):
        fit.add(R_m, R_s, p)
    moved = D_M + np.array([0.0, 0.0, 0.05])
    for R_m, R_s, _p in _observations(200, rng):
        fit.add(R_m, R_s, R_m @ H_M + R_s @ moved)
    assert np.allclose(fit.geometry.d_m, moved, atol=1e-3)


def test_the_joint_measurements_jacobian_matches_finite_differences():
    """The model says h(x) = model(R_GS) - p = 0; joint_measurement gives z = h(x^) and H = -dh/ddx
    (0 = h(x^ + dx) ~ z - H dx), with the filter's errors p = p^ + dp, R = Exp(dtheta) R^."""
    rng = np.random.default_rng(3)
    geometry = JointGeometry(tuple(H_M), tuple(D_M), 0.01)
    lever = np.array([0.0, 0.0, 0.07])
    R_m = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    q = Rotation.from_rotvec(rng.normal(0, 0.5, 3)).as_quat(scalar_first=True)
    filt = FusionFilter(120.0, rng.normal(0, 0.3, 3), q)
    p_hat, R_hat = filt.position_m, filt.R_global_sensor
    z, H = joint_measurement(p_hat, R_hat, R_m, geometry, lever)

    def h(p, R):
        model, _ = joint_measurement(np.zeros(3), R, R_m, geometry, lever)
        return model - p

    assert np.allclose(z, h(p_hat, R_hat))
    eps = 1e-6
    numeric = np.zeros_like(H)
    for j in range(15):
        dx = np.zeros(15)
        dx[j] = eps
        R = Rotation.from_rotvec(dx[6:9]).as_matrix() @ R_hat
        numeric[:, j] = (h(p_hat + dx[0:3], R) - h(p_hat, R_hat)) / eps
    assert np.allclose(H, -numeric, atol=1e-6)


def test_bad_joint_options_are_refused_by_name():
    for field, value in (("min_cycles", 0), ("noise_m", -1.0), ("max_residual_m", float("nan"))):
        options = replace(method_options("tight-joint"), joint=replace(JointOptions(), **{field: value}))
        with pytest.raises(ValueError, match=f"joint.{field}"):
            Pipeline(1, {2: "thigh"}, options)


def test_the_thigh_hangs_from_the_hip_and_the_walking_arm_does_not():
    """Thigh walking: the joint model holds (the fit's residual a few mm), is applied, and the
    position error falls by a quarter; arm walking: the shoulder rides on a turning trunk, the
    residual stays above the limit and the model is not used."""
    joint = options_for_profile(method_options("tight-joint"), "paper")
    still = replace(joint, joint=None)
    counts = {}
    joint_position = Pipeline.joint_position

    def count(self, filt, index, R_gm, geometry):
        applied = joint_position(self, filt, index, R_gm, geometry)
        counts[id(self)] = counts.get(id(self), 0) + applied
        return applied

    Pipeline.joint_position = count
    try:
        (thigh_joint,) = run_scenario("thigh_walking", 0, "paper", joint)
        n_thigh = sum(counts.values())
        counts.clear()
        (arm_joint,) = run_scenario("arm_walking", 0, "paper", joint)
        n_arm = sum(counts.values())
    finally:
        Pipeline.joint_position = joint_position
    (thigh_still,) = run_scenario("thigh_walking", 0, "paper", still)
    (arm_still,) = run_scenario("arm_walking", 0, "paper", still)
    assert n_thigh > 150 and n_arm < 0.2 * n_thigh, (n_thigh, n_arm)  # measured 243 and 0
    assert thigh_joint.position_rms_mm < 0.85 * thigh_still.position_rms_mm  # 11.2 against 15.1 mm
    assert thigh_joint.orientation_rms_deg < 1.05 * thigh_still.orientation_rms_deg  # 1.05, 1.05 deg
    assert arm_joint.position_rms_mm < 1.05 * arm_still.position_rms_mm  # 10.5, 10.5 mm
