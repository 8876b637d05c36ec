"""Byte transports opened from a URL, for asyncio, never blocking the event loop.

    serial:///dev/ttyUSB0?baud=460800&stopbits=2   pyserial; 2 stop bits by default (pre-2008 Xsens
                                                   devices need them; a port that will not take
                                                   them gets 1 and a note), RTS/DTR raised, low
                                                   latency
    rfcomm://00:11:22:33:44:55?channel=1           Linux Bluetooth RFCOMM socket
    tcp://host:port                                e.g. a serial-to-network bridge
    pty:///dev/pts/3  or a bare path               a tty (the simulated devices) in raw mode

Other modules add schemes with :func:`register_scheme` (``usb://`` for the coil board, replay).
Reads return whatever has arrived (at least one byte); the end of the stream raises
:class:`TransportClosed` instead of returning ``b""``.
"""

from __future__ import annotations

import asyncio
import errno
import os
import socket
import termios
import tty
from collections.abc import Awaitable, Callable
from urllib.parse import SplitResult, parse_qs, urlsplit


class TransportError(OSError):
    """A transport cannot be opened or used; the message names the URL and what is wrong."""


class TransportClosed(TransportError):
    """The other end hung up (EOF, device unplugged, pty closed)."""


class Transport:
    """A bidirectional byte stream. Subclasses implement the three coroutines."""

    url: str = ""

    async def read(self, max_bytes: int = 4096) -> bytes:
        raise NotImplementedError

    async def write(self, data: bytes) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    async def __aenter__(self) -> Transport:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url}>"


# errors that mean the device is gone rather than a bug of ours
_HANGUP = {errno.EIO, errno.ENXIO, errno.ENODEV, errno.EBADF, errno.EPIPE, errno.ECONNRESET, errno.ESHUTDOWN}


class FdTransport(Transport):
    """A non-blocking file descriptor served by ``loop.add_reader`` / ``add_writer`` (ttys, ptys).

    ``owner`` is closed instead of the bare fd when given (a pyserial ``Serial``).
    """

    def __init__(self, fd: int, url: str, owner=None, notes: tuple[str, ...] = ()) -> None:
        self.fd = fd
        self.url = url
        self._owner = owner
        self.notes = notes  # what opening it found the owner should tell (a setting the port refused)
        self._closed = False
        self._waiting: set[tuple[asyncio.Future, Callable[[int], object]]] = set()
        os.set_blocking(fd, False)

    def fileno(self) -> int:
        return self.fd

    async def _wait(self, add, remove) -> None:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        add(self.fd, lambda: fut.done() or fut.set_result(None))
        entry = (fut, remove)
        self._waiting.add(entry)
        try:
            await fut
        finally:
            self._waiting.discard(entry)
            if not self._closed:
                remove(self.fd)

    async def read(self, max_bytes: int = 4096) -> bytes:
        loop = asyncio.get_running_loop()
        while True:
            if self._closed:
                raise TransportClosed(f"{self.url}: transport closed")
            try:
                data = os.read(self.fd, max_bytes)
            except BlockingIOError:
                await self._wait(loop.add_reader, loop.remove_reader)
                continue
            except InterruptedError:
                continue
            except OSError as e:
                if e.errno in _HANGUP:
                    raise TransportClosed(f"{self.url}: device hung up ({e.strerror})") from e
                raise TransportError(f"{self.url}: read failed: {e}") from e
            if not data:
                raise TransportClosed(f"{self.url}: end of stream")
            return data

    async def write(self, data: bytes) -> None:
        loop = asyncio.get_running_loop()
        view = memoryview(data)
        while view:
            if self._closed:
                raise TransportClosed(f"{self.url}: transport closed")
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                await self._wait(loop.add_writer, loop.remove_writer)
                continue
            except InterruptedError:
                continue
            except OSError as e:
                if e.errno in _HANGUP:
                    raise TransportClosed(f"{self.url}: device hung up ({e.strerror})") from e
                raise TransportError(f"{self.url}: write failed: {e}") from e
            view = view[n:]

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        # Unregister the fd from the loop before it is closed, and wake whoever waits on it (they
        # then see TransportClosed): asyncio's selector would keep the closed fd's key, and the next
        # transport given the same fd number would never be polled (its reads never woke).
        for fut, remove in list(self._waiting):
            remove(self.fd)
            if not fut.done():
                fut.set_result(None)
        self._waiting.clear()
        try:
            if self._owner is not None:
                self._owner.close()
            else:
                os.close(self.fd)
        except OSError:
            pass


class SocketTransport(Transport):
    """A connected non-blocking socket (RFCOMM; TCP uses asyncio streams below)."""

    def __init__(self, sock: socket.socket, url: str) -> None:
        self.sock = sock
        self.url = url
        self._closed = False

    async def read(self, max_bytes: int = 4096) -> bytes:
        if self._closed:
            raise TransportClosed(f"{self.url}: transport closed")
        try:
            data = await asyncio.get_running_loop().sock_recv(self.sock, max_bytes)
        except OSError as e:
            raise TransportClosed(f"{self.url}: connection lost ({e})") from e
        if not data:
            raise TransportClosed(f"{self.url}: peer closed the connection")
        return data

    async def write(self, data: bytes) -> None:
        if self._closed:
            raise TransportClosed(f"{self.url}: transport closed")
        try:
            await asyncio.get_running_loop().sock_sendall(self.sock, data)
        except OSError as e:
            raise TransportClosed(f"{self.url}: connection lost ({e})") from e

    async def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.sock.close()


class StreamTransport(Transport):
    """asyncio streams (TCP)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, url: str) -> None:
        self._reader = reader
        self._writer = writer
        self.url = url

    async def read(self, max_bytes: int = 4096) -> bytes:
        try:
            data = await self._reader.read(max_bytes)
        except OSError as e:
            raise TransportClosed(f"{self.url}: connection lost ({e})") from e
        if not data:
            raise TransportClosed(f"{self.url}: peer closed the connection")
        return data

    async def write(self, data: bytes) -> None:
        try:
            self._writer.write(data)
            await self._writer.drain()
        except OSError as e:
            raise TransportClosed(f"{self.url}: connection lost ({e})") from e

    async def close(self) -> None:
        self._writer.close()
        try:
            await self._writer.wait_closed()
        except OSError:
            pass


# ---------------------------------------------------------------------------------------------------
# URL parsing and the scheme registry

Opener = Callable[[str], Awaitable[Transport]]
_SCHEMES: dict[str, Opener] = {}


def register_scheme(scheme: str, opener: Opener) -> None:
    """Make ``open_transport("<scheme>://...")`` call ``await opener(url)``."""
    _SCHEMES[scheme.lower()] = opener


def registered_schemes() -> tuple[str, ...]:
    return tuple(sorted(_SCHEMES))


def _scheme(url: str) -> str | None:
    """The URL's scheme, lower case (``serial`` of ``SERIAL:///dev/ttyUSB0``); None for a bare path."""
    return url.split("://", 1)[0].lower() if "://" in url else None


def _query(url: str, parts: SplitResult, allowed: dict[str, type]) -> dict:
    out = {}
    for key, values in parse_qs(parts.query, keep_blank_values=True, strict_parsing=False).items():
        if key not in allowed:
            raise TransportError(f"{url}: unknown option {key!r} (allowed: {', '.join(sorted(allowed))})")
        try:
            out[key] = allowed[key](values[-1])
        except ValueError:
            raise TransportError(f"{url}: option {key}={values[-1]!r} is not a valid "
                                 f"{allowed[key].__name__}") from None
    return out


def _path(url: str, parts: SplitResult) -> str:
    if parts.netloc:
        raise TransportError(f"{url}: expected a device path ({parts.scheme}:///dev/...), "
                             f"got host {parts.netloc!r}")
    if not parts.path:
        raise TransportError(f"{url}: no device path")
    return parts.path


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on", ""):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError(text)


def _missing(url: str, path: str, e: OSError) -> TransportError:
    if e.errno == errno.ENOENT:
        return TransportError(f"{url}: no such device {path}")
    if e.errno == errno.EACCES:
        return TransportError(f"{url}: permission denied on {path} (is the user in the dialout group?)")
    if e.errno == errno.EBUSY:
        return TransportError(f"{url}: {path} is busy (another program has it open)")
    return TransportError(f"{url}: cannot open {path}: {e.strerror or e}")


_SERIAL_OPTIONS = {"baud": int, "stopbits": int, "lowlatency": _bool}


# what a note of a line opened with 1 stop bit adds (xbus.md: pre-2008 devices need 2 on what they receive)
_ONE_STOP_BIT = "an Xbus Master made before 2008 may not take commands so (?stopbits=1 says 1 is meant)"


async def _open_serial(url: str) -> Transport:
    import serial  # pyserial

    parts = urlsplit(url)
    path = _path(url, parts)
    opts = _query(url, parts, _SERIAL_OPTIONS)
    baud = opts.get("baud", SERIAL_BAUD)
    stopbits = opts.get("stopbits", SERIAL_STOP_BITS)
    if stopbits not in (1, 2):
        raise TransportError(f"{url}: stopbits must be 1 or 2, got {stopbits}")
    if baud <= 0:
        raise TransportError(f"{url}: baud must be positive, got {baud}")
    notes: tuple[str, ...] = ()
    try:
        ser = _serial_open(serial, url, path, baud, stopbits)
    except _StopBitsRefused as e:
        # xbus.md: some Bluetooth virtual ports refuse 2 stop bits; fall back to 1 there (an XM made
        # before 2008 needs 2 on what it receives, so its commands may then go unanswered)
        ser = _serial_open(serial, url, path, baud, 1)
        notes = (f"the port refused 2 stop bits ({e}): opened with 1; {_ONE_STOP_BIT}",)
    if stopbits == 2 and not notes and not termios.tcgetattr(ser.fileno())[2] & termios.CSTOPB:
        # Linux's tcsetattr succeeds if any change took: a port that ignores CSTOPB is found here
        notes = (f"the port kept 1 stop bit where 2 were set: {_ONE_STOP_BIT}",)
    if opts.get("lowlatency", True):
        # ASYNC_LOW_LATENCY: the kernel passes bytes on at once instead of batching them. Drivers that
        # do not support it (ptys, many USB adapters) refuse; the FTDI latency_timer is set by udev.
        try:
            ser.set_low_latency_mode(True)
        except (ValueError, OSError, AttributeError, NotImplementedError):
            pass
    _min_one_byte(ser.fileno())
    return FdTransport(ser.fileno(), url, owner=ser, notes=notes)


class _StopBitsRefused(Exception):
    """pyserial could not configure the port with 2 stop bits (the message is pyserial's)."""


def _serial_open(serial, url: str, path: str, baud: int, stopbits: int):
    """An open pyserial ``Serial``: 8N1 or 8N2, no flow control, RTS/DTR raised. TransportError naming
    the URL for a port that cannot be opened or configured; _StopBitsRefused for one whose tcsetattr
    refused 8N2 (the caller may try 1 stop bit)."""
    try:
        ser = serial.Serial()
        ser.port = path
        ser.baudrate = baud
        ser.bytesize = serial.EIGHTBITS
        ser.parity = serial.PARITY_NONE
        ser.stopbits = serial.STOPBITS_TWO if stopbits == 2 else serial.STOPBITS_ONE
        ser.xonxoff = ser.rtscts = ser.dsrdtr = False
        ser.timeout = 0
        ser.write_timeout = 0
        # the XM gates its output on RTS; pyserial raises both lines on open unless told otherwise,
        # and ignores the ioctl error on ttys without modem lines (ptys)
        ser.rts = True
        ser.dtr = True
        ser.open()
    except termios.error as e:  # tcsetattr refused the settings (pyserial passes it on as it is)
        if stopbits == 2:
            raise _StopBitsRefused(_termios_reason(e)) from e
        raise TransportError(f"{url}: {path} refused its line settings ({baud} baud, 8N{stopbits}): "
                             f"{_termios_reason(e)}") from e
    except serial.SerialException as e:
        inner = e.__cause__ if isinstance(e.__cause__, OSError) else None
        if inner is None and e.errno is not None:
            inner = OSError(e.errno, os.strerror(e.errno))  # pyserial keeps the errno, not the cause
        if inner is not None:
            raise _missing(url, path, inner) from e
        raise TransportError(f"{url}: cannot open {path}: {e}") from e
    except ValueError as e:  # pyserial rejects an unsupported baud rate with ValueError
        raise TransportError(f"{url}: {e}") from e
    return ser


def _termios_reason(e: termios.error) -> str:
    return e.args[1] if len(e.args) > 1 else str(e)


def _min_one_byte(fd: int) -> None:
    """VMIN = 1, VTIME = 0. pyserial leaves VMIN = 0, and then a non-blocking read of an idle tty
    returns 0 bytes like a hang-up does; with VMIN = 1 it fails with EAGAIN and 0 bytes means EOF."""
    attrs = termios.tcgetattr(fd)
    attrs[6][termios.VMIN] = 1
    attrs[6][termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


def _open_tty_path(url: str, path: str, baud: int | None = None) -> Transport:
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError as e:
        raise _missing(url, path, e) from e
    try:
        if os.isatty(fd):
            tty.setraw(fd, termios.TCSANOW)  # VMIN = 1, VTIME = 0
            if baud is not None:
                attrs = termios.tcgetattr(fd)
                speed = getattr(termios, f"B{baud}", None)
                if speed is None:
                    raise TransportError(f"{url}: baud {baud} is not a standard tty speed")
                attrs[4] = attrs[5] = speed
                termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except BaseException:
        os.close(fd)
        raise
    return FdTransport(fd, url)


async def _open_pty(url: str) -> Transport:
    parts = urlsplit(url)
    path = _path(url, parts)
    opts = _query(url, parts, {"baud": int})
    return _open_tty_path(url, path, opts.get("baud"))


async def _open_tcp(url: str) -> Transport:
    parts = urlsplit(url)
    try:
        host, port = parts.hostname, parts.port
    except ValueError as e:
        raise TransportError(f"{url}: bad port ({e})") from None
    if not host or port is None:
        raise TransportError(f"{url}: expected tcp://host:port")
    _query(url, parts, {})
    try:
        reader, writer = await asyncio.open_connection(host, port)
    except OSError as e:
        raise TransportError(f"{url}: cannot connect to {host}:{port}: {e.strerror or e}") from e
    return StreamTransport(reader, writer, url)


async def _open_rfcomm(url: str) -> Transport:
    parts = urlsplit(url)
    addr = parts.netloc.upper()
    octets = addr.split(":")
    if len(octets) != 6 or not all(len(o) == 2 and all(c in "0123456789ABCDEF" for c in o) for o in octets):
        raise TransportError(f"{url}: expected a Bluetooth address like rfcomm://00:11:22:33:44:55?channel=1")
    opts = _query(url, parts, {"channel": int})
    channel = opts.get("channel", 1)
    if not 1 <= channel <= 30:
        raise TransportError(f"{url}: RFCOMM channel must be 1..30, got {channel}")
    family = getattr(socket, "AF_BLUETOOTH", None)
    proto = getattr(socket, "BTPROTO_RFCOMM", None)
    if family is None or proto is None:
        raise TransportError(f"{url}: this Python has no Bluetooth RFCOMM sockets (Linux with BlueZ needed); "
                             "bind the device with `rfcomm bind` and use serial:///dev/rfcomm0 instead")
    try:
        sock = socket.socket(family, socket.SOCK_STREAM, proto)
    except OSError as e:
        raise TransportError(f"{url}: Bluetooth RFCOMM sockets unavailable here ({e.strerror or e}); "
                             "is the bluetooth kernel module loaded?") from e
    sock.setblocking(False)
    try:
        await asyncio.get_running_loop().sock_connect(sock, (addr, channel))
    except OSError as e:
        sock.close()
        raise TransportError(f"{url}: cannot connect to {addr} channel {channel}: {e.strerror or e}") from e
    return SocketTransport(sock, url)


register_scheme("serial", _open_serial)
register_scheme("pty", _open_pty)
register_scheme("tty", _open_pty)
register_scheme("tcp", _open_tcp)
register_scheme("rfcomm", _open_rfcomm)


async def open_transport(url: str) -> Transport:
    """Open ``url``; a bare path (no scheme) is a tty opened raw, like ``pty://``."""
    if not isinstance(url, str) or not url.strip():
        raise TransportError(f"transport URL {url!r} is empty")
    if "://" not in url:
        if url.startswith("/") or url.startswith("."):
            return _open_tty_path(url, url)
        raise TransportError(f"{url}: not a URL (scheme://...) nor a device path")
    scheme = _scheme(url)
    opener = _SCHEMES.get(scheme)
    if opener is None:
        raise TransportError(f"{url}: unknown scheme {scheme!r} (known: {', '.join(registered_schemes())})")
    return await opener(url)


# schemes whose line speed the host sets (a ?baud= option): the tty kinds
LINE_SPEED_SCHEMES = ("serial", "pty", "tty")
# what serial:// opens a line at unless its URL says otherwise: the XM's factory rate, 8N2
SERIAL_BAUD = 115200
SERIAL_STOP_BITS = 2


def serial_line(url: str) -> tuple[int, int] | None:
    """(baud, stop bits) of the UART a serial:// URL opens, as :func:`open_transport` would; None for
    a link whose rate the URL does not set (pty://, tcp://, rfcomm://, sim://) and for a Bluetooth
    RFCOMM tty (``/dev/rfcomm*``: its line speed is a setting the kernel ignores, the radio sets the
    rate). TransportError for a malformed ``?baud=`` or ``?stopbits=``."""
    if _scheme(url) != "serial":
        return None
    parts = urlsplit(url)
    if os.path.basename(_path(url, parts)).startswith("rfcomm"):
        return None
    opts = _query(url, parts, _SERIAL_OPTIONS)
    return opts.get("baud", SERIAL_BAUD), opts.get("stopbits", SERIAL_STOP_BITS)


def with_baud(url: str, baud: int) -> str:
    """``url`` to reopen at ``baud`` (after the device was told to change its rate). A bare device path
    becomes ``pty://path?baud=``. TransportError, naming the transport, for one whose line speed the
    host does not set: tcp:// (a serial bridge's line keeps its own rate), rfcomm:// (so does the
    Bluetooth module's UART) and any other scheme; the device would switch and the link go dead."""
    if not isinstance(url, str) or not url.strip():
        raise TransportError(f"transport URL {url!r} is empty: no line to set to {baud} baud")
    if "://" not in url:
        if not (url.startswith("/") or url.startswith(".")):
            raise TransportError(f"{url}: not a URL (scheme://...) nor a device path")
        url = f"pty://{os.path.abspath(url)}"
    scheme = _scheme(url)
    if scheme not in LINE_SPEED_SCHEMES:
        raise TransportError(
            f"{url}: a {scheme}:// link has no line speed the host can set, so the device cannot be "
            f"switched to {baud} baud over it (only {', '.join(s + '://' for s in LINE_SPEED_SCHEMES)} "
            "or a device path); set the rate where the serial line is (the bridge, the Bluetooth module)")
    if baud <= 0 or (scheme != "serial" and getattr(termios, f"B{baud}", None) is None):
        raise TransportError(f"{url}: baud {baud} is not a standard tty speed")
    return with_query(url, baud=baud)


def with_default_baud(url: str, baud: int) -> str:
    """``url`` with ``?baud=`` ``baud`` where it is a line whose speed the host sets (serial://, pty://,
    tty://) and names no rate itself; any other URL as it is. How the configuration's devices.baud
    reaches the XM's line (the URL's own ``?baud=`` wins): it was validated and then ignored, the line
    opened at 115200 whatever it said."""
    if _scheme(url) not in LINE_SPEED_SCHEMES:
        return url
    if "baud" in parse_qs(urlsplit(url).query):
        return url
    return with_query(url, baud=baud)


def with_query(url: str, **options) -> str:
    """``url`` with query options replaced (e.g. the new baud rate after SetBaudrate + Reset)."""
    from urllib.parse import urlencode

    # not urlunsplit: it turns serial:///dev/x into serial:/dev/x
    base, _, query = url.partition("?")
    q = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
    q.update({k: str(v) for k, v in options.items()})
    return f"{base}?{urlencode(q)}"
