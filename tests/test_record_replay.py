"""Recording and replay: the live recorder (rotation, flushing, a full disk), a live run through an XM
disconnect replayed bit for bit, and ``tracker record`` (devices without tracking) replayed."""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from faults_support import started, stop, wait_for

from drivers.recording import RecordingReader, RecordingWriter
from tracker.bench.daemon import free_port
from tracker.config import load_config
from tracker.payloads import encode_pose_json
from tracker.pose import PoseFlags
from tracker.recorder import LiveRecorder, part_path
from tracker.replay import pipeline_for_recording, replay_recording
from tracker.service import Service, build_pipeline

DEV_FULL = Path("/dev/full")


def _chunks(n: int, size: int, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size, dtype=np.uint8).tobytes() for _ in range(n)]


# ---------------------------------------------------------------------------------------------------
# the recorder
# ---------------------------------------------------------------------------------------------------
def test_rotation_by_size_keeps_every_chunk_in_order_across_parts(tmp_path):
    chunks = _chunks(60, 2000)  # random bytes: they do not compress, so the parts really fill
    r = LiveRecorder(
        tmp_path / "run.mcap",
        {"dids": [1, 2]},
        rotate_bytes=20_000,
        attachments={"config.toml": b"[zenoh]\n"},
    )
    r.add_metadata("devices", {"xm_did": "00500321"})
    for i, c in enumerate(chunks):
        r.write_bytes("xbus_master" if i % 3 else "coil_host", 1_000_000 * i, c)
        if i % 5 == 4:
            r.tick()
    r.close()
    assert len(r.paths) >= 4 and r.paths[1] == part_path(tmp_path / "run.mcap", 2)
    got = []
    for k, p in enumerate(r.paths, start=1):
        rd = RecordingReader(p)
        assert not rd.truncated
        assert rd.metadata["part"] == str(k) and rd.metadata["time_base"] == "host_monotonic"
        assert (
            (rd.metadata.get("previous") == r.paths[k - 2].name) if k > 1 else ("previous" not in rd.metadata)
        )
        assert rd.metadata_records["devices"]["xm_did"] == "00500321"  # repeated in every part
        assert rd.attachments["config.toml"] == b"[zenoh]\n"
        assert p.stat().st_size < 20_000 + 2 * 2000 + 8192  # rotated at the first flush past the size
        got += [d for _, _, d in rd]
    assert got == chunks
    assert r.status == "closed" and r.error is None


def test_tick_flushes_so_a_crash_loses_at_most_the_last_second(tmp_path):
    r = LiveRecorder(tmp_path / "x.mcap", {}, rotate_bytes=10**9)
    chunks = _chunks(30, 100, seed=3)
    for i, c in enumerate(chunks[:20]):
        r.write_bytes("xbus_master", 10_000_000 * i, c)  # 0.2 s of log time: no chunk closed by time
    r.tick()
    for i, c in enumerate(chunks[20:]):
        r.write_bytes("xbus_master", 300_000_000 + i, c)
    # the process dies here (no close): the file on disk holds everything up to the last tick
    crashed = tmp_path / "crashed.mcap"
    shutil.copy(r.path, crashed)
    rd = RecordingReader(crashed)
    assert [d for _, _, d in rd] == chunks[:20]
    r.close()
    assert [d for _, _, d in RecordingReader(r.path)] == chunks


@pytest.mark.skipif(not DEV_FULL.exists(), reason="needs /dev/full")
def test_full_disk_at_start_gives_a_clear_status_and_no_exception():
    r = LiveRecorder(DEV_FULL, {"a": 1}, writer_factory=lambda p, m: RecordingWriter(DEV_FULL, m))
    assert not r.active
    assert r.status.startswith("stopped: disk full writing /dev/full")
    r.write_bytes("xbus_master", 1, b"abc")  # a no-op now, never an exception
    r.tick()
    r.close()


@pytest.mark.skipif(not DEV_FULL.exists(), reason="needs /dev/full")
def test_disk_filling_up_mid_recording_stops_it_and_keeps_what_was_written(tmp_path):
    def factory(path, meta):  # part 2 lands on a full disk
        return RecordingWriter(DEV_FULL if meta["part"] == 2 else path, meta)

    chunks = _chunks(40, 2000, seed=5)
    r = LiveRecorder(tmp_path / "run.mcap", {}, rotate_bytes=30_000, writer_factory=factory)
    for i, c in enumerate(chunks):
        r.write_bytes("xbus_master", i, c)
        r.tick()
    assert not r.active and "disk full" in r.status and r.part == 2
    r.close()
    first = RecordingReader(r.paths[0])
    n = len(first)
    assert 10 <= n < 40 and [d for _, _, d in first] == chunks[:n]


# ---------------------------------------------------------------------------------------------------
# the service: live and replay
# ---------------------------------------------------------------------------------------------------
def _sim_config(tmp_path: Path, **extra: str) -> object:
    text = f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
    for section, body in extra.items():
        text += f"[{section}]\n{body}\n"
    f = tmp_path / "sim.toml"
    f.write_text(text)
    return load_config(f)


def test_live_run_through_an_xm_disconnect_replays_bit_for_bit(tmp_path):
    """The XM link is lost for 0.4 s mid-run: the daemon reopens it, re-runs the start-up, re-arms the
    coils and carries on; poses after the outage are flagged GAP; replaying the recording gives every
    live pose bit for bit (host times included: they are the recorded log times)."""
    cfg = _sim_config(tmp_path)
    live = []
    svc = Service(cfg, record_path=tmp_path / "live.mcap", on_pose=live.append)

    async def main():
        # stopped on what happened, not after a fixed wall time (a busy machine starts up slowly)
        task = await started(svc, 30)
        await wait_for(lambda: svc.counters.poses >= 200 or task.done(), 30, "200 poses")
        svc.rig.xm.disconnect(reconnect_after_s=0.4)
        await wait_for(lambda: svc.devices["xm"].state != "streaming" or task.done(), 10, "the XM lost")
        await wait_for(lambda: svc.devices["xm"].state == "streaming" or task.done(), 30, "the XM back")
        back = svc.counters.poses
        await wait_for(lambda: svc.counters.poses > back + 300 or task.done(), 30, "300 poses after")
        return await stop(svc, task)

    assert asyncio.run(main()) == 0
    assert svc.devices["xm"].reconnects >= 1
    idx = np.array([p.index for p in live])
    jump = np.flatnonzero(np.diff(idx) > 1)
    assert jump.size == 1  # one outage, then the index runs on (no restart at 0)
    after = live[jump[0] + 1]
    assert after.flags & PoseFlags.GAP
    assert idx[-1] - idx[jump[0] + 1] > 200  # streaming again for seconds after the outage
    replayed = list(replay_recording(tmp_path / "live.mcap", pipeline=build_pipeline(cfg, svc.options)))
    assert len(replayed) == len(live)
    for a, b in zip(live, replayed, strict=True):
        assert encode_pose_json(a) == encode_pose_json(b)


@pytest.mark.skipif(not DEV_FULL.exists(), reason="needs /dev/full")
def test_a_recording_that_cannot_be_written_does_not_stop_the_tracking(tmp_path):
    cfg = _sim_config(tmp_path)
    live = []
    svc = Service(cfg, record_path=DEV_FULL, on_pose=live.append)

    async def main():
        task = await started(svc, 30)
        await wait_for(lambda: len(live) > 200 or task.done(), 30, "200 poses")
        return await stop(svc, task)

    assert asyncio.run(main()) == 0
    assert len(live) > 200
    assert svc.status().recording.startswith("stopped: disk full")


def test_tracker_record_then_replay(tmp_path):
    out = tmp_path / "rec.mcap"
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text('[logging]\nformat = "json"\n[simulation]\nseed = 3\n')
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "tracker",
            "record",
            "--out",
            str(out),
            "--config",
            str(cfg_file),
            "--duration",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    rd = RecordingReader(out)
    assert not rd.truncated
    assert {"xbus_master", "xbus_host", "coil_board", "coil_host"} <= set(rd.channels)
    assert "poses" not in rd.channels  # recording without tracking
    assert json.loads(rd.metadata["config"])["simulation"]["seed"] == 3
    cfg = load_config(cfg_file)
    first = list(replay_recording(out, pipeline=build_pipeline(cfg, Service(cfg).options)))
    second = list(replay_recording(out, pipeline=build_pipeline(cfg, Service(cfg).options)))
    assert len(first) > 150
    assert [encode_pose_json(a) for a in first] == [encode_pose_json(b) for b in second]
    # the lead's replay helper finds the pipeline's devices in the recording's metadata
    pl = pipeline_for_recording(rd)
    assert pl.source_did == 0x00300100 and pl.segment_names == {0x00300101: "upper_arm"}



def test_replay_of_a_cut_recording_says_where_it_ends_and_of_a_raw_capture_what_it_is(tmp_path, capsys):
    """A recording cut short (a crash, a copy interrupted) replays up to the cut and says so, even
    with --quiet; a file that is no recording (a raw Xbus capture) is refused with what it starts with."""
    from regression_support import DAMAGED, RECORDING

    from tracker.cli import main as cli_main

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(RECORDING.read_bytes()[:30_000])
    assert cli_main(["replay", str(cut), "--quiet"]) == 0
    out, err = capsys.readouterr()
    poses = [json.loads(line) for line in out.splitlines()]
    assert poses and poses[-1]["index"] > poses[0]["index"]
    assert f"tracker replay: {cut} ends early after " in err and "claims" in err
    assert cli_main(["replay", str(DAMAGED)]) == 2
    err = capsys.readouterr().err
    assert "not a recording that can be read" in err and "not an MCAP file: starts with" in err



def test_a_later_part_of_a_daemon_recording_replays_alone(tmp_path, capsys):
    """The daemon begins every later part with its decoders' state: the parts replayed in order give
    the live poses bit for bit (the state is not taken over by a decoder that knows it), and a later
    part alone replays too (refused until 2026-12-24: it continued byte streams whose Configuration
    and ARM were in part 1), on the live sample indices, its fresh filter within 1 cm by the end."""
    from faults_support import sim_config

    from tracker.cli import main as cli_main

    svc = Service(sim_config(tmp_path), record_dir=tmp_path / "rec")

    async def main():
        task = await started(svc)
        r = svc.recorder
        r.rotate_bytes = 400_000  # the configuration's least is 1 MB: minutes of this rig
        await wait_for(lambda: len(r.paths) >= 2, 60, "a second part")
        await asyncio.sleep(4.0)  # part 2: enough for its fresh filter to converge
        await stop(svc, task)
        return r

    r = asyncio.run(main())
    parts = [str(p) for p in r.paths]
    live = {}
    for part in parts:
        for _, doc in RecordingReader(part).json("poses"):
            live[(doc["segment"], doc["index"])] = doc["position_m"]

    def replayed(*paths) -> list[dict]:
        out = tmp_path / "out.jsonl"
        assert cli_main(["replay", *paths, "--out", str(out), "--quiet"]) == 0, capsys.readouterr().err
        return [json.loads(line) for line in out.read_text().splitlines()]

    whole = replayed(*parts)
    assert len(whole) == len(live) > 300
    assert all(live[(d["segment"], d["index"])] == d["position_m"] for d in whole)
    alone = replayed(parts[1])
    assert len(alone) > 100 and {(d["segment"], d["index"]) for d in alone} <= set(live)
    gap_m = [np.linalg.norm(np.subtract(d["position_m"], live[(d["segment"], d["index"])])) for d in alone]
    assert np.median(gap_m[-120:]) < 0.02  # its last second: a fresh filter, converging onto the live one
    # as OpenSim's table too: its bus (from the decoder state it begins with) has the segment's column
    sto = tmp_path / "alone.sto"
    assert cli_main(["replay", parts[1], "--out", str(sto), "--quiet"]) == 0
    lines = sto.read_text().splitlines()
    assert lines[lines.index("endheader") + 1] == f"time\tsource\t{alone[0]['segment']}"
    assert len(lines) - lines.index("endheader") - 2 == len(alone)


def test_a_rotated_recording_replays_from_its_parts_in_order(tmp_path, capsys):
    """tracker replay PART1 PART2 ...: one decoder and one pipeline through the parts, the poses of the
    whole recording; a later part alone (no Configuration frame: 0 poses until 2026-12-24, exit 0) or
    parts out of order are refused with what to do (a part the daemon wrote starts with the decoders'
    state and replays alone: the next test), and so is --out naming the recording itself (it
    was truncated to 0 bytes)."""
    from regression_support import RECORDING

    from drivers.recording import RecordingReader
    from tracker.cli import main as cli_main

    whole = RecordingReader(RECORDING)
    meta = {k: v for k, v in whole.metadata.items() if k not in ("part", "time_base")}
    rec = LiveRecorder(tmp_path / "run.mcap", meta, rotate_bytes=25_000, include_poses=False,
                       attachments=whole.attachments)
    for name, values in whole.metadata_records.items():
        if name != "recording":
            rec.add_metadata(name, values)
    for i, (channel, t_ns, data) in enumerate(whole.messages()):
        rec.write_bytes(channel, t_ns, data)
        if i % 200 == 199:
            rec.tick()
    rec.close()
    parts = [str(p) for p in rec.paths]
    assert len(parts) >= 3
    assert cli_main(["replay", str(RECORDING), "--quiet"]) == 0
    expected = capsys.readouterr().out
    assert cli_main(["replay", *parts, "--quiet"]) == 0
    assert capsys.readouterr().out == expected and expected.count("\n") > 500
    assert cli_main(["replay", parts[1], "--quiet"]) == 2
    assert "part 2 of a rotated recording" in capsys.readouterr().err
    assert cli_main(["replay", parts[0], parts[2], "--quiet"]) == 2
    assert "does not continue run.mcap" in capsys.readouterr().err
    size = Path(parts[0]).stat().st_size
    assert cli_main(["replay", parts[0], "--out", parts[0]]) == 2
    assert "the recording being replayed" in capsys.readouterr().err and Path(parts[0]).stat().st_size == size
    assert cli_main(["replay", parts[0], "--out", str(tmp_path)]) == 2
    assert "a directory" in capsys.readouterr().err
    assert cli_main(["replay", parts[0], "--out", str(tmp_path / "no" / "x.csv")]) == 2
    assert f"--out: directory {tmp_path / 'no'} does not exist" in capsys.readouterr().err
    assert cli_main(["replay", parts[0], "--out", "/proc/x.jsonl", "--quiet"]) == 2
    assert "--out: /proc/x.jsonl cannot be written" in capsys.readouterr().err
