"""Joint dose-and-channel optimization (``--method optimized``): what the seed names as future work.

1. Candidates: a superset of the seed's dwell segments (:func:`generate_superset`), each checked for
   reachability by a quick obstacle-free arc-RRT (``selection.precheck_iterations``), both orientations; the
   hopeless never enter the model.
2. Selection: the IPIP-style dose-volume MILP of :func:`jointopt.selection.select_segments` over the
   candidates' dose-rate column blocks (V100 maximized, hard D2cc limits, pairwise conflicts between
   candidates closer than ``diameter + wall``, a channel budget and the entry-zone capacity).
3. The joint loop: plan channels for the selected segments (arc-RRT, most distant first, reserving the other
   selected segments); a segment whose channel is not found gets a no-good cut (forbidden) and the MILP is
   solved again, warm-started from the channels found; until every selected segment has a channel or
   ``selection.max_iterations``.
4. Refinement: CasADi/IPOPT of all channels together (:mod:`jointopt.refine`), sequential as the fallback; a
   refined channel that fails verification is replaced by its RRT path.
The final dwell times come from the pipeline's dose stage, the same optimizer as every other method.
"""
from __future__ import annotations

import time

import numpy as np

from . import selection
from .candidates import generate_superset
from .dose import dose_rate_matrix
from .dosimetry import dose_points
from .geometry import segment_segment_distance
from .planning import ChannelObstacles
from .planning.layout import plan_layout
from .planning.rrt import ArcRRT, ArcSpace, RRTOptions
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
    """Joint selection and channel planning. Returns the layout (channels refined when enabled) and a record of
    the run for plan.json (``selection``: per-iteration log, solver status, objective, bound, gap)."""
    sel = case.spec.selection
    dspec = case.spec.dose
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    superset = generate_superset(case, env, base_candidates, max_candidates=sel.max_candidates)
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
    targets, oars = [], []
    for name, kind, pts, vox in zip(dp.names, dp.kinds, dp.points_mm, dp.voxel_cm3):
        A = dose_rate_matrix(pts, P, D, source=case.dwell.source, air_kerma_strength_U=case.dwell.air_kerma_strength_U)
        vol = np.full(len(pts), vox)
        if kind == "target":
            rx = next(t.prescription_gy for t in case.targets if t.name == name)
            s = selection.Structure.target(A, vol, rx, name=name)
            targets.append(selection.subsample_structure(s, sel.max_points, seed=seed))
        else:
            lim = next(o.d2cc_limit_gy for o in case.oars if o.name == name)
            s = selection.Structure.oar(A, vol, lim, name=name)
            oars.append(selection.subsample_structure(s, sel.max_points, seed=seed))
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
            v150_max_fraction=None if sel.v150_max_percent is None else sel.v150_max_percent / 100,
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
