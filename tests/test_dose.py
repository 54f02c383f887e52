"""Tests of the TG-43 dose engine (jointopt.dose).  Reads only the vendored CSVs in jointopt/dose/data/."""
from __future__ import annotations

import csv
import io
import math
from importlib import resources

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial.transform import Rotation

from jointopt import dose
from jointopt.dose import along_away, available_sources, dose_gy, dose_rate_matrix, get_source

# README table of the TG-43 data set: name -> (file prefix, Lambda cGy/h/U, L cm)
README_TABLE = {
    "GammaMedPlus-HDR": ("ESTRO2012_GammaMedPlus_HDR", 1.1165, 0.35),
    "Flexisource-HDR": ("ESTRO2012_Flexisource_HDR", 1.1125, 0.35),
    "VS2000-HDR": ("ESTRO2012_VariSourceVS2000_HDR", 1.100, 0.50),
    "M19-HDR": ("ESTRO2012_SPEC_M19_HDR", 1.114, 0.35),
    "mHDR-v2": ("CLRP_v1_microSelectron-v2", 1.109, 0.36),
    "Generic-TG186": ("Generic_TG186_HDR", 1.1109, 0.35),
}
ALL = list(README_TABLE)
GY_S_PER_CGY_H = 1.0 / 360000.0


# ----------------------------------------------------------------------------------------------------------------
# independent first-principles reference (own CSV parsing, scipy interpolation, end-vector angle difference)
# ----------------------------------------------------------------------------------------------------------------
def _read_rows(fname):
    text = resources.files("jointopt.dose").joinpath("data").joinpath(fname).read_text()
    return [r for r in csv.reader(io.StringIO(text)) if r and not r[0].startswith("#")]


class Reference:
    """Straightforward TG-43 2D evaluation written independently of the engine."""

    def __init__(self, name):
        prefix, self.lam, self.L = README_TABLE[name]
        rows = _read_rows(prefix + "_F.csv")
        r = np.array([float(x) for x in rows[0][1:]])
        th, tab = [], []
        for row in rows[1:]:
            if row[0] == "phi_an":
                continue
            th.append(float(row[0]))
            tab.append([float(x) if x else np.nan for x in row[1:]])
        tab = np.array(tab)
        for i in range(tab.shape[0]):  # blank -> nearest defined value along r (ties -> larger r)
            ok = ~np.isnan(tab[i])
            for j in np.flatnonzero(~ok):
                dist = np.where(ok, np.abs(r - r[j]), np.inf)
                tab[i, j] = tab[i, np.flatnonzero(dist == dist.min())[-1]]
        self.fr, self.fth, self.ftab = r, np.array(th), tab
        self.interp = RegularGridInterpolator((self.fth, self.fr), tab, method="linear")
        g = np.array([[float(x[0]), float(x[1])] for x in _read_rows(prefix + "_gL.csv")[1:]])
        self.gr, self.g = g[:, 0], g[:, 1]

    def G(self, z, y):
        # beta as the difference of the polar angles of the point seen from the two ends (G_L is symmetric in z;
        # |z| avoids the catastrophic cancellation of this naive form on the cable side)
        half = self.L / 2
        z = np.abs(z)
        beta = np.arctan2(y, z - half) - np.arctan2(y, z + half)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(y > 0, beta / (self.L * y), 1.0 / (z * z - half * half))

    def gL(self, r):
        g = np.interp(r, self.gr, self.g)
        slope = math.log(self.g[-1] / self.g[-2]) / (self.gr[-1] - self.gr[-2])
        return np.where(r > self.gr[-1], self.g[-1] * np.exp(slope * (r - self.gr[-1])), g)

    def F(self, r, theta_deg):
        r, theta_deg = np.broadcast_arrays(np.asarray(r, float), np.asarray(theta_deg, float))
        rc = np.clip(r, self.fr[0], self.fr[-1])
        return self.interp(np.stack([theta_deg.ravel(), rc.ravel()], axis=-1)).reshape(r.shape)

    def along_away(self, z, y):
        z, y = np.broadcast_arrays(np.asarray(z, float), np.abs(np.asarray(y, float)))
        r = np.hypot(z, y)
        th = np.degrees(np.arctan2(y, z))
        g0 = self.G(np.array(0.0), np.array(1.0))
        return self.lam * self.G(z, y) / g0 * self.gL(r) * self.F(r, th)


@pytest.fixture(scope="module")
def refs():
    return {n: Reference(n) for n in ALL}


def _flexi_along_away():
    rows = _read_rows("ESTRO2012_Flexisource_HDR_along_away.csv")
    y = np.array([float(x) for x in rows[0][1:]])
    z = np.array([float(r[0]) for r in rows[1:]])
    tab = np.array([[float(x) for x in r[1:]] for r in rows[1:]])
    return z, y, tab


def _catheters(seed, n_cath=5, per=16, spacing=2.5):
    rng = np.random.default_rng(seed)
    pos, dirs = [], []
    for _ in range(n_cath):
        o = rng.uniform(-15, 15, 3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        for k in range(per):
            pos.append(o + d * spacing * k)
            dirs.append(d)
    return np.array(pos), np.array(dirs)


def _points(seed, dw, du, m=1500):
    rng = np.random.default_rng(seed)
    p = [rng.uniform(-40, 40, (m, 3))]
    j = rng.integers(0, len(dw), 300)  # near the channel axes, incl. extremely close to them
    t = rng.uniform(-30, 30, 300)
    perp = np.cross(du[j], rng.normal(size=(300, 3)))
    perp /= np.linalg.norm(perp, axis=1)[:, None]
    eps = 10.0 ** rng.uniform(-9, -1, 300)
    p.append(dw[j] + du[j] * t[:, None] + perp * (eps * np.abs(t))[:, None])
    j = rng.integers(0, len(dw), 200)  # within a few mm of dwells
    p.append(dw[j] + rng.normal(size=(200, 3)) * 2.0)
    p.append(dw[:3])  # exactly at dwells
    return np.concatenate(p)


# ----------------------------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------------------------
def test_available_sources_and_readme_constants():
    assert available_sources()[0] == "GammaMedPlus-HDR"
    assert set(available_sources()) == set(ALL)
    for name, (prefix, lam, length) in README_TABLE.items():
        s = get_source(name)
        assert s.name == name
        assert s.dose_rate_constant == pytest.approx(lam, rel=1e-12)
        assert s.active_length_cm == pytest.approx(length, rel=1e-12)
        assert s.files == (prefix + "_F.csv", prefix + "_gL.csv")
        assert "Lambda" in s.provenance and s.provenance.count("#") >= 4
        assert s.r_floor_cm == pytest.approx(length / 2 + dose.R_FLOOR_MARGIN_CM)
        assert get_source(name) is s  # loaded once


def test_data_vendored_and_never_read_from_shared():
    import jointopt.dose as pkg

    data = resources.files("jointopt.dose").joinpath("data")
    for name in ALL:
        for f in get_source(name).files:
            assert data.joinpath(f).is_file()
    assert data.joinpath("ESTRO2012_Flexisource_HDR_along_away.csv").is_file()
    for mod in ("__init__.py", "tg43.py", "sources.py", "dvh.py"):
        text = resources.files(pkg).joinpath(mod).read_text()
        assert "/work/shared" not in text and "shared/data" not in text


@pytest.mark.parametrize("name", ALL)
def test_header_constants_match_readme(name):
    """Lambda and L parsed from the '#' headers of both vendored files equal the README table."""
    from jointopt.dose.sources import _header_constants

    prefix, lam, length = README_TABLE[name]
    for suffix in ("_F.csv", "_gL.csv"):
        text = resources.files("jointopt.dose").joinpath("data").joinpath(prefix + suffix).read_text()
        header = [ln for ln in text.splitlines() if ln.startswith("#")]
        assert _header_constants(header, prefix + suffix) == (lam, length)


def test_source_arrays_read_only():
    s = get_source("Flexisource-HDR")
    for a in (s.anisotropy, s.anisotropy_r_cm, s.anisotropy_theta_deg, s.radial_dose, s.radial_r_cm):
        with pytest.raises(ValueError):
            a[0] = 0
    with pytest.raises(Exception):
        s.dose_rate_constant = 1.0


@pytest.mark.parametrize("name", ALL)
def test_table_sanity(name):
    s = get_source(name)
    th, r, f = s.anisotropy_theta_deg, s.anisotropy_r_cm, s.anisotropy
    assert th[0] == 0 and th[-1] == 180 and np.all(np.diff(th) > 0)
    assert np.all(np.diff(r) > 0) and np.all(np.diff(s.radial_r_cm) > 0)
    assert np.all(np.isfinite(f)) and np.all((f > 0.2) & (f < 1.1))
    np.testing.assert_array_equal(f[np.flatnonzero(th == 90)[0]], 1.0)  # F(r, 90) == 1
    assert s.radial_dose[np.flatnonzero(s.radial_r_cm == 1.0)[0]] == 1.0  # g_L(1) == 1
    assert np.all((s.radial_dose > 0.6) & (s.radial_dose < 1.05))
    assert f.shape == (th.size, r.size)


def test_clrp_phi_an_and_blank_fill():
    s = get_source("mHDR-v2")
    assert s.phi_an is not None and s.phi_an.size == s.anisotropy_r_cm.size
    assert s.phi_an[0] == pytest.approx(1.16)
    assert s.anisotropy_theta_deg[-1] == 180 and s.anisotropy.shape[0] == s.anisotropy_theta_deg.size
    r = list(s.anisotropy_r_cm)
    i0, i180 = 0, s.anisotropy_theta_deg.size - 1
    assert s.anisotropy_filled[i0, r.index(0.25)] and not s.anisotropy_filled[i0, r.index(0.5)]
    assert s.anisotropy[i0, r.index(0.25)] == s.anisotropy[i0, r.index(0.5)]  # nearest defined along r
    assert s.anisotropy[i180, r.index(0.25)] == s.anisotropy[i180, r.index(1.0)] == pytest.approx(0.579)
    assert s.anisotropy_filled.sum() == 19  # 14 cells at r=0.25, 5 at r=0.5
    for name in ALL:
        if name != "mHDR-v2":
            assert get_source(name).phi_an is None
            assert not get_source(name).anisotropy_filled.any()


def test_unknown_source_raises_with_names():
    with pytest.raises(ValueError) as e:
        dose_rate_matrix(np.zeros((1, 3)), np.ones((1, 3)), [[0, 0, 1]], source="Ir-999")
    for name in ALL:
        assert name in str(e.value)
    with pytest.raises(ValueError, match="GammaMedPlus-HDR"):
        along_away("nope", 0, 1)


# ----------------------------------------------------------------------------------------------------------------
# physics
# ----------------------------------------------------------------------------------------------------------------
def test_flexisource_along_away_table():
    z, y, tab = _flexi_along_away()
    Z, Y = np.meshgrid(z, y, indexing="ij")
    R = np.hypot(Z, Y)
    inside = (Y == 0) & (np.abs(Z) <= 0.35 / 2)
    sel = (R >= 0.5) & ~inside
    assert sel.sum() == 226
    ours = along_away("Flexisource-HDR", Z, Y)
    rel = np.abs(ours[sel] / tab[sel] - 1)
    assert rel.max() < 3e-3, rel.max()
    assert np.median(rel) < 5e-4


@pytest.mark.parametrize("name", ALL)
def test_lambda_at_reference_point(name):
    assert along_away(name, 0.0, 1.0) == pytest.approx(README_TABLE[name][1], rel=1e-6)
    assert along_away(name, 0.0, -1.0) == pytest.approx(README_TABLE[name][1], rel=1e-6)
    # and through the matrix path, in mm and Gy/s
    m = dose_rate_matrix([[10.0, 0, 0]], [[0, 0, 0]], [[0, 0, 3.0]], source=name, air_kerma_strength_U=40700.0)
    assert m[0, 0] == pytest.approx(40700.0 * README_TABLE[name][1] * GY_S_PER_CGY_H, rel=1e-9)


@pytest.mark.parametrize("name", ALL)
def test_far_field_inverse_square(name, refs):
    s = get_source(name)
    ref = refs[name]
    for theta in (0.0, 30.0, 90.0, 150.0, 180.0):
        t = math.radians(theta)
        z, y = 10 * math.cos(t), 10 * math.sin(t)
        d = float(along_away(name, z, y))
        g_line = d / (s.dose_rate_constant * ref.gL(10.0) * ref.F(10.0, theta)) * float(ref.G(np.array(0.0),
                                                                                                np.array(1.0)))
        assert abs(g_line * 100.0 - 1.0) < 1e-3, (theta, g_line * 100)


@pytest.mark.parametrize("name", ALL)
def test_along_away_matches_independent_reference(name, refs):
    """Engine == first-principles evaluation (scipy interpolation) for every source, r from the floor to 25 cm."""
    rng = np.random.default_rng(7)
    zs = np.concatenate([rng.uniform(-12, 12, 400), [0.5, -0.5, 2, -2, 7, -7, 15, 0, 0.3, -0.3]])
    ys = np.concatenate([np.abs(rng.uniform(0, 12, 400)), [0, 0, 0, 0, 0, 0, 0, 20, 0, 0]])
    # grid-aligned points (nodes of the tables) and near-axis points
    r_nodes = np.array([0.5, 1, 2, 3, 5, 10])
    th_nodes = np.radians(np.array([0, 1, 3, 10, 45, 90, 135, 170, 177, 179, 180]))
    R, T = np.meshgrid(r_nodes, th_nodes)
    zs = np.concatenate([zs, (R * np.cos(T)).ravel(), [3.0, -3.0]])
    ys = np.concatenate([ys, np.abs(R * np.sin(T)).ravel(), [1e-7, 1e-9]])
    rr = np.hypot(zs, ys)
    keep = rr >= get_source(name).r_floor_cm
    ours = along_away(name, zs[keep], ys[keep])
    theirs = refs[name].along_away(zs[keep], ys[keep])
    np.testing.assert_allclose(ours, theirs, rtol=1e-9)


@pytest.mark.parametrize("name", ALL)
def test_tip_side_convention_and_asymmetry_only_through_F(name, refs):
    """z > 0 (tip side) vs z < 0: G_L and g_L are symmetric, so the dose ratio equals F(r,t)/F(r,180-t)."""
    ref = refs[name]
    for z, y in ((2.0, 0.0), (1.0, 0.3), (3.0, 2.0), (0.6, 0.2), (5.0, 0.05)):
        r = math.hypot(z, y)
        th = math.degrees(math.atan2(y, z))
        ratio = float(along_away(name, z, y) / along_away(name, -z, y))
        assert ratio == pytest.approx(float(ref.F(r, th) / ref.F(r, 180 - th)), rel=1e-10)
    # through the matrix path: direction u points to the tip
    u = np.array([[0.0, 1.0, 0.0]])
    m = dose_rate_matrix([[0, 20.0, 3.0], [0, -20.0, 3.0]], [[0, 0, 0]], u, source=name, air_kerma_strength_U=1.0)
    expect = along_away(name, [2.0, -2.0], [0.3, 0.3]) * GY_S_PER_CGY_H
    np.testing.assert_allclose(m[:, 0], expect, rtol=1e-12)


def test_asymmetric_sources_differ():
    # GammaMed Plus F(2, 10) = 0.7518 vs F(2, 170) = 0.7342: the fore/aft doses must differ accordingly
    a, b = along_away("GammaMedPlus-HDR", [2 * math.cos(math.radians(10)), -2 * math.cos(math.radians(10))],
                      2 * math.sin(math.radians(10)))
    assert a / b == pytest.approx(0.7518 / 0.7342, rel=1e-9)


def test_rotation_about_source_axis():
    rng = np.random.default_rng(2)
    q = np.array([[3.0, -4.0, 7.0]])
    u = rng.normal(size=(1, 3))
    u /= np.linalg.norm(u)
    e1 = np.cross(u[0], [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u[0], e1)
    zs, ys = rng.uniform(-40, 40, 30), rng.uniform(0.5, 40, 30)
    base = None
    for phi in np.linspace(0, 2 * np.pi, 7)[:-1]:
        pts = q + zs[:, None] * u + ys[:, None] * (np.cos(phi) * e1 + np.sin(phi) * e2)
        d = dose_rate_matrix(pts, q, u)[:, 0]
        if base is None:
            base = d
        np.testing.assert_allclose(d, base, rtol=1e-9)
    np.testing.assert_allclose(base, along_away(dose.DEFAULT_SOURCE, zs / 10, ys / 10) * 40700 * GY_S_PER_CGY_H,
                               rtol=1e-9)


@pytest.mark.parametrize("name", ["GammaMedPlus-HDR", "VS2000-HDR", "mHDR-v2"])
def test_rigid_transform_invariance(name):
    dw, du = _catheters(3)
    pts = _points(4, dw, du)
    base = dose_rate_matrix(pts, dw, du, source=name)
    rng = np.random.default_rng(11)
    for k in range(3):
        rot = Rotation.random(random_state=100 + k).as_matrix()
        shift = rng.uniform(-300, 300, 3)
        moved = dose_rate_matrix(pts @ rot.T + shift, dw @ rot.T + shift, du @ rot.T, source=name)
        np.testing.assert_allclose(moved, base, rtol=1e-9, atol=0)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2 ** 31 - 1), scale=st.floats(0.2, 5.0))
def test_rigid_transform_property(seed, scale):
    rng = np.random.default_rng(seed)
    dw = rng.normal(size=(6, 3)) * 10 * scale
    du = rng.normal(size=(6, 3)) * 3  # unnormalised on purpose
    pts = rng.normal(size=(40, 3)) * 20 * scale
    base = dose_rate_matrix(pts, dw, du, source="Generic-TG186")
    rot = Rotation.random(random_state=seed % 1000).as_matrix()
    shift = rng.uniform(-500, 500, 3)
    moved = dose_rate_matrix(pts @ rot.T + shift, dw @ rot.T + shift, du @ rot.T * 0.5, source="Generic-TG186")
    np.testing.assert_allclose(moved, base, rtol=1e-9, atol=0)


# ----------------------------------------------------------------------------------------------------------------
# singular places: r -> 0, on the axis, inside the active length
# ----------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ALL)
def test_small_r_and_axis_finite_and_continuous(name):
    s = get_source(name)
    L, rf = s.active_length_cm, s.r_floor_cm
    z = np.concatenate([np.linspace(-1, 1, 2001), [0, L / 2, -L / 2, 1e-300, -1e-300, rf, -rf]])
    for y in (0.0, 1e-12, 1e-6, 0.01, 0.1):
        v = along_away(name, z, y)
        assert np.all(np.isfinite(v)) and np.all(v > 0)
    # continuity across the floor sphere and at the centre
    for th in (0.0, 20.0, 90.0, 160.0, 180.0):
        t = math.radians(th)
        for r1, r2 in ((rf * (1 - 1e-9), rf * (1 + 1e-9)), (1e-13, 0.0), (1e-9, 1e-10)):
            a = float(along_away(name, r1 * math.cos(t), r1 * math.sin(t)))
            b = float(along_away(name, r2 * math.cos(t), r2 * math.sin(t)))
            assert a == pytest.approx(b, rel=1e-6)
    # value at the dwell = transverse value on the floor sphere
    assert float(along_away(name, 0, 0)) == pytest.approx(float(along_away(name, 0, rf)), rel=1e-12)
    # the floor is below every tabulated-distance check (r >= 0.5 cm is untouched)
    assert rf < 0.5


def test_points_at_dwells_and_on_axis_matrix():
    dw, du = _catheters(5, n_cath=3, per=10)
    pts = np.concatenate([dw, dw + du * 0.5, dw - du * 1.75, dw + du * 1.76, dw + du * 2.5])
    for dt in (np.float64, np.float32):
        m = dose_rate_matrix(pts, dw, du, dtype=dt)
        assert m.dtype == dt and np.all(np.isfinite(m)) and np.all(m > 0)
    m = dose_rate_matrix(pts, dw, du)
    scale = 40700 * GY_S_PER_CGY_H
    n = len(dw)
    np.testing.assert_allclose(np.diag(m[:n]), along_away(dose.DEFAULT_SOURCE, 0, 0) * scale, rtol=1e-12)
    np.testing.assert_allclose(np.diag(m[n:2 * n]), along_away(dose.DEFAULT_SOURCE, 0.05, 0) * scale, rtol=1e-12)
    np.testing.assert_allclose(np.diag(m[4 * n:]), along_away(dose.DEFAULT_SOURCE, 0.25, 0) * scale, rtol=1e-12)


# ----------------------------------------------------------------------------------------------------------------
# API, precision, chunking
# ----------------------------------------------------------------------------------------------------------------
def test_matrix_matches_along_away_random():
    dw, du = _catheters(8)
    pts = _points(9, dw, du, m=400)
    m = dose_rate_matrix(pts, dw, du, source="M19-HDR", air_kerma_strength_U=12345.0)
    d = (pts[:, None, :] - dw[None]) / 10.0
    z = np.einsum("ijk,jk->ij", d, du)
    y = np.linalg.norm(np.cross(d, du[None]), axis=-1)
    np.testing.assert_allclose(m, along_away("M19-HDR", z, y) * 12345.0 * GY_S_PER_CGY_H, rtol=1e-9)


@pytest.mark.parametrize("name", ALL)
def test_float32_close_to_float64(name):
    dw, du = _catheters(12)
    pts = _points(13, dw, du)
    m64 = dose_rate_matrix(pts, dw, du, source=name)
    m32 = dose_rate_matrix(pts, dw, du, source=name, dtype=np.float32)
    assert m32.dtype == np.float32
    np.testing.assert_allclose(m32, m64, rtol=1e-5, atol=0)


def test_dose_gy_equals_matrix_times():
    dw, du = _catheters(21)
    pts = _points(22, dw, du, m=2000)
    rng = np.random.default_rng(5)
    t = rng.uniform(0, 8, len(dw))
    t[::3] = 0.0
    m = dose_rate_matrix(pts, dw, du, source="VS2000-HDR", air_kerma_strength_U=30000)
    d = dose_gy(pts, dw, du, t, source="VS2000-HDR", air_kerma_strength_U=30000)
    assert d.shape == (len(pts),) and d.dtype == np.float64
    np.testing.assert_allclose(d, m @ t, rtol=1e-12)
    assert np.all(dose_gy(pts, dw, du, np.zeros(len(dw))) == 0)


def test_chunking_many_dwells_and_threads(monkeypatch):
    """More dwells than a block (dwell-axis chunking) and several row blocks over threads: same numbers."""
    rng = np.random.default_rng(4)
    n = 70000
    dw = rng.uniform(-30, 30, (n, 3))
    du = rng.normal(size=(n, 3))
    pts = rng.uniform(-30, 30, (3, 3))
    t = rng.uniform(0, 1, n)
    m = dose_rate_matrix(pts, dw, du)
    np.testing.assert_allclose(dose_gy(pts, dw, du, t), m @ t, rtol=1e-11)
    pts = rng.uniform(-30, 30, (3000, 3))
    dw, du = dw[:40], du[:40]
    monkeypatch.setenv("JOINTOPT_DOSE_THREADS", "1")
    one = dose_rate_matrix(pts, dw, du)
    one_gy = dose_gy(pts, dw, du, t[:40])
    monkeypatch.setenv("JOINTOPT_DOSE_THREADS", "3")
    np.testing.assert_array_equal(dose_rate_matrix(pts, dw, du), one)  # deterministic, bit for bit
    np.testing.assert_array_equal(dose_gy(pts, dw, du, t[:40]), one_gy)


def test_mm_units_and_strength_scaling():
    # 2 cm away on the transverse plane of a GammaMed Plus source
    s = get_source("GammaMedPlus-HDR")
    m = dose_rate_matrix([[0, 0, 20.0]], [[0, 0, 0]], [[1.0, 0, 0]], air_kerma_strength_U=1.0)
    assert m[0, 0] == pytest.approx(float(along_away(s.name, 0.0, 2.0)) * GY_S_PER_CGY_H, rel=1e-12)
    two = dose_rate_matrix([[0, 0, 20.0]], [[0, 0, 0]], [[1.0, 0, 0]], air_kerma_strength_U=2.0)
    assert two[0, 0] == pytest.approx(2 * m[0, 0], rel=1e-12)
    # roughly inverse square: 1 cm vs 2 cm
    m1 = dose_rate_matrix([[0, 0, 10.0]], [[0, 0, 0]], [[1.0, 0, 0]], air_kerma_strength_U=1.0)
    assert 3.9 < m1[0, 0] / m[0, 0] < 4.1


def test_input_validation():
    p = np.zeros((2, 3))
    q = np.array([[0, 0, 5.0], [1, 0, 5.0]])
    with pytest.raises(ValueError, match="zero-length"):
        dose_rate_matrix(p, q, [[0, 0, 1.0], [0, 0, 0]])
    with pytest.raises(ValueError):
        dose_rate_matrix(p, q, [[0, 0, 1.0]])
    with pytest.raises(ValueError):
        dose_rate_matrix(np.zeros((2, 2)), q, [[0, 0, 1.0]] * 2)
    with pytest.raises(ValueError):
        dose_rate_matrix([[np.nan, 0, 0]], q, [[0, 0, 1.0]] * 2)
    with pytest.raises(ValueError, match="dtype"):
        dose_rate_matrix(p, q, [[0, 0, 1.0]] * 2, dtype=np.float16)
    with pytest.raises(ValueError):
        dose_gy(p, q, [[0, 0, 1.0]] * 2, [1.0])
    assert dose_rate_matrix(np.zeros((0, 3)), q, [[0, 0, 1.0]] * 2).shape == (0, 2)
    assert dose_rate_matrix(p, np.zeros((0, 3)), np.zeros((0, 3))).shape == (2, 0)
    assert dose_gy(p, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)).tolist() == [0.0, 0.0]
    assert along_away("Flexisource-HDR", np.zeros((2, 3)), np.ones(3)).shape == (2, 3)
