"""``tracker eval-disturbance``: the gated and the ungated filter near steel balls of several sizes.

Issue 7's check (the gated filter within 2x of the clean case, the ungated one not) over the strength
of the disturbance instead of at the one ball of the library's ``arm_abduction_metal``
(tracker.evaluation.disturbance).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

from tracker.commands import output_file_problem
from tracker.simulation.profiles import PROFILES

NAME = "eval-disturbance"
HELP = "gated vs ungated filter near steel balls of several radii, against the clean abduction"

DEFAULT_RADII_CM = (3.5, 4.0, 4.25, 4.5, 5.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--radii", default=",".join(f"{r:g}" for r in DEFAULT_RADII_CM), metavar="CM[,CM...]",
                        help="ball radii in cm (default %(default)s; the library's ball: 4)")
    parser.add_argument("--repetitions", type=int, default=10, help="runs per cell, seeds 0.. (default 10)")
    parser.add_argument("--method", default=None, help="fusion method (default: the pipeline's default)")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="paper")
    parser.add_argument("--jobs", type=int, default=None, help="parallel processes (default: the CPU count)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")


class _Job(NamedTuple):
    radius_m: float | None  # None: the clean abduction
    seed: int
    variant: str
    method: str
    profile: str

    @property
    def label(self) -> str:
        where = "clean" if self.radius_m is None else f"{self.radius_m * 100:g} cm {self.variant}"
        return f"{where} seed {self.seed}"


def _run(job: _Job) -> dict:
    from tracker.evaluation.disturbance import run_one
    from tracker.pipeline import method_options
    from tracker.replay import options_for_profile

    options = options_for_profile(method_options(job.method), job.profile)
    return {"position_rms_mm": run_one(job.radius_m, job.seed, job.variant, job.profile, options)}


def _radii_m(text: str) -> list[float]:
    try:
        radii = [float(x) / 100.0 for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--radii: not a list of numbers: {text!r}") from None
    if not radii or not all(0.0 < r < 0.5 for r in radii):
        raise ValueError(f"--radii: each radius must lie between 0 and 50 cm, got {text!r}")
    return radii


def main(args: argparse.Namespace) -> int:
    from tracker.evaluation.disturbance import VARIANTS, format_rows, rows_from_runs
    from tracker.evaluation.report import Progress, default_jobs, run_jobs
    from tracker.pipeline import DEFAULT_METHOD, METHODS

    method = args.method or DEFAULT_METHOD
    if method not in METHODS:
        print(f"eval-disturbance: unknown method {method!r}; choose from {', '.join(METHODS)}",
              file=sys.stderr)
        return 2
    try:
        radii = _radii_m(args.radii)
    except ValueError as e:
        print(f"eval-disturbance: {e}", file=sys.stderr)
        return 2
    if args.repetitions < 1:
        print("eval-disturbance: --repetitions must be at least 1", file=sys.stderr)
        return 2
    problem = output_file_problem(args.json) if args.json is not None else None
    if problem is not None:
        print(f"eval-disturbance: --json: {problem}", file=sys.stderr)
        return 2
    seeds = list(range(args.repetitions))
    jobs = [_Job(None, s, "gated", method, args.profile) for s in seeds]
    jobs += [_Job(r, s, v, method, args.profile) for r in radii for s in seeds for v in VARIANTS]
    workers = max(1, min(args.jobs or default_jobs(), len(jobs)))
    print(f"eval-disturbance: {len(jobs)} runs in {workers} processes ...", file=sys.stderr)
    values = [d["position_rms_mm"] for d in run_jobs(jobs, _run, workers, Progress(len(jobs)))]
    clean = {j.seed: v for j, v in zip(jobs, values, strict=True) if j.radius_m is None}
    runs = {(j.radius_m, j.seed, j.variant): v for j, v in zip(jobs, values, strict=True)
            if j.radius_m is not None}
    rows = rows_from_runs(radii, seeds, clean, runs)
    print(format_rows(rows, method, len(seeds)))
    if args.json is not None:
        doc = {"method": method, "profile": args.profile, "seeds": seeds,
               "rows": [asdict(r) | {"gated_x_clean": r.gated_x_clean, "ungated_x_clean": r.ungated_x_clean,
                                     "criterion_met": r.criterion_met} for r in rows]}
        args.json.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return 0
