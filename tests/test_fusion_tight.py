"""The per-pulse (tightly coupled) measurement: Jacobians against the nonlinear model, tracking a moving
sensor from pulse fields alone, the hemisphere carried by the state through z = 0, refusals, the gate."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_fusion_motion import Motion, sample

from tracker.coil_model import CoilSet
from tracker.fusion import FilterInputError, FilterOptions, FusionFilter
from tracker.fusion.filter import NominalState
from tracker.fusion.gating import chi2_gate
from tracker.fusion.smoother import inject
from tracker.fusion.tight import TightOptions, apply_pulse, field_model, pulse_current_a, pulse_measurement
from tracker.magnetic.demodulation import PulseField, PulseFlags
from tracker.magnetic.options import MagneticOptions

RATE_HZ = 120.0
CYCLE = 72  # 600 ms
SLOT = 12  # 100 ms: pulse 60 ms + gap 40 ms
MID = 4  # sample nearest a 60 ms pulse's middle (3.6 samples after switch-on)
R_LEVER = np.array([0.01, -0.02, 0.07])
# Calibrated coils: unequal gains, axes a degree or two off orthogonal.
AXES = Rotation.from_rotvec([0.02, -0.01, 0.03]).as_matrix() @ np.array(
    [[1.0, 0.02, -0.01], [0.0, 1.0, 0.03], [0.0, 0.0, 1.0]]
)
COILS = CoilSet(gain=(1.02, 0.97, 1.01), axes=AXES)
PRECISE_SOURCE = TightOptions(source_orientation_std_rad=math.radians(0.1))  # the tests' R_GM is exact


def truth_field(p_prime, R_gs, R_gm, coil, current=1.5, coils=COILS):
    """Straight from coil_model: the field of ``coil`` at the sensor, in the sensor frame."""
    s = R_gm.T @ (p_prime + R_gm @ R_LEVER)
    return R_gs.T @ R_gm @ coils.field_T(s, coil, current)


def pulse(coil, index, field_T, sigma_T=2e-9, current=1.5, flags=PulseFlags.NONE):
    return PulseField(
        coil=coil,
        cycle=index // CYCLE,
        index=index,
        time_s=index / RATE_HZ,
        field_T=np.asarray(field_T, float),
        cov_T2=sigma_T**2 * np.eye(3),
        n_used=5,
        flags=flags,
        current_a=current,
    )


@pytest.mark.parametrize("model", ["loop", "dipole"])
def test_jacobians_match_finite_differences(model):
    """H_core against central differences of the full model with the state perturbed as the filter injects
    (p + dp, Exp(dtheta) R, ...), and H_source against perturbing R_GM = Exp(phi) R_GM; at 12 to 40 cm."""
    coils = COILS.with_model(model)
    rng = np.random.default_rng(3)
    for trial in range(6):
        u = rng.normal(size=3)
        p_prime = u / np.linalg.norm(u) * (0.12 + 0.05 * trial)
        R_gs = Rotation.random(random_state=10 + trial).as_matrix()
        R_gm = Rotation.random(random_state=20 + trial).as_matrix()
        nom = NominalState(
            p_prime, rng.normal(size=3), R_gs, rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.01
        )
        for coil in range(3):
            f = pulse(coil, 100, np.zeros(3))
            m = pulse_measurement(f, nom, R_gm, R_LEVER, coils, 1.5)
            eps = 1e-6
            H_fd = np.empty((3, 15))
            for j in range(15):
                dx = np.zeros(15)
                dx[j] = eps
                hi, lo = inject(nom, dx), inject(nom, -dx)
                z_hi = truth_field(hi.position_m, hi.R_global_sensor, R_gm, coil, coils=coils)
                z_lo = truth_field(lo.position_m, lo.R_global_sensor, R_gm, coil, coils=coils)
                H_fd[:, j] = (z_hi - z_lo) / (2 * eps)
            scale = np.abs(H_fd).max()
            np.testing.assert_allclose(m.H_core, H_fd, atol=1e-6 * scale)
            assert np.all(m.H_core[:, 3:6] == 0) and np.all(m.H_core[:, 9:15] == 0)
            np.testing.assert_allclose(
                m.predicted_T, truth_field(p_prime, R_gs, R_gm, coil, coils=coils), rtol=1e-12
            )

            fm = field_model(p_prime, R_gs, R_gm, R_LEVER, coils, coil, 1.5)
            Hs_fd = np.empty((3, 3))
            for j in range(3):
                d = np.zeros(3)
                d[j] = eps
                z_hi = truth_field(
                    p_prime, R_gs, Rotation.from_rotvec(d).as_matrix() @ R_gm, coil, coils=coils
                )
                z_lo = truth_field(
                    p_prime, R_gs, Rotation.from_rotvec(-d).as_matrix() @ R_gm, coil, coils=coils
                )
                Hs_fd[:, j] = (z_hi - z_lo) / (2 * eps)
            np.testing.assert_allclose(fm.H_source, Hs_fd, atol=1e-6 * np.abs(Hs_fd).max())


def test_measurement_noise_adds_source_orientation_and_gain_terms():
    R_gm = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    nom = NominalState(np.array([0.2, 0.1, 0.2]), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))
    f = pulse(1, 0, np.zeros(3), sigma_T=3e-9)
    bare = pulse_measurement(f, nom, R_gm, R_LEVER, COILS, 1.5, TightOptions(0.0, 0.0))
    np.testing.assert_allclose(bare.R_T2, f.cov_T2)
    sig = math.radians(2.0)
    with_src = pulse_measurement(f, nom, R_gm, R_LEVER, COILS, 1.5, TightOptions(sig, 0.0))
    H_s = field_model(nom.position_m, nom.R_global_sensor, R_gm, R_LEVER, COILS, 1, 1.5).H_source
    np.testing.assert_allclose(with_src.R_T2, f.cov_T2 + sig**2 * H_s @ H_s.T, rtol=1e-12)
    with_gain = pulse_measurement(f, nom, R_gm, R_LEVER, COILS, 1.5, TightOptions(0.0, 0.01))
    np.testing.assert_allclose(
        np.diag(with_gain.R_T2 - f.cov_T2), (0.01 * np.linalg.norm(bare.predicted_T)) ** 2
    )


def run_tight(
    motion: Motion,
    seconds: float,
    start_error: np.ndarray,
    dth0: np.ndarray,
    options: TightOptions = PRECISE_SOURCE,
):
    """Exact IMU readings of ``motion``, a fixed, tilted source, a pulse X, Y, Z per cycle at its own sample
    (fields straight from coil_model, noiseless). Returns truth and filtered p' and orientation errors."""
    n = int(seconds * RATE_HZ)
    s = sample(motion, RATE_HZ, n)
    R_gm = Rotation.from_rotvec([0.05, -0.1, 0.4]).as_matrix()
    flt = FusionFilter(
        RATE_HZ,
        s.p_rel[0] + start_error,
        Rotation.from_rotvec(dth0).as_matrix() @ s.R[0].as_matrix(),
        velocity_mps=s.v_rel[0],
        options=FilterOptions(initial_position_std=0.03),
    )
    pos_err, ori_err, results = np.zeros(n + 1), np.zeros(n + 1), []
    pos_err[0] = np.linalg.norm(start_error)
    for k in range(1, n + 1):
        flt.predict(s.acc_sensor[k], s.gyr_sensor[k], s.f_source_global[k])
        in_cycle = k % CYCLE
        if in_cycle % SLOT == MID and in_cycle // SLOT < 3:
            coil = in_cycle // SLOT
            z = truth_field(s.p_rel[k], s.R[k].as_matrix(), R_gm, coil)
            results.append(apply_pulse(flt, pulse(coil, k, z), R_gm, R_LEVER, COILS, 1.5, options))
        pos_err[k] = np.linalg.norm(flt.position_m - s.p_rel[k])
        ori_err[k] = (s.R[k] * Rotation.from_matrix(flt.R_global_sensor).inv()).magnitude()
    s_z = (R_gm.T @ s.p_rel.T).T[:, 2] + R_LEVER[2]
    return pos_err, np.degrees(ori_err), results, s_z


def test_per_pulse_updates_converge_on_a_moving_sensor():
    """Sensor circling at 0.3-0.4 m at up to 0.34 m/s, tumbling; starts 2 cm and 3 deg off. Pulses only:
    no 6-DOF fix anywhere. The error must fall by more than an order of magnitude and stay there."""
    pos, ori, results, _ = run_tight(
        Motion(), 20.0, np.array([0.015, -0.01, 0.008]), np.radians([2.0, -1.5, 1.0])
    )
    assert all(r.accepted for r in results) and all(r.dof == 3 for r in results)
    last = slice(-600, None)  # the last 5 s
    assert pos[last].max() < 3e-4, pos[last].max()  # measured 0.07 mm
    assert ori[last].max() < 0.03, ori[last].max()  # measured 0.005 deg
    assert pos[last].max() < pos[0] / 20


def test_hemisphere_follows_the_state_through_the_coil_plane():
    """A sensor circling the source at 0.3 m while bobbing 15 cm up and down crosses the source's z = 0
    plane every cycle of the circle; the closed-form fix cannot tell s from -s (B(s) = B(-s) for a
    dipole), a configured hemisphere would flip. The filter starts on the +z side and follows."""
    motion = Motion(centre_m=(0.0, 0.0, 0.0), radius_m=0.3, bob_m=0.15, circle_radps=1.0)
    pos, _, results, s_z = run_tight(
        motion, 12.0, np.array([0.01, 0.01, -0.005]), np.radians([1.0, 1.0, -1.0])
    )
    assert s_z[0] > 0 and s_z.min() < -0.05 and s_z.max() > 0.1  # really crosses
    assert all(r.accepted for r in results)
    # a flip would be an error of 2 |s| >= 0.6 m; after convergence the error stays in millimetres
    assert pos[CYCLE * 5 :].max() < 2e-3, pos[CYCLE * 5 :].max()  # measured 0.6 mm


def test_refuses_unusable_pulses_and_bad_inputs():
    nom = NominalState(np.array([0.2, 0.0, 0.2]), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))
    good = pulse(0, 5, np.ones(3) * 1e-6)
    with pytest.raises(FilterInputError, match="not usable"):
        pulse_measurement(
            pulse(0, 5, np.ones(3), flags=PulseFlags.SATURATED), nom, np.eye(3), R_LEVER, COILS, 1.5
        )
    with pytest.raises(FilterInputError, match="not usable"):
        pulse_measurement(pulse(0, 5, np.full(3, np.nan)), nom, np.eye(3), R_LEVER, COILS, 1.5)
    with pytest.raises(FilterInputError, match="current"):
        pulse_measurement(good, nom, np.eye(3), R_LEVER, COILS, 0.0)
    with pytest.raises(FilterInputError, match="R_global_source"):
        pulse_measurement(good, nom, np.full((3, 3), np.nan), R_LEVER, COILS, 1.5)
    at_centre = NominalState(-R_LEVER, np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(FilterInputError, match="not finite"):  # a dipole is singular at its centre
        pulse_measurement(good, at_centre, np.eye(3), R_LEVER, COILS.with_model("dipole"), 1.5)
    with pytest.raises(ValueError, match="source_orientation_std_rad"):
        pulse_measurement(good, nom, np.eye(3), R_LEVER, COILS, 1.5, TightOptions(-1.0))


def test_gate_rejects_a_disturbed_pulse_and_leaves_the_filter():
    R_gm = np.eye(3)
    p0 = np.array([0.25, 0.05, 0.15])
    flt = FusionFilter(RATE_HZ, p0, np.eye(3))
    z = truth_field(p0, np.eye(3), R_gm, 2)
    before = flt.covariance
    bad = apply_pulse(flt, pulse(2, 0, z + 2e-6), R_gm, R_LEVER, COILS, 1.5, gate_chi2=chi2_gate(3))
    assert not bad.accepted and bad.nis > chi2_gate(3) and "gate" in bad.reason
    np.testing.assert_array_equal(flt.covariance, before)
    np.testing.assert_array_equal(flt.position_m, p0)
    good = apply_pulse(flt, pulse(2, 0, z), R_gm, R_LEVER, COILS, 1.5, gate_chi2=chi2_gate(3))
    assert good.accepted and good.nis < 1e-12
    assert np.trace(flt.covariance[:3, :3]) < np.trace(before[:3, :3])


def test_pulse_current_rule():
    mo = MagneticOptions()
    assert pulse_current_a(pulse(1, 0, np.zeros(3), current=1.42), mo) == 1.42
    assert pulse_current_a(pulse(1, 0, np.zeros(3), current=0.0), mo) == mo.nominal_current_a[1]
    off = dataclasses.replace(mo, use_measured_current=False)
    assert pulse_current_a(pulse(1, 0, np.zeros(3), current=1.42), off) == off.nominal_current_a[1]


@pytest.mark.parametrize("model", ["loop", "dipole"])
def test_field_model_is_the_module_notes_formula(model):
    """field_model (one loop evaluation for field and gradient, H_phi from H_p) against the notes'
    formulas written out from field_T and jacobian_T_per_m, to rounding."""
    coils = COILS.with_model(model)
    rng = np.random.default_rng(8)
    for trial in range(8):
        p = rng.normal(size=3) * 0.2
        R_gs = Rotation.random(random_state=30 + trial).as_matrix()
        R_gm = Rotation.random(random_state=40 + trial).as_matrix()
        coil = trial % 3
        s = R_gm.T @ p + R_LEVER
        b, J = coils.field_T(s, coil, 1.3), coils.jacobian_T_per_m(s, coil, 1.3)
        w, J_G = R_gm @ b, R_gm @ J @ R_gm.T
        wx = np.cross(w, np.eye(3)).T  # [w x]: wx @ u == w x u
        px = np.cross(p, np.eye(3)).T
        fm = field_model(p, R_gs, R_gm, R_LEVER, coils, coil, 1.3)
        scale = np.abs(J_G).max()
        np.testing.assert_allclose(fm.z_T, R_gs.T @ w, rtol=1e-13, atol=1e-13 * np.abs(w).max())
        np.testing.assert_allclose(fm.H_position, R_gs.T @ J_G, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(fm.H_orientation, R_gs.T @ wx, rtol=0, atol=1e-13 * np.abs(w).max())
        np.testing.assert_allclose(fm.H_source, R_gs.T @ (J_G @ px - wx), rtol=0,
                                   atol=1e-13 * (scale * np.abs(p).max() + np.abs(w).max()))
