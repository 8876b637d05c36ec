"""The recording container (drivers/recording.py) and `tracker simulate`: written, read back record by
record, the XM and coil bytes decode to what the simulation produced; a truncated file still reads."""

import json
import tomllib

import numpy as np
import pytest

from drivers import recording as R
from drivers.recording import RecordingReader, RecordingWriter
from firmware_protocol import coil as C
from firmware_protocol.xbus import MID, FrameDecoder
from firmware_protocol.xbus_messages import XMLayout, parse_configuration
from tracker.cli import main as cli
from tracker.simulation.generate import generate
from tracker.simulation.scenario import load_scenario, parse_scenario

SHORT = """
[scenario]
name = "short"
duration = 3.0
[units]
length = "m"
angle = "deg"
time = "s"
euler = "ZYX"
[pulses]
start_s = 0.5
[[body]]
name = "pelvis"
parent = "world"
position = [0, 0, 1.0]
periodic = [{ quantity = "orientation", axis = 0, amplitude = 10, frequency_hz = 0.5 }]
[[body]]
name = "arm"
parent = "pelvis"
position = [0.1, -0.2, 0.3]
keyframes = [{ t = 0, orientation = [0, 0, 0] }, { t = 2.5, orientation = [0, -30, 20] }]
[source]
body = "pelvis"
[[sensor]]
name = "arm"
body = "arm"
position = [0, 0, -0.2]
[[disturbance]]
kind = "coil_failure"
coil = "Y"
start = 1.5
[[disturbance]]
kind = "dropout"
sensor = "arm"
start = 2.0
end = 2.2
"""


def test_writer_reader_round_trip(tmp_path):
    path = tmp_path / "r.mcap"
    with RecordingWriter(path, {"device": "XM", "ids": [1, 2]}) as w:
        w.attach("config.toml", b"a = 1\n", "application/toml")
        for k in range(500):
            w.write_bytes("dev", k * 10_000_000, bytes([k % 256, 0xFA, 0x00]))
            if k % 10 == 0:
                w.write_json("info", k * 10_000_000, {"k": k, "x": float("nan"), "a": np.arange(3)})
    rec = RecordingReader(path)
    assert not rec.truncated
    assert rec.metadata["device"] == "XM" and rec.metadata_json("ids") == [1, 2]
    assert rec.attachments == {"config.toml": b"a = 1\n"}
    assert rec.channels == {"dev": R.RAW, "info": R.JSON}
    msgs = list(rec)
    assert len(msgs) == 550
    dev = list(rec.messages("dev"))
    assert [d for _, _, d in dev] == [bytes([k % 256, 0xFA, 0x00]) for k in range(500)]
    assert [t for _, t, _ in dev] == [k * 10_000_000 for k in range(500)]
    info = list(rec.json("info"))
    assert info[3] == (300_000_000, {"k": 30, "x": None, "a": [0, 1, 2]})


def test_truncated_recording_reads_up_to_the_last_complete_chunk(tmp_path):
    path = tmp_path / "r.mcap"
    w = RecordingWriter(path, {"x": "y"})
    n = 12 * 120  # 12 s of 120 Hz records
    for k in range(n):
        w.write_bytes("dev", round(k * 1e9 / 120), k.to_bytes(4, "little") * 10)
    # the process "crashes" here: never closed. Every full second is already in the file.
    w._file.flush()
    data = path.read_bytes()
    rec = RecordingReader(path)
    assert rec.truncated and rec.metadata["x"] == "y"
    got = [int.from_bytes(d[:4], "little") for _, _, d in rec]
    assert got == list(range(len(got)))
    assert len(got) >= n - 130  # at most about a second lost
    for cut in (len(data) // 3, len(data) - 1, 40, 9, 3):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        part = RecordingReader(tmp_path / "cut.mcap")
        assert part.truncated
        vals = [int.from_bytes(d[:4], "little") for _, _, d in part]
        assert vals == list(range(len(vals)))
    w.close()


def test_garbage_is_not_a_crash(tmp_path):
    p = tmp_path / "g.mcap"
    p.write_bytes(bytes(range(256)) * 4)
    rec = RecordingReader(p)
    assert rec.truncated and len(rec) == 0 and rec.error


def test_bad_writer_arguments(tmp_path):
    with pytest.raises(ValueError, match="compression 'bz2'"):
        RecordingWriter(tmp_path / "x.mcap", compression="bz2")
    with RecordingWriter(tmp_path / "y.mcap") as w:
        w.write_bytes("a", 0, b"1")
        with pytest.raises(ValueError, match="channel 'a' is raw, not json"):
            w.write_json("a", 1, {})
        with pytest.raises(ValueError, match="negative"):
            w.write_bytes("a", -5, b"")


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    scen = d / "short.toml"
    scen.write_text(SHORT)
    out = d / "short.mcap"
    assert (
        cli(["simulate", "--scenario", str(scen), "--seed", "4", "--profile", "datasheet", "--out", str(out)])
        == 0
    )
    res = generate(load_scenario(scen), seed=4, profile="datasheet", keep_internal=False)
    return RecordingReader(out), res


def test_simulate_recording_xm_bytes_decode_to_the_model_values(simulated):
    rec, res = simulated
    assert not rec.truncated
    assert rec.metadata["scenario"] == "short" and rec.metadata_json("seed") == 4
    assert rec.metadata["time_base"] == "sample_clock"
    assert "scenario.toml" in rec.attachments
    dec = FrameDecoder()
    frames = []
    for _, t, data in rec.messages(R.XM_CHANNEL):
        frames += [(t, f) for f in dec.feed(data)]
    assert frames[0][1].mid == MID.CONFIGURATION
    cfg = parse_configuration(frames[0][1].data)
    assert cfg.dids == res.dids and cfg.rate_hz == 120.0
    layout = XMLayout.from_configuration(cfg)
    mt = [(t, layout.parse(f.data)) for t, f in frames[1:]]
    assert len(mt) == len(res.index) == 360
    f32 = np.float32
    for k, (t, m) in enumerate(mt):
        assert t == round(k * 1e9 / 120) and m.counter == k
        for i, b in enumerate(m.blocks):
            for got, want in (
                (b.acc_mps2, res.acc_mps2[k, i]),
                (b.gyr_radps, res.gyr_radps[k, i]),
                (b.mag_norm, res.mag_norm[k, i]),
            ):
                np.testing.assert_array_equal(np.array(got, dtype=f32), want.astype(f32))
    # the dropout shows as NaN for the arm's MTx from 2.0 s to 2.2 s
    assert np.isnan(mt[250][1].blocks[1].acc_mps2[0]) and not np.isnan(mt[250][1].blocks[0].acc_mps2[0])
    assert not np.isnan(mt[265][1].blocks[1].acc_mps2[0])


def test_simulate_recording_truth_and_coil_board(simulated):
    rec, res = simulated
    truth = list(rec.json(R.TRUTH_CHANNEL))
    assert len(truth) == 360
    t, rec0 = truth[100]
    assert rec0["index"] == 100 and t == round(100 * 1e9 / 120)
    np.testing.assert_array_equal(
        rec0["sensors"]["arm"]["relative_position_m"], res.relative_position_m("arm")[100]
    )
    np.testing.assert_array_equal(rec0["source"]["quat_wxyz"], res.truth["source"].quat_wxyz[100])
    np.testing.assert_array_equal(rec0["mtx"]["arm"]["mag_norm"], res.mag_norm[100, 1])
    # coil board: host commands, then the board's replies and one start/end pair per pulse
    dec = C.FrameDecoder()
    host = [f.message for _, _, d in rec.messages(R.COIL_HOST_CHANNEL) for f in dec.feed(d)]
    assert [type(m) for m in host] == [C.Hello, C.Configure, C.Arm]
    assert host[2].start_index == res.schedule.start_index == 60
    dec = C.FrameDecoder()
    board = [(t, f.message) for _, t, d in rec.messages(R.COIL_CHANNEL) for f in dec.feed(d)]
    ended = [m for _, m in board if isinstance(m, C.PulseEnded)]
    assert len(ended) == len(res.pulses) > 0
    for m, p in zip(ended, res.pulses, strict=True):
        assert (m.coil, m.cycle, m.slot, m.start_count, m.end_count) == (
            p.coil,
            p.cycle,
            p.slot,
            p.start_index,
            p.end_index,
        )
    # coil Y fails from 1.5 s: zero current reported, one OPEN_COIL fault
    y_after = [m for m in ended if m.coil == 1 and m.start_count >= 180]
    assert y_after and all(m.current_ma == 0 for m in y_after)
    assert all(m.current_ma > 1400 for m in ended if m.coil != 1 or m.start_count < 180)
    faults = [m for _, m in board if isinstance(m, C.Fault)]
    assert [(f.kind, f.coil) for f in faults] == [(C.FaultKind.OPEN_COIL, 1)]
    # the pulses channel says the same in JSON
    pulses = [o for _, o in rec.json(R.PULSES_CHANNEL)]
    assert pulses[0]["kind"] == "schedule_armed" and len(pulses) == len(res.pulses) + 1
    # and the physics: no current in Y after 1.5 s; the same run without the failure differs only there
    assert np.all(res.currents_a[180:, 1] == 0) and res.currents_a[:180, 1].max() == 1.5
    text = SHORT.replace(
        'kind = "coil_failure"\ncoil = "Y"\nstart = 1.5\n',
        'kind = "magnet"\ncenter = [9, 9, 9]\nmoment_Am2 = [0, 0, 0]\n',
    )
    ok = generate(
        parse_scenario(tomllib.loads(text), "ok.toml"), seed=4, profile="datasheet", keep_internal=False
    )
    assert np.array_equal(ok.mag_norm[:180], res.mag_norm[:180])
    diff = np.abs(ok.mag_norm[:, 1] - res.mag_norm[:, 1]).max(axis=1)
    y_on = [k for m in y_after for k in range(m.start_count + 3, m.end_count)]
    assert np.all(diff[y_on] > 0.01)  # about 1 uT at 35 cm; the noise is 50 nT
    assert json.loads(rec.metadata["sensors"]) == ["arm"]


def test_simulate_command_errors(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(SHORT.replace('time = "s"', 'time = "fortnight"'))
    assert cli(["simulate", "--scenario", str(bad), "--out", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: units.time: unknown unit 'fortnight'" in err
    assert cli(["simulate", "--scenario", "no_such_scenario", "--out", str(tmp_path / "x.mcap")]) == 2
    assert cli(["simulate", "--list"]) == 0
    assert "thigh_walking" in capsys.readouterr().out
