"""``tracker eval-magnetic`` writes the table and the plot, and its numbers sit on the bound."""

import csv
import json

import pytest

from tracker.cli import main
from tracker.commands.eval_magnetic import evaluate


def test_eval_writes_table_and_plot(tmp_path):
    code = main(["eval-magnetic", "--out", str(tmp_path), "--profile", "datasheet", "--poses", "3",
                 "--distances", "20", "40"])
    assert code == 0
    doc = json.loads((tmp_path / "magnetic_datasheet.json").read_text())
    assert [r["distance_cm"] for r in doc["rows"]] == [20, 40]
    with open(tmp_path / "magnetic_datasheet.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 and float(rows[1]["position_crb_mm"]) > float(rows[0]["position_crb_mm"])
    assert (tmp_path / "magnetic_datasheet.png").stat().st_size > 10_000
    assert main(["eval-magnetic", "--out", str(tmp_path), "--distances", "0"]) == 2


@pytest.mark.slow
def test_single_fix_rms_within_30_percent_of_the_bound():
    """Static sensor, paper profile, the whole chain from samples (lag, noise) to the fix."""
    result = evaluate("paper", poses=40, seed=1, distances_cm=(20, 44))
    for row in result["rows"]:
        assert row["fixes"] == 40
        assert 0.7 < row["position_ratio"] < 1.3, row
        assert 0.7 < row["orientation_ratio"] < 1.3, row
        # the loop model's own error is far below the dipole model's bias at 20 cm
        if row["distance_cm"] == 20:
            assert row["position_rms_mm"] < 0.2 * row["dipole_bias_position_rms_mm"]


@pytest.mark.slow
def test_arm_abduction_magnetic_only_on_the_simulation():
    """Paper profile: the cycles without motion near the paper's 7.2 mm; moving ones pay 2 |v| dt."""
    from tracker.commands.eval_magnetic import evaluate_scenario

    r = evaluate_scenario("arm_abduction", "paper", seed=0)["sensors"]["upper_arm"]
    # the library's abduction holds 0.5 s at each end of a 3 s stroke: about 9 still cycles in 24 s
    assert r["fixes"] >= 30 and r["still_cycles"] >= 8
    assert 2.0 < r["position_rms_still_mm"] < 12.0
    assert r["position_rms_moving_mm"] > r["position_rms_still_mm"]


@pytest.mark.slow
def test_scenario_fixes_take_the_boards_mean_current():
    """The simulation's pulse events carry the plateau set-point; the board reports the mean over the
    on-time (which the demodulator turns back into the plateau). Fed the set-point, the still fixes of
    the noiseless abduction were 0.28 % of range too long: 1.1 mm at 38 cm (3.5 mm with 20 ms pulses)."""
    from tracker.commands.eval_magnetic import evaluate_scenario

    r = evaluate_scenario("arm_abduction", "noiseless", seed=5)["sensors"]["upper_arm"]
    assert r["still_cycles"] >= 8
    assert r["position_rms_still_mm"] < 0.5
