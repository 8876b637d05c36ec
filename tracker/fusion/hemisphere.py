"""Which side of the source a sensor is on, from the motion: the magnetic fixes against the inertial data.

The coils' field is the same at p and -p (each loop is symmetric under inversion through its centre),
so no fix can tell the hemisphere; a configured one decides. When it is wrong for a segment (a thigh
below the source with "up" configured, a source mounted upside down) the segment is mirrored for
good: in the slow rows the mirrored state even passes the gate (arm abduction: 32 of 37 cycles
accepted at 0.9 m RMS). The inertial sensors are not symmetric: the relative acceleration a_net
moves the sensor one way, and only one of the two mirror images of the fixes moves with it.

The test. Three fixes p0, p1, p2 of the source-MTx-to-sensor vector at t0 < t1 < t2, and the double
integral X(t) of a_net from any start (V(t) its single integral). With the unknown position and
velocity at t0 eliminated,

    p2 - p0 - lam (p1 - p0) = X2 - X0 - V0 (t2 - t0) - lam (X1 - X0 - V0 (t1 - t0)),
    lam = (t2 - t0) / (t1 - t0),

so the "second difference" D of the fixes must match the inertial I on the right. For the mirror
image the fixes are -q_G - L (q_G: the coil centre to the sensor, L = R_GM r: the source MTx's place
relative to the coil centre), for the configured one q_G - L. With D - I Gaussian of sigma per axis,
the log-odds of the configured side over the mirror grow by (|D_mirror - I|^2 - |D - I|^2) / (2
sigma^2) per triple (each new fix closes one per entry of ``spacings``: fixes 1 and 2 apart), each
triple's share capped at ``max_step`` (one bad triple cannot decide); the side is decided when they
pass +-``log_odds``. A still sensor gives D = I = 0 on both sides: no evidence, no decision.

sigma^2 = (inertial_mps2 t2 (t2 - t1) / 2)^2 + the sum over the three fixes of (c_k sigma_k)^2, with
c = (lam - 1, lam, 1) their weights in D: the first term is what a constant error of the relative
acceleration leaves in I. A fix is off by ``fix_m`` or its own sigma (the solver's, which grows as
r^4), whichever is larger, when still, and by about the distance moved during its pulses when not
(the 6-DOF solution takes the sensor as still; magnetic.md sec. 3): ``motion_s`` times the
relative speed (walking: 0.1-0.3 m; the paper method's fixes of arm walking are 0.1 m RMS off).
Calibrated on the simulation's residuals (still triples 31 mm RMS per axis, moving 0.1-0.2 m),
erring on the large side. Tracking layer, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class HemisphereVoteOptions:
    # per axis, of the relative acceleration integrated: the inertial second difference is off by
    # this times t2 (t2 - t1) / 2 (a constant error; 0.06 m/s^2 ~ 0.3 deg of relative tilt)
    inertial_mps2: float = 0.06
    # ... which holds only while both MTx's VQF know their gyro bias: an unknown bias of b tilts VQF
    # by about b tau_acc (3 s), slowly (the bench's hand, which never rests: 1-6 deg, 0.2-1 m/s^2,
    # inertial second differences 0.1-0.5 m off, and a false flip). Above this bias sigma (rad/s,
    # VQF's own) the samples are no evidence and the triples across them are dropped.
    max_gyro_bias_sigma_radps: float = math.radians(0.2)
    fix_m: float = 0.01  # per axis, of a still sensor's fix
    motion_s: float = 0.5  # a moving sensor's fix is off by this times its relative speed, per axis
    max_step: float = 3.0  # log-odds one triple may add or take
    log_odds: float = math.log(1000.0)  # decide at 1000:1
    # each new fix closes a triple per spacing (its fixes this many fixes apart): the second
    # difference of a smooth motion grows as the spacing squared and a fix's noise does not (the slow
    # rows decide with 2), but a swing of about twice the spacing aliases (walking decides with 1)
    spacings: tuple[int, ...] = (1, 2)
    max_span_s: float = 3.0  # triples whose fixes span more are skipped (a gap, missed cycles)
    # undecided after this many triples (~36 s of cycles): stop listening (the fixes cost a solve
    # each); a restart after a run of rejected cycles opens the question again
    max_triples: int = 60


class HemisphereVote:
    """The evidence for one segment, from its (re)start until it decides: +1 the configured side,
    -1 its mirror, 0 not yet."""

    def __init__(self, rate_hz: float, history: int, options: HemisphereVoteOptions | None = None) -> None:
        self.options = options or HemisphereVoteOptions()
        self.dt = 1.0 / rate_hz
        self._X = [0.0, 0.0, 0.0]
        self._V = [0.0, 0.0, 0.0]
        self._inertial: deque[tuple[int, tuple[float, ...], tuple[float, ...]]] = deque(maxlen=history)
        self._forget_evidence()

    def _forget_evidence(self) -> None:
        self.decision = 0
        self.log_odds = 0.0
        self.triples = 0
        # (index, q, L, sigma, X, V) of the last 2 spacing + 1 fixes
        self._fixes: deque[tuple] = deque(maxlen=2 * max(self.options.spacings) + 1)

    @property
    def listening(self) -> bool:
        """Undecided: the caller feeds samples (add_sample) and fixes (add_fix)."""
        return self.decision == 0 and self.triples < self.options.max_triples

    def restart(self) -> None:
        """The segment starts again from a fix on the same side. Undecided: the evidence stands (the
        fixes and the inertial integral do not depend on the filter's state). Decided: the question
        opens again (a run of rejected cycles), from no evidence, the integral from here."""
        if self.listening:
            return
        self._X, self._V = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        self._inertial.clear()
        self._forget_evidence()

    def flipped(self) -> None:
        """The segment moved to the other side on this vote's decision: that side is the decided one."""
        self.decision = 1

    def add_sample(self, index: int, a_net_G, steps: int = 1, gyro_bias_sigma_radps: float = 0.0) -> None:
        """Sample ``index``'s relative acceleration in G (m/s^2: R_GS f_S - R_GM f_M), after ``steps``
        sample periods (a gap holds it); gyro_bias_sigma_radps: the larger of the two VQF's."""
        if not gyro_bias_sigma_radps <= self.options.max_gyro_bias_sigma_radps:
            self._inertial.clear()  # no triple may span this sample
            self._fixes.clear()
            return
        dt = steps * self.dt
        X, V = self._X, self._V
        for k, a in enumerate(a_net_G):
            V[k] += a * dt
            X[k] += V[k] * dt
        self._inertial.append((index, tuple(X), tuple(V)))

    def add_fix(self, index: int, q_coil_G, lever_G, speed_mps: float = 0.0, sigma_m: float = 0.0) -> None:
        """A 6-DOF fix at sample ``index``: q_coil_G the coil centre to the sensor in G (m, the
        configured side), lever_G = R_GM r, the source MTx's place from the coil centre in G (m),
        speed_mps the relative speed then (the filter's: the same on either side), sigma_m the fix's
        own position sigma per axis (the solver's; it grows as r^4, 0.1 m and more at 80 cm)."""
        if not self.listening:
            return
        state = self._inertial_at(index)
        if state is None:
            return
        q = tuple(float(v) for v in q_coil_G)
        L = tuple(float(v) for v in lever_G)
        o = self.options
        sigma_m = max(o.fix_m, float(sigma_m)) + o.motion_s * abs(float(speed_mps))
        self._fixes.append((index, q, L, sigma_m, *state))
        for n in self.options.spacings:
            if len(self._fixes) >= 2 * n + 1 and not self.decision:
                self._vote(n)

    def _inertial_at(self, index: int):
        for k, X, V in reversed(self._inertial):
            if k == index:
                return X, V
            if k < index:
                return None
        return None

    def _vote(self, n: int) -> None:
        f = self._fixes
        (k0, q0, L0, s0, X0, V0), (k1, q1, L1, s1, X1, _), (k2, q2, L2, s2, X2, _) = (
            f[-2 * n - 1],
            f[-n - 1],
            f[-1],
        )
        t1, t2 = (k1 - k0) * self.dt, (k2 - k0) * self.dt
        o = self.options
        if t1 <= 0 or t2 <= t1 or t2 > o.max_span_s:
            return
        lam = t2 / t1
        var = (o.inertial_mps2 * t2 * (t2 - t1) / 2) ** 2 + ((lam - 1.0) * s0) ** 2 + (lam * s1) ** 2 + s2**2
        here = mirror = 0.0
        for a in range(3):
            inertial = X2[a] - X0[a] - V0[a] * t2 - lam * (X1[a] - X0[a] - V0[a] * t1)
            d_lever = L2[a] - L0[a] - lam * (L1[a] - L0[a])
            d_q = q2[a] - q0[a] - lam * (q1[a] - q0[a])
            here += (d_q - d_lever - inertial) ** 2  # fixes q_G - L
            mirror += (-d_q - d_lever - inertial) ** 2  # fixes -q_G - L
        step = (mirror - here) / (2.0 * var)
        self.log_odds += max(-o.max_step, min(o.max_step, step))
        self.triples += 1
        if self.log_odds >= o.log_odds:
            self.decision = 1
        elif self.log_odds <= -o.log_odds:
            self.decision = -1
