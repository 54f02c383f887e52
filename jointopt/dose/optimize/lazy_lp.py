"""LPs over dose points with lazy rows: one persistent HiGHS model, re-solved from its basis as rows are added.

The dose LPs (:mod:`.lp_sequence`) have a few dozen dwell-time columns and one row per dose point (tens of
thousands), most of which do not bind at the optimum: an OAR point far below its limit, a covered target point
far above its prescription. :func:`solve_lazy` solves them by row generation:

1. start with the rows that are near binding at a reference point ``t_ref`` (or the groups marked ``eager``);
2. solve; evaluate every left-out row at the solution; add the violated ones (with their own variables, if they
   have one) to the same ``highspy.Highs`` model and re-solve from the previous basis (dual simplex: the old
   basis stays dual feasible when rows are added);
3. repeat until no left-out row is violated.

Rows are ``M_j t + sigma v_j <= b_j``, where ``v_j`` is the row's own variable (a coverage surrogate or a
penalty; optional) with bounds ``[lo, hi]`` and cost ``w_j``. A left-out row counts ``v_j`` at its cheapest bound
(``hi`` when ``w_j < 0``, else ``lo``) and has no constraint, so every restricted LP is a relaxation of the full
one; its optimum is therefore optimal for the full LP once it satisfies every left-out row (left out at that
value): same optimal objective, and every limit holds on every point, not only on the subset. A left-out row's
dual is 0, which with the row's variable at its cheapest bound is a valid dual of the full LP, so the duals price
new columns exactly as before.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ...status import Status
from .adapter import silence_highs_banner

#: relative slack (of the group's ``scale``) below which a row is in the first LP
NEAR_FRACTION = 0.01
#: a left-out row is added when it is violated by more than this (relative to the group's ``scale``)
VIOLATION_TOL = 1e-9
MAX_PASSES = 30


@dataclass(frozen=True, slots=True, eq=False)
class RowGroup:
    """Rows ``M t + sigma v <= b`` of one kind over one structure's points, ``M = sign * A[index]``.

    key : the caller's label, e.g. ("oar", 1); index : the rows' points in the structure (m,); A : the
    structure's (points, n) dose-rate matrix (shared, never copied whole); sign : +1 or -1; b : (m,); sigma :
    coefficient of each row's own variable (None: no variable); var_bounds : (lo, hi) of those variables;
    var_cost : (m,) their costs; scale : the size of b (for the tolerances: e.g. the prescription); eager : all
    rows in the first LP.
    """

    key: tuple
    index: np.ndarray
    A: np.ndarray
    sign: float
    b: np.ndarray
    scale: float
    sigma: float | None = None
    var_bounds: tuple[float, float] = (0.0, 1.0)
    var_cost: np.ndarray | None = None
    eager: bool = False

    def matrix(self, rows: np.ndarray) -> np.ndarray:
        """``M[rows]`` (a copy of those rows only)."""
        return self.sign * self.A[self.index[rows]]

    def lhs(self, t: np.ndarray, doses: dict | None = None) -> np.ndarray:
        """``M t`` of every row. ``doses`` caches ``A @ t`` per matrix for the groups that share it (one pass)."""
        if 4 * len(self.index) < self.A.shape[0]:  # a few rows of a large matrix (a coarse LP): just those
            return self.sign * (self.A[self.index] @ t)
        key = id(self.A)
        if doses is None or key not in doses:
            d = self.A @ t
            if doses is not None:
                doses[key] = d
        else:
            d = doses[key]
        return self.sign * d[self.index]

    def assumed(self) -> np.ndarray | float:
        """The value a left-out row's variable is counted at (its cheapest bound), 0 without a variable."""
        if self.sigma is None:
            return 0.0
        lo, hi = self.var_bounds
        return np.where(np.asarray(self.var_cost) < 0, hi, lo)

    def excess(self, t: np.ndarray, doses: dict | None = None) -> np.ndarray:
        """``M t + sigma v - b`` of every row with the variables at their assumed values (> 0: violated when
        left out)."""
        e = self.lhs(t, doses) - self.b
        if self.sigma is not None:
            e = e + self.sigma * self.assumed()
        return e


@dataclass(frozen=True, slots=True, eq=False)
class LazyResult:
    status: Status
    t: np.ndarray | None  # the dwell-time columns at the optimum
    #: per group key: (point indices of the rows in the model, their duals (<= 0, scipy's sign))
    duals: dict = field(default_factory=dict)
    passes: int = 0
    rows: int = 0  # rows in the final model
    iterations: int = 0  # simplex iterations over all passes


_MODEL_STATUS = None


def _status(h) -> Status:
    global _MODEL_STATUS
    import highspy

    if _MODEL_STATUS is None:
        S = highspy.HighsModelStatus
        _MODEL_STATUS = {S.kOptimal: Status.OPTIMAL, S.kInfeasible: Status.INFEASIBLE,
                         S.kUnboundedOrInfeasible: Status.INFEASIBLE, S.kUnbounded: Status.UNBOUNDED,
                         S.kTimeLimit: Status.TIME_LIMIT, S.kIterationLimit: Status.ITERATION_LIMIT}
    return _MODEL_STATUS.get(h.getModelStatus(), Status.SOLVER_ERROR)


class _Model:
    """The persistent HiGHS model: the t columns, then per added row its own variable (if any) and the row."""

    def __init__(self, c_t: np.ndarray, t_upper: float):
        import highspy

        silence_highs_banner()
        self.h = h = highspy.Highs()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("solver", "simplex")
        h.setOptionValue("presolve", "off")  # small models re-solved from their basis: presolve only costs (2x)
        self.n = n = len(c_t)
        self.inf = h.getInfinity()
        h.addVars(n, np.zeros(n), np.full(n, float(t_upper)))
        h.changeColsCost(n, np.arange(n, dtype=np.int32), np.asarray(c_t, float))
        self.n_cols = n
        self.n_rows = 0
        self.rows_of: list[tuple[int, np.ndarray, np.ndarray]] = []  # (group number, local rows, model rows)

    def add(self, gi: int, g: RowGroup, rows: np.ndarray) -> None:
        m = rows.size
        if m == 0:
            return
        h, n = self.h, self.n
        M = np.ascontiguousarray(g.matrix(rows), dtype=float)
        if g.sigma is not None:
            lo, hi = g.var_bounds
            cols = self.n_cols + np.arange(m)
            h.addCols(m, np.asarray(g.var_cost, float)[rows], np.full(m, float(lo)), np.full(m, float(hi)),
                      0, np.zeros(m, np.int32), np.zeros(0, np.int32), np.zeros(0))
            self.n_cols += m
            idx = np.hstack([np.broadcast_to(np.arange(n), (m, n)), cols[:, None]]).astype(np.int32)
            val = np.hstack([M, np.full((m, 1), float(g.sigma))])
            width = n + 1
        else:
            idx = np.broadcast_to(np.arange(n, dtype=np.int32), (m, n))
            val = M
            width = n
        starts = (np.arange(m) * width).astype(np.int32)
        h.addRows(m, np.full(m, -self.inf), np.asarray(g.b, float)[rows], m * width, starts,
                  np.ascontiguousarray(idx).ravel(), np.ascontiguousarray(val).ravel())
        self.rows_of.append((gi, rows, self.n_rows + np.arange(m)))
        self.n_rows += m


IN, AT_BOUND, LINEAR = 0, 1, 2  # a row's state: in the model / left out, its variable at its cheapest bound / linear
#: the first guess (no ``t_ref``) solves the LP on every COARSE-th row of every group
COARSE = 8
#: ... recursively while that coarse LP has more rows than this
COARSE_ROWS = 4000


def _cap(g: RowGroup, t: np.ndarray, doses: dict) -> np.ndarray:
    """The largest value each row lets its variable take at ``t``: ``(b - M t) / sigma`` (sigma > 0)."""
    return (g.b - g.lhs(t, doses)) / g.sigma


def _linear_ok(g: RowGroup) -> bool:
    """Can a left-out row count its variable as ``(b - M t) / sigma`` (linear in t)? When the variable is pushed
    up (cost < 0) and capped by the row (sigma > 0): dropping its own upper bound only overstates the gain."""
    return g.sigma is not None and g.sigma > 0 and g.var_cost is not None and bool(np.all(np.asarray(g.var_cost) <= 0))


def _states(g: RowGroup, t: np.ndarray, near: float, doses: dict) -> np.ndarray:
    """Each row's starting state at the guess ``t``: IN when within ``near`` (x scale) of binding."""
    m = len(g.b)
    if g.eager:
        return np.full(m, IN, np.int8)
    if _linear_ok(g):
        lo, hi = g.var_bounds
        u = _cap(g, t, doses)
        band = near * g.scale / g.sigma
        return np.where(u >= hi + band, AT_BOUND, np.where((u <= hi - band) & (u >= lo), LINEAR, IN)).astype(np.int8)
    return np.where(g.excess(t, doses) >= -near * g.scale, IN, AT_BOUND).astype(np.int8)


def _violated(g: RowGroup, t: np.ndarray, state: np.ndarray, doses: dict) -> np.ndarray:
    """Left-out rows whose assumption fails at ``t`` (beyond VIOLATION_TOL x scale)."""
    tol = VIOLATION_TOL * g.scale
    out = []
    bound = state == AT_BOUND
    if bound.any():
        out.append(np.flatnonzero(bound & (g.excess(t, doses) > tol)))
    lin = state == LINEAR
    if lin.any():
        lo, hi = g.var_bounds
        u = _cap(g, t, doses)
        out.append(np.flatnonzero(lin & ((u > hi + tol / g.sigma) | (u < lo - tol / g.sigma))))
    return np.concatenate(out) if out else np.zeros(0, int)


def _linear_cost(groups, states, c_t) -> np.ndarray:
    """The t columns' cost with every LINEAR row's variable counted as ``(b - M t) / sigma``."""
    c = np.array(c_t, float)
    for g, st in zip(groups, states):
        lin = np.flatnonzero(st == LINEAR)
        if lin.size:  # sum_j w_j / sigma * M_j, accumulated over the structure's rows (no copy of A[lin])
            wa = np.zeros(g.A.shape[0])
            np.add.at(wa, g.index[lin], np.asarray(g.var_cost)[lin] / g.sigma)
            c -= g.sign * (wa @ g.A)
    return c


def _coarse_guess(c_t, t_upper, groups) -> np.ndarray | None:
    """The optimum of the LP on every COARSE-th row of every group (variable costs x COARSE): a first guess.
    Solved the same way (its own coarser guess) while it has more than COARSE_ROWS rows, else at once."""
    sub = []
    for g in groups:
        r = np.arange(0, len(g.b), COARSE)
        cost = None if g.var_cost is None else np.asarray(g.var_cost)[r] * COARSE
        sub.append(RowGroup(g.key, g.index[r], g.A, g.sign, g.b[r], g.scale, g.sigma, g.var_bounds, cost))
    if sum(len(g.b) for g in sub) > COARSE_ROWS:
        return solve_lazy(c_t, t_upper, sub).t
    return solve_lazy(c_t, t_upper, [dataclasses.replace(g, eager=True) for g in sub], np.zeros(len(c_t))).t


def solve_lazy(c_t: np.ndarray, t_upper: float, groups: list[RowGroup], t_guess: np.ndarray | None = None, *,
               near_fraction: float = NEAR_FRACTION, max_passes: int = MAX_PASSES) -> LazyResult:
    """Minimize ``c_t . t + sum_j w_j v_j`` over ``0 <= t <= t_upper`` and the rows of ``groups`` by row
    generation (see the module docstring). ``t_guess``: the point whose near-binding rows start the model (None:
    the optimum of a coarse version of the LP, :func:`_coarse_guess`). The result does not depend on the guess
    (up to the choice among equal optima); only the work does."""
    if t_guess is None:
        t_guess = _coarse_guess(c_t, t_upper, groups)
        if t_guess is None:
            t_guess = np.zeros(len(c_t))
    model = _Model(c_t, t_upper)
    doses: dict = {}
    states = [_states(g, t_guess, near_fraction, doses) for g in groups]
    for gi, g in enumerate(groups):
        model.add(gi, g, np.flatnonzero(states[gi] == IN))
    h = model.h
    n = model.n
    iterations = 0
    for npass in range(1, max_passes + 1):
        c = _linear_cost(groups, states, c_t)
        h.changeColsCost(n, np.arange(n, dtype=np.int32), c)
        if model.n_rows == 0:  # no rows: the bounds alone
            t = np.where(c < 0, float(t_upper), 0.0)
        else:
            h.run()
            iterations += int(h.getInfo().simplex_iteration_count)
            status = _status(h)
            if status is not Status.OPTIMAL:
                return LazyResult(status, None, {}, npass, model.n_rows, iterations)
            t = np.asarray(h.getSolution().col_value[:n], float)
        added = 0
        doses = {}
        for gi, g in enumerate(groups):
            viol = _violated(g, t, states[gi], doses)
            if viol.size:
                states[gi][viol] = IN
                model.add(gi, g, viol)
                added += viol.size
        if added == 0:
            break
    else:
        return LazyResult(Status.ITERATION_LIMIT, None, {}, max_passes, model.n_rows, iterations)
    duals: dict = {}
    if model.n_rows:
        y = np.asarray(h.getSolution().row_dual, float)
        for gi, rows, mrows in model.rows_of:
            duals.setdefault(gi, []).append((rows, y[mrows]))
    for gi, (g, st) in enumerate(zip(groups, states)):
        lin = np.flatnonzero(st == LINEAR)
        if lin.size:  # a binding row whose variable is basic: its dual makes the variable's reduced cost 0
            duals.setdefault(gi, []).append((lin, np.asarray(g.var_cost)[lin] / g.sigma))
    out = {}
    for gi, items in duals.items():
        rows = np.concatenate([r for r, _ in items])
        yy = np.concatenate([v for _, v in items])
        order = np.argsort(rows, kind="stable")
        out[gi] = (groups[gi].index[rows[order]], yy[order])
    return LazyResult(Status.OPTIMAL, t, out, npass, model.n_rows, iterations)
