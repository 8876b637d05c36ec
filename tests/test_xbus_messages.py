"""Payload codecs (firmware_protocol.xbus_messages): layouts as reference/xbus.md gives them."""

import itertools
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_protocol.xbus_messages import (
    BAUD_CODES,
    FIXED_SCALE,
    BlockLayout,
    Configuration,
    DeviceConfig,
    MTDataBlock,
    NumberFormat,
    OrientationFormat,
    OutputMode,
    OutputSettings,
    XMLayout,
    baud_to_code,
    build_configuration,
    build_device_id,
    build_init_bus_results,
    code_to_baud,
    parse_configuration,
    parse_device_id,
    parse_error,
    parse_init_bus_results,
    period_to_rate,
    rate_to_period,
    wire_bits_per_s,
    xm_baud_needed,
)


def test_float_is_big_endian_ieee_single():
    layout = BlockLayout(OutputMode.TEMPERATURE)
    assert layout.build(MTDataBlock(temperature_c=9.81)) == bytes.fromhex("411CF5C3")


def test_device_id_and_init_bus_results():
    assert parse_device_id(bytes.fromhex("00300A1B")) == 0x00300A1B
    assert build_device_id(0x00300A1B) == bytes.fromhex("00300A1B")
    dids = (0x00300001, 0x00300002, 0x00300003)
    assert parse_init_bus_results(build_init_bus_results(dids)) == dids
    assert parse_init_bus_results(b"") == ()
    with pytest.raises(ValueError, match="multiple of 4"):
        parse_init_bus_results(bytes(5))
    with pytest.raises(ValueError, match="DeviceID"):
        parse_device_id(bytes(3))


def test_configuration_offsets_match_the_table():
    cfg = Configuration(
        master_did=0x00500321, period=960, skip_factor=2, syncin_mode=3, syncin_skip_factor=4,
        syncin_offset=5, date=b"20061231", time=b"12345678", reserved=bytes(range(64)),
        devices=(DeviceConfig(0x00300001, 36, 0x0002, 0x00000000),
                 DeviceConfig(0x00300002, 52, 0x0006, 0x00000101, b"RESERVED")),
    )
    data = build_configuration(cfg)
    assert len(data) == 98 + 20 * 2
    assert data[0:4] == bytes.fromhex("00500321")
    assert data[4:6] == (960).to_bytes(2, "big")
    assert data[6:8] == (2).to_bytes(2, "big")
    assert data[8:10] == (3).to_bytes(2, "big") and data[10:12] == (4).to_bytes(2, "big")
    assert data[12:16] == (5).to_bytes(4, "big")
    assert data[16:24] == b"20061231" and data[24:32] == b"12345678" and data[32:96] == bytes(range(64))
    assert data[96:98] == (2).to_bytes(2, "big")
    i = 1
    assert data[98 + 20 * i:102 + 20 * i] == bytes.fromhex("00300002")
    assert data[102 + 20 * i:104 + 20 * i] == (52).to_bytes(2, "big")
    assert data[104 + 20 * i:106 + 20 * i] == (6).to_bytes(2, "big")
    assert data[106 + 20 * i:110 + 20 * i] == (0x101).to_bytes(4, "big")
    assert data[110 + 20 * i:118 + 20 * i] == b"RESERVED"
    assert parse_configuration(data) == cfg
    assert cfg.rate_hz == 120.0 and cfg.dids == (0x00300001, 0x00300002)


def test_configuration_rejects_inconsistent_lengths():
    data = build_configuration(Configuration(1, 960, devices=(DeviceConfig(2, 36, 2, 0),)))
    with pytest.raises(ValueError, match="1 devices need 118"):
        parse_configuration(data[:-1])
    with pytest.raises(ValueError, match="at least 98"):
        parse_configuration(data[:50])


@pytest.mark.parametrize("value,fields", [
    (0x00000000, {}),
    (0x00000001, {"sample_counter": True}),
    (0x00000004, {"orientation": OrientationFormat.EULER}),
    (0x00000008, {"orientation": OrientationFormat.MATRIX}),
    (0x00000010, {"acc": False}),
    (0x00000020, {"gyr": False}),
    (0x00000040, {"mag": False}),
    (0x00000100, {"number_format": NumberFormat.FIXED_12_20}),
])
def test_output_settings_bits(value, fields):
    s = OutputSettings.from_value(value)
    assert s == OutputSettings(**fields)
    assert s.value == value


@given(st.integers(0, 0xFFFFFFFF))
def test_output_settings_round_trip_every_value(value):
    s = OutputSettings.from_value(value)
    assert s.value == value
    assert s.without_timestamp().value == value & ~0x3


def test_period_and_rate():
    assert rate_to_period(120) == 960
    assert rate_to_period(100) == 1152
    assert period_to_rate(960) == 120.0
    with pytest.raises(ValueError, match="whole period"):
        rate_to_period(7.0)
    with pytest.raises(ValueError):
        period_to_rate(0)


def test_baud_codes():
    assert baud_to_code(921600) == 0x80 and baud_to_code(460800) == 0x00 and baud_to_code(9600) == 0x09
    assert all(code_to_baud(c) == b for b, c in BAUD_CODES.items())
    with pytest.raises(ValueError, match="not supported"):
        baud_to_code(12345)


def test_error_payload():
    e = parse_error(b"\x1a")
    assert e.code == 26 and e.bid is None and "255 bytes" in e.meaning
    e = parse_error(b"\x19\x03")
    assert e.code == 25 and e.bid == 3 and "did not answer" in e.meaning
    with pytest.raises(ValueError):
        parse_error(b"")


def test_block_sizes_of_the_reference():
    assert BlockLayout(OutputMode.CALIBRATED).size == 36
    assert BlockLayout(OutputMode.CALIBRATED | OutputMode.ORIENTATION).size == 52
    assert XMLayout.uniform(7).size == 254  # 7 MTx with calibrated data: the most an XM carries
    XMLayout.uniform(7).check_payload_limit()
    XMLayout.uniform(4, OutputMode.CALIBRATED | OutputMode.ORIENTATION).check_payload_limit()
    with pytest.raises(ValueError, match="error 26"):
        XMLayout.uniform(8).check_payload_limit()
    with pytest.raises(ValueError, match="error 26"):
        XMLayout.uniform(5, OutputMode.CALIBRATED | OutputMode.ORIENTATION).check_payload_limit()


def test_block_field_order_on_the_wire():
    mode = OutputMode.TEMPERATURE | OutputMode.CALIBRATED | OutputMode.ORIENTATION | OutputMode.STATUS
    layout = BlockLayout(mode, 0x00000001)
    block = MTDataBlock(temperature_c=21.5, acc_mps2=(1.0, 2.0, 3.0), gyr_radps=(4.0, 5.0, 6.0),
                        mag_norm=(7.0, 8.0, 9.0), orientation=(1.0, 0.0, 0.5, 0.25), status=0x11, counter=513)
    wire = struct.pack(">f3f3f3f4fBH", 21.5, 1, 2, 3, 4, 5, 6, 7, 8, 9, 1.0, 0.0, 0.5, 0.25, 0x11, 513)
    assert layout.build(block) == wire
    assert layout.parse(wire) == block
    assert layout.size == 4 + 36 + 16 + 1 + 2


def test_disabled_fields_are_left_out():
    s = OutputSettings(gyr=False).value
    layout = BlockLayout(OutputMode.CALIBRATED, s)
    assert [n for n, _ in layout.fields] == ["acc_mps2", "mag_norm"] and layout.size == 24


def test_fixed_point_12_20():
    layout = BlockLayout(OutputMode.TEMPERATURE, OutputSettings(number_format=NumberFormat.FIXED_12_20).value)
    assert layout.build(MTDataBlock(temperature_c=1.5)) == (3 << 19).to_bytes(4, "big")
    assert layout.parse((-(1 << 20)).to_bytes(4, "big", signed=True)).temperature_c == -1.0


def test_raw_cannot_be_combined_with_calibrated():
    with pytest.raises(ValueError, match="raw ADC"):
        BlockLayout(OutputMode.RAW | OutputMode.CALIBRATED)
    assert BlockLayout(OutputMode.RAW).size == 20


def _modes():
    flags = [OutputMode.TEMPERATURE, OutputMode.CALIBRATED, OutputMode.ORIENTATION, OutputMode.STATUS]
    for r in range(len(flags) + 1):
        for combo in itertools.combinations(flags, r):
            yield sum(combo, OutputMode(0))


def _settings():
    for counter, ori, acc, gyr, mag, nf in itertools.product(
        (False, True), OrientationFormat, (True, False), (True, False), (True, False), NumberFormat
    ):
        yield OutputSettings(counter, ori, acc, gyr, mag, nf)


ALL_LAYOUTS = [BlockLayout(m, s.value) for m in _modes() for s in _settings()]


def _value(draw, fixed: bool) -> float:
    if fixed:
        return draw(st.integers(-(1 << 31), (1 << 31) - 1)) * FIXED_SCALE
    return draw(st.floats(width=32, allow_nan=False))


@st.composite
def layout_and_block(draw):
    layout = draw(st.sampled_from(ALL_LAYOUTS))
    kw = {}
    for name, n in layout.fields:
        if name == "status":
            kw[name] = draw(st.integers(0, 255))
        elif name == "counter":
            kw[name] = draw(st.integers(0, 0xFFFF))
        elif name == "temperature_c":
            kw[name] = _value(draw, layout.fixed)
        else:
            kw[name] = tuple(_value(draw, layout.fixed) for _ in range(n))
    return layout, MTDataBlock(**kw)


def test_every_option_combination_is_covered():
    assert len(ALL_LAYOUTS) == 16 * 2 * 3 * 8 * 2
    sizes = {(lay.output_mode, lay.output_settings): lay.size for lay in ALL_LAYOUTS}
    assert sizes[(int(OutputMode.CALIBRATED), 0)] == 36


@given(layout_and_block())
def test_mtdata_block_build_parse_round_trip_every_combination(lb):
    layout, block = lb
    wire = layout.build(block)
    assert len(wire) == layout.size
    assert layout.parse(wire) == block


@given(st.lists(layout_and_block(), min_size=1, max_size=4), st.integers(0, 0xFFFF),
       st.lists(st.integers(0, 6), min_size=4, max_size=4))
def test_xm_payload_round_trip_sliced_by_data_lengths(lbs, counter, pads):
    layouts = [lb[0] for lb in lbs]
    blocks = [lb[1] for lb in lbs]
    # the Configuration's data lengths may exceed what the layout needs: the rest of the slice is skipped
    lengths = tuple(lay.size + p for lay, p in zip(layouts, pads, strict=False))
    xm = XMLayout(layouts, lengths)
    payload = xm.build(counter, blocks)
    assert len(payload) == 2 + sum(lengths) == xm.size
    assert payload[:2] == counter.to_bytes(2, "big")
    parsed = xm.parse(payload)
    assert parsed.counter == counter and parsed.blocks == tuple(blocks)


def test_xm_layout_from_configuration_and_mismatch():
    cfg = Configuration(1, 960, devices=(DeviceConfig(2, 36, 2, 0), DeviceConfig(3, 52, 6, 0)))
    xm = XMLayout.from_configuration(cfg)
    assert xm.size == 2 + 36 + 52 and xm.starts == (1, 10)
    bad = Configuration(1, 960, devices=(DeviceConfig(2, 30, 2, 0),))
    with pytest.raises(ValueError, match="BID 1 reports a 30-byte block"):
        XMLayout.from_configuration(bad)
    with pytest.raises(ValueError, match="configuration says"):
        xm.unpack(bytes(10))


def test_wire_rate_of_the_xms_mtdata_and_the_baud_it_needs():
    """xbus.md: (payload + 5) x 11 bits with 2 stop bits; two more length bytes from 255 up. The
    factory 115200 carries two calibrated MTx at 120 Hz (79-byte frames, 104 kbit/s), not three."""
    assert wire_bits_per_s(74, 120.0) == 79 * 11 * 120
    assert wire_bits_per_s(74, 120.0, stop_bits=1) == 79 * 10 * 120
    assert wire_bits_per_s(254, 1.0) == 259 * 11 and wire_bits_per_s(255, 1.0) == 262 * 11
    assert [xm_baud_needed(n, 120.0) for n in range(1, 8)] == [
        57600, 115200, 230400, 230400, 460800, 460800, 460800]
    assert xm_baud_needed(7, 512.0) is None  # 1.46 Mbit/s: no rate of the XM
    assert xm_baud_needed(2, 120.0) in BAUD_CODES
