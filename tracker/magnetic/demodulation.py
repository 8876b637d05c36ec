"""Pulse demodulation: the field of each coil at one sensor, from its magnetometer and gyroscope samples.

The model, per pulse cycle, in the sensor frame at the cycle's reference sample (the gyroscope turns
every sample into that frame, so the earth field is one constant vector there):

    y_i = Q_i m_i = b + d (t_i - t_ref) + sum_k A_k g_k(t_i) + noise

m_i the magnetometer sample (T), Q_i the rotation sensor(t_i) -> sensor(t_ref) integrated from the
gyroscope, b the earth field, d an optional linear drift (residual gyro bias, slow disturbances),
A_k the field of pulse k (the unknowns) and g_k(t) the pulse's shape as the magnetometer sees it: the
coil current's exponential rise (L/R) passed through the magnetometer's first-order lag (10 Hz, tau
15.9 ms). Fitting that shape instead of averaging "settled" samples removes the bias a 60 ms pulse
leaves (1 - exp(-60/15.9) = 97.7 % at the last sample) and the tail of one pulse in the next (8 % at
40 ms). Used samples: during each pulse from ``settle_s`` after switch-on (for a pulse too short
for it, from the first instant after switch-on: MagneticOptions.settle_for_pulse_s), and the pulse-off samples
before the cycle's first pulse and after the last pulse has decayed (the baseline on both sides),
with ``gap_samples`` also those between the pulses. Linear least squares, one design matrix for the
three axes; cov(A_k) = sigma^2 [(X^T X)^-1]_kk I.

The gyroscope's white noise makes the rotated baseline a random walk across the earth field: a turning
sensor's 49 uT turned by the walk's ~0.3 mrad over a cycle is ~15 nT, several times the paper
profile's 3 nT per pulse. With ``walk_weighting`` the fit is generalised least squares under that
walk's covariance (``_walk_weighted_fit``): each pulse's baseline then comes mostly from the samples
next to it, which with ``gap_samples`` lie 40 ms either side instead of up to 0.3 s away.

Derivation of g (s = time since switch-on, r = coil L/R, m = magnetometer tau; x = current / I):
    on:  x = 1 - e^(-s/r),  m y' = x - y, y(0) = 0  ->  y = 1 - (m e^(-s/m) - r e^(-s/r)) / (m - r)
    off (s' = time since switch-off, x0 = x(D), y0 = y(D)):  x = x0 e^(-s'/r),
         y = C e^(-s'/r) + (y0 - C) e^(-s'/m),  C = x0 r / (r - m)
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import IntFlag

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.samples import BusSample, PulseEvent, PulseSchedule, ScheduleArmed, rise_mean_factor
from tracker.magnetic.options import MagneticOptions
from tracker.so3 import cross3


class PulseFlags(IntFlag):
    NONE = 0
    SATURATED = 1  # a sample of the pulse clipped at the magnetometer's range
    TOO_FEW_SAMPLES = 2  # fewer than options.min_on_samples usable samples during the pulse
    BASELINE_UNSTABLE = 4  # the earth-field baseline drifted or scattered beyond its limits
    NONFINITE_INPUT = 8  # NaN / inf samples in the cycle (dropped; informational if enough remain)
    COIL_FAILED = 16  # the board reported no current (open coil) or a fault for this coil
    BASELINE_MISSING = 32  # no baseline samples on either side of the cycle
    BASELINE_ONE_SIDED = 64  # baseline from one side only (no drift term); informational
    EVENT_MISSING = 128  # the schedule says the coil fired but no PulseEvent came; modelled, not used
    COIL_SILENT = 256  # the board reported the pulse, but its field is far below the predicted one
    PROVISIONAL = 512  # an early estimate from the cycle so far (MagneticOptions.early_pulses); informational


UNUSABLE_PULSE = (
    PulseFlags.SATURATED
    | PulseFlags.TOO_FEW_SAMPLES
    | PulseFlags.BASELINE_UNSTABLE
    | PulseFlags.COIL_FAILED
    | PulseFlags.BASELINE_MISSING
    | PulseFlags.EVENT_MISSING
    | PulseFlags.COIL_SILENT
)


@dataclass(frozen=True)
class PulseField:
    """The field of coil ``coil`` at one sensor during one pulse.

    ``field_T`` is in the sensor frame at sample ``index`` (the sample nearest the pulse's middle;
    ``time_s`` is the exact middle on the sample clock). ``field_cycle_T`` is the same vector in the
    sensor frame at the cycle's reference sample ``cycle_index`` (so the three pulses of a cycle share
    one frame for the 6-DOF fix). ``current_a`` is the coil's plateau current, the amplitude the pulse
    shape is normalised to: the board's measured mean over the on-time corrected for the current's rise
    (``plateau_current_a``), or the schedule's set-point for a modelled missing event (0: unknown / open).
    """

    coil: int
    cycle: int
    index: int
    time_s: float
    field_T: np.ndarray  # (3,)
    cov_T2: np.ndarray  # (3, 3)
    n_used: int
    flags: PulseFlags = PulseFlags.NONE
    current_a: float = 0.0
    field_cycle_T: np.ndarray | None = None
    cycle_index: int | None = None

    @property
    def ok(self) -> bool:
        return not (self.flags & UNUSABLE_PULSE) and bool(np.all(np.isfinite(self.field_T)))


def plateau_current_a(mean_current_a: float, duration_s: float, rise_tau_s: float) -> float:
    """The plateau current of a pulse whose board reports the mean over its on-time (A).

    The demodulator's A_k is the field at the plateau; scaling the coil model by the mean instead
    shortens every range by a third of the shortfall: a 60 ms pulse with r = 0.5 ms reports 0.8 % less
    current than flows, 0.3 % of range, 1.2 mm at 45 cm (the still fixes of the noiseless arm abduction).
    """
    if mean_current_a <= 0:
        return float(mean_current_a)
    return float(mean_current_a) / rise_mean_factor(duration_s, rise_tau_s)


def pulse_shape(t_s: np.ndarray, t_on_s: float, duration_s: float, options: MagneticOptions) -> np.ndarray:
    """g(t): the magnetometer's response to a unit pulse of the coil current (see the module notes)."""
    t = np.asarray(t_s, dtype=float)
    m, r = options.mag_lag_tau_s, options.coil_rise_tau_s
    if m > 0 and r > 0 and abs(m - r) < 1e-6 * m:
        r = m * (1.0 - 1e-4)  # the equal-tau limit, approached; error O(1e-4 * (s/m)^2 e^(-s/m))

    def exp_neg(s, tau):
        return np.exp(-np.clip(s, 0.0, None) / tau) if tau > 0 else np.zeros_like(s)

    def rise(s):
        if m <= 0:
            return 1.0 - exp_neg(s, r)
        if r <= 0:
            return 1.0 - exp_neg(s, m)
        return 1.0 - (m * exp_neg(s, m) - r * exp_neg(s, r)) / (m - r)

    s = t - t_on_s
    d = float(duration_s)
    on = rise(s)
    x0 = 1.0 - (np.exp(-d / r) if r > 0 else 0.0)
    y0 = float(rise(np.array(d)))
    s_off = s - d
    if m <= 0:
        off = x0 * exp_neg(s_off, r)
    elif r <= 0:
        off = y0 * exp_neg(s_off, m)
    else:
        c = x0 * r / (r - m)
        off = c * exp_neg(s_off, r) + (y0 - c) * exp_neg(s_off, m)
    return np.where(s < 0, 0.0, np.where(s < d, on, off))


def _rotations_to_ref(idx: np.ndarray, gyr: np.ndarray, ref_pos: int, rate_hz: float) -> np.ndarray:
    """Q_i (n, 3, 3): maps a vector in the sensor frame at sample i into the frame at sample ref_pos.

    Sensor-to-world orientation obeys R' = R [w]x, so over one step R_(i+1) = R_i Exp(w dt), with w the
    mean of the two rates (trapezoid); then Q_i = R_ref^T R_i.
    """
    n = len(idx)
    dt = np.diff(idx) / rate_hz
    w = 0.5 * (gyr[1:] + gyr[:-1])
    steps = Rotation.from_rotvec(w * dt[:, None]).as_matrix() if n > 1 else np.zeros((0, 3, 3))
    # prefix products R_i = steps_0 ... steps_(i-1) by doubling (Hillis-Steele): log2(n) batched
    # products instead of n single ones; the same products in another association (rounding only)
    r_abs = np.empty((n, 3, 3))
    r_abs[0] = np.eye(3)
    r_abs[1:] = steps
    shift = 1
    while shift < n:
        r_abs[shift:] = r_abs[:-shift] @ r_abs[shift:]
        shift *= 2
    return np.einsum("ji,njk->nik", r_abs[ref_pos], r_abs)


def _rotation_lag_term(t, gyr, mag_T, q_rot, tau):
    """The part of the rotated samples that the lag makes of the rotation itself.

    The lag acts in the turning sensor frame: m' = (x - m) / tau with x = R^T b. In the reference
    frame z = Q m: z' = Q [w]x m + Q m' = (Q x - z) / tau + Q (w x m), i.e. z = lag(Q x + tau u) with
    u = Q (w x m) known from the data. So z - lag(tau u) = lag(Q x) is the model the fit expects
    (constant earth field plus lagged pulses). lag(tau u) is integrated over the samples with the
    exact first-order update for an input linear between samples, started in steady state.
    """
    # w x m per sample, written out (numpy's cross costs more than the rest of this function)
    wxm = np.empty_like(mag_T)
    wxm[:, 0] = gyr[:, 1] * mag_T[:, 2] - gyr[:, 2] * mag_T[:, 1]
    wxm[:, 1] = gyr[:, 2] * mag_T[:, 0] - gyr[:, 0] * mag_T[:, 2]
    wxm[:, 2] = gyr[:, 0] * mag_T[:, 1] - gyr[:, 1] * mag_T[:, 0]
    u = np.einsum("nij,nj->ni", q_rot, wxm) * tau
    if len(t) < 2:
        return u.copy()
    # The per-step update c_i = e_i c_(i-1) + v_i, e_i = exp(-h_i / tau), v_i = (1 - e_i) u_(i-1) +
    # c2_i (u_i - u_(i-1)), c2_i = 1 - tau / h_i (1 - e_i), c_0 = u_0, unrolled: c_i = sum_(j <= i)
    # exp(-(t_i - t_j) / tau) v_j (v_0 = u_0, the products of e telescope). One small matrix
    # product instead of a Python loop over the samples (~0.4 ms per cycle); equal to rounding.
    h = np.diff(t)
    e = np.exp(-h / tau)
    c2 = 1.0 - tau / h * (1.0 - e)
    v = np.empty_like(u)
    v[0] = u[0]
    v[1:] = (1.0 - e)[:, None] * u[:-1] + (u[1:] - u[:-1]) * c2[:, None]
    lag = t[:, None] - t[None, :]
    decay = np.tril(np.exp(-np.maximum(lag, 0.0) / tau))
    return decay @ v


def walk_weights(idx: np.ndarray, ref_pos: int, rate_hz: float) -> np.ndarray:
    """W (n, n): the angle the gyro rotation of _rotations_to_ref accumulates from the reference sample
    to sample i is sum_j W_ij w_j (w_j the rate samples, rad/s; small angles), i.e. the trapezoid
    steps h (w_s + w_(s+1)) / 2, with the sign of the direction from the reference (W_ref = 0)."""
    n = len(idx)
    h = np.diff(np.asarray(idx, dtype=float)) / rate_hz
    # step s (samples s, s + 1) adds h_s / 2 to columns s and s + 1 of every row it lies between the
    # reference and: column j gets a_j = h_j / 2 (step j) and b_j = h_(j-1) / 2 (step j - 1). Built
    # with masks (no loop over rows); the same sums, bit for bit (halving is exact).
    a = np.zeros(n)
    a[:-1] = 0.5 * h
    b = np.zeros(n)
    b[1:] = 0.5 * h
    i = np.arange(n)[:, None]
    j = np.arange(n)[None, :]
    fwd = (i > ref_pos) & (j >= ref_pos)
    bwd = (i < ref_pos) & (j <= ref_pos)
    forward = a * (fwd & (j < i)) + b * (fwd & (j > ref_pos) & (j <= i))
    backward = a * (bwd & (j >= i) & (j < ref_pos)) + b * (bwd & (j > i))
    return forward - backward


def _walk_weighted_fit(idx, ref_pos, use, x, y, b_vec, options):
    """Generalised least squares of the cycle's fit under the gyroscope's random walk (walk_weighting).

    The rotated sample i is y_i = Exp(-dtheta_i) (b + pulses) + noise, dtheta_i the gyro's white noise
    (sigma_g per sample) integrated by the same trapezoid steps as the rotations, from the reference
    sample to i: dtheta_i = sum_j W_ij n_j, cov(dtheta_i, dtheta_j) = sigma_g^2 (W W^T)_ij I. Its effect
    b x dtheta_i lies across the earth field b: in a basis (u1, u2 across b, u3 along b) the three
    components are independent, across b with covariance sigma_m^2 I + |b|^2 sigma_g^2 W W^T, along b
    sigma_m^2 I. So one design matrix, two weightings. ``x`` (m, p) and ``y`` (m, 3) are the used
    rows, ``b_vec`` the ordinary fit's baseline (T). Returns (beta (p, 3), cov (p, 3, 3)) in the
    reference frame, or None when the weighting cannot be formed (then the ordinary fit stands).
    """
    from scipy.linalg import cho_factor, cho_solve

    b_norm = float(np.linalg.norm(b_vec))
    if not (np.isfinite(b_norm) and b_norm > 0):
        return None
    w_used = walk_weights(idx, ref_pos, options.rate_hz)[use]
    sigma2 = options.mag_noise_T**2
    m = len(y)
    cov_across = sigma2 * np.eye(m) + (b_norm * options.gyr_noise_radps) ** 2 * (w_used @ w_used.T)
    u3 = np.asarray(b_vec, dtype=float) / b_norm
    helper = np.eye(3)[int(np.argmin(np.abs(u3)))]
    u1 = cross3(u3, helper)  # np.cross costs ~60 us for one pair
    u1 /= np.linalg.norm(u1)
    u2 = cross3(u3, u1)
    basis = np.stack([u1, u2, u3], axis=1)  # columns: across, across, along b
    yu = y @ basis
    try:
        factor = cho_factor(cov_across, lower=True, check_finite=False)  # finite: built from checked data
        wx = cho_solve(factor, x, check_finite=False)  # Sigma^-1 X
        info_across = x.T @ wx
        cov_a = np.linalg.inv(info_across)
        beta_a = cov_a @ (wx.T @ yu[:, :2])
        info_along = x.T @ x
        cov_b = np.linalg.inv(info_along)
        beta_b = cov_b @ (x.T @ yu[:, 2])
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not (np.isfinite(beta_a).all() and np.isfinite(beta_b).all()):
        return None
    beta_u = np.column_stack([beta_a, beta_b])  # (p, 3) in the basis
    var_a = np.diag(cov_a)
    var_b = np.diag(cov_b) * sigma2
    cov = np.einsum("ik,pk,jk->pij", basis, np.column_stack([var_a, var_a, var_b]), basis)
    return beta_u @ basis.T, cov


def demodulate_cycle(
    index: np.ndarray,
    gyr_radps: np.ndarray,
    mag_norm: np.ndarray,
    pulses: Sequence[PulseEvent],
    options: MagneticOptions | None = None,
    missing: Sequence[PulseEvent] = (),
) -> list[PulseField]:
    """The fields of the pulses of one cycle from one sensor's samples (pure; never raises on bad data).

    ``index`` (n,) sample indices (increasing), ``gyr_radps`` (n, 3), ``mag_norm`` (n, 3) in units of
    the earth field. ``pulses``: the cycle's PulseEvents. ``missing``: pulses the schedule says fired
    but no event reported (their shape is modelled so they do not bias the rest; flagged, not used).
    The samples should span from ``baseline_pre_s`` before the first pulse to ``decay_s +
    baseline_post_s`` after the last one.
    """
    options = options or MagneticOptions()
    rate = options.rate_hz
    idx = np.asarray(index, dtype=np.int64).reshape(-1)
    gyr = np.asarray(gyr_radps, dtype=float).reshape(-1, 3)
    mag = np.asarray(mag_norm, dtype=float).reshape(-1, 3)
    n = min(len(idx), len(gyr), len(mag))
    idx, gyr, mag = idx[:n], gyr[:n], mag[:n]
    order = np.argsort(idx, kind="stable")
    idx, gyr, mag = idx[order], gyr[order], mag[order]
    valid = [p for p in pulses if p.coil in (0, 1, 2) and p.duration_s > 0]
    valid_missing = [p for p in missing if p.coil in (0, 1, 2) and p.duration_s > 0]
    events = valid + valid_missing
    is_missing = [False] * len(valid) + [True] * len(valid_missing)
    if not events:
        return []
    t_on = np.array([p.start_index / rate for p in events])
    t_off = t_on + np.array([p.duration_s for p in events])
    t_mid = 0.5 * (t_on + t_off)
    first_on, last_off = float(t_on.min()), float(t_off.max())
    cycle_time = 0.5 * (first_on + last_off)
    common = PulseFlags.NONE

    t = idx / rate
    finite_mag = np.all(np.isfinite(mag), axis=1)
    finite_gyr = np.all(np.isfinite(gyr), axis=1)
    if not (finite_mag.all() and finite_gyr.all()):
        common |= PulseFlags.NONFINITE_INPUT
    gyr = np.where(finite_gyr[:, None], gyr, 0.0)
    mag_clean = np.where(finite_mag[:, None], mag, 0.0)
    saturated = finite_mag & np.any(np.abs(mag_clean) >= options.saturation_norm, axis=1)
    good = finite_mag & ~saturated

    def current_of(p: PulseEvent, is_miss: bool) -> float:
        # a modelled missing event carries the schedule's set-point, already a plateau current
        return float(p.current_a) if is_miss else plateau_current_a(p.current_a, p.duration_s,
                                                                      options.coil_rise_tau_s)

    def nan_field(p, flags, is_miss, n_used=0):
        k_mid = int(round((p.start_index / rate + p.duration_s / 2) * rate))
        return PulseField(
            p.coil, p.cycle, k_mid, p.start_index / rate + p.duration_s / 2, np.full(3, np.nan),
            np.full((3, 3), np.nan), n_used, flags | (PulseFlags.EVENT_MISSING if is_miss else 0),
            current_of(p, is_miss), np.full(3, np.nan), int(round(cycle_time * rate)),
        )

    # which coils fire: an open coil (no current) contributes nothing and gets no regressor
    fired = [not (p.current_a <= 0 and not miss) for p, miss in zip(events, is_missing, strict=True)]
    on_masks = []
    for p, a, b in zip(events, t_on, t_off, strict=True):
        mask = (t >= a + options.settle_for_pulse_s(p.duration_s) - 1e-9) & (t < b - 1e-9)
        mask &= (idx >= p.start_index) & (idx < p.end_index)
        on_masks.append(mask)
    pre = good & (t < first_on - 1e-9) & (t >= first_on - options.baseline_pre_s - 1e-9)
    post_start = last_off + options.decay_s
    post = good & (t >= post_start - 1e-9) & (t < post_start + options.baseline_post_s - 1e-9)
    n_pre, n_post = int(pre.sum()), int(post.sum())
    gap = np.zeros(n, dtype=bool)
    if options.gap_samples:  # pulse-off samples between the pulses, past decay_s after a switch-off
        on_any = np.zeros(n, dtype=bool)
        for a, b in zip(t_on, t_off, strict=True):
            on_any |= (t >= a - 1e-9) & (t < b + options.decay_s - 1e-9)
        gap = good & (t > first_on) & (t < post_start - 1e-9) & ~on_any

    if n == 0 or (n_pre < options.min_baseline_samples and n_post < options.min_baseline_samples):
        return [
            nan_field(p, common | PulseFlags.BASELINE_MISSING | (0 if f else PulseFlags.COIL_FAILED), miss)
            for p, f, miss in zip(events, fired, is_missing, strict=True)
        ]
    drift = options.baseline_drift
    if n_pre < options.min_baseline_samples or n_post < options.min_baseline_samples:
        common |= PulseFlags.BASELINE_ONE_SIDED
        drift = False

    # rotation compensation into the frame of the sample nearest the cycle's middle
    ref_pos = int(np.argmin(np.abs(t - cycle_time)))
    # Still sensor: integrating its gyro only adds the gyro's random walk to the baseline. "Still" is
    # judged on the rotation itself, not the rate: the largest angle the sensor turns away from the
    # reference sample over the window, against rest_angle_sigma times that random walk. (A rate
    # threshold lets a slow turn through: 1 deg/s over a 0.6 s cycle turns a 49 uT earth field by
    # ~0.5 uT, a hundred times the paper profile's pulse noise.)
    compensate = False
    angle = 0.0
    if options.rotation_compensation and finite_gyr.any():
        dt = 1.0 / rate
        cum = np.cumsum(np.where(finite_gyr[:, None], gyr, 0.0), axis=0) * dt
        angle = float(np.max(np.linalg.norm(cum - cum[ref_pos], axis=1)))
        walk = options.gyr_noise_radps * dt * np.sqrt(max(n, 1))
        compensate = angle > max(options.rest_angle_sigma * walk, options.rest_angle_rad)
    if compensate:
        q_rot = _rotations_to_ref(idx, gyr, ref_pos, rate)
    else:
        q_rot = np.broadcast_to(np.eye(3), (n, 3, 3))
    y = np.einsum("nij,nj->ni", q_rot, mag_clean) * options.earth_field_T
    if compensate and options.mag_lag_tau_s > 0 and n > 1:
        y = y - _rotation_lag_term(t, gyr, mag_clean * options.earth_field_T, q_rot, options.mag_lag_tau_s)

    pulse_flags = []
    use = pre | post | gap
    for mask, f in zip(on_masks, fired, strict=True):
        fl = common
        if not f:
            fl |= PulseFlags.COIL_FAILED
        if np.any(mask & saturated):
            fl |= PulseFlags.SATURATED
        sel = mask & good
        if options.max_on_samples is not None and sel.sum() > options.max_on_samples:
            keep = np.flatnonzero(sel)[-options.max_on_samples:]
            sel = np.zeros_like(sel)
            sel[keep] = True
        if not (fl & PulseFlags.SATURATED):
            use |= sel
        n_on = int(sel.sum())
        if n_on < options.min_on_samples:
            fl |= PulseFlags.TOO_FEW_SAMPLES
        pulse_flags.append((fl, sel))

    cols = [np.ones(n)]
    names: list = ["b"]
    if drift:
        cols.append(t - t[ref_pos])
        names.append("d")
    col_of_event: dict[int, int] = {}
    for j, (p, a, f) in enumerate(zip(events, t_on, fired, strict=True)):
        if f:
            col_of_event[j] = len(cols)
            cols.append(pulse_shape(t, a, p.duration_s, options))
            names.append(j)
    x_all = np.stack(cols, axis=1)
    x = x_all[use]
    yy = y[use]
    out: list[PulseField] = []
    sigma2 = options.mag_noise_T**2
    with np.errstate(all="ignore"):
        xtx = x.T @ x
        # drop columns without support (e.g. a saturated pulse whose samples were all excluded) so
        # the rest stays determined; those pulses are flagged already
        support = np.abs(x).sum(axis=0) > 1e-6
        keep_cols = np.flatnonzero(support)
        try:
            xtx_k = xtx[np.ix_(keep_cols, keep_cols)]
            cov_k = np.linalg.inv(xtx_k)
            beta_k = cov_k @ (x[:, keep_cols].T @ yy)
            # condition number of the symmetric X^T X from its eigenvalues (np.linalg.cond's SVD
            # costs four times as much; the same ratio to rounding)
            eig = np.abs(np.linalg.eigvalsh(xtx_k)) if np.all(np.isfinite(xtx_k)) else np.array([np.nan])
            cond = eig.max() / eig.min() if eig.min() > 0 else np.inf
            if not np.all(np.isfinite(beta_k)) or not cond <= 1e12:
                raise np.linalg.LinAlgError("ill-conditioned")
        except np.linalg.LinAlgError:
            return [
                nan_field(p, fl | PulseFlags.TOO_FEW_SAMPLES, miss)
                for p, (fl, _), miss in zip(events, pulse_flags, is_missing, strict=True)
            ]
    beta = np.full((x.shape[1], 3), np.nan)
    beta[keep_cols] = beta_k
    var = np.full(x.shape[1], np.nan)
    var[keep_cols] = np.diag(cov_k) * sigma2
    cov3: dict[int, np.ndarray] | None = None  # per column: the 3x3 covariance of the walk-weighted fit
    if compensate and options.walk_weighting and options.gyr_noise_radps > 0:
        gls = _walk_weighted_fit(idx, ref_pos, use, x[:, keep_cols], yy, beta_k[0], options)
        if gls is not None:
            beta_k, cov3_k = gls
            beta[keep_cols] = beta_k
            cov3 = {int(c): cov3_k[j] for j, c in enumerate(keep_cols)}

    # baseline stability: the drift across the cycle, and the baseline samples' scatter
    resid = yy - x[:, keep_cols] @ beta_k
    base_rows = (pre | post)[use]
    base_rms = 0.0
    if base_rows.any():
        base_rms = float(np.sqrt(np.mean(np.sum(resid[base_rows] ** 2, axis=1) / 3.0)))
    change = 0.0
    if drift:
        span = (post_start + options.baseline_post_s) - (first_on - options.baseline_pre_s)
        change = float(np.linalg.norm(beta[1]) * span)
    noise2 = options.mag_noise_T**2
    if compensate:  # the gyro's random walk scatters the rotated baseline too (bridge variance at most n/4)
        n_span = (post_start + options.baseline_post_s - first_on + options.baseline_pre_s) * rate
        noise2 += float(beta[0] @ beta[0]) * (options.gyr_noise_radps / rate) ** 2 * n_span / 4.0
    max_rms_T = options.baseline_max_rms_sigma * np.sqrt(noise2)
    if change > options.baseline_max_change_T or base_rms > max_rms_T:
        common_unstable = PulseFlags.BASELINE_UNSTABLE
    else:
        common_unstable = PulseFlags.NONE

    cycle_index = int(idx[ref_pos])
    for j, (p, (fl, sel), miss) in enumerate(zip(events, pulse_flags, is_missing, strict=True)):
        fl |= common_unstable
        if miss:
            fl |= PulseFlags.EVENT_MISSING
        col = col_of_event.get(j)
        if col is None or not np.isfinite(var[col]) or (fl & PulseFlags.TOO_FEW_SAMPLES):
            out.append(nan_field(p, fl, False, int(sel.sum())))
            continue
        a_cyc = beta[col]
        cov_cyc = np.eye(3) * var[col] if cov3 is None else cov3[col]
        if compensate and options.gyr_noise_radps > 0 and cov3 is None:
            # the gyro's random walk between the baseline and this pulse turns the earth field b by an
            # angle error of variance ~ (sigma_g dt)^2 n_bridge, n_bridge = steps from the nearer
            # end of the window (a Brownian bridge: n_a n_b / (n_a + n_b)); its effect is b x dtheta
            n_a = max((t_mid[j] - (first_on - options.baseline_pre_s)) * rate, 0.0)
            n_b = max((post_start + options.baseline_post_s - t_mid[j]) * rate, 0.0)
            var_theta = (options.gyr_noise_radps / rate) ** 2 * (n_a * n_b / max(n_a + n_b, 1.0))
            b_vec = beta[0]
            cov_cyc = cov_cyc + var_theta * (float(b_vec @ b_vec) * np.eye(3) - np.outer(b_vec, b_vec))
        if compensate and options.mag_calibration_rel_std > 0:
            # what the magnetometer's calibration leaves (scale, non-orthogonality, hard iron, its
            # alignment with the gyroscope) turns with the sensor instead of staying with the earth
            # field: an error of about cal |b| times the angle turned over the window, per pulse
            cal_T = options.mag_calibration_rel_std * float(np.linalg.norm(beta[0])) * angle
            cov_cyc = cov_cyc + np.eye(3) * cal_T**2 / 3.0
        pos = int(np.argmin(np.abs(t - t_mid[j])))
        q_i = q_rot[pos]  # sensor(at pulse) -> sensor(at ref)
        a_pulse = q_i.T @ a_cyc
        out.append(
            PulseField(
                p.coil, p.cycle, int(idx[pos]), float(t_mid[j]), a_pulse, q_i.T @ cov_cyc @ q_i,
                int(sel.sum()), fl, current_of(p, miss), a_cyc, cycle_index,
            )
        )
    return out


def demodulate_pulse(
    index: np.ndarray,
    gyr_radps: np.ndarray,
    mag_norm: np.ndarray,
    pulse: PulseEvent,
    options: MagneticOptions | None = None,
) -> PulseField:
    """One pulse alone: its samples plus the pulse-off samples on both sides (see demodulate_cycle)."""
    return demodulate_cycle(index, gyr_radps, mag_norm, [pulse], options)[0]


_TRIM_EVERY = 32  # samples between trims of the demodulator's sample buffer


class PulseDemodulator:
    """Streaming demodulation for one remote sensor: feed samples and pulse events, get PulseFields.

    A cycle is demodulated (all its pulses at once) when its post-pulse baseline has arrived: samples up
    to ``decay_s + baseline_post_s`` after its last pulse, and either all of its pulses' events, a
    later cycle's event, or samples a whole cycle past its first pulse. With the schedule known
    (``arm``), pulses the schedule fired but no event reported are modelled and flagged EVENT_MISSING.
    Deterministic: the output depends only on the sequence of inputs.
    """

    def __init__(self, options: MagneticOptions | None = None, pulses_per_cycle: int = 3,
                 cycle_period_s: float = 0.6) -> None:
        self.options = options or MagneticOptions()
        self.options.validate()
        self.pulses_per_cycle = pulses_per_cycle
        self.cycle_period_s = cycle_period_s
        self._idx: list[int] = []
        self._gyr: list[np.ndarray] = []
        self._mag: list[np.ndarray] = []
        self._pending: dict[int, list[PulseEvent]] = {}
        self._window_end: dict[int, tuple[int, float]] = {}  # cycle -> (events seen, window end s)
        self._since_trim = 0
        self._failed_coils: set[int] = set()
        self._armed: ScheduleArmed | None = None
        self._done_cycles: set[int] = set()
        self._early_done: dict[int, set[int]] = {}  # cycle -> slots given out early
        self.last_index: int | None = None

    # ---- inputs --------------------------------------------------------------------------------------
    def arm(self, armed: ScheduleArmed) -> None:
        self._armed = armed
        self._window_end.clear()
        self.pulses_per_cycle = len(armed.schedule.order)
        self.cycle_period_s = armed.schedule.period_s

    def coil_failed(self, coil: int, failed: bool = True) -> None:
        """A coil reported failed (CoilFault): its pulses are flagged COIL_FAILED until cleared."""
        (self._failed_coils.add if failed else self._failed_coils.discard)(coil)

    def add_bus_sample(self, sample: BusSample, row: int) -> list[PulseField]:
        return self.add_sample(sample.index, sample.gyr_radps[row], sample.mag_norm[row])

    def add_sample(self, index: int, gyr_radps: np.ndarray, mag_norm: np.ndarray) -> list[PulseField]:
        index = int(index)
        if self.last_index is not None and index <= self.last_index:
            return []  # duplicate or out of order: the clock only goes forward
        self.last_index = index
        self._idx.append(index)
        self._gyr.append(np.asarray(gyr_radps, dtype=float).reshape(3))
        self._mag.append(np.asarray(mag_norm, dtype=float).reshape(3))
        return self._emit_ready()

    def would_demodulate(self, index: int) -> bool:
        """Whether add_sample(index, ...) would finish a cycle (and cost its demodulation, ~1 ms):
        the pipeline spreads that work over samples when several demodulators finish together."""
        if not self._pending or (self.last_index is not None and int(index) <= self.last_index):
            return False
        last = self.last_index
        self.last_index = int(index)
        try:
            return any(self._ready(cycle) or self._early_slots(cycle) for cycle in self._pending)
        finally:
            self.last_index = last

    def add_pulse(self, event: PulseEvent) -> list[PulseField]:
        if event.cycle in self._done_cycles:
            return []
        self._pending.setdefault(int(event.cycle), []).append(event)
        return self._emit_ready()

    def flush(self) -> list[PulseField]:
        """End of stream: demodulate every pending cycle with what arrived."""
        out = []
        for cycle in sorted(self._pending):
            out += self._demodulate(cycle)
        return out

    # ---- internals -----------------------------------------------------------------------------------
    def _last_off_s(self, events: list[PulseEvent]) -> float:
        return max(p.start_index / self.options.rate_hz + p.duration_s for p in events)

    def _expected_missing(self, cycle: int, events: list[PulseEvent]) -> list[PulseEvent]:
        if self._armed is None:
            return []
        sched: PulseSchedule = self._armed.schedule
        have = {p.slot for p in events}
        out = []
        for slot, coil in enumerate(sched.order):
            if slot in have:
                continue
            start = sched.pulse_start(self._armed.start_index, cycle, slot)
            out.append(PulseEvent(coil, cycle, slot, start, start + sched.pulse_samples, sched.pulse_s,
                                  sched.current_a[coil]))
        return out

    def _ready(self, cycle: int) -> bool:
        events = self._pending[cycle]
        if self.last_index is None:
            return False
        o = self.options
        t_last = self.last_index / o.rate_hz
        # the end of the cycle's window, recomputed only when its events change (this runs per sample)
        known = self._window_end.get(cycle)
        if known is None or known[0] != len(events):
            all_events = events + self._expected_missing(cycle, events)
            known = (len(events), self._last_off_s(all_events) + o.decay_s + o.baseline_post_s)
            self._window_end[cycle] = known
        if t_last < known[1] - 1.5 / o.rate_hz:
            return False
        if len(events) >= self.pulses_per_cycle or self._armed is not None:
            return True
        later = any(c > cycle for c in self._pending)
        first_on = min(p.start_index for p in events) / o.rate_hz
        return later or t_last >= first_on + self.cycle_period_s

    def _emit_ready(self) -> list[PulseField]:
        out: list[PulseField] = []
        for cycle in sorted(self._pending):
            if self._ready(cycle):
                out += self._demodulate(cycle)
            else:
                for slot in self._early_slots(cycle):
                    out += self._demodulate_early(cycle, slot)
        self._trim()
        return out

    def _early_slots(self, cycle: int) -> list[int]:
        """The slots of a pending cycle whose early estimate is due (MagneticOptions.early_pulses):
        their event came, and the samples up to the next pulse's switch-on have arrived. The last
        slot has none: its post-pulse baseline completes the cycle itself."""
        armed = self._armed
        if not self.options.early_pulses or armed is None or self.last_index is None:
            return []
        sched = armed.schedule
        done = self._early_done.get(cycle, ())
        out = []
        for p in self._pending[cycle]:
            k = p.slot
            if k in done or not 0 <= k < len(sched.order) - 1 or p.current_a <= 0:
                continue
            if self.last_index >= sched.pulse_start(armed.start_index, cycle, k + 1) - 1:
                out.append(k)
        return sorted(set(out))

    def _demodulate_early(self, cycle: int, slot: int) -> list[PulseField]:
        """Pulse ``slot`` of a cycle not yet complete, from the cycle so far: the baseline before its
        first pulse, its pulses up to this one, and the pulse-off samples after it up to the next
        switch-on as the post-pulse baseline (flagged PROVISIONAL). Why: the whole cycle is known
        only after its last pulse; a filter that waits for it predicts up to 0.3 s longer on the
        inertial sensors alone. The cycle's own demodulation follows as before."""
        self._early_done.setdefault(cycle, set()).add(slot)
        armed = self._armed
        sched = armed.schedule
        by_slot: dict[int, PulseEvent] = {}
        for p in self._pending[cycle]:
            if p.slot <= slot:
                by_slot[p.slot] = p
        events = [by_slot[s] for s in sorted(by_slot)]
        missing = [p for p in self._expected_missing(cycle, events) if p.slot <= slot]
        fields = self._fit(events, missing, sched.pulse_start(armed.start_index, cycle, slot + 1) - 1)
        coil = by_slot[slot].coil
        out = []
        for f in fields:
            if f.coil != coil:
                continue
            flags = f.flags | PulseFlags.PROVISIONAL
            if f.coil in self._failed_coils:
                flags |= PulseFlags.COIL_FAILED
            out.append(replace(f, flags=flags))
        return out

    def _fit(self, events: list[PulseEvent], missing: list[PulseEvent], hi: float) -> list[PulseField]:
        """demodulate_cycle on the buffered samples from the baseline before the first pulse to
        sample index ``hi``."""
        o = self.options
        lo = min(p.start_index for p in events + missing) - o.baseline_pre_s * o.rate_hz - 1
        # the indices only increase (add_sample): the window is one slice, and only it is converted
        # (the buffer holds about two cycles more than the window)
        a, b = bisect_left(self._idx, lo), bisect_right(self._idx, hi)
        return demodulate_cycle(
            np.asarray(self._idx[a:b], dtype=np.int64),
            np.asarray(self._gyr[a:b], dtype=float).reshape(-1, 3),
            np.asarray(self._mag[a:b], dtype=float).reshape(-1, 3),
            events,
            o,
            missing,
        )

    def _demodulate(self, cycle: int) -> list[PulseField]:
        events = self._pending.pop(cycle)
        self._window_end.pop(cycle, None)
        self._early_done.pop(cycle, None)
        self._done_cycles.add(cycle)
        if len(self._done_cycles) > 64:
            self._done_cycles = set(sorted(self._done_cycles)[-32:])
        # one event per coil (a repeated report replaces the earlier one)
        by_slot: dict[int, PulseEvent] = {}
        for p in events:
            by_slot[p.slot] = p
        events = [by_slot[s] for s in sorted(by_slot)]
        missing = self._expected_missing(cycle, events)
        o = self.options
        hi = self._last_off_s(events + missing) * o.rate_hz + (o.decay_s + o.baseline_post_s) * o.rate_hz + 1
        fields = self._fit(events, missing, hi)
        out = []
        for f in fields:
            if f.coil in self._failed_coils and not (f.flags & PulseFlags.COIL_FAILED):
                f = PulseField(f.coil, f.cycle, f.index, f.time_s, f.field_T, f.cov_T2, f.n_used,
                               f.flags | PulseFlags.COIL_FAILED, f.current_a, f.field_cycle_T, f.cycle_index)
            out.append(f)
        return out

    def _trim(self) -> None:
        """Keep the samples a pending or future cycle can still need (its pre-baseline and more)."""
        o = self.options
        if self.last_index is None:
            return
        self._since_trim += 1
        if self._since_trim < _TRIM_EVERY:  # the window selection ignores extra samples: trim in batches
            return
        self._since_trim = 0
        keep_s = 2.0 * self.cycle_period_s + o.baseline_pre_s + o.decay_s + o.baseline_post_s + 0.1
        lo = self.last_index - keep_s * o.rate_hz
        if self._pending:
            lo = min(lo, min(p.start_index for ev in self._pending.values() for p in ev)
                     - o.baseline_pre_s * o.rate_hz - 2)
        cut = bisect_left(self._idx, lo)
        if cut:
            del self._idx[:cut], self._gyr[:cut], self._mag[:cut]
