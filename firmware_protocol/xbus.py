"""The Xbus wire format (Xsens MT / Xbus Master, 2006-2008): frames, checksum, message IDs, error codes,
and a streaming frame decoder.

Frame: ``FA BID MID LEN [LENH LENL] DATA... CS``. LEN 0..254 is the data length; LEN = 0xFF means a
16-bit big-endian length follows (used from 255 bytes up). The checksum makes the sum of every byte
after the preamble, CS included, 0 modulo 256. See reference/xbus.md.

Pure: no I/O, no asyncio, no numpy, so the real drivers and the simulated devices share it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import IntEnum

PREAMBLE = 0xFA
BID_MASTER = 0xFF  # the Xbus Master itself (or a stand-alone MTx)
EXTENDED_LENGTH = 0xFF
# Sources give 8192, 8185 or 2048 as the ceiling of the data length; these devices never send more than
# about 300 bytes, so a header claiming more than the smallest ceiling is taken for garbage.
MAX_DATA_LENGTH = 2048
# The XM refuses configurations whose MTData payload (shared counter + blocks) would exceed this (error 26).
# The sources do not settle 254 or 255; 254 is the cautious one and what the LEN byte can hold.
XM_MAX_PAYLOAD = 254


class MID(IntEnum):
    """Message IDs used with an XM + MTx. A request and a set share one MID; the reply is MID + 1."""

    REQ_DID = 0x00
    DEVICE_ID = 0x01
    INIT_BUS = 0x02
    INIT_BUS_RESULTS = 0x03
    PERIOD = 0x04
    PERIOD_ACK = 0x05
    BUS_POWER = 0x08
    BUS_POWER_ACK = 0x09
    REQ_DATA_LENGTH = 0x0A
    DATA_LENGTH = 0x0B
    REQ_CONFIGURATION = 0x0C
    CONFIGURATION = 0x0D
    GOTO_MEASUREMENT = 0x10
    GOTO_MEASUREMENT_ACK = 0x11
    REQ_FW_REV = 0x12
    FW_REV = 0x13
    BAUDRATE = 0x18
    BAUDRATE_ACK = 0x19
    SYNC_MODE = 0x1A
    SYNC_MODE_ACK = 0x1B
    REQ_PRODUCT_CODE = 0x1C
    PRODUCT_CODE = 0x1D
    GOTO_CONFIG = 0x30
    GOTO_CONFIG_ACK = 0x31
    MTDATA = 0x32
    WAKEUP = 0x3E
    WAKEUP_ACK = 0x3F
    RESET = 0x40
    RESET_ACK = 0x41
    ERROR = 0x42
    XM_POWER_OFF = 0x44
    XM_ERROR_MODE = 0x82
    XM_ERROR_MODE_ACK = 0x83
    REQ_BATTERY_LEVEL = 0x88
    BATTERY_LEVEL = 0x89
    OUTPUT_MODE = 0xD0
    OUTPUT_MODE_ACK = 0xD1
    OUTPUT_SETTINGS = 0xD2
    OUTPUT_SETTINGS_ACK = 0xD3
    ERROR_MODE = 0xDA
    ERROR_MODE_ACK = 0xDB


# Messages whose MID is shared by a request (no data) and a set (data): name -> the vendor's base name.
_REQ_SET = {
    MID.PERIOD: "Period",
    MID.BUS_POWER: "BusPower",
    MID.BAUDRATE: "Baudrate",
    MID.SYNC_MODE: "SyncMode",
    MID.XM_ERROR_MODE: "XmErrorMode",
    MID.OUTPUT_MODE: "OutputMode",
    MID.OUTPUT_SETTINGS: "OutputSettings",
    MID.ERROR_MODE: "ErrorMode",
}

# The vendor (CMT) names of the other messages.
MID_NAMES: dict[int, str] = {
    MID.REQ_DID: "ReqDID",
    MID.DEVICE_ID: "DeviceID",
    MID.INIT_BUS: "InitBus",
    MID.INIT_BUS_RESULTS: "InitBusResults",
    MID.REQ_DATA_LENGTH: "ReqDataLength",
    MID.DATA_LENGTH: "DataLength",
    MID.REQ_CONFIGURATION: "ReqConfiguration",
    MID.CONFIGURATION: "Configuration",
    MID.GOTO_MEASUREMENT: "GoToMeasurement",
    MID.GOTO_MEASUREMENT_ACK: "GoToMeasurementAck",
    MID.REQ_FW_REV: "ReqFWRev",
    MID.FW_REV: "FirmwareRev",
    MID.REQ_PRODUCT_CODE: "ReqProductCode",
    MID.PRODUCT_CODE: "ProductCode",
    MID.GOTO_CONFIG: "GoToConfig",
    MID.GOTO_CONFIG_ACK: "GoToConfigAck",
    MID.MTDATA: "MTData",
    MID.WAKEUP: "WakeUp",
    MID.WAKEUP_ACK: "WakeUpAck",
    MID.RESET: "Reset",
    MID.RESET_ACK: "ResetAck",
    MID.ERROR: "Error",
    MID.XM_POWER_OFF: "XmPowerOff",
    MID.REQ_BATTERY_LEVEL: "ReqBatteryLevel",
    MID.BATTERY_LEVEL: "BatteryLevel",
}
for _mid, _base in _REQ_SET.items():
    MID_NAMES[_mid] = f"Req{_base}/Set{_base}"
    MID_NAMES[_mid + 1] = f"Req{_base}Ack/Set{_base}Ack"


def message_name(mid: int, data_length: int = 0) -> str:
    """The vendor name of a message; for a shared request/set MID the data length tells which it is."""
    base = _REQ_SET.get(mid)
    if base is not None:
        return f"Set{base}" if data_length else f"Req{base}"
    base = _REQ_SET.get(mid - 1) if mid & 1 else None
    if base is not None:
        # the reply to a request carries the value, the reply to a set carries nothing
        return f"Req{base}Ack" if data_length else f"Set{base}Ack"
    return MID_NAMES.get(mid, f"Unknown0x{mid:02X}")


ERROR_CODES: dict[int, str] = {
    1: "no bus communication (bus power off)",
    2: "bus not initialised",
    3: "invalid period",
    4: "message invalid or not implemented",
    16: "bus scan failure: no MTx found",
    17: "bus scan failure: bus communication error",
    18: "bus scan failure: MTx did not respond to SetBID",
    20: "SetBID failure: BID not accepted",
    21: "SetBID failure: bus communication error",
    24: "timer overflow: sample period too short for all MTx",
    25: "an MTx did not answer",
    26: "MTx data plus sample counter exceed 255 bytes",
    27: "timer overflow during measurement",
    28: "timer overflow during measurement",
    29: "an MTx did not answer",
    30: "timer overflow during measurement",
    32: "baud rate out of range",
    33: "invalid parameter",
    35: "transmit buffer full",
    36: "transmit buffer overflow",
}


def error_meaning(code: int) -> str:
    return ERROR_CODES.get(code, f"unknown error code {code}")


def checksum(body: bytes | bytearray | memoryview) -> int:
    """The CS byte for ``body`` = everything after the preamble up to (not including) CS."""
    return (-sum(body)) & 0xFF


def encode_frame(bid: int, mid: int, data: bytes | bytearray = b"") -> bytes:
    """One complete frame; the extended length is used from 255 data bytes up."""
    n = len(data)
    if not 0 <= bid <= 0xFF or not 0 <= mid <= 0xFF:
        raise ValueError(f"Xbus frame: BID {bid} and MID {mid} must be bytes")
    if n > 0xFFFF:
        raise ValueError(f"Xbus frame: {n} data bytes do not fit a 16-bit length")
    if n < EXTENDED_LENGTH:
        body = bytes((bid, mid, n)) + bytes(data)
    else:
        body = bytes((bid, mid, EXTENDED_LENGTH, n >> 8, n & 0xFF)) + bytes(data)
    return b"\xfa" + body + bytes((checksum(body),))


@dataclass(frozen=True, slots=True)
class Frame:
    bid: int
    mid: int
    data: bytes = b""

    def encode(self) -> bytes:
        return encode_frame(self.bid, self.mid, self.data)

    @property
    def name(self) -> str:
        return message_name(self.mid, len(self.data))

    def __repr__(self) -> str:
        return f"Frame(bid=0x{self.bid:02X}, mid=0x{self.mid:02X} {self.name}, data={self.data.hex()})"


# what the bytes at a preamble are (FrameDecoder._classify)
_FRAME, _INCOMPLETE, _TOO_LONG, _BAD_CHECKSUM, _REJECTED = range(5)


class FrameDecoder:
    """Streaming decoder: feed bytes in any chunking, get complete frames out, in order.

    It never raises on input. Bytes before a preamble are skipped; on an impossible length or a bad
    checksum it drops one byte (the preamble) and searches for the next 0xFA, as the vendor library
    does: skipping the claimed length would lose a real frame hidden inside it. The same happens to a
    frame whose checksum passes but that holds its own header again, or that ``accept`` refuses (the
    8-bit checksum passes one damaged frame in 256). Everything skipped is counted. The buffer keeps
    at most one incomplete frame (at most ``max_data_length + 7`` bytes) between calls, beyond the
    chunk being fed.

    ``eager`` is for request/reply traffic (the XM in Config, a quiet line): a header whose claimed
    length runs past the bytes received is given up on (counted in ``false_headers``) as soon as a
    complete, valid frame after its preamble ends the bytes received, so a reply behind a false header
    is delivered at once instead of when enough further bytes arrive, which on a quiet line is never.
    Off (the default) the output does not depend on the chunking at all: on a streaming line a real
    frame cut by a read can hold a valid-looking frame that ends at the cut (odds about 2^-24 per data
    byte), and eager decoding would then lose the real frame.
    """

    __slots__ = ("max_data_length", "_buf", "frames", "bytes_in", "bytes_skipped", "checksum_failures",
                 "length_errors", "accept", "rejected", "eager", "false_headers")

    def __init__(self, max_data_length: int = MAX_DATA_LENGTH, *, eager: bool = False) -> None:
        self.max_data_length = max_data_length
        # accept(bid, mid, data_length) -> False: a frame whose checksum passed but that cannot be what
        # it says (an MTData of another length than the layout's) is treated like a bad checksum, one
        # byte dropped and the search resumed: a damaged length byte whose frame passes the 8-bit
        # checksum by chance (1 in 256) would otherwise swallow the real frame that follows it.
        self.accept: Callable[[int, int, int], bool] | None = None
        self.eager = eager
        self.rejected = 0  # checksum-valid frames refused: by ``accept``, or holding their own header
        self._buf = bytearray()
        self.frames = 0  # good frames returned
        self.bytes_in = 0
        self.bytes_skipped = 0  # bytes that were not part of a good frame
        self.checksum_failures = 0
        self.length_errors = 0  # headers claiming more than max_data_length
        self.false_headers = 0  # (eager) incomplete headers given up on for a complete frame after them

    @property
    def pending(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    def counters(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "bytes_in": self.bytes_in,
            "bytes_skipped": self.bytes_skipped,
            "checksum_failures": self.checksum_failures,
            "length_errors": self.length_errors,
            "rejected": self.rejected,
            "false_headers": self.false_headers,
        }

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """The frames that ``data`` completes, in order."""
        return list(self.frames_in(data))

    def frames_in(self, data: bytes | bytearray | memoryview) -> Iterator[Frame]:
        """Like :meth:`feed`, one frame at a time: the decoding of the next frame waits until the
        consumer asks for it, so state the consumer changes on a frame (the layout ``accept`` checks,
        learnt from a Configuration) already holds for the frames after it in the same chunk. The
        bytes are taken at the call, whether or not the frames are then asked for."""
        self.bytes_in += len(data)
        self._buf += data
        return self._frames(final=False)

    def flush(self) -> list[Frame]:
        """End of stream: the held-back bytes will never be completed. Resynchronise inside them (a real
        frame may follow a false preamble whose claimed length runs past the end) and count the rest
        as skipped."""
        return list(self.flushed_frames())

    def flushed_frames(self) -> Iterator[Frame]:
        """:meth:`flush` one frame at a time, as :meth:`frames_in` is to :meth:`feed`."""
        return self._frames(final=True)

    def _frames(self, final: bool) -> Iterator[Frame]:
        """The buffer's frames, one per step; the bytes decided so far leave the buffer when the
        consumer stops (``final``: all of them, decided at the end)."""
        buf = self._buf
        pos = 0
        try:
            while True:
                frame, pos = self._next(buf, pos, final)
                if frame is None:
                    return
                yield frame
        finally:
            del buf[:pos]

    def _classify(self, buf: bytearray, pos: int, n: int) -> tuple[int, int, int]:
        """What the bytes from the preamble at ``pos`` are: (kind, header length, one past CS)."""
        length = buf[pos + 3] if n - pos >= 4 else -1
        header = 4
        if length == EXTENDED_LENGTH:
            if n - pos < 6:
                return _INCOMPLETE, 0, 0
            length = (buf[pos + 4] << 8) | buf[pos + 5]
            header = 6
            if length > self.max_data_length:
                return _TOO_LONG, header, 0
        end = pos + header + length + 1  # one past CS
        if length < 0 or end > n:
            return _INCOMPLETE, header, end
        if sum(buf[pos + 1:end]) & 0xFF:
            return _BAD_CHECKSUM, header, end
        if buf.find(buf[pos:pos + header], pos + 1, end) >= 0 or (
            self.accept is not None and not self.accept(buf[pos + 1], buf[pos + 2], length)
        ):
            # Its own header again inside it: a truncated frame that took the start of the next one
            # of its kind and passed the 8-bit checksum by chance (1 in 256); a real frame's data
            # repeats its 4-byte header with odds of 2^-32. Searched again like a bad checksum.
            return _REJECTED, header, end
        return _FRAME, header, end

    def _frame_ends_buffer(self, buf: bytearray, pos: int, n: int) -> bool:
        """Whether a complete frame that would be delivered starts after ``pos`` and ends at ``n``."""
        i = buf.find(PREAMBLE, pos + 1)
        while 0 <= i <= n - 5:
            length = buf[i + 3]
            if length == EXTENDED_LENGTH:
                fits = n - i >= 7 and i + 7 + ((buf[i + 4] << 8) | buf[i + 5]) == n
            else:
                fits = i + 5 + length == n
            if fits and self._classify(buf, i, n)[0] == _FRAME:
                return True
            i = buf.find(PREAMBLE, i + 1)
        return False

    def _next(self, buf: bytearray, pos: int, final: bool) -> tuple[Frame | None, int]:
        """The next frame from ``pos`` and where to go on; (None, where the undecided bytes start)
        when there is none yet (``final``: decide all)."""
        n = len(buf)
        find = buf.find
        while True:
            i = find(PREAMBLE, pos)
            if i < 0:
                self.bytes_skipped += n - pos
                return None, n
            if i != pos:
                self.bytes_skipped += i - pos
                pos = i
            kind, header, end = self._classify(buf, pos, n)
            if kind == _FRAME:
                self.frames += 1
                return Frame(buf[pos + 1], buf[pos + 2], bytes(buf[pos + header:end - 1])), end
            if kind == _INCOMPLETE:
                if not final:
                    if not (self.eager and self._frame_ends_buffer(buf, pos, n)):
                        return None, pos
                    self.false_headers += 1
                # an incomplete frame at the end of the stream (or, eager, before a complete one):
                # drop its preamble and look again
            elif kind == _TOO_LONG:
                self.length_errors += 1
            elif kind == _BAD_CHECKSUM:
                self.checksum_failures += 1
            else:
                self.rejected += 1
            self.bytes_skipped += 1
            pos += 1
