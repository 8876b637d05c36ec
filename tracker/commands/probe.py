"""``tracker probe``: what is on the bus? The Xbus Master's and its MTx's IDs, the coil board's identity.

Why: a lab setting up real hardware must write the MTx device IDs (DIDs), the source DID and the
transports into the configuration, and until now only saw the daemon's "bus differs from the
configuration". Like gpsctl for a GPS or MT Manager for Xsens devices, this asks the devices
themselves, prints what they say and a ready-to-paste ``[devices]`` / ``[devices.segments]`` /
``[coil]`` snippet, and with ``--config`` compares the bus with a configuration file.

What it sends. The XM: GoToConfig, ReqDID, ReqProductCode, ReqFWRev, ReqBaudrate, BusPower
(request), ReqBatteryLevel, SyncMode (request), ErrorMode (request), InitBus, ReqConfiguration, and
per MTx ReqProductCode and ReqFWRev; it never sends GoToMeasurement, and a Set* only as follows, so
the XM is left in Config with its settings untouched (``tracker run`` sets the period, the error mode
and the output modes itself). An XM whose bus power is off gets SetBusPower 1 (InitBus cannot scan
the bus otherwise; ``tracker run`` does the same). When asked: ``--set-baud N`` sends SetBaudrate and
Reset (the XM keeps the rate), reopens the line at N and probes there, since more than two MTx at
120 Hz need more than the factory 115200 and MT Manager, which otherwise sets it, runs on Windows.
The coil board:
HELLO and GET_STATUS; STOP only when it finds the board armed or firing (coils off); never CONFIGURE
or ARM. Each request gets ``--timeout`` seconds in all (three tries), opening a device too, so an
absent device ends the probe, never hangs it. Optional details (product codes, firmware, battery
level ...) are asked once and shown as "-" when a device does not answer them.

Exit status: 0 every device answered (and, with --config, the bus matches it); 1 the bus differs from
the configuration; 69 (EX_UNAVAILABLE) a device cannot be opened or does not answer; 2 usage (nothing
to probe, sim:// given); 78 an invalid --config file (as ``tracker config``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from collections.abc import Awaitable, Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.transport import Transport

NAME = "probe"
HELP = ("identify the Xbus Master, its MTx and the coil board, print a [devices]/[coil] config snippet "
        "(exit 0 found, 1 differs from --config, 69 a device does not answer)")
EX_OK, EX_DIFFERS, EX_USAGE, EX_UNAVAILABLE = 0, 1, 2, 69
DEFAULT_TIMEOUT_S = 3.0
TRIES = 3  # of every request that the probe cannot do without (GoToConfig, ReqDID, InitBus, ...)
DEFAULT_RATE_HZ = 120.0  # what the snippet proposes without --config (the paper's, the default's)


class ProbeFailed(Exception):
    """A device cannot be opened or does not answer; the message names the URL and the step."""


# ------------------------------------------------------------------------------------------- results
@dataclass
class MtxInfo:
    bid: int
    did: str  # 8 hex digits, as on the label and in the configuration
    data_length: int
    output_mode: int
    output_mode_text: str
    output_settings: int
    output_settings_text: str
    product_code: str | None = None
    firmware: str | None = None


@dataclass
class XmReport:
    url: str
    ok: bool = False
    error: str | None = None
    master_did: str | None = None
    product_code: str | None = None
    firmware: str | None = None
    baud: int | None = None  # the XM's own setting (ReqBaudrate)
    line_baud: int | None = None  # the rate the host opened the line at (the URL's ?baud=)
    baud_changed_from: int | None = None  # --set-baud: the XM's rate before
    bus_power: bool | None = None
    battery_level: int | None = None  # raw; the XM's scale is undocumented
    sync_mode: int | None = None
    error_mode: int | None = None  # the XM's ReqErrorMode (tracker run sets 1)
    period: int | None = None
    rate_hz: float | None = None  # the stored period's rate; tracker run sets devices.rate_hz
    was_measuring: bool = False  # MTData arrived before GoToConfig took effect
    left_in: str | None = None  # "config" once it answered GoToConfig: measurement is never started
    mtx: list[MtxInfo] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def dids(self) -> list[str]:
        return [m.did for m in self.mtx]


@dataclass
class CoilReport:
    url: str
    ok: bool = False
    error: str | None = None
    serial: str | None = None
    firmware: str | None = None
    protocol: str | None = None
    n_coils: int | None = None
    max_current_a: float | None = None
    max_pulse_s: float | None = None
    sync_sources: list[str] = field(default_factory=list)
    state: str | None = None  # after the probe
    found_state: str | None = None  # as found (ARMED / RUNNING / FIRING_ONCE: the probe sent STOP)
    stopped: bool = False
    battery_v: float | None = None
    temperature_c: float | None = None
    faults: list[str] = field(default_factory=list)
    sync_count: int | None = None
    uptime_s: float | None = None


@dataclass
class Comparison:
    config: str
    source_did: str
    missing: dict[str, str]  # DID -> its role in the configuration ("source" or the segment name)
    extra: list[str]  # found, not configured
    expected_mtx: int
    found_mtx: int

    @property
    def matches(self) -> bool:
        return not self.missing and not self.extra and self.expected_mtx == self.found_mtx


# ---------------------------------------------------------------------------------------- arguments
def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not 0 < value < 3600:
        raise argparse.ArgumentTypeError(f"{text} s must be more than 0 (and under an hour)")
    return value


def _xm_baud(text: str) -> int:
    from firmware_protocol.xbus_messages import BAUD_CODES

    try:
        value = int(text)
    except ValueError:
        value = 0
    if value not in BAUD_CODES:
        raise argparse.ArgumentTypeError(f"{text!r} is not a rate of the Xbus Master "
                                         f"({', '.join(str(b) for b in sorted(BAUD_CODES))})")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--xm", metavar="URL",
                        help="the Xbus Master: serial:///dev/ttyUSB0?baud=460800, "
                             "rfcomm://AA:BB:CC:DD:EE:FF, tcp://host:port, pty:///dev/pts/N or a device path")
    parser.add_argument("--coil", metavar="URL",
                        help="the coil board: usb://1209:c011, serial:///dev/ttyACM0, ...")
    parser.add_argument("--config", metavar="FILE",
                        help="probe that file's transports (--xm/--coil override them) and compare the bus "
                             "with its [devices]: exit 1 when they differ")
    parser.add_argument("--set-baud", type=_xm_baud, metavar="BAUD",
                        help="switch the XM to BAUD first (SetBaudrate + Reset; it keeps it) and probe at "
                             "that rate: 230400 for up to 4 MTx at 120 Hz, 460800 for up to 7; over a "
                             "line the host sets (serial://, pty://, a device path)")
    parser.add_argument("--json", action="store_true", help="one JSON document of everything found")
    parser.add_argument("--timeout", type=_positive, default=DEFAULT_TIMEOUT_S, metavar="S",
                        help=f"give a device S seconds to answer each request, in {TRIES} tries, and to "
                             f"open (default {DEFAULT_TIMEOUT_S:g}); raise it for a slow Bluetooth link")


# ------------------------------------------------------------------------------------------ helpers
def _hex8(value: int) -> str:
    return f"{value:08X}"


def _version(v: tuple[int, ...]) -> str:
    return ".".join(str(x) for x in v)


def _line_baud(url: str) -> int | None:
    """The ?baud= of a tty URL (serial:// defaults to 115200); None where the host sets no line speed."""
    from urllib.parse import parse_qs, urlsplit

    scheme = url.split("://", 1)[0].lower() if "://" in url else "pty"
    if scheme not in ("serial", "pty", "tty"):
        return None
    values = parse_qs(urlsplit(url).query).get("baud")
    try:
        return int(values[-1]) if values else (115200 if scheme == "serial" else None)
    except ValueError:
        return None


def config_url(url: str) -> str:
    """The URL as the configuration takes it: a bare device path becomes pty://PATH (what it was
    opened as here, drivers.transport.with_baud's convention); config keys need a scheme."""
    if "://" not in url:
        return f"pty://{os.path.abspath(url)}"
    return url


def _is_simulated(url: str | None) -> bool:
    return url is not None and url.strip().lower().startswith("sim:")


def describe_output(mode: int, settings: int) -> tuple[str, str]:
    """The output mode and settings in words (reference/xbus.md), for the report."""
    from firmware_protocol.xbus_messages import OutputMode, OutputSettings

    words = [f.name.lower() for f in OutputMode if mode & f] or ["none"]
    unknown = mode & ~sum(int(f) for f in OutputMode)
    if unknown:
        words.append(f"0x{unknown:04X}?")
    s = OutputSettings.from_value(settings)
    parts = ["sample counter" if s.sample_counter else "no timestamp"]
    if mode & OutputMode.ORIENTATION:
        parts.append(s.orientation.name.lower())
    off = [n for n, on in (("acc", s.acc), ("gyr", s.gyr), ("mag", s.mag)) if not on]
    if off and mode & OutputMode.CALIBRATED:
        parts.append("no " + "/".join(off))
    parts.append("float32" if s.number_format.name == "FLOAT32" else "fixed 12.20")
    if s.other_bits:
        parts.append(f"other bits 0x{s.other_bits:X}")
    return "+".join(words), ", ".join(parts)


_SYNC_MODES = {0x00: "off", 0x01: "PWM", 0x10: "master", 0x20: "slave", 0x40: "toggle"}
_ERROR_MODES = {0: "missed instants hidden", 1: "missed instants counted", 2: "counted, Error sent",
                3: "Error sent, measurement stops"}


# -------------------------------------------------------------------------------------- the XM probe
def _xm_hint(step: str, line_baud: int | None) -> str:
    at = f" (the line is opened at {line_baud} baud)" if line_baud else ""
    if step == "GoToConfig":
        return (f"is the XM switched on (and paired, over Bluetooth), the port right, the baud rate "
                f"right{at}? The factory rate is 115200; try ?baud=460800 or ?baud=921600")
    if step == "InitBus":
        return f"is the XM switched on, the baud rate right{at}, its MTx cable plugged in?"
    return f"is the XM switched on, the baud rate right{at}?"


async def probe_xm(url: str, timeout_s: float, set_baud: int | None = None) -> XmReport:
    """Identify the XM and its bus, leaving it in Config; ProbeFailed names the URL and the step.
    With ``set_baud``, the XM is switched to that rate first and the report is of the line reopened
    at it (its ``url`` the new one)."""
    from drivers.tap import Tap
    from drivers.transport import TransportError, open_transport
    from drivers.xbus_master import XbusDeviceError, XbusError, XbusMaster, XbusTimeout
    from firmware_protocol.xbus import BID_MASTER, MID, FrameDecoder
    from firmware_protocol.xbus_messages import (
        Configuration,
        code_to_baud,
        parse_device_id,
        parse_fw_rev,
        parse_product_code,
        parse_u16,
    )

    report = XmReport(url=url, line_baud=_line_baud(url))
    seen = FrameDecoder()
    mtdata = [0]

    def watch(channel: str, data: bytes, _t_ns: int) -> None:
        # a second decoder on the bytes read: MTData means the XM was measuring (someone used it)
        if channel == "xm":
            mtdata[0] += sum(1 for f in seen.feed(data) if f.mid == MID.MTDATA)

    def no_reply(step: str, xm: XbusMaster) -> ProbeFailed:
        return ProbeFailed(f"{url}: no reply to {step} after {TRIES} tries of {xm.ack_timeout_s:g} s: "
                           f"{_xm_hint(step, report.line_baud)}")

    async def ask(xm: XbusMaster, step: str, bid: int, mid: int, *, optional: bool = False) -> bytes | None:
        """A request's reply data; an optional one None when unanswered (asked once)."""
        try:
            frame = await xm.request(step, bid, mid, attempts=1 if optional else TRIES)
        except (XbusDeviceError, XbusTimeout) as exc:
            if optional:
                return None
            if isinstance(exc, XbusTimeout):
                raise no_reply(step, xm) from None
            raise ProbeFailed(f"{url}: {exc}") from None
        return frame.data

    async def configuration(xm: XbusMaster) -> Configuration:
        try:
            return await xm.read_configuration()
        except XbusTimeout:
            raise no_reply("ReqConfiguration", xm) from None

    try:
        async with asyncio.timeout(timeout_s):
            inner = await open_transport(url)
    except TimeoutError:
        raise ProbeFailed(f"{url}: could not open it within {timeout_s:g} s (Bluetooth device off or "
                          "out of range? TCP bridge unreachable?)") from None
    except (TransportError, OSError) as exc:
        raise ProbeFailed(f"cannot open the XM: {exc}") from None
    report.notes.extend(getattr(inner, "notes", ()))  # a line setting the port refused
    transport: Transport = Tap(inner, "xm", "host", [watch])
    xm = XbusMaster(transport, ack_timeout_s=timeout_s / TRIES, retries=TRIES,
                    init_bus_timeout_s=timeout_s / TRIES)

    def parsed(parse: Callable[[bytes], Any], data: bytes | None) -> Any:
        """An optional detail: None when the XM did not answer it or answered nonsense."""
        if data is None:
            return None
        try:
            return parse(data)
        except ValueError:
            return None

    try:
        try:
            await xm.goto_config()
        except XbusTimeout:
            raise ProbeFailed(f"{url}: no reply to GoToConfig after {TRIES} tries of {xm.ack_timeout_s:g} s: "
                              f"{_xm_hint('GoToConfig', report.line_baud)}") from None
        report.left_in = "config"
        report.was_measuring = mtdata[0] > 0
        if report.was_measuring:
            report.notes.append("the XM was measuring when probed (is tracker run or another program using "
                                "it?); it is in Config now")
        FF = BID_MASTER
        did = await ask(xm, "ReqDID", FF, MID.REQ_DID)
        try:
            report.master_did = _hex8(parse_device_id(did or b""))
        except ValueError as exc:
            raise ProbeFailed(f"{url}: ReqDID: {exc}") from None
        report.product_code = parsed(parse_product_code, await ask(xm, "ReqProductCode", FF,
                                                                        MID.REQ_PRODUCT_CODE, optional=True))
        fw = parsed(parse_fw_rev, await ask(xm, "ReqFWRev", FF, MID.REQ_FW_REV, optional=True))
        report.firmware = _version(fw) if fw else None

        def baud_of(data: bytes) -> int | None:
            return code_to_baud(data[0]) if len(data) == 1 else None

        report.baud = parsed(baud_of, await ask(xm, "ReqBaudrate", FF, MID.BAUDRATE, optional=True))
        if set_baud is not None and set_baud != (report.baud or report.line_baud):
            before = report.baud or report.line_baud
            try:
                await xm.change_baudrate(set_baud)
            except XbusTimeout:
                raise ProbeFailed(f"{url}: no reply at {set_baud} baud after SetBaudrate and Reset: the XM "
                                  f"may be at {set_baud} now (probe it with ?baud={set_baud}) or still at "
                                  f"{before}") from None
            except XbusError as exc:  # a link whose rate the host cannot set: nothing was sent
                raise ProbeFailed(f"{url}: --set-baud: {exc}") from None
            url = report.url = xm.transport.url
            report.line_baud, report.baud_changed_from = set_baud, before
            report.baud = parsed(baud_of, await ask(xm, "ReqBaudrate", FF, MID.BAUDRATE, optional=True))
            report.notes.append(f"the XM's rate was changed from {before} to {set_baud} baud (--set-baud; "
                                f"it keeps it): open it at {set_baud} from now on")
        power = parsed(parse_u16, await ask(xm, "ReqBusPower", FF, MID.BUS_POWER, optional=True))
        report.bus_power = None if power is None else bool(power)
        level = await ask(xm, "ReqBatteryLevel", FF, MID.REQ_BATTERY_LEVEL, optional=True)
        report.battery_level = level[0] if level is not None and len(level) == 1 else None
        sync = await ask(xm, "ReqSyncMode", FF, MID.SYNC_MODE, optional=True)
        report.sync_mode = sync[0] if sync is not None and len(sync) == 1 else None
        report.error_mode = parsed(parse_u16, await ask(xm, "ReqErrorMode", FF, MID.XM_ERROR_MODE,
                                                        optional=True))

        try:
            dids, switched_on = await xm.init_bus()
        except XbusTimeout as exc:
            raise no_reply(exc.step, xm) from None
        except XbusError as exc:
            raise ProbeFailed(f"{url}: {exc}") from None
        if switched_on:
            report.bus_power = True
            report.notes.append("the XM's bus power was off: switched on to scan the bus (tracker run does "
                                "the same)")
        cfg = await configuration(xm)
        if cfg.dids != tuple(dids):
            report.notes.append(f"ReqConfiguration lists {[_hex8(d) for d in cfg.dids]}, InitBus "
                                f"{[_hex8(d) for d in dids]}: the bus order below is InitBus's")
        report.period = cfg.period
        report.rate_hz = 115200 / cfg.period if cfg.period else None
        by_did = {d.did: d for d in cfg.devices}
        for k, d in enumerate(dids, start=1):
            dev = by_did.get(d)
            mode = dev.output_mode if dev else 0
            settings = dev.output_settings if dev else 0
            mode_text, settings_text = describe_output(mode, settings) if dev else ("-", "-")
            pc = await ask(xm, f"ReqProductCode (BID {k})", k, MID.REQ_PRODUCT_CODE, optional=True)
            mfw = parsed(parse_fw_rev, await ask(xm, f"ReqFWRev (BID {k})", k, MID.REQ_FW_REV,
                                                      optional=True))
            report.mtx.append(MtxInfo(
                bid=k, did=_hex8(d), data_length=dev.data_length if dev else 0, output_mode=mode,
                output_mode_text=mode_text, output_settings=settings, output_settings_text=settings_text,
                product_code=parsed(parse_product_code, pc), firmware=_version(mfw) if mfw else None,
            ))
        report.ok = True
        return report
    except XbusError as exc:  # a malformed reply the driver refused (a Configuration of the wrong size)
        raise ProbeFailed(f"{url}: {exc}") from None
    except (TransportError, OSError) as exc:
        raise _link_failed(url, exc) from None
    finally:
        await _close_quietly(xm.close)


# ------------------------------------------------------------------------------------ the coil probe
class BoardLink:
    """HELLO / GET_STATUS / STOP over the coil protocol (COIL_PROTOCOL.md section 3): one command at a
    time, its reply matched by ref_seq, the same frame retransmitted on a timeout. Why not CoilDriver:
    its open() also sends CONFIGURE (it needs a schedule) and starts a keep-alive; a probe must leave
    the board as it found it, idle."""

    def __init__(self, transport: Transport, try_timeout_s: float, tries: int = TRIES) -> None:
        from firmware_protocol import coil as P

        self.transport = transport
        self.try_timeout_s = try_timeout_s
        self.tries = tries
        self._P = P
        self._decoder = P.FrameDecoder()
        self._frames: list = []
        self._seq = 0  # a fresh link starts at 0 (section 3)

    async def command(self, msg: Any) -> Any:
        P = self._P
        seq = self._seq
        self._seq = (seq + 1) & 0xFFFF
        frame = P.encode_frame(msg, seq)
        loop = asyncio.get_running_loop()
        for _ in range(self.tries):
            deadline = loop.time() + self.try_timeout_s
            try:
                async with asyncio.timeout_at(deadline):
                    await self.transport.write(frame)
                    while True:
                        while self._frames:
                            reply = self._frames.pop(0).message
                            if (isinstance(reply, P.Identity | P.Ack | P.Nak | P.Status)
                                    and reply.ref_seq == seq):
                                return reply
                        self._frames.extend(self._decoder.feed(await self.transport.read(4096)))
            except TimeoutError:
                continue
        raise ProbeFailed(f"{self.transport.url}: no reply to {type(msg).__name__} after {self.tries} tries "
                          f"of {self.try_timeout_s:g} s: is the board switched on (battery), the port right?")


async def probe_coil(url: str, timeout_s: float) -> CoilReport:
    """Identify the coil board and read its status, leaving it idle; ProbeFailed names the URL."""
    import drivers.usb_transport  # noqa: F401  (registers usb://)
    from drivers.transport import TransportError, open_transport
    from firmware_protocol import coil as P

    report = CoilReport(url=url)
    try:
        async with asyncio.timeout(timeout_s):
            transport = await open_transport(url)
    except TimeoutError:
        raise ProbeFailed(f"{url}: could not open it within {timeout_s:g} s") from None
    except (TransportError, OSError) as exc:
        raise ProbeFailed(f"cannot open the coil board: {exc}") from None
    link = BoardLink(transport, timeout_s / TRIES)
    try:
        ident = await link.command(P.Hello())
        if isinstance(ident, P.Nak):
            version = ident.reason == P.NakReason.VERSION
            why = "protocol version not supported" if version else f"reason {ident.reason}"
            raise ProbeFailed(f"{url}: the board refused HELLO: {why} (it speaks protocol {ident.detail}.x, "
                              f"this host {P.PROTOCOL_MAJOR}.{P.PROTOCOL_MINOR})")
        if not isinstance(ident, P.Identity):
            raise ProbeFailed(f"{url}: HELLO answered by {type(ident).__name__}, not IDENTITY: not a board?")
        report.serial = f"{ident.serial:08X}"
        report.firmware = _version((ident.fw_major, ident.fw_minor, ident.fw_patch))
        report.protocol = _version((ident.protocol_major, ident.protocol_minor))
        report.n_coils = ident.n_coils
        report.max_current_a = ident.max_current_ma / 1000
        report.max_pulse_s = ident.max_pulse_us / 1e6
        report.sync_sources = [s.name for s in P.SyncSource if ident.sync_sources >> s & 1]
        if ident.protocol_major != P.PROTOCOL_MAJOR:
            raise ProbeFailed(f"{url}: the board speaks coil protocol {report.protocol}, this host "
                              f"{P.PROTOCOL_MAJOR}.{P.PROTOCOL_MINOR}")
        status = await link.command(P.GetStatus())
        if not isinstance(status, P.Status):
            raise ProbeFailed(f"{url}: GET_STATUS answered by {type(status).__name__}, not STATUS")
        report.found_state = _state_name(P, status.state)
        if status.state in (P.BoardState.ARMED, P.BoardState.RUNNING, P.BoardState.FIRING_ONCE):
            # coils off: the probe leaves no board firing (another program had armed it)
            await link.command(P.Stop())
            report.stopped = True
            status = await link.command(P.GetStatus())
        report.state = _state_name(P, status.state)
        report.battery_v = status.battery_mv / 1000
        report.temperature_c = status.temperature_cc / 100
        report.faults = [f.name for f in P.FaultFlags if status.fault_flags & f]
        report.sync_count = status.sync_count
        report.uptime_s = status.uptime_ms / 1000
        report.ok = True
        return report
    except (TransportError, OSError) as exc:
        raise _link_failed(url, exc) from None
    finally:
        await _close_quietly(transport.close)


def _link_failed(url: str, exc: OSError) -> ProbeFailed:
    """A link error during a probe, naming the URL."""
    from drivers.transport import TransportClosed

    if isinstance(exc, TransportClosed):
        return ProbeFailed(f"{url}: the link went away during the probe ({exc})")
    return ProbeFailed(f"{url}: {exc}")


async def _close_quietly(close: Callable[[], Awaitable[None]]) -> None:
    """Close a probed device's link; one already gone is no news."""
    from drivers.transport import TransportError

    try:
        await close()
    except (TransportError, OSError):
        pass


def _state_name(P: Any, state: int) -> str:
    try:
        return P.BoardState(state).name
    except ValueError:
        return f"unknown state {state}"


# ------------------------------------------------------------------------------------ the comparison
def compare(cfg: Any, path: str, found: list[str]) -> Comparison:
    """The bus (DIDs as 8 hex digits) against a configuration's [devices]."""
    dev = cfg.devices
    configured = {str(dev.source_did): "source"} | {str(d): name for d, name in dev.segments.items()}
    missing = {d: role for d, role in configured.items() if d not in found}
    extra = [d for d in found if d not in configured]
    return Comparison(path, str(dev.source_did), missing, extra, dev.expected_mtx, len(found))


# ---------------------------------------------------------------------------------------- the output
def _toml_string(text: str) -> str:
    return json.dumps(text, ensure_ascii=False)  # a JSON string is a TOML basic string


def _aligned(rows: list[tuple[str, str]]) -> list[str]:
    """TOML lines with their comments in one column per table (a row without code is a comment line,
    one without either a blank line)."""
    out: list[str] = []
    width = 0
    for i, (code, note) in enumerate(rows):
        if i == 0 or (not code and not note):
            block = []
            for c, n in rows[i + 1:]:
                if not c and not n:
                    break
                block.append(len(c) if c and n and not c.startswith("[") else 0)
            width = max(block, default=0)
        if not code:
            out.append(f"# {note}" if note else "")
        elif not note:
            out.append(code)
        else:
            out.append(f"{code.ljust(width)}  # {note}")
    return out


def snippet(xm: XmReport | None, coil: CoilReport | None, cfg: Any = None) -> str:
    """The ready-to-paste TOML: [devices] and [devices.segments] from the bus found, [coil]. With a
    configuration, its source DID and segment names are kept for the DIDs found; new ones get
    placeholders."""
    from firmware_protocol.xbus_messages import xm_baud_needed

    tables = (["[devices]", "[devices.segments]"] if xm is not None and xm.ok else []) + (
        ["[coil]"] if coil is not None and coil.ok else [])
    rows: list[tuple[str, str]] = [
        ("", f"from tracker probe: paste over the configuration's {', '.join(tables) or 'nothing'}"),
        ("", ""),
    ]
    if xm is not None and xm.ok:
        dids = xm.dids
        names = {str(d): n for d, n in cfg.devices.segments.items()} if cfg is not None else {}
        configured_source = str(cfg.devices.source_did) if cfg is not None else None
        source = configured_source if configured_source in dids else dids[0]
        rate = cfg.devices.rate_hz if cfg is not None else DEFAULT_RATE_HZ
        baud = xm.baud or xm.line_baud or 115200
        rows += [
            ("[devices]", ""),
            (f"transport = {_toml_string(config_url(xm.url))}", f"XM {xm.master_did}"),
            (f"baud = {baud}", "the XM's own setting" if xm.baud else "the line's (the XM did not say)"),
        ]
        needed = xm_baud_needed(len(dids), rate)
        if needed is None or needed > baud:
            # tracker config refuses the snippet as it is: say why and what to do, here
            rows += [("", f"CHANGE: {len(dids)} MTx at {rate:g} Hz need "
                          + (f"{needed} baud or more: tracker probe --set-baud {needed}, then baud here"
                             if needed else "more than 921600 baud: a lower rate_hz"))]
        rows += [
            (f"expected_mtx = {len(dids)}", "MTx found on the bus, the source's included"),
            (f"rate_hz = {rate!r}", ""),
        ]
        if source == configured_source:
            rows.append((f"source_did = {_toml_string(source)}", "as configured: the MTx on the coil source"))
        else:
            rows += [
                ("", f"CHOOSE the MTx mounted on the coil source: one of {', '.join(dids)} (bus order)."),
                ("", f"{source} (BID 1) is only a guess: if it is another, swap the two DIDs between"),
                ("", "source_did and that MTx's line in [devices.segments]."),
                (f"source_did = {_toml_string(source)}", "CHOOSE"),
            ]
        rows += [("", ""),
                 ("[devices.segments]", "DID = segment name: rename the placeholders (a-z 0-9 _ - .)")]
        taken = set(names.values())
        segments = 0
        for m in xm.mtx:
            if m.did == source:
                continue
            name = names.get(m.did)
            note = f"BID {m.bid}" + (f", {m.product_code}" if m.product_code else "")
            if name is None:
                k, name = m.bid, f"segment_{m.bid}"
                while name in taken:
                    k += 100
                    name = f"segment_{k}"
                taken.add(name)
                note += ": EDIT the placeholder"
            rows.append((f"{_toml_string(m.did)} = {_toml_string(name)}", note))
            segments += 1
        if not segments:
            rows.append(("", "no other MTx on the bus: plug in the remote MTx and probe again"))
        rows.append(("", ""))
    if coil is not None and coil.ok:
        rows += [
            ("[coil]", ""),
            (f"transport = {_toml_string(config_url(coil.url))}",
             f"board {coil.serial}, firmware {coil.firmware}"),
        ]
    return "\n".join(_aligned(rows)).rstrip() + "\n"


def _or(value: Any) -> str:
    return "-" if value is None else str(value)


def _xm_lines(xm: XmReport) -> list[str]:
    if not xm.ok:
        return [f"  NOT AVAILABLE  {xm.error}"]
    fw = f", firmware {xm.firmware}" if xm.firmware else ""
    line = f"; the line is opened at {xm.line_baud}" if xm.line_baud else ""
    sync = "-" if xm.sync_mode is None else f"0x{xm.sync_mode:02X} {_SYNC_MODES.get(xm.sync_mode, '?')}"
    period = ("-" if xm.rate_hz is None
              else f"{xm.period} ({xm.rate_hz:g} Hz; tracker run sets devices.rate_hz)")
    power = "-" if xm.bus_power is None else "on" if xm.bus_power else "off"
    error_mode = ("-" if xm.error_mode is None
                  else f"{xm.error_mode} ({_ERROR_MODES.get(xm.error_mode, '?')}; tracker run sets 1)")
    out = [
        f"  device ID      {xm.master_did} (product {_or(xm.product_code)}{fw})",
        f"  baud rate      {_or(xm.baud)} (the XM's setting{line})",
        f"  bus power      {power}",
        f"  battery level  {_or(xm.battery_level)} (raw; the XM's scale is undocumented)",
        f"  sync mode      {sync}",
        f"  error mode     {error_mode}",
        f"  sample period  {period}",
        "  left in        Config mode: measurement NOT started (tracker run starts it)",
        f"  MTx            {len(xm.mtx)} on the bus, in bus order (tracker run sets their output mode)",
        "    BID  DID       product       firmware  bytes  output mode        settings",
    ]
    for m in xm.mtx:
        out.append(f"    {m.bid:<4} {m.did}  {_or(m.product_code):<13} {_or(m.firmware):<9} "
                   f"{m.data_length:<6} 0x{m.output_mode:04X} {m.output_mode_text:<11} "
                   f"0x{m.output_settings:08X} {m.output_settings_text}")
    return out + [f"  note           {n}" for n in xm.notes]


def _coil_lines(coil: CoilReport) -> list[str]:
    if not coil.ok:
        return [f"  NOT AVAILABLE  {coil.error}"]
    state = (f"found {coil.found_state}: sent STOP, now {coil.state} (coils off)" if coil.stopped
             else f"{coil.state} (left as found: not armed, coils off)")
    return [
        f"  serial         {coil.serial}",
        f"  firmware       {coil.firmware}, coil protocol {coil.protocol}",
        f"  coils          {coil.n_coils}, at most {coil.max_current_a:g} A and "
        f"{coil.max_pulse_s * 1e3:g} ms per pulse",
        f"  sync sources   {', '.join(coil.sync_sources) or 'none'}",
        f"  state          {state}",
        f"  battery        {coil.battery_v:.2f} V",
        f"  temperature    {coil.temperature_c:.1f} degC",
        f"  faults         {', '.join(coil.faults) or 'none'}",
        f"  sync count     {coil.sync_count} (uptime {coil.uptime_s:.1f} s)",
    ]


def _comparison_lines(c: Comparison) -> list[str]:
    out = [f"Compared with {c.config}:"]
    for did, role in c.missing.items():
        what = "devices.source_did" if role == "source" else f"devices.segments {role!r}"
        out.append(f"  MISSING        {did} ({what}): configured, not on the bus")
    for did in c.extra:
        out.append(f"  NOT CONFIGURED {did}: on the bus, not in the configuration")
    if c.expected_mtx != c.found_mtx:
        out.append(f"  expected_mtx   {c.expected_mtx} configured, {c.found_mtx} on the bus")
    out.append("  result         " + ("the bus matches the configuration" if c.matches
                                     else "the bus DIFFERS from the configuration (exit 1)"))
    return out


def human(xm: XmReport | None, coil: CoilReport | None, comparison: Comparison | None, toml: str) -> str:
    """The report for people: each device, the comparison, the snippet."""
    lines: list[str] = []
    if xm is not None:
        lines += [f"Xbus Master at {xm.url}", *_xm_lines(xm), ""]
    if coil is not None:
        lines += [f"Coil board at {coil.url}", *_coil_lines(coil), ""]
    if comparison is not None:
        lines += [*_comparison_lines(comparison), ""]
    if toml.count("\n") > 1:
        lines += ["Configuration snippet:", "", toml]
    return "\n".join(lines).rstrip() + "\n"


# ----------------------------------------------------------------------------------------------- main
async def _probe_all(xm_url: str | None, coil_url: str | None, timeout_s: float,
                     set_baud: int | None = None) -> tuple:
    async def one(probe, url: str, report_cls, *extra):
        try:
            return await probe(url, timeout_s, *extra)
        except ProbeFailed as exc:
            return report_cls(url=url, ok=False, error=str(exc))

    xm = one(probe_xm, xm_url, XmReport, set_baud) if xm_url else None
    coil = one(probe_coil, coil_url, CoilReport) if coil_url else None
    results = await asyncio.gather(*(c for c in (xm, coil) if c is not None))
    it = iter(results)
    return (next(it) if xm else None), (next(it) if coil else None)


def main(args: argparse.Namespace) -> int:
    prog = "tracker probe"
    xm_url, coil_url, cfg = args.xm, args.coil, None
    if args.config:
        from tracker.config import ConfigError, load_config

        try:
            cfg = load_config(args.config)
        except ConfigError as exc:
            print(f"{prog}: {exc}", file=sys.stderr)
            return exc.exit_status
        if not xm_url:
            from drivers.transport import with_default_baud

            xm_url = with_default_baud(cfg.devices.transport, cfg.devices.baud)  # as tracker run opens it
        coil_url = coil_url or cfg.coil.transport
    if not xm_url and not coil_url:
        print(f"{prog}: nothing to probe: give --xm URL and/or --coil URL, or --config FILE", file=sys.stderr)
        return EX_USAGE
    for what, url, given in (("--xm", xm_url, args.xm), ("--coil", coil_url, args.coil)):
        if _is_simulated(url):
            where = f"{what} {url}" if given else f"{args.config} has transport {url}"
            print(f"{prog}: {where}: sim:// is the simulated rig that tracker run starts inside itself; "
                  f"probing needs a real device or a pty (give {what} serial:///dev/ttyUSB0, "
                  "usb://1209:c011, pty:///dev/pts/N ...)", file=sys.stderr)
            return EX_USAGE
    if args.set_baud is not None and not xm_url:
        print(f"{prog}: --set-baud needs the XM: give --xm URL or --config FILE", file=sys.stderr)
        return EX_USAGE
    xm, coil = asyncio.run(_probe_all(xm_url, coil_url, args.timeout, args.set_baud))
    comparison = compare(cfg, args.config, xm.dids) if cfg is not None and xm is not None and xm.ok else None
    toml = snippet(xm, coil, cfg)
    failed = [r for r in (xm, coil) if r is not None and not r.ok]
    status = EX_UNAVAILABLE if failed else EX_DIFFERS if comparison is not None and not comparison.matches \
        else EX_OK
    if args.json:
        doc = {
            "xm": None if xm is None else asdict(xm),
            "coil": None if coil is None else asdict(coil),
            "comparison": None if comparison is None
            else asdict(comparison) | {"matches": comparison.matches},
            "config_snippet": toml,
            "exit_status": status,
        }
        print(json.dumps(doc, indent=2))
    else:
        sys.stdout.write(human(xm, coil, comparison, toml))
    for r in failed:
        print(f"{prog}: {r.error}", file=sys.stderr)
    if comparison is not None and not comparison.matches:
        parts = [f"missing {', '.join(comparison.missing)}" if comparison.missing else "",
                 f"not configured {', '.join(comparison.extra)}" if comparison.extra else "",
                 f"expected_mtx {comparison.expected_mtx}, found {comparison.found_mtx}"
                 if comparison.expected_mtx != comparison.found_mtx else ""]
        print(f"{prog}: the bus differs from {args.config}: {'; '.join(p for p in parts if p)}",
              file=sys.stderr)
    return status
