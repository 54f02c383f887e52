"""The penalty LP (jointopt.dose.optimize.penalty_lp), the cvxpy/HiGHS adapter and the optimize() entry point.

Every expected number below is derived by hand in the comments. The hand derivations use the weights
1 / 0.5 / 1 (``W``), not the case defaults.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np
import pytest

from jointopt.dose.optimize import DoseProblem, DwellPlan, optimize
from jointopt.dose.optimize.adapter import solve
from jointopt.dose.optimize.penalty_lp import DwellTimeResult, LPWeights, lp_penalty_objective, optimize_dwell_times
from jointopt.dose.optimize.problem import DoseStructure
from jointopt.status import Status
from jointopt.testing.dose_problems import O, T, phantom_case


def W(**kw) -> LPWeights:
    """The weights the hand derivations use (1 / 0.5 / 1, modulation 0.05, factor 1.5), with overrides."""
    return LPWeights(**{"w_target_under": 1.0, "w_target_over": 0.5, "w_oar_over": 1.0, "w_modulation": 0.05,
                        "max_factor": 1.5, **kw})


LP_BACKENDS = [("HIGHS", "primal"), ("HIGHS", "dual"), ("CLARABEL", "primal"),
               ("CLARABEL", "dual")]


def tol_for(solver):
    return 1e-7 if solver == "HIGHS" else 1e-5




# --------------------------------------------------------------------------
# LP: analytic optima
# --------------------------------------------------------------------------


@pytest.mark.parametrize("solver,formulation", LP_BACKENDS)
def test_one_dwell_one_point_gives_prescription_over_rate(solver, formulation):
    # f(t) = (7 - 0.5 t)^+ + 0.5 (0.5 t - 7)^+  (max_factor = 1): unique min at t = 14
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], solver=solver, formulation=formulation,
                             weights=W(max_factor=1.0))
    assert r.status is Status.OPTIMAL
    assert r.dwell_times_s.shape == (1,)
    assert r.dwell_times_s[0] == pytest.approx(14.0, abs=1e3 * tol_for(solver))
    assert r.objective == pytest.approx(0.0, abs=1e2 * tol_for(solver))
    assert r.solver == solver


@pytest.mark.parametrize("solver,formulation", LP_BACKENDS)
def test_default_max_factor_gives_interval_of_optima(solver, formulation):
    # penalty 0 for dose in [7, 10.5] Gy -> t in [14, 21] s (non-unique optimum)
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], solver=solver, formulation=formulation, weights=W())
    assert r.status is Status.OPTIMAL
    assert 14.0 - 1e-4 <= r.dwell_times_s[0] <= 21.0 + 1e-4
    assert r.objective == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("solver,formulation", LP_BACKENDS)
@pytest.mark.parametrize("w_oar,t_expected,f_expected", [
    # target rates (0.8, 1), p = 10; OAR rates (1, 0.5), limit 2; w_u = 1.
    # dt1 costs -0.8 + w_oar > 0 -> t1 = 0.
    # w_oar = 1: dt2 costs -1 + 0.5 < 0 up to target dose 10 -> t2 = 10;
    #            f = OAR excess 0.5*10 - 2 = 3.
    # w_oar = 3: t2 free up to OAR limit (0.5 t2 = 2 -> t2 = 4), then -1 + 1.5 > 0;
    #            f = target deficit 10 - 4 = 6.
    (1.0, (0.0, 10.0), 3.0),
    (3.0, (0.0, 4.0), 6.0),
])
def test_two_dwells_target_and_oar_hand_optimum(solver, formulation, w_oar, t_expected,
                                                f_expected):
    st = [T([[0.8, 1.0]], [1.0], 10.0), O([[1.0, 0.5]], [1.0], 2.0)]
    w = W(w_target_under=1.0, w_target_over=0.5, w_oar_over=w_oar)
    r = optimize_dwell_times(st, solver=solver, formulation=formulation, weights=w)
    assert r.status is Status.OPTIMAL
    np.testing.assert_allclose(r.dwell_times_s, t_expected, atol=1e3 * tol_for(solver))
    assert r.objective == pytest.approx(f_expected, abs=1e2 * tol_for(solver))
    assert lp_penalty_objective(st, np.array(t_expected), weights=w) == pytest.approx(f_expected)


def test_volume_normalization_makes_structure_size_irrelevant():
    # scaling all point volumes of a structure by 1000 must not change the optimum
    base = [T([[0.8, 1.0]], [1.0], 10.0), O([[1.0, 0.5]], [1.0], 2.0)]
    big = [T([[0.8, 1.0]], [1000.0], 10.0), O([[1.0, 0.5]], [1000.0], 2.0)]
    a = optimize_dwell_times(base, weights=W())
    b = optimize_dwell_times(big, weights=W())
    np.testing.assert_allclose(a.dwell_times_s, b.dwell_times_s, atol=1e-7)
    assert a.objective == pytest.approx(b.objective, abs=1e-9)


def test_max_dwell_time_bound_is_respected():
    # wants t = 14, bounded by 10 -> t = 10, deficit (7 - 5) = 2
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], max_dwell_time_s=10.0, weights=W())
    assert r.dwell_times_s[0] == pytest.approx(10.0, abs=1e-7)
    assert r.objective == pytest.approx(2.0, abs=1e-7)
    r2 = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], max_dwell_time_s=10.0, solver="CLARABEL", weights=W())
    assert r2.dwell_times_s[0] == pytest.approx(10.0, abs=1e-4)


@pytest.mark.parametrize("solver,formulation", LP_BACKENDS)
def test_modulation_pairs_pull_neighbours_together(solver, formulation):
    # one target (p = 5, V = 4): point A (vol 3) rate (0.5, 0), point B (vol 1) rate (0, 1);
    # w_u = w_o = 1, max_factor = 1 -> f = 0.75|5 - 0.5 t1| + 0.25|5 - t2| + w|t1 - t2|.
    # slopes: t1 0.375, t2 0.25.  w = 0.1 < 0.25: t = (10, 5), f = 0.5.
    # w = 0.3 in (0.25, 0.375): t2 follows t1 -> t = (10, 10), f = 0.25 * 5 = 1.25.
    st = [T([[0.5, 0.0], [0.0, 1.0]], [3.0, 1.0], 5.0)]
    base = dict(w_target_under=1.0, w_target_over=1.0, max_factor=1.0)
    free = optimize_dwell_times(st, solver=solver, formulation=formulation,
                                weights=W(**base))
    np.testing.assert_allclose(free.dwell_times_s, (10.0, 5.0), atol=1e3 * tol_for(solver))
    weak = optimize_dwell_times(st, modulation_pairs=[(0, 1)], solver=solver,
                                formulation=formulation, weights=W(**base, w_modulation=0.1))
    np.testing.assert_allclose(weak.dwell_times_s, (10.0, 5.0), atol=1e3 * tol_for(solver))
    assert weak.objective == pytest.approx(0.5, abs=1e2 * tol_for(solver))
    strong = optimize_dwell_times(st, modulation_pairs=np.array([[0, 1]]), solver=solver,
                                  formulation=formulation,
                                  weights=W(**base, w_modulation=0.3))
    np.testing.assert_allclose(strong.dwell_times_s, (10.0, 10.0), atol=1e3 * tol_for(solver))
    assert strong.objective == pytest.approx(1.25, abs=1e2 * tol_for(solver))
    assert abs(np.diff(strong.dwell_times_s)[0]) < abs(np.diff(free.dwell_times_s)[0])


def test_modulation_mean_over_pairs():
    # a zero-dose dwell linked to a covered dwell copies its time (cost 0), so t = (14, 14, 14)
    st = [T([[0.5, 0.0, 0.0]], [1.0], 7.0)]
    r = optimize_dwell_times(st, modulation_pairs=[(0, 1), (1, 2)],
                             weights=W(max_factor=1.0, w_modulation=0.2))
    np.testing.assert_allclose(r.dwell_times_s, (14.0, 14.0, 14.0), atol=1e-6)
    assert lp_penalty_objective(st, np.array([14.0, 0.0, 0.0]), modulation_pairs=[(0, 1), (1, 2)],
                                weights=W(max_factor=1.0, w_modulation=0.2)) \
        == pytest.approx(0.2 * 14.0 / 2)


# --------------------------------------------------------------------------
# LP: degenerate inputs give statuses / documented trivial results
# --------------------------------------------------------------------------


def test_zero_dwells_is_trivial_optimal():
    r = optimize_dwell_times([T(np.zeros((2, 0)), [1.0, 1.0], 7.0)], weights=W())
    assert r.status is Status.OPTIMAL
    assert r.dwell_times_s.shape == (0,)
    assert r.objective == pytest.approx(7.0)  # w_under * volume-mean deficit = 1 * 7 Gy
    assert "n_dwells == 0" in r.message


def test_zero_dwells_objective_is_deficit_in_gy():
    r = optimize_dwell_times([T(np.zeros((1, 0)), [1.0], 7.0)],
                             weights=W(w_target_under=2.0))
    assert r.objective == pytest.approx(14.0)


def test_empty_structures_and_zero_columns():
    st = [T(np.zeros((0, 3)), np.zeros(0), 7.0), T([[0.5, 0.0, 0.25]], [1.0], 7.0),
          O(np.zeros((0, 3)), np.zeros(0), 3.0)]
    r = optimize_dwell_times(st, weights=W(max_factor=1.0))
    assert r.status is Status.OPTIMAL
    assert r.dwell_times_s[1] == 0.0  # all-zero column: fixed to 0
    assert 0.5 * r.dwell_times_s[0] + 0.25 * r.dwell_times_s[2] == pytest.approx(7.0, abs=1e-6)


def test_all_zero_matrix_and_empty_list():
    r = optimize_dwell_times([T(np.zeros((3, 4)), [1.0, 1.0, 2.0], 7.0)], weights=W())
    assert r.status is Status.OPTIMAL
    np.testing.assert_array_equal(r.dwell_times_s, np.zeros(4))
    r2 = optimize_dwell_times([], n_dwells=3, weights=W())
    np.testing.assert_array_equal(r2.dwell_times_s, np.zeros(3))
    assert r2.objective == 0.0


@pytest.mark.parametrize("solver,formulation", LP_BACKENDS)
def test_lp_time_limit_is_a_status(solver, formulation):
    # a limit of 1 ns cannot be met (the solver checks it before its first iteration): TIME_LIMIT, and only that
    tgt, oar, _, _ = phantom_case(300, 100, 10, 5)
    r = optimize_dwell_times([tgt, oar], solver=solver, formulation=formulation, time_limit_s=1e-9)
    assert r.status is Status.TIME_LIMIT
    # the limit is reported as a warning of the result, not swallowed
    assert r.warnings and all(w.startswith(solver) for w in r.warnings)
    if r.dwell_times_s is not None:  # the point at the limit is reported, t >= 0, no better than the optimum
        assert np.all(r.dwell_times_s >= 0) and np.isfinite(r.objective)
        full = optimize_dwell_times([tgt, oar], solver=solver, formulation=formulation)
        assert full.status is Status.OPTIMAL and r.objective >= full.objective - 1e-6
    else:
        assert "limit" in r.message


def test_results_are_frozen_and_read_only():
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)])
    assert isinstance(r, DwellTimeResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.status = "x"
    with pytest.raises(ValueError):
        r.dwell_times_s[0] = 1.0
    assert not hasattr(r, "__dict__")
    assert isinstance(r.status, Status)


def test_structure_does_not_touch_caller_array_flags():
    a = np.array([[0.5, 0.2]])
    s = T(a, [1.0], 7.0)
    assert a.flags.writeable
    assert not s.dose_rate_gy_per_s.flags.writeable



# --------------------------------------------------------------------------
# bad arguments: only what a caller can get wrong (shapes, indices, solver names) raises, one line
# --------------------------------------------------------------------------


@pytest.mark.parametrize("make,needle", [
    (lambda: DoseStructure.target(np.ones(3), np.ones(3), 7.0), "dose_rate_gy_per_s"),
    (lambda: DoseStructure.target(np.ones((3, 2)), np.ones(2), 7.0), "point_volumes_cm3"),
    (lambda: DoseStructure("ptv", np.ones((1, 2)), np.ones(1), 7.0), "kind"),
    (lambda: optimize_dwell_times([T([[1.0, 1.0]], [1.0], 7.0), T([[1.0]], [1.0], 7.0)]), "structures[1]"),
    (lambda: optimize_dwell_times([T([[1.0, 1.0]], [1.0], 7.0)], modulation_pairs=[0, 1]), "modulation_pairs"),
    (lambda: optimize_dwell_times([T([[1.0, 1.0]], [1.0], 7.0)], modulation_pairs=[(0, 5)]), "modulation_pairs"),
    (lambda: optimize_dwell_times([T([[1.0]], [1.0], 7.0)], solver="GUROBI"), "solver"),
    (lambda: optimize_dwell_times([T([[1.0]], [1.0], 7.0)], formulation="both"), "formulation"),
    (lambda: optimize_dwell_times([]), "n_dwells"),
    (lambda: optimize(DoseProblem((T([[1.0]], [1.0], 7.0),), (), 10.0), "simplex"), "method"),
])
def test_bad_arguments_raise_valueerror_naming_them(make, needle):
    with pytest.raises(ValueError, match=needle.replace("[", r"\[").replace("]", r"\]")) as exc:
        make()
    assert "\n" not in str(exc.value)


# --------------------------------------------------------------------------
# the adapter: one status vocabulary, warnings recorded
# --------------------------------------------------------------------------


def test_solver_status_mapping_infeasible():
    import cvxpy as cp

    for solver in ("HIGHS", "CLARABEL"):
        x = cp.Variable(2)
        st, _, _ = solve(cp.Problem(cp.Minimize(cp.sum(x)), [x >= 1, cp.sum(x) <= 1]), solver, {})
        assert st is Status.INFEASIBLE
    z = cp.Variable(2, boolean=True)
    st, _, _ = solve(cp.Problem(cp.Maximize(cp.sum(z)), [z[0] + z[1] >= 1.5, z[0] + z[1] <= 1.2]), "HIGHS", {})
    assert st is Status.INFEASIBLE


def test_inaccurate_status_is_a_warning_of_the_result(monkeypatch):
    # a backend that reports "optimal_inaccurate" (cvxpy's string): the result keeps the point, says
    # OPTIMAL_INACCURATE and carries a warning instead of dropping it
    from jointopt.dose.optimize import adapter

    monkeypatch.setattr(adapter, "_solve_inner", lambda prob, solver, opts, warm: (
        prob.solve(solver=solver), (Status.OPTIMAL_INACCURATE, ""))[1])
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], weights=W(max_factor=1.0))
    assert r.status is Status.OPTIMAL_INACCURATE
    assert r.dwell_times_s is not None and r.warnings and "inaccurate" in r.warnings[0]


def test_optimize_penalty_lp_returns_a_dwell_plan():
    prob = DoseProblem((T([[0.5]], [1.0], 7.0),), (), 10.0)
    p = optimize(prob, "penalty_lp", weights=W())
    assert isinstance(p, DwellPlan) and p.status is Status.OPTIMAL and p.method == "penalty_lp"
    assert p.dwell_times_s[0] == pytest.approx(10.0, abs=1e-7) and p.objective == pytest.approx(2.0, abs=1e-7)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.status = Status.INFEASIBLE


def test_penalty_weight_defaults_are_the_case_defaults():
    from jointopt.case import DoseSpec

    spec = DoseSpec()
    assert LPWeights() == LPWeights.from_dose_spec(spec)


@pytest.mark.skipif(not os.environ.get("JOINTOPT_BENCH"), reason="set JOINTOPT_BENCH=1")
def test_benchmark_realistic_sizes():  # pragma: no cover - opt-in timing run
    """JOINTOPT_BENCH=1 pytest -s tests/test_dose_optimize.py -k benchmark  (prints timings)"""
    runs = [(15000, 5000, 100, 5, "HIGHS"), (4000, 1000, 60, 5, "HIGHS"),
            (4000, 1000, 60, 5, "CLARABEL")]
    if os.environ.get("JOINTOPT_BENCH") == "milp":
        runs = []
    for m_t, m_o, n_seg, per, solver in runs:
        tgt, oar, _, pairs = phantom_case(m_t, m_o, n_seg, per)
        t0 = time.perf_counter()
        r = optimize_dwell_times([tgt, oar], modulation_pairs=pairs, solver=solver)
        dt = time.perf_counter() - t0
        print(f"\nLP {m_t}+{m_o} points x {n_seg * per} dwells {solver}: {dt:.1f} s "
              f"{r.status} objective {r.objective:.4f}")
        assert r.status == "optimal"
