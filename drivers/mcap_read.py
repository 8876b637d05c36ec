"""A sequential reader of MCAP records that parses only what a replay needs, in a few struct calls each.

Why not ``mcap.stream_reader.StreamReader``: it parses every record field by field through a stream
object (two reads per field), every message index entry included, and replaying a recording spent
40 % of its time there (10-minute replay, cProfile). Here a record is one read; a message is one
``struct.unpack_from`` on the decompressed chunk; message indexes, chunk indexes, statistics and the
rest of the summary are skipped unread. The rare records with strings and maps in them (Channel,
Metadata, Attachment) are still parsed by the ``mcap`` package's own record classes. Checks: the
magic, record lengths against the file and the chunk, the chunk CRCs (of the uncompressed records)
and the data section's CRC at DataEnd, as the library's reader with ``validate_crcs`` does.

Format: https://mcap.dev/spec (records: opcode u8, length u64, content; little-endian).
Drivers layer: no tracker imports.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from io import BytesIO
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.records import Attachment, Channel, Metadata

MAGIC = b"\x89MCAP0\r\n"
_FOOTER, _CHANNEL, _MESSAGE, _CHUNK = 0x02, 0x04, 0x05, 0x06
_ATTACHMENT, _METADATA, _DATA_END = 0x09, 0x0C, 0x0F
_PARSED = {_CHANNEL: Channel, _METADATA: Metadata, _ATTACHMENT: Attachment}  # by the mcap package
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, content length
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # + channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_U32, _U64 = struct.Struct("<I"), struct.Struct("<Q")

# A record is ("message", channel_id, log_time_ns, data) or a 1-tuple of a parsed mcap record.
McapItem = tuple


class RecordingFormatError(ValueError):
    """The bytes are not (or no longer) MCAP: says what is wrong and at which byte offset."""


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard  # a dependency of mcap

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame  # a dependency of mcap

        return lz4.frame.decompress(data)
    raise RecordingFormatError(f"chunk compression {compression!r} is not supported")


def _chunk_records(content: bytes, at: int) -> Iterator[McapItem]:
    """The messages and channels of one Chunk record's content (``at``: its offset in the file)."""
    start, end, size, crc, n = _CHUNK_HEAD.unpack_from(content, 0)
    pos = _CHUNK_HEAD.size
    compression = content[pos : pos + n].decode("utf-8")
    pos += n
    (length,) = _U64.unpack_from(content, pos)
    pos += 8
    if pos + length > len(content):
        left = len(content) - pos
        raise RecordingFormatError(f"chunk at byte {at}: {length} bytes of records, {left} left")
    # the uncompressed size is a hint (as for the mcap package's reader); the CRC is the check
    data = _decompress(compression, content[pos : pos + length], size)
    if crc and zlib.crc32(data) != crc:
        raise RecordingFormatError(f"chunk at byte {at}: CRC mismatch of its records")
    pos, stop = 0, len(data)
    head, unpack_message = _RECORD_HEAD.size, _MESSAGE_HEAD.unpack_from
    while pos < stop:
        if pos + head > stop:
            raise RecordingFormatError(f"chunk at byte {at}: a record header cut at offset {pos}")
        opcode, n = _RECORD_HEAD.unpack_from(data, pos)
        end_of = pos + head + n
        if end_of > stop:
            raise RecordingFormatError(f"chunk at byte {at}: a record of {n} bytes overruns it at {pos}")
        if opcode == _MESSAGE:
            if n < 22:
                raise RecordingFormatError(f"chunk at byte {at}: a message of {n} bytes at offset {pos}")
            _, _, channel_id, _, log_time, _ = unpack_message(data, pos)
            yield ("message", channel_id, log_time, data[pos + 31 : end_of])
        elif opcode == _CHANNEL:
            yield (Channel.read(ReadDataStream(BytesIO(data[pos + head : end_of]))),)
        pos = end_of


def mcap_records(f: BinaryIO) -> Iterator[McapItem]:
    """Every message and every Channel, Metadata and Attachment record of an MCAP file, in file order.

    Raises RecordingFormatError (or EOFError for a file that ends inside a record, or the
    decompressor's error) at the first damaged record, after yielding everything before it."""
    magic = f.read(len(MAGIC))
    if magic != MAGIC:
        raise RecordingFormatError(f"not an MCAP file: starts with {magic[:8]!r}")
    crc = zlib.crc32(magic)  # the data section's, up to DataEnd
    offset = len(MAGIC)
    head = _RECORD_HEAD.size
    fileno = f.fileno()
    while True:
        record_head = f.read(head)
        if len(record_head) < head:
            raise EOFError(f"the file ends at byte {offset + len(record_head)}, inside a record header")
        opcode, length = _RECORD_HEAD.unpack(record_head)
        left = os.fstat(fileno).st_size - offset - head
        if length > left:  # never allocate what a damaged length claims
            raise EOFError(f"record at byte {offset} claims {length} bytes, the file has {left} left")
        content = f.read(length)
        if len(content) < length:
            raise EOFError(f"record at byte {offset}: {len(content)} of {length} bytes")
        if opcode == _DATA_END:
            (expected,) = _U32.unpack_from(content, 0) if length >= 4 else (0,)
            if expected and expected != crc:
                raise RecordingFormatError(f"data section CRC mismatch at byte {offset}")
        else:
            crc = zlib.crc32(content, zlib.crc32(record_head, crc))
        if opcode == _CHUNK:
            yield from _chunk_records(content, offset)
        elif opcode == _MESSAGE:
            if length < 22:
                raise RecordingFormatError(f"a message of {length} bytes at byte {offset}")
            channel_id, _, log_time = struct.unpack_from("<HIQ", content, 0)
            yield ("message", channel_id, log_time, content[22:])
        elif opcode in _PARSED:
            yield (_PARSED[opcode].read(ReadDataStream(BytesIO(content))),)
        elif opcode == _FOOTER:
            if f.read(len(MAGIC)) != MAGIC:
                raise RecordingFormatError(f"no closing magic after the footer at byte {offset}")
            return
        offset += head + length
