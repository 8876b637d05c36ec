"""Every parameter of the magnetic measurement, with its unit and why it has its default."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal


@dataclass(frozen=True)
class MagneticOptions:
    # ---- the magnetometer -------------------------------------------------------------------------
    rate_hz: float = 120.0
    """Sample rate of the XM (Hz); sample index k is at k / rate_hz on the sample clock."""
    earth_field_T: float = 48.9e-6
    """The MTx reports the field in units of the earth field; this converts them to tesla (Enschede
    2006, IGRF: 48.9 uT; set it to the local total intensity)."""
    mag_noise_T: float = 50e-9
    """Magnetometer noise, RMS per axis per sample (T): 0.5 mGauss (reference/magnetic.md sec. 4)."""
    saturation_norm: float = 1.53
    """A sample component at or beyond this magnitude (normalised units) is clipped: 75 uT / 48.9 uT."""
    mag_lag_tau_s: float = 1.0 / (2.0 * math.pi * 10.0)
    """Time constant of the magnetometer's first-order response (s): 10 Hz bandwidth -> 15.9 ms. The
    demodulator fits the lagged pulse shape, so unsettled samples do not bias the field; 0 = no lag."""
    coil_rise_tau_s: float = 0.5e-3
    """L/R time constant of the coil current (s); the same default as PulseSchedule.currents_at."""

    # ---- which samples are used ---------------------------------------------------------------------
    settle_s: float = 0.020
    """Samples earlier than this after switch-on are not used (current rise, lag, timing jitter),
    unless that leaves a pulse fewer than min_on_samples (a 30 ms pulse keeps one sample after 20
    ms): then only the switch-on instant is skipped (:meth:`settle_for_pulse_s`)."""
    max_on_samples: int | None = None
    """Use at most this many settled samples per pulse (the last ones); None = all of them."""
    min_on_samples: int = 2
    """Fewer usable samples in a pulse than this -> flagged too few samples, no field."""
    baseline_pre_s: float = 0.100
    """Pulse-off samples used before the cycle's first pulse for the earth-field baseline (s)."""
    baseline_post_s: float = 0.100
    """Pulse-off samples used after the cycle's last pulse has decayed (s)."""
    decay_s: float = 0.0
    """After a switch-off, samples within this time are not baseline. 0: the lag's tail is in the
    fitted pulse shape, so the samples right after the last pulse are baseline too (the window is
    80 ms shorter, and the gyroscope's rotation compensation errs less over it: arm abduction,
    magnetic-only 39.3 -> 34.8 mm, `tracker eval --method paper`); 5 tau = 80 ms if the lag model
    is not trusted."""
    min_baseline_samples: int = 3
    """At least this many baseline samples on each side of the cycle, else baseline flagged missing."""
    baseline_drift: bool = True
    """Fit a linear drift of the baseline over the cycle (residual gyro bias, slow disturbances)."""
    rotation_compensation: bool = True
    """Turn every sample into the sensor frame at the pulse's reference instant with the gyroscope."""
    rest_angle_sigma: float = 3.0
    """The sensor is taken as still, and not rotation-compensated, when the largest angle it turns away
    from the cycle's reference sample stays below this many standard deviations of the gyroscope's
    random walk over the window (integrating a still sensor's gyro only adds that walk: 0.63 deg/s
    per sample -> about 0.02 deg over a cycle, 20 nT of earth field, more than the paper profile's
    noise per pulse)."""
    rest_angle_rad: float = 1e-4
    """...and below this angle (rad) in any case: 0.1 mrad turns a 49 uT field by 5 nT."""
    mag_calibration_rel_std: float = 0.0015
    """What the magnetometer's calibration leaves, as a fraction of the earth field: scale (0.1 %),
    non-orthogonality and alignment with the gyroscope (0.1 deg = 0.17 %), hard iron (0.1 uT = 0.2 %).
    A still sensor's baseline absorbs it; a turning one's does not (the thigh in walking: pulse errors
    of 45 nT against a claimed 23 nT, NEES 34 per 3 axes; with this term 3.1-4.2), so it enters the
    pulse covariance with the angle turned. 0.003 covers the datasheet sum but over-covers walking
    (NEES 1.1) and costs the bench row 30 mm; 0: an ideally calibrated magnetometer."""
    gyr_noise_radps: float = 0.011
    """Gyroscope white noise per sample (0.63 deg/s): the random walk it integrates to over the cycle is
    added to the pulse covariance when the rotation is compensated (the part across the earth field)."""
    gap_samples: bool = False
    """Use the pulse-off samples between the pulses of a cycle as well (each pulse's lagged tail is in
    its fitted shape): baseline samples next to every pulse instead of only before the first and
    after the last."""
    walk_weighting: bool = False
    """When the rotation is compensated, fit by generalised least squares with the covariance the
    gyroscope's random walk (``gyr_noise_radps``) gives the rotated earth field: a sample's baseline
    error is b x dtheta_i, dtheta_i the gyro noise integrated from the reference sample, so the
    samples near a pulse weigh most for its baseline. Ordinary least squares with a linear drift
    spreads the walk of the whole window over every pulse (arm abduction, paper profile: pulse
    errors 10 nT per axis against a 3 nT noise floor, two thirds of it this walk); the covariance
    of the fields is the fit's own (the Brownian-bridge term is then not added)."""
    early_pulses: bool = False
    """Give out each pulse but a cycle's last one early as well, flagged PROVISIONAL: demodulated from
    the cycle so far as soon as the samples up to the next pulse's switch-on have come (the gap
    after it as its post-pulse baseline; needs the armed schedule). The cycle's own demodulation
    follows unchanged. For a tightly coupled filter, which can apply a pulse as soon as it is known:
    the pipeline sets it from PipelineOptions.early_pulses (the ``tight-early`` method), whatever
    the [magnetic] configuration says."""
    baseline_max_change_T: float = 1.0e-6
    """Baseline drift across the cycle larger than this -> baseline unstable (T)."""
    baseline_max_rms_sigma: float = 5.0
    """Baseline residual RMS larger than this many mag_noise_T -> baseline unstable."""

    # ---- the 6-DOF solution -----------------------------------------------------------------------
    coil_model: Literal["loop", "dipole"] = "loop"
    """Measurement model of the solver's refinement: the exact finite loop or the point dipole."""
    coil_turns: int = 50
    coil_radius_m: float = 0.0275
    nominal_current_a: tuple[float, float, float] = (1.5, 1.5, 1.5)
    use_measured_current: bool = True
    """Scale each coil by the board's measured pulse current when it reports one (> 0)."""
    calibration_file: Path | None = None
    """JSON of per-coil gains and axes from tracker.magnetic.calibration; None = nominal coils."""
    hemisphere: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Source-frame vector into the half-space the sensor is in when no prediction decides (the
    Polhemus convention); default: above the source."""
    prediction_sigma_m: float = 0.05
    """Position uncertainty assumed for a prediction given without covariance (m, per axis)."""
    prediction_confidence: float = 3.0
    """A prediction decides the hemisphere when its Mahalanobis distance to one candidate is shorter
    than to the mirror candidate by more than this. For a prediction on the line of sight that
    difference is twice its distance from the boundary plane (through the source, normal to the line
    of sight) in sigma, so the default 3 lets a prediction 1.5 sigma from the plane decide (wrong
    side: 7 %): nearer the plane the configured hemisphere, which cannot see the motion, decides."""
    max_nfev: int = 100
    """Evaluation limit of the least-squares refinement."""
    max_residual_nis: float = 1e4
    """A refined fix whose normalised residual exceeds this is flagged not converged."""

    def settle_for_pulse_s(self, duration_s: float) -> float:
        """The settling skipped at the start of a pulse of this length: settle_s, or, if that leaves
        its sample instants (every 1 / rate_hz from switch-on) fewer than min_on_samples, half a
        sample period (the switch-on instant alone, where the current is still rising: the rise
        and the lag of the rest are in the fitted pulse shape). The pulse's length, not the samples
        that arrived, decides, so a drop-out does not change which samples count."""
        n = math.ceil(duration_s * self.rate_hz - 1e-9)
        kept = sum(k / self.rate_hz >= self.settle_s - 1e-9 for k in range(n))
        return self.settle_s if kept >= self.min_on_samples else 0.5 / self.rate_hz

    def validate(self) -> None:
        """ValueError naming each option out of range, its value and the rule it breaks."""
        rules = {
            "rate_hz": (self.rate_hz > 0, "> 0"),
            "earth_field_T": (self.earth_field_T > 0, "> 0"),
            "mag_noise_T": (self.mag_noise_T > 0, "> 0"),
            "saturation_norm": (self.saturation_norm > 0, "> 0"),
            "mag_lag_tau_s": (self.mag_lag_tau_s >= 0, ">= 0"),
            "coil_rise_tau_s": (self.coil_rise_tau_s >= 0, ">= 0"),
            "settle_s": (self.settle_s >= 0, ">= 0"),
            "min_on_samples": (self.min_on_samples >= 1, ">= 1"),
            "baseline_pre_s": (self.baseline_pre_s > 0, "> 0"),
            "baseline_post_s": (self.baseline_post_s > 0, "> 0"),
            "decay_s": (self.decay_s >= 0, ">= 0"),
            "min_baseline_samples": (self.min_baseline_samples >= 1, ">= 1"),
            "rest_angle_sigma": (self.rest_angle_sigma >= 0, ">= 0"),
            "rest_angle_rad": (self.rest_angle_rad >= 0, ">= 0"),
            "gyr_noise_radps": (self.gyr_noise_radps >= 0, ">= 0"),
            "mag_calibration_rel_std": (self.mag_calibration_rel_std >= 0, ">= 0"),
            "coil_model": (self.coil_model in ("loop", "dipole"), '"loop" or "dipole"'),
            "coil_turns": (self.coil_turns > 0, "> 0"),
            "coil_radius_m": (self.coil_radius_m > 0, "> 0"),
            "hemisphere": (sum(h * h for h in self.hemisphere) > 0, "not zero"),
        }
        bad = [f"{name} = {getattr(self, name)!r} (must be {rule})"
               for name, (ok, rule) in rules.items() if not ok]
        if bad:
            raise ValueError(f"magnetic options: {'; '.join(bad)}")
