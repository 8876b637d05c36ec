"""Orientations as OpenSim's quaternion .sto (tracker.pose_sto, ``tracker replay --out run.sto``): the
header OpenSense reads, a row per sample with every column's quaternion exact, samples some segment
has no pose of left out and counted."""

from __future__ import annotations

import io

import numpy as np
import pytest

from tracker.commands.replay import output_format
from tracker.pose import Pose, PoseFlags
from tracker.pose_sto import PoseStoWriter


def _pose(segment: str, index: int, k: float) -> Pose:
    q = np.array([np.cos(k), np.sin(k), 0.0, 0.0])
    return Pose(segment=segment, index=index, time_s=index / 120.0, position_m=np.zeros(3),
                position_source_m=np.zeros(3), velocity_mps=np.zeros(3), quat_global_sensor=q,
                quat_global_source=np.array([1.0, 0.0, 0.0, k]), covariance=np.eye(6),
                since_magnetic_s=0.1, innovation_nis=1.0, flags=PoseFlags(0))


def _read(text: str) -> tuple[list[str], list[str], list[list[str]]]:
    """(header lines, column names, rows of cells), as OpenSim's storage reader splits the file."""
    lines = text.splitlines()
    end = lines.index("endheader")
    names = lines[end + 1].split("\t")
    return lines[:end], names, [line.split("\t") for line in lines[end + 2:]]


def test_a_row_per_sample_once_every_column_has_its_pose_the_others_left_out():
    buf = io.StringIO()
    w = PoseStoWriter(buf, ["forearm", "upper_arm"], 120.0)
    # upper_arm has no pose at sample 2 (its MTx lost), forearm none at 5, the stream ends inside 6
    for i in range(7):
        for seg in ("upper_arm", "forearm"):
            if (seg, i) not in {("upper_arm", 2), ("forearm", 5), ("forearm", 6)}:
                w.write(_pose(seg, i, 0.1 * i + (seg == "forearm")))
    w.close()
    header, names, rows = _read(buf.getvalue())
    assert header == ["DataRate=120.000000", "DataType=Quaternion", "version=3", "OpenSimVersion=4.5"]
    assert names == ["time", "source", "forearm", "upper_arm"]  # the configured order
    assert [float(r[0]) for r in rows] == [i / 120.0 for i in (0, 1, 3, 4)]
    assert w.rows == 4 and w.rows_skipped == 3
    for r in rows:
        i = round(float(r[0]) * 120)
        assert [float(c) for c in r[1].split(",")] == [1.0, 0.0, 0.0, 0.1 * i]  # the first pose's (upper_arm)
        assert [float(c) for c in r[2].split(",")] == _pose("", i, 0.1 * i + 1).quat_global_sensor.tolist()
        assert [float(c) for c in r[3].split(",")] == _pose("", i, 0.1 * i).quat_global_sensor.tolist()


def test_unusable_column_names_are_refused():
    for segments in (["a\tb"], ["a,b"], ["source"], ["x", "x"], [""]):
        with pytest.raises(ValueError, match="column names"):
            PoseStoWriter(io.StringIO(), segments, 120.0)


def test_the_format_follows_the_suffix():
    from pathlib import Path

    assert output_format(Path("run.STO"), None) == "sto" and output_format(Path("run.sto"), "csv") == "csv"


def test_replay_to_sto_gives_the_json_lines_orientations(tmp_path, t1_replayed):
    from tracker.cli import main as cli_main

    rec, poses = t1_replayed
    out = tmp_path / "t1.sto"
    assert cli_main(["replay", str(rec), "--out", str(out), "--quiet"]) == 0
    header, names, rows = _read(out.read_text())
    assert header[0] == "DataRate=120.000000" and header[1] == "DataType=Quaternion"
    segment = poses[0]["segment"]
    assert names == ["time", "source", segment]
    assert len(rows) == len(poses) > 2000  # one segment: every pose is a complete row
    for p, r in zip(poses, rows, strict=True):
        assert float(r[0]) == p["time_s"]
        assert [float(c) for c in r[1].split(",")] == p["quat_global_source"]
        assert [float(c) for c in r[2].split(",")] == p["quat_global_sensor"]


def test_a_configured_segment_off_the_bus_gets_no_column_and_the_rows_are_kept(tmp_path, t1_replayed,
                                                                               monkeypatch, capsys):
    """A segment configured but absent from the recording's bus never has a pose: as a column it kept
    every row out of the .sto (until 2026-12-25); now it is left out, and said so."""
    import tracker.commands.replay as replay_cmd
    from drivers.recording import RecordingReader
    from tracker.cli import main as cli_main

    rec, poses = t1_replayed
    real = replay_cmd.pipeline_for_recording

    def with_a_ghost(reader, **kw):
        pipeline = real(reader, **kw)
        pipeline.segment_names[0x00399999] = "ghost_imu"  # configured, never on this bus
        return pipeline

    monkeypatch.setattr(replay_cmd, "pipeline_for_recording", with_a_ghost)
    out = tmp_path / "t1.sto"
    assert cli_main(["replay", str(rec), "--out", str(out), "--quiet"]) == 0
    _, names, rows = _read(out.read_text())
    assert names == ["time", "source", poses[0]["segment"]]
    assert len(rows) == len(poses)
    assert "no .sto column for ghost_imu" in capsys.readouterr().err

    segments = real(RecordingReader(rec)).segment_names
    assert replay_cmd.sto_columns([RecordingReader(rec)], {**segments, 0x00399999: "ghost_imu"}) == (
        list(segments.values()), ["ghost_imu"])
