"""The drivers of the refinement: every channel of a layout, sequentially (each against the current version
of the others; on several processes with the same results, :mod:`.parallel`), then optionally one joint
program of all channels seeded with the sequential result; their stats.

Measured (gyn1 optimized layout, 12 implant channels, 2 shared cores, side by side with the code before issue
14 on the same input): the sequential pass 34-38 s before, 13-15 s now in one process (2.3-2.6x; 1718 IPOPT
iterations, 48-353 per channel, total length 831.3 -> 777.05 mm, none replaced; the same channels as before
within 4e-5 mm), 12.5-16 s on 2 workers with another process on the machine (its channels depend on each other
in a chain: the schedule's bound on 2 free cores is ~0.77 of the one-process time). IPOPT's own work (MUMPS
factorizations) is now two thirds of the solves. See ``RefineOptions.joint_max_pairs`` for the joint program.
"""
from __future__ import annotations

import time
from concurrent.futures.process import BrokenProcessPool

import numpy as np

from ...constants import TOL
from ...status import Status, worst
from .grid import ClearanceGrid
from .nlp import ChannelNLP
from .options import ACCEPT_CONTINUITY_DEFECT_MM, RefineOptions
from .parallel import refine_in_order, workers_from_env
from .rounds import RefineResult, _grid_min, _refine_one, _segment_for, _verify, solve


def refine_channels(case, env, channels, segments=None, *, options: RefineOptions = RefineOptions(),
                    joint: bool = True, fixed_axes=()) -> tuple[list[RefineResult], dict]:
    """Refine every channel; ``fixed_axes`` ((k, 3) polylines: the guides) stay as they are and every refined
    channel keeps ``separation_mm`` from them.

    Sequential refinement refines the channels in order, each against the current version of all the others
    (so every step keeps the whole set valid); on ``JOINTOPT_REFINE_WORKERS`` processes (default: the
    project's worker count) with exactly the same results (:mod:`.parallel`). With ``joint``, one NLP with all channels and every pairwise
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
    """Each channel against the current version of all the others, in order (on several processes when
    ``JOINTOPT_REFINE_WORKERS`` or the CPUs allow: :mod:`.parallel`, the same results)."""
    ts = time.perf_counter()
    workers = min(workers_from_env(), len(channels))
    results = None
    if workers > 1:
        try:
            results, par = refine_in_order(case, env, channels, segs, options, grid, fixed_axes, workers)
            stats.update(sequential_workers=par["workers"], sequential_speculative=par["speculative"],
                         sequential_rerun=par["rerun"])
        except BrokenProcessPool as exc:  # (a worker died, e.g. out of memory: the same results in this process)
            stats.update(sequential_parallel_failed=f"worker pool broke ({exc}); refined in one process")
    if results is None:
        results = []
        current = list(channels)
        for i in range(len(channels)):
            others = [c.axis_mm for j, c in enumerate(current) if j != i] + list(fixed_axes)
            r = _refine_one(case, env, channels[i], segs[i], others, options, grid, time.perf_counter())
            results.append(r)
            current[i] = r.channel
        stats.update(sequential_workers=1)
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
    viol = _verify(case, new, fixed_axes, env.walls)
    # channels that fail on their own, or (with keep_length) came out longer than their seed, keep the seed;
    # "longer" beyond TOL.refine_length_mm: the program bounds every channel's length by its seed's, and a channel
    # at that bound reads a few nanometres longer (IPOPT's tolerance, the axis's chord sampling) -- keeping its
    # seed then paired it with neighbours that had moved against its joint version, and the set failed
    longer = {b for b, c in enumerate(new)
              if options.keep_length and c.length_mm > seeds[b].length_mm + TOL.refine_length_mm}
    kept = set()
    if viol or longer:
        kept = longer | {b for b, c in enumerate(new) if _verify(case, [c], fixed_axes, env.walls)}
        final = [seeds[b] if b in kept else c for b, c in enumerate(new)]
        viol_final = _verify(case, final, fixed_axes, env.walls)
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




__all__ = ["refine_channels"]
