"""Payload codecs of the Xbus messages an XM + MTx daemon needs (reference/xbus.md).

Everything is big-endian. MTData layouts are precompiled into ``struct.Struct`` objects once per
configuration, so decoding one XM frame is a single ``unpack`` call (7 MTx at 120 Hz, and replay at
more than 100x real time). Pure: no I/O, no numpy.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from enum import IntEnum, IntFlag

from firmware_protocol.xbus import EXTENDED_LENGTH, XM_MAX_PAYLOAD, error_meaning

# ---------------------------------------------------------------------------------------------------
# simple values

_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")

PERIOD_CLOCK_HZ = 115200  # SetPeriod counts in 1/115200 s: f = 115200 / period


def _need(data: bytes, n: int | tuple[int, ...], what: str) -> None:
    if len(data) not in ((n,) if isinstance(n, int) else n):
        raise ValueError(f"{what}: expected {n} data bytes, got {len(data)}")


def u16(value: int) -> bytes:
    return _U16.pack(value)


def u32(value: int) -> bytes:
    return _U32.pack(value)


def parse_u16(data: bytes, what: str = "uint16 value") -> int:
    _need(data, 2, what)
    return _U16.unpack(data)[0]


def parse_device_id(data: bytes) -> int:
    _need(data, 4, "DeviceID")
    return _U32.unpack(data)[0]


def build_device_id(did: int) -> bytes:
    return _U32.pack(did)


def parse_init_bus_results(data: bytes) -> tuple[int, ...]:
    """InitBusResults: the DIDs of the MTx found, in BID order (BID i + 1 for entry i)."""
    if len(data) % 4:
        raise ValueError(f"InitBusResults: {len(data)} data bytes is not a multiple of 4")
    return struct.unpack(f">{len(data) // 4}I", data)


def build_init_bus_results(dids: tuple[int, ...] | list[int]) -> bytes:
    return struct.pack(f">{len(dids)}I", *dids)


def rate_to_period(rate_hz: float) -> int:
    """The SetPeriod value for ``rate_hz`` (960 for 120 Hz). It must come out whole: the XM has no
    other clock, and a rounded period would silently give another rate."""
    if not rate_hz > 0:
        raise ValueError(f"sample rate {rate_hz} Hz must be positive")
    period = PERIOD_CLOCK_HZ / rate_hz
    p = round(period)
    if abs(period - p) > 1e-6 or not 1 <= p <= 0xFFFF:
        raise ValueError(f"sample rate {rate_hz:g} Hz is not 115200 / a whole period of 1..65535")
    return p


def wire_bits_per_s(payload_bytes: int, rate_hz: float, stop_bits: int = 2) -> float:
    """The line rate (bit/s) that one message of ``payload_bytes`` per sample needs: preamble, BID,
    MID, LEN and checksum around the payload (two more length bytes from 255 up), each byte framed
    by a start bit and ``stop_bits`` (xbus.md: (payload + 5) x 11 bits with the XM's two)."""
    overhead = 5 if payload_bytes < EXTENDED_LENGTH else 7
    return (payload_bytes + overhead) * (1 + 8 + stop_bits) * rate_hz


def period_to_rate(period: int) -> float:
    if not 1 <= period <= 0xFFFF:
        raise ValueError(f"sample period {period} must be 1..65535 (units of 1/115200 s)")
    return PERIOD_CLOCK_HZ / period


BAUD_CODES: dict[int, int] = {
    921600: 0x80,
    460800: 0x00,
    230400: 0x01,
    115200: 0x02,
    57600: 0x04,
    38400: 0x05,
    19200: 0x07,
    9600: 0x09,
}
BAUD_FROM_CODE: dict[int, int] = {code: baud for baud, code in BAUD_CODES.items()}


def baud_to_code(baud: int) -> int:
    try:
        return BAUD_CODES[baud]
    except KeyError:
        raise ValueError(f"baud rate {baud} not supported; use one of {sorted(BAUD_CODES)}") from None


def xm_baud_needed(n_mtx: int, rate_hz: float, stop_bits: int = 2) -> int | None:
    """The lowest Xbus Master baud rate whose line carries ``n_mtx`` MTx of calibrated data (what the
    tracker asks of each: acc, gyr, mag) at ``rate_hz``; None when none does."""
    need = wire_bits_per_s(XMLayout.uniform(n_mtx).size, rate_hz, stop_bits)
    return next((b for b in sorted(BAUD_CODES) if b >= need), None)


def code_to_baud(code: int) -> int:
    try:
        return BAUD_FROM_CODE[code]
    except KeyError:
        raise ValueError(f"unknown baud code 0x{code:02X}") from None


@dataclass(frozen=True, slots=True)
class XbusErrorInfo:
    """An Error (0x42) message: the code, and on an Xbus possibly the BID of the failing MTx."""

    code: int
    bid: int | None = None

    @property
    def meaning(self) -> str:
        return error_meaning(self.code)


def parse_error(data: bytes) -> XbusErrorInfo:
    _need(data, (1, 2), "Error")
    return XbusErrorInfo(data[0], data[1] if len(data) == 2 else None)


def build_error(code: int, bid: int | None = None) -> bytes:
    return bytes((code,)) if bid is None else bytes((code, bid))


def parse_fw_rev(data: bytes) -> tuple[int, int, int]:
    _need(data, 3, "FirmwareRev")
    return data[0], data[1], data[2]


def parse_product_code(data: bytes) -> str:
    return data.decode("ascii", errors="replace").rstrip(" \x00")


# ---------------------------------------------------------------------------------------------------
# output mode and settings


class OutputMode(IntFlag):
    TEMPERATURE = 0x0001
    CALIBRATED = 0x0002
    ORIENTATION = 0x0004
    STATUS = 0x0800
    RAW = 0x4000  # raw ADC data; not combinable with calibrated or orientation


class OrientationFormat(IntEnum):
    QUATERNION = 0
    EULER = 1
    MATRIX = 2


class NumberFormat(IntEnum):
    FLOAT32 = 0
    FIXED_12_20 = 1


@dataclass(frozen=True, slots=True)
class OutputSettings:
    """The OutputSettings bit field. ``sample_counter`` is the timestamp bits 1-0 = 01; on an Xbus
    Master it must be off (the XM adds one shared counter itself)."""

    sample_counter: bool = False
    orientation: OrientationFormat = OrientationFormat.QUATERNION
    acc: bool = True
    gyr: bool = True
    mag: bool = True
    number_format: NumberFormat = NumberFormat.FLOAT32
    other_bits: int = 0  # bits we do not interpret, kept so a round trip is exact

    @classmethod
    def from_value(cls, value: int) -> OutputSettings:
        # codes we do not interpret (timestamp 1x, orientation 11, number format 1x) and all other bits
        # are kept in other_bits, so from_value(v).value == v
        other = value & ~0x37F
        ts = value & 0x3
        if ts > 1:
            other |= ts
        ori = (value >> 2) & 0x3
        if ori == 3:
            other |= 0xC
        nf = (value >> 8) & 0x3
        if nf > 1:
            other |= nf << 8
        return cls(
            sample_counter=ts == 1,
            orientation=OrientationFormat(ori if ori != 3 else 0),
            acc=not value & 0x10,
            gyr=not value & 0x20,
            mag=not value & 0x40,
            number_format=NumberFormat(nf if nf <= 1 else 0),
            other_bits=other,
        )

    @property
    def value(self) -> int:
        v = self.other_bits
        if self.sample_counter:
            v |= 0x1
        v |= int(self.orientation) << 2
        if not self.acc:
            v |= 0x10
        if not self.gyr:
            v |= 0x20
        if not self.mag:
            v |= 0x40
        v |= int(self.number_format) << 8
        return v & 0xFFFFFFFF

    def without_timestamp(self) -> OutputSettings:
        return replace(self, sample_counter=False, other_bits=self.other_bits & ~0x3)


# ---------------------------------------------------------------------------------------------------
# Configuration (0x0D): 98 + 20 N bytes

_CFG_HEAD = struct.Struct(">IHHHHI8s8s64sH")  # 98 bytes
_CFG_DEV = struct.Struct(">IHHI8s")  # 20 bytes
assert _CFG_HEAD.size == 98 and _CFG_DEV.size == 20


@dataclass(frozen=True, slots=True)
class DeviceConfig:
    did: int
    data_length: int
    output_mode: int
    output_settings: int
    reserved: bytes = bytes(8)


@dataclass(frozen=True, slots=True)
class Configuration:
    master_did: int
    period: int
    skip_factor: int = 0
    syncin_mode: int = 0
    syncin_skip_factor: int = 0
    syncin_offset: int = 0
    date: bytes = bytes(8)
    time: bytes = bytes(8)
    reserved: bytes = bytes(64)
    devices: tuple[DeviceConfig, ...] = ()

    @property
    def rate_hz(self) -> float:
        return period_to_rate(self.period)

    @property
    def dids(self) -> tuple[int, ...]:
        return tuple(d.did for d in self.devices)

    def to_dict(self) -> dict:
        return {
            "master_did": f"0x{self.master_did:08X}",
            "period": self.period,
            "rate_hz": PERIOD_CLOCK_HZ / self.period if self.period else None,
            "skip_factor": self.skip_factor,
            "syncin_mode": self.syncin_mode,
            "syncin_skip_factor": self.syncin_skip_factor,
            "syncin_offset": self.syncin_offset,
            "devices": [
                {
                    "bid": i + 1,
                    "did": f"0x{d.did:08X}",
                    "data_length": d.data_length,
                    "output_mode": d.output_mode,
                    "output_settings": d.output_settings,
                }
                for i, d in enumerate(self.devices)
            ],
        }


def parse_configuration(data: bytes) -> Configuration:
    if len(data) < 98:
        raise ValueError(f"Configuration: {len(data)} data bytes, at least 98 needed")
    head = _CFG_HEAD.unpack_from(data)
    n = head[-1]
    if len(data) != 98 + 20 * n:
        raise ValueError(f"Configuration: {len(data)} data bytes, but {n} devices need {98 + 20 * n}")
    devices = tuple(DeviceConfig(*_CFG_DEV.unpack_from(data, 98 + 20 * i)) for i in range(n))
    return Configuration(*head[:-1], devices=devices)


def build_configuration(cfg: Configuration) -> bytes:
    out = bytearray(
        _CFG_HEAD.pack(cfg.master_did, cfg.period, cfg.skip_factor, cfg.syncin_mode, cfg.syncin_skip_factor,
                       cfg.syncin_offset, cfg.date, cfg.time, cfg.reserved, len(cfg.devices))
    )
    for d in cfg.devices:
        out += _CFG_DEV.pack(d.did, d.data_length, d.output_mode, d.output_settings, d.reserved)
    return bytes(out)


# ---------------------------------------------------------------------------------------------------
# MTData (0x32)

FIXED_SCALE = 1.0 / (1 << 20)  # 12.20 fixed point: int32 / 2^20
_FIXED_MAX = (1 << 31) - 1

_ORIENTATION_COUNT = {
    OrientationFormat.QUATERNION: 4,
    OrientationFormat.EULER: 3,
    OrientationFormat.MATRIX: 9,
}


@dataclass(frozen=True, slots=True)
class MTDataBlock:
    """One device's measurement; fields the output mode leaves out are None.

    ``orientation`` is a quaternion (q0 real part first), Euler roll, pitch, yaw in degrees, or the
    nine matrix elements in the order sent, as the layout's ``orientation_format`` says.
    """

    raw: tuple[int, ...] | None = None  # 10 uint16: acc xyz, gyr xyz, mag xyz, temperature
    temperature_c: float | None = None
    acc_mps2: tuple[float, float, float] | None = None
    gyr_radps: tuple[float, float, float] | None = None
    mag_norm: tuple[float, float, float] | None = None
    orientation: tuple[float, ...] | None = None
    status: int | None = None
    counter: int | None = None


class BlockLayout:
    """Where each field sits in one device's MTData block, for one output mode + settings.

    ``fields`` lists (name, number of values) in wire order; ``offsets`` maps a name to (index of its
    first value in the unpacked tuple, count); ``struct`` unpacks the whole block at once.
    """

    __slots__ = ("output_mode", "output_settings", "fields", "fmt", "size", "fixed", "orientation_format",
                 "offsets", "struct", "_scaled")

    def __init__(self, output_mode: int, output_settings: int = 0) -> None:
        self.output_mode = mode = int(output_mode)
        self.output_settings = int(output_settings)
        s = OutputSettings.from_value(self.output_settings)
        fixed = s.number_format == NumberFormat.FIXED_12_20
        real = "i" if fixed else "f"
        fields: list[tuple[str, int, str]] = []
        if mode & OutputMode.RAW:
            if mode & (OutputMode.CALIBRATED | OutputMode.ORIENTATION):
                raise ValueError(f"output mode 0x{mode:04X}: raw ADC data cannot be combined with "
                                 "calibrated data or orientation")
            fields.append(("raw", 10, "H"))
        if mode & OutputMode.TEMPERATURE:
            fields.append(("temperature_c", 1, real))
        if mode & OutputMode.CALIBRATED:
            if s.acc:
                fields.append(("acc_mps2", 3, real))
            if s.gyr:
                fields.append(("gyr_radps", 3, real))
            if s.mag:
                fields.append(("mag_norm", 3, real))
        if mode & OutputMode.ORIENTATION:
            fields.append(("orientation", _ORIENTATION_COUNT[s.orientation], real))
        if mode & OutputMode.STATUS:
            fields.append(("status", 1, "B"))
        if s.sample_counter:
            fields.append(("counter", 1, "H"))
        self.fmt = "".join(f"{n}{c}" for _, n, c in fields)
        self.offsets: dict[str, tuple[int, int]] = {}
        k = 0
        for name, n, _ in fields:
            self.offsets[name] = (k, n)
            k += n
        self.struct = struct.Struct(">" + self.fmt)
        self.fields = tuple((name, n) for name, n, _ in fields)
        self.size = self.struct.size
        self.fixed = fixed
        self.orientation_format = s.orientation
        self._scaled = frozenset(name for name, _, c in fields if c == real)

    def __repr__(self) -> str:
        return (f"BlockLayout(mode=0x{self.output_mode:04X}, settings=0x{self.output_settings:08X}, "
                f"{self.size} bytes: {', '.join(n for n, _ in self.fields)})")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, BlockLayout) and (self.output_mode, self.output_settings) == (
            other.output_mode, other.output_settings)

    def __hash__(self) -> int:
        return hash((self.output_mode, self.output_settings))

    @property
    def n_values(self) -> int:
        return sum(n for _, n in self.fields)

    def parse(self, data: bytes | memoryview, offset: int = 0) -> MTDataBlock:
        values = self.struct.unpack_from(data, offset)
        return self.block_from_values(values)

    def block_from_values(self, values: tuple, start: int = 0) -> MTDataBlock:
        kw = {}
        scaled = self._scaled
        for name, (k, n) in self.offsets.items():
            v = values[start + k:start + k + n]
            if self.fixed and name in scaled:
                v = tuple(x * FIXED_SCALE for x in v)
            kw[name] = v[0] if n == 1 and name in ("temperature_c", "status", "counter") else tuple(v)
        return MTDataBlock(**kw)

    def build(self, block: MTDataBlock) -> bytes:
        """Encode ``block``; every field of the layout must be present. Fixed point rounds to the
        nearest 2^-20 and saturates at the int32 range."""
        values: list = []
        scaled = self._scaled
        for name, n in self.fields:
            v = getattr(block, name)
            if v is None:
                raise ValueError(f"MTData block for output mode 0x{self.output_mode:04X} needs {name}")
            if not isinstance(v, tuple | list):
                v = (v,)
            if len(v) != n:
                raise ValueError(f"MTData field {name}: {n} values expected, got {len(v)}")
            if self.fixed and name in scaled:
                v = [max(-_FIXED_MAX - 1, min(_FIXED_MAX, round(x * (1 << 20)))) for x in v]
            values.extend(v)
        return self.struct.pack(*values)


@dataclass(frozen=True, slots=True)
class XMData:
    counter: int
    blocks: tuple[MTDataBlock, ...]


class XMLayout:
    """The MTData payload of an Xbus Master: one shared uint16 counter, then the blocks of BID 1..N,
    sliced by the data lengths of the Configuration. ``struct`` unpacks a whole payload at once into
    one flat tuple: the counter, then each block's values (``starts[i]`` is where block i begins)."""

    __slots__ = ("blocks", "data_lengths", "size", "struct", "starts")

    def __init__(self, blocks: tuple[BlockLayout, ...] | list[BlockLayout],
                 data_lengths: tuple[int, ...] | None = None) -> None:
        self.blocks = tuple(blocks)
        self.data_lengths = tuple(data_lengths) if data_lengths is not None else tuple(b.size for b in blocks)
        fmt = ">H"
        starts = []
        k = 1
        for i, (b, n) in enumerate(zip(self.blocks, self.data_lengths, strict=True)):
            if n < b.size:
                raise ValueError(f"MTData layout: BID {i + 1} reports a {n}-byte block, but its output "
                                 f"mode 0x{b.output_mode:04X} / settings 0x{b.output_settings:08X} "
                                 f"need {b.size} bytes")
            starts.append(k)
            fmt += b.fmt + (f"{n - b.size}x" if n > b.size else "")
            k += b.n_values
        self.starts = tuple(starts)
        self.struct = struct.Struct(fmt)
        self.size = self.struct.size

    @classmethod
    def from_configuration(cls, cfg: Configuration) -> XMLayout:
        blocks = [BlockLayout(d.output_mode, d.output_settings) for d in cfg.devices]
        return cls(blocks, tuple(d.data_length for d in cfg.devices))

    @classmethod
    def uniform(cls, n: int, output_mode: int = OutputMode.CALIBRATED, output_settings: int = 0) -> XMLayout:
        return cls([BlockLayout(output_mode, output_settings)] * n)

    def check_payload_limit(self) -> None:
        if self.size > XM_MAX_PAYLOAD:
            raise ValueError(f"MTData of {len(self.blocks)} MTx would be {self.size} bytes, over the XM's "
                             f"limit of {XM_MAX_PAYLOAD} (error 26)")

    def unpack(self, payload: bytes | memoryview) -> tuple:
        if len(payload) != self.size:
            raise ValueError(f"MTData: {len(payload)} data bytes, the configuration says {self.size}")
        return self.struct.unpack(payload)

    def parse(self, payload: bytes | memoryview) -> XMData:
        values = self.unpack(payload)
        pairs = zip(self.blocks, self.starts, strict=True)
        return XMData(values[0], tuple(b.block_from_values(values, s) for b, s in pairs))

    def build(self, counter: int, blocks: tuple[MTDataBlock, ...] | list[MTDataBlock]) -> bytes:
        if len(blocks) != len(self.blocks):
            raise ValueError(f"MTData: {len(blocks)} blocks given for {len(self.blocks)} devices")
        out = bytearray(_U16.pack(counter & 0xFFFF))
        for layout, n, block in zip(self.blocks, self.data_lengths, blocks, strict=True):
            out += layout.build(block)
            out += bytes(n - layout.size)
        return bytes(out)
