"""The typed records that drivers hand to the tracker: bus samples, the pulse schedule, pulse events.

Time is the Xbus Master's sample clock: sample ``index`` k (the XM's 16-bit counter unwrapped past
65535) was taken at ``k / rate_hz`` seconds on the sample clock. The coil board counts the XM's
sync-out pulses, so its sample count describes the same instants. The host clock appears only as
``host_time_ns`` (``time.monotonic_ns()`` when the frame's last byte was read), for latency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

COIL_NAMES = ("X", "Y", "Z")


@dataclass(frozen=True, slots=True)
class BusSample:
    """All MTx of one sampling instant, in BID order (row i is the MTx at BID i + 1).

    ``gap`` counts the sampling instants missing just before this one (0 normally), as seen from a
    jump of the sample counter. Rows of a device that delivered nothing are NaN.
    """

    index: int  # unwrapped sample index
    counter: int  # raw 16-bit counter as sent
    dids: tuple[int, ...]  # device IDs, BID order
    acc_mps2: np.ndarray  # (N, 3) specific force, sensor frame, gravity included
    gyr_radps: np.ndarray  # (N, 3) angular rate, sensor frame
    mag_norm: np.ndarray  # (N, 3) magnetic field, sensor frame, in units of the earth field
    host_time_ns: int = 0
    gap: int = 0


def rise_mean_factor(duration_s: float, rise_tau_s: float) -> float:
    """Mean over a pulse's on-time D of the current of :meth:`PulseSchedule.currents_at`, as a fraction
    of its plateau: the current rises as I (1 - e^(-s/r)), so the mean is I (1 - (r / D) (1 - e^(-D/r))).
    What a board that reports the mean measured current reports (COIL_PROTOCOL.md, PULSE_ENDED)."""
    if rise_tau_s <= 0 or duration_s <= 0:
        return 1.0
    return 1 - rise_tau_s / duration_s * (1 - math.exp(-duration_s / rise_tau_s))


@dataclass(frozen=True, slots=True)
class PulseSchedule:
    """When the coils fire, on the sample clock.

    Pulse j of cycle c switches coil ``order[j]`` on at sample
    ``start_index + c * period_samples + j * slot_samples`` (exactly at that sample instant) and off
    ``pulse_s`` later (the board times the pulse length itself, so it need not be a whole number of
    samples). ``slot_samples = (pulse_s + gap_s) * rate_hz`` and ``period_samples`` must be whole.
    Defaults: the paper's 60 ms pulses X, Y, Z once every 600 ms at 120 Hz, 40 ms apart.
    """

    rate_hz: float = 120.0
    pulse_s: float = 0.060
    gap_s: float = 0.040
    period_s: float = 0.600
    order: tuple[int, ...] = (0, 1, 2)
    current_a: tuple[float, float, float] = (1.5, 1.5, 1.5)

    def _whole(self, seconds: float, what: str) -> int:
        n = seconds * self.rate_hz
        if abs(n - round(n)) > 1e-6:
            raise ValueError(
                f"{what} of {seconds * 1e3:g} ms is not a whole number of samples at {self.rate_hz:g} Hz"
            )
        return int(round(n))

    @property
    def slot_samples(self) -> int:
        return self._whole(self.pulse_s + self.gap_s, "pulse + gap")

    @property
    def period_samples(self) -> int:
        return self._whole(self.period_s, "cycle period")

    @property
    def pulse_samples(self) -> int:
        """``end_index - start_index`` of a pulse: sample instants from the switch-on instant (where the
        current is still rising from 0) to the last one before switch-off."""
        return math.ceil(self.pulse_s * self.rate_hz - 1e-9)

    def validate(self) -> None:
        if self.rate_hz <= 0 or self.pulse_s <= 0 or self.gap_s < 0 or self.period_s <= 0:
            raise ValueError("pulse schedule: rate, pulse length and period must be positive, gap >= 0")
        if len(self.order) == 0 or any(c not in (0, 1, 2) for c in self.order):
            raise ValueError(f"pulse schedule: order {self.order} must name coils 0, 1, 2 (X, Y, Z)")
        if len(self.order) * self.slot_samples > self.period_samples:
            raise ValueError(
                f"pulse schedule: {len(self.order)} pulses of {self.slot_samples} samples do not fit "
                f"in a cycle of {self.period_samples} samples"
            )

    def pulse_start(self, start_index: int, cycle: int, slot: int) -> int:
        return start_index + cycle * self.period_samples + slot * self.slot_samples

    def coil_on_samples(self) -> tuple[bool, ...]:
        """Per sample of one cycle, whether a coil is on: a pulse and the sample after it, which the
        magnetometer's low-pass still carries (the pipeline looks it up per sample)."""
        return tuple(
            any(slot * self.slot_samples <= k < slot * self.slot_samples + self.pulse_samples + 1
                for slot in range(len(self.order)))
            for k in range(self.period_samples)
        )

    def currents_at(
        self, start_index: int, t_s: np.ndarray, rise_tau_s: float = 0.5e-3, n_cycles: int | None = None
    ) -> np.ndarray:
        """Coil currents (A), shape (len(t_s), 3), at sample-clock times ``t_s`` (sample k is at k / rate).

        The current rises and falls exponentially with time constant ``rise_tau_s`` (the coil's L/R);
        ``n_cycles`` None fires forever from ``start_index``. Pure: the simulated board and the offline
        simulation share it, so both see the same waveform.
        """
        t = np.asarray(t_s, dtype=float)
        out = np.zeros(t.shape + (3,))
        t0 = start_index / self.rate_hz
        rel = t - t0
        cycle = np.floor(rel / self.period_s)
        # a pulse's decaying tail may reach into the next cycle: look at this cycle and the one before
        for back in (0, 1):
            c = cycle - back
            ok = c >= 0
            if n_cycles is not None:
                ok &= c < n_cycles
            for slot, coil in enumerate(self.order):
                t_on = c * self.period_s + slot * self.slot_samples / self.rate_hz
                dt_on = rel - t_on
                on = ok & (dt_on >= 0)
                rise = 1.0 - np.exp(-np.clip(dt_on, 0.0, None) / rise_tau_s) if rise_tau_s > 0 else 1.0
                level = np.where(dt_on < self.pulse_s, rise, 0.0)
                dt_off = dt_on - self.pulse_s
                if rise_tau_s > 0:
                    at_off = 1.0 - np.exp(-self.pulse_s / rise_tau_s)
                    tail = at_off * np.exp(-np.clip(dt_off, 0.0, None) / rise_tau_s)
                    level = np.where(dt_off >= 0, tail, level)
                out[..., coil] += np.where(on, level, 0.0) * self.current_a[coil]
        return out


@dataclass(frozen=True, slots=True)
class ScheduleArmed:
    """The coil board has accepted ``schedule`` and fires its first pulse at ``start_index``."""

    start_index: int
    schedule: PulseSchedule = field(default_factory=PulseSchedule)


@dataclass(frozen=True, slots=True)
class PulseEvent:
    """One finished coil pulse: coil on from sample ``start_index`` for ``duration_s``.

    Samples ``start_index <= k < end_index`` were taken while the coil was on (``end_index`` is
    exclusive). ``current_a`` is the board's measured mean current (0 when the coil is open).
    """

    coil: int  # 0, 1, 2 = X, Y, Z
    cycle: int
    slot: int  # position in the cycle's order
    start_index: int
    end_index: int
    duration_s: float
    current_a: float


class CoilFaultKind(IntEnum):
    OPEN_COIL = 1
    OVER_CURRENT = 2
    OVER_TEMPERATURE = 3
    BATTERY_LOW = 4
    SYNC_LOST = 5
    KEEPALIVE_TIMEOUT = 6
    BROWN_OUT = 7


@dataclass(frozen=True, slots=True)
class CoilFault:
    """A fault reported by the coil board (``coil`` is None when it concerns the whole board)."""

    kind: CoilFaultKind
    index: int  # sample index at which the board saw it
    coil: int | None = None
    detail: str = ""
