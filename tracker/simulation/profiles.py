"""Noise profiles of the MTx model: ``paper``, ``datasheet`` and ``noiseless``.

Each sensor triad (accelerometer, gyroscope, magnetometer) has: full-scale range (clipped), white noise
(RMS per 120 Hz output sample), a bias that is constant per run (drawn with ``bias_sd``) plus a slow
random walk (``bias_walk`` per sqrt(s)), per-axis scale error and axis non-orthogonality (drawn per
run), a first-order low-pass of ``bandwidth_hz`` (None: none) and quantisation to ``bits`` over the
range (None: none). SI units: m/s^2, rad/s, tesla.

Figures (reference/magnetic.md section 4; (manual) MT0100P, (typ) MTx class datasheet values):

- gyroscope: range +-1200 deg/s (manual); noise density 0.1 deg/s/sqrt(Hz) (manual) over the 40 Hz
  bandwidth (typ): RMS 0.1 * sqrt(40) = 0.63 deg/s per sample; bias stability about 1 deg/s (typ).
- accelerometer: range +-50 m/s^2 (manual); 0.002 m/s^2/sqrt(Hz) (typ) over 30 Hz: RMS 0.011 m/s^2;
  bias stability about 0.02 m/s^2 (typ).
- magnetometer: range +-750 mGauss = +-75 uT; noise 0.5 mGauss = 50 nT RMS (datasheet); bandwidth about
  10 Hz (typ, time constant 16 ms: the first samples of a 60 ms pulse have not settled).
- ADC 16 bit (manual); axis non-orthogonality < 0.1 deg (manual). Scale errors of calibrated output:
  0.1 % (our assumption, not a datasheet figure).

``datasheet``: all of the above.

``paper``: as ``datasheet`` except the magnetometer white noise, calibrated so that the paper's method
(a closed-form 6-DOF fix per pulse cycle) shows the paper's magnetic-only error, about 7-8 mm RMS at
38-50 cm (7.2 mm in the arm abduction trial, Fig. 6). Calibration (magnetic.md section 2): the
Cramer-Rao bound of one 6-DOF fix from one sample per pulse with sigma_B = 50 nT per axis is 76 mm
RMS at r = 40 cm and scales as r^4 sigma_pulse / 50 nT. Over distances spread evenly in 38-50 cm,
    RMS = 76 mm * sigma_pulse / 50 nT * sqrt(mean((r / 0.40)^8)) = 76 * 1.588 * sigma_pulse / 50 nT,
    mean((r/0.4)^8) = (0.50^9 - 0.38^9) / (9 * 0.12 * 0.40^8) = 2.523,
so 7.2 mm needs an effective per-pulse noise sigma_pulse = 50 nT * 7.2 / 120.7 = 2.98 nT per axis.
A pulse of 60 ms holds 8 sample instants; with the 10 Hz magnetometer low-pass the first half has not
settled, so we assume the demodulator averages n = 4 samples (those 25-60 ms after switch-on):
sigma_sample = sigma_pulse * sqrt(n) = 2.98 * 2 = 6.0 nT per sample (the 16-bit quantisation, LSB
2.29 nT, adds 0.66 nT RMS: 6.04 nT in all). Open points: the CRB is a lower bound (a closed-form fix
is not efficient, so the real error will be somewhat higher), and the n that the demodulator really
uses sets the effective noise; the lead re-checks this figure against the magnetic solver.
Check (Monte Carlo, 3000 fixes, r uniform in 38-50 cm, random directions and orientations, exact loop
fields + 3.0 nT per axis per pulse, the dipole closed form of tracker.magnetic.solver with the right
hemisphere): 7.7 mm RMS, 5.9 mm median (the 1-2 mm loop-vs-dipole bias included); with 50 nT: 136 mm. It is
6.0 / 50 = 1/8.3 of the datasheet noise: the paper's pulse measurement must have averaged much more
than 8 samples at 120 Hz (the MTx samples its ADC internally at higher rates), or had less noise.

``noiseless``: an ideal MTx: no noise, bias, scale or alignment error, no low-pass, no quantisation;
only the range clipping (a physical limit) is kept. For tests that check the physics exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

DEG = math.pi / 180.0

# the paper profile's magnetometer noise per sample, tesla: derivation in the module docstring
PAPER_MAG_NOISE_T = 6.0e-9
PAPER_SAMPLES_AVERAGED_PER_PULSE = 4


@dataclass(frozen=True)
class TriadModel:
    range: float  # +- full scale, SI
    noise_rms: float = 0.0  # white noise per output sample, SI
    bias_sd: float = 0.0  # constant bias per run, SD per axis
    bias_walk: float = 0.0  # random walk of the bias, SI per sqrt(s)
    scale_sd: float = 0.0  # relative scale error per axis, SD
    misalignment_sd_rad: float = 0.0  # axis non-orthogonality, SD of each axis' tilt
    bandwidth_hz: float | None = None  # first-order low-pass corner; None = none
    bits: int | None = None  # quantisation over [-range, range); None = none

    @property
    def lsb(self) -> float | None:
        return None if self.bits is None else 2.0 * self.range / 2**self.bits


@dataclass(frozen=True)
class NoiseProfile:
    name: str
    acc: TriadModel
    gyr: TriadModel
    mag: TriadModel  # tesla (converted to the MTx's normalised units at the output)
    description: str = ""

    def with_overrides(self, **triads: dict) -> NoiseProfile:
        """A copy with fields of a triad replaced, e.g. ``with_overrides(mag={"bandwidth_hz": 10.0})``."""
        changes = {}
        for key, fields in triads.items():
            if key not in ("acc", "gyr", "mag"):
                raise ValueError(f"noise profile override: unknown triad {key!r} (acc, gyr, mag)")
            changes[key] = replace(getattr(self, key), **fields)
        return replace(self, **changes)


DATASHEET = NoiseProfile(
    name="datasheet",
    acc=TriadModel(
        range=50.0,
        noise_rms=0.002 * math.sqrt(30.0),
        bias_sd=0.02,
        bias_walk=0.001,
        scale_sd=1e-3,
        misalignment_sd_rad=0.1 * DEG,
        bandwidth_hz=30.0,
        bits=16,
    ),
    gyr=TriadModel(
        range=1200.0 * DEG,
        noise_rms=0.1 * DEG * math.sqrt(40.0),
        bias_sd=1.0 * DEG,
        bias_walk=0.01 * DEG,
        scale_sd=1e-3,
        misalignment_sd_rad=0.1 * DEG,
        bandwidth_hz=40.0,
        bits=16,
    ),
    mag=TriadModel(
        range=75e-6,
        noise_rms=50e-9,
        bias_sd=0.1e-6,
        bias_walk=1e-9,
        scale_sd=1e-3,
        misalignment_sd_rad=0.1 * DEG,
        bandwidth_hz=10.0,
        bits=16,
    ),
    description="MTx datasheet figures (magnetic.md section 4), magnetometer 50 nT RMS per sample",
)

PAPER = replace(
    DATASHEET,
    name="paper",
    mag=replace(DATASHEET.mag, noise_rms=PAPER_MAG_NOISE_T),
    description="datasheet MTx with the magnetometer noise calibrated to the paper's magnetic-only error "
    "(6.0 nT per sample: 3.0 nT per pulse averaging 4 samples; see tracker/simulation/profiles.py)",
)

NOISELESS = NoiseProfile(
    name="noiseless",
    acc=TriadModel(range=DATASHEET.acc.range),
    gyr=TriadModel(range=DATASHEET.gyr.range),
    mag=TriadModel(range=DATASHEET.mag.range),
    description="ideal MTx: exact values, only the range clipping",
)

PROFILES: dict[str, NoiseProfile] = {p.name: p for p in (PAPER, DATASHEET, NOISELESS)}


def get_profile(name: str | NoiseProfile) -> NoiseProfile:
    if isinstance(name, NoiseProfile):
        return name
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown noise profile {name!r}: choose one of {', '.join(PROFILES)}") from None
