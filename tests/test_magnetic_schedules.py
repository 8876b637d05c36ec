"""The named pulse schedules (tracker.magnetic.schedules): ``fast`` costs the coils what the paper's
schedule does and fires twice as often, the simulated devices and the pipeline follow it through the
byte path, and it corrects the drift between cycles twice as often (measured on one run, in a test
that fails if the faster schedule does not pay)."""

from __future__ import annotations

import pytest

from drivers.samples import PulseSchedule
from tracker.evaluation.report import pipeline_options
from tracker.evaluation.table import run_scenario
from tracker.magnetic.schedules import SCHEDULES, get_schedule


def test_the_paper_schedule_is_the_default_one_and_fast_has_its_energy_at_twice_the_rate():
    paper, fast = get_schedule("paper"), get_schedule("fast")
    assert paper.schedule() == PulseSchedule()
    assert fast.duty == pytest.approx(paper.duty) == pytest.approx(0.3)
    assert fast.schedule().period_samples * 2 == paper.schedule().period_samples
    for named in SCHEDULES.values():
        s = named.schedule()  # whole samples at 120 Hz, or validate raises
        # at least two of a pulse's samples are past settle_s (the demodulator's min_on_samples)
        assert sum(k / s.rate_hz >= named.settle_s for k in range(s.pulse_samples)) >= 2
    with pytest.raises(ValueError, match="paper, fast"):
        get_schedule("hourly")


def test_a_scenario_runs_with_the_fast_schedule_and_its_causal_error_is_lower():
    """Arm walking, seed 0, causal default method: the same run with the paper's schedule and with
    ``fast``; every cycle of the fast one is solved (its pulses are demodulated at their new times)."""
    options = pipeline_options("tight-walk-tilt", "paper")
    paper = run_scenario("arm_walking", 0, "paper", options)[0]
    fast = run_scenario("arm_walking", 0, "paper", options, schedule=get_schedule("fast"))[0]
    assert fast.fixes >= 1.9 * paper.fixes, (fast.fixes, paper.fixes)
    assert fast.position_rms_mm < 0.85 * paper.position_rms_mm, (fast, paper)
    assert fast.orientation_rms_deg < 1.1 * paper.orientation_rms_deg, (fast, paper)
