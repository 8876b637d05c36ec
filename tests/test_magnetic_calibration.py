"""Coil calibration on a known grid recovers injected gains and misalignments; the file round-trips."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracker.coil_model import CoilSet
from tracker.magnetic.calibration import BenchPose, CoilCalibration, calibrate, coil_set_from_options
from tracker.magnetic.options import MagneticOptions
from tracker.magnetic.solver import solve_matrix


def _true_coils():
    tilt = [Rotation.from_rotvec(v) for v in ([0.0, 0.02, -0.01], [0.015, 0.0, 0.03], [-0.02, 0.01, 0.0])]
    axes = np.stack([tilt[k].apply(np.eye(3)[k]) for k in range(3)], axis=1)
    return CoilSet(gain=(1.03, 0.97, 1.012), axes=axes)


def _bench(coils, n=80, noise_T=20e-9, seed=0):
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        u = rng.normal(size=3)
        q = u / np.linalg.norm(u) * rng.uniform(0.12, 0.30)
        rot = Rotation.random(random_state=rng)
        cur = tuple(rng.uniform(1.3, 1.6, size=3))
        m = rot.inv().as_matrix() @ coils.field_matrix_T(q, cur) + rng.normal(scale=noise_T, size=(3, 3))
        poses.append(BenchPose(m, q, rot, cur))
    return poses


def test_calibration_recovers_gains_and_axes():
    truth = _true_coils()
    cal = calibrate(_bench(truth), CoilSet(), noise_T=20e-9)
    np.testing.assert_allclose(cal.gain, truth.gain, atol=2e-3)
    angles_deg = np.degrees(np.arccos(np.clip(np.sum(cal.axes * truth.axes, axis=0), -1, 1)))
    tilt_std_deg = np.degrees(np.hypot(cal.param_std[1::3], cal.param_std[2::3]))
    assert np.all(angles_deg < 4 * tilt_std_deg) and angles_deg.max() < 0.1  # injected: 1.3-2.1 deg
    assert cal.residual_rms_T == pytest.approx(20e-9, rel=0.2)
    assert cal.param_std is not None and np.all(cal.param_std[0::3] < 2e-3)
    # the calibrated coils remove the bias that the nominal ones leave in a fix
    q, rot = np.array([0.1, -0.15, 0.2]), Rotation.from_rotvec([0.2, 0.1, -0.3])
    m = rot.inv().as_matrix() @ truth.field_matrix_T(q)
    err_nominal = np.linalg.norm(solve_matrix(m, None, CoilSet()).q_source_m - q)
    err_cal = np.linalg.norm(solve_matrix(m, None, cal.coil_set()).q_source_m - q)
    assert err_nominal > 1e-3 and err_cal < 0.1 * err_nominal


def test_calibration_file_round_trip_and_bad_files(tmp_path):
    cal = calibrate(_bench(_true_coils(), n=12, seed=1), noise_T=20e-9)
    path = tmp_path / "coils.json"
    cal.save(path)
    back = CoilCalibration.load(path)
    np.testing.assert_allclose(back.gain, cal.gain, rtol=1e-15)
    np.testing.assert_allclose(back.axes, cal.axes, atol=1e-15)
    coils = coil_set_from_options(MagneticOptions(calibration_file=path))
    np.testing.assert_allclose(coils.gain, cal.gain)
    eye = '"axes_columns": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]'
    for text in ("not json", '{"gain": [1, 1]}', '{"gain": [1, 1, 9], ' + eye + "}"):
        path.write_text(text)
        with pytest.raises(ValueError, match="coils.json"):
            CoilCalibration.load(path)
    with pytest.raises(ValueError, match="at least 3"):
        calibrate([])
