"""Transports from URLs (drivers.transport), over real ptys and a real TCP socket."""

import asyncio
import os
import termios
import tty

import pytest
from faults_support import port_driver_that

from drivers.transport import (
    Transport,
    TransportClosed,
    TransportError,
    open_transport,
    register_scheme,
    serial_line,
    with_baud,
    with_query,
)

ALL_BYTES = bytes(range(256)) * 4


@pytest.fixture
def pty_pair():
    m, s = os.openpty()
    tty.setraw(s)
    name = os.ttyname(s)
    yield m, name
    for fd in (m, s):
        try:
            os.close(fd)
        except OSError:
            pass


async def _read_n(t: Transport, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = await t.read(4096)
        assert chunk  # never b""
        out += chunk
    return out


def _master_read(m: int, n: int) -> bytes:
    out = b""
    while len(out) < n:
        out += os.read(m, n - len(out))
    return out


@pytest.mark.parametrize("form", ["serial", "pty", "bare"])
def test_tty_round_trip_is_raw(pty_pair, form):
    m, name = pty_pair
    url = {"serial": f"serial://{name}?baud=460800", "pty": f"pty://{name}", "bare": name}[form]

    async def main():
        t = await open_transport(url)
        assert t.url == url
        os.write(m, ALL_BYTES)  # includes \r, \n, ^C, ^S, ^D: nothing may be translated or eaten
        assert await _read_n(t, len(ALL_BYTES)) == ALL_BYTES
        await t.write(ALL_BYTES)
        assert _master_read(m, len(ALL_BYTES)) == ALL_BYTES
        await t.close()

    asyncio.run(main())


def test_serial_line_settings(pty_pair):
    m, name = pty_pair

    async def main():
        t = await open_transport(f"serial://{name}?baud=921600")
        attrs = termios.tcgetattr(m)  # the master sees the slave's line settings
        assert attrs[5] == termios.B921600
        assert attrs[2] & termios.CSTOPB  # 2 stop bits by default
        assert attrs[2] & termios.CSIZE == termios.CS8 and not attrs[2] & termios.PARENB
        await t.close()
        t = await open_transport(f"serial://{name}?baud=115200&stopbits=1")
        attrs = termios.tcgetattr(m)
        assert attrs[5] == termios.B115200 and not attrs[2] & termios.CSTOPB
        await t.close()

    asyncio.run(main())


@pytest.mark.parametrize("driver", ["refuse", "ignore"])
def test_a_port_without_2_stop_bits_opens_with_1_and_says_so(pty_pair, monkeypatch, driver):
    """xbus.md: some Bluetooth virtual ports refuse 2 stop bits; fall back to 1 there, and tell (an XM
    made before 2008 needs 2 on what it receives). A URL that asks for 1 gets no note."""
    m, name = pty_pair
    port_driver_that(monkeypatch, driver)

    async def main():
        t = await open_transport(f"serial://{name}?baud=460800")
        assert not termios.tcgetattr(m)[2] & termios.CSTOPB and termios.tcgetattr(m)[5] == termios.B460800
        assert len(t.notes) == 1 and "stop bit" in t.notes[0] and "?stopbits=1" in t.notes[0]
        os.write(m, ALL_BYTES)
        assert await _read_n(t, len(ALL_BYTES)) == ALL_BYTES  # raw as ever
        await t.close()
        t = await open_transport(f"serial://{name}?baud=460800&stopbits=1")
        assert t.notes == ()
        await t.close()

    asyncio.run(main())


def test_a_port_that_refuses_every_line_setting_is_a_transport_error(pty_pair, monkeypatch):
    _, name = pty_pair
    port_driver_that(monkeypatch, "all")
    with pytest.raises(TransportError, match=rf"{name} refused its line settings \(460800 baud, 8N1\): "
                                             "Invalid argument"):
        asyncio.run(open_transport(f"serial://{name}?baud=460800"))


def test_hang_up_raises_transport_closed_and_read_never_blocks_the_loop(pty_pair):
    m, name = pty_pair

    async def main():
        t = await open_transport(f"serial://{name}")
        ticks = 0

        async def ticker():
            nonlocal ticks
            while True:
                await asyncio.sleep(0.005)
                ticks += 1

        tick_task = asyncio.create_task(ticker())
        reader = asyncio.create_task(t.read())
        await asyncio.sleep(0.1)
        assert not reader.done()  # idle line: the read waits ...
        assert ticks >= 5  # ... without blocking the event loop
        os.close(m)
        with pytest.raises(TransportClosed):
            await asyncio.wait_for(reader, 2)
        tick_task.cancel()
        await t.close()

    asyncio.run(main())


def test_close_wakes_a_pending_read_and_the_next_transport_on_that_fd_is_polled(pty_pair):
    """close() while a read waits: the read ends with TransportClosed, and a transport opened next on
    the same fd number gets its bytes (asyncio's selector kept the closed fd's key, and the new fd
    was never polled: a reconnected link that looked dead, until 2026-12-24)."""
    m, name = pty_pair

    async def main():
        first = await open_transport(f"pty://{name}")
        stale = asyncio.create_task(first.read())
        await asyncio.sleep(0.05)
        await first.close()
        with pytest.raises(TransportClosed):
            await asyncio.wait_for(stale, 1)
        second = await open_transport(f"pty://{name}")
        assert second.fd == first.fd  # the same number, as a reconnect gets it
        reading = asyncio.create_task(second.read())
        await asyncio.sleep(0.05)
        os.write(m, b"abc")
        assert await asyncio.wait_for(reading, 1) == b"abc"
        await second.close()

    asyncio.run(main())


def test_tcp_round_trip_and_peer_close():
    async def main():
        got = asyncio.Queue()

        async def handle(reader, writer):
            writer.write(b"\xfa\xff\x30\x00\xd1")
            await writer.drain()
            await got.put(await reader.readexactly(3))
            writer.close()

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        t = await open_transport(f"tcp://127.0.0.1:{port}")
        assert await _read_n(t, 5) == b"\xfa\xff\x30\x00\xd1"
        await t.write(b"abc")
        assert await got.get() == b"abc"
        with pytest.raises(TransportClosed):
            for _ in range(10):
                await t.read()
        await t.close()
        server.close()
        await server.wait_closed()

    asyncio.run(main())


@pytest.mark.parametrize("url,message", [
    ("serial:///dev/does-not-exist", "no such device /dev/does-not-exist"),
    ("serial://dev/ttyUSB0", "expected a device path"),
    ("serial:///dev/null?baud=fast", "baud='fast' is not a valid int"),
    ("serial:///dev/null?parity=E", "unknown option 'parity'"),
    ("serial:///dev/null?stopbits=3", "stopbits must be 1 or 2"),
    ("pty:///dev/does-not-exist", "no such device"),
    ("/dev/does-not-exist", "no such device"),
    ("tcp://localhost", "expected tcp://host:port"),
    ("tcp://localhost:notaport", "bad port"),
    ("rfcomm://not-an-address", "Bluetooth address"),
    ("rfcomm://00:11:22:33:44:55?channel=99", "channel must be 1..30"),
    ("bogus://x", "unknown scheme 'bogus'"),
    ("", "empty"),
    ("ttyUSB0", "not a URL"),
])
def test_bad_urls_get_clear_errors_naming_the_url(url, message):
    with pytest.raises(TransportError) as e:
        asyncio.run(open_transport(url))
    assert message in str(e.value)
    if url:
        assert url in str(e.value)


def test_rfcomm_unavailable_or_unreachable_is_a_clear_error():
    # no Bluetooth adapter here: either the socket family is missing or connecting fails, never a hang
    with pytest.raises(TransportError, match="rfcomm://00:11:22:33:44:55"):
        asyncio.run(asyncio.wait_for(open_transport("rfcomm://00:11:22:33:44:55?channel=1"), 10))


def test_connection_refused_is_a_transport_error():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens there now
    with pytest.raises(TransportError, match="cannot connect"):
        asyncio.run(open_transport(f"tcp://127.0.0.1:{port}"))


def test_register_scheme():
    class Loopback(Transport):
        def __init__(self, url):
            self.url = url
            self.buf = asyncio.Queue()

        async def read(self, max_bytes=4096):
            return await self.buf.get()

        async def write(self, data):
            await self.buf.put(bytes(data))

        async def close(self):
            pass

    async def opener(url):
        return Loopback(url)

    register_scheme("loop-test", opener)

    async def main():
        t = await open_transport("loop-test://x")
        await t.write(b"hi")
        assert await t.read() == b"hi"

    asyncio.run(main())


def test_with_query_replaces_the_baud_rate():
    assert with_query("serial:///dev/ttyUSB0?baud=115200&stopbits=2", baud=921600) == \
        "serial:///dev/ttyUSB0?baud=921600&stopbits=2"
    assert with_query("serial:///dev/ttyUSB0", baud=460800) == "serial:///dev/ttyUSB0?baud=460800"


def test_with_baud_names_the_transports_that_have_no_line_speed(tmp_path, monkeypatch):
    assert with_baud("serial:///dev/ttyUSB0?baud=115200&stopbits=2", 921600) == \
        "serial:///dev/ttyUSB0?baud=921600&stopbits=2"
    assert with_baud("pty:///dev/pts/3", 460800) == "pty:///dev/pts/3?baud=460800"
    assert with_baud("tty:///dev/ttyS0", 9600) == "tty:///dev/ttyS0?baud=9600"
    # a bare path is a tty opened raw (pty://); with_query made "/dev/ttyUSB0?baud=..." of it, a path
    # that does not exist
    assert with_baud("/dev/ttyUSB0", 921600) == "pty:///dev/ttyUSB0?baud=921600"
    monkeypatch.chdir(tmp_path)
    assert with_baud("./xm", 921600) == f"pty://{tmp_path}/xm?baud=921600"
    for url, scheme in (("tcp://10.0.0.2:4001", "tcp"), ("rfcomm://00:11:22:33:44:55?channel=1", "rfcomm"),
                        ("replay:///tmp/r.mcap", "replay")):
        no_speed = f"^{url.split('?')[0]}.*a {scheme}:// link has no line speed"
        with pytest.raises(TransportError, match=no_speed):
            with_baud(url, 921600)
    with pytest.raises(TransportError, match="is empty"):
        with_baud("", 921600)
    with pytest.raises(TransportError, match="not a standard tty speed"):
        with_baud("pty:///dev/pts/3", 123456)


def test_the_configured_baud_goes_to_a_line_that_names_none():
    """devices.baud (validated, then ignored until 2026-12-24: the XM's line opened at 115200 whatever
    it said) reaches the line's URL; a ?baud= of its own wins; links without a line speed unchanged."""
    from drivers.transport import with_default_baud

    assert with_default_baud("serial:///dev/ttyUSB0", 460800) == "serial:///dev/ttyUSB0?baud=460800"
    assert with_default_baud("serial:///dev/ttyUSB0?stopbits=1", 460800) == \
        "serial:///dev/ttyUSB0?stopbits=1&baud=460800"
    assert with_default_baud("serial:///dev/ttyUSB0?baud=921600", 460800) == "serial:///dev/ttyUSB0?baud=921600"
    for url in ("tcp://bridge:4001", "rfcomm://00:11:22:33:44:55?channel=1", "sim://", "/dev/ttyUSB0"):
        assert with_default_baud(url, 460800) == url


def test_serial_line_is_what_serial_opens_and_none_where_the_url_sets_no_uart():
    assert serial_line("serial:///dev/ttyUSB0") == (115200, 2)
    assert serial_line("serial:///dev/ttyUSB0?baud=460800&stopbits=1") == (460800, 1)
    for url in ("serial:///dev/rfcomm0", "pty:///dev/pts/3?baud=921600", "tcp://host:4001", "sim://",
                "rfcomm://AA:BB:CC:DD:EE:FF", "/dev/ttyUSB0"):
        assert serial_line(url) is None, url
    with pytest.raises(TransportError, match="baud='fast' is not a valid int"):
        serial_line("serial:///dev/ttyUSB0?baud=fast")
