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
