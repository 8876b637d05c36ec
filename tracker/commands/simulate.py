"""``tracker simulate``: run a scenario and write a recording (XM bytes, coil board bytes, ground truth)."""

from __future__ import annotations

import argparse
import sys

from tracker.simulation.profiles import PROFILES

NAME = "simulate"
HELP = "simulate a scenario and write an MCAP recording: Xbus Master bytes, coil board bytes, ground truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario", help="a name in tracker/simulation/scenarios (bench, arm_abduction, ...) or a TOML file"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="repetition seed (variation and noise), default 0"
    )
    parser.add_argument("--profile", choices=sorted(PROFILES), default="paper", help="MTx noise profile")
    parser.add_argument("--schedule", default=None, metavar="NAME",
                        help="fire the coils with this pulse schedule (tracker.magnetic.schedules: paper, "
                             "fast) instead of the scenario's")
    parser.add_argument("--out", help="the recording to write (.mcap)")
    parser.add_argument(
        "--list", action="store_true", help="print the scenario library (with Table I) and exit"
    )


def main(args: argparse.Namespace) -> int:
    from tracker.simulation.scenario import ScenarioError, library, load_scenario

    if args.list:
        print(f"{'name':18s} {'segment':10s} {'movement':15s} {'s':>5s}  paper pos RMS/SD mm  ori RMS/SD deg")
        for row in library():
            p = row["paper"]
            nan = float("nan")
            pos = f"{p.get('position_rms_mm', nan):.1f} / {p.get('position_sd_mm', nan):.1f}"
            ori = f"{p.get('orientation_rms_deg', nan):.1f} / {p.get('orientation_sd_deg', nan):.1f}"
            print(
                f"{row['name']:18s} {row['segment']:10s} {row['movement']:15s} {row['duration_s']:5.0f}  "
                f"{pos:>19s}  {ori:>14s}"
            )
        return 0
    if not args.scenario or not args.out:
        print("tracker simulate: --scenario and --out are required (or --list)", file=sys.stderr)
        return 2
    if args.seed < 0:
        print(f"tracker simulate: --seed must be >= 0, not {args.seed}", file=sys.stderr)
        return 2
    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as e:
        print(f"tracker simulate: {e}", file=sys.stderr)
        return 2
    if args.schedule is not None:
        from tracker.magnetic.schedules import get_schedule

        try:
            sc = get_schedule(args.schedule).applied_to(sc)
        except ValueError as e:
            print(f"tracker simulate: --schedule: {e}", file=sys.stderr)
            return 2
    from tracker.simulation.export import write_recording
    from tracker.simulation.generate import generate

    res = generate(sc, seed=args.seed, profile=args.profile, keep_internal=False)
    cmd = f"tracker simulate --scenario {args.scenario} --seed {args.seed} --profile {args.profile}"
    if args.schedule is not None:
        cmd += f" --schedule {args.schedule}"
    try:
        write_recording(res, args.out, command=cmd)
    except OSError as e:
        print(f"tracker simulate: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
    print(
        f"{args.out}: {sc.name}, seed {args.seed}, profile {args.profile}: {len(res.index)} samples "
        f"({len(res.index) / res.rate_hz:.1f} s) of {len(res.imu_names)} MTx, {len(res.pulses)} pulses",
        file=sys.stderr,
    )
    return 0
