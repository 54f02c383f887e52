"""The IPSA-style penalty LP for the dwell times of a fixed layout (``dose.optimizer: lp``).

Alterovitz et al., Med Phys 33(11), 2006, "Optimization of HDR brachytherapy dose distributions using linear
programming with penalty costs", with an optional Baltas-style dwell-time modulation restriction (DTMR) in its
linear (absolute value) form. Objective (minimized, Gy; a volume-weighted mean dose deviation)::

    sum_targets 1/V_k sum_i vol_i [ w_target_under (p_k - d_i)^+ + w_target_over (d_i - max_factor p_k)^+ ]
  + sum_oars    1/V_k sum_i vol_i   w_oar_over (d_i - limit_k)^+
  + w_modulation mean_{(i,j) in pairs} |t_i - t_j|

with ``d = dose_rate_gy_per_s @ t`` and ``V_k`` the structure volume (so structure size does not dominate). The
LP is always feasible (t = 0).

For dense dose matrices the simplex basis size is the number of rows, so the primal (one row per dose point) is
slow in HiGHS; its LP dual has one row per dwell position and solves 5-10x faster. With ``formulation="auto"``
HIGHS solves the dual and reads the dwell times from its row duals; CLARABEL solves the primal (it was not
faster on the dual). Measured (2 cores, dense matrices, with modulation pairs): 4000 target + 1000 OAR points x
300 dwells: HIGHS 7.5 s, CLARABEL 17 s; 15000 + 5000 points x 500 dwells: HIGHS 80-100 s (cvxpy compile ~10 s
with the SciPy backend, dual simplex 60-80 s). The HiGHS primal is 5x slower at 5000 + 2000 x 300 (54 s vs 10 s).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp

from ...constants import (PENALTY_MAX_TARGET_FACTOR, PENALTY_W_MODULATION, PENALTY_W_OAR_OVER, PENALTY_W_TARGET_OVER,
                          PENALTY_W_TARGET_UNDER)
from ...status import Status
from .adapter import check_solver, read_only, solve, solver_kwargs
from .problem import DoseStructure, common_n_dwells


@dataclass(frozen=True, slots=True)
class LPWeights:
    """Weights of the penalty LP (objective in the module docstring); ``w_modulation`` in Gy/s. The defaults are
    ``case.DoseSpec``'s (jointopt.constants ``PENALTY_*``)."""

    w_target_under: float = PENALTY_W_TARGET_UNDER
    w_target_over: float = PENALTY_W_TARGET_OVER
    w_oar_over: float = PENALTY_W_OAR_OVER
    w_modulation: float = PENALTY_W_MODULATION
    max_factor: float = PENALTY_MAX_TARGET_FACTOR

    @classmethod
    def from_dose_spec(cls, spec) -> "LPWeights":
        """The weights of a case's ``dose`` block."""
        return cls(spec.w_target_under, spec.w_target_over, spec.w_oar_over, spec.w_modulation,
                   spec.max_target_factor)


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: identity equality
class DwellTimeResult:
    """Result of :func:`optimize_dwell_times`.

    dwell_times_s : (n,) float, read-only, clipped to [0, max_dwell_time_s], or None without a point (infeasible,
        solver error, limit without a point); ``objective``: the penalty recomputed in float64 from it (nan
        without); ``solve_time_s``: the whole call (build + compile + solve); ``warnings``: the solver's.
    """

    dwell_times_s: np.ndarray | None
    status: Status
    objective: float
    solver: str
    solve_time_s: float
    message: str = ""
    warnings: tuple[str, ...] = ()


def _pairs(pairs, n: int) -> np.ndarray:
    arr = np.zeros((0, 2), np.int64) if pairs is None or np.size(pairs) == 0 else np.asarray(pairs)
    if arr.ndim != 2 or arr.shape[1] != 2 or (arr.size and (arr.min() < 0 or arr.max() >= n)):
        raise ValueError(f"modulation_pairs must be (P, 2) dwell indices in [0, {n}), got shape {arr.shape}")
    return arr.astype(np.int64)


def lp_penalty_objective(structures: Sequence[DoseStructure], dwell_times_s, *, modulation_pairs=None,
                         weights: LPWeights = LPWeights()) -> float:
    """The penalty objective at ``dwell_times_s`` (s); empty structures add 0."""
    items = list(structures)
    t = np.asarray(dwell_times_s, dtype=float)
    n = common_n_dwells(items, t.shape[0] if t.ndim == 1 else -1)
    pairs = _pairs(modulation_pairs, n)
    total = 0.0
    for s in items:
        if s.n_points == 0:
            continue
        d = s.dose_rate_gy_per_s @ t
        vol = s.point_volumes_cm3 / s.volume_cm3
        if s.kind == "target":
            p = s.prescription_gy
            total += weights.w_target_under * float(vol @ np.maximum(0.0, p - d))
            over = np.maximum(0.0, d - weights.max_factor * p)
            total += weights.w_target_over * float(vol @ over)
        else:
            total += weights.w_oar_over * float(vol @ np.maximum(0.0, d - s.limit_gy))
    if pairs.shape[0] and weights.w_modulation > 0:
        total += weights.w_modulation * float(np.mean(np.abs(t[pairs[:, 0]] - t[pairs[:, 1]])))
    return total


def optimize_dwell_times(structures: Sequence[DoseStructure], *, modulation_pairs=None,
                         max_dwell_time_s: float | None = None, weights: LPWeights = LPWeights(),
                         solver: str = "HIGHS", formulation: str = "auto", time_limit_s: float | None = None,
                         n_dwells: int | None = None) -> DwellTimeResult:
    """Dwell times (s) of a fixed layout by the penalty LP.

    structures : targets (``prescription_gy``) and OARs (``limit_gy``), all with the same n dwell columns; empty
        ones are skipped. modulation_pairs : (P, 2) int, neighbouring dwells of a channel. max_dwell_time_s :
        upper bound per dwell (None: none). formulation : "primal", "dual" or "auto" (see the module docstring).
    time_limit_s : solver limit (None: none); at a limit the (clipped) point the solver returns is reported with
        ``TIME_LIMIT``. n_dwells : only needed when ``structures`` is empty.

    Documented degenerate cases (no solver call): n = 0 dwells -> OPTIMAL with an empty array; all-zero dose
    columns in no modulation pair get t = 0; nothing penalized depends on any dwell -> t = 0, OPTIMAL.
    """
    import cvxpy as cp
    t_start = time.perf_counter()
    name = check_solver(solver, mip=False)
    if formulation not in ("auto", "primal", "dual"):
        raise ValueError(f"formulation must be 'auto', 'primal' or 'dual', got {formulation!r}")
    items = list(structures)
    n = common_n_dwells(items, n_dwells)
    if n is None:
        raise ValueError("structures is empty: pass n_dwells to give the number of dwells")
    t_max = None if max_dwell_time_s is None else float(max_dwell_time_s)
    time_limit_s = None if time_limit_s is None else float(time_limit_s)
    pairs = _pairs(modulation_pairs, n)
    if weights.w_modulation == 0:
        pairs = pairs[:0]
    form = formulation if formulation != "auto" else ("dual" if name == "HIGHS" else "primal")

    notes: tuple[str, ...] = ()

    def done(t, status, msg=""):
        if t is None:
            obj = math.nan
        else:
            obj = lp_penalty_objective(items, t, modulation_pairs=pairs, weights=weights)
            t = read_only(t, np.float64)
        return DwellTimeResult(t, status, float(obj), name, time.perf_counter() - t_start, msg, notes)

    if n == 0:
        return done(np.zeros(0), Status.OPTIMAL, "n_dwells == 0: trivial solution (no variables)")

    # penalized rows: (structure, sign, rhs, cost) blocks; see module docstring.
    #   target under:  A t + s >= p          (sign +1, h = +p,   cost w_u vol/V)
    #   target over:  -A t + s >= -f p       (sign -1, h = -f p, cost w_o vol/V)
    #   oar over:     -A t + s >= -limit     (sign -1, h = -lim, cost w_a vol/V)
    blocks = []
    for s in items:
        if s.n_points == 0:
            continue
        keep = s.point_volumes_cm3 > 0
        if not keep.any():
            continue
        A = s.dose_rate_gy_per_s if keep.all() else s.dose_rate_gy_per_s[keep]
        vol = s.point_volumes_cm3[keep] / s.volume_cm3
        if s.kind == "target":
            if weights.w_target_under > 0:
                blocks.append((A, +1.0, s.prescription_gy, weights.w_target_under * vol))
            if weights.w_target_over > 0:
                blocks.append((A, -1.0, -weights.max_factor * s.prescription_gy,
                               weights.w_target_over * vol))
        elif weights.w_oar_over > 0:
            blocks.append((A, -1.0, -s.limit_gy, weights.w_oar_over * vol))

    colmax = np.zeros(n)
    for A, _, _, _ in blocks:
        colmax = np.maximum(colmax, A.max(axis=0))
    active = colmax > 0
    if pairs.shape[0]:
        active[pairs.ravel()] = True
    if not blocks or not active.any():
        return done(np.zeros(n), Status.OPTIMAL,
                    "no penalized point depends on any dwell: all dwell times 0")
    act_idx = np.flatnonzero(active)
    n_act = act_idx.size
    full_to_act = np.full(n, -1, dtype=np.int64)
    full_to_act[act_idx] = np.arange(n_act)
    all_active = n_act == n
    if not all_active:  # slice each distinct matrix once (targets share A for both sides)
        sliced: dict = {}
        blocks = [(sliced.setdefault(id(A), A[:, act_idx]), sg, h, c) for A, sg, h, c in blocks]
    P = pairs.shape[0]
    if P:
        pa = full_to_act[pairs]
        E = sp.csr_matrix((np.r_[np.ones(P), -np.ones(P)],
                           (np.r_[np.arange(P), np.arange(P)], np.r_[pa[:, 0], pa[:, 1]])),
                          shape=(P, n_act))
        w_pair = weights.w_modulation / P

    opts = solver_kwargs(name, time_limit_s)
    if form == "dual":
        # max h'L - T 1'nu  s.t.  G L - E' mu_p + E' mu_m - nu <= 0   (dual of t >= 0 -> t)
        #     0 <= L <= c, mu_p + mu_m <= w_pair, mu, nu >= 0
        Gt = np.vstack([sg * A for A, sg, _, _ in blocks])  # (rows, n_act)
        h = np.concatenate([np.full(A.shape[0], hh) for A, _, hh, _ in blocks])
        c = np.concatenate([cc for _, _, _, cc in blocks])
        L = cp.Variable(h.size, bounds=[np.zeros(h.size), c], name="lam")
        lhs = Gt.T @ L
        obj = h @ L
        cons = []
        if P:
            mu_p = cp.Variable(P, nonneg=True, name="mu_p")
            mu_m = cp.Variable(P, nonneg=True, name="mu_m")
            lhs = lhs - E.T @ mu_p + E.T @ mu_m
            cons.append(mu_p + mu_m <= w_pair)
        if t_max is not None:
            nu = cp.Variable(n_act, nonneg=True, name="nu")
            lhs = lhs - nu
            obj = obj - t_max * cp.sum(nu)
        tcon = lhs <= 0
        prob = cp.Problem(cp.Maximize(obj), [tcon] + cons)
        del Gt
        status, msg, notes = solve(prob, name, opts)
        t_act = tcon.dual_value
    else:
        t = cp.Variable(n_act, nonneg=True, name="t")
        # one dose variable per distinct (structure) row block: reuse rows when a
        # target has both sides (same matrix object) to keep one copy of A
        uniq, row_of_block, off = {}, [], 0
        mats = []
        for A, _, _, _ in blocks:
            key = id(A)
            if key not in uniq:
                uniq[key] = off
                mats.append(A)
                off += A.shape[0]
            row_of_block.append(uniq[key])
        Aall = mats[0] if len(mats) == 1 else np.vstack(mats)
        d = cp.Variable(Aall.shape[0], name="dose")
        cons = [Aall @ t == d]
        obj = 0
        for (A, sg, hh, cc), r0 in zip(blocks, row_of_block):
            m = A.shape[0]
            s_ = cp.Variable(m, nonneg=True)
            cons.append(sg * d[r0:r0 + m] + s_ >= hh)
            obj = obj + cc @ s_
        if P:
            z = cp.Variable(P, nonneg=True, name="z")
            cons += [z >= E @ t, z >= -(E @ t)]
            obj = obj + w_pair * cp.sum(z)
        if t_max is not None:
            cons.append(t <= t_max)
        prob = cp.Problem(cp.Minimize(obj), cons)
        del Aall
        status, msg, notes = solve(prob, name, opts)
        t_act = t.value

    if status in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE, Status.TIME_LIMIT) and t_act is not None:
        t_full = np.zeros(n)
        t_full[act_idx] = np.clip(np.asarray(t_act, dtype=float).ravel(), 0.0,
                                  math.inf if t_max is None else t_max)
        if not np.isfinite(t_full).all():
            return done(None, Status.SOLVER_ERROR, "solver returned non-finite dwell times")
        return done(t_full, status, msg)
    if status is Status.TIME_LIMIT and not msg:
        msg = "limit reached without a solution point"
    return done(None, status, msg)


