"""The pure stream parsers behind live taps and replay: XM bytes -> BusSamples, coil bytes -> events."""

from hypothesis import given
from hypothesis import strategies as st

from drivers.coil_stream import CoilEventStream
from drivers.samples import BusSample, CoilFault, CoilFaultKind, PulseEvent, PulseSchedule, ScheduleArmed
from firmware_protocol import coil as C
from tracker.evaluation.table import records_of
from tracker.replay import INPUT_CHANNELS, InputDecoder
from tracker.simulation.export import xm_frames
from tracker.simulation.generate import generate


def _board(msg, seq):
    return C.encode_frame(msg, seq)


def _configure():
    return C.Configure(rate_mhz=120_000, pulse_us=60_000, slot_samples=12, period_samples=72, n_pulses=3,
                       order0=0, order1=1, order2=2, current0_ma=1500, current1_ma=1500, current2_ma=1500,
                       sync_source=0, keepalive_ms=1000, status_period_ms=0)


def test_xm_stream_learns_the_layout_from_the_stream_and_decodes_every_sample():
    res = generate("bench", seed=0, profile="noiseless", keep_internal=False)
    dec = InputDecoder()
    frames = xm_frames(res)
    samples = []
    for _, data in frames:
        samples += dec.feed("xbus_master", data)
    assert [s.index for s in samples] == list(res.index)
    assert dec.xm.unconfigured == 0 and dec.xm.decoder.checksum_failures == 0
    assert abs(samples[100].acc_mps2 - res.acc_mps2[100]).max() < 1e-5  # float32 on the wire


def test_a_damaged_length_that_passes_the_checksum_does_not_swallow_the_next_frame():
    """A length byte 40 too large whose frame passes the 8-bit checksum by chance (1 in 256): the
    false frame takes 40 bytes of the next, real one. It cannot be an MTData of this layout, so its
    bytes are searched again and the real frame is found (the fault suite met this once in a CI run)."""
    res = generate("bench", seed=0, profile="noiseless", keep_internal=False)
    frames = [data for _, data in xm_frames(res)]
    k = next(i for i, d in enumerate(frames) if d[2] == 0x32 and i > 10)  # an MTData frame
    bad = bytearray(frames[k])
    bad[3] += 40
    nxt = frames[k + 1]
    # the false frame: all of the damaged one, then the next frame's first 39 bytes as data and its
    # 40th as checksum; one more damaged data byte makes that checksum pass
    bad[10] = (bad[10] - (sum(bad[1:]) + sum(nxt[:40]))) & 0xFF
    assert (sum(bad[1:]) + sum(nxt[:40])) & 0xFF == 0
    dec = InputDecoder()
    samples = []
    for data in frames[:k] + [bytes(bad)] + frames[k + 1:]:  # frame by frame, as a pty delivers them
        samples += dec.feed("xbus_master", data)
    counters = [int.from_bytes(f[4:6], "big") for f in frames if f[2] == 0x32]
    got = [s.counter for s in samples]
    lost = int.from_bytes(frames[k][4:6], "big")
    assert got == [c for c in counters if c != lost]  # every frame but the damaged one
    assert dec.xm.decoder.rejected >= 1


def test_a_truncated_frame_that_passes_the_checksum_with_the_next_ones_bytes_is_refused():
    """A frame cut off after 65 bytes, completed by the first 14 bytes of the next one, whose checksum
    passes by chance: it holds the next frame's header, so it is refused and the next frame is found
    (the fault suite lost frame 174 this way under load, and took the false frame as a sample)."""
    res = generate("bench", seed=0, profile="noiseless", keep_internal=False)
    frames = [data for _, data in xm_frames(res)]
    k = next(i for i, d in enumerate(frames) if d[2] == 0x32 and i > 10)
    nxt = frames[k + 1]
    cut = bytearray(frames[k][:65])
    need = len(frames[k]) - len(cut)  # bytes of the next frame the false frame takes
    cut[20] = (cut[20] - (sum(cut[1:]) + sum(nxt[:need]))) & 0xFF  # so that its checksum passes
    dec = InputDecoder()
    samples = []
    for data in frames[:k] + [bytes(cut)] + frames[k + 1:]:
        samples += dec.feed("xbus_master", data)
    counters = [int.from_bytes(f[4:6], "big") for f in frames if f[2] == 0x32]
    lost = int.from_bytes(frames[k][4:6], "big")
    assert [s.counter for s in samples] == [c for c in counters if c != lost]
    assert dec.xm.decoder.rejected >= 1


def test_xm_stream_drops_mtdata_before_any_configuration():
    res = generate("bench", seed=0, profile="noiseless", keep_internal=False)
    frames = xm_frames(res)
    dec = InputDecoder()
    assert dec.feed("xbus_master", frames[1][1]) == []
    assert dec.xm.unconfigured == 1


def test_coil_stream_maps_events_only_after_the_board_acknowledged_arm():
    s = CoilEventStream()
    s.feed_host(_board(_configure(), 1) + _board(C.Arm(start_index=200, ref_count=1000, ref_index=100), 2))
    ended = C.PulseEnded(coil=1, slot=1, cycle=0, start_count=1112, end_count=1120, on_us=60_000,
                         current_ma=1490)
    assert s.feed_board(_board(ended, 7)) == []  # not acknowledged yet: no alignment
    armed = s.feed_board(_board(C.Ack(ref_seq=2, ref_type=C.MsgType.ARM), 8))
    assert armed == [ScheduleArmed(200, PulseSchedule())]
    (ev,) = s.feed_board(_board(ended, 9))
    assert ev == PulseEvent(coil=1, cycle=0, slot=1, start_index=212, end_index=220, duration_s=0.06,
                            current_a=1.49)
    (shift,) = s.apply_offset(3)
    assert shift.start_index == 203
    assert s.feed_board(_board(ended, 10))[0].start_index == 215
    (fault,) = s.feed_board(_board(C.Fault(kind=C.FaultKind.BROWN_OUT, coil=C.NO_COIL, count=1200), 11))
    assert isinstance(fault, CoilFault) and fault.kind == CoilFaultKind.BROWN_OUT
    assert s.feed_board(_board(ended, 12)) == []  # the board's count restarted: unmapped until re-armed


def test_a_refused_arm_arms_nothing():
    s = CoilEventStream()
    s.feed_host(_board(_configure(), 1) + _board(C.Arm(start_index=5, ref_count=0, ref_index=0), 2))
    nak = C.Nak(ref_seq=2, ref_type=C.MsgType.ARM, reason=1, detail=0)
    assert s.feed_board(_board(nak, 3)) == [] and s.armed is None and s.counters.naks == 1


CHANNEL = st.sampled_from(INPUT_CHANNELS + ("other",))
CHUNKS = st.lists(st.tuples(CHANNEL, st.binary(max_size=300)), max_size=30)


@given(CHUNKS)
def test_input_decoder_never_raises_on_garbage(chunks):
    dec = InputDecoder()
    for ch, data in chunks:
        dec.feed(ch, data, 0)


def test_garbage_between_real_records_loses_nothing():
    res = generate("bench", seed=0, profile="noiseless", keep_internal=False)
    clean, dirty = InputDecoder(), InputDecoder()
    a = [x for ch, t, d in records_of(res) for x in clean.feed(ch, d, t)]
    b = []
    for i, (ch, t, d) in enumerate(records_of(res)):
        if i % 7 == 0:
            # garbage with no Xbus preamble (a stray 0xFA can swallow a real frame when its false
            # checksum matches, 1 in 256: the protocol's own limit, tested in test_xbus_protocol); COBS
            # garbage ends at a delimiter (else it merges with the next frame, which the CRC rejects)
            b += dirty.feed(ch, b"\x13\x37\x00\x42" if ch == "xbus_master" else b"\x05\x99\x00", t)
        b += dirty.feed(ch, d, t)
    assert [type(x).__name__ + str(getattr(x, "index", getattr(x, "start_index", ""))) for x in a] == [
        type(x).__name__ + str(getattr(x, "index", getattr(x, "start_index", ""))) for x in b
    ]


def test_a_new_measurement_run_is_placed_by_the_host_clock_whatever_its_counter():
    """After a GoToMeasurementAck the XM's counter may start anywhere (the simulated one from 0): the
    first sample of the new run lies where the host clock says, 3 s after the last. Before
    2026-12-24 a run that had stopped at counter 40000 and restarted at 0 looked like a forward gap
    of 25,536 samples (only counters below 32768 were caught, as backwards). A run whose counter goes
    on is placed by its counter."""
    from firmware_protocol.xbus import BID_MASTER, MID, encode_frame

    res = generate("bench", seed=0, profile="noiseless", keep_internal=False)
    frames = xm_frames(res)
    config, mtdata = frames[0][1], [data for _, data in frames[1:41]]

    def with_counter(frame: bytes, counter: int) -> bytes:
        return encode_frame(BID_MASTER, MID.MTDATA, counter.to_bytes(2, "big") + frame[6:-1])

    ack = encode_frame(BID_MASTER, MID.GOTO_MEASUREMENT_ACK, b"")
    for last, restart in ((40000, 0), (20000, 0), (40000, 40000 + 19 + 360)):
        dec = InputDecoder()
        out = dec.feed("xbus_master", config, 0)
        for k in range(20):  # a first run up to counter last + 19, then 3 s of nothing
            out += dec.feed("xbus_master", with_counter(mtdata[k], last + k), round(k * 1e9 / 120))
        out += dec.feed("xbus_master", ack, round(19 * 1e9 / 120) + 2_900_000_000)
        for k in range(20):
            t_ns = round((19 + 360 + k) * 1e9 / 120)
            out += dec.feed("xbus_master", with_counter(mtdata[20 + k], (restart + k) & 0xFFFF), t_ns)
        assert len(out) == 40, (last, restart)
        expected = list(range(20)) + list(range(379, 399))
        assert [s.index - out[0].index for s in out] == expected, (last, restart)
        assert dec.xm.counters.gaps == 359


def _key(x) -> tuple:
    if isinstance(x, BusSample):
        arrays = (x.acc_mps2, x.gyr_radps, x.mag_norm)
        return ("sample", x.index, x.counter, x.gap, *(a.tobytes() for a in arrays))
    return (type(x).__name__, repr(x))


def test_a_decoder_that_resumes_a_state_goes_on_exactly_as_the_one_that_saw_it_all():
    """A recording begun mid-session (a reload) starts with InputDecoder.state(): a fresh decoder that
    takes it over gives, from there on, the same samples on the same indices and the same pulses as the
    decoder that saw the whole stream, and the armed schedule first."""
    import json

    res = generate("bench", seed=0, profile="noiseless", keep_internal=False)
    records = records_of(res)
    cut = len(records) // 2
    whole = InputDecoder()
    for ch, t, d in records[:cut]:
        whole.feed(ch, d, t)
    state = json.dumps(whole.state()).encode()
    joined = InputDecoder()
    first = joined.feed("decoder_state", state, records[cut][1])
    assert [type(x) for x in first] == [ScheduleArmed] and first[0] == whole.coil.armed
    a = [x for ch, t, d in records[cut:] for x in whole.feed(ch, d, t)]
    b = [x for ch, t, d in records[cut:] for x in joined.feed(ch, d, t)]
    assert len(a) > 1000 and sum(isinstance(x, PulseEvent) for x in a) > 10
    assert [_key(x) for x in a] == [_key(x) for x in b]


@given(st.recursive(
    st.none() | st.integers() | st.text(max_size=8) | st.floats(),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(
        st.sampled_from(["xm", "coil", "configuration", "count", "counter", "index", "t_ns", "schedule",
                         "start_index", "ref", "index_offset", "rate_hz", "order", "current_a"]),
        kids, max_size=5),
    max_leaves=20,
))
def test_a_damaged_decoder_state_is_counted_not_raised(doc):
    import json

    dec = InputDecoder()
    dec.feed("decoder_state", json.dumps(doc).encode(), 0)
    assert dec.ignored <= 1


def test_mtdata_in_the_same_read_as_a_new_configuration_is_decoded_by_its_layout():
    """A restart with another bus (an MTx dropped off, other outputs) whose Configuration arrives in one
    read with the new layout's MTData: the MTData was judged by the old layout (all frames of a chunk
    were decoded before its Configuration was taken), refused, and its bytes counted as garbage."""
    from drivers.xbus_stream import XbusSampleStream
    from firmware_protocol.xbus import BID_MASTER, MID, encode_frame
    from firmware_protocol.xbus_messages import (
        BlockLayout,
        Configuration,
        DeviceConfig,
        MTDataBlock,
        OutputMode,
        XMLayout,
        build_configuration,
    )

    def run_of(dids, mode, counters):
        size = BlockLayout(mode, 0).size
        cfg = Configuration(0x00500321, 960, devices=tuple(DeviceConfig(d, size, mode, 0) for d in dids))
        layout = XMLayout.from_configuration(cfg)
        kw = {"orientation": (1.0, 0.0, 0.0, 0.0)} if mode & OutputMode.ORIENTATION else {}
        block = MTDataBlock(acc_mps2=(0.0, 0.0, 9.81), gyr_radps=(0.1, 0.0, 0.0), mag_norm=(0.4, 0.0, -0.9),
                            **kw)
        data = [encode_frame(BID_MASTER, MID.MTDATA, layout.build(c, [block] * len(dids))) for c in counters]
        return encode_frame(BID_MASTER, MID.CONFIGURATION, build_configuration(cfg)), data

    first_cfg, first = run_of((1, 2, 3), int(OutputMode.CALIBRATED), range(100, 103))
    mode = int(OutputMode.CALIBRATED | OutputMode.ORIENTATION)
    second_cfg, second = run_of((1, 3), mode, range(5))
    assert len(first[0]) != len(second[0])  # 110 and 106 data bytes
    ack = encode_frame(BID_MASTER, MID.GOTO_MEASUREMENT_ACK)
    stream = XbusSampleStream()
    out = stream.feed(first_cfg + b"".join(first), 1_000_000_000)
    out += stream.feed(second_cfg + ack + b"".join(second), 3_000_000_000)  # one read
    assert [s.dids for s in out] == [(1, 2, 3)] * 3 + [(1, 3)] * 5
    assert [s.counter for s in out] == [100, 101, 102, 0, 1, 2, 3, 4]
    d = stream.decoder
    assert d.rejected == 0 and d.bytes_skipped == 0 and d.frames == 3 + 5 + 3
    assert stream.counters.samples == 8 and stream.counters.bad_mtdata == 0
