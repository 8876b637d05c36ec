"""CoilDriver against the simulated board over a real pty; check_alignment on synthetic source-MTx data.

The tests drive the board's sync clock themselves (``on_sync_tick``), faster than real time where only
the sample clock matters and about real time where the board's own clock does (keep-alive).
"""

from __future__ import annotations

import array
import asyncio
import contextlib
import errno
import math
import os
import select
import tty

import numpy as np
import pytest
import usb.backend
import usb.core

from drivers.coil_driver import (
    BoardRefused,
    CoilBoardError,
    CoilDriver,
    ScheduleError,
    check_alignment,
    configure_message,
)
from drivers.samples import CoilFault, CoilFaultKind, PulseEvent, PulseSchedule, ScheduleArmed
from drivers.sim_coil import FiredPulse, SimulatedCoilBoard
from drivers.transport import open_transport
from firmware_protocol import coil as P

N0 = 5000  # the XM index of the first tick; the board's count differs (it counts from its boot)


async def ticks(board: SimulatedCoilBoard, first: int, stop: int, *, batch: int = 6, pause: float = 0.0005):
    """Sync edges first..stop-1; ``pause`` seconds of wall time every ``batch`` edges."""
    for n in range(first, stop):
        board.on_sync_tick(n)
        if (n - first) % batch == batch - 1:
            await asyncio.sleep(pause)


class Rig:
    """Board on a pty, driver on the pty's slave through drivers.transport, events collected."""

    def __init__(self, schedule: PulseSchedule | None = None, **driver_kw) -> None:
        self.schedule = schedule or PulseSchedule()
        self.driver_kw = driver_kw
        self.events: list = []

    async def __aenter__(self) -> Rig:
        self.board = SimulatedCoilBoard()
        path = await self.board.start()
        self.transport = await open_transport(f"pty://{path}")
        self.driver = CoilDriver(self.transport, self.schedule, **self.driver_kw)
        self._collector = asyncio.create_task(self._collect())
        return self

    async def _collect(self) -> None:
        async for ev in self.driver.events():
            self.events.append(ev)

    async def __aexit__(self, *exc) -> None:
        await self.driver.close()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.wait_for(self._collector, 2)
        await self.board.stop()

    async def settle(self, quiet_s: float = 0.15, timeout_s: float = 5.0) -> None:
        """Wait until no event has arrived for ``quiet_s`` (the board's bytes are through the pty and the
        driver): a fixed 50 ms was not enough with the machine's cores busy, where the tty layer's flush
        to the reading side waits for a CPU too."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        seen, since = len(self.events), loop.time()
        while loop.time() - since < quiet_s and loop.time() < deadline:
            await asyncio.sleep(0.025)
            if len(self.events) != seen:
                seen, since = len(self.events), loop.time()

    def of(self, kind):
        return [e for e in self.events if isinstance(e, kind)]


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30))


# ------------------------------------------------------------------------------ the 60 s schedule
def test_sixty_seconds_give_exactly_100_cycles_at_the_implied_indices():
    async def scenario():
        async with Rig() as rig:
            await rig.driver.open()
            quiet = await rig.driver.read_status()  # no edges yet: the count does not move
            sched = rig.schedule
            start = N0 + 120
            ref = (quiet.sync_count + 1, N0)
            armed = await rig.driver.arm(reference=ref, start_index=start, n_cycles=100)
            assert armed == ScheduleArmed(start, sched)
            await ticks(rig.board, N0, start + 60 * 120 + 60)
            await rig.settle()
            status = await rig.driver.read_status()
            return rig, status

    rig, status = run(scenario())
    sched = rig.schedule
    start = N0 + 120
    pulses = rig.of(PulseEvent)
    assert len(pulses) == 300 == 100 * 3
    on = sched.pulse_start
    expected = [
        PulseEvent(coil, c, j, on(start, c, j), on(start, c, j) + 8, 0.060, 1.488)
        for c in range(100)
        for j, coil in enumerate(sched.order)
    ]
    assert pulses == expected
    # the indices are the truth: the board switched each coil on at exactly that tick
    assert [p.start_tick for p in rig.board.pulses] == [e.start_index for e in expected]
    assert status.state == P.BoardState.READY and status.cycles_done == 100
    assert not rig.of(CoilFault)
    assert rig.driver.stats.lost == rig.driver.stats.dropped == 0
    # the physics sees exactly the schedule's waveform (samples and between them)
    t = np.concatenate([np.arange(N0, start + 7300) / 120.0, np.linspace(start / 120, start / 120 + 2, 5001)])
    np.testing.assert_allclose(
        rig.board.currents_at(t), sched.currents_at(start, t, n_cycles=100), rtol=0, atol=1e-9
    )


def test_arm_from_now_index_and_phase_kept_on_rearm():
    async def scenario():
        async with Rig(lead_s=1.0) as rig:  # 120 samples = 80 ms of this ticker for GET_STATUS + ARM
            await rig.driver.open()
            ticker = asyncio.create_task(ticks(rig.board, N0, N0 + 3000, pause=0.004))
            await asyncio.sleep(0.05)
            now = rig.board._last_tick  # what the XM driver would have just delivered
            first = await rig.driver.arm(now_index=now)
            await asyncio.sleep(0.15)
            await rig.driver.stop()
            await asyncio.sleep(0.02)
            second = await rig.driver.arm(now_index=rig.board._last_tick)
            ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await ticker
            return first, second, now

    first, second, now = run(scenario())
    assert first.start_index == now + 120  # the lead, from the board's count taken to be `now`
    assert second.start_index > first.start_index
    assert (second.start_index - first.start_index) % 72 == 0


# ------------------------------------------------------------------------------------- keep-alive
def test_lapsed_keepalive_makes_the_board_stop_firing():
    async def scenario():
        async with Rig(keepalive_s=0.3) as rig:
            await rig.driver.open()
            quiet = await rig.driver.read_status()
            await rig.driver.arm(reference=(quiet.sync_count + 1, N0), start_index=N0 + 10)
            # about real time (6 edges per 40 ms = 150 Hz) so the board's own clock matters
            await ticks(rig.board, N0, N0 + 150, pause=0.04)
            before = len(rig.of(PulseEvent))
            rig.driver.hold_keepalive()  # the driver "dies"
            await ticks(rig.board, N0 + 150, N0 + 300, pause=0.04)
            cut = next(e for e in rig.of(CoilFault) if e.kind == CoilFaultKind.KEEPALIVE_TIMEOUT)
            fired_at_cut = len(rig.board.pulses)
            await ticks(rig.board, N0 + 300, N0 + 450, batch=50)
            await rig.settle()
            return rig, before, cut, fired_at_cut

    rig, before, cut, fired_at_cut = run(scenario())
    assert before >= 6  # it was firing
    assert cut.coil is None and "without a command" in cut.detail
    assert N0 + 150 < cut.index < N0 + 300
    assert len(rig.board.pulses) == fired_at_cut  # nothing fired after the lapse
    assert rig.board.state == P.BoardState.READY
    last_on = max(p.t_on_s for p in rig.board.pulses)
    assert last_on <= cut.index / 120 + 1e-9
    t = np.arange(cut.index + 1, N0 + 450) / 120
    assert np.abs(rig.board.currents_at(t)).max() < 1e-6  # coils off (the 0.5 ms tail is gone)


# ------------------------------------------------------------------------------------------ faults
def test_open_coil_reaches_the_driver_and_the_others_carry_on():
    async def scenario():
        async with Rig() as rig:
            await rig.driver.open()
            quiet = await rig.driver.read_status()
            start = N0 + 5
            rig.board.inject_open_coil(2)
            await rig.driver.arm(reference=(quiet.sync_count + 1, N0), start_index=start)
            await ticks(rig.board, N0, start + 72 * 3)
            await rig.settle()
            failed = set(rig.driver.failed_coils)
            rig.board.inject_open_coil(2, False)  # repaired
            await rig.driver.clear_faults()
            await ticks(rig.board, start + 72 * 3, start + 72 * 4)
            await rig.settle()
            return rig, failed, start

    rig, failed, start = run(scenario())
    faults = rig.of(CoilFault)
    assert len(faults) == 1  # latched: reported once, not every cycle
    f = faults[0]
    assert (f.kind, f.coil, f.index) == (CoilFaultKind.OPEN_COIL, 2, start + 24)
    assert failed == {2} and rig.driver.failed_coils == set()
    pulses = rig.of(PulseEvent)
    assert len(pulses) == 12
    for p in pulses[:9]:
        assert p.current_a == (0.0 if p.coil == 2 else 1.488)
    assert [p.current_a for p in pulses[9:]] == [1.488] * 3
    t = np.arange(start, start + 72 * 3) / 120
    cur = rig.board.currents_at(t)
    assert not cur[:, 2].any() and cur[:, 0].max() > 1.4


def test_brown_out_is_reported_and_rearm_keeps_the_phase():
    async def scenario():
        async with Rig() as rig:
            await rig.driver.open()
            quiet = await rig.driver.read_status()
            first = await rig.driver.arm(reference=(quiet.sync_count + 1, N0), start_index=N0 + 5)
            await ticks(rig.board, N0, N0 + 100)
            rig.board.inject_brown_out()
            await ticks(rig.board, N0 + 100, N0 + 200)
            await rig.settle()
            n_after = len(rig.board.pulses)
            await rig.driver.open()  # the board lost its configuration
            again = await rig.driver.arm(now_index=N0 + 199)
            await ticks(rig.board, N0 + 200, again.start_index + 40)
            await rig.settle()
            return rig, first, again, n_after

    rig, first, again, n_after = run(scenario())
    bo = [f for f in rig.of(CoilFault) if f.kind == CoilFaultKind.BROWN_OUT]
    assert len(bo) == 1 and "re-arm" in bo[0].detail
    assert rig.driver.stats.board_restarts == 1
    assert all(p.start_tick < N0 + 100 for p in rig.board.pulses[:n_after])
    assert (again.start_index - first.start_index) % 72 == 0
    late = [p for p in rig.of(PulseEvent) if p.start_index >= again.start_index]
    assert late and late[0].start_index == again.start_index


def test_lost_sync_stops_firing():
    async def scenario():
        async with Rig() as rig:
            await rig.driver.open()
            quiet = await rig.driver.read_status()
            await rig.driver.arm(reference=(quiet.sync_count + 1, N0), start_index=N0 + 5)
            await ticks(rig.board, N0, N0 + 20)  # mid-pulse of coil Y (on at N0 + 17)
            rig.board.inject_lost_sync()
            await ticks(rig.board, N0 + 20, N0 + 200)
            await rig.settle()
            return rig

    rig = run(scenario())
    [f] = rig.of(CoilFault)
    assert f.kind == CoilFaultKind.SYNC_LOST and "3 sync edges" in f.detail and "sync mode" in f.detail
    assert len(rig.board.pulses) == 2 and rig.board.state == P.BoardState.READY
    # the Y pulse was cut at the third missed edge (N0 + 22)
    y = rig.board.pulses[1]
    assert y.t_off_s == pytest.approx((N0 + 22) / 120)
    assert np.abs(rig.board.currents_at(np.arange(N0 + 23, N0 + 200) / 120)).max() < 1e-6


def test_corrupted_reply_is_retransmitted_not_executed_twice():
    async def scenario():
        async with Rig(reply_timeout_s=0.1, status_period_s=60, keepalive_s=5) as rig:
            await rig.driver.open()
            seen = rig.board.commands_seen
            rig.board.inject_corrupt_frames(1)
            status = await rig.driver.read_status()
            return rig, status, rig.board.commands_seen - seen

    rig, status, seen = run(scenario())
    s = rig.driver.stats
    assert status.state == P.BoardState.READY
    assert s.retransmits == 1 and s.dropped == 1 and s.lost == 1
    assert seen == 2 and rig.board.retransmissions_answered == 1  # the same GET_STATUS, answered twice


def test_board_that_stops_answering():
    async def scenario():
        async with Rig(reply_timeout_s=0.05, retries=1, keepalive_s=0.3) as rig:
            await rig.driver.open()
            rig.board.inject_silence()
            with pytest.raises(CoilBoardError, match="no reply to GetStatus after 2 tries"):
                await rig.driver.read_status()
            await asyncio.sleep(0.3)
            return rig

    rig = run(scenario())
    [f] = rig.of(CoilFault)
    assert f.kind == CoilFaultKind.KEEPALIVE_TIMEOUT and "does not answer" in f.detail


def test_stop_on_cancellation_switches_the_coils_off():
    async def scenario():
        board = SimulatedCoilBoard()
        path = await board.start()
        armed = asyncio.Event()

        async def daemon():
            async with CoilDriver(await open_transport(f"pty://{path}"), PulseSchedule()) as drv:
                quiet = await drv.read_status()
                await drv.arm(reference=(quiet.sync_count + 1, N0), start_index=N0 + 5)
                armed.set()
                await asyncio.sleep(3600)

        task = asyncio.create_task(daemon())
        await armed.wait()
        await ticks(board, N0, N0 + 10)  # coil X on since N0 + 5
        assert board._on is not None and board._on.coil == 0
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        state = board.state
        await board.stop()
        return board, state

    board, state = run(scenario())
    assert state == P.BoardState.READY
    x = board.pulses[0]
    assert x.t_off_s == pytest.approx((N0 + 9) / 120)  # cut at once, not after its 60 ms
    assert np.abs(board.currents_at(np.arange(N0 + 10, N0 + 100) / 120)).max() < 1e-6


def test_fire_once():
    async def scenario():
        async with Rig() as rig:
            await rig.driver.open()
            quiet = await rig.driver.read_status()
            await rig.driver.fire_once(1, current_a=0.5, pulse_s=0.02)
            # no ARM: the driver has no alignment yet, so it gives the pulse no index; arm a reference
            rig.driver._ref = (quiet.sync_count + 1, N0)
            await ticks(rig.board, N0, N0 + 10)
            await rig.settle()
            return rig

    rig = run(scenario())
    [p] = rig.of(PulseEvent)
    assert (p.coil, p.cycle, p.slot, p.start_index, p.end_index) == (1, -1, -1, N0, N0 + 3)
    assert p.duration_s == 0.02 and 0.45 < p.current_a < 0.5


# -------------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "schedule, message",
    [
        (PulseSchedule(pulse_s=0.7), "pulse of 700 ms is not shorter than the cycle of 600 ms"),
        (PulseSchedule(period_s=0.605), "cycle period of 605 ms is not a whole number of samples at 120 Hz"),
        (PulseSchedule(gap_s=0.045), "pulse \\+ gap of 105 ms is not a whole number of samples"),
        (PulseSchedule(pulse_s=0.2, gap_s=0.0, period_s=0.5), "3 pulses of 24 samples do not fit in a cycle"),
        (PulseSchedule(current_a=(1.5, -1.0, 1.5)), "current of coil Y = -1 A is outside 0..20 A"),
        (PulseSchedule(order=(0, 3)), "order \\(0, 3\\) must name coils 0, 1, 2"),
    ],
)
def test_schedule_errors_before_any_byte(schedule, message):
    with pytest.raises(ScheduleError, match=message):
        configure_message(schedule, keepalive_s=1, status_period_s=1, sync_source=P.SyncSource.XM_SYNC)


@pytest.mark.parametrize(
    "schedule, message",
    [
        (PulseSchedule(current_a=(1.5, 2.0, 1.5)), "coil Y = 2 A exceeds the board's maximum 1.5 A"),
        (PulseSchedule(pulse_s=0.25, gap_s=0.05, period_s=1.2), "250 ms exceeds the board's maximum 200"),
    ],
)
def test_schedule_errors_against_the_board(schedule, message):
    async def scenario():
        async with Rig(schedule) as rig:
            with pytest.raises(ScheduleError, match=message):
                await rig.driver.open()
            return rig

    rig = run(scenario())
    assert rig.board.state == P.BoardState.IDLE and rig.board.config is None  # never configured


def test_board_refuses_what_it_cannot_do():
    async def scenario():
        async with Rig() as rig:
            await rig.driver.open()
            bad = P.Configure(current1_ma=1800)  # above the board's 1.5 A: the board checks too
            with pytest.raises(CoilBoardError, match=r"refused Configure: a field out of range \(detail 18"):
                await rig.driver._command(bad)
            with pytest.raises(CoilBoardError, match="refused Arm: start sample already passed"):
                await rig.driver.arm(reference=(0, N0), start_index=N0 - 5)  # 5 edges before count 0
            return rig

    run(scenario())


def test_an_arm_whose_start_passed_on_a_busy_host_is_tried_again_with_a_longer_lead():
    """The host stalls between reading the board's count and the board reading ARM (the XM ticks on
    meanwhile): a stall of 40 samples, past the 0.25 s = 30 samples of lead, is refused once and the
    driver arms again from a fresh count with twice the lead; stalls longer than every lead end in
    the board's refusal, with its reason."""

    async def scenario():
        async with Rig() as rig:
            await rig.driver.open()
            read_status = rig.driver.read_status
            stalls: list[int] = [40]
            edge = [N0]

            async def stalled_read_status():
                st = await read_status()
                for _ in range(stalls.pop(0) if stalls else 0):
                    rig.board.on_sync_tick(edge[0])
                    edge[0] += 1
                return st

            rig.driver.read_status = stalled_read_status
            armed = await rig.driver.arm(reference=(rig.board.sync_count + 1, N0))
            first = (armed, edge[0] - 1, rig.driver.stats.arm_retries)
            await rig.driver.stop()
            stalls.extend([500, 500, 500])
            with pytest.raises(BoardRefused, match="start sample already passed") as refused:
                await rig.driver.arm(now_index=edge[0] - 1)
            return first, refused.value, rig.driver.stats.arm_retries, stalls

    (armed, last_edge, retries), refused, retries_after, stalls_left = run(scenario())
    assert retries == 1
    assert armed.start_index >= last_edge + 60  # the second try's lead: 2 x 0.25 s at 120 Hz
    assert refused.reason == P.NakReason.START_IN_PAST and retries_after == 1 + 2 and stalls_left == []


# ------------------------------------------------------------------------------------- alignment
def _source_mag(board: SimulatedCoilBoard, n: np.ndarray, gain: float, *, seed: int, clip: float = 1.53,
                tau_s: float = 0.016, noise: float = 0.004) -> np.ndarray:
    """The source MTx's magnetometer (earth units): the slowly turning earth field plus the coils'
    field (gain earth-units per ampere, fixed directions: the MTx is rigid on the coils), through the
    sensor's first-order low-pass (exact discretisation on a 16x finer grid), noise, saturation."""
    rng = np.random.default_rng(seed)
    sub = 16
    t = (n[0] + np.arange((n[-1] - n[0]) * sub + 1) / sub) / 120.0
    yaw = 0.3 * t
    earth = np.stack([0.39 * np.cos(yaw), -0.39 * np.sin(yaw), -0.92 * np.ones_like(t)], axis=1)
    axes, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    field = earth + gain * board.currents_at(t) @ axes.T
    a = 1 - np.exp(-(1 / (120 * sub)) / tau_s)
    y = np.empty_like(field)
    y[0] = field[0]
    for i in range(1, len(t)):
        y[i] = y[i - 1] + a * (field[i] - y[i - 1])
    out = y[(n - n[0]) * sub] + rng.normal(scale=noise, size=(n.size, 3))
    return np.clip(out, -clip, clip)


async def _fire_misaligned(error: int, cycles: int = 20):
    """Arm with the reference deliberately wrong by ``error`` samples; return the rig and the arm."""
    async with Rig() as rig:
        await rig.driver.open()
        quiet = await rig.driver.read_status()
        armed = await rig.driver.arm(reference=(quiet.sync_count + 1, N0 + error), start_index=N0 + 60)
        await ticks(rig.board, N0, N0 + 60 + 72 * cycles, batch=24)
        await rig.settle()
        yield rig, armed
        await ticks(rig.board, N0 + 60 + 72 * cycles, N0 + 60 + 72 * (cycles + 3), batch=24)
        await rig.settle()


@pytest.mark.parametrize("gain, error", [(25.0, 3), (25.0, -4), (0.6, 2), (0.05, 2), (25.0, 0)])
def test_alignment_check_detects_and_corrects_a_wrong_offset(gain, error):
    async def scenario():
        gen = _fire_misaligned(error)
        rig, armed = await gen.__anext__()
        n = np.arange(N0, N0 + 60 + 72 * 20)
        # off the loop, as the service runs the check: 1-3 s of computing on it lapsed the board's 1 s
        # keep-alive (the driver's keep-alive task could not run) and the last cycles never fired
        mag = await asyncio.to_thread(_source_mag, rig.board, n, gain, seed=error + 10)
        keep = np.random.default_rng(1).random(n.size) > 0.03  # a few samples lost on the bus
        result = await asyncio.to_thread(check_alignment, n[keep], mag[keep], rig.schedule, armed.start_index)
        applied = rig.driver.apply_alignment(result)
        mark = len(rig.events)
        with contextlib.suppress(StopAsyncIteration):
            await gen.__anext__()
        return rig, armed, result, applied, rig.events[mark:], mag

    rig, armed, result, applied, later, mag = run(scenario())
    if gain > 5:
        assert (np.abs(mag) >= 1.53).any()  # the source MTx clips
    # the board really fired `error` samples before the reported index: the check finds -error
    assert result.offset_samples == -error
    assert result.confident and result.margin_sigma > 6 and applied
    assert rig.board.pulses[0].start_tick == armed.start_index - error
    corrected = [e for e in later if isinstance(e, ScheduleArmed)]
    if error:
        assert corrected == [ScheduleArmed(armed.start_index - error, rig.schedule)]
    truth = {(p.cycle, p.slot): p.start_tick for p in rig.board.pulses}
    tail = [e for e in later if isinstance(e, PulseEvent)]
    assert len(tail) >= 6
    assert all(e.start_index == truth[(e.cycle, e.slot)] for e in tail)


def test_alignment_check_reports_ambiguity_and_bad_input():
    # three evenly spaced pulses, no long quiet part: a shift by one slot looks the same
    even = PulseSchedule(pulse_s=0.03, gap_s=0.07, period_s=0.3)
    n = np.arange(0, 36 * 30)
    board = SimulatedCoilBoard()
    start = 20
    for c in range(30):
        for j in range(3):
            s = start + 36 * c + 12 * j
            board.record_pulse(FiredPulse(j, j, c, s, s, s / 120, s / 120 + 0.03, 1.5))
    mag = _source_mag(board, n, 25.0, seed=3)
    res = check_alignment(n, mag, even, start)
    assert res.offset_samples in (0, 12, -12) and not res.confident
    with pytest.raises(ValueError, match="fill less than half"):
        check_alignment(n, mag, PulseSchedule(pulse_s=0.06, gap_s=0.04, period_s=0.3), start)
    with pytest.raises(ValueError, match=r"mag_norm has shape \(5, 2\)"):
        check_alignment(np.arange(5), np.zeros((5, 2)), even, 0)
    with pytest.raises(ValueError, match="strictly increasing"):
        check_alignment(np.array([3, 2, 1, 4]), np.zeros((4, 3)), even, 0)
    with pytest.raises(ValueError, match="no scheduled pulse start"):
        check_alignment(np.arange(100), np.zeros((100, 3)), PulseSchedule(), 10_000, max_offset=5)


# ------------------------------------------------------------------------------------------- USB
class _Desc:
    def __init__(self, **kw):
        self.__dict__.update(kw)


class PtyUsbBackend(usb.backend.IBackend):
    """A pyusb backend with one coil board whose bulk endpoints are a pty (the simulated board).

    Real bytes through pyusb's core and our transport; only libusb and the wire are replaced.
    ``deny`` makes opening fail as it does without the udev rule (EACCES)."""

    def __init__(self, tty_path: str | None, serial: str = "C0110001", deny: bool = False) -> None:
        self.tty_path, self.serial, self.deny = tty_path, serial, deny
        self.fd = None

    def enumerate_devices(self):
        yield "board"

    def get_device_descriptor(self, dev):
        return _Desc(
            bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
            bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=0x1209, idProduct=0xC011, bcdDevice=0x0100,
            iManufacturer=0,
            iProduct=0, iSerialNumber=3, bNumConfigurations=1, address=7, bus=1, port_number=2,
            port_numbers=(2,), speed=2,
        )

    def get_configuration_descriptor(self, dev, config):
        return _Desc(bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1, bConfigurationValue=1,
                     iConfiguration=0, bmAttributes=0x80, bMaxPower=50, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        return _Desc(bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0, bNumEndpoints=2,
                     bInterfaceClass=0xFF, bInterfaceSubClass=0, bInterfaceProtocol=0, iInterface=0,
                     extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        return _Desc(bLength=7, bDescriptorType=5, bEndpointAddress=(0x81, 0x01)[ep], bmAttributes=2,
                     wMaxPacketSize=64, bInterval=0, bRefresh=0, bSynchAddress=0, extra_descriptors=[])

    def open_device(self, dev):
        if self.deny:
            raise usb.core.USBError("Access denied (insufficient permissions)", -3, errno.EACCES)
        if self.tty_path is not None:  # None: descriptors only
            self.fd = os.open(self.tty_path, os.O_RDWR | os.O_NOCTTY)
            tty.setraw(self.fd)
        return "handle"

    def close_device(self, handle):
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    def get_configuration(self, handle):
        return 1

    def set_configuration(self, handle, value):
        pass

    def claim_interface(self, handle, intf):
        pass

    def release_interface(self, handle, intf):
        pass

    def is_kernel_driver_active(self, handle, intf):
        return False

    def ctrl_transfer(self, handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        assert bRequest == 6 and wValue >> 8 == 3  # GET_DESCRIPTOR(STRING) only
        if wValue & 0xFF == 0:
            blob = bytes([4, 3, 0x09, 0x04])  # LANGID en-US
        else:
            text = self.serial.encode("utf-16-le")
            blob = bytes([2 + len(text), 3]) + text
        n = min(len(data), len(blob))
        data[:n] = array.array("B", blob[:n])
        return n

    def bulk_write(self, handle, ep, intf, data, timeout):
        return os.write(self.fd, bytes(data))

    def bulk_read(self, handle, ep, intf, buff, timeout):
        ready, _, _ = select.select([self.fd], [], [], timeout / 1000)
        if not ready:
            raise usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
        data = os.read(self.fd, len(buff))
        buff[: len(data)] = array.array("B", data)
        return len(data)


def test_usb_url_parsing():
    from drivers.usb_transport import parse_usb_url

    assert parse_usb_url("usb://1209:C011?serial=C0110001") == (0x1209, 0xC011, "C0110001", None)
    assert parse_usb_url("usb://1209:c011?interface=2") == (0x1209, 0xC011, None, 2)
    assert parse_usb_url("usb://") == (0x1209, 0xC011, None, None)
    from drivers.transport import TransportError

    for bad, why in [
        ("usb://12:C011", "4 hex digits"),
        ("usb://1209:C011?baud=9600", "unknown option 'baud'"),
        ("usb://1209:C011?interface=x", "not a number"),
    ]:
        with pytest.raises(TransportError, match=why):
            parse_usb_url(bad)


def test_usb_scheme_is_registered_and_errors_are_clear():
    import drivers.usb_transport as U
    from drivers.transport import TransportError, registered_schemes

    assert "usb" in registered_schemes()

    async def absent():
        with pytest.raises(TransportError, match=r"no USB device 1209:C011 with serial 0BADBEEF found"):
            await U.open_usb("usb://1209:C011?serial=0BADBEEF", backend=PtyUsbBackend(None))
        with pytest.raises(TransportError, match=r"no USB device 1209:C0FF found: is the coil board plugged"):
            await U.open_usb("usb://1209:C0FF", backend=PtyUsbBackend(None))

    async def denied():
        with pytest.raises(TransportError, match=r"permission denied .*systemd/99-wearable-tracker.rules"):
            await U.open_usb("usb://1209:C011", backend=PtyUsbBackend(None, deny=True))

    run(absent())
    run(denied())


def test_usb_without_libusb_names_the_fix():
    import usb.backend.libusb1

    if usb.backend.libusb1.get_backend() is not None:
        pytest.skip("libusb is installed here")
    from drivers.transport import TransportError, open_transport

    async def scenario():
        with pytest.raises(TransportError, match="no libusb backend for pyusb: install libusb"):
            await open_transport("usb://1209:C011")

    run(scenario())


def test_driver_over_usb_bulk_endpoints():
    """The whole stack over pyusb: the 100-cycle schedule shortened to 5 cycles."""
    import drivers.usb_transport as U

    async def scenario():
        board = SimulatedCoilBoard()
        path = await board.start()
        transport = await U.open_usb("usb://1209:C011?serial=C0110001", backend=PtyUsbBackend(path))
        events = []
        async with CoilDriver(transport, PulseSchedule()) as drv:
            info = await drv.open()
            quiet = await drv.read_status()
            await drv.arm(reference=(quiet.sync_count + 1, N0), start_index=N0 + 10, n_cycles=5)

            async def collect():
                async for ev in drv.events():
                    events.append(ev)

            task = asyncio.create_task(collect())
            await ticks(board, N0, N0 + 10 + 72 * 5 + 20, pause=0.002)
            await asyncio.sleep(0.1)
        await asyncio.wait_for(task, 2)
        await board.stop()
        return info, events

    info, events = run(scenario())
    pulses = [e for e in events if isinstance(e, PulseEvent)]
    assert info.serial == 0xC0110001 and len(pulses) == 15
    assert [p.start_index for p in pulses] == [N0 + 10 + 72 * c + 12 * j for c in range(5) for j in range(3)]


def test_the_boards_currents_come_from_the_pulses_that_reach_the_asked_times():
    """SimulatedCoilBoard.currents_at looks only at the pulses that can reach the times asked (its
    cost grew with every pulse since start: the embedded default's daemon fell behind and locked up
    after some minutes), the same currents as a sum over every pulse; a pulse that switches on before
    the last one (the XM restarted its sample clock) starts a new timeline, whose currents are its
    own pulses' alone."""
    def every_pulse(pulses, t, tau):
        out = np.zeros((t.size, 3))
        for p in pulses:
            dt_on, dur = t - p.t_on_s, p.t_off_s - p.t_on_s
            rise = 1.0 - np.exp(-np.clip(dt_on, 0.0, None) / tau)
            tail = (1.0 - math.exp(-dur / tau)) * np.exp(-np.clip(dt_on - dur, 0.0, None) / tau)
            out[:, p.coil] += np.where(dt_on >= 0, np.where(dt_on < dur, rise, tail), 0.0) * p.amps
        return out

    board = SimulatedCoilBoard()
    first = [FiredPulse(j, j, c, 0, 0, 0.6 * c + 0.1 * j, 0.6 * c + 0.1 * j + 0.06, 1.5)
             for c in range(400) for j in range(3)]
    for p in first:
        board.record_pulse(p)
    t = np.linspace(0.0, 240.0, 9001)
    assert np.allclose(board.currents_at(t), every_pulse(first, t, board.rise_tau_s), atol=1e-12)
    late = np.array([200.03, 200.13, 200.25, 239.95])
    assert np.allclose(board.currents_at(late), every_pulse(first, late, board.rise_tau_s), atol=1e-12)
    second = [FiredPulse(j, j, c, 0, 0, 0.6 * c + 0.1 * j + 0.05, 0.6 * c + 0.1 * j + 0.11, 1.0)
              for c in range(5) for j in range(3)]
    for p in second:
        board.record_pulse(p)
    t2 = np.linspace(0.0, 3.0, 361)
    assert np.allclose(board.currents_at(t2), every_pulse(second, t2, board.rise_tau_s), atol=1e-12)


async def _until(cond, timeout_s: float = 5.0) -> None:
    """Wait for ``cond()`` (a bound for a failure, not a measurement)."""
    async with asyncio.timeout(timeout_s):
        while not cond():
            await asyncio.sleep(0.005)


def test_a_lost_reply_with_a_short_keepalive_does_not_stop_the_board():
    """keepalive_s = 0.2 s: a keep-alive goes out every 67 ms, but a try waited the protocol's 0.3 s for
    its reply before retransmitting, so one lost reply (to a keep-alive, or to any command while the
    keep-alive loop waited for it) left the board 0.3 s without a command and it stopped firing. A try
    now waits at most a keep-alive period: the retransmission comes in time."""

    async def scenario():
        async with Rig(keepalive_s=0.2) as rig:
            drv, board = rig.driver, rig.board
            await drv.open()
            quiet = await drv.read_status()
            await drv.arm(reference=(quiet.sync_count + 1, N0), start_index=N0 + 100_000)  # stays ARMED
            seen = board.commands_seen
            await _until(lambda: board.commands_seen >= seen + 3)  # keep-alives flow
            board.inject_lost_replies(1)  # the next keep-alive's ack
            await _until(lambda: board.retransmissions_answered >= 1)
            seen = board.commands_seen
            await _until(lambda: board.commands_seen >= seen + 5)  # 5 keep-alives later
            state_after_keepalive = board.state
            board.inject_lost_replies(1)
            status = await drv.read_status()  # a lost reply while the keep-alives wait for the lock
            seen = board.commands_seen
            await _until(lambda: board.commands_seen >= seen + 5)
            return rig, state_after_keepalive, status, board.state, board.replies_lost

    rig, after_keepalive, status, state, lost = run(scenario())
    assert lost == 2 and rig.driver.stats.retransmits >= 2
    assert after_keepalive == P.BoardState.ARMED and status.state == P.BoardState.ARMED
    assert state == P.BoardState.ARMED
    assert not rig.board.fault_flags & P.FaultFlags.KEEPALIVE_TIMEOUT
    assert not rig.of(CoilFault)
