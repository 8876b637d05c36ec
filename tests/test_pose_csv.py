"""Poses as CSV (tracker.pose_csv, ``tracker replay --out poses.csv``): every field of every pose, the
floats exact, the non-finite ones empty, the same poses as the JSON lines of the same replay."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from tracker.commands.replay import output_format
from tracker.pose import Pose, PoseFlags
from tracker.pose_csv import COLUMNS, PoseCsvWriter

_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def poses(draw):
    v = lambda n: np.array(draw(st.lists(_floats, min_size=n, max_size=n)))  # noqa: E731
    a = np.array(draw(st.lists(st.floats(-1e3, 1e3), min_size=36, max_size=36))).reshape(6, 6)
    return Pose(segment=draw(st.text(min_size=1, max_size=12)), index=draw(st.integers(0, 2**40)),
                time_s=draw(_floats), position_m=v(3), position_source_m=v(3), velocity_mps=v(3),
                quat_global_sensor=v(4), quat_global_source=v(4), covariance=a @ a.T,
                since_magnetic_s=draw(_floats), innovation_nis=draw(_floats),
                flags=PoseFlags(draw(st.integers(0, 511))))


def _parse(field: str) -> float:
    return float(field) if field else math.nan


@given(st.lists(poses(), max_size=4))
def test_every_field_reads_back_exactly_and_the_non_finite_ones_are_empty(batch):
    buf = io.StringIO()
    w = PoseCsvWriter(buf)
    for p in batch:
        w.write(p)
    rows = list(csv.reader(io.StringIO(buf.getvalue())))
    assert tuple(rows[0]) == COLUMNS and len(rows) == len(batch) + 1
    for p, row in zip(batch, rows[1:], strict=True):
        r = dict(zip(COLUMNS, row, strict=True))
        assert r["segment"] == p.segment and int(r["index"]) == p.index
        floats = [p.time_s, *p.position_m, *p.position_source_m, *p.velocity_mps, *p.quat_global_sensor,
                  *p.quat_global_source, *np.sqrt(np.diag(p.covariance)),
                  p.since_magnetic_s, p.innovation_nis]
        names = [c for c in COLUMNS if c not in ("segment", "index", "flags", "flag_names")]
        for name, x in zip(names, floats, strict=True):
            if math.isfinite(x):
                assert _parse(r[name]) == x, name  # the same double
            else:
                assert r[name] == "", name
        assert int(r["flags"]) == int(p.flags)
        assert r["flag_names"].split("|") == ([f.name for f in PoseFlags if f and f & p.flags] or [""])


def test_the_format_follows_the_flag_then_the_suffix():
    from pathlib import Path

    assert output_format(Path("a.CSV"), None) == "csv" and output_format(Path("a.jsonl"), None) == "jsonl"
    assert output_format(None, None) == "jsonl" and output_format(None, "csv") == "csv"
    assert output_format(Path("a.csv"), "jsonl") == "jsonl"


def test_replay_to_csv_gives_the_json_lines_poses(tmp_path, t1_replayed):
    from tracker.cli import main as cli_main

    rec, poses = t1_replayed
    out = tmp_path / "t1.csv"
    assert cli_main(["replay", str(rec), "--out", str(out), "--quiet"]) == 0
    with out.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(poses) > 2000
    assert list(rows[0]) == list(COLUMNS)
    for p, r in zip(poses, rows, strict=True):
        assert r["segment"] == p["segment"] and int(r["index"]) == p["index"]
        assert [_parse(r[c]) for c in ("x_m", "y_m", "z_m")] == p["position_m"]
        assert [_parse(r[c]) for c in ("qw", "qx", "qy", "qz")] == p["quat_global_sensor"]
        source_q = [_parse(r[c]) for c in ("source_qw", "source_qx", "source_qy", "source_qz")]
        assert source_q == p["quat_global_source"]
        cov = np.array(p["covariance"]).reshape(6, 6)
        sd = [_parse(r[c]) for c in ("sd_x_m", "sd_y_m", "sd_z_m", "sd_rx_rad", "sd_ry_rad", "sd_rz_rad")]
        assert sd == np.sqrt(np.diag(cov)).tolist()
        assert r["flag_names"] == "|".join(p["flag_names"])
        for name in ("since_magnetic_s", "innovation_nis"):  # JSON's null is CSV's empty field
            assert r[name] == "" if p[name] is None else float(r[name]) == p[name]
