"""``tracker eval-long``: minutes of walking without rest, the error per minute (does it stay put?)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

from tracker.commands import output_file_problem
from tracker.simulation.profiles import PROFILES

NAME = "eval-long"
HELP = "arm_walking stretched to minutes without rest: position / orientation RMS per minute"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the walk (default 10)")
    parser.add_argument("--repetitions", type=int, default=2, help="runs, seeds 0.. (default 2)")
    parser.add_argument("--method", default=None, metavar="NAME[,NAME...]",
                        help="fusion method(s) (default: the pipeline's default)")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="paper")
    parser.add_argument("--schedule", default=None, metavar="NAME",
                        help="pulse schedule (tracker.magnetic.schedules: paper, fast; default: the "
                             "walk's own, the paper's)")
    parser.add_argument("--jobs", type=int, default=None, help="parallel processes (default: the CPU count)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")


def _run(job):
    from tracker.evaluation.long_walk import run_long_walk
    from tracker.magnetic.schedules import get_schedule

    duration_s, seed, method, profile, schedule = job
    return run_long_walk(duration_s, seed, method, profile,
                         schedule=get_schedule(schedule) if schedule else None)


def main(args: argparse.Namespace) -> int:
    from tracker.evaluation.report import worker_pool
    from tracker.pipeline import DEFAULT_METHOD, METHODS

    methods = [m.strip() for m in (args.method or DEFAULT_METHOD).split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        print(f"eval-long: unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}",
              file=sys.stderr)
        return 2
    if not (args.minutes * 60.0 >= 30.0 and args.repetitions >= 1):
        print("eval-long: --minutes must be at least 0.5 and --repetitions at least 1", file=sys.stderr)
        return 2
    if args.schedule is not None:
        from tracker.magnetic.schedules import get_schedule

        try:
            get_schedule(args.schedule)
        except ValueError as e:
            print(f"eval-long: --schedule: {e}", file=sys.stderr)
            return 2
    problem = output_file_problem(args.json) if args.json is not None else None
    if problem is not None:
        print(f"eval-long: --json: {problem}", file=sys.stderr)
        return 2
    jobs = [(args.minutes * 60.0, seed, m, args.profile, args.schedule)
            for m in methods for seed in range(args.repetitions)]
    workers = max(1, min(args.jobs or os.cpu_count() or 1, len(jobs)))
    print(f"eval-long: {len(jobs)} runs of {args.minutes:g} min in {workers} processes ...", file=sys.stderr)
    with worker_pool(workers) as ex:
        runs = list(ex.map(_run, jobs))
    heads = [f"{r.method} s{r.seed}" for r in runs]
    width = max(14, *(len(h) for h in heads))
    print("minute " + "".join(h.rjust(width + 1) for h in heads) + "   (position mm / orientation deg, RMS)")
    for m in range(len(runs[0].minutes)):
        cells = [f"{r.minutes[m][0]:.1f} / {r.minutes[m][1]:.2f}" for r in runs]
        print(f"{m + 1:>6} " + "".join(c.rjust(width + 1) for c in cells))
    for r in runs:
        print(f"{r.method} seed {r.seed}: periodic Xi applied {r.periodic_xi_applied}, skipped "
              f"{r.periodic_xi_skipped}; the source VQF's earth-field reference {r.source_reference[0]:.3f}, "
              f"dip {r.source_reference[1]:.1f} deg")
    if args.json is not None:
        args.json.write_text(json.dumps([asdict(r) for r in runs], indent=1) + "\n", encoding="utf-8")
    return 0
