"""Raw device bytes -> pipeline inputs -> poses: one function for the live daemon and for replay.

:class:`InputDecoder` is fed every chunk of bytes read from or written to a device, on its recording
channel, in the order they happened. The daemon feeds it from its transport taps, replay from the
recording file; the pipeline sees the same inputs in the same order either way, so a replay gives the
live run's poses bit for bit (the pipeline itself reads no clock).

Channels (drivers/RECORDING_FORMAT.md): ``xbus_master`` (bytes from the XM), ``coil_host`` (bytes the
host sent to the coil board), ``coil_board`` (bytes from it), and the json channel
``coil_alignment`` (``{"offset_samples": n}``, an alignment correction the daemon applied), and
``decoder_state`` (json, :meth:`InputDecoder.state`: first in a recording that started mid-session and
in every later part of a rotated one, so its bytes decode without the start-up exchange before them).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path

from drivers.coil_stream import CoilEventStream
from drivers.recording import RecordingReader
from drivers.xbus_stream import XbusSampleStream
from tracker.pipeline import DEFAULT_METHOD, Pipeline, PipelineOptions, method_options, without_method
from tracker.pose import Pose
from tracker.simulation.profiles import PROFILES, get_profile

XM_CHANNEL = "xbus_master"
COIL_HOST_CHANNEL = "coil_host"
COIL_BOARD_CHANNEL = "coil_board"
COIL_ALIGNMENT_CHANNEL = "coil_alignment"
DECODER_STATE_CHANNEL = "decoder_state"
INPUT_CHANNELS = (XM_CHANNEL, COIL_HOST_CHANNEL, COIL_BOARD_CHANNEL, COIL_ALIGNMENT_CHANNEL,
                  DECODER_STATE_CHANNEL)


class InputDecoder:
    """Chunks of device bytes, by channel, -> BusSample / ScheduleArmed / PulseEvent / CoilFault."""

    def __init__(self) -> None:
        self.xm = XbusSampleStream()
        self.coil = CoilEventStream()
        self.ignored = 0

    def feed(self, channel: str, data: bytes, t_ns: int = 0) -> list:
        if channel == XM_CHANNEL:
            return self.xm.feed(data, t_ns)
        if channel == COIL_BOARD_CHANNEL:
            return self.coil.feed_board(data)
        if channel == COIL_HOST_CHANNEL:
            return self.coil.feed_host(data)
        if channel == COIL_ALIGNMENT_CHANNEL:
            try:
                offset = int(json.loads(data)["offset_samples"])
            except (ValueError, KeyError, TypeError):
                self.ignored += 1
                return []
            return self.coil.apply_offset(offset)
        if channel == DECODER_STATE_CHANNEL:
            return self.resume(data)
        self.ignored += 1
        return []

    def state(self) -> dict:
        """What a decoder joining the streams here needs (a recording started mid-session): the XM's
        layout and count, the armed coil schedule. JSON-ready; a part is None while it is unknown."""
        return {"xm": self.xm.state(), "coil": self.coil.state()}

    def resume(self, data: bytes) -> list:
        """Take over a :meth:`state` document (JSON bytes) where this decoder knows nothing yet; a
        damaged one is counted in ``ignored``. A decoder that read the parts before (a rotated
        recording replayed whole) knows it all already and goes on as the live one did."""
        try:
            state = json.loads(data)
            xm, coil = state.get("xm"), state.get("coil")
            if xm is not None and self.xm.state() is None:
                self.xm.resume(xm)
            if coil is not None and self.coil.state() is None:
                return self.coil.resume(coil)
            return []
        except (ValueError, KeyError, TypeError, AttributeError):
            self.ignored += 1
            return []


def pipeline_inputs(records: Iterable[tuple[str, int, bytes]]) -> Iterator:
    """(channel, log_time_ns, data) records -> pipeline inputs, through a fresh decoder."""
    decoder = InputDecoder()
    for channel, t_ns, data in records:
        yield from decoder.feed(channel, data, t_ns)


def run_records(records: Iterable[tuple[str, int, bytes]], pipeline: Pipeline) -> Iterator[Pose]:
    """Feed (channel, log_time_ns, data) records through a fresh decoder into ``pipeline``."""
    return pipeline.run(pipeline_inputs(records))


def options_for_profile(options: PipelineOptions, profile: str) -> PipelineOptions:
    """What a user would configure for the sensors at hand, read off the simulation's noise profile:
    the magnetometer's noise per sample (floored at 1 nT: the solver weighs by it) and the time
    constants of the three low-passes (none for the ideal ``noiseless`` MTx: un-lagging a signal that
    was never filtered adds its derivative as an error)."""
    prof = get_profile(profile)

    def lag_s(triad) -> float:
        return 0.0 if triad.bandwidth_hz is None else 1.0 / (2.0 * math.pi * triad.bandwidth_hz)

    mag = replace(options.magnetic, mag_noise_T=max(prof.mag.noise_rms, 1e-9), mag_lag_tau_s=lag_s(prof.mag))
    return replace(options, magnetic=mag, acc_lag_s=lag_s(prof.acc), gyr_lag_s=lag_s(prof.gyr))


def pipeline_for_recording(reader: RecordingReader, options: PipelineOptions | None = None,
                           method: str | None = None) -> Pipeline:
    """A pipeline set up from a recording's metadata: which DID is the source, which are segments.

    ``options``: these instead of the recording's own (a daemon's) or the default method's (any other).
    ``method``: that fusion method as it is defined (tracker eval's), on those options' configuration
    (tracker.pipeline.without_method: none of the recorded method's choices carried over)."""
    meta = reader.metadata
    try:
        dids = [int(d, 0) if isinstance(d, str) else int(d) for d in _json_value(meta, "dids")]
        names = list(_json_value(meta, "imu_names"))
        source_name = meta.get("source_imu", names[0])
        sensors = list(_json_value(meta, "sensors", [n for n in names if n != source_name]))
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(
            f"{reader.path}: the recording's metadata does not say which MTx is which ({e})"
        ) from None
    by_name = dict(zip(names, dids, strict=False))
    if source_name not in by_name:
        raise ValueError(f"{reader.path}: source MTx {source_name!r} not among the devices {names}")
    if options is None:
        # a daemon's recording carries its options (bit for bit); any other (tracker simulate) gets the
        # default method's, as tracker run and tracker eval would use (PipelineOptions() alone is the
        # loosely coupled filter without a gate, which no command means by its default)
        recorded = _json_value(meta, "pipeline_options", None)
        if recorded is not None:
            options = _options_from_json(recorded, reader.path)
        else:
            options = method_options(DEFAULT_METHOD)
            if meta.get("kind") == "simulation" and meta.get("profile") in PROFILES:
                # the simulated MTx's figures, as tracker eval configures them (arm walking: 16.5 mm
                # with the defaults' 50 nT magnetometer, 13.8 with the paper profile's 6 nT)
                options = options_for_profile(options, meta["profile"])
    if method is not None:
        options = method_options(method, without_method(options))
    # a simulated recording says which hemisphere its mounting implies: it replaces the default one
    # (as the daemon's simulated rig does, tracker.service.pipeline_options), never a chosen one
    hemisphere = _json_value(meta, "hemisphere", None)
    if hemisphere is not None and options.magnetic.hemisphere == type(options.magnetic)().hemisphere:
        options = replace(options, magnetic=replace(
            options.magnetic, hemisphere=tuple(float(v) for v in hemisphere)))
    offset = _json_value(meta, "source_imu_offset_m", None)
    if offset is not None:
        options = replace(options, source_imu_offset_m=tuple(float(v) for v in offset))
    segments = {by_name[n]: n for n in sensors if n in by_name}
    return Pipeline(by_name[source_name], segments, options)


def replay_recording(path: str | Path, options: PipelineOptions | None = None,
                     pipeline: Pipeline | None = None) -> Iterator[Pose]:
    """The poses of a recording (from ``tracker simulate`` or the daemon's recorder)."""
    reader = RecordingReader(path)
    pipeline = pipeline or pipeline_for_recording(reader, options)
    yield from run_records(reader.messages(*INPUT_CHANNELS), pipeline)


def _options_from_json(table: dict, path) -> PipelineOptions:
    """The PipelineOptions the daemon recorded (tracker.service.options_to_json), for a bit-for-bit replay."""
    from tracker.config import ConfigError, from_table

    def without_none(v):  # TOML (and so from_table) has no null: an absent key takes the default None
        if isinstance(v, dict):
            return {k: without_none(x) for k, x in v.items() if x is not None}
        return v

    try:
        return from_table(PipelineOptions, without_none(table), file=str(path), key_prefix="pipeline_options")
    except ConfigError as e:
        raise ValueError(f"{path}: the recorded pipeline options do not load ({e})") from None


def _json_value(meta: dict, key: str, default=...):
    if key not in meta:
        if default is ...:
            raise KeyError(key)
        return default
    value = meta[key]
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value
