"""``usb://VID:PID?serial=...&interface=N``: the coil board's vendor-specific bulk interface, via pyusb.

    usb://1209:C011                      the only board plugged in
    usb://1209:C011?serial=C0110001      one board among several (iSerialNumber)

The board enumerates a vendor-specific interface (class 0xFF) with one bulk OUT and one bulk IN
endpoint carrying the same byte stream as its UART (COIL_PROTOCOL.md, section 1). pyusb is blocking,
so a reader thread polls the IN endpoint with a short timeout and hands the bytes to the asyncio loop;
writes run in a worker thread. The event loop never blocks on USB.

Access to a raw USB device needs a udev rule granting the tracker's group access; every permission
error names it.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import re
import threading
from urllib.parse import parse_qs, urlsplit

from drivers.transport import Transport, TransportClosed, TransportError, register_scheme

UDEV_RULE = "systemd/99-wearable-tracker.rules"
INSTALL_HINT = (
    f"install the udev rule {UDEV_RULE} (sudo cp {UDEV_RULE} /etc/udev/rules.d/ && sudo udevadm control "
    "--reload && sudo udevadm trigger), make sure the user is in its group, and replug the board"
)
DEFAULT_VID_PID = (0x1209, 0xC011)
READ_TIMEOUT_MS = 50  # the reader thread's poll: bounds how long close() waits for it
WRITE_TIMEOUT_MS = 1000
VENDOR_CLASS = 0xFF
_GONE = {errno.ENODEV, errno.EIO, errno.EPIPE, errno.ESHUTDOWN, errno.ENOENT}


def parse_usb_url(url: str) -> tuple[int, int, str | None, int | None]:
    """(vid, pid, serial or None, interface number or None) from a usb:// URL."""
    parts = urlsplit(url)
    if parts.scheme.lower() != "usb":
        raise TransportError(f"{url}: not a usb:// URL")
    m = re.fullmatch(r"([0-9A-Fa-f]{4}):([0-9A-Fa-f]{4})", parts.netloc or "")
    if parts.netloc == "" and parts.path in ("", "/"):
        vid, pid = DEFAULT_VID_PID
    elif m is None:
        raise TransportError(f"{url}: expected usb://VID:PID with 4 hex digits each, e.g. usb://1209:C011")
    else:
        vid, pid = int(m[1], 16), int(m[2], 16)
    if parts.path not in ("", "/"):
        raise TransportError(f"{url}: unexpected path {parts.path!r} (options go after '?')")
    serial = interface = None
    for key, values in parse_qs(parts.query, keep_blank_values=True).items():
        if key == "serial":
            serial = values[-1]
        elif key == "interface":
            try:
                interface = int(values[-1])
            except ValueError:
                raise TransportError(f"{url}: interface={values[-1]!r} is not a number") from None
        else:
            raise TransportError(f"{url}: unknown option {key!r} (allowed: interface, serial)")
    return vid, pid, serial, interface


def _usb_error(url: str, what: str, e: Exception) -> TransportError:
    code = getattr(e, "errno", None)
    if code == errno.EACCES or code == errno.EPERM:
        return TransportError(f"{url}: permission denied {what}: {INSTALL_HINT}")
    if code == errno.EBUSY:
        return TransportError(f"{url}: the device is busy {what} (another program has claimed it)")
    if code in _GONE:
        return TransportClosed(f"{url}: device gone {what} ({e})")
    return TransportError(f"{url}: USB error {what}: {e}")


class UsbTransport(Transport):
    """Bulk IN/OUT of one claimed interface, as a Transport."""

    def __init__(self, url: str, dev, interface: int, ep_in, ep_out) -> None:
        import usb.core

        self.url = url
        self._usb_core = usb.core
        self._dev = dev
        self._interface = interface
        self._ep_in = ep_in
        self._ep_out = ep_out
        self._loop = asyncio.get_running_loop()
        self._queue: asyncio.Queue[bytes | Exception] = asyncio.Queue()
        self._pending = bytearray()
        self._stop = threading.Event()
        self._closed = False
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._reader, name=f"usb-reader {url}", daemon=True)
        self._thread.start()

    def _reader(self) -> None:
        size = max(64, int(getattr(self._ep_in, "wMaxPacketSize", 64) or 64))
        core = self._usb_core
        while not self._stop.is_set():
            try:
                data = bytes(self._ep_in.read(size, timeout=READ_TIMEOUT_MS))
            except core.USBTimeoutError:
                continue
            except core.USBError as e:
                if getattr(e, "errno", None) == errno.ETIMEDOUT:
                    continue
                if self._stop.is_set():
                    return
                self._post(_usb_error(self.url, "while reading", e))
                return
            except Exception as e:  # a backend bug must not kill the thread silently
                self._post(TransportError(f"{self.url}: reading failed: {e!r}"))
                return
            if data:
                self._post(data)

    def _post(self, item: bytes | Exception) -> None:
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown
            self._loop.call_soon_threadsafe(self._queue.put_nowait, item)

    async def read(self, max_bytes: int = 4096) -> bytes:
        while not self._pending:
            if self._closed:
                raise TransportClosed(f"{self.url}: transport closed")
            if self._error is not None:
                raise self._error
            item = await self._queue.get()
            if isinstance(item, Exception):
                self._error = item if isinstance(item, TransportClosed) else item
                raise item
            self._pending += item
        out = bytes(self._pending[:max_bytes])
        del self._pending[:max_bytes]
        return out

    async def write(self, data: bytes) -> None:
        if self._closed:
            raise TransportClosed(f"{self.url}: transport closed")
        try:
            n = await asyncio.to_thread(self._ep_out.write, bytes(data), WRITE_TIMEOUT_MS)
        except self._usb_core.USBTimeoutError as e:
            why = f"write timed out after {WRITE_TIMEOUT_MS} ms (board hung?)"
            raise TransportError(f"{self.url}: {why}") from e
        except self._usb_core.USBError as e:
            raise _usb_error(self.url, "while writing", e) from e
        if n != len(data):
            raise TransportError(f"{self.url}: short write, {n} of {len(data)} bytes")

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        await asyncio.to_thread(self._thread.join, 2 * READ_TIMEOUT_MS / 1000 + 1.0)
        import usb.util

        with contextlib.suppress(Exception):
            usb.util.release_interface(self._dev, self._interface)
        with contextlib.suppress(Exception):
            usb.util.dispose_resources(self._dev)
        self._queue.put_nowait(TransportClosed(f"{self.url}: transport closed"))


def _find_device(url: str, vid: int, pid: int, serial: str | None, backend):
    import usb.core

    try:
        devices = list(usb.core.find(find_all=True, idVendor=vid, idProduct=pid, backend=backend))
    except usb.core.NoBackendError:
        raise TransportError(
            f"{url}: no libusb backend for pyusb: install libusb 1.0 "
            "(Debian/Ubuntu: apt install libusb-1.0-0)"
        ) from None
    except usb.core.USBError as e:
        raise _usb_error(url, "while listing USB devices", e) from e
    where = f"USB device {vid:04X}:{pid:04X}" + (f" with serial {serial}" if serial else "")
    if not devices:
        raise TransportError(
            f"{url}: no {where} found: is the coil board plugged in and switched on? "
            f"(`lsusb -d {vid:04x}:{pid:04x}`)"
        )
    if serial is None:
        if len(devices) > 1:
            raise TransportError(
                f"{url}: {len(devices)} devices {vid:04X}:{pid:04X} found; choose one with ?serial=..."
            )
        return devices[0]
    denied = False
    for dev in devices:
        try:
            if dev.serial_number == serial:
                return dev
        except (usb.core.USBError, ValueError) as e:
            # reading a string descriptor needs to open the device: no permission reads as
            # USBError EACCES (libusb) or ValueError "The device has no langid" (pyusb >= 1.1)
            if isinstance(e, ValueError) or getattr(e, "errno", None) in (errno.EACCES, errno.EPERM):
                denied = True
            else:
                raise _usb_error(url, "while reading its serial number", e) from e
    if denied:
        raise TransportError(f"{url}: permission denied reading the serial number of {vid:04X}:{pid:04X}: "
                             f"{INSTALL_HINT}")
    raise TransportError(f"{url}: no {where} found among {len(devices)} device(s) {vid:04X}:{pid:04X}")


def _claim(url: str, dev, want: int | None):
    """The vendor-specific interface (or interface ``want``), claimed, with its bulk IN and OUT."""
    import usb.core
    import usb.util

    try:
        try:
            cfg = dev.get_active_configuration()
        except usb.core.USBError as e:
            if getattr(e, "errno", None) in (errno.EACCES, errno.EPERM, errno.EBUSY):
                raise
            dev.set_configuration()
            cfg = dev.get_active_configuration()
        intf = None
        for candidate in cfg:
            number = candidate.bInterfaceNumber
            if (want is None and candidate.bInterfaceClass == VENDOR_CLASS) or number == want:
                intf = candidate
                break
        if intf is None:
            which = f"interface {want}" if want is not None else "a vendor-specific interface (class 0xFF)"
            raise TransportError(f"{url}: the device has no {which}; is it a coil board?")
        number = intf.bInterfaceNumber
        with contextlib.suppress(NotImplementedError, usb.core.USBError):
            if dev.is_kernel_driver_active(number):
                dev.detach_kernel_driver(number)
        usb.util.claim_interface(dev, number)
    except usb.core.USBError as e:
        raise _usb_error(url, "opening the device", e) from e

    def bulk(direction):
        return usb.util.find_descriptor(
            intf,
            custom_match=lambda ep: usb.util.endpoint_direction(ep.bEndpointAddress) == direction
            and usb.util.endpoint_type(ep.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK,
        )

    ep_in, ep_out = bulk(usb.util.ENDPOINT_IN), bulk(usb.util.ENDPOINT_OUT)
    if ep_in is None or ep_out is None:
        with contextlib.suppress(Exception):
            usb.util.release_interface(dev, number)
        raise TransportError(f"{url}: interface {number} lacks a bulk IN or bulk OUT endpoint")
    return number, ep_in, ep_out


async def open_usb(url: str, *, backend=None) -> UsbTransport:
    """Find, claim and open the board named by ``url``; ``backend``: a pyusb backend (None = libusb)."""
    vid, pid, serial, interface = parse_usb_url(url)
    try:
        import usb.core  # noqa: F401
    except ImportError:
        raise TransportError(f"{url}: pyusb is not installed (pip install pyusb)") from None

    def blocking():
        dev = _find_device(url, vid, pid, serial, backend)
        return dev, *_claim(url, dev, interface)

    dev, number, ep_in, ep_out = await asyncio.to_thread(blocking)
    return UsbTransport(url, dev, number, ep_in, ep_out)


register_scheme("usb", open_usb)
