"""End to end: ``tracker run`` on the embedded default (simulated XM and coil board on ptys) in a
subprocess, recording; a zenoh subscriber in a third process (listening; the daemon connects to it,
on free ports, never 7447). One run serves every test here: poses at 120 Hz per segment with the
documented schema, values against the simulation's truth, status and config queryables, liveliness,
SIGTERM ending it cleanly within 2 s, and the replay of its recording giving the received poses bit
for bit."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.recording import RecordingReader
from firmware_protocol import coil as P
from firmware_protocol.xbus import MID, FrameDecoder
from tracker.bench.daemon import free_port, start_subscriber
from tracker.config import load_config
from tracker.payloads import FRAME, JSON_VERSION, decode_pose_json, decode_status, encode_pose_json
from tracker.replay import replay_recording
from tracker.service import build_pipeline, pipeline_options
from tracker.simrig import SimRig, rig_profile, rig_scenario, rig_truth

N_POSE_SAMPLES = 700  # the subscriber's pose samples (segment + source keys): ~3 s of streaming
POSE_KEYS = {
    "v",
    "type",
    "frame",
    "segment",
    "index",
    "time_s",
    "position_m",
    "position_source_m",
    "velocity_mps",
    "quat_global_sensor",
    "quat_global_source",
    "covariance",
    "since_magnetic_s",
    "innovation_nis",
    "flags",
    "flag_names",
    "host_time_ns",
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return _run_daemon(tmp_path_factory.mktemp("e2e"), "", N_POSE_SAMPLES)


@pytest.fixture(scope="module")
def smoothed_run(tmp_path_factory):
    # ~5 s of streaming: the smoothed stream starts ~0.9 s behind the causal one
    return _run_daemon(tmp_path_factory.mktemp("e2e-smoothed"), "[tracking]\nsmoothed_lag_s = 0.3\n", 1800)


def _run_daemon(tmp, extra_config: str, n_pose_samples: int) -> dict:
    port_d, port_s = free_port(), free_port()
    cfg_file = tmp / "test.toml"
    # everything else is the embedded default (simulated devices); zenoh on free ports only
    cfg_file.write_text(
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port_d}"]\nconnect = ["tcp/127.0.0.1:{port_s}"]\n'
        '[logging]\nformat = "json"\n' + extra_config
    )
    out = tmp / "sub.json"
    sub = start_subscriber(f"tcp/127.0.0.1:{port_s}", out, n_pose_samples, 40.0)
    rec_dir = tmp / "rec"
    daemon = subprocess.Popen(
        [sys.executable, "-m", "tracker", "run", "--config", str(cfg_file), "--record", str(rec_dir)],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = sub.stdout.readline().strip()
        assert line == "collected", (
            f"subscriber: {line}; daemon: {daemon.stderr.read()[-3000:] if daemon.poll() is not None else ''}"
        )
        t0 = time.monotonic()
        daemon.send_signal(signal.SIGTERM)
        rc = daemon.wait(timeout=10)
        stop_s = time.monotonic() - t0
    finally:
        if daemon.poll() is None:
            daemon.kill()
        sub.wait(timeout=20)
    logs = [json.loads(x) for x in daemon.stderr.read().splitlines() if x.startswith("{")]
    data = json.loads(out.read_text())
    return {
        "rc": rc,
        "stop_s": stop_s,
        "logs": logs,
        "data": data,
        "cfg": load_config(cfg_file),
        "recordings": sorted(rec_dir.glob("*.mcap")),
    }


def _poses(run, segment=None):
    out = []
    for key, t_ns, payload, enc in run["data"]["poses"]:
        d = json.loads(payload)
        if segment is None or d["segment"] == segment:
            out.append((key, t_ns, d, enc, payload))
    return out


def test_sigterm_stops_cleanly_within_2_s(run):
    assert run["rc"] == 0, run["logs"][-5:]
    assert run["stop_s"] < 2.0, run["stop_s"]
    events = [(e.get("event"), e.get("device"), e.get("state")) for e in run["logs"]]
    assert ("device state", "coil", "stopped") in events and ("device state", "xm", "stopped") in events
    assert events[-1][0] == "stopped"
    assert not [e for e in run["logs"] if e.get("level") == "error"]
    # the daemon's liveliness token went away (the subscriber saw its delete)
    kinds = [(k, kind) for k, kind, _ in run["data"]["tokens"]]
    assert ("wearable/demo/alive", "put") in kinds and ("wearable/demo/alive", "delete") in kinds
    # and said so first: the last status is "stopping", published before its token went (the status
    # loop's last one said "streaming" until 2026-12-24)
    gone = max(t for k, kind, t in run["data"]["tokens"] if k == "wearable/demo/alive" and kind == "delete")
    t_last, last = run["data"]["statuses"][-1]
    assert decode_status(last.encode()).state == "stopping" and t_last <= gone


def test_the_daemon_takes_its_start_up_heap_out_of_the_garbage_collectors_scans(run):
    """Service._freeze_heap, from `tracker run`: after start-up and again 2 s into streaming (a full
    collection over the ~95,000 objects of the modules was a 40-55 ms stop of the data path)."""
    frozen = [(e["stage"], e["objects"]) for e in run["logs"] if e.get("event") == "heap frozen"]
    assert [stage for stage, _ in frozen] == ["start-up", "streaming"], frozen
    assert 10_000 < frozen[0][1] <= frozen[1][1], frozen


def test_coils_off_and_xm_to_config_are_the_last_commands(run):
    [path] = run["recordings"]
    r = RecordingReader(path)
    assert not r.truncated  # closed cleanly: the summary is there
    board = P.FrameDecoder()
    host_msgs = [f.message for _, _, d in r.messages("coil_host") for f in board.feed(d)]
    assert isinstance(host_msgs[-1], P.Stop)
    xd = FrameDecoder()
    xm_host = [f.mid for _, _, d in r.messages("xbus_host") for f in xd.feed(d)]
    assert xm_host[-1] == MID.GOTO_CONFIG


def test_poses_arrive_at_120_hz_per_segment_with_the_documented_schema(run):
    seg = _poses(run, "upper_arm")
    src = _poses(run, "source")
    assert len(seg) > 250 and len(src) > 250
    for key, _t, d, enc, _ in seg[:5] + src[:5]:
        assert set(d) == POSE_KEYS
        assert d["v"] == JSON_VERSION and d["type"] == "pose" and d["frame"] == FRAME
        assert enc.startswith("application/json")
        assert key == f"wearable/demo/{d['segment']}/pose"
        assert len(d["covariance"]) == 36 and len(d["quat_global_sensor"]) == 4
    idx = np.array([d["index"] for _, _, d, _, _ in seg])
    # one pose per XM sample, none lost or repeated: the sample clock runs at 120 Hz
    assert np.all(np.diff(idx) == 1)
    t = np.array([d["time_s"] for _, _, d, _, _ in seg])
    assert np.allclose(np.diff(t), 1 / 120.0)
    # and they came at that rate: the MTData arrival times the daemon stamped span n / 120 s
    host = np.array([d["host_time_ns"] for _, _, d, _, _ in seg]) / 1e9
    rate = (len(host) - 1) / (host[-1] - host[0])
    assert 100 < rate < 140
    # the source pose accompanies every sample, oriented as the segment pose says the source is
    src_by_index = {d["index"]: d for _, _, d, _, _ in src}
    for _, _, d, _, _ in seg[::50]:
        assert src_by_index[d["index"]]["quat_global_sensor"] == d["quat_global_source"]


def test_poses_match_the_simulated_truth_within_the_filter_accuracy(run):
    """At rest (the scenario's first 2 s) the fused pose is within centimetres and degrees of the truth.
    (The walking part is left to the evaluation: tracker/evaluation measures the filter there.)"""
    cfg = run["cfg"]
    scenario, profile = rig_scenario(cfg), rig_profile(cfg)
    sensor_of = {name: name for name in cfg.segment_names}
    cache: dict = {}
    pos_err, ori_err = [], []
    for _, _, d, _, _ in _poses(run, "upper_arm"):
        if d["index"] >= 240 or d["since_magnetic_s"] is None:
            continue
        truth = rig_truth(scenario, cfg.simulation.seed, profile, sensor_of, d["index"], cache)["upper_arm"]
        pos_err.append(np.linalg.norm(np.array(d["position_m"]) - truth.position_m))
        q = Rotation.from_quat(d["quat_global_sensor"], scalar_first=True)
        ori_err.append(
            np.degrees(
                (q * Rotation.from_quat(truth.quat_global_sensor, scalar_first=True).inv()).magnitude()
            )
        )
    assert len(pos_err) > 60
    assert np.sqrt(np.mean(np.square(pos_err))) < 0.03
    assert np.sqrt(np.mean(np.square(ori_err))) < 5.0
    assert 0.3 < np.linalg.norm(truth.position_m) < 0.6  # a real distance, not a trivial zero


def test_status_and_config_queryables_and_device_liveliness(run):
    q = run["data"]["queries"]
    st = decode_status(q["status"])
    assert st.subject == "demo" and st.state == "streaming"
    assert st.devices["xm"] == "streaming" and st.devices["coil"] == "armed"
    assert st.devices["mtx-00300100"] == "streaming" and st.devices["mtx-00300101"] == "streaming"
    assert st.rates_hz["mtdata"] > 100 and st.counters["checksum_failures"] == 0
    assert st.battery_v is not None and 3.0 < st.battery_v < 4.5
    assert st.recording and st.recording.endswith(".mcap")
    assert len(run["data"]["statuses"]) >= 2  # published at 1 Hz too
    cfg = json.loads(q["config"])
    assert cfg["devices"]["source_did"] == "00300100" and cfg["zenoh"]["subject"] == "demo"
    # the liveliness get's answer; on a loaded machine it has come back empty (the get timed out, or
    # the daemon was ending): then the tokens the liveliness subscriber saw declared (history=True)
    alive = set(run["data"]["alive"]) or {key for key, kind, _ in run["data"]["tokens"] if kind == "put"}
    assert {
        "wearable/demo/alive",
        "wearable/demo/devices/xm",
        "wearable/demo/devices/coil",
        "wearable/demo/devices/mtx-00300101",
    } <= alive


def test_replay_of_the_recording_gives_the_received_poses_bit_for_bit(run):
    [path] = run["recordings"]
    cfg = run["cfg"]
    rig = SimRig(cfg)  # not started: only for the options its scenario implies
    options = pipeline_options(
        cfg, source_imu_offset_m=tuple(rig.scenario.source.imu_offset_m), hemisphere=rig.hemisphere()
    )
    replayed = {
        (p.segment, p.index): p for p in replay_recording(path, pipeline=build_pipeline(cfg, options))
    }
    received = _poses(run, "upper_arm")
    assert received
    for _, _, d, _, payload in received:
        p = replayed[("upper_arm", d["index"])]
        assert encode_pose_json(p) == payload.encode()  # the same bytes as published
    # and the poses recorded in the file are the replayed ones, every one of them
    reader = RecordingReader(path)
    recorded = [decode_pose_json(data) for _, _, data in reader.messages("poses")]
    assert len(recorded) >= len(received)
    for rp in recorded:
        p = replayed[(rp.segment, rp.index)]
        assert np.array_equal(p.position_m, rp.position_m) and np.array_equal(p.covariance, rp.covariance)
        assert p.host_time_ns == rp.host_time_ns and p.flags == rp.flags
    meta = reader.metadata
    assert json.loads(meta["dids"]) == [0x00300100, 0x00300101] and meta["time_base"] == "host_monotonic"
    assert "devices" in reader.metadata_records and "config.toml" in reader.attachments


def test_the_smoothed_stream_is_the_recordings_smoothing_bit_for_bit(smoothed_run):
    """[tracking] smoothed_lag_s: the daemon also publishes <segment>/pose/smoothed, the RTS smoother
    run live (tracker.smoothing.SmoothedRun with its live window and horizon): each pose flagged
    SMOOTHED, about lag + 0.6 s behind the causal poses, and the same bytes as smoothing the
    daemon's recording offline with those settings."""
    from tracker.pose import PoseFlags
    from tracker.replay import INPUT_CHANNELS, pipeline_inputs
    from tracker.smoothing import LIVE_HORIZON_S, LIVE_WINDOW_S, SmoothedRun

    run = smoothed_run
    assert run["rc"] == 0
    smoothed = [(k, t, d, p) for k, t, d, _, p in _poses(run, "upper_arm") if k.endswith("/pose/smoothed")]
    causal = {d["index"]: t for k, t, d, _, _ in _poses(run, "upper_arm") if k.endswith("/upper_arm/pose")}
    assert len(smoothed) > 200
    assert all(d["flags"] & int(PoseFlags.SMOOTHED) for _, _, d, _ in smoothed)
    # arrival behind the causal pose of the same sample: horizon + lag (+ a chunk)
    late_s = [(t - causal[d["index"]]) / 1e9 for _, t, d, _ in smoothed if d["index"] in causal]
    assert late_s and 0.7 < float(np.median(late_s)) < 1.5, np.median(late_s)
    [path] = run["recordings"]
    cfg = run["cfg"]
    rig = SimRig(cfg)
    options = pipeline_options(
        cfg, source_imu_offset_m=tuple(rig.scenario.source.imu_offset_m), hemisphere=rig.hemisphere()
    )
    offline = SmoothedRun(build_pipeline(cfg, options), window_s=LIVE_WINDOW_S,
                          lag_s=cfg.tracking.smoothed_lag_s, horizon_s=LIVE_HORIZON_S)
    reader = RecordingReader(path)
    by_index = {p.index: p for p in offline.run(pipeline_inputs(reader.messages(*INPUT_CHANNELS)))
                if p.segment == "upper_arm"}
    for _, _, d, payload in smoothed:
        assert encode_pose_json(by_index[d["index"]]) == payload.encode()
