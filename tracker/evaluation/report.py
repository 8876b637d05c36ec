"""The evaluation report: Table I (and beyond) from many simulated runs, as text, JSON and figures.

A job is one (scenario, seed, method) run of :func:`tracker.evaluation.table.run_scenario` through the
whole byte path; jobs run in parallel processes and return plain data (no series unless a figure is
wanted). Rows aggregate per Table I row (scenario x segment) and method, as the paper does over its
repetitions: the *mean over runs* of each run's RMS and of each run's SD of the error magnitude.

Seeds are paired: repetition r of every scenario uses seed ``first_seed + r`` for every method, so a
ratio between two methods compares them on the very same simulated movements and noise.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from tracker.simulation.profiles import PROFILES

REFERENCE_METHOD = "paper"  # the method every other one is compared with (Roetenberg et al. 2007)
RESULT_KEYS = ("position_rms_mm", "position_sd_mm", "orientation_rms_deg", "orientation_sd_deg",
               "magnetic_only_position_rms_mm", "position_source_frame_rms_mm", "source_orientation_rms_deg")


class EvalError(ValueError):
    """A bad request (unknown scenario or method, unavailable option): the CLI exits 2 with it."""


# ---- what exists -----------------------------------------------------------------------------------


def scenario_table() -> dict[str, dict]:
    """The scenario library by name (segment, movement, the paper's Table I values)."""
    from tracker.simulation.scenario import library

    return {row["name"]: row for row in library()}


def resolve_scenarios(spec: str, library: dict[str, dict]) -> list[str]:
    """``all`` or ``NAME,NAME...`` -> names, in the library's order for ``all``, as given otherwise."""
    if spec.strip() == "all":
        return list(library)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    if not names:
        raise EvalError(f"--scenarios {spec!r}: no scenario named; known: {', '.join(library)}")
    unknown = [n for n in names if n not in library]
    if unknown:
        raise EvalError(f"--scenarios: unknown scenario(s) {', '.join(unknown)}; "
                        f"known: all, {', '.join(library)}")
    return list(dict.fromkeys(names))


def resolve_methods(spec: str | None) -> list[str]:
    """``None`` -> the pipeline's default method plus "paper"; otherwise ``NAME[,NAME...]``."""
    from tracker.pipeline import DEFAULT_METHOD, METHODS

    if spec is None:
        names = [DEFAULT_METHOD, REFERENCE_METHOD] if DEFAULT_METHOD != REFERENCE_METHOD else [DEFAULT_METHOD]
    else:
        names = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [n for n in names if n not in METHODS]
    if unknown or not names:
        raise EvalError(f"--method: unknown method(s) {', '.join(unknown) or repr(spec)}; "
                        f"known: {', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def pipeline_options(method: str, profile: str):
    """The PipelineOptions of a job: the named method, configured for the profile's sensors."""
    from tracker.pipeline import method_options
    from tracker.replay import options_for_profile

    return options_for_profile(method_options(method), profile)


# ---- jobs --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    scenario: str
    seed: int
    method: str
    profile: str
    keep_series: bool = False
    smooth: bool = False
    schedule: str | None = None  # a tracker.magnetic.schedules name; None: the scenario's own

    @property
    def label(self) -> str:
        return f"{self.scenario} seed {self.seed} {self.method}"


def run_job(job: Job) -> dict:
    """One run, in a worker process: plain data only (floats, ints, strings; numpy series if asked)."""
    from tracker.evaluation.table import run_scenario
    from tracker.magnetic.schedules import get_schedule

    t0 = time.perf_counter()  # the job's wall time, reported; never enters the pipeline
    results = run_scenario(job.scenario, job.seed, job.profile, pipeline_options(job.method, job.profile),
                           keep_series=job.keep_series, smooth=job.smooth,
                           schedule=get_schedule(job.schedule) if job.schedule else None)
    wall_s = time.perf_counter() - t0
    return {"job": dataclasses.asdict(job), "wall_s": wall_s, "segments": [_plain_result(r) for r in results]}


def _plain_result(r) -> dict:
    d = {f.name: getattr(r, f.name) for f in dataclasses.fields(r) if f.name != "series"}
    d["series"] = dict(r.series) if r.series else {}
    return d


def worker_pool(n_workers: int) -> ProcessPoolExecutor:
    """Processes for the evaluation's runs, started by a fork server, not forked from this process:
    a fork of a process with threads (zenoh's runtime, BLAS) may copy a lock one of them held and
    deadlock the child (Python 3.12 warns; 3.14 makes the fork server Linux's default). The server
    imports the simulation and the pipeline once, and each worker is forked from it."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["tracker.evaluation.table"])
    return ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx)


def run_jobs(jobs: Sequence, worker: Callable[[Any], dict], n_jobs: int,
             progress: Progress | None = None) -> list[dict]:
    """Run ``worker(job)`` for every job, ``n_jobs`` processes at a time; results in the jobs' order."""
    out: list[dict | None] = [None] * len(jobs)
    if n_jobs <= 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            out[i] = worker(job)
            if progress:
                progress.done(job.label, out[i])
        return out  # type: ignore[return-value]
    with worker_pool(min(n_jobs, len(jobs))) as pool:
        futures = {pool.submit(worker, job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                out[i] = fut.result()
            except Exception as e:  # name the job: a traceback from a worker says nothing about which
                for f in futures:
                    f.cancel()
                raise RuntimeError(f"evaluation job {jobs[i].label} failed: {type(e).__name__}: {e}") from e
            if progress:
                progress.done(jobs[i].label, out[i])
    return out  # type: ignore[return-value]


class Progress:
    """A line per finished job on stderr, or a one-line bar when stderr is a terminal."""

    def __init__(self, total: int, stream: TextIO | None = None, bar: bool | None = None) -> None:
        self.total, self.count = total, 0
        self.stream = stream or sys.stderr
        self.bar = self.stream.isatty() if bar is None else bar
        self.t0 = time.perf_counter()

    def done(self, label: str, result: dict | None = None) -> None:
        self.count += 1
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / self.count * (self.total - self.count)
        if self.bar:
            width = 30
            filled = int(width * self.count / max(self.total, 1))
            self.stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {self.count}/{self.total} "
                              f"{elapsed:5.0f} s, ~{eta:4.0f} s left  {label[:40]:<40}")
            if self.count == self.total:
                self.stream.write("\n")
        else:
            summary = ""
            if result and result.get("segments"):
                seg = result["segments"][0]
                summary = f": {seg['position_rms_mm']:.1f} mm, {seg['orientation_rms_deg']:.2f} deg"
            self.stream.write(f"[{self.count}/{self.total} {elapsed:.0f} s] {label}{summary}\n")
        self.stream.flush()


def default_jobs() -> int:
    return os.cpu_count() or 1


# ---- aggregation -------------------------------------------------------------------------------------


def _mean(values: Iterable[float]) -> float:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else math.nan


def aggregate(results: Sequence[dict], library: dict[str, dict], profile: str) -> list[dict]:
    """Rows per (scenario, segment, method): means over the runs, the paper's values beside them."""
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for res in results:
        job = res["job"]
        for seg in res["segments"]:
            groups.setdefault((job["scenario"], seg["segment"], job["method"]), []).append(seg)
    rows = []
    for (scenario, segment_name, method), runs in groups.items():
        lib = library.get(scenario, {})
        row = {
            "segment": lib.get("segment", segment_name),
            "movement": lib.get("movement", ""),
            "scenario": scenario,
            "sensor": segment_name,
            "method": method,
            "profile": profile,
            "repetitions": len(runs),
        }
        for key in RESULT_KEYS:
            row[key] = _mean(r[key] for r in runs)
        # how much the runs differ: the SD over runs of each run's position RMS
        row["position_rms_sd_over_runs_mm"] = float(np.std([r["position_rms_mm"] for r in runs]))
        row["pulses_fired_fraction"] = _mean(r.get("pulses_fired_fraction", 1.0) for r in runs)
        row["fixes_per_run"] = _mean(r["fixes"] for r in runs)
        # what the means leave out: runs with no finite error (no pose after the warm-up, or a
        # diverged filter) and poses missing from the others, so that a failure cannot hide
        row["runs_without_result"] = sum(not math.isfinite(r["position_rms_mm"]) for r in runs)
        expected = sum(r.get("expected_poses", 0) for r in runs)
        got = sum(r["n_poses"] for r in runs)
        row["poses_missing_fraction"] = (1.0 - got / expected) if expected else 0.0
        row["paper"] = dict(lib.get("paper", {}))
        row["runs"] = [{"seed": r["seed"], "position_rms_mm": r["position_rms_mm"],
                        "orientation_rms_deg": r["orientation_rms_deg"],
                        "magnetic_only_position_rms_mm": r["magnetic_only_position_rms_mm"]} for r in runs]
        rows.append(row)
    order = {name: i for i, name in enumerate(library)}
    rows.sort(key=lambda r: (order.get(r["scenario"], len(order)), r["scenario"], r["sensor"]))
    return rows


def _by_row(rows: Sequence[dict]) -> dict[tuple[str, str], dict[str, dict]]:
    """(scenario, sensor) -> method -> row, in the rows' order."""
    out: dict[tuple[str, str], dict[str, dict]] = {}
    for r in rows:
        out.setdefault((r["scenario"], r["sensor"]), {})[r["method"]] = r
    return out


def checks(rows: Sequence[dict], default_method: str | None = None) -> list[dict]:
    """What issues 6 and 7 require of the numbers, judged per row (paper profile for the paper's limits).

    - the paper's method: position RMS at most 1.5 x the paper's, and below the magnetic-only RMS;
    - the paper's method: walking rows worse than the same segment's slow movements;
    - every other method: not worse than the paper's method on any row (position and orientation RMS);
    - the default method: position RMS at most 1/2 and orientation RMS at most 2/3 of the paper's.
    """
    out = []

    def check(name, row, value, limit, passed):
        out.append({"check": name, "scenario": row["scenario"], "method": row["method"],
                    "value": value, "limit": limit, "passed": bool(passed)})

    by_row = _by_row(rows)
    for methods in by_row.values():
        ref = methods.get(REFERENCE_METHOD)
        for name, r in methods.items():
            paper = r.get("paper") or {}
            p_pos, p_ori = paper.get("position_rms_mm"), paper.get("orientation_rms_deg")
            if name == REFERENCE_METHOD:
                if p_pos and r["profile"] == "paper":
                    check("position RMS <= 1.5 x paper", r, r["position_rms_mm"], 1.5 * p_pos,
                          r["position_rms_mm"] <= 1.5 * p_pos)
                if math.isfinite(r["magnetic_only_position_rms_mm"]):
                    check("filter better than magnetic-only", r, r["position_rms_mm"],
                          r["magnetic_only_position_rms_mm"],
                          r["position_rms_mm"] < r["magnetic_only_position_rms_mm"])
            elif ref is not None:
                check("position RMS <= paper's method", r, r["position_rms_mm"], ref["position_rms_mm"],
                      r["position_rms_mm"] <= ref["position_rms_mm"])
                check("orientation RMS <= paper's method", r, r["orientation_rms_deg"],
                      ref["orientation_rms_deg"], r["orientation_rms_deg"] <= ref["orientation_rms_deg"])
            if name == default_method and name != REFERENCE_METHOD and r["profile"] == "paper":
                if p_pos:
                    check("position RMS <= 1/2 paper", r, r["position_rms_mm"], 0.5 * p_pos,
                          r["position_rms_mm"] <= 0.5 * p_pos)
                if p_ori:
                    check("orientation RMS <= 2/3 paper", r, r["orientation_rms_deg"], 2 / 3 * p_ori,
                          r["orientation_rms_deg"] <= 2 / 3 * p_ori)
    # walking worse than the slow movements of the same segment (the paper's trend), per method
    for method in {r["method"] for r in rows}:
        by_segment: dict[str, list[dict]] = {}
        for r in rows:
            if r["method"] == method:
                by_segment.setdefault(r["segment"], []).append(r)
        for seg_rows in by_segment.values():
            walking = [r for r in seg_rows if r["movement"].lower().startswith("walk")]
            slow = [r for r in seg_rows if not r["movement"].lower().startswith("walk")]
            if walking and slow and method == REFERENCE_METHOD:
                slow_mean = _mean(r["position_rms_mm"] for r in slow)
                for w in walking:
                    check("walking worse than slow movements", w, w["position_rms_mm"], slow_mean,
                          w["position_rms_mm"] > slow_mean)
    return out


# ---- the table ---------------------------------------------------------------------------------------


def _f(x, digits=1) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _pair(a, b, digits=1) -> str:
    return f"{_f(a, digits)}/{_f(b, digits)}"


def format_table(rows: Sequence[dict], methods: Sequence[str]) -> str:
    """Table I's form: segment, movement, position RMS/SD (mm), orientation RMS/SD (deg): the paper's
    values first, then each method's (with the magnetic-only RMS, and its ratio to the paper's method
    when that ran too)."""
    show_ratio = REFERENCE_METHOD in methods and len(methods) > 1
    methods = sorted(methods, key=lambda m: m != REFERENCE_METHOD)  # the reference first (stable)
    head1 = ["", "", "Table I (paper)", ""]
    head2 = ["Segment", "Movement", "pos mm", "ori deg"]
    for m in methods:
        head1 += [m, "", ""]
        head2 += ["pos mm", "ori deg", "mag mm"]
        if show_ratio and m != REFERENCE_METHOD:
            head1 += [f"/{REFERENCE_METHOD}", ""]
            head2 += ["pos", "ori"]
    lines = []
    for (_scenario, _sensor), by_method in _by_row(rows).items():
        any_row = next(iter(by_method.values()))
        paper = any_row.get("paper") or {}
        cells = [any_row["segment"], any_row["movement"] or "-",
                 _pair(paper.get("position_rms_mm"), paper.get("position_sd_mm")),
                 _pair(paper.get("orientation_rms_deg"), paper.get("orientation_sd_deg"))]
        ref = by_method.get(REFERENCE_METHOD)
        for m in methods:
            r = by_method.get(m)
            if r is None:
                cells += ["", "", ""] + (["", ""] if show_ratio and m != REFERENCE_METHOD else [])
                continue
            cells += [_pair(r["position_rms_mm"], r["position_sd_mm"]),
                      _pair(r["orientation_rms_deg"], r["orientation_sd_deg"], 2),
                      _f(r["magnetic_only_position_rms_mm"])]
            if show_ratio and m != REFERENCE_METHOD:
                cells += [_f(r["position_rms_mm"] / ref["position_rms_mm"], 2) if ref else "-",
                          _f(r["orientation_rms_deg"] / ref["orientation_rms_deg"], 2) if ref else "-"]
        lines.append(cells)
    table = [head1, head2, *lines]
    widths = [max(len(row[i]) for row in table) for i in range(len(head2))]
    out = []
    for k, row in enumerate(table):
        out.append("  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths,
                   strict=True))).rstrip())
        if k == 1:
            out.append("-" * len(out[-1]))
    return "\n".join(out)


def format_completeness(rows: Sequence[dict]) -> str:
    """A line per row whose means leave something out (empty when none does)."""
    lines = []
    for r in rows:
        failed, missing = r.get("runs_without_result", 0), r.get("poses_missing_fraction", 0.0)
        if failed or missing > 0.001:
            lines.append(f"  INCOMPLETE {r['scenario']} {r['sensor']} {r['method']}: {failed} of "
                         f"{r['repetitions']} run(s) without a result (left out of the means), "
                         f"{100 * missing:.1f} % of the poses after the warm-up missing")
    return "\n".join(lines)


def format_checks(results: Sequence[dict]) -> str:
    failed = [c for c in results if not c["passed"]]
    lines = [f"checks: {len(results) - len(failed)}/{len(results)} passed"]
    for c in failed:
        lines.append(f"  FAILED {c['check']}: {c['scenario']} {c['method']}: {_f(c['value'], 2)} "
                     f"(limit {_f(c['limit'], 2)})")
    return "\n".join(lines)


# ---- JSON --------------------------------------------------------------------------------------------


def jsonable(x):
    """Plain JSON values: numpy to Python, tuples to lists, NaN and infinities to null."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, set)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    if isinstance(x, Path):
        return str(x)
    return str(x)


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for mod in ("tracker", "numpy", "scipy", "vqf", "matplotlib"):
        try:
            m = __import__(mod)
            out[mod] = str(getattr(m, "__version__", "?"))
        except ImportError:
            out[mod] = "absent"
    try:
        root = Path(__file__).resolve().parents[2]
        out["git_commit"] = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                                           text=True, timeout=5).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = "?"
    return out


def machine() -> dict:
    return {"platform": platform.platform(), "machine": platform.machine(),
            "processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "python_implementation": platform.python_implementation()}


def write_json(path: Path, doc: dict) -> None:
    path.write_text(json.dumps(jsonable(doc), indent=1, allow_nan=False) + "\n", encoding="utf-8")


# ---- figures -----------------------------------------------------------------------------------------


def _pyplot():
    """matplotlib's pyplot on the Agg backend, or a clear error (it is an optional dependency)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise EvalError("figures need matplotlib (pip install matplotlib), or pass --no-figures") from None
    return plt


def figure_name(scenario: str, segment: str, method: str, smooth: bool = False) -> str:
    """The PNG of one run's figure. Smoothed runs get their own name (``-smoothed``), so that a
    ``--smooth`` evaluation into the same DIR neither overwrites the causal figures nor passes for them."""
    return f"fig_{scenario}_{segment}_{method}{'-smoothed' if smooth else ''}.png"


def plot_run(series: dict, path: Path, title: str) -> None:
    """The paper's Fig. 5/6 for one run: distance (truth solid, magnetic updates *, filter dotted), the
    X/Y/Z coordinates, the position errors of the magnetic system and the filter, the orientation error."""
    plt = _pyplot()
    t, true_m, est_m = series["t_s"], np.asarray(series["true_m"]), np.asarray(series["est_m"])
    fix_t, fix_m = np.asarray(series["fix_t_s"]), np.asarray(series["fix_m"]).reshape(-1, 3)
    fig, ax = plt.subplots(4, 1, figsize=(8, 10), sharex=True, height_ratios=[1.2, 1.2, 1, 1])
    ax[0].plot(t, np.linalg.norm(true_m, axis=1) * 100, "k-", lw=1.2, label="reference (truth)")
    if len(fix_t):
        ax[0].plot(fix_t, np.linalg.norm(fix_m, axis=1) * 100, "b*", ms=6, label="magnetic updates")
    ax[0].plot(t, np.linalg.norm(est_m, axis=1) * 100, "r:", lw=1.5, label="Kalman fusion")
    ax[0].set_ylabel("distance (cm)")
    ax[0].legend(loc="best", fontsize=8)
    ax[0].set_title(title)
    for i, (axis, colour) in enumerate(zip("XYZ", "rgb", strict=True)):
        ax[1].plot(t, true_m[:, i] * 100, "-", color=colour, lw=1.0, label=f"{axis} truth")
        ax[1].plot(t, est_m[:, i] * 100, ":", color=colour, lw=1.5, label=f"{axis} filter")
    ax[1].set_ylabel("position in G (cm)")
    ax[1].legend(loc="best", fontsize=7, ncol=3)
    e_pos = np.asarray(series["e_pos_mm"])
    ax[2].plot(t, e_pos, "r-", lw=1.0, label=f"filter, RMS {np.sqrt(np.mean(e_pos**2)):.1f} mm")
    e_mag = np.asarray(series["e_mag_mm"])
    if len(e_mag):
        ax[2].plot(fix_t, e_mag, "b*", ms=5, label=f"magnetic, RMS {np.sqrt(np.mean(e_mag**2)):.1f} mm")
    ax[2].set_ylabel("position error (mm)")
    ax[2].legend(loc="best", fontsize=8)
    e_ori = np.asarray(series["e_ori_deg"])
    ax[3].plot(t, e_ori, "k-", lw=1.0, label=f"RMS {np.sqrt(np.mean(e_ori**2)):.2f} deg")
    ax[3].set_ylabel("orientation error (deg)")
    ax[3].set_xlabel("time (s)")
    ax[3].legend(loc="best", fontsize=8)
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---- the whole evaluation ----------------------------------------------------------------------------


def evaluate(scenarios: Sequence[str], methods: Sequence[str], repetitions: int, profile: str, out_dir: Path,
             n_jobs: int | None = None, figures: bool = True, smooth: bool = False, first_seed: int = 0,
             stdout: TextIO | None = None, stderr: TextIO | None = None, schedule: str | None = None) -> dict:
    """Run, aggregate, print the table, write results.json (and the figures); returns the document.
    ``schedule``: a pulse schedule of tracker.magnetic.schedules for every scenario (None: each
    scenario's own, the paper's in tracker/simulation/scenarios)."""
    from tracker.magnetic.schedules import get_schedule
    from tracker.pipeline import DEFAULT_METHOD

    stdout = stdout or sys.stdout
    if repetitions < 1:
        raise EvalError(f"--repetitions must be at least 1, got {repetitions}")
    if profile not in PROFILES:
        raise EvalError(f"--profile must be one of {', '.join(PROFILES)}, got {profile!r}")
    if schedule is not None:
        try:
            get_schedule(schedule)
        except ValueError as e:
            raise EvalError(f"--schedule: {e}") from None
    library = scenario_table()
    options = {m: pipeline_options(m, profile) for m in methods}
    if figures:
        _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = [first_seed + r for r in range(repetitions)]
    jobs = [Job(s, seed, m, profile, keep_series=figures and seed == seeds[0], smooth=smooth,
                schedule=schedule) for s in scenarios for seed in seeds for m in methods]
    n_jobs = n_jobs or default_jobs()
    t0 = time.perf_counter()
    results = run_jobs(jobs, run_job, n_jobs, Progress(len(jobs), stderr))
    wall_s = time.perf_counter() - t0
    rows = aggregate(results, library, profile)
    judged = checks(rows, DEFAULT_METHOD)
    timing = f", {schedule} schedule" if schedule else ""
    figure_files = []
    if figures:
        for res in results:
            job = res["job"]
            for seg in res["segments"]:
                if not seg["series"]:
                    continue
                name = figure_name(job["scenario"], seg["segment"], job["method"], job["smooth"])
                lib = library.get(job["scenario"], {})
                smoothed = ", RTS-smoothed" if job["smooth"] else ""
                plot_run(seg["series"], out_dir / name,
                         f"{lib.get('segment', '')} {lib.get('movement', '')} ({job['scenario']}, "
                         f"{job['method']}{smoothed}, {profile} profile{timing}, seed {job['seed']})")
                figure_files.append(name)
    doc = {
        "rows": rows,
        "checks": judged,
        "settings": {
            "scenarios": list(scenarios), "methods": list(methods), "default_method": DEFAULT_METHOD,
            "reference_method": REFERENCE_METHOD, "profile": profile, "repetitions": repetitions,
            "seeds": seeds, "smooth": smooth, "jobs": n_jobs, "schedule": schedule or "scenario",
            "warmup_s": _warmup_s(),
            "options": {m: dataclasses.asdict(o) for m, o in options.items()},
            "versions": versions(),
        },
        "machine": machine(),
        "wall_time_s": wall_s,
        "cpu_time_s": float(sum(r["wall_s"] for r in results)),
        "figures": figure_files,
    }
    write_json(out_dir / "results.json", doc)
    print(f"Table I on the simulation: {profile} profile{timing}, {repetitions} repetition(s) per row, "
          f"seeds {seeds[0]}..{seeds[-1]}; RMS/SD: means over the runs of each run's errors after its first "
          f"{_warmup_s():g} s; mag mm: magnetic-only position RMS",
          file=stdout)
    print(format_table(rows, methods), file=stdout)
    incomplete = format_completeness(rows)
    if incomplete:
        print(incomplete, file=stdout)
    print(format_checks(judged), file=stdout)
    print(f"{len(jobs)} runs in {wall_s:.1f} s with {n_jobs} process(es); "
          f"results in {out_dir / 'results.json'}", file=stdout)
    return doc


def _warmup_s() -> float:
    from tracker.evaluation.table import WARMUP_S

    return float(WARMUP_S)
