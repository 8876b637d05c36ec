"""A simulated Xbus Master with N MTx, serving the real protocol on a pseudo-terminal.

The real driver and the real pyserial path talk to it exactly as to hardware: open ``sim.url`` (or
``sim.path``, a symlink that stays valid when the pty is re-created after a simulated disconnect).
It answers every message with the ack, value or Error a real XM gives (Error 4 for unknown or
malformed messages, 3 for an invalid period, 26 when the outputs would exceed the payload limit,
2 before InitBus, 25 for an MTx gone from the bus ...), sends WakeUp at power-up and streams MTData
at the configured period, paced by ``time.monotonic`` (no drift) or as fast as the reader takes it.

Sample n = counter0 + k (k = 0, 1, ... since GoToMeasurement; the counter sent is n & 0xFFFF) comes
from ``sample_source(n) -> (acc (N,3), gyr (N,3), mag (N,3)[, orientation (N,4|3|9)])``;
``on_tick(n)`` is called just before (the simulated coil board counts these as sync-out pulses).

Behaviour the sources do not settle, chosen here: an MTx with its own timestamp bit set adds its own
uint16 counter to its block (and the data length says so); an MTx that drops off the bus during
measurement makes the XM send Error 29 with its BID and return to Config; after a disconnect the XM
comes back powered up afresh (Config, WakeUp sent).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import random
import shutil
import tempfile
import termios
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_protocol.xbus import (
    BID_MASTER,
    MID,
    XM_MAX_PAYLOAD,
    Frame,
    FrameDecoder,
    checksum,
    encode_frame,
)
from firmware_protocol.xbus_messages import (
    BAUD_FROM_CODE,
    BlockLayout,
    Configuration,
    DeviceConfig,
    MTDataBlock,
    OutputMode,
    XMLayout,
    build_configuration,
    build_device_id,
    build_error,
    build_init_bus_results,
    u16,
    u32,
)

MIN_PERIOD = 225  # 512 Hz, the fastest an MTx samples
FACTORY_PERIOD = 1152  # 100 Hz
FACTORY_MODE = int(OutputMode.CALIBRATED)
FACTORY_SETTINGS = 0x00000001  # sample counter on: the driver must clear it on an Xbus
_SYNC_MODES = {0x00, 0x01, 0x10, 0x20, 0x40}
_OFF, _CONFIG, _MEASUREMENT = "off", "config", "measurement"
_HIGH_WATER = 8192  # bytes queued before the as-fast-as-possible stream waits for the reader


@dataclass
class SimFaults:
    """Faults to inject; change the fields at any time (they are read as the stream goes).

    Sample numbers are n (the unwrapped counter). ``drop``/``corrupt``: the instant is sampled (on_tick
    is called) but its frame is not sent / is sent with a wrong checksum, so the counter jumps.
    """

    garbage_every: int = 0  # garbage before every k-th MTData frame (0: never)
    garbage_bytes: int = 24  # at most this many random bytes per burst
    garbage_preambles: bool = True  # bursts also hold stray preambles: whole frames with a bad checksum
    corrupt: set[int] = field(default_factory=set)
    corrupt_every: int = 0
    drop: set[int] = field(default_factory=set)
    # instants the XM itself misses (a timer overflow): what follows is its error mode's (0 the
    # counter skips nothing, 1 it jumps, 2 also an Error 30, 3 an Error 30 and back to Config)
    missed: set[int] = field(default_factory=set)
    duplicate: set[int] = field(default_factory=set)
    stall: dict[int, float] = field(default_factory=dict)  # before sample n: send nothing for T s
    disconnect: dict[int, float | None] = field(default_factory=dict)  # before n: close; back after T s
    drop_device: dict[int, int] = field(default_factory=dict)  # at sample n the MTx at BID b leaves
    silent_mids: set[int] = field(default_factory=set)  # messages the XM ignores (a mute device)
    refused_mids: set[int] = field(default_factory=set)  # answered Error 4 (firmware without them)
    # from sample n on, a stray frame (an unasked BatteryLevel) instead of each MTData: the line stays
    # busy with frames, but no sample comes
    stray_instead_from: int | None = None
    seed: int = 0


@dataclass
class SimMTx:
    did: int
    output_mode: int = FACTORY_MODE
    output_settings: int = FACTORY_SETTINGS
    error_mode: int = 1
    present: bool = True

    @property
    def layout(self) -> BlockLayout:
        return BlockLayout(self.output_mode, self.output_settings)


@dataclass
class SimStats:
    frames_received: int = 0
    replies_sent: int = 0
    errors_sent: int = 0
    samples_produced: int = 0  # instants (k), including dropped ones
    mtdata_sent: int = 0
    dropped: int = 0
    missed: int = 0  # instants the XM missed (SimFaults.missed)
    corrupted: int = 0
    duplicated: int = 0
    garbage_bytes: int = 0
    strays: int = 0  # stray frames sent instead of MTData (SimFaults.stray_instead_from)
    bytes_sent: int = 0
    bytes_discarded: int = 0  # not delivered: baud mismatch, realtime overflow, disconnect
    disconnects: int = 0


class SimulatedXbusMaster:
    def __init__(
        self,
        dids: tuple[int, ...] | list[int],
        sample_source: Callable[[int], tuple] | object,
        *,
        master_did: int = 0x00500321,
        counter0: int = 0,
        realtime: bool = True,
        on_tick: Callable[[int], None] | None = None,
        faults: SimFaults | None = None,
        period: int = FACTORY_PERIOD,
        duration_s: float | None = None,
        max_samples: int | None = None,
        baudrate: int | None = None,
        power_up_measurement: bool = False,
        wakeup_window_s: float = 0.0,
        payload_limit: int = XM_MAX_PAYLOAD,
        output_mode: int = FACTORY_MODE,
        output_settings: int = FACTORY_SETTINGS,
        temperature_c: float = 25.0,
        battery_level: int = 200,
    ) -> None:
        if not dids:
            raise ValueError("SimulatedXbusMaster: at least one MTx DID")
        self.devices = [SimMTx(d, output_mode, output_settings) for d in dids]
        if callable(sample_source):
            self._source = sample_source
        elif hasattr(sample_source, "__next__"):
            it = sample_source
            self._source = lambda n: next(it)  # type: ignore[arg-type]
        else:
            raise TypeError("sample_source must be a callable source(n) or an iterator")
        self.master_did = master_did
        self.counter0 = counter0
        self.realtime = realtime
        self.on_tick = on_tick
        self.faults = faults or SimFaults()
        self.period = period
        self.duration_s = duration_s
        self.max_samples = max_samples
        self.baudrate = baudrate  # None: accept whatever the host opens with
        self.power_up_measurement = power_up_measurement
        self.wakeup_window_s = wakeup_window_s
        self.payload_limit = payload_limit
        self.temperature_c = temperature_c
        self.battery_level = battery_level
        self.stats = SimStats()
        self.state = _OFF
        self.bus: list[SimMTx] = []  # BID k is bus[k - 1]; empty until InitBus
        self.bus_power = True
        self.mtx_start_s = 0.0  # after SetBusPower 1, InitBus finds no MTx for this long (they start)
        self._powered_at = -math.inf
        self.error_mode = 1
        self.sync_mode = 0
        self.pending_baud_code: int | None = None
        self.finished = asyncio.Event()  # max_samples / duration streamed
        self._rng = random.Random(self.faults.seed)
        self._dir = Path(tempfile.mkdtemp(prefix="sim-xbus-"))
        self.path = self._dir / "xm"
        self._master: int | None = None
        self._slave: int | None = None
        self._decoder = FrameDecoder()
        self._out = bytearray()
        self._writing = False
        self._drained: asyncio.Event | None = None
        self._stall_until = 0.0
        self._stall_timer: asyncio.TimerHandle | None = None
        self._stream_task: asyncio.Task | None = None
        self._tasks: set[asyncio.Task] = set()
        self._wakeup_acked = False
        self._loop: asyncio.AbstractEventLoop | None = None

    # ------------------------------------------------------------------ life cycle

    @property
    def url(self) -> str:
        return f"serial://{self.path}" + (f"?baud={self.baudrate}" if self.baudrate else "")

    @property
    def pty_name(self) -> str | None:
        return os.ttyname(self._slave) if self._slave is not None else None

    async def start(self) -> SimulatedXbusMaster:
        self._loop = asyncio.get_running_loop()
        self._drained = asyncio.Event()
        self._open_pty()
        self._power_up()
        return self

    async def stop(self) -> None:
        self._stop_stream()
        for t in list(self._tasks):
            t.cancel()
        for t in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._close_pty()
        self.state = _OFF
        shutil.rmtree(self._dir, ignore_errors=True)

    async def __aenter__(self) -> SimulatedXbusMaster:
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    def _spawn(self, coro) -> asyncio.Task:
        t = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)
        return t

    def _open_pty(self) -> None:
        m, s = os.openpty()
        tty.setraw(s, termios.TCSANOW)  # no echo, no line discipline: bytes pass as they are
        os.set_blocking(m, False)
        self._master, self._slave = m, s
        self._decoder = FrameDecoder()
        self._out.clear()
        tmp = self._dir / f".xm-{os.getpid()}-{m}"
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(s))
        os.replace(tmp, self.path)  # atomic re-point: a reader never sees the link missing
        assert self._loop is not None
        self._loop.add_reader(m, self._on_readable)

    def _close_pty(self) -> None:
        if self._master is None:
            return
        loop = self._loop
        assert loop is not None
        loop.remove_reader(self._master)
        if self._writing:
            loop.remove_writer(self._master)
            self._writing = False
        self.stats.bytes_discarded += len(self._out)
        self._out.clear()
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = None
        if self._drained is not None:
            self._drained.set()

    def _power_up(self) -> None:
        """What the XM does when powered (or reset): WakeUp, then Config if acknowledged in time, else
        straight into measurement with its stored settings when ``power_up_measurement``."""
        self.state = _CONFIG
        self._wakeup_acked = False
        self.bus = []
        self._emit(encode_frame(BID_MASTER, MID.WAKEUP))
        if self.power_up_measurement:
            self._spawn(self._wakeup_window())

    async def _wakeup_window(self) -> None:
        await asyncio.sleep(self.wakeup_window_s)
        if not self._wakeup_acked and self.state == _CONFIG:
            self.bus = [d for d in self.devices if d.present]
            self._start_stream()

    def disconnect(self, reconnect_after_s: float | None = None) -> None:
        """Unplug: close the pty (the host's reads fail); plug back in after ``reconnect_after_s``."""
        self.stats.disconnects += 1
        self._stop_stream(from_stream=True)
        self._close_pty()
        self.state = _OFF
        if reconnect_after_s is not None:
            self._spawn(self._reconnect(reconnect_after_s))

    async def _reconnect(self, after_s: float) -> None:
        await asyncio.sleep(after_s)
        self._open_pty()
        self._power_up()

    def stall_now(self, seconds: float) -> None:
        """Send nothing for ``seconds`` (what is produced meanwhile is held and sent afterwards)."""
        self._stall_until = max(self._stall_until, time.monotonic() + seconds)

    def drop_device_now(self, bid: int) -> None:
        """The MTx at ``bid`` falls off the bus."""
        if 1 <= bid <= len(self.bus):
            self.bus[bid - 1].present = False
            if self.state == _MEASUREMENT:
                self._stop_stream(from_stream=True)
                self.state = _CONFIG
                self._error(BID_MASTER, 29, bid)

    # ------------------------------------------------------------------ output

    def _emit(self, data: bytes) -> None:
        if self._master is None:
            self.stats.bytes_discarded += len(data)
            return
        self._out += data
        self._flush()

    def _flush(self) -> None:
        m = self._master
        if m is None:
            return
        loop = self._loop
        assert loop is not None
        now = time.monotonic()
        if now < self._stall_until:
            if self._writing:
                loop.remove_writer(m)
                self._writing = False
            if self._stall_timer is None:
                self._stall_timer = loop.call_later(self._stall_until - now, self._end_stall)
            return
        if self._out and self.baudrate is not None and not self._baud_matches():
            # the host listens at another rate: it would see only framing errors
            self.stats.bytes_discarded += len(self._out)
            self._out.clear()
        while self._out:
            try:
                n = os.write(m, self._out[:65536])
            except BlockingIOError:
                break
            except OSError:
                self.stats.bytes_discarded += len(self._out)
                self._out.clear()
                break
            self.stats.bytes_sent += n
            del self._out[:n]
        if self._out and not self._writing:
            loop.add_writer(m, self._flush)
            self._writing = True
        elif not self._out and self._writing:
            loop.remove_writer(m)
            self._writing = False
        if len(self._out) < _HIGH_WATER and self._drained is not None:
            self._drained.set()

    def _end_stall(self) -> None:
        self._stall_timer = None
        self._flush()

    def _baud_matches(self) -> bool:
        assert self._master is not None
        speed = getattr(termios, f"B{self.baudrate}", None)
        try:
            return speed is None or termios.tcgetattr(self._master)[5] == speed
        except termios.error:
            return True

    def _reply(self, bid: int, mid: int, data: bytes = b"") -> None:
        self.stats.replies_sent += 1
        self._emit(encode_frame(bid, mid, data))

    def _error(self, bid: int, code: int, failing_bid: int | None = None) -> None:
        self.stats.errors_sent += 1
        self._emit(encode_frame(bid, MID.ERROR, build_error(code, failing_bid)))

    # ------------------------------------------------------------------ input

    def _on_readable(self) -> None:
        m = self._master
        if m is None:
            return
        try:
            data = os.read(m, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # no slave open at the moment; the next open brings new data
        for frame in self._decoder.feed(data):
            self.stats.frames_received += 1
            self._handle(frame)

    def _handle(self, f: Frame) -> None:
        if f.mid == MID.WAKEUP_ACK:
            self._wakeup_acked = True
            return
        if f.mid in self.faults.silent_mids or self.state == _OFF:
            return
        if f.mid in self.faults.refused_mids:
            return self._error(f.bid if 1 <= f.bid <= len(self.bus) else BID_MASTER, 4)
        if f.bid == BID_MASTER:
            self._handle_master(f.mid, f.data)
        elif 1 <= f.bid <= len(self.bus):
            self._handle_mtx(f.bid, self.bus[f.bid - 1], f.mid, f.data)
        elif not self.bus and 1 <= f.bid <= len(self.devices):
            self._error(f.bid, 2)  # bus not initialised: no BIDs assigned yet
        # any other BID: nobody on the bus answers to it

    def _handle_master(self, mid: int, data: bytes) -> None:
        FF = BID_MASTER
        n = len(data)
        if mid == MID.GOTO_CONFIG:
            self._stop_stream()
            self.state = _CONFIG
            return self._reply(FF, MID.GOTO_CONFIG_ACK)
        if mid == MID.RESET:
            self._stop_stream()
            self._reply(FF, MID.RESET_ACK)
            if self.pending_baud_code is not None:
                self.baudrate = BAUD_FROM_CODE[self.pending_baud_code]
                self.pending_baud_code = None
            self.state = _OFF
            assert self._loop is not None
            self._loop.call_later(0.02, self._power_up)  # it reboots, then says WakeUp
            return
        if mid == MID.XM_POWER_OFF:
            self._stop_stream()
            self.state = _OFF
            return
        if self.state == _MEASUREMENT:
            return self._error(FF, 4)  # only GoToConfig and Reset are valid while measuring
        if mid == MID.GOTO_MEASUREMENT and n == 0:
            if not self.bus_power:
                return self._error(FF, 1)
            if not self.bus:
                return self._error(FF, 2)
            if self._payload_size() > self.payload_limit:
                return self._error(FF, 26)
            self._reply(FF, MID.GOTO_MEASUREMENT_ACK)
            return self._start_stream()
        if mid == MID.REQ_DID and n == 0:
            return self._reply(FF, MID.DEVICE_ID, build_device_id(self.master_did))
        if mid == MID.INIT_BUS and n == 0:
            if not self.bus_power:
                return self._error(FF, 1)
            starting = time.monotonic() - self._powered_at < self.mtx_start_s
            self.bus = [] if starting else [d for d in self.devices if d.present]
            if not self.bus:
                return self._error(FF, 16)
            return self._reply(FF, MID.INIT_BUS_RESULTS, build_init_bus_results([d.did for d in self.bus]))
        if mid == MID.BUS_POWER:
            if n == 0:
                return self._reply(FF, MID.BUS_POWER_ACK, u16(int(self.bus_power)))
            if n == 2 and data in (b"\x00\x00", b"\x00\x01"):
                was, self.bus_power = self.bus_power, data == b"\x00\x01"
                if not self.bus_power:
                    self.bus = []
                elif not was:
                    self._powered_at = time.monotonic()
                return self._reply(FF, MID.BUS_POWER_ACK)
            return self._error(FF, 33 if n == 2 else 4)
        if mid == MID.REQ_DATA_LENGTH and n == 0:
            return self._reply(FF, MID.DATA_LENGTH, u16(self._payload_size()))
        if mid == MID.REQ_CONFIGURATION and n == 0:
            return self._reply(FF, MID.CONFIGURATION, build_configuration(self.configuration()))
        if mid == MID.PERIOD:
            if n == 0:
                return self._reply(FF, MID.PERIOD_ACK, u16(self.period))
            if n == 2:
                p = int.from_bytes(data, "big")
                if p < MIN_PERIOD:
                    return self._error(FF, 3)
                self.period = p
                return self._reply(FF, MID.PERIOD_ACK)
            return self._error(FF, 4)
        if mid == MID.REQ_FW_REV and n == 0:
            return self._reply(FF, MID.FW_REV, bytes((2, 6, 3)))
        if mid == MID.REQ_PRODUCT_CODE and n == 0:
            return self._reply(FF, MID.PRODUCT_CODE, b"XM-B-SIM".ljust(20))
        if mid == MID.BAUDRATE:
            if n == 0:
                code = self.pending_baud_code
                if code is None:
                    current = self.baudrate or 115200
                    code = next((c for c, b in BAUD_FROM_CODE.items() if b == current), 0x02)
                return self._reply(FF, MID.BAUDRATE_ACK, bytes((code,)))
            if n == 1:
                if data[0] not in BAUD_FROM_CODE:
                    return self._error(FF, 32)
                self.pending_baud_code = data[0]
                return self._reply(FF, MID.BAUDRATE_ACK)
            return self._error(FF, 4)
        if mid == MID.XM_ERROR_MODE:
            return self._value16(FF, MID.XM_ERROR_MODE_ACK, data, "error_mode", self, range(4))
        if mid == MID.SYNC_MODE:
            if n == 0:
                return self._reply(FF, MID.SYNC_MODE_ACK, bytes((self.sync_mode,)))
            if n == 1:
                if data[0] not in _SYNC_MODES:
                    return self._error(FF, 33)
                self.sync_mode = data[0]
                return self._reply(FF, MID.SYNC_MODE_ACK)
            return self._error(FF, 4)
        if mid == MID.REQ_BATTERY_LEVEL and n == 0:
            return self._reply(FF, MID.BATTERY_LEVEL, bytes((self.battery_level,)))
        return self._error(FF, 4)

    def _value16(self, bid, ack, data, attr, obj, valid) -> None:
        if len(data) == 0:
            return self._reply(bid, ack, u16(getattr(obj, attr)))
        if len(data) == 2:
            v = int.from_bytes(data, "big")
            if v not in valid:
                return self._error(bid, 33)
            setattr(obj, attr, v)
            return self._reply(bid, ack)
        return self._error(bid, 4)

    def _handle_mtx(self, bid: int, dev: SimMTx, mid: int, data: bytes) -> None:
        n = len(data)
        if not dev.present:
            return self._error(BID_MASTER, 25, bid)
        if self.state == _MEASUREMENT:
            return self._error(bid, 4)
        if mid == MID.OUTPUT_MODE:
            if n == 0:
                return self._reply(bid, MID.OUTPUT_MODE_ACK, u16(dev.output_mode))
            if n == 2:
                mode = int.from_bytes(data, "big")
                try:
                    BlockLayout(mode, dev.output_settings)
                except ValueError:
                    return self._error(bid, 33)
                dev.output_mode = mode
                return self._reply(bid, MID.OUTPUT_MODE_ACK)
            return self._error(bid, 4)
        if mid == MID.OUTPUT_SETTINGS:
            if n == 0:
                return self._reply(bid, MID.OUTPUT_SETTINGS_ACK, u32(dev.output_settings))
            if n == 4:
                dev.output_settings = int.from_bytes(data, "big")
                return self._reply(bid, MID.OUTPUT_SETTINGS_ACK)
            return self._error(bid, 4)
        if mid == MID.ERROR_MODE:
            return self._value16(bid, MID.ERROR_MODE_ACK, data, "error_mode", dev, range(4))
        if mid == MID.REQ_DID and n == 0:
            return self._reply(bid, MID.DEVICE_ID, build_device_id(dev.did))
        if mid == MID.REQ_DATA_LENGTH and n == 0:
            return self._reply(bid, MID.DATA_LENGTH, u16(dev.layout.size))
        if mid == MID.REQ_FW_REV and n == 0:
            return self._reply(bid, MID.FW_REV, bytes((2, 5, 0)))
        if mid == MID.REQ_PRODUCT_CODE and n == 0:
            return self._reply(bid, MID.PRODUCT_CODE, b"MTx-49A53G25".ljust(20))
        return self._error(bid, 4)

    # ------------------------------------------------------------------ configuration

    def _payload_size(self) -> int:
        return 2 + sum(d.layout.size for d in self.bus)

    def configuration(self) -> Configuration:
        return Configuration(
            master_did=self.master_did,
            period=self.period,
            devices=tuple(
                DeviceConfig(d.did, d.layout.size, d.output_mode, d.output_settings) for d in self.bus
            ),
        )

    # ------------------------------------------------------------------ streaming

    def _start_stream(self) -> None:
        self._stop_stream()
        self.state = _MEASUREMENT
        self.finished.clear()
        self._stream_task = self._spawn(self._stream())

    def _stop_stream(self, from_stream: bool = False) -> None:
        t = self._stream_task
        self._stream_task = None
        if t is not None and not t.done():
            if from_stream and t is asyncio.current_task():
                return  # the stream loop sees the state change and ends by itself
            t.cancel()

    def _limit(self) -> int | None:
        limits = [m for m in (self.max_samples,) if m is not None]
        if self.duration_s is not None:
            limits.append(round(self.duration_s * 115200 / self.period))
        return min(limits) if limits else None

    def _values(self, n: int) -> list[MTDataBlock]:
        out = self._source(n)
        acc, gyr, mag = (np.asarray(a, dtype=float) for a in out[:3])
        ori = np.asarray(out[3], dtype=float) if len(out) > 3 else None
        blocks = []
        for dev in self.bus:
            i = self.devices.index(dev)
            layout = dev.layout
            kw: dict = {}
            names = layout.offsets
            if "acc_mps2" in names:
                kw["acc_mps2"] = tuple(acc[i].tolist())
            if "gyr_radps" in names:
                kw["gyr_radps"] = tuple(gyr[i].tolist())
            if "mag_norm" in names:
                kw["mag_norm"] = tuple(mag[i].tolist())
            if "temperature_c" in names:
                kw["temperature_c"] = self.temperature_c
            if "orientation" in names:
                count = names["orientation"][1]
                if ori is not None and ori.shape[-1] == count:
                    kw["orientation"] = tuple(ori[i].tolist())
                else:
                    kw["orientation"] = {4: (1.0, 0.0, 0.0, 0.0), 3: (0.0, 0.0, 0.0)}.get(
                        count, (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
            if "status" in names:
                kw["status"] = 0
            if "counter" in names:
                kw["counter"] = n & 0xFFFF
            if "raw" in names:
                kw["raw"] = (32768,) * 10
            blocks.append(MTDataBlock(**kw))
        return blocks

    def _garbage(self) -> bytes:
        rng = self._rng
        k = rng.randint(1, max(1, self.faults.garbage_bytes))
        junk = bytes(b if b != 0xFA else 0x00 for b in rng.randbytes(k))
        if self.faults.garbage_preambles:
            # a stray preamble: a whole frame whose checksum is wrong; the decoder must drop one byte
            # and find the real frame after it
            body = bytes(b if b != 0xFA else 0x01 for b in rng.randbytes(rng.randint(0, 8)))
            header = bytes((rng.choice((0xFF, 0x01, 0x02)), rng.choice((0x32, 0x31, 0x0D)), len(body)))
            bad = (checksum(header + body) + 1 + rng.randrange(254)) & 0xFF
            if bad == 0xFA:
                bad = (bad + 1) & 0xFF
            junk = junk[: k // 2] + b"\xfa" + header + body + bytes((bad,)) + junk[k // 2:]
        self.stats.garbage_bytes += len(junk)
        return junk

    async def _stream(self) -> None:
        period_s = self.period / 115200
        layout = XMLayout([d.layout for d in self.bus])
        limit = self._limit()
        f = self.faults
        t0 = time.monotonic()
        k = 0
        uncounted = 0  # missed instants the counter skipped (error mode 0)
        assert self._drained is not None
        while self.state == _MEASUREMENT and (limit is None or k < limit):
            n = self.counter0 + k
            if n in f.stall:
                self.stall_now(f.stall[n])
            if n in f.disconnect:
                self.disconnect(f.disconnect[n])
                return
            if n in f.drop_device:
                self.drop_device_now(f.drop_device[n])
                if self.state != _MEASUREMENT:
                    return
            if self.realtime:
                delay = t0 + k * period_s - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                elif k % 8 == 7:
                    # behind (a loaded machine, a stopped process): catching up, still let the rest
                    # of the loop run (the daemon's reader, its status, its signal handlers)
                    await asyncio.sleep(0)
                if len(self._out) > (1 << 20):  # nobody reads: a real serial line loses it too
                    self.stats.bytes_discarded += len(self._out)
                    self._out.clear()
            else:
                while len(self._out) >= _HIGH_WATER and self._master is not None:
                    self._drained.clear()
                    await self._drained.wait()
                if k % 32 == 31:
                    await asyncio.sleep(0)  # let the reader side of the loop run
            if self.state != _MEASUREMENT:
                return
            if self.on_tick is not None:
                self.on_tick(n)
            k += 1
            self.stats.samples_produced += 1
            if n in f.missed:
                self.stats.missed += 1
                if self.error_mode == 0:
                    uncounted += 1  # the counter does not count the instant: the gap is hidden
                elif self.error_mode >= 2:
                    self._error(BID_MASTER, 30)
                    if self.error_mode == 3:
                        self.state = _CONFIG
                        self._stop_stream(from_stream=True)
                        return
                continue
            if n in f.drop:
                self.stats.dropped += 1
                continue
            if f.stray_instead_from is not None and n >= f.stray_instead_from:
                self._emit(encode_frame(BID_MASTER, MID.BATTERY_LEVEL, bytes((self.battery_level,))))
                self.stats.strays += 1
                continue
            frame = bytearray(encode_frame(BID_MASTER, MID.MTDATA,
                                           layout.build(n - uncounted, self._values(n))))
            if n in f.corrupt or (f.corrupt_every and k % f.corrupt_every == 0):
                frame[-1] ^= 0x5A
                self.stats.corrupted += 1
            if f.garbage_every and k % f.garbage_every == 0:
                self._emit(self._garbage())
            self._emit(bytes(frame))
            self.stats.mtdata_sent += 1
            if n in f.duplicate:
                self._emit(bytes(frame))
                self.stats.duplicated += 1
        if self.state == _MEASUREMENT:
            self.finished.set()
