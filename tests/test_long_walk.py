"""Long runs (tracker.evaluation.long_walk): the walk stretched, scored per minute, and the start-up
setting that keeps a walking source MTx's VQF from going a whole run without an earth-field reference."""

from __future__ import annotations

import math

from tracker.evaluation.long_walk import run_long_walk
from tracker.orientation import UNDER_COILS, OrientationOptions


def test_the_source_vqf_gets_its_earth_field_at_the_still_start_and_not_without():
    """arm_walking stretched to 60 s: with the tracker's settings (static_field) the source's VQF has the
    simulated field (normalised to ~1, dip 67.3 deg) from its still first second on; with VQF's published
    settings it still has none after 60 s of walking (the pelvis never turns at 20 deg/s for 5 s)."""
    ours = run_long_walk(60.0, 0, "tight-walk-tilt", orientation=UNDER_COILS)
    norm, dip = ours.source_reference
    assert abs(norm - 1.0) < 0.01 and abs(dip - 67.3) < 1.0
    assert len(ours.minutes) == 1 and all(math.isfinite(v) for v in ours.minutes[0])
    assert ours.minutes[0][0] < 30.0 and ours.minutes[0][1] < 2.0  # mm, deg (Table I's arm walking: 15, 1.4)
    stock = run_long_walk(60.0, 0, "tight-walk-tilt", orientation=OrientationOptions())
    assert stock.source_reference == (0.0, 0.0)


def test_eval_long_runs_with_another_pulse_schedule_and_refuses_an_unknown_one(capsys):
    from tracker.cli import main as cli_main

    assert cli_main(["eval-long", "--minutes", "0.5", "--repetitions", "1", "--schedule", "fast",
                     "--jobs", "1"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.split()[:1] == ["1"])
    pos_mm, ori_deg = float(row.split()[1]), float(row.split()[3])
    assert pos_mm < 30.0 and ori_deg < 2.0  # measured 10.5 mm, 1.41 deg (a 30 s walk)
    assert cli_main(["eval-long", "--minutes", "0.5", "--schedule", "hourly"]) == 2
    assert "hourly" in capsys.readouterr().err
