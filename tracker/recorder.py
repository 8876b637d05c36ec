"""Live recording: every byte to and from every device, time-stamped, into drivers.recording's MCAP.

Channels (drivers/RECORDING_FORMAT.md): ``xbus_master`` / ``xbus_host`` (bytes from / to the Xbus
Master), ``coil_board`` / ``coil_host`` (from / to the coil board), all ``raw``, split exactly as the
reads and writes split them; ``coil_alignment`` (json, ``{"offset_samples": n}``: an alignment
correction the daemon applied, at the point it applied it); ``poses`` (json, the published pose
documents of tracker.payloads, optional). Log time = the host's CLOCK_MONOTONIC in ns when the read
returned (``time_base`` = ``host_monotonic``): the same number the pipeline got as ``host_time_ns``,
so a replay reproduces even that field.

Metadata: the ``recording`` record holds what the replay needs to build the same pipeline (``dids``,
``imu_names``, ``source_imu``, ``sensors``, ``source_imu_offset_m``, ``rate_hz``), the effective
configuration (``config``, JSON) and, in simulation, the scenario; the ``devices`` record is added
once the devices have identified themselves (XM DID, MTx DIDs, coil board serial and firmware). The
configuration file itself is attached as ``config.toml``.

Rotation: a new part once the file reaches ``rotate_bytes`` (checked at every flush); parts are named
``<base>.mcap``, ``<base>.part2.mcap``, ... and carry ``part`` and ``previous`` in their metadata (a
later part continues the byte streams of the one before it: replay the parts in order).

Durability: drivers.recording closes a chunk once it spans 1 s of log time; :meth:`tick`, called at
1 Hz by the service, also flushes when nothing was written for a second, so a crash or a power cut
loses at most about the last second. A write error (ENOSPC: disk full, EIO) stops the recording with
a clear ``status``; the daemon goes on tracking.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from drivers.recording import RecordingWriter

XM_CHANNEL = "xbus_master"
XM_HOST_CHANNEL = "xbus_host"
COIL_CHANNEL = "coil_board"
COIL_HOST_CHANNEL = "coil_host"
ALIGNMENT_CHANNEL = "coil_alignment"
POSES_CHANNEL = "poses"
TIME_BASE = "host_monotonic"

WriterFactory = Callable[[Path, Mapping[str, Any]], RecordingWriter]


def _default_writer(path: Path, metadata: Mapping[str, Any]) -> RecordingWriter:
    return RecordingWriter(path, metadata)


def part_path(base: Path, part: int) -> Path:
    """``base`` for part 1, ``<stem>.part<N><suffix>`` after it."""
    if part <= 1:
        return base
    return base.with_name(f"{base.stem}.part{part}{base.suffix or '.mcap'}")


def new_recording_path(directory: str | Path, subject: str, wall_time: float | None = None) -> Path:
    """``<directory>/<subject>-YYYYmmdd-HHMMSS.mcap``: the wall clock names files, and nothing else."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if wall_time is None else wall_time))
    base = Path(directory) / f"{subject}-{stamp}.mcap"
    n = 1
    while base.exists():
        n += 1
        base = Path(directory) / f"{subject}-{stamp}-{n}.mcap"
    return base


class LiveRecorder:
    """One recording (possibly in several parts). All methods are called from the event loop."""

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any],
        *,
        rotate_bytes: int = 256 * 1024 * 1024,
        include_poses: bool = True,
        attachments: Mapping[str, bytes] | None = None,
        writer_factory: WriterFactory = _default_writer,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        part_preamble: Callable[[], Iterable[tuple[str, Any]]] | None = None,
    ):
        """``part_preamble``: (channel, JSON document) pairs written first in every part (the
        service's decoder state, so a recording begun mid-session, or a later part, replays without
        the start-up exchange before it)."""
        if rotate_bytes < 1024:
            raise ValueError(f"LiveRecorder: rotate_bytes {rotate_bytes} is too small (at least 1024)")
        self.base = Path(path)
        self.metadata = {**dict(metadata), "time_base": TIME_BASE}
        self.rotate_bytes = int(rotate_bytes)
        self.include_poses = include_poses
        self.attachments = dict(attachments or {})
        self._factory = writer_factory
        self._clock_ns = clock_ns
        self._part_preamble = part_preamble
        self._writer: RecordingWriter | None = None
        self._extra: dict[str, dict] = {}  # metadata records added later (devices), repeated in new parts
        self.part = 0
        self.paths: list[Path] = []
        self.messages = 0
        self.bytes = 0
        self.error: str | None = None  # why the recording stopped (None while it runs or after close)
        self.closed = False
        self._last_flush_ns = 0
        self._open_part()
        self._write_preamble()

    # -- state -------------------------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        return self._writer is not None

    @property
    def path(self) -> Path | None:
        return self.paths[-1] if self.paths else None

    @property
    def status(self) -> str:
        """For the status payload: the file being written, or why the recording stopped."""
        if self.error is not None:
            return f"stopped: {self.error}"
        if self._writer is not None:
            return str(self.path)
        return "closed" if self.closed else "not recording"

    # -- writing -----------------------------------------------------------------------------------------
    def write_bytes(self, channel: str, t_ns: int, data: bytes) -> None:
        w = self._writer
        if w is None:
            return
        try:
            w.write_bytes(channel, t_ns, data)
        except OSError as exc:
            self._fail(exc)
            return
        self.messages += 1
        self.bytes += len(data)

    def write_json(self, channel: str, t_ns: int, obj: Any) -> None:
        w = self._writer
        if w is None:
            return
        try:
            w.write_json(channel, t_ns, obj)
        except OSError as exc:
            self._fail(exc)
            return
        self.messages += 1

    def write_encoded_json(self, channel: str, t_ns: int, data: bytes) -> None:
        """An already encoded JSON document (a pose payload) on a json channel, without re-encoding."""
        w = self._writer
        if w is None:
            return
        try:
            w.write_encoded_json(channel, t_ns, data)
        except OSError as exc:
            self._fail(exc)
            return
        self.messages += 1
        self.bytes += len(data)

    def add_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        """A named metadata record (e.g. ``devices``), repeated in later parts."""
        self._extra[name] = dict(values)
        w = self._writer
        if w is None:
            return
        try:
            w.add_metadata(name, values)
        except OSError as exc:
            self._fail(exc)

    def tick(self) -> None:
        """At 1 Hz: flush what a second left in the open chunk; rotate when the part is full."""
        w = self._writer
        if w is None:
            return
        try:
            w.flush()  # closes the chunk and hands it to the OS: a crash now loses nothing before this
            size = w.size_bytes
        except OSError as exc:
            self._fail(exc)
            return
        self._last_flush_ns = self._clock_ns()
        if size >= self.rotate_bytes:
            self._rotate()

    def close(self) -> None:
        w, self._writer = self._writer, None
        self.closed = True
        if w is not None:
            try:
                w.close()
            except OSError as exc:
                self._note_error(exc)

    # -- internals ---------------------------------------------------------------------------------------
    def _open_part(self) -> None:
        self.part += 1
        path = part_path(self.base, self.part)
        meta = dict(self.metadata)
        meta["part"] = self.part
        if self.paths:
            meta["previous"] = self.paths[-1].name
        w = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            w = self._factory(path, meta)
            for name, data in self.attachments.items():
                w.attach(
                    name,
                    data,
                    "text/plain" if name.endswith((".toml", ".json", ".txt")) else "application/octet-stream",
                )
            for name, values in self._extra.items():
                w.add_metadata(name, values)
            w.flush()
        except OSError as exc:
            if w is not None:
                w.abort()  # closed now, its buffered bytes dropped (not flushed onto the full disk at exit)
            self.paths.append(path)
            self._fail(exc)
            return
        self.paths.append(path)
        self._writer = w

    def _rotate(self) -> None:
        w, self._writer = self._writer, None
        try:
            if w is not None:
                w.close()
        except OSError as exc:
            self._fail(exc)
            return
        self._open_part()
        self._write_preamble()

    def _write_preamble(self) -> None:
        if self._part_preamble is None:
            return
        t_ns = self._clock_ns()
        for channel, doc in self._part_preamble():
            self.write_json(channel, t_ns, doc)

    def _note_error(self, exc: OSError) -> None:
        what = {
            errno.ENOSPC: "disk full",
            errno.EDQUOT: "disk quota exceeded",
            errno.EROFS: "read-only file system",
        }
        reason = what.get(exc.errno or 0, exc.strerror or str(exc))
        self.error = f"{reason} writing {self.path} ({exc.strerror or exc})"

    def _fail(self, exc: OSError) -> None:
        """Stop recording (the tracking goes on): keep what is on disk, drop the writer."""
        self._note_error(exc)
        w, self._writer = self._writer, None
        if w is not None:
            w.abort()  # do not try to write the summary onto a full disk again
