"""A simulated run as a recording: the bytes the devices would send, the ground truth, the metadata.

Channels (drivers/RECORDING_FORMAT.md): ``xbus_master`` (raw Xbus bytes: one Configuration message,
then one MTData message per sample, calibrated float32 acc/gyr/mag per MTx, no per-device counter),
``coil_host`` and ``coil_board`` (raw coil-protocol bytes, host -> board and board -> host: HELLO,
CONFIGURE, ARM; IDENTITY, ACKs, PULSE_STARTED / PULSE_ENDED per pulse, FAULT on an open coil),
``pulses`` (json: the schedule and every finished pulse, decoded) and ``truth`` (json per sample).
Log times are the sample clock in ns (sample k at round(k * 1e9 / rate)). The board's sync count
equals the XM sample index (ARM with ref_count = ref_index = 0).

The coil-board messages are built here from the schedule with the board's own conventions
(drivers/sim_coil.py): end_count = start_count + ceil(on_us * rate / 1e6); the mean current of a pulse
of length T rising with time constant tau is I (1 - tau / T (1 - exp(-T / tau))); an open coil carries
0 A and reports FAULT OPEN_COIL 5 ms after its first failed switch-on.
"""

from __future__ import annotations

from pathlib import Path

from drivers import recording as R
from drivers.recording import RecordingWriter
from drivers.samples import rise_mean_factor
from firmware_protocol import coil as C
from firmware_protocol.xbus import BID_MASTER, MID, encode_frame
from firmware_protocol.xbus_messages import (
    BlockLayout,
    Configuration,
    DeviceConfig,
    MTDataBlock,
    OutputMode,
    XMLayout,
    build_configuration,
    rate_to_period,
)
from tracker.simulation.generate import SimResult
from tracker.simulation.world import CoilFailure

XM_DID = 0x00500321
FRAME = "G: X magnetic north, Y west, Z up; quaternions (w, x, y, z) frame-to-G"
TRUTH_VERSION = 1


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def xm_configuration(res: SimResult) -> Configuration:
    layout = BlockLayout(int(OutputMode.CALIBRATED), 0)
    devices = tuple(DeviceConfig(did, layout.size, int(OutputMode.CALIBRATED), 0) for did in res.dids)
    return Configuration(master_did=XM_DID, period=rate_to_period(res.rate_hz), devices=devices)


def xm_frames(res: SimResult) -> list[tuple[int, bytes]]:
    """(log_time_ns, frame): the Configuration, then one MTData frame per sample (NaN where dropped out)."""
    cfg = xm_configuration(res)
    layout = XMLayout.from_configuration(cfg)
    out = [(0, encode_frame(BID_MASTER, MID.CONFIGURATION, build_configuration(cfg)))]
    acc, gyr, mag = res.acc_mps2.tolist(), res.gyr_radps.tolist(), res.mag_norm.tolist()
    for k, index in enumerate(res.index.tolist()):
        blocks = [
            MTDataBlock(acc_mps2=tuple(acc[k][i]), gyr_radps=tuple(gyr[k][i]), mag_norm=tuple(mag[k][i]))
            for i in range(len(res.dids))
        ]
        payload = layout.build(index & 0xFFFF, blocks)
        out.append((_ns(index / res.rate_hz), encode_frame(BID_MASTER, MID.MTDATA, payload)))
    return out


def coil_frames(res: SimResult) -> tuple[list[tuple[int, bytes]], list[tuple[int, bytes]]]:
    """(host -> board, board -> host) frames with their log times."""
    sc = res.scenario
    s = sc.schedule
    rate_mhz = round(s.rate_hz * 1000)
    pulse_us = round(s.pulse_s * 1e6)
    order = list(s.order) + [C.NO_COIL] * (3 - len(s.order))
    configure = C.Configure(
        rate_mhz=rate_mhz,
        pulse_us=pulse_us,
        slot_samples=s.slot_samples,
        period_samples=s.period_samples,
        n_pulses=len(s.order),
        order0=order[0],
        order1=order[1],
        order2=order[2],
        current0_ma=round(s.current_a[0] * 1000),
        current1_ma=round(s.current_a[1] * 1000),
        current2_ma=round(s.current_a[2] * 1000),
        sync_source=C.SyncSource.XM_SYNC,
        keepalive_ms=60_000,  # the recording holds no keep-alives: the longest allowed
        status_period_ms=0,
    )
    arm = C.Arm(start_index=res.schedule.start_index, ref_count=0, ref_index=0, n_cycles=0)
    host = [(0, C.encode_frame(C.Hello(), 0)), (0, C.encode_frame(configure, 1)), (0, C.encode_frame(arm, 2))]
    seq = 0

    def board_frame(msg: C.Message) -> bytes:
        nonlocal seq
        f = C.encode_frame(msg, seq)
        seq = (seq + 1) & 0xFFFF
        return f

    board = [
        (0, board_frame(C.Identity(ref_seq=0))),
        (0, board_frame(C.Ack(ref_seq=1, ref_type=C.MsgType.CONFIGURE))),
        (0, board_frame(C.Ack(ref_seq=2, ref_type=C.MsgType.ARM))),
    ]
    tau = sc.rise_tau_s
    T = pulse_us * 1e-6
    mean_factor = rise_mean_factor(T, tau)
    events = []
    reported: set[CoilFailure] = set()
    failures = [d for d in sc.disturbances if isinstance(d, CoilFailure)]
    for p in res.pulses:
        t_on = p.start_index / s.rate_hz
        events.append((_ns(t_on), C.PulseStarted(p.coil, p.slot, p.cycle, p.start_index)))
        t_rel = (p.start_index - res.index[0]) / s.rate_hz
        for f in failures:
            if f.coil == p.coil and f.start_s <= t_rel < f.end_s and f not in reported:
                reported.add(f)
                events.append((_ns(t_on + 0.005), C.Fault(C.FaultKind.OPEN_COIL, p.coil, p.start_index, 0)))
        end_count = p.start_index + (pulse_us * rate_mhz + 10**9 - 1) // 10**9
        mean_ma = round(p.current_a * mean_factor * 1000)
        events.append(
            (
                _ns(t_on + T),
                C.PulseEnded(p.coil, p.slot, p.cycle, p.start_index, end_count, pulse_us, mean_ma),
            )
        )
    events.sort(key=lambda e: e[0])  # stable: a pulse's start before its fault before its end
    board += [(t, board_frame(m)) for t, m in events]
    return host, board


def _frame_truth(ft, k: int) -> dict:
    return {
        "position_m": ft.position_m[k],
        "quat_wxyz": ft.quat_wxyz[k],
        "velocity_mps": ft.velocity_mps[k],
        "acceleration_mps2": ft.acceleration_mps2[k],
        "angular_rate_radps": ft.angular_rate_radps[k],
        "angular_rate_body_radps": ft.angular_rate_body_radps[k],
    }


def truth_records(res: SimResult) -> list[tuple[int, dict]]:
    """One JSON object per sample (fields in drivers/RECORDING_FORMAT.md)."""
    tr = res.truth
    src_rot = tr["source"].rotation
    rel = {s: res.relative_position_m(s) for s in res.sensor_names}
    rel_src = {s: res.relative_position_source_m(s) for s in res.sensor_names}
    rel_q = {s: (src_rot.inv() * tr[s].rotation).as_quat(scalar_first=True) for s in res.sensor_names}
    out = []
    for k, index in enumerate(res.index.tolist()):
        sensors = {}
        for s in res.sensor_names:
            d = _frame_truth(tr[s], k)
            d["relative_position_m"] = rel[s][k]
            d["relative_position_source_m"] = rel_src[s][k]
            d["relative_quat_wxyz"] = rel_q[s][k]
            sensors[s] = d
        mtx = {
            name: {
                "acc_mps2": res.acc_mps2[k, i],
                "gyr_radps": res.gyr_radps[k, i],
                "mag_norm": res.mag_norm[k, i],
            }
            for i, name in enumerate(res.imu_names)
        }
        out.append(
            (
                _ns(index / res.rate_hz),
                {
                    "index": index,
                    "t_s": res.t_s[k],
                    "currents_a": res.currents_a[k],
                    "source": _frame_truth(tr["source"], k),
                    "source_imu": _frame_truth(tr["source_imu"], k),
                    "sensors": sensors,
                    "mtx": mtx,
                },
            )
        )
    return out


def pulse_records(res: SimResult) -> list[tuple[int, dict]]:
    s = res.schedule.schedule
    out: list[tuple[int, dict]] = [
        (
            0,
            {
                "kind": "schedule_armed",
                "start_index": res.schedule.start_index,
                "rate_hz": s.rate_hz,
                "pulse_s": s.pulse_s,
                "gap_s": s.gap_s,
                "period_s": s.period_s,
                "order": list(s.order),
                "current_a": list(s.current_a),
                "rise_tau_s": res.scenario.rise_tau_s,
            },
        )
    ]
    for p in res.pulses:
        out.append(
            (
                _ns(p.start_index / s.rate_hz + p.duration_s),
                {
                    "kind": "pulse",
                    "coil": p.coil,
                    "cycle": p.cycle,
                    "slot": p.slot,
                    "start_index": p.start_index,
                    "end_index": p.end_index,
                    "duration_s": p.duration_s,
                    "current_a": float(p.current_a),
                },
            )
        )
    return out


def metadata(res: SimResult, command: str = "") -> dict:
    sc = res.scenario
    e = sc.earth
    return {
        "kind": "simulation",
        "time_base": "sample_clock",
        "rate_hz": res.rate_hz,
        "scenario": sc.name,
        "scenario_file": sc.file,
        "seed": res.seed,
        "profile": res.profile.name,
        "frame": FRAME,
        "truth_version": TRUTH_VERSION,
        "imu_names": list(res.imu_names),
        "dids": [f"0x{d:08X}" for d in res.dids],
        "hemisphere": list(res.hemisphere),  # source frame: what a user would configure (magnetic.hemisphere)
        "xm_did": f"0x{XM_DID:08X}",
        "sensors": list(res.sensor_names),
        "source_imu": res.imu_names[0],
        "source_imu_offset_m": sc.source.imu_offset_m,
        "earth_field": {
            "strength_T": e.strength_T,
            "inclination_deg": e.inclination_deg,
            "declination_deg": e.declination_deg,
        },
        "coils": {
            "turns": sc.coils.turns,
            "radius_m": sc.coils.radius_m,
            "gain": list(sc.coils.gain),
            "axes": sc.coils.axes,
            "model": sc.coils.model,
        },
        "pulse_start_index": res.schedule.start_index,
        "n_samples": len(res.index),
        "command": command,
    }


def write_recording(res: SimResult, path: str | Path, command: str = "") -> None:
    """Write ``res`` as an MCAP recording, every channel interleaved in log-time order."""
    host, board = coil_frames(res)
    items: list[tuple[int, int, str, object]] = []
    rank = {
        R.COIL_HOST_CHANNEL: 0,
        R.COIL_CHANNEL: 1,
        R.PULSES_CHANNEL: 2,
        R.XM_CHANNEL: 3,
        R.TRUTH_CHANNEL: 4,
    }
    for ch, recs in (
        (R.COIL_HOST_CHANNEL, host),
        (R.COIL_CHANNEL, board),
        (R.PULSES_CHANNEL, pulse_records(res)),
        (R.XM_CHANNEL, xm_frames(res)),
        (R.TRUTH_CHANNEL, truth_records(res)),
    ):
        items += [(t, rank[ch], ch, obj) for t, obj in recs]
    items.sort(key=lambda x: (x[0], x[1]))  # stable within a channel
    with RecordingWriter(path, metadata(res, command)) as w:
        w.channel(R.XM_CHANNEL, R.RAW, {"content": "xbus", "direction": "device->host"})
        w.channel(R.COIL_HOST_CHANNEL, R.RAW, {"content": "coil", "direction": "host->device"})
        w.channel(R.COIL_CHANNEL, R.RAW, {"content": "coil", "direction": "device->host"})
        w.channel(R.PULSES_CHANNEL, R.JSON, {"content": "pulse schedule and finished pulses"})
        w.channel(R.TRUTH_CHANNEL, R.JSON, {"content": "ground truth per sample", "frame": FRAME})
        if res.scenario.text:
            w.attach("scenario.toml", res.scenario.text.encode(), "application/toml")
        for t, _, ch, obj in items:
            if isinstance(obj, bytes):
                w.write_bytes(ch, t, obj)
            else:
                w.write_json(ch, t, obj)

