"""The cvxpy / HiGHS adapter: every cvxpy solve of jointopt goes through :func:`solve`.

What it does (cvxpy 1.9, HiGHS 1.16, Clarabel 0.11):

* Solvers are chosen by name, ``"HIGHS"`` (LP and MILP) or ``"CLARABEL"`` (LP only). Asking CLARABEL for a MILP
  raises ``ValueError`` naming the MIP-capable solvers; it never relaxes silently.
* Statuses: cvxpy's strings map into :class:`jointopt.status.Status` through ``status.CVXPY``. A crash inside
  the solver (``cvxpy.error.SolverError``) is ``SOLVER_ERROR`` with its message, never an exception.
* Warnings: cvxpy's ``UserWarning("Solution may be inaccurate...")`` (on limits and inaccurate solutions) is
  caught and *returned* as a warning string, so the result record and plan.json show it; an
  ``OPTIMAL_INACCURATE`` status always adds one.
* Nothing is printed. HiGHS prints a banner the first time a ``highspy.Highs`` object is created in a process,
  before any option can be set; :func:`silence_highs_banner` creates that first object once with file
  descriptor 1 redirected.
* MIP start: cvxpy's HiGHS interface ignores ``Variable.value``; it only re-uses the previous solution from
  ``Problem._solver_cache``. :func:`solve` with ``warm`` compiles once (``get_problem_data``), writes a
  ``highspy.HighsSolution`` into that cache in cvxpy's column order (from the ``ConeMatrixStuffing`` inverse
  data), then calls ``SolvingChain.solve_via_data`` / ``Problem.unpack_results`` -- the path of
  ``Problem.solve`` without compiling twice. This touches a private cvxpy attribute and is kept here only.
* cvxpy maps HiGHS time / iteration limits to ``user_limit`` (TIME_LIMIT here), which cvxpy counts as "solution
  present" even without an incumbent: :func:`has_highs_incumbent` checks ``primal_solution_status``.
* ``canon_backend="SCIPY"`` compiles dense dose matrices ~1.7x faster than cvxpy's default (20 000 x 500: 10 s
  instead of 17.5 s). ``get_problem_data`` for CLARABEL needs the solver options too (``unpack_results`` fails
  otherwise).
"""
from __future__ import annotations

import math
import os
import sys
import threading
import warnings

from typing import TYPE_CHECKING

import numpy as np

from ...status import CVXPY, Status, from_backend

if TYPE_CHECKING:  # cvxpy is imported where it is used (0.6 s: not for every CLI start)
    import cvxpy as cp

#: solvers accepted for linear programs, and for mixed-integer programs
LP_SOLVERS = ("HIGHS", "CLARABEL")
MIP_SOLVERS = ("HIGHS",)

_CANON_BACKEND = "SCIPY"
_HIGHS_FEASIBLE = 2  # HighsInfo.primal_solution_status: 0 none, 1 infeasible, 2 feasible
_BANNER_LOCK = threading.Lock()
_BANNER_DONE = False


def check_solver(solver: str, *, mip: bool) -> str:
    """The solver's canonical name; ValueError (naming what to use instead) when it cannot do the job."""
    name = str(solver).upper()
    if name not in LP_SOLVERS:
        raise ValueError(f"solver must be one of {LP_SOLVERS}, got {solver!r}")
    if mip and name not in MIP_SOLVERS:
        raise ValueError(f"solver {name!r} cannot solve mixed-integer programs; MIP-capable solvers: "
                         f"{', '.join(MIP_SOLVERS)} (or solve the LP relaxation with relaxation=True)")
    return name


def silence_highs_banner() -> None:
    """Create the process's first ``highspy.Highs`` with fd 1 muted (at most once per process)."""
    global _BANNER_DONE
    if _BANNER_DONE:
        return
    with _BANNER_LOCK:
        if _BANNER_DONE:
            return
        import highspy

        try:
            sys.stdout.flush()
        except Exception:  # pragma: no cover
            pass
        saved = devnull = None
        try:
            saved = os.dup(1)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            highspy.Highs()
        except OSError:  # pragma: no cover - no usable fd 1
            highspy.Highs()
        finally:
            if saved is not None:
                os.dup2(saved, 1)
                os.close(saved)
            if devnull is not None:
                os.close(devnull)
        _BANNER_DONE = True


def solver_kwargs(solver: str, time_limit_s: float | None, mip_rel_gap: float | None = None) -> dict:
    """cvxpy keyword arguments for the solver's time limit (s) and, for HiGHS, relative MIP gap."""
    opts: dict = {}
    if time_limit_s is not None:
        opts["time_limit"] = float(time_limit_s)
    if solver == "HIGHS" and mip_rel_gap is not None:
        opts["mip_rel_gap"] = float(mip_rel_gap)
    return opts


def solve(prob: cp.Problem, solver: str, opts: dict, warm: dict | None = None) -> tuple[Status, str, tuple[str, ...]]:
    """Solve ``prob``; returns ``(status, message, warnings)``. Never raises on solver failure.

    ``warm`` maps cvxpy Variables to value arrays: a full MIP start for HiGHS."""
    if solver == "HIGHS":
        silence_highs_banner()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        status, msg = _solve_inner(prob, solver, opts, warm)
    notes = tuple(dict.fromkeys(f"{solver}: {w.message}" for w in caught))
    if status is Status.OPTIMAL_INACCURATE and not notes:
        notes = (f"{solver}: the solution may be inaccurate (status {prob.status})",)
    return status, msg, notes


def _solve_inner(prob, solver, opts, warm) -> tuple[Status, str]:
    import cvxpy as cp
    try:
        if warm:
            data, chain, inv = prob.get_problem_data(solver, canon_backend=_CANON_BACKEND, solver_opts=dict(opts))
            used = _install_highs_start(prob, data, inv, warm)
            raw = chain.solve_via_data(prob, data, warm_start=used, verbose=False, solver_opts=dict(opts))
            prob.unpack_results(raw, chain, inv)
        else:
            prob.solve(solver=solver, verbose=False, canon_backend=_CANON_BACKEND, **opts)
    except cp.error.SolverError as exc:  # cvxpy wraps solver crashes in SolverError
        return Status.SOLVER_ERROR, f"solver error: {exc}"
    return from_backend(CVXPY, str(prob.status)), ""


def _install_highs_start(prob, data, inv, warm: dict) -> bool:
    """Write a MIP start into the cvxpy solver cache in HiGHS column order (False: start not usable)."""
    import highspy

    n_col = int(np.asarray(data["c"]).size)
    offsets = None
    for item in reversed(inv):
        vo = getattr(item, "var_offsets", None)
        if isinstance(vo, dict) and all(v.id in vo for v in warm):
            offsets = vo
            break
    if offsets is None:
        return False
    x = np.zeros(n_col)
    filled = 0
    for var, val in warm.items():
        val = np.asarray(val, dtype=float).ravel(order="F")
        off = int(offsets[var.id])
        if val.size != var.size or off + val.size > n_col:
            return False
        x[off:off + val.size] = val
        filled += val.size
    if filled != n_col:  # cvxpy added columns we do not know; skip the start
        return False
    sol = highspy.HighsSolution()
    sol.col_value = x.tolist()
    sol.value_valid = True
    prob._solver_cache["HIGHS"] = (None, None, {"model_status": "kOptimal", "solution": sol})
    return True


def highs_extra(prob: cp.Problem):
    """HiGHS's info object of the last solve (None for other solvers)."""
    return getattr(prob.solver_stats, "extra_stats", None) if prob.solver_stats else None


def has_highs_incumbent(prob: cp.Problem) -> bool:
    """False when HiGHS stopped (e.g. at a limit) without a feasible point although cvxpy reports values."""
    extra = highs_extra(prob)
    return extra is None or getattr(extra, "primal_solution_status", _HIGHS_FEASIBLE) == _HIGHS_FEASIBLE


def rel_gap(objective: float, bound: float) -> float:
    """(bound - objective) / |objective| (HiGHS's definition); 0 if equal, inf if objective == 0."""
    if not (math.isfinite(objective) and math.isfinite(bound)):
        return math.inf
    diff = max(0.0, bound - objective)
    if diff <= 1e-12 * max(1.0, abs(objective)):
        return 0.0
    if objective == 0.0:
        return math.inf
    return diff / abs(objective)


def read_only(a, dtype=None) -> np.ndarray:
    """Read-only copy of ``a``."""
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr
