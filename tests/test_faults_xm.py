"""Faults of the Xbus Master and its stream, injected into the simulated XM on a pty, against the
in-process daemon (tracker.service.Service with the real drivers, decoder, pipeline and zenoh):
the link unplugged and back (20 times, no leak), damaged bytes at 1 %, dropped / duplicated samples
and a counter wrap, an MTx falling off the bus. And the pipeline itself across gaps."""

from __future__ import annotations

import asyncio
import gc
import math
import random
import sys
import time

import numpy as np
import pytest
from faults_support import (
    NotifySink,
    Timed,
    open_fds,
    port_driver_that,
    rss_mb,
    sim_config,
    started,
    stop,
    stopped_anyway,
    wait_for,
)

from drivers.samples import BusSample
from tracker.pose import PoseFlags
from tracker.service import Service


# ---------------------------------------------------------------------------------------------------
# the link goes and comes back
# ---------------------------------------------------------------------------------------------------
def test_xm_link_lost_and_back_publishes_again_within_3_s_and_shows_the_gap(tmp_path):
    out = Timed()
    svc = Service(sim_config(tmp_path), on_pose=out)

    async def main():
        task = await started(svc)
        await wait_for(lambda: len(out.poses) >= 150, 10, "150 poses")
        last = out.poses[-1].index
        svc.rig.xm.disconnect(reconnect_after_s=0.5)
        t_back = time.monotonic() + 0.5
        await wait_for(lambda: svc.devices["xm"].state != "streaming", 3, "the XM lost")
        during = svc.status()
        t_first = await wait_for(lambda: out.poses[-1].index > last + 5, 10, "poses again")
        n_before = next(i for i, p in enumerate(out.poses) if p.index > last + 1)
        await asyncio.sleep(1.2)  # a status period
        after = svc.status()
        return await stop(svc, task), during, after, t_back, t_first, n_before

    rc, during, after, t_back, t_first, n_first = asyncio.run(main())
    assert rc == 0
    # publishing again within 3 s of the link coming back (re-open with back-off, full start-up)
    first_time = out.times[n_first]
    assert first_time - t_back < 3.0, first_time - t_back
    assert t_first >= first_time
    # the gap shows in the pose quality ...
    first = out.poses[n_first]
    assert first.flags & PoseFlags.GAP
    assert first.index - out.poses[n_first - 1].index > 30  # the index ran on through the outage
    # ... and in the status: during the outage the XM is not streaming and the service is degraded
    assert during.devices["xm"] in ("lost", "down", "opening", "configuring")
    assert during.state == "degraded"
    assert any(f.startswith("xm:") for f in during.faults)
    assert after.devices["xm"] == "streaming" and after.state == "streaming"
    assert after.counters["xm_reconnects"] >= 1 and after.counters["gap_samples"] > 30
    assert after.counters["pipeline_errors"] == 0



def test_the_status_tells_what_holds_during_a_long_outage_and_forgets_it_after(tmp_path, monkeypatch):
    """An XM lost for 4 s, with fault events shown for only 0.5 s: the XM's fault stays in the status
    while the XM is away (a condition, not an event that expires: before 2026-12-24 an outage longer
    than the 60 s an event is shown went on with no fault), once however often the reconnect fails;
    the MTx are "stale" and their liveliness tokens go with the XM's (they said "streaming" through
    the outage); all of it clears when the XM streams again."""
    import zenoh

    import tracker.service as service_module
    from tracker.client import session_config

    monkeypatch.setattr(service_module, "FAULT_SHOWN_S", 0.5)
    cfg = sim_config(tmp_path)
    svc = Service(cfg)

    def tokens() -> set[str]:
        with zenoh.open(session_config(connect=cfg.zenoh.listen, mode="client")) as s:
            return {str(r.ok.key_expr) for r in s.liveliness().get("wearable/demo/**", timeout=2.0) if r.ok}

    async def main():
        task = await started(svc)
        try:
            await asyncio.sleep(1.0)
            before = svc.status(), await asyncio.to_thread(tokens)
            svc.rig.xm.disconnect(reconnect_after_s=4.0)
            await wait_for(lambda: svc.devices["xm"].state not in ("streaming", "configuring"), 3, "XM lost")
            await asyncio.sleep(2.5)  # reconnects fail meanwhile (the pty is gone)
            during = svc.status(), await asyncio.to_thread(tokens)
            await wait_for(lambda: svc.devices["xm"].state == "streaming", 10, "the XM back")
            await asyncio.sleep(1.5)
            after = svc.status(), await asyncio.to_thread(tokens)
        finally:
            await stopped_anyway(svc, task)
        return before, during, after

    (st0, tok0), (st1, tok1), (st2, tok2) = asyncio.run(main())
    mtx = [d for d in st0.devices if d.startswith("mtx-")]
    assert len(mtx) == 2 and all(st0.devices[d] == "streaming" for d in mtx)
    assert {f"wearable/demo/devices/{d}" for d in mtx} <= tok0
    assert st1.state == "degraded" and all(st1.devices[d] == "stale" for d in mtx), st1.devices
    xm_faults = [f for f in st1.faults if f.startswith("xm:")]
    assert xm_faults and len(set(st1.faults)) == len(st1.faults), st1.faults
    assert not {f"wearable/demo/devices/{d}" for d in mtx} & tok1, tok1
    assert st2.state == "streaming" and all(st2.devices[d] == "streaming" for d in mtx)
    assert not [f for f in st2.faults if f.startswith("xm:")], st2.faults
    assert {f"wearable/demo/devices/{d}" for d in mtx} <= tok2, tok2


def test_twenty_unplug_cycles_leak_no_file_descriptors_tasks_or_memory(tmp_path):
    out = Timed()
    svc = Service(sim_config(tmp_path), on_pose=out)
    marks = []

    async def main():
        task = await started(svc)
        try:
            await wait_for(lambda: len(out.poses) >= 100, 10, "100 poses")
            for cycle in range(20):
                last = out.poses[-1].index
                svc.rig.xm.disconnect(reconnect_after_s=0.1)
                # publishing again within 3 s of the link coming back, every time
                await wait_for(lambda: out.poses[-1].index > last + 20, 3.5, f"poses after cycle {cycle}")  # noqa: B023
                if cycle in (3, 19):
                    await asyncio.sleep(0.3)  # let the reconnect's leftovers finish
                    del out.poses[:-1], out.times[:-1]  # the test's own list of poses is no leak
                    gc.collect()
                    marks.append((open_fds(), len(asyncio.all_tasks()), sys.getallocatedblocks(), rss_mb()))
        except AssertionError:
            await stopped_anyway(svc, task)
            raise
        return await stop(svc, task)

    rc = asyncio.run(main())
    assert rc == 0
    (fd3, tasks3, blocks3, rss3), (fd19, tasks19, blocks19, rss19) = marks
    assert fd19 <= fd3, (fd3, fd19)
    assert tasks19 <= tasks3, (tasks3, tasks19)
    # 16 cycles in between (about 2000 samples): the pipeline's bounded logs and zenoh's buffers are
    # warm by cycle 3. Counted, not traced: tracemalloc slowed this in-process rig to 7 samples/s in CI.
    assert blocks19 - blocks3 < 4000, (blocks3, blocks19)  # Python objects: +600 to +1200 here
    assert rss19 - rss3 < 8.0, (rss3, rss19)  # and what zenoh and numpy allocate outside them
    assert svc.devices["xm"].reconnects >= 20


# ---------------------------------------------------------------------------------------------------
# damaged bytes
# ---------------------------------------------------------------------------------------------------
class Mangler:
    """Damages MTData frames on their way into the pty (seeded): a flipped byte (checksum fails), a
    wrong length byte, a truncated frame, garbage in front. Notes the counter of every intact frame."""

    def __init__(self, emit, p_frame: float, seed: int = 1):
        self.emit, self.p, self.rng = emit, p_frame, random.Random(seed)
        self.intact: list[int] = []
        self.damaged: list[int] = []
        self.bytes_total = 0
        self.bytes_damaged = 0

    def __call__(self, data: bytes) -> None:
        if not (len(data) > 20 and data[0] == 0xFA and data[2] == 0x32):
            return self.emit(data)  # acks, replies: the start-up must work
        counter = int.from_bytes(data[4:6], "big")
        self.bytes_total += len(data)
        if self.rng.random() >= self.p:
            self.intact.append(counter)
            return self.emit(data)
        b = bytearray(data)
        kind = self.rng.randrange(4)
        if kind == 0:  # corrupted byte in the data: checksum failure
            i = self.rng.randrange(6, len(b) - 1)
            b[i] ^= 0x5A
            self.bytes_damaged += 1
        elif kind == 1:  # wrong length
            b[3] = (b[3] + self.rng.choice((-9, -1, 1, 40))) & 0xFF
            self.bytes_damaged += 1
        elif kind == 2:  # truncated (the rest never sent)
            cut = self.rng.randrange(1, len(b) - 1)
            self.bytes_damaged += len(b) - cut
            b = b[:cut]
        else:  # garbage in front of an intact frame
            junk = bytes(self.rng.randrange(256) for _ in range(8))
            self.bytes_damaged += len(junk)
            self.bytes_total += len(junk)
            self.intact.append(counter)
            return self.emit(junk + data)
        self.damaged.append(counter)
        return self.emit(bytes(b))


def test_damaged_bytes_at_1_percent_every_intact_frame_used_counters_in_status(tmp_path):
    out = Timed()
    svc = Service(sim_config(tmp_path), on_pose=out)
    seen: list[int] = []
    real_on_sample = svc._on_sample

    def on_sample(s: BusSample) -> None:
        seen.append(s.counter)
        real_on_sample(s)

    svc._on_sample = on_sample

    async def main():
        task = await started(svc)
        m = Mangler(svc.rig.xm._emit, p_frame=0.05)
        svc.rig.xm._emit = m
        n0 = len(seen)
        await asyncio.sleep(4.0)
        svc.rig.xm._emit = m.emit
        await asyncio.sleep(0.3)
        st = svc.status()
        return await stop(svc, task), m, n0, st

    rc, m, n0, st = asyncio.run(main())
    assert rc == 0
    frac = m.bytes_damaged / m.bytes_total
    assert 0.004 < frac < 0.03, frac  # about 1 % of the bytes
    assert len(m.damaged) > 10
    decoded = set(seen[n0:])
    missing = sorted(set(m.intact) - decoded)
    assert not missing, f"intact frames not used: {missing[:10]} of {len(m.intact)}"
    assert not decoded & (set(m.damaged) - set(m.intact))  # a damaged frame never became a sample
    c = st.counters
    assert c["checksum_failures"] > 0 and c["bytes_skipped"] > 0
    assert c["gap_samples"] >= len(m.damaged) - 2
    assert c["pipeline_errors"] == 0 and st.devices["xm"] == "streaming"
    assert out.poses[-1].index - out.poses[0].index > 450  # poses went on throughout


# ---------------------------------------------------------------------------------------------------
# dropped and duplicated samples, a counter wrap
# ---------------------------------------------------------------------------------------------------
DROP_RUNS = {1: 60, 2: 120, 5: 200, 17: 300, 50: 420}  # gap length -> k (samples after the start)
WRAP_AT_K = 360  # the 16-bit counter wraps 3 s into the stream


def test_dropped_and_duplicated_samples_and_a_counter_wrap_in_the_daemon(tmp_path):
    out = Timed()
    svc = Service(sim_config(tmp_path), on_pose=out)
    pairs: list[tuple[int, int]] = []
    real_on_sample = svc._on_sample

    def on_sample(s: BusSample) -> None:
        pairs.append((s.index, s.counter))
        real_on_sample(s)

    svc._on_sample = on_sample
    counter0 = 65536 - WRAP_AT_K
    drops = {counter0 + k + i for g, k in DROP_RUNS.items() for i in range(g)}
    dup = counter0 + 250

    async def main():
        task = asyncio.get_running_loop().create_task(svc.run())
        await wait_for(lambda: svc.rig is not None, 10, "the rig")
        svc.rig.xm.counter0 = counter0  # before the driver sends GoToMeasurement
        svc.rig.xm.faults.drop = drops
        svc.rig.xm.faults.duplicate = {dup}
        await wait_for(lambda: len(pairs) > 560, 20, "samples past the last gap")
        st = svc.status()
        return await stop(svc, task), st

    rc, st = asyncio.run(main())
    assert rc == 0
    idx = np.array([i for i, _ in pairs])
    counters = np.array([c for _, c in pairs])
    assert np.all(np.diff(idx) > 0)  # never backwards, the duplicate dropped
    steps = np.diff(idx)
    assert sorted(steps[steps > 1] - 1) == sorted(DROP_RUNS)  # each gap exactly as long as dropped
    wrap = int(np.flatnonzero(np.diff(counters.astype(int)) < 0)[0])
    assert counters[wrap] == 65535 and counters[wrap + 1] == 0 and idx[wrap + 1] - idx[wrap] == 1
    c = st.counters
    assert c["gap_samples"] == sum(DROP_RUNS) and c["gap_events"] == len(DROP_RUNS)
    assert c["duplicates"] == 1 and c["pipeline_errors"] == 0
    # the poses: strictly forward, flagged GAP after each gap
    seg = out.segment("upper_arm")
    pidx = np.array([p.index for p in seg])
    assert np.all(np.diff(pidx) > 0)
    for i in np.flatnonzero(np.diff(pidx) > 1):
        assert seg[i + 1].flags & PoseFlags.GAP


def test_an_xm_that_refuses_error_mode_1_streams_on_through_its_missed_instants(tmp_path, capfd):
    """An XM left in error mode 2 whose firmware refuses SetErrorMode: each instant it misses sends an
    Error 30. The daemon says so in its log once, counts the gaps, and streams on: before 2026-12-25
    every such Error ended the XM session (a restart of the bus per missed instant)."""
    from firmware_protocol.xbus import MID

    svc = Service(sim_config(tmp_path))

    async def main():
        task = asyncio.get_running_loop().create_task(svc.run())
        await wait_for(lambda: svc.rig is not None, 10, "the rig")
        xm = svc.rig.xm  # before the driver's start-up
        xm.error_mode = 2
        xm.faults.refused_mids = {MID.XM_ERROR_MODE}
        xm.faults.missed = {200, 201, 400}
        await wait_for(lambda: svc.counters.samples > 500, 20, "samples past the missed instants")
        st = svc.status()
        return await stop(svc, task), st, xm

    rc, st, xm = asyncio.run(main())
    c = st.counters
    assert rc == 0 and xm.stats.missed == 3 and xm.stats.errors_sent >= 4  # the refusal, three Errors
    assert c["xm_reconnects"] == 0 and c["gap_samples"] == 3 and c["gap_events"] == 2
    assert c["pipeline_errors"] == 0 and st.devices["xm"] == "streaming"
    logged = capfd.readouterr()
    assert (logged.out + logged.err).count("the XM did not take SetErrorMode 1") == 1


def test_a_line_that_kept_1_stop_bit_is_logged_and_the_stream_goes_on(tmp_path, capfd, monkeypatch):
    """A serial port that ignores 2 stop bits (drivers.transport; some Bluetooth virtual ports): the
    daemon says so in its log, naming the URL, and streams (the simulated XM takes 1)."""
    port_driver_that(monkeypatch, "ignore")
    svc = Service(sim_config(tmp_path))

    async def main():
        task = await started(svc)
        await wait_for(lambda: svc.counters.samples > 50, 20, "samples")
        return await stop(svc, task)

    rc = asyncio.run(main())
    logged = capfd.readouterr()
    lines = [line for line in (logged.out + logged.err).splitlines() if "device line" in line]
    assert rc == 0 and len(lines) == 1, lines
    assert "the port kept 1 stop bit where 2 were set" in lines[0] and "serial://" in lines[0]


@pytest.mark.parametrize("method", ["paper", "tight"])
def test_pipeline_predicts_across_gaps_by_the_right_number_of_steps_never_backwards(method, monkeypatch):
    """Sample removal (gaps of 1..50), duplicates and a stale sample, fed to the pipeline: the filter's
    step count follows the sample index exactly (index - step constant), the gap is bridged in one
    call of gap + 1 steps (predict, held inputs; past PipelineOptions.gap_unknown_after_s,
    predict_unknown_motion), and a duplicate or older sample changes nothing."""
    from tracker.bench.pipeline import make_pipeline, simulated_records
    from tracker.fusion.filter import FusionFilter
    from tracker.replay import InputDecoder

    records, dids, names, hints = simulated_records("arm_flexion")
    d = InputDecoder()
    items = [i for ch, t, data in records for i in d.feed(ch, data, t)]
    samples = [i for i in items if isinstance(i, BusSample)]
    gap_at = {600: 1, 900: 7, 1200: 23, 1500: 50, 1800: 2}  # index -> samples removed before it
    removed = {k - g + j for k, g in gap_at.items() for j in range(g)}
    fed = []
    for it in items:
        if isinstance(it, BusSample):
            if it.index in removed:
                continue
            fed.append(it)
            if it.index in (700, 1300):
                fed.append(it)  # a duplicate
                fed.append(samples[it.index - 30])  # a stale one
        else:
            fed.append(it)
    calls: list[int] = []
    real_predict = FusionFilter.predict_prechecked  # the pipeline's predict (its inputs checked once)

    def predict(self, *a, steps: int = 1):
        calls.append(steps)
        return real_predict(self, *a, steps=steps)

    real_unknown = FusionFilter.predict_unknown_motion
    unknown: list[int] = []

    def predict_unknown_motion(self, steps, *a):
        unknown.append(steps)
        return real_unknown(self, steps, *a)

    monkeypatch.setattr(FusionFilter, "predict_prechecked", predict)
    monkeypatch.setattr(FusionFilter, "predict_unknown_motion", predict_unknown_motion)
    p = make_pipeline(method, dids, names, hints)
    long_gap = p.options.gap_unknown_after_s * p.options.rate_hz
    offset = None
    reinit = 0
    last_index = -1
    checked = 0
    for it in fed:
        n_calls = len(calls)
        poses = p.feed(it)
        if not isinstance(it, BusSample):
            continue
        seg = p._segments[0]
        if it.index <= last_index:
            assert poses == [] and len(calls) == n_calls  # nothing predicted, nothing published
            continue
        last_index = it.index
        if seg.filter is None:
            offset = None
            continue
        if seg.stats.reinitialisations != reinit:
            reinit, offset = seg.stats.reinitialisations, None
        if offset is None:
            offset = it.index - seg.filter.step
        assert it.index - seg.filter.step == offset, (it.index, seg.filter.step, offset)
        assert poses and poses[0].index == it.index
        checked += 1
    assert checked > 2000
    assert all(s >= 1 for s in calls)
    for g in gap_at.values():
        assert g + 1 in (unknown if g > long_gap else calls)  # the gap bridged in one call of gap + 1 steps
    assert 1 <= long_gap < 50 and 50 + 1 not in calls  # both ways taken


def _arm_walk_with_a_gap(options, seed: int, t_gap_s: float, gap_s: float, row: int | None = None):
    """The simulated arm walk through the byte path with every sample and pulse of [t, t + gap)
    withheld (a link lost while the wearer walks), or, with ``row``, that MTx's values NaN (off the
    bus while the others deliver); (time s, position error m, orientation error deg, segment stats,
    poses) of the upper arm."""

    from tracker.evaluation.table import angle_error_deg, pipeline_for_sim, records_of
    from tracker.replay import pipeline_inputs
    from tracker.simulation.generate import generate

    res = generate("arm_walking", seed=seed, profile="paper", keep_internal=False)
    p = pipeline_for_sim(res, options)
    k0 = int(res.index[0])
    lo, hi = k0 + int(t_gap_s * res.rate_hz), k0 + int((t_gap_s + gap_s) * res.rate_hz)
    poses = []
    for item in pipeline_inputs(records_of(res)):
        index = item.index if isinstance(item, BusSample) else getattr(item, "start_index", None)
        if row is not None:
            if isinstance(item, BusSample) and lo <= index < hi:
                values = [v.copy() for v in (item.acc_mps2, item.gyr_radps, item.mag_norm)]
                for v in values:
                    v[row] = np.nan
                item = BusSample(item.index, item.counter, item.dids, *values, item.host_time_ns, item.gap)
        elif type(item).__name__ != "ScheduleArmed" and index is not None and lo <= index < hi:
            continue
        poses += p.feed(item)
    P = [q for q in poses if q.segment == "upper_arm"]
    ks = np.array([q.index for q in P]) - k0
    e = np.linalg.norm(np.array([q.position_m for q in P]) - res.relative_position_m("upper_arm")[ks], axis=1)
    eo = angle_error_deg([q.quat_global_sensor for q in P], res.truth["upper_arm"].rotation[ks])
    return ks / res.rate_hz, e, eo, p.segment_stats()["upper_arm"], P


def test_a_two_second_gap_while_walking_is_bridged_as_unknown_motion():
    """A link lost for 2 s while the wearer walks (arm walking, seed 0, samples and pulses of 10-12 s
    withheld). Bridged with the inputs held (the old way, gap_unknown_after_s and relevel_after_gap_s
    off), the source's VQF turned by 40 deg it never turned, the arm went metres off and restarted
    again and again. As unknown motion (the defaults) it is back at its error before the gap within
    seconds, without a restart. Measured over 15-25 s (3 s after the gap to the end): 14.7 mm (before
    the gap 14.4) against 406 mm / 34 deg held."""
    from dataclasses import replace

    from tracker.pipeline import method_options
    from tracker.replay import options_for_profile

    new = options_for_profile(method_options("tight-walk-tilt"), "paper")
    old = replace(new, gap_unknown_after_s=math.inf,
                  orientation=replace(new.orientation, relevel_after_gap_s=math.inf))
    rms = {}
    for name, options in (("unknown", new), ("held", old)):
        t, e, eo, stats, _ = _arm_walk_with_a_gap(options, 0, 10.0, 2.0)
        before, after = t < 10.0, t >= 15.0
        rms[name] = (float(np.sqrt(np.mean(e[before] ** 2))), float(np.sqrt(np.mean(e[after] ** 2))),
                     float(np.sqrt(np.mean(eo[after] ** 2))), stats.reinitialisations)
    pos_before, pos_after, ori_after, restarts = rms["unknown"]
    assert pos_after < 1.5 * pos_before and ori_after < 2.0 and restarts == 0, rms
    assert rms["held"][1] > 10 * pos_after and rms["held"][2] > 10.0, rms


def test_an_mtx_off_the_bus_for_two_seconds_while_walking_comes_back_without_a_cascade_of_restarts():
    """The arm's MTx NaN for 2 s (arm walking, seed 1) while the source's keeps coming. Its VQF
    restarts; until it has re-levelled (settling, OrientationOptions.relevel_settle_s) its Xi is left
    out, and a restart after rejected cycles starts from a prior for a moving segment
    (PipelineOptions.restart_*). Before both, the first cycles after the gap were rejected and each
    restart from a walking fix (~0.1 m off) with a still start's prior failed again: 8 restarts and
    192 mm over 15-25 s. Measured now: 19.0 mm (before the gap 19.0), no restart."""
    from dataclasses import replace

    from tracker.pipeline import method_options
    from tracker.replay import options_for_profile

    new = options_for_profile(method_options("tight-walk-tilt"), "paper")
    still_prior = replace(new, restart_position_std_m=0.0, restart_velocity_std_mps=0.0,
                          restart_orientation_std_rad=0.0, widen_before_restart=False,
                          orientation=replace(new.orientation, relevel_settle_s=0.0))
    out = {}
    for name, options in (("now", new), ("before", still_prior)):
        t, e, eo, stats, _ = _arm_walk_with_a_gap(options, 1, 10.0, 2.0, row=1)
        before, after = t < 10.0, t >= 15.0
        out[name] = (float(np.sqrt(np.mean(e[before] ** 2))), float(np.sqrt(np.mean(e[after] ** 2))),
                     stats.reinitialisations)
    pos_before, pos_after, restarts = out["now"]
    assert pos_after < 1.5 * pos_before and restarts <= 1, out
    assert out["before"][2] >= 3 and out["before"][1] > 3 * pos_after, out


def test_the_source_mtx_off_the_bus_for_two_seconds_is_a_gap_of_the_filter_too():
    """The source MTx's values NaN for 2 s (arm walking, seed 1) while the arm's keep coming: the
    segment's filter, which cannot predict without the source, bridges those 2 s when the source is
    back (before, it took one step for them: its step count fell behind the index and its covariance
    never widened) and flags the pose after as GAP; the source's VQF bridges them as unknown motion.
    Measured over 15-25 s: 14.0 mm (before the gap 19.0); before the fix 31.1 mm."""
    from tracker.pipeline import method_options
    from tracker.replay import options_for_profile

    options = options_for_profile(method_options("tight-walk-tilt"), "paper")
    t, e, eo, stats, poses = _arm_walk_with_a_gap(options, 1, 10.0, 2.0, row=0)
    index = np.array([q.index for q in poses])
    back = int(np.flatnonzero(index >= 1440)[0])
    assert index[back] - index[back - 1] == 241 and poses[back].flags & PoseFlags.GAP
    assert not poses[back + 1].flags & PoseFlags.GAP
    before, after = t < 10.0, t >= 15.0
    pos_before, pos_after = (float(np.sqrt(np.mean(e[m] ** 2))) for m in (before, after))
    ori_after = float(np.sqrt(np.mean(eo[after] ** 2)))
    assert pos_after < 2 * pos_before and ori_after < 3.0, (pos_before, pos_after, ori_after)
    assert stats.reinitialisations == 0


# ---------------------------------------------------------------------------------------------------
# an MTx falls off the bus
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mtx_dropped(tmp_path_factory):
    out = Timed()
    svc = Service(sim_config(tmp_path_factory.mktemp("drop"), n_segments=2), on_pose=out)

    async def main():
        task = await started(svc, timeout_s=30)
        await wait_for(lambda: len(out.segment("forearm")) > 100, 15, "forearm poses")
        svc.rig.xm.drop_device_now(3)  # BID 3: the forearm (BID 1 the source, 2 the upper arm)
        t_drop = time.monotonic()
        last_arm = out.segment("upper_arm")[-1].index
        await wait_for(lambda: out.segment("upper_arm")[-1].index > last_arm + 240, 15, "upper arm again")
        await asyncio.sleep(1.2)
        st = svc.status()
        return await stop(svc, task), st, t_drop

    rc, st, t_drop = asyncio.run(main())
    return out, rc, st, t_drop


def test_an_mtx_dropping_off_the_bus_the_others_go_on(mtx_dropped):
    out, rc, st, t_drop = mtx_dropped
    assert rc == 0
    assert st.devices["mtx-00300101"] == "streaming" and st.devices["xm"] == "streaming"
    after = [p for p, t in zip(out.poses, out.times, strict=True) if t > t_drop + 0.1]
    assert not [p for p in after if p.segment == "forearm"]  # nothing more from the lost MTx
    assert len([p for p in after if p.segment == "upper_arm"]) > 200
    assert st.counters["pipeline_errors"] == 0


def test_an_mtx_dropping_off_the_bus_is_lost_in_the_status(mtx_dropped):
    _, _, st, _ = mtx_dropped
    assert st.devices["mtx-00300102"] == "lost", st.devices


def test_a_test_that_gives_up_still_stops_the_daemon_and_its_zenoh_threads(tmp_path):
    """faults_support.started timing out (a machine too busy for the rig): the service is stopped the
    daemon's way, so its zenoh session is closed and no zenoh thread outlives it. Cancelling it instead
    left the session open, and its threads kept the whole pytest run from exiting (seen twice)."""
    import threading

    before = {t.ident for t in threading.enumerate()}
    svc = Service(sim_config(tmp_path))

    async def main():
        await started(svc, timeout_s=0.5)  # too short for a first pose: the start-up alone takes ~2 s

    with pytest.raises(AssertionError, match="the first pose"):
        asyncio.run(main())
    assert svc.publisher is None
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        left = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()]
        if not left:
            break
        time.sleep(0.05)
    assert not left, [t.name for t in left]


def test_the_systemd_watchdog_is_fed_while_the_xm_starts_again(tmp_path, monkeypatch):
    """WatchdogSec = 5: the XM's link lost and its InitBus unanswered for 4 s (the XM task retries its
    start-up meanwhile); the daemon still pings at least every 2.5 s. Until 2026-12-24 only a
    streaming XM's samples pinged after the first, and such a restart went 4-11 s without a ping:
    systemd would have killed a daemon that was reconnecting as it should."""
    from firmware_protocol.xbus import MID

    with NotifySink(tmp_path, monkeypatch) as sink:
        svc = Service(sim_config(tmp_path))

        async def main():
            task = await started(svc)
            xm = svc.rig.xm
            xm.faults.silent_mids = {MID.INIT_BUS}
            t0 = time.monotonic()
            xm.disconnect(reconnect_after_s=0.1)
            await asyncio.sleep(4.0)
            xm.faults.silent_mids = set()
            n = svc.counters.samples
            await wait_for(lambda: svc.counters.samples > n + 120, 15, "the XM streaming again")
            return await stop(svc, task), t0

        rc, t0 = asyncio.run(main())
    pings = sink.times_of("WATCHDOG=1")
    during = [t for t in pings if t >= t0 - 2.5]
    assert rc == 0 and len(during) >= 3
    gaps = np.diff(during)
    assert gaps.max() < 3.0, gaps.round(2)


def test_an_xm_absent_at_start_up_is_waited_for_by_a_daemon_that_is_ready(tmp_path, monkeypatch):
    """The XM off or unplugged at boot (a Bluetooth XM switched on later): the daemon tells systemd
    READY=1 once it serves (zenoh up, status answering) and waits for the device with back-off, the
    watchdog fed. Until 2026-12-24 READY came with the first sample: with TimeoutStartSec = 30, systemd
    killed and restarted such a daemon every 32 s, its zenoh session and status flapping."""
    xm_path, coil_path = tmp_path / "absent-xm", tmp_path / "absent-coil"
    cfg = sim_config(tmp_path, text=(
        f'[devices]\ntransport = "serial://{xm_path}"\n[coil]\ntransport = "serial://{coil_path}"\n'
    ))
    assert not cfg.simulated
    with NotifySink(tmp_path, monkeypatch) as sink:
        svc = Service(cfg)

        async def main():
            task = asyncio.get_running_loop().create_task(svc.run())
            try:
                await wait_for(lambda: sink.times_of("READY=1") or task.done(), 15, "READY=1")
                await asyncio.sleep(6.0)  # more than WatchdogSec = 5
                st = svc.status()
            finally:
                await stopped_anyway(svc, task)
            return task.result(), st

        rc, st = asyncio.run(main())
    [ready] = sink.times_of("READY=1")
    pings = [t for t in sink.times_of("WATCHDOG=1") if t > ready]
    assert rc == 0 and st.state == "starting" and svc.counters.samples == 0
    assert st.devices["xm"] == "down" and any(str(xm_path) in f for f in st.faults), st.faults
    assert len(pings) >= 3 and np.diff([ready, *pings]).max() < 3.0
    statuses = [line for _, lines in sink.messages for line in lines if line.startswith("STATUS=")]
    assert any("xm down" in line for line in statuses), statuses
