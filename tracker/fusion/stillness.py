"""Is an MTx still? A windowed test of its inertial signals, for zero-velocity updates.

When the source's MTx and a segment's MTx are both still in the world, the segment's velocity
relative to the source is zero: a measurement of the filter's velocity state as good as the rest
is, which stops the drift that the 600 ms between pulse cycles otherwise lets a velocity error
build (PipelineOptions.zero_velocity). The test is the SHOE statistic of Skog, Handel, Nilsson and
Rantakokko, "Zero-velocity detection - an algorithm evaluation" (IEEE TBME 2010), over the last W
samples, each term in units of the sensor's own per-sample noise:

    T = (1/W) sum_k ( |a_k - mean(a)|^2 / sigma_a^2 + |w_k - b|^2 / sigma_w^2 )

a the accelerometer (m/s^2), w the gyroscope (rad/s), b its bias as the MTx's orientation estimator
knows it. At rest E[T] = 3 (W - 1) / W + 3, about 6; the MTx still if T <= threshold. Unlike SHOE,
the accelerometer's term is its spread about the window's mean, not its distance from g: an MTx's
few 0.01 m/s^2 of bias and scale error would otherwise count as motion at its 0.01 m/s^2 of noise,
and a constant acceleration without rotation over a quarter of a second hardly occurs in the body.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from tracker.fusion.options import check_positive

_F3 = tuple[float, float, float]
_RESUM_EVERY = 4096  # samples between exact re-summations of the window (34 s at 120 Hz)


@dataclass(frozen=True)
class ZeroVelocityOptions:
    """The stillness test and the zero-velocity measurement it triggers (PipelineOptions.zero_velocity).

    window_s: the samples the test looks back over (s). threshold: T at or below which an MTx is
    still (T averages 6 at rest; its spread shrinks with the window). velocity_std_mps: the
    measurement's noise per axis of G, m/s, standing for what "still" leaves (sway, tremor, the
    samples of the window before the motion ended). every_samples: applied on every this many
    samples of a still stretch (the index a multiple of it).
    """

    window_s: float = 0.25
    threshold: float = 10.0
    velocity_std_mps: float = 0.005
    every_samples: int = 4

    def validate(self) -> None:
        check_positive("zero_velocity", self, ("window_s", "threshold", "velocity_std_mps"),
                       ("every_samples",))


class StillnessDetector:
    """The test of one MTx, fed sample by sample (running sums over the window: O(1) per sample).

    acc_std_mps2 / gyr_std_radps: the per-axis noise of one sample (the noise density times the
    root of the sensor's bandwidth). A gap or a non-finite sample empties the window: the MTx is
    not called still again until the window has filled with samples in a row."""

    def __init__(self, window_samples: int, acc_std_mps2: float, gyr_std_radps: float, threshold: float):
        if window_samples < 2:
            raise ValueError(f"stillness window must hold at least 2 samples, got {window_samples}")
        if not (acc_std_mps2 > 0 and gyr_std_radps > 0):
            raise ValueError(f"stillness noise must be positive, got acc {acc_std_mps2!r}, "
                             f"gyr {gyr_std_radps!r}")
        self.window = window_samples
        self.threshold = threshold
        self._inv_var_a = 1.0 / acc_std_mps2**2
        self._inv_var_w = 1.0 / gyr_std_radps**2
        self._samples: deque[tuple[float, float, float, float, float]] = deque()
        self.reset()

    def reset(self) -> None:
        self._samples.clear()
        self._sa0 = self._sa1 = self._sa2 = 0.0  # sum of a
        self._saa = 0.0  # sum of |a|^2
        self._sww = 0.0  # sum of |w - b|^2
        self._since_exact = 0
        self.statistic = math.inf

    def update(self, acc_mps2: _F3, gyr_radps: _F3, gyr_bias_radps: _F3, steps: int = 1) -> bool:
        """This sample (its predecessor ``steps`` samples ago); whether the MTx is still over the window."""
        a0, a1, a2 = acc_mps2
        w0 = gyr_radps[0] - gyr_bias_radps[0]
        w1 = gyr_radps[1] - gyr_bias_radps[1]
        w2 = gyr_radps[2] - gyr_bias_radps[2]
        aa = a0 * a0 + a1 * a1 + a2 * a2
        ww = w0 * w0 + w1 * w1 + w2 * w2
        if steps != 1 or not math.isfinite(aa + ww):
            self.reset()
            if not math.isfinite(aa + ww):
                return False
        s = self._samples
        s.append((a0, a1, a2, aa, ww))
        self._sa0 += a0
        self._sa1 += a1
        self._sa2 += a2
        self._saa += aa
        self._sww += ww
        if len(s) > self.window:
            o0, o1, o2, oaa, oww = s.popleft()
            self._sa0 -= o0
            self._sa1 -= o1
            self._sa2 -= o2
            self._saa -= oaa
            self._sww -= oww
        self._since_exact += 1
        if self._since_exact >= _RESUM_EVERY:  # the running sums' rounding, bounded over hours
            self._resum()
        n = len(s)
        if n < self.window:
            self.statistic = math.inf
            return False
        # sum |a_k - mean|^2 = sum |a_k|^2 - |sum a|^2 / n (not below 0: rounding)
        spread = max(self._saa - (self._sa0 ** 2 + self._sa1 ** 2 + self._sa2 ** 2) / n, 0.0)
        self.statistic = (spread * self._inv_var_a + self._sww * self._inv_var_w) / n
        return self.statistic <= self.threshold

    def _resum(self) -> None:
        s = self._samples
        self._sa0 = sum(x[0] for x in s)
        self._sa1 = sum(x[1] for x in s)
        self._sa2 = sum(x[2] for x in s)
        self._saa = sum(x[3] for x in s)
        self._sww = sum(x[4] for x in s)
        self._since_exact = 0
