"""The coil physics: the loop's closed form against textbook limits, the Jacobians against differences."""

import numpy as np
import pytest

from tracker.coil_model import MU0_T_M_PER_A, CoilSet


def _random_points(n, r_min, r_max, seed):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * rng.uniform(r_min, r_max, size=(n, 1))


def test_moment_is_the_papers():
    assert CoilSet().moment_Am2(1.5) == pytest.approx(0.178, abs=5e-4)


@pytest.mark.parametrize("coil", [0, 1, 2])
def test_loop_on_axis_matches_textbook(coil):
    coils = CoilSet()
    a, n, i = coils.radius_m, coils.turns, 1.5
    z = np.array([-0.5, -0.1, -0.01, 0.0, 1e-9, 0.003, 0.0275, 0.1, 0.3, 0.8, 3.0])
    r = z[:, None] * np.eye(3)[coil]
    b = coils.field_T(r, coil, i)
    expect = MU0_T_M_PER_A * n * i * a**2 / (2 * (a**2 + z**2) ** 1.5)
    np.testing.assert_allclose(b[:, coil], expect, rtol=1e-12)
    others = [k for k in range(3) if k != coil]
    np.testing.assert_allclose(b[:, others], 0.0, atol=1e-15 * expect.max())


def test_loop_is_continuous_across_the_near_axis_switch():
    """The series used near the axis and the elliptic form agree where they hand over."""
    coils = CoilSet()
    z = 0.2
    s = np.sqrt(coils.radius_m**2 + z**2)
    rho = s * 1e-3 * np.array([0.999, 1.001, 0.5, 2.0, 10.0])
    r = np.stack([rho, np.zeros_like(rho), np.full_like(rho, z)], axis=1)
    b = coils.field_T(r, 2, 1.5)
    assert np.all(np.isfinite(b))
    # B_rho is linear in rho near the axis: B_rho / rho must be smooth across the switch
    g = b[:, 0] / rho
    np.testing.assert_allclose(g[0], g[1], rtol=1e-6)
    np.testing.assert_allclose(g[2], g[3], rtol=1e-5)


def test_loop_approaches_dipole_far_away():
    loop, dip = CoilSet(model="loop"), CoilSet(model="dipole")
    r = _random_points(200, 5.0, 10.0, 1)
    for k in range(3):
        bl, bd = loop.field_T(r, k, 1.5), dip.field_T(r, k, 1.5)
        err = np.linalg.norm(bl - bd, axis=1) / np.linalg.norm(bd, axis=1)
        # the first correction is O((a/r)^2): 0.0275^2 / 25 = 3e-5
        assert err.max() < 1e-4
    # and it is not a dipole at 10 cm on the axis: -10.4 % (reference/magnetic.md section 1)
    on_axis = np.array([[0.0, 0.0, 0.1]])
    ratio = loop.field_T(on_axis, 2)[0, 2] / dip.field_T(on_axis, 2)[0, 2]
    assert ratio - 1 == pytest.approx(-0.104, abs=0.002)


def test_loop_is_divergence_and_curl_free():
    coils = CoilSet()
    r = _random_points(50, 0.08, 0.8, 2)
    for k in range(3):
        j_fd = _fd_jacobian(coils, r, k, symmetrise=False)
        assert np.abs(np.trace(j_fd, axis1=1, axis2=2)).max() < 1e-6 * np.abs(j_fd).max()
        np.testing.assert_allclose(j_fd, np.swapaxes(j_fd, 1, 2), atol=1e-6 * np.abs(j_fd).max())


def _fd_jacobian(coils, r, k, h=1e-6, symmetrise=True):
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        cols.append((coils.field_T(r + e, k, 1.2) - coils.field_T(r - e, k, 1.2)) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("model", ["loop", "dipole"])
def test_jacobian_matches_finite_differences(model):
    axes = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    coils = CoilSet(model=model, gain=(1.02, 0.97, 1.0), axes=axes)
    r = _random_points(100, 0.06, 0.9, 4)
    for k in range(3):
        jac = coils.jacobian_T_per_m(r, k, 1.2)
        j_fd = _fd_jacobian(coils, r, k)
        scale = np.abs(j_fd).max(axis=(1, 2), keepdims=True)
        assert (np.abs(jac - j_fd).max(axis=(1, 2), keepdims=True) / scale).max() < 1e-6


def test_field_matrix_columns_and_broadcasting():
    coils = CoilSet(gain=(1.0, 0.9, 1.1))
    r = _random_points(7, 0.1, 0.5, 5).reshape(7, 1, 3)
    cur = np.array([[1.5, 1.0, 0.5], [0.1, 0.2, 0.3]])  # (2, 3) broadcasts with (7, 1)
    s = coils.field_matrix_T(r, cur)
    assert s.shape == (7, 2, 3, 3)
    for k in range(3):
        np.testing.assert_allclose(s[..., k], coils.field_T(r, k, cur[:, k]), rtol=1e-14)
    # field is linear in the current and the gain
    np.testing.assert_allclose(s[:, 0, :, 1] / 1.0, coils.field_T(r[:, 0], 1, 1.0), rtol=1e-14)
    ds = coils.field_matrix_jacobian_T_per_m(r[:, 0], cur[0])
    assert ds.shape == (7, 3, 3, 3)
    np.testing.assert_allclose(ds[:, :, 2, :], coils.jacobian_T_per_m(r[:, 0], 2, 0.5), rtol=1e-14)


def test_dipole_matrix_eigenstructure():
    """S(r) = c (3 u u^T - I): eigenvalues 2c, -c, -c (reference/magnetic.md section 1)."""
    coils = CoilSet(model="dipole")
    r = np.array([0.1, -0.2, 0.25])
    s = coils.field_matrix_T(r, (1.0, 1.0, 1.0))
    c = MU0_T_M_PER_A * coils.moment_Am2(1.0) / (4 * np.pi * np.linalg.norm(r) ** 3)
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(s)), [-c, -c, 2 * c], rtol=1e-12)


def test_misaligned_axis_rotates_the_field():
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.05), -np.sin(0.05)], [0.0, np.sin(0.05), np.cos(0.05)]])
    straight, tilted = CoilSet(), CoilSet(axes=tilt)
    r = _random_points(20, 0.1, 0.6, 6)
    # rotating the coil about X is the same as rotating the point the other way and the field back
    for k in range(3):
        np.testing.assert_allclose(
            tilted.field_T(r, k), straight.field_T(r @ tilt, k) @ tilt.T, rtol=1e-10, atol=1e-16
        )


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="coil"):
        CoilSet().field_T(np.zeros(3) + 0.1, 3)
    with pytest.raises(ValueError, match="model"):
        CoilSet(model="bar")
    with pytest.raises(ValueError, match="axes"):
        CoilSet(axes=np.eye(2))
    with pytest.raises(ValueError, match="shape"):
        CoilSet().field_T(np.zeros(2), 0)


# ---- the analytic loop Jacobian ------------------------------------------------------------------
def _biot_savart(coils, r, ni, n_phi):
    """Field and gradient of coil 2 (axis z) from Biot-Savart on n_phi wire elements: an independent
    reference (no elliptic integrals). The trapezoidal rule on a periodic analytic integrand converges
    exponentially, as exp(-n_phi d / a) at a distance d from the wire.
        B = mu0 N I / (4 pi) sum dl x R / |R|^3,
        dB_i/dr_j = mu0 N I / (4 pi) sum [ (dl x e_j)_i / |R|^3 - 3 (dl x R)_i R_j / |R|^5 ],  R = r - l.
    """
    a = coils.radius_m
    phi = np.arange(n_phi) * (2 * np.pi / n_phi)
    wire = a * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    dl = a * (2 * np.pi / n_phi) * np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=1)
    R = r - wire
    d = np.linalg.norm(R, axis=1)[:, None]
    c = MU0_T_M_PER_A * ni / (4 * np.pi)
    cross = np.cross(dl, R)
    b = c * np.sum(cross / d**3, axis=0)
    dl_x_e = np.stack([np.cross(dl, e) for e in np.eye(3)], axis=-1)  # (n, i, j)
    d3 = d[..., None] ** 3
    jac = c * np.sum(dl_x_e / d3 - 3 * cross[:, :, None] * R[:, None, :] / (d3 * d[..., None] ** 2), axis=0)
    return b, jac


def _central_difference_jacobian(coils, r, coil, current, rel_step=2e-5):
    """The Jacobian this module used before the analytic one: central differences with a step of
    2e-5 of the distance to the wire (truncation ~ step^2, round-off ~ eps / step), symmetrised."""
    n = coils.axes[:, coil]
    z = r @ n
    h = rel_step * np.hypot(np.linalg.norm(r - z * n) - coils.radius_m, z)
    cols = [(coils.field_T(r + h * e, coil, current) - coils.field_T(r - h * e, coil, current)) / (2 * h)
            for e in np.eye(3)]
    jac = np.stack(cols, axis=-1)
    return 0.5 * (jac + jac.T)


def _jacobian_cases(coils):
    """Points where the loop's closed form is hardest: near the axis (both sides of the switch to the
    series at rho = 1e-3 sqrt(a^2 + z^2)), near the coil plane, near the wire, and far away."""
    rng = np.random.default_rng(11)
    a = coils.radius_m
    z = rng.uniform(0.01, 0.4, 8) * rng.choice([-1.0, 1.0], 8)
    frac = np.array([1e-5, 3e-4, 9.9e-4, 1.01e-3, 3e-3, 1e-2, 0.05, 0.3])
    ang = rng.uniform(0, 2 * np.pi, 8)
    rho = frac * np.sqrt(a**2 + z**2)
    near_axis = np.stack([rho * np.cos(ang), rho * np.sin(ang), z], axis=1)
    near_plane = np.stack([np.array([0.005, 0.02, 0.035, 0.1, 0.4]), np.zeros(5),
                           np.array([1e-7, 1e-5, -1e-4, 1e-3, -1e-6])], axis=1)
    d = np.array([1e-3, 2e-3, 5e-3])
    th = np.array([0.3, 2.0, 4.0])
    near_wire = np.stack([a + d * np.cos(th), np.zeros(3), d * np.sin(th)], axis=1)
    far = _random_points(4, 1.0, 3.0, 12)
    return {"near axis": near_axis, "near plane": near_plane, "near wire": near_wire, "far": far,
            "generic": _random_points(6, 0.05, 0.8, 13)}


@pytest.mark.parametrize("case", ["near axis", "near plane", "near wire", "far", "generic"])
def test_loop_jacobian_matches_biot_savart(case):
    """The analytic gradient (and the field) against Biot-Savart, to 1e-10 relative, and better than
    the central difference it replaced wherever that one was measurably off."""
    coils = CoilSet()
    for r in _jacobian_cases(coils)[case]:
        d_wire = np.hypot(np.hypot(r[0], r[1]) - coils.radius_m, r[2])
        n_phi = int(min(2**17, max(2048, 60 * coils.radius_m / d_wire)))
        b_ref, j_ref = _biot_savart(coils, r, coils.turns * 1.5, n_phi)
        b, jac = coils.field_and_jacobian_T(r, 2, 1.5)
        scale = np.abs(j_ref).max()
        assert np.abs(b - b_ref).max() < 1e-11 * np.abs(b_ref).max(), r
        err = np.abs(jac - j_ref).max() / scale
        assert err < 1e-10, (r, err)
        err_cd = np.abs(_central_difference_jacobian(coils, r, 2, 1.5) - j_ref).max() / scale
        assert err <= max(err_cd, 1e-12), (r, err, err_cd)


def test_loop_jacobian_is_symmetric_and_traceless():
    """curl B = 0 and div B = 0 by construction of the gradient, to rounding (not to the 1e-6 of a
    difference quotient)."""
    axes = np.linalg.qr(np.random.default_rng(14).normal(size=(3, 3)))[0]
    coils = CoilSet(gain=(1.02, 0.97, 1.0), axes=axes)
    r = np.concatenate([_random_points(200, 0.03, 2.0, 15)] + list(_jacobian_cases(CoilSet()).values()))
    ds = coils.field_matrix_jacobian_T_per_m(r, (1.5, 1.2, 0.9))  # [n, i, k, j]
    jac = np.moveaxis(ds, 2, 1)  # [n, k, i, j]
    scale = np.abs(jac).max(axis=(2, 3))
    assert np.array_equal(jac, np.swapaxes(jac, -1, -2))
    assert (np.abs(np.trace(jac, axis1=2, axis2=3)) / scale).max() < 1e-14


def test_loop_jacobian_approaches_the_dipole_far_away():
    loop, dip = CoilSet(), CoilSet(model="dipole")
    r = _random_points(50, 5.0, 10.0, 16)
    for k in range(3):
        jl, jd = loop.jacobian_T_per_m(r, k, 1.5), dip.jacobian_T_per_m(r, k, 1.5)
        err = np.abs(jl - jd).max(axis=(1, 2)) / np.abs(jd).max(axis=(1, 2))
        assert err.max() < 1e-4  # O((a/r)^2), as the field's


def test_loop_jacobian_matches_the_central_difference():
    """Against the central difference this module used before (its own error ~1e-8 at worst)."""
    axes = np.linalg.qr(np.random.default_rng(17).normal(size=(3, 3)))[0]
    coils = CoilSet(gain=(1.02, 0.97, 1.0), axes=axes)
    for r in _random_points(60, 0.04, 1.0, 18):
        for k in range(3):
            ref = _central_difference_jacobian(coils, r, k, 1.2)
            jac = coils.jacobian_T_per_m(r, k, 1.2)
            assert np.abs(jac - ref).max() < 1e-7 * np.abs(ref).max()


def test_one_point_path_equals_the_array_path():
    """A single point is evaluated on Python floats (the solver's and the tight update's case); it does
    the array path's arithmetic in the same order, so the results agree to rounding: bit for bit where
    numpy's power is the C library's, to an ulp or two where numpy has its own SIMD one (AVX-512).
    Each path alone is deterministic, so the same bytes still give the same poses on one machine."""

    def same(a, b):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14 * np.abs(b).max())

    axes = np.linalg.qr(np.random.default_rng(19).normal(size=(3, 3)))[0]
    coils = CoilSet(gain=(1.02, 0.97, 1.0), axes=axes)
    cur = np.array([1.5, 1.2, 0.9])
    r = np.concatenate([_random_points(40, 0.03, 1.5, 20), axes.T * 0.1, axes.T * 1e-9 + 0.2 * axes[:, [2]].T,
                        np.zeros((1, 3))])
    s_all, ds_all = coils.field_matrix_and_jacobian_T(r, cur)
    np.testing.assert_array_equal(s_all, coils.field_matrix_T(r, cur))
    np.testing.assert_array_equal(ds_all, coils.field_matrix_jacobian_T_per_m(r, cur))
    for p, s_ref, ds_ref in zip(r, s_all, ds_all, strict=True):
        s, ds = coils.field_matrix_and_jacobian_T(p, cur)
        same(s, s_ref)
        same(ds, ds_ref)
        same(coils.field_matrix_T(p, cur), s_ref)
        same(coils.field_matrix_jacobian_T_per_m(p, cur), ds_ref)
        for k in range(3):
            b, jac = coils.field_and_jacobian_T(p, k, cur[k])
            same(b, s_ref[:, k])
            same(jac, ds_ref[:, k, :])
            np.testing.assert_allclose(coils.field_T(p, k, cur[k]), b, rtol=1e-14, atol=1e-20)


def test_one_point_path_on_the_wire_is_not_finite_like_the_array_path():
    coils = CoilSet()
    with np.errstate(all="ignore"):
        for p in ([coils.radius_m, 0.0, 0.0], [np.nan, 0.1, 0.2], [0.0, 0.0, 1e80]):
            p = np.array(p)
            b, jac = coils.field_and_jacobian_T(p, 2, 1.5)
            b_arr, jac_arr = coils.field_and_jacobian_T(p[None], 2, 1.5)
            np.testing.assert_array_equal(b, b_arr[0])
            np.testing.assert_array_equal(jac, jac_arr[0])
            assert not np.all(np.isfinite(jac))
