"""Coverage metric Q(n, delta) (seed eqs. 1-2): analytic cases, monotonicity, rigid-transform invariance."""
from __future__ import annotations

import numpy as np
import trimesh
from hypothesis import given, strategies as st

from jointopt.evaluate import coverage_curve, coverage_radii
from jointopt.geometry.meshes import grid_points_in_mesh
from jointopt.geometry import rotation_between


def test_one_dwell_and_a_sphere():
    R, d = 8.0, 20.0
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=R)
    pts = grid_points_in_mesh(sphere, 0.5)
    dwell = np.array([[d, 0.0, 0.0]])
    radii = coverage_radii(pts, dwell)
    # the farthest target point is (almost) the far pole: delta = centre distance + radius
    assert d + R - 0.6 <= radii[1] <= d + R + 1e-9
    assert radii[5] is None and radii[12] is None and radii[20] is None


def test_no_dwells_gives_null():
    assert coverage_radii(np.zeros((4, 3)), np.zeros((0, 3))) == {1: None, 5: None, 12: None, 20: None}


def test_radius_is_the_exact_100_percent_point_of_the_curve(rng):
    pts = rng.normal(size=(300, 3)) * 5
    dw = rng.normal(size=(30, 3)) * 8
    r = coverage_radii(pts, dw)
    for n in (1, 5, 12, 20):
        q = coverage_curve(pts, dw, n, np.array([r[n] - 1e-9, r[n]]))
        assert q[0] < 100.0 and q[1] == 100.0


pts_st = st.integers(1, 40).flatmap(lambda k: st.lists(st.tuples(*[st.floats(-20, 20)] * 3), min_size=k, max_size=k))


@given(targets=pts_st, dwells=pts_st, extra=pts_st)
def test_monotone_in_delta_and_in_dwells(targets, dwells, extra):
    T = np.array(targets, dtype=float)
    D = np.array(dwells, dtype=float)
    X = np.vstack([D, np.array(extra, dtype=float)])
    deltas = np.linspace(0, 80, 50)
    for n in (1, 5):
        q = coverage_curve(T, D, n, deltas)
        assert np.all(np.diff(q) >= 0)
    a = coverage_radii(T, D)
    b = coverage_radii(T, X)
    for n in (1, 5, 12, 20):
        if a[n] is not None:
            assert b[n] is not None and b[n] <= a[n] + 1e-12


def test_rigid_transform_invariance(rng):
    T = rng.normal(size=(200, 3)) * 6
    D = rng.normal(size=(25, 3)) * 9
    R = rotation_between(np.array([0, 0, 1.0]), np.array([0.2, -0.7, 0.3]) / np.linalg.norm([0.2, -0.7, 0.3]))
    t = np.array([40.0, -12.0, 7.0])
    a = coverage_radii(T, D)
    b = coverage_radii(T @ R.T + t, D @ R.T + t)
    for n in a:
        assert (a[n] is None and b[n] is None) or abs(a[n] - b[n]) < 1e-9
    # and through the target grid: a moved mesh gives the same radii within the grid spacing
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=7.0)
    moved = mesh.copy()
    moved.apply_transform(np.block([[R, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    r1 = coverage_radii(grid_points_in_mesh(mesh, 1.0), D)
    r2 = coverage_radii(grid_points_in_mesh(moved, 1.0), D @ R.T + t)
    for n in (1, 5, 12, 20):
        assert abs(r1[n] - r2[n]) < 1.0
