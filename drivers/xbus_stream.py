"""Xbus Master bytes to BusSamples, with no I/O: the part of the XM driver that replay needs too.

:class:`SampleAssembler` turns MTData payloads into :class:`BusSample`s for one layout: it unwraps
the 16-bit sample counter into an index that runs on past 65535, reports gaps, drops duplicates and
stale frames (never reorders), and re-anchors when the counter restarts (an XM reset, or a new
measurement run: GoToMeasurementAck).
:class:`XbusSampleStream` adds the frame decoder and learns the layout from the Configuration replies
(MID 0x0D) in the stream itself, so a recording or a tapped live stream decodes on its own.

The live driver (:class:`drivers.xbus_master.XbusMaster`) uses the same assembler, so the samples the
daemon sees and the samples a replay sees come from one piece of code.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from drivers.samples import BusSample
from firmware_protocol.xbus import BID_MASTER, MID, Frame, FrameDecoder
from firmware_protocol.xbus_messages import (
    FIXED_SCALE,
    Configuration,
    XMLayout,
    build_configuration,
    parse_configuration,
)

# consecutive "backwards" frames, themselves in sequence, that mean the counter restarted
RESTART_AFTER = 3


@dataclass(slots=True)
class AssemblyCounters:
    samples: int = 0  # BusSamples delivered
    gaps: int = 0  # sampling instants missing (sum of the gaps)
    gap_events: int = 0  # counter jumps
    duplicates: int = 0
    backwards: int = 0  # stale frames (counter went back), dropped
    restarts: int = 0  # the counter restarted (persistently backwards) and the index was re-anchored
    bad_mtdata: int = 0  # MTData of the wrong length for the configuration


class CounterUnwrapper:
    """The XM's 16-bit sample counter -> an index that runs on past 65535 (see the module docstring)."""

    def __init__(self, rate_hz: float, counters: AssemblyCounters | None = None) -> None:
        self.rate_hz = float(rate_hz)
        self.counters = counters if counters is not None else AssemblyCounters()
        self.reset()

    def reset(self) -> None:
        self._last_counter: int | None = None
        self._last_index = 0
        self._last_t_ns = 0
        self._stale_run = 0
        self._stale_last: int | None = None
        self._new_run = False

    def new_run(self) -> None:
        """A new measurement run began (GoToMeasurementAck): its counter may start anywhere (the
        simulated XM's from 0), so its first sample is placed by the host clock unless the counter's
        own step agrees with it. Without this, a counter that restarted from a value less than half
        the 16-bit range behind looked like a forward gap of up to 32,767 samples (4.5 minutes)."""
        self._new_run = self._last_counter is not None

    def unwrap(self, counter: int, t_ns: int = 0) -> tuple[int, int] | None:
        """(index, gap) for a new counter value, or None to drop the frame."""
        c = self.counters
        if self._last_counter is None:
            self._last_counter, self._last_index, self._last_t_ns = counter, counter, t_ns
            return counter, 0
        d = (counter - self._last_counter) & 0xFFFF
        if self._new_run:
            self._new_run = False
            if t_ns and self._last_t_ns:
                elapsed = (t_ns - self._last_t_ns) * self.rate_hz / 1e9
                if abs(d - elapsed) > max(2.0, 0.1 * elapsed):  # the counter did not run on: re-anchor
                    c.restarts += 1
                    d = max(1, int(round(elapsed)))
            elif d == 0 or d >= 0x8000:
                c.restarts += 1
                d = 1
            return self._advance(counter, d, t_ns)
        if d == 0:
            c.duplicates += 1
            return None
        if d >= 0x8000:
            c.backwards += 1
            # a counter that keeps running from its new value has restarted (XM reset): re-anchor
            if self._stale_last is not None and ((counter - self._stale_last) & 0xFFFF) == 1:
                self._stale_run += 1
            else:
                self._stale_run = 1
            self._stale_last = counter
            if self._stale_run < RESTART_AFTER:
                return None
            c.restarts += 1
            # The index goes on; the host clock (recorded with the bytes, so replay agrees) tells how
            # long the outage was. RESTART_AFTER - 1 samples of the new run were dropped above.
            elapsed = (t_ns - self._last_t_ns) * self.rate_hz / 1e9 if t_ns and self._last_t_ns else 1.0
            d = max(1, int(round(elapsed)))
        return self._advance(counter, d, t_ns)

    def state(self) -> dict | None:
        """Where the count stands (for a recording that starts mid-session), or None before any sample."""
        if self._last_counter is None:
            return None
        return {"counter": self._last_counter, "index": self._last_index, "t_ns": self._last_t_ns}

    def resume(self, state: dict) -> None:
        """Go on from :meth:`state`: the next counter continues that index. Raises ValueError."""
        counter, index, t_ns = (int(state[k]) for k in ("counter", "index", "t_ns"))
        if not 0 <= counter <= 0xFFFF or index < 0 or t_ns < 0:
            raise ValueError(f"counter state out of range: {state}")
        self.reset()
        self._last_counter, self._last_index, self._last_t_ns = counter, index, t_ns

    def _advance(self, counter: int, d: int, t_ns: int) -> tuple[int, int]:
        c = self.counters
        self._stale_run = 0
        self._stale_last = None
        self._last_counter = counter
        self._last_index += d
        self._last_t_ns = t_ns
        if d > 1:
            c.gaps += d - 1
            c.gap_events += 1
        return self._last_index, d - 1


class SampleAssembler:
    """MTData payloads of one XM layout -> BusSamples (see the module docstring)."""

    def __init__(self, layout: XMLayout, dids: tuple[int, ...], rate_hz: float,
                 counters: AssemblyCounters | None = None) -> None:
        self.dids = tuple(dids)
        self.rate_hz = float(rate_hz)
        self.counters = counters if counters is not None else AssemblyCounters()
        self.unwrapper = CounterUnwrapper(rate_hz, self.counters)
        self.set_layout(layout, dids)

    def set_layout(self, layout: XMLayout, dids: tuple[int, ...]) -> None:
        """Index arrays that pick acc/gyr/mag out of the flat tuple one ``unpack`` gives; devices that
        lack a field point at a trailing NaN."""
        self.dids = tuple(dids)
        n = len(layout.blocks)
        nan_at = sum(b.n_values for b in layout.blocks) + 1
        idx = {name: np.full((n, 3), nan_at, dtype=np.intp) for name in ("acc_mps2", "gyr_radps", "mag_norm")}
        scale = {name: np.ones((n, 3)) for name in idx}
        for i, (b, start) in enumerate(zip(layout.blocks, layout.starts, strict=True)):
            for name in idx:
                if name in b.offsets:
                    k, _ = b.offsets[name]
                    idx[name][i] = start + k + np.arange(3)
                    if b.fixed:
                        scale[name][i] = FIXED_SCALE
        self._idx = idx
        self._scale = scale if any(b.fixed for b in layout.blocks) else None
        self._struct = layout.struct
        self._payload_size = layout.size

    @property
    def payload_size(self) -> int:
        """Bytes of one MTData payload in this layout."""
        return self._payload_size

    def reset_unwrap(self) -> None:
        self.unwrapper.reset()

    def sample(self, payload: bytes, t_ns: int) -> BusSample | None:
        if len(payload) != self._payload_size:
            self.counters.bad_mtdata += 1
            return None
        values = self._struct.unpack(payload)
        r = self.unwrapper.unwrap(values[0], t_ns)
        if r is None:
            return None
        flat = np.empty(len(values) + 1)
        flat[:-1] = values
        flat[-1] = np.nan
        idx = self._idx
        acc, gyr, mag = flat[idx["acc_mps2"]], flat[idx["gyr_radps"]], flat[idx["mag_norm"]]
        if self._scale is not None:
            acc *= self._scale["acc_mps2"]
            gyr *= self._scale["gyr_radps"]
            mag *= self._scale["mag_norm"]
        self.counters.samples += 1
        return BusSample(index=r[0], counter=values[0], dids=self.dids, acc_mps2=acc, gyr_radps=gyr,
                         mag_norm=mag, host_time_ns=t_ns, gap=r[1])


def mtdata_plausible(assembler: SampleAssembler | None, bid: int, mid: int, length: int) -> bool:
    """FrameDecoder.accept for an XM stream: its MTData has the layout's length, and another one is a
    damaged frame that passed the 8-bit checksum by chance, whose bytes are searched again."""
    return not (mid == MID.MTDATA and bid == BID_MASTER and assembler is not None
                and length != assembler.payload_size)


class XbusSampleStream:
    """Raw bytes from an XM (any chunking) -> BusSamples, learning the layout from the stream.

    MTData before the first Configuration is counted as ``unconfigured`` and dropped. A new
    Configuration with other devices or block lengths replaces the layout; the index keeps running.
    Never raises on input.
    """

    def __init__(self, configuration: Configuration | None = None) -> None:
        self.decoder = FrameDecoder()
        self.decoder.accept = self._plausible
        self.counters = AssemblyCounters()
        self.unconfigured = 0
        self.bad_configuration = 0
        self.configuration: Configuration | None = None
        self._assembler: SampleAssembler | None = None
        if configuration is not None:
            self._configure(configuration)

    def _configure(self, cfg: Configuration) -> None:
        try:
            layout = XMLayout.from_configuration(cfg)
        except ValueError:
            self.bad_configuration += 1
            return
        rate = 115200.0 / cfg.period if cfg.period else 120.0
        self.configuration = cfg
        if self._assembler is None:
            self._assembler = SampleAssembler(layout, cfg.dids, rate, self.counters)
        else:
            self._assembler.set_layout(layout, cfg.dids)
            self._assembler.rate_hz = self._assembler.unwrapper.rate_hz = rate

    def state(self) -> dict | None:
        """What a decoder that joins mid-stream needs to go on as this one does (JSON-ready): the
        Configuration's payload and where the sample count stands. None before a Configuration."""
        if self.configuration is None or self._assembler is None:
            return None
        return {
            "configuration": build_configuration(self.configuration).hex(),
            "count": self._assembler.unwrapper.state(),
        }

    def resume(self, state: dict) -> None:
        """Take over :meth:`state` (a recording that started mid-session). Raises ValueError (or
        KeyError, TypeError) on a state that does not describe a layout."""
        cfg = parse_configuration(bytes.fromhex(state["configuration"]))
        XMLayout.from_configuration(cfg)  # raises on a layout this decoder cannot assemble
        self._configure(cfg)
        assert self._assembler is not None
        if state.get("count") is not None:
            self._assembler.unwrapper.resume(state["count"])

    def _plausible(self, bid: int, mid: int, length: int) -> bool:
        """The layout is the one known at the frame: a Configuration counts from the frame after it,
        in the same chunk too."""
        return mtdata_plausible(self._assembler, bid, mid, length)

    def feed(self, data: bytes, host_time_ns: int = 0) -> list[BusSample]:
        # frame by frame (frames_in): the frames after a Configuration in the same chunk are judged by
        # its layout. Decoding the whole chunk first judged them by the previous one, and the new
        # layout's MTData (a restart with another bus, in one read with its Configuration) was
        # refused and its bytes counted as garbage.
        return self._samples(self.decoder.frames_in(data), host_time_ns)

    def flush(self, host_time_ns: int = 0) -> list[BusSample]:
        """End of the stream: the samples in the bytes held back behind a false header that will never
        be completed (FrameDecoder.flush)."""
        return self._samples(self.decoder.flushed_frames(), host_time_ns)

    def _samples(self, frames: Iterable[Frame], host_time_ns: int) -> list[BusSample]:
        out: list[BusSample] = []
        for frame in frames:
            if frame.mid == MID.MTDATA and frame.bid == BID_MASTER:
                if self._assembler is None:
                    self.unconfigured += 1
                    continue
                s = self._assembler.sample(frame.data, host_time_ns)
                if s is not None:
                    out.append(s)
            elif frame.mid == MID.GOTO_MEASUREMENT_ACK and frame.bid == BID_MASTER:
                if self._assembler is not None:
                    self._assembler.unwrapper.new_run()
            elif frame.mid == MID.CONFIGURATION and frame.bid == BID_MASTER:
                try:
                    cfg = parse_configuration(frame.data)
                except ValueError:
                    self.bad_configuration += 1
                    continue
                if cfg != self.configuration:
                    self._configure(cfg)
        return out
