"""The Xbus Master driver: start-up state machine, then a stream of :class:`BusSample`.

Start-up follows reference/xbus.md, the sequence that works on real hardware:
GoToConfig (scanning the stream past MTData for the ack, with retries and a random back-off),
InitBus (SetBusPower 1 first if the XM says its bus power is off), ReqConfiguration, SetPeriod,
SetErrorMode 1 of the XM, per MTx SetOutputMode + SetOutputSettings (timestamp bits cleared: the XM
adds one shared counter), ReqConfiguration again, GoToMeasurement.

Error mode 1 (missed sampling instants counted in the sample counter, no Error sent): the XM keeps
the mode another tool set, and in mode 2 it sends an Error for every missed instant, in mode 3 it
also stops measuring, so one timer overflow would end the stream; in mode 0 the counter hides the
loss and every later sample is stamped early. An XM that refuses the mode (Error 4, or no reply) is
used as it is; a timer-overflow Error while measuring (codes 27, 28, 30) is then counted and the
stream goes on.

Sample indices: the first sample's 16-bit counter starts the index; every later sample advances it by
the counter difference modulo 65536, so the index runs on past 65535. A difference d > 1 means d - 1
sampling instants were lost (reported as ``gap``); d = 0 is a duplicate and a "backwards" difference
(d >= 32768) a stale frame: both are counted and dropped, never reordered.

One task at a time reads the transport: stop the ``samples()`` consumer before calling ``stop()``.
"""

from __future__ import annotations

import asyncio
import random
import time
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import asdict, dataclass

from drivers.samples import BusSample
from drivers.transport import Transport, TransportError, open_transport, with_baud
from drivers.xbus_stream import AssemblyCounters, SampleAssembler, mtdata_plausible
from firmware_protocol.xbus import BID_MASTER, MID, Frame, FrameDecoder, encode_frame, error_meaning
from firmware_protocol.xbus_messages import (
    Configuration,
    OutputMode,
    OutputSettings,
    XMLayout,
    baud_to_code,
    parse_configuration,
    parse_error,
    parse_init_bus_results,
    rate_to_period,
    u16,
    u32,
)


class XbusError(Exception):
    """Something went wrong talking to the Xbus Master."""


class XbusDeviceError(XbusError):
    """The device answered Error (0x42)."""

    def __init__(self, code: int, bid: int | None, step: str) -> None:
        self.code = code
        self.bid = bid
        self.step = step
        self.meaning = error_meaning(code)
        where = f" (MTx at BID {bid})" if bid not in (None, BID_MASTER) else ""
        super().__init__(f"{step}: device error {code}: {self.meaning}{where}")


# Error codes the XM sends while measuring when it missed a sampling instant (error mode 2 or 3)
TIMER_OVERFLOW_CODES = frozenset({27, 28, 30})
ERROR_MODE_COUNT = 1  # missed instants counted in the sample counter, no Error frame
_BUS_POWER_OFF = 1  # Error code: no bus communication (bus power off)
_NO_MTX = "no MTx found on the bus (are they plugged in and is bus power on?)"
_SCAN_FAILURES = frozenset({16, 17, 18})  # InitBus's bus scan failures
_SCANS_AFTER_POWER_ON = 4  # InitBus tries once the bus power was switched on
_MTX_START_S = 0.5  # wait before each of them: the MTx start up once powered (not documented; 2 s in all)


class XbusTimeout(XbusError, TimeoutError):
    """The device did not answer (or stopped streaming)."""

    def __init__(self, step: str, detail: str) -> None:
        self.step = step
        super().__init__(f"{step}: {detail}")


@dataclass(frozen=True, slots=True)
class BusInfo:
    master_did: int
    dids: tuple[int, ...]  # MTx device IDs in BID order (BID i + 1)
    configuration: Configuration  # the final one, read back after setting everything
    rate_hz: float
    layout: XMLayout
    error_mode: int | None = ERROR_MODE_COUNT  # None: the XM refused SetErrorMode (mode unknown)
    bus_power_switched_on: bool = False  # the XM's bus power was off at start-up


@dataclass(slots=True)
class XbusCounters:
    frames: int = 0
    bytes_in: int = 0
    bytes_skipped: int = 0
    checksum_failures: int = 0
    length_errors: int = 0
    frames_rejected: int = 0  # checksum-valid but implausible (an MTData of another length): searched again
    false_headers: int = 0  # headers given up on while waiting for a reply: a complete frame came after them
    device_errors: int = 0
    missed_instants: int = 0  # timer-overflow Errors while measuring (an XM not in error mode 1)
    other_frames: int = 0  # frames no step was waiting for (MTData while configuring, stray acks)


_CONFIG, _MEASUREMENT, _CLOSED = "config", "measurement", "closed"


class XbusMaster:
    def __init__(
        self,
        transport: Transport,
        *,
        rate_hz: float = 120.0,
        output_mode: int = OutputMode.CALIBRATED,
        output_settings: OutputSettings | int = 0,
        ack_timeout_s: float = 0.5,
        retries: int = 3,
        init_bus_timeout_s: float = 3.0,
        data_timeout_s: float | None = 1.0,
        reopen: Callable[[str], Awaitable[Transport]] | None = None,
        rng: random.Random | None = None,
    ) -> None:
        self.transport = transport
        self.rate_hz = rate_hz
        self.period = rate_to_period(rate_hz)
        self.output_mode = int(output_mode)
        s = output_settings if isinstance(output_settings, OutputSettings) else OutputSettings.from_value(
            output_settings)
        self.output_settings = s.without_timestamp()
        self.ack_timeout_s = ack_timeout_s
        self.retries = max(1, retries)
        self.init_bus_timeout_s = max(init_bus_timeout_s, ack_timeout_s)
        self.data_timeout_s = data_timeout_s
        self._reopen = reopen or open_transport
        self._rng = rng or random.Random()
        self._decoder = FrameDecoder()
        self._decoder.accept = self._plausible
        self._pending: deque[tuple[Frame, int]] = deque()
        self._reading = False
        self._counters = XbusCounters()
        self.state = _CONFIG
        self.info: BusInfo | None = None
        self._sample_counters = AssemblyCounters()
        self._assembler: SampleAssembler | None = None

    # ------------------------------------------------------------------ status

    def counters(self) -> dict[str, int]:
        c = self._counters
        d = self._decoder
        c.frames, c.bytes_in, c.bytes_skipped = d.frames, d.bytes_in, d.bytes_skipped
        c.checksum_failures, c.length_errors = d.checksum_failures, d.length_errors
        c.frames_rejected, c.false_headers = d.rejected, d.false_headers
        return asdict(c) | asdict(self._sample_counters)

    def _plausible(self, bid: int, mid: int, length: int) -> bool:
        return mtdata_plausible(self._assembler, bid, mid, length)

    # ------------------------------------------------------------------ frame I/O

    async def _fill(self, timeout_s: float | None) -> None:
        if self._reading:
            raise RuntimeError("XbusMaster: two tasks are reading the transport (stop samples() first)")
        self._reading = True
        try:
            if timeout_s is None:
                data = await self.transport.read(4096)
            else:
                async with asyncio.timeout(max(timeout_s, 0.0)):
                    data = await self.transport.read(4096)
        finally:
            self._reading = False
        t_ns = time.monotonic_ns()
        for f in self._decoder.feed(data):
            self._pending.append((f, t_ns))

    async def _next_frame(self, deadline: float | None) -> tuple[Frame, int]:
        """The next frame and the host time its last byte was read; TimeoutError past ``deadline``."""
        while not self._pending:
            await self._fill(None if deadline is None else deadline - time.monotonic())
        return self._pending.popleft()

    async def _send(self, bid: int, mid: int, data: bytes = b"") -> None:
        await self.transport.write(encode_frame(bid, mid, data))

    async def _request(
        self,
        step: str,
        bid: int,
        mid: int,
        data: bytes = b"",
        *,
        timeout_s: float | None = None,
        attempts: int | None = None,
        errors_fatal: bool = True,
    ) -> Frame:
        """Send a message and wait for its reply (MID + 1 from the same BID), skipping whatever else
        arrives (MTData still streaming, stray acks). Error (0x42) raises XbusDeviceError.

        The decoder is eager meanwhile: a reply behind a false header (garbage claiming a long frame)
        comes out when it is complete, not when the claimed length has arrived, which on the quiet
        line of a device in Config is never (the request timed out on every try)."""
        self._decoder.eager = True
        try:
            return await self._exchange(step, bid, mid, data, timeout_s=timeout_s, attempts=attempts,
                                               errors_fatal=errors_fatal)
        finally:
            self._decoder.eager = False

    async def _exchange(
        self, step: str, bid: int, mid: int, data: bytes, *, timeout_s: float | None, attempts: int | None,
        errors_fatal: bool,
    ) -> Frame:
        reply = mid + 1
        attempts = attempts or self.retries
        timeout_s = timeout_s or self.ack_timeout_s
        for attempt in range(attempts):
            try:
                # a line that takes no more bytes (flow stopped, no Bluetooth credits) is a lost try
                async with asyncio.timeout(timeout_s):
                    await self._send(bid, mid, data)
            except TimeoutError:
                continue
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    frame, _ = await self._next_frame(deadline)
                except TimeoutError:
                    break
                if frame.mid == reply and frame.bid == bid:
                    return frame
                if frame.mid == MID.ERROR:
                    self._counters.device_errors += 1
                    err = _error_of(frame)
                    if errors_fatal and frame.bid in (bid, BID_MASTER):
                        raise XbusDeviceError(err[0], err[1], step)
                    continue
                if frame.mid == MID.WAKEUP:
                    # a freshly powered (or reset) XM: acknowledge to keep it in Config
                    await self._send(BID_MASTER, MID.WAKEUP_ACK)
                    continue
                self._counters.other_frames += 1
            if attempt + 1 < attempts:
                # random back-off: do not keep colliding with a device that is busy streaming
                await asyncio.sleep(self._rng.uniform(0.005, 0.03) * (attempt + 1))
        raise XbusTimeout(step, f"no reply (MID 0x{reply:02X}) from BID 0x{bid:02X} after "
                                f"{attempts} attempt(s) of {timeout_s:g} s")

    # ------------------------------------------------------------------ start-up

    async def goto_config(self) -> None:
        await self._request("GoToConfig", BID_MASTER, MID.GOTO_CONFIG, errors_fatal=False)
        self.state = _CONFIG

    async def start(self) -> BusInfo:
        """Configure the bus and start measuring; returns what was found."""
        await self.goto_config()
        self._assembler = None  # MTData still arriving in some earlier layout is not judged by it
        dids, power_switched_on = await self.init_bus()
        await self._configuration("ReqConfiguration")
        await self._request("SetPeriod", BID_MASTER, MID.PERIOD, u16(self.period))
        error_mode = await self._set_error_mode()
        for k in range(1, len(dids) + 1):
            await self._request(f"SetOutputMode (BID {k})", k, MID.OUTPUT_MODE, u16(self.output_mode))
            await self._request(f"SetOutputSettings (BID {k})", k, MID.OUTPUT_SETTINGS,
                                u32(self.output_settings.value))
        cfg = await self._configuration("ReqConfiguration (final)")
        if cfg.dids != tuple(dids):
            raise XbusError(f"ReqConfiguration: devices {_hex(cfg.dids)} differ from InitBus {_hex(dids)}")
        if cfg.period != self.period:
            raise XbusError(f"ReqConfiguration: period {cfg.period} was not set to {self.period}")
        try:
            layout = XMLayout.from_configuration(cfg)
        except ValueError as e:
            raise XbusError(f"ReqConfiguration: {e}") from None
        # the layout is known before GoToMeasurement: the MTData that arrives in one read with its ack
        # is decoded (``accept``) by this layout, not refused by the previous run's
        self._assembler = SampleAssembler(layout, tuple(dids), self.rate_hz, self._sample_counters)
        await self._request("GoToMeasurement", BID_MASTER, MID.GOTO_MEASUREMENT)
        self.info = BusInfo(cfg.master_did, tuple(dids), cfg, self.rate_hz, layout, error_mode,
                            power_switched_on)
        self.state = _MEASUREMENT
        return self.info

    async def init_bus(self) -> tuple[tuple[int, ...], bool]:
        """InitBus (in Config) -> (the DIDs, whether the bus power had to be switched on). An XM whose
        bus power is off (Error 1: switched off by another tool, or to spare its battery) gets
        SetBusPower 1, and the bus is scanned again once the MTx have started (a scan that finds none
        yet is repeated). Raises XbusDeviceError, XbusTimeout, XbusError (no MTx)."""
        try:
            dids = await self._scan("InitBus")
        except XbusDeviceError as e:
            if e.code != _BUS_POWER_OFF:
                raise
            await self._request("SetBusPower", BID_MASTER, MID.BUS_POWER, u16(1))
            step = "InitBus (bus power switched on)"
            for scan in range(1, _SCANS_AFTER_POWER_ON + 1):
                await asyncio.sleep(_MTX_START_S)
                try:
                    dids = await self._scan(step)
                except XbusDeviceError as e:
                    if e.code not in _SCAN_FAILURES or scan == _SCANS_AFTER_POWER_ON:
                        raise
                    continue
                if dids:
                    return dids, True
            raise XbusError(f"{step}: {_NO_MTX}") from None
        if not dids:
            raise XbusError(f"InitBus: {_NO_MTX}")
        return dids, False

    async def _scan(self, step: str) -> tuple[int, ...]:
        """One InitBus: the DIDs it found (possibly none)."""
        f = await self._request(step, BID_MASTER, MID.INIT_BUS, timeout_s=self.init_bus_timeout_s)
        try:
            return parse_init_bus_results(f.data)
        except ValueError as e:
            raise XbusError(f"{step}: {e}") from None

    async def _set_error_mode(self) -> int | None:
        """SetErrorMode 1 of the XM (the module docstring says why); None if it refuses (Error 4) or,
        answering everything else, ignores it: the bus is then used in whatever mode it has."""
        try:
            await self._request("SetErrorMode (XM)", BID_MASTER, MID.XM_ERROR_MODE, u16(ERROR_MODE_COUNT))
        except XbusDeviceError as e:
            if e.code != 4:
                raise
            return None
        except XbusTimeout:
            return None
        return ERROR_MODE_COUNT

    async def request(self, step: str, bid: int, mid: int, data: bytes = b"", *,
                      timeout_s: float | None = None, attempts: int | None = None) -> Frame:
        """One request and its reply, with the driver's retries and resynchronisation, for a tool that
        asks what start() does not (tracker probe: ReqDID, ReqFWRev ... in Config). Raises
        XbusTimeout, XbusDeviceError."""
        return await self._request(step, bid, mid, data, timeout_s=timeout_s, attempts=attempts)

    async def read_configuration(self) -> Configuration:
        """ReqConfiguration, parsed (in Config, after InitBus). Raises XbusTimeout, XbusError."""
        return await self._configuration("ReqConfiguration")

    async def _configuration(self, step: str) -> Configuration:
        f = await self._request(step, BID_MASTER, MID.REQ_CONFIGURATION)
        try:
            return parse_configuration(f.data)
        except ValueError as e:
            raise XbusError(f"{step}: {e}") from None

    async def stop(self) -> None:
        """Return the XM to Config (it stops streaming)."""
        if self.state == _CLOSED:
            return
        await self.goto_config()

    async def close(self) -> None:
        self.state = _CLOSED
        await self.transport.close()

    async def change_baudrate(self, baud: int) -> None:
        """SetBaudrate, Reset, reopen the port at the new rate; leaves the XM in Config (call start()).

        Only over a line whose speed the host sets (serial://, pty://, tty://, a device path): over
        tcp:// or rfcomm:// the far end of the link stays at the old rate, so XbusError, naming the
        transport, before anything is sent (it sent SetBaudrate and Reset, then failed to reopen, and
        the XM was left at a rate nothing listened at)."""
        code = baud_to_code(baud)
        try:
            url = with_baud(self.transport.url, baud)
        except TransportError as e:
            raise XbusError(f"change_baudrate ({type(self.transport).__name__}): {e}") from None
        await self.goto_config()
        await self._request("SetBaudrate", BID_MASTER, MID.BAUDRATE, bytes((code,)))
        await self._request("Reset", BID_MASTER, MID.RESET)
        await self.transport.close()
        self.transport = await self._reopen(url)
        self._decoder = _carry(self._decoder)
        self._pending.clear()
        self.info = None
        await self.goto_config()

    # ------------------------------------------------------------------ measurement

    async def samples(self) -> AsyncIterator[BusSample]:
        """Bus samples until ``stop()``; raises XbusDeviceError on a device Error, XbusTimeout when no
        sample comes for ``data_timeout_s``, TransportClosed when the link goes away.

        Only samples restart the data timeout: a link that keeps sending other frames (acks, stray
        frames, garbage that decodes, MTData of another layout) but no samples times out as a silent
        one does. It restarts when the consumer asks for the next sample, so the consumer's own time
        does not count."""
        if self.state != _MEASUREMENT or self.info is None:
            raise XbusError("samples(): the XM is not measuring (call start() first)")
        timeout_s = self.data_timeout_s
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        others = 0  # frames since the last sample
        while self.state == _MEASUREMENT:
            try:
                frame, t_ns = await self._next_frame(deadline)
            except TimeoutError:
                extra = f" ({others} other frame(s), no sample)" if others else ""
                raise XbusTimeout("measurement", f"no MTData for {timeout_s:g} s{extra}") from None
            if frame.mid == MID.MTDATA and frame.bid == BID_MASTER:
                assert self._assembler is not None
                s = self._assembler.sample(frame.data, t_ns)
                if s is not None:
                    yield s
                    others = 0
                    deadline = None if timeout_s is None else time.monotonic() + timeout_s
                    continue
            elif frame.mid == MID.ERROR:
                self._counters.device_errors += 1
                code, bid = _error_of(frame)
                if code not in TIMER_OVERFLOW_CODES:
                    raise XbusDeviceError(code, bid, "measurement")
                # an instant missed (error mode 2; in mode 3 the XM stops too, and the data timeout
                # then says so): the counter's jump shows the gap in the next sample
                self._counters.missed_instants += 1
            elif frame.mid == MID.WAKEUP:
                self.state = _CONFIG
                raise XbusError("measurement: the XM sent WakeUp (it was reset or lost power)")
            else:
                self._counters.other_frames += 1
            others += 1  # not a sample (a stale or duplicate MTData, or another frame): no restart


def _error_of(frame: Frame) -> tuple[int, int | None]:
    try:
        e = parse_error(frame.data)
        return e.code, e.bid if e.bid is not None else frame.bid
    except ValueError:
        return (frame.data[0] if frame.data else 0), frame.bid


def _carry(old: FrameDecoder) -> FrameDecoder:
    """A fresh decoder (nothing held back from the old port) that keeps the counters and the hook."""
    new = FrameDecoder(old.max_data_length)
    new.frames, new.bytes_in, new.bytes_skipped = old.frames, old.bytes_in, old.bytes_skipped
    new.checksum_failures, new.length_errors = old.checksum_failures, old.length_errors
    new.accept, new.rejected = old.accept, old.rejected
    new.eager, new.false_headers = old.eager, old.false_headers
    return new


def _hex(dids) -> str:
    return "[" + ", ".join(f"0x{d:08X}" for d in dids) + "]"
