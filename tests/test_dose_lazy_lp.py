"""Row generation on one HiGHS model (jointopt.dose.optimize.lazy_lp): the same optimum and duals as the full LP
solved at once (scipy's linprog, independent of the lazy code), on random dose-like LPs, and statuses."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from jointopt.dose.optimize import lp_sequence as lps
from jointopt.dose.optimize.lazy_lp import RowGroup, solve_lazy
from jointopt.status import Status


def _random_groups(rng, n):
    """A cover group (surrogates), a plain OAR group and a plain keep group, dose-like rates."""
    m_t, m_o = int(rng.integers(20, 200)), int(rng.integers(20, 200))
    A = rng.gamma(1.0, 0.05, (m_t, n))
    B = rng.gamma(1.0, 0.02, (m_o, n))
    p, lim = 7.0, float(rng.uniform(2.0, 6.0))
    w = rng.uniform(0.5, 1.5, m_t) / m_t
    keep = rng.choice(m_t, m_t // 4, replace=False)
    return [RowGroup(("cover", 0), np.arange(m_t), A, -1.0, np.zeros(m_t), p, p, (0.0, 1.0), -w),
            RowGroup(("oar", 0), np.arange(m_o), B, 1.0, np.full(m_o, lim), lim),
            RowGroup(("keep", 0), keep, A * 0.6, -1.0, np.full(keep.size, -p * 0.5), p)]


def _full_lp(c_t, T, groups):
    """The same LP with every row, for scipy.optimize.linprog: columns t, then one per row with a variable."""
    n = len(c_t)
    nv = sum(len(g.b) for g in groups if g.sigma is not None)
    rows, rhs, cost, bounds = [], [], [np.asarray(c_t, float)], [(0, T)] * n
    off = n
    for g in groups:
        m = len(g.b)
        blk = sp.lil_matrix((m, n + nv))
        blk[:, :n] = g.matrix(np.arange(len(g.b)))
        if g.sigma is not None:
            blk[np.arange(m), off + np.arange(m)] = g.sigma
            cost.append(np.asarray(g.var_cost, float))
            bounds += [g.var_bounds] * m
            off += m
        rows.append(blk.tocsr())
        rhs.append(g.b)
    return np.concatenate(cost), sp.vstack(rows).tocsr(), np.concatenate(rhs), bounds


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 12))
def test_row_generation_finds_the_full_lps_optimum_and_duals(seed, n):
    rng = np.random.default_rng(seed)
    groups = _random_groups(rng, n)
    T = 60.0
    c_t = np.full(n, 1e-5 / T)
    res = solve_lazy(c_t, T, groups)
    c, A, b, bounds = _full_lp(c_t, T, groups)
    ref = linprog(c, A_ub=A, b_ub=b, bounds=bounds, method="highs")
    if ref.status == 2:
        assert res.status is Status.INFEASIBLE
        return
    assert ref.status == 0 and res.status is Status.OPTIMAL
    # the objective of the full LP at the lazy point (its surrogates at their best values) is the optimum
    t = res.t
    obj = float(c_t @ t)
    for g in groups:
        Mt = g.matrix(np.arange(len(g.b))) @ t
        assert np.all(Mt - g.b <= 1e-6 * g.scale)  # every row holds, also the ones never in the model
        if g.sigma is not None:
            s = np.clip((g.b - Mt) / g.sigma, *g.var_bounds)
            obj += float(np.asarray(g.var_cost) @ s)
    assert obj == pytest.approx(ref.fun, rel=1e-7, abs=1e-9)
    # the duals (0 for rows never in the model) are an optimal dual of the full LP: y <= 0 and the Lagrangian
    # bound b.y + min over the box of (c - A'y).x equals the optimum (so they price new columns as the full LP's)
    y = np.zeros(len(b))
    off = 0
    for gi, g in enumerate(groups):
        if gi in res.duals:
            idx, yy = res.duals[gi]
            where = {int(i): j for j, i in enumerate(g.index)}
            y[off + np.array([where[int(i)] for i in idx], int)] = yy
        off += len(g.b)
    assert np.all(y <= 1e-9)
    d = c - A.T @ y
    lo = np.array([bd[0] for bd in bounds], float)
    hi = np.array([bd[1] for bd in bounds], float)
    bound = float(b @ y + np.sum(np.where(d > 0, d * lo, d * hi)))
    assert bound == pytest.approx(ref.fun, rel=1e-6, abs=1e-8)


def test_rows_outside_the_model_still_hold_and_few_rows_enter():
    rng = np.random.default_rng(3)
    n = 20
    m = 5000
    A = rng.gamma(1.0, 0.05, (m, n))
    B = rng.gamma(1.0, 0.02, (m, n))
    groups = [RowGroup(("cover", 0), np.arange(m), A, -1.0, np.zeros(m), 7.0, 7.0, (0.0, 1.0), -np.full(m, 1.0 / m)),
              RowGroup(("oar", 0), np.arange(m), B, 1.0, np.full(m, 3.0), 3.0)]
    res = solve_lazy(np.full(n, 1e-7), 60.0, groups)
    assert res.status is Status.OPTIMAL
    assert np.all(B @ res.t <= 3.0 * (1 + 1e-7))
    assert res.rows < 0.5 * 2 * m  # the point of it


def test_an_infeasible_lp_is_a_status():
    # one dwell, one point that must get 100 Gy from at most 60 s x 1 Gy/s
    g = RowGroup(("keep", 0), np.arange(1), np.ones((1, 1)), -1.0, np.array([-100.0]), 7.0, eager=True)
    res = solve_lazy(np.zeros(1), 60.0, [g])
    assert res.status is Status.INFEASIBLE and res.t is None


def test_lp_sequence_on_every_point_holds_its_limits_exactly():
    # the sequence's point satisfies every OAR point's limit (outside the released volume), not only the rows
    # that entered the model
    rng = np.random.default_rng(11)
    n = 10
    tA = rng.gamma(1.0, 0.08, (600, n))
    oA = rng.gamma(1.0, 0.03, (800, n))
    p = lps.DVProblem((tA,), (np.full(600, 0.01),), (7.0,), (oA,), (np.full(800, 0.01),), (4.0,), (2.0,), 60.0,
                      0.6)
    r = lps.solve_dose_volume_lp(p, polish=0.5)
    assert r.feasible
    d = oA @ r.dwell_times_s
    assert float(np.sort(d)[::-1][200:].max()) <= 4.0  # beyond the hottest 2 cm^3 (200 points), all <= limit
