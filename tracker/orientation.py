"""Per-IMU orientation (the paper's Xi for a remote MTx, Phi for the source MTx) from gyr, acc and mag.

The estimator is VQF (Laidig & Seel 2023, PyPI ``vqf``, C++ core): the best published result on the
BROAD benchmark, with rest/motion gyroscope bias estimation and magnetic disturbance rejection. This
module only adds what the tracker needs around it:

- Frames at the boundary. VQF's earth frame E is East-North-Up (x = magnetic east). Ours, G, is
  X north, Y west, Z up. A vector's coordinates convert as v_G = R_GE v_E with
  R_GE = Rz(-90 deg): E's x (east) is G's -Y, E's y (north) is G's +X, E's z is G's z. Hence
  q_GS = q_GE * q_ES, quaternions (w, x, y, z), sensor-to-global.
- Coil gating. While a coil of the body-worn source is on, the magnetometer measures the coil's field
  as well as the earth's, and after switch-off its ~10 Hz front end (time constant ~16 ms) still
  decays. Those samples must not reach the heading correction: the caller says per sample whether the
  magnetometer is free of coil field (``mag_valid``), and the estimator also skips the
  ``mag_holdoff_s`` after every invalid sample. Skipped samples go to VQF as [0, 0, 0], which VQF
  itself defines as "no magnetometer sample" (it then runs gyr + acc only).
- The expected earth field. If the configured norm and dip are given, VQF's disturbance detector starts
  with them as its reference (instead of learning one after ``magNewFirstTime``), so a distorted field
  (norm off by more than ``mag_norm_rel_threshold`` or dip by more than ``mag_dip_threshold_deg``) is
  rejected from the first second on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation
from vqf import VQF

from drivers.samples import PulseSchedule

# q_GE: rotation from VQF's ENU earth frame to our north-west-up frame, (w, x, y, z): -90 deg about z.
QUAT_GLOBAL_ENU = np.array([math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)])
ROT_GLOBAL_ENU = Rotation.from_quat(QUAT_GLOBAL_ENU, scalar_first=True)


@dataclass(frozen=True, slots=True)
class OrientationOptions:
    """Settings of the per-IMU estimator. Defaults are VQF's own defaults plus the coil gating."""

    mag_holdoff_s: float = 0.08  # magnetometer ignored this long after a coil-on sample (5 time constants)
    earth_field_norm: float | None = None  # expected |B_earth| in the magnetometer's unit; None: learn it
    earth_field_dip_deg: float | None = None  # expected inclination, positive downward (Enschede: 67.3)
    mag_dist_rejection: bool = True  # VQF's magnetic disturbance detection and rejection
    mag_norm_rel_threshold: float = 0.1  # disturbance if | |B| - norm_ref | > this * norm_ref
    mag_dip_threshold_deg: float = 10.0  # disturbance if |dip - dip_ref| > this
    tau_acc_s: float = 3.0  # VQF's inclination correction time constant
    tau_mag_s: float = 9.0  # VQF's heading correction time constant
    # The share of samples whose magnetometer reaches VQF (under the coils' hold-off) that tau_mag_s
    # was chosen for; given, a stream under another schedule scales VQF's tau_mag by its share over
    # this one (OrientationEstimator.set_coil_schedule), so the heading correction keeps its pace per
    # second: VQF corrects per sample it sees. None: tau_mag_s whatever the schedule.
    tau_mag_share: float | None = None
    rest_bias_estimation: bool = True  # gyroscope bias estimated at rest
    # VQF's rest detector: rest while, for rest_min_s (VQF's 1.5 s), every sample's gyro lies within
    # rest_th_gyr_deg_s of its 0.5 s low-pass and its accelerometer within rest_th_acc_mps2 of its own.
    # VQF's defaults (2 deg/s, 0.5 m/s^2) suit quieter gyros than the datasheet MTx's: its 0.1
    # deg/s/sqrt(Hz) over 40 Hz is 0.63 deg/s per axis per sample, so a norm above 2 deg/s comes every
    # ~30 samples and VQF never sees such an MTx at rest. The accelerometer's threshold is the one that
    # tells a slow turn from a rest: the gyro's deviation from its low-pass does not see a smooth turn
    # at all, gravity does (a turn of w rad/s leads its 0.5 s low-pass by w*g*0.5). Measured
    # (README "What ideal sensors leave"): 4 and 0.1 on the simulated MTx lower Table I's orientation
    # error on every row, but cost BROAD's real IMU 1.39 -> 3.40 deg: its gyro is quieter (0.1 deg/s
    # per axis) but its accelerometer noisier (0.04-0.07 m/s^2), and 0.1 broke its every rest. A
    # setting for the IMU at hand, VQF's own by default; the pipeline derives them from the noise
    # its filter options give each MTx unless they are set (PipelineOptions.rest_th_noise_factor).
    rest_th_gyr_deg_s: float = 2.0
    rest_th_acc_mps2: float = 0.5
    motion_bias_estimation: bool = True  # ... and during motion
    vqf_params: dict[str, float | bool] = field(default_factory=dict)  # any further VQF parameter by name
    # Static start: if the MTx was still for the first static_init_s (per-axis gyro std below
    # static_max_std_radps), its mean rate is its bias, handed to VQF. Why: VQF's own rest detection
    # misses an MTx whose bias exceeds a couple of deg/s, and an unestimated bias b leaves a tilt error
    # of about b * tau_acc (2 deg/s * 3 s = 6 deg) and a heading drift. 0 disables it.
    static_init_s: float = 1.0
    static_max_std_radps: float = 0.03
    # ... and the accelerometer's per-axis std below static_max_acc_std_mps2: the gyro alone cannot
    # tell a slow turn from a bias (the bench's hand, moving at ~1 deg/s from the first second on, gave
    # VQF a 1.4 deg/s "bias" with a 0.07 deg/s sigma: its heading drifted 17 deg in 27 s, noiseless
    # data included), but a turn of 1 deg/s moves gravity by 0.17 m/s^2 a second. 0.025 is twice the
    # MTx's accelerometer noise (0.011 m/s^2 RMS at 30 Hz); the bench's hand showed 0.04-0.05.
    static_max_acc_std_mps2: float = 0.025
    # ... and, with static_field, the earth field's norm and dip over the start's usable magnetometer
    # samples (at least static_field_min_samples) become VQF's reference, unless earth_field_norm/dip
    # are given. Why: VQF accepts its first reference only after 5 s of consistent field while turning
    # faster than 20 deg/s (magNewFirstTime, magNewMinGyr); a source MTx on the lower back rarely turns
    # that fast, so on a 10-minute walk its VQF never had one, called every sample disturbed and drifted
    # 14 deg in heading (UNDER_COILS turns this on; off, VQF as published).
    static_field: bool = False
    static_field_min_samples: int = 10
    # Beyond VQF, for an MTx that did not start still (a daemon restarted while its wearer walks):
    # motion_field_after_s > 0: if VQF has no earth-field reference this long after the start (and
    # none is configured), the field's mean norm and dip over the usable samples of the second half
    # of that time become one, the dip measured against VQF's own inclination (which has converged by
    # then). Without it such a source VQF never has a reference and its heading drifts without bound.
    motion_field_after_s: float = 0.0
    # Beyond VQF, across a gap in the samples (a link lost and back, a Bluetooth drop-out): up to
    # relevel_after_gap_s the motion in it is taken as the rate after it, held (VQF integrates that
    # sample once per sampling instant). Longer, the motion is unknown: held, a walking MTx's rate
    # turned it by tens of degrees it never turned (arm walking, a 2 s gap: the source 42 deg off and
    # the position metres). Then the sample after the gap is integrated once and VQF starts its
    # inclination and heading corrections afresh, as at its start (its averaging start of the
    # accelerometer's low-pass, its fast first heading gains), keeping its gyro bias, bias sigma and
    # earth-field reference. inf: always held.
    relevel_after_gap_s: float = math.inf
    # ... after such a restart VQF's inclination is the mean of the accelerometer since it: in motion
    # (its spread above relevel_calm_acc_std_mps2 over the first 0.1 s and on) 20 deg off in the first
    # 0.25 s of a walking arm, 6 deg at 0.5 s, 4 at 1 s. Until relevel_settle_s has passed, or the MTx
    # is seen calm, VQF is "settling" and its users (the pipeline's Xi) leave it out.
    relevel_settle_s: float = 1.0
    relevel_calm_acc_std_mps2: float = 0.5
    settle_at_start: bool = False  # ... and VQF's own start, the same averaging start, settles alike
    # Beyond VQF, for an MTx that has never been at rest (its bias sigma never within
    # heading_bias_known_sigma_radps): VQF cannot estimate the gyro bias about the vertical in
    # motion, and its heading then lags by that bias times its heading time constant (a source
    # started mid-walk: ~9 deg). heading_bias_window_s > 0: over each such window with an earth-field
    # reference and no disturbance, the slope of VQF's heading correction is that bias, and
    # heading_bias_gain of it is taken out of VQF's bias estimate if it exceeds heading_bias_min_radps
    # (a slope that small is as likely VQF's heading noise: on BROAD trials started mid-way, 0.2 deg/s
    # cost the fast rotation 2.8 -> 5.0 deg). Idle once VQF knows its bias.
    heading_bias_window_s: float = 0.0
    heading_bias_gain: float = 1.0
    heading_bias_min_radps: float = math.radians(0.4)
    heading_bias_known_sigma_radps: float = math.radians(0.3)

    @property
    def per_sample_only(self) -> bool:
        """Whether something runs between VQF's updates (the batch estimate then goes sample by sample)."""
        return self.takes_motion_field or self.heading_bias_window_s > 0

    @property
    def takes_motion_field(self) -> bool:
        """Whether motion_field_after_s applies (on, and no earth field configured)."""
        return self.motion_field_after_s > 0 and self.earth_field_norm is None

    def validate(self) -> None:
        if not self.mag_holdoff_s >= 0 or not math.isfinite(self.mag_holdoff_s):
            raise ValueError(f"orientation options: mag_holdoff_s must be >= 0 s, got {self.mag_holdoff_s}")
        if (self.earth_field_norm is None) != (self.earth_field_dip_deg is None):
            raise ValueError(
                "orientation options: give both earth_field_norm and earth_field_dip_deg, or neither"
            )
        if self.earth_field_norm is not None and not self.earth_field_norm > 0:
            raise ValueError(
                f"orientation options: earth_field_norm must be > 0, got {self.earth_field_norm}"
            )
        if self.earth_field_dip_deg is not None and not -90.0 <= self.earth_field_dip_deg <= 90.0:
            raise ValueError(
                "orientation options: earth_field_dip_deg must lie in [-90, 90], "
                f"got {self.earth_field_dip_deg}"
            )
        for name, value in (("tau_acc_s", self.tau_acc_s), ("tau_mag_s", self.tau_mag_s)):
            if not value > 0:
                raise ValueError(f"orientation options: {name} must be > 0 s, got {value}")
        if self.tau_mag_share is not None and not 0.0 < self.tau_mag_share <= 1.0:
            raise ValueError("orientation options: tau_mag_share must lie in (0, 1] or be None, "
                             f"got {self.tau_mag_share}")
        if not (isinstance(self.static_field_min_samples, int) and self.static_field_min_samples >= 1):
            raise ValueError("orientation options: static_field_min_samples must be an integer >= 1, "
                             f"got {self.static_field_min_samples!r}")
        if not (math.isfinite(self.motion_field_after_s) and self.motion_field_after_s >= 0):
            raise ValueError("orientation options: motion_field_after_s must be >= 0 s (0: off), "
                             f"got {self.motion_field_after_s}")
        if not self.relevel_after_gap_s >= 0:
            raise ValueError("orientation options: relevel_after_gap_s must be >= 0 s (inf: off), "
                             f"got {self.relevel_after_gap_s}")
        for name, value in (("relevel_settle_s", self.relevel_settle_s),
                            ("relevel_calm_acc_std_mps2", self.relevel_calm_acc_std_mps2),
                            ("heading_bias_window_s", self.heading_bias_window_s),
                            ("heading_bias_min_radps", self.heading_bias_min_radps)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"orientation options: {name} must be >= 0, got {value}")
        if not 0.0 < self.heading_bias_gain <= 2.0:
            raise ValueError("orientation options: heading_bias_gain must lie in (0, 2], "
                             f"got {self.heading_bias_gain}")
        if not self.heading_bias_known_sigma_radps > 0:
            raise ValueError("orientation options: heading_bias_known_sigma_radps must be > 0, "
                             f"got {self.heading_bias_known_sigma_radps}")
        for name, value in (("rest_th_gyr_deg_s", self.rest_th_gyr_deg_s),
                            ("rest_th_acc_mps2", self.rest_th_acc_mps2),
                            ("static_max_std_radps", self.static_max_std_radps),
                            ("static_max_acc_std_mps2", self.static_max_acc_std_mps2)):
            if not value > 0:
                raise ValueError(f"orientation options: {name} must be > 0, got {value}")

    def vqf_kwargs(self) -> dict[str, float | bool]:
        kwargs: dict[str, float | bool] = {
            "tauAcc": self.tau_acc_s,
            "tauMag": self.tau_mag_s,
            "magDistRejectionEnabled": self.mag_dist_rejection,
            "magNormTh": self.mag_norm_rel_threshold,
            "magDipTh": self.mag_dip_threshold_deg,
            "restBiasEstEnabled": self.rest_bias_estimation,
            "motionBiasEstEnabled": self.motion_bias_estimation,
            "restThGyr": self.rest_th_gyr_deg_s,
            "restThAcc": self.rest_th_acc_mps2,
        }
        kwargs.update(self.vqf_params)
        return kwargs


# Left multiplication by q_GE = c (1, 0, 0, -1), c = sqrt(1/2), written out (Hamilton product):
#   q_GE * (w, x, y, z) = c * (w + z, x + y, y - x, z - w)
# (the test checks it against scipy). Elementwise, so one row and a batch round identically, and the
# per-sample cost stays at a few additions (the daemon runs one per MTx per sample).
_C = math.sqrt(0.5)
_CALM_S = 0.1


def holdoff_samples(rate_hz: float, holdoff_s: float) -> int:
    """Whole samples after an invalid one during which the magnetometer stays ignored."""
    return int(math.ceil(holdoff_s * rate_hz - 1e-9))


def usable_mag_mask(mag_valid: np.ndarray, holdoff: int) -> np.ndarray:
    """Sample k may use its magnetometer iff samples k-holdoff .. k are all valid.

    Vectorised: index of the last invalid sample at or before k (running maximum), then distance > holdoff.
    """
    valid = np.asarray(mag_valid, dtype=bool)
    idx = np.arange(valid.size)
    last_invalid = np.maximum.accumulate(np.where(valid, -(holdoff + 1), idx))
    return (idx - last_invalid) > holdoff


def magnetometer_share(coil_on: tuple[bool, ...], holdoff: int) -> float:
    """The share of one repeating cycle's samples whose magnetometer reaches VQF (``coil_on``:
    PulseSchedule.coil_on_samples): usable_mag_mask over enough repeats that the cycle before the
    last one holds the hold-off reaching into it."""
    n = len(coil_on)
    valid = ~np.tile(np.asarray(coil_on, dtype=bool), 2 + holdoff // n)
    return float(usable_mag_mask(valid, holdoff)[-n:].mean())


# The tracker's settings (tracker.pipeline's default, the daemon's [orientation]): under the coils only
# 40 % of the samples reach VQF's heading correction (the schedule's pulses and their hold-off mask
# samples 0-42 of 72), and VQF's per-sample tau_mag of 9 s then acts as 22 s. 4.5 s makes it 11 s.
# The `fast` schedule (tracker.magnetic.schedules) leaves 25 % (27 of 36 masked): tau_mag_share
# scales VQF's tau to 2.8 s there (README "A faster schedule of the same energy": a 10-minute walk's
# last minute 2.62 deg with it, 4.34 without, 2.64 under the paper's schedule; seed 0).
# Measured (tracker eval-long, README "Long runs"): minute 10 of a simulated walk without rest at
# 17-23 mm / 1.7-2.7 deg instead of 29-42 mm / 3.6-5.4 deg at 9 s (seeds 0-1, static_field on in
# both; without it 48-81 mm / 7.8-8.6 deg); Table I (10 runs per row) within 0.1 mm and 0.01-0.03 deg
# lower, but the bench +1.4 mm / +0.12 deg; on BROAD, gated as under the coils, 1.80 -> 1.88 deg (the
# real gyros of its short trials drift less than the simulated MTx's 0.01 deg/s/sqrt(s)). The motion
# field at 6 s (2026-12-21; README "Started in motion"): a source started mid-walk 13.2 -> 10.0 deg in
# its last 3 s; BROAD gated alike 1.88 -> 1.39 deg; Table I and the long walks unchanged. The heading
# bias at 1.5 s (README "Started in motion"): that source 9.9 -> 1.8 deg; idle after a still start.
_PAPER = PulseSchedule()
PAPER_SCHEDULE_MAG_SHARE = magnetometer_share(  # 29 / 72
    _PAPER.coil_on_samples(), holdoff_samples(_PAPER.rate_hz, OrientationOptions().mag_holdoff_s))
UNDER_COILS = OrientationOptions(static_field=True, tau_mag_s=4.5, tau_mag_share=PAPER_SCHEDULE_MAG_SHARE,
                                 motion_field_after_s=6.0, relevel_after_gap_s=0.25,
                                 heading_bias_window_s=1.5, settle_at_start=True)


def quat_global_from_enu(quat_enu_sensor: np.ndarray) -> np.ndarray:
    """(N, 4) or (4,) sensor-to-ENU quaternions (w, x, y, z) -> sensor-to-G (north, west, up)."""
    q = np.asarray(quat_enu_sensor, dtype=float)
    if q.shape == (4,):  # the daemon's case, one MTx per sample: np.stack costs more than the sums
        w, x, y, z = q.tolist()
        return np.array((_C * (w + z), _C * (x + y), _C * (y - x), _C * (z - w)))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return _C * np.stack((w + z, x + y, y - x, z - w), axis=-1)


def quat_enu_from_global(quat_global_sensor: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quat_global_from_enu`: q_EG * q = c * (w - z, x - y, x + y, w + z)."""
    q = np.asarray(quat_global_sensor, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return _C * np.stack((w - z, x - y, x + y, w + z), axis=-1)


def _make_vqf(rate_hz: float, options: OrientationOptions) -> VQF:
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"orientation: rate_hz must be a positive number, got {rate_hz}")
    options.validate()
    try:
        vqf = VQF(1.0 / rate_hz, **options.vqf_kwargs())
    except TypeError as exc:  # an unknown name in vqf_params
        raise ValueError(f"orientation options: bad VQF parameter in vqf_params: {exc}") from None
    if options.earth_field_norm is not None:
        # VQF's dip is -asin(B_up / |B|) in radians: positive for a field pointing down (north hemisphere).
        vqf.setMagRef(float(options.earth_field_norm), math.radians(float(options.earth_field_dip_deg)))
    return vqf


def static_bias_radps(gyr: np.ndarray, acc: np.ndarray, options: OrientationOptions) -> np.ndarray | None:
    """The gyro bias from a still start (rows of rad/s and m/s^2), or None if the MTx moved (its gyro
    or its accelerometer varied more than the options allow) or rows are missing."""
    g = np.asarray(gyr, dtype=float)
    a = np.asarray(acc, dtype=float)
    if len(g) < 2 or a.shape != g.shape or not (np.isfinite(g).all() and np.isfinite(a).all()):
        return None
    if (g.std(axis=0) > options.static_max_std_radps).any():
        return None
    if (a.std(axis=0) > options.static_max_acc_std_mps2).any():
        return None
    return g.mean(axis=0)


def _static_samples(rate_hz: float, options: OrientationOptions) -> int:
    return int(round(options.static_init_s * rate_hz))


def _check_rows(name: str, arr: np.ndarray, n: int | None) -> np.ndarray:
    a = np.ascontiguousarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise ValueError(f"orientation.estimate: {name} must have shape {want}, got {a.shape}")
    return a


def estimate(
    gyr: np.ndarray,
    acc: np.ndarray,
    mag: np.ndarray | None,
    rate_hz: float,
    *,
    mag_valid: np.ndarray | None = None,
    options: OrientationOptions | None = None,
) -> np.ndarray:
    """Batch orientation: (N, 3) gyr rad/s, acc m/s^2, mag any unit (or None: 6D) -> (N, 4) q_GS (w,x,y,z).

    ``mag_valid`` (N,) bool: False while a coil is on (the hold-off follows). Rows of mag that are not
    finite are skipped too (a missing sample, no hold-off). gyr and acc must be finite: a NaN would
    poison the filter for good, so it is refused with the row named.
    """
    options = options or OrientationOptions()
    gyr_a = _check_rows("gyr", gyr, None)
    n = gyr_a.shape[0]
    acc_a = _check_rows("acc", acc, n)
    for name, a in (("gyr", gyr_a), ("acc", acc_a)):
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(f"orientation.estimate: {name} row {int(np.argmax(bad))} is not finite")
    vqf = _make_vqf(rate_hz, options)
    k = _static_samples(rate_hz, options)
    if mag is None:
        if 0 < k < n:
            first = vqf.updateBatch(gyr_a[:k], acc_a[:k])["quat6D"]
            _apply_static_start(vqf, gyr_a[:k], acc_a[:k], None, options)
            rest = vqf.updateBatch(gyr_a[k:], acc_a[k:])["quat6D"]
            return quat_global_from_enu(np.concatenate([first, rest]))
        return quat_global_from_enu(vqf.updateBatch(gyr_a, acc_a)["quat6D"])
    mag_a = _check_rows("mag", mag, n).copy()
    use = np.isfinite(mag_a).all(axis=1)
    if mag_valid is not None:
        valid = np.asarray(mag_valid, dtype=bool)
        if valid.shape != (n,):
            raise ValueError(f"orientation.estimate: mag_valid must have shape ({n},), got {valid.shape}")
        use &= usable_mag_mask(valid, holdoff_samples(rate_hz, options.mag_holdoff_s))
    if options.per_sample_only:
        # the motion field or the heading bias act between VQF's updates: sample by sample, as the
        # streaming estimator
        est = OrientationEstimator(rate_hz, options)
        flags = [True] * n if mag_valid is None else valid.tolist()
        return np.array([est.update(gyr_a[i], acc_a[i], mag_a[i], flags[i]) for i in range(n)])
    mag_a[~use] = 0.0  # VQF's own "no magnetometer sample" marker
    if 0 < k < n:
        first = vqf.updateBatch(gyr_a[:k], acc_a[:k], mag_a[:k])["quat9D"]
        _apply_static_start(vqf, gyr_a[:k], acc_a[:k], mag_a[:k], options)
        rest = vqf.updateBatch(gyr_a[k:], acc_a[k:], mag_a[k:])["quat9D"]
        return quat_global_from_enu(np.concatenate([first, rest]))
    return quat_global_from_enu(vqf.updateBatch(gyr_a, acc_a, mag_a)["quat9D"])


def static_field_reference(acc: np.ndarray, mag: np.ndarray) -> tuple[float, float] | None:
    """(norm in the magnetometer's unit, dip in degrees, positive downward) of the earth field seen by a
    still MTx: the mean field against the mean specific force (which points up), VQF's definition of
    the dip (-asin(B_up / |B|)). None without rows or with a zero field or force."""
    if len(acc) == 0 or len(mag) == 0:
        return None
    b = np.mean(mag, axis=0)
    up = np.mean(acc, axis=0)
    nb, nu = float(np.linalg.norm(b)), float(np.linalg.norm(up))
    if not (nb > 0 and nu > 0 and math.isfinite(nb + nu)):
        return None
    s = float(np.clip(b @ up / (nb * nu), -1.0, 1.0))
    return nb, -math.degrees(math.asin(s))


def _apply_static_start(vqf: VQF, gyr_start: np.ndarray, acc_start: np.ndarray, mag_start: np.ndarray | None,
                        options: OrientationOptions) -> bool:
    """The static start's gyro bias (and, with options.static_field, its earth-field reference) for VQF.
    mag_start: the start's magnetometer rows, the unusable ones zero (VQF's marker), or None."""
    bias = static_bias_radps(gyr_start, acc_start, options)
    if bias is None:
        return False
    # sigma: the mean of n samples of the MTx's ~0.011 rad/s noise, floored at 0.05 deg/s
    sigma = max(float(gyr_start.std(axis=0).max()) / np.sqrt(len(gyr_start)), math.radians(0.05))
    vqf.setBiasEstimate(np.ascontiguousarray(bias), sigma)
    if options.static_field and options.earth_field_norm is None and mag_start is not None:
        usable = mag_start.any(axis=1)
        if int(usable.sum()) >= options.static_field_min_samples:
            ref = static_field_reference(acc_start[usable], mag_start[usable])
            if ref is not None:
                vqf.setMagRef(ref[0], math.radians(ref[1]))
    return True


def _up_in_sensor(q_enu_sensor) -> tuple[float, float, float]:
    """ENU's up axis in the sensor frame: the third row of R(q), q = (w, x, y, z) sensor-to-ENU."""
    w, x, y, z = q_enu_sensor
    return 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)


class _HeadingBias:
    """OrientationOptions.heading_bias_window_s, run after each VQF update until VQF knows its bias."""

    def __init__(self, vqf: VQF, rate_hz: float, options: OrientationOptions) -> None:
        self.vqf = vqf
        self.window = max(2, int(round(options.heading_bias_window_s * rate_hz)))
        self.window_s = self.window / rate_hz
        self.gain = options.heading_bias_gain
        self.known = options.heading_bias_known_sigma_radps
        self.min_rate = options.heading_bias_min_radps
        self.n = 0
        self.delta0: float | None = None
        self.clean = False

    def step(self) -> bool:
        """True once VQF knows its bias (the caller drops it)."""
        vqf = self.vqf
        bias, sigma = vqf.getBiasEstimate()
        if sigma <= self.known:
            return True
        if self.delta0 is None:
            self._start()
            return False
        self.clean = self.clean and not vqf.getMagDistDetected()
        self.n += 1
        if self.n < self.window:
            return False
        if self.clean and vqf.getMagRefNorm() > 0:
            # VQF's heading correction delta follows the 6D heading's drift: its slope is minus the
            # bias about the vertical (ENU up), which goes into the sensor-frame bias along up
            d = vqf.getDelta() - self.delta0
            d = (d + math.pi) % (2.0 * math.pi) - math.pi
            b_up = -self.gain * d / self.window_s
            u0, u1, u2 = _up_in_sensor(vqf.getQuat6D().tolist())
            if abs(b_up) > self.min_rate:
                vqf.setBiasEstimate(np.array([bias[0] + b_up * u0, bias[1] + b_up * u1, bias[2] + b_up * u2]),
                                    -1.0)
        self._start()
        return False

    def _start(self) -> None:
        vqf = self.vqf
        self.n = 0
        self.delta0 = float(vqf.getDelta())
        self.clean = vqf.getMagRefNorm() > 0 and not vqf.getMagDistDetected() and vqf.state["kMagInit"] == 0.0


class _MotionField:
    """OrientationOptions.motion_field_after_s, run after each VQF update until it has decided."""

    def __init__(self, vqf: VQF, rate_hz: float, options: OrientationOptions) -> None:
        self.vqf = vqf
        self.min_samples = options.static_field_min_samples
        self.n = 0
        self.at = max(2, int(round(options.motion_field_after_s * rate_hz)))
        self.norms: list[float] = []
        self.ups: list[float] = []  # the field's component along VQF's up, over its norm

    def step(self, mag: np.ndarray, used: bool) -> bool:
        """One sample's usable magnetometer row (or not); True once done (the caller drops it)."""
        self.n += 1
        vqf = self.vqf
        if used and 2 * self.n > self.at:
            m0, m1, m2 = mag.tolist()
            norm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            if norm > 0:
                u0, u1, u2 = _up_in_sensor(vqf.getQuat6D().tolist())
                self.norms.append(norm)
                self.ups.append((u0 * m0 + u1 * m1 + u2 * m2) / norm)
        if self.n < self.at:
            return False
        if vqf.getMagRefNorm() == 0.0 and len(self.norms) >= self.min_samples:
            up = min(1.0, max(-1.0, math.fsum(self.ups) / len(self.ups)))
            vqf.setMagRef(math.fsum(self.norms) / len(self.norms), -math.asin(up))
        return True


class OrientationEstimator:
    """Streaming form of :func:`estimate` for the daemon: one :meth:`update` per IMU sample.

    Feeding the same samples gives the same quaternions as :func:`estimate`, bit for bit (same VQF core,
    same gating).
    """

    def __init__(self, rate_hz: float, options: OrientationOptions | None = None) -> None:
        self.options = options or OrientationOptions()
        self.rate_hz = float(rate_hz)
        self._vqf = _make_vqf(self.rate_hz, self.options)
        self._tau_mag_s = self.options.tau_mag_s
        self._holdoff = holdoff_samples(self.rate_hz, self.options.mag_holdoff_s)
        self._since_invalid = self._holdoff + 1  # samples since the last coil-on sample
        self._mag_used = False
        self._zero = np.zeros(3)
        self._static_n = _static_samples(self.rate_hz, self.options)
        self._static_gyr: list[np.ndarray] | None = [] if self._static_n > 0 else None
        self._static_acc: list[np.ndarray] | None = [] if self._static_n > 0 else None
        self._static_mag: list[np.ndarray] | None = [] if self._static_n > 0 else None
        self._motion_field = (_MotionField(self._vqf, self.rate_hz, self.options)
                              if self.options.takes_motion_field else None)
        self._heading_bias = (_HeadingBias(self._vqf, self.rate_hz, self.options)
                              if self.options.heading_bias_window_s > 0 else None)
        # while settling: samples since the corrections (re)started, the sum and sum of squares of acc
        self._restart_acc: list[float] | None = None
        self._settling = False
        if self.options.settle_at_start:  # VQF's own start: its averaging start, as after a gap
            self._begin_settling()
        self._n_updates = 0
        self._n_mag_used = 0
        self._compass_confirmed = False  # VQF's disturbance detector has once been clear (compass_disturbed)
        self._calm_n = max(2, int(round(_CALM_S * self.rate_hz)))

    def update(
        self, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray | None, mag_valid: bool = True
    ) -> np.ndarray:
        """One sample in, q_GS (w, x, y, z) out. Non-finite gyr/acc raise ValueError, state untouched."""
        g = np.ascontiguousarray(gyr, dtype=np.float64)
        a = np.ascontiguousarray(acc, dtype=np.float64)
        if g.shape != (3,) or a.shape != (3,):
            raise ValueError(
                f"OrientationEstimator.update: gyr and acc must be (3,), got {g.shape}, {a.shape}"
            )
        if not math.isfinite(sum(g.tolist()) + sum(a.tolist())):  # NaN, inf (or absurdly large)
            raise ValueError(f"OrientationEstimator.update: gyr {g} or acc {a} is not finite")
        if mag_valid:
            self._since_invalid += 1
        else:
            self._since_invalid = 0
        use = False
        m = self._zero
        if mag is not None:
            m = np.ascontiguousarray(mag, dtype=np.float64)
            if m.shape != (3,):
                raise ValueError(f"OrientationEstimator.update: mag must be (3,), got {m.shape}")
            use = self._since_invalid > self._holdoff and math.isfinite(sum(m.tolist()))
        self._mag_used = use
        self._n_updates += 1
        self._n_mag_used += use
        m_used = m if use else self._zero
        self._vqf.update(g, a, m_used)
        acc_sums = self._restart_acc
        if acc_sums is not None:
            a0, a1, a2 = a.tolist()
            acc_sums[0] += 1.0
            acc_sums[1] += a0
            acc_sums[2] += a1
            acc_sums[3] += a2
            acc_sums[4] += a0 * a0 + a1 * a1 + a2 * a2
            self._settling = self._still_settling(acc_sums)
        if self._motion_field is not None and self._motion_field.step(m_used, use):
            self._motion_field = None
        if self._heading_bias is not None and self._heading_bias.step():
            self._heading_bias = None
        if self._static_gyr is not None:
            self._static_gyr.append(g.copy())
            self._static_acc.append(a.copy())
            self._static_mag.append(m_used.copy())
            if len(self._static_gyr) == self._static_n:
                _apply_static_start(self._vqf, np.array(self._static_gyr), np.array(self._static_acc),
                                    np.array(self._static_mag), self.options)
                self._static_gyr = self._static_acc = self._static_mag = None
        w, x, y, z = self._vqf.getQuat9D().tolist()  # quat_global_sensor, without its array checks
        return np.array((_C * (w + z), _C * (x + y), _C * (y - x), _C * (z - w)))

    def update_steps(
        self, steps: int, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray | None,
        mag_valid: bool = True, max_held: int | None = None,
    ) -> np.ndarray:
        """The sample ``steps`` sampling instants after the last one (1: the next), across the gap's
        missing samples as OrientationOptions.relevel_after_gap_s says: held at this sample's rate
        (``steps`` updates, at most ``max_held``), or, longer, one update after VQF's corrections
        start afresh."""
        missing = steps - 1
        if missing > 0 and missing > self.options.relevel_after_gap_s * self.rate_hz:
            values = np.asarray(gyr, dtype=float).tolist() + np.asarray(acc, dtype=float).tolist()
            if math.isfinite(sum(values)):
                self._restart_corrections()  # else update raises, the state untouched
            return self.update(gyr, acc, mag, mag_valid)
        n = steps if max_held is None else min(steps, max_held)
        for _ in range(n - 1):
            self.update(gyr, acc, mag, mag_valid)
        return self.update(gyr, acc, mag, mag_valid)

    def _restart_corrections(self) -> None:
        """After a gap of unknown motion: VQF's accelerometer low-pass (in its gyro-integrated frame,
        where the gap's rotation is missing) and the motion bias estimator's low-passes start again
        with their averaging start, so the inclination follows the accelerometer within tau_acc
        instead of unlearning the old one over it; the heading correction's gain starts at 1 and
        falls as 1/N for tau_mag (kMagInit, VQF's start). Bias, bias sigma, rest detection and the
        earth-field reference stay."""
        state = self._vqf.state
        for key in ("accLpState", "motionBiasEstRLpState", "motionBiasEstBiasLpState"):
            state[key] = [math.nan] * len(state[key])
        state["kMagInit"] = 1.0
        self._vqf.state = state
        self._begin_settling()

    def _begin_settling(self) -> None:
        """VQF's corrections (re)start now: settling, unless relevel_settle_s is 0."""
        self._settling = self.options.relevel_settle_s > 0
        self._restart_acc = [0.0] * 5 if self._settling else None

    def set_coil_schedule(self, coil_on: tuple[bool, ...]) -> None:
        """The armed schedule's coil-on samples per cycle (PulseSchedule.coil_on_samples): with
        tau_mag_share set, VQF's tau_mag becomes tau_mag_s times the share of samples its
        magnetometer then reaches (magnetometer_share) over tau_mag_share (the paper's schedule:
        tau_mag_s itself, untouched)."""
        ref = self.options.tau_mag_share
        share = magnetometer_share(coil_on, self._holdoff)
        if ref is None or not share > 0:
            return
        tau = self.options.tau_mag_s * (share / ref)
        if tau != self._tau_mag_s:
            self._vqf.setTauMag(tau)
            self._tau_mag_s = tau

    @property
    def tau_mag_s(self) -> float:
        """VQF's heading correction time constant now (tau_mag_s, or as set_coil_schedule scaled it)."""
        return self._tau_mag_s

    @property
    def settling(self) -> bool:
        """Whether VQF's corrections (re)started, after a gap or at its start (settle_at_start), less
        than relevel_settle_s ago and the MTx has not been seen calm since."""
        return self._settling

    def _still_settling(self, acc_sums: list[float]) -> bool:
        """After this sample; once settled, the sums are no longer kept."""
        n = acc_sums[0]
        settled = n >= self.options.relevel_settle_s * self.rate_hz
        if not settled and n >= self._calm_n:
            var = (acc_sums[4] - (acc_sums[1] ** 2 + acc_sums[2] ** 2 + acc_sums[3] ** 2) / n) / n
            settled = var < self.options.relevel_calm_acc_std_mps2**2
        if settled:
            self._restart_acc = None
        return not settled

    @property
    def quat_global_sensor(self) -> np.ndarray:
        """Current 9D estimate (6D heading drift stays if the magnetometer was never usable)."""
        return quat_global_from_enu(self._vqf.getQuat9D())

    @property
    def mag_used(self) -> bool:
        """Whether the last sample's magnetometer reached the heading correction."""
        return self._mag_used

    @property
    def mag_used_fraction(self) -> float:
        """The share of the samples so far whose magnetometer reached the heading correction (under
        the coils about 0.4): VQF's heading time constant acts as tau_mag_s divided by it."""
        return self._n_mag_used / self._n_updates if self._n_updates else 0.0

    @property
    def gyr_bias_radps(self) -> np.ndarray:
        """VQF's gyroscope bias estimate, sensor frame."""
        return np.asarray(self._vqf.getBiasEstimate()[0], dtype=float)

    @property
    def gyr_bias_sigma_radps(self) -> float:
        return float(self._vqf.getBiasEstimate()[1])

    @property
    def rest_detected(self) -> bool:
        return bool(self._vqf.getRestDetected())

    @property
    def mag_disturbed(self) -> bool:
        """VQF's verdict that the earth-field norm or dip is off (also before it holds a reference)."""
        return bool(self._vqf.getMagDistDetected())

    @property
    def compass_disturbed(self) -> bool:
        """The earth field of the magnetometer samples it uses is off the reference VQF holds (norm by
        more than ``mag_norm_rel_threshold`` or dip by more than ``mag_dip_threshold_deg``): the pose's
        COMPASS_DISTURBED. False until VQF's detector has once found the field at its reference (it
        starts out "disturbed", for the first second or so of a run: nothing confirmed yet, which is
        not metal). Read once per sample by the pipeline."""
        if not self._vqf.getMagDistDetected():
            self._compass_confirmed = True
            return False
        return self._compass_confirmed

    @property
    def mag_reference(self) -> tuple[float, float]:
        """The accepted earth-field reference: (norm in the magnetometer's unit, dip in degrees)."""
        return float(self._vqf.getMagRefNorm()), math.degrees(float(self._vqf.getMagRefDip()))
