"""The 6-DOF solution of one pulse cycle: field matrix -> position and orientation relative to the source.

The sensor measures column k of M = R^T S(q): the field of coil k at the sensor position q (source
frame), seen in the sensor frame (R = R_source_sensor maps sensor-frame vectors into the source frame).

1. Closed form on the dipole model (reference/magnetic.md sec. 2, equivalent to Raab 1981): remove
   the coils' currents, gains and axes, M' = M C^-1 with C = axes diag(gain) diag(I), so that
   M' = R^T D(q), D = c (3 u u^T - I), c = mu0 m0 / (4 pi r^3), m0 = N pi a^2. Then M'^T M' = D^2 =
   c^2 (3 u u^T + I) does not depend on R: trace = 6 c^2 gives r, the eigenvector of the largest
   eigenvalue (4 c^2) gives +-u, and R^T = M' D^-1 with D^-1 = ((3/2) u u^T - I) / c, projected onto
   SO(3) by SVD with det forced to +1.
2. Weighted least squares (scipy.optimize.leastsq, MINPACK's Levenberg-Marquardt) on all measured values
   with the chosen coil model (exact loops by default) and the calibrated gains and axes, started from
   the closed form. Parameters: q and a rotation vector delta with R = Exp(delta) R0 (a source-frame,
   "left" perturbation). Residuals are whitened by each pulse's covariance.
3. Covariance (cov6, over the errors of the estimate, q_est - q_true in m and the source-frame
   rotation vector e with R_est = Exp(e) R_true in rad: the filter's q_eps and Psi_eps) = (J^T J)^-1
   of the whitened Jacobian at the solution: the Cramer-Rao bound of the fix, with its
   position-orientation correlation (whose sign depends on that convention: checked by Monte Carlo).

Hemisphere: M(q) = M(-q), so the sign of q comes from a prediction (the filter's) when it is
confident, else from the configured hemisphere vector. With two coils (one failed) the field also
cannot tell q from its mirror image in the plane of the two coil axes (both fit exactly): four
candidates, resolved the same way, flagged ambiguous when no confident prediction decides.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntFlag
from typing import NamedTuple

import numpy as np
from scipy.optimize import leastsq
from scipy.spatial.transform import Rotation

from tracker.coil_model import MU0_T_M_PER_A, CoilSet
from tracker.magnetic.options import MagneticOptions
from tracker.so3 import exp_so3, quat_from_matrix, rotation_from_matrix


class MagneticFlags(IntFlag):
    NONE = 0
    HEMISPHERE_FLIPPED = 1  # a prediction was given but too unsure to decide; the fix disagrees with it
    SATURATED = 2  # a pulse of the cycle was saturated and left out
    COIL_MISSING = 4  # a coil's pulse missing, failed or unusable: solved from the other two
    NOT_CONVERGED = 8  # the refinement did not converge, or its residual is implausible
    NO_SOLUTION = 16  # fewer than two usable coils: no fix (q and cov are NaN)
    HEMISPHERE_AMBIGUOUS = 32  # no confident prediction and the configured hemisphere cannot fully decide
    OUTSIDE_HEMISPHERE = 64  # a confident prediction put the fix on the far side of the hemisphere vector


UNUSABLE = MagneticFlags.NO_SOLUTION | MagneticFlags.NOT_CONVERGED


@dataclass(frozen=True)
class Prediction:
    """The filter's predicted relative pose, to resolve the hemisphere (and the two-coil mirror)."""

    q_source_m: np.ndarray
    cov_m2: np.ndarray | None = None  # (3, 3) position covariance; None = options.prediction_sigma_m
    R_source_sensor: Rotation | None = None
    rot_sigma_rad: float = 0.2


@dataclass(frozen=True)
class MagneticFix:
    index: int  # sample index the fix refers to (the middle of the pulses used)
    q_source_m: np.ndarray  # (3,) sensor position in the source frame
    R_source_sensor: Rotation  # sensor-to-source rotation
    cov6: np.ndarray  # (6, 6) over (q m, source-frame rotation vector rad)
    residual_nis: float  # sum of squared whitened residuals (chi-square, 3 dof with 3 coils)
    flags: MagneticFlags = MagneticFlags.NONE
    coils_used: tuple[int, ...] = ()
    time_s: float = float("nan")
    n_iterations: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not (self.flags & UNUSABLE)


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]x with [v]x w = v x w, vectorised over leading dimensions (filled in place: np.stack of
    single components cost ~30 us per call in the solver's Jacobian)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def _left_jacobian(delta: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian: Exp(delta + e) = Exp(J_l e) Exp(delta) to first order in e.

    J_l = I + a [d]x + b [d]x^2, a = (1 - cos t) / t^2, b = (t - sin t) / t^3, t = |d|, on Python
    floats (called once per Jacobian of the refinement); Taylor series below t = 1e-4, where the
    closed forms lose digits to cancellation (a = 1/2 - t^2/24, b = 1/6 - t^2/120, error < 1e-17).
    """
    x, y, z = float(delta[0]), float(delta[1]), float(delta[2])
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:
        a = 0.5 - t2 / 24.0
        b = 1.0 / 6.0 - t2 / 120.0
    else:
        t = math.sqrt(t2)
        a = (1.0 - math.cos(t)) / t2
        b = (t - math.sin(t)) / (t2 * t)
    # [d]x^2 = d d^T - t^2 I
    return np.array(
        [
            [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
            [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
            [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
        ]
    )


def _rotation_angle_rad(r: np.ndarray) -> float:
    """The angle of the rotation matrix r, from its quaternion (2 atan2(|v|, |w|): accurate near 0,
    where arccos of the trace is not); what |Rotation.from_matrix(r).as_rotvec()| gives."""
    w, x, y, z = quat_from_matrix(r).tolist()
    return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))


def _kabsch(measured: np.ndarray, model: np.ndarray) -> np.ndarray:
    """The rotation X (det +1) minimising sum |X model_i - measured_i|^2 over columns i."""
    u, _, vt = np.linalg.svd(measured @ model.T)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def closed_form_candidates(
    m_sensor_T: np.ndarray, coils: CoilSet, currents_a: np.ndarray, available: Sequence[int]
) -> tuple[list[tuple[np.ndarray, Rotation]], np.ndarray]:
    """Dipole closed-form solutions (q_source_m, R_source_sensor) of the measured columns ``available``.

    Three coils: the two signs +-q (same R). Two coils: four, +-q and their mirror images in the plane
    of the two coils' axes. Returns the candidates and the line-of-sight unit vector u (the sign
    ambiguity's axis). Raises ValueError when the columns do not give a positive field strength.
    """
    candidates, u = _closed_form_matrices(m_sensor_T, coils, currents_a, available)
    return [(q, Rotation.from_matrix(r)) for q, r in candidates], u


def _closed_form_matrices(
    m_sensor_T: np.ndarray, coils: CoilSet, currents_a: np.ndarray, available: Sequence[int]
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """closed_form_candidates with R_source_sensor as a 3x3 matrix: the solver refines from the
    matrix, and a scipy Rotation per candidate cost more than the rest of the closed form."""
    k_av = list(available)
    c_mat = coils.axes * (coils.gain * np.asarray(currents_a, dtype=float))  # column k = coil k's moment/m0
    m0 = coils.turns * np.pi * coils.radius_m**2
    c_k = c_mat[:, k_av]
    m_k = m_sensor_T[:, k_av]
    # QR: C_K = Q T, so M_K T^-1 = R^T D Q; Gram = Q^T D^2 Q = c^2 (I + 3 v v^T), v = Q^T u
    q_mat, t_mat = np.linalg.qr(c_k)
    mp = m_k @ np.linalg.inv(t_mat)
    gram = mp.T @ mp
    evals, evecs = np.linalg.eigh(gram)
    if len(k_av) == 3:
        c2 = np.trace(gram) / 6.0
        u_list = [q_mat @ evecs[:, -1]]
    elif len(k_av) == 2:
        c2 = evals[0]
        v2 = (evals[1] / c2 - 1.0) / 3.0 if c2 > 0 else np.nan
        v2 = float(np.clip(v2, 0.0, 1.0))
        v = evecs[:, 1] * np.sqrt(v2)
        n_perp = np.cross(q_mat[:, 0], q_mat[:, 1])
        w = np.sqrt(1.0 - v2)
        u_list = [q_mat @ v + w * n_perp, q_mat @ v - w * n_perp]
    else:
        raise ValueError(f"closed form needs 2 or 3 coils, got {k_av}")
    if not np.isfinite(c2) or c2 <= 0:
        raise ValueError(f"closed form: no positive field strength in columns {k_av}")
    c = np.sqrt(c2)
    r_m = (MU0_T_M_PER_A * m0 / (4 * np.pi * c)) ** (1.0 / 3.0)
    out = []
    for u in u_list:
        u = u / np.linalg.norm(u)
        d_unit = 3.0 * np.outer(u, u) - np.eye(3)  # D / c
        model = d_unit @ q_mat  # columns: D Q / c
        r_mat = _kabsch(mp / c, model).T  # R (Kabsch gives R^T)
        out.append((r_m * u, r_mat))
        out.append((-r_m * u, r_mat))
    return out, u_list[0] / np.linalg.norm(u_list[0])


# MINPACK tolerances of the refinement (see _Refinement.solve for what they mean physically)
XTOL = 1e-9
FTOL = 1e-10
GTOL = 1e-10


class _Run(NamedTuple):
    """One refinement's result: x = (q, delta), cost = chi^2 / 2, converged, function evaluations."""

    x: np.ndarray
    cost: float
    converged: bool
    nfev: int


class _Refinement:
    """The weighted least-squares problem of one fix: residual and Jacobian over x = (q, delta),
    R = Exp(delta) R0, with everything that does not change between iterations computed once.

    Whitening: one block-diagonal matrix for the used coils, so a residual or Jacobian is a single
    product. The field at q and its gradient are kept from the last residual: MINPACK asks for the
    Jacobian at the point it just evaluated, and the loop model is most of the cost.
    """

    def __init__(self, coils: CoilSet, currents: np.ndarray, k_av: list[int], whiten: np.ndarray,
                 meas: np.ndarray, r0: np.ndarray) -> None:
        n = len(k_av)
        self.coils, self.currents, self.k_av, self.r0 = coils, currents, k_av, r0
        self.w_block = np.zeros((3 * n, 3 * n))
        for j in range(n):
            self.w_block[3 * j:3 * j + 3, 3 * j:3 * j + 3] = whiten[j]
        self.meas_rows = meas.T.copy()  # (K, 3): measured column k as row k
        self._key: bytes | None = None
        self._s_rows = self._ds = self._rot_t = self._h_rows = self._jac = np.empty(0)
        self._jac_key: tuple[bytes, bool] | None = None

    def _at(self, x: np.ndarray) -> None:
        """Field columns S_k(q) (rows), their gradients dS_k/dq, R^T and h_k = R^T S_k at x, unless x
        is the last point. The gradient comes with the field (one loop evaluation, about the cost of
        the field alone): MINPACK asks for the Jacobian at nearly every point it evaluates."""
        key = x.tobytes()
        if key == self._key:
            return
        s, ds = self.coils.field_matrix_and_jacobian_T(x[:3], self.currents)  # [i, k], [i, k, j]
        self._s_rows = s[:, self.k_av].T  # (K, 3)
        self._ds = np.swapaxes(ds[:, self.k_av, :], 0, 1)  # (K, i, j)
        self._rot_t = (exp_so3(x[3:]) @ self.r0).T
        self._h_rows = self._s_rows @ self._rot_t.T  # row k = R^T S_k
        self._key = key

    def solve(self, x0: np.ndarray, max_nfev: int | None) -> _Run:
        """Levenberg-Marquardt from x0 (MINPACK lmder, through scipy's leastsq).

        leastsq rather than least_squares(method="lm"): the same MINPACK routine and the same iterates
        (bit for bit with x_scale=1), without least_squares' wrappers and its extra Jacobian at the
        end, which cost 0.65 of 3.2 ms per fix.

        Tolerances, in what they mean here: XTOL, the step relative to |x| (x_scale 1: metres and
        radians), so at the ranges used (|q| < 1 m) a step below 1e-9 m; FTOL and GTOL, the relative
        change of chi^2 and the cosine between residual and Jacobian columns: at 1e-10 the position is
        within ~1e-4 sigma of the minimum (sub-micrometre: 0.3 um at most on the arm walking fixes,
        whose sigma is 2-30 mm), in ~8 function evaluations instead of ~11 at 1e-12.
        """
        f0 = self.residual(x0)
        if not np.all(np.isfinite(f0)):
            raise ValueError("Residuals are not finite in the initial point.")
        x, _, info, _, ier = leastsq(self.residual, x0, Dfun=self.jacobian, full_output=True,
                                     xtol=XTOL, ftol=FTOL, gtol=GTOL, maxfev=max_nfev or 0,
                                     diag=np.ones(6))
        f = info["fvec"]
        # ier 1-4: a tolerance met; 6-8: no further improvement possible at machine precision (the
        # iterate is as good as rounding allows); 5: max_nfev reached; 0: bad input
        return _Run(x, 0.5 * float(f @ f), ier in (1, 2, 3, 4, 6, 7, 8), int(info["nfev"]))

    def rotation(self, x: np.ndarray) -> np.ndarray:
        """R_source_sensor at x."""
        return exp_so3(x[3:]) @ self.r0

    def residual(self, x: np.ndarray) -> np.ndarray:
        """W (h - m), coil by coil (3K,)."""
        self._at(x)
        return self.w_block @ (self._h_rows - self.meas_rows).reshape(-1)

    def jacobian(self, x: np.ndarray, left: bool = True) -> np.ndarray:
        """W dh/dx (3K, 6), rows coil by coil.

        h_k = R^T S_k(q): dh_k/dq = R^T dS_k/dq; with R = Exp(delta) R0, dh_k/ddelta = R^T [S_k x] J_l
        = [h_k x] R^T J_l (R^T [s x] = [(R^T s) x] R^T). ``left=False``: the derivative w.r.t. a
        source-frame error e at x itself (R_true = Exp(e) R), i.e. without J_l (the covariance's).
        """
        key = (x.tobytes(), left)
        if key == self._jac_key:  # leastsq checks the Jacobian's shape at x0, then MINPACK asks again
            return self._jac.copy()
        self._at(x)
        rot_t = self._rot_t
        j0 = np.empty((len(self.k_av), 3, 6))
        j0[:, :, :3] = rot_t @ self._ds
        rot_part = rot_t @ _left_jacobian(x[3:]) if left else rot_t
        j0[:, :, 3:] = _skew(self._h_rows) @ rot_part
        self._jac = self.w_block @ j0.reshape(-1, 6)
        self._jac_key = key
        return self._jac.copy()


def _score(cand_q, cand_r: np.ndarray, pred: Prediction, options: MagneticOptions,
           pred_r: np.ndarray | None = None) -> float:
    """Squared Mahalanobis distance of a candidate (q, R matrix) from the prediction. ``pred_r``:
    the prediction's rotation as a matrix (converted once per solve by the caller)."""
    cov = pred.cov_m2 if pred.cov_m2 is not None else np.eye(3) * options.prediction_sigma_m**2
    d = cand_q - np.asarray(pred.q_source_m, dtype=float)
    s = float(d @ np.linalg.solve(cov, d))
    if pred.R_source_sensor is not None:
        if pred_r is None:
            pred_r = pred.R_source_sensor.as_matrix()
        ang = _rotation_angle_rad(cand_r @ pred_r.T)
        s += (ang / pred.rot_sigma_rad) ** 2
    return s


def _choose(candidates, prediction: Prediction | None, options: MagneticOptions, n_coils: int):
    """Index of the candidate to refine, and the hemisphere flags."""
    flags = MagneticFlags.NONE
    h = np.asarray(options.hemisphere, dtype=float)
    h = h / np.linalg.norm(h)
    along_h = np.array([q @ h for q, _ in candidates])
    best_pred = None
    if prediction is not None and np.all(np.isfinite(prediction.q_source_m)):
        pred_r = None if prediction.R_source_sensor is None else prediction.R_source_sensor.as_matrix()
        scores = np.array([_score(q, r, prediction, options, pred_r) for q, r in candidates])
        order = np.argsort(scores, kind="stable")
        best_pred = int(order[0])
        margin = np.sqrt(scores[order[1]]) - np.sqrt(scores[order[0]])
        if margin > options.prediction_confidence:
            if along_h[best_pred] < 0:
                flags |= MagneticFlags.OUTSIDE_HEMISPHERE
            return best_pred, flags
    # the configured hemisphere decides; among equals (two coils: mirror pairs) the prediction, if any
    top = np.flatnonzero(along_h >= along_h.max() - 1e-12 * max(1.0, abs(along_h.max())))
    choice = int(top[0])
    if n_coils < 3:
        flags |= MagneticFlags.HEMISPHERE_AMBIGUOUS
        if best_pred is not None and along_h[best_pred] > 0:
            choice = best_pred
    elif len(top) > 1 or abs(along_h[choice]) < 1e-9:
        flags |= MagneticFlags.HEMISPHERE_AMBIGUOUS
    if best_pred is not None and choice != best_pred:
        flags |= MagneticFlags.HEMISPHERE_FLIPPED
    return choice, flags


def solve_matrix(
    m_sensor_T: np.ndarray,
    cov_cols_T2: np.ndarray | None,
    coils: CoilSet,
    options: MagneticOptions | None = None,
    currents_a: Sequence[float] | np.ndarray | None = None,
    available: Sequence[int] | None = None,
    prediction: Prediction | None = None,
    index: int = 0,
    time_s: float = float("nan"),
    flags: MagneticFlags = MagneticFlags.NONE,
) -> MagneticFix:
    """Solve one cycle from its field matrix (column k = coil k's field at the sensor, sensor frame, T).

    ``cov_cols_T2`` (3, 3, 3): covariance of each column (None: options.mag_noise_T^2 I). Columns not in
    ``available`` or not finite are left out; fewer than two -> a NO_SOLUTION fix. Never raises on bad
    numbers: they end in flags.
    """
    options = options or MagneticOptions()
    m = np.asarray(m_sensor_T, dtype=float)
    currents = np.asarray(options.nominal_current_a if currents_a is None else currents_a, dtype=float)
    if cov_cols_T2 is None:
        cov_cols = np.broadcast_to(np.eye(3) * options.mag_noise_T**2, (3, 3, 3))
    else:
        cov_cols = np.asarray(cov_cols_T2, dtype=float)
    cand_k = range(3) if available is None else available
    k_av = [
        k
        for k in sorted(set(int(k) for k in cand_k))
        if k in (0, 1, 2)
        and np.all(np.isfinite(m[:, k]))
        and np.all(np.isfinite(cov_cols[k]))
        and currents[k] > 0
        and np.linalg.eigvalsh(cov_cols[k]).min() > 0
    ]
    if len(k_av) < 3:
        flags |= MagneticFlags.COIL_MISSING

    def failed(extra_flags: MagneticFlags, why: str) -> MagneticFix:
        return MagneticFix(
            index, np.full(3, np.nan), Rotation.identity(), np.full((6, 6), np.nan), float("nan"),
            flags | extra_flags, tuple(k_av), time_s, 0, {"reason": why},
        )

    if len(k_av) < 2:
        return failed(MagneticFlags.NO_SOLUTION, f"only coils {k_av} usable")
    try:
        candidates, _ = _closed_form_matrices(m, coils, currents, k_av)
    except (ValueError, np.linalg.LinAlgError) as exc:
        return failed(MagneticFlags.NO_SOLUTION, str(exc))
    choice, hemi_flags = _choose(candidates, prediction, options, len(k_av))
    flags |= hemi_flags
    q0, r0 = candidates[choice]
    model_coils = coils if coils.model == options.coil_model else coils.with_model(options.coil_model)
    whiten = np.linalg.inv(np.linalg.cholesky(cov_cols[k_av]))  # (K, 3, 3)
    problem = _Refinement(model_coils, currents, k_av, whiten, m[:, k_av], r0)

    starts = [q0]
    if len(k_av) == 2 and prediction is not None and np.all(np.isfinite(prediction.q_source_m)):
        # Two coils leave the position's mirror image about the plane of their axes; the closed form
        # lands on that plane when the sensor is near it, and the refinement may then converge to the
        # mirror (a sensor 2 cm off the plane came out 4 cm wrong). Start on the prediction's side
        # of the plane too, and keep the solution nearer the prediction.
        (missing,) = set(range(3)) - set(k_av)
        a = coils.axes[:, missing]
        starts.append(q0 + a * float((np.asarray(prediction.q_source_m, dtype=float) - q0) @ a))
    try:
        with np.errstate(all="ignore"):
            runs = [problem.solve(np.concatenate([q_start, np.zeros(3)]), options.max_nfev)
                    for q_start in starts]
        res = runs[0] if len(runs) == 1 else min(runs, key=lambda r: 2.0 * r.cost + _score(
            r.x[:3], problem.rotation(r.x), prediction, options))
        x = res.x
        q = x[:3].copy()
        rot = rotation_from_matrix(problem.rotation(x))
        j_final = problem.jacobian(x, left=False)
        cov6 = np.linalg.inv(j_final.T @ j_final)
        cov6 = 0.5 * (cov6 + cov6.T)
        nis = float(np.sum(problem.residual(x) ** 2))
        converged = res.converged and np.all(np.isfinite(x)) and np.isfinite(nis)
        nfev = int(res.nfev)
    except (ValueError, np.linalg.LinAlgError) as exc:
        fix = failed(MagneticFlags.NOT_CONVERGED, f"refinement failed: {exc}")
        return fix
    if not converged or nis > options.max_residual_nis:
        flags |= MagneticFlags.NOT_CONVERGED
    return MagneticFix(index, q, rot, cov6, nis, flags, tuple(k_av), time_s, nfev, {"q_closed_form": q0})


def solve_fields(
    fields: Sequence,
    coils: CoilSet,
    options: MagneticOptions | None = None,
    prediction: Prediction | None = None,
) -> MagneticFix:
    """Solve one cycle from its PulseFields (tracker.magnetic.demodulation), at most one per coil.

    Uses each pulse's field in the cycle's common sensor frame (``field_cycle_T``) when it has one, its
    covariance, and the board's measured current (options.use_measured_current). Pulses flagged
    unusable are left out with the reason in the flags.
    """
    from tracker.magnetic.demodulation import UNUSABLE_PULSE, PulseFlags

    options = options or MagneticOptions()
    m = np.full((3, 3), np.nan)
    cov = np.broadcast_to(np.eye(3) * options.mag_noise_T**2, (3, 3, 3)).copy()
    currents = np.array(options.nominal_current_a, dtype=float)
    flags = MagneticFlags.NONE
    used: list = []
    for f in fields:
        if f.flags & PulseFlags.SATURATED:
            flags |= MagneticFlags.SATURATED
        if f.flags & UNUSABLE_PULSE or f.coil not in (0, 1, 2):
            continue
        vec = getattr(f, "field_cycle_T", None)
        vec = f.field_T if vec is None else vec
        if not np.all(np.isfinite(vec)):
            continue
        m[:, f.coil] = vec
        cov[f.coil] = f.cov_T2
        if options.use_measured_current and getattr(f, "current_a", 0.0) > 0:
            currents[f.coil] = f.current_a
        used.append(f)
    if used:
        ref = getattr(used[0], "cycle_index", None)
        index = int(ref) if ref is not None else int(round(np.mean([f.index for f in used])))
        time_s = float(np.mean([f.time_s for f in used])) if ref is None else index / options.rate_hz
    else:
        index, time_s = (int(fields[0].index), float(fields[0].time_s)) if fields else (0, float("nan"))
    available = [f.coil for f in used]
    return solve_matrix(m, cov, coils, options, currents, available, prediction, index, time_s, flags)


def fix_to_global(
    fix: MagneticFix, R_global_source: Rotation
) -> tuple[np.ndarray, Rotation, np.ndarray]:
    """Paper Eq. 7: the fix in the global frame, from the source's orientation Phi = R_global_source.

        q_G = Phi q_M,   R_global_sensor = Phi R_source_sensor,
    and, with the rotation error in the source frame e_M (R = Exp(e_M) R_true), the global error is
    Exp(e_G) = Phi Exp(e_M) Phi^T, i.e. e_G = Phi e_M, so cov_G = B cov6 B^T with B = diag(Phi, Phi).
    (The source orientation's own uncertainty is the filter's business: it is not added here.)
    """
    phi = R_global_source.as_matrix()
    b = np.zeros((6, 6))
    b[:3, :3] = phi
    b[3:, 3:] = phi
    return phi @ fix.q_source_m, R_global_source * fix.R_source_sensor, b @ fix.cov6 @ b.T
