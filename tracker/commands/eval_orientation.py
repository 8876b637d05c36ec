"""``tracker eval-orientation``: the orientation estimator on the BROAD trials, next to plain VQF."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tracker.commands import output_file_problem

NAME = "eval-orientation"
HELP = "RMSE of the per-IMU orientation estimator on the BROAD trials, next to plain VQF (deg)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from tracker.evaluation.broad import DEFAULT_BROAD_DIR

    parser.add_argument("--data", type=Path, default=DEFAULT_BROAD_DIR, help="BROAD folder (holds data_mat/)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results to this JSON file")
    parser.add_argument(
        "--gate-paper-schedule",
        action="store_true",
        help="ignore the magnetometer as if the paper's coils fired (3 x 60 ms per 600 ms, plus the "
        "hold-off): what the gating costs; the 0.1 deg check then does not apply",
    )
    parser.add_argument(
        "--tracker-settings",
        action="store_true",
        help="the tracker's settings under the coils (tracker.orientation.UNDER_COILS: static_field, "
        "tau_mag_s 4.5 s) instead of VQF's published ones; the 0.1 deg check then does not apply",
    )


def main(args: argparse.Namespace) -> int:
    from tracker.evaluation.broad import TOLERANCE_DEG, evaluate
    from tracker.orientation import UNDER_COILS

    if args.json is not None:
        # told before the trials run (a minute or more), not by a traceback after them; status 2 as
        # for a bad --data (1 here means "outside the tolerance")
        problem = output_file_problem(args.json)
        if problem is not None:
            print(f"eval-orientation: --json: {problem}", file=sys.stderr)
            return 2
    options = UNDER_COILS if args.tracker_settings else None
    checked = not (args.gate_paper_schedule or args.tracker_settings)
    try:
        results = evaluate(args.data, options, gate_paper_schedule=args.gate_paper_schedule)
    except (FileNotFoundError, ValueError) as exc:
        print(f"eval-orientation: {exc}", file=sys.stderr)
        return 2
    cols = f"{'total':>7} {'heading':>8} {'incl':>6}"
    head = f"{'trial (RMSE, deg)':<40} ours {cols} | vqf {cols}"
    print(head)
    print("-" * len(head))
    for r in results:
        o, v = r.ours, r.vqf
        print(
            f"{r.trial:<40}      {o.total_deg:>7.3f} {o.heading_deg:>8.3f} {o.inclination_deg:>6.3f} | "
            f"    {v.total_deg:>7.3f} {v.heading_deg:>8.3f} {v.inclination_deg:>6.3f}"
        )
    n = len(results)
    mean_ours = sum(r.ours.total_deg for r in results) / n
    mean_vqf = sum(r.vqf.total_deg for r in results) / n
    worst = max(r.max_difference_deg for r in results)
    ok = worst <= TOLERANCE_DEG or not checked
    print(f"mean total RMSE: ours {mean_ours:.3f} deg, vqf {mean_vqf:.3f} deg over {n} trials (deg)")
    if not checked:
        what = " and ".join(w for w, on in (("gated as under the coils", args.gate_paper_schedule),
                                           ("the tracker's settings", args.tracker_settings)) if on)
        verdict = f"{what}: the {TOLERANCE_DEG} deg check does not apply"
    else:
        verdict = f"{'within' if ok else 'OUTSIDE'} {TOLERANCE_DEG} deg"
    print(f"largest difference ours - vqf: {worst:.2e} deg ({verdict})")
    if args.json is not None:
        payload = {
            "metric": "BROAD RMSE over movement samples, deg (total, heading, inclination)",
            "tolerance_deg": TOLERANCE_DEG,
            "gate_paper_schedule": args.gate_paper_schedule,
            "tracker_settings": args.tracker_settings,
            "trials": [r.as_dict() for r in results],
            "mean_total_deg": {"ours": mean_ours, "vqf": mean_vqf},
            "within_tolerance": ok,
        }
        try:
            args.json.write_text(json.dumps(payload, indent=2) + "\n")
        except OSError as exc:  # e.g. no permission: checked above only for what can be checked early
            print(f"eval-orientation: cannot write --json {args.json}: {exc.strerror or exc}",
                  file=sys.stderr)
            return 2
    return 0 if ok else 1
