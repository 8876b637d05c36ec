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

import math
from typing import Literal

import numpy as np
from scipy.special import ellipe, ellipk

MU0_T_M_PER_A = 4e-7 * np.pi * (1.0 + 5.5e-10)  # CODATA 2018 vacuum permeability, T m / A

# Near the coil axis the exact loop formula's Brho bracket cancels to O(rho^2); below this fraction of
# the distance to the loop's centre scale we switch to the (exact to O(rho^4)) off-axis series.
_NEAR_AXIS_FRACTION = 1e-3


def _loop_exact(rho, z, a, ni, sqrt, ellipk, ellipe, gradient: bool) -> tuple:
    """The loop's closed form at cylindrical (rho, z) off the axis: (B_z, g[, B_z,z, c, q]).

    Arithmetic only, so one formula serves numpy arrays (np.sqrt, scipy's ellipk, ellipe) and Python
    floats (math.sqrt and the same scipy functions on floats): the two paths agree to rounding.
    g = B_rho / rho, and with ``gradient`` the terms of the gradient (see _loop_local):
        c = (dB_z/drho) / rho = (dB_rho/dz) / rho,   q = (dB_rho/drho - g) / rho^2.
    """
    a2 = a * a
    zz = z * z
    rho2 = rho * rho
    r2 = rho2 + zz
    two_a_rho = 2.0 * a * rho
    alpha2 = a2 + r2 - two_a_rho
    beta2 = a2 + r2 + two_a_rho
    m = 2.0 * two_a_rho / beta2  # = 1 - alpha^2 / beta^2, without its cancellation far away
    kk = ellipk(m)
    ee = ellipe(m)
    common = MU0_T_M_PER_A * ni / (2.0 * math.pi * alpha2 * sqrt(beta2))
    bz = common * ((a2 - r2) * ee + alpha2 * kk)
    g = common * z / rho2 * ((a2 + r2) * ee - alpha2 * kk)
    if not gradient:
        return bz, g
    t = common / (alpha2 * beta2)
    d = r2 - a2
    bz_z = t * z * ((4.0 * d * (r2 + a2) - 3.0 * alpha2 * beta2) * ee - d * alpha2 * kk)
    s = a2 + zz
    p_e = rho2 * r2 * r2 + a2 * s * s - a2 * rho2 * (a2 + rho2 + 12.0 * zz)
    p_k = a2 * a2 + a2 * (zz - 2.0 * rho2) + rho2 * r2
    c = t / rho2 * (p_e * ee - alpha2 * p_k * kk)
    q = -(bz_z + 2.0 * g) / rho2  # div B = 0: dB_rho/drho = -(dB_z/dz + g)
    return bz, g, bz_z, c, q


def _loop_series(rho2, z, a, ni, gradient: bool) -> tuple:
    """The near-axis series of _loop_local's notes, the same terms as _loop_exact (arrays or floats)."""
    a2 = a * a
    zz = z * z
    s = a2 + zz
    k0 = MU0_T_M_PER_A * ni * a2 / 2.0
    d2 = 3.0 * k0 * (4.0 * zz - a2) / s**3.5  # B0''
    d3 = 15.0 * k0 * z * (3.0 * a2 - 4.0 * zz) / s**4.5  # B0'''
    bz = k0 / s**1.5 - rho2 / 4.0 * d2
    g = 1.5 * k0 * z / s**2.5 + rho2 / 16.0 * d3  # -B0' / 2 + rho^2 / 16 B0'''
    if not gradient:
        return bz, g
    d1 = -3.0 * k0 * z / s**2.5  # B0'
    d4 = 45.0 * k0 * (a2 * a2 - 12.0 * a2 * zz + 8.0 * zz * zz) / s**5.5  # B0''''
    return bz, g, d1 - rho2 / 4.0 * d3, rho2 / 16.0 * d4 - 0.5 * d2, d3 / 8.0


def _loop_local(rho_m: np.ndarray, z_m: np.ndarray, a_m: float, n_turns_current: np.ndarray,
                gradient: bool = False) -> tuple:
    """Field of a loop of radius a in the plane z = 0 at cylindrical (rho, z): returns (B_z, B_rho / rho),
    and with ``gradient`` also (dB_z/dz, c, q), the terms of its gradient (below).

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

    Gradient. With n the axis, rho_vec = r - z n and B = B_z n + g rho_vec (g = B_rho / rho), using
    dz/dr = n, drho/dr = rho_vec / rho and curl B = 0 (dB_rho/dz = dB_z/drho):
        dB/dr = dB_z/dz n n^T + c (n rho_vec^T + rho_vec n^T) + g (I - n n^T) + q rho_vec rho_vec^T,
        c = (dB_z/drho) / rho,   q = (dB_rho/drho - g) / rho^2,
    symmetric by construction; with q from div B = 0 (dB_z/dz + dB_rho/drho + g = 0) it is also
    traceless: q rho^2 = -(dB_z/dz + 2 g). The two derivatives of the closed form follow from
    dm/dz, dm/drho and dK/dm = (E - (1 - m) K) / (2 m (1 - m)), dE/dm = (E - K) / (2 m), collected on
    E and K (sympy; checked against Biot-Savart in the tests, and mpmath at 40 digits):
        dB_z/dz = C z / (2 alpha^4 beta^3) [ (4 (r^2 - a^2)(r^2 + a^2) - 3 alpha^2 beta^2) E
                                             - (r^2 - a^2) alpha^2 K ]
        c       = C / (2 rho^2 alpha^4 beta^3) [ P_E E - alpha^2 P_K K ],
        P_E = rho^2 r^4 + a^2 s^2 - a^2 rho^2 (a^2 + rho^2 + 12 z^2),
        P_K = a^4 + a^2 (z^2 - 2 rho^2) + rho^2 r^2.
    Near the axis, the series differentiated (one order further for c, which multiplies rho_vec):
        dB_z/dz = B0' - rho^2 / 4 B0''',   c = -B0'' / 2 + rho^2 / 16 B0'''',   q = B0''' / 8,
        B0'''' = 45 mu0 N I a^2 (a^4 - 12 a^2 z^2 + 8 z^4) / (2 s^5.5).
    Far away every bracket cancels to O((a / r)^2), as the field's own: ~1e-13 relative at 1 m.
    """
    near = rho_m * rho_m < _NEAR_AXIS_FRACTION**2 * (a_m * a_m + z_m * z_m)
    any_near = bool(near.any())
    # the exact formula at a safe rho there (alpha^2 = 1 + z^2), replaced by the series below
    rho_safe = np.where(near, 1.0 + a_m, rho_m) if any_near else rho_m
    with np.errstate(divide="ignore", invalid="ignore"):
        exact = _loop_exact(rho_safe, z_m, a_m, n_turns_current, np.sqrt, ellipk, ellipe, gradient)
    if not any_near:
        return exact
    series = _loop_series(rho_m * rho_m, z_m, a_m, n_turns_current, gradient)
    return tuple(np.where(near, s, e) for s, e in zip(series, exact, strict=True))


def _ellipk_float(m: float) -> float:
    return float(ellipk(m))


def _ellipe_float(m: float) -> float:
    return float(ellipe(m))


def _loop_local_float(rho: float, z: float, a: float, ni: float, gradient: bool) -> tuple:
    """_loop_local at one point on Python floats (a scalar op costs ~30 ns, a numpy call ~1 us).

    Raises ZeroDivisionError on the wire (alpha = 0) and OverflowError far out; callers then take
    the array path, which gives inf / nan as numpy does.
    """
    if rho * rho < _NEAR_AXIS_FRACTION**2 * (a * a + z * z):
        return _loop_series(rho * rho, z, a, ni, gradient)
    return _loop_exact(rho, z, a, ni, math.sqrt, _ellipk_float, _ellipe_float, gradient)


def _assemble_loop(n: np.ndarray, rho_vec: np.ndarray, terms: tuple, gradient: bool):
    """B = B_z n + g rho_vec and, with ``gradient``, dB/dr (_loop_local's notes), over any leading
    dimensions: returns (B (..., 3), J (..., 3, 3) or None)."""
    b = terms[0][..., None] * n + terms[1][..., None] * rho_vec
    if not gradient:
        return b, None
    g, bz_z, c, q = (t[..., None, None] for t in terms[1:])
    nn = n[..., :, None] * n[..., None, :]
    nv = n[..., :, None] * rho_vec[..., None, :]
    vv = rho_vec[..., :, None] * rho_vec[..., None, :]
    jac = (bz_z - g) * nn + c * (nv + np.swapaxes(nv, -1, -2)) + q * vv
    return b, jac + g * np.eye(3)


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
        # the loop model's per-coil constants as Python floats, for the one-point path
        self._axis_tuples = tuple(tuple(col) for col in self.axes.T.tolist())
        self._gain_turns = tuple((self.gain * self.turns).tolist())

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
        if self.model == "dipole":
            # B = mu0 / (4 pi) (3 r (r . m) / |r|^5 - m / |r|^3)
            m_vec = self.moment_vector_Am2(coil, current)
            r2 = np.sum(r * r, axis=-1, keepdims=True)
            rm = np.sum(r * m_vec, axis=-1, keepdims=True)
            with np.errstate(divide="ignore", invalid="ignore"):
                return MU0_T_M_PER_A / (4 * np.pi) * (3.0 * r * rm / r2**2.5 - m_vec / r2**1.5)
        if r.shape == (3,) and current.shape == ():
            point = self._loop_point(r, (coil,), (float(current),), False)
            if point is not None:
                return np.array(point[0][0])
        return self._loop_single(r, coil, current, False)[0]

    def field_matrix_T(
        self, r_source_m: np.ndarray, current_a: tuple[float, float, float] | np.ndarray = (1.5, 1.5, 1.5)
    ) -> np.ndarray:
        """The 3x3 field matrix S (..., 3, 3): column k is the field of coil k at r (source frame).

        ``current_a`` is (3,) or (..., 3): the current of each coil.
        """
        cur = self._coil_currents(current_a, "field_matrix_T")
        if self.model == "dipole":
            return np.stack([self.field_T(r_source_m, k, cur[..., k]) for k in range(3)], axis=-1)
        r = np.asarray(r_source_m, dtype=float)
        if r.shape == (3,) and cur.shape == (3,):
            point = self._loop_point(r, (0, 1, 2), cur.tolist(), False)
            if point is not None:
                return np.array(point[0]).T
        return np.swapaxes(self._loop_fields_each(r[..., None, :], cur)[0], -1, -2)

    def field_matrix_and_jacobian_T(
        self, r_source_m: np.ndarray, current_a: tuple[float, float, float] | np.ndarray = (1.5, 1.5, 1.5)
    ) -> tuple[np.ndarray, np.ndarray]:
        """field_matrix_T and field_matrix_jacobian_T_per_m at r, from one evaluation of the loops.

        The solver needs both at each point MINPACK accepts; the elliptic integrals and the geometry
        are shared (at one point about the cost of the field alone).
        """
        cur = self._coil_currents(current_a, "field_matrix_and_jacobian_T")
        if self.model == "dipole":
            return self.field_matrix_T(r_source_m, cur), self.field_matrix_jacobian_T_per_m(r_source_m, cur)
        r = np.asarray(r_source_m, dtype=float)
        if r.shape == (3,) and cur.shape == (3,):
            point = self._loop_point(r, (0, 1, 2), cur.tolist(), True)
            if point is not None:
                b, jac = point
                return np.array(b).T, np.array([[jac[k][i] for k in range(3)] for i in range(3)])
        b, jac = self._loop_fields_each(r[..., None, :], cur, gradient=True)
        return np.swapaxes(b, -1, -2), np.swapaxes(jac, -3, -2)

    def field_and_jacobian_T(
        self, r_source_m: np.ndarray, coil: int, current_a: float | np.ndarray = 1.5
    ) -> tuple[np.ndarray, np.ndarray]:
        """field_T and jacobian_T_per_m of one coil at r, from one evaluation of the loop (the tight
        update's measurement model needs both at one point per pulse)."""
        self._check_coil(coil)
        r = np.asarray(r_source_m, dtype=float)
        current = np.asarray(current_a, dtype=float)
        if self.model == "dipole":
            return self.field_T(r, coil, current), self.jacobian_T_per_m(r, coil, current)
        if r.shape == (3,) and current.shape == ():
            point = self._loop_point(r, (coil,), (float(current),), True)
            if point is not None:
                return np.array(point[0][0]), np.array(point[1][0])
        return self._loop_single(r, coil, current, True)

    def _loop_point(
        self, r_m: np.ndarray, coils: tuple[int, ...], currents_a, gradient: bool
    ) -> tuple[list, list] | None:
        """Loop model at one point on Python floats: ([B of each coil], [J of each coil]) as nested
        tuples, or None when the point is on a wire or too far out for floats (then the array path
        gives inf / nan). Same arithmetic, in the same order, as _loop_fields_each and _assemble_loop
        (tested to agree to rounding); at one point it saves the ~80 numpy calls of the array path."""
        x, y, w = r_m.tolist()
        a = self.radius_m
        fields, jacs = [], []
        for k, current in zip(coils, currents_a, strict=True):
            nx, ny, nz = self._axis_tuples[k]
            z = x * nx + y * ny + w * nz
            vx, vy, vz = x - z * nx, y - z * ny, w - z * nz
            rho = math.sqrt(vx * vx + vy * vy + vz * vz)
            try:
                terms = _loop_local_float(rho, z, a, self._gain_turns[k] * current, gradient)
            except (ZeroDivisionError, OverflowError):
                return None
            bz, g = terms[0], terms[1]
            fields.append((bz * nx + g * vx, bz * ny + g * vy, bz * nz + g * vz))
            if gradient:  # the six entries of the symmetric J, each as _assemble_loop forms it
                h, c, q = terms[2] - g, terms[3], terms[4]
                jxx = h * (nx * nx) + c * (nx * vx + vx * nx) + q * (vx * vx) + g
                jyy = h * (ny * ny) + c * (ny * vy + vy * ny) + q * (vy * vy) + g
                jzz = h * (nz * nz) + c * (nz * vz + vz * nz) + q * (vz * vz) + g
                jxy = h * (nx * ny) + c * (nx * vy + vx * ny) + q * (vx * vy)
                jxz = h * (nx * nz) + c * (nx * vz + vx * nz) + q * (vx * vz)
                jyz = h * (ny * nz) + c * (ny * vz + vy * nz) + q * (vy * vz)
                jacs.append(((jxx, jxy, jxz), (jxy, jyy, jyz), (jxz, jyz, jzz)))
        return fields, jacs

    def _loop_single(self, r: np.ndarray, coil: int, current: np.ndarray, gradient: bool):
        """Loop model of one coil at points r (..., 3), arrays: (B (..., 3), J (..., 3, 3) or None)."""
        n = self.axes[:, coil]
        z = r @ n
        rho_vec = r - z[..., None] * n
        rho = np.linalg.norm(rho_vec, axis=-1)
        ni = self.gain[coil] * self.turns * current
        return _assemble_loop(n, rho_vec, _loop_local(rho, z, self.radius_m, ni, gradient), gradient)

    def _loop_fields_each(
        self, r_m: np.ndarray, current_a: np.ndarray, gradient: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Loop model, all coils in one evaluation: the field of coil k at ``r_m[..., k, :]`` for each k.

        r_m (..., 3, 3) [coil, xyz] (broadcast), current_a (..., 3) -> B (..., 3, 3) [coil, xyz] and,
        with ``gradient``, J (..., 3, 3, 3) [coil, i, j] = dB_i/dr_j (else None). One vectorised call
        over the coils (and any points) instead of one per coil and point.
        """
        n = self.axes.T  # (coil, xyz)
        z = np.sum(r_m * n, axis=-1)
        rho_vec = r_m - z[..., None] * n
        rho = np.sqrt(np.sum(rho_vec * rho_vec, axis=-1))
        terms = _loop_local(rho, z, self.radius_m, self.gain * self.turns * current_a, gradient)
        return _assemble_loop(n, rho_vec, terms, gradient)

    # ---- Jacobians -------------------------------------------------------------------------------
    def jacobian_T_per_m(
        self, r_source_m: np.ndarray, coil: int, current_a: float | np.ndarray = 1.5
    ) -> np.ndarray:
        """d field / d r of coil ``coil`` at r: (..., 3, 3), element [i, j] = dB_i / dr_j (T / m).

        Dipole: analytic. Differentiating B = c (3 r (r.m) / r^5 - m / r^3), c = mu0 / (4 pi):
            dB/dr = 3 c / r^5 [ (r.m) I + r m^T + m r^T - 5 (r.m) r r^T / r^2 ]
        (symmetric and traceless, as a curl- and divergence-free field's gradient must be).
        Loop: analytic too (derivation at _loop_local), symmetric and traceless by construction.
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
        return self.field_and_jacobian_T(r, coil, current)[1]

    def field_matrix_jacobian_T_per_m(
        self, r_source_m: np.ndarray, current_a: tuple[float, float, float] | np.ndarray = (1.5, 1.5, 1.5)
    ) -> np.ndarray:
        """d S / d r: (..., 3, 3, 3), element [i, k, j] = d S_ik / d r_j (coil k's field component i)."""
        cur = self._coil_currents(current_a, "field_matrix_jacobian_T_per_m")
        if self.model == "dipole":
            return np.stack([self.jacobian_T_per_m(r_source_m, k, cur[..., k]) for k in range(3)], axis=-2)
        return self.field_matrix_and_jacobian_T(r_source_m, cur)[1]

    @staticmethod
    def _coil_currents(current_a, where: str) -> np.ndarray:
        cur = np.asarray(current_a, dtype=float)
        if cur.shape[-1:] != (3,):
            raise ValueError(f"CoilSet.{where}: current_a needs one value per coil, not {cur.shape}")
        return cur

    @staticmethod
    def _check_coil(coil: int) -> None:
        if coil not in (0, 1, 2):
            raise ValueError(f"CoilSet: coil must be 0, 1 or 2 (X, Y, Z), got {coil!r}")
