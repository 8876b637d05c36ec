"""The host side of the coil driver board: identify, validate, configure, arm, events, keep-alive, stop.

``CoilDriver`` speaks firmware_protocol.coil over any drivers.transport.Transport (usb://, serial://,
pty://). It turns the board's sync counts into the XM's unwrapped sample indices:

    index(count) = ref_index + signed32(count - ref_count) + index_offset

where (ref_count, ref_index) is the pair sent in ARM and ``index_offset`` the correction measured from
the source MTx's magnetometer by :func:`check_alignment` (0 until one is applied). With the sync wire
fitted the count and the XM's counter step together and the offset stays constant; without it (sync
source INTERNAL) the board's own timer drifts and the check is repeated to follow it.

Events (``async for ev in driver.events()``): ScheduleArmed, PulseEvent, CoilFault, BoardStatus.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np

import drivers.usb_transport  # noqa: F401  (registers the usb:// scheme of the coil board)
from drivers.coil_stream import board_event, signed32
from drivers.samples import CoilFault, CoilFaultKind, PulseEvent, PulseSchedule, ScheduleArmed
from drivers.transport import Transport, TransportClosed, TransportError
from firmware_protocol import coil as P


class ScheduleError(ValueError):
    """The pulse schedule cannot run on this board; the message names the value and the limit."""


class CoilBoardError(RuntimeError):
    """The board refused a command (NAK), did not answer, or speaks another protocol."""


class BoardRefused(CoilBoardError):
    """The board answered a command with a NAK; ``reason`` is its P.NakReason (or the raw number)."""

    def __init__(self, message: str, reason: P.NakReason | int) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class BoardInfo:
    serial: int
    firmware: tuple[int, int, int]
    protocol: tuple[int, int]
    n_coils: int
    max_current_a: float
    max_pulse_s: float
    sync_sources: tuple[P.SyncSource, ...]


@dataclass(frozen=True, slots=True)
class BoardStatus:
    """The board's status in SI; ``index`` is its sync count as an XM index (None before ARM)."""

    index: int | None
    sync_count: int
    state: P.BoardState
    faults: P.FaultFlags
    battery_v: float
    temperature_c: float
    currents_a: tuple[float, float, float]
    cycles_done: int
    uptime_s: float


@dataclass(frozen=True, slots=True)
class LinkStats:
    frames: int
    lost: int  # board frames missing (sequence gaps)
    duplicates: int
    board_restarts: int  # board seq restarted at 0 (a reset)
    dropped: int  # damaged frames (CRC, COBS, length)
    bytes_skipped: int
    retransmits: int
    arm_retries: int = 0  # arms tried again because their start had passed when the board read them


@dataclass(frozen=True, slots=True)
class BoardNeedsRestart:
    """The board no longer runs what it was armed with, by no command of ours: it reset (a brown-out,
    its seq starting again at 0, IDLE in its status) or its keep-alive lapsed while the link was
    down, so it stopped firing. COIL_PROTOCOL.md section 7: HELLO, CONFIGURE and ARM again (the
    service starts its coil session anew). Until 2026-12-24 nothing did, and magnetic tracking ended
    in silence until the XM itself restarted."""

    reason: str


Event = ScheduleArmed | PulseEvent | CoilFault | BoardStatus | BoardNeedsRestart

# Tries of an arm whose computed start the board found passed (leads of lead_s, 2 lead_s, 4 lead_s)
ARM_TRIES = 3

_NAK_TEXT = {
    P.NakReason.UNKNOWN_TYPE: "unknown command",
    P.NakReason.BAD_LENGTH: "bad payload length",
    P.NakReason.BAD_STATE: "not allowed in the board's state",
    P.NakReason.OUT_OF_RANGE: "a field out of range",
    P.NakReason.NOT_CONFIGURED: "board not configured",
    P.NakReason.VERSION: "protocol version not supported",
    P.NakReason.FAULT_ACTIVE: "a latched fault forbids it",
    P.NakReason.START_IN_PAST: "start sample already passed",
    P.NakReason.SYNC_UNAVAILABLE: "sync source not fitted",
}


def configure_message(
    schedule: PulseSchedule, *, keepalive_s: float, status_period_s: float, sync_source: P.SyncSource
) -> P.Configure:
    """The CONFIGURE for ``schedule``; ScheduleError for what the protocol cannot express."""
    if schedule.pulse_s >= schedule.period_s:
        raise ScheduleError(
            f"pulse schedule: a pulse of {schedule.pulse_s * 1e3:g} ms is not shorter than the cycle of "
            f"{schedule.period_s * 1e3:g} ms"
        )
    try:
        schedule.validate()
        slot, period = schedule.slot_samples, schedule.period_samples
    except ValueError as e:
        raise ScheduleError(str(e)) from None
    rate_mhz = round(schedule.rate_hz * 1000)
    if abs(rate_mhz - schedule.rate_hz * 1000) > 1e-6 or not 1_000 <= rate_mhz <= 2_000_000:
        raise ScheduleError(f"pulse schedule: rate {schedule.rate_hz:g} Hz must be a whole mHz in 1..2000 Hz")
    if slot > 0xFFFF or period > 0xFFFF:
        raise ScheduleError(f"pulse schedule: slot {slot} / period {period} samples exceed 65535")
    order = tuple(schedule.order) + (P.NO_COIL,) * (3 - len(schedule.order))
    if len(schedule.order) > 3:
        raise ScheduleError(f"pulse schedule: at most 3 pulses per cycle, got order {schedule.order}")
    cur = []
    for k, a in enumerate(schedule.current_a):
        if not 0 <= a <= 20.0:
            raise ScheduleError(f"pulse schedule: current of coil {'XYZ'[k]} = {a:g} A is outside 0..20 A")
        cur.append(round(a * 1000))
    keep_ms = round(keepalive_s * 1000)
    if not 50 <= keep_ms <= 60_000:
        raise ScheduleError(f"keep-alive timeout {keepalive_s:g} s is outside 0.05..60 s")
    return P.Configure(
        rate_mhz=rate_mhz,
        pulse_us=round(schedule.pulse_s * 1e6),
        slot_samples=slot,
        period_samples=period,
        n_pulses=len(schedule.order),
        order0=order[0],
        order1=order[1],
        order2=order[2],
        current0_ma=cur[0],
        current1_ma=cur[1],
        current2_ma=cur[2],
        sync_source=int(sync_source),
        keepalive_ms=keep_ms,
        status_period_ms=round(status_period_s * 1000),
    )


def validate_schedule(schedule: PulseSchedule, info: BoardInfo) -> None:
    """Check ``schedule`` against the board's limits (besides its own consistency)."""
    configure_message(schedule, keepalive_s=1.0, status_period_s=1.0, sync_source=P.SyncSource.XM_SYNC)
    for k in sorted(set(schedule.order)):
        if k >= info.n_coils:
            raise ScheduleError(f"pulse schedule: coil {'XYZ'[k]} is not fitted (board has {info.n_coils})")
        a = schedule.current_a[k]
        if a > info.max_current_a + 1e-9:
            raise ScheduleError(
                f"pulse schedule: current of coil {'XYZ'[k]} = {a:g} A exceeds the board's maximum "
                f"{info.max_current_a:g} A"
            )
    if schedule.pulse_s > info.max_pulse_s + 1e-9:
        raise ScheduleError(
            f"pulse schedule: pulse of {schedule.pulse_s * 1e3:g} ms exceeds the board's maximum "
            f"{info.max_pulse_s * 1e3:g} ms"
        )


class CoilDriver:
    """Asyncio driver of one coil board. Use ``async with CoilDriver(...) as drv`` or open()/close().

    ``keepalive_s`` is the board-side timeout: the board stops firing when it has heard no command for
    that long; the driver sends a KEEPALIVE when it sent nothing for a third of it, and no try of a
    command waits longer than that for its reply (``try_timeout_s``). ``latency_samples`` is the
    expected delay between an XM sample and the host seeing it, used when arming from ``now_index``.
    """

    def __init__(
        self,
        transport: Transport,
        schedule: PulseSchedule,
        *,
        keepalive_s: float = 1.0,
        reply_timeout_s: float = 0.3,
        retries: int = 3,
        sync_source: P.SyncSource = P.SyncSource.XM_SYNC,
        status_period_s: float = 1.0,
        lead_s: float = 0.25,
        latency_samples: int = 0,
    ) -> None:
        self.transport = transport
        self.schedule = schedule
        self.keepalive_s = keepalive_s
        self.reply_timeout_s = reply_timeout_s
        self.retries = retries
        self.sync_source = P.SyncSource(sync_source)
        self.status_period_s = status_period_s
        self.lead_s = lead_s
        self.latency_samples = latency_samples
        self.info: BoardInfo | None = None
        self.armed: ScheduleArmed | None = None
        self.index_offset = 0
        self.failed_coils: set[int] = set()
        self._ref: tuple[int, int] | None = None  # (ref_count, ref_index)
        self._phase: int | None = None  # start index of the last arm: re-arms keep its phase
        self._decoder = P.FrameDecoder()
        self._seq_in = P.SeqTracker()
        self._seq_out = 0
        self._retransmits = 0
        self._arm_retries = 0
        self._pending: dict[int, asyncio.Future] = {}
        self._lock = asyncio.Lock()
        self._events: asyncio.Queue[Event | None] = asyncio.Queue()
        self._reader: asyncio.Task | None = None
        self._keepalive: asyncio.Task | None = None
        self._keepalive_held = False
        self._last_sent = 0.0  # loop time of the last command frame written (a keep-alive is due a period on)
        self._link_fault = False
        self._link_fault_since = 0.0  # loop time of the first keep-alive that went unanswered
        self._restart_asked = False  # a BoardNeedsRestart since the last arm
        self._closed = False
        self._configure = configure_message(
            schedule, keepalive_s=keepalive_s, status_period_s=status_period_s, sync_source=self.sync_source
        )

    # ------------------------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> CoilDriver:
        await self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def open(self) -> BoardInfo:
        """Identify the board, check the schedule against it, configure it, start the keep-alive."""
        if self._reader is None:
            self._reader = asyncio.create_task(self._read_loop(), name=f"coil-reader {self.transport.url}")
        ident = await self._command(P.Hello())
        assert isinstance(ident, P.Identity)
        if ident.protocol_major != P.PROTOCOL_MAJOR:
            raise CoilBoardError(
                f"{self.transport.url}: board speaks coil protocol "
                f"{ident.protocol_major}.{ident.protocol_minor}, "
                f"this driver {P.PROTOCOL_MAJOR}.{P.PROTOCOL_MINOR}"
            )
        self.info = BoardInfo(
            serial=ident.serial,
            firmware=(ident.fw_major, ident.fw_minor, ident.fw_patch),
            protocol=(ident.protocol_major, ident.protocol_minor),
            n_coils=ident.n_coils,
            max_current_a=ident.max_current_ma / 1000,
            max_pulse_s=ident.max_pulse_us / 1e6,
            sync_sources=tuple(s for s in P.SyncSource if ident.sync_sources >> s & 1),
        )
        validate_schedule(self.schedule, self.info)
        if self.sync_source not in self.info.sync_sources:
            raise ScheduleError(
                f"sync source {self.sync_source.name} is not fitted on board {ident.serial:08X}"
            )
        await self._command(P.Stop())  # a board left running by a previous driver: coils off first
        await self._command(self._configure)
        if self._keepalive is None:
            self._keepalive = asyncio.create_task(self._keepalive_loop(), name="coil-keepalive")
        return self.info

    async def close(self) -> None:
        """Coils off (STOP, acknowledged if the board answers), then the transport closed. Safe to call
        from a cancelled task and more than once."""
        if self._closed:
            return
        self._closed = True
        if self._keepalive:
            self._keepalive.cancel()
        if self._reader is not None and not self._reader.done():
            with contextlib.suppress(CoilBoardError, TransportError, TimeoutError):
                await asyncio.wait_for(self._command(P.Stop(), retries=1), 2 * self.reply_timeout_s + 0.2)
        for task in (self._keepalive, self._reader):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        with contextlib.suppress(TransportError, OSError):
            await self.transport.close()
        self._events.put_nowait(None)

    # ------------------------------------------------------------------------------------- commands
    async def arm(
        self,
        *,
        now_index: int | None = None,
        reference: tuple[int, int] | None = None,
        start_index: int | None = None,
        n_cycles: int | None = None,
    ) -> ScheduleArmed:
        """Start the schedule aligned to the XM's sample index.

        Alignment, one of:
        - ``reference=(count, index)``: the board's sync count ``count`` is XM sample ``index``; exact
          when the count was read while the XM was not sampling (no edges) and ``index`` is the XM's
          first sample after it: ``reference=(status.sync_count + 1, first_index)``.
        - ``now_index``: the latest XM sample the caller has; the board's count is read now and taken to
          be ``now_index + latency_samples`` (good to a few samples; :func:`check_alignment` corrects).
        ``start_index`` defaults to ``lead_s`` ahead, on the phase of a previous arm if there was one;
        if that start has passed by the time the board reads the command (a busy host), the arm is
        tried again from a fresh count with twice the lead, up to ARM_TRIES times. A ``start_index``
        given is tried once.
        """
        if (now_index is None) == (reference is None):
            raise ValueError("arm: give exactly one of now_index or reference")
        if n_cycles is not None and not 1 <= n_cycles <= P.U32_MAX:
            raise ValueError(f"arm: n_cycles = {n_cycles} must be 1..{P.U32_MAX} or None (until stop)")
        tries = 1 if start_index is not None else ARM_TRIES
        for attempt in range(tries):
            lead_s = self.lead_s * 2**attempt
            try:
                return await self._arm_once(now_index, reference, start_index, n_cycles, lead_s)
            except BoardRefused as e:
                if e.reason != P.NakReason.START_IN_PAST or attempt == tries - 1:
                    raise
                self._arm_retries += 1
        raise AssertionError("unreachable")

    async def _arm_once(
        self, now_index: int | None, reference: tuple[int, int] | None, start_index: int | None,
        n_cycles: int | None, lead_s: float,
    ) -> ScheduleArmed:
        status = await self.read_status()
        if reference is None:
            ref_count, ref_index = status.sync_count, int(now_index) + self.latency_samples
        else:
            ref_count, ref_index = int(reference[0]) & P.U32_MAX, int(reference[1])
        now_est = ref_index + signed32(status.sync_count - ref_count)
        if start_index is None:
            start_index = now_est + max(1, math.ceil(lead_s * self.schedule.rate_hz))
            if self._phase is not None:  # keep the phase of the pulses the tracker already knows
                period = self.schedule.period_samples
                behind = start_index - self._phase
                start_index = self._phase + -(-behind // period) * period
        if start_index < 0:
            raise ValueError(f"arm: start_index {start_index} is negative")
        msg = P.Arm(
            start_index=start_index & P.U32_MAX,
            ref_count=ref_count,
            ref_index=ref_index & P.U32_MAX,
            n_cycles=n_cycles or 0,
        )
        self._ref = (ref_count, ref_index)
        self.index_offset = 0
        await self._command(msg)
        self.armed = ScheduleArmed(start_index=start_index, schedule=self.schedule)
        self._restart_asked = False
        self._phase = start_index
        self._events.put_nowait(self.armed)
        return self.armed

    async def stop(self) -> None:
        """Coils off now; the board returns to READY (configured) and can be armed again."""
        await self._command(P.Stop())
        self.armed = None

    async def fire_once(
        self, coil: int, *, current_a: float | None = None, pulse_s: float | None = None
    ) -> None:
        """One pulse of ``coil`` at the next sync edge (calibration); reported as a PulseEvent with
        cycle and slot -1."""
        if coil not in range(3):
            raise ValueError(f"fire_once: coil {coil} must be 0, 1 or 2 (X, Y, Z)")
        a = self.schedule.current_a[coil] if current_a is None else current_a
        s = self.schedule.pulse_s if pulse_s is None else pulse_s
        if self.info and a > self.info.max_current_a + 1e-9:
            raise ScheduleError(
                f"fire_once: {a:g} A exceeds the board's maximum {self.info.max_current_a:g} A"
            )
        await self._command(P.FireOnce(coil, round(a * 1000), round(s * 1e6)))

    async def read_status(self) -> BoardStatus:
        reply = await self._command(P.GetStatus())
        assert isinstance(reply, P.Status)
        return self._board_status(reply)

    async def clear_faults(self, mask: int = P.ALL_FAULTS) -> None:
        await self._command(P.ClearFaults(mask))
        for k in range(3):
            if mask & (P.FaultFlags.OPEN_X << k | P.FaultFlags.OVER_CURRENT_X << k):
                self.failed_coils.discard(k)

    async def clear_open_coils(self, coils) -> None:
        """CLEAR_FAULTS of these coils' OPEN flags alone: re-enabled, each fires again, or latches and
        reports OPEN_COIL again at its next pulse if it is still open. (An over-current, a short,
        stays latched: no current flows in an open coil, one does in a short.)"""
        mask = 0
        for c in coils:
            mask |= P.FaultFlags.OPEN_X << int(c)
        if mask:
            await self.clear_faults(mask)

    def hold_keepalive(self, hold: bool = True) -> None:
        """Stop (or resume) sending keep-alives: a fault drill for 'the driver died'."""
        self._keepalive_held = hold

    # ------------------------------------------------------------------------------------ alignment
    def index_of(self, count: int) -> int | None:
        if self._ref is None:
            return None
        return self._ref[1] + signed32(count - self._ref[0]) + self.index_offset

    def apply_alignment(self, result: AlignmentResult) -> bool:
        """Shift event indices by a confident alignment result; emits the corrected ScheduleArmed.
        Returns whether it was applied."""
        if not result.confident or self.armed is None:
            return False
        if result.offset_samples:
            self.index_offset += result.offset_samples
            self.armed = ScheduleArmed(self.armed.start_index + result.offset_samples, self.schedule)
            self._phase = self.armed.start_index
            self._events.put_nowait(self.armed)
        return True

    # --------------------------------------------------------------------------------------- events
    async def events(self) -> AsyncIterator[Event]:
        """Every event in arrival order, until the driver is closed or the link is lost."""
        while True:
            ev = await self._events.get()
            if ev is None:
                self._events.put_nowait(None)  # other iterators end too
                return
            yield ev

    @property
    def stats(self) -> LinkStats:
        d = self._decoder.stats
        return LinkStats(
            frames=d.frames,
            lost=self._seq_in.lost,
            duplicates=self._seq_in.duplicates,
            board_restarts=self._seq_in.restarts,
            dropped=d.dropped,
            bytes_skipped=d.bytes_skipped,
            retransmits=self._retransmits,
            arm_retries=self._arm_retries,
        )

    # ------------------------------------------------------------------------------------- internals
    @property
    def try_timeout_s(self) -> float:
        """How long one try of a command waits for its reply: ``reply_timeout_s``, but at most a
        keep-alive period (a third of ``keepalive_s``), so that a lost reply is followed by a
        retransmission (or the next keep-alive) before the board's keep-alive lapses; with a
        keep-alive of 0.2 s and the protocol's 0.3 s, one lost reply stopped the board firing."""
        return min(self.reply_timeout_s, self.keepalive_s / 3)

    async def _command(self, msg: P.Message, retries: int | None = None) -> P.Message:
        """Send ``msg``, wait for its reply, retransmitting the same frame (same seq) on timeout; the
        board answers a retransmission again without executing it twice."""
        if self._reader is None or self._reader.done():
            raise CoilBoardError(f"{self.transport.url}: link is down")
        try_s = self.try_timeout_s
        async with self._lock:
            seq = self._seq_out
            self._seq_out = (seq + 1) & 0xFFFF
            frame = P.encode_frame(msg, seq)
            fut = asyncio.get_running_loop().create_future()
            self._pending[seq] = fut
            try:
                for attempt in range((self.retries if retries is None else retries) + 1):
                    if attempt:
                        self._retransmits += 1
                    try:
                        # the write is bounded too: a line that takes no more bytes is a lost try.
                        # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow a cancellation
                        # (SIGTERM during start-up) that races with the reply
                        async with asyncio.timeout(try_s):
                            await self.transport.write(frame)
                            self._last_sent = asyncio.get_running_loop().time()
                            reply = await asyncio.shield(fut)
                        break
                    except TimeoutError:
                        continue
                else:
                    raise CoilBoardError(
                        f"{self.transport.url}: no reply to {type(msg).__name__} after {attempt + 1} tries "
                        f"of {try_s:g} s (board off, unplugged, or wrong port?)"
                    )
            finally:
                self._pending.pop(seq, None)
        if isinstance(reply, P.Nak):
            try:
                reason: P.NakReason | int = P.NakReason(reply.reason)
                why = _NAK_TEXT[reason]
            except ValueError:
                reason, why = reply.reason, f"reason {reply.reason}"
            text = f"{self.transport.url}: board refused {type(msg).__name__}: {why} (detail {reply.detail})"
            raise BoardRefused(text, reason)
        return reply

    async def _keepalive_loop(self) -> None:
        """A KEEPALIVE whenever no command frame went out for a third of ``keepalive_s`` (COIL_PROTOCOL.md
        section 5, 0x08). Timed from the last frame sent, not from the last reply: each try waits at
        most that period (try_timeout_s), so a lost reply means a retransmission one period later,
        and a failed keep-alive is followed at once by the next."""
        period = self.keepalive_s / 3
        loop = asyncio.get_running_loop()
        self._last_sent = max(self._last_sent, loop.time())
        while True:
            wait = self._last_sent + period - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
                continue
            if self._keepalive_held:
                await asyncio.sleep(period)
                continue
            try:
                await self._command(P.KeepAlive(), retries=1)
                if self._link_fault:
                    self._link_fault = False
                    silent_s = asyncio.get_running_loop().time() - self._link_fault_since
                    if self.armed is not None and silent_s >= self.keepalive_s:
                        self._events.put_nowait(BoardNeedsRestart(
                            f"the board answers again after {silent_s:.1f} s without our commands: its "
                            f"keep-alive ({self.keepalive_s:g} s) lapsed and it stopped firing"))
            except CoilBoardError as e:
                if not self._link_fault:
                    self._link_fault = True
                    # about when the first unanswered keep-alive went out (two tries, each at most a period)
                    self._link_fault_since = asyncio.get_running_loop().time() - 2 * period
                    self._events.put_nowait(
                        CoilFault(
                            CoilFaultKind.KEEPALIVE_TIMEOUT,
                            index=-1,
                            detail=f"the board does not answer ({e}); it stops firing by itself after "
                            f"{self.keepalive_s:g} s without commands",
                        )
                    )
                if self._reader is None or self._reader.done():
                    await asyncio.sleep(period)  # the link is down (nothing was sent): do not spin
            except TransportError:
                return

    async def _read_loop(self) -> None:
        try:
            while True:
                data = await self.transport.read(4096)
                for frame in self._decoder.feed(data):
                    restarts = self._seq_in.restarts
                    if self._seq_in.check(frame.seq) == P.SeqVerdict.DUPLICATE:
                        continue
                    if self._seq_in.restarts != restarts and self.armed is not None:
                        self._needs_restart("the board's frames start again at seq 0: it reset")
                    self._dispatch(frame.message)
        except (TransportClosed, TransportError) as e:
            err = CoilBoardError(f"{self.transport.url}: link lost ({e})")
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(err)
            if not self._closed:
                lost = CoilFault(CoilFaultKind.KEEPALIVE_TIMEOUT, -1, None, f"link lost: {e}")
                self._events.put_nowait(lost)
                self._events.put_nowait(None)

    def _board_status(self, st: P.Status) -> BoardStatus:
        return BoardStatus(
            index=self.index_of(st.sync_count),
            sync_count=st.sync_count,
            state=P.BoardState(st.state),
            faults=P.FaultFlags(st.fault_flags),
            battery_v=st.battery_mv / 1000,
            temperature_c=st.temperature_cc / 100,
            currents_a=tuple(c / 1000 for c in st.current_ma),
            cycles_done=st.cycles_done,
            uptime_s=st.uptime_ms / 1000,
        )

    def _dispatch(self, msg: P.Message | P.Undecodable) -> None:
        ref = getattr(msg, "ref_seq", None)
        if isinstance(msg, (P.Identity, P.Ack, P.Nak)) or (isinstance(msg, P.Status) and ref is not None):
            fut = self._pending.get(ref)
            if fut is not None and not fut.done():
                fut.set_result(msg)
            return
        if isinstance(msg, P.Status):
            status = self._board_status(msg)
            self._events.put_nowait(status)
            if status.state == P.BoardState.IDLE and self.armed is not None:
                self._needs_restart("the board reports IDLE while armed: it reset")
        else:
            ev = board_event(msg, self.index_of)
            if ev is None:
                return
            if isinstance(ev, CoilFault):
                if ev.kind in (CoilFaultKind.OPEN_COIL, CoilFaultKind.OVER_CURRENT) and ev.coil is not None:
                    self.failed_coils.add(ev.coil)
                if ev.kind == CoilFaultKind.BROWN_OUT:
                    self._ref = None  # the board's count restarted: the mapping is gone until the next arm
                    was_armed, self.armed = self.armed, None  # (the phase is kept for the re-arm)
                    self._events.put_nowait(ev)
                    if was_armed is not None:
                        self._needs_restart("the board reset (brown-out) and lost its configuration")
                    return
            self._events.put_nowait(ev)

    def _needs_restart(self, reason: str) -> None:
        """Tell the session once per arm that the board must be started again (BoardNeedsRestart)."""
        if not self._restart_asked:
            self._restart_asked = True
            self._events.put_nowait(BoardNeedsRestart(reason))


# ------------------------------------------------------------------------------------------ alignment
@dataclass(frozen=True, slots=True)
class AlignmentResult:
    """The pulses seen in the source MTx's magnetometer begin ``offset_samples`` after the indices the
    driver reported (so the correction to add is ``offset_samples``)."""

    offset_samples: int
    score: float  # mean rise of |field - baseline| (earth-field units) at the matched pulse starts
    runner_up_offset: int
    margin_sigma: float  # paired t statistic (over cycles) of the best offset's rises over the runner-up's
    n_pulses: int
    confident: bool


def check_alignment(
    index: np.ndarray,
    mag_norm: np.ndarray,
    schedule: PulseSchedule,
    start_index: int,
    *,
    max_offset: int | None = None,
    n_cycles: int | None = None,
    min_margin_sigma: float = 6.0,
) -> AlignmentResult:
    """Estimate where the pulses really began from the source MTx's magnetometer (pure function).

    The source MTx sits on the coils: each pulse changes its field by far more than the earth field,
    possibly up to clipping. The one feature that does not depend on the magnetometer's bandwidth or
    on clipping is the switch-on: the coil is switched on at the sample instant s (current still 0
    there), so the largest step away from the baseline is from sample s to s + 1. Baseline: the earth field
    in the sensor frame, first the per-axis running median over one cycle (pulses fill less than half
    of a cycle, so the median ignores them), then, refined, a linear interpolation between the samples
    that the first pass finds clear of pulses. For every candidate offset d the score is the mean rise
    r[s + d] over all scheduled pulse starts s; the best d wins. It is confident when its rises exceed
    those of the runner-up (other than d +- 1), compared cycle by cycle, with a paired t statistic of
    at least ``min_margin_sigma``. Schedules with evenly spaced pulses are ambiguous by a slot (the
    coils are not told apart): then the runner-up is as good and the result is not confident.

    ``index`` (n,) are XM sample indices (gaps allowed), ``mag_norm`` (n, 3) the source MTx's field.
    """
    from scipy.ndimage import median_filter

    idx = np.asarray(index, dtype=np.int64).reshape(-1)
    mag = np.asarray(mag_norm, dtype=float)
    if mag.shape != (idx.size, 3):
        raise ValueError(f"check_alignment: mag_norm has shape {mag.shape}, expected ({idx.size}, 3)")
    if idx.size < 4:
        raise ValueError("check_alignment: need more samples")
    if np.any(np.diff(idx) <= 0):
        raise ValueError("check_alignment: index must be strictly increasing")
    period, slot = schedule.period_samples, schedule.slot_samples
    if 2 * len(schedule.order) * schedule.pulse_samples >= period:
        raise ValueError(
            f"check_alignment: pulses fill {len(schedule.order) * schedule.pulse_samples} of {period} "
            "samples of a cycle; the running-median baseline needs them to fill less than half"
        )
    if max_offset is None:
        max_offset = period // 2
    # on a dense grid (gaps NaN), so index arithmetic is array arithmetic
    i0 = int(idx[0])
    n = int(idx[-1]) - i0 + 1
    grid = np.full((n, 3), np.nan)
    grid[idx - i0] = mag
    filled = np.where(np.isnan(grid), np.nanmedian(mag, axis=0), grid)
    first_cycle = math.floor((i0 - max_offset - start_index) / period) - 1
    last_cycle = math.ceil((i0 + n + max_offset - start_index) / period) + 1
    cycles = np.arange(max(0, first_cycle), last_cycle + 1)
    if n_cycles is not None:
        cycles = cycles[cycles < n_cycles]
    starts = (start_index + cycles[:, None] * period + np.arange(len(schedule.order))[None, :] * slot).ravel()
    offsets = np.arange(-max_offset, max_offset + 1)

    def score(baseline: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # rise[k], from sample i0 + k to i0 + k + 1 (NaN across gaps): the size of the step, counted
        # positive unless it brings the field back toward the baseline (a switch-off). Not the change
        # of |B - baseline| itself: a saturated sensor sits in a corner of its range, so the next
        # coil's switch-on, while the previous one's field still decays, barely changes that norm.
        dev = np.linalg.norm(grid - baseline, axis=1)
        step = np.linalg.norm(grid[1:] - grid[:-1], axis=1)
        rise = np.where(dev[1:] - dev[:-1] > -0.5 * step, step, -step)
        # per candidate offset, the rise at every scheduled start (NaN outside the data or across a gap)
        k = starts[None, :] + offsets[:, None] - i0
        inside = (k >= 0) & (k < rise.size)
        r = np.where(inside, rise[np.clip(k, 0, rise.size - 1)], np.nan)
        counts = np.isfinite(r).sum(axis=1)
        with np.errstate(invalid="ignore"):
            scores = np.where(counts > 0, np.nansum(r, axis=1) / np.maximum(counts, 1), -np.inf)
        return r, counts, scores

    # pass 1: baseline = running median over one cycle (the pulses fill less than half of it)
    r, counts, scores = score(median_filter(filled, size=(period | 1, 1), mode="nearest"))
    if not np.isfinite(scores).any():
        raise ValueError(
            f"check_alignment: no scheduled pulse start (from {start_index}) lies in samples "
            f"{i0}..{i0 + n - 1}"
        )
    # pass 2: the median lags a turning earth field by up to a few percent of it, as much as a weak
    # coil's field; so interpolate the baseline linearly between the samples that pass 1 says are off
    # (clear of every pulse by 3 samples before and the magnetometer's decay after), and score again
    d1 = int(offsets[int(np.argmax(scores))])
    off = np.isfinite(grid[:, 0])
    for s0 in starts + d1 - i0:
        off[max(0, s0 - 3) : max(0, s0 + schedule.pulse_samples + 6)] = False
    # and clear of a saturated magnetometer's slow recovery: deviation within 4x the typical off level
    dev1 = np.linalg.norm(grid - median_filter(filled, size=(period | 1, 1), mode="nearest"), axis=1)
    if off.any():
        off &= dev1 <= 4 * np.median(dev1[off]) + 1e-12
    if off.sum() >= 2:
        where = np.flatnonzero(off)
        at = np.arange(n)
        baseline = np.stack([np.interp(at, where, grid[where, a]) for a in range(3)], axis=1)
        r, counts, scores = score(baseline)
    best = int(np.argmax(scores))
    others = scores.copy()
    others[max(0, best - 1) : best + 2] = -np.inf
    second = int(np.argmax(others))
    n_used = int(counts[best])
    # paired comparison, cycle by cycle: are the best offset's rises consistently above the runner-up's?
    # (a t statistic over cycles; a shift that only permutes the coils gives equal cycle sums)
    per_cycle = r.reshape(offsets.size, cycles.size, len(schedule.order)).sum(axis=2)  # NaN if incomplete
    diff = per_cycle[best] - per_cycle[second]
    diff = diff[np.isfinite(diff)]
    if diff.size >= 2 and np.isfinite(scores[second]):
        sd = float(np.std(diff, ddof=1))
        mean = float(diff.mean())
        margin = mean / (sd / math.sqrt(diff.size)) if sd > 0 else (math.inf if mean > 0 else 0.0)
    else:
        margin = 0.0
    return AlignmentResult(
        offset_samples=int(offsets[best]),
        score=float(scores[best]),
        runner_up_offset=int(offsets[second]),
        margin_sigma=float(margin),
        n_pulses=n_used,
        confident=bool(margin >= min_margin_sigma and scores[best] > 0),
    )
