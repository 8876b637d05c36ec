"""The pure pipeline: decoded Xbus Master samples and coil-board events in, Poses out.

No clocks, files or sockets: the output depends only on the sequence of inputs, so live, replay and
simulation give the same poses bit for bit from the same bytes. Time is the sample index.

Per sample k:
1. every MTx's orientation (VQF) is updated, its magnetometer gated off while a coil is on (the
   schedule armed on the board says when) and during a hold-off after;
2. each remote segment's fusion filter predicts one step (or the gap's steps) with the sensor's
   specific force and rate and the source's specific force in G (paper Eq. 8);
3. each segment's pulse demodulator takes the sample; a finished pulse cycle gives a magnetic fix,
   which corrects the filter *at the sample it refers to*: the filter is restored to its snapshot
   there, updated, and re-propagated with the logged inputs to k (the demodulator needs the
   post-pulse baseline, so a fix is ready ~0.2 s after its cycle: applying it "now" would compare
   a 0.2 s old position with the current one);
4. a Pose per initialised segment.

Lever arm. The source MTx sits ``source_imu_offset_m`` (source frame) from the coil centre. The
filter tracks p' = p_sensor - p_source_imu, for which a_net = R_GS f_S - R_GM f_M holds exactly
(gravity cancels; no angular acceleration is needed). The coil-centre-relative position, which the
magnetic fix measures and the Pose reports, is p = p' + R_GM r, and its velocity v = v' + w_G x (R_GM r).
"""

from __future__ import annotations

import copy
import math
from bisect import bisect_right
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from drivers.samples import BusSample, CoilFault, CoilFaultKind, PulseEvent, ScheduleArmed
from tracker.coil_model import CoilSet
from tracker.fusion.filter import N_CORE, TH_IDX, V_IDX, FilterInputError, FusionFilter
from tracker.fusion.gating import DisturbanceMonitor, chi2_gate, joint_gate_excess
from tracker.fusion.hemisphere import HemisphereVote, HemisphereVoteOptions
from tracker.fusion.joint import JointFit, JointGeometry, JointOptions, joint_measurement
from tracker.fusion.options import FilterOptions
from tracker.fusion.stillness import StillnessDetector, ZeroVelocityOptions
from tracker.fusion.tight import TightOptions, apply_pulse, pulse_current_a
from tracker.magnetic.calibration import coil_set_from_options
from tracker.magnetic.demodulation import UNUSABLE_PULSE, PulseDemodulator, PulseField, PulseFlags
from tracker.magnetic.options import MagneticOptions
from tracker.magnetic.solver import MagneticFix, Prediction, fix_to_global, solve_fields
from tracker.orientation import UNDER_COILS, OrientationEstimator, OrientationOptions
from tracker.pose import Pose, PoseFlags
from tracker.so3 import cross3, log_so3, matrix_from_quat, rotation_from_matrix, skew

# VQF with its own defaults plus the static start (OrientationOptions.static_init_s): the MTx's gyro
# bias (about 1 deg/s per axis) often exceeds what VQF's rest detection tolerates, and an unestimated
# bias tilts the source by several degrees (measured: source orientation RMS 4.1 deg -> 1.3 deg over
# 15 simulated runs; /tmp-free reproduction: tracker eval, source_orientation_rms_deg).
TRACKER_ORIENTATION = UNDER_COILS

# The cost of deferred work in units of about one predict with its snapshot (~25 us; run_deferred
# spends PipelineOptions.deferred_units_per_sample of them per sample): one pulse's measurement update
# (~0.45 ms with its model and Jacobian), one 6-DOF solve (~1.3 ms, with its closed form and checks).
PULSE_UPDATE_UNITS = 16
SOLVE_UNITS = 100
DEMOD_UNITS = 40  # one pulse cycle's demodulation (~1 ms), charged to the same budget

# PoseFlags as plain ints for the per-sample path (see _Segment.flags)
_GAP = PoseFlags.GAP.value
_SENSOR_LOST = PoseFlags.SENSOR_LOST.value
_SOURCE_LOST = PoseFlags.SOURCE_LOST.value
_PREDICTION_ONLY = PoseFlags.PREDICTION_ONLY.value
_COMPASS_DISTURBED = PoseFlags.COMPASS_DISTURBED.value
_BASELINE_UNSTABLE = PulseFlags.BASELINE_UNSTABLE
_PROVISIONAL = PulseFlags.PROVISIONAL
_UNUSABLE_BUT_BASELINE = UNUSABLE_PULSE & ~PulseFlags.BASELINE_UNSTABLE

FixTime = Literal["end", "middle"]
Coupling = Literal["loose", "tight"]
FixCovariance = Literal["constant", "solver"]


@dataclass(frozen=True)
class PipelineOptions:
    """How samples become poses; the fusion method is the choice of these fields.

    ``method="paper"`` is Roetenberg et al. 2007: a 6-DOF fix per cycle taken as static, compared with
    the inertial estimate at the end of the pulse series, constant measurement noise R.
    """

    rate_hz: float = 120.0
    source_imu_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.07)
    # Which instant a cycle's fix is taken to describe: "end" of B3 (the paper) or the "middle" of
    # the pulses (magnetic.md sec. 3, first remedy).
    fix_time: FixTime = "end"
    # "constant": the configured R of FilterOptions (the paper); "solver": the fix's own 6x6
    # covariance from the solver's Jacobian (grows as r^4).
    fix_covariance: FixCovariance = "constant"
    # "loose": a 6-DOF fix per cycle (the paper); "tight": each pulse's field vector is its own
    # measurement at its own sample (issue 7), the fix only initialises.
    coupling: Coupling = "loose"
    gate: bool = False  # joint chi-square gate (99 %) on each cycle's update(s); the paper has none
    # The gate sees NIS / gate_nis_scale. The scale was 3 while the pulse covariance left out the
    # magnetometer's calibration error (MagneticOptions.mag_calibration_rel_std), which made fast
    # movement's NIS run 2-3 times its nominal chi-square; with it the walking NIS is nominal, and
    # 1.5 keeps a margin for the motion within a 60 ms pulse. Metal near a sensor gives NIS of 40-1000.
    gate_nis_scale: float = 1.5
    # tight: a cycle the gate rejects is still applied, its noise scaled by the factor it failed by
    # (counted and flagged as rejected all the same); False: rejected cycles are dropped
    soft_gate: bool = True
    # ... that factor, NIS / gate, raised to soft_gate_power. A cycle that metal distorts carries a
    # bias b, not noise: its NIS grows as b^2, so the scaled noise grows as b^(2p) and the update's
    # pull on the state as b^(1-2p): at 1 (a Cauchy-like weight of the residual) as 1/b, at 2
    # (Geman-McClure-like) as 1/b^3, so a badly distorted cycle moves the state far less. Measured
    # (2026-12-21, tight-walk-tilt, 10 runs): near metal 31.4 -> 29.6 mm, T1 latero-flexion 15.5 ->
    # 15.4, every other Table I row the same to 0.1 mm; a 5 cm ball 42.4 -> 38.5, a 6 cm one 101 ->
    # 85 mm (seeds 0-2). Dropping them (soft_gate False) was worse: 89 mm.
    soft_gate_power: float = 2.0
    # ... and such a cycle corrects position, orientation and biases but not the velocity (its gain's
    # velocity rows zeroed, FusionFilter.update_linear's hold): its three pulses, 100 ms apart and
    # each distorted by a different amount as the arm passes the metal, otherwise set a false
    # relative velocity (~0.2 m/s after one such cycle, 35 -> 295 mm in the next 1.2 s: a 4.5 cm
    # ball, seed 5). Measured (2026-12-21, tight-walk-tilt, 10 runs): near metal 29.6 -> 28.8 mm, a
    # 4.5 cm ball 38.1 -> 34.9 mm (its ungated 41.1, the clean abduction 16.8); tight near metal 84.4
    # -> 67.4. The smoother applies such cycles with the full gain (tracker.smoothing).
    soft_gate_hold_velocity: bool = True
    # ... if the velocity is known that well before the cycle (its largest per-axis sigma): after a
    # gap of unknown motion it is not, and there the rejected cycles are how it is learned again
    soft_gate_hold_max_velocity_std_mps: float = 0.1
    # tight with the gate on: a cycle whose earth-field baseline the demodulator calls unstable
    # (MagneticOptions.baseline_max_change_T, baseline_max_rms_sigma) goes to the gate like any
    # other instead of being dropped. Metal near the sensor, magnetised by the earth, changes the
    # field the moving sensor sees between the pulses and trips that fixed limit on the cycles
    # nearest the metal, whose fields are still measured; dropped, they left the filter to
    # predict through the approach (a 4.25 cm ball, seed 5: 400 mm off, 87 mm RMS), while the
    # gate weighs them by how far they miss the state's prediction. Without the gate they are
    # dropped as before. Measured (2026-12-24, tight-walk-tilt, 10 runs): near metal 28.7 -> 27.3
    # mm, a 4.25 cm ball 34.9 -> 28.9, a 4.5 cm ball 34.5 -> 31.1 (ungated 33.5, 36.8, 40.7; the
    # clean abduction 16.9).
    gate_unstable_baselines: bool = True
    # Tight coupling: apply each pulse but a cycle's last one as soon as it is known, from the cycle so
    # far (MagneticOptions.early_pulses), to the live filter only: the cycle's own pulses, demodulated
    # whole, replace them when it ends (re-propagated from the log, which the early ones leave as it
    # was). Why: the cycle's first pulse was applied 0.28 s after its middle (the third's post-pulse
    # baseline, then the work), and the causal error grows fastest at the end of the prediction.
    early_pulses: bool = False
    # Zero-velocity updates: while the source's MTx and a segment's are both still (a windowed test
    # of each one's accelerometer and gyroscope, tracker.fusion.stillness), the segment's velocity
    # relative to the source is measured as zero, in the live filter, its re-propagation and the
    # smoother alike. Why: between pulse cycles the position drifts with the velocity error a cycle
    # left; a still moment stops it (a hold, the pauses between repetitions). None: off.
    zero_velocity: ZeroVelocityOptions | None = None
    # A segment that hangs from the source's body by one joint (the thigh from the pelvis, a rigid
    # trunk): its position p = R_GM h + R_GS d from the two orientations, h and d fitted to the
    # filter's corrected positions after each cycle (tracker.fusion.joint), measured every few
    # samples while the fit's residual says the model holds; in the live filter, its
    # re-propagation and the smoother alike (the geometry logged with each sample). None: off.
    joint: JointOptions | None = None
    xi_update: bool = True  # tight: after the pulses, correct the orientation with the segment's Xi
    # Xi's error is not isotropic: VQF's inclination (accelerometer-aided) is far better than its
    # heading (0.7 vs 2.4 deg on BROAD). None: FilterOptions.xi_noise on every axis (the paper).
    xi_tilt_noise_rad: float | None = None  # per horizontal axis of G
    xi_heading_noise_rad: float | None = None  # about G's vertical
    # Tight coupling: leave the cycle's Xi out until the segment's VQF first knows its gyro bias (its
    # bias sigma at or below xi_every_max_bias_sigma_radps at some sample; the bench's hand never
    # rests, so its VQF never does). Such a VQF's bias estimate is its initial zero while the MTx's
    # bias is about 1 deg/s: its tilt errs by about that times tau_acc (the bench, seed 1: 1-6 deg)
    # and, with no earth-field reference, its heading drifts (14 deg in 20 s), both slowly. Applied
    # once a cycle as white noise, even with 3 deg of heading noise, they pulled the filter after them
    # (the bench's orientation 5.2 deg RMS over seeds 0-9, seed 1 12 deg at 15 cm, where the pulses
    # alone hold it to a fraction of a degree). A VQF that knew its bias once keeps its estimate,
    # whose sigma then grows faster than the bias walks: its Xi stays (left out once the sigma passed
    # the limit, a 16-minute walk's minutes 12-16 went from 3.2 to 6.2 deg, seeds 0-1). The loose
    # fix's Xi (Eq. 21) is always applied.
    xi_wait_for_bias: bool = False
    # Xi also every this many samples, with this heading noise (None: Xi's own), in the live filter,
    # its re-propagation and the smoother alike; None: only after each cycle (the paper's rate). Why:
    # between cycles the filter's tilt follows the gyroscope, and 1 deg of relative tilt leaks
    # 0.17 m/s^2 of gravity into a_net; VQF's tilt (0.3-0.4 deg on the arm and trunk rows) holds it.
    xi_every_samples: int | None = None
    xi_every_heading_noise_rad: float | None = None
    xi_every_tilt_noise_rad: float | None = None  # per horizontal axis of G; None: xi_tilt_noise_rad's
    # The periodic Xi only while the segment's VQF knows its gyro bias to within this (VQF's own bias
    # sigma, rad/s, logged per sample); None: always. Why: VQF's tilt error is about its bias error
    # times tau_acc (3 s) and slow (correlation time 1-4 s), not white noise at 10 Hz: a VQF that never
    # saw its MTx at rest (the bench's hand: sigma 0.4-0.5 deg/s, tilt 1-6 deg off) must not hold the
    # filter's tilt (the body rows' VQF, after the static start: 0.09-0.11 deg/s).
    xi_every_max_bias_sigma_radps: float | None = None
    tight: TightOptions = field(default_factory=TightOptions)
    motion_noise: bool = True  # tight: a pulse's noise grows with the relative speed during it
    reinit_after_rejections: int = 3  # gated cycles rejected in a row before restarting from a fix
    # ... and that restart's prior: the fix of a moving segment is off by the motion within its
    # cycle (~0.1 m while walking) and the segment moves; the filter's initial_* (a still start's
    # 10 mm, 0.05 m/s, 3 deg) made the next cycles fail and the restarts cascade (arm walking with
    # an MTx 2 s off the bus, seeds 0-2: 10 restarts, 88 mm after; with these and the settling of
    # its VQF, OrientationEstimator.settling, 1 restart, 20.5 mm).
    restart_position_std_m: float = 0.05
    restart_velocity_std_mps: float = 0.3
    restart_orientation_std_rad: float = math.radians(5.0)
    # ... but a state whose own estimate, widened by that prior, still covers the cycle's fresh fix
    # (Mahalanobis distance within the gate, 99 % x gate_nis_scale) is widened instead of replaced:
    # its velocity, biases and position stay, and the next cycles are judged against the wider
    # covariance. Why: near metal the fix is as distorted as the pulses it comes from, and a restart
    # threw away a state 2-3 cm off for a fix 7-9 cm off (a 5 cm steel ball, seed 5: 31 -> 73 mm,
    # then a second restart at once, 167 mm), where the widened state took the next good cycles
    # (58 -> 20 mm). A state gone far (a datasheet bench at 80 cm, seed 1: 2.8 m from its fix) still
    # restarts from the fix: linearised about such a state the pulses cannot pull it back.
    widen_before_restart: bool = True
    # A segment's filter (re)starts from a fix only once neither its VQF nor the source's is settling
    # (OrientationEstimator.settling: in motion, their inclination still the mean of a short stretch
    # of walking, 20 deg off at first, which leaks 3 m/s^2 of gravity into a_net). Started mid-walk
    # (arm, thigh and T1 walking from 3 s, seeds 0-2), the first 5 s: 680, 981, 325 -> 455, 147, 265 mm.
    hold_start_while_settling: bool = True
    # added to the published orientation variance per axis (Pipeline.published_covariance): VQF's
    # slow errors the filter takes as white, and the source's; 0.5 deg made the orientation NEES
    # 1.6-3.4 on the abduction and the walking rows (without: 7.5-24; consistent: 3)
    pose_orientation_floor_std_rad: float = math.radians(0.5)
    # The coils' field is the same at p and -p, so a fix cannot tell which side of the source the
    # sensor is on: the configured hemisphere decides at each (re)start, and one wrong for a segment
    # (a thigh below the source with "up" configured) mirrors it for good (arm abduction 0.9 m RMS,
    # thigh walking 1.0 m and 26 restarts). Tight coupling: from each (re)start until it is decided,
    # the cycles' 6-DOF fixes are weighed against the inertial motion (tracker.fusion.hemisphere); a
    # segment found on the far side restarts there (counted in SegmentStats, named in the status).
    # None: the configured hemisphere always.
    hemisphere_vote: HemisphereVoteOptions | None = field(default_factory=HemisphereVoteOptions)
    fixes_per_sample: int = 1  # finished pulse cycles whose application starts per sample, at most
    # The work finished cycles cost (their demodulation, fix, updates, re-propagation to now) is spread
    # over samples in units of about one predict (~25 us; a pulse update counts PULSE_UPDATE_UNITS, a
    # 6-DOF solve SOLVE_UNITS, a demodulation DEMOD_UNITS): at most this many per sample, so that no
    # sample's deferred work outlasts the idle time before the next one (with six segments a cycle's
    # six demodulations and fixes took ~40 ms at once and held back the poses behind them: daemon
    # latency p99 26-42 -> 13-17 ms). The corrections reach the poses ~2 samples later: causal
    # position RMS +0.3 mm (arm abduction/walking, T1 walking, seeds 0-2; 32 units: +1 mm, p99
    # 11-13 ms). None: each started cycle is applied whole.
    deferred_units_per_sample: int | None = 64
    demods_per_sample: int | None = 1  # pulse cycles demodulated per sample, at most (None: no limit)
    gap_accel_std_mps2: float = 3.0  # relative acceleration unknown across a gap of samples (body motion)
    # Without an accepted correction for hold_after_s (rejected cycles near metal, a silent source),
    # the relative velocity decays to zero with hold_tau_s: a wrong velocity held for seconds drifts
    # by metres, a body segment stays within reach of the source (arm_abduction_metal, 2 seeds, with
    # rejected cycles dropped: 183 -> 147 mm RMS). None: the velocity is held.
    hold_after_s: float = 0.9
    hold_tau_s: float | None = 0.3
    # the MTx's first-order low-pass time constants (s), undone on the inertial signals: 30 Hz and
    # 40 Hz bandwidth (reference/magnetic.md sec. 4); 0 leaves a signal as it is
    acc_lag_s: float = 1.0 / (2.0 * math.pi * 30.0)
    gyr_lag_s: float = 1.0 / (2.0 * math.pi * 40.0)
    # rest_th_noise_factor k > 0: each MTx's VQF rest detector (OrientationOptions.rest_th_gyr_deg_s,
    # rest_th_acc_mps2) set to k times the per-sample noise these options give the MTx: the norm
    # over three axes of its noise density times the root of its bandwidth (1 / (2 pi lag)), so the
    # detector fits the sensors configured (the datasheet MTx: 4.4 deg/s and 0.076 m/s^2, where
    # VQF's own 2 deg/s never sees it at rest). 0 (or a lag of 0, a bandwidth not known), or
    # thresholds set in the orientation options: those. Measured (2026-12-21, 10 runs per Table I
    # row against VQF's thresholds): tight-walk-tilt's orientation error lower on every row by
    # 0.04-0.08 deg, its position lower on nine rows by 0.1-0.5 mm (the abduction +0.1); the paper's
    # method's orientation
    # lower on every row; k = 5 cost the T1 rotation 0.08 deg (a turn about the vertical, which the
    # accelerometer cannot see, passed for a rest more often).
    rest_th_noise_factor: float = 4.0
    stale_after_s: float = 1.5  # since the last accepted fix longer than this -> PREDICTION_ONLY
    history_s: float = 1.5  # how far back a late fix may still be applied (filter snapshots kept)
    # A longer gap's motion is unknown (the held inputs stand for it up to here): the filter takes
    # one step and forgets the relative velocity, its position and orientation widened by the gap's
    # unknown acceleration and rate (capped: a segment stays near its joint), FusionFilter.
    # predict_unknown_motion; its orientation's VQF restarts its corrections alike
    # (OrientationOptions.relevel_after_gap_s).
    gap_unknown_after_s: float = 0.25
    gap_position_max_std_m: float = 0.15
    gap_velocity_max_std_mps: float = 0.5
    gap_rate_std_radps: float = 1.0
    gap_orientation_max_std_rad: float = math.radians(10.0)
    max_gap_samples: int = 600  # a longer gap re-initialises the segment instead of predicting across
    # A reported pulse whose field strength is below silent_field_ratio of the predicted one, where
    # the prediction stands silent_min_snr pulse-noise sigmas above zero, while another coil of the
    # cycle is heard as predicted, is a silent coil: not used. A position error cannot do that: the
    # strength goes as r^-3, so 0.3 of it takes a 49 % range error. At 3 sigma, noise alone cuts a
    # pulse's strength to 0.3 about 1 % of the time (that pulse is left out; it carries little anyway).
    silent_field_ratio: float = 0.3
    silent_min_snr: float = 3.0
    silent_after_cycles: int = 3  # pulses in a row before the coil is reported silent
    filter: FilterOptions = field(default_factory=FilterOptions)
    magnetic: MagneticOptions = field(default_factory=MagneticOptions)
    orientation: OrientationOptions = field(default_factory=lambda: TRACKER_ORIENTATION)


def method_options(name: str, base: PipelineOptions | None = None) -> PipelineOptions:
    """The named fusion methods (``--method``): "paper" (Roetenberg et al. 2007 as published) and the
    improvements of issue 7. ``base`` carries everything else (rates, geometry, noise settings)."""
    base = base or PipelineOptions()
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}: choose one of {', '.join(METHODS)}")
    changes = dict(METHODS[name])
    filter_changes = changes.pop("filter", {})
    magnetic_changes = changes.pop("magnetic", {})
    return replace(base, filter=replace(base.filter, **filter_changes),
                   magnetic=replace(base.magnetic, **magnetic_changes), **changes)


METHODS: dict[str, dict] = {
    # loosely coupled 6-DOF fix per cycle taken as static at the end of B3, constant R, Eq. 21. The
    # paper gives no R; ours is tuned for this method on the simulation (arm abduction 91 -> 69 mm RMS
    # against R = 5 mm / 3 deg), so the comparison is with the paper's method at its best.
    "paper": dict(coupling="loose", fix_time="end", fix_covariance="constant", gate=False,
                  xi_tilt_noise_rad=None, xi_heading_noise_rad=None,
                  filter=dict(mag_position_noise=0.02, mag_orientation_noise=math.radians(10.0))),
    # the paper's filter with the fix at the pulses' middle, its own r^4 covariance, gating
    "loose-plus": dict(coupling="loose", fix_time="middle", fix_covariance="solver", gate=True,
                       xi_tilt_noise_rad=math.radians(0.5), xi_heading_noise_rad=math.radians(3.0)),
    # each pulse its own measurement at its own time, gated per cycle, then Xi (tilt-weighted)
    "tight": dict(coupling="tight", gate=True, xi_update=True,
                  xi_tilt_noise_rad=math.radians(0.5), xi_heading_noise_rad=math.radians(3.0)),
    # "tight" with its pulses demodulated under the gyro walk's covariance, with the samples between
    # the pulses (MagneticOptions.walk_weighting, gap_samples): each pulse's baseline is anchored
    # close by, so 50 ms of baseline after the last pulse suffice and a cycle is applied 50 ms
    # sooner. Issue 7's causal error budget: the turning sensor's gyro walk was the largest part of
    # the pulse errors (arm abduction 10 -> 6.4 nT per axis); position RMS 11-32 % lower on every
    # Table I row over seeds 0-8 (arm walking 27.2 -> 18.7 mm); the default since 2026-12-18 (the
    # arm abduction's orientation RMS is 0.03 deg higher over seeds 0-8, within their scatter).
    # These fields override the [magnetic] configuration's for this method.
    "tight-walk": dict(coupling="tight", gate=True, xi_update=True,
                       xi_tilt_noise_rad=math.radians(0.5), xi_heading_noise_rad=math.radians(3.0),
                       magnetic=dict(walk_weighting=True, gap_samples=True, baseline_post_s=0.05)),
    # "tight-walk" with Xi's tilt every 12 samples (10 Hz) as well, its heading left to the pulses and
    # the cycle's Xi: the relative tilt between cycles leaks gravity into a_net. Only while the
    # segment's VQF knows its gyro bias (its bias sigma <= 0.3 deg/s): VQF's tilt errs by about its
    # bias error times tau_acc (3 s), slowly (correlation time 1-4 s), and the bench's hand never
    # rests, so its VQF keeps its starting 0.5 deg/s sigma (0.40 after 30 s) and a 1-6 deg tilt error
    # (seed 1); applied as white 0.5 deg noise at 10 Hz it drew the filter's tilt sigma to 0.28 deg
    # (orientation NEES 300-1100) and the position off by metres (seed 1: 2351 mm, tight-walk 127).
    # With the static start the body rows' sigma is 0.09-0.11 deg/s and they keep the whole gain.
    # The limit was 0.2 deg/s until 2026-12-18 late: VQF's sigma grows without rest (0.107 -> 0.289 in
    # 10 minutes of walking, its tilt still 0.5 deg off), so a long walk lost the periodic Xi after 4.5
    # minutes; at 0.3 after about 11 (tracker eval-long, seeds 0-1, minutes 6-10: orientation 1.0-2.6
    # -> 0.4-2.6 deg, seed 1's minute 10 1.67 -> 0.59), the bench (0.40 and more) still without it.
    # 10 runs per row against "tight-walk": position RMS lower on eight rows (arm walking 18.9 -> 15.0
    # mm, T1 walking 25.4 -> 21.4, thigh 23.8 -> 20.9, T1 rotation 16.9 -> 15.8, T1 latero-flexion
    # 16.7 -> 15.6, abduction 17.9 -> 17.0, near metal 32.9 -> 31.6), the bench equal bit for bit
    # (60.1 mm: no periodic Xi there), T1 flexion 20.5 -> 20.8 (seed scatter: seeds 10-19 21.9 -> 21.6,
    # 0-19 21.3 -> 21.2); orientation equal or lower on every row. Tried and measured worse: no
    # heading row (the bench still 2353 mm), the tilt noise inflated by sqrt(3 s / 0.1 s) (no
    # divergence, the walking gain gone), Xi's tilt error as a Markov state (tau 3 s: half the
    # walking gain; tau 10 s: the thigh's orientation 1.50 -> 2.20 deg).
    # The cycle's Xi heading at 1.5 deg (VQF's heading errs by 0.8-1.2 deg RMS on the body rows; 3 deg
    # let the pulses pull the T1 rows' heading: latero-flexion 1.17 deg against the paper's method's
    # 0.96): 10 runs per row, orientation 0.67-0.93 of the paper's method's on every row (T1
    # latero-flexion 1.17 -> 0.89, rotation 1.07 -> 0.83), positions within 0.2 mm. The cycle's Xi
    # left out until VQF first knows its gyro bias (xi_wait_for_bias; until 2026-12-21 it was applied
    # with 3 deg of heading noise while VQF's bias sigma was above the limit): the bench, 10 runs, 61.5
    # -> 37.7 mm and 5.20 -> 1.13 deg; a 16-minute walk, minutes 12-16 (VQF's sigma past the limit),
    # seeds 0-1, 27.1 -> 24.4 mm and 3.18 -> 1.94 deg.
    "tight-walk-tilt": dict(coupling="tight", gate=True, xi_update=True,
                            xi_tilt_noise_rad=math.radians(0.5), xi_heading_noise_rad=math.radians(1.5),
                            xi_wait_for_bias=True,
                            xi_every_samples=12, xi_every_heading_noise_rad=math.radians(30.0),
                            xi_every_max_bias_sigma_radps=math.radians(0.3),
                            magnetic=dict(walk_weighting=True, gap_samples=True, baseline_post_s=0.05)),
    # "tight-walk-tilt" with each pulse but the cycle's last one applied as soon as it is known, from
    # the cycle so far, to the live filter only (PipelineOptions.early_pulses); the cycle's own
    # pulses, demodulated whole, replace them when it ends. The first pulse's field reached the
    # poses 33 samples (0.28 s) after its middle, now 8. 10 runs per Table I row against
    # "tight-walk-tilt" (2026-12-24): position RMS 10-29 % lower on every row (abduction 16.9 -> 13.0
    # mm, arm walking 14.8 -> 11.4, T1 walking 21.2 -> 16.8, thigh 20.6 -> 15.8, bench 37.2 -> 33.3,
    # near metal 27.3 -> 19.4), orientation equal or lower on every row.
    "tight-early": dict(coupling="tight", gate=True, xi_update=True,
                        xi_tilt_noise_rad=math.radians(0.5), xi_heading_noise_rad=math.radians(1.5),
                        xi_wait_for_bias=True,
                        xi_every_samples=12, xi_every_heading_noise_rad=math.radians(30.0),
                        xi_every_max_bias_sigma_radps=math.radians(0.3), early_pulses=True,
                        magnetic=dict(walk_weighting=True, gap_samples=True, baseline_post_s=0.05)),
}
# "tight-early" with zero-velocity updates while the source's MTx and the segment's are both still
# (PipelineOptions.zero_velocity: 0.25 s windows, a measurement of 5 mm/s per axis at 30 Hz, once
# a cycle has passed the gate since the filter started). 10 runs per Table I row against
# "tight-early" (2026-12-24): position RMS lower on every row, 17-26 % on the rows with holds
# (abduction 13.0 -> 10.1 mm, flexion 11.3 -> 9.1, T1 flexion 15.5 -> 12.8, latero-flexion 11.5
# -> 9.4, rotation 11.7 -> 8.6, near metal 19.4 -> 14.6), 4 % on the walking ones (their still
# end: arm 11.4 -> 10.9, T1 16.8 -> 16.2, thigh 15.8 -> 15.1), the bench's never still hand 33.3
# -> 33.2; orientation equal or lower. The window, the threshold and the noise each moved the
# held rows by at most 0.3 mm over 8-14, 0.15-0.4 s and 2.5-20 mm/s (seeds 0-2).
METHODS["tight-still"] = dict(METHODS["tight-early"], zero_velocity=ZeroVelocityOptions())
# "tight-still" with the joint model for a segment that hangs from the source's body
# (PipelineOptions.joint): opt-in, see the README (Fusion methods, `tight-joint`)
METHODS["tight-joint"] = dict(METHODS["tight-still"], joint=JointOptions())
DEFAULT_METHOD = "tight-still"


def without_method(options: PipelineOptions) -> PipelineOptions:
    """``options`` with every field that some method of METHODS sets put back to its default.

    What is left is the configuration (rates, geometry, noise figures, calibration), on which
    :func:`method_options` builds any method as that method defines it, whichever method made
    ``options``. Why: a method names only the fields it changes from PipelineOptions(), so on a base
    that another method made it would inherit that method's others (the paper's method on a
    ``tight-still`` recording kept the zero-velocity updates, the early pulses and the walk-weighted
    demodulation)."""
    default, top, in_filter, in_magnetic = PipelineOptions(), set(), set(), set()
    for changes in METHODS.values():
        top |= set(changes) - {"filter", "magnetic"}
        in_filter |= set(changes.get("filter", {}))
        in_magnetic |= set(changes.get("magnetic", {}))
    return replace(
        options,
        filter=replace(options.filter, **{k: getattr(default.filter, k) for k in in_filter}),
        magnetic=replace(options.magnetic, **{k: getattr(default.magnetic, k) for k in in_magnetic}),
        **{k: getattr(default, k) for k in top},
    )


@dataclass(slots=True)
class _Logged:
    """What sample k left behind, for re-propagation and for fixes that refer back to k."""

    index: int
    steps: int  # predict steps taken to reach k (1, or the gap + 1)
    f_sensor: tuple[float, float, float]  # the predict's inputs, as Python floats (FusionFilter.predict)
    w_sensor: tuple[float, float, float]
    f_source_G: tuple[float, float, float]
    R_global_source: np.ndarray
    quat_xi: np.ndarray  # the segment MTx's own fused orientation at k
    xi_bias_sigma_radps: float  # its VQF's gyro-bias sigma at k (rad/s): periodic_xi's condition
    # (inf while that VQF settles after a gap, OrientationEstimator.settling)
    xi_bias_learned: bool  # whether that sigma was within the limit at k or before (xi_wait_for_bias),
    # and the VQF not settling
    snapshot: FusionFilter | None  # the filter after its predict to k
    still: bool = False  # the source's MTx and this segment's both still at k (zero_velocity)
    joint: JointGeometry | None = None  # the joint model as fitted at k, if it held (joint)


@dataclass
class SegmentStats:
    fixes: int = 0
    fixes_failed: int = 0
    updates_accepted: int = 0
    updates_rejected: int = 0
    late_fixes: int = 0  # referred to a sample older than history_s: dropped
    early_applied: int = 0  # early pulses (PipelineOptions.early_pulses) in the live filter
    early_rejected: int = 0  # ... that failed their own gate
    early_skipped: int = 0  # ... not applied: a whole cycle waiting, or their sample not logged
    filter_errors: int = 0
    reinitialisations: int = 0  # restarts from a 6-DOF fix after a run of rejected cycles
    widenings: int = 0  # ... of those runs, the state widened instead (PipelineOptions.widen_before_restart)
    starts_held: int = 0  # cycles not used to (re)start while a VQF settled (hold_start_while_settling)
    hemisphere_flips: int = 0  # restarts on the other side of the source (PipelineOptions.hemisphere_vote)
    hemisphere_sign: int = 1  # +1: the configured hemisphere; -1: its mirror, learnt from the motion
    periodic_xi_applied: int = 0  # live: periodic Xi updates applied (PipelineOptions.xi_every_samples)
    periodic_xi_skipped: int = 0  # live: ... skipped, VQF's gyro bias not yet known well enough
    zero_velocity_applied: int = 0  # live: zero-velocity measurements (PipelineOptions.zero_velocity)
    joint_applied: int = 0  # live: joint-model position measurements (PipelineOptions.joint)
    compass_disturbed_samples: int = 0  # its or the source's MTx's earth field off VQF's reference
    last_fix: MagneticFix | None = None


_MAX_HEADING_STD_RAD = math.radians(30.0)  # published_covariance's heading term, at most


class _Segment:
    def __init__(self, name: str, row: int, opts: PipelineOptions, coils: CoilSet) -> None:
        self.name, self.row = name, row
        self.orientation = OrientationEstimator(opts.rate_hz, rest_thresholds_from_noise(
            opts, opts.filter.acc_noise_density))
        self.bias_learned = False  # its VQF's gyro-bias sigma has been within the limit (_Logged)
        self.stillness = _stillness_detector(opts, opts.filter.acc_noise_density)
        self.joint = JointFit(opts.joint) if opts.joint is not None else None
        early = opts.early_pulses and opts.coupling == "tight"
        self.demod = PulseDemodulator(replace(opts.magnetic, early_pulses=early))
        self.filter: FusionFilter | None = None
        # Trimmed by hand to log_max, and not while a fix of this segment is in progress: the fix
        # holds positions in it (a deque with maxlen would shift them under it).
        self.log: deque[_Logged] = deque()
        self.log_max = max(2, int(opts.history_s * opts.rate_hz))
        self.fix_in_progress = False
        self.epoch = 0  # counts restarts (log cleared): a fix begun before one is abandoned
        self.owed_demod: deque[tuple[int, np.ndarray, np.ndarray]] = deque()  # (index, w_corr, mag)
        self.last_index: int | None = None
        self.last_update_index: int | None = None
        self.early_in_live = 0  # early pulses in the live filter since its last commit (early_pulses)
        self.last_nis = float("nan")
        # sticky quality flags until the next cycle: PoseFlags as a plain int (IntFlag arithmetic
        # costs ~1 us per operation, several per segment and sample)
        self.flags = 0
        self.monitor = DisturbanceMonitor()
        self.rejected_in_a_row = 0
        self.agreed = False  # a cycle passed the gate since the filter (re)started (zero_velocity)
        self.stats = SegmentStats()
        vote = opts.hemisphere_vote if opts.coupling == "tight" else None
        self.vote = HemisphereVote(opts.rate_hz, self.log_max, vote) if vote is not None else None


class Pipeline:
    """One source MTx and any number of remote MTx, identified by their device IDs."""

    def __init__(self, source_did: int, segments: Mapping[int, str], options: PipelineOptions | None = None):
        self.options = options or PipelineOptions()
        o = self.options
        o.filter.validate()
        o.magnetic.validate()
        o.orientation.validate()
        if o.filter.store_history:
            # the live filters are snapshotted at every sample, and a smoother keeps its own history
            # (tracker.smoothing runs a filter of its own with store_history on)
            raise ValueError("pipeline: [filter] store_history is for a filter of its own (tracker.smoothing "
                             "keeps the history it needs); leave it off")
        if not (math.isfinite(o.soft_gate_power) and o.soft_gate_power > 0):
            raise ValueError(f"pipeline: soft_gate_power must be > 0, got {o.soft_gate_power}")
        if not (math.isfinite(o.rest_th_noise_factor) and o.rest_th_noise_factor >= 0):
            raise ValueError(f"pipeline: rest_th_noise_factor must be >= 0 (0: off), "
                             f"got {o.rest_th_noise_factor}")
        if source_did in segments:
            raise ValueError(f"pipeline: source DID {source_did:08X} is also listed as a segment")
        self.source_did = source_did
        self.segment_names = dict(segments)
        self.coils = coil_set_from_options(o.magnetic)
        self._r_lever = np.asarray(o.source_imu_offset_m, dtype=float)
        self._dids: tuple[int, ...] | None = None
        self._source_row = -1
        self._source_orientation = OrientationEstimator(o.rate_hz, rest_thresholds_from_noise(
            o, o.filter.source_acc_noise_density))
        self._source_last_index: int | None = None  # the source MTx's last finite sample
        if o.zero_velocity is not None:
            o.zero_velocity.validate()
        if o.joint is not None:
            o.joint.validate()
        self._source_stillness = _stillness_detector(o, o.filter.source_acc_noise_density)
        self._source_still = False
        self._source_compass = False  # the source MTx's earth field off its reference (COMPASS_DISTURBED)
        self._zero_velocity_R = (np.eye(3) * o.zero_velocity.velocity_std_mps**2
                                 if o.zero_velocity is not None else None)
        self._source_bias_learned = False  # its VQF's gyro-bias sigma has been within the limit
        self._source_heading_std_rad = 0.0  # published_covariance's heading term
        floor = o.pose_orientation_floor_std_rad
        self._orientation_floor_var: np.ndarray | None = None  # 6x6, on the orientation block
        if floor:
            self._orientation_floor_var = np.zeros((6, 6))
            self._orientation_floor_var[3:, 3:] = np.eye(3) * floor**2
        self._segments: list[_Segment] = []
        self._armed: ScheduleArmed | None = None
        self._coil_on_table: tuple[ScheduleArmed, tuple[bool, ...]] | None = None  # (armed, per cycle sample)
        self._coil_windows: deque[tuple[int, int]] = deque(maxlen=16)  # [start, end) of known pulses
        self.failed_coils: set[int] = set()  # switched off by the board (open, over current): silent
        self._silent_runs: dict[int, int] = {}  # coil -> pulses in a row heard far below prediction
        self.silent_coils: set[int] = set()
        self._mirrored_magnetic: MagneticOptions | None = None  # options.magnetic on the far side
        self._prev_inertial: tuple[np.ndarray, np.ndarray] | None = None
        self._pending_fixes: deque[tuple[_Segment, list[PulseField]]] = deque()
        self._job: Iterator[int] | None = None  # the finished cycle being applied, a slice per sample
        self._job_seg: _Segment | None = None
        self._job_epoch = 0
        # whether the last sample still owes work once its poses are out (run_deferred): its
        # demodulator inputs (each segment's owed_demod) and its share of the cycles to apply
        self._owes_work = False
        self.last_index: int | None = None
        self.samples = 0
        self.gaps = 0
        # (segment, index, q_global) of every usable fix, for evaluation (off in the daemon)
        self.keep_fixes = False
        self.fix_log: list[tuple[str, int, np.ndarray]] = []
        # offline smoothing (tracker.smoothing) listens here: ("sample", seg, entry) for every logged
        # sample, ("init"|"fix"|"pulse"|"xi", seg, index, data) for every accepted measurement
        self.capture = None

    # ---- inputs --------------------------------------------------------------------------------------
    def feed(self, item) -> list[Pose]:
        """Any input record, in arrival order: BusSample, PulseEvent, ScheduleArmed or CoilFault."""
        return list(self.feed_iter(item))

    def feed_iter(self, item) -> Iterator[Pose]:
        """:meth:`feed`, each pose yielded as soon as its segment is done (the daemon publishes it
        then, instead of after the sample's last segment). Consume it whole before the next input."""
        self.run_deferred()
        if isinstance(item, BusSample):
            yield from self._sample_poses(item)
            return
        if isinstance(item, PulseEvent):
            self.on_pulse(item)
        elif isinstance(item, ScheduleArmed):
            self.on_armed(item)
        elif isinstance(item, CoilFault):
            self.on_fault(item)

    def run(self, items: Iterable) -> Iterable[Pose]:
        for item in items:
            yield from self.feed(item)
        self.run_deferred()

    def run_deferred(self) -> None:
        """Finish the last sample: the work its poses do not depend on (the demodulators' share of it,
        and a slice of the finished pulse cycles' application).

        Logically this is the end of that sample, before any later input: :meth:`feed` runs it first
        if nobody did, so the poses are the same whenever it runs. The daemon calls it once a chunk's
        poses are published, so the costly part waits in the idle time between samples instead of in
        front of the next sample's poses (PX4's estimator likewise keeps its updates off the output
        path). How much runs per sample is counted, not timed (demods_per_sample,
        deferred_units_per_sample), so live, replay and simulation slice it alike."""
        if not self._owes_work:
            return
        self._owes_work = False
        o = self.options
        # With several segments every cycle ends on the same sample: one demodulation per sample (a
        # segment whose turn it is not keeps its samples owed, in order, to the next sample's run:
        # no pose depends on them, only later fixes).
        demods_left = o.demods_per_sample
        budget = o.deferred_units_per_sample
        for seg in self._segments:
            owed = seg.owed_demod
            while owed:
                index, w_corr, mag = owed[0]
                if (demods_left is not None or budget is not None) and seg.demod.would_demodulate(index):
                    if demods_left == 0 or (budget is not None and budget <= 0):
                        break
                    if demods_left is not None:
                        demods_left -= 1
                    if budget is not None:
                        budget -= DEMOD_UNITS
                owed.popleft()
                for f in self._fields_ready(seg, seg.demod.add_sample(index, w_corr, mag)):
                    self._pending_fixes.append((seg, f))
        # Finished cycles wait in a queue and are applied one after the other (each at its own
        # sample anyway), in slices: what the demodulation left of deferred_units_per_sample.
        started = 0
        while budget is None or budget > 0:
            if self._job is None:
                if started >= o.fixes_per_sample or not self._pending_fixes:
                    break
                seg, fields = self._pending_fixes.popleft()
                if seg not in self._segments:
                    continue
                started += 1
                self._job, self._job_seg, self._job_epoch = self._apply_fix(seg, fields), seg, seg.epoch
                seg.fix_in_progress = True
            elif self._job_seg.epoch != self._job_epoch or self._job_seg not in self._segments:
                self._job.close()  # the segment restarted (or left the bus) since: the cycle is moot
                self._end_job()
                continue
            try:
                cost = next(self._job)
            except StopIteration:
                self._end_job()
                continue
            if budget is not None:
                budget -= cost

    def _end_job(self) -> None:
        seg = self._job_seg
        self._job = self._job_seg = None
        if seg is not None:
            seg.fix_in_progress = False
            while len(seg.log) > seg.log_max:
                seg.log.popleft()

    def on_armed(self, armed: ScheduleArmed) -> None:
        self._armed = armed
        coil_on = self._coil_on_cycle()
        self._source_orientation.set_coil_schedule(coil_on)
        for seg in self._segments:
            seg.demod.arm(armed)
            seg.orientation.set_coil_schedule(coil_on)

    def on_fault(self, fault: CoilFault) -> None:
        # both switch the coil off on the board until CLEAR_FAULTS (COIL_PROTOCOL.md section 6)
        if fault.kind in (CoilFaultKind.OPEN_COIL, CoilFaultKind.OVER_CURRENT) and fault.coil is not None:
            self.failed_coils.add(fault.coil)
            for seg in self._segments:
                seg.demod.coil_failed(fault.coil)

    def on_pulse(self, event: PulseEvent) -> None:
        if event.coil in self.failed_coils and event.current_a > 0:
            # current flows again: the fault was cleared (the service re-tests an open coil with
            # CLEAR_FAULTS) and the coil is back, from this pulse on
            self.failed_coils.discard(event.coil)
            for seg in self._segments:
                seg.demod.coil_failed(event.coil, False)
        self._coil_windows.append((event.start_index, event.end_index))
        for seg in self._segments:
            for f in self._fields_ready(seg, seg.demod.add_pulse(event)):
                self._pending_fixes.append((seg, f))

    # ---- the sample path -----------------------------------------------------------------------------
    def _sample_poses(self, s: BusSample) -> Iterator[Pose]:
        if self.last_index is not None and s.index <= self.last_index:
            return  # the clock only goes forward (the driver drops duplicates too)
        if self._dids != s.dids:
            self._bind(s.dids)
        self.samples += 1
        steps = 1 if self.last_index is None else s.index - self.last_index
        if steps > 1:
            self.gaps += 1
        self.last_index = s.index
        o = self.options
        mag_valid = not self._coil_on(s.index)
        raw = s  # the MTx's own signals, for the stillness tests (their noise is the configured one)
        s = self._unlag(s, steps)
        self._owes_work = True
        src = self._source_row
        f_m, w_m, mag_m = s.acc_mps2[src], s.gyr_radps[src], s.mag_norm[src]
        source_ok = math.isfinite(sum(f_m.tolist()) + sum(w_m.tolist()))  # one NaN makes the sum NaN
        if source_ok:
            # across the source's own gaps too (an MTx off the bus while the others deliver)
            src_steps = steps if self._source_last_index is None else s.index - self._source_last_index
            self._source_last_index = s.index
            q_gm = self._source_orientation.update_steps(src_steps, w_m, f_m, mag_m, mag_valid,
                                                         o.max_gap_samples)
            R_gm = matrix_from_quat(q_gm)
            self._R_gm, self._q_gm, self._w_m = R_gm, q_gm, w_m
            # shared by every segment of this sample: the source's acceleration in G and its lever arm
            self._f_mG = tuple(np.dot(R_gm, f_m).tolist())
            self._source_bias_sigma = sigma = self._source_orientation.gyr_bias_sigma_radps
            if not self._source_bias_learned:
                self._source_bias_learned = self._bias_known(sigma)
                fraction = self._source_orientation.mag_used_fraction
                self._source_heading_std_rad = 0.0 if self._source_bias_learned else min(
                    _MAX_HEADING_STD_RAD, sigma * self._source_orientation.tau_mag_s / max(fraction, 1e-3))
            self._lever_G, self._lever_vel_G = coil_centre_offset(R_gm, w_m, self._r_lever)
            self._source_compass = self._source_orientation.compass_disturbed
            if self._source_stillness is not None:
                self._source_still = self._source_stillness.update(
                    raw.acc_mps2[src].tolist(), raw.gyr_radps[src].tolist(),
                    self._source_orientation.gyr_bias_radps.tolist(), src_steps)
        elif self._source_stillness is not None:
            self._source_stillness.reset()
            self._source_still = False
        for seg in self._segments:
            pose = self._segment_sample(seg, s, steps, mag_valid, source_ok, raw)
            if pose is not None:
                yield pose

    def _unlag(self, s: BusSample, steps: int) -> BusSample:
        """Undo the MTx's first-order low-pass on acc and gyr: x = y + tau dy/dt.

        Why: the accelerometer (30 Hz) and gyroscope (40 Hz) lag by 5.3 and 4.0 ms. In walking the
        gravity and heel-strike accelerations then reach the two MTx's difference a_net late and
        unequally, an error the filter cannot model (it diverged in the walking scenarios)."""
        o = self.options
        prev = self._prev_inertial
        self._prev_inertial = (s.acc_mps2, s.gyr_radps)
        if prev is None or steps != 1 or not (o.acc_lag_s > 0 or o.gyr_lag_s > 0):
            return s
        acc = s.acc_mps2 + (o.acc_lag_s * o.rate_hz) * (s.acc_mps2 - prev[0])
        gyr = s.gyr_radps + (o.gyr_lag_s * o.rate_hz) * (s.gyr_radps - prev[1])
        if not math.isfinite(sum(acc.ravel().tolist()) + sum(gyr.ravel().tolist())):
            # a row that was NaN before (a device back after a drop-out) is taken as it is
            acc = np.where(np.isfinite(acc), acc, s.acc_mps2)
            gyr = np.where(np.isfinite(gyr), gyr, s.gyr_radps)
        # BusSample(...) rather than dataclasses.replace: a third of the cost, once per sample
        return BusSample(s.index, s.counter, s.dids, acc, gyr, s.mag_norm, s.host_time_ns, s.gap)

    def _segment_sample(self, seg: _Segment, s: BusSample, steps: int, mag_valid: bool, source_ok: bool,
                        raw: BusSample):
        o = self.options
        f_s, w_s, mag_s = s.acc_mps2[seg.row], s.gyr_radps[seg.row], s.mag_norm[seg.row]
        f_st, w_st = tuple(f_s.tolist()), tuple(w_s.tolist())
        sensor_ok = math.isfinite(sum(f_st) + sum(w_st))
        if not sensor_ok:
            seg.flags |= _SENSOR_LOST
            if seg.stillness is not None:
                seg.stillness.reset()
            return None
        seg.flags &= ~_SENSOR_LOST
        seg_steps = steps if seg.last_index is None else s.index - seg.last_index
        seg.last_index = s.index
        q_xi = seg.orientation.update_steps(seg_steps, w_s, f_s, mag_s, mag_valid, o.max_gap_samples)
        xi_bias_sigma = seg.orientation.gyr_bias_sigma_radps
        gyr_bias = seg.orientation.gyr_bias_radps
        still = False
        if seg.stillness is not None:
            still = seg.stillness.update(raw.acc_mps2[seg.row].tolist(), raw.gyr_radps[seg.row].tolist(),
                                         gyr_bias.tolist(), seg_steps)
        # Xi is left out while the segment's VQF re-levels after a gap in motion (its inclination the
        # mean of a walking MTx's accelerometer since the restart: 20 deg off at first), in the live
        # filter, its re-propagation and the smoother alike (logged as a bias not known)
        settling = seg.orientation.settling
        xi_sigma = math.inf if settling else xi_bias_sigma
        if not source_ok:
            seg.flags |= _SOURCE_LOST
            return None
        seg.flags &= ~_SOURCE_LOST
        # The filter's own steps: since the last sample both MTx delivered (its log's last), so a
        # gap of either one is bridged, in the live filter and its re-propagation alike.
        if seg.log:
            seg_steps = s.index - seg.log[-1].index
        # Zero velocity (PipelineOptions.zero_velocity) while the source's MTx is still too, once a
        # cycle has passed the gate since the filter (re)started: a filter started from a bad fix
        # must widen to take the next cycles, which pinning its velocity prevents (the datasheet
        # profile's first fixes, 3-5 cm off: the next cycle rejected at rest, with the velocity held
        # the ones after it too, until the filter restarted; T1 walking seed 1: 49 -> 67 mm). Not
        # withheld after a rejected cycle any more (until 2026-12-24 late): near metal the rejected
        # cycles are the distorted ones, and a still arm is then best held by its zero velocity (a
        # 5.5 cm ball, 10 runs, 20.7 -> 18.9 mm; the datasheet rows and the clean Table I rows equal
        # or lower by up to 0.1 mm, 3 and 5 runs). Logged with the sample, so its re-propagation and
        # the smoother agree.
        still = still and self._source_still and seg.agreed
        joint = seg.joint.geometry if seg.joint is not None else None
        flags = _GAP if s.gap or steps > 1 or seg_steps > 1 else 0
        # the earth field off its reference at this MTx or the source's (metal near either: their
        # headings, so Xi and the source's orientation, are then suspect)
        if seg.orientation.compass_disturbed or self._source_compass:
            flags |= _COMPASS_DISTURBED
            seg.stats.compass_disturbed_samples += 1
        f_mG = self._f_mG
        if seg.vote is not None and seg.vote.listening:
            a_net = (matrix_from_quat(q_xi) @ f_s - np.array(f_mG)).tolist()
            seg.vote.add_sample(s.index, a_net, seg_steps, max(xi_bias_sigma, self._source_bias_sigma))
        if seg.filter is not None:
            if seg_steps > o.max_gap_samples:
                seg.filter = None  # too long in the dark: start again from the next fix
                seg.log.clear()
                seg.epoch += 1
            else:
                try:
                    self.predict_sample(seg.filter, f_st, w_st, f_mG, seg_steps)
                    xi, zero_v, by_joint = self.sample_measurements(
                        seg.filter, s.index, q_xi, xi_sigma, still, self._R_gm, joint)
                    # counted live only (the re-propagation repeats them)
                    if xi is not None:
                        seg.stats.periodic_xi_applied += xi
                        seg.stats.periodic_xi_skipped += not xi
                    seg.stats.zero_velocity_applied += zero_v
                    seg.stats.joint_applied += by_joint
                except FilterInputError:
                    seg.stats.filter_errors += 1
        if not seg.bias_learned and self._bias_known(xi_bias_sigma):
            seg.bias_learned = True
        snapshot = copy.copy(seg.filter) if seg.filter is not None else None
        entry = _Logged(s.index, seg_steps, f_st, w_st, f_mG, self._R_gm, q_xi, xi_sigma,
                        seg.bias_learned and not settling, snapshot, still, joint)
        log = seg.log
        log.append(entry)
        if len(log) > seg.log_max and not seg.fix_in_progress:
            log.popleft()
        if self.capture is not None:
            self.capture("sample", seg.name, entry, (self._q_gm, self._w_m, self._source_heading_std_rad))
        # The demodulator turns the earth field with the gyroscope: use VQF's bias-corrected rate (a
        # raw 1 deg/s bias alone moves a 49 uT baseline by ~0.3 uT over a cycle).
        seg.owed_demod.append((s.index, w_s - gyr_bias, mag_s))
        if seg.filter is None:
            return None
        return self._pose(seg, s, flags)

    # ---- magnetic fixes --------------------------------------------------------------------------------
    def _fields_ready(self, seg: _Segment, fields: list[PulseField]) -> list[list[PulseField]]:
        """Group the demodulator's output by cycle (it emits whole cycles at once)."""
        by_cycle: dict[int, list[PulseField]] = {}
        for f in fields:
            by_cycle.setdefault(f.cycle, []).append(f)
        return [by_cycle[c] for c in sorted(by_cycle)]

    def _ref_index(self, fields: list[PulseField]) -> int:
        rate = self.options.rate_hz
        if self.options.fix_time == "middle":
            ok = [f for f in fields if f.ok] or fields
            return int(round(np.mean([f.time_s for f in ok]) * rate))
        # PulseField.time_s is a pulse's middle; the series ends half a pulse after the last middle.
        pulse_s = self._armed.schedule.pulse_s if self._armed is not None else 0.0
        return int(np.ceil((max(f.time_s for f in fields) + 0.5 * pulse_s) * rate - 1e-9))

    def _position(self, seg: _Segment, index: int) -> int | None:
        """Where in the log sample ``index`` is (the last logged sample at or before it, if close)."""
        log = seg.log
        i = bisect_right(_IndexView(log), index) - 1
        if i < 0 or index - log[i].index >= 8:
            return None
        return i

    def _apply_fix(self, seg: _Segment, fields: list[PulseField]) -> Iterator[int]:
        """One finished pulse cycle of one segment: initialise, or correct loosely or tightly.

        A generator (as are the steps below it): it yields the cost, in units of about one predict,
        of each piece of work done, and run_deferred resumes it at the next sample when its budget is
        spent. While it waits, the segment's live filter goes on predicting; the correction reaches
        the poses when the re-propagated filter replaces it (_commit)."""
        if fields and all(f.flags & _PROVISIONAL for f in fields):
            if seg.filter is not None:
                yield from self._apply_early(seg, fields)
            return
        if seg.filter is None:
            if self.options.hold_start_while_settling and (
                    self._source_orientation.settling or seg.orientation.settling):
                seg.stats.starts_held += 1
                return
            yield from self._apply_loose(seg, fields, initialise=True)
            return
        fields = self._screen_silent(seg, fields)
        if self.options.coupling == "tight":
            yield from self._apply_tight(seg, fields)
        else:
            yield from self._apply_loose(seg, fields)

    def _screen_silent(self, seg: _Segment, fields: list[PulseField]) -> list[PulseField]:
        """Flag pulses the board reported but whose field is missing (a shorted coil, a broken lead
        after the current sense): the field strength, which no orientation error changes, against the
        one the state predicts. Judged only against a coil of the same cycle that is heard as predicted:
        when no coil is, the state is wrong, not the coils. A coil silent ``silent_after_cycles``
        times in a row is in ``silent_coils`` (the service reports it) until it is clearly heard again."""
        o = self.options
        ratio = o.silent_field_ratio
        judged = []  # (field, expected_T, heard_T, floor_T) of the pulses a prediction exists for
        for f in fields:
            i = self._position(seg, f.index) if f.ok else None
            snap = seg.log[i].snapshot if i is not None else None
            if snap is None:
                continue
            p_source = self._predicted_source_frame_m(seg.log[i])
            expected_T = float(np.linalg.norm(
                self.coils.field_T(p_source, f.coil, pulse_current_a(f, o.magnetic))))
            floor_T = o.silent_min_snr * math.sqrt(max(float(np.trace(f.cov_T2)) / 3.0, 0.0))
            judged.append((f, expected_T, float(np.linalg.norm(f.field_T)), floor_T))
        # heard as predicted: within 25 % of the predicted strength (8 % in range, the r^-3)
        as_predicted = [f.coil for f, e, h, _ in judged if 0.75 * e <= h <= e / 0.75]
        silent: set[int] = set()  # id() of the pulses judged silent
        for f, expected_T, heard_T, floor_T in judged:
            others_heard = any(c != f.coil for c in as_predicted)
            if others_heard and expected_T > floor_T and heard_T < ratio * expected_T:
                silent.add(id(f))
                n = self._silent_runs.get(f.coil, 0) + 1
                self._silent_runs[f.coil] = n
                if n >= o.silent_after_cycles:
                    self.silent_coils.add(f.coil)
            elif heard_T > floor_T and f.coil in as_predicted:  # clearly heard: the coil works
                self._silent_runs[f.coil] = 0
                self.silent_coils.discard(f.coil)
        return [replace(f, flags=f.flags | PulseFlags.COIL_SILENT) if id(f) in silent else f
                for f in fields]

    def _predicted_source_frame_m(self, entry: _Logged) -> np.ndarray:
        """The sensor's predicted position relative to the coil centre, in the source frame, at a
        logged sample (which must hold a snapshot): M^T (p' + R_GM r)."""
        R_gm = entry.R_global_source
        return R_gm.T @ (entry.snapshot.position_m + R_gm @ self._r_lever)

    def _fits_the_coils(self, fix: MagneticFix) -> bool:
        """The fix's fields fit a pose of the coils (its residual passes the gate); metal near the
        sensor or the source distorts them so that none does."""
        dof = max(3 * len(fix.coils_used) - 6, 1)
        return fix.residual_nis <= self.options.gate_nis_scale * chi2_gate(dof)

    def _fix_global(self, fix: MagneticFix, R_global_source: np.ndarray):
        """A fix in the global frame, the source turned by ``R_global_source``: the sensor from the
        coil centre q_G, the lever R_GM r from the coil centre to the source MTx (the filter's p' is
        q_G - lever_G), the sensor's orientation (a Rotation) and the 6x6 covariance."""
        q_G, R_gs, cov_G = fix_to_global(fix, rotation_from_matrix(R_global_source))
        return q_G, R_global_source @ self._r_lever, R_gs, cov_G

    def _with_source_orientation(self, cov_G: np.ndarray, position_m: np.ndarray) -> np.ndarray:
        """The fix's 6x6 covariance in G plus what the source's orientation error phi (R_GM,true =
        Exp(phi) R_GM, sigma ``tight.source_orientation_std_rad`` per axis, as the tight path takes
        it) puts into it: the fix reaches G through R_GM, so p' = R_GM (q_M - r) errs by [p' x] phi
        and the sensor's orientation by -phi (the solver's convention, R_est = Exp(e) R_true), i.e.
        J = [[p' x]; -I] and cov += sigma^2 J J^T. The solver's own covariance leaves it out."""
        sigma = self.options.tight.source_orientation_std_rad
        if not sigma > 0:
            return cov_G
        J = np.vstack([skew(np.asarray(position_m, dtype=float)), -np.eye(3)])
        return cov_G + sigma**2 * (J @ J.T)

    def _widening_covers(self, seg: _Segment, fix: MagneticFix) -> tuple[float, float, float] | None:
        """The variances that widen a contradicted state to the restart prior, if so widened it
        covers ``fix`` (its position within the gate of the widened prediction plus the fix's own
        covariance); None: restart from the fix (PipelineOptions.widen_before_restart)."""
        o = self.options
        if not fix.ok or not o.restart_position_std_m > 0:
            return None  # (a widening by nothing would only postpone the restart)
        i = self._position(seg, fix.index)
        if i is None or seg.log[i].snapshot is None:
            return None
        entry = seg.log[i]
        q_G, lever_G, _, cov_G = self._fix_global(fix, entry.R_global_source)
        delta = q_G - lever_G - entry.snapshot.position_m
        widen = (o.restart_position_std_m**2, o.restart_velocity_std_mps**2, o.restart_orientation_std_rad**2)
        S = entry.snapshot.pose_covariance[:3, :3] + cov_G[:3, :3] + widen[0] * np.eye(3)
        d2 = float(delta @ np.linalg.solve(S, delta))
        return widen if d2 <= o.gate_nis_scale * chi2_gate(3) else None

    def _magnetic_options(self, hemisphere_sign: int) -> MagneticOptions:
        m = self.options.magnetic
        if hemisphere_sign > 0:
            return m
        if self._mirrored_magnetic is None:
            self._mirrored_magnetic = replace(m, hemisphere=tuple(-h for h in m.hemisphere))
        return self._mirrored_magnetic

    def _solve(self, seg: _Segment, fields: list[PulseField], entry: _Logged,
               use_prediction: bool = True, hemisphere_sign: int = 1) -> MagneticFix:
        R_gm = entry.R_global_source
        prediction = None
        if use_prediction and entry.snapshot is not None:
            cov = entry.snapshot.pose_covariance[:3, :3]
            prediction = Prediction(self._predicted_source_frame_m(entry), R_gm.T @ cov @ R_gm)
        fix = solve_fields(fields, self.coils, self._magnetic_options(hemisphere_sign), prediction)
        seg.stats.last_fix = fix
        if not fix.ok:
            seg.stats.fixes_failed += 1
            seg.flags |= PoseFlags.MAGNETIC_MISSING.value
        else:
            seg.stats.fixes += 1
            seg.flags &= ~PoseFlags.MAGNETIC_MISSING.value
        return fix

    def _apply_loose(self, seg: _Segment, fields: list[PulseField], initialise: bool = False,
                     restart: bool = False, fix: MagneticFix | None = None) -> Iterator[int]:
        """The paper's way: a 6-DOF fix of the cycle compared with the inertial state at its instant
        (``fix``: the cycle's, solved already without a prediction)."""
        o = self.options
        ref = self._ref_index(fields)
        i = self._position(seg, ref)
        if i is None:
            seg.stats.late_fixes += 1
            return
        entry = seg.log[i]
        if fix is None:
            fix = self._solve(seg, fields, entry, use_prediction=not initialise,
                              hemisphere_sign=seg.stats.hemisphere_sign)
            yield SOLVE_UNITS
        if not fix.ok:
            return
        if restart and not self._fits_the_coils(fix):
            # the fields fit no pose of the coils (metal distorts them): keep predicting rather than
            # restart from a wrong fix
            return
        R_gm = entry.R_global_source
        q_G, lever_G, R_gs_mag, cov_G = self._fix_global(fix, R_gm)
        if self.keep_fixes:
            self.fix_log.append((seg.name, ref, q_G))
        position_meas = q_G - lever_G  # the filter's p' is relative to the source MTx
        if initialise or entry.snapshot is None:
            if initialise or seg.filter is None:
                seg.stats.reinitialisations += int(restart)
                yield from self._start(seg, i, position_meas, restart=restart)
                if seg.vote is not None and seg.vote.listening:
                    # the speed from the state it replaces; none: taken as fast (the vote's sigma large)
                    snap = entry.snapshot
                    speed = math.hypot(*snap.velocity_mps.tolist()) if snap is not None else 1.0
                    yield from self._voted(seg, entry.index, q_G, lever_G, speed, fix)
            return
        filt = copy.copy(entry.snapshot)
        cov_mag = (self._with_source_orientation(cov_G, position_meas) if o.fix_covariance == "solver"
                   else None)
        try:
            result = filt.update(position_meas, R_gs_mag.as_quat(scalar_first=True), entry.quat_xi,
                                 cov_mag=cov_mag, cov_xi=self.xi_covariance())
        except FilterInputError:
            seg.stats.filter_errors += 1
            return
        yield PULSE_UPDATE_UNITS
        accepted = result.accepted and (not o.gate or result.nis / o.gate_nis_scale <= chi2_gate(result.dof))
        self._judged(seg, accepted, result.nis)
        if accepted:
            if self.capture is not None:
                q_mag = R_gs_mag.as_quat(scalar_first=True)
                self.capture("fix", seg.name, entry.index, (position_meas, q_mag, entry.quat_xi, cov_mag))
            yield from self._commit(seg, i, filt, {}, update_index=entry.index)

    def _apply_tight(self, seg: _Segment, fields: list[PulseField]) -> Iterator[int]:
        """Beyond the paper: every pulse is its own measurement at its own sample (magnetic.md sec. 3),
        the cycle's pulses gated jointly, then the segment's own fused orientation Xi."""
        o = self.options
        usable = sorted(self._tight_usable(fields), key=lambda f: f.index)
        if not usable:
            seg.stats.fixes_failed += 1
            seg.flags |= PoseFlags.MAGNETIC_MISSING.value
            return
        seg.flags &= ~PoseFlags.MAGNETIC_MISSING.value
        # with early pulses, from the cycle's first pulse even if it is not usable: the log's filter
        # there holds none of the cycle's early pulses (those after it may)
        i0 = self._position(seg, min(f.index for f in fields) if o.early_pulses else usable[0].index)
        if i0 is None or seg.log[i0].snapshot is None:
            seg.stats.late_fixes += 1
            return
        log = seg.log

        def run_cycle(noise_scale: float, hold_velocity: bool = False):
            filt = copy.copy(log[i0].snapshot)
            snapshots: dict[int, FusionFilter] = {}
            i = i0
            nis_values, dofs = [], []
            for f in usable:
                j = self._position(seg, f.index)
                if j is None:
                    continue
                i = yield from self._advance(seg, filt, i, j, snapshots)
                R_gm = log[j].R_global_source
                result = apply_pulse(filt, f, R_gm, self._r_lever, self.coils, pulse_current_a(f, o.magnetic),
                                     self.tight_options(filt), noise_scale=noise_scale,
                                     hold_velocity=hold_velocity)
                nis_values.append(result.nis)
                dofs.append(result.dof)
                snapshots[j] = copy.copy(filt)
                yield PULSE_UPDATE_UNITS
            return filt, snapshots, i, nis_values, dofs

        try:
            noise_scale = 1.0
            filt, snapshots, i, nis_values, dofs = yield from run_cycle(noise_scale)
            scaled = [v / o.gate_nis_scale for v in nis_values]
            excess = joint_gate_excess(scaled, dofs) if nis_values and o.gate else 0.0
            accepted = bool(nis_values) and excess <= 1.0
            applied = accepted
            if not accepted and nis_values and o.gate and o.soft_gate and math.isfinite(excess):
                # Rejected, but applied with its noise scaled by how far it failed the gate: a cycle
                # that metal distorts by a few per cent still holds the position better than 0.6 s more
                # of prediction, whose velocity the previous cycles may have bent (the gated filter of
                # arm_abduction_metal drifted by 0.1-0.3 m in each run of rejections).
                noise_scale = excess ** o.soft_gate_power  # > 1: above the noise of an accepted cycle
                hold_velocity = o.soft_gate_hold_velocity and (
                    _velocity_std_mps(log[i0].snapshot) <= o.soft_gate_hold_max_velocity_std_mps)
                filt, snapshots, i, _, _ = yield from run_cycle(noise_scale, hold_velocity)
                applied = True
            cov_xi = self.cycle_xi_covariance(log[i]) if applied else None
            if cov_xi is not None:
                apply_xi(filt, log[i].quat_xi, cov_xi)
                snapshots[i] = copy.copy(filt)
        except FilterInputError:
            seg.stats.filter_errors += 1
            return
        self._judged(seg, accepted, float(sum(nis_values)) if nis_values else float("nan"))
        widened = None
        if not accepted and seg.rejected_in_a_row >= o.reinit_after_rejections:
            # The state no longer explains the fields (a bad state gates out good data for ever):
            # widen it if that covers the cycle's own 6-DOF fix, else start again from that fix, on
            # the segment's hemisphere.
            fix = self._solve(seg, fields, log[i0], use_prediction=False,
                              hemisphere_sign=seg.stats.hemisphere_sign)
            yield SOLVE_UNITS
            widened = self._widening_covers(seg, fix) if applied and o.widen_before_restart else None
            if widened is None:
                yield from self._apply_loose(seg, fields, initialise=True, restart=True, fix=fix)
                return
            filt.add_uncertainty(*widened)
            snapshots[i] = copy.copy(filt)
            seg.rejected_in_a_row = 0  # the widened state gets its own chances
            seg.stats.widenings += 1
        if not applied and seg.early_in_live:
            # the cycle failed its gate and is not applied: nor are its early pulses (the live filter
            # again the log's, which never held them, carried to now)
            yield from self._commit(seg, i0, copy.copy(log[i0].snapshot), {})
        if applied:
            seg.stats.fixes += 1
            if self.capture is not None:
                for f in usable:
                    self.capture("pulse", seg.name, f.index, (f, noise_scale))
                if cov_xi is not None:
                    self.capture("xi", seg.name, log[i].index, (log[i].quat_xi, cov_xi))
                if widened is not None:
                    self.capture("widen", seg.name, log[i].index, widened)
            yield from self._commit(seg, i, filt, snapshots, update_index=log[i].index)
        if seg.vote is not None and seg.vote.listening:
            yield from self._vote_hemisphere(seg, fields)

    def _apply_early(self, seg: _Segment, fields: list[PulseField]) -> Iterator[int]:
        """Early pulses (PipelineOptions.early_pulses) into the live filter: each from the log's
        filter at its sample (which holds the cycle's earlier early pulses, not this one), gated
        alone (99 %), then carried to now. The log's snapshots are left as they were, so the cycle's
        own application starts from a filter without them and replaces the live one when it
        commits. Skipped while a whole cycle of the segment waits to be applied: carried from an
        older snapshot, it would undo that cycle's correction."""
        o = self.options
        if any(s is seg and not all(f.flags & _PROVISIONAL for f in g) for s, g in self._pending_fixes):
            seg.stats.early_skipped += len(fields)
            return
        log = seg.log
        gate = chi2_gate(3) * o.gate_nis_scale if o.gate else None
        for f in sorted(self._tight_usable(fields), key=lambda f: f.index):
            j = self._position(seg, f.index)
            if j is None or log[j].snapshot is None:
                seg.stats.early_skipped += 1
                continue
            filt = copy.copy(log[j].snapshot)
            try:
                R_gm = log[j].R_global_source
                result = apply_pulse(filt, f, R_gm, self._r_lever, self.coils, pulse_current_a(f, o.magnetic),
                                     self.tight_options(filt), gate_chi2=gate)
                yield PULSE_UPDATE_UNITS
                if not result.accepted:
                    # as a rejected cycle is (soft_gate): applied, its noise scaled by how far it
                    # failed, its velocity held (a 5 cm ball, 10 runs: 33.0 -> 28.3 mm; dropped, the
                    # ungated filter did better: 28.6)
                    seg.stats.early_rejected += 1
                    if not o.soft_gate:
                        continue
                    filt = copy.copy(log[j].snapshot)
                    hold = o.soft_gate_hold_velocity and (
                        _velocity_std_mps(filt) <= o.soft_gate_hold_max_velocity_std_mps)
                    apply_pulse(filt, f, R_gm, self._r_lever, self.coils, pulse_current_a(f, o.magnetic),
                                self.tight_options(filt),
                                noise_scale=(result.nis / gate) ** o.soft_gate_power, hold_velocity=hold)
                    yield PULSE_UPDATE_UNITS
                i, scratch = j, {}
                while i < len(log) - 1:
                    i = yield from self._advance(seg, filt, i, len(log) - 1, scratch)
            except FilterInputError:
                seg.stats.filter_errors += 1
                continue
            seg.filter = filt
            seg.last_update_index = log[j].index
            seg.early_in_live += 1
            seg.stats.early_applied += 1

    def _tight_usable(self, fields: list[PulseField]) -> list[PulseField]:
        """The pulses a tight update may use: the usable ones and, with the gate on and
        ``gate_unstable_baselines``, those whose only fault is an unstable baseline (the flag taken
        off, so that the pulse model accepts them: the gate judges them instead)."""
        o = self.options
        if not (o.gate and o.gate_unstable_baselines):
            return [f for f in fields if f.ok]
        out = []
        for f in fields:
            if f.flags & _BASELINE_UNSTABLE and not f.flags & _UNUSABLE_BUT_BASELINE:
                f = replace(f, flags=f.flags & ~_BASELINE_UNSTABLE)
            if f.ok:
                out.append(f)
        return out

    def _start(self, seg: _Segment, i: int, position_m: np.ndarray, flipped: bool = False,
               restart: bool = False) -> Iterator[int]:
        """A new filter at log position i, at this relative position and the segment's own Xi
        (``flipped``: on the side the hemisphere vote chose)."""
        entry = seg.log[i]
        o = self.options
        fo = o.filter
        if restart:
            fo = replace(
                fo, initial_position_std=max(fo.initial_position_std, o.restart_position_std_m),
                initial_velocity_std=max(fo.initial_velocity_std, o.restart_velocity_std_mps),
                initial_orientation_std=max(fo.initial_orientation_std, o.restart_orientation_std_rad))
        filt = FusionFilter(o.rate_hz, position_m, entry.quat_xi, options=fo)
        seg.agreed = False
        if seg.vote is not None:
            seg.vote.flipped() if flipped else seg.vote.restart()
        if self.capture is not None:
            self.capture("init", seg.name, entry.index, (position_m, entry.quat_xi))
        yield from self._commit(seg, i, filt, {}, update_index=entry.index)

    def _vote_hemisphere(self, seg: _Segment, fields: list[PulseField]) -> Iterator[int]:
        """This cycle's 6-DOF fix as evidence of the segment's side of the source (see
        PipelineOptions.hemisphere_vote); found on the far side, it starts again there, from the
        fix's mirror image."""
        ok = [f.index for f in fields if f.ok]
        # at the pulses' middle (the fix is their mean), not the end of the series
        i = self._position(seg, int(round(sum(ok) / len(ok)))) if ok else None
        if i is None or seg.log[i].snapshot is None:
            return
        entry = seg.log[i]
        speed_mps = math.hypot(*entry.snapshot.velocity_mps.tolist())
        fix = solve_fields(fields, self.coils, self._magnetic_options(seg.stats.hemisphere_sign))
        yield SOLVE_UNITS
        if not fix.ok or not self._fits_the_coils(fix):
            return  # no fix, or fields that fit no pose (metal): no evidence either way
        q_G, lever_G, _, _ = self._fix_global(fix, entry.R_global_source)
        yield from self._voted(seg, entry.index, q_G, lever_G, speed_mps, fix)

    def _voted(self, seg: _Segment, index: int, q_G: np.ndarray, lever_G: np.ndarray,
               speed_mps: float, fix: MagneticFix) -> Iterator[int]:
        """A fix for the hemisphere vote; found on the far side, start again there, from its mirror."""
        sigma_m = math.sqrt(max(float(np.trace(fix.cov6[:3, :3])), 0.0) / 3.0)
        seg.vote.add_fix(index, q_G, lever_G, speed_mps, sigma_m)
        if seg.vote.decision < 0:
            seg.stats.hemisphere_sign = -seg.stats.hemisphere_sign
            seg.stats.hemisphere_flips += 1
            i = self._position(seg, index)  # the log may have moved on meanwhile
            if i is not None:
                yield from self._start(seg, i, -q_G - lever_G, flipped=True)
            else:
                seg.vote.flipped()  # the next fix starts the segment on the new side
                seg.filter = None

    def tight_options(self, filt: FusionFilter) -> TightOptions:
        """A pulse's field changes while the sensor moves during it, and the demodulator fits one value
        per pulse: on the dipole's r^-3, a relative speed v over a pulse of T changes the field by
        3 v T / r, whose spread around the pulse's middle is that over sqrt(12). Added to the pulse's
        noise (as a relative field error), so a fast swing (the thigh at ~1.5 m/s: 17 %) is trusted
        for what it is worth instead of failing the gate cycle after cycle. r is the filter's p', to
        the source MTx, not to the coils' centre (``source_imu_offset_m`` away): a heuristic that
        leaves out the field's turning under a transverse motion, and the coils' centre measured no
        better (2026-12-24, `tracker eval --repetitions 10`: within 0.1 mm on eight rows, T1 walking
        16.21 -> 16.43 mm; tight-walk's bench seed 1 diverged, 2399 mm)."""
        o = self.options
        r = float(np.linalg.norm(filt.position_m))
        pulse_s = self._armed.schedule.pulse_s if self._armed is not None else 0.06
        if r <= 0 or not o.motion_noise:
            return o.tight
        rel = 3.0 * float(np.linalg.norm(filt.velocity_mps)) * pulse_s / (r * math.sqrt(12.0))
        if rel <= o.tight.relative_field_std:
            return o.tight
        return replace(o.tight, relative_field_std=rel)

    def _bias_known(self, bias_sigma_radps: float | None) -> bool:
        """Whether a VQF with this gyro-bias sigma (rad/s; None: not known) knows its bias well enough
        for its Xi to be trusted as configured (xi_every_max_bias_sigma_radps; None: always)."""
        limit = self.options.xi_every_max_bias_sigma_radps
        return limit is None or (bias_sigma_radps is not None and bias_sigma_radps <= limit)

    def cycle_xi_covariance(self, entry: _Logged) -> np.ndarray | None:
        """The covariance of a cycle's Xi after its pulses (tight coupling), from what its VQF logged
        at the cycle's sample; None: not applied (xi_update off, or left out by xi_wait_for_bias)."""
        o = self.options
        if not o.xi_update or (o.xi_wait_for_bias and not entry.xi_bias_learned):
            return None
        return self.xi_covariance()

    def xi_covariance(self) -> np.ndarray:
        """Covariance of Xi's error as a global rotation vector (x, y horizontal: tilt; z: heading)."""
        o = self.options
        tilt = o.filter.xi_noise if o.xi_tilt_noise_rad is None else o.xi_tilt_noise_rad
        heading = o.filter.xi_noise if o.xi_heading_noise_rad is None else o.xi_heading_noise_rad
        return np.diag([tilt**2, tilt**2, heading**2])

    def _judged(self, seg: _Segment, accepted: bool, nis: float) -> None:
        seg.last_nis = nis
        seg.rejected_in_a_row = 0 if accepted else seg.rejected_in_a_row + 1
        seg.agreed = seg.agreed or accepted
        if accepted:
            seg.stats.updates_accepted += 1
            seg.flags &= ~PoseFlags.UPDATE_REJECTED.value
        else:
            seg.stats.updates_rejected += 1
            seg.flags |= PoseFlags.UPDATE_REJECTED.value
        if seg.monitor.record(accepted):
            seg.flags |= PoseFlags.MAGNETIC_DISTURBANCE.value
        else:
            seg.flags &= ~PoseFlags.MAGNETIC_DISTURBANCE.value

    def _advance(self, seg: _Segment, filt: FusionFilter, i: int, j: int, snapshots: dict) -> Iterator[int]:
        """Predict ``filt`` from log position i to j with the logged inputs (snapshots kept aside),
        one unit of work per sample; returns j."""
        log = seg.log
        while i < j:
            i += 1
            e = log[i]
            self.predict_sample(filt, e.f_sensor, e.w_sensor, e.f_source_G, e.steps)
            self.sample_measurements(filt, e.index, e.quat_xi, e.xi_bias_sigma_radps, e.still,
                                     e.R_global_source, e.joint)
            snapshots[i] = copy.copy(filt)
            yield 1
        return i

    def periodic_xi(self, filt: FusionFilter, index: int, quat_xi, xi_bias_sigma_radps: float) -> bool | None:
        """Xi at sample ``index`` if it is one of every ``xi_every_samples`` and its VQF's gyro-bias
        sigma (rad/s) is within ``xi_every_max_bias_sigma_radps`` (see PipelineOptions). Returns
        whether it was applied, None on the samples between."""
        o = self.options
        k = o.xi_every_samples
        if not k or index % k:
            return None
        if not self._bias_known(xi_bias_sigma_radps):
            return False
        cov = self.xi_covariance()
        if o.xi_every_tilt_noise_rad is not None:
            cov[0, 0] = cov[1, 1] = o.xi_every_tilt_noise_rad**2
        if o.xi_every_heading_noise_rad is not None:
            cov[2, 2] = o.xi_every_heading_noise_rad**2
        apply_xi(filt, quat_xi, cov)
        return True

    def sample_measurements(self, filt: FusionFilter, index: int, quat_xi, xi_bias_sigma_radps: float,
                            still: bool, R_global_source: np.ndarray, joint: JointGeometry | None,
                            ) -> tuple[bool | None, bool, bool]:
        """The measurements a logged sample carries, after its predict: the periodic Xi, the zero
        velocity, the joint model; in the live filter, its re-propagation and the smoother alike.
        Returns whether each was applied (periodic_xi's None: not its sample)."""
        return (self.periodic_xi(filt, index, quat_xi, xi_bias_sigma_radps),
                self.zero_velocity(filt, index, still),
                self.joint_position(filt, index, R_global_source, joint))

    def zero_velocity(self, filt: FusionFilter, index: int, still: bool) -> bool:
        """The zero-velocity measurement at sample ``index`` if both MTx were still there and it is one
        of every ``zero_velocity.every_samples`` (PipelineOptions.zero_velocity); whether it was
        applied. The measurement: z = 0 - v, H the velocity error, R velocity_std_mps^2 per axis."""
        zv = self.options.zero_velocity
        if not still or zv is None or index % zv.every_samples:
            return False
        v0, v1, v2 = filt.velocity_mps.tolist()
        filt.update_linear((-v0, -v1, -v2), _H_V, self._zero_velocity_R)
        return True

    def joint_position(self, filt: FusionFilter, index: int, R_global_source: np.ndarray,
                       geometry: JointGeometry | None) -> bool:
        """The joint model's position measurement at sample ``index`` (PipelineOptions.joint), if it
        held there and the index is one of every ``joint.every_samples``; whether it was applied."""
        jo = self.options.joint
        if geometry is None or jo is None or index % jo.every_samples:
            return False
        z, H = joint_measurement(filt.position_m, filt.R_global_sensor, R_global_source, geometry,
                                 self._r_lever)
        filt.update_linear(z, H, np.eye(3) * geometry.std_m**2)
        return True

    def predict_sample(self, filt: FusionFilter, f_s, w_s, f_mG, steps: int) -> None:
        """One sample's predict. Across a gap the held inputs are not the motion, so P widens by an
        unknown acceleration of ``gap_accel_std`` over the gap (else the next fix cannot fix v); past
        ``gap_unknown_after_s`` the gap's motion is taken as unknown (FusionFilter.
        predict_unknown_motion): arm walking with a 2 s gap, held inputs put the arm metres off and it
        restarted 8 times; now it is back to its error before the gap within seconds (README)."""
        o = self.options
        gap_s = (steps - 1) / o.rate_hz
        if gap_s > o.gap_unknown_after_s:
            sigma_a = o.gap_accel_std_mps2
            filt.predict_unknown_motion(
                steps, f_s, w_s, f_mG, min(0.5 * sigma_a * gap_s**2, o.gap_position_max_std_m) ** 2,
                min(sigma_a * gap_s, o.gap_velocity_max_std_mps) ** 2,
                min(o.gap_rate_std_radps * gap_s, o.gap_orientation_max_std_rad) ** 2)
            return
        filt.predict_prechecked(f_s, w_s, f_mG, steps=steps)  # the logged tuples, checked when logged
        since = filt.steps_since_update
        if o.hold_tau_s is not None and since is not None and since > o.hold_after_s * o.rate_hz:
            filt.damp_velocity(math.exp(-steps / (o.hold_tau_s * o.rate_hz)))
        if steps > 1:
            gap_s = (steps - 1) / self.options.rate_hz
            sigma_a = self.options.gap_accel_std_mps2
            filt.add_uncertainty((0.5 * sigma_a * gap_s**2) ** 2, (sigma_a * gap_s) ** 2)

    def _commit(self, seg: _Segment, i: int, filt: FusionFilter, snapshots: dict,
                update_index: int | None = None) -> Iterator[int]:
        """Make the corrected filter at log position i the truth: carry it to now (the samples that
        arrive meanwhile included), then store its snapshots and let it replace the live filter, in
        one step with no sample between."""
        log = seg.log
        if seg.joint is not None:  # the corrected position: what the joint model is fitted to
            e = log[i]
            seg.joint.add(e.R_global_source, filt.R_global_sensor,
                          filt.position_m + np.dot(e.R_global_source, self._r_lever))
        for k, snap in snapshots.items():
            log[k].snapshot = snap
        log[i].snapshot = copy.copy(filt)
        later: dict[int, FusionFilter] = {}
        try:
            while i < len(log) - 1:
                i = yield from self._advance(seg, filt, i, len(log) - 1, later)
        except FilterInputError:
            seg.stats.filter_errors += 1
            return  # the live filter stays
        for k, snap in later.items():
            log[k].snapshot = snap
        seg.filter = filt
        seg.early_in_live = 0
        if update_index is not None:
            seg.last_update_index = update_index

    # ---- output ----------------------------------------------------------------------------------------
    def _pose(self, seg: _Segment, s: BusSample, flags: int) -> Pose:
        o = self.options
        filt = seg.filter
        R_gm = self._R_gm
        p = filt.position_m + self._lever_G  # relative_to_coil_centre, its per-sample part done once
        v = filt.velocity_mps + self._lever_vel_G
        since = (s.index - seg.last_update_index) / o.rate_hz if seg.last_update_index is not None else np.inf
        flags |= seg.flags
        if since > o.stale_after_s:
            flags |= _PREDICTION_ONLY
        return Pose(
            segment=seg.name,
            index=s.index,
            time_s=s.index / o.rate_hz,
            position_m=p,
            position_source_m=np.dot(R_gm.T, p),
            velocity_mps=v,
            quat_global_sensor=filt.quat_global_sensor,
            quat_global_source=self._q_gm.copy(),
            covariance=self.published_covariance(filt.pose_covariance, p, self._source_heading_std_rad),
            since_magnetic_s=float(since),
            innovation_nis=seg.last_nis,
            flags=PoseFlags(flags),
            host_time_ns=s.host_time_ns,
        )

    def published_covariance(self, pose_cov: np.ndarray, position_m: np.ndarray,
                             source_heading_std_rad: float) -> np.ndarray:
        """The filter's 6x6 pose covariance (a copy, changed in place) with what it cannot see:

        - ``pose_orientation_floor_std_rad`` per axis on the orientation: the filter takes each Xi as
          white, but VQF's errors are slow (a low-passed accelerometer and magnetometer), and the
          source's orientation, which the pulses tie the sensor to, is taken as exact. Without it the
          orientation NEES was 7.5 (arm abduction) to 24 (arm and T1 walking) against 3.
        - ``source_heading_std_rad`` (the pipeline's at that sample): while the source's VQF has never
          known its gyro bias (a start in motion), its heading lags by the unknown vertical bias times
          its heading time constant (tau_mag over the share of samples its magnetometer reaches):
          that sigma about the vertical turns the sensor's orientation and its position about the
          source (u = z x p), correlated."""
        if self._orientation_floor_var is not None:
            pose_cov += self._orientation_floor_var
        s_h = source_heading_std_rad
        if s_h:
            px, py, _ = position_m.tolist()
            j = np.array([-py, px, 0.0, 0.0, 0.0, 1.0])  # d(position, orientation) / d heading
            pose_cov += np.outer(j, j) * s_h**2
        return pose_cov

    # ---- helpers -------------------------------------------------------------------------------------
    def _bind(self, dids: tuple[int, ...]) -> None:
        """Map device IDs to bus rows (on the first sample, and again if the bus changes)."""
        if self.source_did not in dids:
            raise ValueError(f"pipeline: the source MTx {self.source_did:08X} is not on the bus {_hex(dids)}")
        self._source_row = dids.index(self.source_did)
        old = {seg.name: seg for seg in self._segments}
        segs = []
        for did, name in self.segment_names.items():
            if did not in dids:
                continue  # configured but absent: it shows as lost in the status
            seg = old.get(name) or _Segment(name, 0, self.options, self.coils)
            seg.row = dids.index(did)
            if self._armed is not None and seg.name not in old:
                seg.demod.arm(self._armed)
                seg.orientation.set_coil_schedule(self._coil_on_cycle())
            segs.append(seg)
        self._segments = segs
        self._dids = dids

    def _coil_on(self, index: int) -> bool:
        """Whether a coil is on at sample ``index``: from the armed schedule, or the pulses seen."""
        if self._armed is not None:
            rel = index - self._armed.start_index
            if rel < 0:
                return False
            table = self._coil_on_cycle()
            return table[rel % len(table)]
        return any(a <= index < b + 1 for a, b in self._coil_windows)

    def _coil_on_cycle(self) -> tuple[bool, ...]:
        """The armed schedule's coil-on samples per cycle (PulseSchedule.coil_on_samples), built once
        per schedule: _coil_on looks it up per sample."""
        table = self._coil_on_table
        if table is None or table[0] is not self._armed:
            table = self._coil_on_table = (self._armed, self._armed.schedule.coil_on_samples())
        return table[1]

    def segment_stats(self) -> dict[str, SegmentStats]:
        return {seg.name: seg.stats for seg in self._segments}

    @property
    def source_orientation(self) -> OrientationEstimator:
        """The source MTx's orientation estimator (Phi), for status and evaluation; not to be fed."""
        return self._source_orientation


def relative_to_coil_centre(position_m, velocity_mps, R_global_source, w_source_radps, r_lever_m):
    """The filter's p', v' (relative to the source MTx) -> the sensor relative to the coil centre, in G:
    p = p' + R_GM r, v = v' + w_G x (R_GM r), with the source's rate w_G = R_GM w_M (module notes)."""
    lever_G, lever_vel_G = coil_centre_offset(R_global_source, w_source_radps, r_lever_m)
    return position_m + lever_G, velocity_mps + lever_vel_G


def coil_centre_offset(R_global_source, w_source_radps, r_lever_m):
    """What relative_to_coil_centre adds to p' and v': R_GM r and w_G x (R_GM r)."""
    lever_G = np.dot(R_global_source, r_lever_m)  # np.dot: as @, cheaper (tracker.fusion.filter)
    return lever_G, cross3(np.dot(R_global_source, w_source_radps), lever_G)


def apply_xi(filt: FusionFilter, quat_xi_wxyz: np.ndarray, cov_xi: np.ndarray):
    """Correct the filter's orientation with an MTx's own fused orientation Xi (an orientation-only
    measurement: z = Log(Xi R^T) = dtheta + Xi's error, a global rotation vector)."""
    z = log_so3(np.dot(matrix_from_quat(quat_xi_wxyz), filt.R_global_sensor.T))
    return filt.update_linear(z, _H_XI, cov_xi)


_H_XI = np.zeros((3, N_CORE))  # Xi's measurement matrix: the orientation error, nothing else
_H_XI[:, TH_IDX] = np.eye(3)
_H_V = np.zeros((3, N_CORE))  # the zero-velocity measurement's: the velocity error
_H_V[:, V_IDX] = np.eye(3)


def _root_bandwidth(lag_s: float, rate_hz: float) -> float:
    """sqrt(Hz) of an MTx signal's first-order low-pass (1 / (2 pi lag)); without a lag, of the
    Nyquist frequency: the noise of one sample is the density times this."""
    return math.sqrt(1.0 / (2.0 * math.pi * lag_s) if lag_s > 0 else 0.5 * rate_hz)


def _stillness_detector(o: PipelineOptions, acc_noise_density: float) -> StillnessDetector | None:
    """An MTx's stillness test (PipelineOptions.zero_velocity), its noise per sample the configured
    density times the root of the bandwidth (_root_bandwidth)."""
    zv = o.zero_velocity
    if zv is None:
        return None

    def per_sample(density: float, lag_s: float) -> float:
        return max(density * _root_bandwidth(lag_s, o.rate_hz), 1e-9)

    return StillnessDetector(max(2, round(zv.window_s * o.rate_hz)),
                             per_sample(acc_noise_density, o.acc_lag_s),
                             per_sample(o.filter.gyr_noise_density, o.gyr_lag_s), zv.threshold)


class _IndexView:
    """The sample indices of a log, as a sequence for bisect (without copying them)."""

    __slots__ = ("log",)

    def __init__(self, log) -> None:
        self.log = log

    def __len__(self) -> int:
        return len(self.log)

    def __getitem__(self, i: int) -> int:
        return self.log[i].index


def _hex(dids) -> str:
    return "[" + ", ".join(f"{d:08X}" for d in dids) + "]"


def _velocity_std_mps(filt: FusionFilter) -> float:
    """The largest per-axis standard deviation of the filter's velocity error, m/s."""
    return math.sqrt(max(np.diag(filt.core_covariance)[V_IDX].tolist()))


def rest_thresholds_from_noise(o: PipelineOptions, acc_noise_density: float) -> OrientationOptions:
    """o.orientation with its VQF rest thresholds from the configured noise (rest_th_noise_factor),
    unless they were set there (either differs from VQF's own): those are used as given."""
    k = o.rest_th_noise_factor
    vqf_own = OrientationOptions()
    given = (o.orientation.rest_th_gyr_deg_s != vqf_own.rest_th_gyr_deg_s
             or o.orientation.rest_th_acc_mps2 != vqf_own.rest_th_acc_mps2)
    if given or not (k > 0 and o.acc_lag_s > 0 and o.gyr_lag_s > 0):
        return o.orientation

    def per_sample_norm(density: float, lag_s: float) -> float:
        return math.sqrt(3.0) * density * _root_bandwidth(lag_s, o.rate_hz)

    gyr_deg_s = math.degrees(per_sample_norm(o.filter.gyr_noise_density, o.gyr_lag_s))
    return replace(o.orientation, rest_th_gyr_deg_s=k * gyr_deg_s,
                   rest_th_acc_mps2=k * per_sample_norm(acc_noise_density, o.acc_lag_s))
