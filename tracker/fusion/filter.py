"""The error-state (complementary) Kalman filter of the paper, Eq. 5-21: one instance per remote sensor.

Nominal state (integrated with the IMU at every sample, paper Fig. 3):
    p      relative position of the sensor w.r.t. the source centre, global frame G, m   (Gq of Eq. 7)
    v      relative velocity, G, m/s
    R      R_GS, sensor-to-global orientation of the remote sensor (the paper's Theta)
    b_a    bias of the measured relative acceleration a_net, G, m/s^2 (the paper's a_eps, see below)
    b_w    bias of the remote gyroscope, sensor frame, rad/s (the paper's omega_eps)

Error state, Eq. 9 (21) and Eq. 19 (24); "true = nominal (+) error":
    0:3 dp, 3:6 dv, 6:9 dtheta (global: R_true = Exp(dtheta) R), 9:12 db_a, 12:15 db_w,
    15:18 q_eps, 18:21 Psi_eps (errors of the magnetic fix), 21:24 Xi_eps (error of Xi, eq20/eq21 only).

Inputs per IMU sample k (the pipeline's duty, gravity cancels, Eq. 8):
    f_S    specific force of the remote MTx (its accelerometer, gravity included), sensor frame
    w_S    angular rate of the remote MTx, sensor frame
    f_M^G  specific force of the source MTx rotated to G with the source orientation: R_GM f_M
           (NOT gravity-compensated). a_net = R_GS f_S - R_GM f_M = a_sensor - a_source: the +g of
           both accelerometers cancels, so no gravity constant appears anywhere in this filter.
    The measured a_net carries the bias b_a: a_net,true = R_GS f_S - f_M^G - b_a. b_a lumps the two
    accelerometer biases and the gravity leaking through the source's orientation error, all of which
    are slowly varying and live in G, which is why the paper puts a_eps in the velocity row directly.

Time: the state refers to sample instants. ``predict`` with sample k moves the state from t_(k-1) to
t_k, integrating with the trapezoid of samples k-1 and k (second order: exact for constant rate and
acceleration). The first predict after construction uses sample k for both ends.

Refusal: inputs that are not finite (NaN, inf), of the wrong shape, or covariances that are not
symmetric positive definite raise :class:`FilterInputError` (a ValueError) naming the input, before
anything in the filter changes. A gate rejection is not an error: ``update`` returns
:class:`UpdateResult` with ``accepted=False``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from tracker.fusion.gating import chi2_gate
from tracker.fusion.options import FilterOptions
from tracker.pose import Pose, PoseFlags
from tracker.so3 import exp_so3, exp_so3_rows, log_so3, quat_from_matrix, skew

# Error-state indices.
P_IDX = slice(0, 3)
V_IDX = slice(3, 6)
TH_IDX = slice(6, 9)
BA_IDX = slice(9, 12)
BW_IDX = slice(12, 15)
Q_IDX = slice(15, 18)
PSI_IDX = slice(18, 21)
XI_IDX = slice(21, 24)
N_CORE = 15  # states with dynamics; the magnetic ones (15:) are white from sample to sample
POSE_INDICES = np.r_[0:3, 6:9]  # (position, orientation) of the published 6x6 covariance
# the pose block's flat positions in the core's 15x15 P, built once: take() of these costs half of
# P[np.ix_(...)] (the pose reads it once per sample)
_POSE_FLAT = (np.asarray(POSE_INDICES)[:, None] * N_CORE + np.asarray(POSE_INDICES)[None, :]).ravel()

# Flat indices (into the 15x15 A) of its two blocks that change every step: A[V, TH], A[TH, BW].
_A_VARYING = np.array([r * N_CORE + c for r in range(3, 6) for c in range(6, 9)]
                      + [r * N_CORE + c for r in range(6, 9) for c in range(12, 15)])
_RENORM_STEPS = 256  # re-orthonormalise R every this many predicts (rounding drift ~1e-16 per step)
# The per-sample path multiplies with np.dot, not @: for 1- and 2-D float64 arrays the same numbers
# (tested), at 1.1 us a call where matmul's dispatch costs 1.6-1.9 us at these sizes.
_SMALL = 6  # measurement dimensions up to this are factored on Python floats (numpy's linalg: ~13 us a call)


class FilterInputError(ValueError):
    """An input the filter refuses (not finite, wrong shape, covariance not SPD); state unchanged."""


@dataclass(frozen=True, slots=True)
class UpdateResult:
    accepted: bool
    nis: float  # normalised innovation squared nu^T S^-1 nu
    dof: int  # dimension of the innovation (chi-square degrees of freedom)
    reason: str = ""  # why it was rejected; empty when accepted


@dataclass(frozen=True, slots=True)
class NominalState:
    position_m: np.ndarray  # (3,) G
    velocity_mps: np.ndarray  # (3,) G
    R_global_sensor: np.ndarray  # (3, 3)
    acc_bias_mps2: np.ndarray  # (3,) G, bias of a_net
    gyr_bias_radps: np.ndarray  # (3,) sensor frame


@dataclass(frozen=True, slots=True)
class StepRecord:
    """What a Rauch-Tung-Striebel smoother needs from one step (magnetic.md section 5).

    ``transition`` is A_(k-1 -> k) (None for a record made before the first predict). ``prior`` and
    ``P_prior`` are after the predict to this step, ``post`` and ``P_post`` after the update(s) at it
    (the same objects when there was none). ``correction`` is the error state injected at this step
    (None without update): the smoother's dx_k|k is zero after the reset, dx_k|k-1 is minus it.
    ``span`` is how many samples the transition covers: 1 but for a gap of unknown motion bridged as
    one transition (FusionFilter.predict_unknown_motion), whose record's step is the previous one's
    plus the gap. All over the 15 core states: the magnetic ones are white and have no history.
    """

    step: int
    transition: np.ndarray | None
    prior: NominalState
    P_prior: np.ndarray
    post: NominalState
    P_post: np.ndarray
    correction: np.ndarray | None
    span: int = 1


def reset_jacobian(dtheta_hat: np.ndarray) -> np.ndarray:
    """d(dtheta')/d(dtheta) of the orientation error reset (Sola 2017, Sec. 6.3, global error).

    After injection R <- Exp(dth_hat) R, the error w.r.t. the new nominal is
        Exp(dth') = Exp(dth) Exp(-dth_hat)  ->  dth' ~ dth - dth_hat + 1/2 dth_hat x dth   (BCH, 2nd order)
    so at dth = dth_hat the Jacobian is I + 1/2 [dth_hat x].
    """
    return np.eye(3) + 0.5 * skew(dtheta_hat)


_F3 = tuple[float, float, float]


def _vec3(value, name: str) -> np.ndarray:
    """A finite 3-vector as an array, or FilterInputError naming it (the checks of _floats3)."""
    _floats3(value, name)
    return np.asarray(value, dtype=float)


def _floats3(value, name: str) -> _F3:
    """A finite 3-vector as Python floats (the predict's inputs), or FilterInputError naming it."""
    if type(value) is tuple and len(value) == 3:  # the pipeline's own form (floats from tolist): no array
        try:
            x, y, z = float(value[0]), float(value[1]), float(value[2])
        except (TypeError, ValueError):
            raise FilterInputError(f"{name} must be a 3-vector of numbers, got {value!r}") from None
        if not math.isfinite(x + y + z):
            raise FilterInputError(f"{name} is not finite: {value}")
        return x, y, z
    a = np.asarray(value, dtype=float)
    if a.shape != (3,):
        raise FilterInputError(f"{name} must be a 3-vector, got shape {a.shape}")
    x, y, z = a.tolist()
    if not math.isfinite(x + y + z):  # a NaN or inf anywhere (or an overflow: garbage too)
        raise FilterInputError(f"{name} is not finite: {a}")
    return x, y, z


def _rotation_matrix(value, name: str) -> np.ndarray:
    """A (4,) quaternion (w, x, y, z) or a (3, 3) rotation matrix -> orthonormal 3x3 matrix."""
    a = np.asarray(value, dtype=float)
    if not np.isfinite(a).all():
        raise FilterInputError(f"{name} is not finite: {a.tolist()}")
    if a.shape == (4,):
        norm = float(np.linalg.norm(a))
        if not 0.5 < norm < 1.5:
            raise FilterInputError(f"{name}: quaternion norm {norm:.3g} is not near 1")
        return Rotation.from_quat(a, scalar_first=True).as_matrix()
    if a.shape == (3, 3):
        if np.abs(a @ a.T - np.eye(3)).max() > 1e-6 or np.linalg.det(a) < 0:
            raise FilterInputError(f"{name} is not a rotation matrix")
        return Rotation.from_matrix(a).as_matrix()
    raise FilterInputError(f"{name} must be a quaternion (4,) or a rotation matrix (3, 3), got {a.shape}")


def _rows(R: np.ndarray) -> tuple[_F3, _F3, _F3]:
    """A 3x3 matrix as three row tuples of Python floats (the filter's nominal R)."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    return (a, b, c), (d, e, f), (g, h, i)


def _spd(value, n: int, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.shape != (n, n):
        raise FilterInputError(f"{name} must be {n}x{n}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise FilterInputError(f"{name} is not finite")
    if np.abs(a - a.T).max() > 1e-9 * max(1.0, float(np.abs(a).max())):
        raise FilterInputError(f"{name} is not symmetric")
    a = 0.5 * (a + a.T)
    if _cholesky_inverse(a) is None:
        raise FilterInputError(f"{name} is not positive definite")
    return a


def _cholesky_inverse(S: np.ndarray) -> np.ndarray | None:
    """L^-1 of the Cholesky factor S = L L^T (lower triangular), or None when S is not positive definite.

    Why by hand: S is the innovation covariance of one measurement (3x3 for a pulse or Xi, 6x6 for a
    fix); numpy's cholesky, inv and solve each cost ~13 us of call overhead at this size, this loop a
    few. Above _SMALL it is numpy's. S^-1 = L^-T L^-1 and NIS = |L^-1 z|^2 follow from it.
    """
    m = S.shape[0]
    if m > _SMALL:
        try:
            return np.linalg.inv(np.linalg.cholesky(S))
        except np.linalg.LinAlgError:
            return None
    rows = S.tolist()
    L = [[0.0] * m for _ in range(m)]
    for i in range(m):
        Li = L[i]
        for j in range(i + 1):
            Lj = L[j]
            acc = rows[i][j]
            for k in range(j):
                acc -= Li[k] * Lj[k]
            if i == j:
                if not acc > 0.0:  # also NaN
                    return None
                Li[i] = math.sqrt(acc)
            else:
                Li[j] = acc / Lj[j]
    inv = [[0.0] * m for _ in range(m)]
    for i in range(m):
        Li, inv_i = L[i], inv[i]
        d = 1.0 / Li[i]
        inv_i[i] = d
        for j in range(i):
            acc = 0.0
            for k in range(j, i):
                acc += Li[k] * inv[k][j]
            inv_i[j] = -acc * d
    return np.array(inv)


class FusionFilter:
    """Inertial dead reckoning of the source-to-sensor relation at the IMU rate, corrected by the magnetic
    6-DOF fix (loosely coupled) and the per-IMU orientation Xi, in an error-state Kalman filter.

    API: :meth:`predict` per IMU sample, :meth:`update` per magnetic fix; the nominal state and
    :attr:`pose_covariance` (6x6: position m, orientation rad as a global rotation vector) are read
    after either.
    """

    def __init__(
        self,
        rate_hz: float,
        position_m,
        quat_global_sensor,
        *,
        velocity_mps=None,
        acc_bias_mps2=None,
        gyr_bias_radps=None,
        options: FilterOptions | None = None,
    ) -> None:
        self.options = opts = options or FilterOptions()
        opts.validate()
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"fusion filter: rate_hz must be positive, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.dt = dt = 1.0 / self.rate_hz
        self.n = n = opts.n_states

        # The nominal state as tuples of Python floats (R: three row tuples): the predict works on floats
        # (see _predict_one), and building five arrays per step only to unpack them at the next cost more
        # than building them when read.
        zero = (0.0, 0.0, 0.0)
        self._p = _floats3(position_m, "initial position_m")
        self._v = zero if velocity_mps is None else _floats3(velocity_mps, "initial velocity_mps")
        self._R = _rows(_rotation_matrix(quat_global_sensor, "initial quat_global_sensor"))
        self._ba = zero if acc_bias_mps2 is None else _floats3(acc_bias_mps2, "initial acc_bias")
        self._bw = zero if gyr_bias_radps is None else _floats3(gyr_bias_radps, "initial gyr_bias")

        # Markov decay per step, Eq. 13-14: exp(-beta dt), beta = 1 / tau.
        self._decay_a = math.exp(-dt / opts.acc_bias_tau_s)
        self._decay_w = math.exp(-dt / opts.gyr_bias_tau_s)

        # ---- Q per step (diagonal, as the paper says) ----
        # White input noise of density sigma (unit/sqrt(Hz)) integrated over dt adds sigma^2 dt of
        # variance to the state it drives: dv gets both accelerometers' noise (a_net is a difference);
        # dtheta gets the gyroscope's (rotated to G by R: isotropic, so R sigma^2 I R^T = sigma^2 I).
        # A Markov bias with stationary std s and correlation time tau: b_(k+1) = e^(-dt/tau) b_k + w,
        # var(w) = s^2 (1 - e^(-2 dt/tau)) keeps var(b) = s^2 (exact discretisation, ~ 2 s^2 dt / tau).
        q_core = np.zeros(N_CORE)
        q_core[V_IDX] = (opts.acc_noise_density**2 + opts.source_acc_noise_density**2) * dt
        q_core[TH_IDX] = opts.gyr_noise_density**2 * dt
        q_core[BA_IDX] = opts.acc_bias_stability**2 * (1.0 - self._decay_a**2)
        q_core[BW_IDX] = opts.gyr_bias_stability**2 * (1.0 - self._decay_w**2)
        self._Q_core = np.diag(q_core)
        # The magnetic error states (Eq. 15-16: A rows zero) are re-drawn every step: their "Q" is their
        # whole covariance, i.e. the measurement noise R of the fix (and of Xi).
        mag_var = np.zeros(n - N_CORE)
        mag_var[0:3] = opts.mag_position_noise**2
        mag_var[3:6] = opts.mag_orientation_noise**2
        if opts.uses_xi:
            mag_var[6:9] = opts.xi_noise**2
        self._mag_cov_default = np.diag(mag_var)

        # ---- A = I + dt F, Eq. 10-17; constant blocks set once, two blocks per step ----
        # F (continuous, error = truth - nominal, global orientation error), derived from
        #   v' = R f_S - f_M^G - b_a            ->  dv'     = -[R f_S x] dtheta - db_a    (- noise)
        #   R' = R [(w_S - b_w) x]              ->  dtheta' = -R db_w                      (- R noise)
        #   p' = v                              ->  dp'     = dv
        #   b' = -beta b                        ->  db'     = -beta db
        # Derivation of the first: R_true f = Exp(dtheta) R f ~ R f + dtheta x (R f) = R f - [R f x] dtheta.
        # Of the second: the nominal turns by (w_m - b_w) dt, the truth by (w_m - b_w - db_w) dt, so
        #   Exp(dth_(k+1)) = R_true' R' ^T = Exp(dth_k) R Exp(-db_w dt) R^T = Exp(dth_k) Exp(-R db_w dt),
        # i.e. dtheta += -R db_w dt to first order (the gyroscope noise enters the same way).
        # (The paper's Eq. 11 writes +G(a - g) x Theta_eps: the same term with its error sign convention.)
        # The bias rows use the exact exp(-beta dt) of Eq. 13-14; the magnetic rows are zero (Eq. 15-16).
        A = np.eye(N_CORE)
        A[P_IDX, V_IDX] = dt * np.eye(3)
        A[V_IDX, BA_IDX] = -dt * np.eye(3)
        A[BA_IDX, BA_IDX] = self._decay_a * np.eye(3)
        A[BW_IDX, BW_IDX] = self._decay_w * np.eye(3)
        self._A_core = A
        self._A_flat = A.reshape(-1)  # a view: the per-step writes go through it

        # ---- initial covariance ----
        # Only the core's is kept (15x15): the magnetic errors are white (Eq. 15-16), drawn afresh for
        # every measurement with its own R, never correlated with the core before it (see update).
        d = np.zeros(N_CORE)
        d[P_IDX] = opts.initial_position_std**2
        d[V_IDX] = opts.initial_velocity_std**2
        d[TH_IDX] = opts.initial_orientation_std**2
        d[BA_IDX] = opts.initial_acc_bias_std**2
        d[BW_IDX] = opts.initial_gyr_bias_std**2
        self._P = np.diag(d)

        self._prev_inputs: tuple[_F3, _F3, _F3] | None = None
        self._step = 0
        self._steps_since_update: int | None = None  # None: no accepted update yet
        self._last_nis = float("nan")
        self._last_accepted: bool | None = None
        self._rejected = 0
        self._history: deque[list] | None = (
            deque(maxlen=opts.history_max_steps) if opts.store_history else None
        )

    # ------------------------------------------------------------------------------------------------
    # Prediction
    # ------------------------------------------------------------------------------------------------
    def predict(self, acc_sensor_mps2, gyr_sensor_radps, f_source_global_mps2, steps: int = 1) -> None:
        """Advance ``steps`` samples with these IMU inputs (steps > 1 bridges a gap by holding them).

        acc_sensor_mps2: remote accelerometer (specific force), sensor frame; gyr_sensor_radps: remote
        gyroscope, sensor frame; f_source_global_mps2: R_GM f_M, the source accelerometer rotated to G.
        """
        f_s = _floats3(acc_sensor_mps2, "acc_sensor_mps2")
        w_s = _floats3(gyr_sensor_radps, "gyr_sensor_radps")
        f_m = _floats3(f_source_global_mps2, "f_source_global_mps2")
        if not (isinstance(steps, int) and steps >= 1):
            raise FilterInputError(f"steps must be a positive integer, got {steps!r}")
        for _ in range(steps):
            self._predict_one(f_s, w_s, f_m)

    def predict_prechecked(self, f_s: _F3, w_s: _F3, f_m: _F3, steps: int = 1) -> None:
        """:meth:`predict` for a caller whose inputs are already 3-tuples of finite Python floats and
        whose ``steps`` is a positive int: the pipeline checks each sample once and its
        re-propagation replays the same tuples, so :meth:`predict`'s three checks (about a tenth of
        a step) would repeat it."""
        for _ in range(steps):
            self._predict_one(f_s, w_s, f_m)

    def _predict_one(self, f_s: _F3, w_s: _F3, f_m: _F3) -> None:
        # The nominal state is a handful of 3-vectors and one 3x3 matrix: on Python floats it costs a
        # third of the same arithmetic in numpy, whose ~1 us per call dominates at this size (and the
        # float products are the same on every CPU, unlike a BLAS kernel's). The 15x15 covariance
        # step stays in numpy.
        dt = self.dt
        h = 0.5 * dt
        (fp0, fp1, fp2), (wp0, wp1, wp2), (mp0, mp1, mp2) = self._prev_inputs or (f_s, w_s, f_m)
        f0, f1, f2 = f_s
        w0, w1, w2 = w_s
        m0, m1, m2 = f_m
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._R
        bw0, bw1, bw2 = self._bw
        ba0, ba1_, ba2 = self._ba
        p0, p1, p2 = self._p
        v0, v1, v2 = self._v

        # Nominal, trapezoid between samples k-1 and k. Orientation, Eq. 1: R_k = R_(k-1) Exp(w dt) with
        # the mean bias-corrected rate (exact for a constant rate).
        (e00, e01, e02), (e10, e11, e12), (e20, e21, e22) = exp_so3_rows(
            (0.5 * (wp0 + w0) - bw0) * dt, (0.5 * (wp1 + w1) - bw1) * dt, (0.5 * (wp2 + w2) - bw2) * dt
        )
        n00 = r00 * e00 + r01 * e10 + r02 * e20
        n01 = r00 * e01 + r01 * e11 + r02 * e21
        n02 = r00 * e02 + r01 * e12 + r02 * e22
        n10 = r10 * e00 + r11 * e10 + r12 * e20
        n11 = r10 * e01 + r11 * e11 + r12 * e21
        n12 = r10 * e02 + r11 * e12 + r12 * e22
        n20 = r20 * e00 + r21 * e10 + r22 * e20
        n21 = r20 * e01 + r21 * e11 + r22 * e21
        n22 = r20 * e02 + r21 * e12 + r22 * e22
        da = self._decay_a
        b0, b1, b2 = da * ba0, da * ba1_, da * ba2  # E[b_(k+1)] of the Markov model
        # a_net at both ends (Eq. 8, gravity cancelled between the two accelerometers), Eq. 2-4:
        g00 = r00 * fp0 + r01 * fp1 + r02 * fp2  # fG0 = R0 f_prev
        g01 = r10 * fp0 + r11 * fp1 + r12 * fp2
        g02 = r20 * fp0 + r21 * fp1 + r22 * fp2
        g10 = n00 * f0 + n01 * f1 + n02 * f2  # fG1 = R1 f_s
        g11 = n10 * f0 + n11 * f1 + n12 * f2
        g12 = n20 * f0 + n21 * f1 + n22 * f2
        u0 = v0 + h * ((g00 - mp0 - ba0) + (g10 - m0 - b0))
        u1 = v1 + h * ((g01 - mp1 - ba1_) + (g11 - m1 - b1))
        u2 = v2 + h * ((g02 - mp2 - ba2) + (g12 - m2 - b2))
        q0 = p0 + h * (v0 + u0)
        q1 = p1 + h * (v1 + u1)
        q2 = p2 + h * (v2 + u2)

        # Error state: A evaluated at the interval's mean specific force and orientation; its two
        # varying blocks in one indexed store: A[V, TH] = -dt [f_G x], A[TH, BW] = -dt R.
        s0, s1, s2 = -h * (g00 + g10), -h * (g01 + g11), -h * (g02 + g12)
        self._A_flat[_A_VARYING] = (
            0.0, -s2, s1, s2, 0.0, -s0, -s1, s0, 0.0,
            -h * (r00 + n00), -h * (r01 + n01), -h * (r02 + n02),
            -h * (r10 + n10), -h * (r11 + n11), -h * (r12 + n12),
            -h * (r20 + n20), -h * (r21 + n21), -h * (r22 + n22),
        )  # fmt: skip
        A = self._A_core
        # np.dot rather than @, the transpose copied before the symmetrising sum, in place: the same
        # numbers as 0.5 * (A P A^T + Q + its transpose) at 4 us instead of 7 (numpy's matmul and a
        # strided add cost more than the arithmetic at 15 x 15)
        core = np.dot(np.dot(A, self._P), A.T)
        core += self._Q_core
        core += core.T.copy()
        core *= 0.5  # exactly symmetric despite rounding
        self._P = P_new = core

        self._R = ((n00, n01, n02), (n10, n11, n12), (n20, n21, n22))
        self._p = (q0, q1, q2)
        self._v = (u0, u1, u2)
        self._ba = (b0, b1, b2)
        dw = self._decay_w
        self._bw = (dw * bw0, dw * bw1, dw * bw2)
        self._prev_inputs = (f_s, w_s, f_m)
        self._step += 1
        if self._steps_since_update is not None:
            self._steps_since_update += 1
        if self._step % _RENORM_STEPS == 0:
            self._R = _rows(Rotation.from_matrix(self._R).as_matrix())
        if self._history is not None:
            nominal = self.nominal
            self._history.append([self._step, A.copy(), nominal, P_new, nominal, P_new, None])

    def __copy__(self) -> FusionFilter:
        """A shallow copy (what copy.copy made, at a tenth of its cost: the pipeline snapshots every
        filter at every sample). Safe because the state arrays are replaced, never written in place;
        the scratch A is shared and fully rewritten by each predict before use. A stored history (off
        in the pipeline) is copied: it is appended to and its last record edited in place."""
        new = object.__new__(FusionFilter)
        new.__dict__.update(self.__dict__)
        if self._history is not None:  # appended to in place: each copy its own (records are replaced)
            new._history = deque((list(rec) for rec in self._history), maxlen=self._history.maxlen)
        return new

    def damp_velocity(self, factor: float) -> None:
        """Scale the nominal velocity by ``factor`` (0..1), P unchanged: the fallback of a filter that
        has gone without corrections for long (module of the caller). Two points on one body move
        relative to each other by bounded amounts and back, so without aiding a relative velocity
        towards zero predicts better than one held for seconds; the covariance, which says how
        little the velocity is known, stays as the prediction grew it."""
        if not 0.0 <= factor <= 1.0:
            raise FilterInputError(f"damp_velocity: factor must lie in [0, 1], got {factor!r}")
        self._v = tuple(factor * c for c in self._v)

    def add_uncertainty(self, position_var_m2: float = 0.0, velocity_var_m2ps2: float = 0.0,
                        orientation_var_rad2: float = 0.0) -> None:
        """Widen P where the inputs were not what the model assumed (a gap bridged with held samples,
        a state the pulses keep contradicting): per-axis variances added to the position, velocity
        and orientation errors. The nominal state and the stored history are left alone: to a
        smoother the widening is process noise between this step and the next (the next step's
        predicted P holds it, this step's filtered P does not), which is what it is."""
        if not (position_var_m2 >= 0 and velocity_var_m2ps2 >= 0 and orientation_var_rad2 >= 0):
            raise FilterInputError("add_uncertainty: variances must be >= 0")
        P = self._P.copy()
        P[P_IDX, P_IDX] += np.eye(3) * position_var_m2
        P[V_IDX, V_IDX] += np.eye(3) * velocity_var_m2ps2
        P[TH_IDX, TH_IDX] += np.eye(3) * orientation_var_rad2
        self._P = P

    def predict_unknown_motion(self, steps: int, acc_sensor_mps2, gyr_sensor_radps, f_source_global_mps2,
                               position_var_m2: float, velocity_var_m2ps2: float,
                               orientation_var_rad2: float) -> None:
        """Bridge ``steps`` samples whose motion is unknown (a gap too long for held inputs to stand
        for it): one step with this sample's inputs, counted as ``steps``; then the relative velocity
        is forgotten (nominal zero: two points on one body move relative to each other by bounded
        amounts and back) and the position and orientation errors widen by the given per-axis
        variances. As a transition that is x' = G A x + w with G zeroing the velocity rows, so the
        stored step stays one a smoother can run backwards through."""
        if not (isinstance(steps, int) and steps >= 1):
            raise FilterInputError(f"steps must be a positive integer, got {steps!r}")
        if not (position_var_m2 >= 0 and velocity_var_m2ps2 >= 0 and orientation_var_rad2 >= 0):
            raise FilterInputError("predict_unknown_motion: variances must be >= 0")
        self.predict(acc_sensor_mps2, gyr_sensor_radps, f_source_global_mps2)
        self._step += steps - 1
        if self._steps_since_update is not None:
            self._steps_since_update += steps - 1
        G = np.eye(N_CORE)
        G[V_IDX, V_IDX] = 0.0
        P = G @ self._P @ G.T
        P[P_IDX, P_IDX] += np.eye(3) * position_var_m2
        P[V_IDX, V_IDX] += np.eye(3) * velocity_var_m2ps2
        P[TH_IDX, TH_IDX] += np.eye(3) * orientation_var_rad2
        self._P = P
        self._v = (0.0, 0.0, 0.0)
        if self._history is not None:
            nominal = self.nominal
            rec = self._history[-1]
            rec[0], rec[1], rec[2], rec[3], rec[4], rec[5] = self._step, G @ rec[1], nominal, P, nominal, P
            rec.append(steps)  # StepRecord.span: one transition over the whole gap

    # ------------------------------------------------------------------------------------------------
    # Measurement update
    # ------------------------------------------------------------------------------------------------
    def update(
        self,
        position_m,
        quat_global_sensor_mag=None,
        quat_global_sensor_xi=None,
        *,
        cov_mag=None,
        cov_xi=None,
    ) -> UpdateResult:
        """Correct with a magnetic 6-DOF fix (and Xi), by the configured measurement model.

        position_m: the fix's relative position q in G (Eq. 7: Phi q'); quat_global_sensor_mag: its sensor
        orientation Psi in G (Phi Psi'), quaternion (w, x, y, z) or matrix; quat_global_sensor_xi: the
        remote MTx's own fused orientation Xi. eq18 needs Psi, eq20 Xi, eq21 both. cov_mag: the fix's 6x6
        covariance over (q in m, Psi's error as a global rotation vector in rad), with its correlation;
        cov_xi: 3x3 for Xi. Without them the configured per-axis noises apply. Errors of the fix are
        defined as q = p_true + q_eps and Psi = Exp(Psi_eps) R_true (likewise Xi).
        """
        opts = self.options
        model = opts.measurement_model
        q_meas = _vec3(position_m, "position_m")
        R_T = np.array(self._R).T
        R_psi = R_xi = None
        if model in ("eq18", "eq21"):
            if quat_global_sensor_mag is None:
                raise FilterInputError(f"measurement model {model} needs the magnetic orientation Psi")
            R_psi = _rotation_matrix(quat_global_sensor_mag, "quat_global_sensor_mag")
        if model in ("eq20", "eq21"):
            if quat_global_sensor_xi is None:
                raise FilterInputError(f"measurement model {model} needs the fused orientation Xi")
            R_xi = _rotation_matrix(quat_global_sensor_xi, "quat_global_sensor_xi")
        C_mag = self._mag_cov_default[0:6, 0:6] if cov_mag is None else _spd(cov_mag, 6, "cov_mag")
        C_xi = None
        if opts.uses_xi:
            C_xi = self._mag_cov_default[6:9, 6:9] if cov_xi is None else _spd(cov_xi, 3, "cov_xi")

        n = self.n
        # The measurement errors of this fix are fresh white states (Eq. 15-16): their block of P is
        # their covariance, uncorrelated with the rest (also if two updates share a sample).
        P = np.zeros((n, n))
        P[:N_CORE, :N_CORE] = self._P
        P[15:21, 15:21] = C_mag
        if C_xi is not None:
            P[21:24, 21:24] = C_xi

        # Innovation z = measurement - prediction, and H with z = H dx + (Eq. 6's v: zero here, the
        # measurement noise lives in the white states). Orientation residual as a global rotation vector:
        #   Psi R^T = Exp(Psi_eps) Exp(dtheta) R R^T  ->  Log(Psi R^T) ~ dtheta + Psi_eps.
        z = np.empty(6)
        H = np.zeros((6, n))
        z[0:3] = q_meas - np.array(self._p)
        H[0:3, P_IDX] = np.eye(3)  # Eq. 18, 20, 21 first row: p_eps + q_eps
        H[0:3, Q_IDX] = np.eye(3)
        H[3:6, TH_IDX] = np.eye(3)
        if model == "eq18":  # Theta_eps + Psi_eps
            z[3:6] = log_so3(R_psi @ R_T)
            H[3:6, PSI_IDX] = np.eye(3)
        elif model == "eq20":  # Theta_eps + Xi_eps
            z[3:6] = log_so3(R_xi @ R_T)
            H[3:6, XI_IDX] = np.eye(3)
        else:
            # Eq. 21: one orientation measurement, the weighted sum of Psi and Xi, the weights "assigned
            # by the values of R" (paper): the information-weighted mean in the tangent space at R,
            #   m = W_psi z_psi + W_xi z_xi,  W_psi = C_xi (C_psi + C_xi)^-1,  W_xi = C_psi (C_psi + C_xi)^-1
            # (W_psi + W_xi = I), so  m = dtheta + W_psi Psi_eps + W_xi Xi_eps: Eq. 21's row with the
            # weights written out. The filter's S then holds exactly the variance of this mean.
            C_psi = C_mag[3:6, 3:6]
            inv_sum = np.linalg.inv(C_psi + C_xi)
            W_psi = C_xi @ inv_sum
            W_xi = C_psi @ inv_sum
            z_psi = log_so3(R_psi @ R_T)
            z_xi = log_so3(R_xi @ R_T)
            z[3:6] = W_psi @ z_psi + W_xi @ z_xi
            H[3:6, PSI_IDX] = W_psi
            H[3:6, XI_IDX] = W_xi
        return self._kalman_update(P, z, H)

    def update_linear(self, z, H_core, R, *, hold: slice | None = None) -> UpdateResult:
        """A general linearised measurement of the core states: z = H_core dx[:15] + v, v ~ N(0, R).

        For measurements other than the loosely coupled fix (a position alone, or one pulse's field
        vector of a tightly coupled scheme, linearised by the caller around the current nominal state).
        z (m,), H_core (m, 15), R (m, m) SPD. The same gate, Joseph form, injection and reset apply.
        hold: core states this measurement may not move (e.g. V_IDX): their rows of the gain are
        zeroed, a Schmidt "consider" update; the Joseph form keeps P right for any gain, so P still
        says how well the held states are known, and how they correlate with the others.
        """
        z_a = np.asarray(z, dtype=float)
        if z_a.ndim != 1 or not math.isfinite(sum(z_a.tolist())):
            raise FilterInputError(f"z must be a finite vector, got {z_a!r}")
        m = z_a.size
        H_a = np.asarray(H_core, dtype=float)
        if H_a.shape != (m, N_CORE) or not math.isfinite(H_a.sum()):
            raise FilterInputError(f"H_core must be a finite ({m}, {N_CORE}) matrix, got shape {H_a.shape}")
        R_a = _spd(R, m, "R")
        # Only the core takes part: H is zero on the magnetic states, so neither S nor the core's gain
        # and posterior depend on their block (and their own posterior is redrawn at the next step).
        return self._kalman_update(self._P, z_a, H_a, R_a, hold)

    def _kalman_update(
        self, P: np.ndarray, z: np.ndarray, H: np.ndarray, R: np.ndarray | None = None,
        hold: slice | None = None,
    ) -> UpdateResult:
        """The update on P over the core (15) or over core and magnetic states (n): H (m, len(P))."""
        dof = z.size
        PHt = np.dot(P, H.T)
        S = np.dot(H, PHt)
        if R is not None:
            S = S + R
        S = 0.5 * (S + S.T)
        L_inv = _cholesky_inverse(S)
        if L_inv is None:
            raise FilterInputError("innovation covariance S is not positive definite")
        # NIS = z^T S^-1 z via the Cholesky factor: |L^-1 z|^2.
        y = np.dot(L_inv, z)
        nis = float(np.dot(y, y))
        self._last_nis = nis
        p_gate = self.options.gate_probability
        gate = chi2_gate(dof, p_gate) if p_gate is not None else None
        if gate is not None and nis > gate:
            self._last_accepted = False
            self._rejected += 1
            return UpdateResult(False, nis, dof, f"chi-square gate: NIS {nis:.3g} > {gate:g}")

        K = np.dot(PHt, np.dot(L_inv.T, L_inv))  # P H^T S^-1
        if hold is not None:
            K[hold, :] = 0.0
        dx = np.dot(K, z)
        # Joseph form, kept symmetric: P+ = (I - K H) P (I - K H)^T + K R K^T (R of Eq. 6 is zero for
        # the magnetic fix, whose noise lives in the white states; update_linear passes its own R).
        # Only the core's posterior is kept (the magnetic states' is redrawn at the next measurement).
        IKH = np.eye(P.shape[0]) - np.dot(K, H)
        P_post = np.dot(np.dot(IKH, P), IKH.T)[:N_CORE, :N_CORE]
        if R is not None:
            P_post += np.dot(np.dot(K, R), K.T)

        # Injection into the nominal state, then reset of the error mean to zero.
        c = dx[:N_CORE].tolist()
        p, v, ba, bw = self._p, self._v, self._ba, self._bw
        self._p = (p[0] + c[0], p[1] + c[1], p[2] + c[2])
        self._v = (v[0] + c[3], v[1] + c[4], v[2] + c[5])
        dth = dx[TH_IDX]
        self._R = _rows(np.dot(exp_so3(dth), np.array(self._R)))
        self._ba = (ba[0] + c[9], ba[1] + c[10], ba[2] + c[11])
        self._bw = (bw[0] + c[12], bw[1] + c[13], bw[2] + c[14])
        # Reset: the other states reset with identity, the orientation with reset_jacobian J, so
        # P <- G P G^T with G = I but for its orientation block: J applied to those rows and columns.
        J = reset_jacobian(dth)
        P_post[TH_IDX, :] = np.dot(J, P_post[TH_IDX, :])
        P_post[:, TH_IDX] = np.dot(P_post[:, TH_IDX], J.T)
        self._P = 0.5 * (P_post + P_post.T)

        self._last_accepted = True
        self._steps_since_update = 0
        if self._history is not None:
            nominal = self.nominal
            if self._history and self._history[-1][0] == self._step:
                rec = self._history[-1]
                rec[4], rec[5] = nominal, self._P
                rec[6] = dx[:N_CORE] if rec[6] is None else rec[6] + dx[:N_CORE]
            else:  # an update before any predict: no transition into this step
                self._history.append([self._step, None, nominal, P[:N_CORE, :N_CORE].copy(), nominal, self._P,
                                      dx[:N_CORE]])
        return UpdateResult(True, nis, dof)

    # ------------------------------------------------------------------------------------------------
    # Read-out
    # ------------------------------------------------------------------------------------------------
    @property
    def position_m(self) -> np.ndarray:
        return np.array(self._p)

    @property
    def velocity_mps(self) -> np.ndarray:
        return np.array(self._v)

    @property
    def R_global_sensor(self) -> np.ndarray:
        return np.array(self._R)

    @property
    def quat_global_sensor(self) -> np.ndarray:
        """(w, x, y, z), sensor-to-global."""
        return quat_from_matrix(self._R)

    @property
    def acc_bias_mps2(self) -> np.ndarray:
        return np.array(self._ba)

    @property
    def gyr_bias_radps(self) -> np.ndarray:
        return np.array(self._bw)

    @property
    def nominal(self) -> NominalState:
        return NominalState(np.array(self._p), np.array(self._v), np.array(self._R), np.array(self._ba),
                            np.array(self._bw))

    @property
    def covariance(self) -> np.ndarray:
        """The error-state covariance (n x n) as the next measurement sees it: the core's (15x15, see
        :attr:`core_covariance`) and the magnetic states' default R, uncorrelated (Eq. 15-16)."""
        P = np.zeros((self.n, self.n))
        P[:N_CORE, :N_CORE] = self._P
        P[N_CORE:, N_CORE:] = self._mag_cov_default
        return P

    @property
    def core_covariance(self) -> np.ndarray:
        """The covariance of the 15 core error states (p, v, dtheta, b_a, b_w), a copy."""
        return self._P.copy()

    @property
    def pose_covariance(self) -> np.ndarray:
        """6x6 over (position m, orientation error rad as a global rotation vector): the Pose's."""
        return self._P.take(_POSE_FLAT).reshape(6, 6)

    def pose(
        self,
        segment: str,
        index: int,
        quat_global_source,
        *,
        flags: PoseFlags = PoseFlags.NONE,
        host_time_ns: int = 0,
    ) -> Pose:
        """The current estimate as the tracker's output record for sample ``index``.

        quat_global_source: the source orientation Phi (w, x, y, z) at this sample, for the position in
        the source frame (Phi^T p). Adds PREDICTION_ONLY before the first accepted update and
        UPDATE_REJECTED after a gate rejection; the caller adds the others (gaps, missing fixes ...).
        """
        R_gm = _rotation_matrix(quat_global_source, "quat_global_source")
        if self._steps_since_update is None:
            flags |= PoseFlags.PREDICTION_ONLY
            since = float("inf")
        else:
            since = self._steps_since_update / self.rate_hz
        if self._last_accepted is False:
            flags |= PoseFlags.UPDATE_REJECTED
        return Pose(
            segment=segment,
            index=int(index),
            time_s=int(index) / self.rate_hz,
            position_m=np.array(self._p),
            position_source_m=R_gm.T @ np.array(self._p),
            velocity_mps=np.array(self._v),
            quat_global_sensor=self.quat_global_sensor,
            quat_global_source=Rotation.from_matrix(R_gm).as_quat(scalar_first=True),
            covariance=self.pose_covariance,
            since_magnetic_s=since,
            innovation_nis=self._last_nis,
            flags=flags,
            host_time_ns=host_time_ns,
        )

    @property
    def step(self) -> int:
        """Predicts done since construction."""
        return self._step

    @property
    def steps_since_update(self) -> int | None:
        """Samples since the last accepted update; None before the first."""
        return self._steps_since_update

    @property
    def last_nis(self) -> float:
        """NIS of the last update tried (accepted or not); NaN before any."""
        return self._last_nis

    @property
    def last_accepted(self) -> bool | None:
        return self._last_accepted

    @property
    def rejected_updates(self) -> int:
        return self._rejected

    @property
    def history(self) -> tuple[StepRecord, ...]:
        """The stored steps, oldest first (empty unless ``options.store_history``)."""
        if self._history is None:
            return ()
        return tuple(StepRecord(*rec) for rec in self._history)
