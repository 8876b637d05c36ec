"""``tracker eval``: the paper's Table I on the simulation, through the whole byte path.

Each Table I scenario runs ``--repetitions`` times (seeds 0, 1, ...; the same for every method) as
simulated devices -> bytes -> decoder -> pipeline, against the simulation's ground truth. The table
goes to stdout, ``DIR/results.json`` holds the rows and the settings, ``DIR/fig_*.png`` the paper's
Fig. 5/6 for the first repetition. ``--actuation 0,2,5`` runs the adaptive-actuation curve instead
(``DIR/actuation.json``, ``.csv``, ``.png``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tracker.simulation.profiles import PROFILES

NAME = "eval"
HELP = "Table I on the simulation (position/orientation RMS and SD vs the paper), results.json, figures"


def _seed(text: str) -> int:
    """A seed of the simulation (a non-negative integer): refused by argparse, before DIR is made or a
    job runs, rather than as a worker's ValueError after."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {value}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenarios", default="all", metavar="all|NAME,...",
                        help="Table I scenarios from tracker/simulation/scenarios (default all)")
    parser.add_argument("--repetitions", type=int, default=10,
                        help="runs per scenario, seeds 0.. (default 10)")
    parser.add_argument("--first-seed", type=_seed, default=0,
                        help="seed of the first repetition, >= 0 (default 0)")
    parser.add_argument("--profile", choices=sorted(PROFILES), default="paper",
                        help="sensor noise profile of the simulation (default paper; noiseless: ideal "
                             "MTx, what the method and the movement alone cost)")
    parser.add_argument("--method", default=None, metavar="NAME[,NAME...]",
                        help="fusion method(s) of tracker.pipeline (default: the pipeline's default, "
                             "and paper)")
    parser.add_argument("--schedule", default=None, metavar="NAME",
                        help="pulse schedule for every scenario (tracker.magnetic.schedules: paper, fast; "
                             "default: each scenario's own, the paper's)")
    parser.add_argument("--smooth", action="store_true", help="RTS-smoothed poses (offline)")
    parser.add_argument("--jobs", type=int, default=None, metavar="N",
                        help="parallel processes (default: the CPU count)")
    parser.add_argument("--no-figures", action="store_true", help="no PNG figures (no matplotlib needed)")
    parser.add_argument("--actuation", default=None, metavar="THRESHOLDS",
                        help="adaptive-actuation curve instead of the table: position-sigma thresholds "
                             "in mm, e.g. 0,10,20,50 (0 fires every cycle)")
    parser.add_argument("--max-silence", type=int, default=None, metavar="CYCLES",
                        help="with --actuation: fire at least every CYCLES cycles (default: no limit)")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory")


def main(args: argparse.Namespace) -> int:
    from tracker.evaluation import actuation, report

    try:
        if args.jobs is not None and args.jobs < 1:
            raise report.EvalError(f"--jobs must be at least 1, got {args.jobs}")
        library = report.scenario_table()
        scenarios = report.resolve_scenarios(args.scenarios, library)
        methods = report.resolve_methods(args.method)
        if args.actuation is not None:
            if args.smooth:
                raise report.EvalError("--smooth with --actuation: the actuation curve is causal")
            if args.schedule is not None:
                raise report.EvalError("--schedule with --actuation: the actuation curve is of the "
                                       "scenarios' own schedule")
            thresholds = actuation.parse_thresholds(args.actuation)
            if args.max_silence is not None and args.max_silence < 1:
                raise report.EvalError(f"--max-silence must be at least 1 cycle, got {args.max_silence}")
            actuation.evaluate_actuation(scenarios, methods, thresholds, args.repetitions, args.profile,
                                         args.out, n_jobs=args.jobs, figures=not args.no_figures,
                                         max_interval_cycles=args.max_silence, first_seed=args.first_seed)
        else:
            report.evaluate(scenarios, methods, args.repetitions, args.profile, args.out, n_jobs=args.jobs,
                            figures=not args.no_figures, smooth=args.smooth, first_seed=args.first_seed,
                            schedule=args.schedule)
    except report.EvalError as e:
        print(f"tracker eval: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"tracker eval: {e}", file=sys.stderr)
        return 1
    return 0
