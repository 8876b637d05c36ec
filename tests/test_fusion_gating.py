"""Gating helpers: chi-square thresholds, the disturbance monitor, the earth-field check, and the joint
gate with the monitor on per-pulse updates through a spell of distorted fields."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_fusion_motion import Motion, sample
from test_fusion_tight import COILS, CYCLE, MID, PRECISE_SOURCE, R_LEVER, RATE_HZ, SLOT, pulse, truth_field

from tracker.fusion import FilterOptions, FusionFilter
from tracker.fusion.gating import (
    DisturbanceMonitor,
    chi2_gate,
    joint_gate,
    nis,
)
from tracker.fusion.tight import apply_pulse


def test_chi2_gate_values_and_refusals():
    # textbook table of the chi-square quantiles
    assert chi2_gate(1) == pytest.approx(6.6349, abs=1e-4)
    assert chi2_gate(3) == pytest.approx(11.3449, abs=1e-4)
    assert chi2_gate(6) == pytest.approx(16.8119, abs=1e-4)
    assert chi2_gate(3, 0.95) == pytest.approx(7.8147, abs=1e-4)
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="dof"):
            chi2_gate(bad)
    with pytest.raises(ValueError, match="probability"):
        chi2_gate(3, 1.0)


def test_nis_and_the_gate_reject_one_percent_of_consistent_innovations():
    rng = np.random.default_rng(11)
    L = np.array([[2.0, 0.0, 0.0], [0.5, 1.0, 0.0], [-0.3, 0.2, 0.7]])
    S = L @ L.T
    nu = rng.normal(size=3)
    assert nis(nu, S) == pytest.approx(nu @ np.linalg.inv(S) @ nu, rel=1e-12)
    draws = (L @ rng.normal(size=(3, 20000))).T
    rejected = np.mean([nis(d, S) > chi2_gate(3) for d in draws])
    assert 0.0085 < rejected < 0.0115, rejected
    with pytest.raises(ValueError, match="positive definite"):
        nis(nu, -S)
    with pytest.raises(ValueError, match="3x3"):
        nis(nu, np.eye(2))


def feed(monitor: DisturbanceMonitor, outcomes: str) -> list[bool]:
    """'a' accepted, 'r' rejected; the flag after each."""
    return [monitor.record(c == "a") for c in outcomes]


def test_monitor_raises_on_a_run_and_clears_after_accepts():
    m = DisturbanceMonitor(reject_count=3, window=5, clear_after=3)
    flags = feed(m, "arara" + "r" + "aa" + "a" + "a")
    # third rejection inside five updates (not consecutive) raises; three accepted in a row clear it
    assert flags == [False, False, False, False, False, True, True, True, False, False]
    assert (m.accepted, m.rejected, m.raised) == (7, 3, 1)
    # old rejections still in the window do not re-raise on an accept; one more rejection with three
    # in the window does
    m2 = DisturbanceMonitor(3, 10, 2)
    assert feed(m2, "rrr")[-1] and not feed(m2, "aa")[-1]
    assert not m2.record(True)
    assert m2.record(False) and m2.raised == 2
    # a rejection while disturbed restarts the clearing count
    m3 = DisturbanceMonitor(2, 3, 3)
    assert feed(m3, "rr" + "aa" + "r" + "aa") == [False, True, True, True, True, True, True]
    assert m3.rejected_while_disturbed == 1 and not feed(m3, "a")[-1]


def test_monitor_ignores_the_gates_own_false_alarms():
    """1 % isolated rejections (a consistent filter at a 99 % gate) seldom raise the 3-in-15 flag: at
    most the binomial rate, P(>= 3 of 15) = 4.3e-4 per cycle (about 2 in these 5000 cycles)."""
    rng = np.random.default_rng(5)
    m = DisturbanceMonitor()
    outcomes = rng.random(5000) > 0.01
    flagged = [m.record(bool(a)) for a in outcomes]
    assert m.raised <= 5 and sum(flagged) < 0.01 * len(outcomes)
    assert m.rejected == int((~outcomes).sum()) > 20


def test_monitor_refuses_bad_settings_and_resets():
    with pytest.raises(ValueError, match="exceeds window"):
        DisturbanceMonitor(6, 5)
    with pytest.raises(ValueError, match="clear_after"):
        DisturbanceMonitor(2, 5, 0)
    m = DisturbanceMonitor(2, 2, 5)
    feed(m, "rr")
    assert m.disturbed
    m.reset()
    assert not m.disturbed and m.rejected == 2 and not m.record(False)


# Enschede 2006 (magnetic.md section 4): 48.9 uT, dip 67.3 deg; G is X north, Y west, Z up.
def run_disturbed(policy: str, disturbed_s: tuple[float, float] | None):
    """Per-pulse tracking (test_fusion_tight's setting, white IMU noise added) with the fields of a time
    span distorted as metal near the source does: each pulse's field scaled by 1.15 and turned by 8 deg.

    As the pipeline does (a cycle's pulses arrive together, after the cycle): the three pulses are
    applied at their own samples on a copy of the filter taken at the first; policy "gated" keeps the
    cycle only if joint_gate passes its three NIS, else the copy is dropped and the filter re-predicts
    from the snapshot; "ungated" keeps every cycle; "oracle" drops exactly the disturbed ones (the best
    any gate can do: dead reckoning through the spell). Returns the position error and the monitor's
    flag per sample, and the monitor.
    """
    seconds = 12.0
    n = int(seconds * RATE_HZ)
    s = sample(Motion(), RATE_HZ, n)
    opts = FilterOptions()
    rng = np.random.default_rng(2)
    root_dt = math.sqrt(1.0 / RATE_HZ)
    gyr = s.gyr_sensor + rng.normal(0, opts.gyr_noise_density / root_dt, (n + 1, 3))
    acc = s.acc_sensor + rng.normal(0, opts.acc_noise_density / root_dt, (n + 1, 3))
    R_gm = Rotation.from_rotvec([0.05, -0.1, 0.4]).as_matrix()
    distort = 1.15 * Rotation.from_rotvec(np.radians([0.0, 8.0, 0.0])).as_matrix()
    flt = FusionFilter(RATE_HZ, s.p_rel[0], s.R[0].as_matrix(), velocity_mps=s.v_rel[0], options=opts)
    monitor = DisturbanceMonitor()
    err, flag = np.zeros(n + 1), np.zeros(n + 1, bool)
    snapshot, first, nis_values = None, 0, []
    for k in range(1, n + 1):
        flt.predict(acc[k], gyr[k], s.f_source_global[k])
        in_cycle = k % CYCLE
        if in_cycle % SLOT == MID and in_cycle // SLOT < 3:
            coil = in_cycle // SLOT
            if coil == 0:
                snapshot, first, nis_values = copy.copy(flt), k, []
            z = truth_field(s.p_rel[k], s.R[k].as_matrix(), R_gm, coil)
            if coil == 0:
                spoilt = False
            if disturbed_s is not None and disturbed_s[0] <= k / RATE_HZ < disturbed_s[1]:
                z = distort @ z
                spoilt = True
            z = z + rng.normal(0, 2e-9, 3)
            nis_values.append(
                apply_pulse(flt, pulse(coil, k, z), R_gm, R_LEVER, COILS, 1.5, PRECISE_SOURCE).nis
            )
            if coil == 2:
                if policy == "gated":
                    accepted = joint_gate(nis_values, [3, 3, 3])
                else:
                    accepted = policy == "ungated" or not spoilt
                monitor.record(accepted)
                if not accepted:  # drop the cycle: back to the snapshot, predict again to k
                    flt = snapshot
                    err[first] = np.linalg.norm(flt.position_m - s.p_rel[first])
                    for j in range(first + 1, k + 1):
                        flt.predict(acc[j], gyr[j], s.f_source_global[j])
                        err[j] = np.linalg.norm(flt.position_m - s.p_rel[j])
        err[k] = np.linalg.norm(flt.position_m - s.p_rel[k])
        flag[k] = monitor.disturbed
    return err, flag, monitor


def test_gate_and_monitor_ride_out_distorted_fields():
    """Fields 15 % too strong and turned 8 deg for 2 s. Gated, the filter dead-reckons through the spell as
    if it knew which cycles were bad; ungated, it follows the distortion. The flag rises during the spell
    and clears after it (three clean cycles)."""
    span = (5.0, 7.0)
    inside = slice(int(span[0] * RATE_HZ), int(span[1] * RATE_HZ) + CYCLE)
    after = slice(int((span[1] + 3.0) * RATE_HZ), None)
    clean, clean_flag, _ = run_disturbed("gated", None)
    gated, flag, monitor = run_disturbed("gated", span)
    oracle, _, _ = run_disturbed("oracle", span)
    ungated, _, _ = run_disturbed("ungated", span)
    assert not clean_flag.any()
    assert flag[inside].any() and not flag[after].any() and monitor.raised == 1
    assert gated[inside].max() < 1.2 * oracle[inside].max(), (gated[inside].max(), oracle[inside].max())
    # measured: gated 33 mm, oracle 51 mm, ungated 111 mm at worst inside; clean 10 mm
    assert ungated[inside].max() > 2.5 * gated[inside].max(), (ungated[inside].max(), gated[inside].max())

    def rms(e, part):
        return float(np.sqrt(np.mean(e[part] ** 2)))

    since_3s, last_3s = slice(CYCLE * 5, None), slice(-360, None)
    assert rms(gated, since_3s) < 0.5 * rms(ungated, since_3s)  # measured 13.2 against 32.2 mm
    assert rms(gated, last_3s) < 1.5 * rms(clean, last_3s)  # recovered: measured 5.4 against 4.8 mm


def test_joint_gate():
    assert joint_gate([2.0, 3.0, 4.0], [3, 3, 3])
    assert not joint_gate([8.0, 8.0, 8.0], [3, 3, 3])  # each passes at 3 dof (11.3), the sum fails (21.7)
    assert not joint_gate([17.0, 0.1, 0.1], [3, 3, 3])  # one gross outlier diluted: the per-pulse test
    assert joint_gate([17.0, 0.1, 0.1], [3, 3, 3], per_update_probability=None)
    assert not joint_gate([1.0, float("nan")], [3, 3])
    with pytest.raises(ValueError, match="one dof per NIS"):
        joint_gate([1.0], [3, 3])


def test_the_joint_gates_excess_is_its_tightest_tests_ratio():
    """The soft gate scales a rejected cycle's noise by joint_gate_excess: one gross pulse diluted by two
    good ones fails the per-pulse test only, and its excess (hence its noise) must still be above 1
    (it was the sum's ratio, 0.92 for these NIS, until 2026-12-24: more weight than an accepted cycle)."""
    from tracker.fusion.gating import joint_gate_excess

    one_gross = [19.0, 0.5, 0.5]
    assert sum(one_gross) < chi2_gate(9) and not joint_gate(one_gross, [3, 3, 3])
    assert joint_gate_excess(one_gross, [3, 3, 3]) == pytest.approx(19.0 / chi2_gate(3, 0.999))
    assert 19.0 / chi2_gate(3, 0.999) > 1.0
    spread = [9.0, 9.0, 9.0]  # each pulse passes, the sum does not
    assert joint_gate_excess(spread, [3, 3, 3]) == pytest.approx(27.0 / chi2_gate(9))
    assert not joint_gate(spread, [3, 3, 3])
    assert joint_gate_excess([2.0, 3.0, 1.0], [3, 3, 3]) < 1.0 and joint_gate([2.0, 3.0, 1.0], [3, 3, 3])
    assert joint_gate_excess(one_gross, [3, 3, 3], per_update_probability=None) < 1.0
    assert joint_gate_excess([1.0, float("nan"), 1.0], [3, 3, 3]) == math.inf
