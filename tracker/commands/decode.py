"""``tracker decode FILE|-``: one JSON object per Xbus frame, then a summary line (like gpsdecode).

MTData is parsed with the most recent Configuration seen in the stream; without one it is shown as
bytes only. An MCAP recording is read through drivers.recording (its Xbus Master byte channel).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

from firmware_protocol.xbus import MID, Frame, FrameDecoder, error_meaning
from firmware_protocol.xbus_messages import (
    BAUD_FROM_CODE,
    OutputMode,
    OutputSettings,
    XMLayout,
    parse_configuration,
    parse_device_id,
    parse_error,
    parse_fw_rev,
    parse_init_bus_results,
    parse_product_code,
    parse_u16,
)

NAME = "decode"
HELP = "print the Xbus frames of a capture (file, - for stdin, or .mcap) as JSON lines"

MCAP_MAGIC = b"\x89MCAP0\r\n"
CHUNK = 1 << 16
SAMPLE_RATE_HZ = 120  # the simulated XM's sample rate (--simulate)


def add_arguments(parser) -> None:
    parser.add_argument("file", nargs="?",
                        help="raw byte capture of an Xbus Master, '-' for stdin, or an MCAP file")
    parser.add_argument("--simulate", type=float, metavar="SECONDS",
                        help="instead of a file: run the simulated XM on a pty, drive it with the real "
                             "driver for SECONDS of samples (as fast as possible), decode what it sent")
    parser.add_argument("--mtx", type=int, default=3, help="--simulate: number of MTx (default 3)")
    parser.add_argument("--no-frames", action="store_true", help="print only the summary line")
    parser.add_argument("--channel", help="MCAP input: the raw channel with the Xbus Master bytes")


def _json_float(x):
    """JSON has no NaN or infinity (garbage can decode to them): null instead."""
    return None if isinstance(x, float) and not math.isfinite(x) else x


def _mode_flags(mode: int) -> list[str]:
    return [f.name.lower() for f in OutputMode if mode & f]


def _settings(value: int) -> dict:
    s = OutputSettings.from_value(value)
    return {
        "value": value,
        "sample_counter": s.sample_counter,
        "orientation": s.orientation.name.lower(),
        "acc": s.acc,
        "gyr": s.gyr,
        "mag": s.mag,
        "number_format": s.number_format.name.lower(),
    }


class FrameInterpreter:
    """Turns frames into JSON-able dicts; remembers the latest Configuration for MTData."""

    def __init__(self) -> None:
        self.layout: XMLayout | None = None
        self.configuration = None

    def fields(self, f: Frame) -> dict | None:
        mid, d = f.mid, f.data
        if mid == MID.CONFIGURATION:
            cfg = parse_configuration(d)
            self.configuration = cfg
            try:
                self.layout = XMLayout.from_configuration(cfg)
            except ValueError as e:
                self.layout = None
                out = cfg.to_dict()
                out["layout_error"] = str(e)
                return out
            out = cfg.to_dict()
            for dev, block in zip(out["devices"], self.layout.blocks, strict=True):
                dev["output_mode_flags"] = _mode_flags(dev["output_mode"])
                dev["output_settings_fields"] = _settings(dev["output_settings"])
                dev["fields"] = [name for name, _ in block.fields]
            return out
        if mid == MID.MTDATA:
            if self.layout is None:
                return {"note": "no Configuration seen yet: MTData not parsed"}
            xm = self.layout.parse(d)
            devices = []
            for i, b in enumerate(xm.blocks):
                dev = {"bid": i + 1}
                if self.configuration is not None:
                    dev["did"] = f"0x{self.configuration.devices[i].did:08X}"
                for name in ("raw", "temperature_c", "acc_mps2", "gyr_radps", "mag_norm", "orientation",
                             "status", "counter"):
                    v = getattr(b, name)
                    if v is not None:
                        dev[name] = [_json_float(x) for x in v] if isinstance(v, tuple) else _json_float(v)
                devices.append(dev)
            return {"counter": xm.counter, "devices": devices}
        if mid == MID.ERROR:
            e = parse_error(d)
            out = {"code": e.code, "meaning": error_meaning(e.code)}
            if e.bid is not None:
                out["failing_bid"] = e.bid
            return out
        if mid == MID.DEVICE_ID and d:
            return {"did": f"0x{parse_device_id(d):08X}"}
        if mid == MID.INIT_BUS_RESULTS:
            return {"dids": [f"0x{x:08X}" for x in parse_init_bus_results(d)]}
        if mid in (MID.PERIOD, MID.PERIOD_ACK) and d:
            p = parse_u16(d, "period")
            return {"period": p, "rate_hz": 115200 / p if p else None}
        if mid in (MID.OUTPUT_MODE, MID.OUTPUT_MODE_ACK) and d:
            m = parse_u16(d, "output mode")
            return {"output_mode": m, "flags": _mode_flags(m)}
        if mid in (MID.OUTPUT_SETTINGS, MID.OUTPUT_SETTINGS_ACK) and d:
            if len(d) != 4:
                raise ValueError(f"OutputSettings: expected 4 data bytes, got {len(d)}")
            return _settings(int.from_bytes(d, "big"))
        if mid in (MID.BAUDRATE, MID.BAUDRATE_ACK) and d:
            if len(d) != 1:
                raise ValueError(f"Baudrate: expected 1 data byte, got {len(d)}")
            return {"code": d[0], "baud": BAUD_FROM_CODE.get(d[0])}
        if mid == MID.DATA_LENGTH:
            return {"data_length": parse_u16(d, "data length")}
        if mid in (MID.BUS_POWER, MID.BUS_POWER_ACK) and d:
            return {"bus_power": parse_u16(d, "bus power")}
        if mid in (MID.ERROR_MODE, MID.ERROR_MODE_ACK, MID.XM_ERROR_MODE, MID.XM_ERROR_MODE_ACK) and d:
            return {"error_mode": parse_u16(d, "error mode")}
        if mid in (MID.SYNC_MODE, MID.SYNC_MODE_ACK) and d:
            return {"sync_mode": d[0]}
        if mid == MID.FW_REV:
            return {"firmware": ".".join(str(x) for x in parse_fw_rev(d))}
        if mid == MID.PRODUCT_CODE:
            return {"product_code": parse_product_code(d)}
        if mid == MID.BATTERY_LEVEL and d:
            return {"battery_level": d[0]}
        return None

    def to_dict(self, f: Frame) -> dict:
        out = {"bid": f.bid, "mid": f.mid, "name": f.name, "length": len(f.data), "payload": f.data.hex()}
        try:
            fields = self.fields(f)
        except (ValueError, IndexError) as e:  # a well-framed message with a malformed payload
            out["error"] = str(e)
        else:
            if fields is not None:
                out["fields"] = fields
        return out


def _chunks_of(stream) -> Iterator[bytes]:
    while True:
        data = stream.read(CHUNK)
        if not data:
            return
        yield data


def _mcap_chunks(path: Path, channel: str | None) -> Iterable[bytes]:
    """The raw bytes of the Xbus Master channel of an MCAP recording, in recorded order."""
    try:
        from drivers import recording
    except ImportError:
        raise DecodeError(f"{path} is an MCAP recording, but drivers.recording (the MCAP reader) is not "
                          "available; decode a raw byte capture instead") from None
    rec = recording.RecordingReader(path)
    if rec.truncated and not rec.channels:
        # nothing readable (not MCAP, empty, damaged from the start): the reader's reason, not a
        # misleading "name the channel"
        raise DecodeError(f"{path}: not a readable recording: {rec.error}")
    raw = [name for name, enc in rec.channels.items() if enc == recording.RAW]
    if channel is None:
        channel = getattr(recording, "XM_CHANNEL", None)
        if channel not in raw:
            candidates = [n for n in raw if "xm" in n.lower() or "xbus" in n.lower()]
            if len(candidates) != 1:
                raise DecodeError(f"{path}: cannot tell which raw channel holds the Xbus Master bytes "
                                  f"(raw channels: {', '.join(raw) or 'none'}); name it with --channel")
            channel = candidates[0]
    if channel not in raw:
        raise DecodeError(f"{path}: no raw channel {channel!r} (raw channels: {', '.join(raw) or 'none'})")
    if rec.truncated:
        print(f"tracker decode: {path} is truncated ({rec.error}); decoding what is complete",
              file=sys.stderr)
    return (data for _, _, data in rec.messages(channel))


class DecodeError(Exception):
    pass


def _simulated_capture(seconds: float, n_mtx: int) -> bytes:
    """The bytes a simulated XM sends to the real driver (start-up, MTData, stop), as a sniffer sees them."""
    import asyncio

    import numpy as np

    from drivers.sim_xbus import SimulatedXbusMaster
    from drivers.transport import open_transport
    from drivers.xbus_master import XbusMaster

    # at least one sample: less rounds to none, and the driver then waits for MTData that never comes
    # (an XbusTimeout traceback). The minimum shown is rounded up, so that typing it is accepted.
    if not 1 <= seconds * SAMPLE_RATE_HZ <= 3600 * SAMPLE_RATE_HZ or not 1 <= n_mtx <= 7:
        minimum = math.ceil(1e4 / SAMPLE_RATE_HZ) / 1e4
        raise DecodeError(f"--simulate needs 1/{SAMPLE_RATE_HZ} s (one sample, about {minimum} s) <= SECONDS "
                          "<= 3600 and 1 <= --mtx <= 7")
    n_samples = round(seconds * SAMPLE_RATE_HZ)

    def source(n: int):
        # a slow sway: gravity tilting a little, a small rotation rate, the earth field (north, down)
        t = n / SAMPLE_RATE_HZ
        i = np.arange(n_mtx)[:, None]
        tilt = 0.1 * np.sin(0.5 * t + i)
        acc = np.hstack([9.81 * np.sin(tilt), np.zeros_like(tilt), 9.81 * np.cos(tilt)])
        gyr = np.hstack([0.05 * np.cos(0.5 * t + i), np.zeros_like(tilt), np.zeros_like(tilt)])
        mag = np.hstack([0.4 * np.cos(tilt), np.zeros_like(tilt), -0.9 * np.cos(tilt)])
        return acc, gyr, mag

    async def run() -> bytes:
        dids = [0x00300001 + k for k in range(n_mtx)]
        captured = bytearray()
        async with SimulatedXbusMaster(dids, source, realtime=False, max_samples=n_samples) as sim:
            transport = await open_transport(f"serial://{sim.path}?baud=921600")
            inner_read = transport.read

            async def read(max_bytes: int = 4096) -> bytes:
                data = await inner_read(max_bytes)
                captured.extend(data)
                return data

            transport.read = read  # type: ignore[method-assign]
            xm = XbusMaster(transport)
            await xm.start()
            async for sample in xm.samples():
                if sample.index >= n_samples - 1:
                    break
            await xm.stop()
            await xm.close()
        return bytes(captured)

    return asyncio.run(run())


def decode_stream(chunks: Iterable[bytes], out, *, frames: bool = True) -> dict:
    """Decode ``chunks`` and write JSON lines to ``out``; returns the summary."""
    decoder = FrameDecoder()
    interp = FrameInterpreter()
    counts: dict[str, int] = {}
    write = out.write
    for chunk in chunks:
        for f in decoder.feed(chunk):
            counts[f.name] = counts.get(f.name, 0) + 1
            if frames:
                write(json.dumps(interp.to_dict(f)) + "\n")
    for f in decoder.flush():
        counts[f.name] = counts.get(f.name, 0) + 1
        if frames:
            write(json.dumps(interp.to_dict(f)) + "\n")
    summary = {
        "summary": True,
        "frames": decoder.frames,
        "bytes": decoder.bytes_in,
        "bytes_skipped": decoder.bytes_skipped,
        "checksum_failures": decoder.checksum_failures,
        "length_errors": decoder.length_errors,
        "messages": counts,
    }
    write(json.dumps(summary) + "\n")
    return summary


def main(args) -> int:
    try:
        return _main(args)
    except DecodeError as e:
        print(f"tracker decode: {e}", file=sys.stderr)
        return 65  # EX_DATAERR


def _main(args) -> int:
    frames = not args.no_frames
    if args.simulate is not None:
        if args.file is not None:
            raise DecodeError("give a FILE or --simulate, not both")
        decode_stream([_simulated_capture(args.simulate, args.mtx)], sys.stdout, frames=frames)
        return 0
    name = args.file
    if name is None:
        raise DecodeError("no input: give a FILE, '-' for stdin, or --simulate SECONDS")
    if name == "-":
        decode_stream(_chunks_of(sys.stdin.buffer), sys.stdout, frames=frames)
        return 0
    path = Path(name)
    try:
        fh = path.open("rb")
    except OSError as e:
        print(f"tracker decode: cannot open {path}: {e.strerror or e}", file=sys.stderr)
        return 66  # EX_NOINPUT
    with fh:
        head = fh.read(len(MCAP_MAGIC))
        if head == MCAP_MAGIC or path.suffix.lower() == ".mcap":
            fh.close()
            decode_stream(_mcap_chunks(path, args.channel), sys.stdout, frames=frames)
            return 0

        def chunks() -> Iterator[bytes]:
            yield head
            yield from _chunks_of(fh)

        decode_stream(chunks(), sys.stdout, frames=frames)
    return 0
