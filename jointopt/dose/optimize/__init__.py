"""Dwell-time optimization: one entry point, :func:`optimize`, for every method.

Methods (``optimize(problem, method, ...) -> DwellPlan``):

* ``"penalty_lp"`` -- the IPSA-style penalty LP (:mod:`.penalty_lp`; ``dose.optimizer: lp``);
* ``"dose_volume_lp"`` -- the dose-volume model (V100 maximized, hard D2cc, V150 cap) by the LP sequence
  (:mod:`.lp_sequence`; ``dose.optimizer: dose_volume``, the default ``dose_volume_method: lp_sequence``): a
  feasible point, no bound;
* ``"dose_volume_milp"`` -- the same model as an indicator MILP (:mod:`.dose_volume`), started from the LP sequence
  on the same points (same objective and target weighting), so it can only improve on it.

The cvxpy / HiGHS plumbing is :mod:`.adapter`; the records are :mod:`.problem`. Every result's status is a
:class:`jointopt.status.Status`; infeasible, limited or inaccurate results are statuses and warnings, never
exceptions (only inconsistent arguments raise ``ValueError``).
"""
from __future__ import annotations

import time

import numpy as np

from ...constants import LP_SEQUENCE_ROUNDS
from ...records import finite_or_none
from .dose_volume import SelectionOptions, SelectionResult, optimize_dwell_times_dv
from .lp_sequence import DVProblem, solve_dose_volume_multistart
from .penalty_lp import LPWeights, optimize_dwell_times
from .problem import DoseProblem, DoseStructure, DwellPlan

METHODS = ("penalty_lp", "dose_volume_lp", "dose_volume_milp")

#: what the LP sequence's plan is (no optimality bound)
LP_SEQUENCE_NOTE = "heuristic: a feasible point of the dose-volume model (hard D2cc, V150 cap), no bound"


def optimize(problem: DoseProblem, method: str, *, solver: str = "HIGHS", weights: LPWeights = LPWeights(),
             time_limit_s: float | None = None, lp_rounds: int = LP_SEQUENCE_ROUNDS, lp_polish: float = 0.0,
             milp_options: SelectionOptions = SelectionOptions(), start: np.ndarray | None = None,
             lp_starts: tuple[str, ...] = ("zero",)) -> DwellPlan:
    """Dwell times for ``problem`` by ``method`` (one of :data:`METHODS`).

    solver : "HIGHS" or "CLARABEL" (penalty LP), "HIGHS" (MILP; the LP sequence always uses scipy's HiGHS);
    weights, time_limit_s : penalty LP; lp_rounds, lp_polish : the LP sequence (also the MILP's start);
    milp_options : the MILP (time limit, gap, ...); lp_starts : the LP sequence's starts (``dose.lp_starts``);
    start : dwell times one more start begins from (:func:`~.lp_sequence.solve_dose_volume_multistart`), e.g.
    the plan without a needle just added.
    """
    if method == "penalty_lp":
        res = optimize_dwell_times(problem.targets + problem.oars, modulation_pairs=problem.modulation_pairs,
                                   max_dwell_time_s=problem.max_dwell_time_s, weights=weights, solver=solver,
                                   time_limit_s=time_limit_s)
        return DwellPlan(method, res.solver, res.status, res.dwell_times_s, finite_or_none(res.objective),
                         res.solve_time_s, res.message, res.warnings)
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    t0 = time.perf_counter()
    dvp = DVProblem.from_structures(problem.targets, problem.oars, max_dwell_time_s=problem.max_dwell_time_s,
                                    v150_max_fraction=problem.v150_max_fraction)
    if problem.scenario_oar_rates:
        if method != "dose_volume_lp":
            raise ValueError(f"robust scenarios need method 'dose_volume_lp' (the LP sequence), got {method!r}")
        dvp = dvp.with_scenarios(problem.scenario_oar_rates, problem.robust_mode, problem.robust_confidence)
    lp, won = solve_dose_volume_multistart(dvp, rounds=lp_rounds, polish=lp_polish, starts=tuple(lp_starts),
                                           start=start)
    note = LP_SEQUENCE_NOTE
    if len(lp_starts) > 1 or start is not None:
        note += f"; best of the starts {', '.join((*lp_starts, *(('given',) if start is not None else ())))}: {won}"
    if method == "dose_volume_lp":
        return DwellPlan(method, "HIGHS (highspy, row generation)", lp.status, None if lp.failed else lp.dwell_times_s,
                         finite_or_none(lp.objective), time.perf_counter() - t0,
                         lp.message if lp.failed else note, rounds=lp.rounds)
    res = optimize_dwell_times_dv(problem.targets, problem.oars, max_dwell_time_s=problem.max_dwell_time_s,
                                  segments=list(problem.segments) or None, v150_max_fraction=problem.v150_max_fraction,
                                  solver=solver, warm_start_dwell_times_s=lp.dwell_times_s, options=milp_options)
    return DwellPlan(method, res.solver, res.status, res.dwell_times_s, finite_or_none(res.objective),
                     res.solve_time_s, res.message, res.warnings, finite_or_none(res.bound), finite_or_none(res.gap),
                     lp.rounds)


__all__ = ["METHODS", "DoseProblem", "DoseStructure", "DwellPlan", "LPWeights", "SelectionOptions",
           "SelectionResult", "optimize"]
