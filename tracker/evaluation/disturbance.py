"""Issue 7's disturbance check over the strength of the disturbance: the gated and the ungated filter
near steel balls of several sizes, each against the same seeds of the clean movement.

The scenario is the library's ``arm_abduction_metal`` (the abduction with a steel ball beside the
elbow at full abduction) with the ball's radius replaced; the ball's induced moment grows as r^3
(tracker.simulation.world.FerromagneticSphere), so a few millimetres more radius is a much stronger
disturbance. "Gated" is the method as configured, "ungated" the same with ``gate`` off (every
cycle applied at its nominal noise, the cycles with an unstable baseline dropped, as without a gate
there is nothing else to judge them). The clean case is ``arm_abduction``, the same movement and
seeds without the ball. Issue 7 asks that the gated filter stay within 2x of the clean error while
the ungated one does not.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from tracker.pipeline import PipelineOptions
from tracker.simulation.scenario import Scenario, load_scenario
from tracker.simulation.world import FerromagneticSphere

DISTURBED_SCENARIO = "arm_abduction_metal"
CLEAN_SCENARIO = "arm_abduction"
VARIANTS = ("gated", "ungated")
LIMIT_X_CLEAN = 2.0  # issue 7: gated within 2x of clean, ungated not


def with_ball_radius(scenario: Scenario, radius_m: float) -> Scenario:
    """``scenario`` with every ferromagnetic sphere's radius set to ``radius_m`` (named after it)."""
    if not radius_m > 0:
        raise ValueError(f"ball radius must be positive, got {radius_m!r} m")
    if not any(isinstance(d, FerromagneticSphere) for d in scenario.disturbances):
        raise ValueError(f"scenario {scenario.name!r} has no ferromagnetic sphere to resize")
    disturbances = tuple(replace(d, radius_m=radius_m) if isinstance(d, FerromagneticSphere) else d
                         for d in scenario.disturbances)
    return replace(scenario, disturbances=disturbances,
                   name=f"{scenario.name}_r{radius_m * 100:g}cm")


def variant_options(options: PipelineOptions, variant: str) -> PipelineOptions:
    if variant == "gated":
        return options
    if variant == "ungated":
        return replace(options, gate=False)
    raise ValueError(f"unknown variant {variant!r} ({', '.join(VARIANTS)})")


def run_one(radius_m: float | None, seed: int, variant: str, profile: str,
            options: PipelineOptions) -> float:
    """Position RMS (mm) of one run: the clean movement when ``radius_m`` is None, else the disturbed
    one with that ball."""
    from tracker.evaluation.table import run_scenario

    if radius_m is None:
        sc = load_scenario(CLEAN_SCENARIO)
    else:
        sc = with_ball_radius(load_scenario(DISTURBED_SCENARIO), radius_m)
    return run_scenario(sc, seed, profile, variant_options(options, variant))[0].position_rms_mm


@dataclass(frozen=True)
class DisturbanceRow:
    radius_m: float
    gated_mm: float
    ungated_mm: float
    clean_mm: float
    gated_runs_mm: tuple[float, ...]
    ungated_runs_mm: tuple[float, ...]

    @property
    def gated_x_clean(self) -> float:
        return self.gated_mm / self.clean_mm

    @property
    def ungated_x_clean(self) -> float:
        return self.ungated_mm / self.clean_mm

    @property
    def criterion_met(self) -> bool:
        """Issue 7's: the gated filter within 2x of clean and the ungated one not."""
        return self.gated_x_clean <= LIMIT_X_CLEAN < self.ungated_x_clean


def rows_from_runs(radii_m, seeds, clean: dict[int, float],
                   runs: dict[tuple[float, int, str], float]) -> list[DisturbanceRow]:
    """Means over the seeds, per radius: ``clean`` maps seed -> mm, ``runs`` (radius, seed, variant)
    -> mm."""
    clean_mm = float(np.mean([clean[s] for s in seeds]))
    out = []
    for r in radii_m:
        g = tuple(runs[(r, s, "gated")] for s in seeds)
        u = tuple(runs[(r, s, "ungated")] for s in seeds)
        out.append(DisturbanceRow(r, float(np.mean(g)), float(np.mean(u)), clean_mm, g, u))
    return out


def format_rows(rows: list[DisturbanceRow], method: str, n_seeds: int) -> str:
    lines = [f"{method}, {n_seeds} run(s) per cell; position RMS mm (x the clean abduction's "
             f"{rows[0].clean_mm:.1f} mm)",
             f"{'ball radius':>11}  {'gated':>14}  {'ungated':>14}  gated <= {LIMIT_X_CLEAN:g}x < ungated"]
    for r in rows:
        lines.append(f"{r.radius_m * 100:>8.2f} cm  {r.gated_mm:7.1f} ({r.gated_x_clean:4.2f}x)  "
                     f"{r.ungated_mm:7.1f} ({r.ungated_x_clean:4.2f}x)  {'yes' if r.criterion_met else 'no'}")
    return "\n".join(lines)
