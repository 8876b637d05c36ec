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

import io
import json
import struct
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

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
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._writer.start(profile="", library=library)
        self._channels: dict[str, tuple[int, str]] = {}
        self._flush_interval_ns = int(flush_interval_ns)
        self._chunk_t0: int | None = None
        self._closed = False
        meta = {"format_version": FORMAT_VERSION}
        meta.update(
            {str(k): v if isinstance(v, str) else dumps(v).decode() for k, v in (metadata or {}).items()}
        )
        self._writer.add_metadata(METADATA_NAME, meta)
        self._writer.flush()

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
        """Close the current chunk and push everything to the file (not fsync)."""
        self._writer.flush()
        self._chunk_t0 = None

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
    ``channels``: name -> encoding; ``truncated``: the file ended inside a record (crash, copy cut short).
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
        self._messages: list[tuple[str, int, bytes]] = []
        self._read()

    def _read(self) -> None:
        raw = self.path.read_bytes()
        by_id: dict[int, str] = {}
        reader = StreamReader(io.BytesIO(raw), validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Channel):
                    by_id[rec.id] = rec.topic
                    self.channels[rec.topic] = rec.message_encoding
                    self.channel_metadata[rec.topic] = dict(rec.metadata)
                elif isinstance(rec, Message):
                    name = by_id.get(rec.channel_id)
                    if name is not None:
                        self._messages.append((name, rec.log_time, bytes(rec.data)))
                elif isinstance(rec, Metadata):
                    self.metadata_records[rec.name] = dict(rec.metadata)
                    if rec.name == METADATA_NAME:
                        self.metadata = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    self.attachments[rec.name] = bytes(rec.data)
        except (McapError, EOFError, struct.error, ValueError, IndexError, KeyError) as e:
            # a crash leaves a partial record (or chunk) at the end: keep everything before it
            self.truncated = True
            self.error = f"{type(e).__name__}: {e}"
        except Exception as e:  # zstd / lz4 errors on a cut chunk, CRC mismatch: garbage must not crash us
            self.truncated = True
            self.error = f"{type(e).__name__}: {e}"

    def __iter__(self) -> Iterator[tuple[str, int, bytes]]:
        return iter(self._messages)

    def __len__(self) -> int:
        return len(self._messages)

    def messages(self, *channels: str) -> Iterator[tuple[str, int, bytes]]:
        """Records of the given channels (all when none given), in order."""
        want = set(channels)
        return (m for m in self._messages if not want or m[0] in want)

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
