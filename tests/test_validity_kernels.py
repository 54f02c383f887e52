"""The compiled validity queries (jointopt.channels._kernels, geometry._arcs_kernel) against the numpy and
cKDTree computations they replaced, on random obstacles, points and trees: the same decisions and values."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from jointopt.channels import ChannelObstacles
from jointopt.geometry import densify_polyline, reachability_distance
from jointopt.geometry._arcs_kernel import nearest_reachable


def _reference_min_distance(chunks, points, upper_bound_mm, spacing_mm):
    """The cKDTree version ChannelObstacles used before its hash grid."""
    d, _ = cKDTree(np.vstack(chunks)).query(points, distance_upper_bound=upper_bound_mm + spacing_mm)
    return np.sqrt(np.maximum(d * d - (spacing_mm / 2) ** 2, 0.0))


def _random_polylines(rng, n_lines, spread_mm):
    return [np.cumsum(rng.normal(0, 3.0, (int(rng.integers(2, 8)), 3)), axis=0) + rng.uniform(-spread_mm, spread_mm, 3)
            for _ in range(n_lines)]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_lines=st.integers(1, 6), spread=st.sampled_from([2.0, 20.0, 400.0]),
       ub=st.sampled_from([0.5, 2.5, 3.7, 9.0, np.inf]))
def test_min_distance_is_the_kd_tree_answer(seed, n_lines, spread, ub):
    rng = np.random.default_rng(seed)
    obs = ChannelObstacles(spacing_mm=0.25)
    lines = _random_polylines(rng, n_lines, spread)
    for pl in lines:
        obs.add_polyline(pl)
    chunks = [densify_polyline(pl, 0.25) for pl in lines]
    allp = np.vstack(chunks)
    # points near the obstacles, on them, and far outside the grid's box
    pts = np.vstack([allp[rng.integers(0, len(allp), 40)] + rng.normal(0, 2.0, (40, 3)),
                     allp[rng.integers(0, len(allp), 5)],
                     rng.uniform(-3 * spread - 50, 3 * spread + 50, (20, 3))])
    got = obs.min_distance(pts, upper_bound_mm=ub)
    want = _reference_min_distance(chunks, pts, ub, 0.25)
    assert np.array_equal(np.isinf(got), np.isinf(want))
    fin = np.isfinite(want)
    assert np.allclose(got[fin], want[fin], rtol=0, atol=1e-12)
    # a copy shares the grid; adding to the copy does not change the original
    cp = obs.copy_with(np.array([[0.0, 0, 0], [1.0, 1, 1]]))
    assert np.array_equal(obs.min_distance(pts, upper_bound_mm=ub), got)
    assert np.all(cp.min_distance(pts, upper_bound_mm=ub) <= got)


def test_empty_obstacles_are_infinitely_far():
    obs = ChannelObstacles()
    assert obs.empty and np.all(np.isinf(obs.min_distance(np.zeros((3, 3)), upper_bound_mm=3.0)))


def _reference_masks(checker, P):
    """The numpy version of ValidityChecker.points_mask / free_mask."""
    f = checker.field
    wall = f(P) >= checker.wall_requirement_mm
    h = f.walls.height_mm(P)
    out = []
    for hmin in (-1e-9, 0.0):
        ok = wall & (h >= hmin)
        if not checker.obstacles.empty and ok.any():
            sep = np.hypot(checker.separation_mm, checker.check_spacing_mm / 2)
            ok[ok] = checker.obstacles.min_distance(P[ok], upper_bound_mm=sep) >= sep
        out.append(ok)
    return out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_lines=st.integers(0, 4))
def test_checker_masks_are_the_numpy_rules(open_box, seed, n_lines):
    case, env = open_box
    rng = np.random.default_rng(seed)
    obs = ChannelObstacles()
    for _ in range(n_lines):
        a, b = rng.uniform([-18, -18, 2], [18, 18, 58], (2, 3))
        obs.add_polyline(np.array([a, b]))
    checker = env.checker(obs, 0.25)
    lo, hi = env.field.bounds_mm
    P = np.vstack([lo + rng.random((300, 3)) * (hi - lo),
                   rng.uniform([-20, -20, -0.5], [20, 20, 0.5], (50, 3)),   # across the base plane
                   np.c_[rng.uniform(-5, 5, (10, 2)), np.zeros(10)]])  # on it
    want_mask, want_free = _reference_masks(checker, P)
    assert np.array_equal(checker.points_mask(P), want_mask)
    assert np.array_equal(checker.free_mask(P), want_free)
    for chunk in np.array_split(np.arange(len(P)), 37):
        assert checker.points_ok(P[chunk]) == bool(want_mask[chunk].all())
        first = checker.first_free(P[chunk])
        assert first == (int(np.argmax(want_free[chunk])) if want_free[chunk].any() else -1)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 300), r_min=st.sampled_from([5.0, 10.0, 30.0]))
def test_nearest_reachable_is_the_argmin_of_the_reachability_distance(seed, n, r_min):
    rng = np.random.default_rng(seed)
    P = rng.uniform(-30, 30, (n + 5, 3))
    T = rng.normal(size=(n + 5, 3))
    T /= np.linalg.norm(T, axis=1)[:, None]
    P[: n // 3] = P[0]  # ties: repeated states
    T[: n // 3] = T[0]
    for q in (rng.uniform(-30, 30, 3), P[min(1, n - 1)] + 1e-9 * T[min(1, n - 1)], P[0] + 4.0 * T[0]):
        d = reachability_distance(P[:n], T[:n], q, r_min)
        i, di = nearest_reachable(P, T, n, q, 1.0 / r_min * (1 + 1e-12))
        if np.isfinite(d).any():
            # the same node and distance (to the last bits: the sums' order is numpy's, which numpy may change)
            assert d[i] <= d.min() * (1 + 1e-13) and abs(di - d[i]) <= 1e-13 * d[i]
        else:
            assert np.isinf(di)


def _reference_run_along(reps, free, si, d, tol, w, max_len):
    """The numpy version of jointopt.candidates._run_along (with a stable sort)."""
    rel = reps[free] - reps[si]
    s = rel @ d
    perp = np.linalg.norm(rel - s[:, None] * d, axis=1)
    near = perp <= tol
    if not near.any():
        return None
    idx, s = free[near], s[near]
    order = np.argsort(s, kind="stable")
    s, idx = s[order], idx[order]
    k0 = min(max(int(np.searchsorted(s, 0.0)), 0), len(s) - 1)
    lo = hi = k0
    while lo > 0 and s[lo] - s[lo - 1] <= 1.5 * w and s[hi] - s[lo - 1] <= max_len:
        lo -= 1
    while hi < len(s) - 1 and s[hi + 1] - s[hi] <= 1.5 * w and s[hi + 1] - s[lo] <= max_len:
        hi += 1
    return idx[lo:hi + 1], s[lo], s[hi]


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 400), tol=st.sampled_from([0.5, 2.5, 6.0]))
def test_candidate_runs_are_the_numpy_runs(seed, n, tol):
    from jointopt.candidates import _run_along

    rng = np.random.default_rng(seed)
    reps = rng.uniform(-20, 20, (n, 3))
    reps[rng.random(n) < 0.2] = np.round(reps[0])  # repeated points: ties in s
    free = np.sort(rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False)).astype(np.int64)
    si = int(free[rng.integers(len(free))])
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    got = _run_along(reps, free, si, d, tol, 2.5, 40.0)
    want = _reference_run_along(reps, free, si, d, tol, 2.5, 40.0)
    assert (got is None) == (want is None)
    if got is not None:
        assert np.array_equal(got[0], want[0])
        assert np.isclose(got[1], want[1], rtol=0, atol=1e-12) and np.isclose(got[2], want[2], rtol=0, atol=1e-12)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 60))
def test_superset_duplicate_test_is_the_one_at_a_time_loop(seed, k):
    """The superset's vectorized near-duplicate test (jointopt.candidates._near_duplicate) decides as the loop over
    the kept segments it replaced, ends exactly w away (ties) and a few ulps either side included."""
    from jointopt.candidates import _near_duplicate

    rng = np.random.default_rng(seed)
    w = 2.5
    ends = rng.uniform(-6, 6, (k, 2, 3))
    a, b = rng.uniform(-6, 6, 3), rng.uniform(-6, 6, 3)
    j = int(rng.integers(k))  # one kept segment with its ends at (about) w from a and b, either way round
    for i, p in enumerate((a, b) if rng.random() < 0.5 else (b, a)):
        u = rng.normal(size=3)
        ends[j, i] = p + np.nextafter(w, rng.choice([0.0, np.inf])) * u / np.linalg.norm(u) if rng.random() < 0.5 \
            else p + w * np.eye(3)[int(rng.integers(3))]

    def loop():
        return any((np.linalg.norm(s - a) < w and np.linalg.norm(t - b) < w)
                   or (np.linalg.norm(s - b) < w and np.linalg.norm(t - a) < w) for s, t in ends)

    assert _near_duplicate(ends, a, b, w) == loop()


def _grid(walls, spacing_mm):
    lo = walls.implant_vertices.min(axis=0) - 2 * spacing_mm
    hi = walls.implant_vertices.max(axis=0) + 2 * spacing_mm
    shape = tuple(int(x) for x in np.ceil((hi - lo) / spacing_mm).astype(int) + 1)
    axes = [lo[i] + spacing_mm * np.arange(shape[i]) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3), shape


def test_grid_sign_is_every_nodes_own_winding_number(open_box, monkeypatch):
    """The clearance grid asks the winding number only near the surface and once per region elsewhere; the
    grid equals the one where every node asks it (the fallback), here and on a mesh with a hole, where the audit
    must see the disagreement and fall back."""
    import igl

    from jointopt.channels import validity

    case, env = open_box
    walls = env.walls
    P, shape = _grid(walls, 1.5)
    new = walls.clearance_mm(P, band_mm=4.0, grid_shape=shape)
    monkeypatch.setattr(validity, "_grid_inside", lambda *a: None)
    old = walls.clearance_mm(P, band_mm=4.0, grid_shape=shape)
    monkeypatch.undo()
    assert np.array_equal(new, old) and (new > 0).any() and (new < 0).any()
    # every node's own winding number, directly
    V, F = walls.implant_vertices, walls.implant_faces
    w = np.asarray(igl.fast_winding_number(V, F, P)) > 0.5
    d = np.abs(np.asarray(igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_UNSIGNED)[0]))
    assert np.array_equal(validity._grid_inside(P, V, F, np.where(d <= 4.0, d, np.inf), shape), w)
    # a box with its top removed is not closed: propagated signs disagree with the nodes' own; None (fall back)
    top = np.nonzero(V[F].mean(axis=1)[:, 2] > V[:, 2].max() - 1e-6)[0]
    F_open = np.delete(F, top, axis=0)
    d_open = np.abs(np.asarray(igl.signed_distance(P, V, F_open, sign_type=igl.SIGNED_DISTANCE_TYPE_UNSIGNED)[0]))
    assert validity._grid_inside(P, V, F_open, np.where(d_open <= 4.0, d_open, np.inf), shape) is None


def _reference_sample_arc(p, t, normal, kappa, length, spacing):
    """The numpy version of geometry.sample_arc."""
    from jointopt.geometry import arc_states

    n = max(1, int(np.ceil(length / spacing - 1e-9)))
    return arc_states(p, t, normal, kappa, np.linspace(0.0, length, n + 1))


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), kappa=st.sampled_from([0.0, 1e-9, 5e-7, 2e-6, 0.01, 0.1]),
       length=st.sampled_from([0.0, 1e-7, 0.25, 3.3, 6.0, 40.0]), spacing=st.sampled_from([0.1, 0.25, 1.0]))
def test_compiled_arc_sampling_and_steering_are_numpys(seed, kappa, length, spacing):
    from jointopt.channels.rrt import ArcSpace
    from jointopt.geometry import any_perpendicular, sample_arc, steer

    rng = np.random.default_rng(seed)
    p = rng.uniform(-30, 30, 3)
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    nrm = any_perpendicular(t[None])[0]
    got = sample_arc(p, t, nrm, kappa, length, spacing)
    want = _reference_sample_arc(p, t, nrm, kappa, length, spacing)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    space = ArcSpace(10.0)
    for q in (rng.uniform(-30, 30, 3), p + 5.0 * t, p - 5.0 * t, p + 3.0 * nrm):
        k, th, ln, nn = (x[0] for x in steer(p[None], t[None], q))
        ok = th >= 0 and k <= (1 + 1e-12) / 10.0 and np.isfinite(ln)
        arc = space.steer(p, t, q, 6.0)
        assert (arc is None) == (not ok)
        if arc is not None:
            assert arc[0] == k and arc[2] == min(ln, 6.0) and np.array_equal(arc[1], nn)
