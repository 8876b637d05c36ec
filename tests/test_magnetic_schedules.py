"""The named pulse schedules (tracker.magnetic.schedules): ``fast`` costs the coils what the paper's
schedule does and fires twice as often, the simulated devices and the pipeline follow it through the
byte path, and it corrects the drift between cycles twice as often (measured on one run, in a test
that fails if the faster schedule does not pay)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from drivers.samples import PulseSchedule
from tracker.evaluation.report import pipeline_options
from tracker.evaluation.table import run_scenario
from tracker.magnetic.options import MagneticOptions
from tracker.magnetic.schedules import SCHEDULES, get_schedule


def test_the_paper_schedule_is_the_default_one_and_fast_has_its_energy_at_twice_the_rate():
    paper, fast = get_schedule("paper"), get_schedule("fast")
    assert paper.schedule() == PulseSchedule()
    assert fast.duty == pytest.approx(paper.duty) == pytest.approx(0.3)
    assert fast.schedule().period_samples * 2 == paper.schedule().period_samples
    for named in SCHEDULES.values():
        named.schedule()  # whole samples at 120 Hz, or validate raises
    with pytest.raises(ValueError, match="paper, fast"):
        get_schedule("hourly")


def test_a_pulse_too_short_for_the_settling_skips_only_its_switch_on_instant():
    """The paper's 60 ms pulse keeps settle_s (20 ms: 5 of its 8 instants); a 30 ms one would keep 1
    (at 25 ms), fewer than min_on_samples, so it keeps the 3 after switch-on."""
    o = MagneticOptions()
    assert o.settle_for_pulse_s(0.060) == o.settle_s
    assert o.settle_for_pulse_s(0.030) == pytest.approx(0.5 / o.rate_hz)
    assert replace(o, settle_s=0.005).settle_for_pulse_s(0.030) == 0.005  # three instants kept anyway
    assert replace(o, min_on_samples=1).settle_for_pulse_s(0.030) == o.settle_s


def test_a_scenario_runs_with_the_fast_schedule_and_its_causal_error_is_lower():
    """Arm walking, seed 0, causal default method: the same run with the paper's schedule and with
    ``fast``; every cycle of the fast one is solved (its pulses are demodulated at their new times)."""
    options = pipeline_options("tight-walk-tilt", "paper")
    paper = run_scenario("arm_walking", 0, "paper", options)[0]
    fast = run_scenario("arm_walking", 0, "paper", options, schedule=get_schedule("fast"))[0]
    assert fast.fixes >= 1.9 * paper.fixes, (fast.fixes, paper.fixes)
    assert fast.position_rms_mm < 0.85 * paper.position_rms_mm, (fast, paper)
    assert fast.orientation_rms_deg < 1.1 * paper.orientation_rms_deg, (fast, paper)


def test_vqfs_heading_correction_keeps_its_pace_under_the_fast_schedule():
    """Under the coils VQF sees the magnetometer only on the samples past the hold-off: 29 of 72 with
    the paper's schedule, 9 of 36 with fast; VQF corrects per sample it sees, so the pipeline scales its
    tau_mag by that share over the paper's (a 10-minute walk lost 1.7 deg in its last minute without)."""
    from drivers.samples import ScheduleArmed
    from tracker.orientation import PAPER_SCHEDULE_MAG_SHARE, UNDER_COILS, holdoff_samples, magnetometer_share
    from tracker.pipeline import Pipeline, PipelineOptions

    holdoff = holdoff_samples(120.0, UNDER_COILS.mag_holdoff_s)
    paper_share = magnetometer_share(PulseSchedule().coil_on_samples(), holdoff)
    assert PAPER_SCHEDULE_MAG_SHARE == paper_share == 29 / 72
    fast = get_schedule("fast").schedule()
    assert magnetometer_share(fast.coil_on_samples(), holdoff) == 9 / 36
    assert magnetometer_share((False,) * 10, holdoff) == 1.0
    paper_tau = UNDER_COILS.tau_mag_s
    for sched, tau in ((PulseSchedule(), paper_tau), (fast, paper_tau * 0.25 * 72 / 29)):
        p = Pipeline(0x00300100, {0x00300101: "upper_arm"}, PipelineOptions())
        p.on_armed(ScheduleArmed(41, sched))
        assert p.source_orientation.tau_mag_s == pytest.approx(tau, rel=1e-12)
        assert p.source_orientation._vqf.params["tauMag"] == pytest.approx(tau, rel=1e-12)
        if sched == PulseSchedule():  # the paper's: untouched, so Table I is bit for bit what it was
            assert p.source_orientation.tau_mag_s == paper_tau
    assert p.source_orientation.tau_mag_s == pytest.approx(2.79, abs=0.01)


def test_a_simulated_recording_replays_with_the_default_method_under_either_schedule(tmp_path, capsys):
    """`tracker simulate [--schedule fast]` then `tracker replay`: a recording without the daemon's
    options is replayed with the default method and the simulated MTx's figures, so its poses are
    tracker eval's (it was the bare loosely coupled filter with the defaults' 50 nT: arm walking 292
    mm RMS instead of 11.1), the fast one's short pulses demodulated with no setting by hand."""
    import json

    import numpy as np

    from tracker.cli import main as cli_main
    from tracker.simulation.generate import generate

    truth = generate("arm_walking", seed=0, profile="paper", keep_internal=False)
    k0, true_m = int(truth.index[0]), truth.relative_position_m("upper_arm")
    rms = {}
    for name in ("paper", "fast"):
        rec, out = tmp_path / f"{name}.mcap", tmp_path / f"{name}.jsonl"
        assert cli_main(["simulate", "--scenario", "arm_walking", "--schedule", name, "--out", str(rec)]) == 0
        assert cli_main(["replay", str(rec), "--out", str(out), "--quiet"]) == 0
        poses = [json.loads(line) for line in out.read_text().splitlines()]
        ks = np.array([p["index"] for p in poses]) - k0
        keep = ks >= 2 * 120
        err = np.linalg.norm(np.array([p["position_m"] for p in poses])[keep] - true_m[ks[keep]], axis=1)
        rms[name] = float(np.sqrt(np.mean(err**2))) * 1e3
    capsys.readouterr()
    from tracker.pipeline import DEFAULT_METHOD

    evaluated = {name: run_scenario("arm_walking", 0, "paper", pipeline_options(DEFAULT_METHOD, "paper"),
                                    schedule=get_schedule(name))[0].position_rms_mm for name in rms}
    assert rms == pytest.approx(evaluated, rel=1e-9)
    # measured 10.5 and 9.0 mm (tight-still; tight-early 11.1 and 9.4; tight-walk-tilt, which waits for
    # the whole cycle: 13.8 and 10.0): the early pulses take part of what the faster schedule gave
    assert rms["fast"] < 0.9 * rms["paper"], rms
