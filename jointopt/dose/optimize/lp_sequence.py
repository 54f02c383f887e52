"""A sequence of LPs for the IPIP dose-volume model, and LP pricing of new dwell columns.

The dose-volume model (:func:`jointopt.dose.optimize.dose_volume.optimize_dwell_times_dv`) maximizes V100 subject to
hard D2cc limits and an optional V150 cap. Its indicator MILP is hard for HiGHS once the V150 cap binds (measured
on gyn1, 9 channels, 3000 points per structure: 64 % gap after 60 s, top-tumour V100 56 % with the cap at
60 % not even reached). This module finds a good feasible point with a few LPs instead, which the MILP then
takes as its start (so the MILP can only improve on it):

1. a cold start is t = 0. (A "soft LP" with underdose, hot-spot and OAR-excess penalties was meant to give the
   start; its right-hand sides had the wrong sign, so its optimum was t = 0 and every plan started there. Measured
   on gyn1 with the RRT layout: the corrected soft LP as the start gave a V100 objective of 0.9564, releasing
   nothing in the first LP 0.9573, t = 0 0.9584; so the start is t = 0, now explicitly and without the LP.) At
   t = 0 every dose is zero, so the first LP's released sets (step 2) are the first points in index order, which
   the next rounds rebuild around the real hot points;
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
new ones) instead of t = 0, and the result never has a lower V100 or D90 on any target than the start.

The final LP's duals price a column that is not in the model (a dwell position of a candidate channel): its
reduced cost says how much the surrogate would gain per second of dwell time there. The joint planner uses it
to pick which channel to add next (column generation over channels).

All dose rates are Gy/s at the dose points; the points carry volumes (cm^3), as in
:mod:`jointopt.dose.optimize.problem`. Statuses: FEASIBLE / INFEASIBLE (of the returned point, by :func:`evaluate`), or
the status of a first hard LP that failed (``failed``).

Every LP is solved by row generation on one persistent HiGHS model (:mod:`.lazy_lp`): exactly the LP on every
dose point, with a few hundred of its tens of thousands of rows in the model (measured on gyn1, RRT layout: the
same plan, bit for bit, in 1.0 s instead of 17 s).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ...constants import (DOSE_VOLUME_EPSILON_TIME, DOSE_VOLUME_TARGET_WEIGHTING, DOSE_VOLUME_THRESHOLD_MARGIN,
                          LP_SEQUENCE_ROUNDS, V150_FACTOR)
from ...geometry import frozen
from ...status import Status
from ..dvh import dose_at_volume
from .lazy_lp import RowGroup, solve_lazy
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
    #: robust (``robust:``): per scenario, per OAR, the (m_o, n) dose rates of the displaced dwells at the OAR's
    #: points; empty = the nominal model, bit for bit. ``robust_mode`` "all": every D2cc limit in every scenario;
    #: "cvar": the CVaR over the scenarios (the mean of the worst ``1 - robust_confidence`` share) of each OAR's
    #: D2cc within its limit. The nominal geometry keeps every limit in both modes.
    scenario_oar_rates: tuple = ()
    robust_mode: str = "all"
    robust_confidence: float = 0.9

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

    def with_columns(self, target_rates, oar_rates, scenario_oar_rates=None) -> "DVProblem":
        """The same problem with extra dwell columns appended (rates at the same points; a robust problem also
        takes their scenario OAR rates, per scenario per OAR)."""
        return DVProblem(tuple(np.hstack([a, b]) for a, b in zip(self.target_rates, target_rates)),
                         self.target_volumes_cm3, self.prescription_gy,
                         tuple(np.hstack([a, b]) for a, b in zip(self.oar_rates, oar_rates)),
                         self.oar_volumes_cm3, self.limit_gy, self.allowance_cm3, self.max_dwell_time_s,
                         self.v150_max_fraction, self.v150_factor, self.margin, self.weighting,
                         self._scenario_columns(scenario_oar_rates), self.robust_mode, self.robust_confidence)

    def with_scenarios(self, scenario_oar_rates, mode: str = "all", confidence: float = 0.9) -> "DVProblem":
        """The same problem with scenario OAR dose rates (robust; see the fields)."""
        if mode not in ("all", "cvar"):
            raise ValueError(f"robust mode must be 'all' or 'cvar', got {mode!r}")
        sc = tuple(tuple(np.asarray(a, float) for a in per) for per in scenario_oar_rates)
        for per in sc:
            if len(per) != len(self.oar_rates) or any(a.shape != b.shape for a, b in zip(per, self.oar_rates)):
                raise ValueError("scenario_oar_rates: expected one matrix per OAR of the nominal OAR's shape")
        return dataclasses.replace(self, scenario_oar_rates=sc, robust_mode=mode,
                                   robust_confidence=float(confidence))

    def _scenario_columns(self, extra):
        if not self.scenario_oar_rates:
            return ()
        if extra is None or len(extra) != len(self.scenario_oar_rates):
            raise ValueError("with_columns: a robust problem needs the new columns' scenario OAR rates")
        return tuple(tuple(np.hstack([a, b]) for a, b in zip(per, new))
                     for per, new in zip(self.scenario_oar_rates, extra))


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
    dose of the point where the hottest volume reaches 2 cm^3, so 2 cm^3 above the limit already breaks it.

    The hottest-first order is the stable one (ties by index). No more than ``cap / min(vol)`` points can fit,
    so when that is a small share of the points only the points at least as hot as the k-th hottest (ties
    included) are sorted: the same first points in the same order, the same sums."""
    limit = cap_cm3 * (1 - 1e-9) if strict else cap_cm3 * (1 + 1e-12)
    n = len(dose)
    vmin = float(vol.min()) if n else 0.0
    k = int(min(n, limit // vmin + 2)) if vmin > 0 and np.isfinite(limit) else n
    if 0 < k < n // 4:
        kth = np.partition(dose, n - k)[n - k]  # the k-th largest dose
        cand = np.flatnonzero(dose >= kth)
        order = cand[np.argsort(-dose[cand], kind="stable")]
    else:
        order = np.argsort(-dose, kind="stable")
    cum = np.cumsum(vol[order])
    keep = cum < limit if strict else cum <= limit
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
    ok &= _oars_within(problem, problem.oar_rates, t)
    if problem.scenario_oar_rates:
        ok &= robust_ok(problem, t)
    ok &= bool(np.all(t >= -1e-9) and np.all(t <= problem.max_dwell_time_s * (1 + 1e-9)))
    obj = float(np.mean(cov)) if problem.weighting == "mean" and cov else vcov / max(vtot, 1e-300)
    return obj, np.array(cov), bool(ok)


def _oars_within(problem: DVProblem, rates, t: np.ndarray) -> bool:
    """Does every OAR keep its D2cc limit with the dose rates ``rates`` (per OAR, at its points; the nominal ones or
    a scenario's)? The volume over the limit must stay strictly below the allowance (see :func:`_hot_release`)."""
    ok = True
    for B, vol, lim, alw in zip(rates, problem.oar_volumes_cm3, problem.limit_gy, problem.allowance_cm3):
        over = float(vol[B @ t > lim].sum())
        ok &= over == 0.0 or over < alw * (1 - 1e-9)
    return bool(ok)


def scenario_d2cc_gy(problem: DVProblem, t: np.ndarray) -> np.ndarray:
    """(S, n_oars) each OAR's dose at its allowance (D2cc) in every scenario at ``t``, with the dose-volume
    histogram's convention."""
    out = np.zeros((len(problem.scenario_oar_rates), len(problem.oar_rates)))
    for s, per in enumerate(problem.scenario_oar_rates):
        for k, (B, vol, alw) in enumerate(zip(per, problem.oar_volumes_cm3, problem.allowance_cm3)):
            out[s, k] = dose_at_volume(B @ t, vol, volume_cm3=alw)
    return out


def cvar(values: np.ndarray, confidence: float) -> np.ndarray:
    """The CVaR of each column of ``values`` (S, k) over its rows: the mean of the worst (largest) ``(1 -
    confidence) S`` rows, the boundary row counted fractionally (Rockafellar and Uryasev; with fewer than one
    row in the tail, the largest)."""
    v = -np.sort(-np.asarray(values, float), axis=0)
    w = tail_weights(len(v), confidence)
    return (w @ v) / w.sum()


def tail_weights(n: int, confidence: float) -> np.ndarray:
    """The weights (n,) of the sorted (worst first) scenarios in the CVaR: 1 for the whole rows in the tail of
    size ``(1 - confidence) n``, the fraction for the boundary one, 0 after (the tail at least one row's
    worth when it is smaller: then the CVaR is the worst scenario)."""
    size = (1.0 - confidence) * n
    w = np.zeros(n)
    if size <= 1.0:
        w[0] = 1.0
        return w
    whole = int(np.floor(size + 1e-12))
    w[:whole] = 1.0
    if whole < n and size - whole > 1e-12:
        w[whole] = size - whole
    return w


def robust_ok(problem: DVProblem, t: np.ndarray) -> bool:
    """Do the scenario D2cc limits hold at ``t`` (every scenario, or their CVaR, per ``robust_mode``)? The
    histogram's convention, as :func:`evaluate` (a strict allowance: 2 cm^3 above the limit breaks it)."""
    if problem.robust_mode == "all":
        return all(_oars_within(problem, per, t) for per in problem.scenario_oar_rates)
    c = cvar(scenario_d2cc_gy(problem, t), problem.robust_confidence)
    return bool(np.all(c <= np.asarray(problem.limit_gy) * (1 + 1e-9)))


def d90_gy(problem: DVProblem, t: np.ndarray) -> np.ndarray:
    """Each target's D90 (Gy) at ``t``, with the dose-volume histogram's convention."""
    return np.array([_d90(A @ t, vol) for A, vol in zip(problem.target_rates, problem.target_volumes_cm3)])


def _d90(dose_gy: np.ndarray, vol: np.ndarray) -> float:
    return dose_at_volume(dose_gy, vol, percent=90.0) if len(vol) else np.inf


def solve_dose_volume_lp(problem: DVProblem, *, rounds: int = LP_SEQUENCE_ROUNDS,
                         epsilon_time: float = DOSE_VOLUME_EPSILON_TIME, polish: float = 0.0,
                         start: np.ndarray | None = None, release_from: np.ndarray | None = None) -> DVLPResult:
    """Feasible dwell times for the dose-volume model by the LP sequence described in the module docstring.

    Once a round has a feasible point, every later LP keeps that point's covered target points covered and each
    target's D90 at least as high (the points at or above it stay at or above it), so no round lowers any
    target's V100 or D90 while the objective climbs. ``start`` (dwell times, e.g. a plan on a subset of these
    dwell positions with zeros elsewhere) makes the sequence begin from that plan instead of t = 0 when it
    is feasible: the result then never has a lower V100 or D90 on any target than ``start``. ``polish`` 0 = off (the dose stage passes
    ``dose.lp_polish``). ``release_from`` (no ``start``): the dwell times whose hottest OAR and target points the
    first LP releases, instead of t = 0's index order (:func:`solve_dose_volume_multistart`)."""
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
    # a cold start is t = 0 (see the module docstring)
    t_ref = best_t if from_start else (np.zeros(n) if release_from is None else
                                       np.clip(np.asarray(release_from, float).reshape(n), 0.0, T))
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


#: the starts of :func:`solve_dose_volume_multistart`, in order (ties go to the earlier)
MULTISTART_STARTS = ("zero", "uniform")


def solve_dose_volume_multistart(problem: DVProblem, *, rounds: int = LP_SEQUENCE_ROUNDS, polish: float = 0.0,
                                 starts: tuple[str, ...] = ("zero",),
                                 start: np.ndarray | None = None) -> tuple[DVLPResult, str]:
    """The LP sequence from more than one start, the best kept (the highest objective; ties: the earlier start).
    The sequence is a local method: its first LP releases the OAR and target points that are hottest at the
    start, and at t = 0 those are the first points in index order. ``zero`` is that start; ``uniform`` releases
    the points hottest under equal dwell times everywhere (the points nearest the sources, where a real plan is
    hot); ``given`` is ``start`` when one is passed. Neither of the first two dominates: measured on the cervix
    phantoms (issue 28), the clinic's tandem, ovoids and four needles reach HR-CTV V100 93.7 % from zero and
    98.6 % from uniform, while gyn1_icis's optimized layout reaches its 100 % on both targets from zero and
    97.2 % on one from uniform. ``starts``: which of ``zero`` and ``uniform`` (in that order; the case's
    ``dose.lp_starts``). Returns ``(result, name of the start that won)``."""
    n = problem.n_dwells
    unknown = set(starts) - set(MULTISTART_STARTS)
    if unknown or not starts:
        raise ValueError(f"starts must be some of {MULTISTART_STARTS}, got {starts!r}")
    runs = [(nm, kw) for nm, kw in (("zero", dict()),
                                    ("uniform", dict(release_from=np.full(n, problem.max_dwell_time_s))))
            if nm in starts]
    if start is not None:
        runs.append(("given", dict(start=start)))
    def key(r):
        return (not r.failed, bool(r.feasible), r.objective)

    best, name = None, ""
    for nm, kw in runs:
        r = solve_dose_volume_lp(problem, rounds=rounds, polish=polish, **kw)
        if best is None or key(r)[:2] > key(best)[:2] or (
                key(r)[:2] == key(best)[:2] and r.objective > best.objective + 1e-9):
            best, name = r, nm
    return best, name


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


def _hard_lp(problem: DVProblem, t_ref: np.ndarray, hard_cover, epsilon_time: float, escalate: float = 0.0,
             floors=None):
    """The hard LP around the released sets of ``t_ref``, by row generation from the rows near binding at
    ``t_ref`` (:func:`.lazy_lp.solve_lazy`: the optimum of the LP on every point). Returns ``(t, duals)``, or the
    failed LP's :class:`Status`. ``escalate > 0`` counts every target point's dose up to ``(1 + escalate) p``
    (the polish: covered points stay covered and their dose rises, which lifts D90)."""
    n = problem.n_dwells
    T = problem.max_dwell_time_s
    mg = problem.margin
    groups: list[RowGroup] = []
    for k, (A, p) in enumerate(zip(problem.target_rates, problem.prescription_gy)):
        hard = hard_cover[k].copy()
        floor = None
        if floors is not None:  # D90 floor: the points at or above it stay at or above it (-A t <= -f)
            sel, f = floors[k]
            floor = (sel & ~hard) if f <= p * (1 + mg) else sel
            hard &= ~floor  # where the floor is above p it supersedes the cover row
        if hard.any():  # covered stays covered: -A t <= -p
            idx = np.flatnonzero(hard)
            groups.append(RowGroup(("keep", k), idx, A, -1.0, np.full(idx.size, -p * (1 + mg)), p))
        if floor is not None and floor.any():
            idx = np.flatnonzero(floor)
            groups.append(RowGroup(("keep", k), idx, A, -1.0, np.full(idx.size, -f * (1 - 1e-9)), p))
    for k, hard in enumerate(hard_cover):
        vol = problem.target_volumes_cm3[k]
        soft = np.flatnonzero((~hard | (escalate > 0)) & (vol > 0))
        if soft.size:  # surrogate s_j: p s_j - A_j t <= 0, 0 <= s_j <= 1 + escalate, cost -w_j
            A, pk = problem.target_rates[k], problem.prescription_gy[k] * (1 + mg)
            groups.append(RowGroup(("cover", k), soft, A, -1.0, np.zeros(soft.size), problem.prescription_gy[k],
                                   pk, (0.0, 1.0 + escalate), -problem.point_weights(k)[soft]))
    if problem.v150_max_fraction is not None:
        for k, (A, vol, p) in enumerate(zip(problem.target_rates, problem.target_volumes_cm3, problem.prescription_gy)):
            h = problem.v150_factor * p * (1 - mg)
            free = np.zeros(len(vol), bool)
            free[_hot_release(A @ t_ref, vol, h, problem.v150_max_fraction * vol.sum())] = True
            rows = np.flatnonzero(~free & (A.sum(axis=1) * T > h))
            if rows.size:
                groups.append(RowGroup(("hot", k), rows, A, 1.0, np.full(rows.size, h), h))
    for k, (B, vol, lim, alw) in enumerate(zip(problem.oar_rates, problem.oar_volumes_cm3, problem.limit_gy,
                                               problem.allowance_cm3)):
        L = lim * (1 - mg)
        free = np.zeros(len(vol), bool)
        free[_hot_release(B @ t_ref, vol, L, alw, strict=True)] = True
        rows = np.flatnonzero(~free & (B.sum(axis=1) * T > L))
        if rows.size:
            groups.append(RowGroup(("oar", k), rows, B, 1.0, np.full(rows.size, L), L))
    free = _scenario_released(problem, t_ref) if problem.scenario_oar_rates else None
    if free is not None and problem.robust_mode == "all":  # every scenario's D2cc rows, as the nominal ones
        for si, per in enumerate(problem.scenario_oar_rates):
            for k, (B, lim) in enumerate(zip(per, problem.limit_gy)):
                L = lim * (1 - mg)
                rows = np.flatnonzero(~free[si][k] & (B.sum(axis=1) * T > L))
                if rows.size:
                    groups.append(RowGroup(("soar", (si, k)), rows, B, 1.0, np.full(rows.size, L), L))
    if not groups:
        return np.full(n, T), {}
    cuts: list = []
    if free is not None and problem.robust_mode == "cvar":
        res, cuts = _solve_cvar(problem, groups, free, np.full(n, epsilon_time / T), T)
        groups = groups + _cut_groups(problem, cuts)  # the groups of the last LP (its duals' numbering)
    else:
        res = solve_lazy(np.full(n, epsilon_time / T), T, groups)
    if res.status is not Status.OPTIMAL:
        # the "keep" rows may have become infeasible through the released sets: drop them once
        if any(g.key[0] == "keep" for g in groups) and escalate == 0:
            return _hard_lp(problem, t_ref, [np.zeros_like(h) for h in hard_cover], epsilon_time)
        return res.status
    duals: dict = {}
    for gi, (idx, y) in res.duals.items():
        kind, k = groups[gi].key
        duals.setdefault(kind, []).append((k, idx, y))
    if cuts:
        duals["cut_rows"] = [[d for d, _ in cl] for cl in cuts]  # what pricing needs to rebuild each cut
    return res.t, duals


#: CVaR: at most this many rounds of cuts per LP (Kelley's method on a polyhedral function: finite, and a few
#: rounds in practice); a point still above the CVaR limit after them is scaled back by the caller
CVAR_CUT_ROUNDS = 40


def _scenario_released(problem: DVProblem, t_ref: np.ndarray) -> list[list[np.ndarray]]:
    """Per scenario, per OAR, the points released from the D2cc limit (the hottest up to the allowance at
    ``t_ref``, as for the nominal rows)."""
    mg = problem.margin
    out = []
    for per in problem.scenario_oar_rates:
        row = []
        for B, vol, lim, alw in zip(per, problem.oar_volumes_cm3, problem.limit_gy, problem.allowance_cm3):
            f = np.zeros(len(vol), bool)
            f[_hot_release(B @ t_ref, vol, lim * (1 - mg), alw, strict=True)] = True
            row.append(f)
        out.append(row)
    return out


def _cut_groups(problem: DVProblem, cuts) -> list[RowGroup]:
    """The CVaR cuts as eager row groups: per OAR ``sum_i w_i B^{s_i}_{j_i} t <= (sum w) L``."""
    out = []
    mg = problem.margin
    for k, cl in enumerate(cuts):
        if cl:
            C = np.vstack([row for _, row in cl])
            L = problem.limit_gy[k] * (1 - mg)
            b = np.array([d[2].sum() * L for d, _ in cl])
            out.append(RowGroup(("cut", k), np.arange(len(cl)), C, 1.0, b, L, eager=True))
    return out


def _solve_cvar(problem: DVProblem, groups, free, c_t, T):
    """The LP of ``groups`` with each OAR's CVaR constraint over the scenarios by cutting planes: the CVaR of
    the scenarios' hottest non-released dose (an upper bound of their D2cc) is a maximum of linear functions of
    t (a choice of one point per scenario and of the tail's weights), so each round adds, per OAR above its
    limit, the cut of the current point's worst tail, until none is violated. Returns ``(result, cuts)``."""
    S = len(problem.scenario_oar_rates)
    w = tail_weights(S, problem.robust_confidence)
    mg = problem.margin
    cuts: list[list] = [[] for _ in problem.oar_rates]
    guess = None
    res = None
    for _ in range(CVAR_CUT_ROUNDS):
        used = [list(cl) for cl in cuts]  # the cuts of this LP (later rounds only append)
        res = solve_lazy(c_t, T, groups + _cut_groups(problem, used), guess)
        if res.status is not Status.OPTIMAL:
            return res, used
        t = res.t
        guess = t
        added = False
        for k, lim in enumerate(problem.limit_gy):
            L = lim * (1 - mg)
            m = np.full(S, -np.inf)
            j = np.zeros(S, np.int64)
            for si, per in enumerate(problem.scenario_oar_rates):
                d = per[k] @ t
                d[free[si][k]] = -np.inf
                j[si] = int(np.argmax(d))
                m[si] = d[j[si]]
            if not np.isfinite(m).all():
                continue  # a scenario with every point released: no limit to cut
            order = np.argsort(-m, kind="stable")
            if (w @ m[order]) / w.sum() <= L * (1 + 1e-9):
                continue
            use = order[w > 0]
            ww = w[w > 0]
            row = sum(wi * problem.scenario_oar_rates[si][k][j[si]] for wi, si in zip(ww, use))
            cuts[k].append(((use, j[use], ww), np.asarray(row, float)))
            added = True
        if not added:
            break
    return res, used


def reduced_costs(problem: DVProblem, result: DVLPResult, target_rates, oar_rates,
                  epsilon_time: float = 1e-5, scenario_oar_rates=None) -> np.ndarray:
    """Reduced cost (objective units per second) of new columns with the given dose rates at the problem's
    points (``target_rates[k]``: (m_k, n_new), ``oar_rates[k]``: (m_o, n_new)). Negative = the surrogate
    coverage grows when the column gets dwell time; ``-T * min(0, rc)`` is the first-order gain.

    A robust problem prices with its scenario rows' duals too: ``scenario_oar_rates`` is then a callable
    ``(scenario) -> per-OAR (m_o, n_new) rates`` of the new columns displaced in that scenario (called only for
    the scenarios with a nonzero dual, so the matrices of the others are never computed)."""
    n_new = next((a.shape[1] for a in (*target_rates, *oar_rates)), 0)
    rc = np.full(n_new, epsilon_time / problem.max_dwell_time_s)
    scen_cache: dict = {}

    def scen(si):
        if si not in scen_cache:
            if scenario_oar_rates is None:
                raise ValueError("reduced_costs: a robust LP's duals need the new columns' scenario rates")
            scen_cache[si] = scenario_oar_rates(si)
        return scen_cache[si]

    cut_rows = result.duals.get("cut_rows")
    for kind, items in result.duals.items():
        if kind == "cut_rows":
            continue
        for k, idx, y in items:
            if kind == "soar":
                if np.any(y != 0):
                    si, kk = k
                    rc -= y @ np.asarray(scen(si)[kk])[idx]
                continue
            if kind == "cut":
                for ci, yc in zip(idx, y):
                    if yc != 0:
                        use, j, ww = cut_rows[k][ci]
                        rc -= yc * sum(wi * np.asarray(scen(int(si))[k])[jj] for wi, si, jj in zip(ww, use, j))
                continue
            if kind in ("keep", "cover"):
                a = -np.asarray(target_rates[k])[idx]  # rows are -A t (+ p s) <= b
            elif kind == "hot":
                a = np.asarray(target_rates[k])[idx]
            else:
                a = np.asarray(oar_rates[k])[idx]
            rc -= y @ a
    return rc
