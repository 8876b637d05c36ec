"""drivers.tap.Tap over a real pty: every chunk both ways reaches the listeners, in order, unchanged,
synchronously with the read; a listener that fails does not break the link; the XM driver runs through
a tap unchanged, and the tapped bytes decode to the same samples the driver sees."""

from __future__ import annotations

import asyncio
import os
import tty

import numpy as np
import pytest

from drivers.sim_xbus import SimulatedXbusMaster
from drivers.tap import Tap
from drivers.transport import open_transport
from drivers.xbus_master import XbusMaster
from drivers.xbus_stream import XbusSampleStream


def _pty():
    m, s = os.openpty()
    tty.setraw(m)
    tty.setraw(s)
    return m, s


def test_tap_shows_reads_and_writes_in_order_with_monotonic_times():
    async def main():
        m, s = _pty()
        seen = []
        try:
            inner = await open_transport(os.ttyname(s))
            tap = Tap(inner, "dev_in", "dev_out", [lambda ch, d, t: seen.append((ch, d, t))])
            await tap.write(b"hello")
            assert os.read(m, 100) == b"hello"
            os.write(m, b"\xfa\xff\x30\x00\xd1")
            got = await tap.read(100)
            await tap.write(b"\x00\x01")
            os.read(m, 100)
            await tap.close()
            return got, seen, tap
        finally:
            os.close(m)
            os.close(s)

    got, seen, tap = asyncio.run(main())
    assert got == b"\xfa\xff\x30\x00\xd1"
    assert [(c, d) for c, d, _ in seen] == [("dev_out", b"hello"), ("dev_in", got), ("dev_out", b"\x00\x01")]
    times = [t for *_, t in seen]
    assert times == sorted(times) and times[0] > 0
    assert (tap.bytes_read, tap.bytes_written) == (5, 7)


def test_listener_error_goes_to_on_error_and_the_link_survives():
    async def main():
        m, s = _pty()
        errors, good = [], []

        def bad(ch, d, t):
            raise RuntimeError("listener bug")

        try:
            tap = Tap(
                await open_transport(os.ttyname(s)),
                "a",
                "b",
                [bad, lambda *x: good.append(x)],
                on_error=lambda exc, ch: errors.append((type(exc), ch)),
            )
            os.write(m, b"xyz")
            data = await tap.read(10)
            await tap.close()
            return data, errors, good, tap.listener_errors
        finally:
            os.close(m)
            os.close(s)

    data, errors, good, n = asyncio.run(main())
    assert data == b"xyz"
    assert errors == [(RuntimeError, "a")] and n == 1
    assert len(good) == 1  # the other listener still saw the chunk


def test_listener_error_without_handler_propagates():
    async def main():
        m, s = _pty()
        try:
            tap = Tap(await open_transport(os.ttyname(s)), "a", "b", [lambda *x: 1 / 0])
            os.write(m, b"x")
            try:
                await tap.read(10)
            finally:
                await tap.close()
        finally:
            os.close(m)
            os.close(s)

    with pytest.raises(ZeroDivisionError):
        asyncio.run(main())


def test_channel_names_must_differ():
    with pytest.raises(ValueError, match="distinct"):
        Tap(object(), "x", "x")  # type: ignore[arg-type]


def test_xm_driver_through_a_tap_and_the_tapped_bytes_decode_to_its_samples():
    """The synchronous-tap design: the decoder fed from the tap sees each sample no later than the
    driver does, and the same values (the pipeline's inputs equal the driver's)."""
    dids = (0x00300100, 0x00300101)
    rng = np.random.default_rng(1)
    table = rng.normal(size=(400, 2, 9))

    def source(n):
        row = table[n % len(table)]
        return row[:, 0:3], row[:, 3:6], row[:, 6:9]

    async def main():
        sim = SimulatedXbusMaster(dids, source, realtime=False, max_samples=300)
        await sim.start()
        stream = XbusSampleStream()
        decoded = []
        host_bytes = bytearray()

        def listener(ch, data, t_ns):
            if ch == "xm":
                decoded.extend(stream.feed(data, t_ns))
            else:
                host_bytes.extend(data)

        tap = Tap(await open_transport(sim.url), "xm", "host", [listener])
        xm = XbusMaster(tap, rate_hz=120.0)
        await xm.start()
        driver = []
        async for s in xm.samples():
            # synchronous tap: the decoder already has this sample when the driver yields it
            assert decoded and decoded[-1].index >= s.index
            driver.append(s)
            if len(driver) == 300:
                break
        await xm.stop()
        await xm.close()
        await sim.stop()
        return driver, decoded, bytes(host_bytes)

    driver, decoded, host = asyncio.run(main())
    by_index = {s.index: s for s in decoded}
    assert len(driver) == 300
    for s in driver:
        d = by_index[s.index]
        assert np.array_equal(d.acc_mps2, s.acc_mps2) and np.array_equal(d.mag_norm, s.mag_norm)
        assert 0 < d.host_time_ns <= s.host_time_ns  # the tap stamps the chunk before the driver does
    # the host side was tapped too: GoToConfig (0x30) and GoToMeasurement (0x10) frames
    assert b"\xfa\xff\x30\x00" in host and b"\xfa\xff\x10\x00" in host
