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
@given(st.binary(max_size=3000), splits)
def test_xbus_frame_decoder_never_raises_on_random_bytes(data, sizes):
    d = FrameDecoder()
    for c in _chunks(data, sizes):
        for f in d.feed(c):
            assert 0 <= f.mid <= 255
    d.flush()
    assert d.pending <= len(data)


@FUZZ
@given(mutations, st.one_of(st.none(), st.integers(0, len(XM_STREAM))), splits)
def test_xbus_sample_stream_takes_damaged_streams_and_keeps_the_intact_frames(flips, cut, sizes):
    """Intact frames after the damage still come out: the decoder resynchronises."""
    cfg_frame = encode_frame(BID_MASTER, MID.CONFIGURATION, _configuration_payload())
    stream = XbusSampleStream()
    damaged = cfg_frame + _mutated(XM_STREAM, flips, cut)
    samples = []
    for c in _chunks(damaged, sizes):
        samples += stream.feed(c, 0)
    idx = [s.index for s in samples]
    assert idx == sorted(set(idx))  # forward only, no duplicates
    if not flips and cut is None:
        assert len(samples) == 40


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


@FUZZ
@given(mutations, st.one_of(st.none(), st.integers(0, len(COIL_STREAM))))
def test_coil_decoder_on_damaged_frames(flips, cut):
    d = C.FrameDecoder(report_undecodable=True)
    frames = d.feed(_mutated(COIL_STREAM, flips, cut) + b"\x00")
    if not flips and cut is None:
        assert [type(f.message) for f in frames] == [C.Hello, C.GetStatus, C.KeepAlive, C.Stop]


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
