"""The daemon: devices -> taps -> decoder -> pipeline -> zenoh, supervised, on one asyncio loop.

Data path (synchronous, so a pose leaves within one sample period of its MTData's last byte):
every chunk the XM or coil board transport reads or writes goes through a drivers.tap.Tap, which
hands it at once to :meth:`Service.on_chunk`: (1) the recorder writes it on the device's channel with
the host's monotonic time, (2) the one shared tracker.replay.InputDecoder turns it into pipeline
inputs, (3) the pipeline turns them into poses, (4) the publisher queues them on zenoh (``put`` does
not block). Replay feeds the recorded chunks in file order to a fresh decoder and pipeline: the same
function of the same chunks in the same order, hence the same poses bit for bit. The drivers still
run their own protocol on the tapped transports (start-up, acks, keep-alives, faults); their own
sample and event iterators only steer the devices (arming the coils, noticing a lost link).

Tasks: ``xm`` and ``coil`` (each opens its device, runs the start-up, streams, and on failure closes
it, waits with back-off and starts again), ``status`` (1 Hz: status on zenoh, recorder flush, log
summary every ``SUMMARY_S``). A task that dies is logged with its traceback and restarted, up to
``MAX_RESTARTS`` within a minute, then the service ends with exit status 70 and says why.

Arming the coils on the XM's sample clock: the board counts the XM's sync-out edges, one per sample.
While the XM is in Config (no edges) the service reads the board's count c; the XM's first sample
after GoToMeasurement is then edge c + 1, so ARM gets an exact (count, index) reference. When the
board comes (back) while the XM streams, it is armed from the latest index and the magnetometer
check (drivers.coil_driver.check_alignment) corrects the offset; a correction is applied to the
driver and, at the same point of the byte stream, recorded on ``coil_alignment`` and fed to the
decoder, so replay applies it at the same sample.

Signals: SIGTERM/SIGINT stop cleanly within 2 s (coils off, XM to Config, recording closed,
liveliness withdrawn, zenoh closed); SIGHUP re-reads the configuration file and applies what can
change while running (logging level and format, recording on/off and its directory); the rest is
logged as needing a restart.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import signal
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.coil_driver import (
    BoardNeedsRestart,
    BoardStatus,
    CoilBoardError,
    CoilDriver,
    ScheduleError,
    check_alignment,
)
from drivers.samples import BusSample, CoilFault, CoilFaultKind, PulseEvent, ScheduleArmed
from drivers.tap import Tap
from drivers.transport import TransportError, open_transport, with_default_baud
from drivers.xbus_master import XbusError, XbusMaster
from tracker import recorder as rec
from tracker.config import Config, ConfigError, config_to_dict, dumps, load_config
from tracker.logs import configure_logging, get_logger
from tracker.payloads import FRAME, Status, encode_pose_json
from tracker.pipeline import Pipeline, PipelineOptions, method_options
from tracker.pose import Pose, PoseFlags
from tracker.replay import COIL_ALIGNMENT_CHANNEL, DECODER_STATE_CHANNEL, InputDecoder
from tracker.sdnotify import Notifier, watchdog_interval_s

EX_OK, EX_SOFTWARE, EX_UNAVAILABLE = 0, 70, 69
SUMMARY_S = 10.0  # a log line with rates and counters this often (never a line per packet)
STATUS_S = 1.0
FAULT_SHOWN_S = 60.0  # a fault event stays in the status this long (a condition, while it holds)
OPEN_COIL_RETEST_S = 30.0  # an open coil's fault is cleared this often, to see whether it is back
MAX_RESTARTS = 5  # task deaths within RESTART_WINDOW_S before the service gives up
RESTART_WINDOW_S = 60.0
STOP_BUDGET_S = 1.5  # for coils off + XM to Config; the rest (recording, zenoh) follows
# zenoh sends declarations (a liveliness token's withdrawal) at its Control priority, data (the last
# status) at Data: in the transmit queues the token's delete can overtake a status put just before it,
# when zenoh's transmit thread has not run in between (seen once, on a loaded machine: 87 us late).
# The stop leaves the last status this long to leave before the tokens go.
FINAL_STATUS_GRACE_S = 0.05
BACKOFF_S = (0.25, 0.5, 1.0, 2.0, 4.0, 5.0)
ALIGNMENT_CYCLES = 3  # pulse cycles of source magnetometer data the offset check looks at
HEAP_FREEZE_AFTER_S = 2.0  # of streaming: the start-up's objects are in by then (Service._freeze_heap)

XM_CHANNELS = (rec.XM_CHANNEL, rec.XM_HOST_CHANNEL)
COIL_CHANNELS = (rec.COIL_CHANNEL, rec.COIL_HOST_CHANNEL)
SOURCE_SEGMENT = "source"
_NAN6 = np.full((6, 6), np.nan)


class ServiceError(RuntimeError):
    """The service cannot go on (a task kept dying, zenoh cannot be set up); exit status attached."""

    def __init__(self, message: str, exit_status: int = EX_SOFTWARE):
        super().__init__(message)
        self.exit_status = exit_status


@dataclass
class DeviceState:
    state: str = "down"  # down | opening | configuring | streaming | lost | stopped
    reason: str = ""
    reconnects: int = 0
    failures: int = 0


@dataclass
class Counters:
    chunks: int = 0
    samples: int = 0
    gap_samples: int = 0
    poses: int = 0
    pulses: int = 0
    faults: int = 0
    pipeline_errors: int = 0
    listener_errors: int = 0
    alignments_applied: int = 0
    alignment_checks: int = 0
    task_restarts: int = 0


@dataclass
class _Alignment:
    """Source-MTx magnetometer samples gathered after an arm, for the offset check."""

    armed: ScheduleArmed
    end_index: int
    index: list = field(default_factory=list)
    mag: list = field(default_factory=list)


def pipeline_options(
    cfg: Config,
    *,
    source_imu_offset_m: tuple[float, float, float] | None = None,
    hemisphere: tuple[float, float, float] | None = None,
) -> PipelineOptions:
    """The pipeline options a configuration implies (also what replay must use to match).

    ``source_imu_offset_m`` and ``hemisphere`` come from the simulated rig (its scenario's mounting);
    the hemisphere replaces the magnetic options' only where the configuration left the default."""
    mag = cfg.magnetic
    if dataclasses.is_dataclass(mag):
        changes = {
            "rate_hz": cfg.devices.rate_hz,
            "coil_rise_tau_s": cfg.coil.rise_tau_s,
            "nominal_current_a": tuple(cfg.coil.schedule.current_a),
        }
        if cfg.coil.calibration_file is not None:
            changes["calibration_file"] = Path(cfg.coil.calibration_file)
        if hemisphere is not None and mag.hemisphere == type(mag)().hemisphere:
            changes["hemisphere"] = tuple(float(v) for v in hemisphere)
        mag = dataclasses.replace(mag, **{k: v for k, v in changes.items() if hasattr(mag, k)})
    kw = {"rate_hz": cfg.devices.rate_hz, "source_imu_offset_m": tuple(cfg.tracking.source_imu_offset_m)}
    if dataclasses.is_dataclass(cfg.filter):
        kw["filter"] = cfg.filter
    if dataclasses.is_dataclass(mag):
        kw["magnetic"] = mag
    kw["orientation"] = cfg.orientation
    if source_imu_offset_m is not None:
        kw["source_imu_offset_m"] = tuple(float(v) for v in source_imu_offset_m)
    return method_options(cfg.tracking.method, PipelineOptions(**kw))


def build_pipeline(cfg: Config, options: PipelineOptions | None = None) -> Pipeline:
    segments = {int(did): name for did, name in cfg.devices.segments.items()}
    return Pipeline(int(cfg.devices.source_did), segments, options or pipeline_options(cfg))


def options_to_json(options: PipelineOptions) -> dict:
    """PipelineOptions as plain JSON values (recorded, so a replay can rebuild the same pipeline)."""
    from tracker.config import to_table

    def clean(v):
        if isinstance(v, dict):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return clean(to_table(options))


_ORIGIN = np.zeros(3)
_ORIGIN.flags.writeable = False
_SOURCE_COVARIANCE = np.zeros((6, 6))
_SOURCE_COVARIANCE[3:, 3:] = np.nan
_SOURCE_COVARIANCE.flags.writeable = False


def source_pose(pose: Pose) -> Pose:
    """The source's pose from a segment pose of the same sample: at the origin by definition, oriented
    by the source MTx. Position covariance 0 (exact); orientation covariance unknown (NaN -> null).
    The constant parts are shared, read-only arrays (made once, not at every sample)."""
    q = np.asarray(pose.quat_global_source, dtype=float)
    return Pose(
        segment=SOURCE_SEGMENT,
        index=pose.index,
        time_s=pose.time_s,
        position_m=_ORIGIN,
        position_source_m=_ORIGIN,
        velocity_mps=_ORIGIN,
        quat_global_sensor=q,
        quat_global_source=q,
        covariance=_SOURCE_COVARIANCE,
        flags=pose.flags & (PoseFlags.GAP | PoseFlags.SOURCE_LOST),
        host_time_ns=pose.host_time_ns,
    )


class Service:
    """One subject's daemon. ``await Service(cfg).run()`` returns the exit status.

    ``track=False`` records without tracking (``tracker record``): no pipeline, no zenoh.
    ``record_path``: record into this file (``tracker record --out``); ``record_dir`` overrides the
    configuration's recording directory and switches recording on (``tracker run --record DIR``).
    ``on_pose`` (tests, benchmarks) sees every published pose. ``freeze_heap``: the process is the
    daemon's own (``tracker run``), so the service may set its garbage collector (:meth:`_freeze_heap`).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        config_path: str | Path | None = None,
        record_dir: str | Path | None = None,
        record_path: str | Path | None = None,
        duration_s: float | None = None,
        track: bool = True,
        notifier: Notifier | None = None,
        on_pose: Callable[[Pose], None] | None = None,
        command: str = "tracker run",
        freeze_heap: bool = False,
    ):
        self.cfg = cfg
        self.config_path = None if config_path is None else Path(config_path)
        self.record_dir = None if record_dir is None else Path(record_dir)
        self.record_path = None if record_path is None else Path(record_path)
        self.duration_s = duration_s
        self.track = track
        self.notifier = notifier or Notifier()
        self.on_pose = on_pose
        self.command = command
        self.freeze_heap = freeze_heap
        self.log = get_logger("service", subject=cfg.zenoh.subject)
        self.counters = Counters()
        self.devices = {"xm": DeviceState(), "coil": DeviceState()}
        self.rig = None
        self.publisher = None
        self.pipeline: Pipeline | None = None
        self.smoother = None  # tracker.smoothing.SmoothedRun of the smoothed stream, when configured
        self.decoder = InputDecoder()
        self.recorder: rec.LiveRecorder | None = None
        self._recording_note: str | None = None
        self.recording_error: str | None = None  # the last recording that stopped on an error: why
        self._stop = asyncio.Event()
        self._exit_status = EX_OK
        self._exit_reason = ""
        self._tasks: dict[str, asyncio.Task] = {}
        self._task_deaths: deque[float] = deque()
        # the configured rate on a tty the host sets (the URL's own ?baud= wins); the simulated XM's
        # URL comes from its rig (_start)
        self._xm_url = with_default_baud(cfg.devices.transport, cfg.devices.baud)
        self._coil_url = cfg.coil.transport
        # the XM's phase, for arming: "down" -> "quiet" (in Config) -> "starting" -> "streaming"
        self._xm_phase = "down"
        self._xm_epoch = 0
        self._xm_cond: asyncio.Condition | None = None
        self._coil_counted: asyncio.Event | None = None
        self._coil_wants_count = False
        self._run_first_counter: int | None = None
        self._run_sample: tuple[int, int] | None = None  # (index, counter) of the latest sample of this run
        self._xm_streamed = False  # the current XM session reached streaming
        self._xm_info = None
        self._board_info = None
        self._coil_driver: CoilDriver | None = None
        self._alignment: _Alignment | None = None
        self._alignment_ready: asyncio.Event | None = None
        self.last_index: int | None = None
        self._last_source_index: int | None = None
        self._source_row: int | None = None
        self._dids: tuple[int, ...] | None = None
        self._mtx_alive: dict[int, bool] = {}
        self.battery_v: float | None = None
        self.board_status: BoardStatus | None = None
        self._faults: deque[tuple[float, str]] = deque(maxlen=8)
        self._open_coils: set[int] = set()  # reported open: re-tested (_open_coil_retest)
        self._streamed_once = False
        wd = watchdog_interval_s()
        self._wd_interval = None if wd is None else max(0.05, wd)
        self._wd_last = 0.0
        self._status_text = ""
        self._sim_hints: dict = {}
        self.options = pipeline_options(cfg)
        self._rates: dict[str, float] = {}
        self._side_tasks: set[asyncio.Task] = set()
        self._align_task: asyncio.Task | None = None
        self._coil_session_armed = False
        self.started_ns = 0

    # =================================================================================================
    # the synchronous data path
    # =================================================================================================
    def on_chunk(self, channel: str, data: bytes, t_ns: int) -> None:
        """Every chunk of every device, in the order the loop saw them (called by the taps)."""
        self.counters.chunks += 1
        r = self.recorder
        if r is not None:
            r.write_bytes(channel, t_ns, data)
        items = self.decoder.feed(channel, data, t_ns)
        if items:
            self._process(items, t_ns)

    def _process(self, items: list, t_ns: int) -> None:
        pipeline = self.pipeline
        for item in items:
            if isinstance(item, BusSample):
                self._on_sample(item)
            elif isinstance(item, PulseEvent):
                self.counters.pulses += 1
                if item.current_a > 0:
                    self._open_coils.discard(item.coil)  # current flows: back (the pipeline agrees)
            elif isinstance(item, CoilFault):
                self.counters.faults += 1
                self._fault(f"coil {item.kind.name.lower()}: {item.detail}")
                if item.kind == CoilFaultKind.OPEN_COIL and item.coil is not None:
                    self._open_coils.add(item.coil)
            if pipeline is None:
                continue
            pose = None
            try:
                # each pose goes out as soon as its segment is done, not after the sample's last one
                for pose in pipeline.feed_iter(item):
                    self._publish(pose, t_ns)
            except Exception as exc:  # a bug, or input the pipeline cannot take
                self._pipeline_error(exc, type(item).__name__)
            if pose is not None:
                # the source's pose after the sample's last segment: no segment's waits for it
                self._publish_source(pose)
        if pipeline is not None:
            self._run_deferred(pipeline)
            if self.smoother is not None:
                self._publish_smoothed()
        self._watchdog()

    def _publish_smoothed(self) -> None:
        """The smoothed poses that became final with this chunk (after the causal ones and the
        deferred work: they wait a horizon anyway)."""
        try:
            poses = self.smoother.ready()
        except Exception as exc:
            self._pipeline_error(exc, "smoothing")
            return
        if self.publisher is not None:
            for pose in poses:
                self.publisher.publish_pose(pose)

    def _run_deferred(self, pipeline: Pipeline) -> None:
        """The chunk's poses are out: do the work they did not wait for (demodulation, fixes)."""
        try:
            pipeline.run_deferred()
        except Exception as exc:
            self._pipeline_error(exc, "deferred work")

    def _pipeline_error(self, exc: Exception, item: str) -> None:
        """Counted, logged (the first three, then every 1000th), never silent; the data path goes on."""
        self.counters.pipeline_errors += 1
        if self.counters.pipeline_errors <= 3 or self.counters.pipeline_errors % 1000 == 0:
            self.log.error(
                "pipeline error",
                error=repr(exc),
                item=item,
                count=self.counters.pipeline_errors,
                traceback="".join(traceback.format_exception(exc)),
            )

    def _publish(self, pose: Pose, t_ns: int) -> None:
        self.counters.poses += 1
        pub = self.publisher
        if pub is not None:
            pub.publish_pose(pose)
        r = self.recorder
        if r is not None and r.include_poses:
            r.write_encoded_json(rec.POSES_CHANNEL, t_ns, encode_pose_json(pose))
        if self.on_pose is not None:
            self.on_pose(pose)

    def _publish_source(self, pose: Pose) -> None:
        """The source's pose of ``pose``'s sample, once per sample."""
        if self.publisher is not None and pose.index != self._last_source_index:
            self._last_source_index = pose.index
            self.publisher.publish_pose(source_pose(pose))

    def _on_sample(self, s: BusSample) -> None:
        c = self.counters
        c.samples += 1
        if self.last_index is not None and s.index - self.last_index > 1:
            c.gap_samples += s.index - self.last_index - 1
        self.last_index = s.index
        if self._xm_phase in ("starting", "streaming"):
            self._run_sample = (s.index, s.counter)
        if s.dids != self._dids:
            self._dids = s.dids
            src = int(self.cfg.devices.source_did)
            self._source_row = s.dids.index(src) if src in s.dids else None
            # an MTx that was on the bus and is no longer (it left; the XM re-initialised without it)
            for did in [d for d, ok in self._mtx_alive.items() if ok and d not in s.dids]:
                self._mtx_alive[did] = False
                if self.publisher is not None:
                    self.publisher.device_alive(f"mtx-{did:08X}", False)
                self.log.warning("MTx left the bus", did=f"{did:08X}", index=s.index)
        if not self._streamed_once:
            self._streamed_once = True
            if self.freeze_heap:
                asyncio.get_running_loop().call_later(HEAP_FREEZE_AFTER_S, self._freeze_heap, "streaming")
            self.notifier.status(f"streaming: {len(s.dids)} MTx at {self.cfg.devices.rate_hz:g} Hz")
            self.log.info("streaming", mtx=len(s.dids), index=s.index)
        # MTx liveliness: a row of NaN is a device that delivered nothing
        finite = np.isfinite(s.acc_mps2).all(axis=1)
        for did, ok in zip(s.dids, finite.tolist(), strict=True):
            if self._mtx_alive.get(did) != ok:
                self._mtx_alive[did] = ok
                if self.publisher is not None:
                    self.publisher.device_alive(f"mtx-{did:08X}", ok)
                if not ok:
                    self.log.warning("MTx delivers nothing", did=f"{did:08X}", index=s.index)
        a = self._alignment
        if (
            a is not None
            and self._source_row is not None
            and s.index >= a.armed.start_index - a.armed.schedule.period_samples
        ):
            a.index.append(s.index)
            a.mag.append(s.mag_norm[self._source_row].copy())
            if s.index >= a.end_index and self._alignment_ready is not None:
                self._alignment_ready.set()

    def _freeze_heap(self, stage: str) -> None:
        """Take the objects alive now out of the cyclic garbage collector's scans (gc.freeze).

        Why: a full collection walks every tracked object, and after start-up those are ~95,000 (the
        modules of numpy, scipy, zenoh and ours, nearly all immortal): 40-57 ms with the data path
        stopped, once every 20-60 s, the daemon's longest pause by far (p50 of its collections 0.3
        ms). Frozen, they are still freed when their last reference goes; only cycles among them are
        never collected, and they were made once. Twice: after start-up (collected first, before any
        device streams), and HEAP_FREEZE_AFTER_S into streaming, when the lazy imports of the first
        fixes are in (without a collection: the data path is running)."""
        if stage == "start-up":
            gc.collect()
        gc.freeze()
        self.log.info("heap frozen", stage=stage, objects=gc.get_freeze_count())

    def _watchdog(self) -> None:
        if self._wd_interval is None:
            return
        now = time.monotonic()
        if now - self._wd_last >= 0.5 * self._wd_interval:  # twice per interval: a late caller still in time
            self._wd_last = now
            self.notifier.watchdog()

    def _fault(self, text: str) -> None:
        """A fault event (shown for FAULT_SHOWN_S): a repeat moves the entry, it is not added twice
        (a link that fails on every retry would fill the list with one fault)."""
        for entry in [e for e in self._faults if e[1] == text]:
            self._faults.remove(entry)
        self._faults.append((time.monotonic(), text))

    def _conditions(self) -> list[str]:
        """Faults that hold now, whatever their age: shown until they clear (an event's entry expires
        after FAULT_SHOWN_S, but an XM still down or a coil still open is still a fault)."""
        out = [f"{name}: {d.reason}" for name, d in self.devices.items()
               if d.state in ("lost", "down") and d.reason]
        out += [f"mtx-{did:08X}: delivers nothing" for did, ok in self._mtx_alive.items()
                if ok is False and self.devices["xm"].state == "streaming"]
        if self.pipeline is not None:
            out += [f"coil {'XYZ'[c]}: " + ("open (the board reported it); tracking on the other coils, the "
                    f"coil re-tested every {OPEN_COIL_RETEST_S:g} s" if c in self._open_coils else
                    "over current (the board switched it off); tracking on the other coils until a restart")
                    for c in sorted(self.pipeline.failed_coils)]
            out += [f"coil silent: coil {'XYZ'[c]} reported firing, but no field is heard"
                    for c in sorted(self.pipeline.silent_coils)]
            out += [
                f"segment {name}: on the far side of the configured [magnetic] hemisphere, as its motion "
                "showed (now tracked there); configure the side it is on"
                for name, st in self.pipeline.segment_stats().items() if st.hemisphere_sign < 0]
        return out

    def _listener_error(self, exc: BaseException, channel: str) -> None:
        self.counters.listener_errors += 1
        if self.counters.listener_errors <= 3:
            self.log.error(
                "error processing device bytes",
                channel=channel,
                error=repr(exc),
                traceback="".join(traceback.format_exception(exc)),
            )

    async def _open_tapped(self, url: str, channels: tuple[str, str]) -> Tap:
        inner = await open_transport(url)
        for note in getattr(inner, "notes", ()):  # a line setting the port refused (drivers.transport)
            self.log.warning("device line", channel=channels[0], url=url, note=note)
        return Tap(inner, channels[0], channels[1], [self.on_chunk], on_error=self._listener_error)

    # =================================================================================================
    # life cycle
    # =================================================================================================
    async def run(self) -> int:
        """Run until SIGTERM/SIGINT, ``duration_s``, or a fatal error; returns the exit status."""
        loop = asyncio.get_running_loop()
        self._xm_cond = asyncio.Condition()
        self._coil_counted = asyncio.Event()
        self._alignment_ready = asyncio.Event()
        self.started_ns = time.monotonic_ns()
        installed = []
        for sig, handler in (
            (signal.SIGTERM, self.request_stop),
            (signal.SIGINT, self.request_stop),
            (signal.SIGHUP, self.request_reload),
        ):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, handler)
                installed.append(sig)
        try:
            await self._start()
            # READY once the daemon serves (zenoh up, status answering), not at the first sample: an XM
            # switched on later (Bluetooth) or unplugged at boot is waited for with back-off, where a
            # READY at streaming made systemd kill and restart the daemon every TimeoutStartSec (its
            # zenoh session, status and liveliness flapping) and held multi-user.target back
            self.notifier.ready(f"starting: opening devices (Xbus Master {self._xm_url})")
            self._spawn("xm", self._xm_loop)
            self._spawn("coil", self._coil_loop)
            self._spawn("status", self._status_loop)
            await self._supervise()
        except ServiceError as exc:
            self._exit_status, self._exit_reason = exc.exit_status, str(exc)
        finally:
            await self._shutdown()
            for sig in installed:
                with contextlib.suppress(Exception):
                    loop.remove_signal_handler(sig)
        if self._exit_status != EX_OK:
            self.log.error("stopped", reason=self._exit_reason, exit_status=self._exit_status)
        return self._exit_status

    def request_stop(self, reason: str = "signal") -> None:
        if not self._stop.is_set():
            self.log.info("stopping", reason=reason)
            self.notifier.stopping()
            self._stop.set()

    def request_reload(self) -> None:
        task = asyncio.get_running_loop().create_task(self.reload(), name="reload")
        self._side_tasks.add(task)  # a reference, or the loop may drop the task half-way
        task.add_done_callback(self._side_tasks.discard)

    async def _start(self) -> None:
        cfg = self.cfg
        if cfg.simulated:
            from tracker.simrig import SimRig

            self.rig = SimRig(cfg)
            await self.rig.start()
            self._xm_url, self._coil_url = self.rig.xm_url, self.rig.coil_url
            self._sim_hints = {
                "source_imu_offset_m": tuple(self.rig.scenario.source.imu_offset_m),
                "hemisphere": self.rig.hemisphere(),
            }
            self.log.info(
                "simulated devices",
                scenario=self.rig.scenario.name,
                seed=self.rig.seed,
                xm=self._xm_url,
                coil=self._coil_url,
            )
        self.options = pipeline_options(cfg, **self._sim_hints)
        if self.track:
            self.pipeline = build_pipeline(cfg, self.options)
            if cfg.tracking.smoothed_lag_s is not None:
                from tracker.smoothing import LIVE_HORIZON_S, LIVE_WINDOW_S, SmoothedRun

                self.smoother = SmoothedRun(self.pipeline, window_s=LIVE_WINDOW_S,
                                            lag_s=cfg.tracking.smoothed_lag_s, horizon_s=LIVE_HORIZON_S)
            from tracker.publisher import PublisherError, ZenohPublisher

            try:
                self.publisher = ZenohPublisher(cfg.zenoh, cfg.segment_names, config_json=config_to_dict(cfg),
                                                smoothed=self.smoother is not None)
            except PublisherError as exc:
                raise ServiceError(str(exc), EX_UNAVAILABLE) from None
            self.log.info(
                "zenoh",
                mode=cfg.zenoh.mode,
                listen=list(cfg.zenoh.listen),
                connect=list(cfg.zenoh.connect),
                keys=f"{self.publisher.base}/*/pose",
            )
        self._start_recording_if_configured()
        if self.freeze_heap:
            self._freeze_heap("start-up")

    # -- recording ------------------------------------------------------------------------------------
    def _recording_wanted(self) -> Path | None:
        if self.record_path is not None:
            return self.record_path
        if self.record_dir is not None:
            return rec.new_recording_path(self.record_dir, self.cfg.zenoh.subject)
        if self.cfg.recording.enabled:
            return rec.new_recording_path(self.cfg.recording.directory, self.cfg.zenoh.subject)
        return None

    def _start_recording_if_configured(self) -> None:
        path = self._recording_wanted()
        if path is not None and self.recorder is None:
            self.start_recording(path)

    def recording_metadata(self) -> dict:
        cfg = self.cfg
        names = list(cfg.segment_names)
        options = self.options
        meta = {
            "kind": "daemon" if self.rig is None else "daemon-simulated",
            "command": self.command,
            "rate_hz": cfg.devices.rate_hz,
            "frame": FRAME,
            "dids": [int(cfg.devices.source_did), *(int(d) for d in cfg.devices.segments)],
            "imu_names": [SOURCE_SEGMENT, *names],
            "source_imu": SOURCE_SEGMENT,
            "sensors": names,
            "source_imu_offset_m": list(options.source_imu_offset_m),
            "pipeline_options": options_to_json(options),
            "config": config_to_dict(cfg),
            "config_source": cfg.source,
            "channels": {
                rec.XM_CHANNEL: "raw, from the XM",
                rec.XM_HOST_CHANNEL: "raw, host to the XM",
                rec.COIL_CHANNEL: "raw, from the coil board",
                rec.COIL_HOST_CHANNEL: "raw, host to the board",
                COIL_ALIGNMENT_CHANNEL: "json {offset_samples}",
                DECODER_STATE_CHANNEL: "json: the decoders' state, first in a part that starts mid-session",
                rec.POSES_CHANNEL: "json poses",
            },
        }
        if self.rig is not None:
            meta.update(self.rig.metadata())
        return meta

    def start_recording(self, path: Path) -> None:
        r = rec.LiveRecorder(
            path,
            self.recording_metadata(),
            rotate_bytes=int(self.cfg.recording.rotate_mb * 1024 * 1024),
            include_poses=self.cfg.recording.include_poses and self.track,
            attachments={"config.toml": dumps(self.cfg).encode()},
            part_preamble=self._decoder_state_preamble,
        )
        if not r.active:
            self.log.error("recording failed to start", path=str(path), reason=r.error)
            self._recording_note = r.status
            self.recording_error = r.error
            return
        self.recorder = r
        self._recording_note = None
        self._record_device_identities()
        self.log.info("recording", path=str(path))

    def _decoder_state_preamble(self) -> list[tuple[str, dict]]:
        """What a recording's part begins with (LiveRecorder part_preamble): the decoders' state, once
        they know any. A recording begun mid-session (a reload) and every later part of a rotated one
        lack the start-up exchange that set the decoders up; replay takes the state over there."""
        state = self.decoder.state()
        return [(DECODER_STATE_CHANNEL, state)] if any(v is not None for v in state.values()) else []

    def stop_recording(self, why: str = "stopped") -> None:
        r, self.recorder = self.recorder, None
        if r is not None:
            r.close()
            # a write error stays the recording's story: tracker record exits non-zero on it
            self._recording_note = r.status if r.error else f"{why}: {', '.join(str(p) for p in r.paths)}"
            if r.error:
                self.recording_error = r.error
            self.log.info("recording closed", paths=[str(p) for p in r.paths], messages=r.messages)

    def _record_device_identities(self) -> None:
        r = self.recorder
        if r is None:
            return
        devices = {}
        if self._xm_info is not None:
            devices["xm_did"] = f"{self._xm_info.master_did:08X}"
            devices["mtx_dids"] = [f"{d:08X}" for d in self._xm_info.dids]
        if self._board_info is not None:
            b = self._board_info
            devices["coil_serial"] = f"{b.serial:08X}"
            devices["coil_firmware"] = ".".join(map(str, b.firmware))
            devices["coil_protocol"] = ".".join(map(str, b.protocol))
        if devices:
            r.add_metadata("devices", devices)

    # -- reload -----------------------------------------------------------------------------------------
    async def reload(self) -> None:
        """SIGHUP: re-read the configuration; apply logging and recording, report the rest."""
        try:
            new = load_config(self.config_path)
        except ConfigError as exc:
            self.log.error("reload refused: invalid configuration, keeping the running one", error=str(exc))
            return
        old = self.cfg
        if new.logging != old.logging:
            configure_logging(new.logging.level, new.logging.format)
            self.log = get_logger("service", subject=old.zenoh.subject)
        restart_needed = [
            f.name
            for f in dataclasses.fields(new)
            if f.name not in ("logging", "recording") and getattr(new, f.name) != getattr(old, f.name)
        ]
        self.cfg = dataclasses.replace(old, logging=new.logging, recording=new.recording)
        if self.record_dir is None and self.record_path is None:
            r = self.recorder
            moved = new.recording.directory != old.recording.directory
            if r is not None and (not new.recording.enabled or moved or not r.active):
                # a recording that stopped on a write error (disk full) is started anew by a reload
                self.stop_recording("stopped by reload")
            elif r is not None:
                r.rotate_bytes = int(new.recording.rotate_mb * 1024 * 1024)
                r.include_poses = new.recording.include_poses and self.track
            if new.recording.enabled and self.recorder is None:
                self.start_recording(rec.new_recording_path(new.recording.directory, old.zenoh.subject))
        if self.publisher is not None:
            self.publisher.set_config(config_to_dict(self.cfg))
        self.log.info(
            "configuration reloaded", applied=["logging", "recording"], needs_restart=restart_needed or None
        )

    # -- supervision --------------------------------------------------------------------------------------
    def _spawn(self, name: str, fn) -> None:
        self._tasks[name] = asyncio.get_running_loop().create_task(fn(), name=name)

    async def _supervise(self) -> None:
        deadline = None if self.duration_s is None else time.monotonic() + self.duration_s
        stop_wait = asyncio.ensure_future(self._stop.wait())
        finished = None
        if self.rig is not None and not self.cfg.simulation.loop:
            finished = asyncio.ensure_future(self.rig.finished.wait())
        try:
            while not self._stop.is_set():
                timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
                waiting = {stop_wait, *self._tasks.values()} | ({finished} if finished else set())
                done, _ = await asyncio.wait(waiting, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
                if deadline is not None and time.monotonic() >= deadline:
                    self.request_stop(f"--duration {self.duration_s:g} s elapsed")
                    break
                if finished is not None and finished in done:
                    self.request_stop("the scenario ended (simulation.loop = false)")
                    break
                for name, task in list(self._tasks.items()):
                    if task in done and not self._stop.is_set():
                        self._task_died(name, task)
        finally:
            stop_wait.cancel()
            if finished is not None:
                finished.cancel()

    def _task_died(self, name: str, task: asyncio.Task) -> None:
        exc = None if task.cancelled() else task.exception()
        now = time.monotonic()
        self._task_deaths.append(now)
        while self._task_deaths and now - self._task_deaths[0] > RESTART_WINDOW_S:
            self._task_deaths.popleft()
        self.counters.task_restarts += 1
        tb = "".join(traceback.format_exception(exc)) if exc is not None else "returned"
        self.log.error("task died", task=name, error=repr(exc), traceback=tb)
        if len(self._task_deaths) > MAX_RESTARTS:
            raise ServiceError(
                f"task {name!r} died {len(self._task_deaths)} times within {RESTART_WINDOW_S:g} s; "
                f"last: {exc!r}"
            )
        fn = {"xm": self._xm_loop, "coil": self._coil_loop, "status": self._status_loop}[name]
        self._spawn(name, fn)

    async def _shutdown(self) -> None:
        """Coils off and XM to Config (bounded), then recording, zenoh and the simulated rig."""
        self._stop.set()
        status_put = time.monotonic()
        if self.publisher is not None:
            # subscribers see "stopping" before the liveliness tokens go (the status loop is cancelled
            # below, and its last status said "streaming")
            try:
                self.publisher.publish_status(self.status())
            except Exception as exc:
                self.log.warning("last status not published", error=repr(exc))
        for t in list(self._side_tasks):
            t.cancel()  # a reload half-way must not start a recording after the stop
        tasks = list(self._tasks.values())
        # coil first: cancelling its task runs CoilDriver.close() (STOP, acknowledged) in the task
        for name in ("coil", "xm", "status"):
            t = self._tasks.get(name)
            if t is not None:
                t.cancel()
        if tasks:
            done, pending = await asyncio.wait(tasks, timeout=STOP_BUDGET_S)
            for t in pending:
                self.log.warning("task did not stop in time", task=t.get_name())
                t.cancel()  # again: one that caught the first cancellation (a wait that ate it) ends now
            if pending:
                await asyncio.wait(pending, timeout=0.5)
            for t in done:
                if not t.cancelled() and t.exception() is not None:
                    self.log.error("task failed while stopping", task=t.get_name(), error=repr(t.exception()))
        self.stop_recording("closed at stop")
        if self.publisher is not None:
            await asyncio.sleep(max(0.0, status_put + FINAL_STATUS_GRACE_S - time.monotonic()))
            try:
                self.publisher.close()  # liveliness withdrawn, publishers undeclared, session closed
            except Exception as exc:
                self.log.warning("zenoh close failed", error=repr(exc))
            self.publisher = None
        if self.rig is not None:
            await self.rig.stop()
        self.notifier.close()
        self.log.info(
            "stopped",
            samples=self.counters.samples,
            poses=self.counters.poses,
            uptime_s=round((time.monotonic_ns() - self.started_ns) / 1e9, 3),
        )

    # =================================================================================================
    # devices
    # =================================================================================================
    def _set_state(self, device: str, state: str, reason: str = "") -> None:
        d = self.devices[device]
        if d.state == state and d.reason == reason:
            return
        level = self.log.warning if state in ("lost", "down") and d.state == "streaming" else self.log.info
        d.state, d.reason = state, reason
        level("device state", device=device, state=state, reason=reason or None)
        if self.publisher is not None:
            self.publisher.device_alive(device, state in ("streaming", "armed"))
            if device == "xm":
                # the MTx are heard only through a streaming XM: their tokens go with it, and come back
                # with it for those its samples still carry (the sample path withdraws the others)
                for did, ok in self._mtx_alive.items():
                    if ok:
                        self.publisher.device_alive(f"mtx-{did:08X}", state == "streaming")
        self._status_text = ", ".join(f"{k} {v.state}" for k, v in self.devices.items())
        self.notifier.status(self._status_text)
        if state in ("lost", "down") and reason:
            self._fault(f"{device}: {reason}")

    async def _set_xm_phase(self, phase: str, epoch_step: int = 0) -> None:
        assert self._xm_cond is not None
        async with self._xm_cond:
            self._xm_phase = phase
            self._xm_epoch += epoch_step
            self._xm_cond.notify_all()

    async def _wait_xm(self, predicate, timeout: float | None = None) -> bool:
        """Wait until ``predicate()`` holds. Phase changes notify; the sample path (synchronous, it cannot
        notify) updates what the predicate reads too, so it is also re-checked every 50 ms."""
        assert self._xm_cond is not None
        deadline = None if timeout is None else time.monotonic() + timeout
        async with self._xm_cond:
            while not predicate():
                left = 0.05 if deadline is None else min(0.05, deadline - time.monotonic())
                if left <= 0:
                    return False
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(left):
                        await self._xm_cond.wait()
            return True

    async def _backoff(self, device: str, attempt: int) -> None:
        delay = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
        end = time.monotonic() + delay
        while time.monotonic() < end:
            self._watchdog()  # the reconnect loop is alive: the process is not stuck
            await asyncio.sleep(min(0.25, max(0.0, end - time.monotonic())))

    # -- Xbus Master -------------------------------------------------------------------------------------
    async def _xm_loop(self) -> None:
        attempt = 0
        while not self._stop.is_set():
            self._set_state("xm", "opening")
            try:
                transport = await self._open_tapped(self._xm_url, XM_CHANNELS)
            except TransportError as exc:
                self._set_state("xm", "down", str(exc))
                await self._backoff("xm", attempt)
                attempt += 1
                continue
            xm = XbusMaster(
                transport,
                rate_hz=self.cfg.devices.rate_hz,
                data_timeout_s=1.0,
                reopen=lambda url: self._open_tapped(url, XM_CHANNELS),
            )
            self._xm_streamed = False
            try:
                await self._xm_session(xm)
            except (XbusError, TransportError, OSError) as exc:
                self._set_state("xm", "lost", str(exc))
            finally:
                await self._xm_close(xm)
            if self._stop.is_set():
                break
            self.devices["xm"].reconnects += 1
            # a session that streamed was a good one, whatever ended it (a lost link always ends one
            # with an exception): start the back-off again from its shortest step
            attempt = 0 if self._xm_streamed else attempt + 1
            await self._backoff("xm", attempt)

    async def _xm_session(self, xm: XbusMaster) -> bool:
        self._set_state("xm", "configuring")
        await xm.goto_config()
        # the XM is quiet (no sync edges): let the coil task read the board's count for an exact ARM
        self._run_first_counter = None
        self._run_sample = None
        assert self._coil_counted is not None
        self._coil_counted.clear()
        await self._set_xm_phase("quiet", epoch_step=1)
        if self._coil_wants_count:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.5):
                    await self._coil_counted.wait()
        await self._set_xm_phase("starting")
        info = await xm.start()
        self._xm_info = info
        cfg = self.cfg.devices
        found = set(info.dids)
        if int(cfg.source_did) not in found:
            raise XbusError(
                f"the source MTx {cfg.source_did} (devices.source_did) is not on the bus; found "
                + ", ".join(f"{d:08X}" for d in info.dids)
            )
        missing = [f"{d}" for d in cfg.segments if int(d) not in found]
        if missing or len(info.dids) != cfg.expected_mtx:
            self.log.warning(
                "bus differs from the configuration",
                found=[f"{d:08X}" for d in info.dids],
                missing=missing or None,
                expected_mtx=cfg.expected_mtx,
            )
        if info.bus_power_switched_on:
            self.log.warning("the XM's bus power was off: switched on", mtx=len(info.dids))
        if info.error_mode is None:
            self.log.warning(
                "the XM did not take SetErrorMode 1 (refused or unanswered)",
                detail="a missed sampling instant then sends an Error (counted, the stream goes on) "
                "or ends the measurement (the data timeout restarts the bus)",
            )
        self._record_device_identities()
        first = True
        async for s in xm.samples():
            if first:
                first = False
                self._run_first_counter = s.counter
                self._xm_streamed = True
                await self._set_xm_phase("streaming")
                self._set_state("xm", "streaming", f"{len(info.dids)} MTx, XM {info.master_did:08X}")
        return not first

    async def _xm_close(self, xm: XbusMaster) -> None:
        await self._set_xm_phase("down")
        try:
            if self._stop.is_set():
                # a short, single attempt: SIGTERM must finish within 2 s
                xm.retries, xm.ack_timeout_s = 1, 0.4
            with contextlib.suppress(XbusError, TransportError, OSError, TimeoutError):
                await asyncio.wait_for(xm.stop(), 1.0)
        except asyncio.CancelledError:
            pass
        finally:
            with contextlib.suppress(TransportError, OSError):
                await xm.close()
        self._set_state(
            "xm",
            "stopped" if self._stop.is_set() else "down",
            "" if self._stop.is_set() else self.devices["xm"].reason,
        )

    # -- coil board ---------------------------------------------------------------------------------------
    async def _coil_loop(self) -> None:
        attempt = 0
        schedule = self.cfg.schedule
        while not self._stop.is_set():
            self._set_state("coil", "opening")
            try:
                transport = await self._open_tapped(self._coil_url, COIL_CHANNELS)
            except TransportError as exc:
                self._set_state("coil", "down", str(exc))
                await self._backoff("coil", attempt)
                attempt += 1
                continue
            drv = CoilDriver(transport, schedule, keepalive_s=self.cfg.coil.keepalive_s)
            self._coil_driver = drv
            self._coil_wants_count = True  # an XM starting now waits (briefly) for the board's count
            self._coil_session_armed = False
            try:
                await self._coil_session(drv)
            except ScheduleError as exc:
                # the board cannot run the configured schedule: retrying will not help quickly
                self._set_state("coil", "down", f"schedule refused: {exc}")
                attempt = len(BACKOFF_S)
            except (CoilBoardError, TransportError, OSError, TimeoutError) as exc:
                self._set_state("coil", "lost", str(exc))
            finally:
                self._coil_wants_count = False
                self._coil_driver = None
                self._alignment = None
                await self._coil_close(drv)
            if self._stop.is_set():
                break
            self.devices["coil"].reconnects += 1
            attempt = 0 if self._coil_session_armed else attempt + 1
            await self._backoff("coil", attempt)

    async def _coil_close(self, drv: CoilDriver) -> None:
        try:
            await asyncio.wait_for(drv.close(), 1.0)  # STOP (coils off), acknowledged if the board answers
        except (asyncio.CancelledError, TimeoutError, CoilBoardError, TransportError, OSError):
            with contextlib.suppress(TransportError, OSError):
                await drv.transport.close()
        self._set_state(
            "coil",
            "stopped" if self._stop.is_set() else "down",
            "" if self._stop.is_set() else self.devices["coil"].reason,
        )

    async def _coil_session(self, drv: CoilDriver) -> None:
        """Open, then arm per XM run and watch the events until the link goes (always ends raising, but
        for a stop requested while it opened)."""
        self._set_state("coil", "configuring")
        self._board_info = await drv.open()
        if self._stop.is_set():
            return  # SIGTERM came during the HELLO/CONFIGURE exchange: arm nothing (the caller STOPs)
        self._record_device_identities()
        loop = asyncio.get_running_loop()
        events = loop.create_task(self._coil_events(drv), name="coil-events")
        arming = loop.create_task(self._coil_arming(drv), name="coil-arming")
        retest = loop.create_task(self._open_coil_retest(drv), name="coil-retest")
        try:
            done, _ = await asyncio.wait({events, arming}, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t is events and t.exception() is None:
                    raise CoilBoardError(f"{drv.transport.url}: link lost")
                t.result()  # arming ends only by raising; events raises when the board must restart
        finally:
            for t in (events, arming, retest):
                t.cancel()
            for t in (events, arming, retest):
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t

    async def _coil_events(self, drv: CoilDriver) -> None:
        async for ev in drv.events():
            if isinstance(ev, BoardNeedsRestart):
                # it reset, or stopped itself while the link was down: the session starts again
                # (HELLO, CONFIGURE, ARM; COIL_PROTOCOL.md section 7)
                self._fault(f"coil board: {ev.reason}; starting it again")
                raise CoilBoardError(f"{drv.transport.url}: {ev.reason}")
            if isinstance(ev, BoardStatus):
                self.board_status = ev
                self.battery_v = ev.battery_v
            elif isinstance(ev, CoilFault) and ev.index == -1:
                # faults of the link, from the driver (board-reported ones come through the decoder)
                self._fault(f"coil link: {ev.detail}")
                if ev.kind == CoilFaultKind.KEEPALIVE_TIMEOUT:
                    # the board does not answer: it stops firing by itself once its keep-alive lapses;
                    # say so, and command the coils off in case it hears us but cannot answer
                    self._set_state("coil", "lost", "the board does not answer; tracking goes on inertially")
                    with contextlib.suppress(Exception):
                        await asyncio.wait_for(drv.stop(), 0.5)

    async def _open_coil_retest(self, drv: CoilDriver) -> None:
        """Clear an open coil's latched fault every OPEN_COIL_RETEST_S (COIL_PROTOCOL.md 0x07): a
        connector re-seated brings the coil back without a restart (its next pulse carries current;
        the pipeline takes it back then), one still open latches and reports again at its next pulse.
        Open coils only: no current flows in one, where an over-current (a short) stays off until
        the daemon restarts."""
        while True:
            await asyncio.sleep(OPEN_COIL_RETEST_S)
            coils = set(self._open_coils)
            if not coils:
                continue
            with contextlib.suppress(CoilBoardError, TransportError, TimeoutError):
                await drv.clear_open_coils(coils)
                self.log.info("open coil re-tested", coils=["XYZ"[c] for c in sorted(coils)])

    async def _coil_arming(self, drv: CoilDriver) -> None:
        """Arm the board for every XM run (epoch); exact while the XM is quiet, else from the index.
        The offset check of each arm runs beside it, so an XM restart is never kept waiting."""
        try:
            await self._arming_loop(drv)
        finally:
            if self._align_task is not None:
                self._align_task.cancel()
                self._align_task = None

    async def _arming_loop(self, drv: CoilDriver) -> None:
        armed_epoch: int | None = None
        align: asyncio.Task | None = None
        while True:
            self._coil_wants_count = True
            await self._wait_xm(
                lambda: (
                    self._xm_phase == "quiet"
                    or (self._xm_phase == "streaming" and self._xm_epoch != armed_epoch)  # noqa: B023
                )
            )
            epoch = self._xm_epoch
            if self._xm_phase == "quiet":
                if drv.armed is not None:
                    await drv.stop()
                    self._set_state("coil", "configured", "XM restarting")
                status = await drv.read_status()
                still_quiet = self._xm_phase == "quiet" and self._xm_epoch == epoch
                assert self._coil_counted is not None
                self._coil_counted.set()
                self._coil_wants_count = False
                ok = await self._wait_xm(
                    lambda: (
                        self._xm_epoch != epoch  # noqa: B023 (awaited at once, inside the iteration)
                        or (
                            self._xm_phase == "streaming"
                            and self._run_sample is not None
                            and self._run_first_counter is not None
                        )
                    )
                )
                if not (ok and still_quiet and self._xm_epoch == epoch and self._xm_phase == "streaming"):
                    continue
                index, counter = self._run_sample
                edges = (counter - self._run_first_counter) & 0xFFFF  # edges since the run's first sample
                armed = await drv.arm(reference=(status.sync_count + 1 + edges, index))
                how = "exact"
            else:
                if drv.armed is not None:
                    await drv.stop()
                if self.last_index is None:  # no decoded sample yet (the stream's layout unknown)
                    await asyncio.sleep(0.05)
                    continue
                armed = await drv.arm(now_index=self.last_index)
                how = "from the latest index"
            armed_epoch = epoch
            self._coil_wants_count = False
            self._coil_session_armed = True
            self._set_state("coil", "armed", f"first pulse at sample {armed.start_index} ({how})")
            if align is not None:
                align.cancel()
            align = asyncio.get_running_loop().create_task(
                self._check_alignment(drv, armed, epoch), name="coil-alignment"
            )
            self._align_task = align

    async def _check_alignment(self, drv: CoilDriver, armed: ScheduleArmed, epoch: int) -> None:
        """Gather the source magnetometer over a few cycles; apply a confident non-zero offset."""
        sch = armed.schedule
        assert self._alignment_ready is not None
        self._alignment_ready.clear()
        self._alignment = _Alignment(
            armed, armed.start_index + ALIGNMENT_CYCLES * sch.period_samples + sch.pulse_samples + 12
        )
        wait_s = (self._alignment.end_index - (self.last_index or 0)) / sch.rate_hz + 2.0
        try:
            async with asyncio.timeout(max(1.0, wait_s)):
                await self._alignment_ready.wait()
        except TimeoutError:
            self._alignment = None
            return
        a, self._alignment = self._alignment, None
        if a is None or self._xm_epoch != epoch or drv.armed is None:
            return
        idx = np.asarray(a.index)
        keep = np.concatenate([[True], np.diff(idx) > 0])
        self.counters.alignment_checks += 1
        try:
            result = await asyncio.to_thread(
                check_alignment, idx[keep], np.asarray(a.mag)[keep], sch, armed.start_index
            )
        except ValueError as exc:
            self.log.warning("alignment check impossible", error=str(exc))
            return
        self.log.info(
            "alignment check",
            offset_samples=result.offset_samples,
            confident=result.confident,
            margin_sigma=round(result.margin_sigma, 1),
            pulses=result.n_pulses,
        )
        if not result.confident or result.offset_samples == 0 or self._xm_epoch != epoch:
            return
        # no await from here: the driver, the recording and the decoder take the correction at one point
        if drv.apply_alignment(result):
            self.counters.alignments_applied += 1
            data = b'{"offset_samples":%d}' % result.offset_samples
            t_ns = time.monotonic_ns()
            r = self.recorder
            if r is not None:
                r.write_encoded_json(COIL_ALIGNMENT_CHANNEL, t_ns, data)
            items = self.decoder.feed(COIL_ALIGNMENT_CHANNEL, data, t_ns)
            if items:
                self._process(items, t_ns)
            self.log.warning("coil alignment corrected", offset_samples=result.offset_samples)

    # =================================================================================================
    # status
    # =================================================================================================
    def status(self) -> Status:
        cfg = self.cfg
        now = time.monotonic()
        devices = {name: d.state for name, d in self.devices.items()}
        for did in (int(cfg.devices.source_did), *(int(d) for d in cfg.devices.segments)):
            alive = self._mtx_alive.get(did)
            if alive is None:
                devices[f"mtx-{did:08X}"] = "absent"
            elif self.devices["xm"].state != "streaming":
                devices[f"mtx-{did:08X}"] = "stale"  # no word from any MTx while the XM does not stream
            else:
                devices[f"mtx-{did:08X}"] = "streaming" if alive else "lost"
        xs = self.decoder.xm
        counters = {
            "samples": self.counters.samples,
            "gap_samples": xs.counters.gaps,
            "gap_events": xs.counters.gap_events,
            "checksum_failures": xs.decoder.checksum_failures,
            "bytes_skipped": xs.decoder.bytes_skipped,
            "duplicates": xs.counters.duplicates,
            "poses": self.counters.poses,
            "pulses": self.counters.pulses,
            "coil_faults": self.counters.faults,
            "pipeline_errors": self.counters.pipeline_errors,
            "xm_reconnects": self.devices["xm"].reconnects,
            "coil_reconnects": self.devices["coil"].reconnects,
            "alignments_applied": self.counters.alignments_applied,
            "task_restarts": self.counters.task_restarts,
        }
        if self.pipeline is not None:
            stats = self.pipeline.segment_stats().values()
            counters["updates_accepted"] = sum(s.updates_accepted for s in stats)
            counters["rejected_updates"] = sum(s.updates_rejected for s in stats)
            counters["fixes_failed"] = sum(s.fixes_failed for s in stats)
            counters["compass_disturbed_samples"] = sum(s.compass_disturbed_samples for s in stats)
        if self.recorder is not None:
            counters["recorded_messages"] = self.recorder.messages
        conditions = self._conditions()
        faults = tuple(conditions) + tuple(
            text for t, text in reversed(self._faults) if now - t < FAULT_SHOWN_S and text not in conditions
        )
        states = {d.state for d in self.devices.values()}
        if self._stop.is_set():
            state = "stopping"
        elif self.devices["xm"].state == "streaming" and self.devices["coil"].state == "armed":
            state = "streaming"
        elif "streaming" in states:
            state = "degraded"
        else:
            state = "starting" if self.counters.samples == 0 else "degraded"
        recording = self.recorder.status if self.recorder is not None else self._recording_note
        return Status(
            subject=cfg.zenoh.subject,
            state=state,
            index=self.last_index or 0,
            time_s=(self.last_index or 0) / cfg.devices.rate_hz,
            devices=devices,
            rates_hz=dict(self._rates),
            counters=counters,
            battery_v=self.battery_v,
            faults=faults,
            recording=recording,
            host_time_ns=time.monotonic_ns(),
        )

    async def _status_loop(self) -> None:
        last = time.monotonic()
        prev = (self.counters.samples, self.counters.poses, self.counters.pulses)
        next_summary = last + SUMMARY_S
        rec_error = None
        while True:
            await asyncio.sleep(STATUS_S)
            now = time.monotonic()
            dt = max(1e-6, now - last)
            cur = (self.counters.samples, self.counters.poses, self.counters.pulses)
            n_seg = max(1, len(self.cfg.devices.segments))
            self._rates = {
                "mtdata": round((cur[0] - prev[0]) / dt, 2),
                "poses_per_segment": round((cur[1] - prev[1]) / dt / n_seg, 2),
                "pulses": round((cur[2] - prev[2]) / dt, 2),
            }
            last, prev = now, cur
            r = self.recorder
            if r is not None:
                r.tick()
                if r.error is not None and r.error != rec_error:
                    rec_error = r.error
                    self.log.error("recording stopped; tracking goes on", reason=r.error)
                    self.notifier.status(f"recording stopped: {r.error}")
            st = self.status()
            if self.publisher is not None:
                self.publisher.publish_status(st)
            if now >= next_summary:
                next_summary = now + SUMMARY_S
                c = st.counters
                self.log.info(
                    "summary",
                    state=st.state,
                    index=st.index,
                    rates_hz=st.rates_hz,
                    gaps=c["gap_samples"],
                    checksum_failures=c["checksum_failures"],
                    rejected_updates=c.get("rejected_updates"),
                    pipeline_errors=c["pipeline_errors"],
                    battery_v=st.battery_v,
                    faults=list(st.faults) or None,
                    recording=st.recording,
                )
            if self.counters.samples == 0 or self.devices["xm"].state != "streaming":
                # nothing streams (yet, or while the XM reconnects and starts again): the loop itself
                # is alive. Only a streaming XM's samples ping, so a stuck pipeline still trips
                # the watchdog (until 2026-12-24 an XM restart went 4-11 s without a ping against
                # WatchdogSec = 5: systemd killed a daemon that was reconnecting)
                self._watchdog()


def describe_exit(status: int) -> str:
    return {
        EX_OK: "ok",
        EX_SOFTWARE: "internal error",
        EX_UNAVAILABLE: "zenoh unavailable",
        78: "configuration",
    }.get(status, str(status))
