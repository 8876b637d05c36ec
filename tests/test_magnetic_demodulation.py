"""Pulse demodulation on synthetic recordings: lag and rotation undone, noise as claimed, bad input
flagged (never raised), the streaming demodulator equal to the pure function."""

import dataclasses

import numpy as np
import pytest
from scipy.integrate import trapezoid
from scipy.spatial.transform import Rotation

from drivers.samples import PulseSchedule, ScheduleArmed
from tracker.coil_model import CoilSet
from tracker.magnetic.demodulation import (
    PulseDemodulator,
    PulseFlags,
    demodulate_cycle,
    demodulate_pulse,
    plateau_current_a,
    pulse_shape,
)
from tracker.magnetic.options import MagneticOptions
from tracker.magnetic.solver import MagneticFlags, Prediction, solve_fields
from tracker.magnetic.synthetic import static_sensor_recording

COILS = CoilSet()
Q = np.array([0.12, -0.18, 0.25])
ROT = Rotation.from_rotvec([0.3, -1.0, 0.5])


def _truth_sensor(q, rot_at_pulse, coil, current=1.5):
    return rot_at_pulse.inv().apply(COILS.field_T(q, coil, current))


def _rel_err(f, rec, q=Q):
    rot = rec.R_source_sensor[int(np.flatnonzero(rec.index == f.index)[0])]
    truth = _truth_sensor(q, rot, f.coil)
    return np.linalg.norm(f.field_T - truth) / np.linalg.norm(truth)


def test_pulse_shape_is_the_lagged_current():
    opts = MagneticOptions()
    t = np.array([-0.01, 0.0, 0.03, 0.0599, 0.07, 0.2])
    g = pulse_shape(t, 0.0, 0.06, opts)
    assert g[0] == 0 and g[1] == 0
    assert g[3] == pytest.approx(1 - np.exp(-0.06 / opts.mag_lag_tau_s), abs=0.01)  # 97.7 %: never settled
    assert 0 < g[5] < 1e-3 and g[4] < g[3]
    no_lag = pulse_shape(t, 0.0, 0.06, dataclasses.replace(opts, mag_lag_tau_s=0.0, coil_rise_tau_s=0.0))
    np.testing.assert_array_equal(no_lag, [0, 1, 1, 1, 0, 0])


def test_noiseless_fields_match_the_truth_despite_the_lag():
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1)
    fields = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, MagneticOptions())
    assert [f.coil for f in fields] == [0, 1, 2]
    for f in fields:
        assert f.ok and f.flags == PulseFlags.NONE and f.n_used == 5
        assert _rel_err(f, rec) < 2e-5
    # ignoring the lag (plain mean of the "settled" samples) is biased by percent
    naive = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events,
                             MagneticOptions(mag_lag_tau_s=0.0))
    assert min(_rel_err(f, rec) for f in naive) > 0.02


def test_rotation_during_the_cycle_is_compensated_with_the_gyroscope():
    omega = np.radians([40.0, -25.0, 60.0])  # deg/s, a brisk turn
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1, omega_sensor_radps=omega)
    opts = MagneticOptions()
    fields = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, opts)
    assert all(f.ok for f in fields)
    assert max(_rel_err(f, rec) for f in fields) < 1e-3
    off = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events,
                           dataclasses.replace(opts, rotation_compensation=False))
    assert max(_rel_err(f, rec) for f in off) > 10 * max(_rel_err(f, rec) for f in fields)
    # the fix from the cycle-frame columns is the orientation at the cycle's reference sample
    fix = solve_fields(fields, COILS, opts, Prediction(Q))
    ref = rec.R_source_sensor[int(np.flatnonzero(rec.index == fix.index)[0])]
    assert np.linalg.norm(fix.q_source_m - Q) < 1e-3
    assert np.degrees((fix.R_source_sensor * ref.inv()).magnitude()) < 0.2


def test_covariance_matches_the_scatter():
    opts = MagneticOptions(mag_noise_T=50e-9)
    z2 = []
    for seed in range(60):
        rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1, mag_noise_T=50e-9,
                                      rng=np.random.default_rng(seed))
        for f in demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, opts):
            rot = rec.R_source_sensor[int(np.flatnonzero(rec.index == f.index)[0])]
            d = f.field_T - _truth_sensor(Q, rot, f.coil)
            z2.append(d @ np.linalg.solve(f.cov_T2, d))
    # chi-square with 3 dof: mean 3; 180 draws -> standard error 0.2
    assert np.mean(z2) == pytest.approx(3.0, abs=0.6)


def test_saturated_pulse_is_flagged_and_not_used():
    q_close = np.array([0.075, 0.0, 0.0])  # on the X axis at 7.5 cm: 70 uT of coil + 19 uT of earth
    rot = Rotation.identity()
    earth_up = np.array([18.9e-6, 0.0, 45.1e-6])  # (a southern-hemisphere dip: only coil X clips)
    rec = static_sensor_recording(q_close, rot, COILS, n_cycles=1, earth_source_T=earth_up)
    assert np.abs(rec.mag_norm).max() == pytest.approx(1.53)
    fields = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, MagneticOptions())
    by_coil = {f.coil: f for f in fields}
    assert by_coil[0].flags & PulseFlags.SATURATED and not by_coil[0].ok
    assert by_coil[1].ok and by_coil[2].ok
    fix = solve_fields(fields, COILS, MagneticOptions(), Prediction(q_close, R_source_sensor=rot))
    assert fix.flags & MagneticFlags.SATURATED and fix.flags & MagneticFlags.COIL_MISSING
    assert fix.coils_used == (1, 2) and fix.ok
    assert np.linalg.norm(fix.q_source_m - q_close) < 1e-3


def test_nan_samples_missing_samples_and_open_coils():
    opts = MagneticOptions()
    # the Z coil is open: the board fires it but no current flows (and it reports 0 A)
    open_z = PulseSchedule(current_a=(1.5, 1.5, 0.0))
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1, schedule=open_z)
    ev = {e.coil: e for e in rec.events}
    mag = rec.mag_norm.copy()
    gyr = rec.gyr_radps.copy()
    # one NaN sample inside pulse X, an inf gyro sample: dropped, flagged, still usable
    mag[np.flatnonzero(rec.index == ev[0].start_index + 5)[0]] = np.nan
    gyr[3] = np.inf
    # pulse Y has no samples at all (a gap in the bus)
    keep = ~((rec.index >= ev[1].start_index) & (rec.index < ev[1].end_index))
    # the board measured no current in Z: open coil
    events = [ev[0], ev[1], ev[2]]
    assert ev[2].current_a == 0.0
    fields = demodulate_cycle(rec.index[keep], gyr[keep], mag[keep], events, opts)
    by_coil = {f.coil: f for f in fields}
    assert by_coil[0].ok and by_coil[0].flags & PulseFlags.NONFINITE_INPUT and by_coil[0].n_used == 4
    assert _rel_err(by_coil[0], rec) < 1e-4
    assert by_coil[1].flags & PulseFlags.TOO_FEW_SAMPLES and not np.any(np.isfinite(by_coil[1].field_T))
    assert by_coil[2].flags & PulseFlags.COIL_FAILED and not by_coil[2].ok
    fix = solve_fields(fields, COILS, opts, Prediction(Q))
    assert fix.flags & MagneticFlags.NO_SOLUTION and not fix.ok  # only one coil left


def test_garbage_never_raises():
    opts = MagneticOptions()
    rng = np.random.default_rng(1)
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1)
    junk = [
        (rec.index, rec.gyr_radps, np.full_like(rec.mag_norm, np.nan)),
        (rec.index, rec.gyr_radps, rng.normal(scale=1e6, size=rec.mag_norm.shape)),
        (rec.index[:0], rec.gyr_radps[:0], rec.mag_norm[:0]),
        (rec.index, rec.gyr_radps[:10], rec.mag_norm),
        (rng.permutation(rec.index), rec.gyr_radps, rec.mag_norm),
        (rec.index, np.full_like(rec.gyr_radps, 1e9), rec.mag_norm),
    ]
    for idx, gyr, mag in junk:
        fields = demodulate_cycle(idx, gyr, mag, rec.events, opts)
        assert len(fields) == 3
        fix = solve_fields(fields, COILS, opts)
        assert isinstance(fix.flags, MagneticFlags)
    assert demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, [], opts) == []
    one = demodulate_pulse(rec.index, rec.gyr_radps, rec.mag_norm, rec.events[1], opts)
    assert one.coil == 1 and np.isfinite(one.field_T).all()


def test_unstable_baseline_is_flagged():
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1)
    mag = rec.mag_norm.copy()
    step_at = rec.events[1].start_index
    mag[rec.index >= step_at] += 3e-6 / 48.9e-6  # a 3 uT disturbance appears mid-cycle
    fields = demodulate_cycle(rec.index, rec.gyr_radps, mag, rec.events, MagneticOptions())
    assert all(f.flags & PulseFlags.BASELINE_UNSTABLE for f in fields)
    assert solve_fields(fields, COILS).flags & MagneticFlags.NO_SOLUTION


def _stream(rec, demod, drop_event=None):
    out = []
    events = list(rec.events)
    pending = sorted(events, key=lambda e: e.end_index)
    for k, i in enumerate(rec.index):
        out += demod.add_sample(i, rec.gyr_radps[k], rec.mag_norm[k])
        while pending and pending[0].end_index <= i:  # the board reports a pulse once it ended
            e = pending.pop(0)
            if e is not drop_event:
                out += demod.add_pulse(e)
    return out + demod.flush()


def test_streaming_equals_the_pure_function_and_waits_for_the_baseline():
    opts = MagneticOptions(mag_noise_T=20e-9)
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=3, mag_noise_T=20e-9,
                                  rng=np.random.default_rng(3))
    demod = PulseDemodulator(opts)
    emitted_at = []
    out = []
    for k, i in enumerate(rec.index):
        new = demod.add_sample(i, rec.gyr_radps[k], rec.mag_norm[k])
        for e in rec.events:
            if e.end_index == i:
                new += demod.add_pulse(e)
        emitted_at += [(f.cycle, i) for f in new]
        out += new
    assert [(f.cycle, f.coil) for f in out] == [(c, k) for c in range(3) for k in range(3)]
    for cycle in range(3):
        ev = [e for e in rec.events if e.cycle == cycle]
        last_off = max(e.start_index + e.duration_s * 120 for e in ev)
        first_emit = min(i for c, i in emitted_at if c == cycle)
        assert first_emit >= last_off + (opts.decay_s + opts.baseline_post_s) * 120 - 2
        # the pure function on the samples the stream held when it emitted
        sel = (rec.index >= ev[0].start_index - 13) & (rec.index <= first_emit)
        pure = demodulate_cycle(rec.index[sel], rec.gyr_radps[sel], rec.mag_norm[sel], ev, opts)
        for a, b in zip(pure, [f for f in out if f.cycle == cycle], strict=True):
            np.testing.assert_array_equal(a.field_T, b.field_T)
    # and it is deterministic
    again = _stream(rec, PulseDemodulator(opts))
    assert all(np.array_equal(a.field_T, b.field_T) for a, b in zip(out, again, strict=True))


def test_a_lost_event_with_the_schedule_known_is_modelled_and_flagged():
    sched = PulseSchedule()
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=2, schedule=sched, start_index=60)
    demod = PulseDemodulator(MagneticOptions())
    demod.arm(ScheduleArmed(60, sched))
    lost = rec.events[4]  # cycle 1, coil Y
    out = _stream(rec, demod, drop_event=lost)
    cyc1 = {f.coil: f for f in out if f.cycle == 1}
    assert cyc1[1].flags & PulseFlags.EVENT_MISSING and not cyc1[1].ok
    assert cyc1[0].ok and cyc1[2].ok
    assert max(_rel_err(cyc1[k], rec) for k in (0, 2)) < 2e-5
    fix = solve_fields(list(cyc1.values()), COILS, prediction=Prediction(Q, R_source_sensor=ROT))
    assert fix.ok and fix.flags & MagneticFlags.COIL_MISSING and np.linalg.norm(fix.q_source_m - Q) < 1e-4


def test_a_coil_fault_marks_its_pulses():
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1)
    demod = PulseDemodulator(MagneticOptions())
    demod.coil_failed(0)
    out = _stream(rec, demod)
    assert {f.coil: bool(f.flags & PulseFlags.COIL_FAILED) for f in out} == {0: True, 1: False, 2: False}


def test_gyro_noise_is_not_integrated_for_a_still_sensor_and_is_in_the_covariance_when_turning():
    opts = MagneticOptions(mag_noise_T=6e-9, mag_calibration_rel_std=0.0)  # an ideally calibrated MTx
    z2_still, z2_turn = [], []
    for seed in range(25):
        for omega, out in ((None, z2_still), (np.radians([30.0, 0.0, 20.0]), z2_turn)):
            rng = np.random.default_rng(seed)
            rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1, mag_noise_T=6e-9, gyr_noise_radps=0.011,
                                          omega_sensor_radps=omega, rng=rng)
            rec.gyr_radps[:] += np.radians([0.5, -0.7, 0.3])  # a gyro bias
            for f in demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, opts):
                rot = rec.R_source_sensor[int(np.flatnonzero(rec.index == f.index)[0])]
                d = f.field_T - _truth_sensor(Q, rot, f.coil)
                out.append(d @ np.linalg.solve(f.cov_T2, d) / 3.0)
    assert np.mean(z2_still) == pytest.approx(1.0, abs=0.35)  # the magnetometer noise alone
    assert 0.3 < np.mean(z2_turn) < 2.0  # the gyro's random walk is accounted for


def test_the_boards_mean_current_becomes_the_plateau_current_the_field_is_scaled_by():
    # the mean of I (1 - e^(-s/r)) over the on-time, by quadrature, against the closed form
    for duration_s, tau_s in ((0.060, 0.5e-3), (0.020, 0.5e-3), (0.010, 2e-3)):
        s = np.linspace(0.0, duration_s, 200001)
        mean = trapezoid(1.0 - np.exp(-s / tau_s), s) / duration_s  # scipy's: numpy 1.26 has no np.trapezoid
        assert plateau_current_a(1.5 * mean, duration_s, tau_s) == pytest.approx(1.5, rel=1e-6)
    assert plateau_current_a(0.0, 0.06, 0.5e-3) == 0.0  # no current (open coil) stays none
    assert plateau_current_a(1.2, 0.06, 0.0) == 1.2  # an ideal coil: the mean is the plateau
    # through the demodulator and the solver: a static sensor's fix from the board's report is exact
    rec = static_sensor_recording(Q, ROT, COILS)
    assert all(e.current_a < 1.5 for e in rec.events)  # the board's mean, below the set-point
    opts = MagneticOptions(mag_noise_T=1e-9)
    fields = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events[:3], opts)
    assert [f.current_a for f in fields] == pytest.approx([1.5] * 3, rel=1e-9)
    fix = solve_fields(fields, COILS, dataclasses.replace(opts, hemisphere=tuple(Q)))
    assert np.linalg.norm(fix.q_source_m - Q) < 1e-6


def test_a_turning_sensors_calibration_error_is_in_the_covariance():
    """The magnetometer's scale and hard-iron errors turn with the sensor, so the earth-field baseline
    leaves them in the pulses of a turning sensor: without them in the covariance (mag_calibration_rel_std
    0) the normalised error is several times too large; with them it is covered (conservatively for
    this steady turn, whose error the baseline's drift term partly absorbs; in walking the thigh's
    pulses come out at 3-4 per 3 axes, tracker/magnetic/options.py)."""
    z2: dict[float, list] = {0.0: [], 0.0015: []}
    for seed in range(10):
        rng = np.random.default_rng(seed)
        rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1, mag_noise_T=6e-9,
                                      omega_sensor_radps=np.radians([200.0, 0.0, 150.0]), rng=rng)
        # the magnetometer 0.1 % off in scale on one axis and with a 0.1 uT hard-iron bias
        rec.mag_norm[:] = rec.mag_norm * np.array([1.001, 1.0, 1.0]) + 0.1e-6 / 48.9e-6
        for cal, out in z2.items():
            opts = MagneticOptions(mag_noise_T=6e-9, mag_calibration_rel_std=cal, gyr_noise_radps=0.0)
            for f in demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, opts):
                rot = rec.R_source_sensor[int(np.flatnonzero(rec.index == f.index)[0])]
                d = f.field_T - _truth_sensor(Q, rot, f.coil)
                out.append(d @ np.linalg.solve(f.cov_T2, d) / 3.0)
    assert np.mean(z2[0.0]) > 5.0
    assert np.mean(z2[0.0015]) < 1.5


def test_walk_weights_are_the_angle_the_rotation_compensation_integrates():
    """walk_weights(idx, ref) @ w is the rotation vector of _rotations_to_ref for small rates, on both
    sides of the reference and across a missing sample."""
    from tracker.magnetic.demodulation import _rotations_to_ref, walk_weights

    rng = np.random.default_rng(3)
    idx = np.r_[np.arange(100, 120), np.arange(121, 140)]  # sample 120 lost
    gyr = 1e-4 * rng.standard_normal((len(idx), 3))
    ref = 17
    q = _rotations_to_ref(idx, gyr, ref, 120.0)
    angles = Rotation.from_matrix(q).as_rotvec()
    np.testing.assert_allclose(walk_weights(idx, ref, 120.0) @ gyr, angles, atol=1e-10)


def _turning_errors(opts, seeds, omega_dps=(30.0, 0.0, 20.0), gyr_noise=0.011, mag_noise=6e-9):
    err, z2 = [], []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1, mag_noise_T=mag_noise,
                                      gyr_noise_radps=gyr_noise, omega_sensor_radps=np.radians(omega_dps),
                                      rng=rng)
        for f in demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, opts):
            rot = rec.R_source_sensor[int(np.flatnonzero(rec.index == f.index)[0])]
            d = f.field_T - _truth_sensor(Q, rot, f.coil)
            err.append(d)
            z2.append(d @ np.linalg.solve(f.cov_T2, d) / 3.0)
    return np.sqrt(np.mean(np.square(err))), float(np.mean(z2))


def test_walk_weighting_and_gap_samples_cut_the_gyro_walk_in_a_turning_sensors_pulses():
    """The gyro's random walk across the earth field dominates a turning sensor's pulses (the paper
    profile: 0.63 deg/s per sample, 6 nT magnetometer). Weighting the fit by it and using the samples
    between the pulses brings the error down by more than a third, and the covariance still covers it."""
    base = MagneticOptions(mag_noise_T=6e-9, mag_calibration_rel_std=0.0)
    seeds = range(30)
    rms_ols, nees_ols = _turning_errors(base, seeds)
    weighted = dataclasses.replace(base, walk_weighting=True, gap_samples=True)
    rms_gls, nees_gls = _turning_errors(weighted, seeds)
    assert rms_gls < 0.65 * rms_ols
    assert 0.6 < nees_gls < 1.5  # 90 draws of chi-square(3)/3: standard error 0.09
    assert 0.3 < nees_ols < 2.0


def test_gap_samples_and_walk_weighting_keep_noiseless_fields_exact():
    opts = MagneticOptions(walk_weighting=True, gap_samples=True)
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1)
    still = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, opts)
    assert all(f.ok and f.n_used == 5 for f in still)
    assert max(_rel_err(f, rec) for f in still) < 2e-5  # the lagged tails between the pulses fit
    # a still sensor is not rotation-compensated: the weighting does not apply, the result is the
    # ordinary fit's with the same samples
    plain = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events,
                             dataclasses.replace(opts, walk_weighting=False))
    for a, b in zip(still, plain, strict=True):
        np.testing.assert_array_equal(a.field_T, b.field_T)
        np.testing.assert_array_equal(a.cov_T2, b.cov_T2)
    omega = np.radians([40.0, -25.0, 60.0])
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1, omega_sensor_radps=omega)
    turning = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, opts)
    assert all(f.ok for f in turning)
    assert max(_rel_err(f, rec) for f in turning) < 1e-3


def test_lag_term_and_rotation_products_match_their_step_by_step_definitions():
    """The matrix forms of _rotation_lag_term and _rotations_to_ref against the per-sample recurrences
    they replace, on uneven sample spacing."""
    from scipy.spatial.transform import Rotation

    from tracker.magnetic.demodulation import _rotation_lag_term, _rotations_to_ref

    rng = np.random.default_rng(5)
    idx = np.cumsum(rng.integers(1, 3, size=90))
    t = idx / 120.0
    gyr = rng.normal(scale=0.5, size=(90, 3))
    mag = rng.normal(scale=5e-5, size=(90, 3))
    ref = 40
    q_rot = _rotations_to_ref(idx, gyr, ref, 120.0)
    steps = Rotation.from_rotvec(0.5 * (gyr[1:] + gyr[:-1]) * (np.diff(idx) / 120.0)[:, None]).as_matrix()
    r_abs = [np.eye(3)]
    for s in steps:
        r_abs.append(r_abs[-1] @ s)
    expect_q = np.array([r_abs[ref].T @ r for r in r_abs])
    np.testing.assert_allclose(q_rot, expect_q, atol=1e-13)
    tau = 0.0159
    c = _rotation_lag_term(t, gyr, mag, q_rot, tau)
    u = np.einsum("nij,nj->ni", q_rot, np.cross(gyr, mag)) * tau
    expect = np.empty_like(u)
    expect[0] = u[0]
    for i in range(1, len(t)):
        h = t[i] - t[i - 1]
        e = np.exp(-h / tau)
        expect[i] = e * expect[i - 1] + (1.0 - e) * u[i - 1] + (u[i] - u[i - 1]) * (1.0 - tau / h * (1.0 - e))
    np.testing.assert_allclose(c, expect, rtol=1e-12, atol=1e-15 * np.abs(expect).max())


def test_early_pulses_come_before_their_cycle_ends_close_to_its_own_fields():
    """MagneticOptions.early_pulses: every pulse but a cycle's last is given out (PROVISIONAL) once the
    samples up to the next switch-on are in, from the cycle so far; the cycle's own fields follow
    unchanged. A turning, noisy sensor's early field errs hardly more than the whole cycle's, and its
    covariance says so."""
    sched = PulseSchedule()
    base = MagneticOptions(mag_noise_T=6e-9, mag_calibration_rel_std=0.0, walk_weighting=True,
                           gap_samples=True, baseline_post_s=0.05)
    omega = np.radians([40.0, -25.0, 60.0])
    early_nees, early_err, final_err = [], [], []
    for seed in range(12):
        rec = static_sensor_recording(Q, ROT, COILS, n_cycles=2, schedule=sched, mag_noise_T=6e-9,
                                      gyr_noise_radps=0.011, omega_sensor_radps=omega,
                                      rng=np.random.default_rng(seed))
        plain = PulseDemodulator(base)
        plain.arm(ScheduleArmed(60, sched))
        early = PulseDemodulator(dataclasses.replace(base, early_pulses=True))
        early.arm(ScheduleArmed(60, sched))
        emitted: list = []
        for k, i in enumerate(rec.index):
            new = early.add_sample(i, rec.gyr_radps[k], rec.mag_norm[k])
            for e in rec.events:
                if e.end_index == i:
                    new += early.add_pulse(e)
            emitted += [(int(i), f) for f in new]
        whole = [f for _, f in emitted if not f.flags & PulseFlags.PROVISIONAL]
        ref = _stream(rec, plain)
        assert len(whole) == len(ref) == 6
        for a, b in zip(whole, ref, strict=True):  # the cycle's own fields, as without early pulses
            np.testing.assert_array_equal(a.field_T, b.field_T)
        provisional = [(i, f) for i, f in emitted if f.flags & PulseFlags.PROVISIONAL]
        assert [(f.cycle, f.coil) for _, f in provisional] == [(0, 0), (0, 1), (1, 0), (1, 1)]
        for i, f in provisional:
            ev = next(e for e in rec.events if e.cycle == f.cycle and e.coil == f.coil)
            assert i == ev.start_index + sched.slot_samples - 1  # the sample before the next switch-on
            assert f.ok
            at = int(np.flatnonzero(rec.index == f.index)[0])
            truth = _truth_sensor(Q, rec.R_source_sensor[at], f.coil)
            d = f.field_T - truth
            early_nees.append(float(d @ np.linalg.solve(f.cov_T2, d)) / 3.0)
            early_err.append(float(np.linalg.norm(d)))
            same = next(g for g in whole if g.cycle == f.cycle and g.coil == f.coil)
            final_err.append(float(np.linalg.norm(same.field_T - truth)))
    # measured: 11.4 against 11.3 nT RMS (each pulse's baseline comes mostly from the samples next to
    # it under the walk weighting), NEES 0.73
    assert np.sqrt(np.mean(np.square(early_err))) < 1.25 * np.sqrt(np.mean(np.square(final_err)))
    assert 0.5 < np.mean(early_nees) < 1.6  # 48 draws of chi-square(3)/3
    # no schedule, no early pulse (the next switch-on is not known)
    rec = static_sensor_recording(Q, ROT, COILS, n_cycles=1)
    out = _stream(rec, PulseDemodulator(dataclasses.replace(base, early_pulses=True)))
    assert not any(f.flags & PulseFlags.PROVISIONAL for f in out)
