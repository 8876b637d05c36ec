"""Stored recordings and what the code made of them (gpsd's regression tests, for this tracker).

tests/regression/ holds byte streams that stay fixed, and the output expected from them:
- ``default-6s.mcap``: 6 s of the embedded default daemon (``tracker run --record``: the simulated
  XM with two MTx and the coil board, their bytes and the pipeline options); expected the poses of
  ``tracker replay`` with its own options (``default-6s.recorded.csv``) and with ``--method paper``
  (``default-6s.paper.csv``), every sixth pose (tracker.pose_csv's columns);
- ``xm-damaged.bin``: that recording's Xbus Master bytes damaged at 1 % of them from the first MTData
  on (bytes flipped, garbage and false preambles inserted, runs cut out; the start-up replies intact,
  so that MTData is parsed with the Configuration); expected ``tracker decode``'s frame lines (their
  SHA-256 and every tenth of them) and its summary line (``xm-damaged.decode.json``).

When the code's output changes on purpose, regenerate the expected files and read their diff before
committing: ``python3 tests/regression_support.py``; ``--inputs`` records new inputs first (they then
differ in every byte: only when the recording format or the simulated devices change).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import random
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent / "regression"
RECORDING = HERE / "default-6s.mcap"
DAMAGED = HERE / "xm-damaged.bin"
DECODE_EXPECTED = HERE / "xm-damaged.decode.json"
METHODS = ("recorded", "paper")  # the recording's own options, and the paper's method on its bytes
POSE_STRIDE = 6  # 20 Hz: a change anywhere in the filter carries on into the poses after it
FRAME_STRIDE = 10
DAMAGE_SEED = 2026_12_24


def expected_poses_path(method: str) -> Path:
    return HERE / f"default-6s.{method}.csv"


def replay_rows(method: str) -> list[list[str]]:
    """tracker replay of RECORDING as CSV rows (header first), ``method`` "recorded" or a method name."""
    from drivers.recording import RecordingReader
    from tracker.pose_csv import PoseCsvWriter
    from tracker.replay import INPUT_CHANNELS, pipeline_for_recording, run_records

    reader = RecordingReader(RECORDING)
    pipeline = pipeline_for_recording(reader, method=None if method == "recorded" else method)
    buf = io.StringIO()
    writer = PoseCsvWriter(buf)
    for pose in run_records(reader.messages(*INPUT_CHANNELS), pipeline):
        writer.write(pose)
    return list(csv.reader(io.StringIO(buf.getvalue())))


def sampled(rows: list[list[str]]) -> list[list[str]]:
    """The header, every POSE_STRIDE-th pose and the last."""
    body = rows[1:]
    keep = body[::POSE_STRIDE]
    if body and (len(body) - 1) % POSE_STRIDE:
        keep.append(body[-1])
    return [rows[0], *keep]


def decode_lines(path: Path) -> list[str]:
    """tracker decode's output lines for a raw capture (the frames, then the summary)."""
    from tracker.commands.decode import decode_stream

    out = io.StringIO()
    decode_stream([path.read_bytes()], out)
    return out.getvalue().splitlines()


def decode_digest(lines: list[str]) -> dict:
    frames = lines[:-1]
    return {
        "frames_sha256": hashlib.sha256("\n".join(frames).encode()).hexdigest(),
        "frames": len(frames),
        "summary": json.loads(lines[-1]),
        "every_tenth_frame": frames[::FRAME_STRIDE],
    }


def damage(data: bytes, seed: int = DAMAGE_SEED, rate: float = 0.01) -> bytes:
    """The stream with about ``rate`` of its bytes damaged from the first MTData frame on,
    reproducibly (random.Random's sequence is stable across Python versions)."""
    rng = random.Random(seed)
    i = data.index(bytes((0xFA, 0xFF, 0x32)))
    out = bytearray(data[:i])
    while i < len(data):
        b = data[i]
        i += 1
        if rng.random() >= rate:
            out.append(b)
            continue
        kind = rng.randrange(4)
        if kind == 0:  # a flipped byte: a bad checksum, a wrong length or a lost preamble
            out.append(b ^ (1 << rng.randrange(8)))
        elif kind == 1:  # garbage
            out += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20)))
            out.append(b)
        elif kind == 2:  # a false start of a frame
            out += bytes((0xFA, 0xFF, rng.randrange(256)))
            out.append(b)
        else:  # a run cut out: a truncated frame
            i += rng.randrange(0, 8)
    return bytes(out)


def record_inputs() -> None:
    """A new RECORDING from the embedded default daemon, and its damaged XM bytes."""
    from drivers.recording import RecordingReader
    from tracker.replay import XM_CHANNEL

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "regression.toml"
        # the embedded default, zenoh on a port of its own, without the live poses (replay makes them)
        cfg.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:7453"]\n[recording]\ninclude_poses = false\n')
        subprocess.run([sys.executable, "-m", "tracker", "run", "--config", str(cfg), "--duration", "6",
                        "--record", str(Path(tmp) / "rec")], check=True, capture_output=True)
        (made,) = (Path(tmp) / "rec").glob("*.mcap")
        RECORDING.write_bytes(made.read_bytes())
    xm = b"".join(data for _, _, data in RecordingReader(RECORDING).messages(XM_CHANNEL))
    DAMAGED.write_bytes(damage(xm))


def write_expected() -> None:
    for method in METHODS:
        with expected_poses_path(method).open("w", newline="") as f:
            csv.writer(f, lineterminator="\n").writerows(sampled(replay_rows(method)))
    DECODE_EXPECTED.write_text(json.dumps(decode_digest(decode_lines(DAMAGED)), indent=1) + "\n")


if __name__ == "__main__":
    if "--inputs" in sys.argv[1:]:
        record_inputs()
    write_expected()
    print(f"regenerated the expected output in {HERE}; read `git diff --stat {HERE}` before committing")
