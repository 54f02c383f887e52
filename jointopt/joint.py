"""Joint dose-and-channel optimization (``--method optimized``): what the seed names as future work.

Default strategy, ``selection.strategy: column_generation`` (channels are added to the seed's layout while
the dose-volume model says they pay):

1. The seed's layout: :func:`plan_layout` on the seed's segments, exactly as ``--method rrt`` (same seed, same
   channels). Everything after this only adds, so no dwell position of the seed's plan is lost: the coverage
   radii cannot get worse, and the seed's dwell times stay feasible for the same dose-volume model.
2. Candidates: a superset of segments over the marked region in several layers
   (:func:`generate_superset`, ``selection.layers``), each checked for reachability by a quick obstacle-free
   arc-RRT; the hopeless never enter.
3. Column generation over channels: the dose-volume model (V100 maximized, hard D2cc, V150 cap, on
   ``selection.max_points`` points per structure) is solved by the LP sequence of :mod:`jointopt.dvlp`; its
   duals price every candidate that still fits beside the channels placed (reduced cost x T_max per dwell);
   the ``selection.price_top`` best are re-solved with their columns added, and the best of them that lifts
   the pooled V100 by at least ``selection.min_gain_percent`` gets an arc-RRT channel planned around the
   placed ones. A candidate whose channel is not found gets a no-good cut. Until nothing pays, the budget
   (``max_channels``, entry capacity) is used up, or no candidate fits.
4. Refinement (pipeline): CasADi/IPOPT of the channels (:mod:`jointopt.refine`).

``selection.strategy: milp`` keeps the first version: one IPIP selection MILP over the whole superset
(:func:`jointopt.selection.select_segments`), channels for the selected segments, no-good cuts, again.
The final dwell times come from the pipeline's dose stage, the same optimizer as every other method.
"""
from __future__ import annotations

import time

import numpy as np

from . import selection
from .candidates import generate_superset
from .dose import dose_rate_matrix
from . import dvlp
from .dosimetry import dose_points, structures, v150_fraction
from .geometry import segment_segment_distance
from .channels import ChannelObstacles
from .channels.layout import plan_layout
from .channels.rrt import ArcRRT, ArcSpace, RRTOptions
from .records import Layout


def entry_capacity(radius_mm: float, separation_mm: float) -> int:
    """How many channel entry points fit in E at the required separation: points of a hexagonal lattice of
    spacing ``separation_mm`` inside the disk (the densest packing; a lower bound on the true maximum)."""
    n = int(np.ceil(radius_mm / separation_mm)) + 1
    count = 0
    for i in range(-2 * n, 2 * n + 1):
        for j in range(-2 * n, 2 * n + 1):
            x = separation_mm * (i + 0.5 * j)
            y = separation_mm * (np.sqrt(3) / 2) * j
            count += x * x + y * y <= radius_mm**2 + 1e-9
    return int(count)


def precheck(case, env, segments, *, seed: int) -> tuple[list, list[str]]:
    """Keep the segments a quick obstacle-free arc-RRT can reach (either orientation, reversed when only the
    other works). Returns ``(kept segments, log lines)``."""
    sel = case.spec.selection
    opts = RRTOptions(max_iterations=sel.precheck_iterations, time_limit_s=0.15,
                      entry_sample_probability=case.planner.entry_sample_probability,
                      entry_connect_attempts=case.planner.entry_connect_attempts,
                      check_spacing_mm=case.planner.check_spacing_mm)
    rrt = ArcRRT(ArcSpace(case.channel.min_bend_radius_mm), env.checker(ChannelObstacles(), opts.check_spacing_mm),
                 case.entry, max_entry_angle_deg=case.channel.max_entry_angle_deg,
                 separation_mm=case.channel.separation_mm, options=opts)
    kept = []
    for s in segments:
        rng = np.random.default_rng([seed, 7, s.id])
        if rrt.plan(s, rng).status.solved:
            kept.append(s)
        elif rrt.plan(s.reversed(), rng).status.solved:
            kept.append(s.reversed())
    return kept, [f"pre-check: {len(kept)} of {len(segments)} candidate segments reachable from E"]


def plan_optimized(case, env, base_candidates, *, seed: int, progress=None) -> tuple[Layout, dict]:
    """Joint selection and channel planning (``selection.strategy``). Returns the layout (channels refined by
    the pipeline afterwards) and a record of the run for plan.json (``selection``)."""
    if case.spec.selection.strategy == "milp":
        return _plan_milp(case, env, base_candidates, seed=seed, progress=progress)
    return _plan_column_generation(case, env, base_candidates, seed=seed, progress=progress)


def _plan_milp(case, env, base_candidates, *, seed: int, progress=None) -> tuple[Layout, dict]:
    """Joint selection and channel planning by one MILP. Returns the layout (channels refined when enabled) and a record of
    the run for plan.json (``selection``: per-iteration log, solver status, objective, bound, gap)."""
    sel = case.spec.selection
    dspec = case.spec.dose
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    superset = generate_superset(case, env, base_candidates, max_candidates=sel.max_candidates, layers=1)
    timings["superset"] = time.perf_counter() - t0
    cands, log = precheck(case, env, superset, seed=seed)
    timings["precheck"] = time.perf_counter() - t0 - timings["superset"]
    record: dict = {"candidates": len(superset), "reachable": len(cands), "iterations": [], "log": log,
                    "timings_s": timings}
    if not cands:
        record["status"] = "infeasible"
        return Layout("optimized", (), (), (), notes=tuple(log)), record
    # dose-rate column blocks of every candidate
    dp = dose_points(case)
    P = np.vstack([s.dwell_positions_mm for s in cands])
    D = np.vstack([np.repeat(s.direction[None], len(s.dwell_positions_mm), 0) for s in cands])
    offsets = np.cumsum([0] + [len(s.dwell_positions_mm) for s in cands])
    blocks = [np.arange(offsets[k], offsets[k + 1]) for k in range(len(cands))]
    rates = [dose_rate_matrix(pts, P, D, source=case.dwell.source, air_kerma_strength_U=case.dwell.air_kerma_strength_U)
             for pts in dp.points_mm]
    structs = [selection.subsample_structure(s, sel.max_points, seed=seed) for s in structures(case, dp, rates)]
    targets = [s for s in structs if s.kind == "target"]
    oars = [s for s in structs if s.kind == "oar"]
    conflicts = _conflicts(cands, case.channel.separation_mm)
    timings["dose_matrices"] = time.perf_counter() - t0 - timings["superset"] - timings["precheck"]
    timings["milp"] = 0.0
    timings["channels"] = 0.0
    cap = entry_capacity(case.entry.radius_mm, case.channel.separation_mm)
    record.update({"conflicts": len(conflicts), "entry_capacity": cap, "max_channels": sel.max_channels})
    forbidden: set[int] = set()
    # warm start: the seed's own segments (the superset lists them first) -- the MILP starts from the seed's
    # layout and can only improve on it
    n_base = len(base_candidates.segments)
    warm = [i for i, s in enumerate(cands) if s.id < n_base][: sel.max_channels]
    best = None
    opts = selection.SelectionOptions(time_limit_s=sel.time_limit_s, mip_rel_gap=sel.mip_gap, compute_lp_bound=True)
    for it in range(sel.max_iterations):
        res = selection.select_segments(
            targets, oars, blocks, max_dwell_time_s=dspec.max_dwell_time_s, conflicts=conflicts,
            max_channels=sel.max_channels, entry_capacity=cap,
            v150_max_fraction=v150_fraction(dspec),
            forbidden_segments=sorted(forbidden), warm_start=warm, solver="HIGHS", options=opts)
        entry = {"iteration": it, "status": res.status, "objective": _num(res.objective), "bound": _num(res.bound),
                 "gap": _num(res.gap), "solve_time_s": res.solve_time_s,
                 "selected": [] if res.selected is None else [int(cands[i].id) for i in res.selected]}
        if res.selected is None or len(res.selected) == 0:
            entry["note"] = "no selection"
            record["iterations"].append(entry)
            break
        timings["milp"] += res.solve_time_s
        chosen = [cands[i] for i in res.selected]
        t_ch = time.perf_counter()
        layout = plan_layout(case, env, chosen, seed=seed, method="optimized",
                             reserve_segments=case.planner.reserve_segments)
        timings["channels"] += time.perf_counter() - t_ch
        got = {c.segment_id for c in layout.channels}
        failed = [i for i in res.selected if cands[i].id not in got]
        entry["reached"] = len(got)
        entry["no_good_cuts"] = [int(cands[i].id) for i in failed]
        record["iterations"].append(entry)
        if progress:
            progress(it, entry)
        score = (len(got), _num(res.objective) or -np.inf)
        if best is None or (not failed) or score > best[0]:
            best = (score, layout, res)
        if not failed:
            break
        forbidden |= set(int(i) for i in failed)
        warm = [int(i) for i in res.selected if i not in failed]
    _, layout, res = best
    record.update({"status": res.status, "objective": _num(res.objective), "bound": _num(res.bound),
                   "gap": _num(res.gap), "solver": res.solver, "n_binaries": int(res.n_binaries),
                   "time_s": time.perf_counter() - t0})
    return layout, record


def _plan_column_generation(case, env, base_candidates, *, seed: int, progress=None) -> tuple[Layout, dict]:
    sel = case.spec.selection
    dspec = case.spec.dose
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    base = plan_layout(case, env, base_candidates.segments, seed=seed, method="optimized",
                       reserve_segments=case.planner.reserve_segments)
    timings["seed_layout"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    superset = generate_superset(case, env, base_candidates, max_candidates=sel.max_candidates, layers=sel.layers,
                                 rng=np.random.default_rng([seed, 3]))
    n_base = len(base_candidates.segments)
    fresh = [s for s in superset if s.id >= n_base]  # the seed's own segments were tried in step 1
    cands, log = precheck(case, env, fresh, seed=seed)
    timings["superset_precheck"] = time.perf_counter() - t1
    channels = list(base.channels)
    cap = min(sel.max_channels, entry_capacity(case.entry.radius_mm, case.channel.separation_mm))
    record: dict = {"strategy": "column_generation", "seed_channels": len(channels), "candidates": len(superset),
                    "reachable": len(cands), "layers": sel.layers, "entry_capacity": cap, "iterations": [],
                    "log": log, "timings_s": timings, "v150_max_percent": dspec.v150_max_percent,
                    "dose_points_per_structure": sel.max_points}
    t1 = time.perf_counter()
    dp = dose_points(case)
    rng = np.random.default_rng([seed, 4])
    pts, vox = [], []  # the selection's subsample of every dose-point set (each point standing for more volume)
    for p, v in zip(dp.points_mm, dp.voxel_cm3):
        idx = np.sort(rng.choice(len(p), size=min(sel.max_points, len(p)), replace=False)) if len(p) else np.zeros(0, int)
        pts.append(p[idx])
        vox.append(v * len(p) / max(1, len(idx)))
    src, sk = case.dwell.source, case.dwell.air_kerma_strength_U
    is_target = [k == "target" for k in dp.kinds]

    def rates(P, D):
        return [dose_rate_matrix(p, P, D, source=src, air_kerma_strength_U=sk) for p in pts]

    def columns(chs):
        if not chs:
            return [np.zeros((len(p), 0)) for p in pts]
        return rates(np.vstack([c.dwell_positions_mm for c in chs]), np.vstack([c.dwell_directions for c in chs]))

    def split(cols):  # (target blocks, OAR blocks)
        return [c for c, t in zip(cols, is_target) if t], [c for c, t in zip(cols, is_target) if not t]

    def problem(cols):
        st = structures(case, dp, cols, points_mm=pts, voxel_cm3=vox)
        return dvlp.DVProblem.from_structures([s for s in st if s.kind == "target"], [s for s in st if s.kind == "oar"],
                                              max_dwell_time_s=dspec.max_dwell_time_s,
                                              v150_max_fraction=v150_fraction(dspec))

    cur = columns(channels)
    cand_cols = [rates(c.dwell_positions_mm, np.repeat(c.direction[None], len(c.dwell_positions_mm), 0))
                 for c in cands]
    timings["dose_matrices"] = time.perf_counter() - t1
    opts = RRTOptions.from_planner_spec(case.planner)
    space = ArcSpace(case.channel.min_bend_radius_mm)
    sep = case.channel.separation_mm
    placed = ChannelObstacles(spacing_mm=0.25)
    for c in channels:
        placed.add_polyline(c.axis_mm)
    used: set[int] = set()
    results = list(base.plan_results)
    added: list = []
    status = "no_candidates" if not cands else "converged"
    t1 = time.perf_counter()
    prob = problem(cur)
    lp = dvlp.solve_dose_volume_lp(prob, rounds=dspec.lp_rounds)
    record["objective_start"] = lp.objective
    record["v100_start"] = [float(x) for x in lp.v100_fraction]
    for it in range(sel.max_channels):
        if len(channels) >= cap:
            status = "budget"
            break
        fits = [i for i, c in enumerate(cands) if i not in used
                and placed.min_distance(np.linspace(c.start_mm, c.tip_mm, 24), upper_bound_mm=sep + 1).min() >= sep]
        entry = {"iteration": it, "objective": lp.objective, "v100": [float(x) for x in lp.v100_fraction],
                 "fitting_candidates": len(fits)}
        if not fits:
            record["iterations"].append(entry)
            status = "no_room" if cands else status
            break
        # first-order gain of each fitting candidate: T_max x its dwells' negative reduced costs (one pricing call)
        rc = dvlp.reduced_costs(prob, lp, *split([np.hstack([cand_cols[i][k] for i in fits]) for k in range(len(pts))]))
        ends = np.cumsum([len(cands[i].dwell_positions_mm) for i in fits])
        priced = [(float(prob.max_dwell_time_s * np.maximum(0.0, -r).sum()), i)
                  for r, i in zip(np.split(rc, ends[:-1]), fits)]
        priced.sort(key=lambda g: (-g[0], cands[g[1]].id))
        trials = []
        for g, i in priced[: sel.price_top]:
            if g <= 0:
                break
            p2 = prob.with_columns(*split(cand_cols[i]))
            # the LP sequence from scratch and from the current plan (the candidate's dwells at zero), the better
            # one: the second never loses, so a trial's gain is never negative
            start = np.concatenate([np.asarray(lp.dwell_times_s), np.zeros(len(cands[i].dwell_positions_mm))])
            r2 = max((dvlp.solve_dose_volume_lp(p2, rounds=dspec.lp_rounds, start=s0) for s0 in (None, start)),
                     key=lambda r: r.objective)
            trials.append((r2.objective - lp.objective, i, p2, r2, g))
        trials.sort(key=lambda x: (-x[0], cands[x[1]].id))
        entry["priced"] = [{"candidate": int(cands[i].id), "priced_gain": g, "gain": gain}
                           for gain, i, _, _, g in trials]
        entry["no_good_cuts"] = []
        accepted = None
        for gain, i, p2, r2, _ in trials:
            if gain < sel.min_gain_percent / 100.0:
                break
            res = _plan_one(case, env, placed, space, opts, cands[i], seed, len(channels))
            used.add(i)
            if res.status.solved:
                accepted = (i, p2, r2, res)
                break
            entry["no_good_cuts"].append(int(cands[i].id))
        if accepted is None:
            entry["accepted"] = None
            record["iterations"].append(entry)
            break
        i, prob, lp, res = accepted
        channels.append(res.channel)
        added.append(cands[i])
        results.append(res)
        placed.add_polyline(res.channel.axis_mm)
        entry["accepted"] = int(cands[i].id)
        entry["objective_after"] = lp.objective
        record["iterations"].append(entry)
        if progress:
            progress(it, entry)
    timings["column_generation"] = time.perf_counter() - t1
    record.update({"status": status, "objective": lp.objective, "v100": [float(x) for x in lp.v100_fraction],
                   "added_segments": [int(s.id) for s in added], "time_s": time.perf_counter() - t0})
    layout = Layout("optimized", tuple(channels), base.unreached, tuple(base.segments) + tuple(added),
                    tuple(results), notes=tuple(log))
    return layout, record


def _plan_one(case, env, placed, space, opts, segment, seed: int, channel_id: int):
    """Arc-RRT for one added segment around the placed channels (the other orientation if needed)."""
    rrt = ArcRRT(space, env.checker(placed.copy_with(None), opts.check_spacing_mm), case.entry,
                 max_entry_angle_deg=case.channel.max_entry_angle_deg, separation_mm=case.channel.separation_mm,
                 options=opts)
    rng = np.random.default_rng([seed, 11, segment.id])
    res = rrt.plan(segment, rng, channel_id=channel_id)
    if not res.status.solved and case.planner.try_reversed:
        res2 = rrt.plan(segment.reversed(), rng, channel_id=channel_id)
        if res2.status.solved:
            res = res2
    return res


def _conflicts(cands, separation_mm: float) -> list[tuple[int, int]]:
    a0 = np.array([s.start_mm for s in cands])
    a1 = np.array([s.tip_mm for s in cands])
    out = []
    for i in range(len(cands)):
        j = np.arange(i + 1, len(cands))
        if len(j) == 0:
            continue
        d = segment_segment_distance(np.repeat(a0[i:i + 1], len(j), 0), np.repeat(a1[i:i + 1], len(j), 0), a0[j], a1[j])
        out += [(i, int(k)) for k in j[d < separation_mm]]
    return out


def _num(x):
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None
