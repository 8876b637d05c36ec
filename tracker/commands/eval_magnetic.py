"""``tracker eval-magnetic``: single-fix error of the magnetic system against distance, beside the bound.

For each distance (10-80 cm) a static sensor at random directions and orientations: magnetometer and
gyroscope samples of one pulse cycle (tracker.magnetic.synthetic: the coil currents of
PulseSchedule, exact loop fields, the magnetometer's 10 Hz lag, Gaussian noise of the profile,
clipping at 75 uT), demodulated and solved as the pipeline does. Beside it the Cramer-Rao bound of
one fix: the demodulator's per-pulse covariance carried through the measurement Jacobian at the true
pose (the solver's cov6 there), and the bias of a dipole-model solution of noiseless loop fields.

Profiles: ``paper`` (magnetometer noise per sample of tracker.simulation.profiles.PAPER: calibrated
so the paper's closed-form fix shows about 7.2 mm at 38-50 cm) and ``datasheet`` (50 nT per sample).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.samples import rise_mean_factor
from tracker.coil_model import CoilSet
from tracker.magnetic.demodulation import demodulate_cycle
from tracker.magnetic.options import MagneticOptions
from tracker.magnetic.solver import Prediction, solve_fields, solve_matrix
from tracker.magnetic.synthetic import static_sensor_recording

NAME = "eval-magnetic"
HELP = "error of single magnetic fixes vs distance (10-80 cm) beside the Cramer-Rao bound: CSV, JSON, PNG"

DISTANCES_CM = (10, 15, 20, 25, 30, 38, 44, 50, 60, 70, 80)
DATASHEET_NOISE_T = 50e-9


def _paper_noise_T() -> float:
    try:
        from tracker.simulation.profiles import PAPER_MAG_NOISE_T

        return float(PAPER_MAG_NOISE_T)
    except ImportError:  # the simulation package absent: its documented figure
        return 6.0e-9


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="directory for the table and plot")
    parser.add_argument("--profile", choices=("paper", "datasheet"), default="paper")
    parser.add_argument("--poses", type=int, default=40, help="random poses per distance (default 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--distances", type=float, nargs="+", default=list(DISTANCES_CM), metavar="CM",
                        help="distances in cm (default 10 15 20 25 30 38 44 50 60 70 80)")
    parser.add_argument("--no-plot", action="store_true", help="skip the PNG (no matplotlib needed)")
    parser.add_argument("--scenario", default=None, metavar="NAME",
                        help="also run magnetic-only fixes along a simulated scenario (e.g. arm_abduction)")


def _strict_json(doc: object) -> str:
    """JSON text without bare NaN/Infinity (not JSON; strict parsers refuse them): null instead, as
    results.json and the recordings write an absent number (e.g. no distance asked within 38-50 cm)."""

    def clean(x: object) -> object:
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, (float, np.floating)):
            return float(x) if math.isfinite(x) else None
        if isinstance(x, np.integer):
            return int(x)
        return x

    return json.dumps(clean(doc), indent=2, allow_nan=False) + "\n"


def _rms(values) -> float:
    v = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean(v**2))) if v.size else float("nan")


def evaluate(profile: str = "paper", poses: int = 40, seed: int = 0,
             distances_cm=DISTANCES_CM) -> dict:
    """The table as a dict of rows (one per distance) plus a summary; deterministic for a seed."""
    noise_T = _paper_noise_T() if profile == "paper" else DATASHEET_NOISE_T
    coils = CoilSet(model="loop")
    opts = MagneticOptions(mag_noise_T=noise_T)
    dipole_opts = MagneticOptions(coil_model="dipole")
    rows = []
    pooled = {"err_q": [], "err_a": [], "err_cf": []}
    for i_r, r_cm in enumerate(distances_cm):
        rng = np.random.default_rng([seed, i_r])
        e_q, e_a, e_cf, crb_q, crb_a, bias_q, bias_a = [], [], [], [], [], [], []
        flagged = 0
        for _ in range(poses):
            u = rng.normal(size=3)
            q = u / np.linalg.norm(u) * r_cm / 100.0
            rot = Rotation.random(random_state=rng)
            rec = static_sensor_recording(q, rot, coils, n_cycles=1, mag_noise_T=noise_T, rng=rng)
            fields = demodulate_cycle(rec.index, rec.gyr_radps, rec.mag_norm, rec.events, opts)
            pred = Prediction(q, cov_m2=np.eye(3) * 0.02**2)
            fix = solve_fields(fields, coils, opts, pred)
            m_true = rot.inv().as_matrix() @ coils.field_matrix_T(q)
            if not fix.ok or fix.coils_used != (0, 1, 2):
                flagged += 1
                continue
            cov_cols = np.stack([fields[k].cov_T2 for k in range(3)])
            bound = solve_matrix(m_true, cov_cols, coils, opts, prediction=pred).cov6
            e_q.append(np.linalg.norm(fix.q_source_m - q))
            e_a.append(np.linalg.norm((fix.R_source_sensor * rot.inv()).as_rotvec()))
            e_cf.append(np.linalg.norm(fix.extra["q_closed_form"] - q))
            crb_q.append(np.trace(bound[:3, :3]))
            crb_a.append(np.trace(bound[3:, 3:]))
            dip = solve_matrix(m_true, None, coils, dipole_opts, prediction=pred)
            bias_q.append(np.linalg.norm(dip.q_source_m - q))
            bias_a.append(np.linalg.norm((dip.R_source_sensor * rot.inv()).as_rotvec()))
        if 38 <= r_cm <= 50:
            pooled["err_q"] += e_q
            pooled["err_a"] += e_a
            pooled["err_cf"] += e_cf
        pos_rms, pos_crb = _rms(e_q), float(np.sqrt(np.mean(crb_q))) if crb_q else float("nan")
        ori_rms, ori_crb = _rms(e_a), float(np.sqrt(np.mean(crb_a))) if crb_a else float("nan")
        rows.append({
            "distance_cm": r_cm,
            "fixes": len(e_q),
            "flagged": flagged,
            "position_rms_mm": pos_rms * 1e3,
            "position_crb_mm": pos_crb * 1e3,
            "position_ratio": pos_rms / pos_crb if crb_q else float("nan"),
            "orientation_rms_deg": float(np.degrees(ori_rms)),
            "orientation_crb_deg": float(np.degrees(ori_crb)),
            "orientation_ratio": ori_rms / ori_crb if crb_a else float("nan"),
            "closed_form_position_rms_mm": _rms(e_cf) * 1e3,
            "dipole_bias_position_rms_mm": _rms(bias_q) * 1e3,
            "dipole_bias_orientation_rms_deg": float(np.degrees(_rms(bias_a))),
        })
    return {
        "profile": profile,
        "mag_noise_T_per_sample": noise_T,
        "poses_per_distance": poses,
        "seed": seed,
        "method": "static sensor, one pulse cycle per fix, lag-aware demodulation, loop-model LSQ fix; "
        "CRB from the demodulated pulse covariance; dipole bias = dipole-model fix of noiseless loop fields",
        "rows": rows,
        "paper_range_38_50cm": {
            "position_rms_mm": _rms(pooled["err_q"]) * 1e3,
            "closed_form_position_rms_mm": _rms(pooled["err_cf"]) * 1e3,
            "orientation_rms_deg": float(np.degrees(_rms(pooled["err_a"]))),
            "paper_magnetic_only_mm": 7.2,
        },
    }


def evaluate_scenario(name: str, profile: str = "paper", seed: int = 0) -> dict:
    """Magnetic-only fixes along a simulated scenario (tracker.simulation), every cycle, against the
    truth at the cycle's reference sample. The hemisphere comes from a good prediction (truth + 2 cm,
    sigma 3 cm), as the fusion filter would give it. Motion within a cycle is not compensated here
    (reference/magnetic.md sec. 3): it is reported beside the error."""
    from tracker.magnetic.demodulation import PulseDemodulator
    from tracker.simulation.generate import generate

    res = generate(name, seed=seed, profile=profile)
    mag = res.profile.mag
    opts = MagneticOptions(
        mag_noise_T=max(mag.noise_rms, 1e-9),
        earth_field_T=res.scenario.earth.strength_T,
        mag_lag_tau_s=1.0 / (2 * np.pi * mag.bandwidth_hz) if mag.bandwidth_hz else 0.0,
    )
    sc = res.scenario
    coils = CoilSet(sc.coils.turns, sc.coils.radius_m, model="loop")  # nominal: what the tracker knows
    out = {"scenario": name, "profile": profile, "seed": seed, "sensors": {}}
    for sname in res.sensor_names:
        row = res.imu_names.index(sname)
        demod = PulseDemodulator(opts)
        demod.arm(res.schedule)
        # the board reports each pulse's mean current over its on-time (COIL_PROTOCOL.md, PULSE_ENDED;
        # tracker.simulation.export.coil_frames), the simulation's events carry the plateau set-point
        pulses = sorted((replace(e, current_a=e.current_a * rise_mean_factor(e.duration_s, sc.rise_tau_s))
                         for e in res.pulses), key=lambda e: e.end_index)
        fields = []
        # The demodulator turns the earth field with the gyroscope, so it wants the bias removed (the
        # pipeline hands it VQF's bias-corrected rate). Here: the mean rate over the scenario's first
        # second, when every scenario of the library stands still.
        gyr = res.gyr_radps[:, row] - res.gyr_radps[: int(res.rate_hz), row].mean(axis=0)
        for k, idx in enumerate(res.index):
            fields += demod.add_sample(idx, gyr[k], res.mag_norm[k, row])
            while pulses and pulses[0].end_index <= idx:
                fields += demod.add_pulse(pulses.pop(0))
        fields += demod.flush()
        q_src = res.relative_position_source_m(sname)
        r_rel = res.truth["source"].rotation.inv() * res.truth[sname].rotation
        speed = np.linalg.norm(np.gradient(q_src, axis=0) * res.rate_hz, axis=1)
        e_q, e_cf, e_a, still, flagged = [], [], [], [], 0
        for c in sorted({f.cycle for f in fields}):
            fc = [f for f in fields if f.cycle == c]
            mid = int(np.flatnonzero(res.index == fc[len(fc) // 2].index)[0])
            pred = Prediction(q_src[mid] + 0.02, cov_m2=np.eye(3) * 0.03**2)
            fix = solve_fields(fc, coils, opts, pred)
            if not fix.ok:
                flagged += 1
                continue
            pos = int(np.flatnonzero(res.index == fix.index)[0])
            e_q.append(np.linalg.norm(fix.q_source_m - q_src[pos]))
            e_cf.append(np.linalg.norm(fix.extra["q_closed_form"] - q_src[pos]))
            e_a.append(np.linalg.norm((fix.R_source_sensor * r_rel[pos].inv()).as_rotvec()))
            lo, hi = max(pos - 40, 0), pos + 40
            still.append(bool(speed[lo:hi].max() < 0.01))
        still_arr = np.array(still, dtype=bool)
        d = np.linalg.norm(q_src, axis=1)
        out["sensors"][sname] = {
            "fixes": len(e_q),
            "flagged": flagged,
            "distance_cm": [float(d.min() * 100), float(d.max() * 100)],
            "position_rms_mm": _rms(e_q) * 1e3,
            "position_median_mm": float(np.median(e_q) * 1e3) if e_q else float("nan"),
            "closed_form_position_rms_mm": _rms(e_cf) * 1e3,
            "orientation_rms_deg": float(np.degrees(_rms(e_a))),
            "still_cycles": int(still_arr.sum()),
            "position_rms_still_mm": _rms(np.array(e_q)[still_arr]) * 1e3 if e_q else float("nan"),
            "position_rms_moving_mm": _rms(np.array(e_q)[~still_arr]) * 1e3 if e_q else float("nan"),
            "relative_speed_p90_mps": float(np.percentile(speed, 90)),
        }
    return out


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    r = [row["distance_cm"] for row in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    ax1.semilogy(r, [row["position_rms_mm"] for row in rows], "o-", label="position RMS (LSQ fix)")
    ax1.semilogy(r, [row["position_crb_mm"] for row in rows], "k--", label="Cramer-Rao bound")
    ax1.semilogy(r, [row["closed_form_position_rms_mm"] for row in rows], "s:", label="closed form (dipole)")
    ax1.semilogy(r, [row["dipole_bias_position_rms_mm"] for row in rows], "^-.", label="dipole-model bias")
    ax1.axhline(7.2, color="grey", lw=0.8)
    ax1.text(r[0], 7.6, "paper, magnetic only: 7.2 mm", color="grey", fontsize=8)
    ax1.set_xlabel("distance (cm)")
    ax1.set_ylabel("position error (mm)")
    ax1.legend(fontsize=8)
    ax1.grid(True, which="both", alpha=0.3)
    ax2.semilogy(r, [row["orientation_rms_deg"] for row in rows], "o-", label="orientation RMS")
    ax2.semilogy(r, [row["orientation_crb_deg"] for row in rows], "k--", label="Cramer-Rao bound")
    bias_deg = [row["dipole_bias_orientation_rms_deg"] for row in rows]
    ax2.semilogy(r, bias_deg, "^-.", label="dipole-model bias")
    ax2.set_xlabel("distance (cm)")
    ax2.set_ylabel("orientation error (deg)")
    ax2.legend(fontsize=8)
    ax2.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"single magnetic fixes, static sensor, profile {result['profile']} "
                 f"({result['mag_noise_T_per_sample'] * 1e9:.1f} nT per sample)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    # Every check before the work (the table takes minutes at the defaults): a bad request is told at
    # once, on stderr, and leaves no directory behind.
    if args.poses < 2:
        print("eval-magnetic: --poses must be at least 2", file=sys.stderr)
        return 2
    if any(not (1.0 <= d <= 500.0) for d in args.distances):
        print(f"eval-magnetic: --distances {args.distances}: each must be within 1-500 cm", file=sys.stderr)
        return 2
    if args.scenario:
        from tracker.simulation.scenario import ScenarioError, load_scenario

        try:
            load_scenario(args.scenario)
        except ScenarioError as e:
            print(f"eval-magnetic: --scenario: {e}", file=sys.stderr)
            return 2
    out: Path = args.out
    if out.exists() and not out.is_dir():
        print(f"eval-magnetic: --out {out} exists and is not a directory", file=sys.stderr)
        return 1
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"eval-magnetic: --out {out}: cannot create the directory: {e.strerror or e}", file=sys.stderr)
        return 1
    result = evaluate(args.profile, args.poses, args.seed, tuple(args.distances))
    stem = f"magnetic_{args.profile}"
    (out / f"{stem}.json").write_text(_strict_json(result))
    with open(out / f"{stem}.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(result["rows"][0]))
        writer.writeheader()
        writer.writerows(result["rows"])
    if not args.no_plot:
        _plot(result, out / f"{stem}.png")
    print(f"{'r cm':>5} {'fixes':>5} {'pos mm':>8} {'CRB mm':>8} {'ratio':>6} {'ori deg':>8} {'CRB deg':>8} "
          f"{'dipole bias mm':>14}")
    for row in result["rows"]:
        print(f"{row['distance_cm']:5.0f} {row['fixes']:5d} {row['position_rms_mm']:8.3f} "
              f"{row['position_crb_mm']:8.3f} {row['position_ratio']:6.2f} {row['orientation_rms_deg']:8.3f} "
              f"{row['orientation_crb_deg']:8.3f} {row['dipole_bias_position_rms_mm']:14.2f}")
    p = result["paper_range_38_50cm"]
    print(f"38-50 cm: position RMS {p['position_rms_mm']:.2f} mm (closed form "
          f"{p['closed_form_position_rms_mm']:.2f} mm; paper 7.2 mm), orientation "
          f"{p['orientation_rms_deg']:.2f} deg; written to {out}/{stem}.*")
    if args.scenario:
        scen = evaluate_scenario(args.scenario, args.profile, args.seed)
        (out / f"{stem}_{args.scenario}.json").write_text(_strict_json(scen))
        for sname, r in scen["sensors"].items():
            print(f"{args.scenario} / {sname}: {r['fixes']} fixes ({r['flagged']} flagged), "
                  f"{r['distance_cm'][0]:.0f}-{r['distance_cm'][1]:.0f} cm: position RMS "
                  f"{r['position_rms_mm']:.1f} mm (median {r['position_median_mm']:.1f}; still cycles "
                  f"{r['position_rms_still_mm']:.1f} mm, moving {r['position_rms_moving_mm']:.1f} mm), "
                  f"orientation RMS {r['orientation_rms_deg']:.1f} deg")
    return 0
