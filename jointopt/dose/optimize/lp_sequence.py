"""A sequence of LPs for the IPIP dose-volume model, and LP pricing of new dwell columns.

The dose-volume model (:func:`jointopt.dose.optimize.dose_volume.optimize_dwell_times_dv`) maximizes V100 subject to
hard D2cc limits and an optional V150 cap. Its indicator MILP is hard for HiGHS once the V150 cap binds (measured
on gyn1, 9 channels, 3000 points per structure: 64 % gap after 60 s, top-tumour V100 56 % with the cap at
60 % not even reached). This module finds a good feasible point with a few LPs instead, which the MILP then
takes as its start (so the MILP can only improve on it):

1. a soft LP (underdose, hot-spot excess and OAR excess penalized) says which points are likely to be hot;
2. each OAR's hottest points up to its allowance (2 cm^3 for D2cc) and each target's hottest points up to the
   V150 cap are released; every other OAR point must stay <= its limit and every other target point <=
   1.5 x prescription (hard);
3. the hard LP maximizes the coverage surrogate sum(min(1, d_j / p_j)); covered points then become hard
   (d_j >= p_j) and the released sets are rebuilt around the new hot points, and the LP is solved again, for
   a few rounds. Every round's point is feasible for the true constraints, and the best true V100 is kept.
   Each later round also keeps every target's D90 (the points at or above it stay at or above it): without
   that, a round that covers a few more points of one target could spend an OAR's budget by cooling another
   target (measured on an 11-channel gyn1 layout: side-tumour D90 8.13 Gy without the D90 rows, 8.67 Gy
   with them; top-tumour V100 92.86 / 92.84 %).
4. The polish (``polish > 0``) then counts dose up to (1 + polish) p, keeping the covered points and the D90s.

``start`` begins the sequence from a given feasible plan (e.g. a plan on fewer dwell positions, zeros at the
new ones) instead of the soft LP, and the result never has a lower V100 or D90 on any target than the start.

The final LP's duals price a column that is not in the model (a dwell position of a candidate channel): its
reduced cost says how much the surrogate would gain per second of dwell time there. The joint planner uses it
to pick which channel to add next (column generation over channels).

All dose rates are Gy/s at the dose points; the points carry volumes (cm^3), as in
:mod:`jointopt.dose.optimize.problem`. Statuses: FEASIBLE / INFEASIBLE (of the returned point, by :func:`evaluate`), or
the ``status.LINPROG`` status of a first hard LP that failed (``failed``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from ...constants import (DOSE_VOLUME_EPSILON_TIME, DOSE_VOLUME_TARGET_WEIGHTING, DOSE_VOLUME_THRESHOLD_MARGIN,
                          LP_SEQUENCE_ROUNDS, LP_SEQUENCE_SOFT_W_HOT, LP_SEQUENCE_SOFT_W_OAR, LP_SEQUENCE_SOFT_W_UNDER,
                          V150_FACTOR)
from ...geometry import frozen
from ...status import LINPROG, Status, from_backend
from ..dvh import dose_at_volume
from .problem import largest_feasible_scale


@dataclass(frozen=True, slots=True, eq=False)
class DVProblem:
    """Dense data of one dose-volume problem (targets then OARs, stacked)."""

    target_rates: tuple[np.ndarray, ...]  # (m_k, n) Gy/s per target
    target_volumes_cm3: tuple[np.ndarray, ...]
    prescription_gy: tuple[float, ...]
    oar_rates: tuple[np.ndarray, ...]
    oar_volumes_cm3: tuple[np.ndarray, ...]
    limit_gy: tuple[float, ...]
    allowance_cm3: tuple[float, ...]
    max_dwell_time_s: float
    v150_max_fraction: float | None = None
    v150_factor: float = V150_FACTOR
    margin: float = DOSE_VOLUME_THRESHOLD_MARGIN  # relative margin on every threshold, as the MILP's threshold_margin
    #: how the LP surrogate weighs target points: "volume" (pooled V100) or "mean" (each target's V100 counts
    #: equally, so a small target is not traded for a large one); the MILP uses the same default
    weighting: str = DOSE_VOLUME_TARGET_WEIGHTING

    def point_weights(self, k: int) -> np.ndarray:
        vol = self.target_volumes_cm3[k]
        if self.weighting == "mean":
            return vol / max(float(vol.sum()), 1e-300) / len(self.target_volumes_cm3)
        return vol / sum(float(v.sum()) for v in self.target_volumes_cm3)

    @property
    def n_dwells(self) -> int:
        for a in self.target_rates + self.oar_rates:
            return int(a.shape[1])
        return 0

    @classmethod
    def from_structures(cls, targets, oars, *, max_dwell_time_s, v150_max_fraction=None, v150_factor=V150_FACTOR,
                        margin=DOSE_VOLUME_THRESHOLD_MARGIN) -> "DVProblem":
        """From :class:`jointopt.dose.optimize.problem.DoseStructure` lists."""
        return cls(tuple(np.asarray(s.dose_rate_gy_per_s, float) for s in targets),
                   tuple(np.asarray(s.point_volumes_cm3, float) for s in targets),
                   tuple(float(s.prescription_gy) for s in targets),
                   tuple(np.asarray(s.dose_rate_gy_per_s, float) for s in oars),
                   tuple(np.asarray(s.point_volumes_cm3, float) for s in oars),
                   tuple(float(s.limit_gy) for s in oars), tuple(float(s.allowance_cm3) for s in oars),
                   float(max_dwell_time_s), v150_max_fraction, float(v150_factor), float(margin))

    def with_columns(self, target_rates, oar_rates) -> "DVProblem":
        """The same problem with extra dwell columns appended (rates at the same points)."""
        return DVProblem(tuple(np.hstack([a, b]) for a, b in zip(self.target_rates, target_rates)),
                         self.target_volumes_cm3, self.prescription_gy,
                         tuple(np.hstack([a, b]) for a, b in zip(self.oar_rates, oar_rates)),
                         self.oar_volumes_cm3, self.limit_gy, self.allowance_cm3, self.max_dwell_time_s,
                         self.v150_max_fraction, self.v150_factor, self.margin, self.weighting)


@dataclass(frozen=True, slots=True, eq=False)
class DVLPResult:
    dwell_times_s: np.ndarray
    objective: float  # V100 fraction over the targets (mean or pooled, per the problem's ``weighting``)
    v100_fraction: np.ndarray  # per target
    feasible: bool  # D2cc and V150 hold exactly at the returned times
    rounds: int
    #: duals of the last hard LP (<= 0, scipy's sign), per stacked row group, for pricing
    duals: dict
    status: Status  # FEASIBLE / INFEASIBLE (the returned point), or the failed first LP's status
    failed: bool = False  # the first hard LP failed: the dwell times are the start (or zeros), not a solution
    message: str = ""


def _hot_release(dose, vol, threshold, cap_cm3, *, strict: bool = False):
    """Indices of the hottest points whose total volume fits in ``cap_cm3`` (released from the hard cap).
    ``strict``: strictly less than ``cap_cm3`` -- for D2cc, because the dose-volume histogram's D2cc is the
    dose of the point where the hottest volume reaches 2 cm^3, so 2 cm^3 above the limit already breaks it."""
    order = np.argsort(-dose, kind="stable")
    cum = np.cumsum(vol[order])
    keep = cum < cap_cm3 * (1 - 1e-9) if strict else cum <= cap_cm3 * (1 + 1e-12)
    return order[keep]


def evaluate(problem: DVProblem, t: np.ndarray) -> tuple[float, np.ndarray, bool]:
    """True objective (mean or pooled V100 fraction, per ``weighting``), V100 per target and feasibility of
    ``t``, with the dose-volume histogram's own thresholds (:mod:`jointopt.dose.dvh`: covered ``d >= p``, hot
    ``d >= 1.5 p``, an OAR point over its limit ``d > limit``). The LPs apply ``margin`` inwards, so a row that
    binds in an LP sits on the safe side of these thresholds despite round-off."""
    cov = []
    vtot = 0.0
    vcov = 0.0
    ok = True
    for A, vol, p in zip(problem.target_rates, problem.target_volumes_cm3, problem.prescription_gy):
        d = A @ t
        c = float(vol[d >= p].sum())
        cov.append(c / max(vol.sum(), 1e-300))
        vtot += float(vol.sum())
        vcov += c
        if problem.v150_max_fraction is not None:
            hot = float(vol[d >= problem.v150_factor * p].sum())
            ok &= hot <= problem.v150_max_fraction * vol.sum() * (1 + 1e-9)
    for B, vol, lim, alw in zip(problem.oar_rates, problem.oar_volumes_cm3, problem.limit_gy, problem.allowance_cm3):
        over = float(vol[B @ t > lim].sum())
        ok &= over == 0.0 or over < alw * (1 - 1e-9)  # strict: see _hot_release
    ok &= bool(np.all(t >= -1e-9) and np.all(t <= problem.max_dwell_time_s * (1 + 1e-9)))
    obj = float(np.mean(cov)) if problem.weighting == "mean" and cov else vcov / max(vtot, 1e-300)
    return obj, np.array(cov), bool(ok)


def d90_gy(problem: DVProblem, t: np.ndarray) -> np.ndarray:
    """Each target's D90 (Gy) at ``t``, with the dose-volume histogram's convention."""
    return np.array([_d90(A @ t, vol) for A, vol in zip(problem.target_rates, problem.target_volumes_cm3)])


def _d90(dose_gy: np.ndarray, vol: np.ndarray) -> float:
    return dose_at_volume(dose_gy, vol, percent=90.0) if len(vol) else np.inf


def solve_dose_volume_lp(problem: DVProblem, *, rounds: int = LP_SEQUENCE_ROUNDS,
                         epsilon_time: float = DOSE_VOLUME_EPSILON_TIME, polish: float = 0.0,
                         start: np.ndarray | None = None,
                         soft_weights: tuple[float, float, float] = (LP_SEQUENCE_SOFT_W_UNDER, LP_SEQUENCE_SOFT_W_HOT,
                                                                     LP_SEQUENCE_SOFT_W_OAR)) -> DVLPResult:
    """Feasible dwell times for the dose-volume model by the LP sequence described in the module docstring.

    Once a round has a feasible point, every later LP keeps that point's covered target points covered and each
    target's D90 at least as high (the points at or above it stay at or above it), so no round lowers any
    target's V100 or D90 while the objective climbs. ``start`` (dwell times, e.g. a plan on a subset of these
    dwell positions with zeros elsewhere) makes the sequence begin from that plan instead of the soft LP when it
    is feasible: the result then never has a lower V100 or D90 on any target than ``start``. ``soft_weights``:
    (underdose, hot, OAR) weights of the soft start LP. ``polish`` 0 = off (the dose stage passes
    ``dose.lp_polish``)."""
    n = problem.n_dwells
    T = problem.max_dwell_time_s
    if n == 0:
        return DVLPResult(frozen(np.zeros(0)), 0.0, np.zeros(len(problem.target_rates)), True, 0, {}, Status.FEASIBLE)
    best_t = np.zeros(n)
    best = evaluate(problem, best_t)
    from_start = False
    if start is not None:
        s0 = np.clip(np.asarray(start, float).reshape(n), 0.0, T)
        v0 = evaluate(problem, s0)
        if v0[2]:
            best_t, best, from_start = s0, v0, True
    t_ref = best_t if from_start else _soft_lp(problem, epsilon_time, soft_weights)
    t_ref = t_ref if t_ref is not None else np.zeros(n)
    duals: dict = {}
    failure: Status | None = None
    floors = _floors(problem, best_t) if from_start else None
    hard_cover = _covered(problem, best_t) if from_start else [np.zeros(len(v), bool) for v in problem.target_volumes_cm3]
    done = 0
    for r in range(rounds):
        out = _hard_lp(problem, t_ref, hard_cover, epsilon_time, floors=floors)
        done = r + 1
        if isinstance(out, Status):
            failure = out if r == 0 and not from_start else failure
            break
        t, duals_r = out
        t = np.clip(t, 0.0, T)
        val = evaluate(problem, t)
        if not val[2]:  # numerical slack broke a threshold: scale back until it holds
            t = largest_feasible_scale(lambda a: evaluate(problem, a * t)[2], iterations=50) * t
            val = evaluate(problem, t)
        improved = val[2] and val[0] > best[0] + 1e-9 and _keeps(problem, t, val, best, floors)
        if improved or not duals:
            duals = duals_r
        if improved:
            best_t, best = t, val
        elif r > 0 or from_start:
            break
        t_ref = best_t
        if best[2] and (best[0] > 0 or from_start):
            hard_cover, floors = _covered(problem, best_t), _floors(problem, best_t)
    if polish > 0 and best[0] > 0:
        out = _hard_lp(problem, best_t, hard_cover, epsilon_time, escalate=polish, floors=floors)
        if not isinstance(out, Status):
            t = np.clip(out[0], 0.0, T)
            val = evaluate(problem, t)
            if val[2] and val[0] >= best[0] - 1e-12 and _keeps(problem, t, val, best, floors):
                best_t, best = t, val
    if failure is not None:
        return DVLPResult(frozen(best_t), float(best[0]), frozen(best[1]), bool(best[2]), done, duals, failure, True,
                          f"the first hard LP failed ({failure.value}): no dose-volume solution")
    return DVLPResult(frozen(best_t), float(best[0]), frozen(best[1]), bool(best[2]), done, duals,
                      Status.FEASIBLE if best[2] else Status.INFEASIBLE)


def _covered(problem: DVProblem, t: np.ndarray) -> list[np.ndarray]:
    """Target points covered at ``t`` as :func:`evaluate` counts them (d >= p); they stay covered in the next LP
    (which asks for the margin on top: a point the LP left a round-off below ``p (1 + margin)`` is kept too,
    otherwise the polish could lose it and be rejected for it)."""
    return [(A @ t) >= p for A, p in zip(problem.target_rates, problem.prescription_gy)]


def _floors(problem: DVProblem, t: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """Per target: the points at or above its D90 at ``t`` and that D90 (they stay at or above it)."""
    out = []
    for A, vol in zip(problem.target_rates, problem.target_volumes_cm3):
        d = A @ t
        f = _d90(d, vol)
        out.append((d >= f, float(f)))
    return out


def _keeps(problem: DVProblem, t, val, best, floors) -> bool:
    """``t`` (evaluated as ``val``) loses no target's V100 against ``best`` and, under floors, no D90."""
    if floors is None:
        return True
    if np.any(val[1] < best[1] - 1e-12):
        return False
    return bool(np.all(d90_gy(problem, t) >= np.array([f for _, f in floors]) * (1 - 1e-6)))  # LP tolerance


def _soft_lp(problem: DVProblem, epsilon_time: float, weights: tuple[float, float, float]):
    """Penalties: underdose (volume-weighted, per target volume), 1.5 p excess, OAR excess; ``weights`` (under,
    hot, OAR), each per Gy relative to its threshold."""
    n = problem.n_dwells
    T = problem.max_dwell_time_s
    vt = sum(float(v.sum()) for v in problem.target_volumes_cm3)
    rhs, cost = [], []
    nv = 0
    specs = []
    for k, (A, vol, p) in enumerate(zip(problem.target_rates, problem.target_volumes_cm3, problem.prescription_gy)):
        specs.append(("under", A, problem.point_weights(k), p))
        if problem.v150_max_fraction is not None:
            specs.append(("hot", A, vol / vt, problem.v150_factor * p))
    for B, vol, lim in zip(problem.oar_rates, problem.oar_volumes_cm3, problem.limit_gy):
        specs.append(("oar", B, vol / vt, lim))
    rows = []
    for kind, A, vol, thr in specs:
        m = A.shape[0]
        # under: thr - A t <= e ; hot / oar: A t - thr <= e
        sign = -1.0 if kind == "under" else 1.0
        w = dict(zip(("under", "hot", "oar"), weights))[kind] * vol / thr
        rows.append((sign * A, nv, m, -sign * thr))
        cost.append(w)
        nv += m
    Aub = []
    for Ablk, off, m, b in rows:
        E = sp.csr_matrix((-np.ones(m), (np.arange(m), off + np.arange(m))), shape=(m, nv))
        Aub.append(sp.hstack([sp.csr_matrix(Ablk), E]))
        rhs.append(np.full(m, b))
    c = np.concatenate([np.full(n, epsilon_time / T)] + cost)
    res = linprog(c, A_ub=sp.vstack(Aub).tocsr(), b_ub=np.concatenate(rhs),
                  bounds=[(0, T)] * n + [(0, None)] * nv, method="highs")
    return res.x[:n] if res.status == 0 else None


def _hard_lp(problem: DVProblem, t_ref: np.ndarray, hard_cover, epsilon_time: float, escalate: float = 0.0,
             floors=None):
    """The hard LP around the released sets of ``t_ref``. Returns ``(t, duals)``, or the failed LP's
    :class:`Status` (``status.LINPROG``; SOLVER_ERROR if linprog reports success without a point). ``escalate > 0``
    counts every target point's dose up to ``(1 + escalate) p`` (the polish: covered points stay covered and
    their dose rises, which lifts D90)."""
    n = problem.n_dwells
    T = problem.max_dwell_time_s
    mg = problem.margin
    # surrogate variables s_j (one per target point in the objective), after the n dwell times
    soft_sets = [np.flatnonzero((~hard | (escalate > 0)) & (vol > 0))
                 for hard, vol in zip(hard_cover, problem.target_volumes_cm3)]
    n_s = int(sum(x.size for x in soft_sets))
    width = n + n_s

    def rows_of(M):  # rows acting on t only
        return sp.hstack([sp.csr_matrix(M), sp.csr_matrix((M.shape[0], n_s))])

    A_rows, b_rows, groups = [], [], []
    for k, (A, p) in enumerate(zip(problem.target_rates, problem.prescription_gy)):
        hard = hard_cover[k].copy()
        floor = None
        if floors is not None:  # D90 floor: the points at or above it stay at or above it (-A t <= -f)
            sel, f = floors[k]
            floor = (sel & ~hard) if f <= p * (1 + mg) else sel
            hard &= ~floor  # where the floor is above p it supersedes the cover row
        if hard.any():  # covered stays covered: -A t <= -p
            A_rows.append(rows_of(-A[hard]))
            b_rows.append(np.full(int(hard.sum()), -p * (1 + mg)))
            groups.append(("keep", k, np.flatnonzero(hard)))
        if floor is not None and floor.any():
            A_rows.append(rows_of(-A[floor]))
            b_rows.append(np.full(int(floor.sum()), -f * (1 - 1e-9)))
            groups.append(("keep", k, np.flatnonzero(floor)))
    c = np.zeros(width)
    c[:n] = epsilon_time / T
    off = n
    for k, soft in enumerate(soft_sets):
        A = problem.target_rates[k]
        pk = problem.prescription_gy[k] * (1 + mg)
        m = soft.size
        if m == 0:
            continue
        # p s_j - A_j t <= 0
        S = sp.csr_matrix((np.full(m, pk), (np.arange(m), off + np.arange(m))), shape=(m, width))
        A_rows.append(rows_of(-A[soft]) + S)
        b_rows.append(np.zeros(m))
        groups.append(("cover", k, soft))
        c[off:off + m] = -problem.point_weights(k)[soft]
        off += m
    if problem.v150_max_fraction is not None:
        for k, (A, vol, p) in enumerate(zip(problem.target_rates, problem.target_volumes_cm3, problem.prescription_gy)):
            h = problem.v150_factor * p * (1 - mg)
            free = np.zeros(len(vol), bool)
            free[_hot_release(A @ t_ref, vol, h, problem.v150_max_fraction * vol.sum())] = True
            rows = np.flatnonzero(~free & (A.sum(axis=1) * T > h))
            if rows.size:
                A_rows.append(rows_of(A[rows]))
                b_rows.append(np.full(rows.size, h))
                groups.append(("hot", k, rows))
    for k, (B, vol, lim, alw) in enumerate(zip(problem.oar_rates, problem.oar_volumes_cm3, problem.limit_gy,
                                               problem.allowance_cm3)):
        L = lim * (1 - mg)
        free = np.zeros(len(vol), bool)
        free[_hot_release(B @ t_ref, vol, L, alw, strict=True)] = True
        rows = np.flatnonzero(~free & (B.sum(axis=1) * T > L))
        if rows.size:
            A_rows.append(rows_of(B[rows]))
            b_rows.append(np.full(rows.size, L))
            groups.append(("oar", k, rows))
    if not A_rows:
        return np.full(n, T), {}
    Aub = sp.vstack(A_rows).tocsr()
    bub = np.concatenate(b_rows)
    res = linprog(c, A_ub=Aub, b_ub=bub, bounds=[(0, T)] * n + [(0, 1 + escalate)] * n_s, method="highs")
    if res.status != 0 or res.x is None:
        # the "keep" rows may have become infeasible through the released sets: drop them once
        if any(g[0] == "keep" for g in groups) and escalate == 0:
            return _hard_lp(problem, t_ref, [np.zeros_like(h) for h in hard_cover], epsilon_time)
        return from_backend(LINPROG, res.status) if res.status != 0 else Status.SOLVER_ERROR
    y = np.asarray(res.ineqlin.marginals)
    duals, pos = {}, 0
    for kind, k, idx in groups:
        duals.setdefault(kind, []).append((k, idx, y[pos:pos + idx.size]))
        pos += idx.size
    return res.x[:n], duals


def reduced_costs(problem: DVProblem, result: DVLPResult, target_rates, oar_rates,
                  epsilon_time: float = 1e-5) -> np.ndarray:
    """Reduced cost (objective units per second) of new columns with the given dose rates at the problem's
    points (``target_rates[k]``: (m_k, n_new), ``oar_rates[k]``: (m_o, n_new)). Negative = the surrogate
    coverage grows when the column gets dwell time; ``-T * min(0, rc)`` is the first-order gain."""
    n_new = next((a.shape[1] for a in (*target_rates, *oar_rates)), 0)
    rc = np.full(n_new, epsilon_time / problem.max_dwell_time_s)
    for kind, items in result.duals.items():
        for k, idx, y in items:
            if kind in ("keep", "cover"):
                a = -np.asarray(target_rates[k])[idx]  # rows are -A t (+ p s) <= b
            elif kind == "hot":
                a = np.asarray(target_rates[k])[idx]
            else:
                a = np.asarray(oar_rates[k])[idx]
            rc -= y @ a
    return rc
