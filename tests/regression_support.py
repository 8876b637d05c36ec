"""Stored recordings and what the code made of them (gpsd's regression tests, for this tracker).

tests/regression/ holds byte streams that stay fixed, and the output expected from them:
- ``default-6s.mcap``: 6 s of the embedded default daemon (``tracker run --record``: the simulated
  XM with two MTx and the coil board, their bytes and the pipeline options); expected the poses of
  ``tracker replay`` with its own options (``default-6s.recorded.csv``) and with ``--method paper``
  (``default-6s.paper.csv``), every sixth pose (tracker.pose_csv's columns);
- ``walk7-4s.mcap``: 4 s of the daemon with seven MTx (the source and six segments on the simulated
  rig's ``walk``, as ``tracker bench`` runs it): the segments' deferred work shared out sample by
  sample; expected ``walk7-4s.recorded.csv``, every 13th pose (so every segment's turn comes);
- ``xm-damaged.bin``: the default recording's Xbus Master bytes damaged at 1 % of them from the first MTData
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
# name -> (methods replayed: "recorded" is the recording's own options; the stride of the sampled poses)
RECORDINGS = {
    "default-6s": (("recorded", "paper"), 6),  # 20 Hz: a change in the filter carries on after it
    "walk7-4s": (("recorded",), 13),  # six segments interleaved: 13 visits each in turn
}
RECORDING = HERE / "default-6s.mcap"
DAMAGED = HERE / "xm-damaged.bin"
DECODE_EXPECTED = HERE / "xm-damaged.decode.json"
FRAME_STRIDE = 10
DAMAGE_SEED = 2026_12_24
CASES = [(name, method) for name, (methods, _) in RECORDINGS.items() for method in methods]


def recording_path(name: str) -> Path:
    return HERE / f"{name}.mcap"


def expected_poses_path(name: str, method: str) -> Path:
    return HERE / f"{name}.{method}.csv"


def replay_rows(name: str, method: str) -> list[list[str]]:
    """tracker replay of recording ``name`` as CSV rows (header first), ``method`` "recorded" or a
    method's name (``--method``)."""
    from drivers.recording import RecordingReader
    from tracker.pose_csv import PoseCsvWriter
    from tracker.replay import INPUT_CHANNELS, pipeline_for_recording, run_records

    reader = RecordingReader(recording_path(name))
    pipeline = pipeline_for_recording(reader, method=None if method == "recorded" else method)
    buf = io.StringIO()
    writer = PoseCsvWriter(buf)
    for pose in run_records(reader.messages(*INPUT_CHANNELS), pipeline):
        writer.write(pose)
    return list(csv.reader(io.StringIO(buf.getvalue())))


def sampled(rows: list[list[str]], stride: int) -> list[list[str]]:
    """The header, every ``stride``-th pose and the last."""
    body = rows[1:]
    keep = body[::stride]
    if body and (len(body) - 1) % stride:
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


def _walk7_config(tmp: Path):
    """The embedded default with the rig's ``walk`` and six segments (tracker.bench.daemon's layout)."""
    import dataclasses

    from firmware_protocol.xbus_messages import xm_baud_needed
    from tracker.bench.daemon import SEGMENT_DIDS, SEGMENT_NAMES
    from tracker.config import DeviceId, load_config

    f = tmp / "walk7.toml"
    f.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:7455"]\n[recording]\ninclude_poses = false\n'
                 '[logging]\nlevel = "warning"\n')
    cfg = load_config(f)
    devices = dataclasses.replace(cfg.devices, expected_mtx=7, baud=xm_baud_needed(7, cfg.devices.rate_hz),
                                  segments={
        DeviceId(d): n for d, n in zip(SEGMENT_DIDS, SEGMENT_NAMES, strict=True)})
    return dataclasses.replace(cfg, devices=devices,
                               simulation=dataclasses.replace(cfg.simulation, scenario="walk"))


def record_inputs() -> None:
    """New recordings from the daemon on the simulated devices, and the default one's damaged XM bytes."""
    import asyncio

    from drivers.recording import RecordingReader
    from tracker.replay import XM_CHANNEL
    from tracker.service import Service

    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "regression.toml"
        # the embedded default, zenoh on a port of its own, without the live poses (replay makes them)
        cfg.write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:7453"]\n[recording]\ninclude_poses = false\n')
        subprocess.run([sys.executable, "-m", "tracker", "run", "--config", str(cfg), "--duration", "6",
                        "--record", str(Path(tmp) / "rec")], check=True, capture_output=True)
        (made,) = (Path(tmp) / "rec").glob("*.mcap")
        RECORDING.write_bytes(made.read_bytes())
        svc = Service(_walk7_config(Path(tmp)), record_path=recording_path("walk7-4s"), duration_s=4.0)
        if asyncio.run(svc.run()) != 0:
            raise RuntimeError("the seven-MTx daemon did not run cleanly")
    xm = b"".join(data for _, _, data in RecordingReader(RECORDING).messages(XM_CHANNEL))
    DAMAGED.write_bytes(damage(xm))


def write_expected() -> None:
    for name, method in CASES:
        with expected_poses_path(name, method).open("w", newline="") as f:
            rows = sampled(replay_rows(name, method), RECORDINGS[name][1])
            csv.writer(f, lineterminator="\n").writerows(rows)
    DECODE_EXPECTED.write_text(json.dumps(decode_digest(decode_lines(DAMAGED)), indent=1) + "\n")


if __name__ == "__main__":
    if "--inputs" in sys.argv[1:]:
        record_inputs()
    write_expected()
    print(f"regenerated the expected output in {HERE}; read `git diff --stat {HERE}` before committing")
