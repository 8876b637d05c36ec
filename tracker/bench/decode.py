"""Xbus decoding throughput on a generated XM stream of 7 MTx (calibrated float32, 254-byte payload,
the largest an XM sends), fed in 4 KiB reads as from a serial port."""

from __future__ import annotations

import math

from firmware_protocol.xbus import BID_MASTER, MID, FrameDecoder, encode_frame
from firmware_protocol.xbus_messages import MTDataBlock, XMLayout
from tracker.bench import median_time

NAME = "decode"
DESCRIPTION = "Xbus frame decoder and MTData parsing, 7-MTx XM stream"
N_MTX = 7
RATE_HZ = 120.0
READ_BYTES = 4096


def make_stream(n_frames: int, n_mtx: int = N_MTX) -> bytes:
    """``n_frames`` MTData frames of an XM with ``n_mtx`` MTx, values varying like a moving body."""
    layout = XMLayout.uniform(n_mtx)
    out = bytearray()
    for k in range(n_frames):
        blocks = []
        for i in range(n_mtx):
            a = 0.01 * k + i
            blocks.append(MTDataBlock(acc_mps2=(math.sin(a), math.cos(a), 9.81),
                                      gyr_radps=(0.1 * math.cos(a), 0.2, -0.1 * math.sin(a)),
                                      mag_norm=(0.4 * math.cos(a), 0.4 * math.sin(a), -0.9)))
        out += encode_frame(BID_MASTER, MID.MTDATA, layout.build(k, blocks))
    return bytes(out)


def run(quick: bool = False) -> dict[str, float | int | str]:
    n_frames = 5_000 if quick else 40_000
    repeats = 3 if quick else 7
    stream = make_stream(n_frames)
    chunks = [stream[i:i + READ_BYTES] for i in range(0, len(stream), READ_BYTES)]
    layout = XMLayout.uniform(N_MTX)

    def decode_only() -> None:
        d = FrameDecoder()
        n = 0
        for c in chunks:
            n += len(d.feed(c))
        assert n == n_frames, n

    def decode_and_parse() -> None:
        d = FrameDecoder()
        unpack = layout.struct.unpack
        for c in chunks:
            for f in d.feed(c):
                unpack(f.data)

    t_decode = median_time(decode_only, repeats)
    t_parse = median_time(decode_and_parse, repeats)
    mb = len(stream) / 1e6
    return {
        "mtx": N_MTX,
        "frame_bytes": len(stream) // n_frames,
        "stream_MB": round(mb, 3),
        "decode_MBps": round(mb / t_decode, 2),
        "decode_frames_per_s": round(n_frames / t_decode),
        "decode_x_realtime": round(n_frames / t_decode / RATE_HZ),
        "decode_unpack_frames_per_s": round(n_frames / t_parse),
        "decode_unpack_x_realtime": round(n_frames / t_parse / RATE_HZ),
    }
