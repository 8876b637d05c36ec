"""tracker eval-disturbance: issue 7's gated-vs-ungated check over the size of the steel ball."""

import json

import pytest

from tracker.evaluation.disturbance import (
    DisturbanceRow,
    rows_from_runs,
    variant_options,
    with_ball_radius,
)
from tracker.pipeline import PipelineOptions
from tracker.simulation.scenario import load_scenario
from tracker.simulation.world import FerromagneticSphere


def test_the_ball_is_resized_and_nothing_else():
    sc = load_scenario("arm_abduction_metal")
    big = with_ball_radius(sc, 0.05)
    (ball,) = [d for d in big.disturbances if isinstance(d, FerromagneticSphere)]
    (orig,) = [d for d in sc.disturbances if isinstance(d, FerromagneticSphere)]
    assert ball.radius_m == 0.05 and ball.center_m == orig.center_m
    assert ball.relative_permeability == orig.relative_permeability
    assert big.name == "arm_abduction_metal_r5cm" and big.bodies == sc.bodies
    with pytest.raises(ValueError, match="no ferromagnetic sphere"):
        with_ball_radius(load_scenario("arm_abduction"), 0.05)
    with pytest.raises(ValueError, match="positive"):
        with_ball_radius(sc, 0.0)
    assert variant_options(PipelineOptions(gate=True), "ungated").gate is False
    with pytest.raises(ValueError, match="unknown variant"):
        variant_options(PipelineOptions(), "oracle")


def test_the_criterion_is_gated_within_2x_of_clean_and_ungated_not():
    clean = {0: 10.0, 1: 12.0}
    runs = {(0.04, 0, "gated"): 18.0, (0.04, 1, "gated"): 20.0,
            (0.04, 0, "ungated"): 30.0, (0.04, 1, "ungated"): 26.0,
            (0.05, 0, "gated"): 25.0, (0.05, 1, "gated"): 23.0,
            (0.05, 0, "ungated"): 60.0, (0.05, 1, "ungated"): 90.0}
    a, b = rows_from_runs([0.04, 0.05], [0, 1], clean, runs)
    assert (a.clean_mm, a.gated_mm, a.ungated_mm) == (11.0, 19.0, 28.0)
    assert a.gated_runs_mm == (18.0, 20.0) and a.criterion_met
    assert b.gated_x_clean == pytest.approx(24.0 / 11.0) and not b.criterion_met  # gated beyond 2x
    assert not DisturbanceRow(0.03, 15.0, 21.0, 11.0, (), ()).criterion_met  # ungated within 2x


def test_eval_disturbance_runs_and_refuses_bad_arguments(tmp_path, capsys):
    from tracker.cli import main as cli_main

    out = tmp_path / "d.json"
    assert cli_main(["eval-disturbance", "--radii", "4.5", "--repetitions", "1", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "4.50 cm" in printed
    (row,) = json.loads(out.read_text())["rows"]
    assert row["radius_m"] == 0.045 and set(row) >= {"gated_x_clean", "ungated_x_clean", "criterion_met"}
    # seed 0 near a 4.5 cm ball: measured 37.9 mm gated, 47.9 ungated, 15.1 clean
    assert row["clean_mm"] < row["gated_mm"] < row["ungated_mm"]
    for bad in (["--radii", "four"], ["--radii", "0"], ["--repetitions", "0"], ["--method", "magic"]):
        assert cli_main(["eval-disturbance", *bad]) == 2
    assert "eval-disturbance" in capsys.readouterr().err
