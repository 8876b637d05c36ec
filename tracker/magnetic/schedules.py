"""Named pulse schedules of the coil source.

``paper``: Roetenberg et al.'s 60 ms pulses X, Y, Z, 100 ms apart, once every 600 ms (1.67 Hz): the
design's schedule and every Table I scenario's (tracker/simulation/scenarios). ``fast``: 30 ms pulses 50 ms
apart, once every 300 ms (3.33 Hz). Both keep the coils on 30 % of the time, so at the same currents
they cost the same energy and heat; ``fast`` halves the time the filter goes between corrections,
and its inertial drift between them (the largest part of the causal error: README, "A faster
schedule of the same energy"), at sqrt(2) more noise per pulse (half the samples). Its pulses are
too short for the paper schedule's 20 ms of settling (one sample would be left), so the demodulator
skips only their switch-on instant (MagneticOptions.settle_for_pulse_s: it fits the lagged pulse
shape anyway).

A daemon takes a schedule from its configuration (``[coil.schedule]`` pulse_s, gap_s, period_s),
a replay from its recording; ``tracker eval --schedule NAME`` runs the scenarios with one of these.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from drivers.samples import PulseSchedule


@dataclass(frozen=True)
class NamedSchedule:
    """The timing of one pulse cycle (seconds, as PulseSchedule)."""

    pulse_s: float
    gap_s: float
    period_s: float
    description: str

    def schedule(self, base: PulseSchedule | None = None) -> PulseSchedule:
        """``base`` (its rate, order and currents) with this timing; checked for whole samples."""
        out = replace(base or PulseSchedule(), pulse_s=self.pulse_s, gap_s=self.gap_s, period_s=self.period_s)
        out.validate()
        return out

    def applied_to(self, scenario):
        """A simulation scenario (tracker.simulation.scenario.Scenario) firing its coils at this timing."""
        return replace(scenario, schedule=self.schedule(scenario.schedule))

    @property
    def duty(self) -> float:
        """The share of time a coil is on (three pulses per cycle): the coils' energy per second."""
        return 3.0 * self.pulse_s / self.period_s


_PAPER = PulseSchedule()
SCHEDULES: dict[str, NamedSchedule] = {
    "paper": NamedSchedule(_PAPER.pulse_s, _PAPER.gap_s, _PAPER.period_s,
                           "60 ms pulses 100 ms apart every 600 ms (1.67 Hz), the paper's"),
    "fast": NamedSchedule(0.030, 0.020, 0.300,
                          "30 ms pulses 50 ms apart every 300 ms (3.33 Hz): the same energy, twice the rate"),
}


def get_schedule(name: str) -> NamedSchedule:
    try:
        return SCHEDULES[name]
    except KeyError:
        raise ValueError(f"unknown pulse schedule {name!r}: choose one of {', '.join(SCHEDULES)}") from None
