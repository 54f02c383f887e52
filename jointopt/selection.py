"""Dwell-time optimization (LP) and segment selection (MILP) for HDR brachytherapy.

This module holds the optimization models of jointopt:

* :func:`optimize_dwell_times` -- the IPSA-style piecewise-linear penalty model
  for a fixed layout written as a linear program (Alterovitz et al., Med Phys
  33(11), 2006, "Optimization of HDR brachytherapy dose distributions using
  linear programming with penalty costs"), with an optional Baltas-style
  dwell-time modulation restriction (DTMR) in its linear (absolute value) form.
* :func:`select_segments` -- an IPIP-style dose-volume model (Siauw et al.,
  Med Phys 38(10), 2011, "IPIP: A new approach to inverse planning for HDR
  brachytherapy by directly optimizing dosimetric indices") extended with
  binary segment (channel) selection variables, conflicts, budgets and hard
  OAR dose-volume (D2cc) constraints, written as a MILP; plus its LP
  relaxation (``relaxation=True``).
* :func:`optimize_dwell_times_dv` -- the same dose-volume model with every
  segment fixed: a dwell-time optimizer with hard OAR D2cc limits, used to
  compare two layouts like with like.
* :func:`select_segments_set_cover` -- a purely combinatorial set-cover /
  maximum-coverage MILP over marked voxels.

Conventions
-----------
* Dose-rate matrices ``dose_rate_gy_per_s`` have shape ``(m, n)``: rows are
  dose points, columns are dwell positions, entries in Gy/s (>= 0).  The dose
  at the points is ``dose_gy = dose_rate_gy_per_s @ dwell_times_s``.
* Point weights are volumes in cm3 (``point_volumes_cm3``, shape ``(m,)``).
* Dwell times are in seconds, ``>= 0``.
* Solvers are chosen by name: ``"HIGHS"`` (LP and MILP) or ``"CLARABEL"``
  (LP only, interior point / conic).  Asking CLARABEL for a MILP raises
  ``ValueError`` naming the MIP-capable solvers; it never relaxes silently.
* Results are frozen, slotted dataclasses holding read-only numpy arrays.
* Status vocabulary (``STATUSES``): ``"optimal"``, ``"optimal_inaccurate"``,
  ``"time_limit"`` (any solver work limit: time or iterations),
  ``"infeasible"``, ``"unbounded"``, ``"solver_error"``.  Infeasibility,
  inaccuracy and limits are statuses in the result, never exceptions; only
  bad arguments raise ``ValueError``.
* ``solve_time_s`` in every result is the wall-clock time of the whole call
  (validation + model build + cvxpy compilation + solver).
* Nothing is printed.  HiGHS prints a one-line banner the first time a
  ``highspy.Highs`` object is created in a process, before any option can be
  set; this module creates that first object once with stdout redirected at
  the file-descriptor level (see ``_silence_highs_banner``).

Solver quirks found while writing this module (cvxpy 1.9.3, HiGHS 1.16,
Clarabel 0.11):

* cvxpy maps HiGHS ``kTimeLimit`` (and iteration/solution limits) to
  ``user_limit``, which cvxpy counts as "solution present" even when HiGHS
  has no incumbent; we check ``HighsInfo.primal_solution_status == 2``
  (feasible) before trusting the values.
* cvxpy's HiGHS interface ignores ``Variable.value`` as a MIP start; it only
  re-uses the previous solution from ``Problem._solver_cache``.  We supply a
  MIP start by compiling once (``get_problem_data``), writing a
  ``highspy.HighsSolution`` into that cache in cvxpy's column order (taken
  from the ``ConeMatrixStuffing`` inverse data), then calling
  ``SolvingChain.solve_via_data`` / ``Problem.unpack_results`` -- exactly the
  path of ``Problem.solve`` without compiling twice.
* HiGHS options are passed through cvxpy as keyword arguments:
  ``time_limit`` (s) and ``mip_rel_gap``; options whose names clash with
  cvxpy keywords (e.g. ``solver``) must go in ``highs_options={...}``.
* For dense dose matrices the simplex basis size is the number of rows, so
  the primal penalty LP (one row per dose point) is slow in HiGHS; its LP
  dual has one row per dwell position and solves 5-10x faster.  With
  ``formulation="auto"`` HIGHS solves the dual and reads the dwell times from
  its row duals; CLARABEL solves the primal (it was not faster on the dual).
* cvxpy emits ``UserWarning("Solution may be inaccurate...")`` on limits; the
  status already says so and the project's pytest turns warnings into
  errors, so solver calls run under ``warnings.catch_warnings``.
* ``canon_backend="SCIPY"`` compiles dense dose matrices ~1.7x faster than
  cvxpy's default backend (20 000 x 500: 10 s instead of 17.5 s).
* Calling ``get_problem_data`` for CLARABEL without ``solver_opts`` makes
  ``unpack_results`` fail (``TypeError: argument of type 'NoneType'``); pass
  the options to ``get_problem_data`` too.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import scipy.sparse as sp

import cvxpy as cp

__all__ = [
    "InputError",
    "STATUSES",
    "LP_SOLVERS",
    "MIP_SOLVERS",
    "Structure",
    "LPWeights",
    "SelectionOptions",
    "DwellTimeResult",
    "SelectionResult",
    "SetCoverResult",
    "optimize_dwell_times",
    "lp_penalty_objective",
    "select_segments",
    "optimize_dwell_times_dv",
    "select_segments_set_cover",
    "subsample_structure",
]

try:  # the project's bad-input exception, if present
    from jointopt.status import CaseError as _CaseError
except Exception:  # pragma: no cover - standalone use
    class _CaseError(Exception):
        """Fallback base when jointopt.status is unavailable."""


class InputError(_CaseError, ValueError):
    """Bad argument.  A ``ValueError`` (and ``jointopt.status.CaseError``)."""


#: Status vocabulary shared by every result of this module (plain ``str``; the
#: values coincide with ``jointopt.status.Status`` where that enum has them).
STATUSES = (
    "optimal",
    "optimal_inaccurate",
    "time_limit",
    "infeasible",
    "unbounded",
    "solver_error",
)
#: Solvers accepted for linear programs.
LP_SOLVERS = ("HIGHS", "CLARABEL")
#: Solvers accepted for mixed-integer linear programs.
MIP_SOLVERS = ("HIGHS",)

# cvxpy status -> module status.  "infeasible_or_unbounded" is reported as
# "infeasible": every model here has an objective bounded by construction.
_CVXPY_STATUS = {
    "optimal": "optimal",
    "optimal_inaccurate": "optimal_inaccurate",
    "infeasible": "infeasible",
    "infeasible_inaccurate": "infeasible",
    "unbounded": "unbounded",
    "unbounded_inaccurate": "unbounded",
    "infeasible_or_unbounded": "infeasible",
    "user_limit": "time_limit",
    "solver_error": "solver_error",
}

# cvxpy's SciPy canonicalization backend compiles dense dose matrices ~1.7x faster than
# the default C++ one (20 000 x 500: 10 s instead of 17.5 s).
_CANON_BACKEND = "SCIPY"

_HIGHS_FEASIBLE = 2  # HighsInfo.primal_solution_status: 0 none, 1 infeasible, 2 feasible


# --------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------

_BANNER_LOCK = threading.Lock()
_BANNER_DONE = False


def _silence_highs_banner() -> None:
    """Create the process's first ``highspy.Highs`` with stdout muted.

    HiGHS prints its version banner on the first construction of a ``Highs``
    object in a process, before any option (``output_flag``) can be set.
    Redirecting file descriptor 1 for that single construction keeps the
    library silent.  Runs at most once per process.
    """
    global _BANNER_DONE
    if _BANNER_DONE:
        return
    with _BANNER_LOCK:
        if _BANNER_DONE:
            return
        try:
            import highspy
        except ImportError:  # pragma: no cover - highspy is a dependency
            _BANNER_DONE = True
            return
        try:
            sys.stdout.flush()
        except Exception:  # pragma: no cover
            pass
        saved = None
        devnull = None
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


def _ro(a, dtype=None) -> np.ndarray:
    """Read-only copy of ``a``."""
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


def _ro_view(a, dtype=np.float64) -> np.ndarray:
    """Read-only view (no copy when ``a`` already has ``dtype``)."""
    arr = np.asarray(a, dtype=dtype).view()
    arr.setflags(write=False)
    return arr


def _check_solver(solver: str, *, mip: bool) -> str:
    if not isinstance(solver, str):
        raise InputError(f"solver must be a string in {LP_SOLVERS}, got {solver!r}")
    name = solver.upper()
    if name not in LP_SOLVERS:
        raise InputError(f"solver must be one of {LP_SOLVERS}, got {solver!r}")
    if mip and name not in MIP_SOLVERS:
        raise InputError(
            f"solver {name!r} cannot solve mixed-integer programs; "
            f"MIP-capable solvers: {', '.join(MIP_SOLVERS)}. "
            "Pass relaxation=True to solve the LP relaxation with it instead."
        )
    return name


def _check_positive(name: str, value, *, allow_zero: bool = False, allow_none: bool = False):
    if value is None:
        if allow_none:
            return None
        raise InputError(f"{name} is required")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        cond = ">= 0" if allow_zero else "> 0"
        raise InputError(f"{name} must be finite and {cond}, got {value!r}")
    return v


def _index_array(name: str, values, upper: int) -> np.ndarray:
    """1-D int64 array of indices in [0, upper)."""
    if values is None:
        return np.zeros(0, dtype=np.int64)
    try:
        arr = np.asarray(values)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a 1-D sequence of integers") from None
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name} must contain integers, got dtype {arr.dtype}")
    if arr.ndim != 1:
        raise InputError(f"{name} must be a 1-D sequence of integers, got shape {arr.shape}")
    out = arr.astype(np.int64).ravel()
    if out.min() < 0 or out.max() >= upper:
        raise InputError(f"{name} contains indices outside [0, {upper}): "
                         f"{out[(out < 0) | (out >= upper)][:5].tolist()}")
    return out


def _pairs_array(name: str, pairs, upper: int) -> np.ndarray:
    """(P, 2) int64 array of pairs of distinct indices in [0, upper)."""
    if pairs is None:
        return np.zeros((0, 2), dtype=np.int64)
    arr = np.asarray(pairs)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(f"{name} must have shape (P, 2), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"{name} must contain integers, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if arr.min() < 0 or arr.max() >= upper:
        raise InputError(f"{name} contains indices outside [0, {upper})")
    if np.any(arr[:, 0] == arr[:, 1]):
        raise InputError(f"{name} contains a pair (i, i) of identical indices")
    return arr


def _map_status(cvxpy_status) -> str:
    return _CVXPY_STATUS.get(str(cvxpy_status), "solver_error")


def _solver_kwargs(solver: str, time_limit_s, mip_rel_gap=None) -> dict:
    opts: dict = {}
    if solver == "HIGHS":
        if time_limit_s is not None:
            opts["time_limit"] = float(time_limit_s)
        if mip_rel_gap is not None:
            opts["mip_rel_gap"] = float(mip_rel_gap)
    elif solver == "CLARABEL":
        if time_limit_s is not None:
            opts["time_limit"] = float(time_limit_s)
    return opts


def _solve(prob: cp.Problem, solver: str, opts: dict, warm: dict | None = None):
    """Solve ``prob``; returns (status, message).  Never raises on solver failure.

    ``warm`` maps cvxpy Variables to value arrays: a full MIP start for HiGHS.
    """
    if solver == "HIGHS":
        _silence_highs_banner()
    with warnings.catch_warnings():
        # cvxpy warns "Solution may be inaccurate" on limits; the status says it
        warnings.simplefilter("ignore")
        return _solve_inner(prob, solver, opts, warm)


def _solve_inner(prob, solver, opts, warm):
    try:
        if warm:
            data, chain, inv = prob.get_problem_data(solver, canon_backend=_CANON_BACKEND,
                                                     solver_opts=dict(opts))
            used = _install_highs_start(prob, data, inv, warm)
            raw = chain.solve_via_data(prob, data, warm_start=used, verbose=False,
                                       solver_opts=dict(opts))
            prob.unpack_results(raw, chain, inv)
        else:
            prob.solve(solver=solver, verbose=False, canon_backend=_CANON_BACKEND, **opts)
    except cp.error.SolverError as exc:  # cvxpy wraps solver crashes in SolverError
        return "solver_error", f"solver error: {exc}"
    return _map_status(prob.status), ""


def _install_highs_start(prob, data, inv, warm: dict) -> bool:
    """Write a MIP start into the cvxpy solver cache in HiGHS column order."""
    try:
        import highspy
    except ImportError:  # pragma: no cover
        return False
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


def _rel_gap(objective: float, bound: float) -> float:
    """(bound - objective) / |objective| (HiGHS's definition); 0 if equal, inf if objective == 0."""
    if not (math.isfinite(objective) and math.isfinite(bound)):
        return math.inf
    diff = max(0.0, bound - objective)
    if diff <= 1e-12 * max(1.0, abs(objective)):
        return 0.0
    if objective == 0.0:
        return math.inf
    return diff / abs(objective)


# --------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: identity equality
class Structure:
    """A target or organ at risk sampled by dose points.

    Attributes
    ----------
    kind : {"target", "oar"}
    dose_rate_gy_per_s : ndarray, shape (m, n)
        Dose rate at each of the m points from each of the n dwell positions
        (Gy/s per unit dwell time), finite and >= 0.  Stored as a read-only
        float64 view (no copy if already float64; the caller's array flags are
        untouched).  m may be 0.
    point_volumes_cm3 : ndarray, shape (m,)
        Volume represented by each point (cm3), finite and >= 0.  If m > 0 the
        sum must be > 0.
    prescription_gy : float or None
        Targets only (required, > 0): prescribed dose.
    limit_gy : float or None
        OARs only (required, >= 0).  In :func:`optimize_dwell_times` the
        penalty threshold (dose above it is penalized).  In
        :func:`select_segments` the hard dose-volume limit: at most
        ``allowance_cm3`` of the OAR may receive more than ``limit_gy``, i.e.
        ``D2cc <= limit_gy`` with the default allowance (the "d2cc limit").
    allowance_cm3 : float
        OARs, MILP only: volume allowed above ``limit_gy``.  Default 2.0 cm3.
    name : str
        Used in error messages only.

    Use :meth:`target` and :meth:`oar` to construct.
    """

    kind: str
    dose_rate_gy_per_s: np.ndarray
    point_volumes_cm3: np.ndarray
    prescription_gy: float | None = None
    limit_gy: float | None = None
    allowance_cm3: float = 2.0
    name: str = ""

    def __post_init__(self):
        label = f"Structure {self.name!r}" if self.name else "Structure"
        if self.kind not in ("target", "oar"):
            raise InputError(f"{label}: kind must be 'target' or 'oar', got {self.kind!r}")
        try:
            mat = _ro_view(self.dose_rate_gy_per_s)
        except (TypeError, ValueError):
            raise InputError(f"{label}: dose_rate_gy_per_s must be a numeric array") from None
        if mat.ndim != 2:
            raise InputError(
                f"{label}: dose_rate_gy_per_s must be 2-D with shape (m points, n dwells), "
                f"got shape {mat.shape}")
        if mat.size and not np.isfinite(mat).all():
            raise InputError(f"{label}: dose_rate_gy_per_s contains NaN or inf")
        if mat.size and mat.min() < 0:
            raise InputError(f"{label}: dose_rate_gy_per_s must be >= 0 (Gy/s)")
        try:
            vol = _ro_view(self.point_volumes_cm3)
        except (TypeError, ValueError):
            raise InputError(f"{label}: point_volumes_cm3 must be a numeric array") from None
        if vol.ndim != 1 or vol.shape[0] != mat.shape[0]:
            raise InputError(
                f"{label}: point_volumes_cm3 must have shape ({mat.shape[0]},) to match "
                f"dose_rate_gy_per_s {mat.shape}, got shape {vol.shape}")
        if vol.size and (not np.isfinite(vol).all() or vol.min() < 0):
            raise InputError(f"{label}: point_volumes_cm3 must be finite and >= 0")
        if vol.size and vol.sum() <= 0:
            raise InputError(f"{label}: point_volumes_cm3 must sum to > 0")
        object.__setattr__(self, "dose_rate_gy_per_s", mat)
        object.__setattr__(self, "point_volumes_cm3", vol)
        if self.kind == "target":
            p = _check_positive(f"{label}: prescription_gy", self.prescription_gy)
            object.__setattr__(self, "prescription_gy", p)
        else:
            lim = _check_positive(f"{label}: limit_gy", self.limit_gy, allow_zero=True)
            object.__setattr__(self, "limit_gy", lim)
        alw = _check_positive(f"{label}: allowance_cm3", self.allowance_cm3, allow_zero=True)
        object.__setattr__(self, "allowance_cm3", alw)

    @classmethod
    def target(cls, dose_rate_gy_per_s, point_volumes_cm3, prescription_gy, *,
               name: str = "target") -> "Structure":
        """Target structure with prescription ``prescription_gy`` (Gy)."""
        return cls("target", dose_rate_gy_per_s, point_volumes_cm3,
                   prescription_gy=prescription_gy, name=name)

    @classmethod
    def oar(cls, dose_rate_gy_per_s, point_volumes_cm3, limit_gy, *,
            allowance_cm3: float = 2.0, name: str = "oar") -> "Structure":
        """OAR with dose limit ``limit_gy`` (Gy; the D2cc limit in the MILP)."""
        return cls("oar", dose_rate_gy_per_s, point_volumes_cm3, limit_gy=limit_gy,
                   allowance_cm3=allowance_cm3, name=name)

    @property
    def n_points(self) -> int:
        return int(self.dose_rate_gy_per_s.shape[0])

    @property
    def n_dwells(self) -> int:
        return int(self.dose_rate_gy_per_s.shape[1])

    @property
    def volume_cm3(self) -> float:
        return float(self.point_volumes_cm3.sum())


def subsample_structure(structure: Structure, max_points: int, *, seed: int = 0) -> Structure:
    """Deterministic random subset of at most ``max_points`` points.

    The kept points' volumes are rescaled so the structure volume is
    unchanged (each kept point stands for more volume).  Returns
    ``structure`` itself when it already has ``<= max_points`` points.  Use it
    to keep the number of MILP indicators (one per target point) tractable.
    """
    if not isinstance(structure, Structure):
        raise InputError("structure must be a Structure")
    if isinstance(max_points, bool) or not isinstance(max_points, (int, np.integer)) \
            or max_points < 1:
        raise InputError(f"max_points must be an integer >= 1, got {max_points!r}")
    m = structure.n_points
    if m <= max_points:
        return structure
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(m, size=int(max_points), replace=False))
    vol = structure.point_volumes_cm3[idx]
    total, kept = structure.volume_cm3, float(vol.sum())
    if kept <= 0:  # picked only zero-volume points: spread the volume evenly
        vol = np.full(idx.size, total / idx.size)
    else:
        vol = vol * (total / kept)
    return Structure(structure.kind, structure.dose_rate_gy_per_s[idx], vol,
                     prescription_gy=structure.prescription_gy, limit_gy=structure.limit_gy,
                     allowance_cm3=structure.allowance_cm3, name=structure.name)


def _check_structures(name: str, structures, *, kind: str | None = None,
                      n_dwells: int | None = None) -> tuple[list[Structure], int | None]:
    if isinstance(structures, Structure):
        raise InputError(f"{name} must be a sequence of Structure, got a single Structure")
    try:
        items = list(structures)
    except TypeError:
        raise InputError(f"{name} must be a sequence of Structure") from None
    n = n_dwells
    for k, s in enumerate(items):
        if not isinstance(s, Structure):
            raise InputError(f"{name}[{k}] must be a Structure, got {type(s).__name__}")
        if kind is not None and s.kind != kind:
            raise InputError(f"{name}[{k}] must have kind {kind!r}, got {s.kind!r}")
        if n is None:
            n = s.n_dwells
        elif s.n_dwells != n:
            raise InputError(
                f"{name}[{k}].dose_rate_gy_per_s has {s.n_dwells} columns (dwells), "
                f"expected {n}")
    return items, n


# --------------------------------------------------------------------------
# 1. dwell times by linear programming
# --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class LPWeights:
    """Weights of the piecewise-linear penalty LP (all >= 0).

    Objective (minimized, Gy; a volume-weighted mean dose deviation)::

        sum_targets 1/V_k sum_i vol_i [ w_target_under * (p_k - d_i)^+
                                      + w_target_over  * (d_i - max_factor p_k)^+ ]
      + sum_oars    1/V_k sum_i vol_i   w_oar_over     * (d_i - limit_k)^+
      + w_modulation * mean_{(i,j) in pairs} |t_i - t_j|

    with ``d = dose_rate_gy_per_s @ t`` (Gy) and ``V_k`` the structure volume
    (so structure size does not dominate).  ``w_modulation`` is in Gy/s.

    Defaults: ``w_target_under=1.0``, ``w_target_over=0.5``,
    ``w_oar_over=1.0``, ``w_modulation=0.05``, ``max_factor=1.5``.
    """

    w_target_under: float = 1.0
    w_target_over: float = 0.5
    w_oar_over: float = 1.0
    w_modulation: float = 0.05
    max_factor: float = 1.5

    def __post_init__(self):
        for f in ("w_target_under", "w_target_over", "w_oar_over", "w_modulation"):
            object.__setattr__(self, f, _check_positive(f"LPWeights.{f}", getattr(self, f),
                                                        allow_zero=True))
        mf = _check_positive("LPWeights.max_factor", self.max_factor)
        if mf < 1.0:
            raise InputError(f"LPWeights.max_factor must be >= 1, got {self.max_factor!r}")
        object.__setattr__(self, "max_factor", mf)


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: identity equality
class DwellTimeResult:
    """Result of :func:`optimize_dwell_times`.

    dwell_times_s : read-only ndarray (n,) or None
        Optimal dwell times (s), clipped to ``[0, max_dwell_time_s]`` against
        solver round-off.  None when no point is available (infeasible,
        solver error, limit without a point).
    status : str in STATUSES
    objective : float
        Penalty objective (see :class:`LPWeights`) recomputed in float64 from
        ``dwell_times_s``; nan when ``dwell_times_s`` is None.
    solver : str
    solve_time_s : float
        Wall-clock time of the whole call (build + compile + solve).
    message : str
        Extra information ("" when nothing to report).
    """

    dwell_times_s: np.ndarray | None
    status: str
    objective: float
    solver: str
    solve_time_s: float
    message: str = ""


def lp_penalty_objective(structures: Sequence[Structure], dwell_times_s, *,
                         modulation_pairs=None, weights: LPWeights = LPWeights()) -> float:
    """Evaluate the :func:`optimize_dwell_times` objective at ``dwell_times_s`` (s).

    Same conventions as :func:`optimize_dwell_times`; empty structures add 0.
    """
    items, n = _check_structures("structures", structures)
    t = np.asarray(dwell_times_s, dtype=float)
    if t.ndim != 1 or (n is not None and t.shape[0] != n):
        raise InputError(f"dwell_times_s must have shape ({n},), got {t.shape}")
    pairs = _pairs_array("modulation_pairs", modulation_pairs, t.shape[0])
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


def optimize_dwell_times(
    structures: Sequence[Structure],
    *,
    modulation_pairs=None,
    max_dwell_time_s: float | None = None,
    weights: LPWeights = LPWeights(),
    solver: str = "HIGHS",
    formulation: str = "auto",
    time_limit_s: float | None = None,
    n_dwells: int | None = None,
) -> DwellTimeResult:
    """Dwell times of a fixed layout by the IPSA-style penalty LP.

    Model (Alterovitz et al. 2006): variables ``t >= 0`` (n,) in seconds
    (``t <= max_dwell_time_s`` if given) and one slack per penalized point
    and side; objective as documented in :class:`LPWeights` (minimized).
    The LP is always feasible (``t = 0``).

    Parameters
    ----------
    structures : sequence of Structure
        Targets use ``prescription_gy``, OARs use ``limit_gy``.  All
        dose-rate matrices must have the same number n of columns.
        Structures with 0 points are skipped.
    modulation_pairs : array-like (P, 2) of int, optional
        Pairs (i, j) of neighbouring dwells in a channel; adds
        ``w_modulation * mean |t_i - t_j|`` (DTMR, linear form).
    max_dwell_time_s : float, optional
        Upper bound on every dwell time (s).  Default: none.
    weights : LPWeights
        Penalty weights (defaults documented there).
    solver : {"HIGHS", "CLARABEL"}
    formulation : {"auto", "primal", "dual"}
        "primal": the penalty LP as written (one row per penalized point
        side).  "dual": its LP dual (one row per dwell); the dwell times are
        the duals of those rows.  "auto" (default) = "dual" for HIGHS (simplex
        works on an n-row basis; 5-10x faster for dense matrices),
        "primal" for CLARABEL.
    time_limit_s : float, optional
        Solver time limit (s); default none.  On a limit the (clipped) point
        the solver returns is reported with status "time_limit" if any.
    n_dwells : int, optional
        Number of dwells; only needed when ``structures`` is empty.

    Returns
    -------
    DwellTimeResult

    Degenerate inputs (documented choices, no solver call):

    * n = 0 dwells: trivial result, status "optimal", ``dwell_times_s`` an
      empty array, objective = penalty of zero dose.
    * all-zero dose columns that are in no modulation pair are removed from
      the model and get ``t = 0`` (dose and objective do not depend on them).
    * no penalized point (no structures / all empty / zero weights) and all
      remaining columns free: ``t = 0``, status "optimal".

    Measured (2 cores, dense matrices, phantom of
    tests/test_selection.py::phantom_case, with modulation pairs):
    4000 target + 1000 OAR points x 300 dwells: HIGHS 7.5 s, CLARABEL 17 s;
    15000 + 5000 points x 500 dwells: HIGHS 80-100 s (cvxpy compile ~10 s
    with the SciPy backend, dual simplex 60-80 s).  The HiGHS primal
    formulation is 5x slower at 5000 + 2000 x 300 (54 s vs 10 s).
    """
    t_start = time.perf_counter()
    name = _check_solver(solver, mip=False)
    if formulation not in ("auto", "primal", "dual"):
        raise InputError(f"formulation must be 'auto', 'primal' or 'dual', got {formulation!r}")
    if not isinstance(weights, LPWeights):
        raise InputError("weights must be an LPWeights instance")
    if n_dwells is not None and (isinstance(n_dwells, bool)
                                 or not isinstance(n_dwells, (int, np.integer)) or n_dwells < 0):
        raise InputError(f"n_dwells must be an integer >= 0, got {n_dwells!r}")
    items, n = _check_structures("structures", structures,
                                 n_dwells=None if n_dwells is None else int(n_dwells))
    if n is None:
        raise InputError("structures is empty: pass n_dwells to give the number of dwells")
    t_max = _check_positive("max_dwell_time_s", max_dwell_time_s, allow_none=True)
    time_limit_s = _check_positive("time_limit_s", time_limit_s, allow_none=True)
    pairs = _pairs_array("modulation_pairs", modulation_pairs, n)
    if weights.w_modulation == 0:
        pairs = pairs[:0]
    form = formulation if formulation != "auto" else ("dual" if name == "HIGHS" else "primal")

    def done(t, status, msg=""):
        if t is None:
            obj = math.nan
        else:
            obj = lp_penalty_objective(items, t, modulation_pairs=pairs, weights=weights)
            t = _ro(t, np.float64)
        return DwellTimeResult(t, status, float(obj), name, time.perf_counter() - t_start, msg)

    if n == 0:
        return done(np.zeros(0), "optimal", "n_dwells == 0: trivial solution (no variables)")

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
        return done(np.zeros(n), "optimal",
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

    opts = _solver_kwargs(name, time_limit_s)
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
        status, msg = _solve(prob, name, opts)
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
        status, msg = _solve(prob, name, opts)
        t_act = t.value

    if status in ("optimal", "optimal_inaccurate", "time_limit") and t_act is not None:
        t_full = np.zeros(n)
        t_full[act_idx] = np.clip(np.asarray(t_act, dtype=float).ravel(), 0.0,
                                  math.inf if t_max is None else t_max)
        if not np.isfinite(t_full).all():
            return done(None, "solver_error", "solver returned non-finite dwell times")
        return done(t_full, status, msg)
    if status == "time_limit" and not msg:
        msg = "limit reached without a solution point"
    return done(None, status, msg)


# --------------------------------------------------------------------------
# 2. segment selection MILP (IPIP-style dose-volume model)
# --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SelectionOptions:
    """Options of :func:`select_segments` / :func:`optimize_dwell_times_dv`.

    epsilon_time : float, default 1e-5
        Penalty per ``max_dwell_time_s`` of total dwell time: the objective
        subtracts ``epsilon_time * sum(t) / max_dwell_time_s``.
    epsilon_channel : float, default 1e-3
        Penalty per selected segment (objective subtracts
        ``epsilon_channel * sum(y)``); a segment must add more than this
        V100 fraction to be chosen.  Keep it above ``mip_rel_gap`` (times the
        objective, ~1) so a superfluous segment cannot survive the gap test.
    target_weighting : {"volume", "mean"}, default "volume"
        "volume": V100 term = pooled covered volume / total target volume;
        "mean": the mean over targets of each target's V100 fraction.
    v150_factor : float, default 1.5
        Dose factor of the optional V150 cap.
    time_limit_s : float, default 60.0
        Time limit of the whole call, s: the LP relaxation gets at most half
        of it, the MIP-start dwell-time LP a quarter, the MILP the remainder
        (but at least 10 %), so the call may overrun by compile time and at
        most ~10 % of the limit.
    mip_rel_gap : float, default 5e-4
        HiGHS relative MIP gap |primal - dual| / |primal| for termination
        (HiGHS also applies its own absolute gap, 1e-6).
    compute_lp_bound : bool, default False
        Solve the LP relaxation first even without ``warm_start_from_lp``.
        Whenever the relaxation is solved its value is stored in ``lp_bound``
        and combined with HiGHS's dual bound (the smaller is reported).
    lp_bound_solver : {"HIGHS", "CLARABEL"}, default "HIGHS"
    warm_start_from_lp : bool, default True
        Round the LP relaxation into a MIP start (implies solving it): segments
        greedily by relaxed ``y`` (respecting fixed / forbidden / conflicts /
        budget), dwell times from the penalty LP (:func:`optimize_dwell_times`,
        default weights) on the chosen segments, scaled down until the D2cc
        and V150 constraints hold.  Ignored when an explicit warm start is
        given.  Measured on 2000 target x 1500 OAR points x 300 dwells x 60
        candidates: HiGHS alone holds only its trivial incumbent (V100 0.42)
        after 30 s; with this start the 30 s incumbent has V100 0.84.
    threshold_margin : float, default 1e-6
        Relative safety margin on every dose threshold of the model:
        ``v_j = 1`` requires ``dose >= p (1 + margin)``, ``u_j = 0`` requires
        ``dose <= L (1 - margin)`` (same for V150).  Without it the solver's
        feasibility tolerance (~1e-7 Gy) leaves many points at ``p - 1e-9``
        Gy, which a strict ``dose >= p`` evaluation counts as uncovered
        (measured: 1.8 % of V100 lost on a 500-point case).
    """

    epsilon_time: float = 1e-5
    epsilon_channel: float = 1e-3
    target_weighting: str = "volume"
    v150_factor: float = 1.5
    time_limit_s: float = 60.0
    mip_rel_gap: float = 5e-4
    compute_lp_bound: bool = False
    lp_bound_solver: str = "HIGHS"
    warm_start_from_lp: bool = True
    threshold_margin: float = 1e-6

    def __post_init__(self):
        object.__setattr__(self, "epsilon_time", _check_positive(
            "SelectionOptions.epsilon_time", self.epsilon_time, allow_zero=True))
        object.__setattr__(self, "epsilon_channel", _check_positive(
            "SelectionOptions.epsilon_channel", self.epsilon_channel, allow_zero=True))
        if self.target_weighting not in ("volume", "mean"):
            raise InputError("SelectionOptions.target_weighting must be 'volume' or 'mean', "
                             f"got {self.target_weighting!r}")
        f = _check_positive("SelectionOptions.v150_factor", self.v150_factor)
        if f < 1:
            raise InputError(f"SelectionOptions.v150_factor must be >= 1, got {f}")
        object.__setattr__(self, "v150_factor", f)
        object.__setattr__(self, "time_limit_s", _check_positive(
            "SelectionOptions.time_limit_s", self.time_limit_s))
        object.__setattr__(self, "mip_rel_gap", _check_positive(
            "SelectionOptions.mip_rel_gap", self.mip_rel_gap, allow_zero=True))
        object.__setattr__(self, "lp_bound_solver",
                           _check_solver(self.lp_bound_solver, mip=False))
        tm = _check_positive("SelectionOptions.threshold_margin", self.threshold_margin,
                             allow_zero=True)
        if tm >= 0.1:
            raise InputError(f"SelectionOptions.threshold_margin must be < 0.1, got {tm}")
        object.__setattr__(self, "threshold_margin", tm)


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: identity equality
class SelectionResult:
    """Result of :func:`select_segments` (and :func:`optimize_dwell_times_dv`).

    selected : read-only int ndarray or None
        Indices of the chosen candidate segments (y > 0.5), ascending.
    dwell_times_s : read-only ndarray (n,) or None
        Dwell times (s); 0 outside the chosen segments.
    status : str in STATUSES
        "time_limit" with values = HiGHS's incumbent at the limit; with
        ``selected is None`` if it had none.
    objective : float
        Model objective (maximized): V100 term - time penalty - channel
        penalty (see :func:`select_segments`).  nan without a solution.
    bound : float
        Valid upper bound on the MILP objective: min(HiGHS dual bound, LP
        relaxation value if computed), never below ``objective``.  For a
        relaxation solve: the relaxation value.
    gap : float
        (bound - objective) / |objective| (inf if objective is 0 and bound
        larger; nan without a solution).
    solver : str
    solve_time_s : float
        Wall-clock time of the whole call, LP bound solve included.
    v100_fraction : read-only ndarray (n_targets,)
        Per target, sum(vol_j v_j) / V_target from the model indicators (the
        subsampled points passed in); nan for a target without points or
        without a solution.  Recompute from the dose for the full target.
    n_binaries : int
        Binary variables in the model after presolve-like reductions (0 for a
        relaxation solve, which has none).
    segment_values : read-only ndarray (n_segments,) or None
        The ``y`` values: 0/1 for the MILP, fractional for the relaxation.
    lp_bound : float
        LP relaxation value (nan if not computed).
    message : str
    """

    selected: np.ndarray | None
    dwell_times_s: np.ndarray | None
    status: str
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


def _topk_rowsum(R: np.ndarray, k: int) -> np.ndarray:
    """Sum of the k largest entries of each row of R (m, S)."""
    m, S = R.shape
    if k <= 0 or S == 0:
        return np.zeros(m)
    if k >= S:
        return R.sum(axis=1)
    part = np.partition(R, S - k, axis=1)
    return part[:, S - k:].sum(axis=1)


class _SelectionModel:
    """Validated data and reductions for the selection MILP / LP."""

    def __init__(self, targets, oars, segments, *, max_dwell_time_s, max_channels,
                 entry_capacity, conflicts, v150_max_fraction, fixed_segments,
                 forbidden_segments, options):
        self.targets, n1 = _check_structures("targets", targets, kind="target")
        self.oars, n = _check_structures("oars", oars, kind="oar", n_dwells=n1)
        if n is None:
            raise InputError("targets and oars are both empty: nothing to plan")
        self.n = n
        self.options = options
        self.t_max = _check_positive("max_dwell_time_s", max_dwell_time_s)
        if isinstance(segments, np.ndarray) and segments.ndim == 1 and segments.dtype != object:
            raise InputError("segments must be a sequence of integer index arrays, "
                             "got a flat array")
        try:
            seg_list = list(segments)
        except TypeError:
            raise InputError("segments must be a sequence of integer index arrays") from None
        self.S = S = len(seg_list)
        seg_of = np.full(n, -1, dtype=np.int64)
        self.segments = []
        for s, idx in enumerate(seg_list):
            arr = _index_array(f"segments[{s}]", idx, n)
            if np.unique(arr).size != arr.size:
                raise InputError(f"segments[{s}] lists a dwell column twice")
            clash = arr[seg_of[arr] >= 0]
            if clash.size:
                raise InputError(
                    f"segments[{s}] shares dwell columns {clash[:5].tolist()} with "
                    f"segments[{int(seg_of[clash[0]])}]; segments must be disjoint")
            seg_of[arr] = s
            self.segments.append(arr)
        self.seg_of = seg_of
        self.conflicts = _pairs_array("conflicts", conflicts, S)
        budget = S
        for nm, val in (("max_channels", max_channels), ("entry_capacity", entry_capacity)):
            if val is None:
                continue
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 0:
                raise InputError(f"{nm} must be an integer >= 0 or None, got {val!r}")
            budget = min(budget, int(val))
        self.budget = budget
        if v150_max_fraction is not None:
            v = _check_positive("v150_max_fraction", v150_max_fraction, allow_zero=True)
            if v > 1:
                raise InputError(f"v150_max_fraction must be in [0, 1], got {v150_max_fraction!r}")
            v150_max_fraction = v
        self.v150 = v150_max_fraction
        self.fixed = np.unique(_index_array("fixed_segments", fixed_segments, S))
        self.forbidden = np.unique(_index_array("forbidden_segments", forbidden_segments, S))
        if S == 0 and (self.fixed.size or self.forbidden.size or self.conflicts.shape[0]):
            raise InputError("fixed_segments / forbidden_segments / conflicts given but "
                             "there are no segments")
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

        alpha = 1.0
        if not ok(1.0):
            lo, hi = 0.0, 1.0
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if ok(mid) else (lo, mid)
            alpha = lo
        t = alpha * t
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

        :func:`optimize_dwell_times` (default LPWeights, OAR limits as penalty
        thresholds, HIGHS) on the selected segments' columns; used to complete
        a MIP start.  Falls back to zeros if that LP fails.
        """
        t = np.zeros(self.act_idx.size)
        on = np.isin(self.act_seg, np.asarray(selected, dtype=np.int64))
        if not on.any():
            return t
        cols = self.act_idx[on]
        structs = [Structure(s.kind, s.dose_rate_gy_per_s[:, cols], s.point_volumes_cm3,
                             prescription_gy=s.prescription_gy, limit_gy=s.limit_gy,
                             allowance_cm3=s.allowance_cm3, name=s.name)
                   for s in self.targets + self.oars]
        res = optimize_dwell_times(structs, max_dwell_time_s=self.t_max, solver="HIGHS",
                                   time_limit_s=0.25 * self.options.time_limit_s,
                                   n_dwells=cols.size)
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


def select_segments(
    targets: Sequence[Structure],
    oars: Sequence[Structure],
    segments: Sequence,
    *,
    max_dwell_time_s: float,
    conflicts=(),
    max_channels: int | None = None,
    entry_capacity: int | None = None,
    v150_max_fraction: float | None = None,
    fixed_segments: Iterable[int] = (),
    forbidden_segments: Iterable[int] = (),
    warm_start: Iterable[int] | None = None,
    warm_start_dwell_times_s=None,
    solver: str = "HIGHS",
    relaxation: bool = False,
    options: SelectionOptions = SelectionOptions(),
) -> SelectionResult:
    """Choose candidate segments (channels) and dwell times by a dose-volume MILP.

    Model (IPIP-style, Siauw et al. 2011, with segment selection)::

        max  sum_k omega_k / V_k sum_{j in k} vol_j v_j          (V100 term)
             - epsilon_time * sum_i t_i / T_max - epsilon_channel * sum_s y_s
        s.t. 0 <= t_i <= T_max y_s              for dwell i of segment s
             A_j t >= p_j v_j                   target point j   (v_j = 1 => dose >= p)
             A_j t <= L_k + M_j u_j             OAR k point j
             sum_{j in k} vol_j u_j <= allowance_k              (hard D_allowance <= L_k)
             A_j t <= f p_j + M'_j w_j, sum_{j in k} vol_j w_j <= c V_k   (optional V150 cap)
             sum_s y_s <= min(max_channels, entry_capacity)
             y_a + y_b <= 1 for (a, b) in conflicts
             y_s = 1 (fixed), y_s = 0 (forbidden)
             y, v, u, w binary

    ``omega_k`` = V_k / sum V (``target_weighting="volume"``: pooled V100) or
    1 / n_targets ("mean").  ``A_j`` is the dose-rate row (Gy/s), doses in Gy.

    Big-M (tight, documented): with ``R_js = sum_{i in s} A_ji`` the largest
    dose point j can receive is ``dmax_j = T_max (sum_{s fixed} R_js + sum of
    the K - |fixed| largest R_js over the other non-forbidden segments)``
    with K the channel budget (conflicts ignored, so it is a valid bound);
    ``M_j = dmax_j - L_k`` and ``M'_j = dmax_j - f p``.  Reductions: OAR
    points with ``dmax_j <= L_k`` or zero volume get no indicator (cannot
    matter), target points with ``dmax_j < p`` or zero volume get no ``v_j``
    (always 0), dwell columns that are in no segment, in a forbidden segment,
    or deliver no dose to any point are removed (``t = 0``).  Thresholds
    carry the relative ``SelectionOptions.threshold_margin`` (default 1e-6):
    ``p`` above is ``p (1 + margin)``, ``L_k`` is ``L_k (1 - margin)``, ``f p``
    is ``f p (1 - margin)``, so the returned doses pass strict tests.

    Solve sequence (``relaxation=False``): LP relaxation (HIGHS by default)
    -> greedy rounding + penalty-LP dwell times -> feasible MIP start ->
    HiGHS branch and bound with ``time_limit`` / ``mip_rel_gap``.  The
    reported ``bound`` is min(HiGHS dual bound, LP relaxation value).

    Measured (2 cores shared with other jobs, synthetic prostate-like phantom
    of tests/test_selection.py::phantom_case, ``max_channels=12``, ~90
    conflicts), 2000 target + 1500 OAR points x 300 dwells x 60 candidates
    (3560 binaries); model reductions + cvxpy compile ~0.6 s, the rest is
    HiGHS's root node (cuts, heuristics):

    * default options: 30 s limit -> "time_limit", V100 0.92 (12 channels);
      60 s and 120 s -> "time_limit", V100 1.00 with 3 channels, gap 1.5e-3
      (the bound cannot prove the channel count; the incumbent is the same).
    * ``epsilon_channel=1e-4, mip_rel_gap=1e-3``: "optimal" in 56 s, V100
      1.00 with 6 channels.
    * 500 target + 500 OAR points x 150 dwells x 30 candidates: ~2 s.

    Rule of thumb: <= ~2000 target indicators per MILP (subsample), >= 60 s,
    and read ``status``/``gap``: "time_limit" usually carries a good plan.

    Parameters
    ----------
    targets, oars : sequences of Structure
        Same number n of dose-rate columns.  The ``v_j`` indicators are
        created for the target points passed: pass a subsample (see
        :func:`subsample_structure`) to keep the MILP small.  OAR points can
        be restricted to those that may exceed the limit (others are dropped
        automatically anyway).
    segments : sequence of int arrays
        ``segments[s]`` = the dwell columns of candidate segment s; segments
        must be disjoint (a partition of the columns they cover); columns in
        no segment get ``t = 0``.
    max_dwell_time_s : float
        T_max (s), upper bound of every dwell time and the big-M of
        ``t <= T_max y``.  Required.
    conflicts : (C, 2) int pairs
        Candidate pairs that cannot both be chosen.
    max_channels, entry_capacity : int or None
        Upper bounds on the number of chosen segments; the tighter applies.
    v150_max_fraction : float in [0, 1] or None
        Cap on each target's volume fraction above ``v150_factor`` x p.
    fixed_segments, forbidden_segments : int indices
        Forced to y = 1 / y = 0 (forbidden = no-good cuts by the caller).
        Fixed and forbidden overlap, fixed in conflict, or more fixed than
        the budget -> status "infeasible" without calling the solver.
    warm_start : int indices, optional
        A selection used as the MIP start (HIGHS MILP only), with
        ``warm_start_dwell_times_s`` (n,) if given (else the penalty-LP
        times on that selection, see ``SelectionOptions.warm_start_from_lp``);
        the times are zeroed outside the selection and scaled down until the
        D2cc / V150 constraints hold, so the start is feasible.  A selection that
        violates fixed / forbidden / conflicts / budget is ignored (noted in
        ``message``).
    solver : {"HIGHS", "CLARABEL"}
        MILP: only HIGHS (CLARABEL raises ValueError).  ``relaxation=True``:
        either.
    relaxation : bool
        Solve the LP relaxation (binaries in [0, 1]) instead; its value is an
        upper bound of the MILP objective.  ``selected`` then lists y > 0.5
        and ``segment_values`` the fractional y.
    options : SelectionOptions
        Penalties, time limit, gap, LP bound / rounding (defaults there).

    Returns
    -------
    SelectionResult
    """
    t_start = time.perf_counter()
    name = _check_solver(solver, mip=not relaxation)
    if not isinstance(options, SelectionOptions):
        raise InputError("options must be a SelectionOptions instance")
    model = _SelectionModel(
        targets, oars, segments, max_dwell_time_s=max_dwell_time_s, max_channels=max_channels,
        entry_capacity=entry_capacity, conflicts=conflicts, v150_max_fraction=v150_max_fraction,
        fixed_segments=fixed_segments, forbidden_segments=forbidden_segments, options=options)
    ws_sel = None
    if warm_start is not None:
        ws_sel = np.unique(_index_array("warm_start", warm_start, model.S))
    ws_t = None
    if warm_start_dwell_times_s is not None:
        ws_t = np.asarray(warm_start_dwell_times_s, dtype=float)
        if ws_t.shape != (model.n,) or not np.isfinite(ws_t).all():
            raise InputError(f"warm_start_dwell_times_s must be a finite array of shape "
                             f"({model.n},), got shape {ws_t.shape}")
    return _run_selection(model, name, relaxation, ws_sel, ws_t, t_start)


def _empty_result(model, name, status, t_start, msg, relaxation=False):
    K = len(model.targets)
    return SelectionResult(None, None, status, math.nan, math.nan, math.nan, name,
                           time.perf_counter() - t_start, _ro(np.full(K, math.nan)),
                           0 if relaxation else model.n_binaries, None, math.nan, msg)


def _run_selection(model: _SelectionModel, name: str, relaxation: bool, ws_sel, ws_t,
                   t_start) -> SelectionResult:
    opts = model.options
    why = model.trivial_infeasibility()
    if why:
        return _empty_result(model, name, "infeasible", t_start, why, relaxation)
    if model.S == 0:
        v100 = model.v100_from(None)
        return SelectionResult(_ro(np.zeros(0, np.int64)), _ro(np.zeros(model.n)), "optimal",
                               0.0, 0.0, 0.0, name, time.perf_counter() - t_start, _ro(v100),
                               0, _ro(np.zeros(0)), math.nan, "no candidate segments")
    messages = []
    lp_val = math.nan
    lp_sol = None
    if not relaxation and (opts.compute_lp_bound or (opts.warm_start_from_lp and ws_sel is None)):
        lp_res = _solve_model(model, opts.lp_bound_solver, True, None,
                              0.5 * opts.time_limit_s)
        if lp_res[0] in ("optimal", "optimal_inaccurate"):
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
    status, obj, sol, info, msg = _solve_model(model, name, relaxation, warm,
                                               max(0.1 * opts.time_limit_s, remaining))
    if msg:
        messages.append(msg)
    message = "; ".join(messages)
    if sol is None:
        return _empty_result(model, name, status, t_start, message, relaxation)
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
        objective=float(obj), bound=float(bound), gap=_rel_gap(obj, bound), solver=name,
        solve_time_s=time.perf_counter() - t_start, v100_fraction=_ro(v100),
        n_binaries=0 if relaxation else model.n_binaries,
        segment_values=_ro(np.clip(yv, 0.0, 1.0) if relaxation else (yv > 0.5).astype(float)),
        lp_bound=float(lp_val), message=message)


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


def _solve_model(model: _SelectionModel, name: str, relax: bool, warm,
                 time_limit_s: float | None = None):
    """Build and solve; returns (status, objective, values | None, info, message)."""
    prob, var = model.build(relax)
    opts = _solver_kwargs(name, model.options.time_limit_s if time_limit_s is None
                          else time_limit_s, None if relax else model.options.mip_rel_gap)
    warm_map = None
    if warm is not None and name == "HIGHS" and not relax:
        warm_map = {var[k]: warm[k] for k in ("y", "t", "v", "u", "w")
                    if var[k] is not None and k in warm}
    status, msg = _solve(prob, name, opts, warm_map)
    info = {}
    extra = getattr(prob.solver_stats, "extra_stats", None) if prob.solver_stats else None
    has_point = status in ("optimal", "optimal_inaccurate", "time_limit") and \
        var["y"].value is not None
    if has_point and not relax and name == "HIGHS" and extra is not None:
        pss = getattr(extra, "primal_solution_status", _HIGHS_FEASIBLE)
        if pss != _HIGHS_FEASIBLE:
            has_point = False
    if not has_point:
        if status == "time_limit" and not msg:
            msg = "limit reached without an incumbent"
        return status, math.nan, None, info, msg
    obj = float(prob.value)
    if not relax and extra is not None and name == "HIGHS":
        # cvxpy minimizes -objective; HiGHS's values exclude cvxpy's constant offset
        hobj = float(getattr(extra, "objective_function_value", math.nan))
        hbd = float(getattr(extra, "mip_dual_bound", math.nan))
        if math.isfinite(hobj) and math.isfinite(hbd):
            offset = -obj - hobj
            info["bound"] = -(hbd + offset)
    vals = {k: (None if v is None else np.asarray(v.value, float).ravel()) for k, v in var.items()}
    return status, obj, vals, info, msg


def optimize_dwell_times_dv(
    targets: Sequence[Structure],
    oars: Sequence[Structure],
    *,
    max_dwell_time_s: float,
    segments: Sequence | None = None,
    v150_max_fraction: float | None = None,
    warm_start_dwell_times_s=None,
    solver: str = "HIGHS",
    options: SelectionOptions = SelectionOptions(),
) -> SelectionResult:
    """Dose-volume dwell-time optimization with hard OAR D2cc limits.

    The :func:`select_segments` model with every segment fixed (y = 1): the
    V100 term is maximized subject to ``0 <= t <= max_dwell_time_s``, the
    OAR dose-volume limits (``allowance_cm3`` above ``limit_gy``) and the
    optional V150 cap.  ``segments`` defaults to one segment holding all
    columns (the channel penalty is then a constant ``epsilon_channel *
    n_segments``); pass the layout's channels to keep per-channel reporting.
    Use it to compare two layouts like with like (same objective, same hard
    limits).  Returns a :class:`SelectionResult` (``selected`` = all).
    """
    t_start = time.perf_counter()
    name = _check_solver(solver, mip=True)
    _, n = _check_structures("targets", targets, kind="target")
    _, n = _check_structures("oars", oars, kind="oar", n_dwells=n)
    if n is None:
        raise InputError("targets and oars are both empty: nothing to plan")
    if segments is None:
        segments = [np.arange(n)] if n else []
    seg_list = list(segments)
    model = _SelectionModel(
        targets, oars, seg_list, max_dwell_time_s=max_dwell_time_s, max_channels=None,
        entry_capacity=None, conflicts=(), v150_max_fraction=v150_max_fraction,
        fixed_segments=np.arange(len(seg_list)), forbidden_segments=(), options=options)
    ws_t = None
    ws_sel = None
    if warm_start_dwell_times_s is not None:
        ws_t = np.asarray(warm_start_dwell_times_s, dtype=float)
        if ws_t.shape != (n,) or not np.isfinite(ws_t).all():
            raise InputError(f"warm_start_dwell_times_s must be a finite array of shape "
                             f"({n},), got shape {ws_t.shape}")
        ws_sel = np.arange(len(seg_list))
    return _run_selection(model, name, False, ws_sel, ws_t, t_start)


# --------------------------------------------------------------------------
# set cover / maximum coverage
# --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, eq=False)  # holds arrays: identity equality
class SetCoverResult:
    """Result of :func:`select_segments_set_cover`.

    selected : read-only int ndarray or None
    covered : read-only bool ndarray (n_voxels,) or None
        Voxels covered by the selected segments.
    n_covered : int (-1 without a solution)
    status, objective, bound, gap, solver, solve_time_s, n_binaries, message
        As in :class:`SelectionResult`; ``objective`` is in the mode's own
        sense (see :func:`select_segments_set_cover`).
    """

    selected: np.ndarray | None
    covered: np.ndarray | None
    n_covered: int
    status: str
    objective: float
    bound: float
    gap: float
    solver: str
    solve_time_s: float
    n_binaries: int
    message: str = ""


def select_segments_set_cover(
    voxel_sets: Sequence,
    n_voxels: int,
    conflicts=(),
    max_channels: int | None = None,
    *,
    mode: str = "max_coverage",
    voxel_weights=None,
    fixed_segments: Iterable[int] = (),
    forbidden_segments: Iterable[int] = (),
    solver: str = "HIGHS",
    time_limit_s: float = 60.0,
    mip_rel_gap: float = 0.0,
) -> SetCoverResult:
    """Choose segments covering marked voxels (MILP).

    ``voxel_sets[s]`` = indices in ``[0, n_voxels)`` of the marked voxels
    segment s covers.  Binary ``y_s``; subject to ``y_a + y_b <= 1`` for
    conflicts, ``sum y <= max_channels``, fixed / forbidden segments.

    mode="max_coverage" (default)
        ``max sum_v w_v c_v - delta sum_s y_s`` with ``0 <= c_v <= 1``,
        ``c_v <= sum_{s covers v} y_s`` (c is continuous: integral at the
        optimum), ``w`` = ``voxel_weights`` (default 1) and
        ``delta = min_v w_v / (n_segments + 1)``: lexicographic, maximum
        covered weight first, then the fewest segments.  ``objective`` is that
        value (covered weight minus the tie-break); ``bound`` an upper bound.
    mode="cover_all"
        ``min sum_s y_s`` s.t. every voxel is covered.  ``objective`` = the
        number of segments, ``bound`` = a lower bound.  Voxels that no
        allowed segment covers make it "infeasible" (without solver call).

    ``mip_rel_gap`` default 0 (prove optimality), ``time_limit_s`` default 60.
    """
    t_start = time.perf_counter()
    name = _check_solver(solver, mip=True)
    if mode not in ("max_coverage", "cover_all"):
        raise InputError(f"mode must be 'max_coverage' or 'cover_all', got {mode!r}")
    if isinstance(n_voxels, bool) or not isinstance(n_voxels, (int, np.integer)) or n_voxels < 0:
        raise InputError(f"n_voxels must be an integer >= 0, got {n_voxels!r}")
    n_voxels = int(n_voxels)
    try:
        sets = list(voxel_sets)
    except TypeError:
        raise InputError("voxel_sets must be a sequence of integer index arrays") from None
    S = len(sets)
    rows, cols = [], []
    for s, vs in enumerate(sets):
        arr = np.unique(_index_array(f"voxel_sets[{s}]", vs, n_voxels))
        rows.append(arr)
        cols.append(np.full(arr.size, s))
    if voxel_weights is None:
        wts = np.ones(n_voxels)
    else:
        wts = np.asarray(voxel_weights, dtype=float)
        if wts.shape != (n_voxels,) or not np.isfinite(wts).all() or (wts.size and wts.min() < 0):
            raise InputError(f"voxel_weights must be finite, >= 0, shape ({n_voxels},)")
    confl = _pairs_array("conflicts", conflicts, S)
    if max_channels is not None and (isinstance(max_channels, bool) or
                                     not isinstance(max_channels, (int, np.integer)) or
                                     max_channels < 0):
        raise InputError(f"max_channels must be an integer >= 0 or None, got {max_channels!r}")
    budget = S if max_channels is None else min(S, int(max_channels))
    fixed = np.unique(_index_array("fixed_segments", fixed_segments, S))
    forb = np.unique(_index_array("forbidden_segments", forbidden_segments, S))
    time_limit_s = _check_positive("time_limit_s", time_limit_s)
    mip_rel_gap = _check_positive("mip_rel_gap", mip_rel_gap, allow_zero=True)

    def result(status, msg, selected=None, obj=math.nan, bound=math.nan):
        covered = None
        n_cov = -1
        if selected is not None:
            covered = np.zeros(n_voxels, bool)
            for s in selected:
                covered[rows[s]] = True
            n_cov = int(covered.sum())
            selected = _ro(selected, np.int64)
            covered = _ro(covered)
        gap = math.nan
        if selected is not None:
            gap = _rel_gap(obj, bound) if mode == "max_coverage" else _rel_gap(-obj, -bound)
        return SetCoverResult(selected, covered, n_cov, status, float(obj), float(bound), gap,
                              name, time.perf_counter() - t_start, S, msg)

    # trivial infeasibility
    both = np.intersect1d(fixed, forb)
    if both.size:
        return result("infeasible", f"segments {both.tolist()} are both fixed and forbidden")
    if fixed.size > budget:
        return result("infeasible", f"{fixed.size} fixed segments exceed max_channels {budget}")
    isfix = np.zeros(S, bool)
    isfix[fixed] = True
    if confl.shape[0]:
        bad = confl[isfix[confl[:, 0]] & isfix[confl[:, 1]]]
        if bad.shape[0]:
            return result("infeasible", f"fixed segments conflict: pairs {bad.tolist()}")
    isforb = np.zeros(S, bool)
    isforb[forb] = True
    allowed = [s for s in range(S) if not isforb[s]]
    r = np.concatenate([rows[s] for s in allowed]) if allowed else np.zeros(0, np.int64)
    c = np.concatenate([cols[s] for s in allowed]) if allowed else np.zeros(0, np.int64)
    coverable = np.zeros(n_voxels, bool)
    coverable[r] = True
    if mode == "cover_all" and not coverable.all():
        return result("infeasible", f"{int((~coverable).sum())} voxels are covered by no "
                                    "allowed segment")
    if S == 0:
        return result("optimal", "no candidate segments", np.zeros(0, np.int64), 0.0, 0.0)

    vox = np.flatnonzero(coverable & (wts > 0)) if mode == "max_coverage" else \
        np.flatnonzero(coverable)
    remap = np.full(n_voxels, -1)
    remap[vox] = np.arange(vox.size)
    keep = remap[r] >= 0
    B = sp.csr_matrix((np.ones(int(keep.sum())), (remap[r[keep]], c[keep])), shape=(vox.size, S))
    y = cp.Variable(S, boolean=True, name="y")
    cons = []
    if budget < S:
        cons.append(cp.sum(y) <= budget)
    if confl.shape[0]:
        cons.append(y[confl[:, 0]] + y[confl[:, 1]] <= 1)
    if fixed.size:
        cons.append(y[fixed] >= 1)
    if forb.size:
        cons.append(y[forb] <= 0)
    if mode == "max_coverage":
        wpos = wts[wts > 0]
        delta = (float(wpos.min()) if wpos.size else 1.0) / (S + 1)
        objective = -delta * cp.sum(y)
        if vox.size:
            cv = cp.Variable(vox.size, bounds=[np.zeros(vox.size), np.ones(vox.size)], name="c")
            cons.append(cv <= B @ y)
            objective = objective + wts[vox] @ cv
        prob = cp.Problem(cp.Maximize(objective), cons)
    else:
        if vox.size:
            cons.append(B @ y >= 1)
        prob = cp.Problem(cp.Minimize(cp.sum(y)), cons)
    status, msg = _solve(prob, name, _solver_kwargs(name, time_limit_s, mip_rel_gap))
    extra = getattr(prob.solver_stats, "extra_stats", None) if prob.solver_stats else None
    if status not in ("optimal", "optimal_inaccurate", "time_limit") or y.value is None or \
            (extra is not None and getattr(extra, "primal_solution_status", 2) != _HIGHS_FEASIBLE):
        if status == "time_limit" and not msg:
            msg = "limit reached without an incumbent"
        return result(status, msg)
    obj = float(prob.value)
    bound = math.nan
    if extra is not None:
        hobj = float(extra.objective_function_value)
        hbd = float(extra.mip_dual_bound)
        if mode == "max_coverage":  # cvxpy minimized -objective
            bound = -(hbd + (-obj - hobj))
            bound = max(bound, obj)
        else:
            bound = hbd + (obj - hobj)
            bound = min(bound, obj)
    selected = np.flatnonzero(np.asarray(y.value) > 0.5)
    return result(status, msg, selected, obj, bound)
