"""The coil board protocol: CRC, COBS, every message both ways, the decoder under garbage, the document."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol import coil as P

DOC = Path(P.__file__).with_name("COIL_PROTOCOL.md")
ALL_TYPES = P.COMMANDS + P.BOARD_MESSAGES


def test_crc_check_value():
    # the catalogue's check value of CRC-16/CCITT-FALSE, and the bitwise form the document gives
    assert P.crc16_ccitt(b"123456789") == 0x29B1

    def bitwise(data: bytes) -> int:
        crc = 0xFFFF
        for b in data:
            crc ^= b << 8
            for _ in range(8):
                crc = (crc << 1) ^ 0x1021 if crc & 0x8000 else crc << 1
                crc &= 0xFFFF
        return crc

    for data in (b"", b"\x00", b"\xff" * 7, bytes(range(256))):
        assert P.crc16_ccitt(data) == bitwise(data)


@pytest.mark.parametrize(
    "raw, encoded",
    [
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
        (bytes(range(1, 256)) + b"\x00", b"\xff" + bytes(range(1, 255)) + b"\x02\xff\x01"),
    ],
)
def test_cobs_vectors(raw, encoded):
    # the published examples (Cheshire & Baker; Wikipedia's table)
    assert P.cobs_encode(raw) == encoded
    assert P.cobs_decode(encoded) == raw


@given(st.binary(max_size=600))
def test_cobs_round_trip(data):
    enc = P.cobs_encode(data)
    assert 0 not in enc
    assert P.cobs_decode(enc) == data


@given(st.binary(max_size=80))
def test_cobs_decode_garbage_never_raises(data):
    out = P.cobs_decode(data)
    assert out is None or P.cobs_encode(out) == data


def _field_values(cls, draw):
    vals = {}
    for name, _wire, lo, hi in cls.LAYOUT:
        vals[name] = draw(st.integers(lo, hi))
    return vals


@st.composite
def messages(draw):
    cls = draw(st.sampled_from(ALL_TYPES))
    vals = _field_values(cls, draw)
    if cls is P.Configure:
        n = vals["n_pulses"]
        order = [draw(st.integers(0, 2)) if j < n else P.NO_COIL for j in range(3)]
        vals.update(order0=order[0], order1=order[1], order2=order[2])
        vals["slot_samples"] = draw(st.integers(1, 0xFFFF // 3))
        vals["period_samples"] = draw(st.integers(n * vals["slot_samples"], 0xFFFF))
    if cls is P.Fault:
        vals["coil"] = draw(st.sampled_from([0, 1, 2, P.NO_COIL]))
    if cls is P.Status:
        vals["ref_seq"] = draw(st.none() | st.integers(0, 0xFFFF))
    return cls(**vals)


@given(messages(), st.integers(0, 0xFFFF))
def test_every_message_round_trips(msg, seq):
    wire = P.encode_frame(msg, seq)
    assert wire.endswith(b"\x00") and 0 not in wire[:-1]
    assert len(wire) <= P.MAX_ENCODED + 1
    dec = P.FrameDecoder()
    assert dec.feed(wire) == [P.Frame(seq, msg)]
    assert dec.stats.frames == 1 and dec.stats.dropped == 0


def test_each_type_is_covered_and_distinct():
    codes = [m.TYPE for m in ALL_TYPES] + [P.StatusReply.TYPE]
    assert len(set(codes)) == len(codes) == len(P.MsgType)
    assert all(c < 0x80 for c in (m.TYPE for m in P.COMMANDS))
    assert all(c >= 0x80 for c in (m.TYPE for m in P.BOARD_MESSAGES))
    assert all(P.Message.payload_len.__func__(m) <= P.MAX_PAYLOAD for m in ALL_TYPES)


@pytest.mark.parametrize(
    "msg, field",
    [
        (P.Configure(current1_ma=25_000), "current1_ma"),
        (P.Configure(pulse_us=50), "pulse_us"),
        (P.Configure(n_pulses=2), "order2"),  # unused entry must be 0xFF
        (P.Configure(order1=5), "order1"),
        (P.Configure(slot_samples=30), "slot_samples"),  # 3 x 30 > 72
        (P.Arm(start_index=-1, ref_count=0, ref_index=0), "start_index"),
        (P.Arm(start_index=1 << 32, ref_count=0, ref_index=0), "start_index"),
        (P.FireOnce(coil=3, current_ma=100, pulse_us=1000), "coil"),
        (P.Fault(kind=9, coil=0, count=0), "kind"),
        (P.Fault(kind=1, coil=7, count=0), "coil"),
        (P.Ack(ref_seq=70000, ref_type=1), "ref_seq"),
        (P.Hello(protocol_major=1.5), "protocol_major"),
        (P.Hello(protocol_major=True), "protocol_major"),
    ],
)
def test_encode_range_errors_name_the_field(msg, field):
    with pytest.raises(P.ProtocolError, match=rf"{type(msg).__name__}\.{field}\b") as info:
        P.encode_frame(msg, 0)
    assert info.value.kind == "range" and info.value.offset == type(msg).offset_of(field)


def test_seq_out_of_range():
    with pytest.raises(P.ProtocolError, match="seq"):
        P.encode_frame(P.KeepAlive(), 65536)


def _frame(msg_type: int, seq: int, payload: bytes) -> bytes:
    raw = struct.pack("<BH", msg_type, seq) + payload
    return P.cobs_encode(raw + struct.pack("<H", P.crc16_ccitt(raw))) + b"\x00"


def test_decoder_classifies_damage():
    good = P.encode_frame(P.KeepAlive(), 1)
    flipped = bytearray(good)
    flipped[1] ^= 0x01  # the type byte: a CRC error
    cases = [
        (bytes(flipped), "crc_errors"),
        (b"\x05\x11\x22\x00", "cobs_errors"),  # code 5 points past the end
        (b"\x03\x01\x02\x00", "too_short"),
        (_frame(0x7E, 2, b""), "unknown_type"),
        (_frame(P.MsgType.ARM, 3, b"\x01\x02"), "bad_payload"),  # short payload
        (_frame(P.MsgType.STATUS, 4, bytes([9]) + bytes(25)), "bad_payload"),  # state 9 out of range
    ]
    for data, counter in cases:
        dec = P.FrameDecoder()
        assert dec.feed(data) == []
        assert getattr(dec.stats, counter) == 1, (data, dec.stats)
        assert dec.stats.bytes_skipped == len(data)
        assert dec.feed(good) == [P.Frame(1, P.KeepAlive())]  # and the next frame is fine


def test_board_side_decoder_reports_what_to_nak():
    dec = P.FrameDecoder(report_undecodable=True)
    [f1] = dec.feed(_frame(0x7E, 2, b"xy"))
    [f2] = dec.feed(_frame(P.MsgType.ARM, 3, b"\x01"))
    [f3] = dec.feed(_frame(P.MsgType.CONFIGURE, 4, P.Configure().payload()[:16] + b"\xff\xff" + bytes(9)))
    assert (f1.seq, f1.message.kind) == (2, "type")
    assert (f2.seq, f2.message.kind) == (3, "length")
    assert (f3.seq, f3.message.kind, f3.message.offset) == (4, "range", 16)  # current0_ma = 65535


def test_longer_payload_accepted_for_minor_versions():
    payload = P.Ack(5, 2).payload() + b"\x07\x07"  # a later minor appends fields
    assert P.FrameDecoder().feed(_frame(P.MsgType.ACK, 9, payload)) == [P.Frame(9, P.Ack(5, 2))]


def test_buffer_is_bounded():
    dec = P.FrameDecoder()
    dec.feed(b"\x01" * 10_000)
    assert len(dec._buf) <= P.MAX_ENCODED
    assert dec.stats.too_long == 1
    good = P.encode_frame(P.Stop(), 7)
    assert dec.feed(b"\x00" + good) == [P.Frame(7, P.Stop())]
    assert dec.stats.bytes_skipped == 10_001


@given(
    st.lists(st.tuples(st.binary(max_size=90), messages()), min_size=1, max_size=12),
    st.lists(st.integers(1, 40), min_size=1, max_size=50),
)
def test_decoder_survives_garbage_and_chunking(items, cuts):
    """Garbage (anything, up to a delimiter) between valid frames, the stream cut at arbitrary points:
    the decoder never raises, every valid frame comes out in order, and the chunking changes nothing."""
    stream = bytearray()
    frames = []
    for i, (junk, msg) in enumerate(items):
        stream += junk + b"\x00"
        stream += P.encode_frame(msg, i)
        frames.append(P.Frame(i, msg))
    whole = P.FrameDecoder().feed(bytes(stream))
    dec = P.FrameDecoder()
    got = []
    pos = 0
    k = 0
    while pos < len(stream):
        step = cuts[k % len(cuts)]
        got += dec.feed(bytes(stream[pos : pos + step]))
        pos += step
        k += 1
    assert got == whole
    # the valid frames are a subsequence (garbage can only add frames, by a CRC match of 1 in 65536)
    it = iter(got)
    assert all(any(g == f for g in it) for f in frames)
    assert dec.stats.bytes_in == len(stream)
    assert len(dec._buf) <= P.MAX_ENCODED


def test_seq_tracker_counts_lost_duplicates_restarts():
    t = P.SeqTracker()
    verdicts = [t.check(s) for s in (10, 11, 11, 14, 12, 15, 0, 1, 1, 5)]
    assert verdicts.count(P.SeqVerdict.DUPLICATE) == 2  # the second 11, the second 1
    # 12, 13 missing, then 12 came late; 0 after 15 is a restart; 2, 3, 4 missing
    assert (t.lost, t.late, t.restarts) == (1 + 3, 1, 1)
    w = P.SeqTracker()
    for s in (65534, 65535, 0, 1):
        assert w.check(s) == P.SeqVerdict.NEW
    assert (w.lost, w.restarts) == (0, 0)  # the wrap is not a restart
    # a board that resets within the window of its last boot (a brown-out loop): its second life's
    # frames are new, not duplicates of the first's; a seq 0 repeated at once is a duplicate
    b = P.SeqTracker()
    first = [b.check(s) for s in range(9)]
    second = [b.check(s) for s in (0, 0, *range(1, 10))]
    assert set(first) == {P.SeqVerdict.NEW} and second.count(P.SeqVerdict.DUPLICATE) == 1
    assert second[1] == P.SeqVerdict.DUPLICATE and (b.restarts, b.duplicates, b.lost) == (1, 1, 0)


# ------------------------------------------------------------------------------------------ document
EXAMPLE = re.compile(r"```text\n(?P<expr>\w+\(.*?\)) seq=(?P<seq>\d+)\nframe: (?P<frame>[0-9A-F ]+)\n"
                     r"wire:  (?P<wire>[0-9A-F ]+)\n```")


def test_document_examples_byte_for_byte():
    text = DOC.read_text()
    examples = list(EXAMPLE.finditer(text))
    assert len(examples) >= 10
    seen = set()
    for m in examples:
        msg = eval(m["expr"], {k: getattr(P, k) for k in dir(P)})  # noqa: S307 - our own document
        seq = int(m["seq"])
        wire = P.encode_frame(msg, seq)
        assert wire == bytes.fromhex(m["wire"]), m["expr"]
        assert P.cobs_decode(wire[:-1]) == bytes.fromhex(m["frame"]), m["expr"]
        assert P.FrameDecoder().feed(bytes.fromhex(m["wire"])) == [P.Frame(seq, msg)]
        seen.add(type(msg))
    assert len(seen) >= 10


def _doc_tables() -> dict[str, list[tuple[int, str, str]]]:
    """Per '### 0xNN NAME' heading, the (offset, field, type) rows of its field table."""
    out: dict[str, list[tuple[int, str, str]]] = {}
    current = None
    for line in DOC.read_text().splitlines():
        h = re.match(r"### 0x([0-9A-F]{2}) (\w+)", line)
        if h:
            current = h[2]
            out[current] = []
            continue
        row = re.match(r"\| (\d+) \| (\w+) \| (u8|u16|i16|u32|i32) \|", line)
        if row and current:
            out[current].append((int(row[1]), row[2], row[3]))
    return out


def test_document_tables_match_the_layouts():
    tables = _doc_tables()
    for cls in ALL_TYPES:
        name = cls.TYPE.name
        assert name in tables, f"{name} has no section in {DOC.name}"
        rows = [(cls.offset_of(f), f, w) for f, w, _, _ in cls.LAYOUT]
        assert tables[name] == rows, name
    # and the heading's type code is the code's
    for m in re.finditer(r"### 0x([0-9A-F]{2}) (\w+)", DOC.read_text()):
        assert P.MsgType[m[2]] == int(m[1], 16)
