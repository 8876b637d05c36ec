"""``tracker decode`` on captures of real conversations with the simulated Xbus Master."""

import asyncio
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.sim_xbus import SimFaults, SimulatedXbusMaster
from drivers.transport import Transport, open_transport
from drivers.xbus_master import XbusMaster
from firmware_protocol.xbus import MID, encode_frame
from firmware_protocol.xbus_messages import Configuration, DeviceConfig, build_configuration
from tracker.cli import main as cli_main
from tracker.commands.decode import decode_stream

DIDS = (0x00300C01, 0x00300C02, 0x00300C03)


def source(n):
    i = np.arange(3)[:, None]
    acc = np.array([0.1, -0.2, 9.81]) + 0.01 * n + i
    return acc, 0.1 * acc, 0.05 * acc


class Tee(Transport):
    """Records every byte the driver reads: a capture as a serial sniffer would take it."""

    def __init__(self, inner: Transport):
        self.inner = inner
        self.url = inner.url
        self.captured = bytearray()

    async def read(self, max_bytes=4096):
        data = await self.inner.read(max_bytes)
        self.captured += data
        return data

    async def write(self, data):
        await self.inner.write(data)

    async def close(self):
        await self.inner.close()


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """Start-up, 60 samples with garbage, then an unknown message answered by Error 4."""

    async def main():
        faults = SimFaults(garbage_every=10, seed=3)
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=60, faults=faults) as sim:
            tee = Tee(await open_transport(sim.url))
            xm = XbusMaster(tee)
            await xm.start()
            async for s in xm.samples():
                if s.index == 59:
                    break
            await xm.stop()
            await tee.write(encode_frame(0xFF, 0x60))
            while MID.ERROR.to_bytes(1, "big") + b"\x01\x04" not in tee.captured:
                await tee.read()
            await tee.close()
            return bytes(tee.captured), sim.stats.garbage_bytes

    data, garbage = asyncio.run(asyncio.wait_for(main(), 30))
    path = tmp_path_factory.mktemp("cap") / "xm.bin"
    path.write_bytes(data)
    return path, garbage


def _lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines()]


def test_decode_a_capture(capture, capsys):
    path, garbage = capture
    assert cli_main(["decode", str(path)]) == 0
    out = _lines(capsys.readouterr().out)
    frames, summary = out[:-1], out[-1]
    assert summary["summary"] is True and summary["frames"] == len(frames)
    assert summary["bytes_skipped"] == garbage and summary["checksum_failures"] >= 6
    names = [f["name"] for f in frames]
    assert names.count("Configuration") == 2 and names.count("MTData") == 60
    cfg = [f for f in frames if f["name"] == "Configuration"][-1]
    assert [d["did"] for d in cfg["fields"]["devices"]] == [f"0x{d:08X}" for d in DIDS]
    assert cfg["fields"]["rate_hz"] == 120.0
    assert cfg["fields"]["devices"][0]["fields"] == ["acc_mps2", "gyr_radps", "mag_norm"]
    mt = [f for f in frames if f["name"] == "MTData"]
    for k, f in enumerate(mt):
        assert f["bid"] == 0xFF and f["mid"] == 0x32 and f["length"] == 110 and len(f["payload"]) == 220
        assert f["fields"]["counter"] == k
        acc = np.array([d["acc_mps2"] for d in f["fields"]["devices"]])
        assert np.array_equal(acc, source(k)[0].astype(np.float32))
        assert f["fields"]["devices"][2]["did"] == f"0x{DIDS[2]:08X}"
    err = [f for f in frames if f["name"] == "Error"]
    assert err[-1]["fields"] == {"code": 4, "meaning": "message invalid or not implemented"}
    period = [f for f in frames if f["name"] == "SetPeriodAck"]
    assert len(period) == 1 and "fields" not in period[0]


def test_stdin_gives_the_same_as_the_file(capture):
    path, _ = capture
    a = subprocess.run([sys.executable, "-m", "tracker", "decode", str(path)], capture_output=True,
                       check=True)
    b = subprocess.run([sys.executable, "-m", "tracker", "decode", "-"], input=path.read_bytes(),
                       capture_output=True, check=True)
    assert a.stdout == b.stdout and a.stdout.count(b"\n") > 60


def test_mtdata_before_any_configuration_and_malformed_payloads(capsys, tmp_path):
    data = (encode_frame(0xFF, MID.MTDATA, bytes(38)) + encode_frame(0xFF, MID.CONFIGURATION, bytes(10))
            + encode_frame(0xFF, MID.ERROR, b"\x1a") + encode_frame(0xFF, MID.DEVICE_ID, bytes(3)))
    p = tmp_path / "x.bin"
    p.write_bytes(data)
    assert cli_main(["decode", str(p)]) == 0
    out = _lines(capsys.readouterr().out)
    assert out[0]["fields"]["note"].startswith("no Configuration seen")
    assert "at least 98" in out[1]["error"]
    assert out[2]["fields"]["code"] == 26 and "255 bytes" in out[2]["fields"]["meaning"]
    assert "DeviceID" in out[3]["error"]
    assert out[4]["frames"] == 4


def test_configuration_that_does_not_fit_its_outputs_is_reported():
    cfg = Configuration(1, 960, devices=(DeviceConfig(2, 10, 2, 0),))
    data = encode_frame(0xFF, MID.CONFIGURATION, build_configuration(cfg))
    data += encode_frame(0xFF, 0x32, bytes(12))

    class Out:
        text = ""

        def write(self, s):
            Out.text += s

    decode_stream([data], Out())
    lines = _lines(Out.text)
    assert "10-byte block" in lines[0]["fields"]["layout_error"]
    assert "no Configuration" in lines[1]["fields"]["note"]


@given(st.binary(max_size=400))
def test_random_bytes_never_crash_the_decoder_cli(data):
    class Sink:
        def write(self, s):
            json.loads(s)  # every line is valid JSON

    cfg = build_configuration(Configuration(1, 960, devices=(DeviceConfig(2, 36, 2, 0),)))
    decode_stream([encode_frame(0xFF, MID.CONFIGURATION, cfg), data], Sink())


def test_missing_file(capsys):
    assert cli_main(["decode", "/nonexistent/capture.bin"]) == 66
    assert "cannot open /nonexistent/capture.bin" in capsys.readouterr().err


def test_mcap_recording(capture, tmp_path, capsys):
    recording = pytest.importorskip("drivers.recording")
    path, _ = capture
    data = path.read_bytes()
    mcap = tmp_path / "run.mcap"
    with recording.RecordingWriter(mcap) as w:
        for i in range(0, len(data), 333):
            w.write_bytes("xm", i, data[i:i + 333])
        w.write_json("status", 0, {"x": 1})
    assert cli_main(["decode", str(path)]) == 0
    raw_out = capsys.readouterr().out
    assert cli_main(["decode", str(mcap)]) == 0
    assert capsys.readouterr().out == raw_out
    assert cli_main(["decode", str(mcap), "--channel", "nope"]) == 65
    assert "no raw channel 'nope'" in capsys.readouterr().err


def test_simulated_stream_from_the_command_line(capsys):
    assert cli_main(["decode", "--simulate", "0.5", "--mtx", "2", "--no-frames"]) == 0
    summary = _lines(capsys.readouterr().out)[-1]
    assert summary["messages"]["MTData"] == 60 and summary["messages"]["InitBusResults"] == 1
    assert summary["bytes_skipped"] == 0
    assert cli_main(["decode"]) == 65
    assert "no input" in capsys.readouterr().err


def test_bench_decode_part_writes_its_figures(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert cli_main(["bench", "--only", "decode", "--quick", "--json", str(out)]) == 0
    results = json.loads(out.read_text())
    figures = results["decode"]
    assert figures["mtx"] == 7 and figures["frame_bytes"] == 259
    assert figures["decode_MBps"] > 0 and figures["decode_frames_per_s"] > 0
    # the machine described, and its speed measured before and after the parts
    m = results["machine"]
    assert m["machine_cores"] >= 1 and m["machine_python"] and m["machine_numpy"]
    assert m["reference_ms_before"] > 0 and m["reference_ms_after"] > 0 and figures["reference_ms"] > 0
    table = capsys.readouterr().out
    assert "decode_MBps" in table and "reference_ms_before" in table
    assert cli_main(["bench", "--only", "nope"]) == 2


def test_bench_pipeline_split_sees_every_stage():
    """Each stage of the pipeline bench's split is entered on a real run of the default method (the
    predict stage once read 0.0: the pipeline had moved to predict_prechecked, which it did not
    time, and its cost went to "other")."""
    from tracker.bench.pipeline import measure_method, simulated_records
    from tracker.pipeline import DEFAULT_METHOD

    records, dids, names, hints = simulated_records()
    out = measure_method(DEFAULT_METHOD, records, dids, names, hints, repeats=1, publisher=None)
    for stage in ("orientation", "predict", "update", "demod", "pose", "other"):
        assert out[stage] > 0.0, (stage, out)
    assert out["predict"] > 0.03 * out["plain"]  # measured 22-25 of 200-260 us per sample


def test_bench_publish_part_puts_every_pose_to_a_subscriber_process(tmp_path):
    """The publish part's figures come from poses that really went out: the subscriber process got
    every one of them (spaced and burst), on the daemon's own publisher."""
    out = tmp_path / "bench.json"
    assert cli_main(["bench", "--only", "publish", "--quick", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())["publish"]
    assert figures["publish_poses_per_sample"] == 7  # six segments and the source
    assert figures["publish_sent"] == 2 * 120 * 7 and figures["publish_received"] == figures["publish_sent"]
    for key in ("publish_process_us_per_pose_spaced", "publish_main_thread_us_per_pose_spaced",
                "publish_process_us_per_pose_burst", "publish_cpu_percent_7mtx"):
        assert math.isfinite(figures[key]), key


def test_bench_daemon_run_times_every_pose_of_every_segment_from_the_pty_to_a_subscriber():
    """One short run of the daemon bench's measurement (a `tracker run` process, the rig's ptys, a
    subscriber process): poses of both segments arrive and are timed, split by the segment's place in
    the sample (the segments of a sample are computed one after the other)."""
    from tracker.bench.daemon import measure

    r = measure(n_segments=2, stream_s=3.0, warmup_s=1.0)
    # two segments, a quarter of a second's samples each at least: the stream's 3 s give ~2 s after the
    # warm-up, but on a loaded machine the daemon starts late (135 poses once, the suite beside
    # another evaluation), and this is a test of the timing, not of the speed
    assert r["poses"] > 2 * 30
    for key in ("p50", "p99", "max", "p50_first_segment", "p50_last_segment", "p99_first_segment",
                "p99_last_segment", "read_p50"):
        assert math.isfinite(r[key]) and r[key] > 0, key
    assert r["p50_first_segment"] != r["p50_last_segment"]  # two segments, timed apart
    assert 0 < r["cpu_percent"] and r["rss_mb"] > 10
