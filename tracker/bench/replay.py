"""Replay speed: a 10-minute recording through ``tracker.replay.replay_recording``, in times real time.

The recording: the library's ``arm_walking`` (one remote MTx on the upper arm) stretched to 10 minutes
of walking (the same strides, the walking phase lengthened; tracker.simulation at 2x internal
oversampling, which changes nothing the replay measures), written as the MCAP file ``tracker simulate``
writes (every XM and coil-board byte, the pulses and the ground truth). Replay = read the file, decode,
run the pipeline of the paper's method, collect the poses: what ``tracker replay`` does minus printing.
``replay_speed_x`` = recording duration / replay wall time (median of the repeats).

``replay_smoothed_speed_x``: the same with the RTS smoother (tracker.smoothing, `tracker replay
--smooth`): the causal pass plus the time-ordered filter and the backward sweep.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

NAME = "replay"
DESCRIPTION = "replay of a 10-minute recording (paper method, one remote sensor), times real time"
def write_long_recording(path: Path, duration_s: float) -> float:
    """Simulate and write the recording; returns its duration in seconds."""
    from tracker.simulation.export import write_recording
    from tracker.simulation.generate import generate
    from tracker.simulation.scenario import stretched_walk

    res = generate(stretched_walk(duration_s), seed=0, profile="paper", keep_internal=False, oversample=2)
    write_recording(res, path, command="tracker bench replay")
    return len(res.index) / res.rate_hz


def replay_pipeline(path: Path, method: str = "paper"):
    """A factory of the pipeline a user would configure for this recording: the devices and the
    hemisphere from its metadata (tracker.replay.pipeline_for_recording), the given method."""
    from drivers.recording import RecordingReader
    from tracker.pipeline import method_options
    from tracker.replay import options_for_profile, pipeline_for_recording

    r = RecordingReader(path)
    o = options_for_profile(method_options(method), "paper")
    return lambda: pipeline_for_recording(r, o)


def run(quick: bool = False) -> dict[str, float | int | str | None]:
    from drivers.recording import RecordingReader
    from tracker.replay import INPUT_CHANNELS, pipeline_inputs, replay_recording
    from tracker.smoothing import smoothed_poses

    duration = 60.0 if quick else 600.0
    repeats = 1 if quick else 3
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        path = Path(tmp) / "long.mcap"
        t0 = time.perf_counter()
        rec_s = write_long_recording(path, duration)
        gen_s = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6
        factory = replay_pipeline(path)
        times, n_poses = [], 0
        for _ in range(repeats):
            pipeline = factory()
            t0 = time.perf_counter()
            n_poses = sum(1 for _ in replay_recording(path, pipeline=pipeline))
            times.append(time.perf_counter() - t0)
        smoothed_times = []
        for _ in range(repeats):
            pipeline = factory()
            t0 = time.perf_counter()
            records = RecordingReader(path).messages(*INPUT_CHANNELS)
            sum(1 for _ in smoothed_poses(pipeline_inputs(records), pipeline))
            smoothed_times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    ts = statistics.median(smoothed_times)
    return {
        "recording_s": round(rec_s, 1),
        "recording_MB": round(size_mb, 1),
        "recording_generate_s": round(gen_s, 1),
        "replay_method": "paper",
        "replay_poses": n_poses,
        "replay_s": round(t, 2),
        "replay_speed_x": round(rec_s / t, 1),
        "replay_smoothed_s": round(ts, 2),
        "replay_smoothed_speed_x": round(rec_s / ts, 1),
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
