"""Long runs: the library's ``arm_walking`` stretched to minutes of walking without rest, scored per minute.

Table I's scenarios last 26-30 s; a daemon runs for hours. What grows with time and cannot show in 30 s:
the gyroscopes' bias walk (the paper profile's 0.01 deg/s/sqrt(s)), which VQF cannot follow in the
heading while only 40 % of the samples reach its magnetometer correction, and VQF's first earth-field
reference, which it takes only after 5 s of turning faster than 20 deg/s (a source MTx on the lower
back hardly ever does). Each minute's position and orientation RMS shows whether the error stays put.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from tracker.evaluation.table import angle_error_deg, pipeline_for_sim, records_of
from tracker.magnetic.schedules import NamedSchedule
from tracker.orientation import OrientationOptions
from tracker.pipeline import method_options
from tracker.replay import options_for_profile, pipeline_inputs
from tracker.simulation.generate import generate
from tracker.simulation.scenario import stretched_walk

WARMUP_S = 2.0  # as Table I: the first fix initialises the filter


@dataclass(frozen=True)
class LongRun:
    method: str
    seed: int
    duration_s: float
    minutes: list[tuple[float, float]]  # per minute: (position RMS mm, orientation RMS deg)
    source_reference: tuple[float, float]  # the source VQF's earth-field reference at the end (norm, dip)
    periodic_xi_applied: int
    periodic_xi_skipped: int


def run_long_walk(duration_s: float, seed: int, method: str, profile: str = "paper",
                  orientation: OrientationOptions | None = None,
                  schedule: NamedSchedule | None = None) -> LongRun:
    """One stretched walk through the whole byte path (as Table I's runs), scored per minute;
    ``schedule``: the coils fired with it instead of the scenario's (tracker.magnetic.schedules)."""
    sc = stretched_walk(duration_s)
    if schedule is not None:
        sc = schedule.applied_to(sc)
    res = generate(sc, seed=seed, profile=profile, keep_internal=False, oversample=2)
    o = options_for_profile(method_options(method), profile)
    if orientation is not None:
        o = replace(o, orientation=orientation)
    pipeline = pipeline_for_sim(res, o)
    name = next(iter(pipeline.segment_names.values()))
    poses = [p for item in pipeline_inputs(records_of(res)) for p in pipeline.feed(item) if p.segment == name]
    ks = np.array([p.index for p in poses], dtype=int) - int(res.index[0])
    est_m = np.array([p.position_m for p in poses])
    e_pos = np.linalg.norm(est_m - res.relative_position_m(name)[ks], axis=1)
    e_ori = angle_error_deg([p.quat_global_sensor for p in poses], res.truth[name].rotation[ks])
    t = ks / res.rate_hz
    minutes = []
    for m in range(int(math.ceil(duration_s / 60.0))):
        sel = (t >= max(60.0 * m, WARMUP_S)) & (t < 60.0 * (m + 1))
        minutes.append((float(np.sqrt(np.mean(e_pos[sel] ** 2))) * 1e3,
                        float(np.sqrt(np.mean(e_ori[sel] ** 2)))))
    stats = pipeline.segment_stats()[name]
    return LongRun(method, seed, duration_s, minutes, pipeline.source_orientation.mag_reference,
                   stats.periodic_xi_applied, stats.periodic_xi_skipped)
