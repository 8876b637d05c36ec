"""``tracker probe`` against the simulated XM and coil board over their ptys (a SimRig in this process).

The rig runs on an event loop in a thread of its own, so the CLI (``tracker.cli.main``, which calls
``asyncio.run``) runs in the test's thread exactly as from a shell, against real ptys and the real
pyserial path. Faults come from the simulators' own injection (silent messages, a disconnect, a
silent board); nothing is timed.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import subprocess
import sys
import threading
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest
from faults_support import port_driver_that

from drivers.coil_driver import configure_message
from drivers.transport import open_transport
from drivers.xbus_master import XbusMaster
from firmware_protocol import coil as P
from firmware_protocol.xbus import MID
from tracker.cli import main
from tracker.commands.probe import EX_UNAVAILABLE, MtxInfo, XmReport, probe_xm, snippet
from tracker.config import DeviceId, load_config
from tracker.simrig import SimRig

SOURCE = "00300A10"
SEGMENTS = {"00300B21": "upper_arm", "00300C32": "forearm", "00300D43": "t1"}
DIDS = [SOURCE, *SEGMENTS]  # the rig's bus order: the source first, then the segments in file order
XM_DID = "00500321"  # drivers.sim_xbus.SimulatedXbusMaster's master_did
BOARD_SERIAL = "C0110001"  # drivers.sim_coil.SimulatedCoilBoard's serial
SHORT = ["--timeout", "0.9"]  # three tries of 0.3 s, for the devices that do not answer (the others
# get the default 3 s: a loaded machine must not turn a slow reply into a failure)


class Rig:
    """A SimRig serving on an event loop in its own thread; ``call`` runs a coroutine there."""

    def __init__(self, tmp_path: Path, baud: int = 460800) -> None:
        segments = "\n".join(f'"{d}" = "{n}"' for d, n in SEGMENTS.items())
        f = tmp_path / "rig.toml"
        f.write_text(f'[devices]\nexpected_mtx = 4\nbaud = {baud}\nsource_did = "{SOURCE}"\n'
                     f'[devices.segments]\n{segments}\n')
        # the built-in "walk" carries as many MTx as the configuration has segments (as faults_support)
        cfg = load_config(f)
        self.cfg = dataclasses.replace(cfg, simulation=dataclasses.replace(cfg.simulation, scenario="walk"))
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="rig", daemon=True)
        self.thread.start()
        self.rig: SimRig = self.call(self._start())

    async def _start(self) -> SimRig:
        return await SimRig(self.cfg).start()

    def call(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(60)

    def soon(self, fn, *args) -> None:
        """Run ``fn(*args)`` on the rig's loop and wait for it (the simulators are not thread-safe)."""

        async def run():
            fn(*args)

        self.call(run())

    def close(self) -> None:
        self.call(self.rig.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path)
    try:
        yield r
    finally:
        r.close()


def probe(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["probe", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def snippet_of(report: str) -> str:
    head, sep, toml = report.partition("Configuration snippet:\n")
    assert sep, report
    return toml


def rig_config_text(rig: Rig, *, source: str = SOURCE, segments: dict[str, str] | None = None,
                    expected_mtx: int = 4) -> str:
    """A hardware-style configuration of the rig: its pty transports as the real devices."""
    segs = "\n".join(f'"{d}" = "{n}"' for d, n in (SEGMENTS if segments is None else segments).items())
    return (f'[devices]\ntransport = "{rig.rig.xm_url}"\nexpected_mtx = {expected_mtx}\n'
            f'source_did = "{source}"\n[devices.segments]\n{segs}\n'
            f'[coil]\ntransport = "{rig.rig.coil_url}"\n')


# ------------------------------------------------------------------------------------ found devices
def test_report_and_snippet_name_the_rigs_devices_and_the_snippet_loads(rig: Rig, capsys, tmp_path: Path):
    rc, out, err = probe(capsys, "--xm", rig.rig.xm_url, "--coil", rig.rig.coil_url)
    assert rc == 0, err
    assert f"Xbus Master at {rig.rig.xm_url}" in out and f"Coil board at {rig.rig.coil_url}" in out
    assert f"device ID      {XM_DID}" in out and f"serial         {BOARD_SERIAL}" in out
    for bid, did in enumerate(DIDS, start=1):
        assert f"    {bid:<4} {did}  MTx-49A53G25" in out  # bus order, with the product code
    assert "Config mode: measurement NOT started" in out
    assert "IDLE (left as found: not armed, coils off)" in out
    assert "error mode     1 (missed instants counted; tracker run sets 1)" in out

    toml = snippet_of(out)
    doc = tomllib.loads(toml)
    assert doc["devices"]["source_did"] == SOURCE and "CHOOSE" in toml
    assert list(doc["devices"]["segments"]) == DIDS[1:]
    assert doc["devices"]["expected_mtx"] == 4
    assert doc["devices"]["transport"] == rig.rig.xm_url and doc["coil"]["transport"] == rig.rig.coil_url

    # pasted into a configuration with the rest of the rig's settings, it loads as it is ...
    rest = '\n[coil.schedule]\npulse_s = 0.060\nperiod_s = 0.600\n[zenoh]\nsubject = "lab"\n'
    f = tmp_path / "pasted.toml"
    f.write_text(toml + rest)
    cfg = load_config(f)
    assert int(cfg.devices.source_did) == int(SOURCE, 16)
    assert [str(d) for d in cfg.devices.segments] == DIDS[1:] and not cfg.simulated
    # ... and with the placeholders named
    named = toml
    for i, name in enumerate(SEGMENTS.values(), start=2):
        named = named.replace(f'"segment_{i}"', f'"{name}"')
    f.write_text(named + rest)
    assert load_config(f).devices.segments == {DeviceId(int(d, 16)): n for d, n in SEGMENTS.items()}

    # what the probe left behind: the XM in Config with its bus initialised, the board never configured
    assert rig.rig.xm.state == "config" and [d.did for d in rig.rig.xm.bus] == [int(d, 16) for d in DIDS]
    assert rig.rig.xm.stats.mtdata_sent == 0
    assert rig.rig.board.state == P.BoardState.IDLE and rig.rig.board.config is None


def test_a_line_that_kept_1_stop_bit_is_a_note_of_the_report(rig: Rig, capsys, monkeypatch):
    """A port that ignores 2 stop bits (drivers.transport, as some Bluetooth virtual ports): the XM
    still answers here (the simulated one takes 1), and the report says what may fail on an old XM."""
    port_driver_that(monkeypatch, "ignore")
    assert rig.rig.xm_url.startswith("serial://")
    rc, out, err = probe(capsys, "--xm", rig.rig.xm_url)
    assert rc == 0, err
    assert "note           the port kept 1 stop bit where 2 were set" in out


def test_a_bus_the_xms_rate_cannot_carry_is_named_in_the_snippet(tmp_path: Path):
    """Four MTx at 120 Hz send 199 kbit/s: an XM at its factory 115200 cannot stream them, and tracker
    config refuses the pasted snippet; the snippet says so where the rate is, with the rate that does."""
    mtx = [MtxInfo(k, f"0030010{k}", 36, 2, "calibrated", 0, "") for k in range(1, 5)]
    xm = XmReport(url="serial:///dev/ttyUSB0", ok=True, master_did="00200001", baud=115200, mtx=mtx)
    toml = snippet(xm, None)
    assert "# CHANGE: 4 MTx at 120 Hz need 230400 baud or more: tracker probe --set-baud 230400" in toml, toml
    f = tmp_path / "pasted.toml"
    f.write_text(toml + '[coil]\ntransport = "usb://1209:c011"\n')
    with pytest.raises(ValueError, match="devices.baud: baud 115200: 4 MTx at 120 Hz send 199 kbit/s"):
        load_config(f)
    f.write_text(toml.replace("baud = 115200", "baud = 230400") + '[coil]\ntransport = "usb://1209:c011"\n')
    assert load_config(f).devices.baud == 230400
    xm.mtx = mtx[:2]  # two fit the factory rate (104 kbit/s)
    assert "CHANGE" not in snippet(xm, None)


def test_set_baud_switches_the_xm_and_probes_it_at_the_new_rate(tmp_path: Path, capsys):
    """--set-baud: SetBaudrate + Reset, the line reopened at the new rate, the report and the snippet
    of the XM there; the XM keeps the rate (the old URL then gets no answer)."""
    r = Rig(tmp_path, baud=230400)
    try:
        old_url = r.rig.xm_url
        assert old_url.endswith("?baud=230400")
        rc, out, err = probe(capsys, "--xm", old_url, "--set-baud", "460800", "--json")
        assert rc == 0, err
        doc = json.loads(out)["xm"]
        assert doc["baud"] == 460800 and doc["baud_changed_from"] == 230400 and doc["line_baud"] == 460800
        assert doc["url"].endswith("?baud=460800") and len(doc["mtx"]) == 4
        assert any("changed from 230400 to 460800" in n for n in doc["notes"])
        assert r.rig.xm.baudrate == 460800 and r.rig.xm.state == "config"
        assert 'transport = "' + doc["url"] + '"' in json.loads(out)["config_snippet"]
        rc, out, err = probe(capsys, "--xm", old_url, "--timeout", "0.6")
        assert rc == EX_UNAVAILABLE and "no reply to GoToConfig" in err, err
        assert probe(capsys, "--xm", doc["url"])[0] == 0
    finally:
        r.close()


def test_set_baud_usage_errors(capsys):
    rc, out, err = probe(capsys, "--set-baud", "460800", "--coil", "serial:///dev/null")
    assert rc == 2 and "--set-baud needs the XM" in err
    with pytest.raises(SystemExit):
        main(["probe", "--xm", "serial:///dev/null", "--set-baud", "460000"])
    assert "'460000' is not a rate of the Xbus Master" in capsys.readouterr().err


def test_json_round_trips(rig: Rig, capsys):
    rc, out, err = probe(capsys, "--xm", rig.rig.xm_url, "--coil", rig.rig.coil_url, "--json")
    assert rc == 0, err
    doc = json.loads(out)
    assert json.loads(json.dumps(doc)) == doc and doc["exit_status"] == 0 and doc["comparison"] is None
    xm, coil = doc["xm"], doc["coil"]
    assert xm["ok"] and xm["master_did"] == XM_DID and xm["left_in"] == "config" and not xm["was_measuring"]
    assert [m["did"] for m in xm["mtx"]] == DIDS and [m["bid"] for m in xm["mtx"]] == [1, 2, 3, 4]
    assert xm["baud"] == 460800 and xm["mtx"][0]["output_mode_text"] == "calibrated"
    assert coil["ok"] and coil["serial"] == BOARD_SERIAL and coil["state"] == "IDLE" and coil["faults"] == []
    assert coil["sync_sources"] == ["XM_SYNC", "INTERNAL"] and coil["max_current_a"] == 1.5
    # the document rebuilds the report the probe returns (a second probe of the same rig)
    again = rig.call(probe_xm(rig.rig.xm_url, 3.0))
    rebuilt = XmReport(**{**xm, "mtx": [MtxInfo(**m) for m in xm["mtx"]]})
    assert rebuilt == again
    assert tomllib.loads(doc["config_snippet"])["devices"]["source_did"] == SOURCE


# ------------------------------------------------------------------------------------ the comparison
def test_a_matching_config_exits_0_and_keeps_its_names(rig: Rig, capsys, tmp_path: Path):
    f = tmp_path / "lab.toml"
    f.write_text(rig_config_text(rig))
    rc, out, err = probe(capsys, "--config", str(f))
    assert rc == 0, err
    assert "the bus matches the configuration" in out
    doc = tomllib.loads(snippet_of(out))
    assert doc["devices"]["source_did"] == SOURCE and doc["devices"]["segments"] == SEGMENTS
    assert "CHOOSE" not in snippet_of(out)


def test_a_config_that_differs_exits_1_naming_the_missing_and_the_extra_dids(rig: Rig, capsys,
                                                                            tmp_path: Path):
    configured = {"00300B21": "upper_arm", "00ABCDEF": "thigh", "00300D43": "t1"}  # no 00300C32
    f = tmp_path / "lab.toml"
    f.write_text(rig_config_text(rig, segments=configured, expected_mtx=5))
    rc, out, err = probe(capsys, "--config", str(f))
    assert rc == 1, err
    assert "MISSING        00ABCDEF (devices.segments 'thigh')" in out
    assert "NOT CONFIGURED 00300C32" in out and "expected_mtx   5 configured, 4 on the bus" in out
    assert "DIFFERS" in out
    assert "missing 00ABCDEF" in err and "not configured 00300C32" in err and str(f) in err
    doc = tomllib.loads(snippet_of(out))  # the bus as found, the configured names kept
    assert doc["devices"]["segments"] == {"00300B21": "upper_arm", "00300C32": "segment_3", "00300D43": "t1"}

    rc, out, _ = probe(capsys, "--config", str(f), "--json")
    c = json.loads(out)["comparison"]
    assert rc == 1 and c["missing"] == {"00ABCDEF": "thigh"} and c["extra"] == ["00300C32"]
    assert c["expected_mtx"] == 5 and c["found_mtx"] == 4 and c["matches"] is False


def test_a_configured_source_not_on_the_bus_is_missing(rig: Rig, capsys, tmp_path: Path):
    f = tmp_path / "lab.toml"
    f.write_text(rig_config_text(rig, source="00300F00"))
    rc, out, _ = probe(capsys, "--config", str(f))
    assert rc == 1
    assert "MISSING        00300F00 (devices.source_did)" in out and f"NOT CONFIGURED {SOURCE}" in out
    assert "CHOOSE" in snippet_of(out)  # the configured source is not there: a choice again


# --------------------------------------------------------------------------------- absent devices
def test_an_xm_that_does_not_answer_initbus_exits_69_naming_the_url(rig: Rig, capsys):
    rig.rig.xm.faults.silent_mids = {int(MID.INIT_BUS)}
    rc, out, err = probe(capsys, "--xm", rig.rig.xm_url, "--coil", rig.rig.coil_url, *SHORT)
    assert rc == EX_UNAVAILABLE
    assert f"{rig.rig.xm_url}: no reply to InitBus after 3 tries" in err and "switched on" in err
    assert f"serial         {BOARD_SERIAL}" in out  # the board is still reported
    assert list(tomllib.loads(snippet_of(out))) == ["coil"]  # and the snippet has what was found


def test_a_mute_xm_exits_69_at_gotoconfig(rig: Rig, capsys):
    rig.rig.xm.faults.silent_mids = set(range(256))
    rc, out, err = probe(capsys, "--xm", rig.rig.xm_url, "--json", *SHORT)
    assert rc == EX_UNAVAILABLE
    assert f"{rig.rig.xm_url}: no reply to GoToConfig after 3 tries" in err and "baud rate" in err
    doc = json.loads(out)
    assert doc["xm"]["ok"] is False and rig.rig.xm_url in doc["xm"]["error"] and doc["exit_status"] == 69


def test_an_unplugged_xm_exits_69_naming_the_url(rig: Rig, capsys):
    rig.soon(rig.rig.xm.disconnect, None)
    rc, _, err = probe(capsys, "--xm", rig.rig.xm_url, *SHORT)
    assert rc == EX_UNAVAILABLE and f"{rig.rig.xm_url}: no such device" in err


def test_a_silent_board_exits_69_naming_the_url(rig: Rig, capsys):
    rig.soon(rig.rig.board.inject_silence, True)
    rc, out, err = probe(capsys, "--xm", rig.rig.xm_url, "--coil", rig.rig.coil_url, *SHORT)
    assert rc == EX_UNAVAILABLE
    assert f"{rig.rig.coil_url}: no reply to Hello after 3 tries" in err
    assert "NOT AVAILABLE" in out and all(d in out for d in DIDS)


def test_nonexistent_paths_exit_69(capsys, tmp_path: Path):
    xm, coil = f"serial://{tmp_path}/ttyUSB9", str(tmp_path / "ttyACM9")
    rc, _, err = probe(capsys, "--xm", xm, "--coil", coil, *SHORT)
    assert rc == EX_UNAVAILABLE
    assert f"{xm}: no such device" in err and f"{coil}: no such device" in err


# ----------------------------------------------------------------------- leaving the devices idle
async def _measure_and_arm(rig: Rig) -> None:
    """What a daemon leaves: the board configured and armed, the XM measuring (links then dropped)."""
    board = await open_transport(rig.rig.coil_url)
    decoder = P.FrameDecoder()
    configure = configure_message(rig.cfg.schedule, keepalive_s=60.0, status_period_s=0.0,
                                  sync_source=P.SyncSource.XM_SYNC)
    arm = P.Arm(start_index=100_000, ref_count=0, ref_index=0, n_cycles=0)
    for seq, msg in enumerate((P.Hello(), configure, arm)):
        await board.write(P.encode_frame(msg, seq))
        while not any(getattr(f.message, "ref_seq", None) == seq for f in decoder.feed(await board.read())):
            pass
    await board.close()
    transport = await open_transport(rig.rig.xm_url)
    await XbusMaster(transport).start()
    await transport.close()  # no stop(): it streams on
    sent = rig.rig.xm.stats.mtdata_sent
    while rig.rig.xm.stats.mtdata_sent == sent:  # MTData sent since waits in the tty for the next reader
        await asyncio.sleep(0.01)


def test_a_measuring_xm_is_left_in_config_and_an_armed_board_stopped(rig: Rig, capsys):
    rig.call(asyncio.wait_for(_measure_and_arm(rig), 30))
    assert rig.rig.xm.state == "measurement" and rig.rig.board.state == P.BoardState.ARMED
    # pty://, not serial://: pyserial empties the input queue on opening, so what the XM sent meanwhile
    # would be gone and only MTData arriving during GoToConfig could tell
    rc, out, err = probe(capsys, "--xm", f"pty://{rig.rig.xm.path}", "--coil", rig.rig.coil_url)
    assert rc == 0, err
    assert "the XM was measuring when probed" in out and "found ARMED: sent STOP, now READY" in out
    assert rig.rig.xm.state == "config" and rig.rig.board.state == P.BoardState.READY


def test_bus_power_left_off_is_switched_on_to_scan_the_bus(rig: Rig, capsys):
    rig.soon(setattr, rig.rig.xm, "bus_power", False)
    rc, out, err = probe(capsys, "--xm", rig.rig.xm_url)
    assert rc == 0, err
    assert "bus power was off: switched on to scan the bus" in out and "bus power      on" in out
    for bid, did in enumerate(DIDS, start=1):
        assert f"    {bid:<4} {did}" in out
    assert rig.rig.xm.bus_power


def test_an_error_mode_another_tool_left_is_shown_and_left_alone(rig: Rig, capsys):
    rig.soon(setattr, rig.rig.xm, "error_mode", 3)
    rc, out, err = probe(capsys, "--xm", rig.rig.xm_url)
    assert rc == 0, err
    assert "error mode     3 (Error sent, measurement stops; tracker run sets 1)" in out
    assert rig.rig.xm.error_mode == 3  # the probe only asks


# ----------------------------------------------------------------------------------------- usage
def test_simulated_transports_are_refused(capsys, tmp_path: Path):
    rc, _, err = probe(capsys, "--xm", "sim://")
    assert rc == 2 and "--xm sim://" in err and "pty" in err
    f = tmp_path / "sim.toml"
    f.write_text('[zenoh]\nsubject = "lab"\n')  # the default's devices: sim://
    rc, _, err = probe(capsys, "--config", str(f))
    assert rc == 2 and f"{f} has transport sim://" in err


def test_usage_and_config_errors(capsys, tmp_path: Path):
    rc, _, err = probe(capsys)
    assert rc == 2 and "nothing to probe" in err
    f = tmp_path / "bad.toml"
    f.write_text("[devices]\nbaudrate = 115200\n")
    rc, _, err = probe(capsys, "--config", str(f))
    assert rc == 78 and "devices.baudrate" in err
    with pytest.raises(SystemExit) as exc:
        main(["probe", "--timeout", "0"])
    assert exc.value.code == 2


def test_the_module_imports_light():
    """tracker/cli.py imports only the chosen command's module; probe's own top level pulls in no
    driver, numpy or configuration loader (those come inside main)."""
    code = ("import sys, tracker.commands.probe; "
            "print(sorted(m for m in ('numpy', 'tracker.config', 'drivers.xbus_master', 'serial') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "[]", (r.stdout, r.stderr)
