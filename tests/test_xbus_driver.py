"""XbusMaster against the simulated Xbus Master over a real pty and the real pyserial path."""

import asyncio
import contextlib
import os

import numpy as np
import pytest

from drivers.sim_xbus import SimFaults, SimulatedXbusMaster
from drivers.transport import TransportClosed, open_transport
from drivers.xbus_master import XbusDeviceError, XbusError, XbusMaster, XbusTimeout
from drivers.xbus_stream import AssemblyCounters, CounterUnwrapper
from firmware_protocol.xbus import MID, FrameDecoder, encode_frame
from firmware_protocol.xbus_messages import OutputMode, OutputSettings, parse_error

DIDS = (0x00300A01, 0x00300A02, 0x00300A03)
RATE_HZ = 120.0


def source(n: int):
    """Distinct, deterministic values per sample and device (so a lost or shuffled sample shows)."""
    t = n / RATE_HZ
    i = np.arange(len(DIDS))[:, None]
    axis = np.arange(3)[None, :]
    acc = np.sin(0.7 * t + i + 0.3 * axis) + np.array([0.0, 0.0, 9.81])
    gyr = 0.5 * np.cos(1.3 * t + 2 * i + axis)
    mag = 0.6 * np.sin(0.2 * t + 3 * i - axis)
    return acc, gyr, mag


def expected(n: int):
    return tuple(a.astype(np.float32).astype(np.float64) for a in source(n))


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 60))


async def _connect(sim, **kw) -> XbusMaster:
    t = await open_transport(f"serial://{sim.path}?baud=460800")
    return XbusMaster(t, rate_hz=RATE_HZ, ack_timeout_s=kw.pop("ack_timeout_s", 0.3), **kw)


async def _collect(xm: XbusMaster, last_index: int) -> list:
    out = []
    async for s in xm.samples():
        out.append(s)
        if s.index >= last_index:
            break
    return out


def _stream(last_index: int, *, stop: bool = False, driver: dict | None = None, **sim_kw):
    """Start the driver on a simulated XM (``sim_kw``, not in real time), collect samples up to
    ``last_index``, stop (``stop``) and close it: the samples, the driver's counters, the sim's stats."""

    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, **sim_kw) as sim:
            xm = await _connect(sim, **(driver or {}))
            await xm.start()
            samples = await _collect(xm, last_index)
            if stop:
                await xm.stop()
            await xm.close()
            return samples, xm.counters(), sim.stats

    return run(main())


def test_sixty_seconds_of_three_mtx_arrive_with_values_and_index():
    n_samples = int(60 * RATE_HZ)

    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, duration_s=60.0) as sim:
            xm = await _connect(sim)
            info = await xm.start()
            assert info.dids == DIDS and info.rate_hz == RATE_HZ
            assert info.configuration.period == 960
            for dev in info.configuration.devices:
                # the factory settings had the per-MTx counter on: the driver cleared it
                assert dev.output_settings & 0x3 == 0 and dev.data_length == 36
                assert dev.output_mode == OutputMode.CALIBRATED
            samples = await _collect(xm, n_samples - 1)
            await xm.stop()
            assert sim.state == "config"
            counters = xm.counters()
            await xm.close()
            return samples, counters, sim.stats

    samples, counters, stats = run(main())
    assert stats.samples_produced == n_samples
    assert [s.index for s in samples] == list(range(n_samples))
    assert [s.counter for s in samples] == [n & 0xFFFF for n in range(n_samples)]
    assert all(s.gap == 0 and s.dids == DIDS for s in samples)
    for s in samples:
        acc, gyr, mag = expected(s.index)
        assert np.array_equal(s.acc_mps2, acc) and np.array_equal(s.gyr_radps, gyr)
        assert np.array_equal(s.mag_norm, mag)
        assert s.acc_mps2.shape == (3, 3) and s.acc_mps2.dtype == np.float64
    host = [s.host_time_ns for s in samples]
    assert host == sorted(host) and host[0] > 0
    assert counters["samples"] == n_samples and counters["gaps"] == 0
    assert counters["bytes_skipped"] == 0 and counters["checksum_failures"] == 0


def test_dropped_and_corrupted_samples_are_reported_as_exact_gaps():
    faults = SimFaults(drop={10, 11, 12, 500}, corrupt={1000, 1001})
    ticks = []

    samples, c, _ = _stream(1199, stop=True, max_samples=1200, faults=faults, on_tick=ticks.append)
    lost = {10, 11, 12, 500, 1000, 1001}
    assert [s.index for s in samples] == [n for n in range(1200) if n not in lost]
    gaps = {s.index: s.gap for s in samples if s.gap}
    assert gaps == {13: 3, 501: 1, 1002: 2}
    assert c["gaps"] == 6 and c["gap_events"] == 3 and c["checksum_failures"] >= 2
    assert ticks == list(range(1200))  # every instant ticks, sent or not
    for s in samples:
        assert np.array_equal(s.acc_mps2, expected(s.index)[0])


def _missed_run(left_mode: int, refused: bool, last_index: int = 599, data_timeout_s: float = 1.0,
                silent: bool = False):
    """An XM whose error mode another tool left at ``left_mode`` misses instants 100, 101 and 400
    (timer overflows); ``refused``: its firmware answers SetErrorMode with Error 4 (``silent``: not
    at all)."""
    mids = {MID.XM_ERROR_MODE} if refused else set()
    faults = SimFaults(missed={100, 101, 400}, refused_mids=set() if silent else mids,
                       silent_mids=mids if silent else set())

    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=600, faults=faults) as sim:
            sim.error_mode = left_mode
            xm = await _connect(sim, data_timeout_s=data_timeout_s)
            info = await xm.start()
            samples, end = [], None
            try:
                async for s in xm.samples():
                    samples.append(s)
                    if s.index >= last_index:
                        break
            except XbusError as e:
                end = e
            sim.state_at_end = sim.state
            await xm.close()
            return info, samples, end, xm.counters(), sim

    return run(main())


@pytest.mark.parametrize("left_mode", [0, 2, 3])
def test_the_error_mode_another_tool_left_is_set_to_count_missed_instants(left_mode):
    # mode 0 would hide the loss in the counter, 2 send an Error per missed instant, 3 also stop
    info, samples, end, c, sim = _missed_run(left_mode, refused=False)
    assert sim.error_mode == 1 and info.error_mode == 1 and end is None
    assert [s.index for s in samples] == [n for n in range(600) if n not in (100, 101, 400)]
    assert {s.index: s.gap for s in samples if s.gap} == {102: 2, 401: 1}
    assert c["missed_instants"] == 0 and c["device_errors"] == 0 and sim.stats.missed == 3


def test_an_xm_that_refuses_the_error_mode_is_used_as_it_is():
    # mode 2: an Error 30 per missed instant, counted; the stream goes on and the gaps show
    info, samples, end, c, sim = _missed_run(2, refused=True)
    assert info.error_mode is None and sim.error_mode == 2 and end is None
    assert {s.index: s.gap for s in samples if s.gap} == {102: 2, 401: 1}
    assert c["missed_instants"] == 3 and c["device_errors"] == 4  # and the refusal
    # mode 3: the XM goes to Config at the first missed instant; the data timeout says so
    info, samples, end, c, sim = _missed_run(3, refused=True, data_timeout_s=0.3)
    assert isinstance(end, XbusTimeout) and "no MTData for 0.3 s" in str(end)
    assert samples[-1].index == 99 and sim.state_at_end == "config" and c["missed_instants"] == 1
    # an XM that ignores the message (no reply) is used as it is too
    info, samples, end, c, sim = _missed_run(2, refused=True, silent=True)
    assert info.error_mode is None and end is None and c["missed_instants"] == 3
    assert {s.index: s.gap for s in samples if s.gap} == {102: 2, 401: 1}
    # mode 0: the counter does not count them, so the driver cannot see the loss (every sample after
    # one is stamped an instant early): what setting mode 1 avoids
    info, samples, end, c, sim = _missed_run(0, refused=True, last_index=596)
    assert [s.index for s in samples] == list(range(597)) and all(s.gap == 0 for s in samples)
    assert sim.stats.missed == 3 and np.array_equal(samples[100].acc_mps2, expected(102)[0])


def test_bus_power_left_off_is_switched_on_and_the_bus_scanned_once_the_mtx_have_started():
    async def main(power: bool, start_s: float = 0.0, refused: frozenset = frozenset()):
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=50,
                                       faults=SimFaults(refused_mids=set(refused))) as sim:
            sim.bus_power, sim.mtx_start_s = power, start_s  # off: switched off by another tool
            xm = await _connect(sim)
            try:
                info = await xm.start()
                return info, await _collect(xm, 49), sim.bus_power
            finally:
                await xm.close()

    # the MTx answer a scan 0.8 s after power-on: the first scan after it finds none, the next all
    info, samples, power = run(main(False, 0.8))
    assert power and info.bus_power_switched_on and info.dids == DIDS
    assert [s.index for s in samples] == list(range(50))
    # an XM that will not switch it on: the error names the step and the code
    with pytest.raises(XbusDeviceError) as e:
        run(main(False, refused=frozenset({MID.BUS_POWER})))
    assert e.value.step == "SetBusPower" and e.value.code == 4
    # a bus that is on needs no switching
    assert not run(main(True))[0].bus_power_switched_on


def test_garbage_between_frames_loses_nothing_valid():
    faults = SimFaults(garbage_every=3, garbage_bytes=40, garbage_preambles=True, seed=7)

    samples, c, stats = _stream(2999, stop=True, max_samples=3000, faults=faults)
    assert [s.index for s in samples] == list(range(3000))
    assert all(s.gap == 0 for s in samples)
    assert stats.garbage_bytes > 0 and c["bytes_skipped"] == stats.garbage_bytes
    assert c["checksum_failures"] >= 900  # each burst held a stray preamble with a bad checksum
    for s in samples[::97]:
        assert np.array_equal(s.gyr_radps, expected(s.index)[1])


def test_duplicate_is_dropped_and_counted():
    faults = SimFaults(duplicate={5, 6})

    samples, c, _ = _stream(19, max_samples=20, faults=faults)
    assert [s.index for s in samples] == list(range(20))
    assert c["duplicates"] == 2 and c["gaps"] == 0


def test_counter_wraps_and_the_index_runs_on():
    samples, _, _ = _stream(65520 + 39, max_samples=40, counter0=65520)
    assert [s.index for s in samples] == list(range(65520, 65560))
    assert [s.counter for s in samples] == [n & 0xFFFF for n in range(65520, 65560)]
    assert samples[16].counter == 0 and samples[16].index == 65536
    for s in samples:
        assert np.array_equal(s.mag_norm, expected(s.index)[2])


def test_gap_across_the_wrap():
    faults = SimFaults(drop={65534, 65535, 65536})

    samples, _, _ = _stream(65539, max_samples=10, counter0=65530, faults=faults)
    assert [s.index for s in samples] == [65530, 65531, 65532, 65533, 65537, 65538, 65539]
    assert samples[4].gap == 3 and samples[4].counter == 1


def test_go_to_config_is_found_past_streaming_mtdata():
    async def main():
        # an XM that powered up into measurement (WakeUp not acknowledged) and streams in real time
        async with SimulatedXbusMaster(DIDS, source, realtime=True, power_up_measurement=True,
                                       period=225) as sim:
            await asyncio.sleep(0.15)
            assert sim.state == "measurement"
            xm = await _connect(sim)
            await asyncio.sleep(0.05)  # MTData piles up before the driver says anything
            info = await xm.start()
            samples = await _collect(xm, 30)
            await xm.close()
            return info, samples, xm.counters()

    info, samples, c = run(main())
    assert info.configuration.period == 960
    assert c["other_frames"] > 0  # MTData skipped while waiting for the ack
    assert [s.index for s in samples] == list(range(31))


def test_device_error_invalid_period():
    async def main():
        async with SimulatedXbusMaster(DIDS, source) as sim:
            t = await open_transport(sim.url)
            xm = XbusMaster(t, rate_hz=1152.0 / 2.4)  # period 240: fine
            await xm.start()
            await xm.stop()
            await t.close()
            t = await open_transport(sim.url)
            xm = XbusMaster(t, rate_hz=960.0)  # period 120 < 225: faster than an MTx samples
            try:
                await xm.start()
            finally:
                await t.close()

    with pytest.raises(XbusDeviceError) as e:
        run(main())
    assert e.value.code == 3 and e.value.step == "SetPeriod" and "invalid period" in str(e.value)


def test_device_error_payload_limit():
    async def main():
        async with SimulatedXbusMaster([0x00300B00 + i for i in range(5)], source) as sim:
            t = await open_transport(sim.url)
            # 5 MTx with calibrated data + quaternion: 2 + 5 * 52 = 262 bytes > 254
            xm = XbusMaster(t, output_mode=OutputMode.CALIBRATED | OutputMode.ORIENTATION)
            try:
                await xm.start()
            finally:
                await t.close()

    with pytest.raises(XbusDeviceError) as e:
        run(main())
    assert e.value.code == 26 and e.value.step == "GoToMeasurement"


def test_unknown_and_malformed_messages_get_error_4():
    async def main():
        async with SimulatedXbusMaster(DIDS, source) as sim:
            t = await open_transport(sim.url)
            d = FrameDecoder()
            replies = []
            for frame in (encode_frame(0xFF, 0x60), encode_frame(0xFF, MID.PERIOD, b"\x01"),
                          encode_frame(0xFF, MID.BAUDRATE, b"\x33"),
                          encode_frame(0x02, MID.OUTPUT_MODE, b"")):
                await t.write(frame)
                while True:
                    got = [f for f in d.feed(await t.read()) if f.mid != MID.WAKEUP]
                    if got:
                        replies += got
                        break
            await t.close()
            return replies

    replies = run(main())
    assert [(f.mid, parse_error(f.data).code) for f in replies] == [
        (MID.ERROR, 4), (MID.ERROR, 4), (MID.ERROR, 32), (MID.ERROR, 2)]
    assert replies[3].bid == 0x02


def test_silent_device_times_out_naming_the_step():
    async def main(silent):
        async with SimulatedXbusMaster(DIDS, source, faults=SimFaults(silent_mids=silent)) as sim:
            t = await open_transport(sim.url)
            xm = XbusMaster(t, ack_timeout_s=0.05, retries=2)
            try:
                await xm.start()
            finally:
                await t.close()

    with pytest.raises(XbusTimeout) as e:
        run(main({MID.REQ_CONFIGURATION}))
    assert e.value.step == "ReqConfiguration" and "after 2 attempt(s)" in str(e.value)
    with pytest.raises(XbusTimeout) as e:
        run(main({MID.GOTO_CONFIG}))
    assert e.value.step == "GoToConfig"
    with pytest.raises(XbusTimeout) as e:
        run(main({MID.OUTPUT_SETTINGS}))
    assert e.value.step == "SetOutputSettings (BID 1)"


def test_stall_longer_than_the_data_timeout():
    async def main():
        faults = SimFaults(stall={50: 1.0})
        async with SimulatedXbusMaster(DIDS, source, realtime=False, faults=faults) as sim:
            xm = await _connect(sim, data_timeout_s=0.2)
            await xm.start()
            got = []
            try:
                async for s in xm.samples():
                    got.append(s.index)
            finally:
                await xm.close()

    with pytest.raises(XbusTimeout, match="measurement: no MTData for 0.2 s"):
        run(main())


def test_short_stall_loses_nothing():
    samples, _, _ = _stream(199, driver={"data_timeout_s": 1.0}, max_samples=200,
                            faults=SimFaults(stall={50: 0.15}))
    assert [s.index for s in samples] == list(range(200))


def test_mtx_dropping_off_the_bus_is_a_device_error_naming_it():
    async def main():
        faults = SimFaults(drop_device={100: 2})
        async with SimulatedXbusMaster(DIDS, source, realtime=False, faults=faults) as sim:
            xm = await _connect(sim)
            await xm.start()
            got = []
            try:
                async for s in xm.samples():
                    got.append(s.index)
            except XbusDeviceError as e:
                return got, e, sim.state
            finally:
                await xm.close()

    got, e, state = run(main())
    assert got == list(range(100))
    assert e.code == 29 and e.bid == 2 and "BID 2" in str(e) and state == "config"


def test_disconnect_and_come_back_on_the_same_path():
    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False,
                                       faults=SimFaults(disconnect={300: 0.2})) as sim:
            xm = await _connect(sim)
            await xm.start()
            got = []
            with pytest.raises(TransportClosed):
                async for s in xm.samples():
                    got.append(s.index)
            await xm.close()
            # what was in flight when the cable went is lost, what arrived is in order
            assert 0 < len(got) <= 300 and got == list(range(len(got)))
            for _ in range(100):  # the symlink is re-pointed at the new pty
                await asyncio.sleep(0.02)
                if sim.state != "off":
                    break
            assert os.path.realpath(sim.path) == sim.pty_name
            xm = await _connect(sim)
            await xm.start()
            again = await _collect(xm, 9)
            await xm.close()
            return again, sim.stats.disconnects

    again, disconnects = run(main())
    assert [s.index for s in again] == list(range(10)) and disconnects == 1


def test_change_baudrate_reopens_at_the_new_rate():
    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, baudrate=460800, max_samples=5) as sim:
            xm = await _connect(sim)
            await xm.start()
            await xm.change_baudrate(921600)
            assert "baud=921600" in xm.transport.url and sim.baudrate == 921600
            # the sim discards output when the host's line speed differs, so this works only if the
            # driver really reopened the port at 921600
            await xm.start()
            samples = await _collect(xm, 4)
            await xm.close()
            return samples, sim.stats.bytes_discarded

    samples, discarded = run(main())
    assert [s.index for s in samples] == list(range(5))


def test_wrong_line_speed_sees_nothing():
    async def main():
        async with SimulatedXbusMaster(DIDS, source, baudrate=921600) as sim:
            t = await open_transport(f"serial://{sim.path}?baud=115200")
            xm = XbusMaster(t, ack_timeout_s=0.05, retries=2)
            try:
                await xm.start()
            finally:
                await t.close()

    with pytest.raises(XbusTimeout, match="GoToConfig"):
        run(main())


def test_fixed_point_output_and_a_sample_before_start_is_refused():
    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=10) as sim:
            t = await open_transport(sim.url)
            xm = XbusMaster(t, output_settings=OutputSettings(sample_counter=True, number_format=1))
            with pytest.raises(XbusError, match="call start"):
                async for _ in xm.samples():
                    pass
            info = await xm.start()
            samples = await _collect(xm, 9)
            await t.close()
            return info, samples

    info, samples = run(main())
    assert all(d.output_settings == 0x100 for d in info.configuration.devices)
    for s in samples:
        acc = source(s.index)[0]
        # 12.20 fixed point: within half a step of 2^-20
        assert np.max(np.abs(s.acc_mps2 - acc)) <= 2.0 ** -21 + 1e-15


def test_realtime_stream_is_paced():
    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=True, max_samples=24) as sim:
            xm = await _connect(sim)
            await xm.start()
            samples = await _collect(xm, 23)
            await xm.close()
            return samples

    samples = run(main())
    assert [s.index for s in samples] == list(range(24))
    spread_ns = samples[-1].host_time_ns - samples[0].host_time_ns
    # 23 periods of 1/120 s: paced, not dumped at once (a loose bound: this is not a timing test)
    assert spread_ns > 0.5 * 23 / RATE_HZ * 1e9


def test_unwrap_drops_stale_frames_and_re_anchors_a_restarted_counter():
    c = AssemblyCounters()
    unwrapper = CounterUnwrapper(RATE_HZ, c)
    seq = [65534, 65535, 0, 0, 65535, 3, 1, 2, 4, 4000, 4001, 4002, 4003]
    got = [unwrapper.unwrap(k) for k in seq]
    assert got[:9] == [(65534, 0), (65535, 0), (65536, 0), None, None, (65539, 2), None, None, (65540, 0)]
    # 4000.. is a forward jump (3995 instants lost), not a restart
    assert got[9:] == [(69536, 3995), (69537, 0), (69538, 0), (69539, 0)]
    assert c.duplicates == 1 and c.backwards == 3 and c.gaps == 2 + 3995 and c.restarts == 0
    # the counter starts again from 0 (the XM was reset behind our back): after three frames in
    # sequence the index carries on from where it was instead of dropping everything from now on
    got = [unwrapper.unwrap(k) for k in (10, 11, 12, 13)]
    assert got == [None, None, (69540, 0), (69541, 0)]
    assert c.restarts == 1


def test_a_damaged_length_that_passes_the_checksum_does_not_swallow_the_next_sample():
    """The live driver refuses an MTData whose damaged length byte (40 too large) passes the 8-bit
    checksum by chance, as the replay decoder does: the 40 bytes it took from the next frame are searched
    again, so only the damaged sample is lost (tests/test_streams.py has the same case for replay)."""

    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=1000) as sim:
            emit, held = sim._emit, []

            def damage(data: bytes) -> None:
                is_mtdata = len(data) > 45 and data[0] == 0xFA and data[2] == MID.MTDATA
                if held:  # the false frame: all of frame 500, then 40 bytes of this one
                    bad = held.pop()
                    bad[3] += 40
                    bad[10] = (bad[10] - (sum(bad[1:]) + sum(data[:40]))) & 0xFF  # checksum passes
                    emit(bytes(bad))
                elif is_mtdata and int.from_bytes(data[4:6], "big") == 500:
                    held.append(bytearray(data))
                    return
                emit(data)

            sim._emit = damage
            xm = await _connect(sim)
            await xm.start()
            samples = await _collect(xm, 999)
            await xm.stop()
            await xm.close()
            return samples, xm.counters()

    samples, c = run(main())
    assert [s.counter for s in samples] == [n for n in range(1000) if n != 500]
    assert c["frames_rejected"] >= 1


def test_a_line_that_takes_no_more_bytes_is_a_timeout_not_a_hang():
    """The tty's buffer full and nobody reading (flow stopped, a Bluetooth link without credits): the
    XM's requests and the coil board's commands time out after their tries (they blocked in the
    write for ever until 2026-12-24, with no reconnect)."""
    from drivers.coil_driver import CoilBoardError, CoilDriver
    from drivers.samples import PulseSchedule

    async def main():
        for make in ("xm", "coil"):
            m, s = os.openpty()
            t = await open_transport(f"pty://{os.ttyname(s)}")
            try:
                while True:
                    os.write(t.fd, b"\0" * 256)
            except BlockingIOError:
                pass  # the line takes no more bytes
            if make == "xm":
                with pytest.raises(XbusTimeout):
                    await asyncio.wait_for(XbusMaster(t, ack_timeout_s=0.2, retries=2).goto_config(), 5)
            else:
                drv = CoilDriver(t, PulseSchedule(), reply_timeout_s=0.2)
                with pytest.raises(CoilBoardError, match="no reply"):
                    await asyncio.wait_for(drv.open(), 5)
                await drv.close()
            await t.close()
            os.close(m)
            os.close(s)

    asyncio.run(main())


def _garbage_before(sim: SimulatedXbusMaster, garbage: dict[int, bytes]) -> None:
    """The sim sends ``garbage[mid]`` just before its first frame with that MID (a noisy line)."""
    emit = sim._emit

    def noisy(data: bytes) -> None:
        if len(data) >= 4 and data[0] == 0xFA and data[2] in garbage:
            emit(garbage.pop(data[2]))
        emit(data)

    sim._emit = noisy


def test_a_reply_behind_a_false_header_is_taken_on_a_quiet_line():
    """Garbage holding a preamble, a BID, a MID and a large length in front of a reply: the decoder
    waited for the 240 (200) bytes it claimed, and in Config the line stays quiet, so every try of the
    request timed out. The reply is taken at once; one try is enough."""

    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=10) as sim:
            _garbage_before(sim, {MID.GOTO_CONFIG_ACK: b"\x00\xfa\xff\x32\xf0\x11",
                                  MID.INIT_BUS_RESULTS: b"\xfa\x01\x0d\xc8"})
            xm = await _connect(sim, retries=1, ack_timeout_s=1.0)
            info = await xm.start()
            samples = await _collect(xm, 9)
            await xm.close()
            return info, samples, xm.counters()

    info, samples, c = run(main())
    assert info.dids == DIDS and [s.index for s in samples] == list(range(10))
    assert c["false_headers"] == 2


def test_mtdata_in_one_read_with_the_go_to_measurement_ack_is_judged_by_the_new_layout():
    """start() again with other outputs (52-byte blocks instead of 36): the first MTData came in one
    read with the GoToMeasurementAck and was judged by the previous run's layout, refused and counted
    as garbage, so the new run began with samples lost."""

    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=20) as sim:
            emit, held, hold = sim._emit, [], [False]

            def one_read(data: bytes) -> None:  # the ack and the first 3 MTData in one write
                if held or (hold[0] and data[2:3] == bytes((MID.GOTO_MEASUREMENT_ACK,))):
                    held.append(data)
                    if len(held) == 4:
                        hold[0] = False
                        emit(b"".join(held))
                        held.clear()
                    return
                emit(data)

            sim._emit = one_read
            xm = await _connect(sim)
            await xm.start()
            first = await _collect(xm, 9)
            await xm.stop()
            xm.output_mode = int(OutputMode.CALIBRATED | OutputMode.ORIENTATION)
            hold[0] = True
            info = await xm.start()
            second = await _collect(xm, 9)
            await xm.close()
            return first, info, second, xm.counters()

    first, info, second, c = run(main())
    assert [s.counter for s in first] == list(range(10))
    assert all(d.data_length == 52 for d in info.configuration.devices)
    assert [s.counter for s in second] == list(range(10))
    assert c["frames_rejected"] == 0 and c["bad_mtdata"] == 0


def test_a_link_that_sends_only_other_frames_times_out():
    """From sample 20 on the XM sends a stray frame instead of each MTData: frames keep coming but no
    sample. Every frame restarted the data timeout, so it never expired and the daemon waited for ever
    on a link that gave no samples."""

    async def main():
        faults = SimFaults(stray_instead_from=20)
        async with SimulatedXbusMaster(DIDS, source, realtime=True, faults=faults) as sim:
            xm = await _connect(sim, data_timeout_s=0.3)
            await xm.start()
            got = []
            try:
                async with asyncio.timeout(10):  # a bound for the failure (no timeout), not a measurement
                    async for s in xm.samples():
                        got.append(s.index)
            except XbusTimeout as e:
                return got, e, xm.counters(), sim.stats.strays
            finally:
                await xm.close()

    got, e, c, strays = run(main())
    assert got == list(range(20))
    assert str(e).startswith("measurement: no MTData for 0.3 s (") and "no sample" in str(e)
    assert strays > 0 and c["other_frames"] > 0


async def _tcp_bridge(sim: SimulatedXbusMaster):
    """A serial-to-network bridge on 127.0.0.1 (ser2net's role): the sim's pty at the far end."""
    tasks: set[asyncio.Task] = set()

    async def pump(read, write) -> None:
        with contextlib.suppress(Exception):
            while True:
                await write(await read())

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        line = await open_transport(f"serial://{sim.path}")

        async def to_tcp(data: bytes) -> None:
            writer.write(data)
            await writer.drain()

        async def from_tcp() -> bytes:
            data = await reader.read(4096)
            if not data:
                raise EOFError
            return data

        for t in (pump(line.read, to_tcp), pump(from_tcp, line.write)):
            tasks.add(asyncio.ensure_future(t))

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    return server, tasks


def test_change_baudrate_over_tcp_is_refused_naming_the_transport_before_anything_is_sent():
    """Over tcp:// the bridge's serial line keeps its rate: the driver sent SetBaudrate and Reset, then
    failed to reopen "tcp://...?baud=921600" (unknown option), leaving the XM at a rate nothing
    listened at. It is refused first, naming the transport; the XM is untouched and still answers."""

    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=5) as sim:
            server, tasks = await _tcp_bridge(sim)
            port = server.sockets[0].getsockname()[1]
            xm = XbusMaster(await open_transport(f"tcp://127.0.0.1:{port}"), rate_hz=RATE_HZ)
            try:
                with pytest.raises(XbusError) as e:
                    await xm.change_baudrate(921600)
                untouched = sim.pending_baud_code is None and sim.baudrate is None
                await xm.start()  # the same link still works
                samples = await _collect(xm, 4)
            finally:
                await xm.close()
                for t in tasks:
                    t.cancel()
                server.close()
            return e.value, untouched, samples

    e, untouched, samples = run(main())
    assert "tcp://127.0.0.1:" in str(e) and "a tcp:// link has no line speed" in str(e)
    assert "921600" in str(e) and untouched
    assert [s.index for s in samples] == list(range(5))


def test_change_baudrate_on_a_bare_device_path_reopens_it_at_the_new_rate():
    """A bare path (a tty opened raw): the reopen URL was "<path>?baud=921600", a file that does not
    exist, after the XM had switched. It is reopened as pty://<path>?baud=921600."""

    async def main():
        async with SimulatedXbusMaster(DIDS, source, realtime=False, max_samples=5) as sim:
            xm = XbusMaster(await open_transport(str(sim.path)), rate_hz=RATE_HZ)
            await xm.change_baudrate(921600)
            url = xm.transport.url
            # the sim discards what it sends when the host's line speed differs
            await xm.start()
            samples = await _collect(xm, 4)
            await xm.close()
            return url, sim.baudrate, samples, str(sim.path)

    url, baud, samples, path = run(main())
    assert url == f"pty://{path}?baud=921600" and baud == 921600
    assert [s.index for s in samples] == list(range(5))
