"""The systemd unit, sysusers/tmpfiles snippets and udev rules: checked by systemd's own tools."""

from __future__ import annotations

import fnmatch
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SYSTEMD = Path(__file__).resolve().parents[1] / "systemd"
UNIT = SYSTEMD / "wearable-tracker.service"
SHIPPED_TRACKER = "/opt/wearable-tracker/venv/bin/tracker"


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.skip(f"{name} not installed")
    r = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=30)
    if r.returncode != 0:
        pytest.skip(f"{name} cannot run here: {r.stderr.strip()}")
    return path


def _unit_for_this_machine(tmp_path: Path) -> Path:
    """The shipped unit with ExecStart pointing at an executable that exists here (verify checks it)."""
    exe = shutil.which("tracker") or sys.executable
    out = tmp_path / UNIT.name
    out.write_text(UNIT.read_text().replace(SHIPPED_TRACKER, exe))
    return out


def _unit() -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> values (systemd allows a key several times, which configparser does not)."""
    sections: dict[str, dict[str, list[str]]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = sections.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        section.setdefault(key, []).append(value)
    return sections


def test_unit_is_what_the_issue_asks_for():
    svc = _unit()["Service"]
    assert svc["Type"] == ["notify"] and svc["Restart"] == ["on-failure"]
    assert svc["RestartPreventExitStatus"] == ["78"] and "WatchdogSec" in svc
    assert svc["User"] == svc["Group"] == ["wearable-tracker"] and svc["StateDirectory"] == [
        "wearable-tracker"
    ]
    assert svc["ExecStart"][0].startswith(SHIPPED_TRACKER + " run ")
    assert "ExecStartPre" not in svc  # its exit 78 would not count for RestartPreventExitStatus
    assert set(svc["DeviceAllow"]) == {
        "char-ttyUSB rw", "char-ttyACM rw", "char-ttyS rw", "char-rfcomm rw", "char-usb_device rw"
    }  # fmt: skip
    for key in ("ProtectSystem", "ProtectHome", "PrivateTmp", "NoNewPrivileges", "DevicePolicy"):
        assert key in svc
    assert svc["ProtectSystem"] == ["strict"]
    assert "AF_BLUETOOTH" in svc["RestrictAddressFamilies"][0]


def test_systemd_analyze_verify_prints_nothing(tmp_path):
    tool = _tool("systemd-analyze")
    unit = _unit_for_this_machine(tmp_path)
    r = subprocess.run([tool, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify exits 0 even when it prints errors: the output must be empty
    assert (r.returncode, r.stdout + r.stderr) == (0, "")


def test_systemd_analyze_security_exposure_at_most_2(tmp_path):
    tool = _tool("systemd-analyze")
    unit = _unit_for_this_machine(tmp_path)
    r = subprocess.run(
        [tool, "security", "--offline=true", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.0, r.stdout


def test_sysusers_and_tmpfiles_apply_to_a_root(tmp_path):
    sysusers, tmpfiles = _tool("systemd-sysusers"), _tool("systemd-tmpfiles")
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    r = subprocess.run(
        [sysusers, f"--root={root}", str(SYSTEMD / "wearable-tracker.sysusers")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    passwd = (root / "etc" / "passwd").read_text()
    assert re.search(r"^wearable-tracker:x:\d+:\d+:.*:/var/lib/wearable-tracker:", passwd, re.M)
    assert re.search(r"^dialout:x:\d+:wearable-tracker$", (root / "etc" / "group").read_text(), re.M)
    r = subprocess.run(
        [tmpfiles, "--create", f"--root={root}", str(SYSTEMD / "wearable-tracker.tmpfiles")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    rec = root / "var" / "lib" / "wearable-tracker" / "recordings"
    assert rec.is_dir() and oct(rec.stat().st_mode & 0o777) == "0o750"


# --- udev: evaluate the rules' match keys the way udev does (fnmatch globs, '|' alternatives) --------


def _rules() -> list[tuple[dict[str, str], dict[str, str]]]:
    rules = []
    for line in (SYSTEMD / "99-wearable-tracker.rules").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        match, assign = {}, {}
        for key, op, value in re.findall(r'([A-Za-z_]+(?:\{[^}]*\})?)\s*(==|!=|\+=|=)\s*"([^"]*)"', line):
            (match if op == "==" else assign)[key] = value
        rules.append((match, assign))
    return rules


def _applied(device: dict[str, str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for match, assign in _rules():
        ok = True
        for key, pattern in match.items():
            name = re.sub(r"^(ATTRS?|ENV)\{(.*)\}$", r"\2", key)
            value = device.get(name)
            if value is None or not any(fnmatch.fnmatchcase(value, p) for p in pattern.split("|")):
                ok = False
                break
        if ok:
            out.update(assign)
    return out


XSENS_FTDI = [f"d38{c}" for c in "89abcdef"]
OTHERS = [("0403", "6001"), ("0403", "6015"), ("0403", "d387"), ("0403", "d390"), ("1209", "c012"),
          ("067b", "2303"), ("10c4", "ea60")]  # fmt: skip


@pytest.mark.parametrize(
    "vendor, product", [("0403", p) for p in XSENS_FTDI] + [("2639", "0003"), ("1209", "c011")]
)
def test_udev_gives_our_serial_ports_our_group_and_hides_them_from_modemmanager(vendor, product):
    tty = _applied({"ACTION": "add", "SUBSYSTEM": "tty", "idVendor": vendor, "idProduct": product})
    assert tty.get("GROUP") == "wearable-tracker" and tty.get("MODE") == "0660"
    assert tty.get("ENV{ID_MM_DEVICE_IGNORE}") == "1"
    if vendor != "1209":
        serial = _applied({"ACTION": "add", "SUBSYSTEM": "usb-serial", "DRIVERS": "ftdi_sio",
                           "idVendor": vendor, "idProduct": product})  # fmt: skip
        assert serial.get("ATTR{latency_timer}") == "1"


def test_udev_gives_the_coil_board_raw_usb_to_our_group():
    usb = _applied({"ACTION": "add", "SUBSYSTEM": "usb", "DEVTYPE": "usb_device", "idVendor": "1209",
                    "idProduct": "c011"})  # fmt: skip
    assert usb.get("GROUP") == "wearable-tracker" and usb.get("ENV{ID_MM_DEVICE_IGNORE}") == "1"


@pytest.mark.parametrize("vendor, product", OTHERS)
def test_udev_leaves_other_adapters_alone(vendor, product):
    for subsystem in ("tty", "usb", "usb-serial"):
        dev = {"ACTION": "add", "SUBSYSTEM": subsystem, "DEVTYPE": "usb_device", "DRIVERS": "ftdi_sio",
               "idVendor": vendor, "idProduct": product}  # fmt: skip
        assert _applied(dev) == {}


def test_udev_group_is_the_units_group():
    groups = {a["GROUP"] for _, a in _rules() if "GROUP" in a}
    assert groups == set(_unit()["Service"]["Group"])
