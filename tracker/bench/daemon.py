"""The daemon under load: 7 MTx (the source and six segments) on the simulated rig, poses to a zenoh
subscriber in another process.

Three processes, so each number belongs to one of them: this one runs the simulated XM and coil board
on ptys (the physics is not the daemon's cost) and notes, per sample, CLOCK_MONOTONIC right after the
MTData's last byte went into the pty; ``tracker run`` reads them as real devices (serial:// and pty://
URLs) and publishes; a subscriber process notes CLOCK_MONOTONIC when each pose arrives. CLOCK_MONOTONIC
is one clock for every process of the machine, so latency = arrival - last byte written.

Figures: daemon_cpu_percent_7mtx (user + system CPU of the daemon over the streaming window, percent of
one core), daemon_rss_mb_7mtx (its peak RSS), latency_p50_ms / p99 / max over the poses of the window
(>= 10,000 in the full run; --quick runs a few seconds). The same three for the embedded default's
size (the source and one segment: ``latency_*_ms_2mtx``, over fewer poses), whose path has no
other segment's work in front of its pose.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

NAME = "daemon"
DESCRIPTION = "tracker run with 7 MTx on the simulated rig: CPU, RSS, pty-to-subscriber latency"
N_SEGMENTS = 6
SEGMENT_DIDS = tuple(0x00300101 + i for i in range(N_SEGMENTS))
SEGMENT_NAMES = ("upper_arm", "forearm", "t1", "upper_arm_l", "forearm_l", "neck")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------------------------------
# the subscriber process (also used by the end-to-end tests)
# ------------------------------------------------------------------------------------------------------
def subscriber_main(argv: list[str]) -> int:
    """``python -m tracker.bench.daemon --subscriber LISTEN OUT N TIMEOUT [PREFIX/SUBJECT]``.

    A zenoh peer listening on LISTEN (the daemon connects to it, so no pose is lost to a late connect).
    Prints ``ready`` once subscribed, ``collected`` after N pose samples; then queries status and
    config, waits for the daemon's liveliness token to go (or TIMEOUT), and writes OUT as JSON."""
    import zenoh

    from tracker.client import session_config

    # The instrument must not stall: with its cyclic collector on, a full collection (60-70 ms once
    # the received poses had piled up) held the callback and showed as the daemon's latency maximum.
    # Nothing here makes reference cycles; what it keeps is freed by reference counts at exit.
    gc.disable()
    listen, out, n, timeout_s = argv[0], argv[1], int(argv[2]), float(argv[3])
    base = argv[4] if len(argv) > 4 else "wearable/demo"
    poses: list = []
    statuses: list = []
    tokens: list = []
    session = zenoh.open(session_config(connect=(), mode="peer", listen=(listen,)))

    def on_sample(sample) -> None:
        t = time.monotonic_ns()
        key = str(sample.key_expr)
        if key.endswith(("/pose", "/pose/cdr", "/pose/smoothed")):
            poses.append((key, t, sample.payload.to_bytes().decode("utf-8", "replace"), str(sample.encoding)))
        elif key.endswith("/status"):
            statuses.append((t, sample.payload.to_bytes().decode()))

    def on_token(sample) -> None:
        kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
        tokens.append((str(sample.key_expr), kind, time.monotonic_ns()))

    sub = session.declare_subscriber(f"{base}/**", on_sample)
    lsub = session.liveliness().declare_subscriber(f"{base}/**", on_token, history=True)
    print("ready", flush=True)
    deadline = time.monotonic() + timeout_s

    def daemon_gone() -> bool:
        return any(k == f"{base}/alive" and kind == "delete" for k, kind, _ in tokens)

    while len(poses) < n and time.monotonic() < deadline and not daemon_gone():
        time.sleep(0.01)
    queries = {}
    for name in ("status", "config"):
        replies = [
            r.ok.payload.to_bytes().decode() for r in session.get(f"{base}/{name}", timeout=2.0) if r.ok
        ]
        queries[name] = replies[0] if replies else None
    alive_now: list[str] = []
    for _ in range(3):  # on a loaded machine a get may time out before the daemon's tokens answer
        alive_now = sorted(
            str(r.ok.key_expr) for r in session.liveliness().get(f"{base}/**", timeout=2.0) if r.ok
        )
        if alive_now or daemon_gone():
            break
    print("collected" if len(poses) >= n else "timeout", flush=True)
    while time.monotonic() < deadline and not daemon_gone():
        time.sleep(0.01)
    sub.undeclare()
    lsub.undeclare()
    session.close()
    Path(out).write_text(
        json.dumps(
            {"poses": poses, "statuses": statuses, "tokens": tokens, "queries": queries, "alive": alive_now}
        )
    )
    return 0


def start_subscriber(listen: str, out: Path, n: int, timeout_s: float, base: str = "wearable/demo"):
    """The subscriber process, started and subscribed (``ready`` read)."""
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tracker.bench.daemon",
            "--subscriber",
            listen,
            str(out),
            str(n),
            str(timeout_s),
            base,
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    line = p.stdout.readline().strip()
    if line != "ready":
        p.kill()
        raise RuntimeError(f"subscriber did not start (said {line!r})")
    return p


# ------------------------------------------------------------------------------------------------------
# the benchmark
# ------------------------------------------------------------------------------------------------------
def _config_text(xm_url: str, coil_url: str, listen: str, connect: str, n_segments: int,
                 hemisphere: tuple[float, float, float], mag_noise_T: float) -> str:
    """The daemon's configuration for the rig, as its user would write it: the devices as real ones,
    and the [magnetic] hemisphere and noise of this body and these MTx (the daemon cannot know them
    from a pty; left at the defaults, the up hemisphere mirrored every segment of the walk: ~1 m
    off, four of six restarting from a fix every few cycles)."""
    segs = "\n".join(
        f'"{did:08X}" = "{name}"'
        for did, name in zip(SEGMENT_DIDS[:n_segments], SEGMENT_NAMES[:n_segments], strict=True)
    )
    return f"""
[devices]
transport = "{xm_url}"
expected_mtx = {n_segments + 1}
source_did = "00300100"
[devices.segments]
{segs}
[coil]
transport = "{coil_url}"
[magnetic]
hemisphere = [{hemisphere[0]:.6f}, {hemisphere[1]:.6f}, {hemisphere[2]:.6f}]
mag_noise_T = {mag_noise_T:.3e}
[zenoh]
listen = ["{listen}"]
connect = ["{connect}"]
[logging]
level = "warning"
format = "json"
"""


def _proc_stat(pid: int) -> tuple[float, float]:
    """(user + system CPU seconds, peak RSS MB) of a process, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    cpu = (int(fields[11]) + int(fields[12])) / tick
    rss = 0.0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                rss = int(line.split()[1]) / 1024
    return cpu, rss


def measure(n_segments: int = N_SEGMENTS, stream_s: float = 32.0, warmup_s: float = 2.0) -> dict:
    """One run of the daemon with ``n_segments`` remote MTx (and the source MTx) for ``stream_s``
    seconds after start-up: its CPU share and peak RSS, and the latency of every pose of the window."""
    import numpy as np

    from firmware_protocol.xbus_messages import xm_baud_needed
    from tracker.config import DeviceId, load_config
    from tracker.simrig import SimRig
    from tracker.simulation.profiles import get_profile

    tmp = Path(tempfile.mkdtemp(prefix="bench-daemon-"))
    port_d, port_s = free_port(), free_port()
    # the rig's configuration: the built-in "walk" scenario of tracker.simrig with n_segments MTx (not
    # a library file, so built here rather than loaded from TOML, whose loader checks library names)
    base = load_config()
    devices = dataclasses.replace(
        base.devices,
        expected_mtx=n_segments + 1,
        baud=xm_baud_needed(n_segments + 1, base.devices.rate_hz),
        segments={
            DeviceId(d): n for d, n in zip(SEGMENT_DIDS[:n_segments], SEGMENT_NAMES[:n_segments], strict=True)
        },
    )
    sim_cfg = dataclasses.replace(
        base, devices=devices, simulation=dataclasses.replace(base.simulation, scenario="walk")
    )
    write_ns: dict[int, int] = {}

    async def main() -> dict:
        # The physics prepared before the stream (LiveSource.prepare_ahead): preparing a chunk while
        # streaming held the rig's frames back (a 1 s chunk of 7 MTx ~100 ms of CPU at once; 0.1 s
        # chunks, used until then, 26-44 ms each), then sent them in a burst, which showed as the
        # daemon's latency (a real XM sends every 8.3 ms). In the default 1 s chunks: 2.4-3x less
        # to prepare than in 0.1 s ones (7 MTx: 1.2 against 2.9 s per 10 s of samples), and the
        # streaming of them a third cheaper (0.66 against 1.00 s)
        rig = SimRig(sim_cfg)
        rig.source.prepare_ahead(round((warmup_s + stream_s + 7.0) * 120))
        emit = rig.xm._emit
        state = {"n": None}

        def on_tick(n, _tick=rig.board.on_sync_tick):
            state["n"] = n
            _tick(n)

        def timed_emit(data: bytes) -> None:
            emit(data)
            n = state["n"]
            if n is not None and len(data) > 40:  # an MTData frame (acks are short)
                write_ns[n] = time.monotonic_ns()  # after os.write: the last byte is in the pty
                state["n"] = None

        rig.xm.on_tick = on_tick
        rig.xm._emit = timed_emit
        await rig.start()
        cfg_path = tmp / "bench.toml"
        cfg_path.write_text(
            _config_text(rig.xm_url, rig.coil_url, f"tcp/127.0.0.1:{port_d}", f"tcp/127.0.0.1:{port_s}",
                         n_segments, rig.hemisphere(), max(get_profile(rig.profile).mag.noise_rms, 1e-9))
        )
        out = tmp / "sub.json"
        n_target = 10_000_000  # the subscriber runs until the daemon goes
        sub = start_subscriber(f"tcp/127.0.0.1:{port_s}", out, n_target, stream_s + warmup_s + 30.0)
        daemon = subprocess.Popen(
            [sys.executable, "-m", "tracker", "run", "--config", str(cfg_path)], stderr=subprocess.PIPE
        )
        # the rig stands for devices outside the PC, which do not pause: its heap is kept out of the
        # full collections (58 ms each) while it streams, and given back afterwards (gc.unfreeze)
        gc.collect()
        gc.freeze()
        try:
            await asyncio.sleep(warmup_s + 2.0)  # start-up, first fixes
            cpu0, _ = _proc_stat(daemon.pid)
            t0_ns = time.monotonic_ns()
            await asyncio.sleep(stream_s)
            cpu1, rss = _proc_stat(daemon.pid)
            t1_ns = time.monotonic_ns()
        finally:
            gc.unfreeze()
            daemon.send_signal(15)
            while daemon.poll() is None:
                await asyncio.sleep(0.05)
            await rig.stop()
        sub.wait(timeout=40)
        err = daemon.stderr.read().decode(errors="replace")
        data = json.loads(out.read_text())
        return {
            "cpu": (cpu1 - cpu0) / ((t1_ns - t0_ns) / 1e9),
            "rss": rss,
            "t0": t0_ns,
            "t1": t1_ns,
            "data": data,
            "stderr": err,
            "rc": daemon.returncode,
        }

    r = asyncio.run(main())
    lat, read = [], []
    by_segment: dict[str, list[float]] = {}
    for key, t_ns, payload, _enc in r["data"]["poses"]:
        if "/source/" in key or key.endswith("/smoothed") or not r["t0"] <= t_ns <= r["t1"]:
            continue
        d = json.loads(payload)
        if d["index"] in write_ns:
            lat.append((t_ns - write_ns[d["index"]]) / 1e6)
            read.append((d["host_time_ns"] - write_ns[d["index"]]) / 1e6)
            by_segment.setdefault(d["segment"], []).append(lat[-1])
    lat, read = np.asarray(lat), np.asarray(read)
    if lat.size == 0:
        raise RuntimeError(f"no poses measured; daemon said:\n{r['stderr'][-2000:]}")
    # the segments of a sample are computed one after the other, in the configured order: the first
    # one's latency is the floor the others add to
    order = [n for n in SEGMENT_NAMES if n in by_segment]
    return {
        "p50_first_segment": float(np.percentile(by_segment[order[0]], 50)),
        "p50_last_segment": float(np.percentile(by_segment[order[-1]], 50)),
        # where the tail is: the last segment's waits on the others' work, the first's only on the read
        "p99_first_segment": float(np.percentile(by_segment[order[0]], 99)),
        "p99_last_segment": float(np.percentile(by_segment[order[-1]], 99)),
        "poses": int(lat.size),
        "cpu_percent": 100 * r["cpu"],
        "rss_mb": r["rss"],
        "p50": float(np.percentile(lat, 50)),
        "p99": float(np.percentile(lat, 99)),
        "max": float(lat.max()),
        "read_p50": float(np.percentile(read, 50)),
        "read_p99": float(np.percentile(read, 99)),
    }


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Medians over ``repeats`` runs of 7 MTx (>= 10,000 poses of six segments each in the full run),
    and of the embedded default's size (2 MTx: the source and one segment) for its CPU and memory."""
    from tracker.pipeline import DEFAULT_METHOD

    repeats = 1 if quick else 3
    stream_s = 6.0 if quick else 32.0
    runs7 = [measure(N_SEGMENTS, stream_s) for _ in range(repeats)]
    runs2 = [measure(1, stream_s / 2) for _ in range(repeats)]

    def med(runs, key, nd=3):
        return round(statistics.median(r[key] for r in runs), nd)

    return {
        "daemon_method": DEFAULT_METHOD,
        "daemon_repeats": repeats,
        "daemon_stream_s": stream_s,
        "mtx": N_SEGMENTS + 1,
        "poses_measured": min(r["poses"] for r in runs7),
        "daemon_cpu_percent_7mtx": med(runs7, "cpu_percent", 1),
        "daemon_rss_mb_7mtx": med(runs7, "rss_mb", 1),
        "daemon_cpu_percent_2mtx": med(runs2, "cpu_percent", 1),
        "daemon_rss_mb_2mtx": med(runs2, "rss_mb", 1),
        "latency_p50_ms": med(runs7, "p50"),
        "latency_p99_ms": med(runs7, "p99"),
        "latency_max_ms": med(runs7, "max"),
        "latency_p50_ms_2mtx": med(runs2, "p50"),
        "latency_p99_ms_2mtx": med(runs2, "p99"),
        "latency_max_ms_2mtx": med(runs2, "max"),
        "poses_measured_2mtx": min(r["poses"] for r in runs2),
        "latency_p50_first_segment_ms": med(runs7, "p50_first_segment"),
        "latency_p50_last_segment_ms": med(runs7, "p50_last_segment"),
        "latency_p99_first_segment_ms": med(runs7, "p99_first_segment"),
        "latency_p99_last_segment_ms": med(runs7, "p99_last_segment"),
        "pty_to_daemon_read_p50_ms": med(runs7, "read_p50"),
        "pty_to_daemon_read_p99_ms": med(runs7, "read_p99"),
        "sample_period_ms": round(1000 / 120.0, 3),
    }


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--subscriber":
        sys.exit(subscriber_main(sys.argv[2:]))
    quick = "--quick" in sys.argv
    print(json.dumps(run(quick=quick), indent=2))
