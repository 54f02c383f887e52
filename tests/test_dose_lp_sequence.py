"""The LP sequence for the dose-volume model (jointopt.dose.optimize.lp_sequence): analytic optima, feasibility,
pricing, statuses."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jointopt.dose.optimize import DoseProblem, optimize
from jointopt.dose.optimize import lp_sequence as lps
from jointopt.dose.optimize.problem import DoseStructure
from jointopt.status import Status


def _problem(tA, oA, *, rx=7.0, lim=4.0, allow=0.0, T=60.0, v150=None, weighting="mean"):
    tA = [np.asarray(a, float) for a in tA]
    oA = [np.asarray(a, float) for a in oA]
    return lps.DVProblem(tuple(tA), tuple(np.ones(len(a)) for a in tA), tuple(rx for _ in tA), tuple(oA),
                          tuple(np.ones(len(a)) for a in oA), tuple(lim for _ in oA), tuple(allow for _ in oA),
                          T, v150, 1.5, 1e-6, weighting)


def test_single_point_is_covered_with_the_prescription_dose():
    p = _problem([[[0.5]]], [])
    r = lps.solve_dose_volume_lp(p)
    assert r.status is Status.FEASIBLE and not r.failed
    assert r.feasible and r.objective == pytest.approx(1.0)
    assert 0.5 * r.dwell_times_s[0] >= 7.0  # covered
    assert r.dwell_times_s[0] <= 60.0


def test_oar_limit_decides_which_points_can_be_covered():
    # two target points, two dwells; dwell 0 covers point 0 but hits the OAR, dwell 1 covers point 1 only
    tA = [[[1.0, 0.0], [0.0, 1.0]]]
    oA = [[[1.0, 0.0]]]  # 7 Gy at the OAR if point 0 is covered, limit 4 Gy, no allowance
    r = lps.solve_dose_volume_lp(_problem(tA, oA))
    assert r.feasible
    assert r.v100_fraction[0] == pytest.approx(0.5)  # the known optimum: only point 1
    assert float((np.asarray(oA[0]) @ r.dwell_times_s)[0]) <= 4.0 + 1e-6
    # exactly 1 cm^3 above the limit already makes D1cc exceed it (DVH convention): still only point 1
    assert lps.solve_dose_volume_lp(_problem(tA, oA, allow=1.0)).v100_fraction[0] == pytest.approx(0.5)
    # with a 1.5 cm^3 allowance the 1 cm^3 OAR point may exceed: both covered
    r2 = lps.solve_dose_volume_lp(_problem(tA, oA, allow=1.5))
    assert r2.v100_fraction[0] == pytest.approx(1.0)


def test_v150_cap_is_respected():
    # one dwell, points at decreasing dose rate: covering all would make the near ones hot
    rates = np.array([[4.0], [2.0], [1.2], [1.0]]) / 10
    p = _problem([rates], [], v150=0.25)
    r = lps.solve_dose_volume_lp(p)
    d = rates[:, 0] * r.dwell_times_s[0]
    assert r.feasible
    assert (d > 1.5 * 7.0).sum() <= 1  # at most 25 % of 4 equal-volume points hot
    assert r.v100_fraction[0] == pytest.approx(0.5)  # optimum: t in [35, 52.5] s covers 2 of 4 with 1 hot


@pytest.mark.parametrize("seed", range(6))
def test_random_problems_give_feasible_points(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 8))
    tA = [rng.random((30, n)) * 0.3, rng.random((20, n)) * 0.2]
    oA = [rng.random((25, n)) * 0.2]
    p = _problem(tA, oA, lim=5.0, allow=3.0, v150=0.5)
    r = lps.solve_dose_volume_lp(p, polish=0.5)
    obj, cov, ok = lps.evaluate(p, np.asarray(r.dwell_times_s))
    assert ok and r.feasible
    assert obj == pytest.approx(r.objective)
    assert np.all(np.asarray(r.dwell_times_s) >= 0) and np.all(np.asarray(r.dwell_times_s) <= 60.0 + 1e-9)


def test_reduced_costs_price_columns():
    rng = np.random.default_rng(3)
    tA = [rng.random((40, 4)) * 0.15]
    oA = [rng.random((30, 4)) * 0.1]
    p = _problem(tA, oA, lim=5.0, allow=2.0, v150=0.5)
    r = lps.solve_dose_volume_lp(p)
    # a column that delivers nothing only costs its dwell-time penalty
    rc0 = lps.reduced_costs(p, r, [np.zeros((40, 1))], [np.zeros((30, 1))])
    assert rc0[0] == pytest.approx(1e-5 / 60.0)
    # a copy of a column strictly between its bounds (basic in the LP) has reduced cost ~0
    t = np.asarray(r.dwell_times_s)
    inner = np.flatnonzero((t > 1e-6) & (t < 60 - 1e-6))
    if inner.size:
        k = int(inner[0])
        rc = lps.reduced_costs(p, r, [tA[0][:, [k]]], [oA[0][:, [k]]])
        assert abs(rc[0]) < 1e-6
    # a column of pure target dose far below the OAR is worth something when coverage is incomplete
    if r.v100_fraction[0] < 1.0:
        rc_good = lps.reduced_costs(p, r, [np.full((40, 1), 0.2)], [np.zeros((30, 1))])
        assert rc_good[0] < 0


def test_evaluate_uses_the_dvh_thresholds():
    # one dwell; point 0 gets exactly the prescription (covered, as V100 counts it), point 1 exactly 1.5 p (hot,
    # as V150 counts it), the OAR point exactly its limit (not over it, as D2cc <= limit)
    p = _problem([np.array([[7.0], [10.5]])], [np.array([[4.0]])], lim=4.0, v150=0.4, T=2.0)
    obj, cov, ok = lps.evaluate(p, np.array([1.0]))
    assert cov[0] == 1.0
    assert not ok  # 50 % of the target at >= 1.5 p breaks the 40 % cap
    p2 = _problem([np.array([[7.0], [10.5]])], [np.array([[4.0]])], lim=4.0, v150=0.5, T=2.0)
    assert lps.evaluate(p2, np.array([1.0]))[2]


def _random_problem(seed, n):
    rng = np.random.default_rng(seed)
    tA = [rng.random((30, n)) * 0.3, rng.random((20, n)) * 0.2]
    oA = [rng.random((25, n)) * 0.2]
    return _problem(tA, oA, lim=5.0, allow=3.0, v150=0.5)


@pytest.mark.parametrize("seed", range(8))
def test_rounds_never_lower_a_target_v100_or_d90(seed):
    # every round after the first keeps the covered points and each target's D90: more rounds never lose
    p = _random_problem(seed, 6)
    one = lps.solve_dose_volume_lp(p, rounds=1)
    many = lps.solve_dose_volume_lp(p, rounds=8, polish=0.5)
    assert one.feasible and many.feasible
    assert np.all(np.asarray(many.v100_fraction) >= np.asarray(one.v100_fraction) - 1e-12)
    t1, t8 = np.asarray(one.dwell_times_s), np.asarray(many.dwell_times_s)
    if one.objective > 0:
        assert np.all(lps.d90_gy(p, t8) >= lps.d90_gy(p, t1) * (1 - 1e-6))


@pytest.mark.parametrize("seed", range(8))
def test_more_dwell_positions_started_from_the_plan_never_lose(seed):
    # the plan of a subset of the dwell positions (zeros at the others) is the start: the superset's plan has no
    # target with a lower V100 or D90, and the objective does not drop
    full = _random_problem(100 + seed, 7)
    sub = lps.DVProblem(tuple(a[:, :4] for a in full.target_rates), full.target_volumes_cm3, full.prescription_gy,
                         tuple(b[:, :4] for b in full.oar_rates), full.oar_volumes_cm3, full.limit_gy,
                         full.allowance_cm3, full.max_dwell_time_s, full.v150_max_fraction)
    r_sub = lps.solve_dose_volume_lp(sub, polish=0.5)
    start = np.concatenate([np.asarray(r_sub.dwell_times_s), np.zeros(3)])
    r = lps.solve_dose_volume_lp(full, polish=0.5, start=start)
    assert r.feasible
    assert r.objective >= r_sub.objective - 1e-12
    assert np.all(np.asarray(r.v100_fraction) >= np.asarray(r_sub.v100_fraction) - 1e-12)
    assert np.all(lps.d90_gy(full, np.asarray(r.dwell_times_s)) >= lps.d90_gy(sub, np.asarray(r_sub.dwell_times_s)) * (1 - 1e-6))


@pytest.mark.parametrize("seed", range(6))
def test_multistart_is_the_best_of_its_starts(seed):
    # zero alone is the LP sequence bit for bit; zero + uniform is at least as good as either, and the winner is
    # named; a given start joins them and is never lost
    p = _random_problem(200 + seed, 6)
    zero = lps.solve_dose_volume_lp(p, polish=0.5)
    uni = lps.solve_dose_volume_lp(p, polish=0.5, release_from=np.full(6, p.max_dwell_time_s))
    only, name = lps.solve_dose_volume_multistart(p, polish=0.5)
    assert name == "zero" and np.array_equal(only.dwell_times_s, zero.dwell_times_s)
    both, name = lps.solve_dose_volume_multistart(p, polish=0.5, starts=("zero", "uniform"))
    assert both.objective == max(zero.objective, uni.objective)
    assert name == ("uniform" if uni.objective > zero.objective + 1e-9 else "zero")
    given, name = lps.solve_dose_volume_multistart(p, polish=0.5, start=np.asarray(both.dwell_times_s))
    assert given.objective >= both.objective - 1e-12
    with pytest.raises(ValueError, match="starts"):
        lps.solve_dose_volume_multistart(p, starts=("warm",))


def test_an_infeasible_start_is_ignored():
    p = _random_problem(5, 5)
    r = lps.solve_dose_volume_lp(p, start=np.full(5, 60.0))  # everything hot: breaks the V150 cap and the OAR
    assert not lps.evaluate(p, np.full(5, 60.0))[2]
    assert r.feasible and r.objective == pytest.approx(lps.solve_dose_volume_lp(p).objective)


def test_a_failed_first_lp_is_its_status(monkeypatch):
    # the first hard LP fails (numerical difficulties): the result says SOLVER_ERROR, not an ad hoc string, and
    # optimize() reports no dwell times
    p = _random_problem(2, 4)
    monkeypatch.setattr(lps, "_hard_lp", lambda *a, **k: Status.SOLVER_ERROR)
    r = lps.solve_dose_volume_lp(p)
    assert r.status is Status.SOLVER_ERROR and r.failed and "failed" in r.message
    tg = tuple(DoseStructure.target(a, v, rx) for a, v, rx in zip(p.target_rates, p.target_volumes_cm3,
                                                                    p.prescription_gy))
    og = tuple(DoseStructure.oar(b, v, lim, allowance_cm3=alw) for b, v, lim, alw in zip(
        p.oar_rates, p.oar_volumes_cm3, p.limit_gy, p.allowance_cm3))
    plan = optimize(DoseProblem(tg, og, p.max_dwell_time_s, p.v150_max_fraction), "dose_volume_lp")
    assert plan.status is Status.SOLVER_ERROR and plan.dwell_times_s is None


def test_hard_lp_reports_the_solvers_status(monkeypatch):
    # HiGHS stops at a limit: the hard LP returns that status (no dwell times), through the lazy LP's map
    import jointopt.dose.optimize.lazy_lp as lazy

    monkeypatch.setattr(lazy, "_status", lambda h: Status.TIME_LIMIT)
    p = _random_problem(3, 4)
    out = lps._hard_lp(p, np.zeros(4), [np.zeros(30, bool), np.zeros(20, bool)], 1e-5)
    assert out is Status.TIME_LIMIT


def _reference_hot_release(dose, vol, cap_cm3, strict):
    order = np.argsort(-dose, kind="stable")
    cum = np.cumsum(vol[order])
    keep = cum < cap_cm3 * (1 - 1e-9) if strict else cum <= cap_cm3 * (1 + 1e-12)
    return order[keep]


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3000), cap=st.sampled_from([0.0, 0.004, 0.05, 2.0, 30.0, 1e9]),
       ties=st.booleans(), strict=st.booleans(), uniform=st.booleans())
def test_hot_release_is_the_full_sort(seed, n, cap, ties, strict, uniform):
    """The partial selection releases exactly the points the full stable sort does (ties, caps, volumes)."""
    from jointopt.dose.optimize.lp_sequence import _hot_release

    rng = np.random.default_rng(seed)
    dose = rng.gamma(2.0, 2.0, n)
    if ties:
        dose = np.round(dose, 1)
    vol = np.full(n, 0.008) if uniform else rng.uniform(0.001, 0.01, n)
    got = _hot_release(dose, vol, 1.0, cap, strict=strict)
    assert np.array_equal(got, _reference_hot_release(dose, vol, cap, strict))
