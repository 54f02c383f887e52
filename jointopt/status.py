"""One status vocabulary and the project's exceptions.

Infeasible, unreachable or time-limited results are *statuses* carried in records and shown in reports.
Only bad input (``CaseError``) and genuine solver crashes (``SolverError``) raise.
"""
from __future__ import annotations

import enum


class Status(str, enum.Enum):
    """Outcome of a planner or solver run (OMPL/cvxpy style)."""

    EXACT_SOLUTION = "exact_solution"  # planner: a channel that meets every rule was found
    OPTIMAL = "optimal"  # solver: optimal to tolerance
    OPTIMAL_INACCURATE = "optimal_inaccurate"
    TIME_LIMIT = "time_limit"  # planner or solver stopped by its time limit
    ITERATION_LIMIT = "iteration_limit"  # planner stopped by its iteration limit
    INFEASIBLE = "infeasible"  # no solution can exist (e.g. the start is invalid)
    INVALID_START = "invalid_start"  # the dwell segment itself collides or lacks clearance
    SOLVER_ERROR = "solver_error"

    @property
    def solved(self) -> bool:
        return self in (Status.EXACT_SOLUTION, Status.OPTIMAL, Status.OPTIMAL_INACCURATE)


class JointoptError(Exception):
    """Base class of every error jointopt raises on purpose."""


class CaseError(JointoptError):
    """Bad input: the message is one line naming the field and what was expected (exit code 2)."""


class OutputError(CaseError):
    """An output path jointopt must not write to (it would delete or overwrite a file jointopt did not write);
    exit code 2, like every other bad input."""


class SolverError(JointoptError):
    """A solver crashed (not: it found the problem infeasible)."""
