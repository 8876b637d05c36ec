"""Offline RTS smoothing of a pipeline run (`tracker replay --smooth`, `tracker eval --smooth`).

Two passes, streamed. Pass 1 is the causal pipeline itself; it reports (``Pipeline.capture``) every
logged sample's inputs and every measurement it accepted, with the sample it refers to. Pass 2 runs,
``horizon`` samples behind pass 1 (by then no late measurement can still refer to a sample), a fresh
filter per segment in strict time order (each measurement applied exactly at its sample: offline there
is no latency), storing its steps; a ChunkedSmoother (tracker.fusion.smoother) takes the finished steps
and gives the smoothed states ``lag`` steps later. Memory stays bounded: the horizon, the smoother's
window and lag, and nothing else, whatever the recording's length.

Pass 2 applies the same measurements with the same functions as pass 1, so it reproduces the causal
estimate wherever no late measurement was involved; the smoothed poses carry PoseFlags.SMOOTHED.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from tracker.fusion.filter import FilterInputError, FusionFilter, StepRecord
from tracker.fusion.joint import JointGeometry
from tracker.fusion.smoother import ChunkedSmoother, SmoothedStep
from tracker.fusion.tight import apply_pulse, pulse_current_a
from tracker.pipeline import Pipeline, apply_xi, relative_to_coil_centre
from tracker.pose import Pose, PoseFlags
from tracker.so3 import quat_from_matrix

WINDOW_S = 2.0  # smoother chunk (s)
LAG_S = 6.0  # future each smoothed step sees at least (s): the bias states remember for seconds
# The daemon's smoothed stream ([tracking] smoothed_lag_s): short chunks, and pass 2 half a second
# behind pass 1, not history_s: a measurement is captured at most ~0.4 s after its sample (a
# cycle's first pulse, 33 samples, plus the work's slicing), and one that comes later is applied
# at the next step. Measured (tight-early, lag 0.3 s, 5 runs of four Table I rows): a horizon of
# 0.5 s gives the 1.5 s horizon's figures to 0.1 mm; 0.25 s cost the walking arm 1 mm.
LIVE_WINDOW_S = 0.1
LIVE_HORIZON_S = 0.5


@dataclass
class _Sample:
    index: int
    steps: int
    f_sensor: tuple[float, float, float]  # as the pipeline logs them (_Logged)
    w_sensor: tuple[float, float, float]
    f_source_G: tuple[float, float, float]
    R_global_source: np.ndarray
    quat_xi: np.ndarray
    xi_bias_sigma_radps: float
    quat_global_source: np.ndarray
    w_source: np.ndarray
    source_heading_std_rad: float  # for Pipeline.published_covariance
    still: bool  # both MTx still (PipelineOptions.zero_velocity)
    joint: JointGeometry | None  # the joint model as fitted then (PipelineOptions.joint)


@dataclass
class _Segment:
    samples: deque = field(default_factory=deque)  # pass 1 -> pass 2
    measurements: deque = field(default_factory=deque)  # (kind, index, data), in acceptance order
    filt: FusionFilter | None = None
    smoother: ChunkedSmoother | None = None
    at_step: dict = field(default_factory=dict)  # filter step -> the sample it belongs to
    last_index: int | None = None


class SmoothedRun:
    """Feed pipeline inputs; get smoothed poses (in time order per segment) as they become final."""

    def __init__(self, pipeline: Pipeline, window_s: float = WINDOW_S, lag_s: float = LAG_S,
                 horizon_s: float | None = None) -> None:
        self.pipeline = pipeline
        o = pipeline.options
        self.rate_hz = o.rate_hz
        if horizon_s is not None and not horizon_s >= 0:
            raise ValueError(f"smoothing: horizon_s must be >= 0, got {horizon_s!r}")
        self.horizon = int((o.history_s if horizon_s is None else horizon_s) * o.rate_hz) + 2
        self.window = max(1, int(window_s * o.rate_hz))
        self.lag = max(0, int(lag_s * o.rate_hz))
        self.filter_options = replace(o.filter, store_history=True, history_max_steps=10**9)
        self._r_lever = np.asarray(o.source_imu_offset_m, dtype=float)
        self._segments: dict[str, _Segment] = {}
        pipeline.capture = self._capture

    def _capture(self, kind: str, name: str, a, b) -> None:
        seg = self._segments.setdefault(name, _Segment())
        if kind == "sample":
            e = a
            q_gm, w_m, heading_std = b
            seg.samples.append(_Sample(e.index, e.steps, e.f_sensor, e.w_sensor, e.f_source_G,
                                       e.R_global_source, e.quat_xi, e.xi_bias_sigma_radps, q_gm, w_m,
                                       heading_std, e.still, e.joint))
        else:
            seg.measurements.append((kind, int(a), b))

    def feed(self, item) -> list[Pose]:
        self.pipeline.feed(item)
        return self.ready()

    def ready(self) -> list[Pose]:
        """The smoothed poses that became final since the last call: pass 2 up to ``horizon``
        samples behind the pipeline's last sample. For a caller that feeds the pipeline itself and
        publishes its causal poses first (the daemon's smoothed stream)."""
        last = self.pipeline.last_index
        if last is None:
            return []
        return self._run_until(last - self.horizon)

    def run(self, items: Iterable) -> Iterator[Pose]:
        for item in items:
            yield from self.feed(item)
        yield from self.finish()

    def finish(self) -> list[Pose]:
        out = self._run_until(None)
        for name, seg in self._segments.items():
            if seg.smoother is not None:  # the filter's last step too: the recording's end is final
                out += self._poses(name, seg, self._drain(seg, final=True))
                out += self._poses(name, seg, seg.smoother.flush())
                seg.smoother = None
        return _in_time_order(out)

    # ---- pass 2 ------------------------------------------------------------------------------------
    def _run_until(self, index: int | None) -> list[Pose]:
        out: list[Pose] = []
        for name, seg in self._segments.items():
            while seg.samples and (index is None or seg.samples[0].index <= index):
                out += self._step(name, seg, seg.samples.popleft())
        return _in_time_order(out)

    def _step(self, name: str, seg: _Segment, s: _Sample) -> list[Pose]:
        out: list[Pose] = []
        # measurements that referred to the previous sample (their index lies before this one)
        self._apply(seg, lambda i: i < s.index)
        init = next((m for m in seg.measurements if m[0] == "init" and m[1] == s.index), None)
        if init is not None:
            seg.measurements.remove(init)
            if seg.smoother is not None:  # the causal filter restarted: so does the smoothing
                out += self._poses(name, seg, self._drain(seg, final=True))
                out += self._poses(name, seg, seg.smoother.flush())
            position, quat_xi = init[2]
            seg.filt = FusionFilter(self.rate_hz, position, quat_xi, options=self.filter_options)
            seg.smoother = ChunkedSmoother(self.window, self.lag)
            seg.at_step = {}
        elif seg.filt is not None:
            try:
                self.pipeline.predict_sample(seg.filt, s.f_sensor, s.w_sensor, s.f_source_G, s.steps)
                # as the causal pass does, on what it logged
                self.pipeline.sample_measurements(seg.filt, s.index, s.quat_xi, s.xi_bias_sigma_radps,
                                                  s.still, s.R_global_source, s.joint)
            except FilterInputError:
                pass
        if seg.filt is None:
            return out
        seg.at_step[seg.filt.step] = s
        self._apply(seg, lambda i: i <= s.index)
        seg.last_index = s.index
        out += self._poses(name, seg, self._drain(seg))
        return out

    def _apply(self, seg: _Segment, due) -> None:
        o = self.pipeline.options
        cov_xi = self.pipeline.xi_covariance()
        keep = deque()
        while seg.measurements:
            m = seg.measurements.popleft()
            kind, index, data = m
            if kind == "init" or not due(index) or seg.filt is None:
                keep.append(m)
                continue
            s = seg.at_step.get(seg.filt.step)
            try:
                if kind == "fix":
                    position, q_mag, q_xi, cov_mag = data
                    seg.filt.update(position, q_mag, q_xi, cov_mag=cov_mag, cov_xi=cov_xi)
                elif kind == "pulse" and s is not None:
                    # Full gain, also for a cycle the causal filter held its velocity for
                    # (PipelineOptions.soft_gate_hold_velocity): the hold guards a filter against a
                    # false velocity until its next correction; the smoother sees those corrections,
                    # and its backward pass is derived for the Kalman gain (with the hold the
                    # near-metal row smoothed 6.7 -> 17.9 mm, 3 runs).
                    field, noise_scale = data
                    apply_pulse(seg.filt, field, s.R_global_source, self._r_lever, self.pipeline.coils,
                                pulse_current_a(field, o.magnetic), self.pipeline.tight_options(seg.filt),
                                noise_scale=noise_scale)
                elif kind == "xi":
                    quat_xi, cov = data
                    apply_xi(seg.filt, quat_xi, cov)
                elif kind == "widen":  # a contradicted state widened (PipelineOptions.widen_before_restart)
                    seg.filt.add_uncertainty(*data)
            except FilterInputError:
                pass
        seg.measurements = keep

    def _drain(self, seg: _Segment, final: bool = False) -> list[SmoothedStep]:
        """Hand the filter's finished steps (all but the current one) to the smoother."""
        hist = seg.filt._history  # noqa: SLF001 - the filter's own ring, drained as it fills
        out: list[SmoothedStep] = []
        while hist and (final or len(hist) > 1):
            out += seg.smoother.push(StepRecord(*hist[0]))
            hist.popleft()  # only once taken: a refused record is not lost
        return out

    def _poses(self, name: str, seg: _Segment, steps: list[SmoothedStep]) -> list[Pose]:
        out = []
        for st in steps:
            s = seg.at_step.pop(st.step, None)
            if s is None:
                continue  # a step bridging a gap: no sample of its own
            R_gm = s.R_global_source
            n = st.nominal
            p, v = relative_to_coil_centre(n.position_m, n.velocity_mps, R_gm, s.w_source, self._r_lever)
            q = quat_from_matrix(n.R_global_sensor)
            out.append(Pose(
                segment=name, index=s.index, time_s=s.index / self.rate_hz, position_m=p,
                position_source_m=R_gm.T @ p, velocity_mps=v, quat_global_sensor=q,
                quat_global_source=np.asarray(s.quat_global_source, dtype=float).copy(),
                covariance=self.pipeline.published_covariance(st.pose_covariance, p,
                                                              s.source_heading_std_rad),
                flags=PoseFlags.SMOOTHED,
            ))
        return out


def _in_time_order(poses: list[Pose]) -> list[Pose]:
    """A batch of smoothed poses by sample, the segments in their order at each sample: each segment's
    smoother emits a window at a time, so a batch came segment by segment (a 7-MTx replay went back
    by up to 392 samples at each segment's turn)."""
    return sorted(poses, key=lambda p: p.index)  # stable


def smoothed_poses(items: Iterable, pipeline: Pipeline, **kw) -> Iterator[Pose]:
    """All smoothed poses of a run of pipeline inputs (see the module docstring)."""
    return SmoothedRun(pipeline, **kw).run(items)
