"""Malformed input to every parser of outside data: property-based (hypothesis).

Each parser either never raises on input (the streaming decoders, the recording reader: damage is
counted and skipped) or raises only its documented error type (the message parsers: ValueError /
ProtocolError; the configuration: ConfigError; scenarios: ScenarioError). Inputs: random bytes,
valid streams cut at random places or with random bytes flipped, and valid documents with one value
anywhere replaced by a random one (which reaches the validation behind the TOML parser)."""

from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.coil_stream import CoilEventStream
from drivers.recording import RecordingReader, RecordingWriter
from drivers.xbus_stream import XbusSampleStream
from firmware_protocol import coil as C
from firmware_protocol.xbus import BID_MASTER, MID, FrameDecoder, encode_frame
from firmware_protocol.xbus_messages import (
    MTDataBlock,
    XMLayout,
    parse_configuration,
    parse_error,
    parse_init_bus_results,
)
from tracker.config import ConfigError, config_from_dict, default_text, load_config, loads
from tracker.replay import INPUT_CHANNELS, InputDecoder
from tracker.simulation.scenario import SCENARIO_DIR, ScenarioError, load_scenario, parse_scenario

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
LAYOUT = XMLayout.uniform(3)


def _xm_stream(n: int) -> bytes:
    out = bytearray()
    for k in range(n):
        block = MTDataBlock(acc_mps2=(0.1 * k, 0.0, 9.81), gyr_radps=(0.0, 0.01, 0.0),
                            mag_norm=(0.4, 0.0, -0.9))
        blocks = [block] * 3
        out += encode_frame(BID_MASTER, MID.MTDATA, LAYOUT.build(k, blocks))
    return bytes(out)


XM_STREAM = _xm_stream(40)


def _coil_stream() -> bytes:
    msgs = [C.Hello(), C.GetStatus(), C.KeepAlive(), C.Stop()]
    return b"".join(C.encode_frame(m, i) for i, m in enumerate(msgs))


COIL_STREAM = _coil_stream()


def _mutated(data: bytes, flips: list[tuple[int, int]], cut: int | None) -> bytes:
    b = bytearray(data)
    for pos, val in flips:
        b[pos % len(b)] = val
    return bytes(b[:cut] if cut is not None else b)


mutations = st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=30)
splits = st.lists(st.integers(1, 300), min_size=1, max_size=20)


def _chunks(data: bytes, sizes: list[int]):
    i, k = 0, 0
    while i < len(data):
        n = sizes[k % len(sizes)]
        yield data[i:i + n]
        i += n
        k += 1


# ---------------------------------------------------------------------------------------------------
# Xbus
# ---------------------------------------------------------------------------------------------------
@FUZZ
@given(st.binary(max_size=3000), splits, st.booleans())
def test_xbus_frame_decoder_never_raises_on_random_bytes(data, sizes, eager):
    """Whatever comes out is a frame that was in the input, and every byte is accounted for: in a
    frame delivered, or counted as skipped (nothing held back after the end of the stream)."""
    d = FrameDecoder(eager=eager)
    out = []
    for c in _chunks(data, sizes):
        out += d.feed(c)
    out += d.flush()
    assert d.pending == 0 and d.frames == len(out) and d.bytes_in == len(data)
    assert d.bytes_skipped + sum(len(f.encode()) for f in out) == len(data)
    at = 0
    for f in out:  # in order, each one a run of the input
        at = data.index(f.encode(), at) + len(f.encode())


FRAME_LEN = len(XM_STREAM) // 40
assert XM_STREAM.count(0xFA) == 40  # the preambles only: no byte of the data can start a false frame
# at most one damaged byte per frame (frame number -> (offset in it, new value)), often in the header
# (preamble, BID, MID, length: the cases resynchronisation is about)
damage = st.dictionaries(
    st.integers(0, 39),
    st.tuples(st.one_of(st.integers(0, 3), st.integers(0, FRAME_LEN - 1)), st.integers(0, 255)),
    max_size=12,
)


@FUZZ
@given(damage, st.one_of(st.none(), st.integers(0, len(XM_STREAM))), splits)
def test_xbus_sample_stream_recovers_every_intact_frame_of_a_damaged_stream(damaged, cut, sizes):
    """One byte of some frames changed (never to 0xFA: a stray preamble can start a false frame that
    passes the 8-bit checksum, 1 in 256, and swallows intact ones, the protocol's own limit), the stream
    cut anywhere: every intact frame before the cut is a sample, in order, with its values, and the
    counters say exactly what was lost (the decoder resynchronises one byte at a time; a damaged
    length that passes the checksum is refused by the layout)."""
    b = bytearray(XM_STREAM)
    for k, (off, val) in damaged.items():
        i = k * FRAME_LEN + off
        b[i] = next(v for v in (val, b[i] ^ 0x01, b[i] ^ 0x02) if v not in (b[i], 0xFA))
    data = bytes(b[:cut])
    n = len(data)
    intact = [k for k in range(40) if k not in damaged and (k + 1) * FRAME_LEN <= n]
    cfg_frame = encode_frame(BID_MASTER, MID.CONFIGURATION, _configuration_payload())
    stream = XbusSampleStream()
    samples = stream.feed(cfg_frame, 0)
    for c in _chunks(data, sizes):
        samples += stream.feed(c, 0)
    samples += stream.flush()
    assert [s.counter for s in samples] == [s.index for s in samples] == intact
    for s in samples:
        assert s.acc_mps2[2, 0] == np.float32(0.1 * s.counter) and s.mag_norm[1, 2] == np.float32(-0.9)
    c = stream.counters
    steps = np.diff(intact)
    assert (c.samples, c.gaps, c.gap_events) == (len(intact), int(np.sum(steps - 1)), int(np.sum(steps > 1)))
    assert c.duplicates == c.backwards == c.restarts == c.bad_mtdata == stream.unconfigured == 0
    d = stream.decoder
    assert d.frames == 1 + len(intact) and d.pending == 0 and d.length_errors == 0
    assert d.bytes_skipped == n - len(intact) * FRAME_LEN
    # each damaged frame whose preamble is left and whose (damaged) claimed length ends within the
    # stream fails once: its checksum, or the layout (a damaged length whose checksum passes by chance)
    failing = 0
    for k, (off, _) in damaged.items():
        start = k * FRAME_LEN
        if off == 0 or start + 4 > n:
            continue
        length, header = b[start + 3], 4
        if length == 0xFF:
            length, header = int.from_bytes(b[start + 4:start + 6], "big"), 6
        failing += start + header + length + 1 <= n
    assert d.checksum_failures + d.rejected == failing


def _configuration_payload() -> bytes:
    from firmware_protocol.xbus_messages import (
        BlockLayout,
        Configuration,
        DeviceConfig,
        OutputMode,
        build_configuration,
        rate_to_period,
    )

    mode = int(OutputMode.CALIBRATED)
    size = BlockLayout(mode, 0).size
    devices = tuple(DeviceConfig(0x00300100 + i, size, mode, 0) for i in range(3))
    cfg = Configuration(master_did=0x00500321, period=rate_to_period(120.0), devices=devices)
    return build_configuration(cfg)


@FUZZ
@given(st.binary(max_size=400))
def test_xbus_message_parsers_raise_only_value_error(data):
    for parse in (parse_configuration, parse_error, parse_init_bus_results, LAYOUT.parse):
        try:
            parse(data)
        except ValueError:
            pass


# ---------------------------------------------------------------------------------------------------
# coil board
# ---------------------------------------------------------------------------------------------------
@FUZZ
@given(st.binary(max_size=2000), splits)
def test_coil_decoders_never_raise_on_random_bytes(data, sizes):
    d = C.FrameDecoder(report_undecodable=True)
    s = CoilEventStream()
    for c in _chunks(data, sizes):
        d.feed(c)
        s.feed_board(c)
        s.feed_host(c)


COIL_MSGS = (C.Hello(), C.GetStatus(), C.KeepAlive(), C.Stop())
COIL_SENT = {C.encode_frame(m, i): (i, m) for i, m in enumerate(COIL_MSGS)}  # frame -> (seq, message)
assert b"".join(COIL_SENT) == COIL_STREAM


@FUZZ
@given(mutations, st.one_of(st.none(), st.integers(0, len(COIL_STREAM))), splits)
def test_coil_decoder_on_damaged_frames(flips, cut, sizes):
    """Frames end at the 0x00 delimiter whatever the damage: the streaming decoder, fed in any chunks,
    gives what each delimited run alone gives (every intact frame as sent), and its counters are the
    sum of theirs (nothing lost or counted twice across frames)."""
    data = _mutated(COIL_STREAM, flips, cut) + b"\x00"
    d = C.FrameDecoder(report_undecodable=True)
    frames = [f for c in _chunks(data, sizes) for f in d.feed(c)]
    expected, stats = [], C.DecoderStats()
    for run in data.split(b"\x00")[:-1]:
        alone = C.FrameDecoder(report_undecodable=True)
        got = alone.feed(run + b"\x00")
        if run + b"\x00" in COIL_SENT:  # intact: exactly the frame sent
            assert [(f.seq, f.message) for f in got] == [COIL_SENT[run + b"\x00"]]
        expected += got
        for name in C.DecoderStats.__dataclass_fields__:
            setattr(stats, name, getattr(stats, name) + getattr(alone.stats, name))
    assert frames == expected and d.stats == stats
    if not flips and cut is None:
        assert [type(f.message) for f in frames] == [C.Hello, C.GetStatus, C.KeepAlive, C.Stop]
        assert d.stats.dropped == 0 and d.stats.bytes_skipped == 1  # the empty frame of the extra 0x00


@FUZZ
@given(st.integers(0, 255), st.binary(max_size=80))
def test_coil_message_decoding_raises_only_protocol_error(msg_type, payload):
    try:
        C.decode_message(msg_type, payload)
    except C.ProtocolError:
        pass


@FUZZ
@given(st.sampled_from(INPUT_CHANNELS + ("unknown",)), st.binary(max_size=500))
def test_input_decoder_never_raises(channel, data):
    InputDecoder().feed(channel, data, 0)


# ---------------------------------------------------------------------------------------------------
# recordings
# ---------------------------------------------------------------------------------------------------
def _recording_bytes() -> bytes:
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "r.mcap"
        with RecordingWriter(p, {"dids": [1, 2]}, flush_interval_ns=50_000_000) as w:
            w.attach("config.toml", b"[zenoh]\n")
            for k in range(60):
                w.write_bytes("xbus_master", k * 10_000_000, XM_STREAM[k * 7:k * 7 + 50])
                if k % 10 == 0:
                    w.write_json("poses", k * 10_000_000, {"index": k, "x": math.nan})
            w.add_metadata("devices", {"xm_did": "00500321"})
        return p.read_bytes()


RECORDING = _recording_bytes()


@FUZZ
@given(st.integers(0, len(RECORDING)))
def test_recording_reader_on_a_truncated_file_keeps_every_complete_record(tmp_path_factory, cut):
    p = tmp_path_factory.mktemp("rec") / "cut.mcap"
    p.write_bytes(RECORDING[:cut])
    r = RecordingReader(p)
    msgs = list(r)
    full = list(RecordingReader(_write(tmp_path_factory, RECORDING)))
    assert msgs == full[: len(msgs)]  # a prefix of the real records, in order
    if cut < len(RECORDING):
        assert r.truncated or len(msgs) == len(full)


def _write(factory, data: bytes):
    p = factory.mktemp("rec") / "x.mcap"
    p.write_bytes(data)
    return p


@FUZZ
@given(st.one_of(st.binary(max_size=3000), st.builds(_mutated, st.just(RECORDING), mutations, st.none())))
def test_recording_reader_never_raises_on_garbage(tmp_path_factory, data):
    r = RecordingReader(_write(tmp_path_factory, data))
    for _ in r.messages():
        pass
    len(r)
    r.metadata_json("dids")


# ---------------------------------------------------------------------------------------------------
# configuration and scenario files
# ---------------------------------------------------------------------------------------------------
DEFAULT_DOC = tomllib.loads(default_text())
SCENARIO_DOC = tomllib.loads((SCENARIO_DIR / "arm_walking.toml").read_text())

values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=8,
)


def _paths(doc, prefix=()):
    """Every (path to a value) in a nested dict/list document."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc)
    for k, v in items:
        out.append((*prefix, k))
        if isinstance(v, dict | list):
            out += _paths(v, (*prefix, k))
    return out


def _replace(doc, path, value):
    d = copy.deepcopy(doc)
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is None:
        del node[path[-1]]  # None: the key goes missing
    else:
        node[path[-1]] = value
    return d


DEFAULT_PATHS = _paths(DEFAULT_DOC)
SCENARIO_PATHS = _paths(SCENARIO_DOC)


@FUZZ
@given(st.text(max_size=300))
def test_config_text_raises_only_config_error(text):
    try:
        loads(text, file="fuzz.toml")
    except ConfigError:
        pass


@FUZZ
@given(st.sampled_from(DEFAULT_PATHS), values)
def test_config_with_any_value_replaced_raises_only_config_error(path, value):
    try:
        config_from_dict(_replace(DEFAULT_DOC, path, value), file="fuzz.toml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.toml")


@FUZZ
@given(st.binary(max_size=200))
def test_config_file_of_random_bytes_raises_only_config_error(tmp_path_factory, data):
    p = _write(tmp_path_factory, data)
    try:
        load_config(p)
    except ConfigError:
        pass


@FUZZ
@given(st.sampled_from(SCENARIO_PATHS), values)
def test_scenario_with_any_value_replaced_raises_only_scenario_error(path, value):
    try:
        parse_scenario(_replace(SCENARIO_DOC, path, value), "fuzz.toml")
    except ScenarioError as exc:
        assert str(exc).startswith("fuzz.toml")


@FUZZ
@given(st.binary(max_size=200))
def test_scenario_file_of_random_bytes_raises_only_scenario_error(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("sc") / "fuzz.toml"
    p.write_bytes(data)
    try:
        load_scenario(p)
    except ScenarioError:
        pass


def test_the_fuzzed_documents_are_valid_before_mutation():
    """The starting points parse (so a mutation, not the base, is what the tests above exercise)."""
    config_from_dict(copy.deepcopy(DEFAULT_DOC))
    parse_scenario(copy.deepcopy(SCENARIO_DOC), "arm_walking.toml")
    assert len(list(RecordingReader(_write_plain(RECORDING)))) == 66


def _write_plain(data: bytes):
    import tempfile
    from pathlib import Path

    d = Path(tempfile.mkdtemp())
    p = d / "ok.mcap"
    p.write_bytes(data)
    return p
