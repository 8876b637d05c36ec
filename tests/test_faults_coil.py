"""Faults of the coil source, injected into the simulated coil board on a pty (and its physics),
against the in-process daemon: an open coil (reported by the board), a coil whose pulses vanish
without a report, and a board that stops answering."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from faults_support import Timed, sim_config, started, stop, stopped_anyway, wait_for

from drivers.recording import RecordingReader
from firmware_protocol import coil as P
from tracker.pose import PoseFlags
from tracker.service import Service


def _poses_after(out: Timed, t0: float, segment: str = "upper_arm") -> list:
    return [p for p, t in zip(out.poses, out.times, strict=True) if t > t0 and p.segment == segment]


def _sane(poses) -> bool:
    pos = np.array([p.position_m for p in poses])
    return bool(np.isfinite(pos).all() and (np.linalg.norm(pos, axis=1) < 1.5).all())


def test_open_coil_fault_is_in_the_status_and_tracking_carries_on_and_a_mended_coil_comes_back(
        tmp_path, monkeypatch):
    """Coil Y's wire breaks: the fault is in the status while it lasts (its event is shown 1 s here),
    the fixes go on without Y, and the daemon re-tests the coil (CLEAR_FAULTS of its OPEN flag, every
    1 s here, 30 s by default): still open, it latches and reports again; mended (a connector
    re-seated), it fires again and the pipeline takes it back, without a restart (until 2026-12-24 an
    open coil stayed out until the daemon restarted)."""
    import tracker.service as service_module

    monkeypatch.setattr(service_module, "FAULT_SHOWN_S", 1.0)
    monkeypatch.setattr(service_module, "OPEN_COIL_RETEST_S", 1.0)
    out = Timed()
    svc = Service(sim_config(tmp_path), on_pose=out)

    async def main():
        task = await started(svc)
        try:
            await wait_for(lambda: len(out.poses) > 360, 10, "3 s of poses")
            board = svc.rig.board
            board.inject_open_coil(1)  # coil Y's wire breaks
            t0 = time.monotonic()
            await asyncio.sleep(0.5)
            st_event = svc.status()
            await asyncio.sleep(2.5)
            st = svc.status()
            failed_while_open = set(svc.pipeline.failed_coils)
            board.inject_open_coil(1, is_open=False)  # mended
            await wait_for(lambda: 1 not in svc.pipeline.failed_coils, 10, "coil Y taken back")
            accepted = svc.status().counters["updates_accepted"]
            await wait_for(lambda: svc.status().counters["updates_accepted"] > accepted + 2, 10, "fixes")
            st_back = svc.status()
        finally:
            await stopped_anyway(svc, task)
        return task.result(), st_event, st, st_back, failed_while_open, t0

    rc, st_event, st, st_back, failed_while_open, t0 = asyncio.run(main())
    assert rc == 0
    assert any("open_coil" in f for f in st_event.faults), st_event.faults
    assert any(f.startswith("coil Y: open (the board reported it); tracking on the other coils")
               for f in st.faults), st.faults
    # re-tested while open: it latched and reported again (the board reports a latched fault once)
    assert st.counters["coil_faults"] >= 2 and st.counters["pipeline_errors"] == 0
    assert failed_while_open == {1}  # the fixes went on without coil Y
    after = _poses_after(out, t0)
    assert len(after) > 300 and _sane(after)  # ~120 Hz on, no divergence
    assert not [f for f in st_back.faults if f.startswith("coil Y")], st_back.faults
    fired = [p for p in svc.rig.board.pulses if p.coil == 1 and p.t_on_s > 0]
    assert fired[-1].amps > 0  # firing again


@pytest.fixture(scope="module")
def vanished_pulses(tmp_path_factory):
    """The board believes it fires coil Z, but no field comes (a short, not an open circuit)."""
    out = Timed()
    svc = Service(sim_config(tmp_path_factory.mktemp("vanish")), on_pose=out)

    async def main():
        task = await started(svc)
        await wait_for(lambda: len(out.poses) > 360, 10, "3 s of poses")
        src = svc.rig.source
        real = src._currents_at

        def no_z(t_s):
            i = np.array(real(t_s), dtype=float, copy=True)
            i[..., 2] = 0.0
            return i

        src._currents_at = no_z  # the next repetitions of the scenario
        if src._sim is not None:
            src._sim.currents_at = no_z  # the current one
        base = svc.status().counters
        t0 = time.monotonic()
        await asyncio.sleep(3.0)
        st = svc.status()
        return await stop(svc, task), base, st, t0

    rc, base, st, t0 = asyncio.run(main())
    return out, rc, base, st, t0


def test_a_coil_whose_pulses_vanish_unreported_carries_on(vanished_pulses):
    out, rc, _, st, t0 = vanished_pulses
    assert rc == 0
    after = _poses_after(out, t0)
    assert len(after) > 300 and _sane(after)
    assert st.counters["pipeline_errors"] == 0


def test_a_coil_whose_pulses_vanish_unreported_is_detected(vanished_pulses):
    out, _, base, st, t0 = vanished_pulses
    assert any("coil silent: coil Z" in f for f in st.faults), st.faults
    # the fixes go on with coils X and Y: accepted updates, no run of failures
    c = st.counters
    assert c["updates_accepted"] - base["updates_accepted"] >= 3, (base, c)
    assert c["fixes_failed"] - base["fixes_failed"] <= 1, (base, c)


@pytest.fixture(scope="module")
def silent_board(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("silent")
    out = Timed()
    rec = tmp / "silent.mcap"
    svc = Service(sim_config(tmp), on_pose=out, record_path=rec)

    async def main():
        task = await started(svc)
        await wait_for(lambda: len(out.poses) > 360, 10, "3 s of poses")
        board = svc.rig.board
        n_pulses = len(board.pulses)
        board.inject_silence(True)
        t0 = time.monotonic()
        await asyncio.sleep(3.5)
        st = svc.status()
        fired_late = [p for p in board.pulses[n_pulses:] if p.t_on_s > t0 + 1.2]
        on = board._on
        return await stop(svc, task), st, t0, fired_late, on

    rc, st, t0, fired_late, on = asyncio.run(main())
    return out, rec, rc, st, t0, fired_late, on


def test_a_board_that_stops_answering_goes_off_by_itself_and_tracking_goes_on_inertially(silent_board):
    out, _, rc, st, t0, fired_late, on = silent_board
    assert rc == 0
    # the board's keep-alive timeout (1 s) switched the coils off: nothing fired after it
    assert not fired_late and on is None
    assert any(f.startswith("coil") and "does not answer" in f for f in st.faults), st.faults
    after = _poses_after(out, t0)
    assert len(after) > 350  # tracking went on
    late = _poses_after(out, t0 + 2.0)
    assert late and all(p.flags & PoseFlags.PREDICTION_ONLY for p in late)  # and says it is inertial
    assert all(np.isfinite(p.position_m).all() for p in after)


def test_a_board_that_stops_answering_is_commanded_off_and_not_armed_in_the_status(silent_board):
    _, rec, _, st, t0, _, _ = silent_board
    assert st.devices["coil"] != "armed" and st.state == "degraded", (st.state, st.devices)
    r = RecordingReader(rec)
    dec = P.FrameDecoder()
    t0_ns, t_end = int(t0 * 1e9), int((t0 + 3.0) * 1e9)  # before the test's own stop
    stops = [t for _, t, d in r.messages("coil_host") for f in dec.feed(d) if isinstance(f.message, P.Stop)]
    assert any(t0_ns < t < t_end for t in stops)


def test_a_board_that_resets_or_stopped_itself_is_started_again_and_fires_again(tmp_path):
    """COIL_PROTOCOL.md section 7: a board that reset (a brown-out) or that stopped itself because its
    keep-alive lapsed while the link was down is configured and armed again, and the pulses come
    back; until 2026-12-24 the session went on with a board that fired nothing until the XM restarted."""
    out = Timed()
    svc = Service(sim_config(tmp_path), on_pose=out)

    def fired_since(t0: float) -> int:
        return sum(1 for p in svc.rig.board.pulses if p.t_on_s > t0 and p.amps > 0)

    async def main():
        task = await started(svc)
        await wait_for(lambda: len(out.poses) > 240, 10, "2 s of poses")
        board = svc.rig.board
        t_bo = board.pulses[-1].t_on_s
        board.inject_brown_out()
        await wait_for(lambda: fired_since(t_bo) >= 3, 10, "pulses again after the brown-out")
        reconnects = svc.devices["coil"].reconnects
        board.inject_silence(True)  # the link down for longer than the board's keep-alive (1 s)
        await asyncio.sleep(1.8)
        t_quiet = board.pulses[-1].t_on_s
        board.inject_silence(False)
        await wait_for(lambda: fired_since(t_quiet) >= 3, 10, "pulses again after the keep-alive lapsed")
        st = svc.status()
        return await stop(svc, task), reconnects, st

    rc, reconnects, st = asyncio.run(main())
    assert rc == 0 and reconnects >= 1 and st.counters["coil_reconnects"] > reconnects
    assert st.devices["coil"] == "armed", st.devices


def test_a_stop_while_a_dead_board_is_greeted_ends_the_daemon_cleanly(tmp_path, monkeypatch):
    """SIGTERM while the coil task still waits for a silent board's HELLO reply (its retries): the
    daemon stops with status 0, nothing armed, no task left behind (a wait that swallowed the
    cancellation kept the coil task alive past the stop before 187f823)."""
    from drivers.sim_coil import SimulatedCoilBoard

    init = SimulatedCoilBoard.__init__

    def silent_init(self, *a, **k):
        init(self, *a, **k)
        self.inject_silence()

    monkeypatch.setattr(SimulatedCoilBoard, "__init__", silent_init)
    svc = Service(sim_config(tmp_path))

    async def main():
        task = asyncio.get_running_loop().create_task(svc.run())
        try:
            await wait_for(lambda: svc.devices["coil"].state == "configuring", 15, "the HELLO sent")
            await asyncio.sleep(0.3)
            svc.request_stop("test")
            rc = await asyncio.wait_for(asyncio.shield(task), 10.0)
        finally:
            await stopped_anyway(svc, task)
        left = [t.get_name() for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        return rc, left

    rc, left = asyncio.run(main())
    assert rc == 0 and left == [], left
    assert svc.devices["coil"].state == "stopped" and svc.rig.board.state != P.BoardState.ARMED
