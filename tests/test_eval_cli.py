"""``tracker eval``: Table I runs through the CLI (real simulation, bytes, decoder, pipeline), the JSON
and figures it writes, the adaptive-actuation mode, and its errors on bad names."""

from __future__ import annotations

import io
import json
import math
import sys

import numpy as np
import pytest

from drivers.samples import PulseEvent, PulseSchedule, ScheduleArmed
from tracker.cli import main as cli_main
from tracker.evaluation import report
from tracker.evaluation.actuation import CycleGate
from tracker.fusion.actuation import AdaptiveActuation
from tracker.pipeline import DEFAULT_METHOD
from tracker.pose import Pose

SCENARIO = "arm_abduction"
ROW_KEYS = {"segment", "movement", "scenario", "method", "profile", "position_rms_mm", "position_sd_mm",
            "orientation_rms_deg", "orientation_sd_deg", "magnetic_only_position_rms_mm",
            "position_source_frame_rms_mm", "paper"}
NUMBERS = ("position_rms_mm", "position_sd_mm", "orientation_rms_deg", "orientation_sd_deg",
           "position_source_frame_rms_mm")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """One scenario, one repetition, the default methods (the pipeline's and the paper's), 2 processes."""
    out = tmp_path_factory.mktemp("eval")
    capture = pytest.MonkeyPatch()
    stdout, stderr = io.StringIO(), io.StringIO()
    capture.setattr(sys, "stdout", stdout)
    capture.setattr(sys, "stderr", stderr)
    try:
        rc = cli_main(["eval", "--scenarios", SCENARIO, "--repetitions", "1", "--no-figures", "--jobs", "2",
                       "--out", str(out)])
    finally:
        capture.undo()
    return rc, stdout.getvalue(), stderr.getvalue(), out


def test_short_run_writes_results_json(short_run):
    rc, stdout, stderr, out = short_run
    assert rc == 0, stderr
    doc = json.loads((out / "results.json").read_text())
    methods = {r["method"] for r in doc["rows"]}
    assert methods == {DEFAULT_METHOD, "paper"}
    for row in doc["rows"]:
        assert ROW_KEYS <= set(row), ROW_KEYS - set(row)
        assert (row["scenario"], row["segment"], row["movement"]) == (SCENARIO, "Upper arm", "Abduction")
        assert row["profile"] == "paper" and row["repetitions"] == 1
        for key in NUMBERS:
            assert isinstance(row[key], float) and math.isfinite(row[key]) and row[key] >= 0, (key, row[key])
        assert row["position_sd_mm"] <= row["position_rms_mm"]  # SD of |e| never exceeds its RMS
        assert row["paper"]["position_rms_mm"] == 5.0 and row["paper"]["orientation_rms_deg"] == 2.3
    paper_row = next(r for r in doc["rows"] if r["method"] == "paper")
    # the paper's method has 6-DOF fixes: their error is measured
    assert math.isfinite(paper_row["magnetic_only_position_rms_mm"])
    s = doc["settings"]
    assert s["seeds"] == [0] and s["repetitions"] == 1 and s["profile"] == "paper"
    assert set(s["options"]) == methods and s["options"]["paper"]["coupling"] == "loose"
    assert s["versions"]["numpy"] == np.__version__
    assert doc["machine"]["cpu_count"] >= 1 and doc["figures"] == []
    assert not list(out.glob("*.png"))
    # the table in the paper's form, beside the paper's values, and a progress line per job
    assert "Upper arm" in stdout and "Abduction" in stdout and "5.0/1.6" in stdout and "2.3/0.5" in stdout
    assert "/paper" in stdout
    assert stderr.count(SCENARIO) == 2


def test_figures_written(tmp_path):
    out = tmp_path / "fig"
    rc = cli_main(["eval", "--scenarios", SCENARIO, "--repetitions", "1", "--method", "paper", "--jobs", "1",
                   "--out", str(out)])
    assert rc == 0
    pngs = sorted(out.glob("*.png"))
    assert [p.name for p in pngs] == [f"fig_{SCENARIO}_upper_arm_paper.png"]
    data = pngs[0].read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000  # four panels of lines, not a blank
    doc = json.loads((out / "results.json").read_text())
    assert doc["figures"] == [pngs[0].name]


def test_actuation_two_thresholds(tmp_path, short_run):
    """Threshold 0 fires every cycle and reproduces the plain run bit for bit (the gate withholds
    nothing, the scoring matches run_scenario); a threshold above the post-update sigma skips cycles."""
    out = tmp_path / "act"
    rc = cli_main(["eval", "--scenarios", SCENARIO, "--repetitions", "1", "--method", DEFAULT_METHOD,
                   "--actuation", "0,40", "--no-figures", "--jobs", "2", "--out", str(out)])
    assert rc == 0
    rows = json.loads((out / "actuation.json").read_text())["rows"]
    by_thr = {r["threshold_mm"]: r for r in rows}
    assert set(by_thr) == {0.0, 40.0}
    assert by_thr[0.0]["fired_fraction"] == 1.0
    assert 0.0 < by_thr[40.0]["fired_fraction"] < 1.0
    plain = json.loads((short_run[3] / "results.json").read_text())["rows"]
    plain_row = next(r for r in plain if r["method"] == DEFAULT_METHOD)
    assert by_thr[0.0]["position_rms_mm"] == plain_row["position_rms_mm"]
    assert by_thr[0.0]["orientation_rms_deg"] == plain_row["orientation_rms_deg"]
    csv_lines = (out / "actuation.csv").read_text().strip().splitlines()
    assert csv_lines[0].startswith("method,scenario,threshold_mm,fired_fraction") and len(csv_lines) == 3


def test_the_noiseless_profile_shows_what_the_method_and_the_movement_alone_cost(tmp_path):
    """``--profile noiseless``: ideal MTx (exact values, only the ranges). What is left is the
    method's: the paper's fixes take the sensor as still over the 260 ms of B1-B3, so the abduction's
    motion (at most 0.1 m/s) leaves them 21 mm off (3 seeds; magnetic.md sec. 3: about 2 |v| dt),
    above 1.5 x the paper's 5.0 mm whatever the noise; per-pulse updates leave 5 mm."""
    out = tmp_path / "noiseless"
    rc = cli_main(["eval", "--scenarios", SCENARIO, "--repetitions", "1", "--profile", "noiseless",
                   "--method", f"{DEFAULT_METHOD},paper", "--no-figures", "--jobs", "2", "--out", str(out)])
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["settings"]["profile"] == "noiseless"
    rows = {r["method"]: r for r in doc["rows"]}
    assert rows["paper"]["magnetic_only_position_rms_mm"] > 1.5 * 5.0
    assert rows[DEFAULT_METHOD]["position_rms_mm"] < 0.5 * rows["paper"]["magnetic_only_position_rms_mm"]


@pytest.mark.parametrize("argv, words", [
    (["--scenarios", "no_such_scenario"], ["no_such_scenario", "arm_abduction"]),
    (["--scenarios", f"{SCENARIO},nope"], ["nope"]),
    (["--method", "nonsense"], ["nonsense", "paper"]),
    (["--method", "paper,tight,bogus"], ["bogus"]),
    (["--actuation", "1,x"], ["--actuation"]),
    (["--actuation", "-3"], ["non-negative"]),
    (["--repetitions", "0"], ["--repetitions"]),
    (["--jobs", "0"], ["--jobs"]),
    (["--schedule", "hourly"], ["--schedule", "hourly", "paper", "fast"]),
    (["--schedule", "fast", "--actuation", "0,5"], ["--schedule", "--actuation"]),
])
def test_bad_arguments_exit_2(tmp_path, capsys, argv, words):
    rc = cli_main(["eval", "--no-figures", "--out", str(tmp_path / "x"), *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("tracker eval: ")
    for w in words:
        assert w in err
    assert not (tmp_path / "x" / "results.json").exists()


def test_smoothed_evaluation_is_better_than_the_causal_one(tmp_path):
    """RTS smoothing (offline) uses the future too: on the same run it must beat the causal filter."""
    from tracker.evaluation.table import run_scenario

    options = report.pipeline_options("tight", "paper")
    causal = run_scenario(SCENARIO, 0, "paper", options)[0]
    smoothed = run_scenario(SCENARIO, 0, "paper", options, smooth=True)[0]
    assert smoothed.position_rms_mm < 0.7 * causal.position_rms_mm, (smoothed, causal)
    assert smoothed.n_poses >= causal.n_poses - 1


# ---- the pieces, on hand-made data ---------------------------------------------------------------------


def _result(scenario, seed, method, pos, ori, mag):
    return {"job": {"scenario": scenario, "seed": seed, "method": method},
            "segments": [{"segment": "upper_arm", "seed": seed, "position_rms_mm": pos,
                          "position_sd_mm": pos / 3,
                          "orientation_rms_deg": ori, "orientation_sd_deg": ori / 4,
                          "magnetic_only_position_rms_mm": mag, "position_source_frame_rms_mm": pos,
                          "source_orientation_rms_deg": 0.5, "fixes": 30, "pulses_fired_fraction": 1.0,
                          "n_poses": 3000 - 30 * seed, "expected_poses": 3000}]}


def test_aggregate_means_over_runs_and_checks():
    lib = {SCENARIO: {"segment": "Upper arm", "movement": "Abduction",
                      "paper": {"position_rms_mm": 5.0, "position_sd_mm": 1.6, "orientation_rms_deg": 2.3,
                                "orientation_sd_deg": 0.5}}}
    results = [_result(SCENARIO, 0, "paper", 6.0, 2.0, 8.0), _result(SCENARIO, 1, "paper", 8.0, 3.0, 9.0),
               _result(SCENARIO, 0, "tight", 2.0, 1.0, math.nan),
               _result(SCENARIO, 1, "tight", 4.0, 1.2, math.nan)]
    rows = report.aggregate(results, lib, "paper")
    paper = next(r for r in rows if r["method"] == "paper")
    tight = next(r for r in rows if r["method"] == "tight")
    assert paper["position_rms_mm"] == 7.0 and paper["orientation_rms_deg"] == 2.5
    assert paper["position_sd_mm"] == pytest.approx(7.0 / 3) and paper["position_rms_sd_over_runs_mm"] == 1.0
    assert math.isnan(tight["magnetic_only_position_rms_mm"]) and tight["repetitions"] == 2
    assert paper["runs_without_result"] == 0 and paper["poses_missing_fraction"] == pytest.approx(30 / 6000)
    judged = {(c["check"], c["method"]): c["passed"] for c in report.checks(rows, "tight")}
    assert judged[("position RMS <= 1.5 x paper", "paper")] is True  # 7.0 <= 7.5
    assert judged[("filter better than magnetic-only", "paper")] is True  # 7.0 < 8.5
    assert judged[("position RMS <= paper's method", "tight")] is True
    assert judged[("position RMS <= 1/2 paper", "tight")] is False  # 3.0 > 2.5
    assert judged[("orientation RMS <= 2/3 paper", "tight")] is True  # 1.1 <= 1.53
    text = report.format_table(rows, ["tight", "paper"])
    assert "7.0/2.3" in text and "0.43" in text  # tight / paper position ratio 3.0 / 7.0
    assert json.loads(json.dumps(report.jsonable(rows)))[1]["magnetic_only_position_rms_mm"] is None


def _pose(index, sigma_m):
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * sigma_m**2
    cov[3:, 3:] = np.eye(3) * 1e-4
    z = np.zeros(3)
    return Pose("arm", index, index / 120, z, z, z, np.array([1.0, 0, 0, 0]), np.array([1.0, 0, 0, 0]), cov)


def test_cycle_gate_decides_before_the_cycle_and_withholds_its_pulses():
    sched = PulseSchedule()
    armed = ScheduleArmed(start_index=100, schedule=sched)
    gate = CycleGate(AdaptiveActuation(threshold_m=0.010))
    assert gate.admit(armed)

    def events(cycle):
        return [PulseEvent(coil, cycle, slot, sched.pulse_start(100, cycle, slot),
                           sched.pulse_start(100, cycle, slot) + sched.pulse_samples, sched.pulse_s, 1.5)
                for slot, coil in enumerate(sched.order)]

    # cycle 0: no pose yet -> fires
    assert all(gate.admit(e) for e in events(0))
    # before cycle 1 the sigma is 5 mm (below 10 mm): skipped, although a large sigma is published
    # *during* the cycle, after its start (not causal, must not count)
    start1 = sched.pulse_start(100, 1, 0)
    gate.observe([_pose(start1 - 1, 0.005)])
    gate.observe([_pose(start1 + 5, 0.050)])
    assert not any(gate.admit(e) for e in events(1))
    # before cycle 2 the sigma is 20 mm: fires
    gate.observe([_pose(sched.pulse_start(100, 2, 0) - 1, 0.020)])
    assert all(gate.admit(e) for e in events(2))
    assert gate.policy.fired == 2 and gate.policy.skipped == 1
    assert gate.admit("anything else passes")


def test_progress_lines_and_bar():
    lines = io.StringIO()
    p = report.Progress(2, lines, bar=False)
    p.done("a seed 0 paper", _result(SCENARIO, 0, "paper", 6.0, 2.0, 8.0))
    p.done("a seed 1 paper")
    assert lines.getvalue().splitlines()[0].startswith("[1/2 ") and "6.0 mm, 2.00 deg" in lines.getvalue()
    assert len(lines.getvalue().splitlines()) == 2
    bar = io.StringIO()
    p = report.Progress(2, bar, bar=True)
    p.done("x")
    assert bar.getvalue().startswith("\r[###############...............] 1/2") and "\n" not in bar.getvalue()
    p.done("y")
    assert bar.getvalue().count("\r") == 2 and bar.getvalue().endswith("\n")


def test_a_repetition_is_simulated_once_for_all_the_runs_made_of_it(monkeypatch):
    """run_scenario keeps the last few simulations (tracker.evaluation.table.simulated_run): the same
    repetition with other options is not simulated again, and no run can change it for the next."""
    from collections import OrderedDict

    import tracker.evaluation.table as table
    from tracker.simulation.scenario import load_scenario

    made = []
    real = table.generate
    monkeypatch.setattr(table, "generate", lambda *a, **k: made.append(a) or real(*a, **k))
    monkeypatch.setattr(table, "_SIMULATED", OrderedDict())
    sc = load_scenario("t1_rotation")
    first = table.simulated_run(sc, 3, "paper")
    assert table.simulated_run(load_scenario("t1_rotation"), 3, "paper") is first and len(made) == 1
    with pytest.raises(ValueError, match="read-only"):
        first[0].acc_mps2[0, 0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        first[0].truth["source"].position_m[0, 0] = 1.0
    assert table.simulated_run(sc, 4, "paper")[0].seed == 4 and len(made) == 2


def test_a_run_without_result_or_with_missing_poses_is_reported_not_hidden():
    """report.aggregate leaves non-finite runs out of the means (a row of one 10 mm run and one NaN
    run reads 10.0 mm): it now counts them and the poses missing, and the printed table says so."""
    from tracker.evaluation.report import aggregate, format_completeness

    def seg(seed, rms, n):
        return {"segment": "upper_arm", "seed": seed, "n_poses": n, "expected_poses": 100,
                "position_rms_mm": rms, "position_sd_mm": 1.0, "orientation_rms_deg": 1.0,
                "orientation_sd_deg": 0.1, "position_source_frame_rms_mm": rms,
                "source_orientation_rms_deg": 0.5, "magnetic_only_position_rms_mm": 20.0, "fixes": 10}

    job = {"scenario": "arm_abduction", "method": "tight-still"}
    results = [{"job": job, "segments": [seg(0, 10.0, 100)]}, {"job": job, "segments": [seg(1, math.nan, 0)]}]
    (row,) = aggregate(results, {}, "paper")
    assert row["position_rms_mm"] == 10.0 and row["runs_without_result"] == 1
    assert row["poses_missing_fraction"] == 0.5
    assert "INCOMPLETE arm_abduction upper_arm tight-still: 1 of 2 run(s) without a result" in \
        format_completeness([row])
    (whole,) = aggregate([results[0]], {}, "paper")
    assert format_completeness([whole]) == ""
