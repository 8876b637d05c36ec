"""What publishing costs the daemon: zenoh ``put`` of real poses at the daemon's rate, as process CPU.

Why a part of its own: the daemon's CPU target (10 % of a core with 7 MTx) has a floor set by the
transport, not by our code. Each put wakes zenoh's transmit thread, which writes to the socket; at 7
poses per sample x 120 Hz that is 840 wake-ups and writes a second, whatever the pipeline costs.

Set-up: the daemon's publisher (tracker.publisher.ZenohPublisher, JSON payload, the segments of
tracker.bench.daemon plus the source) connected over loopback TCP to a subscriber in another process
(the daemon bench's). A loop paced at 120 Hz stands in for the daemon: per sample, per segment, a busy
wait of ``WORK_US`` (the pipeline's share) and then, by pattern,

- ``spaced``: each pose put as its segment is done (what the daemon does, for latency);
- ``burst``: the sample's poses put together after the last segment (fewer wake-ups, later poses);
- ``none``: no put (the baseline the other two are measured against).

Figures (medians over the repeats): ``publish_process_us_per_pose_{spaced,burst}`` (all threads of the
process, the baseline subtracted), ``publish_main_thread_us_per_pose_spaced`` (the caller's share), and
``publish_cpu_percent_7mtx``: the spaced cost at 840 poses/s in percent of one core.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

NAME = "publish"
DESCRIPTION = "zenoh put of poses at 7 x 120 Hz to a subscriber process: process CPU per pose"
RATE_HZ = 120.0
WORK_US = 150.0
PATTERNS = ("none", "spaced", "burst")


def _poses(segments: list[str]):
    import numpy as np

    from tracker.pose import Pose

    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    q = np.array([0.9, 0.1, -0.3, 0.3]) / np.linalg.norm([0.9, 0.1, -0.3, 0.3])
    return [
        Pose(segment=s, index=0, time_s=0.0, position_m=rng.normal(size=3) * 0.3,
             position_source_m=rng.normal(size=3) * 0.3, velocity_mps=rng.normal(size=3) * 0.1,
             quat_global_sensor=q, quat_global_source=q, covariance=1e-4 * (a @ a.T))
        for s in segments
    ]


def _busy(us: float) -> None:
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


def _paced(pub, poses: list, pattern: str, n_samples: int) -> tuple[float, float]:
    """(process CPU s, this thread's CPU s) of ``n_samples`` samples at RATE_HZ."""
    period = 1.0 / RATE_HZ
    c0, t0 = time.process_time(), time.thread_time()
    next_t = time.perf_counter()
    for _ in range(n_samples):
        for pose in poses:
            _busy(WORK_US)
            if pattern == "spaced":
                pub.publish_pose(pose)
        if pattern == "burst":
            for pose in poses:
                pub.publish_pose(pose)
        next_t += period
        rest = next_t - time.perf_counter()
        if rest > 0:
            time.sleep(rest)
    return time.process_time() - c0, time.thread_time() - t0


def run(quick: bool = False) -> dict[str, float | int | str]:
    from tracker.bench.daemon import SEGMENT_NAMES, free_port, start_subscriber
    from tracker.config import ZenohConfig
    from tracker.publisher import SOURCE_SEGMENT, ZenohPublisher

    repeats = 1 if quick else 3
    n_samples = 120 if quick else 600
    segments = list(SEGMENT_NAMES)
    poses = _poses([*segments, SOURCE_SEGMENT])
    n_sent = repeats * sum(p != "none" for p in PATTERNS) * n_samples * len(poses)
    port_sub, port_pub = free_port(), free_port()
    out = Path(tempfile.mkdtemp(prefix="bench-publish-")) / "sub.json"
    sub = start_subscriber(f"tcp/127.0.0.1:{port_sub}", out, n_sent, 120.0, base="wearable/bench")
    cfg = ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port_pub}",),
                      connect=(f"tcp/127.0.0.1:{port_sub}",), subject="bench")
    pub = ZenohPublisher(cfg, segments)
    costs: dict[str, list[tuple[float, float]]] = {p: [] for p in PATTERNS}
    try:
        deadline = time.monotonic() + 10.0
        while not pub.has_subscribers(segments[0]) and time.monotonic() < deadline:
            time.sleep(0.01)
        for _ in range(repeats):
            for pattern in PATTERNS:
                costs[pattern].append(_paced(pub, poses, pattern, n_samples))
    finally:
        pub.close()  # the subscriber ends when the publisher's liveliness token goes
        sub.wait(timeout=60)
    received = len(json.loads(out.read_text())["poses"])  # the subscriber keeps only .../pose samples
    n_poses = n_samples * len(poses)

    def per_pose_us(pattern: str, which: int) -> float:
        base = statistics.median(c[which] for c in costs["none"])
        return round((statistics.median(c[which] for c in costs[pattern]) - base) / n_poses * 1e6, 1)

    spaced = per_pose_us("spaced", 0)
    return {
        "publish_poses_per_sample": len(poses),
        "publish_work_us_per_segment": WORK_US,
        "publish_process_us_per_pose_spaced": spaced,
        "publish_main_thread_us_per_pose_spaced": per_pose_us("spaced", 1),
        "publish_process_us_per_pose_burst": per_pose_us("burst", 0),
        "publish_main_thread_us_per_pose_burst": per_pose_us("burst", 1),
        "publish_cpu_percent_7mtx": round(spaced * len(poses) * RATE_HZ / 1e4, 2),
        "publish_received": received,
        "publish_sent": n_sent,
    }
