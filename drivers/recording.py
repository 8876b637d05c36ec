"""The recording container: MCAP files of raw device bytes, JSON records, metadata and attachments.

One recording = one MCAP file (https://mcap.dev; PyPI ``mcap``), opened by Foxglove and ROS 2 tools.
Every record is a message on a named channel with a log time in ns (the sample clock for simulated
recordings, the host's monotonic clock for live ones: the ``time_base`` metadata says which).
Raw byte channels use message encoding ``raw`` (the bytes exactly as the device sent them, split
wherever the reads split them); JSON channels use ``json`` (UTF-8, one object per message). The
channels, encodings and fields that this project writes are in drivers/RECORDING_FORMAT.md.

Crash safety: messages are gathered in compressed, CRC'd chunks; a chunk is closed and flushed to
the file once it spans ``flush_interval_ns`` of log time (default 1 s) or ``chunk_size`` bytes, so a
crash loses at most about a second. ``RecordingReader`` reads a file sequentially, without its
summary section, and stops cleanly at the last complete chunk of a truncated file (``truncated``).

Drivers layer: no tracker imports; the daemon's live recorder uses the same writer.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, Metadata
from mcap.writer import CompressionType, Writer

from drivers.mcap_read import mcap_records

RAW = "raw"
JSON = "json"
# the channels this project writes (drivers/RECORDING_FORMAT.md)
XM_CHANNEL = "xbus_master"  # raw: bytes from the Xbus Master
COIL_CHANNEL = "coil_board"  # raw: bytes from the coil driver board
COIL_HOST_CHANNEL = "coil_host"  # raw: bytes the host sent to the coil board
TRUTH_CHANNEL = "truth"  # json: ground truth per sample (simulated recordings)
PULSES_CHANNEL = "pulses"  # json: the pulse schedule and each finished pulse, decoded
FORMAT_VERSION = "1"
METADATA_NAME = "recording"  # the MCAP metadata record holding the writer's metadata
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _json_default(obj: Any) -> Any:
    # numpy scalars and arrays without importing numpy here
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, bytes):
        return obj.hex()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def dumps(obj: Any) -> bytes:
    """Compact JSON as written on json channels (NaN and infinity written as null)."""
    text = json.dumps(_nan_to_none(obj), separators=(",", ":"), default=_json_default, allow_nan=False)
    return text.encode("utf-8")


def _nan_to_none(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nan_to_none(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _nan_to_none(obj.tolist())
    return obj


class RecordingWriter:
    """Write a recording. ``metadata``: str keys; values are stored as strings (non-strings as JSON)."""

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None = None,
        *,
        flush_interval_ns: int = 1_000_000_000,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        library: str = "wearable-tracker",
    ) -> None:
        if compression not in _COMPRESSION:
            raise ValueError(
                f"RecordingWriter: compression {compression!r} not one of {', '.join(_COMPRESSION)}"
            )
        self.path = Path(path)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._channels: dict[str, tuple[int, str]] = {}
        self._flush_interval_ns = int(flush_interval_ns)
        self._chunk_t0: int | None = None
        self._closed = False
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
            self._writer.start(profile="", library=library)
            meta = {"format_version": FORMAT_VERSION}
            meta.update(
                {str(k): v if isinstance(v, str) else dumps(v).decode() for k, v in (metadata or {}).items()}
            )
            self._writer.add_metadata(METADATA_NAME, meta)
            self._writer.flush()
        except BaseException:
            # a full disk already at the header: the file is closed here, not by the collector later
            # (whose flush of the buffered header failed again, "Exception ignored", on Python 3.13)
            self.abort()
            raise

    # -- channels and records -------------------------------------------------------------------
    def channel(self, name: str, encoding: str, metadata: Mapping[str, str] | None = None) -> int:
        """Declare a channel (done implicitly by the first write); ``metadata`` describes its content."""
        if name in self._channels:
            if self._channels[name][1] != encoding:
                raise ValueError(f"recording channel {name!r} is {self._channels[name][1]}, not {encoding}")
            return self._channels[name][0]
        cid = self._writer.register_channel(name, encoding, 0, dict(metadata or {}))
        self._channels[name] = (cid, encoding)
        return cid

    def write_bytes(
        self, channel: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None
    ) -> None:
        self._write(self.channel(channel, RAW), log_time_ns, bytes(data), publish_time_ns)

    def write_json(
        self, channel: str, log_time_ns: int, obj: Any, publish_time_ns: int | None = None
    ) -> None:
        self._write(self.channel(channel, JSON), log_time_ns, dumps(obj), publish_time_ns)

    def write_encoded_json(
        self, channel: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None
    ) -> None:
        """An already encoded JSON document (UTF-8, one object) on a json channel, stored as it is.

        Why: the daemon publishes each pose as JSON bytes; recording those same bytes costs no second
        encoding and keeps the file's poses identical to the published ones. Not checked (the caller
        encoded it); a reader's ``json()`` will raise on a document that is not JSON."""
        self._write(self.channel(channel, JSON), log_time_ns, bytes(data), publish_time_ns)

    @property
    def size_bytes(self) -> int:
        """Bytes written so far (what the file will hold after the next flush): for rotation by size."""
        return self._file.tell()

    def _write(self, cid: int, log_time_ns: int, data: bytes, publish_time_ns: int | None) -> None:
        if self._closed:
            raise ValueError(f"recording {self.path} is closed")
        t = int(log_time_ns)
        if t < 0:
            raise ValueError(f"recording: log time {t} ns is negative")
        if self._chunk_t0 is None:
            self._chunk_t0 = t
        elif t - self._chunk_t0 >= self._flush_interval_ns:
            self.flush()
            self._chunk_t0 = t
        self._writer.add_message(cid, t, data, t if publish_time_ns is None else int(publish_time_ns))

    def attach(
        self, name: str, data: bytes, media_type: str = "application/octet-stream", log_time_ns: int = 0
    ):
        """Store a file (configuration, scenario) in the recording."""
        self._writer.add_attachment(int(log_time_ns), int(log_time_ns), name, media_type, bytes(data))

    def add_metadata(self, name: str, values: Mapping[str, Any]) -> None:
        self._writer.add_metadata(
            name, {str(k): v if isinstance(v, str) else dumps(v).decode() for k, v in values.items()}
        )

    def flush(self) -> None:
        """Close the current chunk and hand everything to the operating system (not fsync: a killed
        process loses nothing flushed; a power cut may lose what the OS had not written yet)."""
        self._writer.flush()
        self._file.flush()
        self._chunk_t0 = None

    def abort(self) -> None:
        """Stop writing without the summary section (after a write error, e.g. a full disk: do not try
        to write more). The file keeps what reached it; readers see it as truncated."""
        if self._closed:
            return
        self._closed = True
        try:
            self._file.close()
        except OSError:
            pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RecordingReader:
    """Read a recording record by record, in file (= writing) order; tolerates a truncated tail.

    ``metadata``: the writer's metadata (strings as stored; ``metadata_json(key)`` decodes JSON values);
    ``metadata_records``: every MCAP metadata record by name; ``attachments``: name -> bytes;
    ``channels``: name -> encoding; ``truncated``: the file ended inside a record (crash, copy cut short),
    or a record is damaged: everything before it is read, nothing after it.

    Bounded memory: the constructor scans the file once (channels, metadata, attachments, the number of
    good messages) and keeps no message; iterating reads the file again, one chunk at a time, so a
    recording of hours needs no more memory than one chunk (256 KiB uncompressed by default).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.metadata: dict[str, str] = {}
        self.metadata_records: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.channels: dict[str, str] = {}
        self.channel_metadata: dict[str, dict[str, str]] = {}
        self.truncated = False
        self.error = ""
        self._count = 0
        self._scan()

    def _records(self, note_errors: bool) -> Iterator[tuple]:
        """The file's records, in order, up to the first damaged or missing one: ("message",
        channel_id, log_time_ns, data) or (record,) for a Channel, Metadata or Attachment."""
        try:
            f = open(self.path, "rb")  # noqa: SIM115 (closed below; a generator may stop half-way)
        except OSError as e:
            if note_errors:
                self.truncated = True
                self.error = f"{type(e).__name__}: {e}"
            return
        try:
            yield from mcap_records(f)
        except Exception as e:  # noqa: BLE001
            # A crash leaves a partial record (or chunk) at the end; garbage gives RecordingFormatError,
            # EOFError, struct.error, zstd / lz4 errors, CRC mismatches: keep everything before it.
            if note_errors:
                self.truncated = True
                self.error = f"{type(e).__name__}: {e}"
        finally:
            f.close()

    def _scan(self) -> None:
        known: set[int] = set()
        for rec in self._records(note_errors=True):
            if len(rec) == 4:
                self._count += rec[1] in known
                continue
            (rec,) = rec
            if isinstance(rec, Channel):
                known.add(rec.id)
                self.channels[rec.topic] = rec.message_encoding
                self.channel_metadata[rec.topic] = dict(rec.metadata)
            elif isinstance(rec, Metadata):
                self.metadata_records[rec.name] = dict(rec.metadata)
                if rec.name == METADATA_NAME:
                    self.metadata = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                self.attachments[rec.name] = bytes(rec.data)

    def _iter_messages(self, want: set[str]) -> Iterator[tuple[str, int, bytes]]:
        by_id: dict[int, str] = {}
        seen = 0
        count = self._count
        for rec in self._records(note_errors=False):
            if len(rec) == 4:
                name = by_id.get(rec[1])
                if name is None:
                    continue
                seen += 1
                if seen > count:  # the file grew since the scan: stay consistent with len()
                    return
                if not want or name in want:
                    yield (name, rec[2], rec[3])
            elif isinstance(rec[0], Channel):
                by_id[rec[0].id] = rec[0].topic

    def __iter__(self) -> Iterator[tuple[str, int, bytes]]:
        return self._iter_messages(set())

    def __len__(self) -> int:
        """The number of messages (of channels declared before them)."""
        return self._count

    def messages(self, *channels: str) -> Iterator[tuple[str, int, bytes]]:
        """Records of the given channels (all when none given), in order, read from the file as
        the iterator advances."""
        return self._iter_messages(set(channels))

    def json(self, channel: str) -> Iterator[tuple[int, Any]]:
        """(log_time_ns, object) of a json channel."""
        if self.channels.get(channel, JSON) != JSON:
            raise ValueError(f"recording channel {channel!r} is {self.channels[channel]}, not json")
        return ((t, json.loads(d)) for _, t, d in self.messages(channel))

    def metadata_json(self, key: str, default: Any = None) -> Any:
        v = self.metadata.get(key)
        if v is None:
            return default
        try:
            return json.loads(v)
        except ValueError:
            return v
