"""The pipeline from bytes to poses: deterministic, robust to gaps and bad rows, accurate on the
simulation's ground truth (tracker.evaluation.table runs the whole byte path)."""

import copy
import math
import random
import sys
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.samples import BusSample
from tracker.evaluation.table import pipeline_for_sim, records_of, run_scenario
from tracker.magnetic.demodulation import PulseFlags
from tracker.magnetic.options import MagneticOptions
from tracker.payloads import encode_pose_json
from tracker.pipeline import (
    DEFAULT_METHOD,
    METHODS,
    Pipeline,
    PipelineOptions,
    method_options,
    without_method,
)
from tracker.pose import PoseFlags
from tracker.replay import XM_CHANNEL, InputDecoder, options_for_profile, run_records
from tracker.simulation.generate import generate

STATIC = """
[scenario]
name = "static_arm"
duration = 12.0
[units]
length = "m"
angle = "deg"
time = "s"
euler = "ZYX"
[source]
body = "pelvis"
position = [-0.13, 0.0, 0.05]
orientation = [-129.2315, -24.0948, 153.4349]
imu_offset_m = [0.0, 0.0, 0.07]
[[body]]
name = "pelvis"
parent = "world"
position = [0, 0, 0.92]
orientation = [0, 0, 0]
[[sensor]]
name = "upper_arm"
body = "pelvis"
position = [-0.01, -0.24, 0.32]
orientation = [-90, 90, 0]
"""


@pytest.fixture(scope="module")
def sim():
    return generate("arm_abduction", seed=5, profile="paper", keep_internal=False)


def _pipeline(res, method="tight"):
    o = options_for_profile(method_options(method), "paper")
    o = replace(o, source_imu_offset_m=tuple(res.scenario.source.imu_offset_m),
                magnetic=replace(o.magnetic, hemisphere=res.hemisphere))
    return Pipeline(res.dids[0], {res.dids[1]: res.imu_names[1]}, o)


def _payloads(poses):
    return [encode_pose_json(replace(p, host_time_ns=0)) for p in poses]


@pytest.mark.parametrize("method", ["tight", "tight-joint"])  # the latter: early pulses, zero velocity, joint
def test_same_bytes_same_poses_bit_for_bit_in_any_chunking(sim, method):
    records = records_of(sim)
    first = _payloads(run_records(records, _pipeline(sim, method)))
    assert len(first) > 2000
    # the same bytes again, and cut into random pieces (reads split frames arbitrarily)
    rng = random.Random(1)
    pieces = []
    for ch, t, data in records:
        cuts = sorted(rng.sample(range(1, len(data)), min(3, len(data) - 1))) if len(data) > 1 else []
        for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
            pieces.append((ch, t, data[a:b]))
    assert _payloads(run_records(records, _pipeline(sim, method))) == first
    assert _payloads(run_records(pieces, _pipeline(sim, method))) == first


def test_deferred_work_may_run_any_time_before_the_next_input(sim):
    """The daemon takes a sample's poses one by one (feed_iter) and runs the work they do not wait for
    (demodulation, fixes) once they are published (run_deferred); replay leaves that to the next
    feed. The poses are the same bit for bit, and the fixes are really applied in both."""
    decoder = InputDecoder()
    items = [item for ch, t, data in records_of(sim) for item in decoder.feed(ch, data, t)]
    replayed = _pipeline(sim)
    first = [pose for item in items for pose in replayed.feed(item)]
    live = _pipeline(sim)
    second = []
    for item in items:
        second += live.feed_iter(item)
        live.run_deferred()
        live.run_deferred()  # a second call owes nothing
    assert _payloads(second) == _payloads(first)
    (stats,) = live.segment_stats().values()
    assert stats.updates_accepted > 20
    assert stats.updates_accepted == next(iter(replayed.segment_stats().values())).updates_accepted


def test_gaps_duplicates_and_lost_rows_never_break_the_clock(sim):
    records = records_of(sim)
    xm = [i for i, r in enumerate(records) if r[0] == XM_CHANNEL]
    drop = set(xm[900:950]) | set(xm[1500:1501]) | {xm[2000]}
    damaged = []
    for i, r in enumerate(records):
        if i in drop:
            continue
        damaged.append(r)
        if i == xm[1200]:
            damaged.append(r)  # a duplicated frame
    poses = list(run_records(damaged, _pipeline(sim)))
    idx = [p.index for p in poses]
    assert all(b > a for a, b in zip(idx, idx[1:], strict=False)), "indices must only go forward"
    gap_flags = [p.index for p in poses if p.flags & PoseFlags.GAP]
    assert len(gap_flags) == 3  # one flagged pose after each of the three gaps
    k0 = int(sim.index[0])
    truth = sim.relative_position_m(sim.imu_names[1])
    err = [np.linalg.norm(p.position_m - truth[p.index - k0]) for p in poses if p.index - k0 > 1300]
    assert np.sqrt(np.mean(np.square(err))) < 0.2, "the filter bridged the gaps without diverging"


def test_nan_rows_flag_the_segment_and_nothing_raises(sim):
    res = replace(sim, acc_mps2=sim.acc_mps2.copy(), gyr_radps=sim.gyr_radps.copy())
    res.acc_mps2[1000:1100, 1] = np.nan  # the remote MTx delivers nothing for a while
    res.gyr_radps[1500:1510, 0] = np.nan  # then the source's
    pl = _pipeline(res)
    poses = list(run_records(records_of(res), pl))
    have = {p.index - int(res.index[0]) for p in poses}
    assert not have & set(range(1000, 1100)) and not have & set(range(1500, 1510))
    assert max(have) == len(res.index) - 1  # it carried on to the end


def test_an_earth_field_off_its_reference_flags_the_compass(sim):
    """PoseFlags.COMPASS_DISTURBED: the earth field in the samples a VQF uses is off the reference it
    holds (norm by 30 %), at the segment's MTx or at the source's; never on the clean abduction, and
    counted per segment (it was never raised until 2026-12-24)."""
    def flagged(windows):
        res = replace(sim, mag_norm=sim.mag_norm.copy())
        for row, start in windows:
            res.mag_norm[start:start + 300, row] *= 1.3  # metal near that MTx, coil fields and all
        pl = _pipeline(res)
        on = [p.index - int(res.index[0]) for p in run_records(records_of(res), pl)
              if p.flags & PoseFlags.COMPASS_DISTURBED]
        return on, pl.segment_stats()["upper_arm"].compass_disturbed_samples

    assert flagged([]) == ([], 0)
    on, counted = flagged([(1, 1200), (0, 2200)])  # the segment's MTx, then the source's
    # cleared once VQF found the field at its reference for 0.5 s of the pulse-off samples (~40 %)
    for start in (1200, 2200):
        inside = [i for i in on if start <= i < start + 300 + 240]
        assert len(inside) > 200, (start, inside[:3])
    assert len(on) == len([i for i in on if 1200 <= i < 1740 or 2200 <= i < 2740]) <= counted


def test_tight_coupling_beats_the_papers_method_on_a_moving_arm():
    o_paper = options_for_profile(method_options("paper"), "paper")
    o_tight = options_for_profile(method_options("tight"), "paper")
    paper = run_scenario("arm_abduction", 2, "paper", o_paper)[0]
    tight = run_scenario("arm_abduction", 2, "paper", o_tight)[0]
    assert tight.position_rms_mm < 0.6 * paper.position_rms_mm, (tight, paper)


def test_the_tight_walk_method_sets_its_demodulation_and_keeps_the_rest_of_the_magnetic_options():
    base = PipelineOptions(magnetic=MagneticOptions(mag_noise_T=7e-9, baseline_pre_s=0.12))
    tight = method_options("tight-walk", base).magnetic
    assert tight.walk_weighting and tight.gap_samples and tight.baseline_post_s < 0.1
    assert tight.mag_noise_T == 7e-9 and tight.baseline_pre_s == 0.12
    for name in ("paper", "tight"):
        assert method_options(name, base).magnetic == base.magnetic


def test_a_method_on_another_methods_options_is_that_method_as_defined():
    """``tracker replay --method NAME`` on a daemon's recording: its options (the embedded default's
    tight-still) with NAME are the options a daemon configured with NAME would have recorded. Until
    2026-12-24 NAME kept the recorded method's other choices (the paper's method replayed with the
    zero-velocity updates, the early pulses and the walk-weighted demodulation)."""
    from tracker.config import load_config
    from tracker.service import pipeline_options

    cfg = load_config()
    recorded = pipeline_options(cfg)
    assert recorded.zero_velocity is not None and recorded.early_pulses  # the default's own choices
    for name in METHODS:
        configured = pipeline_options(replace(cfg, tracking=replace(cfg.tracking, method=name)))
        assert method_options(name, without_method(recorded)) == configured, name
    assert without_method(recorded).magnetic.mag_noise_T == recorded.magnetic.mag_noise_T  # configuration
    # a simulated recording (the default method on its profile's figures): NAME as tracker eval runs it
    from tracker.replay import PROFILES

    for profile in PROFILES:
        simulated = options_for_profile(method_options(DEFAULT_METHOD), profile)
        for name in METHODS:
            evaluated = options_for_profile(method_options(name), profile)
            assert method_options(name, without_method(simulated)) == evaluated, (profile, name)


def test_walk_weighted_demodulation_cuts_the_causal_error_of_a_walking_arm():
    """Issue 7's causal error budget: a turning sensor's pulses carry the gyro's random walk across the
    earth field; weighting the demodulation by it, with the samples between the pulses, and applying
    the cycle 50 ms sooner cut the walking arm's causal position error by a third (seeds 0-8: 27.2 ->
    18.7 mm; this seed 28 -> 17 mm)."""
    o = options_for_profile(method_options("tight-walk"), "paper")
    old = options_for_profile(method_options("tight"), "paper")
    new = run_scenario("arm_walking", 3, "paper", o)[0]
    before = run_scenario("arm_walking", 3, "paper", old)[0]
    assert new.position_rms_mm < 0.8 * before.position_rms_mm, (new, before)
    assert new.orientation_rms_deg < 1.1 * before.orientation_rms_deg, (new, before)


def test_static_sensor_accuracy_near_the_magnetic_noise(tmp_path):
    path = tmp_path / "static.toml"
    path.write_text(STATIC)
    o = options_for_profile(method_options("tight"), "noiseless")
    r = run_scenario(str(path), 0, "noiseless", o)[0]
    assert r.position_rms_mm < 2.0 and r.orientation_rms_deg < 0.3, r
    o = options_for_profile(method_options("paper"), "noiseless")
    r = run_scenario(str(path), 0, "noiseless", o)[0]
    assert r.position_rms_mm < 2.0 and r.magnetic_only_position_rms_mm < 2.0, r


def test_source_listed_as_segment_is_refused():
    with pytest.raises(ValueError, match="source DID"):
        Pipeline(1, {1: "x"}, PipelineOptions())


def test_gating_contains_metal_near_the_sensor():
    """A steel ball beside the elbow distorts the fields by up to ~7 %: the gated filter (the default
    method) rejects the distorted cycles (counted, flagged) and, applying them down-weighted (soft
    gating), stays closer to the truth than the ungated filter and than one that lets them move the
    velocity (seeds 0 and 1), and (seed 5, where the arm comes closest) than one that drops them and
    drifts meanwhile. Measured (tight-still): seeds 0, 1 13.5, 14.8 mm against 23.9, 19.2 ungated and
    20.4, 16.8 with the velocity free. The drift of the dropping filter shows without the zero-velocity
    updates, which hold it at the ball too (seed 5, tight-still: 18.1 against 18.6 dropped): measured
    on tight-early, seed 5 21.2 against 63.8 dropped (tight-walk-tilt: 30.0 against 67.9)."""
    o = options_for_profile(method_options(DEFAULT_METHOD), "paper")

    def rms(seeds, **changes) -> float:
        return float(np.mean([run_scenario("arm_abduction_metal", s, "paper", replace(o, **changes))[0]
                              .position_rms_mm for s in seeds]))

    gated = rms((0, 1))
    assert gated < 0.85 * rms((0, 1), gate=False)
    assert gated < 0.97 * rms((0, 1), soft_gate_hold_velocity=False)
    o = options_for_profile(method_options("tight-early"), "paper")
    assert rms((5,)) < 0.7 * rms((5,), soft_gate=False)
    with pytest.raises(ValueError, match="soft_gate_power"):
        Pipeline(1, {2: "x"}, replace(o, soft_gate_power=0.0))
    res = generate("arm_abduction_metal", seed=0, profile="paper", keep_internal=False)
    pl = _pipeline(res)
    poses = list(run_records(records_of(res), pl))
    assert pl.segment_stats()["upper_arm"].updates_rejected >= 3
    assert any(p.flags & PoseFlags.MAGNETIC_DISTURBANCE for p in poses)


def test_cycles_with_an_unstable_baseline_go_to_the_gate():
    """PipelineOptions.gate_unstable_baselines: with the gate on, a tight update uses the pulses whose
    only fault is an unstable earth-field baseline (the flag taken off for the pulse model), not those
    with another fault; without the gate, or with the option off, they are dropped as before. Near a
    4.25 cm ball (seed 5, where the arm comes closest) the demodulator calls four cycles of the
    approach unstable: dropped, the filter predicted through them and went 400 mm off. Measured:
    36.8 mm RMS against 87.0 dropped."""
    from tracker.evaluation.disturbance import with_ball_radius
    from tracker.magnetic.demodulation import PulseField, PulseFlags
    from tracker.simulation.scenario import load_scenario

    def pulse(coil, flags):
        return PulseField(coil, 7, 100 + coil, 0.8, np.full(3, 1e-7), np.eye(3) * 1e-18, 5, flags, 1.5)

    fields = [pulse(0, PulseFlags.BASELINE_UNSTABLE),
              pulse(1, PulseFlags.BASELINE_UNSTABLE | PulseFlags.SATURATED),
              pulse(2, PulseFlags.BASELINE_ONE_SIDED)]
    o = options_for_profile(method_options(DEFAULT_METHOD), "paper")
    assert o.gate and o.gate_unstable_baselines
    used = Pipeline(1, {2: "arm"}, o)._tight_usable(fields)
    assert [(f.coil, f.flags) for f in used] == [(0, PulseFlags.NONE), (2, PulseFlags.BASELINE_ONE_SIDED)]
    assert fields[0].flags == PulseFlags.BASELINE_UNSTABLE  # the demodulator's record is left alone
    for off in (replace(o, gate=False), replace(o, gate_unstable_baselines=False)):
        assert [f.coil for f in Pipeline(1, {2: "arm"}, off)._tight_usable(fields)] == [2]

    # without early pulses: with them (tight-early) a dropped cycle's first two pulses, demodulated
    # over their shorter windows and not called unstable, still reach the filter (seed 5: 20.8 mm
    # dropped, 27.9 gated), so dropping is no longer what this option guards against
    o = options_for_profile(method_options("tight-walk-tilt"), "paper")
    ball = with_ball_radius(load_scenario("arm_abduction_metal"), 0.0425)
    gated = run_scenario(ball, 5, "paper", o)[0].position_rms_mm
    dropped = run_scenario(ball, 5, "paper", replace(o, gate_unstable_baselines=False))[0].position_rms_mm
    assert gated < 0.6 * dropped, (gated, dropped)


def test_each_vqf_gets_rest_thresholds_from_the_configured_noise():
    """PipelineOptions.rest_th_noise_factor: the remote and the source MTx's VQF rest detectors at k
    times the per-sample noise norm of their configured densities and bandwidths; off at k = 0,
    without a bandwidth (a lag of 0: the noiseless profile) or with thresholds given in the
    orientation options, and a negative k is refused."""
    from tracker.pipeline import rest_thresholds_from_noise

    o = replace(PipelineOptions(), filter=replace(PipelineOptions().filter, source_acc_noise_density=0.004))
    p = Pipeline(1, {2: "arm"}, o)
    k = o.rest_th_noise_factor
    gyr = k * math.sqrt(3.0) * math.degrees(o.filter.gyr_noise_density) * math.sqrt(40.0)
    src = p.source_orientation.options
    assert src.rest_th_gyr_deg_s == pytest.approx(gyr, rel=1e-6)
    assert src.rest_th_acc_mps2 == pytest.approx(k * math.sqrt(3.0) * 0.004 * math.sqrt(30.0), rel=1e-6)
    assert rest_thresholds_from_noise(o, o.filter.acc_noise_density).rest_th_acc_mps2 == pytest.approx(
        src.rest_th_acc_mps2 / 2.0, rel=1e-9)
    given = replace(o, orientation=replace(o.orientation, rest_th_gyr_deg_s=3.0))
    for off in (replace(o, rest_th_noise_factor=0.0), replace(o, acc_lag_s=0.0), given):
        assert rest_thresholds_from_noise(off, 0.002) is off.orientation
    with pytest.raises(ValueError, match="rest_th_noise_factor"):
        Pipeline(1, {2: "arm"}, replace(o, rest_th_noise_factor=-1.0))


def test_coil_on_table_marks_each_pulse_and_the_sample_after_it():
    """The per-sample gate of the orientation estimators comes from a table built once per schedule:
    for the paper's and an odd schedule it marks exactly the pulses' samples plus one (the
    magnetometer's low-pass still carries the coil field), nothing else."""
    from drivers.samples import PulseSchedule

    for sched in (PulseSchedule(), PulseSchedule(pulse_s=0.05, gap_s=0.05, period_s=0.5, order=(2, 0, 1))):
        table = sched.coil_on_samples()
        assert len(table) == sched.period_samples
        expected = [False] * sched.period_samples
        for slot in range(len(sched.order)):
            start = slot * sched.slot_samples
            for k in range(start, start + sched.pulse_samples + 1):
                expected[k] = True
        assert list(table) == expected
        assert sum(table) == len(sched.order) * (sched.pulse_samples + 1)


def _three_segment_items(res):
    """The run's inputs with its remote MTx seen three times on the bus (three segments whose cycles
    all end on the same sample, as on a body)."""
    from drivers.samples import BusSample

    decoder = InputDecoder()
    src, rem = res.dids[0], res.dids[1]
    dids = (src, rem, rem + 1, rem + 2)
    out = []
    for ch, t, data in records_of(res):
        for item in decoder.feed(ch, data, t):
            if isinstance(item, BusSample):
                rows = [0, 1, 1, 1]
                item = BusSample(item.index, item.counter, dids, item.acc_mps2[rows], item.gyr_radps[rows],
                                 item.mag_norm[rows], item.host_time_ns, item.gap)
            out.append(item)
    return dids, out


def test_deferred_work_is_sliced_by_count_and_every_cycle_still_applied(sim, monkeypatch):
    """With several segments every cycle ends on the same sample: the pipeline demodulates at most
    demods_per_sample cycles per sample and spends at most deferred_units_per_sample units of fix
    work per sample (plus the one unit that crosses the budget), and yet applies every cycle of every
    segment, as the unsliced pipeline does; the same inputs give the same poses twice."""
    import tracker.pipeline as pl
    from tracker.magnetic.demodulation import PulseDemodulator

    dids, items = _three_segment_items(sim)
    base = _pipeline(sim, "tight-walk").options
    segments = {d: f"seg{i}" for i, d in enumerate(dids[1:])}

    def run(options, count=None):
        p = Pipeline(dids[0], segments, options)
        poses = []
        for item in items:
            poses += p.feed_iter(item)
            if count is not None:
                count.clear()
            p.run_deferred()
            if count is not None:
                assert count.get("demod", 0) <= 1
                units = count.get("units", 0) + pl.DEMOD_UNITS * count.get("demod", 0)
                assert units <= options.deferred_units_per_sample + pl.SOLVE_UNITS
        return p, poses

    unsliced, _ = run(replace(base, deferred_units_per_sample=None, demods_per_sample=None))
    count: dict[str, int] = {}
    demodulate, apply_fix = PulseDemodulator._demodulate, pl.Pipeline._apply_fix

    def counted_demodulate(self, cycle):
        count["demod"] = count.get("demod", 0) + 1
        return demodulate(self, cycle)

    def counted_fix(self, seg, fields):
        for cost in apply_fix(self, seg, fields):
            count["units"] = count.get("units", 0) + cost
            yield cost

    monkeypatch.setattr(PulseDemodulator, "_demodulate", counted_demodulate)
    monkeypatch.setattr(pl.Pipeline, "_apply_fix", counted_fix)
    sliced, poses = run(replace(base, deferred_units_per_sample=64, demods_per_sample=1), count)
    monkeypatch.undo()
    _, again = run(replace(base, deferred_units_per_sample=64, demods_per_sample=1))
    assert _payloads(again) == _payloads(poses)
    ref = unsliced.segment_stats()["seg0"]
    for name, stats in sliced.segment_stats().items():
        assert stats.updates_accepted >= ref.updates_accepted - 1 > 20, name
        assert stats.late_fixes == 0, name
    truth = sim.relative_position_m(sim.imu_names[1])
    k0 = int(sim.index[0])
    err = [np.linalg.norm(p.position_m - truth[p.index - k0]) for p in poses if p.index - k0 > 600]
    assert np.sqrt(np.mean(np.square(err))) < 0.05


def test_a_fix_in_progress_is_dropped_when_its_segment_restarts(sim):
    """A gap longer than max_gap_samples restarts the segments while a cycle is half applied: that
    work is abandoned (its log is gone; finishing it would bring back a filter from before the gap),
    nothing raises, and the segments start again from later fixes."""
    from drivers.samples import BusSample

    dids, items = _three_segment_items(sim)
    base = _pipeline(sim, "tight-walk").options
    o = replace(base, deferred_units_per_sample=8, max_gap_samples=30)
    p = Pipeline(dids[0], {d: f"seg{i}" for i, d in enumerate(dids[1:])}, o)
    cut, checked = None, False
    poses = []
    for item in items:
        sample = isinstance(item, BusSample)
        if sample and cut is None and p._job is not None and item.index > 1500:
            cut = item.index  # a fix is in progress: the next 40 samples never arrive
        if sample and cut is not None and cut <= item.index < cut + 40:
            continue
        poses += p.feed(item)
        if sample and cut is not None and not checked:
            p.run_deferred()
            assert p._job is None
            assert all(seg.filter is None for seg in p._segments)
            checked = True
    assert checked
    late = [q for q in poses if q.index > cut + 400]
    assert {q.segment for q in late} == {"seg0", "seg1", "seg2"}
    assert sum(s.updates_accepted for s in p.segment_stats().values()) > 30


def test_periodic_xi_is_applied_alike_live_and_in_the_re_propagation(sim):
    """With Xi every 12 samples, a filter re-propagated from a logged snapshot over samples with no
    correction between reproduces the live filter bit for bit (the same predicts and the same Xi
    updates at the same samples), and Xi's tilt at 10 Hz lowers the walking arm's causal error."""
    from drivers.samples import BusSample

    p = _pipeline(sim, "tight-walk-tilt")
    assert p.options.xi_every_samples == 12
    decoder = InputDecoder()
    items = [item for ch, t, data in records_of(sim) for item in decoder.feed(ch, data, t)]
    live_since, last_live, checked = 0, None, 0
    for item in items:
        p.feed(item)
        if not isinstance(item, BusSample) or not p._segments:
            continue
        seg = p._segments[0]
        if seg.filter is not last_live:  # a correction replaced the live filter
            last_live, live_since = seg.filter, item.index
        if seg.filter is None or p._job is not None or item.index - live_since < 40 or item.index % 97:
            continue
        i = len(seg.log) - 30
        filt = copy.copy(seg.log[i].snapshot)
        for _ in p._advance(seg, filt, i, len(seg.log) - 1, {}):
            pass
        assert np.array_equal(filt.position_m, seg.filter.position_m)
        assert np.array_equal(filt.covariance, seg.filter.covariance)
        checked += 1
    assert checked >= 5


def test_early_pulses_reach_the_poses_sooner_and_leave_the_cycles_own_application_as_it_was(sim):
    """PipelineOptions.early_pulses (tight-early = tight-walk-tilt + early pulses): each pulse but the
    cycle's last goes into the live filter as soon as it is known. The cycle's own application starts
    from a log the early pulses left alone and replaces the live filter, so, fed in lockstep with
    tight-walk-tilt, the two give the same poses bit for bit on every sample whose live filter holds
    no early pulse (the cycle committed, the next one's first pulse not yet known), and differ only
    while one does."""
    late, early = _pipeline(sim, "tight-walk-tilt"), _pipeline(sim, "tight-early")
    assert early.options.early_pulses and not late.options.early_pulses
    decoder = InputDecoder()
    same = differ = 0
    for ch, t, data in records_of(sim):
        for item in decoder.feed(ch, data, t):
            a, b = late.feed(item), early.feed(item)
            if not (a and b):
                assert len(a) == len(b)
                continue
            seg_l, seg_e = late._segments[0], early._segments[0]
            equal = (np.array_equal(a[0].position_m, b[0].position_m)
                     and np.array_equal(a[0].quat_global_sensor, b[0].quat_global_sensor)
                     and np.array_equal(a[0].covariance, b[0].covariance))
            if seg_e.early_in_live == 0 and seg_e.last_update_index == seg_l.last_update_index:
                assert equal, a[0].index
                same += 1
            else:
                differ += not equal
    stats = early.segment_stats()[sim.imu_names[1]]
    assert stats.early_applied >= 1.8 * stats.fixes  # two of each cycle's three pulses
    assert same > 0.5 * len(sim.index) and differ > 0.25 * len(sim.index)  # measured 61 % and 34 %
    # and sooner is better (10 runs per Table I row in the README: 20-30 % lower position RMS)
    (r_late,) = run_scenario("arm_abduction", 5, "paper", late.options)
    (r_early,) = run_scenario("arm_abduction", 5, "paper", early.options)
    assert r_early.position_rms_mm < 0.9 * r_late.position_rms_mm  # measured 15.4 against 20.1 mm


def test_an_early_pulse_that_fails_its_gate_is_applied_down_weighted_or_not_at_all(sim):
    """An early pulse is gated on its own (99 %, NIS / gate_nis_scale). One that fails goes in as a
    failed cycle does with soft gating (its noise scaled by how far it failed, its velocity held),
    and not at all without; an accepted one goes in at its own weight. (Near a 5 cm ball, 10 runs:
    dropped 33.0 mm, ungated 28.6, down-weighted 28.3.)"""
    p = _pipeline(sim, "tight-early")
    seen = []
    apply_early = p._apply_early

    def spy(seg, fields):
        seen.append(fields)
        return apply_early(seg, fields)

    p._apply_early = spy
    decoder = InputDecoder()
    for ch, t, data in records_of(sim):
        for item in decoder.feed(ch, data, t):
            p.feed(item)
        if len(seen) >= 20 and p._job is None:
            break
    seg = p._segments[0]
    good = seen[-1][0]
    assert good.flags & PulseFlags.PROVISIONAL and good.ok
    bent = replace(good, field_T=1.3 * good.field_T)  # 30 % off: metal, not noise

    def moved(options, field):
        p.options, p._pending_fixes = options, type(p._pending_fixes)()
        before, stats = seg.filter, copy.copy(seg.stats)
        for _ in p._apply_early(seg, [field]):
            pass
        after, seg.filter, seg.stats = seg.filter, before, stats
        return None if after is before else float(np.linalg.norm(after.position_m - before.position_m))

    o = p.options
    full = moved(replace(o, gate=False), bent)
    soft = moved(o, bent)
    assert full is not None and soft is not None and 0 < soft < 0.5 * full
    assert moved(replace(o, soft_gate=False), bent) is None
    assert moved(o, good) is not None


def test_xi_tilt_at_ten_hertz_cuts_the_causal_error_of_a_walking_arm():
    o = options_for_profile(method_options("tight-walk"), "paper")
    o_tilt = options_for_profile(method_options("tight-walk-tilt"), "paper")
    (walk,) = run_scenario("arm_walking", 0, "paper", o)
    (tilt,) = run_scenario("arm_walking", 0, "paper", o_tilt)
    assert tilt.position_rms_mm < 0.9 * walk.position_rms_mm
    # its heading trusts VQF more (1.5 deg): over 10 runs the walking arm's orientation is equal
    # (1.40 deg both), this run's 0.15 deg higher; the T1 rows gain 0.2-0.3 deg
    assert tilt.orientation_rms_deg < walk.orientation_rms_deg + 0.2


def test_periodic_xi_waits_for_vqf_to_know_its_gyro_bias(sim):
    """xi_every_max_bias_sigma_radps: while the segment's VQF has not pinned its gyro bias down (its
    bias sigma above the limit: VQF's tilt then errs by about that times tau_acc, slowly) the periodic
    Xi is skipped; within it, it is applied as apply_xi would."""
    from tracker.fusion.filter import FusionFilter
    from tracker.pipeline import apply_xi

    p = _pipeline(sim, "tight-walk-tilt")
    limit = p.options.xi_every_max_bias_sigma_radps
    assert limit is not None and p.options.xi_every_samples == 12
    q_xi = Rotation.from_rotvec([0.02, -0.01, 0.05]).as_quat(scalar_first=True)
    filt = FusionFilter(120.0, [0.3, 0.1, 0.2], [1.0, 0.0, 0.0, 0.0])
    skipped = copy.copy(filt)
    assert p.periodic_xi(skipped, 24, q_xi, 1.5 * limit) is False
    assert np.array_equal(skipped.covariance, filt.covariance)
    assert np.array_equal(skipped.R_global_sensor, filt.R_global_sensor)
    p.periodic_xi(skipped, 24, q_xi, math.nan)  # no estimate: not applied either
    assert np.array_equal(skipped.covariance, filt.covariance)
    applied, expected = copy.copy(filt), copy.copy(filt)
    p.periodic_xi(applied, 24, q_xi, 0.5 * limit)
    cov = p.xi_covariance()
    cov[2, 2] = p.options.xi_every_heading_noise_rad**2
    apply_xi(expected, q_xi, cov)
    assert not np.array_equal(applied.covariance, filt.covariance)
    assert np.array_equal(applied.covariance, expected.covariance)
    assert p.periodic_xi(skipped, 25, q_xi, 0.5 * limit) is None  # not one of every 12 samples
    assert np.array_equal(skipped.covariance, filt.covariance)
    # xi_every_tilt_noise_rad: the periodic Xi's own tilt noise instead of xi_tilt_noise_rad
    p.options = replace(p.options, xi_every_tilt_noise_rad=math.radians(2.0))
    wider, expected = copy.copy(filt), copy.copy(filt)
    assert p.periodic_xi(wider, 24, q_xi, 0.5 * limit) is True
    cov[0, 0] = cov[1, 1] = math.radians(2.0) ** 2
    apply_xi(expected, q_xi, cov)
    assert np.array_equal(wider.covariance, expected.covariance)
    assert not np.array_equal(wider.covariance, applied.covariance)


def test_the_cycles_xi_waits_until_vqf_first_knows_its_gyro_bias(sim):
    """tight-walk-tilt (xi_wait_for_bias): no cycle's Xi from a VQF whose gyro-bias sigma has never
    been within the limit; once it was, Xi stays even when the sigma grows past it again. The flag is
    logged per sample, so a late cycle and the smoother (handed the covariance) decide alike."""
    p = _pipeline(sim, "tight-walk-tilt")
    limit = p.options.xi_every_max_bias_sigma_radps
    seen = []
    decoder = InputDecoder()
    for ch, t, data in records_of(sim):
        for item in decoder.feed(ch, data, t):
            p.feed(item)
            if isinstance(item, BusSample) and p._segments:
                seg = p._segments[0]
                seen.append((seg.log[-1].xi_bias_sigma_radps, seg.log[-1].xi_bias_learned))
        if len(seen) > 600:
            break
    first = next(k for k, (sigma, _) in enumerate(seen) if sigma <= limit)
    assert first > 0  # VQF starts unsure (sigma 0.5 deg/s), its static start pins the bias down
    assert not any(learned for _, learned in seen[:first]) and all(learned for _, learned in seen[first:])
    e = copy.copy(seg.log[-1])
    assert np.diag(p.cycle_xi_covariance(e)) == pytest.approx(np.radians([0.5, 0.5, 1.5]) ** 2)
    e.xi_bias_sigma_radps = 2.0 * limit  # sigma past the limit again: Xi still applied, as configured
    assert np.array_equal(p.cycle_xi_covariance(e), p.xi_covariance())
    e.xi_bias_learned = False
    assert p.cycle_xi_covariance(e) is None
    walk = _pipeline(sim, "tight-walk")  # other methods: after every accepted cycle
    assert np.array_equal(walk.cycle_xi_covariance(e), walk.xi_covariance())
    p.options = replace(p.options, xi_update=False)
    e.xi_bias_learned = True
    assert p.cycle_xi_covariance(e) is None


def test_the_bench_whose_vqf_never_learns_its_bias_keeps_its_orientation_without_that_vqf():
    """The bench's hand never rests: its VQF's gyro-bias sigma never gets within 0.3 deg/s, its tilt errs by
    1-6 deg and its heading drifts (no earth-field reference). tight-walk-tilt then applies no Xi
    at all, neither every 12 samples (seed 1 diverged to 2351 mm with it) nor after the cycles (with
    it, as tight-walk does, seed 1's orientation was 12 deg RMS, 5-8 deg at 15 cm): measured 1.12 deg
    and 41.2 mm, tight-walk 8.27 deg and 85.2 mm (without the hand's VQF taking its vertical bias from
    its heading corrections, OrientationOptions.heading_bias_window_s: 11.0 deg and 122.9 mm)."""
    walk = options_for_profile(method_options("tight-walk"), "paper")
    tilt = options_for_profile(method_options("tight-walk-tilt"), "paper")
    (a,) = run_scenario("bench", 1, "paper", walk)
    (b,) = run_scenario("bench", 1, "paper", tilt)
    # the cycle's Xi back, with tight-walk's heading noise: no periodic Xi applied either
    back = replace(tilt, xi_wait_for_bias=False, xi_heading_noise_rad=walk.xi_heading_noise_rad)
    (c,) = run_scenario("bench", 1, "paper", back)
    assert a.orientation_rms_deg > 6.0 and 60.0 < a.position_rms_mm < 200.0
    assert b.orientation_rms_deg < 2.0 and b.position_rms_mm < 0.6 * a.position_rms_mm
    assert (c.position_rms_mm, c.orientation_rms_deg) == (a.position_rms_mm, a.orientation_rms_deg)


def test_periodic_xi_sees_the_same_bias_sigma_live_re_propagated_and_smoothed(sim):
    """The condition on VQF's bias sigma is decided on the sigma logged at each sample: the live
    filter, its re-propagation and the smoother's pass 2 call periodic_xi with the same Xi and sigma
    at each sample (so they apply or skip the same updates)."""
    from tracker.smoothing import SmoothedRun

    p = _pipeline(sim, "tight-walk-tilt")
    seen: dict[int, set] = {}
    callers: set[str] = set()
    original = p.periodic_xi

    def recording(filt, index, quat_xi, sigma):
        seen.setdefault(index, set()).add((tuple(quat_xi), sigma))
        caller = sys._getframe(1)
        if caller.f_code.co_name == "sample_measurements":  # the three sites' shared step
            caller = caller.f_back
        callers.add(caller.f_code.co_name)
        return original(filt, index, quat_xi, sigma)

    p.periodic_xi = recording
    run = SmoothedRun(p)
    decoder = InputDecoder()
    smoothed = []
    for ch, t, data in records_of(sim):
        for item in decoder.feed(ch, data, t):
            smoothed += run.feed(item)
    smoothed += run.finish()
    assert smoothed
    assert callers == {"_segment_sample", "_advance", "_step"}  # live, re-propagation, smoother
    assert len(seen) > 1000
    assert all(len(v) == 1 for v in seen.values())  # one (Xi, sigma) per sample, whoever applied it
    limit = p.options.xi_every_max_bias_sigma_radps
    assert any(s <= limit for v in seen.values() for _, s in v)
    stats = p.segment_stats()[sim.imu_names[1]]
    assert stats.periodic_xi_applied > 100  # counted once per sample, live
    assert stats.periodic_xi_applied + stats.periodic_xi_skipped <= len(seen) // 12 + 1


def _poses_from(scenario: str, seed: int, options: PipelineOptions, start_s: float = 0.0):
    """Causal poses of a simulated run whose samples and pulses before ``start_s`` are withheld (a
    daemon started then), with the run's truth."""
    from tracker.replay import pipeline_inputs

    res = generate(scenario, seed=seed, profile="paper", keep_internal=False)
    p = pipeline_for_sim(res, options)
    first = int(res.index[0]) + int(start_s * res.rate_hz)
    poses = []
    for item in pipeline_inputs(records_of(res)):
        index = item.index if isinstance(item, BusSample) else getattr(item, "start_index", None)
        if type(item).__name__ != "ScheduleArmed" and index is not None and index < first:
            continue
        poses += p.feed(item)
    return p, poses, res


def _pose_nees(poses, res, name: str, after_index: int) -> tuple[float, float]:
    """Mean NEES of the published position and orientation covariance blocks (3 each: consistent)."""
    P = [q for q in poses if q.segment == name and q.index >= after_index]
    ks = np.array([q.index for q in P]) - int(res.index[0])
    e_p = np.array([q.position_m for q in P]) - res.relative_position_m(name)[ks]
    rot = Rotation.from_quat(np.array([q.quat_global_sensor for q in P]), scalar_first=True)
    e_o = (rot * res.truth[name].rotation[ks].inv()).as_rotvec()  # a global rotation vector
    C = np.array([q.covariance for q in P])
    nees_p = np.einsum("ni,nij,nj->n", e_p, np.linalg.inv(C[:, :3, :3]), e_p)
    nees_o = np.einsum("ni,nij,nj->n", e_o, np.linalg.inv(C[:, 3:, 3:]), e_o)
    return float(nees_p.mean()), float(nees_o.mean())


def test_the_published_orientation_covariance_means_what_it_says():
    """Pipeline.published_covariance: the filter takes each Xi as white and the source's orientation
    as exact, so its orientation covariance alone was overconfident (arm walking, seed 0, after 5 s:
    mean NEES 28.8 against 3 for a consistent one). With the 0.5 deg floor per axis: 4.1. Started in
    motion (from 3 s), the source's VQF never knows its gyro bias and its heading lags by ~9 deg; the
    heading term (its bias sigma times its heading time constant, 5.6 deg here, about the vertical,
    on the orientation and the position about the source) gives NEES 2.5 (position) and 4.9
    (orientation) from 8 s on (without it and the heading bias, seeds 0-1: 10 and 40). After a still
    start it is zero."""
    base = options_for_profile(method_options("tight-walk-tilt"), "paper")
    no_floor = replace(base, pose_orientation_floor_std_rad=0.0)
    p, poses, res = _poses_from("arm_walking", 0, base)
    assert p._source_heading_std_rad == 0.0
    nees_p, nees_o = _pose_nees(poses, res, "upper_arm", 600)
    _, poses0, _ = _poses_from("arm_walking", 0, no_floor)
    _, nees_o_without = _pose_nees(poses0, res, "upper_arm", 600)
    assert 1.0 < nees_o < 6.0 and nees_o_without > 12.0, (nees_o, nees_o_without)
    assert nees_p < 6.0
    # the same positions and orientations, only the covariance differs
    assert all(np.array_equal(a.position_m, b.position_m) for a, b in zip(poses, poses0, strict=True))

    p, poses, res = _poses_from("arm_walking", 0, base, start_s=3.0)
    assert math.radians(3.0) < p._source_heading_std_rad < math.radians(30.0)
    nees_p, nees_o = _pose_nees(poses, res, "upper_arm", 8 * 120)
    assert nees_p < 6.0 and nees_o < 8.0, (nees_p, nees_o)


def test_a_start_in_motion_waits_until_the_vqfs_have_settled():
    """hold_start_while_settling: started mid-walk (thigh walking, seed 1, from 3 s), the VQFs'
    inclination is at first the mean of a short stretch of walking (settle_at_start), and a filter
    started on the first fix leaked its 20 deg of tilt error as gravity into a_net: 1528 mm RMS in the
    first 5 s. Held until both have settled (the first pose 0.6 s later): 148 mm. A still start is
    seen calm at once: Table I is unchanged."""
    base = options_for_profile(method_options("tight-walk-tilt"), "paper")
    rms = {}
    for name, options in (("held", base), ("not held", replace(base, hold_start_while_settling=False))):
        p, poses, res = _poses_from("thigh_walking", 1, options, start_s=3.0)
        P = [q for q in poses if q.segment == "thigh"]
        ks = np.array([q.index for q in P]) - int(res.index[0])
        e = np.linalg.norm(np.array([q.position_m for q in P]) - res.relative_position_m("thigh")[ks], axis=1)
        held = p.segment_stats()["thigh"].starts_held
        rms[name] = (float(np.sqrt(np.mean(e[ks < 8 * 120] ** 2))), ks[0], held)
    assert rms["held"][0] < 0.4 and rms["not held"][0] > 1.0, rms
    assert rms["held"][2] >= 1 and rms["not held"][2] == 0 and rms["held"][1] > rms["not held"][1]

    p, _, _ = _poses_from("arm_abduction", 0, base)  # a still start
    assert p.segment_stats()["upper_arm"].starts_held == 0


def test_a_loose_fix_carries_the_source_orientations_error_in_its_covariance():
    """loose-plus: the fix reaches G through the source's orientation, whose error the solver's cov6
    leaves out; Pipeline._with_source_orientation adds it, in the filter's conventions (q_eps = q - p,
    Psi = Exp(Psi_eps) R_true), as a Monte Carlo of that error shows (signs and sizes)."""
    from tracker.so3 import exp_so3

    sigma = math.radians(2.0)
    o = PipelineOptions(tight=replace(PipelineOptions().tight, source_orientation_std_rad=sigma))
    pl = Pipeline(1, {2: "arm"}, o)
    rng = np.random.default_rng(4)
    R_gm = Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix()
    v_m, R_ms = np.array([0.25, -0.1, 0.3]), Rotation.from_rotvec([0.5, 0.1, -0.3]).as_matrix()
    errors = []
    for _ in range(4000):
        phi = rng.normal(0.0, sigma, 3)
        R_est = exp_so3(-phi) @ R_gm  # the source's estimate; truth = Exp(phi) estimate
        p_est, p_true = R_est @ v_m, R_gm @ v_m
        psi = Rotation.from_matrix((R_est @ R_ms) @ (R_gm @ R_ms).T).as_rotvec()
        errors.append(np.r_[p_est - p_true, psi])
    expected = pl._with_source_orientation(np.zeros((6, 6)), R_gm @ v_m)
    empirical = np.cov(np.array(errors).T)
    scale = np.sqrt(np.outer(np.diag(expected), np.diag(expected)))
    assert np.abs(empirical - expected).max() < 0.1 * scale.max()
    assert np.all(np.sign(empirical[np.abs(expected) > 0.2 * scale.max()])
                  == np.sign(expected[np.abs(expected) > 0.2 * scale.max()]))
    off = Pipeline(1, {2: "arm"}, replace(o, tight=replace(o.tight, source_orientation_std_rad=0.0)))
    assert np.array_equal(off._with_source_orientation(np.eye(6), R_gm @ v_m), np.eye(6))


def test_a_coil_switched_off_by_the_board_is_out_until_current_flows_in_it_again():
    """OPEN_COIL and OVER_CURRENT both switch the coil off on the board (latched until CLEAR_FAULTS):
    its pulses are expected silent (an over-current was not, before 2026-12-24); a pulse with current
    (the fault cleared, the coil fine) takes it back."""
    from drivers.samples import CoilFault, CoilFaultKind, PulseEvent

    for kind in (CoilFaultKind.OPEN_COIL, CoilFaultKind.OVER_CURRENT):
        p = Pipeline(1, {2: "thigh"}, PipelineOptions())
        p.feed(CoilFault(kind, 100, coil=2))
        assert p.failed_coils == {2}, kind
        p.feed(PulseEvent(2, 0, 2, 120, 127, 0.06, 0.0))  # walked through its slot, no current
        assert p.failed_coils == {2}, kind
        p.feed(PulseEvent(2, 1, 2, 192, 199, 0.06, 1.5))
        assert p.failed_coils == set(), kind
