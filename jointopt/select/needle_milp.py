"""The final needle choice as one integer program over a priced pool (issue 28: the NPIP idea, Siauw et al.).

Column generation adds needles one at a time, each the best at that moment; the last choice need not be the best
set. Once it has stopped, this program chooses the needles again, all at once, from a pool:

1. the pool: the needles column generation placed, and the ``NEEDLE_MILP_POOL`` best of every other candidate
   that fits beside the implant's channels and the tandem, priced by the duals of the LP sequence on the plan
   *without* needles (what each needle adds to the implant alone);
2. the program, on the selection's subsample of the dose points: dwell times ``t`` of the implant's channels,
   the tandem and every pool needle; one binary per pool needle (its dwell times at most ``T_max`` when chosen,
   0 when not); at most ``max_needles`` chosen; two needles closer than ``interstitial.separation_mm`` in tissue,
   or whose leads come closer than ``channel.separation_mm``, never both; the coverage surrogate of the LP
   sequence (maximize the weighted sum of ``min(1, d / p)`` over the target points), every OAR point at most its
   D2cc limit and every target point at most 1.5 p except the points the final LP of column generation released
   (its hottest 2 cm^3 per OAR, its hottest V150 share per target). HiGHS branch and bound, within
   ``NEEDLE_MILP_NODE_LIMIT`` nodes (a work limit, so the same case gives the same choice on any machine; the
   time limit ``NEEDLE_MILP_TIME_LIMIT_S`` is only a safety, and the record says when it was hit); its status,
   objective, bound and gap are recorded;
3. the program's set is kept only if the LP sequence on it (from t = 0, from the program's own dwell times and
   from column generation's plan with zeros at the new needles) beats column generation's set on the subsample, and every chosen needle's guide is planned around the implant's
   channels (a needle whose guide is not found is left out, and the set is then compared again).

The released sets come from the plan before the choice, so the program is a model of the dose-volume problem,
not the problem itself; step 3 keeps it honest.
"""
from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.optimize import Bounds, LinearConstraint, milp

from ..constants import NEEDLE_MILP_NODE_LIMIT, NEEDLE_MILP_POOL, NEEDLE_MILP_TIME_LIMIT_S
from ..dose.optimize.lp_sequence import _hot_release, reduced_costs, solve_dose_volume_lp
from ..geometry import segment_segment_distance


def conflicts(case, pool) -> list[tuple[int, int]]:
    """Pairs of pool columns (indices into ``pool``) that cannot both be placed: tissue parts closer than
    ``interstitial.separation_mm`` or leads closer than ``channel.separation_mm``."""
    n = len(pool)
    if n < 2:
        return []
    i, j = np.triu_indices(n, 1)
    E = np.array([c.pose.exit_mm for c in pool])
    D = np.array([c.pose.direction for c in pool])
    L = np.array([c.pose.length_mm for c in pool])
    lead = np.array([c.lead_mm for c in pool])
    tip, back = E + L[:, None] * D, E - lead[:, None] * D
    tissue = segment_segment_distance(E[i], tip[i], E[j], tip[j])
    leads = segment_segment_distance(back[i], E[i], back[j], E[j])
    bad = (tissue < case.spec.interstitial.separation_mm - 1e-9) | (leads < case.channel.separation_mm - 1e-9)
    return list(zip(i[bad].tolist(), j[bad].tolist()))


def choose_needles(case, prob_base, lp_base, pool, pool_cols, split, *, keep: list[int], budget: int,
                   t_ref: np.ndarray) -> tuple[list[int] | None, dict]:
    """The program of the module docstring. ``prob_base`` / ``lp_base``: the subsample problem of the plan
    without needles and its LP; ``pool`` (Column list) and ``pool_cols`` (their rates per structure); ``keep``:
    the indices (into ``pool``) of column generation's needles, always in the program's pool; ``t_ref``: the
    final plan's dwell times over ``prob_base``'s columns then ``keep``'s (its released sets). Returns
    ``(chosen pool indices or None, record)``."""
    t0 = time.perf_counter()
    record: dict = {"pool_size": 0}
    if budget <= 0 or not pool:
        return None, {**record, "status": "no pool"}
    # 1. the pool: priced by the duals of the plan without needles
    T = prob_base.max_dwell_time_s
    rc = reduced_costs(prob_base, lp_base, *split([np.hstack([pool_cols[i][k] for i in range(len(pool))])
                                                   for k in range(len(pool_cols[0]))]))
    ends = np.cumsum([len(c.positions_mm) for c in pool])
    gain = np.array([T * np.maximum(0.0, -r).sum() for r in np.split(rc, ends[:-1])])
    order = [int(i) for i in np.argsort(-gain, kind="stable") if int(i) not in keep and gain[int(i)] > 0]
    chosen_pool = list(keep) + order[:NEEDLE_MILP_POOL]
    sub = [pool[i] for i in chosen_pool]
    record["pool_size"] = len(sub)
    # 2. the program
    full = with_needles(prob_base, split, pool_cols, chosen_pool)
    tgt, oar = full.target_rates, full.oar_rates
    nb = prob_base.n_dwells
    sizes = [len(c.positions_mm) for c in sub]
    n_t = nb + sum(sizes)
    pos_of = {}
    off = nb
    for q, s in zip(chosen_pool, sizes):
        pos_of[q] = (off, off + s)
        off += s
    # the released sets at the final plan (its times over the base columns and column generation's needles)
    t_full = times_for(nb, {q: len(pool[q].positions_mm) for q in chosen_pool}, t_ref, keep, chosen_pool)
    mg = prob_base.margin
    m_s = sum(len(v) for v in prob_base.target_volumes_cm3)
    K = len(sub)
    nvar = n_t + m_s + K
    rows, lo, hi = [], [], []
    s_off = n_t
    cost = np.zeros(nvar)
    cost[:n_t] = 1e-5 / T  # the LP sequence's small time cost
    for k, (A, vol, p) in enumerate(zip(tgt, prob_base.target_volumes_cm3, prob_base.prescription_gy)):
        m = len(vol)
        w = prob_base.point_weights(k)
        cost[s_off:s_off + m] = -w
        # p (1 + mg) s - A t <= 0
        rows.append(_row_block(-A, n_t, nvar, s_off, m, p * (1 + mg)))
        lo.append(np.full(m, -np.inf))
        hi.append(np.zeros(m))
        if prob_base.v150_max_fraction is not None:
            h = prob_base.v150_factor * p * (1 - mg)
            free = np.zeros(m, bool)
            free[_hot_release(A @ t_full, vol, h, prob_base.v150_max_fraction * vol.sum())] = True
            r = np.flatnonzero(~free & (A.sum(axis=1) * T > h))
            if r.size:
                rows.append(_row_block(A[r], n_t, nvar))
                lo.append(np.full(r.size, -np.inf))
                hi.append(np.full(r.size, h))
        s_off += m
    for B, vol, lim, alw in zip(oar, prob_base.oar_volumes_cm3, prob_base.limit_gy, prob_base.allowance_cm3):
        L = lim * (1 - mg)
        free = np.zeros(len(vol), bool)
        free[_hot_release(B @ t_full, vol, L, alw, strict=True)] = True
        r = np.flatnonzero(~free & (B.sum(axis=1) * T > L))
        if r.size:
            rows.append(_row_block(B[r], n_t, nvar))
            lo.append(np.full(r.size, -np.inf))
            hi.append(np.full(r.size, L))
    # t_j <= T y_j, sum y <= budget, conflicts
    link_r, link_c, link_v = [], [], []
    nrow = 0
    for q, (a, b) in enumerate(pos_of[i] for i in chosen_pool):
        for j in range(a, b):
            link_r += [nrow, nrow]
            link_c += [j, n_t + m_s + q]
            link_v += [1.0, -T]
            nrow += 1
    rows.append(sp.csr_matrix((link_v, (link_r, link_c)), shape=(nrow, nvar)))
    lo.append(np.full(nrow, -np.inf))
    hi.append(np.zeros(nrow))
    ybud = np.zeros((1, nvar))
    ybud[0, n_t + m_s:] = 1.0
    rows.append(sp.csr_matrix(ybud))
    lo.append(np.array([-np.inf]))
    hi.append(np.array([float(budget)]))
    pairs = conflicts(case, sub)
    if pairs:
        pr = np.repeat(np.arange(len(pairs)), 2)
        pc = np.array([[n_t + m_s + a, n_t + m_s + b] for a, b in pairs]).ravel()
        rows.append(sp.csr_matrix((np.ones(len(pc)), (pr, pc)), shape=(len(pairs), nvar)))
        lo.append(np.full(len(pairs), -np.inf))
        hi.append(np.ones(len(pairs)))
    M = sp.vstack(rows, format="csr")
    lb = np.zeros(nvar)
    ub = np.concatenate([np.full(n_t, T), np.ones(m_s), np.ones(K)])
    integrality = np.concatenate([np.zeros(n_t + m_s), np.ones(K)])
    res = milp(cost, constraints=LinearConstraint(M, np.concatenate(lo), np.concatenate(hi)),
               bounds=Bounds(lb, ub), integrality=integrality,
               options={"node_limit": NEEDLE_MILP_NODE_LIMIT, "time_limit": NEEDLE_MILP_TIME_LIMIT_S,
                        "disp": False})
    record.update({"conflicts": len(pairs), "rows": int(M.shape[0]), "time_s": time.perf_counter() - t0,
                   "status": str(res.message).split("\n")[0][:120], "success": bool(res.success)})
    if res.x is None:
        return None, record
    y = res.x[n_t + m_s:] > 0.5
    obj = -float(res.fun) if res.fun is not None else None
    bound = getattr(res, "mip_dual_bound", None)
    record.update({"objective": obj, "bound": None if bound is None else -float(bound),
                   "gap": None if getattr(res, "mip_gap", None) is None else float(res.mip_gap),
                   "chosen": [pool[chosen_pool[q]].label for q in np.flatnonzero(y)],
                   "column_generation": [pool[i].label for i in keep]})
    # most dwell time first (the order of the needle-count rows); the program's times as a start for the trial
    used = [(float(res.x[pos_of[chosen_pool[q]][0]:pos_of[chosen_pool[q]][1]].sum()), q) for q in np.flatnonzero(y)]
    used.sort(key=lambda u: (-u[0], u[1]))
    chosen = [chosen_pool[q] for _, q in used]
    record["program_times_s"] = np.concatenate([res.x[:nb]] + [res.x[pos_of[i][0]:pos_of[i][1]] for i in chosen])
    return chosen, record


def _row_block(A, n_t: int, nvar: int, s_off: int | None = None, m: int | None = None, coef: float = 0.0):
    """Rows ``[A | 0 ... coef I (at s_off) ... 0]`` as a sparse matrix of ``nvar`` columns."""
    A = sp.csr_matrix(np.asarray(A))
    parts = [A]
    if s_off is None:
        parts.append(sp.csr_matrix((A.shape[0], nvar - n_t)))
    else:
        parts += [sp.csr_matrix((m, s_off - n_t)), sp.identity(m, format="csr") * coef,
                  sp.csr_matrix((m, nvar - s_off - m))]
    return sp.hstack(parts, format="csr")


def with_needles(prob_base, split, pool_cols, idx):
    """``prob_base`` with the dwell columns of the pool needles ``idx`` appended, in that order."""
    if not idx:
        return prob_base
    cols = [split(pool_cols[i]) for i in idx]
    return prob_base.with_columns([np.hstack([c[0][k] for c in cols]) for k in range(len(prob_base.target_rates))],
                                  [np.hstack([c[1][k] for c in cols]) for k in range(len(prob_base.oar_rates))])


def trial_objective(prob_base, split, pool_cols, idx, lp_rounds: int, starts=()) -> tuple[float, object]:
    """The LP sequence on the subsample with the needles ``idx`` (pool indices) added to the plan without
    needles, from t = 0 and from each of ``starts`` (dwell times over the base columns then ``idx``'s; an
    infeasible one is ignored by the sequence), the best: ``(objective, problem)``."""
    p = with_needles(prob_base, split, pool_cols, idx)
    if not idx:
        return solve_dose_volume_lp(p, rounds=lp_rounds).objective, p
    return max(solve_dose_volume_lp(p, rounds=lp_rounds, start=s0).objective for s0 in (None, *starts)), p


def times_for(nb: int, sizes: dict, t_from: np.ndarray, order_from: list, order_to: list) -> np.ndarray:
    """Dwell times over the base columns then ``order_to``'s needles, taken from ``t_from`` (base then
    ``order_from``'s); a needle not in ``order_from`` gets zeros. ``sizes``: dwell count per pool index."""
    at, off = {}, nb
    for i in order_from:
        at[i] = off
        off += sizes[i]
    parts = [np.asarray(t_from[:nb], float)]
    for i in order_to:
        parts.append(np.asarray(t_from[at[i]:at[i] + sizes[i]], float) if i in at else np.zeros(sizes[i]))
    return np.concatenate(parts)


__all__ = ["choose_needles", "conflicts", "times_for", "trial_objective", "with_needles"]
