"""A Transport wrapper that shows every chunk read from or written to a device to its listeners.

Why: the daemon records every byte per device and feeds the same bytes, in the same order, to the
pure decoder behind the pipeline (tracker.replay.InputDecoder). Doing both inside ``read``/``write``,
synchronously (no ``await`` between the device returning the chunk and the listeners seeing it),
makes the order of chunks across devices the order in which the event loop saw them, which is what
a recording stores and what replay reproduces. The driver above (XbusMaster, CoilDriver) still runs
its own protocol on the tapped transport and never notices the tap.

A listener is ``listener(channel, data, t_ns)``: ``channel`` names the direction (e.g. ``xbus_master``
for bytes from the XM, ``xbus_host`` for bytes the host sent it), ``t_ns`` is ``time.monotonic_ns()``
when the read returned (or the write was issued). A listener that raises does not break the device
link: the exception goes to ``on_error`` (which the service logs and counts); without ``on_error``
it propagates to the driver, as a bug should in tests.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from drivers.transport import Transport

Listener = Callable[[str, bytes, int], None]


class Tap(Transport):
    """``inner`` with its reads shown on ``read_channel`` and its writes on ``write_channel``."""

    def __init__(
        self,
        inner: Transport,
        read_channel: str,
        write_channel: str,
        listeners: list[Listener] | tuple[Listener, ...] = (),
        *,
        on_error: Callable[[BaseException, str], None] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if not read_channel or not write_channel or read_channel == write_channel:
            raise ValueError(
                f"Tap: two distinct channel names needed, got {read_channel!r}, {write_channel!r}"
            )
        self.inner = inner
        self.read_channel = read_channel
        self.write_channel = write_channel
        self.listeners: list[Listener] = list(listeners)
        self.on_error = on_error
        self._clock_ns = clock_ns
        self.bytes_read = 0
        self.bytes_written = 0
        self.listener_errors = 0

    @property
    def url(self) -> str:  # type: ignore[override]
        return self.inner.url

    def fileno(self) -> int:
        return self.inner.fileno()  # type: ignore[attr-defined]

    def _show(self, channel: str, data: bytes, t_ns: int) -> None:
        for listener in self.listeners:
            try:
                listener(channel, data, t_ns)
            except Exception as exc:
                self.listener_errors += 1
                if self.on_error is None:
                    raise
                self.on_error(exc, channel)

    async def read(self, max_bytes: int = 4096) -> bytes:
        data = await self.inner.read(max_bytes)
        # no await from here on: the listeners see the chunk before anything else runs on the loop
        t_ns = self._clock_ns()
        self.bytes_read += len(data)
        self._show(self.read_channel, bytes(data), t_ns)
        return data

    async def write(self, data: bytes) -> None:
        # shown when issued: a write that then fails was still attempted (and the device may have
        # received part of it); the order against reads is the order the driver produced them
        t_ns = self._clock_ns()
        self.bytes_written += len(data)
        self._show(self.write_channel, bytes(data), t_ns)
        await self.inner.write(data)

    async def close(self) -> None:
        await self.inner.close()

    def __repr__(self) -> str:
        return f"<Tap {self.read_channel}/{self.write_channel} {self.inner!r}>"
