"""The Xbus frame format and the streaming decoder (firmware_protocol.xbus)."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol.xbus import (
    ERROR_CODES,
    MAX_DATA_LENGTH,
    MID,
    Frame,
    FrameDecoder,
    checksum,
    encode_frame,
    error_meaning,
    message_name,
)

# the known-good frames of reference/xbus.md
KNOWN = [
    ("ReqDID", 0xFF, 0x00, b"", "FA FF 00 00 01"),
    ("GoToConfig", 0xFF, 0x30, b"", "FA FF 30 00 D1"),
    ("ReqOutputMode", 0xFF, 0xD0, b"", "FA FF D0 00 31"),
    ("SetOutputModeAck", 0xFF, 0xD1, b"", "FA FF D1 00 30"),
    ("SetPeriod", 0xFF, 0x04, bytes.fromhex("0480"), "FA FF 04 02 04 80 77"),
    ("SetOutputSettings", 0x01, 0xD2, bytes(4), "FA 01 D2 04 00 00 00 00 29"),
    ("DeviceID", 0xFF, 0x01, b"", "FA FF 01 00 00"),  # a checksum of 0x00 is legal
]


@pytest.mark.parametrize("name,bid,mid,data,wire", KNOWN)
def test_known_good_frames_encode_byte_for_byte(name, bid, mid, data, wire):
    assert encode_frame(bid, mid, data) == bytes.fromhex(wire)
    assert message_name(mid, len(data)) == name


@pytest.mark.parametrize("name,bid,mid,data,wire", KNOWN)
def test_known_good_frames_decode(name, bid, mid, data, wire):
    d = FrameDecoder()
    assert d.feed(bytes.fromhex(wire)) == [Frame(bid, mid, data)]
    assert d.counters()["bytes_skipped"] == 0 and d.pending == 0


def test_set_period_1152_is_100_hz_frame():
    assert MID.PERIOD == 0x04 and (1152).to_bytes(2, "big") == bytes.fromhex("0480")


def test_checksum_makes_sum_zero():
    body = bytes.fromhex("FF0402 0480")
    assert (sum(body) + checksum(body)) % 256 == 0


def test_extended_length_from_255_bytes():
    short = encode_frame(0xFF, 0x32, bytes(254))
    assert short[3] == 254 and len(short) == 4 + 254 + 1
    long = encode_frame(0xFF, 0x32, bytes(range(256)) * 2)
    assert long[3] == 0xFF and long[4:6] == (512).to_bytes(2, "big") and len(long) == 6 + 512 + 1
    assert FrameDecoder().feed(long) == [Frame(0xFF, 0x32, bytes(range(256)) * 2)]


def test_names_and_error_meanings():
    assert message_name(0x32) == "MTData"
    assert message_name(0x05, 2) == "ReqPeriodAck" and message_name(0x05, 0) == "SetPeriodAck"
    assert message_name(0x77) == "Unknown0x77"
    assert error_meaning(26) == ERROR_CODES[26] and "255" in ERROR_CODES[26]
    assert "unknown" in error_meaning(99)


def test_encode_rejects_what_does_not_fit():
    with pytest.raises(ValueError, match="16-bit"):
        encode_frame(0xFF, 0x32, bytes(70000))
    with pytest.raises(ValueError, match="BID"):
        encode_frame(256, 0x32)


def test_one_byte_resync_finds_a_frame_inside_a_false_frames_claimed_length():
    real = encode_frame(0xFF, 0x31)
    # a false preamble claiming 10 data bytes: the real frame sits inside that length
    stream = b"\xfa\x01\x02\x0a" + real + b"\x00" * 6
    d = FrameDecoder()
    assert d.feed(stream) == [Frame(0xFF, 0x31)]
    assert d.checksum_failures == 1
    assert d.bytes_skipped == 4 + 6


def test_impossible_length_is_garbage_and_counted():
    real = encode_frame(0xFF, 0x0D, bytes(20))
    claimed = MAX_DATA_LENGTH + 1
    d = FrameDecoder()
    out = d.feed(b"\xfa\xff\x32\xff" + claimed.to_bytes(2, "big") + real)
    assert out == [Frame(0xFF, 0x0D, bytes(20))]
    assert d.length_errors == 1 and d.bytes_skipped == 6


def test_buffer_stays_bounded():
    d = FrameDecoder()
    for _ in range(200):
        d.feed(bytes(range(256)).replace(b"\xfa", b"") * 20)
    assert d.pending == 0
    # a preamble claiming the largest legal length is held back, never more than one frame
    d.feed(b"\xfa\xff\x32\xff" + MAX_DATA_LENGTH.to_bytes(2, "big"))
    for _ in range(100):
        d.feed(b"\x00" * 100)
        assert d.pending <= MAX_DATA_LENGTH + 7


def test_flush_recovers_a_frame_after_a_truncated_one():
    real = encode_frame(0xFF, 0x31)
    d = FrameDecoder()
    # a truncated header whose claimed length (0xF0) runs past the end of the capture
    assert d.feed(b"\xfa\xff\x32\xf0" + real) == []
    assert d.flush() == [Frame(0xFF, 0x31)]
    assert d.bytes_skipped == 4 and d.pending == 0


def reference_decode(data: bytes, max_len: int = MAX_DATA_LENGTH) -> list[Frame]:
    """The resync rule of reference/xbus.md (plus the decoder's own-header rule), written as plainly
    as possible, one position at a time."""
    frames, i, n = [], 0, len(data)
    while i < n:
        if data[i] != 0xFA or i + 4 > n:
            i += 1
            continue
        length, header = data[i + 3], 4
        if length == 0xFF:
            if i + 6 > n:
                i += 1
                continue
            length, header = data[i + 4] * 256 + data[i + 5], 6
            if length > max_len:
                i += 1
                continue
        end = i + header + length + 1
        if end > n or sum(data[i + 1:end]) % 256:
            i += 1
            continue
        if data[i:i + header] in data[i + 1:end]:
            # the decoder's rule beyond xbus.md: a frame that holds its own header again is a cut frame
            # that took the next one's start and passed the 8-bit checksum by chance; searched again
            i += 1
            continue
        frames.append(Frame(data[i + 1], data[i + 2], data[i + header:end - 1]))
        i = end
    return frames


def _chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(points, points[1:], strict=False)]


frames_st = st.builds(
    Frame,
    st.integers(0, 255),
    st.integers(0, 255),
    st.one_of(st.binary(max_size=40), st.binary(min_size=250, max_size=300)),
)
# garbage without 0xFA: with a preamble inside, garbage can (with odds 1/256) checksum into a frame that
# swallows a real one; that is the protocol, covered by the differential test below
garbage_st = st.binary(max_size=30).map(lambda b: b.replace(b"\xfa", b"\x00"))


@given(st.lists(st.tuples(garbage_st, frames_st), max_size=12), garbage_st,
       st.lists(st.integers(0, 10_000), max_size=30))
def test_frames_mixed_with_garbage_in_any_chunking_come_out_intact_and_in_order(pairs, tail, cuts):
    stream = b"".join(g + f.encode() for g, f in pairs) + tail
    d = FrameDecoder()
    out = []
    for chunk in _chunked(stream, cuts):
        out += d.feed(chunk)
    out += d.flush()
    assert out == [f for _, f in pairs]
    assert d.bytes_skipped == sum(len(g) for g, _ in pairs) + len(tail)
    assert d.frames == len(pairs)


@given(st.binary(max_size=600), st.lists(st.integers(0, 10_000), max_size=40))
def test_random_bytes_never_raise_and_match_the_reference_decoder(data, cuts):
    d = FrameDecoder(max_data_length=300)
    out = []
    for chunk in _chunked(data, cuts):
        out += d.feed(chunk)
    out += d.flush()
    assert out == reference_decode(data, max_len=300)
    assert d.bytes_skipped + sum(len(f.encode()) for f in out) == len(data)


@given(st.lists(st.one_of(frames_st.map(Frame.encode), st.binary(max_size=12),
                          st.just(b"\xfa"), st.just(b"\xfa\xff\x32")), max_size=20),
       st.lists(st.integers(0, 10_000), max_size=30))
def test_stray_preambles_and_cut_frames_match_the_reference_decoder(parts, cuts):
    data = b"".join(parts)
    d = FrameDecoder()
    out = []
    for chunk in _chunked(data, cuts):
        out += d.feed(chunk)
    out += d.flush()
    assert out == reference_decode(data)


def test_one_byte_at_a_time():
    frames = [Frame(0xFF, 0x32, bytes(range(i, i + 30))) for i in range(10)]
    stream = b"".join(f.encode() for f in frames)
    d = FrameDecoder()
    out = [f for b in stream for f in d.feed(bytes((b,)))]
    assert out == frames


def test_a_run_of_preambles_passing_the_checksum_by_chance_hides_no_frame():
    """Found by hypothesis: FA FA FA FA claims 250 bytes (LEN = 0xFA) that pass the 8-bit checksum by
    chance and swallow the real frame right behind it. Its header repeats inside it (the run overlaps
    itself), so the decoder refuses it and searches on, like the reference decoder above."""
    payload = bytearray(range(250))
    # make the false frame's checksum pass: its bytes are FA FA FA, the real header, payload[:247]
    payload[0] = (-(5 * 0xFA + 0x17 + 0xD0 + sum(payload[1:247]))) % 256
    real = Frame(0x17, 0xD0, bytes(payload))
    data = b"\xfa" * 4 + real.encode()
    assert sum(data[1:255]) % 256 == 0  # the false frame at 0 is checksum-valid
    d = FrameDecoder()
    assert d.feed(data) + d.flush() == [real] == reference_decode(data)
    assert d.rejected == 1


def test_eager_decoding_delivers_a_reply_behind_a_false_header_without_more_bytes():
    """A quiet line (the XM in Config): garbage holding FA + BID + MID + a large length, then the real
    ack. Streaming decoding waits for the 240 bytes claimed (on a quiet line they never come); eager
    decoding, for request/reply traffic, gives the header up as soon as a complete frame ends the bytes
    received, in one chunk or several."""
    ack = encode_frame(0xFF, MID.GOTO_CONFIG_ACK)
    false = b"\x17\xfa\xff\x32\xf0" + b"\x01\x02"  # junk, then a header claiming 240 bytes of MTData
    streaming = FrameDecoder()
    assert streaming.feed(false + ack) == [] and streaming.pending == len(false + ack) - 1
    d = FrameDecoder(eager=True)
    assert d.feed(false + ack) == [Frame(0xFF, MID.GOTO_CONFIG_ACK)]
    assert d.false_headers == 1 and d.bytes_skipped == len(false) and d.pending == 0
    # the false header, then the ack cut in two reads, then a second false header (an extended length)
    # in front of the next reply
    d = FrameDecoder(eager=True)
    assert d.feed(false) == [] and d.feed(ack[:3]) == []
    assert d.feed(ack[3:]) == [Frame(0xFF, MID.GOTO_CONFIG_ACK)]
    did = encode_frame(0xFF, MID.DEVICE_ID, bytes.fromhex("00500321"))
    assert d.feed(b"\xfa\x01\x0d\xff\x07\xd0" + b"\xfa\xff\x03\xc8" + did) == [
        Frame(0xFF, MID.DEVICE_ID, bytes.fromhex("00500321"))]
    assert d.false_headers == 3 and d.counters()["false_headers"] == 3 and d.pending == 0


def test_eager_decoding_still_waits_for_a_frame_that_is_merely_cut():
    """A real frame cut by a read is not given up on: nothing complete ends the bytes received."""
    frames = [encode_frame(0xFF, 0x32, bytes(range(k, k + 110))) for k in range(3)]
    stream = b"".join(frames)
    d = FrameDecoder(eager=True)
    out = []
    for cut in range(0, len(stream), 37):
        out += d.feed(stream[cut:cut + 37])
    assert [f.encode() for f in out] == frames and d.false_headers == 0 and d.bytes_skipped == 0


clean_frames_st = st.builds(
    Frame,
    st.integers(0, 0xF9),
    st.integers(0, 0xF9),
    st.binary(max_size=40).map(lambda b: b.replace(b"\xfa", b"\x00")),
)
# a header claiming more than the whole test stream: it never completes, only resynchronisation (or,
# eager, a complete frame ending a read) gets past it. No other 0xFA in it: a second preamble could
# (1 in 256) start a checksum-valid frame that swallows a real one, in any decoder
false_header_st = st.tuples(
    st.integers(0, 0xF9), st.integers(0, 0xF9),
    st.integers(1500, MAX_DATA_LENGTH).filter(lambda v: v & 0xFF != 0xFA),
).map(lambda t: bytes((0xFA, t[0], t[1], 0xFF)) + t[2].to_bytes(2, "big"))


@given(st.lists(st.tuples(st.one_of(garbage_st, false_header_st), clean_frames_st), max_size=12),
       st.lists(st.integers(0, 10_000), max_size=30))
def test_eager_decoding_delivers_every_frame_that_ends_a_read(pairs, cuts):
    """Eager: whenever a read ends where a frame ends, every frame up to there has come out; in the end
    the same frames as streaming decoding (and the reference decoder) give."""
    stream = b"".join(g + f.encode() for g, f in pairs)
    ends, at = {}, 0
    for k, (g, f) in enumerate(pairs):
        at += len(g) + len(f.encode())
        ends[at] = k + 1
    d = FrameDecoder(eager=True)
    out, at = [], 0
    for chunk in _chunked(stream, cuts):
        out += d.feed(chunk)
        at += len(chunk)
        if at in ends:
            assert out == [f for _, f in pairs[:ends[at]]]
    out += d.flush()
    assert out == [f for _, f in pairs] == reference_decode(stream)
    assert d.bytes_skipped + sum(len(f.encode()) for f in out) == len(stream)
