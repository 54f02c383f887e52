"""Analytic unit tests of jointopt.selection (dwell-time LP and selection MILP).

Every expected number below is derived by hand in the comments.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

import numpy as np
import pytest

from jointopt.selection import (
    STATUSES,
    DwellTimeResult,
    InputError,
    LPWeights,
    SelectionOptions,
    SelectionResult,
    Structure,
    lp_penalty_objective,
    optimize_dwell_times,
    optimize_dwell_times_dv,
    select_segments,
    select_segments_set_cover,
    subsample_structure,
)

LP_BACKENDS = [("HIGHS", "primal"), ("HIGHS", "dual"), ("CLARABEL", "primal"),
               ("CLARABEL", "dual")]


def tol_for(solver):
    return 1e-7 if solver == "HIGHS" else 1e-5


def T(rates, vols, p, name="ptv"):
    return Structure.target(np.atleast_2d(np.asarray(rates, float)), np.asarray(vols, float), p,
                            name=name)


def O(rates, vols, lim, allowance=2.0, name="oar"):
    return Structure.oar(np.atleast_2d(np.asarray(rates, float)), np.asarray(vols, float), lim,
                         allowance_cm3=allowance, name=name)


# --------------------------------------------------------------------------
# LP: analytic optima
# --------------------------------------------------------------------------


@pytest.mark.parametrize("solver,formulation", LP_BACKENDS)
def test_one_dwell_one_point_gives_prescription_over_rate(solver, formulation):
    # f(t) = (7 - 0.5 t)^+ + 0.5 (0.5 t - 7)^+  (max_factor = 1): unique min at t = 14
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], solver=solver, formulation=formulation,
                             weights=LPWeights(max_factor=1.0))
    assert r.status == "optimal"
    assert r.dwell_times_s.shape == (1,)
    assert r.dwell_times_s[0] == pytest.approx(14.0, abs=1e3 * tol_for(solver))
    assert r.objective == pytest.approx(0.0, abs=1e2 * tol_for(solver))
    assert r.solver == solver


@pytest.mark.parametrize("solver,formulation", LP_BACKENDS)
def test_default_max_factor_gives_interval_of_optima(solver, formulation):
    # penalty 0 for dose in [7, 10.5] Gy -> t in [14, 21] s (non-unique optimum)
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], solver=solver, formulation=formulation)
    assert r.status == "optimal"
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
    w = LPWeights(w_target_under=1.0, w_target_over=0.5, w_oar_over=w_oar)
    r = optimize_dwell_times(st, solver=solver, formulation=formulation, weights=w)
    assert r.status == "optimal"
    np.testing.assert_allclose(r.dwell_times_s, t_expected, atol=1e3 * tol_for(solver))
    assert r.objective == pytest.approx(f_expected, abs=1e2 * tol_for(solver))
    assert lp_penalty_objective(st, np.array(t_expected), weights=w) == pytest.approx(f_expected)


def test_volume_normalization_makes_structure_size_irrelevant():
    # scaling all point volumes of a structure by 1000 must not change the optimum
    base = [T([[0.8, 1.0]], [1.0], 10.0), O([[1.0, 0.5]], [1.0], 2.0)]
    big = [T([[0.8, 1.0]], [1000.0], 10.0), O([[1.0, 0.5]], [1000.0], 2.0)]
    a = optimize_dwell_times(base)
    b = optimize_dwell_times(big)
    np.testing.assert_allclose(a.dwell_times_s, b.dwell_times_s, atol=1e-7)
    assert a.objective == pytest.approx(b.objective, abs=1e-9)


def test_max_dwell_time_bound_is_respected():
    # wants t = 14, bounded by 10 -> t = 10, deficit (7 - 5) = 2
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], max_dwell_time_s=10.0)
    assert r.dwell_times_s[0] == pytest.approx(10.0, abs=1e-7)
    assert r.objective == pytest.approx(2.0, abs=1e-7)
    r2 = optimize_dwell_times([T([[0.5]], [1.0], 7.0)], max_dwell_time_s=10.0, solver="CLARABEL")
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
                                weights=LPWeights(**base))
    np.testing.assert_allclose(free.dwell_times_s, (10.0, 5.0), atol=1e3 * tol_for(solver))
    weak = optimize_dwell_times(st, modulation_pairs=[(0, 1)], solver=solver,
                                formulation=formulation, weights=LPWeights(**base, w_modulation=0.1))
    np.testing.assert_allclose(weak.dwell_times_s, (10.0, 5.0), atol=1e3 * tol_for(solver))
    assert weak.objective == pytest.approx(0.5, abs=1e2 * tol_for(solver))
    strong = optimize_dwell_times(st, modulation_pairs=np.array([[0, 1]]), solver=solver,
                                  formulation=formulation,
                                  weights=LPWeights(**base, w_modulation=0.3))
    np.testing.assert_allclose(strong.dwell_times_s, (10.0, 10.0), atol=1e3 * tol_for(solver))
    assert strong.objective == pytest.approx(1.25, abs=1e2 * tol_for(solver))
    assert abs(np.diff(strong.dwell_times_s)[0]) < abs(np.diff(free.dwell_times_s)[0])


def test_modulation_mean_over_pairs():
    # a zero-dose dwell linked to a covered dwell copies its time (cost 0), so t = (14, 14, 14)
    st = [T([[0.5, 0.0, 0.0]], [1.0], 7.0)]
    r = optimize_dwell_times(st, modulation_pairs=[(0, 1), (1, 2)],
                             weights=LPWeights(max_factor=1.0, w_modulation=0.2))
    np.testing.assert_allclose(r.dwell_times_s, (14.0, 14.0, 14.0), atol=1e-6)
    assert lp_penalty_objective(st, np.array([14.0, 0.0, 0.0]), modulation_pairs=[(0, 1), (1, 2)],
                                weights=LPWeights(max_factor=1.0, w_modulation=0.2)) \
        == pytest.approx(0.2 * 14.0 / 2)


# --------------------------------------------------------------------------
# LP: degenerate inputs give statuses / documented trivial results
# --------------------------------------------------------------------------


def test_zero_dwells_is_trivial_optimal():
    r = optimize_dwell_times([T(np.zeros((2, 0)), [1.0, 1.0], 7.0)])
    assert r.status == "optimal"
    assert r.dwell_times_s.shape == (0,)
    assert r.objective == pytest.approx(7.0)  # w_under * volume-mean deficit = 1 * 7 Gy
    assert "n_dwells == 0" in r.message


def test_zero_dwells_objective_is_deficit_in_gy():
    r = optimize_dwell_times([T(np.zeros((1, 0)), [1.0], 7.0)],
                             weights=LPWeights(w_target_under=2.0))
    assert r.objective == pytest.approx(14.0)


def test_empty_structures_and_zero_columns():
    st = [T(np.zeros((0, 3)), np.zeros(0), 7.0), T([[0.5, 0.0, 0.25]], [1.0], 7.0),
          O(np.zeros((0, 3)), np.zeros(0), 3.0)]
    r = optimize_dwell_times(st, weights=LPWeights(max_factor=1.0))
    assert r.status == "optimal"
    assert r.dwell_times_s[1] == 0.0  # all-zero column: fixed to 0
    assert 0.5 * r.dwell_times_s[0] + 0.25 * r.dwell_times_s[2] == pytest.approx(7.0, abs=1e-6)


def test_all_zero_matrix_and_empty_list():
    r = optimize_dwell_times([T(np.zeros((3, 4)), [1.0, 1.0, 2.0], 7.0)])
    assert r.status == "optimal"
    np.testing.assert_array_equal(r.dwell_times_s, np.zeros(4))
    r2 = optimize_dwell_times([], n_dwells=3)
    np.testing.assert_array_equal(r2.dwell_times_s, np.zeros(3))
    assert r2.objective == 0.0


@pytest.mark.parametrize("solver,formulation", LP_BACKENDS)
def test_lp_time_limit_is_a_status(solver, formulation):
    tgt, oar, _, _ = phantom_case(300, 100, 10, 5)
    r = optimize_dwell_times([tgt, oar], solver=solver, formulation=formulation,
                             time_limit_s=1e-4)
    assert r.status in ("time_limit", "optimal")
    if r.dwell_times_s is not None:  # the point at the limit is reported, t >= 0
        assert np.all(r.dwell_times_s >= 0) and np.isfinite(r.objective)
    full = optimize_dwell_times([tgt, oar], solver=solver, formulation=formulation)
    assert full.status == "optimal"
    if r.status == "time_limit" and r.dwell_times_s is not None:
        assert r.objective >= full.objective - 1e-6


def test_results_are_frozen_and_read_only():
    r = optimize_dwell_times([T([[0.5]], [1.0], 7.0)])
    assert isinstance(r, DwellTimeResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.status = "x"
    with pytest.raises(ValueError):
        r.dwell_times_s[0] = 1.0
    assert not hasattr(r, "__dict__")
    assert r.status in STATUSES


def test_structure_does_not_touch_caller_array_flags():
    a = np.array([[0.5, 0.2]])
    s = T(a, [1.0], 7.0)
    assert a.flags.writeable
    assert not s.dose_rate_gy_per_s.flags.writeable


# --------------------------------------------------------------------------
# bad arguments raise ValueError naming the argument
# --------------------------------------------------------------------------


@pytest.mark.parametrize("make,needle", [
    (lambda: Structure.target(np.ones(3), np.ones(3), 7.0), "dose_rate_gy_per_s"),
    (lambda: Structure.target(np.ones((3, 2)), np.ones(2), 7.0), "point_volumes_cm3"),
    (lambda: Structure.target(-np.ones((1, 2)), np.ones(1), 7.0), "dose_rate_gy_per_s"),
    (lambda: Structure.target(np.ones((1, 2)), np.ones(1), -7.0), "prescription_gy"),
    (lambda: Structure.target(np.full((1, 2), np.nan), np.ones(1), 7.0), "dose_rate_gy_per_s"),
    (lambda: Structure.oar(np.ones((1, 2)), np.ones(1), None), "limit_gy"),
    (lambda: Structure("ptv", np.ones((1, 2)), np.ones(1), 7.0), "kind"),
    (lambda: optimize_dwell_times([T([[1.0, 1.0]], [1.0], 7.0), T([[1.0]], [1.0], 7.0)]),
     "structures[1]"),
    (lambda: optimize_dwell_times([T([[1.0, 1.0]], [1.0], 7.0)], modulation_pairs=[0, 1]),
     "modulation_pairs"),
    (lambda: optimize_dwell_times([T([[1.0, 1.0]], [1.0], 7.0)], modulation_pairs=[(0, 5)]),
     "modulation_pairs"),
    (lambda: optimize_dwell_times([T([[1.0]], [1.0], 7.0)], max_dwell_time_s=-1.0),
     "max_dwell_time_s"),
    (lambda: optimize_dwell_times([T([[1.0]], [1.0], 7.0)], solver="GUROBI"), "solver"),
    (lambda: optimize_dwell_times([]), "n_dwells"),
    (lambda: LPWeights(w_oar_over=-1.0), "w_oar_over"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [], [[0, 1], [1]],
                             max_dwell_time_s=10.0), "segments[1]"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [], [[0], [1]],
                             max_dwell_time_s=10.0, conflicts=[(0, 2)]), "conflicts"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [], [[0], [1]],
                             max_dwell_time_s=0.0), "max_dwell_time_s"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [O([[1.0]], [1.0], 3.0)], [[0], [1]],
                             max_dwell_time_s=5.0), "oars[0]"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [], [[0], [1]], max_dwell_time_s=5.0,
                             warm_start=[0], warm_start_dwell_times_s=np.ones(3)),
     "warm_start_dwell_times_s"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [], [[0], [1]], max_dwell_time_s=5.0,
                             max_channels=-1), "max_channels"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [], [[0], [1.5]],
                             max_dwell_time_s=5.0), "segments[1]"),
    (lambda: select_segments_set_cover([[0, 1], [7]], 5), "voxel_sets[1]"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [], [0, 1], max_dwell_time_s=5.0),
     "segments[0]"),
    (lambda: select_segments([T([[1.0, 1.0]], [1.0], 7.0)], [], [[0], [1]], max_dwell_time_s=5.0,
                             fixed_segments=[3]), "fixed_segments"),
    (lambda: SelectionOptions(target_weighting="max"), "target_weighting"),
])
def test_bad_arguments_raise_valueerror_naming_them(make, needle):
    with pytest.raises(ValueError, match=needle.replace("[", r"\[").replace("]", r"\]")) as exc:
        make()
    assert isinstance(exc.value, InputError)


def test_clarabel_milp_is_refused_not_relaxed():
    with pytest.raises(ValueError, match="HIGHS"):
        select_segments([T([[1.0]], [1.0], 7.0)], [], [[0]], max_dwell_time_s=10.0,
                        solver="CLARABEL")
    # ... but the relaxation is fine
    r = select_segments([T([[1.0]], [1.0], 7.0)], [], [[0]], max_dwell_time_s=10.0,
                        solver="CLARABEL", relaxation=True)
    assert r.status == "optimal"


# --------------------------------------------------------------------------
# MILP: hand-built selection cases
# --------------------------------------------------------------------------

# three target points (vol 1 each, p = 10 Gy), T_max = 20 s, one dwell per segment:
#   segment 0 (dwell 0) reaches point 0 only (rate 1 Gy/s), segment 1 (dwell 1) points 1, 2.
#   Covering a point needs t = 10 s; V100 = (covered points) / 3.
RATES3 = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
OPT0 = SelectionOptions(threshold_margin=0.0, mip_rel_gap=0.0)


def expected_objective(v100, n_channels, total_time_s, t_max, opts=OPT0):
    return v100 - opts.epsilon_channel * n_channels - opts.epsilon_time * total_time_s / t_max


def test_milp_without_conflict_takes_both():
    r = select_segments([T(RATES3, np.ones(3), 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        options=OPT0)
    assert isinstance(r, SelectionResult)
    assert r.status == "optimal"
    np.testing.assert_array_equal(r.selected, [0, 1])
    np.testing.assert_allclose(r.dwell_times_s, [10.0, 10.0], atol=1e-6)
    assert r.v100_fraction[0] == pytest.approx(1.0)
    assert r.objective == pytest.approx(expected_objective(1.0, 2, 20.0, 20.0), abs=1e-9)
    assert r.n_binaries == 2 + 3


def test_milp_conflict_pair_chooses_better_segment():
    r = select_segments([T(RATES3, np.ones(3), 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        conflicts=[(0, 1)], options=OPT0)
    assert r.status == "optimal"
    np.testing.assert_array_equal(r.selected, [1])
    np.testing.assert_allclose(r.dwell_times_s, [0.0, 10.0], atol=1e-6)
    assert r.v100_fraction[0] == pytest.approx(2 / 3)
    assert r.objective == pytest.approx(expected_objective(2 / 3, 1, 10.0, 20.0), abs=1e-9)
    assert r.bound >= r.objective - 1e-12
    assert r.gap == pytest.approx(0.0, abs=1e-6)


def test_milp_forbidden_segment_is_respected():
    r = select_segments([T(RATES3, np.ones(3), 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        conflicts=[(0, 1)], forbidden_segments=[1], options=OPT0)
    np.testing.assert_array_equal(r.selected, [0])
    assert r.dwell_times_s[1] == 0.0
    assert r.v100_fraction[0] == pytest.approx(1 / 3)


def test_milp_fixed_segment_is_respected():
    r = select_segments([T(RATES3, np.ones(3), 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        conflicts=[(0, 1)], fixed_segments=[0], options=OPT0)
    np.testing.assert_array_equal(r.selected, [0])


@pytest.mark.parametrize("kw,expected", [
    (dict(max_channels=1), [1]),
    (dict(entry_capacity=1), [1]),
    (dict(max_channels=5, entry_capacity=1), [1]),
    (dict(max_channels=0), []),
])
def test_milp_budget_is_respected(kw, expected):
    r = select_segments([T(RATES3, np.ones(3), 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        options=OPT0, **kw)
    assert r.status == "optimal"
    np.testing.assert_array_equal(r.selected, expected)


@pytest.mark.parametrize("kw,needle", [
    (dict(fixed_segments=[0, 1], conflicts=[(0, 1)]), "conflict"),
    (dict(fixed_segments=[0, 1], max_channels=1), "budget"),
    (dict(fixed_segments=[0], forbidden_segments=[0]), "fixed and forbidden"),
])
def test_milp_infeasible_inputs_give_status(kw, needle):
    r = select_segments([T(RATES3, np.ones(3), 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        **kw)
    assert r.status == "infeasible"
    assert r.selected is None and r.dwell_times_s is None
    assert needle in r.message
    assert math.isnan(r.objective)


def test_solver_status_mapping_infeasible():
    import cvxpy as cp

    from jointopt.selection import _solve

    for solver in ("HIGHS", "CLARABEL"):
        x = cp.Variable(2)
        st, _ = _solve(cp.Problem(cp.Minimize(cp.sum(x)), [x >= 1, cp.sum(x) <= 1]), solver, {})
        assert st == "infeasible"
    z = cp.Variable(2, boolean=True)
    st, _ = _solve(cp.Problem(cp.Maximize(cp.sum(z)), [z[0] + z[1] >= 1.5, z[0] + z[1] <= 1.2]),
                   "HIGHS", {})
    assert st == "infeasible"


def test_milp_target_unreachable_points_get_no_indicator():
    # point 2 gets at most 0.1 * 20 = 2 Gy < 10 Gy: no v_j, V100 counts it as uncovered
    rates = np.array([[1.0], [1.0], [0.1]])
    r = select_segments([T(rates, np.ones(3), 10.0)], [], [[0]], max_dwell_time_s=20.0,
                        options=OPT0)
    assert r.n_binaries == 1 + 2
    assert r.v100_fraction[0] == pytest.approx(2 / 3)


def test_milp_time_penalty_minimizes_time():
    # dwell 0 at 1 Gy/s or dwell 1 at 2 Gy/s can cover the point: the faster one is used
    r = select_segments([T([[1.0, 2.0]], [1.0], 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        options=SelectionOptions(threshold_margin=0.0, mip_rel_gap=0.0,
                                                 epsilon_time=1e-3))
    np.testing.assert_array_equal(r.selected, [1])
    assert r.dwell_times_s[1] == pytest.approx(5.0, abs=1e-6)


def random_case(seed, n_t=15, n_o=10, n_seg=6, per=2, limit=4.0, allowance=1.0):
    rng = np.random.default_rng(seed)
    n = n_seg * per
    dw = rng.uniform(-1, 1, (n, 3))
    pt = rng.uniform(-1, 1, (n_t, 3))
    po = rng.uniform(-1, 1, (n_o, 3)) + np.array([0.0, 0.0, -1.2])

    def dose(p):
        return 0.2 / np.maximum(((p[:, None] - dw[None]) ** 2).sum(-1), 0.04)

    tgt = T(dose(pt), np.full(n_t, 0.1), 7.0)
    oar = O(dose(po), np.full(n_o, 0.25), limit, allowance=allowance)
    segs = [np.arange(s * per, (s + 1) * per) for s in range(n_seg)]
    return tgt, oar, segs


def test_d2cc_constraint_holds_in_solution():
    tgt, oar, segs = random_case(3)
    opts = SelectionOptions(time_limit_s=20.0)
    r = select_segments([tgt], [oar], segs, max_dwell_time_s=15.0, max_channels=4, options=opts)
    assert r.status in ("optimal", "time_limit")
    d = oar.dose_rate_gy_per_s @ r.dwell_times_s
    vol_above = oar.point_volumes_cm3[d > oar.limit_gy].sum()
    assert vol_above <= oar.allowance_cm3 + 1e-9
    # the constraint binds: without the OAR the plan would put more volume above the limit
    free = select_segments([tgt], [], segs, max_dwell_time_s=15.0, max_channels=4, options=opts)
    d_free = oar.dose_rate_gy_per_s @ free.dwell_times_s
    assert oar.point_volumes_cm3[d_free > oar.limit_gy].sum() > oar.allowance_cm3
    assert free.objective >= r.objective - 1e-6
    # v100 from the model is achieved by the dose itself (strict >= p thanks to the margin)
    dt = tgt.dose_rate_gy_per_s @ r.dwell_times_s
    true_v100 = tgt.point_volumes_cm3[dt >= tgt.prescription_gy].sum() / tgt.volume_cm3
    assert true_v100 >= r.v100_fraction[0] - 1e-12
    assert np.all(r.dwell_times_s <= 15.0) and np.all(r.dwell_times_s >= 0)
    assert len(r.selected) <= 4


def test_v150_cap_holds():
    tgt, oar, segs = random_case(5)
    r0 = select_segments([tgt], [], segs, max_dwell_time_s=30.0,
                         options=SelectionOptions(time_limit_s=20.0))
    dt0 = tgt.dose_rate_gy_per_s @ r0.dwell_times_s
    f0 = tgt.point_volumes_cm3[dt0 > 1.5 * 7.0].sum() / tgt.volume_cm3
    cap = 0.5 * f0
    assert cap > 0
    r = select_segments([tgt], [], segs, max_dwell_time_s=30.0, v150_max_fraction=cap,
                        options=SelectionOptions(time_limit_s=20.0))
    dt = tgt.dose_rate_gy_per_s @ r.dwell_times_s
    assert tgt.point_volumes_cm3[dt > 1.5 * 7.0].sum() / tgt.volume_cm3 <= cap + 1e-9


def test_lp_relaxation_bound_is_above_milp_objective():
    tgt, oar, segs = random_case(7)
    kw = dict(max_dwell_time_s=15.0, max_channels=3, conflicts=[(0, 1), (2, 3)])
    milp = select_segments([tgt], [oar], segs, options=SelectionOptions(
        time_limit_s=20.0, compute_lp_bound=True), **kw)
    assert milp.status == "optimal"
    for solver in ("HIGHS", "CLARABEL"):
        lp = select_segments([tgt], [oar], segs, solver=solver, relaxation=True, **kw)
        assert lp.status == "optimal"
        assert lp.n_binaries == 0
        assert lp.objective >= milp.objective - 1e-6
        assert lp.bound == lp.objective
        assert np.all((lp.segment_values >= 0) & (lp.segment_values <= 1))
    assert milp.lp_bound >= milp.objective - 1e-9
    assert milp.objective <= milp.bound <= milp.lp_bound + 1e-9


def test_warm_start_and_lp_rounding_reach_same_optimum():
    tgt, oar, segs = random_case(11)
    kw = dict(max_dwell_time_s=15.0, max_channels=3, conflicts=[(0, 1)])
    opts = SelectionOptions(mip_rel_gap=0.0, time_limit_s=20.0)
    ref = select_segments([tgt], [oar], segs, options=opts, **kw)
    warm = select_segments([tgt], [oar], segs, options=opts, warm_start=ref.selected,
                           warm_start_dwell_times_s=ref.dwell_times_s, **kw)
    rnd = select_segments([tgt], [oar], segs, **kw, options=SelectionOptions(
        mip_rel_gap=0.0, time_limit_s=20.0, warm_start_from_lp=True))
    assert ref.status == warm.status == rnd.status == "optimal"
    assert warm.objective == pytest.approx(ref.objective, abs=1e-7)
    assert rnd.objective == pytest.approx(ref.objective, abs=1e-7)
    bad = select_segments([tgt], [oar], segs, options=opts, warm_start=[0, 1], **kw)
    assert "warm start ignored" in bad.message
    assert bad.objective == pytest.approx(ref.objective, abs=1e-7)


def test_dv_wrapper_equals_all_fixed_selection():
    tgt, oar, segs = random_case(13, n_seg=4)
    opts = SelectionOptions(mip_rel_gap=0.0, time_limit_s=20.0)
    dv = optimize_dwell_times_dv([tgt], [oar], max_dwell_time_s=15.0, segments=segs, options=opts)
    sel = select_segments([tgt], [oar], segs, max_dwell_time_s=15.0, fixed_segments=range(4),
                          options=opts)
    assert dv.status == sel.status == "optimal"
    np.testing.assert_array_equal(dv.selected, np.arange(4))
    assert dv.objective == pytest.approx(sel.objective, abs=1e-9)
    one = optimize_dwell_times_dv([tgt], [oar], max_dwell_time_s=15.0, options=opts)
    # one segment holding everything: same V100 term and time, channel penalty 1 vs 4
    assert one.objective == pytest.approx(dv.objective + 3 * opts.epsilon_channel, abs=1e-7)
    d = oar.dose_rate_gy_per_s @ one.dwell_times_s
    assert oar.point_volumes_cm3[d > oar.limit_gy].sum() <= oar.allowance_cm3 + 1e-9


def test_time_limit_is_a_status():
    tgt, oar, segs = random_case(17, n_t=120, n_o=80, n_seg=20, per=4)
    t0 = time.perf_counter()
    r = select_segments([tgt], [oar], segs, max_dwell_time_s=15.0, max_channels=6,
                        options=SelectionOptions(time_limit_s=0.05, mip_rel_gap=0.0))
    assert time.perf_counter() - t0 < 10.0
    assert r.status in ("time_limit", "optimal")
    if r.status == "time_limit" and r.selected is not None:
        d = oar.dose_rate_gy_per_s @ r.dwell_times_s
        assert oar.point_volumes_cm3[d > oar.limit_gy].sum() <= oar.allowance_cm3 + 1e-9
    if r.selected is None:
        assert "incumbent" in r.message


def test_subsample_structure_keeps_volume_and_is_deterministic():
    tgt, _, _ = random_case(1, n_t=50)
    a = subsample_structure(tgt, 20, seed=3)
    b = subsample_structure(tgt, 20, seed=3)
    assert a.n_points == 20
    assert a.volume_cm3 == pytest.approx(tgt.volume_cm3)
    np.testing.assert_array_equal(a.dose_rate_gy_per_s, b.dose_rate_gy_per_s)
    assert subsample_structure(tgt, 100) is tgt


def test_set_cover_small_cases():
    sets = [[0, 1, 2], [2, 3], [3, 4], [0, 4]]
    r = select_segments_set_cover(sets, 5, [(0, 3)], 2)
    assert r.status == "optimal"
    np.testing.assert_array_equal(r.selected, [0, 2])
    assert r.n_covered == 5 and r.covered.all()
    r1 = select_segments_set_cover(sets, 5, [], 1)
    assert r1.n_covered == 3  # best single set
    r2 = select_segments_set_cover(sets, 5, mode="cover_all", forbidden_segments=[0])
    assert r2.status == "infeasible"  # voxel 1 is only in the forbidden set 0
    r4 = select_segments_set_cover([[0, 1], [1, 2], [2, 3], [3, 0], [0]], 4, mode="cover_all")
    assert r4.status == "optimal" and r4.objective == pytest.approx(2.0)
    assert r4.n_covered == 4 and len(r4.selected) == 2
    r3 = select_segments_set_cover(sets, 6, mode="cover_all")
    assert r3.status == "infeasible" and "covered by no" in r3.message


def phantom_case(m_t, m_o, n_seg, per, seed=0):
    """Synthetic prostate-like case: target ball r = 2 cm (33.5 cm3), rectum-like slab
    0.1-0.8 cm below it (11.2 cm3), n_seg straight candidate channels of `per` dwells
    (0.5 cm step) through the target; 1/r^2 point source, 0.3 Gy/s at 1 cm."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.6, 1.6, (n_seg, 3))
    direc = np.c_[rng.normal(0, 0.3, n_seg), np.ones(n_seg), rng.normal(0, 0.3, n_seg)]
    direc /= np.linalg.norm(direc, axis=1, keepdims=True)
    steps = 0.5 * (np.arange(per) - (per - 1) / 2)
    dw = (base[:, None, :] + steps[None, :, None] * direc[:, None, :]).reshape(-1, 3)
    p = rng.normal(size=(m_t, 3))
    pt = 2.0 * p / np.linalg.norm(p, axis=1, keepdims=True) * rng.random((m_t, 1)) ** (1 / 3)
    po = np.c_[rng.uniform(-2, 2, m_o), rng.uniform(-2, 2, m_o), rng.uniform(-2.8, -2.1, m_o)]

    def dose(q):
        return 0.3 / np.maximum(((q[:, None, :] - dw[None]) ** 2).sum(-1), 0.01)

    segs = [np.arange(s * per, (s + 1) * per) for s in range(n_seg)]
    pairs = [(s * per + k, s * per + k + 1) for s in range(n_seg) for k in range(per - 1)]
    return (T(dose(pt), np.full(m_t, 33.5 / m_t), 7.0), O(dose(po), np.full(m_o, 11.2 / m_o), 5.0),
            segs, pairs)


@pytest.mark.skipif(not os.environ.get("JOINTOPT_BENCH"), reason="set JOINTOPT_BENCH=1")
def test_benchmark_realistic_sizes():  # pragma: no cover - opt-in timing run
    """JOINTOPT_BENCH=1 pytest -s tests/test_selection.py -k benchmark  (prints timings)"""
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
    tgt, oar, segs, _ = phantom_case(2000, 1500, 60, 5)
    limits = os.environ.get("JOINTOPT_BENCH_LIMITS", "30,60")
    for limit in (float(x) for x in limits.split(",")):
        t0 = time.perf_counter()
        r = select_segments([tgt], [oar], segs, max_dwell_time_s=20.0, max_channels=12,
                            options=SelectionOptions(time_limit_s=limit))
        dt = time.perf_counter() - t0
        d = oar.dose_rate_gy_per_s @ r.dwell_times_s
        print(f"MILP 2000+1500 points x 300 dwells x 60 candidates, limit {limit:.0f} s: "
              f"{dt:.1f} s {r.status} objective {r.objective:.4f} bound {r.bound:.4f} "
              f"gap {r.gap:.1e} n_sel {len(r.selected)} v100 {r.v100_fraction[0]:.4f} "
              f"oar cc above {oar.point_volumes_cm3[d > 5.0].sum():.2f} "
              f"binaries {r.n_binaries}")
        assert oar.point_volumes_cm3[d > 5.0].sum() <= 2.0 + 1e-9
