"""The MTx model: integrating its noiseless output recovers the truth; its errors have the configured
statistics; seeds make repetitions that differ, reproducibly."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sim_helpers import scenario_doc

from tracker.simulation.generate import generate
from tracker.simulation.profiles import DATASHEET, NOISELESS, PAPER, get_profile
from tracker.simulation.scenario import parse_scenario
from tracker.simulation.sensors import GRAVITY_W_MPS2


def tumbling_doc(duration):
    """A hand-held sensor wandering and tumbling about all axes (keyframes every 2 s, 'through')."""
    rng = np.random.default_rng(42)
    kfs = []
    for i, t in enumerate(np.arange(0.0, duration + 0.01, 2.0)):
        pos = (0.0, 0.0, 0.0) if i == 0 else tuple(rng.uniform(-0.3, 0.3, 3))
        ori = (
            (0.0, 0.0, 0.0)
            if i == 0
            else (rng.uniform(-150, 150), rng.uniform(-60, 60), rng.uniform(-150, 150))
        )
        kfs.append(
            {"t": float(t), "position": [float(v) for v in pos], "orientation": [float(v) for v in ori]}
        )
    body = {
        "name": "hand",
        "parent": "src",
        "position": [0.4, 0, 0],
        "interpolation": "through",
        "keyframes": kfs,
    }
    return scenario_doc(
        [body], [{"name": "s", "body": "hand", "position": [0.3, 0.1, 0.0]}], duration=duration
    )


def test_integrated_gyro_follows_the_truth_for_60_s():
    res = generate(
        parse_scenario(tumbling_doc(60.0), "t.toml"), profile=NOISELESS, vary=False, keep_internal=False
    )
    w = res.gyr_radps[:, 1]
    truth = res.truth["s"].rotation
    dt = 1.0 / res.rate_hz
    assert np.degrees(np.abs(w).max()) > 100  # it really tumbles
    q = truth[0]
    errs = []
    for k in range(len(w) - 1):
        # second-order increment with the coning correction (Bortz):
        # theta = (w_k + w_k+1) dt / 2 + (w_k x w_k+1) dt^2 / 12
        theta = 0.5 * (w[k] + w[k + 1]) * dt + np.cross(w[k], w[k + 1]) * dt * dt / 12.0
        q = q * Rotation.from_rotvec(theta)
        errs.append((truth[k + 1].inv() * q).magnitude())
    assert res.t_s[-1] >= 59.9
    assert math.degrees(max(errs)) < 0.1


def test_double_integrated_specific_force_follows_the_position_for_5_s():
    res = generate(
        parse_scenario(tumbling_doc(6.0), "t.toml"), profile=NOISELESS, vary=False, keep_internal=False
    )
    tr = res.truth["s"]
    R = tr.rotation
    # a_G = R f + g, in G (gravity is along -Z in G as in W)
    a = R.apply(res.acc_mps2[:, 1]) + GRAVITY_W_MPS2
    np.testing.assert_allclose(a, tr.acceleration_mps2, atol=1e-9)
    dt = 1.0 / res.rate_hz
    n = int(5.0 * res.rate_hz) + 1
    p, v = tr.position_m[0].copy(), tr.velocity_mps[0].copy()
    worst = 0.0
    for k in range(n - 1):
        # exact for an acceleration linear over the step:
        # v += (a_k + a_k+1) dt / 2;  p += v dt + (2 a_k + a_k+1) dt^2 / 6
        p = p + v * dt + (2 * a[k] + a[k + 1]) * dt * dt / 6.0
        v = v + 0.5 * (a[k] + a[k + 1]) * dt
        worst = max(worst, np.linalg.norm(p - tr.position_m[k + 1]))
    assert np.linalg.norm(tr.position_m[n - 1] - tr.position_m[0]) > 0.2  # it really moves
    assert worst < 1e-3


def static_doc(duration=20.0):
    return scenario_doc(
        [{"name": "b", "parent": "world", "position": [5.0, 5.0, 1.0]}],
        [{"name": "s", "body": "b"}],
        duration=duration,
    )


def test_datasheet_noise_bias_and_quantisation():
    sc = parse_scenario(static_doc(), "t.toml")
    res = generate(sc, seed=7, profile=DATASHEET, vary=False, keep_internal=False)
    gyr, acc, mag = res.gyr_radps[:, 1], res.acc_mps2[:, 1], res.mag_norm[:, 1]

    # white noise RMS per sample (the bias walk is slow: remove the mean of each second)
    def detrended_std(x):
        return np.std(x.reshape(-1, 120, 3) - x.reshape(-1, 120, 3).mean(axis=1, keepdims=True))

    assert detrended_std(gyr) == pytest.approx(DATASHEET.gyr.noise_rms, rel=0.1)
    assert detrended_std(acc) == pytest.approx(DATASHEET.acc.noise_rms, rel=0.1)
    e = sc.earth.strength_T
    assert detrended_std(mag) * e == pytest.approx(DATASHEET.mag.noise_rms, rel=0.1)
    # 16-bit codes over the ranges
    for x, m in ((gyr, DATASHEET.gyr), (acc, DATASHEET.acc), (mag * e, DATASHEET.mag)):
        codes = x / m.lsb
        np.testing.assert_allclose(codes, np.round(codes), atol=1e-6)
    # a constant gyro bias per run of the configured size (well above the noise of a 20 s mean)
    bias = gyr.mean(axis=0)
    assert np.all(np.abs(bias) < 5 * DATASHEET.gyr.bias_sd) and np.any(
        np.abs(bias) > 0.05 * DATASHEET.gyr.bias_sd
    )


def test_seeds_differ_and_repeat():
    a = generate("t1_rotation", seed=1, profile=PAPER, keep_internal=False)
    b = generate("t1_rotation", seed=1, profile=PAPER, keep_internal=False)
    c = generate("t1_rotation", seed=2, profile=PAPER, keep_internal=False)
    assert np.array_equal(a.mag_norm, b.mag_norm) and np.array_equal(a.acc_mps2, b.acc_mps2)
    assert np.array_equal(a.truth["t1"].position_m, b.truth["t1"].position_m)
    assert not np.array_equal(a.gyr_radps, c.gyr_radps)
    # the movement itself varies (amplitude, tempo), not only the noise
    assert np.abs(a.relative_position_m("t1") - c.relative_position_m("t1")).max() > 0.005


def test_magnetometer_low_pass_settles_as_a_first_order_filter():
    prof = NOISELESS.with_overrides(mag={"bandwidth_hz": 10.0})
    doc = scenario_doc(
        [{"name": "b", "parent": "src", "position": [0.2, 0.0, 0.0]}],
        [{"name": "s", "body": "b"}],
        duration=1.8,
        extra={"pulses": {"start_s": 1.0, "rise_tau_s": 0.0}},
    )
    res = generate(parse_scenario(doc, "t.toml"), profile=prof, vary=False, keep_internal=False)
    ideal = generate(parse_scenario(doc, "t.toml"), profile=NOISELESS, vary=False, keep_internal=False)
    k0 = 120  # the X pulse switches on at sample 120, off 60 ms later
    base = ideal.mag_norm[100, 1, 0]
    step = ideal.mag_norm[k0 + 3, 1, 0] - base
    tau = 1 / (2 * math.pi * 10.0)
    dt_int = 1 / 1200
    assert res.mag_norm[k0 - 1, 1, 0] == pytest.approx(base, abs=1e-12)
    for k in range(1, 8):
        # the current steps between two internal steps; the first-order-hold filter sees a ramp over
        # that step, i.e. a step half an internal step later
        t = k / 120 - dt_int / 2
        got = (res.mag_norm[k0 + k, 1, 0] - base) / step
        assert got == pytest.approx(1 - math.exp(-t / tau), abs=2e-3)
    assert res.mag_norm[k0 + 7, 1, 0] - base < 0.99 * step  # not settled at the end of the 60 ms pulse


def test_unknown_profile_is_named():
    with pytest.raises(ValueError, match="unknown noise profile 'loud'.*paper"):
        get_profile("loud")
    with pytest.raises(ValueError, match="unknown triad"):
        NOISELESS.with_overrides(baro={"noise_rms": 1.0})
