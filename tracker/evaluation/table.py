"""`tracker eval`: the paper's Table I on the simulation, through the whole byte path.

Each run: simulate a scenario with a seed (tracker.simulation) -> the bytes the Xbus Master and the
coil board would send (tracker.simulation.export) -> the same InputDecoder and Pipeline as the daemon
and replay -> poses, compared with the simulation's ground truth at the same sample indices.

Errors, as the paper defines them: position = the distance between the estimated and the true
relative position (sensor minus coil centre, global frame), in mm; orientation = the smallest rotation
between the estimated and the true sensor orientation (global), in degrees. RMS over the samples of
a run after ``warmup_s``; SD = the standard deviation of the error magnitude over those samples.
The magnetic-only error is that of the accepted 6-DOF fixes (the paper's Fig. 6 stars) against the
truth at the sample each fix refers to.
"""

from __future__ import annotations

import math
import pickle
from collections import OrderedDict
from dataclasses import dataclass, field, fields, replace

import numpy as np
from scipy.spatial.transform import Rotation

from tracker.magnetic.schedules import NamedSchedule
from tracker.pipeline import Pipeline, PipelineOptions
from tracker.replay import COIL_BOARD_CHANNEL, COIL_HOST_CHANNEL, XM_CHANNEL, pipeline_inputs
from tracker.simulation.export import coil_frames, xm_frames
from tracker.simulation.generate import SimResult, generate
from tracker.simulation.scenario import Scenario, load_scenario
from tracker.smoothing import SmoothedRun

WARMUP_S = 2.0  # the first fix initialises the filter; its first cycles are not the steady state


@dataclass
class RunResult:
    scenario: str
    seed: int
    segment: str
    n_poses: int
    position_rms_mm: float
    position_sd_mm: float
    orientation_rms_deg: float
    orientation_sd_deg: float
    position_source_frame_rms_mm: float  # the same, compared in the source frame (Phi's error removed)
    source_orientation_rms_deg: float
    magnetic_only_position_rms_mm: float
    fixes: int
    pulses_fired_fraction: float = 1.0
    expected_poses: int = 0  # the samples after the warm-up: n_poses short of it are poses missing
    series: dict = field(default_factory=dict, repr=False)


def records_of(res: SimResult) -> list[tuple[str, int, bytes]]:
    """The simulated devices' byte streams, interleaved in time order (coil before XM at a tie)."""
    host, board = coil_frames(res)
    items = [(t, 0, COIL_HOST_CHANNEL, b) for t, b in host]
    items += [(t, 1, COIL_BOARD_CHANNEL, b) for t, b in board]
    items += [(t, 2, XM_CHANNEL, b) for t, b in xm_frames(res)]
    items.sort(key=lambda x: (x[0], x[1]))
    return [(ch, t, b) for t, _, ch, b in items]


def angle_error_deg(quats_wxyz: list, truth: Rotation) -> np.ndarray:
    """The smallest rotation between estimated and true orientations, per sample (deg)."""
    if not quats_wxyz:
        return np.array([])
    est = Rotation.from_quat(np.array(quats_wxyz).reshape(-1, 4), scalar_first=True)
    return np.degrees((est * truth.inv()).magnitude())


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


def pipeline_for_sim(res: SimResult, options: PipelineOptions) -> Pipeline:
    """The pipeline a simulated run calls for: its first MTx the source, the others segments, the
    source MTx's offset and the hemisphere its mounting implies taken from the scenario."""
    names = res.imu_names
    segments = {did: n for did, n in zip(res.dids, names, strict=True) if n != names[0]}
    options = replace(
        options,
        source_imu_offset_m=tuple(float(v) for v in res.scenario.source.imu_offset_m),
        magnetic=replace(options.magnetic, hemisphere=res.hemisphere),
    )
    return Pipeline(res.dids[0], segments, options)


_SIMULATED: OrderedDict[bytes, tuple[SimResult, list[tuple[str, int, bytes]]]] = OrderedDict()
_SIMULATED_KEPT = 4


def _read_only(obj) -> None:
    """Every array of a SimResult (and of its truth's frames) made read-only."""
    for f in fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, np.ndarray):
            value.flags.writeable = False
        elif isinstance(value, dict):
            for frame in value.values():
                _read_only(frame)


def simulated_run(sc: Scenario, seed: int, profile: str) -> tuple[SimResult, list[tuple[str, int, bytes]]]:
    """generate(sc, seed, profile) and its devices' byte records, the last few kept.

    Why: a test or an evaluation that runs one repetition with several options (gated and ungated,
    two methods, a parameter swept) simulated it again for each, 0.9 s of a run's 2.3 s (27 of the
    39 simulations in the tests that call run_scenario). The result is the same object each time, its
    arrays read-only, so no caller can change what the next one gets."""
    key = pickle.dumps((sc, seed, profile))
    kept = _SIMULATED.get(key)
    if kept is None:
        res = generate(sc, seed=seed, profile=profile, keep_internal=False)
        _read_only(res)
        kept = _SIMULATED[key] = (res, records_of(res))
        while len(_SIMULATED) > _SIMULATED_KEPT:
            _SIMULATED.popitem(last=False)
    _SIMULATED.move_to_end(key)
    return kept


def run_scenario(scenario: str | Scenario, seed: int, profile: str, options: PipelineOptions,
                 keep_series: bool = False, smooth: bool = False, gate=None,
                 schedule: NamedSchedule | None = None) -> list[RunResult]:
    """One repetition of a scenario through the whole byte path, scored against its truth.

    ``smooth``: score the RTS-smoothed poses (tracker.smoothing) instead of the causal ones.
    ``gate``: an object with ``admit(item) -> bool`` and ``observe(poses)`` between the decoder and
    the pipeline (the adaptive-actuation emulation withholds a skipped cycle's pulse events).
    ``schedule``: fire the coils with this timing instead of the scenario's own
    (tracker.magnetic.schedules). ``scenario``: a library name, a file, or a Scenario itself.
    """
    if isinstance(scenario, Scenario):
        sc, scenario = scenario, scenario.name
    else:
        sc = load_scenario(scenario)
    if schedule is not None:
        sc = schedule.applied_to(sc)
    res, records = simulated_run(sc, seed, profile)
    pipeline = pipeline_for_sim(res, options)
    segments = pipeline.segment_names
    pipeline.keep_fixes = True
    smoother = SmoothedRun(pipeline) if smooth else None
    poses = []
    for item in pipeline_inputs(records):
        if gate is not None and not gate.admit(item):
            continue
        out = smoother.feed(item) if smoother is not None else pipeline.feed(item)
        if gate is not None:
            gate.observe(out)
        poses += out
    if smoother is not None:
        poses += smoother.finish()
    k0 = int(res.index[0])
    out = []
    for name in segments.values():
        P = [p for p in poses if p.segment == name]
        ks = np.array([p.index for p in P], dtype=int) - k0
        keep = ks >= int(WARMUP_S * res.rate_hz)
        ks = ks[keep]
        P = [p for p, k in zip(P, keep, strict=True) if k]
        true_G = res.relative_position_m(name)[ks]
        true_M = res.relative_position_source_m(name)[ks]
        est_G = np.array([p.position_m for p in P]).reshape(-1, 3)
        est_M = np.array([p.position_source_m for p in P]).reshape(-1, 3)
        e_pos = np.linalg.norm(est_G - true_G, axis=1) * 1e3
        e_pos_M = np.linalg.norm(est_M - true_M, axis=1) * 1e3
        e_ori = angle_error_deg([p.quat_global_sensor for p in P], res.truth[name].rotation[ks])
        e_src = angle_error_deg([p.quat_global_source for p in P], res.truth["source"].rotation[ks])
        fixes = [(i, q) for seg, i, q in pipeline.fix_log if seg == name and i - k0 >= WARMUP_S * res.rate_hz]
        e_mag = np.array([np.linalg.norm(q - res.relative_position_m(name)[i - k0]) * 1e3 for i, q in fixes])
        series = {}
        if keep_series:
            series = {"t_s": ks / res.rate_hz, "true_m": true_G, "est_m": est_G, "e_pos_mm": e_pos,
                      "e_ori_deg": e_ori, "fix_t_s": np.array([(i - k0) / res.rate_hz for i, _ in fixes]),
                      "fix_m": np.array([q for _, q in fixes]).reshape(-1, 3), "e_mag_mm": e_mag}
        stats = pipeline.segment_stats().get(name)
        out.append(RunResult(
            scenario=scenario, seed=seed, segment=name, n_poses=len(P),
            expected_poses=int(np.count_nonzero(res.index - k0 >= int(WARMUP_S * res.rate_hz))),
            position_rms_mm=_rms(e_pos), position_sd_mm=float(np.std(e_pos)) if len(P) else math.nan,
            orientation_rms_deg=_rms(e_ori), orientation_sd_deg=float(np.std(e_ori)) if len(P) else math.nan,
            position_source_frame_rms_mm=_rms(e_pos_M), source_orientation_rms_deg=_rms(e_src),
            magnetic_only_position_rms_mm=_rms(e_mag), fixes=stats.fixes if stats else 0, series=series,
        ))
    return out
