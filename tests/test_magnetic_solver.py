"""The 6-DOF solution: exact on noiseless fields, efficient (at the Cramer-Rao bound) with noise, the
hemisphere resolved by the prediction, two-coil solutions, bad input flagged, and paper Eq. 7."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracker.coil_model import CoilSet
from tracker.magnetic.options import MagneticOptions
from tracker.magnetic.solver import MagneticFlags, Prediction, fix_to_global, solve_matrix

DISTANCES_M = (0.10, 0.15, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80)


def _poses(n, r_m, seed, upper=False):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    if upper:
        u[:, 2] = np.abs(u[:, 2])
    return u * r_m, Rotation.random(n, random_state=rng)


def _measure(coils, q, rot, currents=(1.5, 1.5, 1.5)):
    """M = R^T S(q): column k = coil k's field at the sensor, in the sensor frame."""
    return rot.inv().as_matrix() @ coils.field_matrix_T(q, currents)


def _errors(fix, q, rot):
    return (
        np.linalg.norm(fix.q_source_m - q),
        np.degrees(np.linalg.norm((fix.R_source_sensor * rot.inv()).as_rotvec())),
    )


@pytest.mark.parametrize("model,tol_mm,tol_deg", [("dipole", 0.01, 0.01), ("loop", 0.1, 0.01)])
def test_noiseless_fix_is_exact_at_all_distances(model, tol_mm, tol_deg):
    coils = CoilSet(model=model)
    opts = MagneticOptions(coil_model=model)
    for i, r in enumerate(DISTANCES_M):
        qs, rots = _poses(12, r, seed=10 + i)
        for q, rot in zip(qs, rots, strict=True):
            pred = Prediction(q + 0.01)
            fix = solve_matrix(_measure(coils, q, rot), None, coils, opts, prediction=pred)
            e_m, e_deg = _errors(fix, q, rot)
            assert fix.ok and fix.flags & ~MagneticFlags.OUTSIDE_HEMISPHERE == MagneticFlags.NONE
            assert e_m * 1e3 < tol_mm and e_deg < tol_deg, (r, q, e_m, e_deg)


def test_calibrated_gains_and_misalignment_are_used():
    axes = Rotation.from_rotvec([0.02, -0.03, 0.01]).as_matrix() @ np.array(
        [[1.0, 0.01, -0.02], [0.0, 1.0, 0.015], [0.0, 0.0, 1.0]]
    )
    truth = CoilSet(gain=(1.03, 0.96, 1.01), axes=axes)
    qs, rots = _poses(10, 0.25, seed=3, upper=True)
    for q, rot in zip(qs, rots, strict=True):
        m = _measure(truth, q, rot, (1.4, 1.5, 1.6))
        fix = solve_matrix(m, None, truth, currents_a=(1.4, 1.5, 1.6))
        e_m, e_deg = _errors(fix, q, rot)
        assert e_m < 1e-7 and e_deg < 1e-5
        # the nominal coils cannot explain the same data: the residual shows it
        nominal = solve_matrix(m, None, CoilSet(), currents_a=(1.4, 1.5, 1.6))
        assert nominal.residual_nis > 100 * max(fix.residual_nis, 1e-6)


def test_dipole_model_on_loop_fields_shows_the_known_bias():
    """reference/magnetic.md sec. 1: about 10.6 mm at 10 cm, 1.2 mm at 80 cm; the loop model removes it."""
    coils = CoilSet(model="loop")
    dipole = MagneticOptions(coil_model="dipole")
    for r, expect_mm in ((0.10, 10.6), (0.20, 5.6), (0.80, 1.2)):
        qs, rots = _poses(40, r, seed=int(r * 100), upper=True)
        errs = [_errors(solve_matrix(_measure(coils, q, R), None, coils, dipole), q, R)[0]
                for q, R in zip(qs, rots, strict=True)]
        rms_mm = np.sqrt(np.mean(np.square(errs))) * 1e3
        assert rms_mm == pytest.approx(expect_mm, rel=0.2)


@pytest.mark.parametrize("r_m,sigma_T", [(0.10, 50e-9), (0.20, 50e-9), (0.40, 5e-9), (0.70, 1e-9)])
def test_single_fix_rms_is_at_the_cramer_rao_bound(r_m, sigma_T):
    coils = CoilSet()
    opts = MagneticOptions(mag_noise_T=sigma_T)
    rng = np.random.default_rng(int(r_m * 1000))
    qs, rots = _poses(150, r_m, seed=int(r_m * 100) + 1)
    err2_q, err2_a, crb_q, crb_a = [], [], [], []
    for q, rot in zip(qs, rots, strict=True):
        m = _measure(coils, q, rot)
        bound = solve_matrix(m, None, coils, opts, prediction=Prediction(q)).cov6
        fix = solve_matrix(m + rng.normal(scale=sigma_T, size=(3, 3)), None, coils, opts,
                           prediction=Prediction(q))
        assert fix.ok
        err2_q.append(np.sum((fix.q_source_m - q) ** 2))
        err2_a.append(np.sum((fix.R_source_sensor * rot.inv()).as_rotvec() ** 2))
        crb_q.append(np.trace(bound[:3, :3]))
        crb_a.append(np.trace(bound[3:, 3:]))
    assert np.sqrt(np.mean(err2_q) / np.mean(crb_q)) == pytest.approx(1.0, abs=0.3)
    assert np.sqrt(np.mean(err2_a) / np.mean(crb_a)) == pytest.approx(1.0, abs=0.3)


def test_the_fix_covariance_matches_the_reference_bound():
    """reference/magnetic.md sec. 2: 6-DOF position RMS 4.8 mm, orientation 2.7 deg at 20 cm, 50 nT."""
    coils = CoilSet()
    qs, rots = _poses(100, 0.20, seed=7)
    cov = [solve_matrix(_measure(coils, q, R), None, coils, prediction=Prediction(q)).cov6
           for q, R in zip(qs, rots, strict=True)]
    pos_mm = np.sqrt(np.mean([np.trace(c[:3, :3]) for c in cov])) * 1e3
    ori_deg = np.degrees(np.sqrt(np.mean([np.trace(c[3:, 3:]) for c in cov])))
    assert pos_mm == pytest.approx(4.8, rel=0.1)
    assert ori_deg == pytest.approx(2.7, rel=0.1)


def test_hemisphere_crossing_with_a_good_prediction_never_flips():
    coils = CoilSet()
    opts = MagneticOptions(hemisphere=(0.0, 0.0, 1.0))
    rng = np.random.default_rng(5)
    rot = Rotation.from_rotvec([0.4, -0.2, 1.0])
    flipped_without = 0
    for z in np.linspace(0.25, -0.25, 51):  # through the plane z = 0 of the hemisphere vector
        q = np.array([0.15, -0.25, z])
        m = _measure(coils, q, rot)
        pred = Prediction(q + rng.normal(scale=0.01, size=3), cov_m2=np.eye(3) * 0.02**2)
        fix = solve_matrix(m, None, coils, opts, prediction=pred)
        assert np.linalg.norm(fix.q_source_m - q) < 1e-6, z
        assert not fix.flags & MagneticFlags.HEMISPHERE_FLIPPED
        assert bool(fix.flags & MagneticFlags.OUTSIDE_HEMISPHERE) == (z < -1e-9)
        plain = solve_matrix(m, None, coils, opts)
        flipped_without += np.linalg.norm(plain.q_source_m + q) < 1e-6 and z < 0
    assert flipped_without == 25  # without the prediction the configured hemisphere wins below the plane


def test_an_unsure_prediction_on_the_other_side_is_flagged():
    coils = CoilSet()
    q = np.array([0.3, 0.1, 0.02])  # close to the hemisphere plane
    rot = Rotation.from_rotvec([0.1, 0.2, 0.3])
    pred = Prediction(np.array([0.0, 0.0, -0.05]), cov_m2=np.eye(3) * 0.3**2)  # below, very unsure
    fix = solve_matrix(_measure(coils, q, rot), None, coils, prediction=pred)
    assert fix.flags & MagneticFlags.HEMISPHERE_FLIPPED
    assert np.linalg.norm(fix.q_source_m - q) < 1e-6  # the hemisphere vector decided


@pytest.mark.parametrize("missing", [0, 1, 2])
def test_two_coils_solve_with_a_prediction(missing):
    coils = CoilSet()
    qs, rots = _poses(8, 0.3, seed=20 + missing, upper=True)
    for q, rot in zip(qs, rots, strict=True):
        m = _measure(coils, q, rot)
        m[:, missing] = np.nan  # the coil failed
        # two coils cannot tell a position from its mirror image in the plane of their axes; only a
        # prediction nearer the truth than the mirror can (some poses lie 8 mm from the plane)
        pred = Prediction(q + 0.002, cov_m2=np.eye(3) * 0.005**2, R_source_sensor=rot)
        fix = solve_matrix(m, None, coils, prediction=pred)
        e_m, e_deg = _errors(fix, q, rot)
        assert fix.ok and fix.flags & MagneticFlags.COIL_MISSING
        assert fix.coils_used == tuple(k for k in range(3) if k != missing)
        assert e_m < 1e-6 and e_deg < 1e-4
        assert np.all(np.isfinite(fix.cov6))
        unsure = solve_matrix(m, None, coils)
        assert unsure.flags & MagneticFlags.HEMISPHERE_AMBIGUOUS and unsure.residual_nis < 1e-6


def test_bad_input_gives_flags_not_exceptions():
    coils = CoilSet()
    q, rot = np.array([0.2, 0.1, 0.3]), Rotation.from_rotvec([0.3, 0.2, 0.1])
    good = _measure(coils, q, rot)
    one_col = np.full((3, 3), np.nan)
    one_col[:, 0] = good[:, 0]
    cases = [np.full((3, 3), np.nan), np.full((3, 3), np.inf), one_col, np.zeros((3, 3)),
             np.full((3, 3), 1e30), good * 0 + 1e-30]
    for m in cases:
        fix = solve_matrix(m, None, coils)
        assert fix.flags & (MagneticFlags.NO_SOLUTION | MagneticFlags.NOT_CONVERGED), m
        assert not fix.ok
    # a column with a broken covariance is left out, the rest still solves (with a prediction)
    cov = np.stack([np.eye(3) * 50e-9**2] * 3)
    cov[2] = np.nan
    fix = solve_matrix(good, cov, coils, prediction=Prediction(q, R_source_sensor=rot))
    assert fix.ok and fix.coils_used == (0, 1)
    assert np.linalg.norm(fix.q_source_m - q) < 1e-6


def test_fix_to_global_is_paper_eq_7():
    coils = CoilSet()
    q, rot = np.array([0.06, -0.05, 0.45]), Rotation.from_rotvec([0.2, -0.1, 0.4])  # the T1 sensor
    fix = solve_matrix(_measure(coils, q, rot), None, coils, prediction=Prediction(q))
    phi = Rotation.from_rotvec([0.3, 0.5, -1.2])  # the source's orientation in G
    q_g, r_g, cov_g = fix_to_global(fix, phi)
    np.testing.assert_allclose(q_g, phi.apply(fix.q_source_m), atol=1e-15)
    np.testing.assert_allclose((r_g * (phi * rot).inv()).magnitude(), 0.0, atol=1e-9)
    # the covariance follows the errors: a source-frame error e_M is the global error Phi e_M
    rng = np.random.default_rng(0)
    for e_m in rng.normal(scale=1e-3, size=(5, 3)):
        r_true_g = phi * Rotation.from_rotvec(e_m) * fix.R_source_sensor
        e_g = (r_true_g * r_g.inv()).as_rotvec()
        np.testing.assert_allclose(e_g, phi.apply(e_m), atol=1e-12)
    b = np.kron(np.eye(2), phi.as_matrix())
    np.testing.assert_allclose(cov_g, b @ fix.cov6 @ b.T, rtol=1e-12, atol=1e-20)
    assert np.trace(cov_g) == pytest.approx(np.trace(fix.cov6), rel=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(cov_g), np.linalg.eigvalsh(fix.cov6), rtol=1e-9)


def test_left_jacobian_is_the_first_order_map_on_both_branches():
    """Exp(delta + e) = Exp(J_l e) Exp(delta) to first order, for the closed form and the series."""
    from tracker.magnetic.solver import _left_jacobian

    rng = np.random.default_rng(7)
    for scale in (1e-6, 1e-3, 0.3, 2.0):
        delta = rng.normal(size=3) * scale
        e = rng.normal(size=3) * 1e-7
        lhs = Rotation.from_rotvec(delta + e) * Rotation.from_rotvec(delta).inv()
        np.testing.assert_allclose(lhs.as_rotvec(), _left_jacobian(delta) @ e, rtol=1e-5, atol=1e-13)


def test_refinement_jacobian_matches_differences_and_angle_matches_scipy():
    from tracker.magnetic.solver import _Refinement, _rotation_angle_rad

    coils = CoilSet()
    rng = np.random.default_rng(8)
    r0 = Rotation.random(random_state=rng).as_matrix()
    q = np.array([0.12, -0.2, 0.25])
    meas = r0.T @ coils.field_matrix_T(q, (1.5, 1.5, 1.5)) + rng.normal(scale=1e-8, size=(3, 3))
    whiten = np.broadcast_to(np.eye(3) / 3e-9, (3, 3, 3))
    prob = _Refinement(coils, np.array([1.5, 1.5, 1.5]), [0, 1, 2], whiten, meas, r0)
    x = np.concatenate([q + 1e-3, [0.01, -0.02, 0.005]])
    jac = prob.jacobian(x)
    fd = np.empty_like(jac)
    for j in range(6):
        h = np.zeros(6)
        h[j] = 1e-7
        fd[:, j] = (prob.residual(x + h) - prob.residual(x - h)) / 2e-7
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    np.testing.assert_array_equal(prob.jacobian(x), jac)  # the cached one is the same
    for r in Rotation.random(20, random_state=rng):
        r_small = Rotation.from_rotvec(r.as_rotvec() * 1e-9)
        for rot in (r, r_small):
            assert _rotation_angle_rad(rot.as_matrix()) == pytest.approx(rot.magnitude(), rel=1e-9, abs=1e-15)
