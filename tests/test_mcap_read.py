"""drivers.mcap_read against the mcap package's own reader: the same records from the same bytes."""

from __future__ import annotations

import io
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader

from drivers.mcap_read import RecordingFormatError, mcap_records
from drivers.recording import RecordingReader, RecordingWriter


def _write(path, compression: str) -> bytes:
    with RecordingWriter(path, {"dids": [1, 2]}, flush_interval_ns=30_000_000, compression=compression) as w:
        w.attach("config.toml", b"[zenoh]\n")
        for k in range(80):
            w.write_bytes("xbus_master", k * 8_333_333, bytes(range(k % 7, k % 7 + 40)))
            if k % 9 == 0:
                w.write_json("pulses", k * 8_333_333, {"kind": "pulse", "cycle": k})
        w.add_metadata("devices", {"xm_did": "00500321"})
    return path.read_bytes()


def _library(data: bytes) -> list:
    """What mcap's StreamReader (CRCs validated) makes of the bytes, in our item form, and its error."""
    out, error = [], None
    try:
        for r in StreamReader(io.BytesIO(data), validate_crcs=True).records:
            if isinstance(r, Message):
                out.append(("message", r.channel_id, r.log_time, bytes(r.data)))
            elif isinstance(r, Channel | Metadata | Attachment):
                out.append((r,))
    except Exception as e:  # noqa: BLE001
        error = e
    return out, error


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_the_same_records_as_the_mcap_package_reads(tmp_path, compression):
    data = _write(tmp_path / "r.mcap", compression)
    theirs, their_error = _library(data)
    with open(tmp_path / "r.mcap", "rb") as f:
        ours = list(mcap_records(f))
    assert their_error is None
    assert ours == theirs
    assert sum(1 for r in ours if r[0] == "message") == 80 + 9


DATA = None


def _recording() -> bytes:
    global DATA
    if DATA is None:
        import tempfile
        from pathlib import Path

        with tempfile.TemporaryDirectory() as d:
            DATA = _write(Path(d) / "r.mcap", "zstd")
    return DATA


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_damaged_bytes_give_intact_messages_and_the_library_s_records_where_it_reads_them(tmp_path, data):
    """A byte flipped or the file cut: we yield only intact messages, in order; where both readers read
    the damaged file to its end, the same records. (We take a record's length as the spec says; the
    library parses some records field by field and ignores a length that is too short.)"""
    intact = _recording()
    damaged = bytearray(intact)
    if data.draw(st.booleans()):
        at = data.draw(st.integers(0, len(intact) - 1))
        damaged[at] ^= data.draw(st.integers(1, 255))
    else:
        damaged = damaged[: data.draw(st.integers(0, len(intact)))]
    p = tmp_path / "d.mcap"
    p.write_bytes(bytes(damaged))
    reference, _ = _library(intact)
    theirs, their_error = _library(bytes(damaged))
    ours: list = []
    our_error = None
    with open(p, "rb") as f:
        try:
            ours.extend(mcap_records(f))
        except Exception as e:  # noqa: BLE001
            our_error = e

    def messages(items):
        return [r for r in items if r[0] == "message"]

    # Messages sit in CRC'd chunks, so none is ever damaged; a flipped opcode can make a whole chunk an
    # unknown record, which MCAP readers skip (the library too): what we yield is a subsequence.
    rest = iter(messages(reference))
    assert all(any(m == r for r in rest) for m in messages(ours))
    if their_error is None and our_error is None:
        assert ours == theirs


def test_a_record_claiming_more_than_the_file_holds_is_an_error_not_an_allocation(tmp_path):
    data = bytearray(_recording())
    # the first record after the magic (the Header): claim 2**62 bytes
    data[9:17] = struct.pack("<Q", 2**62)
    p = tmp_path / "huge.mcap"
    p.write_bytes(bytes(data))
    with open(p, "rb") as f, pytest.raises(EOFError, match="claims"):
        list(mcap_records(f))
    r = RecordingReader(p)
    assert r.truncated and "claims" in r.error and len(r) == 0


def test_not_mcap_is_named(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello, world")
    with open(p, "rb") as f, pytest.raises(RecordingFormatError, match="not an MCAP file"):
        list(mcap_records(f))
