"""The dose-volume MILP: segment selection (jointopt.select.milp.select_segments) and the all-fixed dwell-time
optimizer (jointopt.dose.optimize.dose_volume.optimize_dwell_times_dv). Expected numbers derived by hand."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from jointopt.dose.optimize import DoseProblem, optimize
from jointopt.dose.optimize.dose_volume import SelectionOptions, SelectionResult, optimize_dwell_times_dv
from jointopt.select.milp import select_segments
from jointopt.status import Status
from jointopt.testing.dose_problems import O, T, phantom_case




def test_clarabel_milp_is_refused_not_relaxed():
    with pytest.raises(ValueError, match="HIGHS"):
        select_segments([T([[1.0]], [1.0], 7.0)], [], [[0]], max_dwell_time_s=10.0, solver="CLARABEL")
    r = select_segments([T([[1.0]], [1.0], 7.0)], [], [[0]], max_dwell_time_s=10.0, solver="CLARABEL",
                        relaxation=True)
    assert r.status is Status.OPTIMAL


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
    assert r.status is Status.OPTIMAL
    np.testing.assert_array_equal(r.selected, [0, 1])
    np.testing.assert_allclose(r.dwell_times_s, [10.0, 10.0], atol=1e-6)
    assert r.v100_fraction[0] == pytest.approx(1.0)
    assert r.objective == pytest.approx(expected_objective(1.0, 2, 20.0, 20.0), abs=1e-9)
    assert r.n_binaries == 2 + 3


def test_milp_conflict_pair_chooses_better_segment():
    r = select_segments([T(RATES3, np.ones(3), 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        conflicts=[(0, 1)], options=OPT0)
    assert r.status is Status.OPTIMAL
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
    assert r.status is Status.OPTIMAL
    np.testing.assert_array_equal(r.selected, expected)


@pytest.mark.parametrize("kw,needle", [
    (dict(fixed_segments=[0, 1], conflicts=[(0, 1)]), "conflict"),
    (dict(fixed_segments=[0, 1], max_channels=1), "budget"),
    (dict(fixed_segments=[0], forbidden_segments=[0]), "fixed and forbidden"),
])
def test_milp_infeasible_inputs_give_status(kw, needle):
    r = select_segments([T(RATES3, np.ones(3), 10.0)], [], [[0], [1]], max_dwell_time_s=20.0,
                        **kw)
    assert r.status is Status.INFEASIBLE
    assert r.selected is None and r.dwell_times_s is None
    assert needle in r.message
    assert math.isnan(r.objective)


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
    assert r.status in (Status.OPTIMAL, Status.TIME_LIMIT) and r.selected is not None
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
    assert milp.status is Status.OPTIMAL
    for solver in ("HIGHS", "CLARABEL"):
        lp = select_segments([tgt], [oar], segs, solver=solver, relaxation=True, **kw)
        assert lp.status is Status.OPTIMAL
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
    assert ref.status is warm.status is rnd.status is Status.OPTIMAL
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
    assert dv.status is sel.status is Status.OPTIMAL
    np.testing.assert_array_equal(dv.selected, np.arange(4))
    assert dv.objective == pytest.approx(sel.objective, abs=1e-9)
    one = optimize_dwell_times_dv([tgt], [oar], max_dwell_time_s=15.0, options=opts)
    # one segment holding everything: same V100 term and time, channel penalty 1 vs 4
    assert one.objective == pytest.approx(dv.objective + 3 * opts.epsilon_channel, abs=1e-7)
    d = oar.dose_rate_gy_per_s @ one.dwell_times_s
    assert oar.point_volumes_cm3[d > oar.limit_gy].sum() <= oar.allowance_cm3 + 1e-9


def test_time_limit_is_a_status():
    # 1 ns for the whole call cannot be met (the LP relaxation, the MIP start and the MILP each get a share of it):
    # TIME_LIMIT, and only that; the returned point (HiGHS's incumbent: the feasible MIP start) keeps the D2cc
    tgt, oar, segs = random_case(17, n_t=120, n_o=80, n_seg=20, per=4)
    t0 = time.perf_counter()
    r = select_segments([tgt], [oar], segs, max_dwell_time_s=15.0, max_channels=6,
                        options=SelectionOptions(time_limit_s=1e-9, mip_rel_gap=0.0))
    assert time.perf_counter() - t0 < 10.0
    assert r.status is Status.TIME_LIMIT
    assert r.warnings  # the solver's "may be inaccurate" at the limit is recorded, not swallowed
    if r.selected is not None:
        d = oar.dose_rate_gy_per_s @ r.dwell_times_s
        assert oar.point_volumes_cm3[d > oar.limit_gy].sum() <= oar.allowance_cm3 + 1e-9
    else:
        assert "incumbent" in r.message


def test_dose_volume_milp_time_limit_is_a_status():
    tgt, oar, segs = random_case(19, n_t=120, n_o=80, n_seg=10, per=4)
    p = optimize(DoseProblem((tgt,), (oar,), 15.0, segments=tuple(segs)), "dose_volume_milp",
                 milp_options=SelectionOptions(time_limit_s=1e-9, mip_rel_gap=0.0))
    assert p.status is Status.TIME_LIMIT


@pytest.mark.parametrize("kw,needle", [
    (dict(segments=[[0, 1], [1]]), "segments[1]"),
    (dict(segments=[[0], [1.5]]), "segments[1]"),
    (dict(segments=[[0], [1]], conflicts=[(0, 2)]), "conflicts"),
    (dict(segments=[[0], [1]], warm_start=[0], warm_start_dwell_times_s=np.ones(3)), "warm_start_dwell_times_s"),
    (dict(segments=[[0], [1]], fixed_segments=[3]), "fixed_segments"),
    (dict(segments=[[0], [1]], oars=[O([[1.0]], [1.0], 3.0)]), "structures[1]"),
    (dict(segments=[[0]], solver="CLARABEL"), "HIGHS"),
])
def test_bad_arguments_raise_valueerror_naming_them(kw, needle):
    args = {"targets": [T([[1.0, 1.0]], [1.0], 7.0)], "oars": [], "max_dwell_time_s": 5.0, **kw}
    with pytest.raises(ValueError, match=needle.replace("[", r"\[").replace("]", r"\]")) as exc:
        select_segments(args.pop("targets"), args.pop("oars"), args.pop("segments"), **args)
    assert "\n" not in str(exc.value)
    with pytest.raises(ValueError, match="target_weighting"):
        SelectionOptions(target_weighting="max")


def test_the_milp_and_the_lp_sequence_weigh_targets_alike():
    # one objective for the dose-volume model: the MILP's default target weighting is the LP sequence's
    from jointopt.dose.optimize.lp_sequence import DVProblem

    assert SelectionOptions().target_weighting == DVProblem.__dataclass_fields__["weighting"].default == "mean"
    # two targets, one small (1 point) and one large (3 points), only one can be covered (conflict): "mean"
    # covers the small one fully (V100 1.0 + 0) / 2 = 0.5 > (0 + 2/3) / 2; "volume" takes 2 of the 4 points
    small = T([[1.0, 0.0]], [1.0], 10.0, name="small")
    large = T([[0.0, 1.0], [0.0, 1.0], [0.0, 0.0]], [1.0, 1.0, 1.0], 10.0, name="large")
    kw = dict(max_dwell_time_s=20.0, conflicts=[(0, 1)])
    mean = select_segments([small, large], [], [[0], [1]], options=OPT0, **kw)
    vol = select_segments([small, large], [], [[0], [1]],
                          options=SelectionOptions(threshold_margin=0.0, mip_rel_gap=0.0, target_weighting="volume"),
                          **kw)
    np.testing.assert_array_equal(mean.selected, [0])
    np.testing.assert_array_equal(vol.selected, [1])


@pytest.mark.skipif(not os.environ.get("JOINTOPT_BENCH"), reason="set JOINTOPT_BENCH=1")
def test_benchmark_realistic_sizes():  # pragma: no cover - opt-in timing run
    """JOINTOPT_BENCH=1 pytest -s tests/test_select_milp.py -k benchmark  (prints timings)"""
    # (the LP timings of the same problems: tests/test_dose_optimize.py -k benchmark)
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
