"""Solving the refinement NLP (:mod:`.nlp`): the trust-region rounds, the sequential and joint drivers, and
their results and stats.

* **Trust-region rounds** (:func:`solve`). Nodes stay within ``trust_region_mm`` of the round's start (more for
  nodes far from every other channel); pairs are those within the largest requirement + ``pair_reach_mm`` at
  the round's start; a round whose solution touches a trust radius (within ``TRUST_TOUCH_MM``), or violates a
  pair left out (all pairs are re-checked at the solution), starts another from there, warm-started
  (``max_rounds``). A solver is rebuilt only when the pair set grows.
* **Acceptance.** A solution is used when its status is usable (optimal, acceptable, or stopped by a limit),
  IPOPT's largest constraint violation is at most ``ACCEPT_CONSTRAINT_VIOLATION``, the rebuilt arcs are
  continuous within ``ACCEPT_CONTINUITY_DEFECT_MM``, the channel passes
  :func:`jointopt.evaluate.verify_channels` and exact polyline distances to the other channels, and (with
  ``keep_length``) it is not longer than its seed. Otherwise the RRT channel is returned with
  ``replaced_by_rrt=True`` and the reason.
* **Drivers** (:func:`refine_channels`): sequential (each channel against the current version of the others),
  then optionally one joint program of all channels seeded with the sequential result.

Statuses (:class:`~jointopt.status.Status`, IPOPT's codes through ``status.IPOPT``): ``optimal``,
``optimal_inaccurate`` (IPOPT's acceptable level), ``infeasible`` (IPOPT's infeasibility detection or a failed
restoration), ``iteration_limit``, ``time_limit``, ``solver_error``. An iterate stopped by a limit is still used
when it is feasible and passes verification. Several statuses combine with ``status.worst``.

Measured (gyn1, 9 RRT channels, 2 shared cores): sequential refinement 26 s in all (0.7-9 s and 36-344 IPOPT
iterations per channel), total length 609.3 -> 555.8 mm, none replaced. See ``RefineOptions.joint_max_pairs``
for the joint program.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ...evaluate import verify_channels
from ...geometry import densify_polyline, frozen, polyline_polyline_distance
from ...constants import TOL
from ...records import Channel, DwellSegment
from ...status import IPOPT, Status, from_backend, worst
from .grid import ClearanceGrid
from .nlp import ChannelNLP
from .options import (ACCEPT_CONSTRAINT_VIOLATION, ACCEPT_CONTINUITY_DEFECT_MM, SEGMENT_MATCH_MM, TRUST_RADIUS_CAP_MM,
                      TRUST_TOUCH_MM, UNBOUNDED_TRUST_MM2, WARM_START_IPOPT, RefineOptions)


@dataclass(frozen=True, slots=True)
class RefineResult:
    """Outcome of refining one channel.

    In joint mode ``iterations``, ``time_s`` and ``status`` are those of the whole joint program;
    ``objective`` is this channel's share of it.
    """

    channel: Channel  # the channel to use: the refined one, or the RRT channel when replaced_by_rrt
    status: Status
    reason: str
    iterations: int
    time_s: float
    objective: float
    initial_length_mm: float
    final_length_mm: float
    min_clearance_mm: float  # grid clearance along the returned channel's axis
    replaced_by_rrt: bool
    initial_min_clearance_mm: float = float("nan")  # grid clearance along the RRT channel's axis


@dataclass(frozen=True, slots=True)
class RoundsOutcome:
    """What :func:`solve` returns: the last round's status and reason, IPOPT iterations of all rounds, the
    blocks' points ``xs``, each block's objective share (None when no solve finished), IPOPT's largest
    constraint violation at ``xs`` and the number of separation pairs in the last round."""

    status: Status
    reason: str
    iterations: int
    xs: list
    objectives: list | None
    last_violation: float
    n_pairs: int

    @property
    def accepted(self) -> bool:
        """A usable status and a solution within the acceptance threshold of every constraint."""
        return _usable(self.status) and self.last_violation <= ACCEPT_CONSTRAINT_VIOLATION


# ------------------------------------------------------------------------------------------------ the rounds
def _ipopt_options(o: RefineOptions, remaining_s: float, warm: bool) -> dict:
    ip = {"print_level": 0, "sb": "yes", "max_iter": int(o.max_iter), "tol": o.tol,
          "mumps_pivot_order": int(o.mumps_pivot_order), "constr_viol_tol": o.constr_viol_tol,
          "max_wall_time": float(remaining_s), "max_cpu_time": float(2 * remaining_s + 1.0)}
    if warm:  # later rounds start from the previous solution and its multipliers
        ip.update(WARM_START_IPOPT)
    return ip


def solve(nlp: ChannelNLP, deadline: float) -> RoundsOutcome:
    """Solve ``nlp`` in trust-region rounds until ``deadline`` (``time.perf_counter()`` seconds). Every node
    stays within its trust radius of the round's start (a constraint whose centre is a parameter); the
    separation pairs are those near the round's start, and a round whose solution touches a trust radius, or
    violates a pair left out, starts another from there, warm-started. A solver is rebuilt only when the pair
    set grows."""
    ca, o = nlp.ca, nlp.o
    xs = nlp.x0
    iters = 0
    status, reason = Status.SOLVER_ERROR, "not solved"
    asm = nlp.assemble()
    n_own, n_tr = asm.n_own, nlp.n_nodes
    last_violation, n_pairs = np.inf, 0
    warm = None  # (lam_x, lam_g of the own constraints, {pair: lam_g}) of the previous round
    fixed, moving = [], []  # separation pairs, kept from round to round
    problem = None
    for rnd in range(max(1, o.max_rounds)):
        remaining = deadline - time.perf_counter()
        if remaining <= 0:
            status, reason = Status.TIME_LIMIT, "time limit reached before the solve"
            break
        new_f, new_m, trusts = nlp.pairs_at(xs, o.pair_reach_mm)
        add_f, add_m = set(new_f) - set(fixed), set(new_m) - set(moving)
        if add_f or add_m or problem is None:  # (derivatives are rebuilt only for a new pair set)
            fixed, moving = sorted(set(fixed) | add_f), sorted(set(moving) | add_m)
            n_pairs = len(fixed) + len(moving)
            problem = nlp.round_problem(asm, fixed, moving)
        nlp_dict, funcs, keys = problem
        ip = _ipopt_options(o, remaining, warm is not None)
        ip.update(nlp.extra_ipopt)
        try:
            solver = ca.nlpsol("refine", "ipopt", nlp_dict,
                               {"print_time": False, "error_on_fail": False, "ipopt": ip, **funcs})
        except RuntimeError as exc:
            return RoundsOutcome(Status.SOLVER_ERROR, f"IPOPT setup failed: {str(exc).splitlines()[0][:200]}",
                                 iters, xs, None, last_violation, n_pairs)
        ub_tr = np.concatenate([np.where(tr < TRUST_RADIUS_CAP_MM, tr ** 2, UNBOUNDED_TRUST_MM2) for tr in trusts])
        lbg = np.concatenate([asm.lbg_own, np.full(n_tr, -np.inf), np.zeros(n_pairs)])
        ubg = np.concatenate([asm.ubg_own, ub_tr, np.full(n_pairs, np.inf)])
        args = {"x0": np.clip(np.concatenate(xs), asm.lbx, asm.ubx), "p": nlp.centres(xs), "lbx": asm.lbx,
                "ubx": asm.ubx, "lbg": lbg, "ubg": ubg}
        if warm is not None:
            lam_x, lam_own, lam_pairs = warm
            args["lam_x0"] = lam_x
            args["lam_g0"] = np.concatenate([lam_own, np.zeros(n_tr), [lam_pairs.get(k, 0.0) for k in keys]])
        try:
            sol = solver(**args)
        except RuntimeError as exc:
            return RoundsOutcome(Status.SOLVER_ERROR, f"IPOPT raised: {str(exc).splitlines()[0][:200]}", iters, xs,
                                 None, last_violation, n_pairs)
        st = solver.stats()
        iters += int(st.get("iter_count", 0))
        ret = str(st.get("return_status", "unknown"))
        status = from_backend(IPOPT, ret)
        reason = f"IPOPT: {ret}" + (f" (trust-region round {rnd + 1})" if rnd else "")
        xv = np.asarray(sol["x"]).ravel()
        gv = np.asarray(sol["g"]).ravel()
        last_violation = float(np.max(np.concatenate([[0.0], lbg - gv, gv - ubg])))
        xs = nlp.split(xv)
        if status not in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE):
            break
        g_trv = gv[n_own:n_own + n_tr]
        touching = bool(np.any((ub_tr < UNBOUNDED_TRUST_MM2)
                               & (np.sqrt(np.maximum(g_trv, 0)) >= np.sqrt(ub_tr) - TRUST_TOUCH_MM)))
        # pairs left out (further than the reach at the round's start) that the solution violates
        f2, m2, _ = nlp.pairs_at(xs, 0.0)
        miss_f, miss_m = sorted(set(f2) - set(fixed)), sorted(set(m2) - set(moving))
        missing = bool(np.any(nlp.pair_values(xs, miss_f, miss_m) < 0)) if (miss_f or miss_m) else False
        if not touching and not missing:
            break
        if rnd + 1 == max(1, o.max_rounds):
            reason += "; stopped at the round limit (feasible, possibly not locally optimal)"
            if missing:
                status, reason = Status.ITERATION_LIMIT, reason + "; a separation pair left out is violated"
        lam_g = np.asarray(sol["lam_g"]).ravel()
        warm = (np.asarray(sol["lam_x"]).ravel(), lam_g[:n_own], dict(zip(keys, lam_g[n_own + n_tr:])))
    return RoundsOutcome(status, reason, iters, xs, nlp.objectives(xs), last_violation, n_pairs)


# ------------------------------------------------------------------------------------------------ checks
def _segment_for(channel: Channel, segment: DwellSegment | None) -> DwellSegment:
    """The dwell segment the channel actually ends in (``segment`` or its reversal, or rebuilt from the
    channel's last piece when ``segment`` is None)."""
    last = channel.pieces[-1]
    if segment is None:
        return DwellSegment(channel.segment_id, frozen(last.start_mm), frozen(channel.axis_mm[-1]),
                            frozen(last.tangent), frozen(channel.dwell_positions_mm))
    for s in (segment, segment.reversed()):
        if np.allclose(s.start_mm, last.start_mm, atol=SEGMENT_MATCH_MM) and np.allclose(
                s.tip_mm, channel.axis_mm[-1], atol=SEGMENT_MATCH_MM):
            return s
    raise ValueError(f"channel {channel.id} does not end in dwell segment {segment.id}")


def _verify(case, channels: list[Channel], other_axes) -> list[str]:
    """verify_channels on ``channels`` together, plus their separation from the fixed ``other_axes``."""
    viol, _ = verify_channels(case, channels)
    sep = case.channel.separation_mm - TOL.verify_distance_mm
    for c in channels:
        for j, ax in enumerate(other_axes):
            ax = np.asarray(ax, dtype=float)
            if len(ax) >= 2:
                d = polyline_polyline_distance(np.asarray(c.axis_mm), ax)
                if d < sep:
                    viol.append(f"channel {c.id}: {d:.3f} mm from fixed axis {j}, below "
                                f"{case.channel.separation_mm} mm")
    return viol


def _grid_min(env, ch: Channel) -> float:
    return float(env.field(densify_polyline(np.asarray(ch.axis_mm), 0.1)).min())


def _usable(status: Status) -> bool:
    return status in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE, Status.ITERATION_LIMIT, Status.TIME_LIMIT)


# ------------------------------------------------------------------------------------------------ one channel
def refine_channel(case, env, channel: Channel, segment: DwellSegment | None, other_axes=(), *,
                   options: RefineOptions = RefineOptions()) -> RefineResult:
    """Refine one channel with the other channels' axes fixed.

    channel : the RRT channel (pieces in travel order, the last one the straight dwell segment)
    segment : its dwell segment (or its reversal; None = read it from the channel)
    other_axes : sequence of (k, 3) float axis polylines (mm) the channel must stay ``separation_mm`` from

    Never raises for an infeasible or failed solve: the RRT channel comes back with ``replaced_by_rrt``.
    """
    t0 = time.perf_counter()
    seg = _segment_for(channel, segment)
    return _refine_one(case, env, channel, seg, other_axes, options, None, t0)


def _refine_one(case, env, channel, seg, other_axes, options, grid, t0) -> RefineResult:
    other_axes = [np.asarray(a, dtype=float) for a in other_axes]
    try:
        nlp = ChannelNLP(case, env, [channel], [seg], other_axes, options, grid)
    except ValueError as exc:  # e.g. a channel without an arc before its dwell segment
        c0 = _grid_min(env, channel)
        return RefineResult(channel, Status.SOLVER_ERROR, f"cannot refine: {exc}; kept the RRT path", 0,
                            time.perf_counter() - t0, float("nan"), channel.length_mm, channel.length_mm, c0,
                            True, c0)
    out = solve(nlp, t0 + options.time_limit_s)
    return _result(case, env, nlp, out, channel, other_axes, t0)


def _result(case, env, nlp: ChannelNLP, out: RoundsOutcome, channel, other_axes, t0) -> RefineResult:
    L0 = channel.length_mm
    c0 = _grid_min(env, channel)
    obj = float("nan") if out.objectives is None else out.objectives[0]
    status, reason = out.status, out.reason
    if out.accepted:
        ch, defect = nlp.channel_from(0, out.xs[0])
        viol = ([f"continuity defect {defect:.2e} mm"] if defect > ACCEPT_CONTINUITY_DEFECT_MM
                else _verify(case, [ch], other_axes))
        if not viol and nlp.o.keep_length and ch.length_mm > L0:
            # (within the solver's tolerance of the length bound: the RRT path was already as short)
            reason = (f"{reason}; refined length {ch.length_mm:.7f} mm is not below the RRT's {L0:.7f} mm; kept "
                      "the RRT path")
        elif not viol:
            return RefineResult(ch, status, reason, out.iterations, time.perf_counter() - t0, obj, L0,
                                ch.length_mm, _grid_min(env, ch), False, c0)
        else:
            reason = f"{reason}; refined channel failed verification ({viol[0]}); kept the RRT path"
    elif _usable(status):
        reason = f"{reason}; constraint violation {out.last_violation:.2e}; kept the RRT path"
    else:
        reason = f"{reason}; kept the RRT path"
    return RefineResult(channel, status, reason, out.iterations, time.perf_counter() - t0, obj, L0, L0, c0, True, c0)


# ------------------------------------------------------------------------------------------------ all channels
def refine_channels(case, env, channels, segments=None, *, options: RefineOptions = RefineOptions(),
                    joint: bool = True, fixed_axes=()) -> tuple[list[RefineResult], dict]:
    """Refine every channel; ``fixed_axes`` ((k, 3) polylines: the guides) stay as they are and every refined
    channel keeps ``separation_mm`` from them.

    Sequential refinement refines the channels in order, each against the current version of all the others
    (so every step keeps the whole set valid). With ``joint``, one NLP with all channels and every pairwise
    separation follows, seeded (``options.joint_seed = "sequential"``) with the sequential result, which is
    then also the fallback when the joint program fails or its result does not verify; with ``"rrt"`` the
    joint program starts from the RRT paths and the sequential pass runs only as the fallback.

    channels : sequence of Channel; segments : their dwell segments (matched by ``segment_id``; None = read
    them from the channels). Returns the per-channel results (same order) and stats: ``mode`` ("joint" or
    "sequential": whose channels are returned), ``time_s``, ``status`` (a Status: the worst of the returned
    channels'), ``iterations`` (all programs), ``replaced`` (channels left on their RRT path),
    ``initial_length_mm`` / ``final_length_mm`` (sums), ``notes`` (one line per channel kept on its RRT path,
    and why), and per stage ``sequential_*`` / ``joint_*`` (``time_s``, ``iterations``, ``length_mm``,
    ``status``, ``reason``; ``joint_status`` is None when the joint program was skipped).

    The joint program is skipped when it would start with more than ``options.joint_max_pairs`` separation
    pairs (see there); on gyn1 it is, and the sequential result is returned.
    """
    t0 = time.perf_counter()
    channels = list(channels)
    by_id = {} if segments is None else {s.id: s for s in segments}
    segs = [_segment_for(c, by_id.get(c.segment_id)) for c in channels]
    stats: dict = {"channels": len(channels)}
    if not channels:
        return [], {**stats, "mode": "joint" if joint else "sequential", "time_s": 0.0, "status": Status.OPTIMAL,
                    "iterations": 0, "replaced": 0, "initial_length_mm": 0.0, "final_length_mm": 0.0,
                    "notes": []}
    # one interpolant for every program on these channels (its derivatives are built once)
    grid = ClearanceGrid(env, [np.asarray(c.axis_mm) for c in channels], options)
    use_joint = joint and len(channels) > 1
    seq = None
    fixed_axes = [np.asarray(a, dtype=float) for a in fixed_axes]
    if not use_joint or options.joint_seed == "sequential":
        seq = _sequential(case, env, channels, segs, options, grid, stats, fixed_axes)
    if use_joint:
        tj = time.perf_counter()
        seeds = [r.channel for r in seq] if seq is not None else channels
        seed_rrt = [r.replaced_by_rrt for r in seq] if seq is not None else [True] * len(channels)
        results, status, reason, iters = _joint(case, env, seeds, seed_rrt, channels, segs, options, grid, tj,
                                                fixed_axes)
        stats.update(joint_time_s=time.perf_counter() - tj, joint_iterations=iters)
        if results is not None:
            stats.update(joint_status=results[0].status, joint_reason=results[0].reason,
                         joint_length_mm=float(sum(r.final_length_mm for r in results)))
            return results, _stats(stats, "joint", results, t0)
        stats.update(joint_status=status, joint_reason=reason)
        if seq is None:
            seq = _sequential(case, env, channels, segs, options, grid, stats, fixed_axes)
    return seq, _stats(stats, "sequential", seq, t0)


def _sequential(case, env, channels, segs, options, grid, stats, fixed_axes=()) -> list[RefineResult]:
    ts = time.perf_counter()
    results = []
    current = list(channels)
    for i in range(len(channels)):
        others = [c.axis_mm for j, c in enumerate(current) if j != i] + list(fixed_axes)
        r = _refine_one(case, env, channels[i], segs[i], others, options, grid, time.perf_counter())
        results.append(r)
        current[i] = r.channel
    stats.update(sequential_time_s=time.perf_counter() - ts,
                 sequential_iterations=int(sum(r.iterations for r in results)),
                 sequential_length_mm=float(sum(r.final_length_mm for r in results)),
                 sequential_status=worst(r.status for r in results))
    return results


def _joint(case, env, seeds, seed_rrt, rrt, segs, options, grid, t0, fixed_axes=()):
    """The joint program from ``seeds``; returns (results, status, "", iterations), or (None, status,
    "status: reason", iterations) when it failed (status None: skipped). A channel whose joint result fails
    verification on its own keeps its seed (when the set then verifies)."""
    try:
        nlp = ChannelNLP(case, env, seeds, segs, list(fixed_axes), options, grid)
    except ValueError as exc:
        return None, Status.SOLVER_ERROR, f"solver_error: cannot refine: {exc}", 0
    f0, m0, _ = nlp.pairs_at(nlp.x0, options.pair_reach_mm)
    if len(f0) + len(m0) > options.joint_max_pairs:
        return None, None, (f"skipped: the joint program would start with {len(f0) + len(m0)} separation pairs "
                            f"(> joint_max_pairs = {options.joint_max_pairs})"), 0
    out = solve(nlp, t0 + options.time_limit_s)
    status, reason, iters = out.status, out.reason, out.iterations
    if not out.accepted:
        return None, status, f"{status.value}: {reason}", iters
    built = [nlp.channel_from(b, out.xs[b]) for b in range(len(seeds))]
    defect = max(d for _, d in built)
    if defect > ACCEPT_CONTINUITY_DEFECT_MM:
        return None, Status.SOLVER_ERROR, f"solver_error: {reason}; continuity defect {defect:.2e} mm", iters
    new = [c for c, _ in built]
    viol = _verify(case, new, fixed_axes)
    # channels that fail on their own, or (with keep_length) came out longer than their seed, keep the seed
    longer = {b for b, c in enumerate(new) if options.keep_length and c.length_mm > seeds[b].length_mm}
    kept = set()
    if viol or longer:
        kept = longer | {b for b, c in enumerate(new) if _verify(case, [c], fixed_axes)}
        final = [seeds[b] if b in kept else c for b, c in enumerate(new)]
        viol_final = _verify(case, final, fixed_axes)
        if viol_final or (viol and not kept):
            first = (viol_final or viol)[0]
            return None, status, f"{status.value}: {reason}; joint result failed verification ({first})", iters
        new = final
    dt = time.perf_counter() - t0
    results = []
    for b, ch in enumerate(rrt):
        c0 = _grid_min(env, ch)
        why = reason if b not in kept else f"{reason}; joint result failed verification or was not shorter, kept " \
                                           "the seed"
        on_rrt = b in kept and seed_rrt[b]
        if on_rrt:
            why += " (the RRT path)"
        results.append(RefineResult(new[b], status, why, iters, dt, out.objectives[b], ch.length_mm,
                                    new[b].length_mm, _grid_min(env, new[b]), on_rrt, c0))
    return results, status, "", iters


def _stats(stats, mode, results, t0) -> dict:
    notes = [f"channel {r.channel.id}: refinement {r.status}; kept the RRT path ({r.reason})"
             for r in results if r.replaced_by_rrt]
    return {**stats, "mode": mode, "time_s": time.perf_counter() - t0,
            "status": worst(r.status for r in results),
            "iterations": int(stats.get("sequential_iterations", 0) + stats.get("joint_iterations", 0)),
            "replaced": int(sum(r.replaced_by_rrt for r in results)),
            "initial_length_mm": float(sum(r.initial_length_mm for r in results)),
            "final_length_mm": float(sum(r.final_length_mm for r in results)),
            "notes": notes}


__all__ = ["RefineResult", "RoundsOutcome", "solve", "refine_channel", "refine_channels"]
