"""The physics of the three-coil source: the field of each coil at a point, in the source frame.

Used by the simulation (ground truth) and by the magnetic solver (measurement model), so both share
one formula. Two models:

- ``"loop"``: each coil is an ideal thin circular loop of ``turns`` turns and radius ``radius_m``
  (closed form in complete elliptic integrals). This is what a real small coil is, to first order.
- ``"dipole"``: each coil is a point dipole of moment m = N I pi a^2 (the far field of the loop).

Coil k's axis is column k of ``axes`` (unit vector in the source frame); all coils are centred on
the source origin. ``gain[k]`` scales coil k's field (a calibration factor: turns, area and current
sense errors all act as a gain on the moment). Units: metres, amperes, tesla.

Reference: Simpson, Lane, Immer, Youngquist, "Simple analytic expressions for the magnetic field of a
circular current loop", NASA TM (2001); Jackson, Classical Electrodynamics, 3rd ed., sec. 5.5 and 5.6.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.special import ellipe, ellipk

MU0_T_M_PER_A = 4e-7 * np.pi * (1.0 + 5.5e-10)  # CODATA 2018 vacuum permeability, T m / A

# Near the coil axis the exact loop formula's Brho bracket cancels to O(rho^2); below this fraction of
# the distance to the loop's centre scale we switch to the (exact to O(rho^4)) off-axis series.
_NEAR_AXIS_FRACTION = 1e-3
# Relative step of the central-difference Jacobian of the loop model, in units of the distance to the
# wire (the field's local length scale): truncation ~ step^2, round-off ~ eps / step; optimum ~ eps^(1/3).
_JACOBIAN_REL_STEP = 2e-5


def _loop_local(rho_m: np.ndarray, z_m: np.ndarray, a_m: float, n_turns_current: np.ndarray):
    """Field of a loop of radius a in the plane z = 0 at cylindrical (rho, z): returns (B_z, B_rho / rho).

    Returning B_rho / rho (finite on the axis) instead of B_rho lets the caller form the vector as
    B = B_z n + (B_rho / rho) rho_vec without dividing by rho.

    Exact formula (Simpson et al. 2001), with r^2 = rho^2 + z^2, alpha^2 = a^2 + r^2 - 2 a rho,
    beta^2 = a^2 + r^2 + 2 a rho, m = k^2 = 1 - alpha^2 / beta^2, C = mu0 N I / pi, and K, E the
    complete elliptic integrals of parameter m (scipy's convention):
        B_z   = C / (2 alpha^2 beta) [ (a^2 - r^2) E + alpha^2 K ]
        B_rho = C z / (2 alpha^2 beta rho) [ (a^2 + r^2) E - alpha^2 K ]
    Near the axis (rho -> 0) the B_rho bracket is O(rho^2) and cancels; there we use the off-axis
    expansion of an axisymmetric field from its on-axis value B0(z) (div B = 0, curl B = 0):
        B_z   = B0 - rho^2 / 4 B0'' + O(rho^4)
        B_rho = -rho / 2 B0' + rho^3 / 16 B0''' + O(rho^5)
    with s = a^2 + z^2 and B0 = mu0 N I a^2 / (2 s^1.5):
        B0'   = -3 mu0 N I a^2 z / (2 s^2.5)
        B0''  = 3 mu0 N I a^2 (4 z^2 - a^2) / (2 s^3.5)
        B0''' = 15 mu0 N I a^2 z (3 a^2 - 4 z^2) / (2 s^4.5)
    """
    a2 = a_m * a_m
    zz = z_m * z_m
    rho2 = rho_m * rho_m
    r2 = rho2 + zz
    s = a2 + zz
    near = rho2 < _NEAR_AXIS_FRACTION**2 * s
    any_near = bool(near.any())
    if any_near:  # the exact formula at a safe rho there, replaced by the series below
        rho_m = np.where(near, 1.0, rho_m)
        r2 = np.where(near, a2 + 1.0 + zz, r2)
    two_a_rho = 2.0 * a_m * rho_m
    alpha2 = a2 + r2 - two_a_rho
    beta2 = a2 + r2 + two_a_rho
    with np.errstate(divide="ignore", invalid="ignore"):
        m = 2.0 * two_a_rho / beta2  # = 1 - alpha^2 / beta^2, without its cancellation far away
        kk = ellipk(m)
        ee = ellipe(m)
        common = MU0_T_M_PER_A * n_turns_current / (2.0 * np.pi * alpha2 * np.sqrt(beta2))
        bz = common * ((a2 - r2) * ee + alpha2 * kk)
        g = common * z_m / (rho_m * rho_m) * ((a2 + r2) * ee - alpha2 * kk)
    if not any_near:
        return bz, g
    k0 = MU0_T_M_PER_A * n_turns_current * a2 / 2.0
    d2 = 3.0 * k0 * (4.0 * zz - a2) / s**3.5  # B0''
    d3 = 15.0 * k0 * z_m * (3.0 * a2 - 4.0 * zz) / s**4.5  # B0'''
    bz_series = k0 / s**1.5 - rho2 / 4.0 * d2
    g_series = 1.5 * k0 * z_m / s**2.5 + rho2 / 16.0 * d3  # -B0' / 2 + rho^2 / 16 B0'''
    return np.where(near, bz_series, bz), np.where(near, g_series, g)


class CoilSet:
    """Three coils at the source origin with axes ``axes[:, k]`` (source frame), gains and a model.

    ``field_T(r, k, I)`` is the field of coil k carrying current I at points r (source frame, metres),
    in tesla in the source frame. Everything is vectorised over the leading dimensions of r.
    """

    def __init__(
        self,
        turns: int = 50,
        radius_m: float = 0.0275,
        gain: tuple[float, float, float] | np.ndarray = (1.0, 1.0, 1.0),
        axes: np.ndarray | None = None,
        model: Literal["loop", "dipole"] = "loop",
    ) -> None:
        if turns <= 0 or not np.isfinite(radius_m) or radius_m <= 0:
            raise ValueError(f"CoilSet: turns ({turns}) and radius_m ({radius_m}) must be positive")
        if model not in ("loop", "dipole"):
            raise ValueError(f"CoilSet: model must be 'loop' or 'dipole', not {model!r}")
        gain_arr = np.asarray(gain, dtype=float).reshape(-1)
        if gain_arr.shape != (3,) or not np.all(np.isfinite(gain_arr)):
            raise ValueError(f"CoilSet: gain must be three finite numbers, got {gain!r}")
        axes_arr = np.eye(3) if axes is None else np.array(axes, dtype=float)
        if axes_arr.shape != (3, 3) or not np.all(np.isfinite(axes_arr)):
            raise ValueError(f"CoilSet: axes must be a finite 3x3 matrix (column k = coil k), got {axes!r}")
        norms = np.linalg.norm(axes_arr, axis=0)
        if np.any(norms < 1e-9):
            raise ValueError(f"CoilSet: coil axis columns must be non-zero, norms {norms}")
        self.turns = int(turns)
        self.radius_m = float(radius_m)
        self.gain = gain_arr
        self.axes = axes_arr / norms  # unit columns
        self.model = model

    def __repr__(self) -> str:
        return (
            f"CoilSet(turns={self.turns}, radius_m={self.radius_m}, gain={tuple(self.gain)}, "
            f"axes={self.axes.tolist()}, model={self.model!r})"
        )

    def with_model(self, model: Literal["loop", "dipole"]) -> CoilSet:
        """The same coils (gains, axes) under the other field model."""
        return CoilSet(self.turns, self.radius_m, self.gain, self.axes, model)

    # ---- moments ---------------------------------------------------------------------------------
    def moment_Am2(self, current_a: float | np.ndarray = 1.5) -> np.ndarray:
        """Nominal moment magnitude N I pi a^2 (no gain): 0.178 A m^2 for the paper's coils at 1.5 A."""
        return self.turns * np.asarray(current_a, dtype=float) * np.pi * self.radius_m**2

    def moment_vector_Am2(self, coil: int, current_a: float | np.ndarray = 1.5) -> np.ndarray:
        """Moment vector of coil k in the source frame (gain included), shape (..., 3)."""
        self._check_coil(coil)
        m = self.gain[coil] * self.moment_Am2(current_a)
        return m[..., None] * self.axes[:, coil]

    # ---- fields ----------------------------------------------------------------------------------
    def field_T(self, r_source_m: np.ndarray, coil: int, current_a: float | np.ndarray = 1.5) -> np.ndarray:
        """Field of coil ``coil`` at points ``r_source_m`` (..., 3) in the source frame, tesla, (..., 3).

        ``current_a`` broadcasts against the leading dimensions of r (e.g. one current per time step).
        """
        self._check_coil(coil)
        r = np.asarray(r_source_m, dtype=float)
        if r.shape[-1:] != (3,):
            raise ValueError(f"CoilSet.field_T: r_source_m must have shape (..., 3), got {r.shape}")
        current = np.asarray(current_a, dtype=float)
        n = self.axes[:, coil]
        if self.model == "dipole":
            # B = mu0 / (4 pi) (3 r (r . m) / |r|^5 - m / |r|^3)
            m_vec = self.moment_vector_Am2(coil, current)
            r2 = np.sum(r * r, axis=-1, keepdims=True)
            rm = np.sum(r * m_vec, axis=-1, keepdims=True)
            with np.errstate(divide="ignore", invalid="ignore"):
                return MU0_T_M_PER_A / (4 * np.pi) * (3.0 * r * rm / r2**2.5 - m_vec / r2**1.5)
        z = r @ n
        rho_vec = r - z[..., None] * n
        rho = np.linalg.norm(rho_vec, axis=-1)
        ni = self.gain[coil] * self.turns * current
        bz, g = _loop_local(rho, z, self.radius_m, ni)
        return bz[..., None] * n + g[..., None] * rho_vec

    def field_matrix_T(
        self, r_source_m: np.ndarray, current_a: tuple[float, float, float] | np.ndarray = (1.5, 1.5, 1.5)
    ) -> np.ndarray:
        """The 3x3 field matrix S (..., 3, 3): column k is the field of coil k at r (source frame).

        ``current_a`` is (3,) or (..., 3): the current of each coil.
        """
        cur = np.asarray(current_a, dtype=float)
        if cur.shape[-1:] != (3,):
            raise ValueError(f"CoilSet.field_matrix_T: current_a needs one value per coil, not {cur.shape}")
        if self.model == "dipole":
            return np.stack([self.field_T(r_source_m, k, cur[..., k]) for k in range(3)], axis=-1)
        r = np.asarray(r_source_m, dtype=float)
        return np.swapaxes(self._loop_fields_each(r[..., None, :], cur), -1, -2)

    def _loop_fields_each(self, r_m: np.ndarray, current_a: np.ndarray) -> np.ndarray:
        """Loop model, all coils in one evaluation: the field of coil k at ``r_m[..., k, :]`` for each k.

        r_m (..., 3, 3) [coil, xyz] (broadcast), current_a (..., 3) -> (..., 3, 3) [coil, xyz]. The
        solver and the tight update evaluate three coils at seven points per Jacobian; one vectorised
        call instead of 21 scalar ones is what makes a 6-DOF fix cost ~1 ms instead of ~25 ms.
        """
        n = self.axes.T  # (coil, xyz)
        z = np.sum(r_m * n, axis=-1)
        rho_vec = r_m - z[..., None] * n
        rho = np.sqrt(np.sum(rho_vec * rho_vec, axis=-1))
        bz, g = _loop_local(rho, z, self.radius_m, self.gain * self.turns * current_a)
        return bz[..., None] * n + g[..., None] * rho_vec

    # ---- Jacobians -------------------------------------------------------------------------------
    def jacobian_T_per_m(
        self, r_source_m: np.ndarray, coil: int, current_a: float | np.ndarray = 1.5
    ) -> np.ndarray:
        """d field / d r of coil ``coil`` at r: (..., 3, 3), element [i, j] = dB_i / dr_j (T / m).

        Dipole: analytic. Differentiating B = c (3 r (r.m) / r^5 - m / r^3), c = mu0 / (4 pi):
            dB/dr = 3 c / r^5 [ (r.m) I + r m^T + m r^T - 5 (r.m) r r^T / r^2 ]
        (symmetric and traceless, as a curl- and divergence-free field's gradient must be).
        Loop: central differences with a step proportional to the distance to the wire (the field's
        local length scale), relative accuracy about 1e-9; the result is symmetrised.
        """
        self._check_coil(coil)
        r = np.asarray(r_source_m, dtype=float)
        current = np.asarray(current_a, dtype=float)
        if self.model == "dipole":
            m_vec = self.moment_vector_Am2(coil, current)
            m_vec = np.broadcast_to(m_vec, np.broadcast_shapes(m_vec.shape, r.shape))
            r2 = np.sum(r * r, axis=-1)[..., None, None]
            rm = np.sum(r * m_vec, axis=-1)[..., None, None]
            eye = np.eye(3)
            rr = r[..., :, None] * r[..., None, :]
            rmT = r[..., :, None] * m_vec[..., None, :]
            c = MU0_T_M_PER_A / (4 * np.pi)
            with np.errstate(divide="ignore", invalid="ignore"):
                return 3 * c / r2**2.5 * (rm * eye + rmT + np.swapaxes(rmT, -1, -2) - 5 * rm * rr / r2)
        h = self._jacobian_step_m(r)[..., coil]
        step = h[..., None, None] * np.eye(3)  # (..., j, xyz)
        pts = r[..., None, :] + np.concatenate([step, -step], axis=-2)  # (..., 6, 3)
        b = self.field_T(pts, coil, current[..., None])
        jac = np.swapaxes(b[..., :3, :] - b[..., 3:, :], -1, -2) / (2.0 * h[..., None, None])
        return 0.5 * (jac + np.swapaxes(jac, -1, -2))

    def _jacobian_step_m(self, r_m: np.ndarray) -> np.ndarray:
        """Central-difference step per coil (..., 3): proportional to the distance to coil k's wire."""
        n = self.axes
        z = r_m @ n
        rho_vec = r_m[..., None, :] - z[..., :, None] * n.T
        rho = np.sqrt(np.sum(rho_vec * rho_vec, axis=-1))
        return _JACOBIAN_REL_STEP * np.sqrt((rho - self.radius_m) ** 2 + z**2)

    def field_matrix_jacobian_T_per_m(
        self, r_source_m: np.ndarray, current_a: tuple[float, float, float] | np.ndarray = (1.5, 1.5, 1.5)
    ) -> np.ndarray:
        """d S / d r: (..., 3, 3, 3), element [i, k, j] = d S_ik / d r_j (coil k's field component i)."""
        cur = np.asarray(current_a, dtype=float)
        if self.model == "dipole":
            return np.stack([self.jacobian_T_per_m(r_source_m, k, cur[..., k]) for k in range(3)], axis=-2)
        r = np.asarray(r_source_m, dtype=float)
        h = self._jacobian_step_m(r)  # (..., coil)
        step = h[..., None, :, None] * np.eye(3)[:, None, :]  # (..., j, coil, xyz)
        pts = r[..., None, None, :] + np.concatenate([step, -step], axis=-3)  # (..., 6, coil, xyz)
        b = self._loop_fields_each(pts, cur[..., None, :])  # (..., 6, coil, i)
        d = (b[..., :3, :, :] - b[..., 3:, :, :]) / (2.0 * h[..., None, :, None])  # (..., j, coil, i)
        jac = np.moveaxis(d, -3, -1)  # (..., coil, i, j)
        jac = 0.5 * (jac + np.swapaxes(jac, -1, -2))
        return np.swapaxes(jac, -3, -2)  # (..., i, coil, j)

    @staticmethod
    def _check_coil(coil: int) -> None:
        if coil not in (0, 1, 2):
            raise ValueError(f"CoilSet: coil must be 0, 1 or 2 (X, Y, Z), got {coil!r}")
