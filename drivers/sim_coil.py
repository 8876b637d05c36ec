"""A simulated coil driver board: our firmware's behaviour (COIL_PROTOCOL.md) served on a pty.

It keeps time with the simulated Xbus Master: ``on_sync_tick(n)`` is one sync-out edge, called for
sampling instant n (the XM's unwrapped sample number) before sample n is produced, so a pulse the board
switches on at tick n is already flowing when the physics computes sample n. ``currents_at(t)`` tells
the physics the coil currents at sample-clock times t (sample n at n / rate): the exact waveform of the
pulses the board really fired, cut short where it really stopped (STOP, keep-alive lapse, brown-out,
lost sync), zero for an open coil. Without faults it equals ``PulseSchedule.currents_at``.

Keep-alive and periodic status run on the board's own clock (``clock``, monotonic seconds), as on the
real board; everything else is driven by the ticks and the host's commands.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import math
import os
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.samples import rise_mean_factor
from firmware_protocol import coil as P

PULSE_HISTORY = 4096  # pulses kept (board.pulses, currents_at): some 14 minutes of the default schedule
SYNC_LOST_EDGES = 3  # missed edges (ticks the board did not see) before ARMED/RUNNING stops


@dataclass(slots=True)
class FiredPulse:
    """One pulse as the board drove it, on the sample clock."""

    coil: int
    slot: int
    cycle: int
    start_count: int
    start_tick: int
    t_on_s: float
    t_off_s: float  # planned switch-off; moved earlier when the pulse is cut short
    amps: float  # set-point actually flowing (0 for an open or disabled coil)
    ended: bool = False


class SimulatedCoilBoard:
    """Our coil board firmware, simulated; serves the protocol on a pty (``path`` after ``start()``)."""

    def __init__(
        self,
        *,
        serial: int = 0xC0110001,
        firmware: tuple[int, int, int] = (1, 0, 0),
        n_coils: int = 3,
        max_current_a: float = 1.5,
        max_pulse_s: float = 0.2,
        rise_tau_s: float = 0.5e-3,
        battery_v: float = 3.90,
        temperature_c: float = 31.0,
        link_path: str | Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        sync_sources: int = 0b11,
        tap: Callable[[bytes], None] | None = None,
    ) -> None:
        self.serial = serial
        self.firmware = firmware
        self.n_coils = n_coils
        self.max_current_ma = round(max_current_a * 1000)
        self.max_pulse_us = round(max_pulse_s * 1e6)
        self.rise_tau_s = rise_tau_s
        self.battery_mv = round(battery_v * 1000)
        self.temperature_cc = round(temperature_c * 100)
        self.sync_sources = sync_sources
        self.tap = tap  # sees every byte the board sends (a recorder's channel of the board's stream)
        self._clock = clock
        self._link = Path(link_path) if link_path else None
        self._master: int | None = None
        self._slave: int | None = None
        self._tty: str | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._timer: asyncio.Task | None = None
        self._out = bytearray()
        self._writing = False
        self.pulses: list[FiredPulse] = []  # fired since start(), in order (at least the last PULSE_HISTORY)
        # the current sample clock's pulses for currents_at: their switch-on times and the running
        # maximum of their scheduled switch-off times (non-decreasing, so both can be bisected)
        self._timeline: list[FiredPulse] = []
        self._t_on_list: list[float] = []
        self._t_off_bound: list[float] = []
        self.frames_sent = 0
        self.commands_seen = 0
        self.retransmissions_answered = 0
        # fault injection
        self._open_coils: set[int] = set()
        self._lost_sync = False
        self._corrupt_next = 0
        self._lose_replies = 0
        self.replies_lost = 0
        self._silent = False
        self._boot(reset_cause=0)

    # ------------------------------------------------------------------ board state (firmware RAM)
    def _boot(self, reset_cause: int) -> None:
        self.state = P.BoardState.IDLE
        self.config: P.Configure | None = None
        self.sync_count = 0
        self.fault_flags = reset_cause
        self._disabled: set[int] = set()
        self._tx_seq = 0
        self._last_cmd_seq: int | None = None
        self._last_reply: P.Message | None = None
        self._decoder = P.FrameDecoder(report_undecodable=True)
        self._boot_t = self._clock()
        self._last_cmd_t = self._boot_t
        self._last_status_t = self._boot_t
        self._armed: P.Arm | None = None
        self._start_count = 0
        self._cycles_done = 0
        self._on: FiredPulse | None = None
        self._once: P.FireOnce | None = None
        self._once_pending = False
        self._missed = 0
        self._last_tick: int | None = None
        self._rate_hz = 120.0

    # ---------------------------------------------------------------------------------- lifecycle
    @property
    def path(self) -> str:
        """The device path a driver opens: the stable link if one was given, else the pty slave."""
        if self._tty is None:
            raise RuntimeError("SimulatedCoilBoard: start() it first")
        return str(self._link) if self._link else self._tty

    async def start(self) -> str:
        self._loop = asyncio.get_running_loop()
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self._tty = os.ttyname(self._slave)
        if self._link:
            with contextlib.suppress(FileNotFoundError):
                self._link.unlink()
            self._link.symlink_to(self._tty)
        self._loop.add_reader(self._master, self._on_readable)
        self._send(self._status())  # as after every reset
        self._timer = asyncio.create_task(self._board_timer(), name="sim-coil-timer")
        return self.path

    async def stop(self) -> None:
        """Power off: coils off, the pty closed."""
        self._coils_off()
        if self._timer:
            self._timer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._timer
        if self._master is not None and self._loop:
            self._loop.remove_reader(self._master)
            if self._writing:
                self._loop.remove_writer(self._master)
            os.close(self._master)
            os.close(self._slave)
            self._master = self._slave = None
        if self._link:
            with contextlib.suppress(FileNotFoundError):
                self._link.unlink()

    async def __aenter__(self) -> SimulatedCoilBoard:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    # ---------------------------------------------------------------------------- fault injection
    def inject_open_coil(self, coil: int, is_open: bool = True) -> None:
        """The coil's wire breaks: no current flows; the board reports OPEN_COIL at its next pulse."""
        (self._open_coils.add if is_open else self._open_coils.discard)(coil)

    def inject_lost_sync(self, lost: bool = True) -> None:
        """The sync wire is cut: ticks are no longer seen (the count stops)."""
        self._lost_sync = lost

    def inject_corrupt_frames(self, n: int = 1) -> None:
        """Corrupt the next n frames the board sends (a byte flipped on the line)."""
        self._corrupt_next += n

    def inject_lost_replies(self, n: int = 1) -> None:
        """The next n replies the board sends (to commands or their retransmissions) are lost on the
        line: the commands were heard and executed, the host sees no answer (and a gap in the seq)."""
        self._lose_replies += n

    def inject_silence(self, silent: bool = True) -> None:
        """The link is dead both ways: nothing received, nothing sent (keep-alive then lapses)."""
        self._silent = silent

    def inject_brown_out(self) -> None:
        """Battery sags below the reset threshold: coils off, the MCU resets (config, count, seq lost)
        and, booting, reports BROWN_OUT from its reset-cause register."""
        if self._on is not None:  # the MCU resets mid-pulse: no PULSE_ENDED
            self._end_pulse(self._on, self._now_t(), report=False)
        self._boot(reset_cause=P.FaultFlags.BROWN_OUT)
        self._send(P.Fault(P.FaultKind.BROWN_OUT, P.NO_COIL, 0, self.battery_mv))
        self._send(self._status())

    def inject_over_temperature(self, temperature_c: float = 85.0) -> None:
        self.temperature_cc = round(temperature_c * 100)
        self._fault(P.FaultKind.OVER_TEMPERATURE, None, self.temperature_cc)
        self._halt()

    def inject_battery_low(self, battery_v: float = 3.3) -> None:
        self.battery_mv = round(battery_v * 1000)
        self._fault(P.FaultKind.BATTERY_LOW, None, self.battery_mv)

    # ------------------------------------------------------------------------------- the physics
    @property
    def rate_hz(self) -> float:
        return self._rate_hz

    def currents_at(self, t_s: np.ndarray) -> np.ndarray:
        """Coil currents (A), shape (len(t_s), 3), at sample-clock times t_s, from the pulses fired.

        Waveform as PulseSchedule.currents_at: on at t_on, I (1 - exp(-dt / tau)); after switch-off
        at t_off the value reached decays as exp(-(t - t_off) / tau)."""
        t = np.asarray(t_s, dtype=float).reshape(-1)
        out = np.zeros((t.size, 3))
        if t.size == 0 or not self.pulses:
            return out
        tau = self.rise_tau_s
        tail_s = 40 * tau if tau > 0 else 0.0
        # only the pulses that can reach [t.min, t.max]: a cost that stays flat over a long run (it
        # grew with every pulse since start: 0.7 ms per sample after a minute, 15 ms after 30)
        lo = bisect.bisect_left(self._t_off_bound, float(t.min()) - tail_s)
        hi = bisect.bisect_right(self._t_on_list, float(t.max()))
        for p in self._timeline[lo:hi]:
            if p.amps == 0 or p.t_off_s + tail_s < t.min():
                continue
            dt_on = t - p.t_on_s
            dur = p.t_off_s - p.t_on_s
            if tau > 0:
                rise = 1.0 - np.exp(-np.clip(dt_on, 0.0, None) / tau)
                tail = (1.0 - math.exp(-dur / tau)) * np.exp(-np.clip(dt_on - dur, 0.0, None) / tau)
            else:
                rise, tail = np.ones_like(t), np.zeros_like(t)
            level = np.where(dt_on < dur, rise, tail)
            out[:, p.coil] += np.where(dt_on >= 0, level, 0.0) * p.amps
        return out

    # ----------------------------------------------------------------------------- the sync clock
    def on_sync_tick(self, n: int) -> None:
        """Sync-out edge of XM sample n, before sample n is produced."""
        self._last_tick = n
        t = n / self._rate_hz
        self._end_due_pulse(t)
        if self._lost_sync:
            self._missed += 1
            if self._missed == SYNC_LOST_EDGES and self.state in (
                P.BoardState.ARMED, P.BoardState.RUNNING, P.BoardState.FIRING_ONCE,
            ):
                self._fault(P.FaultKind.SYNC_LOST, None, self._missed)
                self._halt(t)
            return
        self._missed = 0
        self.sync_count = (self.sync_count + 1) & P.U32_MAX
        self._check_keepalive(t)
        if self.state == P.BoardState.ARMED and self.sync_count == self._start_count:
            self.state = P.BoardState.RUNNING
        if self.state == P.BoardState.RUNNING:
            self._run_schedule(n, t)
        elif self._once_pending and self._once is not None:
            self._once_pending = False
            o = self._once
            self._switch_on(o.coil, P.NO_SLOT, P.NO_CYCLE, n, t, o.current_ma, o.pulse_us)

    def _run_schedule(self, n: int, t: float) -> None:
        cfg = self.config
        assert cfg is not None and self._armed is not None
        rel = (self.sync_count - self._start_count) & P.U32_MAX
        cycle, r = divmod(rel, cfg.period_samples)
        j, within = divmod(r, cfg.slot_samples)
        if within != 0 or j >= cfg.n_pulses:
            return
        if self._armed.n_cycles and cycle >= self._armed.n_cycles:
            return
        coil = cfg.order[j]
        self._switch_on(coil, j, cycle, n, t, cfg.current_ma[coil], cfg.pulse_us)

    def _switch_on(self, coil: int, slot: int, cycle: int, n: int, t: float, ma: int, pulse_us: int) -> None:
        if self._on is not None:  # the previous pulse is still on (gap 0): it ends at this instant
            self._end_pulse(self._on, t)
        flowing = coil not in self._open_coils and coil not in self._disabled
        amps = ma / 1000 if flowing else 0.0
        p = FiredPulse(coil, slot, cycle, self.sync_count, n, t, t + pulse_us * 1e-6, amps)
        self.record_pulse(p)
        self._on = p
        self._send(P.PulseStarted(coil, slot, cycle & P.U32_MAX, self.sync_count))
        if coil in self._open_coils:  # the current sense sees nothing 5 ms after switch-on
            self._fault(P.FaultKind.OPEN_COIL, coil, 0)

    def record_pulse(self, p: FiredPulse) -> None:
        """Add a fired pulse to the history and to the current sample clock's timeline (a pulse that
        switches on earlier than the last one starts a new clock: the XM restarted)."""
        self.pulses.append(p)
        if len(self.pulses) > 2 * PULSE_HISTORY:
            del self.pulses[:-PULSE_HISTORY]
        t = p.t_on_s
        if self._t_on_list and t < self._t_on_list[-1]:  # a new sample clock (the XM restarted)
            self._timeline.clear()
            self._t_on_list.clear()
            self._t_off_bound.clear()
        elif len(self._timeline) > 2 * PULSE_HISTORY:  # long over: no current left in them
            for kept in (self._timeline, self._t_on_list, self._t_off_bound):
                del kept[:-PULSE_HISTORY]
        self._timeline.append(p)
        self._t_on_list.append(t)
        self._t_off_bound.append(max(p.t_off_s, self._t_off_bound[-1]) if self._t_off_bound else p.t_off_s)

    def _end_due_pulse(self, t: float) -> None:
        if self._on is not None and self._on.t_off_s <= t + 1e-12:
            self._end_pulse(self._on, self._on.t_off_s)

    def _end_pulse(self, p: FiredPulse, t_off: float, report: bool = True) -> None:
        p.t_off_s = min(p.t_off_s, t_off)
        p.ended = True
        self._on = None
        if not report:
            return
        on_us = max(0, round((p.t_off_s - p.t_on_s) * 1e6))
        # end_count = start_count + ceil(on_us * rate / 1e6): integer arithmetic in mHz, as the firmware
        rate_mhz = self.config.rate_mhz if self.config else round(self._rate_hz * 1000)
        end_count = (p.start_count + (on_us * rate_mhz + 10**9 - 1) // 10**9) & P.U32_MAX
        tau = self.rise_tau_s
        dur = p.t_off_s - p.t_on_s
        mean_a = p.amps * rise_mean_factor(dur, tau)
        mean_ma = round(mean_a * 1000) if dur > 0 else 0
        cycle = p.cycle & P.U32_MAX
        self._send(P.PulseEnded(p.coil, p.slot, cycle, p.start_count, end_count, on_us, mean_ma))
        if p.slot == P.NO_SLOT:
            self.state = P.BoardState.READY if self.config else P.BoardState.IDLE
            self._once = None
        elif self._armed is not None and self._armed.n_cycles and self.config is not None:
            if p.cycle == self._armed.n_cycles - 1 and p.slot == self.config.n_pulses - 1:
                self._cycles_done = self._armed.n_cycles
                self.state = P.BoardState.READY
                self._armed = None
        if p.slot != P.NO_SLOT and self.config is not None and p.slot == self.config.n_pulses - 1:
            self._cycles_done = max(self._cycles_done, p.cycle + 1)

    def _now_t(self) -> float:
        return (self._last_tick if self._last_tick is not None else 0) / self._rate_hz

    def _coils_off(self, t: float | None = None) -> None:
        if self._on is not None:
            self._end_pulse(self._on, self._now_t() if t is None else t)

    def _halt(self, t: float | None = None) -> None:
        """Coils off and back to READY (or IDLE): STOP, keep-alive lapse, sync lost, over-temperature."""
        self._once_pending = False
        self._coils_off(t)
        self._armed = None
        self.state = P.BoardState.READY if self.config else P.BoardState.IDLE

    def _fault(self, kind: P.FaultKind, coil: int | None, value: int) -> None:
        flag = P.fault_flag(kind, coil)
        if self.fault_flags & flag:
            return  # latched: reported once
        self.fault_flags |= flag
        if kind in (P.FaultKind.OPEN_COIL, P.FaultKind.OVER_CURRENT) and coil is not None:
            self._disabled.add(coil)
        self._send(P.Fault(kind, P.NO_COIL if coil is None else coil, self.sync_count, value))

    def _check_keepalive(self, t: float | None = None) -> None:
        if self.config is None or self.state in (P.BoardState.IDLE, P.BoardState.READY):
            return
        quiet_ms = (self._clock() - self._last_cmd_t) * 1000
        if quiet_ms > self.config.keepalive_ms:
            self._fault(P.FaultKind.KEEPALIVE_TIMEOUT, None, round(quiet_ms))
            self._halt(t)

    async def _board_timer(self) -> None:
        """The firmware's 10 ms housekeeping tick: keep-alive and periodic status on the board's clock."""
        while True:
            await asyncio.sleep(0.01)
            if self._silent:
                self._check_keepalive()
                continue
            self._check_keepalive()
            period_ms = self.config.status_period_ms if self.config else 1000
            now = self._clock()
            if period_ms and (now - self._last_status_t) * 1000 >= period_ms:
                self._last_status_t = now
                self._send(self._status())

    # --------------------------------------------------------------------------------- commands
    def _status(self, ref_seq: int | None = None) -> P.Status:
        cur = [0, 0, 0]
        if self._on is not None and self._on.amps:
            cur[self._on.coil] = round(self._on.amps * 1000)
        return P.Status(
            state=int(self.state),
            sync_source=self.config.sync_source if self.config else 0,
            fault_flags=int(self.fault_flags) & 0xFFFF,
            battery_mv=self.battery_mv,
            temperature_cc=self.temperature_cc,
            current0_ma=cur[0],
            current1_ma=cur[1],
            current2_ma=cur[2],
            sync_count=self.sync_count,
            cycles_done=self._cycles_done & P.U32_MAX,
            uptime_ms=round((self._clock() - self._boot_t) * 1000) & P.U32_MAX,
            ref_seq=ref_seq,
        )

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if self._silent or not data:
            return
        for frame in self._decoder.feed(data):
            self._handle(frame)

    def _handle(self, frame: P.Frame) -> None:
        self.commands_seen += 1
        if frame.seq == self._last_cmd_seq and self._last_reply is not None:
            self._last_cmd_t = self._clock()
            self.retransmissions_answered += 1
            self._send_reply(self._last_reply)  # a retransmission: answer again, do not execute again
            return
        msg = frame.message
        if isinstance(msg, P.Undecodable):
            reason = {"type": P.NakReason.UNKNOWN_TYPE, "length": P.NakReason.BAD_LENGTH}.get(
                msg.kind, P.NakReason.OUT_OF_RANGE
            )
            reply: P.Message = P.Nak(frame.seq, msg.msg_type, reason, msg.offset or 0)
        elif not isinstance(msg, P.COMMANDS):
            reply = P.Nak(frame.seq, msg.TYPE, P.NakReason.UNKNOWN_TYPE)
        else:
            self._last_cmd_t = self._clock()
            reply = self._execute(frame.seq, msg)
        self._last_cmd_seq = frame.seq
        self._last_reply = reply
        self._send_reply(reply)

    def _send_reply(self, reply: P.Message) -> None:
        if self._lose_replies:
            self._lose_replies -= 1
            self.replies_lost += 1
            self._tx_seq = (self._tx_seq + 1) & 0xFFFF  # sent, and lost on the line
            return
        self._send(reply)

    def _nak(self, seq: int, msg: P.Message, reason: P.NakReason, detail: int = 0) -> P.Nak:
        return P.Nak(seq, msg.TYPE, reason, detail)

    def _execute(self, seq: int, msg: P.Message) -> P.Message:
        ack = P.Ack(seq, msg.TYPE)
        st = self.state
        busy = st in (P.BoardState.ARMED, P.BoardState.RUNNING, P.BoardState.FIRING_ONCE)
        if isinstance(msg, P.Hello):
            if msg.protocol_major != P.PROTOCOL_MAJOR:
                return self._nak(seq, msg, P.NakReason.VERSION, P.PROTOCOL_MAJOR)
            return P.Identity(
                seq, P.PROTOCOL_MAJOR, P.PROTOCOL_MINOR, *self.firmware, self.serial, self.n_coils,
                self.max_current_ma, self.max_pulse_us, self.sync_sources,
            )
        if isinstance(msg, (P.KeepAlive,)):
            return ack
        if isinstance(msg, P.GetStatus):
            return self._status(ref_seq=seq)
        if isinstance(msg, P.Stop):
            self._halt()
            return ack
        if isinstance(msg, P.ClearFaults):
            self.fault_flags &= ~msg.mask & 0xFFFF
            for c in range(3):
                if not self.fault_flags & (P.FaultFlags.OPEN_X << c | P.FaultFlags.OVER_CURRENT_X << c):
                    self._disabled.discard(c)
            return ack
        if isinstance(msg, P.Configure):
            if busy:
                return self._nak(seq, msg, P.NakReason.BAD_STATE, st)
            for off, c in zip((16, 18, 20), msg.current_ma, strict=True):
                if c > self.max_current_ma:
                    return self._nak(seq, msg, P.NakReason.OUT_OF_RANGE, off)
            if msg.pulse_us > self.max_pulse_us:
                return self._nak(seq, msg, P.NakReason.OUT_OF_RANGE, 4)
            if msg.pulse_us * msg.rate_mhz > msg.period_samples * 10**9:
                return self._nak(seq, msg, P.NakReason.OUT_OF_RANGE, 4)
            if any(c >= self.n_coils for c in msg.order):
                return self._nak(seq, msg, P.NakReason.OUT_OF_RANGE, 13)
            if not self.sync_sources >> msg.sync_source & 1:
                return self._nak(seq, msg, P.NakReason.SYNC_UNAVAILABLE, msg.sync_source)
            self.config = msg
            self._rate_hz = msg.rate_mhz / 1000
            self.state = P.BoardState.READY
            return ack
        if isinstance(msg, P.Arm):
            if self.config is None:
                return self._nak(seq, msg, P.NakReason.NOT_CONFIGURED)
            if busy:
                return self._nak(seq, msg, P.NakReason.BAD_STATE, st)
            if self.fault_flags & P.FaultFlags.OVER_TEMPERATURE:
                return self._nak(seq, msg, P.NakReason.FAULT_ACTIVE, int(self.fault_flags))
            start = (msg.start_index - msg.ref_index + msg.ref_count) & P.U32_MAX
            ahead = (start - self.sync_count) & P.U32_MAX
            if ahead == 0 or ahead >= 1 << 31:
                return self._nak(seq, msg, P.NakReason.START_IN_PAST)
            self._armed = msg
            self._start_count = start
            self._cycles_done = 0
            self.state = P.BoardState.ARMED
            return ack
        if isinstance(msg, P.FireOnce):
            if busy:
                return self._nak(seq, msg, P.NakReason.BAD_STATE, st)
            if msg.current_ma > self.max_current_ma:
                return self._nak(seq, msg, P.NakReason.OUT_OF_RANGE, 1)
            if msg.pulse_us > self.max_pulse_us:
                return self._nak(seq, msg, P.NakReason.OUT_OF_RANGE, 3)
            if msg.coil >= self.n_coils:
                return self._nak(seq, msg, P.NakReason.OUT_OF_RANGE, 0)
            self._once = msg
            self._once_pending = True
            self.state = P.BoardState.FIRING_ONCE
            return ack
        return self._nak(seq, msg, P.NakReason.UNKNOWN_TYPE)

    # -------------------------------------------------------------------------------------- output
    def _send(self, msg: P.Message) -> None:
        frame = P.encode_frame(msg, self._tx_seq)
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        if self._silent or self._master is None:
            return
        if self._corrupt_next:
            self._corrupt_next -= 1
            mid = len(frame) // 2
            frame = frame[:mid] + bytes([frame[mid] ^ 0x5A or 0x01]) + frame[mid + 1 :]
        self.frames_sent += 1
        if self.tap is not None:
            self.tap(frame)
        self._out += frame
        self._flush()

    def _flush(self) -> None:
        if self._master is None:
            return
        while self._out:
            try:
                n = os.write(self._master, self._out)
            except BlockingIOError:
                break
            except OSError:
                self._out.clear()
                break
            del self._out[:n]
        want = bool(self._out)
        if want != self._writing and self._loop:
            if want:
                self._loop.add_writer(self._master, self._flush)
            else:
                self._loop.remove_writer(self._master)
            self._writing = want
