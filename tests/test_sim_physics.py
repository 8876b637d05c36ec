"""The simulation's physics against closed forms: keyframe splines, rigid-body kinematics, the MTx
at rest, on a circle and spinning, and the coil field it sees (on the axis, far away)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sim_helpers import scenario_doc

from tracker.coil_model import MU0_T_M_PER_A
from tracker.simulation.generate import Simulator, generate
from tracker.simulation.profiles import NOISELESS
from tracker.simulation.scenario import parse_scenario
from tracker.simulation.sensors import GRAVITY_MPS2, specific_force_S
from tracker.simulation.trajectory import Channels, Periodic, Trajectory

NAN = np.full((1, 6), np.nan)


def run(doc, profile=NOISELESS, seed=0):
    return generate(parse_scenario(doc, "test.toml"), seed=seed, profile=profile, vary=False)


def test_min_jerk_segment_is_the_closed_form():
    t = np.array([1.0, 3.0])
    val = np.array([[0.0] * 6, [0.5, -1.0, 2.0, 0.0, 0.0, 0.0]])
    tr = Trajectory(Channels(t, val, np.zeros((2, 6)), np.zeros((2, 6))))
    ts = np.linspace(1.0, 3.0, 41)
    v, d1, d2 = tr.channel_values(ts)
    s = (ts - 1.0) / 2.0
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    np.testing.assert_allclose(v[:, :3], shape[:, None] * val[1, :3], atol=1e-12)
    np.testing.assert_allclose(d1[:, :3], (30 * s**2 * (1 - s) ** 2 / 2.0)[:, None] * val[1, :3], atol=1e-12)
    # before and after: at rest at the keyframes
    v, d1, d2 = tr.channel_values(np.array([0.0, 5.0]))
    np.testing.assert_allclose(v[:, :3], [[0, 0, 0], val[1, :3]], atol=1e-12)
    assert np.all(d1 == 0) and np.all(d2 == 0)


@pytest.mark.parametrize("mode", ["min_jerk", "through"])
@pytest.mark.parametrize("seq", ["ZYX", "xyz", "ZXZ"])
def test_derivatives_are_exact_and_continuous(mode, seq):
    rng = np.random.default_rng(3)
    t = np.array([0.0, 1.0, 2.5, 4.0])
    tr = Trajectory(
        Channels(t, rng.normal(size=(4, 6)), np.full((4, 6), np.nan), np.full((4, 6), np.nan)),
        seq,
        (Periodic("orientation", 1, 0.3, 1.1, 0.2, (0.5, 1.0, 3.0, 3.5)), Periodic("position", 0, 0.1, 2.0)),
        mode,
    )
    # the rotation is scipy's Euler rotation of the channel values
    ts = np.linspace(0.05, 3.95, 400)
    k = tr.evaluate(ts)
    v, _, _ = tr.channel_values(ts)
    assert np.max((Rotation.from_euler(seq, v[:, 3:]).inv() * k.rotation).magnitude()) < 1e-12
    # central differences (step 1e-5 s) of position, velocity, rotation and angular rate
    h = 1e-5
    kp, km = tr.evaluate(ts + h), tr.evaluate(ts - h)
    np.testing.assert_allclose((kp.position_m - km.position_m) / (2 * h), k.velocity_mps, atol=1e-6)
    np.testing.assert_allclose((kp.velocity_mps - km.velocity_mps) / (2 * h), k.acceleration_mps2, atol=1e-5)
    w_fd = (kp.rotation * km.rotation.inv()).as_rotvec() / (2 * h)
    np.testing.assert_allclose(w_fd, k.angular_rate_radps, atol=1e-6)
    al_fd = (kp.angular_rate_radps - km.angular_rate_radps) / (2 * h)
    np.testing.assert_allclose(al_fd, k.angular_acc_radps2, atol=1e-4)
    # continuity of acceleration and angular rate across every keyframe
    for tk in t[1:-1]:
        a, b = tr.evaluate(np.array([tk - 1e-9])), tr.evaluate(np.array([tk + 1e-9]))
        np.testing.assert_allclose(a.acceleration_mps2, b.acceleration_mps2, atol=1e-6)
        np.testing.assert_allclose(a.angular_rate_radps, b.angular_rate_radps, atol=1e-6)
        np.testing.assert_allclose(a.angular_acc_radps2, b.angular_acc_radps2, atol=1e-6)


def test_specific_force_at_rest_is_minus_g_rotated_exactly():
    rng = np.random.default_rng(0)
    for _ in range(5):
        ori = rng.uniform(-170, 170, 3)
        ori[1] = rng.uniform(-85, 85)
        doc = scenario_doc(
            [{"name": "b", "parent": "world", "position": [0.3, -0.2, 1.4], "orientation": ori.tolist()}],
            [{"name": "s", "body": "b"}],
            duration=0.5,
        )
        res = run(doc)
        R = Rotation.from_euler("ZYX", ori, degrees=True)
        expected = R.inv().apply([0.0, 0.0, GRAVITY_MPS2])  # f = R^T (a - g), a = 0, g = (0, 0, -9.81)
        np.testing.assert_allclose(res.acc_mps2[:, 1], np.broadcast_to(expected, (60, 3)), atol=1e-12)
        np.testing.assert_allclose(res.gyr_radps[:, 1], 0.0, atol=1e-12)
        # the source MTx sits level: f = (0, 0, +g)
        np.testing.assert_allclose(
            res.acc_mps2[:, 0], np.broadcast_to([0, 0, GRAVITY_MPS2], (60, 3)), atol=1e-12
        )
    assert np.array_equal(specific_force_S(np.zeros((1, 3)), Rotation.identity(1)), [[0, 0, GRAVITY_MPS2]])


def test_circle_at_constant_speed_gives_centripetal_acceleration():
    r, f = 0.4, 0.5  # a point on a turntable: radius 0.4 m, 0.5 rev/s, yaw rate constant
    w = 2 * math.pi * f
    rate = math.degrees(w)
    doc = scenario_doc(
        [
            {
                "name": "table",
                "parent": "world",
                "position": [2.0, 1.0, 1.0],
                "interpolation": "min_jerk",
                "keyframes": [
                    {"t": 0.0, "orientation": [0, 0, 0], "angle_rate": [rate, 0, 0]},
                    {"t": 4.0, "orientation": [4.0 * rate, 0, 0], "angle_rate": [rate, 0, 0]},
                ],
            }
        ],
        [{"name": "s", "body": "table", "position": [r, 0.0, 0.0]}],
    )
    res = run(doc)
    tr = res.internal_truth["s"]
    centre = res.scenario.earth.R_G_W.apply([2.0, 1.0, 1.0])  # truth is in G (magnetic north)
    radial = tr.position_m - centre
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), r, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(tr.velocity_mps, axis=1), w * r, rtol=1e-12)
    np.testing.assert_allclose(tr.acceleration_mps2, -(w**2) * radial, atol=1e-9)
    # in the sensor frame (x radial outward): f = (-w^2 r, 0, g), gyro = (0, 0, w)
    np.testing.assert_allclose(
        res.acc_mps2[:, 1], np.broadcast_to([-(w**2) * r, 0, GRAVITY_MPS2], (480, 3)), atol=1e-9
    )
    np.testing.assert_allclose(res.gyr_radps[:, 1], np.broadcast_to([0, 0, w], (480, 3)), atol=1e-12)


def test_translating_circle_from_periodic_components():
    r, f = 0.25, 0.8
    w = 2 * math.pi * f
    doc = scenario_doc(
        [
            {
                "name": "b",
                "parent": "world",
                "position": [0, 0, 1.0],
                "orientation": [30, 0, 0],
                "periodic": [
                    {"quantity": "position", "axis": "x", "amplitude": r, "frequency_hz": f, "phase": 90},
                    {"quantity": "position", "axis": "y", "amplitude": r, "frequency_hz": f, "phase": 0},
                ],
            }
        ],
        [{"name": "s", "body": "b"}],
    )
    res = run(doc)
    tr = res.internal_truth["s"]
    rel = tr.position_m - [0, 0, 1.0]
    np.testing.assert_allclose(np.linalg.norm(tr.velocity_mps, axis=1), w * r, rtol=1e-12)
    np.testing.assert_allclose(tr.acceleration_mps2, -(w**2) * rel, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(res.acc_mps2[:, 1, :2], axis=1), w**2 * r, rtol=1e-12)


def test_constant_rate_rotation_about_a_tilted_axis():
    # a body spinning at 90 deg/s about its own x axis, the body tilted: the gyro reads (w, 0, 0)
    w_dps = 90.0
    doc = scenario_doc(
        [
            {
                "name": "b",
                "parent": "world",
                "position": [0.5, 0, 1.0],
                "euler": "ZYX",
                "keyframes": [
                    {"t": 0.0, "orientation": [20, 35, 0], "angle_rate": [0, 0, w_dps]},
                    {"t": 4.0, "orientation": [20, 35, 4 * w_dps], "angle_rate": [0, 0, w_dps]},
                ],
            }
        ],
        [{"name": "s", "body": "b"}],
    )
    res = run(doc)
    np.testing.assert_allclose(
        res.gyr_radps[:, 1], np.broadcast_to([math.radians(w_dps), 0, 0], (480, 3)), atol=1e-12
    )
    axis_G = res.truth["s"].angular_rate_radps / math.radians(w_dps)
    expect = Rotation.from_euler("ZYX", [20, 35, 0], degrees=True).apply([1, 0, 0])
    expect = res.scenario.earth.R_G_W.apply(expect)
    np.testing.assert_allclose(axis_G, np.broadcast_to(expect, axis_G.shape), atol=1e-12)


def _static_field_doc(position, model="loop", pulses=None):
    return scenario_doc(
        [{"name": "b", "parent": "src", "position": position}],
        [{"name": "s", "body": "b"}],
        duration=2.0,
        extra={"coils": {"model": model}, "pulses": pulses or {"start_s": 1.0, "rise_tau_s": 0.0}},
    )


@pytest.mark.parametrize("z", [0.05, 0.12, 0.3])
def test_loop_field_on_the_axis(z):
    res = run(_static_field_doc([0.0, 0.0, z]))
    e = res.scenario.earth.strength_T
    k_on = 146  # the Z pulse (slot 2) switches on at sample 120 + 2 * 12 = 144
    dB = (res.mag_norm[k_on, 1] - res.mag_norm[100, 1]) * e
    N, I, a = 50, 1.5, 0.0275
    expected = MU0_T_M_PER_A * N * I * a**2 / (2 * (a**2 + z**2) ** 1.5)
    if abs(expected + res.mag_norm[100, 1, 2] * e) < 74e-6:  # below the range: compare exactly
        np.testing.assert_allclose(dB, [0, 0, expected], rtol=1e-9, atol=1e-15)
    else:  # the magnetometer clips at +-75 uT
        assert res.mag_norm[k_on, 1, 2] * e == pytest.approx(75e-6, rel=1e-12)


def test_dipole_limit_far_away():
    r = 0.9
    out = {}
    for model in ("loop", "dipole"):
        res = run(_static_field_doc([r, 0.0, 0.0], model))
        e = res.scenario.earth.strength_T
        out[model] = (res.mag_norm[124, 1] - res.mag_norm[100, 1]) * e  # X pulse from sample 120, on its axis
    m = 50 * 1.5 * math.pi * 0.0275**2
    dipole_axis = MU0_T_M_PER_A * 2 * m / (4 * math.pi * r**3)
    np.testing.assert_allclose(out["dipole"], [dipole_axis, 0, 0], rtol=1e-9, atol=1e-15)
    # the loop tends to the dipole: relative difference of order (a / r)^2
    assert abs(out["loop"][0] / dipole_axis - 1) < 2 * (0.0275 / r) ** 2
    assert abs(out["loop"][0] / dipole_axis - 1) > 1e-6


def test_source_magnetometer_clips_on_the_pulses():
    res = generate("arm_abduction", seed=0, profile=NOISELESS)
    e = res.scenario.earth.strength_T
    src = np.abs(res.mag_norm[:, 0]) * e
    for p in res.pulses[:6]:
        inside = src[p.start_index + 2 : p.end_index]
        assert np.all(inside.max(axis=1) == pytest.approx(75e-6, rel=1e-12)), p
    assert src[60].max() < 60e-6  # no pulse: the earth field


def test_simulator_chunks_do_not_change_the_result():
    sc = parse_scenario(
        scenario_doc(
            [
                {
                    "name": "b",
                    "parent": "src",
                    "position": [0.3, 0.1, 0.2],
                    "periodic": [
                        {"quantity": "orientation", "axis": 0, "amplitude": 30, "frequency_hz": 0.7}
                    ],
                }
            ],
            [{"name": "s", "body": "b"}],
            duration=3.0,
        ),
        "t.toml",
    )
    from tracker.simulation.profiles import PAPER

    a = Simulator(sc, 5, PAPER, chunk_samples=120)
    b = Simulator(sc, 5, PAPER, chunk_samples=120)
    ca = [a.run_chunk(c) for c in range(a.n_chunks)]
    # b: magnetometer advanced sample by sample
    cb = []
    for c in range(b.n_chunks):
        prep = b.prepare(c)
        for k in range(prep.k1 - prep.k0):
            b.advance(prep, k + 1)
        cb.append(b.finish(prep))
    for x, y in zip(ca, cb, strict=True):
        assert np.array_equal(x.mag_norm, y.mag_norm)
        assert np.array_equal(x.acc_mps2, y.acc_mps2)


def test_magnet_and_soft_iron_sphere_fields():
    e_T = 48.9e-6
    c = [0.5, 0.0, 1.0]  # W: half a metre north of the source, at its height
    sensor_at = [0.5, 0.0, 1.2]  # 20 cm above the object
    doc = scenario_doc(
        [{"name": "b", "parent": "world", "position": sensor_at}],
        [{"name": "s", "body": "b"}],
        duration=0.9,  # before the first pulse: earth field only (+ the disturbance)
        extra={"earth": {"declination_deg": 0.0}},
    )
    clean = run(doc).mag_norm[10, 1] * e_T
    m = [0.0, 0.0, 0.05]  # A m^2, pointing up: on its axis B = mu0 2 m / (4 pi d^3)
    doc["disturbance"] = [{"kind": "magnet", "center": c, "moment_Am2": m}]
    with_magnet = run(doc).mag_norm[10, 1] * e_T
    expected = MU0_T_M_PER_A * 2 * 0.05 / (4 * math.pi * 0.2**3)
    np.testing.assert_allclose(with_magnet - clean, [0, 0, expected], rtol=1e-9, atol=1e-15)
    # a soft-iron sphere (radius 5 cm) magnetised by the earth field B0: m = 4 pi a^3 / mu0 K B0
    a, mu = 0.05, 1000.0
    doc["disturbance"] = [{"kind": "ferromagnetic", "center": c, "radius": a, "relative_permeability": mu}]
    with_iron = run(doc).mag_norm[10, 1] * e_T
    B0 = clean  # the sensor is level and the source far: the sensor frame is G here
    K = (mu - 1) / (mu + 2)
    d = np.array([0, 0, 0.2])
    m_ind = 4 * math.pi * a**3 / MU0_T_M_PER_A * K * B0
    u = d / np.linalg.norm(d)
    dip = MU0_T_M_PER_A / (4 * math.pi * 0.2**3) * (3 * u * (u @ m_ind) - m_ind)
    np.testing.assert_allclose(with_iron - clean, dip, rtol=1e-6, atol=1e-12)
    assert np.linalg.norm(with_iron - clean) > 1e-6  # a compass-sized disturbance: microtesla at 20 cm
