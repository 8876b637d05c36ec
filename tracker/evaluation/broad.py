"""BROAD benchmark check of the per-IMU orientation estimator (:mod:`tracker.orientation`).

Six trials of BROAD (Laidig et al., Data 2021) with optical ground truth lie beside the repository.
For each we report the dataset's own error metric (its README): e = q_est * q_ref^-1 in the earth frame,
total 2 acos|w|, heading 2 atan|z / w|, inclination 2 acos sqrt(w^2 + z^2); RMSE over the samples marked
``movement``, NaN (occluded) reference rows ignored. Two estimators: ours (frame conversion, gating
machinery, default options; no coils here, so the magnetometer is always valid) and the PyPI ``vqf``
run directly with its defaults, the published reference. Ours must stay within 0.1 deg of it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.io
from vqf import VQF

from tracker.orientation import OrientationOptions, estimate, quat_enu_from_global

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_BROAD_DIR = REPO_ROOT.parent / "shared" / "data" / "broad"
TOLERANCE_DEG = 0.1  # ours vs plain VQF, per trial and per metric


@dataclass(frozen=True, slots=True)
class BroadErrors:
    """RMSE in degrees over the moving samples."""

    total_deg: float
    heading_deg: float
    inclination_deg: float


@dataclass(frozen=True, slots=True)
class TrialResult:
    trial: str
    samples: int
    rate_hz: float
    ours: BroadErrors
    vqf: BroadErrors

    @property
    def max_difference_deg(self) -> float:
        a, b = asdict(self.ours), asdict(self.vqf)
        return max(abs(a[k] - b[k]) for k in a)

    def as_dict(self) -> dict:
        return {
            "trial": self.trial,
            "samples": self.samples,
            "rate_hz": self.rate_hz,
            "ours": asdict(self.ours),
            "vqf": asdict(self.vqf),
            "max_difference_deg": self.max_difference_deg,
        }


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamilton product of (N, 4) (w, x, y, z) arrays, NaN rows passing through as NaN
    (scipy's Rotation refuses NaN, and the reference has NaN rows where markers were occluded)."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=1,
    )


def broad_errors(quat_est_enu: np.ndarray, quat_ref_enu: np.ndarray, movement: np.ndarray) -> BroadErrors:
    """The dataset's metric (README step 1-3) for sensor-to-ENU quaternions (w, x, y, z)."""
    est = np.asarray(quat_est_enu, dtype=float)
    ref = np.asarray(quat_ref_enu, dtype=float)
    ref_inv = ref * np.array([1.0, -1.0, -1.0, -1.0])  # conjugate = inverse of a unit quaternion
    e = _quat_mul(est, ref_inv)
    w, z = np.abs(e[:, 0]), e[:, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        total = 2.0 * np.arccos(np.clip(w, -1.0, 1.0))
        heading = 2.0 * np.arctan(np.abs(z / w))
        inclination = 2.0 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + z**2), -1.0, 1.0))
    keep = np.asarray(movement, dtype=bool).ravel() & np.isfinite(e).all(axis=1)
    if not keep.any():
        raise ValueError("BROAD metric: no moving sample with a valid reference")

    def rmse(x: np.ndarray) -> float:
        return math.degrees(math.sqrt(float(np.mean(x[keep] ** 2))))

    return BroadErrors(rmse(total), rmse(heading), rmse(inclination))


def load_trial(path: Path) -> dict[str, np.ndarray]:
    try:
        data = scipy.io.loadmat(path)
    except Exception as exc:  # scipy raises several types on a damaged file
        raise ValueError(f"BROAD: cannot read {path}: {exc}") from None
    missing = [
        k for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement", "sampling_rate") if k not in data
    ]
    if missing:
        raise ValueError(f"BROAD: {path} lacks {', '.join(missing)}")
    return data


def paper_coil_on(n: int, rate_hz: float) -> np.ndarray:
    """(n,) True while one of the paper's pulses is on: 60 ms each, 100 ms apart, every 600 ms (Fig. 2),
    for measuring what the gating costs on real data (the coils are not in BROAD, only their gaps)."""
    t = np.arange(n) / rate_hz
    phase = np.mod(t, 0.600)
    return (np.mod(phase, 0.100) < 0.060) & (phase < 0.300)


def evaluate_trial(
    path: Path, options: OrientationOptions | None = None, *, gate_paper_schedule: bool = False
) -> TrialResult:
    data = load_trial(path)
    rate_hz = float(np.asarray(data["sampling_rate"]).ravel()[0])
    gyr = np.ascontiguousarray(data["imu_gyr"], dtype=float)
    acc = np.ascontiguousarray(data["imu_acc"], dtype=float)
    mag = np.ascontiguousarray(data["imu_mag"], dtype=float)
    ref = np.asarray(data["opt_quat"], dtype=float)
    movement = np.asarray(data["movement"]).ravel()

    mag_valid = ~paper_coil_on(gyr.shape[0], rate_hz) if gate_paper_schedule else None
    ours_global = estimate(gyr, acc, mag, rate_hz, mag_valid=mag_valid, options=options)
    ours = broad_errors(quat_enu_from_global(ours_global), ref, movement)
    plain = VQF(1.0 / rate_hz).updateBatch(gyr, acc, mag)["quat9D"]  # ENU already
    reference = broad_errors(plain, ref, movement)
    return TrialResult(path.stem, gyr.shape[0], rate_hz, ours, reference)


def trial_files(broad_dir: Path) -> list[Path]:
    folder = Path(broad_dir) / "data_mat"
    files = sorted(folder.glob("*.mat"))
    if not files:
        raise FileNotFoundError(f"BROAD: no .mat trials in {folder}")
    return files


def evaluate(
    broad_dir: Path = DEFAULT_BROAD_DIR,
    options: OrientationOptions | None = None,
    *,
    gate_paper_schedule: bool = False,
) -> list[TrialResult]:
    return [
        evaluate_trial(p, options, gate_paper_schedule=gate_paper_schedule) for p in trial_files(broad_dir)
    ]
