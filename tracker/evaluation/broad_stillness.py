"""The stillness test of the zero-velocity updates (tracker.fusion.stillness) on real IMU data: BROAD.

The simulation's holds are exact; BROAD's trials (Laidig et al., Data 2021; beside the repository)
are a real IMU moved by hand, with the marker's position from optical motion capture and the
dataset's own ``movement`` flag. Per trial: the test at the trial's own rate over the tracker's
window, its noise per sample and its gyro bias taken from the still start (the tracker takes them
from the configured sensor and VQF); which samples it calls still, how many of them the dataset
calls moving, how many of the dataset's rests it finds, and the optical speed of the marker at the
still samples (a central difference over 0.1 s, which itself leaves about 1 mm/s of noise).

Run: ``python3 -m tracker.evaluation.broad_stillness [BROAD_DIR]``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracker.evaluation.broad import DEFAULT_BROAD_DIR, load_trial, trial_files
from tracker.fusion.stillness import StillnessDetector, ZeroVelocityOptions

SPEED_BASELINE_S = 0.1  # the optical speed's central difference


@dataclass(frozen=True, slots=True)
class StillnessResult:
    trial: str
    still_fraction: float  # of all samples
    still_while_moving: int  # samples called still that the dataset marks as moving
    rest_found: float  # of the samples the dataset marks as not moving
    speed_p50_mps: float  # optical speed of the marker at the still samples
    speed_p95_mps: float
    speed_max_mps: float


def stillness_trial(path: Path, options: ZeroVelocityOptions | None = None) -> StillnessResult:
    options = options or ZeroVelocityOptions()
    data = load_trial(path)
    rate_hz = float(np.asarray(data["sampling_rate"]).ravel()[0])
    acc = np.asarray(data["imu_acc"], dtype=float)
    gyr = np.asarray(data["imu_gyr"], dtype=float)
    moving = np.asarray(data["movement"]).ravel() == 1
    if "opt_pos" not in data:
        raise ValueError(f"BROAD: {path} lacks opt_pos")
    pos = np.asarray(data["opt_pos"], dtype=float)
    first_move = int(np.argmax(moving)) if moving.any() else len(moving)
    n0 = min(int(rate_hz), first_move)
    if n0 < 10:
        raise ValueError(f"BROAD: {path} starts moving after {n0} samples: no still start for the noise")
    det = StillnessDetector(max(2, round(options.window_s * rate_hz)), float(acc[:n0].std(axis=0).mean()),
                            float(gyr[:n0].std(axis=0).mean()), options.threshold)
    bias = tuple(gyr[:n0].mean(axis=0).tolist())
    still = np.array([det.update(a, w, bias) for a, w in zip(acc.tolist(), gyr.tolist(), strict=True)])
    h = max(1, round(0.5 * SPEED_BASELINE_S * rate_hz))
    speed = np.full(len(pos), math.nan)
    speed[h:-h] = np.linalg.norm(pos[2 * h:] - pos[:-2 * h], axis=1) / (2 * h / rate_hz)
    at = speed[still & np.isfinite(speed)]
    p50, p95, top = (np.percentile(at, [50, 95, 100]).tolist() if at.size else [math.nan] * 3)
    return StillnessResult(path.stem, float(still.mean()), int((still & moving).sum()),
                           float(still[~moving].mean()) if (~moving).any() else math.nan, p50, p95, top)


def main(argv: list[str]) -> int:
    broad_dir = Path(argv[0]) if argv else DEFAULT_BROAD_DIR
    try:
        results = [stillness_trial(p) for p in trial_files(broad_dir)]
    except (FileNotFoundError, ValueError) as exc:
        print(f"broad_stillness: {exc}", file=sys.stderr)
        return 2
    print(f"{'trial':<40} {'still':>6} {'still & moving':>15} {'rests found':>12}  "
          "speed at still p50/p95/max mm/s")
    for r in results:
        print(f"{r.trial:<40} {r.still_fraction:>6.2f} {r.still_while_moving:>15d} {r.rest_found:>12.2f}  "
              f"{r.speed_p50_mps * 1e3:.1f} / {r.speed_p95_mps * 1e3:.1f} / {r.speed_max_mps * 1e3:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
