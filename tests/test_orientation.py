"""The per-IMU orientation estimator: frames, coil gating, batch = streaming, BROAD accuracy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tracker.orientation import (
    ROT_GLOBAL_ENU,
    OrientationEstimator,
    OrientationOptions,
    estimate,
    quat_enu_from_global,
    quat_global_from_enu,
    usable_mag_mask,
)

RATE_HZ = 120.0
G = 9.81
DIP_DEG = 67.3  # Enschede
B_EARTH_G = np.array([math.cos(math.radians(DIP_DEG)), 0.0, -math.sin(math.radians(DIP_DEG))])  # |B| = 1


def static_inputs(R_global_sensor: Rotation, n: int, b_global: np.ndarray = B_EARTH_G):
    """Exact readings of a motionless IMU: specific force +g up, earth field, both in the sensor frame."""
    R_sg = R_global_sensor.inv()
    acc = np.tile(R_sg.apply([0.0, 0.0, G]), (n, 1))
    mag = np.tile(R_sg.apply(b_global), (n, 1))
    return np.zeros((n, 3)), acc, mag


def angle_deg(q_a: np.ndarray, q_b: np.ndarray) -> float:
    ra = Rotation.from_quat(q_a, scalar_first=True)
    rb = Rotation.from_quat(q_b, scalar_first=True)
    return math.degrees((ra * rb.inv()).magnitude())


def heading_deg(q: np.ndarray) -> float:
    """Heading of the sensor's x axis in G, degrees from north toward west."""
    x_g = Rotation.from_quat(q, scalar_first=True).apply([1.0, 0.0, 0.0])
    return math.degrees(math.atan2(x_g[1], x_g[0]))


def test_frame_conversion_matches_scipy():
    r = Rotation.random(20, random_state=3)
    q_enu = r.as_quat(scalar_first=True)
    expect = (ROT_GLOBAL_ENU * r).as_quat(scalar_first=True)
    np.testing.assert_allclose(quat_global_from_enu(q_enu), expect, atol=1e-15)
    np.testing.assert_allclose(quat_enu_from_global(quat_global_from_enu(q_enu)), q_enu, atol=1e-15)
    # ENU's x axis (east) is our -Y (west is +Y), ENU's y (north) our +X
    np.testing.assert_allclose(ROT_GLOBAL_ENU.apply([1.0, 0.0, 0.0]), [0.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(ROT_GLOBAL_ENU.apply([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-15)


def test_static_north_up_is_identity():
    gyr, acc, mag = static_inputs(Rotation.identity(), 600)
    q = estimate(gyr, acc, mag, RATE_HZ)
    assert angle_deg(q[-1], np.array([1.0, 0.0, 0.0, 0.0])) < 0.01


@pytest.mark.parametrize("yaw_deg", [90.0, -135.0])
def test_static_tilted_and_turned(yaw_deg):
    """x axis pointing west (yaw +90 about up) must give heading +90: the Y-west convention."""
    R = Rotation.from_euler("ZYX", [yaw_deg, 20.0, -10.0], degrees=True)
    gyr, acc, mag = static_inputs(R, 1200)
    q = estimate(gyr, acc, mag, RATE_HZ)
    assert angle_deg(q[-1], R.as_quat(scalar_first=True)) < 0.05
    x_g = R.apply([1.0, 0.0, 0.0])
    assert heading_deg(q[-1]) == pytest.approx(math.degrees(math.atan2(x_g[1], x_g[0])), abs=0.05)


def test_usable_mask_holdoff():
    valid = np.array([1, 1, 0, 0, 1, 1, 1, 1, 0, 1, 1, 1], dtype=bool)
    np.testing.assert_array_equal(usable_mag_mask(valid, 0), valid)
    expect = np.array([1, 1, 0, 0, 0, 0, 1, 1, 0, 0, 0, 1], dtype=bool)
    np.testing.assert_array_equal(usable_mag_mask(valid, 2), expect)


def coil_schedule_inputs(n: int, coil_earth_units: float = 3.0):
    """A static IMU facing north; every 72 samples three 7-sample 'pulses' add a field (in units of the
    earth field) pointing west: were it used, the heading would swing toward it."""
    gyr, acc, mag = static_inputs(Rotation.identity(), n)
    on = np.zeros(n, dtype=bool)
    for start in range(30, n, 72):
        for j in range(3):
            on[start + 12 * j : start + 12 * j + 7] = True
    coil = np.array([0.0, coil_earth_units, 0.0])
    mag = mag + np.where(on[:, None], coil, 0.0)
    return gyr, acc, mag, on


def test_coil_field_gated_out():
    n = 2400
    gyr, acc, mag, on = coil_schedule_inputs(n)
    q_gated = estimate(gyr, acc, mag, RATE_HZ, mag_valid=~on)
    assert max(abs(heading_deg(q)) for q in q_gated[::10]) < 0.01
    # the same data without the gate: the coil field does pull the heading (the test can fail)
    q_open = estimate(gyr, acc, mag, RATE_HZ)
    assert max(abs(heading_deg(q)) for q in q_open[::10]) > 1.0


def test_holdoff_covers_decaying_field():
    """After switch-off the magnetometer's 10 Hz front end still shows the coil field, decaying with a
    16 ms time constant: the default 80 ms hold-off keeps it out, no hold-off lets it in. Coil field as
    strong as the earth's (a sensor about 12 cm from the source)."""
    n = 2400
    gyr, acc, mag, on = coil_schedule_inputs(n, 1.0)
    tail = np.zeros(n)
    k_off = np.flatnonzero(on[:-1] & ~on[1:]) + 1
    for k in k_off:
        j = np.arange(k, min(k + 30, n))
        tail[j] = np.exp(-(j - k + 1) / RATE_HZ / 0.016)
    mag = mag + tail[:, None] * np.array([0.0, 1.0, 0.0])
    q = estimate(gyr, acc, mag, RATE_HZ, mag_valid=~on)
    assert max(abs(heading_deg(x)) for x in q[::10]) < 0.05
    q0 = estimate(gyr, acc, mag, RATE_HZ, mag_valid=~on, options=OrientationOptions(mag_holdoff_s=0.0))
    assert max(abs(heading_deg(x)) for x in q0[::10]) > 1.0


def test_streaming_equals_batch_bit_for_bit():
    rng = np.random.default_rng(7)
    n = 1500
    gyr = rng.normal(0.0, 0.5, (n, 3))
    acc = np.array([0.0, 0.0, G]) + rng.normal(0.0, 0.3, (n, 3))
    mag = B_EARTH_G + rng.normal(0.0, 0.02, (n, 3))
    valid = (np.arange(n) % 72) > 25
    opts = OrientationOptions(earth_field_norm=1.0, earth_field_dip_deg=DIP_DEG)
    q_batch = estimate(gyr, acc, mag, RATE_HZ, mag_valid=valid, options=opts)
    est = OrientationEstimator(RATE_HZ, opts)
    q_stream = np.array([est.update(gyr[k], acc[k], mag[k], bool(valid[k])) for k in range(n)])
    assert np.array_equal(q_batch, q_stream)


def test_known_earth_field_flags_disturbance():
    opts = OrientationOptions(earth_field_norm=1.0, earth_field_dip_deg=DIP_DEG)
    est = OrientationEstimator(RATE_HZ, opts)
    assert est.mag_reference == pytest.approx((1.0, DIP_DEG))
    gyr, acc, mag = static_inputs(Rotation.identity(), 240)
    for k in range(240):
        est.update(gyr[k], acc[k], mag[k])
    assert not est.mag_disturbed
    for k in range(60):  # 1.5 x the earth field: a nearby magnet
        est.update(gyr[k], acc[k], 1.5 * mag[k])
    assert est.mag_disturbed


def test_refuses_nan_and_bad_shapes():
    est = OrientationEstimator(RATE_HZ)
    before = est.quat_global_sensor.copy()
    with pytest.raises(ValueError, match="not finite"):
        est.update(np.array([np.nan, 0.0, 0.0]), np.array([0.0, 0.0, G]), None)
    assert np.array_equal(est.quat_global_sensor, before)
    # a NaN magnetometer row is only skipped
    est.update(np.zeros(3), np.array([0.0, 0.0, G]), np.array([np.nan, 0.0, 0.0]))
    assert not est.mag_used
    gyr, acc, mag = static_inputs(Rotation.identity(), 10)
    acc[4, 1] = np.inf
    with pytest.raises(ValueError, match="acc row 4"):
        estimate(gyr, acc, mag, RATE_HZ)
    with pytest.raises(ValueError, match="shape"):
        estimate(gyr, acc[:5], mag, RATE_HZ)
    with pytest.raises(ValueError, match="earth_field"):
        OrientationEstimator(RATE_HZ, OrientationOptions(earth_field_norm=1.0))


def test_broad_matches_vqf(broad_dir, tmp_path):
    """`tracker eval-orientation` on the six trials: ours equals plain VQF within 0.1 deg, and the
    errors are those of a working estimator (the published VQF mean over the dataset is 2.3 deg)."""
    import json

    from tracker.cli import main

    out = tmp_path / "broad.json"
    assert main(["eval-orientation", "--data", str(broad_dir), "--json", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert len(payload["trials"]) == 6
    for trial in payload["trials"]:
        assert trial["max_difference_deg"] < 0.1
        assert trial["ours"]["total_deg"] < 5.0
        assert trial["ours"]["inclination_deg"] < 1.5
    assert payload["mean_total_deg"]["ours"] < 2.5


def test_paper_schedule_gate_shape():
    from tracker.evaluation.broad import paper_coil_on

    on = paper_coil_on(72, RATE_HZ)  # one 600 ms cycle at 120 Hz: 3 pulses of 60 ms = 3 x 8 samples
    assert on.sum() == 24
    assert on[0:8].all() and not on[8:12].any() and on[12:20].all() and on[24:32].all() and not on[32:].any()


def test_a_slow_turn_at_the_start_is_not_taken_for_a_gyro_bias():
    """The static start hands VQF the first second's mean rate as the gyro bias only if the MTx was
    still: a turn of 1.4 deg/s (the bench's hand) keeps the gyro's spread small, but moves gravity
    across the accelerometer, and must not become a 'bias' (VQF would then drift by it)."""
    from tracker.orientation import OrientationOptions, static_bias_radps

    opts = OrientationOptions()
    rng = np.random.default_rng(1)
    n = 120
    t = np.arange(n) / 120.0
    still_gyr = np.radians([0.8, -0.4, 1.0]) + rng.normal(0, 0.011, (n, 3))
    still_acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.011, (n, 3))
    bias = static_bias_radps(still_gyr, still_acc, opts)
    assert bias is not None and np.allclose(bias, np.radians([0.8, -0.4, 1.0]), atol=0.005)  # 5 sigma
    rate = np.radians(1.4)  # about x: gravity turns in the y-z plane
    turning_acc = np.stack([np.zeros(n), 9.81 * np.sin(rate * t), 9.81 * np.cos(rate * t)], axis=1)
    turning_acc += rng.normal(0, 0.011, (n, 3))
    turning_gyr = still_gyr + np.array([rate, 0.0, 0.0])
    assert (turning_gyr.std(axis=0) < opts.static_max_std_radps).all()  # the gyro alone cannot tell
    assert static_bias_radps(turning_gyr, turning_acc, opts) is None


def test_a_still_start_gives_vqf_the_earth_field_it_sees():
    """static_field: the first second's usable magnetometer rows (the coils' samples and hold-off left
    out) against its specific force give VQF its reference norm and dip; streaming and batch alike,
    bit for bit. Without it VQF has none until it has turned faster than 20 deg/s for 5 s (0, 0)."""
    R = Rotation.from_euler("zyx", [40.0, 10.0, -5.0], degrees=True)
    n = 600
    rng = np.random.default_rng(3)
    gyr, acc, mag, on = coil_schedule_inputs(n)
    _, acc, mag_earth = static_inputs(R, n, 0.98 * B_EARTH_G)
    mag = mag_earth + np.where(on[:, None], R.inv().apply([0.0, 3.0, 0.0]), 0.0)
    gyr = gyr + rng.normal(0.0, 0.011, (n, 3))
    acc = acc + rng.normal(0.0, 0.011, (n, 3))
    mag = mag + rng.normal(0.0, 0.002, (n, 3))
    opts = OrientationOptions(static_field=True)
    est = OrientationEstimator(RATE_HZ, opts)
    plain = OrientationEstimator(RATE_HZ)
    q_stream = []
    for k in range(n):
        q_stream.append(est.update(gyr[k], acc[k], mag[k], not on[k]))
        plain.update(gyr[k], acc[k], mag[k], not on[k])
    norm, dip = est.mag_reference
    assert norm == pytest.approx(0.98, abs=2e-3) and dip == pytest.approx(DIP_DEG, abs=0.3)
    assert plain.mag_reference == (0.0, 0.0)
    assert not est.mag_disturbed and plain.mag_disturbed
    q_batch = estimate(gyr, acc, mag, RATE_HZ, mag_valid=~on, options=opts)
    assert np.array_equal(q_batch, np.array(q_stream))
    # a configured field wins over the measured one
    given = OrientationEstimator(RATE_HZ, OrientationOptions(static_field=True, earth_field_norm=1.0,
                                                             earth_field_dip_deg=60.0))
    for k in range(n):
        given.update(gyr[k], acc[k], mag[k], not on[k])
    assert abs(given.mag_reference[1] - 60.0) < 2.0  # VQF adapts it slowly, but not to the 67.3 seen


def test_a_moving_start_leaves_the_earth_field_to_vqf():
    """No static start (the MTx turns at 30 deg/s about a horizontal axis): no field reference from it,
    the same quaternions as without static_field."""
    n = 240
    t = np.arange(n) / RATE_HZ
    rate = math.radians(30.0)
    R = Rotation.from_rotvec(np.outer(rate * t, [1.0, 0.0, 0.0]))
    acc = R.inv().apply(np.tile([0.0, 0.0, G], (n, 1)))
    mag = R.inv().apply(np.tile(1.1 * B_EARTH_G, (n, 1)))
    gyr = np.tile([rate, 0.0, 0.0], (n, 1))
    est = OrientationEstimator(RATE_HZ, OrientationOptions(static_field=True))
    plain = OrientationEstimator(RATE_HZ)
    for k in range(n):
        assert np.array_equal(est.update(gyr[k], acc[k], mag[k]), plain.update(gyr[k], acc[k], mag[k]))
    assert est.mag_reference == plain.mag_reference


@pytest.fixture(scope="module")
def walk_started_in_motion():
    """The simulated arm walk (seed 1) from 3 s on, the source MTx's rows: it never holds still."""
    return _simulated_rows("arm_walking", 1, 0, "source", int(3.0 * RATE_HZ))


def _simulated_rows(scenario: str, seed: int, row: int, body: str, k0: int = 0):
    """One MTx's gyr, acc, mag, usable-magnetometer mask and true orientation from sample k0 on."""
    from tracker.simulation.generate import generate

    res = generate(scenario, seed=seed, profile="paper", keep_internal=False)
    on = np.zeros(len(res.index), dtype=bool)
    for p in res.pulses:
        on[p.start_index - int(res.index[0]) : p.end_index - int(res.index[0]) + 1] = True
    return (res.gyr_radps[k0:, row], res.acc_mps2[k0:, row], res.mag_norm[k0:, row], ~on[k0:],
            res.truth[body].rotation[k0:])


def test_an_mtx_started_in_motion_takes_the_earth_field_it_sees(walk_started_in_motion):
    """motion_field_after_s (6 s under the coils): a source MTx started mid-walk gets no still start,
    so VQF alone never has an earth-field reference (it calls every sample disturbed) and its heading
    drifts. With it, VQF takes the field of the start's 3-6 s, its dip against VQF's own inclination,
    and corrects its heading (measured: 13.2 -> 10.0 deg RMS in the last 3 s; the rest is the gyro's
    bias about the vertical, which VQF cannot estimate in motion). Streaming and batch alike."""
    from dataclasses import replace

    from tracker.orientation import UNDER_COILS

    gyr, acc, mag, valid, truth = walk_started_in_motion
    assert UNDER_COILS.motion_field_after_s == 6.0
    without = replace(UNDER_COILS, motion_field_after_s=0.0)
    errors, states = {}, {}
    for name, opts in (("field", UNDER_COILS), ("without", without)):
        est = OrientationEstimator(RATE_HZ, opts)
        q = np.array([est.update(gyr[k], acc[k], mag[k], bool(valid[k])) for k in range(len(gyr))])
        err = np.degrees((Rotation.from_quat(q, scalar_first=True) * truth.inv()).magnitude())
        errors[name] = float(np.sqrt(np.mean(err[-int(3 * RATE_HZ):] ** 2)))
        states[name] = est.mag_reference, est.mag_disturbed
        if name == "field":
            assert np.array_equal(estimate(gyr, acc, mag, RATE_HZ, mag_valid=valid, options=opts), q)
    assert states["without"] == ((0.0, 0.0), True)
    (norm, dip), disturbed = states["field"]
    assert norm == pytest.approx(1.0, abs=0.02) and dip == pytest.approx(DIP_DEG, abs=2.0) and not disturbed
    assert errors["field"] < errors["without"] - 2.0


def test_a_still_start_or_a_given_field_leaves_the_motion_field_idle():
    """After a still start (static_field) VQF has its reference, and a configured one wins: the
    motion field changes nothing then."""
    from dataclasses import replace

    n = 1500
    rng = np.random.default_rng(5)
    gyr, acc, mag, on = coil_schedule_inputs(n)
    gyr = gyr + rng.normal(0.0, 0.011, (n, 3))
    acc = acc + rng.normal(0.0, 0.011, (n, 3))
    mag = mag + rng.normal(0.0, 0.002, (n, 3))
    for base in (OrientationOptions(static_field=True),
                 OrientationOptions(earth_field_norm=1.0, earth_field_dip_deg=DIP_DEG)):
        aided = replace(base, motion_field_after_s=6.0)
        assert np.array_equal(estimate(gyr, acc, mag, RATE_HZ, mag_valid=~on, options=aided),
                              estimate(gyr, acc, mag, RATE_HZ, mag_valid=~on, options=base))


def test_the_motion_field_refuses_a_negative_time():
    with pytest.raises(ValueError, match="motion_field_after_s"):
        OrientationOptions(motion_field_after_s=-1.0).validate()


def test_broad_with_the_trackers_settings_under_the_coils(broad_dir, tmp_path):
    """`--gate-paper-schedule --tracker-settings`: UNDER_COILS on the real trials, gated as under the
    coils. Not held to plain VQF (exit 0, the check does not apply), but a working estimator still:
    its mean no more than 0.2 deg above VQF's own settings gated alike (measured 1.39 against 1.80
    deg since the motion field: 1.88 before; the attached magnet's trial 3.75 -> 1.56)."""
    import json

    from tracker.cli import main

    runs = {}
    for extra in ([], ["--tracker-settings"]):
        out = tmp_path / f"broad{len(extra)}.json"
        args = ["eval-orientation", "--data", str(broad_dir), "--gate-paper-schedule", "--json", str(out)]
        assert main(args + extra) == 0
        runs[bool(extra)] = json.loads(out.read_text())
    assert runs[True]["tracker_settings"] and not runs[False]["tracker_settings"]
    ours, vqf_gated = runs[True]["mean_total_deg"]["ours"], runs[False]["mean_total_deg"]["ours"]
    assert ours != vqf_gated and ours < vqf_gated + 0.2


@pytest.fixture(scope="module")
def arm_walk_from_the_start():
    """The simulated arm walk (seed 0), the upper arm's MTx rows (row 1) from its still start on."""
    return _simulated_rows("arm_walking", 0, 1, "upper_arm")


def test_a_gap_of_unknown_motion_restarts_vqfs_corrections_not_holding_the_rate(arm_walk_from_the_start):
    """relevel_after_gap_s (0.25 s under the coils): 2 s of a walking arm's samples lost at 10 s. Held
    at the rate after the gap (the old way), VQF turned the MTx by what that rate gives over 2 s;
    measured 3-6 s after the gap: tens of degrees off. Restarted, its inclination and heading follow
    the accelerometer and the magnetometer again within about tau_acc: a few degrees, its gyro bias
    kept. A gap within the limit is the held loop, bit for bit."""
    from dataclasses import replace

    from tracker.orientation import UNDER_COILS

    gyr, acc, mag, valid, truth = arm_walk_from_the_start
    assert UNDER_COILS.relevel_after_gap_s == 0.25
    a, b = int(10 * RATE_HZ), int(12 * RATE_HZ)
    keep = np.r_[0:a, b:len(gyr)]
    after = (keep >= b + 3 * RATE_HZ) & (keep < b + 6 * RATE_HZ)
    errors, biases = {}, {}
    held = replace(UNDER_COILS, relevel_after_gap_s=math.inf)
    for name, opts in (("relevel", UNDER_COILS), ("held", held)):
        est = OrientationEstimator(RATE_HZ, opts)
        q, last = [], None
        for k in keep:
            steps = 1 if last is None else int(k - last)
            if k == b:
                biases[name] = est.gyr_bias_radps.copy()
            q.append(est.update_steps(steps, gyr[k], acc[k], mag[k], bool(valid[k]), max_held=600))
            if k == b and name == "relevel":  # the restart keeps the bias VQF learnt at the still start
                assert np.abs(est.gyr_bias_radps - biases[name]).max() < math.radians(0.01)
                assert np.linalg.norm(biases[name]) > math.radians(0.3)
            last = k
        rot = Rotation.from_quat(np.array(q), scalar_first=True)
        err = np.degrees((rot * truth[keep].inv()).magnitude())
        errors[name] = float(np.sqrt(np.mean(err[after] ** 2)))
    # measured: 0.96 against 34.9 deg
    assert errors["relevel"] < 3.0 and errors["held"] > 10 * errors["relevel"], errors
    assert np.array_equal(biases["relevel"], biases["held"])  # the same VQF up to the gap

    # within the limit: the held loop, bit for bit
    short = replace(UNDER_COILS, relevel_after_gap_s=1.0)
    e1, e2 = OrientationEstimator(RATE_HZ, short), OrientationEstimator(RATE_HZ, short)
    for k in range(200):
        e1.update(gyr[k], acc[k], mag[k], bool(valid[k]))
        e2.update(gyr[k], acc[k], mag[k], bool(valid[k]))
    q1 = e1.update_steps(30, gyr[230], acc[230], mag[230], bool(valid[230]))
    for _ in range(30):
        q2 = e2.update(gyr[230], acc[230], mag[230], bool(valid[230]))
    assert np.array_equal(q1, q2)


def test_relevel_after_gap_refuses_a_negative_time():
    with pytest.raises(ValueError, match="relevel_after_gap_s"):
        OrientationOptions(relevel_after_gap_s=-1.0).validate()


def test_after_a_restart_vqf_is_settling_until_seen_calm_or_for_its_time(arm_walk_from_the_start):
    """relevel_settle_s (1 s): after a restart in motion (the walking arm, 2 s lost at 10 s) VQF is
    settling for that long, its inclination still the mean of a short stretch of walking; a still
    MTx is seen calm after 0.1 s and is settled then. At VQF's own start alike (settle_at_start)."""
    from dataclasses import replace

    from tracker.orientation import UNDER_COILS

    gyr, acc, mag, valid, _ = arm_walk_from_the_start
    est = OrientationEstimator(RATE_HZ, UNDER_COILS)
    flags = []
    for k in range(1200):
        est.update(gyr[k], acc[k], mag[k], bool(valid[k]))
        flags.append(est.settling)
    # settle_at_start: VQF's own start settles alike; the arm starts still, so 0.1 s of it
    assert all(flags[:11]) and not any(flags[12:])
    assert not OrientationEstimator(RATE_HZ, replace(UNDER_COILS, settle_at_start=False)).settling
    flags = []
    est.update_steps(241, gyr[1440], acc[1440], mag[1440], bool(valid[1440]))
    for k in range(1441, 1700):
        flags.append(est.settling)
        est.update(gyr[k], acc[k], mag[k], bool(valid[k]))
    first_settled = flags.index(False)
    assert 115 <= first_settled <= 121 and not any(flags[first_settled:])  # 1 s after the restart

    still = OrientationEstimator(RATE_HZ, UNDER_COILS)
    rng = np.random.default_rng(3)
    g, a, m = np.zeros(3), np.array([0.0, 0.0, 9.81]), np.array([0.3, 0.0, -0.9])
    for _ in range(300):
        still.update(g + rng.normal(0, 0.01, 3), a + rng.normal(0, 0.01, 3), m)
    still.update_steps(100, g, a, m)
    flags = []
    for _ in range(60):
        flags.append(still.settling)
        still.update(g + rng.normal(0, 0.01, 3), a + rng.normal(0, 0.01, 3), m)
    assert all(flags[:10]) and not any(flags[13:])  # calm: settled after 12 samples


def test_a_vqf_that_never_rested_takes_its_vertical_bias_from_its_heading_corrections(walk_started_in_motion):
    """heading_bias_window_s (1.5 s under the coils): the source MTx started mid-walk never rests, so
    VQF never estimates its gyro bias about the vertical, and its heading lags by that bias times its
    heading time constant. The slope of VQF's heading correction over each clean window is that bias
    (measured, last 3 s: 9.9 -> 2.1 deg). Streaming and batch alike."""
    from dataclasses import replace

    from tracker.orientation import UNDER_COILS

    gyr, acc, mag, valid, truth = walk_started_in_motion
    assert UNDER_COILS.heading_bias_window_s == 1.5
    errors = {}
    for name, opts in (("on", UNDER_COILS), ("off", replace(UNDER_COILS, heading_bias_window_s=0.0))):
        est = OrientationEstimator(RATE_HZ, opts)
        q = np.array([est.update(gyr[k], acc[k], mag[k], bool(valid[k])) for k in range(len(gyr))])
        err = np.degrees((Rotation.from_quat(q, scalar_first=True) * truth.inv()).magnitude())
        errors[name] = float(np.sqrt(np.mean(err[-int(3 * RATE_HZ):] ** 2)))
        if name == "on":
            assert np.array_equal(estimate(gyr, acc, mag, RATE_HZ, mag_valid=valid, options=opts), q)
    assert errors["on"] < 4.0 and errors["on"] < 0.4 * errors["off"], errors


def test_the_heading_bias_is_idle_after_a_still_start():
    """A VQF that learnt its bias at rest (the still start) never takes a bias from its heading."""
    from dataclasses import replace

    n = 1500
    rng = np.random.default_rng(6)
    gyr, acc, mag, on = coil_schedule_inputs(n)
    gyr = gyr + rng.normal(0.0, 0.011, (n, 3)) + np.radians([0.5, -0.3, 0.8])
    acc = acc + rng.normal(0.0, 0.011, (n, 3))
    mag = mag + rng.normal(0.0, 0.002, (n, 3))
    base = OrientationOptions(static_field=True)
    assert np.array_equal(
        estimate(gyr, acc, mag, RATE_HZ, mag_valid=~on, options=replace(base, heading_bias_window_s=1.5)),
        estimate(gyr, acc, mag, RATE_HZ, mag_valid=~on, options=base))
    with pytest.raises(ValueError, match="heading_bias_gain"):
        replace(base, heading_bias_gain=0.0).validate()


def _rest_spans_s(options: OrientationOptions, gyr: np.ndarray, acc: np.ndarray) -> list[tuple[float, float]]:
    """The (start, end) times of VQF's rest detections with these options' thresholds, 6D."""
    from tracker.orientation import _make_vqf

    rest = _make_vqf(RATE_HZ, options).updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc))
    flags = np.concatenate([[False], rest["restDetected"].astype(bool), [False]])
    edges = np.flatnonzero(np.diff(flags.astype(int)))
    return [(a / RATE_HZ, (b - 1) / RATE_HZ) for a, b in zip(edges[::2], edges[1::2], strict=True)]


@pytest.mark.parametrize("profile", ["paper", "noiseless"])
def test_vqfs_rest_detector_sees_an_mtx_at_rest_and_not_in_a_slow_turn(profile):
    """The source MTx of the T1 latero-flexion (seed 0) rests for its first 2 s and its last 1.5 s;
    in between the pelvis rolls 5 deg to and fro over 3 s (at most 1.7 deg/s). VQF's thresholds (2
    deg/s, 0.5 m/s^2) never see the noisy MTx at rest (its gyro's per-sample noise, 0.63 deg/s per
    axis, breaks every rest), and on exact data take the whole roll for a rest and its rate for a gyro
    bias (a 1.5 deg tilt error, measured). The thresholds the pipeline derives from the datasheet
    MTx's noise (PipelineOptions.rest_th_noise_factor: 4.4 deg/s, 0.076 m/s^2) see the two rests
    and, between them, no more than the turnarounds."""
    from tracker.orientation import UNDER_COILS
    from tracker.pipeline import PipelineOptions, rest_thresholds_from_noise
    from tracker.simulation.generate import generate

    o = PipelineOptions()
    mtx = rest_thresholds_from_noise(o, o.filter.source_acc_noise_density)
    assert mtx.rest_th_gyr_deg_s == pytest.approx(4.38, abs=0.01)
    assert mtx.rest_th_acc_mps2 == pytest.approx(0.0759, abs=1e-4)

    res = generate("t1_lateroflexion", seed=0, profile=profile, keep_internal=False)
    row = res.imu_names.index("source")
    gyr, acc = res.gyr_radps[:, row], res.acc_mps2[:, row]
    duration = len(res.index) / RATE_HZ
    spans = _rest_spans_s(mtx, gyr, acc)
    assert spans and spans[0][0] < 2.0 and spans[-1][1] > duration - 0.1, spans
    # mid-movement at most the instants at its turnarounds, where the pelvis is all but still (exact
    # data: 25 ms at five of them)
    assert sum(end - start for start, end in spans if 3.0 < end < duration - 2.0) < 0.2, spans
    vqf_own = _rest_spans_s(UNDER_COILS, gyr, acc)  # VQF's thresholds
    if profile == "paper":
        assert vqf_own == []
    else:
        assert any(start < 3.0 and end > 10.0 for start, end in vqf_own), vqf_own
