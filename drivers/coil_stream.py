"""Coil-board bytes (both directions) to pipeline events, with no I/O: what replay and the live tap need.

The board speaks in its own sync count; the host's ARM command says how that count maps onto the XM's
sample index ("count ``ref_count`` is XM index ``ref_index``"). So the event stream needs the host's
side too: CONFIGURE gives the schedule, ARM (once the board acknowledged it) the alignment and the first
pulse, STOP ends it. From the board's side PULSE_ENDED becomes a :class:`PulseEvent` on the XM's index
and FAULT a :class:`CoilFault`. An alignment correction the host applied later (the magnetometer check,
drivers.coil_driver.check_alignment) is fed with :meth:`apply_offset` at the point it was applied.

Never raises on input; what it cannot use is counted.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.samples import CoilFault, CoilFaultKind, PulseEvent, PulseSchedule, ScheduleArmed
from firmware_protocol import coil as P

Event = ScheduleArmed | PulseEvent | CoilFault


def signed32(v: int) -> int:
    v &= P.U32_MAX
    return v - (1 << 32) if v >= 1 << 31 else v


def fault_detail(kind: CoilFaultKind, coil: int | None, value: int) -> str:
    """A board fault's value in words (its unit depends on the kind: COIL_PROTOCOL.md, FAULT)."""
    where = f"coil {'XYZ'[coil]}" if coil is not None else "board"
    unit = {
        CoilFaultKind.OPEN_COIL: f"{value} mA measured",
        CoilFaultKind.OVER_CURRENT: f"{value} mA measured",
        CoilFaultKind.OVER_TEMPERATURE: f"{value / 100:.1f} degC",
        CoilFaultKind.BATTERY_LOW: f"{value / 1000:.2f} V",
        CoilFaultKind.BROWN_OUT: f"{value / 1000:.2f} V at reset; configuration lost, re-arm needed",
        CoilFaultKind.SYNC_LOST: f"{value} sync edges missed; coils off (the board counts the XM's "
                                 "sync-out: check its cable, and the XM's sync mode, which tracker probe "
                                 "shows)",
        CoilFaultKind.KEEPALIVE_TIMEOUT: f"{value} ms without a command; coils off",
    }[kind]
    return f"{where}: {unit}"


def board_event(msg, index_of) -> PulseEvent | CoilFault | None:
    """A board event (PULSE_ENDED, FAULT) on the XM's sample index; ``index_of(count)`` maps the board's
    sync count (None: no alignment yet, the pulse is dropped). The driver and the stream share this, so
    the events the service acts on and the events the pipeline gets are the same."""
    if isinstance(msg, P.PulseEnded):
        start, end = index_of(msg.start_count), index_of(msg.end_count)
        if start is None or end is None:
            return None
        fire_once = msg.slot == P.NO_SLOT
        return PulseEvent(
            coil=msg.coil,
            cycle=-1 if fire_once else msg.cycle,
            slot=-1 if fire_once else msg.slot,
            start_index=start,
            end_index=end,
            duration_s=msg.on_us / 1e6,
            current_a=msg.current_ma / 1000,
        )
    if isinstance(msg, P.Fault):
        try:
            kind = CoilFaultKind(msg.kind)
        except ValueError:
            return None
        coil = None if msg.coil == P.NO_COIL else msg.coil
        # a brown-out's count is of the board's restarted counter: it maps onto nothing
        idx = None if kind == CoilFaultKind.BROWN_OUT else index_of(msg.count)
        return CoilFault(kind, -1 if idx is None else idx, coil, fault_detail(kind, coil, msg.value))
    return None


def schedule_of(msg: P.Configure) -> PulseSchedule:
    """The PulseSchedule a CONFIGURE describes (the inverse of coil_driver.configure_message)."""
    rate = msg.rate_mhz / 1000.0
    order = tuple(c for c in (msg.order0, msg.order1, msg.order2)[: msg.n_pulses] if c in (0, 1, 2))
    pulse_s = msg.pulse_us / 1e6
    return PulseSchedule(
        rate_hz=rate,
        pulse_s=pulse_s,
        gap_s=round(msg.slot_samples / rate - pulse_s, 9),  # the wire has whole microseconds
        period_s=msg.period_samples / rate,
        order=order,
        current_a=(msg.current0_ma / 1000, msg.current1_ma / 1000, msg.current2_ma / 1000),
    )


@dataclass
class CoilStreamCounters:
    host_frames: int = 0
    board_frames: int = 0
    unmapped: int = 0  # board events before any acknowledged ARM (no alignment yet): dropped
    naks: int = 0


class CoilEventStream:
    """Both directions of one coil-board link -> ScheduleArmed / PulseEvent / CoilFault, in order."""

    def __init__(self) -> None:
        self._host = P.FrameDecoder()
        self._board = P.FrameDecoder()
        self.counters = CoilStreamCounters()
        self.schedule: PulseSchedule | None = None
        self.armed: ScheduleArmed | None = None
        self._ref: tuple[int, int] | None = None  # (board count, XM index)
        self.index_offset = 0
        self._sent_arms: dict[int, P.Arm] = {}  # by seq, until the board answers

    # ---- bytes ---------------------------------------------------------------------------------------
    def feed_host(self, data: bytes) -> list[Event]:
        """Bytes the host sent to the board."""
        for frame in self._host.feed(data):
            self.counters.host_frames += 1
            self.on_host_message(frame.message, frame.seq)
        return []

    def feed_board(self, data: bytes) -> list[Event]:
        """Bytes the board sent to the host."""
        out: list[Event] = []
        for frame in self._board.feed(data):
            self.counters.board_frames += 1
            out += self.on_board_message(frame.message)
        return out

    # ---- messages ------------------------------------------------------------------------------------
    def on_host_message(self, msg, seq: int) -> None:
        if isinstance(msg, P.Configure):
            try:
                self.schedule = schedule_of(msg)
            except (ValueError, ZeroDivisionError):
                self.schedule = None
        elif isinstance(msg, P.Arm):
            self._sent_arms[seq] = msg
            if len(self._sent_arms) > 16:
                self._sent_arms.pop(next(iter(self._sent_arms)))

    def on_board_message(self, msg) -> list[Event]:
        if isinstance(msg, P.Ack):
            arm = self._sent_arms.pop(msg.ref_seq, None)
            if arm is not None and self.schedule is not None:
                self._ref = (arm.ref_count, arm.ref_index)
                self.index_offset = 0
                start = self._ref[1] + signed32(arm.start_index - arm.ref_index)
                self.armed = ScheduleArmed(start, self.schedule)
                return [self.armed]
        elif isinstance(msg, P.Nak):
            self.counters.naks += 1
            self._sent_arms.pop(msg.ref_seq, None)
        elif isinstance(msg, (P.PulseEnded, P.Fault)):
            ev = board_event(msg, self.index_of)
            if ev is None:
                self.counters.unmapped += isinstance(msg, P.PulseEnded)
                return []
            if isinstance(ev, CoilFault) and ev.kind == CoilFaultKind.BROWN_OUT:
                self._ref = None  # the board's count restarted: no mapping until the next ARM
                self.armed = None
            return [ev]
        return []

    # ---- joining mid-stream --------------------------------------------------------------------------
    def state(self) -> dict | None:
        """The armed schedule and its alignment (JSON-ready), or None while nothing is armed."""
        if self.armed is None or self._ref is None:
            return None
        s = self.armed.schedule
        return {
            "schedule": {"rate_hz": s.rate_hz, "pulse_s": s.pulse_s, "gap_s": s.gap_s, "period_s": s.period_s,
                         "order": list(s.order), "current_a": list(s.current_a)},
            "start_index": self.armed.start_index,
            "ref": list(self._ref),
            "index_offset": self.index_offset,
        }

    def resume(self, state: dict) -> list[Event]:
        """Take over :meth:`state`: the ScheduleArmed it stands for. Raises ValueError (or KeyError,
        TypeError) on a state that does not describe a schedule."""
        sch = state["schedule"]
        schedule = PulseSchedule(
            rate_hz=float(sch["rate_hz"]), pulse_s=float(sch["pulse_s"]), gap_s=float(sch["gap_s"]),
            period_s=float(sch["period_s"]), order=tuple(int(c) for c in sch["order"]),
            current_a=tuple(float(a) for a in sch["current_a"]),
        )
        count, index = (int(v) for v in state["ref"])
        self.schedule = schedule
        self._ref = (count, index)
        self.index_offset = int(state["index_offset"])
        self.armed = ScheduleArmed(int(state["start_index"]), schedule)
        return [self.armed]

    # ---- alignment -----------------------------------------------------------------------------------
    def index_of(self, count: int) -> int | None:
        if self._ref is None:
            return None
        return self._ref[1] + signed32(count - self._ref[0]) + self.index_offset

    def apply_offset(self, offset_samples: int) -> list[Event]:
        """The host shifted the alignment by ``offset_samples`` (a confident magnetometer check)."""
        if self.armed is None or not offset_samples:
            return []
        self.index_offset += int(offset_samples)
        self.armed = ScheduleArmed(self.armed.start_index + int(offset_samples), self.armed.schedule)
        return [self.armed]
