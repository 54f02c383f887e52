"""The sequential pass on several processes, with the sequential pass's results exactly.

The sequential pass refines channel ``i`` against the current version of all the others: the refined
channels before it, the seeds after it. Here channels are refined speculatively, each against the versions
*committed* when it starts, on ``workers`` forked processes (CasADi objects do not pickle: every worker builds
its programs from the picklable channels and axes), and committed in order. A speculative result is kept only
when everything its program took from the other channels' axes (:class:`.rounds.ProgramTrace`: every
round's separation pairs with their chords, the trust radii, the check of the pairs left out, and the
separation violations found by verification) is, exactly, what the versions committed before it give: then
its program is the very program of the sequential pass, and so is its result. Otherwise the channel is
refined again against those versions. So the results do not depend on the number of workers or on timing
(except through the solver's time limits, as in the sequential pass).

Which channel a free worker takes is a guess: the first not started whose earlier neighbours (seeds within
``NEIGHBOUR_MM``) are committed; a wrong guess costs time, never a different result.

``JOINTOPT_REFINE_WORKERS`` sets the number of processes (default: the project's, ``JOINTOPT_WORKERS`` or the
CPUs this process may use, at most 2; 1 = in this process, one channel after another, as in a daemon
process). A broken pool (a worker killed) falls back to the one-process pass.
"""
from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

import numpy as np
from scipy.spatial import cKDTree

from ...parallel import can_fork, workers as project_workers
from ...warmup import compile_kernels
from .nlp import ChannelNLP
from .rounds import ProgramTrace, _refine_one, _separation_violations

#: worker processes by default, at most (jointopt.parallel's bound; the machine's share of CPUs may be smaller)
MAX_WORKERS = 2
#: environment variable overriding the number of workers
WORKERS_ENV = "JOINTOPT_REFINE_WORKERS"
#: two channels whose seeds come this close (mm) are expected to affect each other's refinement (a guess for
#: the schedule only; on gyn1 every channel whose program depended on another's version was within 7.9 mm of
#: it, and 19 of the 25 pairs within 8 mm did depend)
NEIGHBOUR_MM = 8.0

_STATE: dict = {}  # the pass's inputs, set before the workers fork (read in the workers)


def workers_from_env() -> int:
    """The number of refinement processes: ``JOINTOPT_REFINE_WORKERS``, else the project's
    (:func:`jointopt.parallel.workers`: ``JOINTOPT_WORKERS``, else the CPUs available to this process, at most
    2); 1 without ``fork`` or in a daemon process (e.g. a Dask worker: it may not have children)."""
    if not can_fork():
        return 1
    value = os.environ.get(WORKERS_ENV, "").strip()
    if value:
        try:
            n = int(value)
        except ValueError:
            raise ValueError(f"{WORKERS_ENV} must be a positive integer, got {value!r}") from None
        if n < 1:
            raise ValueError(f"{WORKERS_ENV} must be a positive integer, got {value!r}")
    else:
        n = project_workers()
    return n


def _others(current, i, fixed_axes) -> list[np.ndarray]:
    return [np.asarray(c.axis_mm, dtype=float) for j, c in enumerate(current) if j != i] + list(fixed_axes)


def _work(i: int, others):
    """In a worker: refine channel ``i`` against ``others`` (axes), with the trace of what it took from them."""
    os.environ["JOINTOPT_WORKERS"] = os.environ[WORKERS_ENV] = "1"  # (a worker does not fork again)
    case, env, channels, segs, options, grid = _STATE["args"]
    trace = ProgramTrace()
    result = _refine_one(case, env, channels[i], segs[i], others, options, grid, time.perf_counter(), trace)
    return result, trace


def _same_pairs(nlp_a: ChannelNLP, fixed_a, nlp_b: ChannelNLP, fixed_b) -> bool:
    """The same fixed pairs in the same order: check points and chords (geometry and sagitta), exactly."""
    if len(fixed_a) != len(fixed_b):
        return False
    if not fixed_a:
        return True
    ka, kb = np.array(fixed_a), np.array(fixed_b)
    if not np.array_equal(ka[:, :2], kb[:, :2]):
        return False
    fa, fb = ka[:, 2], kb[:, 2]
    return (np.array_equal(nlp_a.F0[fa], nlp_b.F0[fb]) and np.array_equal(nlp_a.F1[fa], nlp_b.F1[fb])
            and np.array_equal(nlp_a.Fsag[fa], nlp_b.Fsag[fb]))


def same_program(case, env, channel, seg, options, grid, trace: ProgramTrace, others_used, others) -> bool:
    """Whether refining ``channel`` against ``others`` takes exactly what its run against ``others_used``
    (recorded in ``trace``) took from them, so that both runs solve the same programs and give the same
    result."""
    try:
        nlp_a = ChannelNLP(case, env, [channel], [seg], others_used, options, grid)
    except ValueError:  # (a channel that cannot be refined: nothing was taken from the others)
        return True
    nlp_b = ChannelNLP(case, env, [channel], [seg], others, options, grid)
    fixed = []
    for rec in trace.rounds:
        new_f, new_m, trusts = nlp_b.pairs_at(rec.xs, options.pair_reach_mm)
        if new_m or rec.moving:  # pragma: no cover - one channel per program: no moving pairs
            return False
        fixed = sorted(set(fixed) | set(new_f))
        if not _same_pairs(nlp_a, rec.fixed, nlp_b, fixed):
            return False
        if any(not np.array_equal(a, b) for a, b in zip(rec.trusts, trusts)):
            return False
        if rec.missing is not None:
            f2, _, _ = nlp_b.pairs_at(rec.solution, 0.0)
            miss = sorted(set(f2) - set(fixed))
            missing = bool(np.any(nlp_b.pair_values(rec.solution, miss, []) < 0)) if miss else False
            if missing != rec.missing:
                return False
    if trace.verified is not None:
        return _separation_violations(case, [trace.verified], others) == trace.separation
    return True


def _neighbours(channels) -> np.ndarray:
    """(n, n) bool: seeds within NEIGHBOUR_MM of each other (the schedule's guess of who affects whom)."""
    n = len(channels)
    out = np.zeros((n, n), dtype=bool)
    trees = [cKDTree(np.asarray(c.axis_mm, dtype=float)) for c in channels]
    for i in range(n):
        for j in range(i + 1, n):
            d, _ = trees[j].query(np.asarray(channels[i].axis_mm, dtype=float), distance_upper_bound=NEIGHBOUR_MM)
            out[i, j] = out[j, i] = bool(np.isfinite(d).any())
    return out


def _next_channel(first: int, n: int, started, committed, neighbours) -> int | None:
    """The channel a free worker refines: the first uncommitted one if it is not running, else the first
    not started whose earlier neighbours are all committed (None: wait)."""
    if first not in started:
        return first
    for i in range(first + 1, n):
        if i in started:
            continue
        if all(committed[j] for j in range(first, i) if neighbours[i, j]):
            return i
    return None


def refine_in_order(case, env, channels, segs, options, grid, fixed_axes, workers: int, schedule=None):
    """The sequential pass's results (see the module) on ``workers`` processes. ``schedule(first, n,
    started, committed)`` (tests) overrides the choice of the next channel. Returns (results, stats) with
    ``speculative`` (results kept from a speculative run) and ``rerun`` (channels refined again)."""
    n = len(channels)
    neighbours = _neighbours(channels)
    choose = schedule or (lambda first, n_, started, committed: _next_channel(first, n_, started, committed,
                                                                             neighbours))
    current = list(channels)  # the committed version of every channel (its seed until committed)
    results: list = [None] * n
    committed = [False] * n
    done: dict = {}  # channel -> (result, trace, others used, committed flags at its start)
    running: dict = {}
    started: set = set()
    first, kept, rerun = 0, 0, 0
    _STATE["args"] = (case, env, channels, segs, options, grid)
    compile_kernels(module="jointopt.channels.refine.kernels")  # (the workers inherit the compiled kernels)
    try:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
            while first < n:
                while len(running) < workers:
                    i = choose(first, n, started, committed)
                    if i is None:
                        break
                    others = _others(current, i, fixed_axes)
                    running[pool.submit(_work, i, others)] = (i, others, list(committed))
                    started.add(i)
                finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in finished:
                    i, others, flags = running.pop(fut)
                    result, trace = fut.result()
                    done[i] = (result, trace, others, flags)
                while first in done:
                    result, trace, others, flags = done.pop(first)
                    # the channels committed since this run started, and changed by their refinement
                    moved = [j for j in range(first) if not flags[j] and not results[j].replaced_by_rrt]
                    if moved:
                        true_others = _others(current, first, fixed_axes)
                        if not same_program(case, env, channels[first], segs[first], options, grid, trace, others,
                                            true_others):
                            started.discard(first)  # refined again, against the committed versions
                            rerun += 1
                            break
                        kept += 1
                    if result.replaced_by_rrt:  # (the seed itself, as in the one-process pass, not a copy)
                        result = dataclasses.replace(result, channel=channels[first])
                    results[first], committed[first] = result, True
                    current[first] = result.channel
                    first += 1
    finally:
        _STATE.clear()
    return results, {"workers": workers, "speculative": kept, "rerun": rerun}


__all__ = ["refine_in_order", "same_program", "workers_from_env", "MAX_WORKERS", "WORKERS_ENV"]
