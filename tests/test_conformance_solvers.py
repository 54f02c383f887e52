"""Solver conformance kit for jointopt.dose.optimize and the selection MILP.

A list of small problems whose optimum is known (by hand, or by brute-force
enumeration done here, independently of the module's model code) that EVERY
backend must reproduce to a stated tolerance:

* ("HIGHS", "MILP"): selection MILPs (brute force over y, v, u, w with an LP
  per pattern solved by scipy.optimize.linprog), and the dose-volume problems
  through ``optimize(problem, "dose_volume_milp")``.
* ("LINPROG", "LP sequence"): the dose-volume problems through
  ``optimize(problem, "dose_volume_lp")`` (the optimizer every bundled case
  uses). Dose-volume problems are checked on the returned dwell times with the
  dose-volume histogram's own thresholds (:func:`lp_sequence.evaluate`): the
  point must be feasible and reach the known optimal V100 (mean over targets).
* ("HIGHS", "LP") and ("CLARABEL", "LP"): dwell-time LPs (hand optima and
  arrangement-vertex enumeration), each in the primal and the dual
  formulation, and the LP relaxations of the selection MILPs (reference LP
  written out independently for scipy.optimize.linprog).

A backend that cannot do MILP (CLARABEL) must refuse with a ValueError that
names the MIP-capable solvers, never relax silently.

To add a backend: append it to BACKENDS with the problem kinds it supports and
its objective tolerance in TOL.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.optimize import linprog

from jointopt.dose.optimize import METHODS, DoseProblem, optimize
from jointopt.dose.optimize.dose_volume import SelectionOptions
from jointopt.dose.optimize.lp_sequence import DVProblem, evaluate
from jointopt.dose.optimize.penalty_lp import LPWeights as _LPWeights
from jointopt.dose.optimize.penalty_lp import optimize_dwell_times
from jointopt.dose.optimize.problem import DoseStructure as Structure
from jointopt.select.milp import select_segments
from jointopt.status import Status


def LPWeights(**kw):
    """The kit's weights: 1 / 0.5 / 1 (modulation 0.05, factor 1.5) unless given (the hand optima use them)."""
    return _LPWeights(**{"w_target_under": 1.0, "w_target_over": 0.5, "w_oar_over": 1.0, "w_modulation": 0.05,
                         "max_factor": 1.5, **kw})

# backend -> problem kinds it must solve
BACKENDS = {
    ("HIGHS", "MILP"): ("milp", "dv"),
    ("HIGHS", "LP"): ("lp", "relax"),
    ("CLARABEL", "LP"): ("lp", "relax"),
    ("LINPROG", "LP sequence"): ("dv",),
}
#: the optimize() method each backend runs on dose-volume ("dv") problems
DV_METHOD = {("HIGHS", "MILP"): "dose_volume_milp", ("LINPROG", "LP sequence"): "dose_volume_lp"}
# absolute objective tolerance per solver (HiGHS: simplex / B&B with mip_rel_gap=0 and its
# default mip_abs_gap 1e-6; Clarabel: interior point, default tolerances 1e-8 relative)
TOL = {"HIGHS": 2e-6, "CLARABEL": 2e-5, "LINPROG": 1e-9}


# --------------------------------------------------------------------------
# independent reference implementations
# --------------------------------------------------------------------------


def lp_objective_ref(structs, t, w: LPWeights, pairs=()):
    """The penalty objective, written out again (not the module's code)."""
    f = 0.0
    for s in structs:
        if s.n_points == 0:
            continue
        d = s.dose_rate_gy_per_s @ t
        frac = s.point_volumes_cm3 / s.point_volumes_cm3.sum()
        if s.kind == "target":
            p = s.prescription_gy
            f += w.w_target_under * np.sum(frac * np.maximum(p - d, 0))
            f += w.w_target_over * np.sum(frac * np.maximum(d - w.max_factor * p, 0))
        else:
            f += w.w_oar_over * np.sum(frac * np.maximum(d - s.limit_gy, 0))
    if len(pairs) and w.w_modulation > 0:
        f += w.w_modulation * np.mean([abs(t[i] - t[j]) for i, j in pairs])
    return f


def lp_bruteforce(structs, w: LPWeights, pairs=(), t_max=None):
    """min of the convex piecewise-linear objective over t >= 0 (t <= t_max).

    The minimum is attained at a vertex of the arrangement of the breakpoint
    hyperplanes (a_j t = threshold, t_i = t_j for pairs) and the bounds; enumerate
    every n-subset of hyperplanes, solve, keep feasible points.
    """
    n = structs[0].n_dwells
    planes = []
    for s in structs:
        for a in s.dose_rate_gy_per_s:
            if s.kind == "target":
                planes += [(a, s.prescription_gy), (a, w.max_factor * s.prescription_gy)]
            else:
                planes.append((a, s.limit_gy))
    for i, j in pairs:
        e = np.zeros(n)
        e[i], e[j] = 1.0, -1.0
        planes.append((e, 0.0))
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1.0
        planes.append((e, 0.0))
        if t_max is not None:
            planes.append((e, t_max))
    best, arg = np.inf, None
    for combo in itertools.combinations(planes, n):
        M = np.array([c[0] for c in combo])
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        t = np.linalg.solve(M, np.array([c[1] for c in combo]))
        if t.min() < -1e-9 or (t_max is not None and t.max() > t_max + 1e-9):
            continue
        t = np.clip(t, 0, t_max if t_max is not None else np.inf)
        f = lp_objective_ref(structs, t, w, pairs)
        if f < best - 1e-12:
            best, arg = f, t
    return best, arg


def selection_feasible_subsets(S, budget, conflicts, fixed, forbidden):
    for k in range(S + 1):
        for sub in itertools.combinations(range(S), k):
            sub = set(sub)
            if len(sub) > budget or not set(fixed) <= sub or sub & set(forbidden):
                continue
            if any(a in sub and b in sub for a, b in conflicts):
                continue
            yield sorted(sub)


def milp_bruteforce(case):
    """Max of the selection objective by enumerating y, v, u (and w) patterns.

    For each pattern the best dwell times minimize total time subject to
    dose >= p (v=1), dose <= L (u=0), dose <= 1.5 p (w=0), 0 <= t <= T y:
    one scipy LP per pattern.
    """
    tg, oar, segs, kw, o = case.targets, case.oars, case.segments, case.kwargs, case.options
    T = kw["max_dwell_time_s"]
    S = len(segs)
    n = tg[0].n_dwells
    budget = min(S, kw.get("max_channels", S) if kw.get("max_channels") is not None else S)
    At = np.vstack([s.dose_rate_gy_per_s for s in tg])
    pt = np.concatenate([np.full(s.n_points, s.prescription_gy) for s in tg])
    Vk = np.array([s.point_volumes_cm3.sum() for s in tg])
    kt = np.concatenate([np.full(s.n_points, k) for k, s in enumerate(tg)])
    volt = np.concatenate([s.point_volumes_cm3 for s in tg])
    omega = Vk / Vk.sum()
    ct = omega[kt] * volt / Vk[kt]
    Ao = np.vstack([s.dose_rate_gy_per_s for s in oar]) if oar else np.zeros((0, n))
    lo = np.concatenate([np.full(s.n_points, s.limit_gy) for s in oar]) if oar else np.zeros(0)
    volo = np.concatenate([s.point_volumes_cm3 for s in oar]) if oar else np.zeros(0)
    ko = np.concatenate([np.full(s.n_points, k) for k, s in enumerate(oar)]) if oar else \
        np.zeros(0, int)
    allow = np.array([s.allowance_cm3 for s in oar])
    cap = kw.get("v150_max_fraction")
    best = -np.inf
    for sub in selection_feasible_subsets(S, budget, kw.get("conflicts", ()),
                                          kw.get("fixed_segments", ()),
                                          kw.get("forbidden_segments", ())):
        ub = np.zeros(n)
        for s in sub:
            ub[segs[s]] = T
        for v in itertools.product((0, 1), repeat=len(pt)):
            v = np.array(v, bool)
            for u in itertools.product((0, 1), repeat=len(lo)):
                u = np.array(u, bool)
                if len(lo) and np.any(np.bincount(ko, volo * u, len(oar)) > allow + 1e-12):
                    continue
                wpats = [np.zeros(len(pt), bool)] if cap is None else \
                    [np.array(x, bool) for x in itertools.product((0, 1), repeat=len(pt))]
                for w in wpats:
                    if cap is not None and np.any(
                            np.bincount(kt, volt * w, len(tg)) > cap * Vk + 1e-12):
                        continue
                    A_ub = np.vstack([-At[v], Ao[~u], At[~w] if cap is not None else
                                      np.zeros((0, n))])
                    b_ub = np.concatenate([-pt[v], lo[~u], 1.5 * pt[~w] if cap is not None
                                           else np.zeros(0)])
                    res = linprog(np.ones(n), A_ub=A_ub if len(b_ub) else None,
                                  b_ub=b_ub if len(b_ub) else None,
                                  bounds=list(zip(np.zeros(n), ub)), method="highs")
                    if res.status != 0:
                        continue
                    val = ct @ v - o.epsilon_channel * len(sub) - o.epsilon_time * res.fun / T
                    best = max(best, val)
    return best


def relaxation_reference(case):
    """The LP relaxation written out for scipy (documented big-M and reductions)."""
    tg, oar, segs, kw, o = case.targets, case.oars, case.segments, case.kwargs, case.options
    T = kw["max_dwell_time_s"]
    S, n = len(segs), tg[0].n_dwells
    budget = min(S, kw["max_channels"]) if kw.get("max_channels") is not None else S
    fixed, forb = list(kw.get("fixed_segments", ())), list(kw.get("forbidden_segments", ()))
    seg_of = np.full(n, -1)
    for s, idx in enumerate(segs):
        seg_of[idx] = s
    Pm = np.zeros((n, S))
    Pm[np.arange(n)[seg_of >= 0], seg_of[seg_of >= 0]] = 1.0
    free = [s for s in range(S) if s not in fixed and s not in forb]
    kf = max(0, min(budget - len(fixed), len(free)))

    def dmax(A):
        R = A @ Pm
        top = np.sort(R[:, free], axis=1)[:, ::-1][:, :kf].sum(axis=1) if free else 0
        return T * (R[:, fixed].sum(axis=1) + top)

    Vk = np.array([s.point_volumes_cm3.sum() for s in tg])
    cap = kw.get("v150_max_fraction")
    rows_v, rows_u = [], []
    for k, s in enumerate(tg):
        dm = dmax(s.dose_rate_gy_per_s)
        for j in range(s.n_points):
            if dm[j] >= s.prescription_gy:
                rows_v.append((s.dose_rate_gy_per_s[j], s.prescription_gy,
                               Vk[k] / Vk.sum() * s.point_volumes_cm3[j] / Vk[k]))
    # V150 indicators reuse the OAR machinery: "dose <= 1.5 p + M' w", volume cap per target
    n_oar_groups = len(oar)
    allowances = [s.allowance_cm3 for s in oar]
    if cap is not None:
        for k, s in enumerate(tg):
            dm = dmax(s.dose_rate_gy_per_s)
            hi = 1.5 * s.prescription_gy
            for j in range(s.n_points):
                if dm[j] > hi:
                    rows_u_extra = (s.dose_rate_gy_per_s[j], hi, dm[j] - hi,
                                    s.point_volumes_cm3[j], n_oar_groups + k)
                    rows_u.append(rows_u_extra)
        allowances += [cap * v for v in Vk]
    for k, s in enumerate(oar):
        dm = dmax(s.dose_rate_gy_per_s)
        for j in range(s.n_points):
            if dm[j] > s.limit_gy:
                rows_u.append((s.dose_rate_gy_per_s[j], s.limit_gy, dm[j] - s.limit_gy,
                               s.point_volumes_cm3[j], k))
    nv, nu = len(rows_v), len(rows_u)
    N = S + n + nv + nu
    iy, it, iv, iu = 0, S, S + n, S + n + nv
    c = np.zeros(N)
    c[iy:iy + S] = o.epsilon_channel
    c[it:it + n] = o.epsilon_time / T
    c[iv:iv + nv] = [-r[2] for r in rows_v]
    A, b = [], []
    for i in range(n):
        row = np.zeros(N)
        row[it + i] = 1.0
        if seg_of[i] >= 0:
            row[iy + seg_of[i]] = -T
        A.append(row), b.append(0.0)
    for q, (a, p, _) in enumerate(rows_v):
        row = np.zeros(N)
        row[it:it + n] = -a
        row[iv + q] = p
        A.append(row), b.append(0.0)
    for q, (a, lim, M, _, _) in enumerate(rows_u):
        row = np.zeros(N)
        row[it:it + n] = a
        row[iu + q] = -M
        A.append(row), b.append(lim)
    for k, allowance in enumerate(allowances):
        row = np.zeros(N)
        for q, r in enumerate(rows_u):
            if r[4] == k:
                row[iu + q] = r[3]
        A.append(row), b.append(allowance)
    if budget < S:
        row = np.zeros(N)
        row[iy:iy + S] = 1.0
        A.append(row), b.append(budget)
    for a_, b_ in kw.get("conflicts", ()):
        row = np.zeros(N)
        row[iy + a_] = row[iy + b_] = 1.0
        A.append(row), b.append(1.0)
    bounds = [(0, 1)] * S + [(0, None)] * n + [(0, 1)] * (nv + nu)
    for s in fixed:
        bounds[iy + s] = (1, 1)
    for s in forb:
        bounds[iy + s] = (0, 0)
    res = linprog(c, A_ub=np.array(A), b_ub=np.array(b), bounds=bounds, method="highs")
    assert res.status == 0
    return -res.fun


# --------------------------------------------------------------------------
# the problems
# --------------------------------------------------------------------------


@dataclass
class Case:
    name: str
    kind: str  # "lp" | "milp" (also yields "relax") | "dv"
    targets: list = field(default_factory=list)
    oars: list = field(default_factory=list)
    segments: list = field(default_factory=list)
    kwargs: dict = field(default_factory=dict)
    options: object = None
    expected: float | None = None  # known optimum (None = compute by brute force)
    expected_t: tuple | None = None  # known unique dwell times, if any


def tgt(rates, vols, p):
    return Structure.target(np.atleast_2d(np.asarray(rates, float)), np.asarray(vols, float), p)


def oar(rates, vols, lim, allowance=2.0):
    return Structure.oar(np.atleast_2d(np.asarray(rates, float)), np.asarray(vols, float), lim,
                         allowance_cm3=allowance)


def random_lp_case(seed, n):
    rng = np.random.default_rng(seed)
    st = [tgt(rng.uniform(0.05, 1.0, (3, n)), rng.uniform(0.5, 2, 3), 6.0),
          oar(rng.uniform(0.0, 0.6, (2, n)), rng.uniform(0.5, 2, 2), 3.0)]
    w = LPWeights(w_target_under=1.0, w_target_over=0.3, w_oar_over=rng.uniform(0.5, 2.0),
                  w_modulation=0.2)
    pairs = [(0, 1)] if seed % 2 else []
    t_max = 6.0 if seed % 3 == 0 else None
    return Case(f"lp-random-n{n}-s{seed}", "lp", st,
                kwargs=dict(modulation_pairs=pairs, max_dwell_time_s=t_max), options=w)


def random_milp_case(seed, *, n_seg=3, per=1, m_t=3, m_o=2, v150=None, **kw):
    rng = np.random.default_rng(seed)
    n = n_seg * per
    t = [tgt(rng.uniform(0.05, 1.0, (m_t, n)), rng.uniform(0.5, 1.5, m_t), 7.0)]
    o = [oar(rng.uniform(0.1, 0.8, (m_o, n)), rng.uniform(0.5, 1.5, m_o), 4.0,
             allowance=1.0)] if m_o else []
    segs = [np.arange(s * per, (s + 1) * per) for s in range(n_seg)]
    kwargs = dict(max_dwell_time_s=10.0, v150_max_fraction=v150, **kw)
    return Case(f"milp-random-s{seed}" + ("-v150" if v150 is not None else ""), "milp", t, o,
                segs, kwargs, SelectionOptions(epsilon_time=1e-2, epsilon_channel=1e-2,
                                               threshold_margin=0.0, mip_rel_gap=0.0,
                                               time_limit_s=30.0))


W1 = LPWeights(max_factor=1.0)
CASES = [
    # dwell-time LPs with hand optima (see tests/test_dose_optimize.py for the derivations)
    Case("lp-one-dwell", "lp", [tgt([[0.5]], [1.0], 7.0)], options=W1, expected=0.0,
         expected_t=(14.0,)),
    Case("lp-two-dwell-oar", "lp", [tgt([[0.8, 1.0]], [1.0], 10.0), oar([[1.0, 0.5]], [1.0], 2.0)],
         options=LPWeights(w_oar_over=1.0), expected=3.0, expected_t=(0.0, 10.0)),
    Case("lp-two-dwell-oar-heavy", "lp",
         [tgt([[0.8, 1.0]], [1.0], 10.0), oar([[1.0, 0.5]], [1.0], 2.0)],
         options=LPWeights(w_oar_over=3.0), expected=6.0, expected_t=(0.0, 4.0)),
    Case("lp-modulation", "lp", [tgt([[0.5, 0.0], [0.0, 1.0]], [3.0, 1.0], 5.0)],
         kwargs=dict(modulation_pairs=[(0, 1)]),
         options=LPWeights(w_target_over=1.0, max_factor=1.0, w_modulation=0.3),
         expected=1.25, expected_t=(10.0, 10.0)),
    Case("lp-tmax", "lp", [tgt([[0.5]], [1.0], 7.0)], kwargs=dict(max_dwell_time_s=10.0),
         options=LPWeights(), expected=2.0, expected_t=(10.0,)),
    *[random_lp_case(s, 2) for s in range(4)],
    *[random_lp_case(s, 3) for s in range(4, 7)],
    # selection MILPs (hand): see tests/test_select_milp.py
    Case("milp-conflict", "milp", [tgt([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]], [1, 1, 1], 10.0)],
         [], [[0], [1]], dict(max_dwell_time_s=20.0, conflicts=[(0, 1)]),
         SelectionOptions(threshold_margin=0.0, mip_rel_gap=0.0),
         expected=2 / 3 - 1e-3 - 1e-5 * 10.0 / 20.0),  # default epsilons
    # brute-forced selection MILPs
    *[random_milp_case(s) for s in range(3)],
    random_milp_case(3, conflicts=[(0, 1)], max_channels=2),
    random_milp_case(4, n_seg=2, per=2, m_t=3, m_o=2, forbidden_segments=[1]),
    random_milp_case(5, n_seg=3, m_o=0, v150=0.34),
    random_milp_case(6, fixed_segments=[2], max_channels=2),
]

def dv_case(name, t_rates, o_rates=(), *, rx=7.0, lim=4.0, allow=0.0, T=60.0, v150=None, expected, milp=True):
    """A dose-volume problem (unit point volumes) with its known optimal mean V100. ``milp=False``: a problem the
    MILP does not apply to (its allowance is ``<=``, the histogram's D_allowance is strict: a point of exactly
    the allowance's volume above the limit already breaks it)."""
    tg = [tgt(np.asarray(a, float), np.ones(len(a)), rx) for a in t_rates]
    og = [oar(np.asarray(b, float), np.ones(len(b)), lim, allowance=allow) for b in o_rates]
    return Case(name, "dv", tg, og, kwargs=dict(max_dwell_time_s=T, v150_max_fraction=v150, milp=milp),
                expected=expected)


DV_CASES = [
    dv_case("dv-one-point", [[[0.5]]], expected=1.0),
    # dwell 0 covers point 0 but gives the OAR 7 Gy (limit 4, no allowance); dwell 1 covers point 1 only
    dv_case("dv-oar-decides", [[[1.0, 0.0], [0.0, 1.0]]], [[[1.0, 0.0]]], expected=0.5),
    dv_case("dv-oar-allowance-strict", [[[1.0, 0.0], [0.0, 1.0]]], [[[1.0, 0.0]]], allow=1.0, expected=0.5,
            milp=False),
    dv_case("dv-oar-allowance", [[[1.0, 0.0], [0.0, 1.0]]], [[[1.0, 0.0]]], allow=1.5, expected=1.0),
    # one dwell, points at 0.4 / 0.2 / 0.12 / 0.1 Gy/s, at most 25 % of the target >= 10.5 Gy: t in [35, 52.5] s
    # covers 2 of 4 with 1 hot
    dv_case("dv-v150-cap", [[[0.4], [0.2], [0.12], [0.1]]], v150=0.25, expected=0.5),
    # two targets, an OAR that takes one dwell only (5 Gy each at coverage, limit 7.5): the small target alone
    # (V100 1) beats 2 of the large target's 3 points in the mean over targets ((1 + 0) / 2 > (0 + 2/3) / 2);
    # a pooled-volume objective would choose the large one (2/4 > 1/4) and fail here
    dv_case("dv-mean-weighting", [[[1.0, 0.0]], [[0.0, 1.0], [0.0, 1.0], [0.0, 0.0]]], [[[0.5, 0.5]]], rx=10.0,
            lim=7.5, T=20.0, expected=0.5),
]
CASES += DV_CASES


def params():
    out = []
    for case in CASES:
        kinds = ["relax", "milp"] if case.kind == "milp" else [case.kind]
        for backend, supported in BACKENDS.items():
            for kind in kinds:
                if kind not in supported:
                    continue
                if kind == "dv" and DV_METHOD[backend] == "dose_volume_milp" and not case.kwargs["milp"]:
                    continue
                forms = ("primal", "dual") if kind == "lp" else (None,)
                for form in forms:
                    bid = f"{backend[0]}-{backend[1]}" + (f"-{form}" if form else "")
                    out.append(pytest.param(case, backend, kind, form,
                                            id=f"{case.name}[{kind}]-{bid}"))
    return out


_REF_CACHE: dict = {}


def reference(case, kind):
    key = (case.name, kind)
    if key not in _REF_CACHE:
        if case.expected is not None and kind != "relax":
            _REF_CACHE[key] = case.expected
        elif kind == "lp":
            _REF_CACHE[key] = lp_bruteforce(case.targets, case.options,
                                            case.kwargs.get("modulation_pairs", ()),
                                            case.kwargs.get("max_dwell_time_s"))[0]
        elif kind == "milp":
            _REF_CACHE[key] = milp_bruteforce(case)
        elif kind == "relax":
            _REF_CACHE[key] = relaxation_reference(case)
    return _REF_CACHE[key]


@pytest.mark.parametrize("case,backend,kind,form", params())
def test_backend_reproduces_known_optimum(case, backend, kind, form):
    solver = backend[0]
    tol = TOL[solver]
    ref = reference(case, kind)
    assert np.isfinite(ref)
    if kind == "lp":
        r = optimize_dwell_times(case.targets + case.oars, solver=solver, formulation=form,
                                 weights=case.options, **case.kwargs)
        assert r.status == "optimal"
        assert r.objective == pytest.approx(ref, abs=tol, rel=tol)
        # the returned point really has that objective (independent evaluation)
        f = lp_objective_ref(case.targets + case.oars, r.dwell_times_s, case.options,
                             case.kwargs.get("modulation_pairs", ()))
        assert f == pytest.approx(ref, abs=tol, rel=tol)
        assert np.all(r.dwell_times_s >= 0)
        if case.kwargs.get("max_dwell_time_s") is not None:
            assert np.all(r.dwell_times_s <= case.kwargs["max_dwell_time_s"])
        if case.expected_t is not None:
            np.testing.assert_allclose(r.dwell_times_s, case.expected_t, atol=1e3 * tol)
    elif kind in ("milp", "relax"):
        r = select_segments(case.targets, case.oars, case.segments, solver=solver,
                            relaxation=(kind == "relax"), options=case.options, **case.kwargs)
        assert r.status == "optimal"
        assert r.objective == pytest.approx(ref, abs=tol)
        assert r.bound >= r.objective - 1e-12
        if kind == "relax":
            # the relaxation bounds the brute-forced MILP optimum from above
            assert r.objective >= reference(case, "milp") - tol
        else:
            check_selection_feasible(case, r)
    else:  # dose-volume: the optimize() method of this backend
        kw = case.kwargs
        prob = DoseProblem(tuple(case.targets), tuple(case.oars), kw["max_dwell_time_s"], kw["v150_max_fraction"])
        plan = optimize(prob, DV_METHOD[backend],
                        milp_options=SelectionOptions(mip_rel_gap=0.0, epsilon_time=1e-6, time_limit_s=30.0))
        assert plan.status in (Status.OPTIMAL, Status.FEASIBLE)  # the LP sequence proves no optimality
        dvp = DVProblem.from_structures(case.targets, case.oars, max_dwell_time_s=kw["max_dwell_time_s"],
                                        v150_max_fraction=kw["v150_max_fraction"])
        obj, _, feasible = evaluate(dvp, np.asarray(plan.dwell_times_s))
        assert feasible
        assert obj == pytest.approx(ref, abs=tol)


def check_selection_feasible(case, r):
    kw = case.kwargs
    sel = set(r.selected.tolist())
    assert not any(a in sel and b in sel for a, b in kw.get("conflicts", ()))
    assert set(kw.get("fixed_segments", ())) <= sel
    assert not sel & set(kw.get("forbidden_segments", ()))
    if kw.get("max_channels") is not None:
        assert len(sel) <= kw["max_channels"]
    t = r.dwell_times_s
    for s, idx in enumerate(case.segments):
        if s not in sel:
            assert np.all(t[idx] == 0)
    assert np.all(t <= kw["max_dwell_time_s"] + 1e-9) and np.all(t >= 0)
    for o in case.oars:
        d = o.dose_rate_gy_per_s @ t
        assert o.point_volumes_cm3[d > o.limit_gy + 1e-6].sum() <= o.allowance_cm3 + 1e-9


def test_every_case_is_exercised_by_some_backend():
    ids = {p.values[0].name for p in params()}
    assert ids == {c.name for c in CASES}


@pytest.mark.parametrize("solver", ["CLARABEL", "clarabel"])
def test_non_mip_backend_refuses_milp(solver):
    case = next(c for c in CASES if c.kind == "milp")
    with pytest.raises(ValueError, match="MIP-capable solvers: HIGHS"):
        select_segments(case.targets, case.oars, case.segments, solver=solver, **case.kwargs)


def test_every_dose_volume_method_is_in_the_kit():
    assert set(DV_METHOD.values()) == set(METHODS) - {"penalty_lp"}  # the penalty LP: kind "lp"


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="solver"):
        optimize_dwell_times(CASES[0].targets, solver="SCS")


def test_bruteforce_oracles_are_not_trivial():
    # guard against an oracle that always returns the same number
    vals = {round(reference(c, "milp"), 6) for c in CASES if c.kind == "milp"}
    assert len(vals) >= 4
    lp = [reference(c, "lp") for c in CASES if c.name.startswith("lp-random")]
    assert max(lp) > 0.1
