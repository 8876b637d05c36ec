"""Recording faults: the disk fills up under the running daemon (a real, tiny tmpfs), the daemon is
killed with SIGKILL while recording (a real ``tracker run`` process), and reading a long recording
in bounded memory."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import time
import tracemalloc

import numpy as np
import pytest
from faults_support import Timed, sim_config, started, stop, wait_for

from drivers.recording import RecordingReader, RecordingWriter
from firmware_protocol.xbus import MID, FrameDecoder
from tracker.bench.daemon import free_port
from tracker.service import Service


def _xm_counters(reader: RecordingReader) -> list[int]:
    d = FrameDecoder()
    return [int.from_bytes(f.data[0:2], "big") for _, _, b in reader.messages("xbus_master")
            for f in d.feed(b) if f.mid == MID.MTDATA]


@pytest.fixture
def tiny_disk(tmp_path):
    """A 160 KiB tmpfs (needs CAP_SYS_ADMIN: root in a container; skipped elsewhere)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(mnt)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_disk_filling_up_stops_the_recording_with_a_status_tracking_goes_on(tiny_disk, tmp_path):
    out = Timed()
    svc = Service(sim_config(tmp_path), on_pose=out, record_dir=tiny_disk)

    async def main():
        task = await started(svc)
        await wait_for(lambda: svc.recorder is not None and svc.recorder.error is not None, 40, "a full disk")
        t_full = time.monotonic()
        st = svc.status()
        n_full = len(out.poses)
        await wait_for(lambda: len(out.poses) > n_full + 150, 15, "poses after the disk filled")  # ~1.3 s
        return await stop(svc, task), st, t_full

    rc, st, t_full = asyncio.run(main())
    assert rc == 0
    assert st.recording.startswith("stopped: disk full"), st.recording
    # and it stays so after the stop (tracker record's exit status 1 reads it; it said "closed at
    # stop" before, and tracker record exited 0)
    assert svc.status().recording.startswith("stopped: disk full")
    assert "disk full" in svc.recording_error
    assert st.state == "streaming" and st.counters["pipeline_errors"] == 0
    after = [p for p, t in zip(out.poses, out.times, strict=True) if t > t_full]
    assert len(after) > 120  # tracking went on
    [path] = list(tiny_disk.glob("*.mcap"))
    r = RecordingReader(path)
    assert r.truncated  # no summary: the writer stopped at the error
    counters = _xm_counters(r)
    assert len(counters) > 120
    # readable to its last complete record, with nothing missing before it
    assert np.all(np.diff(counters) == 1)
    assert "devices" in r.metadata_records and r.metadata["time_base"] == "host_monotonic"



def test_a_reload_after_the_disk_filled_starts_a_new_recording(tiny_disk, tmp_path):
    """The operator frees the disk and reloads (SIGHUP): a recording that stopped on a write error is
    started anew (before 2026-12-24 a reload with the same [recording] section left it stopped)."""
    cfg = sim_config(tmp_path, text=f'[recording]\nenabled = true\ndirectory = "{tiny_disk}"\n')
    svc = Service(cfg, config_path=tmp_path / "faults.toml")

    async def main():
        task = await started(svc)
        await wait_for(lambda: svc.recorder is not None and svc.recorder.error is not None, 40, "a full disk")
        [full] = list(tiny_disk.glob("*.mcap"))
        full.unlink()  # the operator makes room
        await svc.reload()
        r = svc.recorder
        await wait_for(lambda: r is not None and r.messages > 200, 15, "the new recording filling")
        st = svc.status()
        return await stop(svc, task), r, st

    rc, r, st = asyncio.run(main())
    assert rc == 0 and r.error is None and r.active is False  # closed at the stop, not by an error
    assert st.recording == str(r.path) or str(r.path) in st.recording, st.recording
    [path] = list(tiny_disk.glob("*.mcap"))
    assert path == r.path and len(RecordingReader(path)) > 200


def test_kill_9_while_recording_loses_at_most_the_last_second(tmp_path):
    cfg = tmp_path / "k.toml"
    cfg.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n[logging]\nformat = "json"\n')
    rec = tmp_path / "rec"
    p = subprocess.Popen([sys.executable, "-m", "tracker", "run", "--config", str(cfg), "--record", str(rec)],
                         stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        n = 0
        while time.monotonic() < deadline and n < 360:  # 3 s of MTData on disk
            time.sleep(0.2)
            files = list(rec.glob("*.mcap"))
            if files:
                with contextlib.suppress(OSError):
                    n = len(list(RecordingReader(files[0]).messages("xbus_master")))
        assert n >= 360, "the daemon did not record"
        time.sleep(0.7)  # somewhere inside a flush interval
        t_kill = time.monotonic_ns()
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    [path] = list(rec.glob("*.mcap"))
    r = RecordingReader(path)
    last = max(t for _, t, _ in r.messages("xbus_master"))
    lost_s = (t_kill - last) / 1e9
    assert 0 < lost_s <= 1.0, lost_s
    assert np.all(np.diff(_xm_counters(r)) == 1)


def test_reading_a_long_recording_needs_no_more_memory_than_a_chunk(tmp_path):
    path = tmp_path / "long.mcap"
    rng = np.random.default_rng(0)
    n = 6000  # 24 MB of messages
    with RecordingWriter(path, {"kind": "test"}) as w:
        for k in range(n):
            block = rng.integers(0, 256, 4000, dtype=np.uint8).tobytes()  # incompressible
            w.write_bytes("xbus_master", k * 1_000_000, block + k.to_bytes(4, "big"))
    assert path.stat().st_size > 20e6
    tracemalloc.start()
    try:
        r = RecordingReader(path)
        count = 0
        for _, t, d in r.messages("xbus_master"):
            assert int.from_bytes(d[-4:], "big") == count and t == count * 1_000_000
            count += 1
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert count == n == len(r) and not r.truncated
    assert peak < 4e6, peak  # a few chunks at most, not the 24 MB file
