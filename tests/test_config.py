"""The configuration loader: every kind of mistake gives file, dotted key and problem, and exit 78."""

from __future__ import annotations

import argparse
import dataclasses
import enum
import math
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from tracker import config as C
from tracker.config import ConfigError, from_table, load_config, loads, xm_line

REPO = Path(__file__).resolve().parents[1]


def _err(text: str) -> str:
    with pytest.raises(ConfigError) as info:
        loads(text, file="config.toml")
    assert info.value.exit_status == 78
    return str(info.value)


THREE_SEGMENTS = '[devices.segments]\n"00300101" = "a"\n"00300102" = "b"\n"00300103" = "c"\n'
USB_COIL = '[coil]\ntransport = "usb://1209:c011"\n'


@pytest.mark.parametrize(
    "text, message",
    [
        ('[devices]\nbaud = "fast"\n', 'config.toml: devices.baud: expected an integer, got "fast"'),
        ("[devices]\nbaud = 1.5\n", "config.toml: devices.baud: expected an integer, got 1.5"),
        ("[devices]\nrate_hz = true\n", "config.toml: devices.rate_hz: expected a number, got true"),
        ("[devices]\nbaudrate = 115200\n", "config.toml: devices.baudrate: unknown key (known keys: baud,"),
        ("[device]\nbaud = 115200\n", "config.toml: device: unknown section (known sections: devices,"),
        ("[coil.schedule]\npulse = 0.06\n", "config.toml: coil.schedule.pulse: unknown key"),
        ('[coil.schedule]\norder = ["X", "W"]\n', 'config.toml: coil.schedule.order[1]: expected one of "X"'),
        (
            "[coil.schedule]\ncurrent_a = [1.0, 1.0]\n",
            "config.toml: coil.schedule.current_a: expected an array of 3, got an array of 2",
        ),
        (
            '[coil.schedule]\ncurrent_a = [1.0, "a", 1.0]\n',
            'config.toml: coil.schedule.current_a[1]: expected a number, got "a"',
        ),
        (
            "[coil.schedule]\ncurrent_a = [1.0, 2.0, 1.0]\n",
            "config.toml: coil.schedule.current_a: current_a [1.0, 2.0, 1.0]",
        ),
        ("[coil]\nschedule = 3\n", "config.toml: coil.schedule: expected a table, got 3"),
        ('[zenoh]\nmode = "server"\n', 'config.toml: zenoh.mode: expected one of "router", "peer", "client"'),
        ('[zenoh]\nlisten = "tcp/127.0.0.1:7447"\n', "config.toml: zenoh.listen: expected an array"),
        ('[zenoh]\nlisten = ["127.0.0.1:7447"]\n',
         "config.toml: zenoh.listen: listen endpoint '127.0.0.1:7447'"),
        ('[zenoh]\nsubject = "a/b"\n', "config.toml: zenoh.subject: subject 'a/b' must be letters"),
        ('[zenoh]\nprefix = "wear*"\n', "config.toml: zenoh.prefix: prefix 'wear*' must be"),
        (
            '[zenoh]\nmode = "client"\nlisten = []\n',
            "config.toml: zenoh.mode: mode client needs at least one connect",
        ),
        ('[zenoh]\npayload = "xml"\n', 'config.toml: zenoh.payload: expected one of "json", "cdr", "both"'),
        ('[logging]\nlevel = "verbose"\n', 'config.toml: logging.level: expected one of "debug"'),
        ('[devices]\nsource_did = "xyz"\n', "config.toml: devices.source_did: expected a device ID"),
        (
            '[devices.segments]\n"00300101" = "arm"\n"0030010G" = "leg"\n',
            "config.toml: devices.segments.0030010G: expected a device ID",
        ),
        (
            '[devices.segments]\n"00300101" = 5\n',
            "config.toml: devices.segments.00300101: expected a string, got 5",
        ),
        (
            '[devices.segments]\n"00300101" = "arm"\n"0x00300101" = "leg"\n',
            "config.toml: devices.segments.0x00300101: duplicate key",
        ),
        (
            '[devices.segments]\n"00300101" = "arm"\n"00300102" = "arm"\n',
            "config.toml: devices: segment names ['arm'] appear twice",
        ),
        (
            '[devices.segments]\n"00300101" = "source"\n',
            "config.toml: devices: segment name 'source' is reserved",
        ),
        ('[devices]\nsource_did = "00300101"\n',
         "config.toml: devices.source_did: source_did 00300101 is also listed"),
        (
            "[devices]\nexpected_mtx = 1\n",
            "config.toml: devices.expected_mtx: expected_mtx 1 is less than the source plus 1",
        ),
        ("[devices]\nbaud = 12345\n",
         "config.toml: devices.baud: baud 12345 is not one the Xbus Master supports"),
        (
            '[devices]\ntransport = "/dev/ttyUSB0"\n',
            "config.toml: devices.transport: transport '/dev/ttyUSB0' is not a URL",
        ),
        (
            "[coil.schedule]\nperiod_s = 0.2\n",
            "config.toml: coil.schedule: pulse schedule: 3 pulses of 12 samples",
        ),
        (
            "[coil.schedule]\npulse_s = 0.061\n",
            "config.toml: coil.schedule: pulse + gap of 101 ms is not a whole",
        ),
        (
            '[coil]\ntransport = "usb://1209:c011"\n',
            "config.toml: coil.transport: simulated and real devices",
        ),
        (
            '[coil]\ncalibration_file = "/nonexistent/cal.toml"\n',
            "config.toml: coil.calibration_file: no such file: /nonexistent/cal.toml",
        ),
        (
            "[recording]\nrotate_mb = inf\n",
            "config.toml: recording.rotate_mb: expected a finite number, got inf",
        ),
        ("[devices\nbaud = 1\n", "config.toml: invalid TOML: "),
        (
            "[magnetic]\nrate_hz = 100.0\n",
            "config.toml: magnetic.rate_hz: 100.0 differs from devices.rate_hz = 120.0: set it once",
        ),
        (
            "[filter]\nacc_noise_density = -1.0\n",
            "config.toml: filter: filter options: acc_noise_density must",
        ),
        (
            '[filter]\nmeasurement_model = "eq19"\n',
            'config.toml: filter.measurement_model: expected one of "eq18"',
        ),
        ("[filter]\ngain = 1.0\n", "config.toml: filter.gain: unknown key"),
        ("[filter]\nstore_history = true\n", "config.toml: filter.store_history: not for the daemon's"),
        ("[magnetic]\nsettle_s = -1.0\n",
         "config.toml: magnetic: magnetic options: settle_s = -1.0 (must be >= 0)"),
        ('[zenoh]\nlisten = ["tcp/127.0.0.1:99999"]\n',
         "config.toml: zenoh.listen: listen endpoint 'tcp/127.0.0.1:99999' has port 99999, beyond 65535"),
        ('[zenoh]\nlisten = ["tcp/notanaddress"]\n',
         "config.toml: zenoh.listen: listen endpoint 'tcp/notanaddress' needs HOST:PORT"),
        ("[filter]\ngate_probability = 1.5\n", "config.toml: filter: filter options: gate_probability must"),
        ('[magnetic]\ncalibration_file = ""\n', "config.toml: magnetic.calibration_file: expected a path"),
        ('[simulation]\nscenario = "moonwalk"\n', "config.toml: simulation.scenario: "),
        ('[simulation]\nprofile = "loud"\n', "config.toml: simulation.profile: unknown noise profile 'loud'"),
        ("devices = 3\n", "config.toml: devices: expected a table, got 3"),
        ("[orientation]\nearth_field_norm = 1.0\n", "config.toml: orientation: orientation options: give"),
        ("[orientation]\ntau = 1.0\n", "config.toml: orientation.tau: unknown key"),
        # a bus the XM's line cannot carry (xbus.md: (payload + 5) x 11 bits per sample): the hardware
        # example said 115200 for four MTx at 120 Hz (199 kbit/s) until 2026-12-25
        ('[devices]\ntransport = "serial:///dev/ttyUSB0"\nexpected_mtx = 4\n' + THREE_SEGMENTS + USB_COIL,
         "config.toml: devices.baud: baud 115200: 4 MTx at 120 Hz send 199 kbit/s (151-byte frames, 8N2), "
         "more than 115200 baud carries; set the XM to 230400 or faster"),
        ('[devices]\ntransport = "serial:///dev/ttyUSB0?baud=115200&stopbits=1"\nbaud = 921600\n'
         'expected_mtx = 4\n' + THREE_SEGMENTS + USB_COIL,
         "config.toml: devices.transport: transport 'serial:///dev/ttyUSB0?baud=115200&stopbits=1' at 115200 "
         "baud: 4 MTx at 120 Hz send 181 kbit/s"),
        ("[devices]\nexpected_mtx = 4\n" + THREE_SEGMENTS, "config.toml: devices.baud: baud 115200: 4 MTx"),
        ("[devices]\nexpected_mtx = 8\nbaud = 921600\n",
         "config.toml: devices.expected_mtx: expected_mtx 8: the MTData of 8 MTx is 290 bytes, over the Xbus "
         "Master's limit of 254"),
        # the example the configuration's comments gave until 2026-12-24: it failed only when opened
        ('[devices]\ntransport = "rfcomm:///dev/rfcomm0"\n[coil]\ntransport = "usb://1209:c011"\n',
         "config.toml: devices.transport: transport 'rfcomm:///dev/rfcomm0': rfcomm:// takes a Bluetooth"),
    ],
)
def test_each_mistake_names_file_key_and_problem(text, message):
    assert _err(text).startswith(message)


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read: No such file"):
        load_config(tmp_path / "nope.toml")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match=r"bin\.toml: not UTF-8 text"):
        load_config(binary)


def test_embedded_default_is_the_shipped_file_and_loads():
    shipped = (REPO / "config" / "default.toml").read_text()
    assert shipped == (REPO / "tracker" / "default_config.toml").read_text()
    cfg = load_config()
    assert cfg.simulated and cfg.source == C.EMBEDDED_DEFAULT
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",) and not cfg.zenoh.multicast_scouting
    assert (cfg.zenoh.mode, cfg.zenoh.prefix, cfg.zenoh.subject) == ("router", "wearable", "demo")
    assert cfg.simulation.loop and cfg.simulation.scenario == "arm_abduction"
    assert cfg.magnetic.rate_hz == cfg.devices.rate_hz and cfg.magnetic.coil_rise_tau_s == cfg.coil.rise_tau_s
    assert cfg.schedule.period_samples == 72 and cfg.schedule.slot_samples == 12
    # the shipped file spells out every default: the dataclass defaults agree with it
    assert cfg == C.Config()


def test_hardware_example_loads_and_paths_are_relative_to_the_file(tmp_path):
    cfg = load_config(REPO / "config" / "hardware-example.toml")
    assert not cfg.simulated and cfg.devices.transport.startswith("serial://")
    assert cfg.devices.source_did == 0x00300156 and len(cfg.segment_names) == 3
    (tmp_path / "cal.toml").write_text("")
    f = tmp_path / "c.toml"
    f.write_text('[coil]\ncalibration_file = "cal.toml"\n[recording]\ndirectory = "rec"\n')
    cfg = load_config(f)
    assert cfg.coil.calibration_file == str(tmp_path / "cal.toml")
    assert cfg.recording.directory == str(tmp_path / "rec")


@pytest.mark.parametrize("path", [None, REPO / "config" / "hardware-example.toml"])
def test_dump_reads_back_to_the_same_configuration(path):
    cfg = load_config(path)
    again = loads(C.dumps(cfg), file="dump.toml")
    assert again == cfg


def test_orientation_keys_change_the_trackers_settings_not_vqfs_defaults():
    """[orientation] is laid over tracker.orientation.UNDER_COILS: a key given changes only itself."""
    from tracker.orientation import UNDER_COILS, OrientationOptions

    assert loads("").orientation == UNDER_COILS != OrientationOptions()
    cfg = loads("[orientation]\nearth_field_norm = 1.0\nearth_field_dip_deg = 67.3\n")
    assert cfg.orientation.earth_field_dip_deg == 67.3
    assert cfg.orientation.tau_mag_s == UNDER_COILS.tau_mag_s and cfg.orientation.static_field
    assert loads(C.dumps(cfg), file="dump.toml") == cfg
    from tracker.service import pipeline_options  # and the daemon's pipeline gets them

    assert pipeline_options(cfg).orientation == cfg.orientation


def test_dids_accept_label_hex_and_toml_integers():
    cfg = loads(
        '[devices]\nexpected_mtx = 3\nbaud = 230400\nsource_did = 0x00300100\n'
        '[devices.segments]\n"0x00300101" = "a"\n"300102" = "b"\n'
    )
    assert cfg.devices.source_did == 0x00300100
    assert dict(cfg.devices.segments) == {0x00300101: "a", 0x00300102: "b"}


class Color(enum.Enum):
    RED = 1
    GREEN = 2


@dataclass(frozen=True)
class Inner:
    gain: float
    names: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Outer:
    inner: Inner
    color: Color = Color.RED
    limit: int | None = None
    pair: tuple[int, str] = (0, "")
    kind: Literal["a", "b"] = "a"


def test_generic_loader_on_a_foreign_dataclass():
    got = from_table(
        Outer,
        {"inner": {"gain": 2, "names": ["x"]}, "color": "green", "limit": 3, "pair": [1, "q"], "kind": "b"},
        file="f.toml",
        key_prefix="filter",
    )
    assert got == Outer(Inner(2.0, ["x"]), Color.GREEN, 3, (1, "q"), "b")
    assert isinstance(got.inner.gain, float)
    with pytest.raises(ConfigError, match=r"^f\.toml: filter\.inner\.gain: missing \(this key is required"):
        from_table(Outer, {"inner": {}}, file="f.toml", key_prefix="filter")
    with pytest.raises(ConfigError, match=r'^f\.toml: filter\.color: expected one of "red", "green", got'):
        from_table(Outer, {"inner": {"gain": 1}, "color": "blue"}, file="f.toml", key_prefix="filter")
    with pytest.raises(ConfigError, match=r"^f\.toml: filter\.limit: expected an integer, got \"many\"$"):
        from_table(Outer, {"inner": {"gain": 1}, "limit": "many"}, file="f.toml", key_prefix="filter")
    with pytest.raises(ConfigError, match=r"^f\.toml: filter\.inner\.names\[0\]: expected a string, got 1$"):
        from_table(Outer, {"inner": {"gain": 1, "names": [1]}}, file="f.toml", key_prefix="filter")


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "tracker", "config", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )


def test_cli_exit_78_with_one_line(tmp_path):
    bad = tmp_path / "config.toml"
    bad.write_text('[devices]\nbaud = "fast"\n')
    r = _cli("--check", str(bad))
    assert r.returncode == 78
    assert r.stderr.strip().splitlines() == [f'tracker: {bad}: devices.baud: expected an integer, got "fast"']
    assert r.stdout == ""
    ok = _cli("--dump")
    assert ok.returncode == 0
    assert loads(ok.stdout) == load_config()


def test_check_refuses_what_tracker_run_refuses(tmp_path, capsys):
    """tracker config --check runs the simulation's checks too (it said OK to a bus the simulated
    scenario does not carry, which tracker run then refused with 78)."""
    from tracker.commands.config import main as config_main

    for text, message in (("[devices]\nexpected_mtx = 5\nbaud = 460800\n",
                           "devices.expected_mtx: 5, but the simulated bus"),
                          ("[simulation]\nseed = -3\n", "simulation.seed: -3 must be >= 0")):
        bad = tmp_path / "c.toml"
        bad.write_text(text)
        assert config_main(argparse.Namespace(check=bad, dump=False)) == 78
        assert message in capsys.readouterr().err


def test_check_says_how_full_the_xms_line_is(capsys):
    """4 MTx at 120 Hz on the hardware example's 460800 baud: 199,320 bit/s, 43 %; the embedded
    default's 2 MTx on the factory 115200: 91 %; a link whose rate the URL does not set: nothing."""
    from tracker.commands.config import main as config_main

    example = REPO / "config" / "hardware-example.toml"
    assert config_main(argparse.Namespace(check=str(example), dump=False)) == 0
    assert "real devices; the XM's line 43 % of 460800 baud)" in capsys.readouterr().out
    assert config_main(argparse.Namespace(check=None, dump=False)) == 0
    assert "simulated devices; the XM's line 91 % of 115200 baud)" in capsys.readouterr().out
    assert xm_line(dataclasses.replace(load_config(example).devices, transport="tcp://10.0.0.2:4001")) is None


def test_inf_is_taken_where_the_options_own_default_is_inf():
    """[orientation] relevel_after_gap_s = inf ("hold the rate as before", as the default file says)
    loads; elsewhere inf stays refused."""
    assert loads("[orientation]\nrelevel_after_gap_s = inf\n").orientation.relevel_after_gap_s == math.inf
    assert _err("[orientation]\ntau_acc_s = inf\n").endswith("expected a finite number, got inf")


def test_client_commands_refuse_a_malformed_endpoint_as_a_usage_error(capsys):
    """tracker sub / status --connect: a usage error (2) naming the endpoint, not zenoh's Json5Err
    and 69 ("no daemon answers") once the session fails to open."""
    from tracker.cli import main as cli_main
    from tracker.endpoints import endpoint_problem

    for argv in (["sub", "--connect", "foo"], ["status", "--connect", "tcp/1.2.3.4:70000"]):
        with pytest.raises(SystemExit) as info:
            cli_main(argv)
        assert info.value.code == 2 and argv[-1] in capsys.readouterr().err
    for ok in ("tcp/[::1]:7447", "tls/192.168.4.2:7447#iface=lo", "unixsock-stream//tmp/z", "tcp/0.0.0.0:0"):
        assert endpoint_problem(ok) is None
    # a malformed key expression likewise (zenoh's ZError traceback before, and status's exit 1)
    with pytest.raises(SystemExit) as info:
        cli_main(["sub", "wearable/demo/upper_arm/pose/"])
    assert info.value.code == 2 and "is not a zenoh key expression" in capsys.readouterr().err
    assert cli_main(["status", "a//b"]) == 2
    assert "'wearable/a//b/status' is not a zenoh key expression" in capsys.readouterr().err
    for argv in (["sub", "--count", "-5"], ["status", "--timeout", "-1"]):  # ran, or exited 0 silently
        with pytest.raises(SystemExit) as info:
            cli_main(argv)
        assert info.value.code == 2 and "must be a finite number >= 0" in capsys.readouterr().err
