"""The compiled TG-43 kernel (jointopt/dose/_kernel.py) against a straightforward float64 evaluation of the
formulas (numpy arctan2 for theta and for the line-source angle beta, bilinear F on the published grid, g_L
interpolated / extrapolated, the floor rule), on random geometries: on the axis, next to it, inside the floor
sphere, beyond the tables, both sides; its polynomial arctangent against numpy's; bit-for-bit determinism across
thread counts and block boundaries; float32 output = the float64 value rounded once."""
from __future__ import annotations

import math

import numpy as np
import pytest

from jointopt.dose import _kernel, along_away, available_sources, dose_gy, dose_rate_matrix, get_source
from jointopt.dose.tg43 import CGY_PER_H_TO_GY_PER_S

SK_U = 40700.0
GY_S_PER_U = CGY_PER_H_TO_GY_PER_S  # cGy h^-1 U^-1 -> Gy s^-1 U^-1
RTOL = 1e-10  # kernel vs reference away from nodes of rounding (observed ~1e-14)


# --------------------------------------------------------------------------------------------------------------
# the reference: the formulas of the tg43 module docstring, evaluated the plain way
# --------------------------------------------------------------------------------------------------------------
def _f_ref(src, r, theta_deg):
    """F bilinear on the published (r, theta) grid, constant in r outside its columns."""
    rf, tf, ff = src.anisotropy_r_cm, src.anisotropy_theta_deg, src.anisotropy
    rows = np.array([np.interp(r, rf, row) for row in ff])  # (n_theta, k): linear in r, clamped
    return np.array([np.interp(theta_deg[k], tf, rows[:, k]) for k in range(r.size)])


def _g_ref(src, r):
    rg, gg = src.radial_r_cm, src.radial_dose
    g = np.interp(r, rg, gg)
    beyond = r > rg[-1]
    slope = math.log(gg[-1] / gg[-2]) / (rg[-1] - rg[-2])
    return np.where(beyond, gg[-1] * np.exp(slope * (r - rg[-1])), g)


def _gl_ref(r, y, length):
    """beta / (L y), beta = atan2(L y, r^2 - L^2/4); 1 / (r^2 - L^2/4) on the axis."""
    c = r * r - 0.25 * length ** 2
    ly = length * y
    on_axis = ly == 0
    return np.where(on_axis, 1.0 / np.where(on_axis, c, 1.0), np.arctan2(ly, c) / np.where(on_axis, 1.0, ly))


def _unfloored_ref(src, r, z, y):
    theta = np.degrees(np.arctan2(y, z))
    gl0 = 2.0 * math.atan(0.5 * src.active_length_cm) / src.active_length_cm  # G_L(1 cm, 90 deg)
    return (src.dose_rate_constant * _gl_ref(r, y, src.active_length_cm) / gl0
            * _g_ref(src, r) * _f_ref(src, r, theta))


def _reference(src, z, y):
    """Dose rate per unit S_K (cGy h^-1 U^-1) at (z, y) cm in the source frame, y >= 0, with the floor rule."""
    z = np.asarray(z, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    r = np.hypot(z, y)
    rf = src.r_floor_cm
    out = _unfloored_ref(src, np.maximum(r, rf), z, y)  # valid where r >= r_floor
    inside = r < rf
    if inside.any():
        ri, zi, yi = r[inside], z[inside], y[inside]
        ok = ri > 1e-12
        s = rf / np.where(ok, ri, 1.0)
        zf = np.where(ok, zi * s, 0.0)
        yf = np.where(ok, yi * s, rf)
        on_sphere = _unfloored_ref(src, np.full(ri.size, rf), zf, yf)
        transverse = _unfloored_ref(src, np.array([rf]), np.array([0.0]), np.array([rf]))[0]
        w = np.minimum(ri / rf, 1.0)
        out[inside] = w * on_sphere + (1.0 - w) * transverse
    return out


# --------------------------------------------------------------------------------------------------------------
# geometries
# --------------------------------------------------------------------------------------------------------------
def _frame_points(rng, src):
    """(z, y) cm in the source frame: general, on the axis, next to it, inside the floor sphere, beyond the
    tables, on the transverse plane, both sides."""
    rf = src.r_floor_cm
    r_max = src.radial_r_cm[-1]
    k = 300
    parts = [
        np.stack([rng.uniform(-12, 12, k), rng.uniform(0, 12, k)], axis=1),  # general
        np.stack([rng.choice([-1.0, 1.0], k) * rng.uniform(rf, 15, k), np.zeros(k)], axis=1),  # on the axis
        np.stack([rng.choice([-1.0, 1.0], k) * rng.uniform(rf, 8, k), 10.0 ** rng.uniform(-12, -2, k)], axis=1),
        np.stack([rng.uniform(-1, 1, k), rng.uniform(0, 1, k)], axis=1) * rng.uniform(0, rf, (k, 1)),  # floor
        np.stack([rng.uniform(-3, 3, k), rng.uniform(r_max, 1.5 * r_max + 5, k)], axis=1),  # beyond
        np.stack([np.zeros(k), rng.uniform(rf, 12, k)], axis=1),  # transverse plane
        [[0.0, 0.0], [0.0, rf], [rf, 0.0], [-rf, 0.0], [0.0, rf * (1 - 1e-15)], [1e-13, 1e-13]],
    ]
    return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts])


def _random_frame(rng):
    """A random orthonormal frame (u, e1) and an origin (mm)."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q[:, 0], q[:, 1], rng.uniform(-50, 50, 3)


@pytest.mark.parametrize("name", available_sources())
def test_matrix_matches_reference_on_random_geometries(name):
    """Points placed at known (z, y) around dwells with random positions and axes: dose_rate_matrix equals the
    plain evaluation; on-axis points are built exactly on the axis (y = 0 up to the rounding of the frame)."""
    src = get_source(name)
    rng = np.random.default_rng(available_sources().index(name))
    zy = _frame_points(rng, src)
    ref = _reference(src, zy[:, 0], zy[:, 1]) * SK_U * GY_S_PER_U
    dwells, dirs, pts = [], [], []
    for _ in range(3):
        u, e1, origin = _random_frame(rng)
        dwells.append(origin)
        dirs.append(u)
        pts.append(origin + 10.0 * (zy[:, :1] * u + zy[:, 1:] * e1))  # cm -> mm
    m = dose_rate_matrix(np.concatenate(pts), np.array(dwells), np.array(dirs), source=name,
                         air_kerma_strength_U=SK_U)
    assert np.all(np.isfinite(m)) and np.all(m > 0)
    k = zy.shape[0]
    for j in range(3):
        got = m[j * k:(j + 1) * k, j]
        # exact frame geometry: the on-axis / floor points carry only the rounding of the rotation (1e-16 mm)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=0)


@pytest.mark.parametrize("name", available_sources())
def test_along_away_matches_reference(name):
    """In the source frame itself (no rotation): the kernel equals the plain evaluation to rounding."""
    src = get_source(name)
    rng = np.random.default_rng(7)
    zy = _frame_points(rng, src)
    got = along_away(name, zy[:, 0], zy[:, 1])
    ref = _reference(src, zy[:, 0], zy[:, 1])
    np.testing.assert_allclose(got, ref, rtol=RTOL, atol=0)
    # the floor: equal to the transverse floor value at r = 0, continuous onto the floor sphere
    rf = src.r_floor_cm
    at0, at_rf, just_in = along_away(name, [0.0, 0.0, 0.0], [0.0, rf, rf * (1 - 1e-12)])
    assert at0 == pytest.approx(float(_reference(src, [0.0], [rf])[0]), rel=1e-12)
    assert just_in == pytest.approx(at_rf, rel=1e-10)


def test_atan2_polynomial_against_numpy():
    """The branch-free arctangent used for theta and beta: within a few ulp of numpy's arctan2, relative to the
    result, over the whole (0, pi) range and the ratios that occur (axis, far field, both signs of x)."""
    rng = np.random.default_rng(3)
    n = 4000
    y = 10.0 ** rng.uniform(-31, 9, n)
    x = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-31, 9, n)
    x[:50] = 0.0
    x[50:100] = -0.0
    x[100:200] = y[100:200] * np.tan(np.pi / 16 * rng.integers(0, 8, 100))  # the reduction's boundaries
    got = np.array([_kernel.atan2_nonneg(a, b) for a, b in zip(y, x)])
    ref = np.arctan2(y, x)
    assert np.all(got > 0) and np.all(got < np.pi + 1e-15)
    np.testing.assert_allclose(got, ref, rtol=2e-15, atol=0)


# --------------------------------------------------------------------------------------------------------------
# determinism and dtype
# --------------------------------------------------------------------------------------------------------------
def _case(rng, m, n):
    dw = rng.uniform(-30, 30, (n, 3))
    du = rng.normal(size=(n, 3))
    pts = np.concatenate([rng.uniform(-40, 40, (m - n, 3)), dw + rng.normal(scale=0.5, size=(n, 3))])
    return pts, dw, du


def test_bit_for_bit_across_thread_counts_and_blocks(monkeypatch):
    """More dwells than a 256-dwell chunk (not a multiple of it), more rows than a block, points inside the floor
    sphere: the same bits with 1, 2 and 3 threads, and every row equal to the same row computed alone."""
    rng = np.random.default_rng(11)
    pts, dw, du = _case(rng, 1500, 600)
    t = rng.uniform(0, 10, 600)
    results = []
    for threads in ("1", "2", "3"):
        monkeypatch.setenv("JOINTOPT_DOSE_THREADS", threads)
        results.append((dose_rate_matrix(pts, dw, du), dose_rate_matrix(pts, dw, du, dtype=np.float32),
                        dose_gy(pts, dw, du, t)))
    for other in results[1:]:
        for a, b in zip(results[0], other):
            np.testing.assert_array_equal(a, b)
    mat, _, dose = results[0]
    for i in (0, 1, 777, 1499):
        np.testing.assert_array_equal(dose_rate_matrix(pts[i:i + 1], dw, du)[0], mat[i])
        np.testing.assert_array_equal(dose_gy(pts[i:i + 1], dw, du, t), dose[i:i + 1])
    np.testing.assert_allclose(dose, mat @ t, rtol=1e-12)


def test_float32_is_float64_rounded_once():
    rng = np.random.default_rng(12)
    pts, dw, du = _case(rng, 400, 300)
    for name in ("GammaMedPlus-HDR", "mHDR-v2"):
        m64 = dose_rate_matrix(pts, dw, du, source=name)
        m32 = dose_rate_matrix(pts, dw, du, source=name, dtype=np.float32)
        assert m32.dtype == np.float32
        np.testing.assert_array_equal(m32, m64.astype(np.float32))


def test_far_and_extreme_coordinates_finite():
    """Coordinates up to the validated 1e9 mm, distances far beyond the g_L table: finite, positive, decaying."""
    pts = np.array([[0.0, 0.0, 1e9], [0.0, 1e9, 0.0], [1e9, -1e9, 1e9], [0.0, 0.0, 1e3]])
    m = dose_rate_matrix(pts, [[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    assert np.all(np.isfinite(m)) and np.all(m >= 0)
    assert m[3, 0] > m[0, 0]
