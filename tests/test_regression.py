"""The stored recordings of tests/regression/ give what they gave when their expected output was made
(tests/regression_support.py says what they are and how to regenerate it when a change is meant).

Poses are compared within tolerances far below anything a change of method shows (a micrometre, a
millionth of a quaternion component): BLAS and LAPACK kernels differ in the last bits between CPUs
and numpy releases, and the least-squares fixes carry that into their stopping points. On one
machine the replay is bit for bit (tests/test_record_replay.py). The decoder's output is exact.
"""

from __future__ import annotations

import csv
import json
import math

import pytest
from regression_support import (
    CASES,
    DAMAGED,
    DECODE_EXPECTED,
    FRAME_STRIDE,
    RECORDINGS,
    decode_digest,
    decode_lines,
    expected_poses_path,
    replay_rows,
    sampled,
)

REGENERATE = "python3 tests/regression_support.py (then read the diff)"
EXACT = ("segment", "index", "flags", "flag_names")
ABS_TOL = {"time_s": 1e-12, "since_magnetic_s": 1e-9}  # sample-clock times
REL_TOL = {"innovation_nis": 1e-4}  # sd_*: also relative (1e-4), below
DEFAULT_ABS_TOL = 1e-6  # m, m/s, quaternion components


def _close(column: str, got: str, want: str) -> bool:
    if got == "" or want == "":
        return got == want
    a, b = float(got), float(want)
    if column.startswith("sd_") or column in REL_TOL:
        return math.isclose(a, b, rel_tol=REL_TOL.get(column, 1e-4), abs_tol=1e-12)
    return abs(a - b) <= ABS_TOL.get(column, DEFAULT_ABS_TOL)


@pytest.mark.parametrize(("name", "method"), CASES)
def test_the_stored_recording_replays_to_the_stored_poses(name, method):
    path = expected_poses_path(name, method)
    with path.open(newline="") as f:
        want = list(csv.reader(f))
    got = sampled(replay_rows(name, method), RECORDINGS[name][1])
    assert got[0] == want[0], f"{path.name}: the CSV columns changed; regenerate: {REGENERATE}"
    assert len(got) == len(want), (
        f"{path.name}: {len(got) - 1} sampled poses instead of {len(want) - 1}; regenerate: {REGENERATE}")
    header = want[0]
    for n, (g, w) in enumerate(zip(got[1:], want[1:], strict=True)):
        for column, a, b in zip(header, g, w, strict=True):
            same = a == b if column in EXACT else _close(column, a, b)
            assert same, (
                f"{path.name}, sampled pose {n} (segment {w[0]}, index {w[1]}): {column} is {a!r}, "
                f"was {b!r}; if the change is meant, regenerate: {REGENERATE}")


def test_the_damaged_capture_decodes_to_the_stored_frames():
    want = json.loads(DECODE_EXPECTED.read_text())
    lines = decode_lines(DAMAGED)
    got = decode_digest(lines)
    assert got["summary"] == want["summary"], f"decoder summary changed; regenerate: {REGENERATE}"
    for n, (a, b) in enumerate(zip(got["every_tenth_frame"], want["every_tenth_frame"], strict=True)):
        assert a == b, f"frame {n * FRAME_STRIDE} decodes to\n{a}\nwas\n{b}\nregenerate: {REGENERATE}"
    assert got["frames_sha256"] == want["frames_sha256"], (
        f"a frame between the sampled ones decodes differently; regenerate: {REGENERATE}")
    # the damage is what the fault test asks for: checksums, lengths, garbage, all survived
    s = got["summary"]
    assert s["checksum_failures"] > 100 and s["length_errors"] > 0 and s["bytes_skipped"] > 10_000
    assert s["messages"]["Configuration"] >= 1 and s["messages"]["MTData"] > 300
