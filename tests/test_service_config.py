"""Configuration at the daemon's edge: each kind of mistake gives one message naming the file, the key
and the problem, and exit status 78 before any device is touched; SIGHUP reloads what can change."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import tty

import numpy as np
import pytest

from drivers.recording import RecordingReader
from tracker.bench.daemon import free_port
from tracker.cli import main as cli_main
from tracker.logs import configure_logging
from tracker.replay import replay_recording
from tracker.service import Service

# (file content, the key the message must name, words of the problem)
MISTAKES = {
    "unknown key": ("[devices]\nbaudrate = 115200\n", "devices.baudrate", "unknown key"),
    "wrong type": ('[devices]\nbaud = "fast"\n', "devices.baud", "expected an integer"),
    "unsupported baud": ("[devices]\nbaud = 1234\n", "devices", "baud 1234"),
    "current above the coils' limit": (
        "[coil.schedule]\ncurrent_a = [2.0, 1.5, 1.5]\n",
        "coil.schedule",
        "0..1.5 A",
    ),
    "unknown section": ('[zenohh]\nmode = "peer"\n', "zenohh", "unknown section"),
    "invalid TOML": ("[devices\nbaud = 1\n", "", "invalid TOML"),
    "simulated and real mixed": (
        '[devices]\ntransport = "serial:///dev/ttyUSB0"\n',
        "coil.transport",
        "cannot be mixed",
    ),
    "source listed as a segment": (
        '[devices.segments]\n"00300100" = "upper_arm"\n',
        "devices",
        "also listed in segments",
    ),
    "bad DID": ('[devices]\nsource_did = "zz"\n', "devices.source_did", "device ID"),
    "reserved segment name": ('[devices.segments]\n"00300101" = "status"\n', "devices", "reserved"),
    "client without a router": ('[zenoh]\nmode = "client"\nlisten = []\n', "zenoh", "connect endpoint"),
    "unknown scenario": ('[simulation]\nscenario = "moonwalk"\n', "simulation.scenario", "no scenario named"),
    "scenario without the configured segments": (
        '[devices]\nexpected_mtx = 3\nbaud = 230400\n[devices.segments]\n"00300101" = "upper_arm"\n'
        '"00300102" = "forearm"\n',
        "simulation.scenario",
        "has 1 remote MTx",
    ),
    "unknown noise profile": (
        '[simulation]\nprofile = "loud"\n',
        "simulation.profile",
        "unknown noise profile",
    ),
}


@pytest.mark.parametrize("kind", sorted(MISTAKES))
def test_each_kind_of_mistake_names_file_key_problem_and_exits_78(kind, tmp_path, capsys):
    text, key, words = MISTAKES[kind]
    f = tmp_path / "bad.toml"
    f.write_text(text)
    assert cli_main(["run", "--config", str(f)]) == 78
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err  # one message
    assert err.startswith(f"tracker run: {f}: ")
    if key:
        assert f": {key}: " in err or f": {key}." in err or err.split(": ")[2].startswith(key)
    assert words in err


def test_missing_file_and_bad_command_line_values(tmp_path, capsys):
    assert cli_main(["run", "--config", str(tmp_path / "nope.toml")]) == 78
    assert "nope.toml: cannot read" in capsys.readouterr().err
    assert cli_main(["run", "--listen", "localhost:7000"]) == 78
    err = capsys.readouterr().err
    assert "--listen: zenoh.listen:" in err and "localhost:7000" in err
    assert cli_main(["run", "--duration", "-1"]) == 78
    assert "--duration" in capsys.readouterr().err
    assert cli_main(["record", "--out", str(tmp_path), "--duration", "1"]) == 78
    assert "is a directory" in capsys.readouterr().err
    # a recording asked for that cannot be written: refused before any device opens (it ran without
    # recording and reported success until 2026-12-24)
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert cli_main(["run", "--record", str(a_file), "--duration", "1"]) == 78
    assert f"--record: {a_file} is not a directory" in capsys.readouterr().err
    assert cli_main(["run", "--record", "/proc/x", "--duration", "1"]) == 78
    assert "--record: cannot write in /proc/x" in capsys.readouterr().err
    assert cli_main(["record", "--out", "/proc/x", "--duration", "1"]) == 78
    assert "--out: cannot write in /proc" in capsys.readouterr().err


def test_invalid_config_exits_78_before_touching_real_devices(tmp_path):
    """A real-hardware configuration with a mistake in a later section: the process ends with 78 and
    the devices (ptys standing in for the XM and the coil board) never see a byte."""
    fds = [os.openpty() for _ in range(2)]
    for m, _s in fds:
        tty.setraw(m)
        os.set_blocking(m, False)
    (xm_m, xm_s), (coil_m, coil_s) = fds
    f = tmp_path / "hw.toml"
    f.write_text(
        f'[devices]\ntransport = "serial://{os.ttyname(xm_s)}"\n[coil]\ntransport = "pty://{os.ttyname(coil_s)}"\n'
        '[zenoh]\nprefix = "bad prefix"\n'
    )
    try:
        p = subprocess.run(
            [sys.executable, "-m", "tracker", "run", "--config", str(f)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert p.returncode == 78
        assert p.stderr.strip().startswith(f"tracker run: {f}: zenoh.prefix: prefix 'bad prefix'")
        for m in (xm_m, coil_m):
            with pytest.raises(BlockingIOError):
                os.read(m, 100)
    finally:
        for m, s in fds:
            os.close(m)
            os.close(s)


def test_sighup_reloads_logging_and_recording_and_refuses_a_bad_file(tmp_path, capfd):
    port = free_port()
    base = f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
    f = tmp_path / "c.toml"
    f.write_text(base + '[logging]\nlevel = "warning"\nformat = "json"\n')
    configure_logging("warning", "json")  # to stderr, as the daemon does
    from tracker.config import load_config

    svc = Service(load_config(f), config_path=f, duration_s=6.0)

    async def main():
        task = asyncio.create_task(svc.run())
        while svc.counters.poses < 50:
            await asyncio.sleep(0.05)
        assert svc.recorder is None
        f.write_text(
            base + f'[recording]\nenabled = true\ndirectory = "{tmp_path / "rec"}"\n'
            '[logging]\nlevel = "info"\nformat = "json"\n[simulation]\nseed = 9\n'
            '[tracking]\nmethod = "paper"\n'
        )
        os.kill(os.getpid(), signal.SIGHUP)
        while svc.recorder is None:
            await asyncio.sleep(0.05)
        f.write_text("[devices\n")  # broken: the reload is refused, the daemon runs on
        os.kill(os.getpid(), signal.SIGHUP)
        await asyncio.sleep(0.5)
        assert svc.recorder is not None
        return await task

    assert asyncio.run(main()) == 0
    err = capfd.readouterr().err
    lines = [json.loads(x) for x in err.splitlines() if x.startswith("{")]
    events = [x["event"] for x in lines]
    assert "streaming" not in events and "zenoh" not in events  # info lines before the reload: filtered
    reloaded = [x for x in lines if x["event"] == "configuration reloaded"]
    # every section but logging and recording needs a restart: tracking was silently ignored before
    assert reloaded and reloaded[0]["needs_restart"] == ["simulation", "tracking"]
    refused = [x for x in lines if x["event"].startswith("reload refused")]
    assert refused and "invalid TOML" in refused[0]["error"]
    assert any(x["event"] == "recording" for x in lines)  # info lines appear once the level is info
    [rec] = list((tmp_path / "rec").glob("*.mcap"))
    reader = RecordingReader(rec)
    assert len(reader) > 100
    # begun mid-session, the file starts with the decoders' state and replays to poses (it gave none
    # before: no Configuration, no ARM in it) on the live run's sample indices
    live = {(x["segment"], x["index"]): x for _, x in reader.json("poses")}
    replayed = list(replay_recording(rec))
    assert len(replayed) > 100 and len(live) > 100
    assert {(p.segment, p.index) for p in replayed} <= set(live)
    last = replayed[-1]
    gap = np.subtract(last.position_m, live[(last.segment, last.index)]["position_m"])
    assert np.linalg.norm(gap) < 0.01  # a fresh filter: converged onto the live one within 1 cm



def test_a_sighup_while_the_daemon_starts_does_not_end_it(tmp_path):
    """`systemctl reload` (SIGHUP) during the second or two the daemon's modules take to load: before
    2026-12-24 its default action ended the daemon; now it is ignored until the reload handler is in
    (which then reloads). SIGHUPs every 50 ms from 0.5 s (the interpreter is up) to 3 s."""
    import time

    f = tmp_path / "c.toml"
    f.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n[logging]\nformat = "json"\n')
    p = subprocess.Popen([sys.executable, "-m", "tracker", "run", "--config", str(f), "--duration", "5"],
                         stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(0.5)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.5 and p.poll() is None:
            p.send_signal(signal.SIGHUP)
            time.sleep(0.05)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err[-2000:]
    events = [json.loads(x)["event"] for x in err.splitlines() if x.startswith("{")]
    assert "streaming" in events and "configuration reloaded" in events


def test_zenoh_endpoint_in_use_ends_with_a_clear_error_and_exit_69(tmp_path):
    """Another program holds the listen port: the daemon says so and exits 69 (EX_UNAVAILABLE), after
    switching the (simulated) devices it had started off again."""
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        f = tmp_path / "c.toml"
        f.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n[logging]\nformat = "json"\n')
        p = subprocess.run(
            [sys.executable, "-m", "tracker", "run", "--config", str(f), "--duration", "5"],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert p.returncode == 69
    lines = [json.loads(x) for x in p.stderr.splitlines() if x.startswith("{")]
    [err] = [x for x in lines if x["level"] == "error"]
    assert err["event"] == "stopped" and f"tcp/127.0.0.1:{port}" in err["reason"] and err["exit_status"] == 69


def test_the_configured_baud_rate_is_the_lines(tmp_path):
    """[devices] baud = 460800 with a transport that names no rate: the daemon opens the XM's line at
    460800 (the simulated XM, set to 460800, sends nothing a host at another rate could read). Until
    2026-12-24 the key was validated and ignored: the line opened at 115200 and no sample came."""
    from faults_support import started, stop

    from tracker.config import load_config
    from tracker.simrig import SimRig

    async def main():
        rig = SimRig(load_config())  # the embedded default's devices, streamed by the test
        rig.xm.baudrate = 460800
        await rig.start()
        try:
            f = tmp_path / "real.toml"
            h = rig.hemisphere()
            f.write_text(
                f'[devices]\ntransport = "serial://{rig.xm.path}"\nbaud = 460800\n'
                f'[coil]\ntransport = "{rig.coil_url}"\n'
                f"[magnetic]\nhemisphere = [{h[0]:.6f}, {h[1]:.6f}, {h[2]:.6f}]\n"
                f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n[logging]\nlevel = "warning"\n'
            )
            svc = Service(load_config(f), config_path=f)
            assert not svc.cfg.simulated
            task = await started(svc, 20.0)
            n = svc.counters.samples
            await stop(svc, task)
            return n
        finally:
            await rig.stop()

    assert asyncio.run(main()) > 0  # started() waited for poses: without the rate, none came
