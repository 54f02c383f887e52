"""The dose-volume model as a MILP (IPIP-style, Siauw et al., Med Phys 38(10), 2011, "IPIP: A new approach to
inverse planning for HDR brachytherapy by directly optimizing dosimetric indices"), extended with binary segment
(channel) selection, conflicts, budgets and hard OAR dose-volume (D2cc) limits.

:class:`DoseVolumeModel` holds the validated data and reductions of the model; :func:`run_model` solves it (LP
relaxation -> greedy rounding + penalty-LP dwell times -> feasible MIP start -> HiGHS branch and bound). Two
callers share it: :func:`optimize_dwell_times_dv` (every segment fixed: a dwell-time optimizer with hard D2cc
limits, the dose stage's ``dose_volume_method: milp``) and :func:`jointopt.select.milp.select_segments` (segment
selection). The options and result records live here with the model, so the dose stage does not depend on the
selection stage.

Model (``omega_k`` per ``target_weighting``: "mean" = 1 / n_targets, "volume" = V_k / sum V)::

    max  sum_k omega_k / V_k sum_{j in k} vol_j v_j  -  epsilon_time sum_i t_i / T_max  -  epsilon_channel sum_s y_s
    s.t. 0 <= t_i <= T_max y_s                    dwell i of segment s
         A_j t >= p_j v_j                         target point j   (v_j = 1 => dose >= p)
         A_j t <= L_k + M_j u_j,   sum_{j in k} vol_j u_j <= allowance_k          (hard D_allowance <= L_k)
         A_j t <= f p_j + M'_j w_j, sum_{j in k} vol_j w_j <= c V_k               (optional V150 cap)
         sum_s y_s <= min(max_channels, entry_capacity); y_a + y_b <= 1 (conflicts); fixed / forbidden y
         y, v, u, w binary

Big-M (tight): with ``R_js = sum_{i in s} A_ji`` the largest dose point j can receive is ``dmax_j = T_max
(sum_{s fixed} R_js + the K - |fixed| largest other R_js)`` (K the budget, conflicts ignored: a valid bound);
``M_j = dmax_j - L_k``, ``M'_j = dmax_j - f p``. Points that cannot matter get no indicator; dwell columns in no
segment, in a forbidden segment or without dose get t = 0. Every threshold carries ``threshold_margin`` inwards
(without it the solver's ~1e-7 Gy feasibility tolerance leaves points at p - 1e-9 Gy, which a strict dose >= p
counts as uncovered: measured 1.8 % of V100 lost on a 500-point case).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp

from ...constants import (DOSE_MIP_REL_GAP, DOSE_TIME_LIMIT_S, DOSE_VOLUME_EPSILON_TIME, DOSE_VOLUME_TARGET_WEIGHTING,
                          DOSE_VOLUME_THRESHOLD_MARGIN, V150_FACTOR)
from ...status import Status
from .adapter import check_solver, has_highs_incumbent, highs_extra, read_only as _ro, rel_gap, solve, solver_kwargs
from .penalty_lp import LPWeights, optimize_dwell_times
from .problem import DoseStructure, common_n_dwells, largest_feasible_scale


@dataclass(frozen=True, slots=True)
class SelectionOptions:
    """Options of the dose-volume MILP (:func:`optimize_dwell_times_dv`, ``select_segments``).

    epsilon_time : penalty per ``max_dwell_time_s`` of total dwell time.
    epsilon_channel : penalty per selected segment: a segment must add more than this V100 fraction to be chosen
        (keep it above ``mip_rel_gap`` so a superfluous segment cannot survive the gap test).
    target_weighting : "mean" or "volume" (module docstring); the default is the LP sequence's, so the MILP and
        its MIP start optimize the same objective.
    time_limit_s : the whole call: the LP relaxation gets at most half, the MIP-start penalty LP a quarter, the
        MILP the remainder (at least 10 %).
    mip_rel_gap : HiGHS's relative gap |primal - dual| / |primal| (HiGHS also applies its absolute gap 1e-6).
    compute_lp_bound : solve the LP relaxation even without ``warm_start_from_lp``; its value is stored in
        ``lp_bound`` and combined with HiGHS's dual bound (the smaller is reported).
    warm_start_from_lp : round the LP relaxation into a MIP start: segments greedily by relaxed y (respecting
        fixed / forbidden / conflicts / budget), dwell times from the penalty LP (``start_weights``) on them,
        scaled down until the D2cc and V150 constraints hold. Measured on 2000 target x 1500 OAR points x 300
        dwells x 60 candidates: HiGHS alone holds only its trivial incumbent (V100 0.42) after 30 s; with this
        start the 30 s incumbent has V100 0.84.
    threshold_margin : relative safety margin on every dose threshold (module docstring).
    """

    epsilon_time: float = DOSE_VOLUME_EPSILON_TIME
    epsilon_channel: float = 1e-3
    target_weighting: str = DOSE_VOLUME_TARGET_WEIGHTING
    v150_factor: float = V150_FACTOR
    time_limit_s: float = DOSE_TIME_LIMIT_S
    mip_rel_gap: float = DOSE_MIP_REL_GAP
    compute_lp_bound: bool = False
    lp_bound_solver: str = "HIGHS"
    warm_start_from_lp: bool = True
    threshold_margin: float = DOSE_VOLUME_THRESHOLD_MARGIN
    start_weights: LPWeights = LPWeights()

    def __post_init__(self):
        if self.target_weighting not in ("volume", "mean"):
            raise ValueError(f"SelectionOptions.target_weighting must be 'volume' or 'mean', got "
                             f"{self.target_weighting!r}")
        object.__setattr__(self, "lp_bound_solver", check_solver(self.lp_bound_solver, mip=False))


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: identity equality
class SelectionResult:
    """Result of the dose-volume MILP.

    selected : chosen segment indices (y > 0.5), ascending, read-only; None without a solution.
    dwell_times_s : (n,) s, 0 outside the chosen segments; None without a solution.
    status : ``TIME_LIMIT`` with values = HiGHS's incumbent at the limit (``selected`` None if it had none).
    objective : the model objective (maximized); nan without a solution.
    bound : valid upper bound: min(HiGHS dual bound, LP relaxation value if computed), never below ``objective``;
        for a relaxation solve the relaxation value. gap : (bound - objective) / |objective|.
    v100_fraction : (n_targets,) from the model's indicators on the points passed (nan without).
    n_binaries : binaries after reductions (0 for a relaxation). segment_values : the y values (fractional for a
        relaxation). lp_bound : LP relaxation value (nan if not computed). warnings : the solver's.
    """

    selected: np.ndarray | None
    dwell_times_s: np.ndarray | None
    status: Status
    objective: float
    bound: float
    gap: float
    solver: str
    solve_time_s: float
    v100_fraction: np.ndarray
    n_binaries: int
    segment_values: np.ndarray | None = None
    lp_bound: float = math.nan
    message: str = ""
    warnings: tuple[str, ...] = ()


def _indices(name: str, values, upper: int) -> np.ndarray:
    arr = np.zeros(0, np.int64) if values is None or np.size(values) == 0 else np.asarray(values)
    bad_range = arr.size and (arr.min() < 0 or arr.max() >= upper)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer) or bad_range:
        raise ValueError(f"{name} must be 1-D integer indices in [0, {upper}), got {np.asarray(values).tolist()!r:.80}")
    return arr.astype(np.int64)


def _topk_rowsum(R: np.ndarray, k: int) -> np.ndarray:
    """Sum of the k largest entries of each row of R (m, S)."""
    m, S = R.shape
    if k <= 0 or S == 0:
        return np.zeros(m)
    if k >= S:
        return R.sum(axis=1)
    part = np.partition(R, S - k, axis=1)
    return part[:, S - k:].sum(axis=1)


class DoseVolumeModel:
    """Data and reductions of the dose-volume MILP / its LP relaxation.

    targets, oars : DoseStructure, the same n dwell columns; segments : per candidate segment its dwell columns
    (disjoint; columns in no segment get t = 0); conflicts : (C, 2) segment pairs that exclude each other."""

    def __init__(self, targets, oars, segments, *, max_dwell_time_s, max_channels, entry_capacity, conflicts,
                 v150_max_fraction, fixed_segments, forbidden_segments, options):
        self.targets, self.oars = list(targets), list(oars)
        n = common_n_dwells(self.targets + self.oars)
        if n is None:
            raise ValueError("targets and oars are both empty: nothing to plan")
        self.n = n
        self.options = options
        self.t_max = float(max_dwell_time_s)
        seg_list = list(segments)
        self.S = S = len(seg_list)
        seg_of = np.full(n, -1, dtype=np.int64)
        self.segments = []
        for s, idx in enumerate(seg_list):
            arr = _indices(f"segments[{s}]", idx, n)
            if np.unique(arr).size != arr.size or np.any(seg_of[arr] >= 0):
                raise ValueError(f"segments[{s}] repeats a dwell column or shares one with another segment; "
                                 "segments must be disjoint")
            seg_of[arr] = s
            self.segments.append(arr)
        self.seg_of = seg_of
        pairs = np.zeros((0, 2), np.int64) if np.size(conflicts) == 0 else np.asarray(conflicts, dtype=np.int64)
        if pairs.ndim != 2 or pairs.shape[1] != 2 or (pairs.size and (pairs.min() < 0 or pairs.max() >= S)):
            raise ValueError(f"conflicts must be (C, 2) segment indices in [0, {S}), got shape {pairs.shape}")
        self.conflicts = pairs
        self.budget = min([S] + [int(v) for v in (max_channels, entry_capacity) if v is not None])
        self.v150 = None if v150_max_fraction is None else float(v150_max_fraction)
        self.fixed = np.unique(_indices("fixed_segments", fixed_segments, S))
        self.forbidden = np.unique(_indices("forbidden_segments", forbidden_segments, S))
        self._reduce()

    # -- infeasibility we can name without a solver
    def trivial_infeasibility(self) -> str:
        both = np.intersect1d(self.fixed, self.forbidden)
        if both.size:
            return f"segments {both.tolist()} are both fixed and forbidden"
        if self.fixed.size > self.budget:
            return (f"{self.fixed.size} fixed segments exceed the channel budget "
                    f"{self.budget} (min of max_channels, entry_capacity)")
        if self.conflicts.shape[0] and self.fixed.size:
            isf = np.zeros(self.S, bool)
            isf[self.fixed] = True
            bad = self.conflicts[isf[self.conflicts[:, 0]] & isf[self.conflicts[:, 1]]]
            if bad.shape[0]:
                return f"fixed segments conflict: pairs {bad.tolist()}"
        return ""

    def _reduce(self):
        n, S, T = self.n, self.S, self.t_max
        opts = self.options
        forb = np.zeros(S, bool)
        forb[self.forbidden] = True
        isfix = np.zeros(S, bool)
        isfix[self.fixed] = True
        structs = self.targets + self.oars
        colmax = np.zeros(n)
        for s in structs:
            if s.n_points:
                colmax = np.maximum(colmax, s.dose_rate_gy_per_s.max(axis=0))
        seg_ok = self.seg_of >= 0
        seg_ok[seg_ok] = ~forb[self.seg_of[seg_ok]]
        active = seg_ok & (colmax > 0)
        self.act_idx = np.flatnonzero(active)
        self.act_seg = self.seg_of[self.act_idx]
        n_act = self.act_idx.size
        # assignment matrix active column -> segment
        Pm = sp.csr_matrix((np.ones(n_act), (np.arange(n_act), self.act_seg)), shape=(n_act, S))
        free = np.flatnonzero(~forb & ~isfix)
        k_free = max(0, min(self.budget - int(isfix.sum()), free.size))

        def dmax_of(A):
            """Upper bound (Gy) on each point's dose over all feasible (y, t)."""
            if A.shape[0] == 0 or n_act == 0:
                return np.zeros(A.shape[0])
            R = np.asarray(Pm.T @ A[:, self.act_idx].T).T  # (m, S) segment row sums
            fixed_part = R[:, isfix].sum(axis=1) if isfix.any() else 0.0
            return T * (fixed_part + _topk_rowsum(R[:, free], k_free))

        self._dmax_of = dmax_of
        margin = opts.threshold_margin
        # target indicators
        V = np.array([s.volume_cm3 for s in self.targets])
        self.target_volumes = V
        has = V > 0
        if opts.target_weighting == "volume":
            omega = np.where(has, V / V[has].sum(), 0.0) if has.any() else np.zeros(len(V))
        else:
            omega = np.where(has, 1.0 / max(1, int(has.sum())), 0.0)
        vA, vp, vc, vvol, vk = [], [], [], [], []
        wA, wrhs, wM, wvol, wk = [], [], [], [], []
        for k, s in enumerate(self.targets):
            if s.n_points == 0 or n_act == 0:
                continue
            A = s.dose_rate_gy_per_s
            dmax = dmax_of(A)
            p = s.prescription_gy * (1.0 + margin)
            rows = np.flatnonzero((s.point_volumes_cm3 > 0) & (dmax >= p))
            if rows.size:
                vA.append(A[np.ix_(rows, self.act_idx)])
                vp.append(np.full(rows.size, p))
                vc.append(omega[k] * s.point_volumes_cm3[rows] / V[k])
                vvol.append(s.point_volumes_cm3[rows])
                vk.append(np.full(rows.size, k))
            if self.v150 is not None:
                hi = opts.v150_factor * s.prescription_gy * (1.0 - margin)
                rows = np.flatnonzero((s.point_volumes_cm3 > 0) & (dmax > hi * (1 + 1e-9)))
                if rows.size:
                    wA.append(A[np.ix_(rows, self.act_idx)])
                    wrhs.append(np.full(rows.size, hi))
                    wM.append(dmax[rows] - hi)
                    wvol.append(s.point_volumes_cm3[rows])
                    wk.append(np.full(rows.size, k))
        self.omega = omega
        cat = lambda L, dt=float: np.concatenate(L) if L else np.zeros(0, dt)  # noqa: E731
        self.vA = np.vstack(vA) if vA else np.zeros((0, n_act))
        self.vp, self.vc, self.vvol, self.vk = cat(vp), cat(vc), cat(vvol), cat(vk, np.int64)
        self.wA = np.vstack(wA) if wA else np.zeros((0, n_act))
        self.wrhs, self.wM, self.wvol, self.wk = cat(wrhs), cat(wM), cat(wvol), cat(wk, np.int64)
        # OAR indicators
        uA, ulim, uM, uvol, uk = [], [], [], [], []
        for k, s in enumerate(self.oars):
            if s.n_points == 0 or n_act == 0:
                continue
            A = s.dose_rate_gy_per_s
            dmax = dmax_of(A)
            lim = s.limit_gy * (1.0 - margin)
            rows = np.flatnonzero(dmax > lim)
            # zero-volume points may exceed the limit for free: no constraint
            rows = rows[s.point_volumes_cm3[rows] > 0]
            if rows.size:
                uA.append(A[np.ix_(rows, self.act_idx)])
                ulim.append(np.full(rows.size, lim))
                uM.append(dmax[rows] - lim)
                uvol.append(s.point_volumes_cm3[rows])
                uk.append(np.full(rows.size, k))
        self.uA = np.vstack(uA) if uA else np.zeros((0, n_act))
        self.ulim, self.uM, self.uvol, self.uk = cat(ulim), cat(uM), cat(uvol), cat(uk, np.int64)
        self.n_binaries = S + self.vp.size + self.ulim.size + self.wrhs.size

    # -- cvxpy model
    def build(self, relax: bool):
        import cvxpy as cp
        S, T, opts = self.S, self.t_max, self.options
        n_act = self.act_idx.size

        def binvar(size, nm):
            if relax:
                return cp.Variable(size, bounds=[np.zeros(size), np.ones(size)], name=nm)
            return cp.Variable(size, boolean=True, name=nm)

        y = binvar(S, "y")
        v = binvar(self.vp.size, "v") if self.vp.size else None
        u = binvar(self.ulim.size, "u") if self.ulim.size else None
        w = binvar(self.wrhs.size, "w150") if self.wrhs.size else None
        t = cp.Variable(n_act, nonneg=True, name="t") if n_act else None
        obj = -opts.epsilon_channel * cp.sum(y)
        cons = []
        if self.budget < S:
            cons.append(cp.sum(y) <= self.budget)
        if self.conflicts.shape[0]:
            cons.append(y[self.conflicts[:, 0]] + y[self.conflicts[:, 1]] <= 1)
        if self.fixed.size:
            cons.append(y[self.fixed] >= 1)
        if self.forbidden.size:
            cons.append(y[self.forbidden] <= 0)
        if t is not None:
            cons.append(t <= T * y[self.act_seg])
            if opts.epsilon_time > 0:
                obj = obj - (opts.epsilon_time / T) * cp.sum(t)
        if v is not None:
            cons.append(self.vA @ t - cp.multiply(self.vp, v) >= 0)
            obj = obj + self.vc @ v
        if u is not None:
            cons.append(self.uA @ t - cp.multiply(self.uM, u) <= self.ulim)
            groups = sp.csr_matrix((self.uvol, (self.uk, np.arange(self.uk.size))),
                                   shape=(len(self.oars), self.uk.size))
            allow = np.array([s.allowance_cm3 for s in self.oars])
            used = np.unique(self.uk)
            cons.append(groups[used] @ u <= allow[used])
        if w is not None:
            cons.append(self.wA @ t - cp.multiply(self.wM, w) <= self.wrhs)
            groups = sp.csr_matrix((self.wvol, (self.wk, np.arange(self.wk.size))),
                                   shape=(len(self.targets), self.wk.size))
            used = np.unique(self.wk)
            cons.append(groups[used] @ w <= self.v150 * self.target_volumes[used])
        prob = cp.Problem(cp.Maximize(obj), cons)
        return prob, dict(y=y, t=t, v=v, u=u, w=w)

    # -- feasible point from (selection, dwell times) by scaling the times
    def repair(self, selected: np.ndarray, t_act: np.ndarray) -> dict:
        S = self.S
        ysel = np.zeros(S)
        ysel[selected] = 1.0
        t = np.clip(np.asarray(t_act, float), 0.0, self.t_max)
        if t.size:
            t = t * ysel[self.act_seg]
        du = self.uA @ t if self.ulim.size else np.zeros(0)
        dw = self.wA @ t if self.wrhs.size else np.zeros(0)
        allow = np.array([s.allowance_cm3 for s in self.oars])

        def ok(a):
            if self.ulim.size:
                over = (a * du > self.ulim) * self.uvol
                if np.any(np.bincount(self.uk, over, len(self.oars)) > allow + 1e-12):
                    return False
            if self.wrhs.size:
                over = (a * dw > self.wrhs) * self.wvol
                cap = self.v150 * self.target_volumes
                if np.any(np.bincount(self.wk, over, len(self.targets)) > cap + 1e-12):
                    return False
            return True

        t = largest_feasible_scale(ok, iterations=60) * t
        out = {"y": ysel, "t": t}
        if self.vp.size:
            out["v"] = (self.vA @ t >= self.vp).astype(float)
        if self.ulim.size:
            out["u"] = (self.uA @ t > self.ulim).astype(float)
        if self.wrhs.size:
            out["w"] = (self.wA @ t > self.wrhs).astype(float)
        return out

    def penalty_lp_times(self, selected: np.ndarray) -> np.ndarray:
        """Dwell times (active columns) for a fixed selection from the penalty LP.

        :func:`optimize_dwell_times` (``options.start_weights``, OAR limits as
        penalty thresholds, HIGHS) on the selected segments' columns; used to complete
        a MIP start.  Falls back to zeros if that LP fails.
        """
        t = np.zeros(self.act_idx.size)
        on = np.isin(self.act_seg, np.asarray(selected, dtype=np.int64))
        if not on.any():
            return t
        cols = self.act_idx[on]
        structs = [s.with_columns(cols) for s in self.targets + self.oars]
        res = optimize_dwell_times(structs, max_dwell_time_s=self.t_max, solver="HIGHS",
                                   weights=self.options.start_weights,
                                   time_limit_s=0.25 * self.options.time_limit_s, n_dwells=cols.size)
        if res.dwell_times_s is not None:
            t[on] = res.dwell_times_s
        return t

    def round_selection(self, y_values: np.ndarray) -> np.ndarray:
        """Greedy rounding of relaxed y: fixed first, then by value, feasibly."""
        S = self.S
        chosen = np.zeros(S, bool)
        chosen[self.fixed] = True
        forb = np.zeros(S, bool)
        forb[self.forbidden] = True
        nbr = [[] for _ in range(S)]
        for a, b in self.conflicts:
            nbr[a].append(b)
            nbr[b].append(a)
        order = np.lexsort((np.arange(S), -np.asarray(y_values)))
        for s in order:
            if chosen.sum() >= self.budget:
                break
            if chosen[s] or forb[s] or y_values[s] < 1e-3:
                continue
            if any(chosen[b] for b in nbr[s]):
                continue
            chosen[s] = True
        return np.flatnonzero(chosen)

    def v100_from(self, v_values) -> np.ndarray:
        K = len(self.targets)
        out = np.full(K, math.nan)
        cov = np.zeros(K)
        if v_values is not None and self.vp.size:
            cov = np.bincount(self.vk, self.vvol * (np.asarray(v_values) > 0.5), K)
        has = self.target_volumes > 0
        out[has] = cov[has] / self.target_volumes[has]
        return out


def _empty_result(model, name, status, t_start, msg, relaxation=False, notes=()):
    K = len(model.targets)
    return SelectionResult(None, None, status, math.nan, math.nan, math.nan, name,
                           time.perf_counter() - t_start, _ro(np.full(K, math.nan)),
                           0 if relaxation else model.n_binaries, None, math.nan, msg, tuple(notes))


def run_model(model: DoseVolumeModel, name: str, relaxation: bool, ws_sel, ws_t,
                   t_start) -> SelectionResult:
    opts = model.options
    why = model.trivial_infeasibility()
    if why:
        return _empty_result(model, name, Status.INFEASIBLE, t_start, why, relaxation)
    if model.S == 0:
        v100 = model.v100_from(None)
        return SelectionResult(_ro(np.zeros(0, np.int64)), _ro(np.zeros(model.n)), Status.OPTIMAL,
                               0.0, 0.0, 0.0, name, time.perf_counter() - t_start, _ro(v100),
                               0, _ro(np.zeros(0)), math.nan, "no candidate segments")
    messages = []
    notes: list[str] = []
    lp_val = math.nan
    lp_sol = None
    if not relaxation and (opts.compute_lp_bound or (opts.warm_start_from_lp and ws_sel is None)):
        lp_res = _solve_model(model, opts.lp_bound_solver, True, None,
                              0.5 * opts.time_limit_s)
        notes += lp_res[5]
        if lp_res[0] in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE):
            lp_val, lp_sol = lp_res[1], lp_res[2]
        else:
            messages.append(f"LP relaxation status {lp_res[0]}")
    warm = None
    if not relaxation:
        if ws_sel is not None:
            bad = _selection_violation(model, ws_sel)
            if bad:
                messages.append(f"warm start ignored: {bad}")
            else:
                t_act = model.penalty_lp_times(ws_sel) if ws_t is None else ws_t[model.act_idx]
                warm = model.repair(ws_sel, t_act)
        elif opts.warm_start_from_lp and lp_sol is not None:
            sel = model.round_selection(lp_sol["y"])
            warm = model.repair(sel, model.penalty_lp_times(sel))
    # the whole call shares options.time_limit_s; the final solve keeps >= 10 % of it
    remaining = opts.time_limit_s - (time.perf_counter() - t_start)
    status, obj, sol, info, msg, final_notes = _solve_model(model, name, relaxation, warm,
                                                            max(0.1 * opts.time_limit_s, remaining))
    notes = tuple(dict.fromkeys(notes + list(final_notes)))
    if msg:
        messages.append(msg)
    message = "; ".join(messages)
    if sol is None:
        return _empty_result(model, name, status, t_start, message, relaxation, notes)
    yv = np.asarray(sol["y"], float)
    selected = np.flatnonzero(yv > 0.5)
    t_full = np.zeros(model.n)
    if sol["t"] is not None:
        t_act = np.clip(np.asarray(sol["t"], float), 0.0, model.t_max)
        if not relaxation:
            t_act = t_act * (yv[model.act_seg] > 0.5)
        t_full[model.act_idx] = t_act
    if relaxation:
        bound = obj
        v100 = model.v100_from(None) if sol["v"] is None else _v100_fractional(model, sol["v"])
    else:
        bound = info.get("bound", math.inf)
        if math.isfinite(lp_val):
            bound = min(bound, lp_val)
        bound = max(bound, obj)
        v100 = model.v100_from(sol["v"])
    return SelectionResult(
        selected=_ro(selected, np.int64), dwell_times_s=_ro(t_full), status=status,
        objective=float(obj), bound=float(bound), gap=rel_gap(obj, bound), solver=name,
        solve_time_s=time.perf_counter() - t_start, v100_fraction=_ro(v100),
        n_binaries=0 if relaxation else model.n_binaries,
        segment_values=_ro(np.clip(yv, 0.0, 1.0) if relaxation else (yv > 0.5).astype(float)),
        lp_bound=float(lp_val), message=message, warnings=notes)


def _v100_fractional(model, v_values):
    K = len(model.targets)
    out = np.full(K, math.nan)
    cov = np.bincount(model.vk, model.vvol * np.clip(np.asarray(v_values), 0, 1), K)
    has = model.target_volumes > 0
    out[has] = cov[has] / model.target_volumes[has]
    return out


def _selection_violation(model, sel) -> str:
    s = set(sel.tolist())
    if not set(model.fixed.tolist()) <= s:
        return "does not contain all fixed segments"
    if s & set(model.forbidden.tolist()):
        return "contains forbidden segments"
    if len(s) > model.budget:
        return "exceeds the channel budget"
    for a, b in model.conflicts:
        if a in s and b in s:
            return f"contains conflicting pair ({a}, {b})"
    return ""


def _solve_model(model: DoseVolumeModel, name: str, relax: bool, warm,
                 time_limit_s: float | None = None):
    """Build and solve; returns (status, objective, values | None, info, message, warnings)."""
    prob, var = model.build(relax)
    opts = solver_kwargs(name, model.options.time_limit_s if time_limit_s is None
                          else time_limit_s, None if relax else model.options.mip_rel_gap)
    warm_map = None
    if warm is not None and name == "HIGHS" and not relax:
        warm_map = {var[k]: warm[k] for k in ("y", "t", "v", "u", "w")
                    if var[k] is not None and k in warm}
    status, msg, notes = solve(prob, name, opts, warm_map)
    info = {}
    extra = highs_extra(prob)
    has_point = status in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE, Status.TIME_LIMIT) and \
        var["y"].value is not None
    if has_point and not relax and name == "HIGHS" and not has_highs_incumbent(prob):
        has_point = False
    if not has_point:
        if status is Status.TIME_LIMIT and not msg:
            msg = "limit reached without an incumbent"
        return status, math.nan, None, info, msg, notes
    obj = float(prob.value)
    if not relax and extra is not None and name == "HIGHS":
        # cvxpy minimizes -objective; HiGHS's values exclude cvxpy's constant offset
        hobj = float(getattr(extra, "objective_function_value", math.nan))
        hbd = float(getattr(extra, "mip_dual_bound", math.nan))
        if math.isfinite(hobj) and math.isfinite(hbd):
            offset = -obj - hobj
            info["bound"] = -(hbd + offset)
    vals = {k: (None if v is None else np.asarray(v.value, float).ravel()) for k, v in var.items()}
    return status, obj, vals, info, msg, notes


def optimize_dwell_times_dv(targets: Sequence[DoseStructure], oars: Sequence[DoseStructure], *,
                            max_dwell_time_s: float, segments: Sequence | None = None,
                            v150_max_fraction: float | None = None, warm_start_dwell_times_s=None,
                            solver: str = "HIGHS", options: SelectionOptions = SelectionOptions()) -> SelectionResult:
    """Dose-volume dwell times with hard OAR D2cc limits: the model with every segment fixed (y = 1).

    ``segments`` defaults to one segment holding all columns (the channel penalty is then the constant
    ``epsilon_channel x n_segments``); ``warm_start_dwell_times_s`` (n,) is the MIP start (scaled down until the
    D2cc / V150 constraints hold). Returns a :class:`SelectionResult` (``selected`` = all)."""
    t_start = time.perf_counter()
    name = check_solver(solver, mip=True)
    n = common_n_dwells(list(targets) + list(oars))
    seg_list = list(segments) if segments is not None else ([np.arange(n)] if n else [])
    model = DoseVolumeModel(targets, oars, seg_list, max_dwell_time_s=max_dwell_time_s, max_channels=None,
                            entry_capacity=None, conflicts=(), v150_max_fraction=v150_max_fraction,
                            fixed_segments=np.arange(len(seg_list)), forbidden_segments=(), options=options)
    ws_t = ws_sel = None
    if warm_start_dwell_times_s is not None:
        ws_t = np.asarray(warm_start_dwell_times_s, dtype=float)
        if ws_t.shape != (model.n,):
            raise ValueError(f"warm_start_dwell_times_s must have shape ({model.n},), got {ws_t.shape}")
        ws_sel = np.arange(len(seg_list))
    return run_model(model, name, False, ws_sel, ws_t, t_start)
