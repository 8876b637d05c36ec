"""``tracker bench [--only PART] [--json FILE]``: run the benchmarks of tracker/bench and print a table."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tracker.commands import output_file_problem

NAME = "bench"
HELP = "measure throughput (decoder, ...) and print a table; --json writes the figures"


def add_arguments(parser) -> None:
    parser.add_argument("--only", action="append", metavar="PART",
                        help="run only this part (repeatable, or comma-separated)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON to FILE")
    parser.add_argument("--quick", action="store_true", help="smaller inputs, fewer repeats")


def main(args) -> int:
    from tracker.bench import machine, parts, reference_ms

    available = parts()
    wanted = [p for item in (args.only or []) for p in item.split(",") if p] or list(available)
    unknown = [p for p in wanted if p not in available]
    if unknown:
        print(f"tracker bench: unknown part(s) {', '.join(unknown)}; available: {', '.join(available)}",
              file=sys.stderr)
        return 2
    problem = output_file_problem(Path(args.json)) if args.json else None
    if problem is not None:
        print(f"tracker bench: --json: {problem}", file=sys.stderr)
        return 2
    # the machine's speed (tracker.bench.reference_ms) before the run, before each part and after
    # it: the machines here switched between speeds 1.45x apart within seconds (2026-12-25), so a
    # part's figures are read against the reference next to them, and a run whose references differ
    # ran on a changing machine (its parts' repeats then spread too)
    results: dict[str, dict] = {"machine": {**machine(), "reference_ms_before": reference_ms()}}
    for name in wanted:
        ref = reference_ms()
        results[name] = {"reference_ms": ref, **available[name].run(quick=args.quick)}
    results["machine"]["reference_ms_after"] = reference_ms()
    rows = [(part, key, value) for part, figures in results.items() for key, value in figures.items()]
    w0 = max(len("part"), *(len(r[0]) for r in rows))
    w1 = max(len("figure"), *(len(r[1]) for r in rows))
    print(f"{'part':<{w0}}  {'figure':<{w1}}  value")
    for part, key, value in rows:
        print(f"{part:<{w0}}  {key:<{w1}}  {value}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0
