"""Analytic and property tests of the arc steering (seed eqs. 3-6) and the geometric helpers."""
from __future__ import annotations

import numpy as np
from hypothesis import given, strategies as st

from jointopt.geometry import (arc_states, bend_radius_ok, densify_polyline, polyline_polyline_distance,
                               reachability_distance, rotation_between, sample_arc, segment_segment_distance,
                               steer, turning_radii)

Z = np.array([0.0, 0.0, 1.0])
O = np.zeros(3)


def test_eq3_to_5_known_quarter_circle():
    # from the origin heading +z, the point (0, 10, 10) lies on a quarter circle of radius 10 bending to +y
    kappa, theta, length, normal = steer(O[None], Z[None], np.array([0.0, 10.0, 10.0]))
    assert np.isclose(1 / kappa[0], 10.0)
    assert np.isclose(theta[0], np.pi / 2)
    assert np.isclose(length[0], 10.0 * np.pi / 2)
    assert np.allclose(normal[0], [0, 1, 0])


def test_eq3_radius_formula_matches_seed():
    # seed eq. 3: r = (x^2 + y^2 + z^2) / (2 sqrt(x^2 + y^2)); eq. 5: l = r atan2(z, r - sqrt(x^2 + y^2))
    x, y, z = 3.0, -4.0, 12.0
    r = (x * x + y * y + z * z) / (2 * np.hypot(x, y))
    l = r * np.arctan2(z, r - np.hypot(x, y))
    kappa, _, length, _ = steer(O[None], Z[None], np.array([x, y, z]))
    assert np.isclose(1 / kappa[0], r) and np.isclose(length[0], l)


def test_straight_ahead_is_a_zero_curvature_arc():
    kappa, theta, length, _ = steer(O[None], Z[None], np.array([0, 0, 7.0]))
    assert kappa[0] == 0 and theta[0] == 0 and np.isclose(length[0], 7.0)


def test_eq6_unreachable_points_are_infinitely_far():
    r_min = 10.0
    behind = np.array([0.0, 1.0, -5.0])  # behind the tangent: theta < 0
    too_tight = np.array([0.0, 5.0, 2.0])  # needs r < r_min
    ok = np.array([0.0, 1.0, 20.0])
    d = reachability_distance(np.repeat(O[None], 3, 0), np.repeat(Z[None], 3, 0),
                              np.vstack([behind, too_tight, ok]), r_min)
    assert np.isinf(d[0]) and np.isinf(d[1]) and np.isfinite(d[2])
    assert d[2] >= np.linalg.norm(ok)  # an arc is never shorter than the chord


vec = st.tuples(*[st.floats(-30, 30, allow_nan=False)] * 3).map(np.array)


@given(q=vec, tang=vec)
def test_steered_arc_ends_at_target_and_respects_bound(q, tang):
    if np.linalg.norm(tang) < 1e-3 or np.linalg.norm(q) < 1e-3:
        return
    t = tang / np.linalg.norm(tang)
    kappa, theta, length, normal = steer(O[None], t[None], q)
    if not np.isfinite(length[0]):
        return
    pts, tans = arc_states(O, t, normal[0], kappa[0], np.array([0.0, length[0]]))
    assert np.allclose(pts[-1], q, atol=1e-6 * max(1.0, np.linalg.norm(q)))
    d = reachability_distance(O[None], t[None], q, 10.0)
    assert np.isinf(d[0]) or 1 / max(kappa[0], 1e-300) >= 10.0 * (1 - 1e-9)


@given(q=vec, tang=vec, step=st.floats(0.5, 10))
def test_extended_arc_never_bends_tighter_than_rmin_and_tangent_is_consistent(q, tang, step):
    r_min = 10.0
    if np.linalg.norm(tang) < 1e-3:
        return
    t = tang / np.linalg.norm(tang)
    kappa, theta, length, normal = steer(O[None], t[None], q)
    if not np.isfinite(reachability_distance(O[None], t[None], q, r_min)[0]):
        return
    l = min(length[0], step)
    pts, tans = sample_arc(O, t, normal[0], kappa[0], l, 0.05)
    assert bend_radius_ok(pts, r_min).all()
    # tangent = derivative of position (central differences)
    fd = (pts[2:] - pts[:-2])
    fd /= np.linalg.norm(fd, axis=1, keepdims=True)
    tn = tans[1:-1] / np.linalg.norm(tans[1:-1], axis=1, keepdims=True)
    assert np.all(np.einsum("ij,ij->i", fd, tn) > 1 - 1e-5)
    assert np.allclose(np.linalg.norm(tans, axis=1), 1.0)


def test_turning_radius_exact_on_a_circle_and_bend_test_is_tight():
    s = np.linspace(0, 10 * np.pi, 200)
    circle = np.stack([10 * np.cos(s / 10), 10 * np.sin(s / 10), 0 * s], axis=1)
    assert np.allclose(turning_radii(circle), 10.0)
    assert bend_radius_ok(circle, 10.0).all()
    assert not bend_radius_ok(circle, 10.01).all()


def test_segment_distance_against_brute_force(rng):
    for _ in range(50):
        p0, p1, q0, q1 = rng.normal(size=(4, 3)) * 5
        s = np.linspace(0, 1, 400)
        A = p0 + s[:, None] * (p1 - p0)
        B = q0 + s[:, None] * (q1 - q0)
        brute = np.linalg.norm(A[:, None] - B[None], axis=2).min()
        exact = segment_segment_distance(p0, p1, q0, q1)[0]
        assert exact <= brute + 1e-9 and brute - exact < 0.05


def test_polyline_distance_parallel_lines():
    a = densify_polyline(np.array([[0, 0, 0], [0, 0, 50.0]]), 0.5)
    b = a + np.array([3.5, 0, 0])
    assert np.isclose(polyline_polyline_distance(a, b), 3.5)


def test_rotation_between_maps_vectors():
    R = rotation_between(np.array([0, 0, 1.0]), np.array([1.0, 1, 0]) / np.sqrt(2))
    assert np.allclose(R @ [0, 0, 1], np.array([1, 1, 0]) / np.sqrt(2))
    assert np.isclose(np.linalg.det(R), 1.0)
