"""The coil driver board's wire protocol (ours): COBS frames, CRC-16, sequence numbers, typed messages.

Pure: bytes in, dataclasses out, and back; no I/O, no asyncio, no numpy. The normative description a
firmware engineer implements from is ``COIL_PROTOCOL.md`` beside this file; the constants and layouts
here are the same and the tests check the document's example bytes against this code.

Frame on the wire: ``COBS(type u8 | seq u16 | payload | crc16 u16) 0x00``, every multi-byte field
little-endian, CRC-16/CCITT-FALSE over type, seq and payload. COBS removes every 0x00 from the frame so
the single 0x00 delimiter resynchronises a receiver after any noise: whatever it lost, the next 0x00
ends the damaged frame, and the frame after it decodes cleanly.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field, fields
from enum import IntEnum, IntFlag
from typing import ClassVar

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0

DELIMITER = 0x00
HEADER_LEN = 3  # type u8, seq u16
CRC_LEN = 2
MAX_PAYLOAD = 64
MAX_FRAME = HEADER_LEN + MAX_PAYLOAD + CRC_LEN  # 69 decoded bytes
# COBS adds one byte per 254 started bytes: a frame of at most 69 bytes encodes to at most 70
MAX_ENCODED = MAX_FRAME + 1
NO_COIL = 0xFF  # "the whole board" in FAULT.coil, "unused" in CONFIGURE.order
NO_SLOT = 0xFF  # FIRE_ONCE pulses carry slot 0xFF and cycle 0xFFFFFFFF
NO_CYCLE = 0xFFFFFFFF
U32_MAX = 0xFFFFFFFF


# ---------------------------------------------------------------------------------------------- CRC
def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor; check("123456789")
    = 0x29B1. Chosen because every MCU vendor library has it and a table is 512 bytes of flash."""
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


# --------------------------------------------------------------------------------------------- COBS
def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the output has no 0x00; each code byte k (1..255) says
    'k - 1 data bytes follow, then a 0x00 unless k == 255 or this is the end'."""
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes | None:
    """Inverse of :func:`cobs_encode` for one frame without its delimiter; None if it is not valid COBS."""
    if not data:
        return None
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        if code == 0:
            return None
        block = data[i + 1 : i + code]
        if len(block) != code - 1 or 0 in block:
            return None
        out += block
        i += code
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


# ------------------------------------------------------------------------------------ enumerations
class MsgType(IntEnum):
    # host -> board: commands, each answered by exactly one reply carrying its seq
    HELLO = 0x01
    CONFIGURE = 0x02
    ARM = 0x03
    STOP = 0x04
    FIRE_ONCE = 0x05
    GET_STATUS = 0x06
    CLEAR_FAULTS = 0x07
    KEEPALIVE = 0x08
    # board -> host: replies
    IDENTITY = 0x81
    ACK = 0x82
    NAK = 0x83
    STATUS_REPLY = 0x84
    # board -> host: unsolicited events
    STATUS = 0x90
    PULSE_STARTED = 0x91
    PULSE_ENDED = 0x92
    FAULT = 0x93


class NakReason(IntEnum):
    UNKNOWN_TYPE = 1  # a command type the board does not know
    BAD_LENGTH = 2  # payload shorter than the command's layout
    BAD_STATE = 3  # not allowed in the board's current state
    OUT_OF_RANGE = 4  # a field outside its range; detail = the field's payload offset
    NOT_CONFIGURED = 5  # ARM / FIRE_ONCE before a CONFIGURE
    VERSION = 6  # HELLO with a protocol major the board does not speak; detail = board's major
    FAULT_ACTIVE = 7  # a latched fault forbids it (over-temperature, all coils failed); detail = flags
    START_IN_PAST = 8  # ARM whose start count has already passed; detail = 0
    SYNC_UNAVAILABLE = 9  # the requested sync source is not fitted


class BoardState(IntEnum):
    IDLE = 0  # after power-up or reset: not configured, coils off
    READY = 1  # configured, coils off
    ARMED = 2  # waiting for the sync count of the first pulse
    RUNNING = 3  # firing the schedule
    FIRING_ONCE = 4  # one FIRE_ONCE pulse in progress


class SyncSource(IntEnum):
    XM_SYNC = 0  # count the Xbus Master's sync-out edges (one per sample): the normal case
    INTERNAL = 1  # the board's own timer at the configured rate (no sync wire; host aligns by magnetometer)


class FaultKind(IntEnum):
    """Same numbering as drivers.samples.CoilFaultKind."""

    OPEN_COIL = 1
    OVER_CURRENT = 2
    OVER_TEMPERATURE = 3
    BATTERY_LOW = 4
    SYNC_LOST = 5
    KEEPALIVE_TIMEOUT = 6
    BROWN_OUT = 7


class FaultFlags(IntFlag):
    """STATUS.fault_flags: latched until CLEAR_FAULTS (or, for the coil bits, a successful pulse)."""

    OVER_TEMPERATURE = 1 << 0
    BATTERY_LOW = 1 << 1
    SYNC_LOST = 1 << 2
    KEEPALIVE_TIMEOUT = 1 << 3
    BROWN_OUT = 1 << 4
    OPEN_X = 1 << 8
    OPEN_Y = 1 << 9
    OPEN_Z = 1 << 10
    OVER_CURRENT_X = 1 << 12
    OVER_CURRENT_Y = 1 << 13
    OVER_CURRENT_Z = 1 << 14


ALL_FAULTS = 0xFFFF


def fault_flag(kind: FaultKind, coil: int | None) -> FaultFlags:
    """The STATUS flag bit a FAULT event latches."""
    if kind == FaultKind.OPEN_COIL:
        return FaultFlags(FaultFlags.OPEN_X << (coil or 0))
    if kind == FaultKind.OVER_CURRENT:
        return FaultFlags(FaultFlags.OVER_CURRENT_X << (coil or 0))
    return {
        FaultKind.OVER_TEMPERATURE: FaultFlags.OVER_TEMPERATURE,
        FaultKind.BATTERY_LOW: FaultFlags.BATTERY_LOW,
        FaultKind.SYNC_LOST: FaultFlags.SYNC_LOST,
        FaultKind.KEEPALIVE_TIMEOUT: FaultFlags.KEEPALIVE_TIMEOUT,
        FaultKind.BROWN_OUT: FaultFlags.BROWN_OUT,
    }[kind]


# -------------------------------------------------------------------------------------- messages
class ProtocolError(ValueError):
    """A message that cannot be encoded or decoded, naming the message and the field.

    ``kind``: "range" (a field outside its range; ``offset`` = its byte offset in the payload, what the
    board puts in NAK OUT_OF_RANGE), "length" (payload too short) or "type" (unknown message type)."""

    def __init__(self, text: str, *, kind: str = "range", offset: int | None = None) -> None:
        super().__init__(text)
        self.kind = kind
        self.offset = offset


_RANGES = {"u8": (0, 0xFF), "u16": (0, 0xFFFF), "i16": (-0x8000, 0x7FFF), "u32": (0, U32_MAX)}
_FMT = {"u8": "B", "u16": "H", "i16": "h", "u32": "I", "i32": "i"}


@dataclass(frozen=True, slots=True)
class Message:
    """Base of every message: ``LAYOUT`` lists (field name, wire type, min, max), in payload order."""

    TYPE: ClassVar[MsgType]
    LAYOUT: ClassVar[tuple[tuple[str, str, int, int], ...]] = ()

    @classmethod
    def offset_of(cls, name: str) -> int:
        off = 0
        for n, wire, _, _ in cls.LAYOUT:
            if n == name:
                return off
            off += struct.calcsize("<" + _FMT[wire])
        raise KeyError(name)

    def _bad(self, name: str, text: str) -> ProtocolError:
        return ProtocolError(f"{type(self).__name__}.{name} {text}", offset=self.offset_of(name))

    def validate(self) -> None:
        """Every field an integer within its range; raises ProtocolError naming the first bad one."""
        for name, _wire, lo, hi in self.LAYOUT:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise self._bad(name, f"must be an integer, got {v!r}")
            if not lo <= v <= hi:
                raise self._bad(name, f"= {v} is outside {lo}..{hi}")

    def payload(self) -> bytes:
        self.validate()
        values = [int(getattr(self, name)) for name, *_ in self.LAYOUT]
        return struct.pack("<" + "".join(_FMT[w] for _, w, _, _ in self.LAYOUT), *values)

    @classmethod
    def payload_len(cls) -> int:
        return struct.calcsize("<" + "".join(_FMT[w] for _, w, _, _ in cls.LAYOUT))

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        """Longer payloads are accepted (a later minor version appends fields); shorter raise."""
        n = cls.payload_len()
        if len(payload) < n:
            raise ProtocolError(f"{cls.__name__}: payload of {len(payload)} bytes, need {n}", kind="length")
        values = struct.unpack_from("<" + "".join(_FMT[w] for _, w, _, _ in cls.LAYOUT), payload)
        msg = cls(*values)
        msg.validate()
        return msg


def _f(name: str, wire: str, lo: int | None = None, hi: int | None = None) -> tuple[str, str, int, int]:
    dlo, dhi = _RANGES.get(wire, (-(2**31), 2**31 - 1))
    return (name, wire, dlo if lo is None else lo, dhi if hi is None else hi)


# ---- host -> board


@dataclass(frozen=True, slots=True)
class Hello(Message):
    """Identify yourself; the first command of a session. Answered by IDENTITY (or NAK VERSION)."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    LAYOUT: ClassVar = (_f("protocol_major", "u8"), _f("protocol_minor", "u8"))
    protocol_major: int = PROTOCOL_MAJOR
    protocol_minor: int = PROTOCOL_MINOR


@dataclass(frozen=True, slots=True)
class Configure(Message):
    """The pulse schedule. Pulse j of cycle c switches coil order[j] on at the sync edge
    ``start + c * period_samples + j * slot_samples`` and off ``pulse_us`` later."""

    TYPE: ClassVar[MsgType] = MsgType.CONFIGURE
    LAYOUT: ClassVar = (
        _f("rate_mhz", "u32", 1_000, 2_000_000),
        _f("pulse_us", "u32", 100, 10_000_000),
        _f("slot_samples", "u16", 1),
        _f("period_samples", "u16", 1),
        _f("n_pulses", "u8", 1, 3),
        _f("order0", "u8", 0, 0xFF),
        _f("order1", "u8", 0, 0xFF),
        _f("order2", "u8", 0, 0xFF),
        _f("current0_ma", "u16", 0, 20_000),
        _f("current1_ma", "u16", 0, 20_000),
        _f("current2_ma", "u16", 0, 20_000),
        _f("sync_source", "u8", 0, 1),
        _f("keepalive_ms", "u16", 50, 60_000),
        _f("status_period_ms", "u16", 0, 60_000),
    )
    rate_mhz: int = 120_000  # sample rate in millihertz (used by the INTERNAL sync source)
    pulse_us: int = 60_000
    slot_samples: int = 12
    period_samples: int = 72
    n_pulses: int = 3
    order0: int = 0
    order1: int = 1
    order2: int = 2
    current0_ma: int = 1500
    current1_ma: int = 1500
    current2_ma: int = 1500
    sync_source: int = SyncSource.XM_SYNC
    keepalive_ms: int = 1000
    status_period_ms: int = 1000  # periodic STATUS; 0 = none

    def validate(self) -> None:
        Message.validate(self)
        order = (self.order0, self.order1, self.order2)
        for j, c in enumerate(order):
            used = j < self.n_pulses
            if used and c > 2 or not used and c != NO_COIL:
                raise self._bad(f"order{j}", f"= {c}: used entries name coil 0..2, unused ones are 0xFF")
        if self.n_pulses * self.slot_samples > self.period_samples:
            raise self._bad(
                "slot_samples",
                f"= {self.slot_samples}: {self.n_pulses} slots exceed the period of {self.period_samples}",
            )

    @property
    def order(self) -> tuple[int, ...]:
        return (self.order0, self.order1, self.order2)[: self.n_pulses]

    @property
    def current_ma(self) -> tuple[int, int, int]:
        return (self.current0_ma, self.current1_ma, self.current2_ma)


@dataclass(frozen=True, slots=True)
class Arm(Message):
    """Start the schedule. Alignment: the board's sync count ``ref_count`` is the XM sample ``ref_index``,
    so XM index i is count ``i - ref_index + ref_count`` (mod 2^32). The first pulse fires at the sync
    edge whose XM index is ``start_index``; ``n_cycles`` = 0 fires until STOP."""

    TYPE: ClassVar[MsgType] = MsgType.ARM
    LAYOUT: ClassVar = (
        _f("start_index", "u32"),
        _f("ref_count", "u32"),
        _f("ref_index", "u32"),
        _f("n_cycles", "u32"),
    )
    start_index: int
    ref_count: int
    ref_index: int
    n_cycles: int = 0


@dataclass(frozen=True, slots=True)
class Stop(Message):
    """Coils off now (within 1 ms), back to READY. Valid, and acknowledged, in every state."""

    TYPE: ClassVar[MsgType] = MsgType.STOP


@dataclass(frozen=True, slots=True)
class FireOnce(Message):
    """One pulse of one coil at the next sync edge, for calibration (READY or IDLE only)."""

    TYPE: ClassVar[MsgType] = MsgType.FIRE_ONCE
    LAYOUT: ClassVar = (
        _f("coil", "u8", 0, 2),
        _f("current_ma", "u16", 0, 20_000),
        _f("pulse_us", "u32", 100, 10_000_000),
    )
    coil: int
    current_ma: int
    pulse_us: int


@dataclass(frozen=True, slots=True)
class GetStatus(Message):
    """Answered by STATUS_REPLY."""

    TYPE: ClassVar[MsgType] = MsgType.GET_STATUS


@dataclass(frozen=True, slots=True)
class ClearFaults(Message):
    """Clear the latched fault flags in ``mask`` (re-enables failed coils); faults still present latch
    again at their next detection."""

    TYPE: ClassVar[MsgType] = MsgType.CLEAR_FAULTS
    LAYOUT: ClassVar = (_f("mask", "u16"),)
    mask: int = ALL_FAULTS


@dataclass(frozen=True, slots=True)
class KeepAlive(Message):
    """Resets the board's keep-alive timer (as every valid command does); acknowledged."""

    TYPE: ClassVar[MsgType] = MsgType.KEEPALIVE


# ---- board -> host


@dataclass(frozen=True, slots=True)
class Identity(Message):
    """Reply to HELLO."""

    TYPE: ClassVar[MsgType] = MsgType.IDENTITY
    LAYOUT: ClassVar = (
        _f("ref_seq", "u16"),
        _f("protocol_major", "u8"),
        _f("protocol_minor", "u8"),
        _f("fw_major", "u8"),
        _f("fw_minor", "u8"),
        _f("fw_patch", "u8"),
        _f("serial", "u32"),
        _f("n_coils", "u8", 1, 3),
        _f("max_current_ma", "u16"),
        _f("max_pulse_us", "u32"),
        _f("sync_sources", "u8"),  # bit s set: SyncSource s fitted
    )
    ref_seq: int
    protocol_major: int = PROTOCOL_MAJOR
    protocol_minor: int = PROTOCOL_MINOR
    fw_major: int = 0
    fw_minor: int = 0
    fw_patch: int = 0
    serial: int = 0
    n_coils: int = 3
    max_current_ma: int = 1500
    max_pulse_us: int = 200_000
    sync_sources: int = 0b11


@dataclass(frozen=True, slots=True)
class Ack(Message):
    TYPE: ClassVar[MsgType] = MsgType.ACK
    LAYOUT: ClassVar = (_f("ref_seq", "u16"), _f("ref_type", "u8"))
    ref_seq: int
    ref_type: int


@dataclass(frozen=True, slots=True)
class Nak(Message):
    TYPE: ClassVar[MsgType] = MsgType.NAK
    LAYOUT: ClassVar = (_f("ref_seq", "u16"), _f("ref_type", "u8"), _f("reason", "u8"), _f("detail", "u16"))
    ref_seq: int
    ref_type: int
    reason: int
    detail: int = 0


_STATUS_BODY = (
    _f("state", "u8", 0, 4),
    _f("sync_source", "u8", 0, 1),
    _f("fault_flags", "u16"),
    _f("battery_mv", "u16"),
    _f("temperature_cc", "i16"),  # centi-degrees Celsius
    _f("current0_ma", "i16"),  # instantaneous coil currents
    _f("current1_ma", "i16"),
    _f("current2_ma", "i16"),
    _f("sync_count", "u32"),  # the count of the last sync edge seen
    _f("cycles_done", "u32"),
    _f("uptime_ms", "u32"),
)


@dataclass(frozen=True, slots=True)
class Status(Message):
    """Board status; periodic (type STATUS) or the reply to GET_STATUS (type STATUS_REPLY, ref_seq set)."""

    TYPE: ClassVar[MsgType] = MsgType.STATUS
    LAYOUT: ClassVar = _STATUS_BODY
    state: int
    sync_source: int
    fault_flags: int
    battery_mv: int
    temperature_cc: int
    current0_ma: int
    current1_ma: int
    current2_ma: int
    sync_count: int
    cycles_done: int
    uptime_ms: int
    ref_seq: int | None = None

    @property
    def current_ma(self) -> tuple[int, int, int]:
        return (self.current0_ma, self.current1_ma, self.current2_ma)


@dataclass(frozen=True, slots=True)
class StatusReply(Message):
    """Wire form of a Status that answers GET_STATUS: ref_seq u16 then the status body."""

    TYPE: ClassVar[MsgType] = MsgType.STATUS_REPLY
    LAYOUT: ClassVar = (_f("ref_seq", "u16"),) + _STATUS_BODY
    ref_seq: int
    state: int
    sync_source: int
    fault_flags: int
    battery_mv: int
    temperature_cc: int
    current0_ma: int
    current1_ma: int
    current2_ma: int
    sync_count: int
    cycles_done: int
    uptime_ms: int


@dataclass(frozen=True, slots=True)
class PulseStarted(Message):
    """Sent at switch-on (within 2 ms)."""

    TYPE: ClassVar[MsgType] = MsgType.PULSE_STARTED
    LAYOUT: ClassVar = (
        _f("coil", "u8", 0, 2),
        _f("slot", "u8"),
        _f("cycle", "u32"),
        _f("start_count", "u32"),
    )
    coil: int
    slot: int
    cycle: int
    start_count: int


@dataclass(frozen=True, slots=True)
class PulseEnded(Message):
    """Sent at switch-off (within 2 ms). Samples with counts start_count <= k < end_count were taken
    while the coil was on: ``end_count = start_count + ceil(on_us * rate / 1e6)``."""

    TYPE: ClassVar[MsgType] = MsgType.PULSE_ENDED
    LAYOUT: ClassVar = (
        _f("coil", "u8", 0, 2),
        _f("slot", "u8"),
        _f("cycle", "u32"),
        _f("start_count", "u32"),
        _f("end_count", "u32"),
        _f("on_us", "u32"),
        _f("current_ma", "u16"),  # mean measured current over the pulse
    )
    coil: int
    slot: int
    cycle: int
    start_count: int
    end_count: int
    on_us: int
    current_ma: int


@dataclass(frozen=True, slots=True)
class Fault(Message):
    """A fault, sent once when it latches. ``value``: the measurement behind it (mA for coil faults,
    centi-degC for temperature, mV for battery and brown-out, missed edges for sync lost, ms since the
    last command for keep-alive)."""

    TYPE: ClassVar[MsgType] = MsgType.FAULT
    LAYOUT: ClassVar = (_f("kind", "u8", 1, 7), _f("coil", "u8"), _f("count", "u32"), _f("value", "i32"))
    kind: int
    coil: int  # 0..2, or NO_COIL for the whole board
    count: int  # sync count at which the board saw it
    value: int = 0

    def validate(self) -> None:
        Message.validate(self)
        if not (self.coil in (0, 1, 2) or self.coil == NO_COIL):
            raise self._bad("coil", f"= {self.coil} must be 0..2 or 0xFF (board)")


COMMANDS: tuple[type[Message], ...] = (
    Hello, Configure, Arm, Stop, FireOnce, GetStatus, ClearFaults, KeepAlive,
)
BOARD_MESSAGES: tuple[type[Message], ...] = (Identity, Ack, Nak, Status, PulseStarted, PulseEnded, Fault)
_BY_TYPE: dict[int, type[Message]] = {m.TYPE: m for m in COMMANDS + BOARD_MESSAGES + (StatusReply,)}


def message_fields(msg: Message) -> dict[str, int | None]:
    return {f.name: getattr(msg, f.name) for f in fields(msg)}


# ---------------------------------------------------------------------------------------- frames
def encode_frame(msg: Message, seq: int) -> bytes:
    """One complete wire frame, delimiter included."""
    if not 0 <= seq <= 0xFFFF:
        raise ProtocolError(f"frame seq = {seq} is outside 0..65535")
    if isinstance(msg, Status) and msg.ref_seq is not None:
        body = {f: getattr(msg, f) for f, *_ in _STATUS_BODY}
        msg = StatusReply(ref_seq=msg.ref_seq, **body)
    payload = msg.payload()
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"{type(msg).__name__}: payload of {len(payload)} bytes > {MAX_PAYLOAD}")
    raw = struct.pack("<BH", msg.TYPE, seq) + payload
    raw += struct.pack("<H", crc16_ccitt(raw))
    return cobs_encode(raw) + b"\x00"


def decode_message(msg_type: int, payload: bytes) -> Message:
    """Typed message from a frame's type and payload; raises ProtocolError (unknown type, short payload)."""
    cls = _BY_TYPE.get(msg_type)
    if cls is None:
        raise ProtocolError(f"unknown message type 0x{msg_type:02X}", kind="type")
    msg = cls.from_payload(payload)
    if isinstance(msg, StatusReply):
        body = {f: getattr(msg, f) for f, *_ in _STATUS_BODY}
        return Status(ref_seq=msg.ref_seq, **body)
    return msg


@dataclass(frozen=True, slots=True)
class Undecodable:
    """A frame with a valid CRC whose content is not a message we know: the board answers it with a NAK
    (UNKNOWN_TYPE or BAD_LENGTH), so it needs the seq; hosts ignore it."""

    msg_type: int
    payload: bytes
    kind: str  # "type", "length" or "range" (ProtocolError.kind)
    offset: int | None  # of the bad field, for "range"
    text: str


@dataclass(frozen=True, slots=True)
class Frame:
    seq: int
    message: Message | Undecodable


@dataclass(slots=True)
class DecoderStats:
    frames: int = 0  # frames decoded into messages
    bytes_in: int = 0
    bytes_skipped: int = 0  # bytes of frames that were dropped, delimiters of empty frames included
    cobs_errors: int = 0
    crc_errors: int = 0
    too_short: int = 0
    too_long: int = 0  # more than MAX_ENCODED bytes without a delimiter
    unknown_type: int = 0
    bad_payload: int = 0  # known type, valid CRC, payload too short or inconsistent

    @property
    def dropped(self) -> int:
        return self.cobs_errors + self.crc_errors + self.too_short + self.too_long + self.unknown_type + (
            self.bad_payload
        )


class FrameDecoder:
    """Streaming decoder: feed it any chunks; it returns the frames completed by each chunk.

    Never raises on input: every damaged frame is counted in ``stats`` and skipped. The buffer is
    bounded by MAX_ENCODED: a run longer than that without a delimiter is discarded up to the next 0x00.
    """

    def __init__(self, *, report_undecodable: bool = False) -> None:
        self.report_undecodable = report_undecodable
        self._buf = bytearray()
        self._overflow = False
        self.stats = DecoderStats()

    def feed(self, data: bytes) -> list[Frame]:
        out: list[Frame] = []
        self.stats.bytes_in += len(data)
        start = 0
        while True:
            end = data.find(b"\x00", start)
            if end < 0:
                self._append(data[start:])
                return out
            self._append(data[start:end])
            chunk, overflow = bytes(self._buf), self._overflow
            self._buf.clear()
            self._overflow = False
            start = end + 1
            if overflow:
                self.stats.bytes_skipped += 1  # the delimiter that ends the discarded run
                continue
            frame = self._decode(chunk)
            if frame is not None:
                out.append(frame)

    def _append(self, part: bytes) -> None:
        if self._overflow:
            self.stats.bytes_skipped += len(part)
            return
        if len(self._buf) + len(part) > MAX_ENCODED:
            self.stats.too_long += 1
            self.stats.bytes_skipped += len(self._buf) + len(part)
            self._buf.clear()
            self._overflow = True
            return
        self._buf += part

    def _decode(self, chunk: bytes) -> Frame | None:
        if not chunk:  # back-to-back delimiters (a sender flushing the line): not an error
            self.stats.bytes_skipped += 1
            return None
        skipped = len(chunk) + 1
        raw = cobs_decode(chunk)
        if raw is None:
            self.stats.cobs_errors += 1
            self.stats.bytes_skipped += skipped
            return None
        if len(raw) < HEADER_LEN + CRC_LEN:
            self.stats.too_short += 1
            self.stats.bytes_skipped += skipped
            return None
        body, crc = raw[:-CRC_LEN], struct.unpack_from("<H", raw, len(raw) - CRC_LEN)[0]
        if crc16_ccitt(body) != crc:
            self.stats.crc_errors += 1
            self.stats.bytes_skipped += skipped
            return None
        msg_type, seq = struct.unpack_from("<BH", body)
        try:
            msg = decode_message(msg_type, body[HEADER_LEN:])
        except ProtocolError as e:
            if e.kind == "type":
                self.stats.unknown_type += 1
            else:
                self.stats.bad_payload += 1
            self.stats.bytes_skipped += skipped
            if self.report_undecodable:
                return Frame(seq, Undecodable(msg_type, bytes(body[HEADER_LEN:]), e.kind, e.offset, str(e)))
            return None
        self.stats.frames += 1
        return Frame(seq, msg)


class SeqVerdict(IntEnum):
    NEW = 0
    DUPLICATE = 1


@dataclass(slots=True)
class SeqTracker:
    """Sequence numbers of one direction: seq increments by 1 (mod 2^16) per frame sent.

    A seq equal to one of the last ``window`` seen is a duplicate (dropped). A seq ahead of the last
    (by less than 2^15) is new, and the frames skipped are counted lost; one behind is a late frame
    (delivered; it was counted lost, so ``lost`` is decremented). The first frame, and seq 0 following
    neither 65535 nor 0 (the sender restarted, e.g. a board reset), set the baseline without counting
    loss; the second case also before the duplicate test."""

    window: int = 16
    last: int | None = None
    lost: int = 0
    duplicates: int = 0
    late: int = 0
    restarts: int = 0
    _recent: list[int] = field(default_factory=list)

    def check(self, seq: int) -> SeqVerdict:
        if self.last is not None:
            ahead = (seq - self.last) & 0xFFFF
            # a restart before a duplicate: a board that resets within ``window`` frames of its last
            # boot (a brown-out loop) sends seqs it sent before, and they are new (they were dropped,
            # its BROWN_OUT fault among them, until 2026-12-24). A seq 0 right after 0 is a duplicate.
            if seq == 0 and ahead not in (0, 1):
                self.restarts += 1
                self._recent.clear()
                self.last = seq
                self._recent.append(seq)
                return SeqVerdict.NEW
            if ahead == 0 or seq in self._recent:
                self.duplicates += 1
                return SeqVerdict.DUPLICATE
            if ahead < 0x8000:
                self.lost += ahead - 1
                self.last = seq
            else:
                self.late += 1
                self.lost = max(0, self.lost - 1)
        else:
            self.last = seq
        self._recent.append(seq)
        if len(self._recent) > self.window:
            del self._recent[0]
        return SeqVerdict.NEW
