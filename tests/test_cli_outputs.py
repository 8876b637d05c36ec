"""What the evaluation and decode commands write and how they refuse a bad request: strict JSON,
one-line errors on stderr before the (long) work, output paths checked first, and smoothed figures
that neither overwrite nor pass for the causal ones. Every test here takes well under 2 s: the long
work is replaced by a stub that fails the test if a refused request ever reaches it."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path

import pytest

from tracker.cli import main as cli_main
from tracker.commands import eval_magnetic
from tracker.evaluation import broad, report


def _strict_loads(text: str):
    """json.loads refusing NaN / Infinity, which Python writes by default but JSON does not have."""

    def refuse(name: str):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def _never(*_args, **_kwargs):
    raise AssertionError("the work ran although the request was to be refused before it")


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# ---- eval-magnetic -----------------------------------------------------------------------------------


def test_eval_magnetic_writes_null_not_nan(tmp_path: Path, capsys) -> None:
    """No distance asked within 38-50 cm: the pooled figures are absent, written as null (not NaN)."""
    out = tmp_path / "em"
    assert cli_main(["eval-magnetic", "--out", str(out), "--poses", "2", "--distances", "20",
                     "--no-plot"]) == 0
    doc = _strict_loads((out / "magnetic_paper.json").read_text())
    pooled = doc["paper_range_38_50cm"]
    assert pooled["position_rms_mm"] is None and pooled["orientation_rms_deg"] is None
    assert pooled["paper_magnetic_only_mm"] == 7.2
    row = doc["rows"][0]
    assert row["distance_cm"] == 20 and math.isfinite(row["position_rms_mm"])


def test_eval_magnetic_strict_json_keeps_numbers_and_nulls_the_rest() -> None:
    doc = {"a": float("nan"), "b": [1.5, float("inf"), -float("inf")], "c": {"d": 2, "e": "x"}}
    assert _strict_loads(eval_magnetic._strict_json(doc)) == {"a": None, "b": [1.5, None, None],
                                                              "c": {"d": 2, "e": "x"}}


def test_eval_magnetic_unknown_scenario_is_refused_before_the_table(tmp_path: Path, monkeypatch,
                                                                    capsys) -> None:
    monkeypatch.setattr(eval_magnetic, "evaluate", _never)
    monkeypatch.setattr(eval_magnetic, "evaluate_scenario", _never)
    out = tmp_path / "em"
    assert cli_main(["eval-magnetic", "--out", str(out), "--poses", "3", "--distances", "20", "--no-plot",
                     "--scenario", "nonexist"]) == 2
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert line.startswith("eval-magnetic:") and "nonexist" in line
    assert captured.out == ""
    assert not out.exists()  # nothing left behind by a refused request


@pytest.mark.parametrize("argv, what", [(["--poses", "1"], "--poses"), (["--distances", "0"], "--distances")])
def test_eval_magnetic_argument_errors_go_to_stderr(tmp_path: Path, monkeypatch, capsys, argv, what) -> None:
    monkeypatch.setattr(eval_magnetic, "evaluate", _never)
    assert cli_main(["eval-magnetic", "--out", str(tmp_path / "em"), *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert what in _one_line(captured.err)


def test_eval_magnetic_out_that_is_a_file_is_refused_before_the_table(tmp_path: Path, monkeypatch,
                                                                      capsys) -> None:
    monkeypatch.setattr(eval_magnetic, "evaluate", _never)
    afile = tmp_path / "afile"
    afile.write_text("keep me\n")
    assert cli_main(["eval-magnetic", "--out", str(afile), "--poses", "3", "--distances", "20",
                     "--no-plot"]) == 1
    line = _one_line(capsys.readouterr().err)
    assert str(afile) in line and "not a directory" in line
    assert afile.read_text() == "keep me\n"


# ---- eval-orientation --------------------------------------------------------------------------------


def test_eval_orientation_json_that_is_a_directory_is_refused_before_the_trials(tmp_path: Path, monkeypatch,
                                                                                capsys) -> None:
    monkeypatch.setattr(broad, "evaluate", _never)
    outdir = tmp_path / "outdir"
    outdir.mkdir()
    assert cli_main(["eval-orientation", "--data", str(tmp_path), "--json", str(outdir)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(outdir) in line and "is a directory" in line


def test_eval_orientation_json_in_a_missing_directory_is_refused_before_the_trials(
        tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(broad, "evaluate", _never)
    target = tmp_path / "nodir" / "broad.json"
    assert cli_main(["eval-orientation", "--data", str(tmp_path), "--json", str(target)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(target.parent) in line and "does not exist" in line


# ---- eval --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", ["-1", "x"])
def test_eval_refuses_a_bad_first_seed_before_making_dir(tmp_path: Path, monkeypatch, capsys, seed) -> None:
    monkeypatch.setattr(report, "evaluate", _never)
    out = tmp_path / "D"
    with pytest.raises(SystemExit) as exc:
        cli_main(["eval", "--scenarios", "t1_rotation", "--repetitions", "1", "--first-seed", seed,
                  "--jobs", "1", "--no-figures", "--out", str(out)])
    assert exc.value.code == 2  # argparse's usage error
    err = capsys.readouterr().err
    assert "--first-seed" in err and "Traceback" not in err
    assert not out.exists()


def _fake_run_job(job: report.Job) -> dict:
    """A run's plain data as run_job gives it, without simulating: enough for the table and a figure."""
    segment = {key: 1.0 for key in report.RESULT_KEYS}
    segment.update(scenario=job.scenario, seed=job.seed, segment="upper_arm", n_poses=10, fixes=3,
                   pulses_fired_fraction=1.0,
                   series={"t_s": [0.0, 0.1]} if job.keep_series else {})
    return {"job": dataclasses.asdict(job), "wall_s": 0.0, "segments": [segment]}


def test_smoothed_figures_have_their_own_names_and_titles(tmp_path: Path, monkeypatch) -> None:
    """A causal and a --smooth evaluation into the same DIR: both sets of figures stay, told apart by
    name and title, and each results.json lists its own."""
    titles: dict[str, str] = {}

    def fake_plot(series: dict, path: Path, title: str) -> None:
        path.write_bytes(b"png")
        titles[path.name] = title

    monkeypatch.setattr(report, "run_job", _fake_run_job)
    monkeypatch.setattr(report, "plot_run", fake_plot)
    monkeypatch.setattr(report, "versions", lambda: {})
    listed = {}
    for smooth in (False, True):
        doc = report.evaluate(["arm_abduction"], ["paper"], 1, "paper", tmp_path, n_jobs=1, figures=True,
                              smooth=smooth, stdout=io.StringIO(), stderr=io.StringIO())
        listed[smooth] = doc["figures"]
        on_disk = json.loads((tmp_path / "results.json").read_text())
        assert on_disk["figures"] == doc["figures"] and on_disk["settings"]["smooth"] is smooth
    causal = "fig_arm_abduction_upper_arm_paper.png"
    smoothed = "fig_arm_abduction_upper_arm_paper-smoothed.png"
    assert listed == {False: [causal], True: [smoothed]}
    assert {p.name for p in tmp_path.glob("*.png")} == {causal, smoothed}
    assert "smoothed" in titles[smoothed] and "smoothed" not in titles[causal]


# ---- decode ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seconds", ["0.001", "0.008"])
def test_decode_simulate_needs_at_least_one_sample(capsys, seconds) -> None:
    """Less than a sample (1/120 s) rounded to no sample, and the driver waited for MTData in vain."""
    assert cli_main(["decode", "--simulate", seconds, "--no-frames"]) == 65
    line = _one_line(capsys.readouterr().err)
    assert "1/120 s" in line


@pytest.mark.parametrize("content", [b"hello, not a recording\n", b""])
def test_decode_says_why_a_dot_mcap_file_is_not_a_recording(tmp_path: Path, capsys, content) -> None:
    pytest.importorskip("drivers.recording")
    path = tmp_path / "capture.mcap"
    path.write_bytes(content)
    assert cli_main(["decode", str(path)]) == 65
    line = _one_line(capsys.readouterr().err)
    assert str(path) in line and "not an MCAP file" in line and "--channel" not in line


@pytest.mark.parametrize("argv", [
    ["bench", "--only", "decode", "--quick"],
    ["eval-long", "--minutes", "0.5", "--repetitions", "1", "--jobs", "1"],
    ["eval-disturbance", "--radii", "4", "--repetitions", "1", "--jobs", "1"],
])
def test_a_results_file_that_cannot_be_written_is_refused_before_the_work(argv, tmp_path, capsys):
    """--json in a place that cannot be written: told at once (it was a traceback after the runs)."""
    from tracker.commands import output_file_problem

    for where, says in (("/proc/x.json", "cannot be written"), (str(tmp_path), "is a directory"),
                        (str(tmp_path / "no" / "x.json"), "does not exist")):
        assert cli_main([*argv, "--json", where]) == 2
        problem = output_file_problem(Path(where))
        assert says in problem and f"--json: {problem}" in capsys.readouterr().err
    assert output_file_problem(tmp_path / "ok.json") is None and not (tmp_path / "ok.json").exists()
