"""The adaptive-actuation curve (issue 7): pulse cycles fired against the position accuracy lost.

Per pulse cycle, :class:`tracker.fusion.actuation.AdaptiveActuation` decides from the position
covariance of the poses published just before the cycle's first pulse (the worst segment's: the
source serves them all) whether the coils fire. A skipped cycle is emulated by withholding its
PulseEvents between the decoder and the pipeline, so the pipeline demodulates nothing for it: no
fix, no per-pulse update, the filter predicts on. Decisions are causal (only poses already published
count) and deterministic.

Not emulated: in the simulation the coils still fire in a skipped cycle, so the magnetometer sees
their field; the pipeline gates the magnetometer off by the armed schedule anyway (as it would have
to for a board that still announces the schedule), so only VQF's few pulse-time compass samples are
lost that a real skipped cycle would give back.

Threshold 0 fires every cycle (the uncertainty is always positive): the baseline of the curve.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from drivers.samples import PulseEvent, ScheduleArmed
from tracker.evaluation import report
from tracker.fusion.actuation import AdaptiveActuation, position_sigma_m

# Covariance handed to the policy while no segment has a pose yet (the filter waits for its first fix):
# 1 m^2 per axis, far above any threshold, so the policy fires.
NO_POSE_COVARIANCE_M2 = np.eye(3)


class CycleGate:
    """Between decoder and pipeline: passes everything but the PulseEvents of skipped cycles."""

    def __init__(self, policy: AdaptiveActuation, history_samples: int = 480) -> None:
        self.policy = policy
        self.decisions: dict[int, bool] = {}
        self._armed: ScheduleArmed | None = None
        self._covs: dict[str, deque[tuple[int, np.ndarray]]] = {}
        self._history = history_samples

    def observe(self, poses) -> None:
        """The poses the pipeline just published (their position covariance, by sample index)."""
        for p in poses:
            self._covs.setdefault(p.segment, deque(maxlen=self._history)).append(
                (p.index, np.asarray(p.covariance)[:3, :3]))

    def admit(self, item) -> bool:
        if isinstance(item, ScheduleArmed):
            self._armed = item
            return True
        if not isinstance(item, PulseEvent):
            return True
        cycle = int(item.cycle)
        if cycle not in self.decisions:
            cov = self._covariance_before(self._cycle_start(item))
            self.decisions[cycle] = self.policy.should_fire(cycle, cov)
        return self.decisions[cycle]

    def _cycle_start(self, event: PulseEvent) -> int:
        if self._armed is not None:
            return self._armed.schedule.pulse_start(self._armed.start_index, event.cycle, 0)
        return event.start_index  # no schedule known: the pulse's own start

    def _covariance_before(self, index: int) -> np.ndarray:
        """The largest (by the policy's measure) position covariance published before ``index``."""
        best, best_sigma = None, -1.0
        for history in self._covs.values():
            cov = next((c for k, c in reversed(history) if k < index), None)
            if cov is None or not np.isfinite(cov).all():
                continue
            sigma = position_sigma_m(0.5 * (cov + cov.T), self.policy.measure)
            if sigma > best_sigma:
                best, best_sigma = 0.5 * (cov + cov.T), sigma
        return NO_POSE_COVARIANCE_M2 if best is None else best


def run_actuated(scenario: str, seed: int, profile: str, options, threshold_m: float,
                 max_interval_cycles: int | None = None) -> list:
    """One run with adaptive actuation: RunResults (as table.run_scenario, with pulses_fired_fraction)."""
    from tracker.evaluation.table import run_scenario

    policy = AdaptiveActuation(threshold_m, max_interval_cycles=max_interval_cycles)
    gate = CycleGate(policy)
    results = run_scenario(scenario, seed, profile, options, gate=gate)
    return [replace(r, pulses_fired_fraction=policy.fired_fraction) for r in results]


@dataclass(frozen=True)
class ActuationJob:
    scenario: str
    seed: int
    method: str
    profile: str
    threshold_mm: float
    max_interval_cycles: int | None = None

    @property
    def label(self) -> str:
        return f"{self.scenario} seed {self.seed} {self.method} threshold {self.threshold_mm:g} mm"


def run_actuation_job(job: ActuationJob) -> dict:
    t0 = time.perf_counter()  # reported only
    options = report.pipeline_options(job.method, job.profile)
    results = run_actuated(job.scenario, job.seed, job.profile, options, job.threshold_mm * 1e-3,
                           job.max_interval_cycles)
    return {"job": dataclasses.asdict(job), "wall_s": time.perf_counter() - t0,
            "segments": [report._plain_result(r) for r in results]}


def parse_thresholds(spec: str) -> list[float]:
    """``"0,2,5,10"`` (mm) -> [0.0, 2.0, 5.0, 10.0]; non-negative, finite, at least one."""
    try:
        values = [float(s) for s in spec.split(",") if s.strip()]
    except ValueError:
        raise report.EvalError(f"--actuation {spec!r}: thresholds are numbers in mm, e.g. 0,2,5") from None
    if not values or any(not math.isfinite(v) or v < 0 for v in values):
        raise report.EvalError(f"--actuation {spec!r}: give one or more non-negative thresholds in mm")
    return sorted(dict.fromkeys(values))


def curve_rows(results: Sequence[dict], library: dict[str, dict]) -> list[dict]:
    """Rows per (method, threshold, scenario) plus an "all" row per (method, threshold): means over runs."""
    groups: dict[tuple[str, float, str], list[dict]] = {}
    for res in results:
        job = res["job"]
        for seg in res["segments"]:
            groups.setdefault((job["method"], job["threshold_mm"], job["scenario"]), []).append(seg)
    rows = []
    for (method, thr, scenario), runs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1],
                                                list(library).index(kv[0][2]) if kv[0][2] in library else 0)):
        rows.append({"method": method, "threshold_mm": thr, "scenario": scenario,
                     "segment": library.get(scenario, {}).get("segment", ""),
                     "movement": library.get(scenario, {}).get("movement", ""), "repetitions": len(runs),
                     "fired_fraction": report._mean(r["pulses_fired_fraction"] for r in runs),
                     "position_rms_mm": report._mean(r["position_rms_mm"] for r in runs),
                     "orientation_rms_deg": report._mean(r["orientation_rms_deg"] for r in runs)})
    summary = []
    for method in dict.fromkeys(r["method"] for r in rows):
        if len({r["scenario"] for r in rows if r["method"] == method}) < 2:
            continue  # one scenario: its rows are the summary
        for thr in dict.fromkeys(r["threshold_mm"] for r in rows if r["method"] == method):
            sel = [r for r in rows if r["method"] == method and r["threshold_mm"] == thr]
            summary.append({"method": method, "threshold_mm": thr, "scenario": "all", "segment": "",
                            "movement": "", "repetitions": sum(r["repetitions"] for r in sel),
                            "fired_fraction": report._mean(r["fired_fraction"] for r in sel),
                            "position_rms_mm": report._mean(r["position_rms_mm"] for r in sel),
                            "orientation_rms_deg": report._mean(r["orientation_rms_deg"] for r in sel)})
    return rows + summary


def format_curve(rows: Sequence[dict]) -> str:
    """threshold | fired % | pulses saved % | position RMS | orientation RMS, per method and scenario."""
    head = ["method", "scenario", "threshold mm", "fired %", "saved %", "pos RMS mm", "ori RMS deg"]
    body = [[r["method"], r["scenario"], f"{r['threshold_mm']:g}", report._f(100 * r["fired_fraction"]),
             report._f(100 * (1 - r["fired_fraction"])), report._f(r["position_rms_mm"]),
             report._f(r["orientation_rms_deg"], 2)] for r in rows]
    table = [head, *body]
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths,
             strict=True))) for row in table]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def plot_curve(rows: Sequence[dict], path: Path) -> None:
    """Position RMS against the fraction of cycles fired, a line per scenario (thin) and the mean (bold),
    thresholds written at the mean's points."""
    plt = report._pyplot()
    fig, ax = plt.subplots(figsize=(7, 5))
    for method in dict.fromkeys(r["method"] for r in rows):
        scenarios = list(dict.fromkeys(r["scenario"] for r in rows if r["method"] == method))
        for scenario in scenarios:
            sel = sorted((r for r in rows if r["method"] == method and r["scenario"] == scenario),
                         key=lambda r: r["threshold_mm"])
            x = [100 * r["fired_fraction"] for r in sel]
            y = [r["position_rms_mm"] for r in sel]
            if scenario == "all" or len(scenarios) == 1:
                what = "mean over scenarios" if scenario == "all" else scenario
                ax.plot(x, y, "o-", lw=2.5, color="k", label=f"{method}: {what}")
                for r, xi, yi in zip(sel, x, y, strict=True):
                    ax.annotate(f"{r['threshold_mm']:g} mm", (xi, yi), textcoords="offset points",
                                xytext=(4, 4), fontsize=8)
            else:
                ax.plot(x, y, ".-", lw=0.8, alpha=0.6, label=f"{method}: {scenario}")
    ax.set_xlabel("pulse cycles fired (%)")
    ax.set_ylabel("position RMS (mm)")
    ax.set_title("Adaptive actuation: pulse energy against accuracy")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def evaluate_actuation(scenarios: Sequence[str], methods: Sequence[str], thresholds_mm: Sequence[float],
                       repetitions: int, profile: str, out_dir: Path, n_jobs: int | None = None,
                       figures: bool = True, max_interval_cycles: int | None = None, first_seed: int = 0,
                       stdout: TextIO | None = None, stderr: TextIO | None = None) -> dict:
    """Run the curve, print its table, write actuation.json / actuation.csv (and actuation.png)."""
    stdout = stdout or sys.stdout
    if repetitions < 1:
        raise report.EvalError(f"--repetitions must be at least 1, got {repetitions}")
    library = report.scenario_table()
    options = {m: report.pipeline_options(m, profile) for m in methods}
    if figures:
        report._pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = [first_seed + r for r in range(repetitions)]
    jobs = [ActuationJob(s, seed, m, profile, thr, max_interval_cycles)
            for m in methods for thr in thresholds_mm for s in scenarios for seed in seeds]
    n_jobs = n_jobs or report.default_jobs()
    t0 = time.perf_counter()
    results = report.run_jobs(jobs, run_actuation_job, n_jobs, report.Progress(len(jobs), stderr))
    wall_s = time.perf_counter() - t0
    rows = curve_rows(results, library)
    with open(out_dir / "actuation.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        keys = ["method", "scenario", "threshold_mm", "fired_fraction", "position_rms_mm",
                "orientation_rms_deg", "repetitions"]
        w.writerow(keys)
        for r in rows:
            w.writerow([r[k] for k in keys])
    if figures:
        plot_curve(rows, out_dir / "actuation.png")
    doc = {"rows": rows,
           "settings": {"scenarios": list(scenarios), "methods": list(methods),
                        "thresholds_mm": list(thresholds_mm),
                        "profile": profile, "repetitions": repetitions, "seeds": seeds,
                        "max_interval_cycles": max_interval_cycles, "measure": "max_eig",
                        "decision": "worst segment's pose position covariance before the cycle's first pulse",
                        "options": {m: dataclasses.asdict(o) for m, o in options.items()},
                        "versions": report.versions()},
           "machine": report.machine(), "wall_time_s": wall_s,
           "figures": ["actuation.png"] if figures else []}
    report.write_json(out_dir / "actuation.json", doc)
    print(f"Adaptive actuation: {profile} profile, {repetitions} repetition(s); a cycle fires when the worst "
          f"segment's position sigma (max eigenvalue) exceeds the threshold", file=stdout)
    print(format_curve(rows), file=stdout)
    print(f"{len(jobs)} runs in {wall_s:.1f} s; results in {out_dir / 'actuation.json'}", file=stdout)
    return doc
