"""Joint dose-and-channel optimization by column generation (``selection.strategy: column_generation``, the
default of ``--method optimized``): channels are added to the seed's layout while the dose-volume model says they
pay.

1. The seed's layout: :func:`plan_layout` on the seed's segments, exactly as ``--method rrt`` (same seed, same
   channels). Everything after this only adds, so no dwell position of the seed's plan is lost: the coverage
   radii cannot get worse, and the seed's dwell times stay feasible for the same dose-volume model.
2. Candidates: a superset of segments over the marked region in several layers
   (:func:`generate_superset`, ``selection.layers``), each checked for reachability by a quick obstacle-free
   arc-RRT (:func:`precheck`); the hopeless never enter.
3. Column generation over channels: the dose-volume model (V100 maximized, hard D2cc, V150 cap, on
   ``selection.max_points`` points per structure) is solved by the LP sequence
   (:mod:`jointopt.dose.optimize.lp_sequence`); its duals price every candidate that still fits beside the
   channels placed (reduced cost x T_max per dwell); the ``selection.price_top`` best are re-solved with their
   columns added, and the best of them that lifts the objective by at least ``selection.min_gain_percent`` gets
   an arc-RRT channel planned around the placed ones. A candidate whose channel is not found gets a no-good cut;
   a round whose every trial worth adding was a needle that was cut is followed by another (at most
   ``CG_CUT_ROUNDS`` such; the pool of ~1400 needles holds near-duplicates that fail together). After cut
   segments the search still stops: on corpus anatomy_16_rs going on added two implant channels that gained 1.8
   points on the subsample and cost 8.3 points of HR-CTV V100 on the full grid (the LP sequence is local).
   The search stops with a :class:`~jointopt.status.Status`: ``CONVERGED`` (nothing pays), ``BUDGET``
   (``max_channels`` or the entry capacity used up), ``NO_ROOM`` (no candidate fits) or ``NO_CANDIDATES``.
4. Refinement (pipeline): CasADi/IPOPT of the channels.

The final dwell times come from the pipeline's dose stage, the same optimizer as every other method.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..candidates import generate_superset
from ..channels import ChannelObstacles
from ..channels.guides import GuidePose, guide_dwell_positions, lead_length_mm, plan_guide, pose_of
from ..channels.layout import plan_layout
from ..channels.needles import OarTrees, needle_candidates, tissue_distance_mm
from .needle_milp import choose_needles, times_for, trial_objective, with_needles
from ..channels.problem import make_planner, plan_segment
from ..channels.rrt import RRTOptions
from ..constants import (CG_CUT_ROUNDS, OBSTACLE_SPACING_MM, PRECHECK_TIME_LIMIT_S, RNG_ADDED, RNG_PRECHECK, RNG_SELECTION_POINTS,
                         RNG_SUPERSET, SELECTION_SATURATED)
from ..dose.optimize.lp_sequence import DVProblem, reduced_costs, solve_dose_volume_lp
from ..dose.points import dose_points, subsample
from ..dose.scenarios import (NeedleTissue, implant_center_mm, needle_pose, pool_d2cc_gy, pool_discard, pool_rounds,
                              robust_scenarios, scenario_rate)
from ..dose.stage import structures, threshold_gy, v150_fraction
from ..dose.tg43 import dose_rate_matrix
from ..parallel import Background, fork_map
from ..records import ChannelKind, Layout
from ..status import Status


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
    opts = RRTOptions(max_iterations=sel.precheck_iterations, time_limit_s=PRECHECK_TIME_LIMIT_S,
                      entry_sample_probability=case.planner.entry_sample_probability,
                      entry_connect_attempts=case.planner.entry_connect_attempts,
                      check_spacing_mm=case.planner.check_spacing_mm)
    planner = make_planner(case, env, ChannelObstacles(), opts)

    def check(s):  # (each segment its own stream: the verdicts do not depend on the workers)
        res, planned = plan_segment(planner, s, np.random.default_rng([seed, RNG_PRECHECK, s.id]))
        return planned if res.status.solved else None

    kept = [p for p in fork_map(check, segments) if p is not None]
    return kept, [f"pre-check: {len(kept)} of {len(segments)} candidate segments reachable from E"]


def plan_column_generation(case, env, base_candidates, *, seed: int, fixed=(), progress=None) -> tuple[Layout, dict]:
    """Channels added to the seed's layout by column generation (module docstring). Returns the layout and a
    record of the run for plan.json (``selection``)."""
    sel = case.spec.selection
    dspec = case.spec.dose
    t0 = time.perf_counter()
    timings: dict[str, float] = {}

    def seed_layout():  # (independent of the superset: in a second process while this one builds the superset)
        ts = time.perf_counter()
        lay = plan_layout(case, env, base_candidates.segments, seed=seed, method="optimized",
                          reserve_segments=case.planner.reserve_segments, fixed=tuple(fixed))
        return lay, time.perf_counter() - ts

    background = Background(seed_layout)
    t1 = time.perf_counter()
    superset = generate_superset(case, env, base_candidates, max_candidates=sel.max_candidates, layers=sel.layers,
                                 rng=np.random.default_rng([seed, RNG_SUPERSET]))
    timings["superset"] = time.perf_counter() - t1
    base, timings["seed_layout"] = background.result()
    t1 = time.perf_counter()
    n_base = len(base_candidates.segments)
    fresh = [s for s in superset if s.id >= n_base]  # the seed's own segments were tried in step 1
    cands, log = precheck(case, env, fresh, seed=seed)
    timings["precheck"] = time.perf_counter() - t1
    channels = list(base.channels)
    cap = min(sel.max_channels, entry_capacity(case.entry.radius_mm, case.channel.separation_mm))
    record: dict = {"strategy": "column_generation", "seed_channels": len(channels), "candidates": len(superset),
                    "reachable": len(cands), "layers": sel.layers, "entry_capacity": cap, "iterations": [],
                    "log": log, "timings_s": timings, "v150_max_percent": dspec.v150_max_percent,
                    "dose_points_per_structure": sel.max_points}
    t1 = time.perf_counter()
    oar_trees = OarTrees(case)  # the needles' tissue checks (16 ms on gyn1)
    needles = needle_columns(case, env, fixed, oar_trees)
    pool = [Column("segment", int(c.id), c.dwell_positions_mm,
                   np.repeat(c.direction[None], len(c.dwell_positions_mm), 0), segment=c) for c in cands] + needles
    record["needle_candidates"] = len(needles)
    full = dose_points(case)
    n_full = max((len(p) for p in full.points_mm), default=0)
    n_points = sel.max_points
    while True:
        # the selection's subsample of every dose-point set (each point standing for more volume)
        smp = _Sample(case, full, n_points, seed, channels, pool)
        prob = smp.problem(smp.cur)
        lp = solve_dose_volume_lp(prob, rounds=dspec.lp_rounds)
        if lp.objective < SELECTION_SATURATED or n_points >= n_full:
            break
        # V100 = 100 % on the subsample while the full grid may not be covered: the LP fits the sampled points
        # and leaves their neighbours short, and no candidate can be priced; refine the sample
        log.append(f"selection: V100 {100 * lp.objective:.2f} % on {n_points} points per structure (saturated); "
                   f"refined to {2 * n_points}")
        n_points *= 2
    record["dose_points_per_structure"] = n_points
    if smp.scen is not None:  # priced by the robust model's duals (absent otherwise: nominal plans bit for bit)
        record["robust"] = {"scenarios": smp.scen.count, "mode": case.spec.robust.mode,
                            "priced_with": "the duals of every scenario's D2cc rows (all) or CVaR cuts (cvar)"}
        if len(smp.scen.pool):
            prob, lp, record["robust"]["pool"] = smp.pool_rounds(lp, dspec.lp_rounds)
    pts, cand_cols, split = smp.pts, smp.cand_cols, smp.split
    timings["dose_matrices"] = time.perf_counter() - t1
    opts = RRTOptions.from_planner_spec(case.planner)
    placed = ChannelObstacles(spacing_mm=OBSTACLE_SPACING_MM)
    for c in channels:
        placed.add_polyline(c.axis_mm)
    used: set[int] = set()
    results = list(base.plan_results)
    added: list = []
    placed_poses = [pose_of(c) for c in channels if c.kind != ChannelKind.IMPLANT]
    n_implant = sum(c.kind == ChannelKind.IMPLANT for c in channels)
    n_needles = sum(c.kind == ChannelKind.NEEDLE for c in channels)
    max_needles = case.spec.interstitial.max_needles if case.spec.interstitial is not None else 0
    status = Status.NO_CANDIDATES if not pool else Status.CONVERGED
    t1 = time.perf_counter()
    record["objective_start"] = lp.objective
    record["v100_start"] = [float(x) for x in lp.v100_fraction]
    cut_rounds = 0
    for it in range(sel.max_channels + max_needles + CG_CUT_ROUNDS):
        room = {"segment": n_implant < sel.max_channels, "needle": n_needles < max_needles}
        if len(channels) >= cap or not any(room.values()):
            status = Status.BUDGET
            break
        fits = [i for i, c in enumerate(pool)
                if i not in used and room[c.kind] and c.fits(placed, placed_poses, case)]
        entry = {"iteration": it, "objective": lp.objective, "v100": [float(x) for x in lp.v100_fraction],
                 "fitting_candidates": len(fits)}
        if not fits:
            record["iterations"].append(entry)
            status = Status.NO_ROOM if pool else status
            break
        # first-order gain of each fitting candidate: T_max x its dwells' negative reduced costs (one pricing call)
        rc = reduced_costs(prob, lp, *split([np.hstack([cand_cols[i][k] for i in fits]) for k in range(len(pts))]),
                           scenario_oar_rates=(lambda si, f=tuple(fits): smp.scenario_block(f, si)) if smp.scen else None)
        ends = np.cumsum([len(pool[i].positions_mm) for i in fits])
        priced = [(float(prob.max_dwell_time_s * np.maximum(0.0, -r).sum()), i)
                  for r, i in zip(np.split(rc, ends[:-1]), fits)]
        priced.sort(key=lambda g: (-g[0], pool[g[1]].id))
        trials = []
        for g, i in priced[: sel.price_top]:
            if g <= 0:
                break
            p2 = prob.with_columns(*split(cand_cols[i]), smp.candidate_scenarios(i) if smp.scen else None)
            # the LP sequence from scratch and from the current plan (the candidate's dwells at zero), the better
            # one: the second never loses, so a trial's gain is never negative
            start = np.concatenate([np.asarray(lp.dwell_times_s), np.zeros(len(pool[i].positions_mm))])
            r2 = max((solve_dose_volume_lp(p2, rounds=dspec.lp_rounds, start=s0) for s0 in (None, start)),
                     key=lambda r: r.objective)
            trials.append((r2.objective - lp.objective, i, p2, r2, g))
        trials.sort(key=lambda x: (-x[0], pool[x[1]].id))
        entry["priced"] = [{"candidate": pool[i].label, "priced_gain": g, "gain": gain}
                           for gain, i, _, _, g in trials]
        entry["no_good_cuts"] = []
        accepted = None
        for gain, i, p2, r2, _ in trials:
            if gain < sel.min_gain_percent / 100.0:
                break
            res = pool[i].plan(case, env, placed, opts, seed, len(channels))
            used.add(i)
            if res.status.solved:
                accepted = (i, p2, r2, res)
                break
            entry["no_good_cuts"].append(pool[i].label)
        if accepted is None:
            entry["accepted"] = None
            record["iterations"].append(entry)
            if entry["no_good_cuts"] and cut_rounds < CG_CUT_ROUNDS and all(
                    str(c).startswith("n") for c in entry["no_good_cuts"]):
                cut_rounds += 1  # every trial worth adding was a needle cut: the next best are priced without them
                continue
            break
        i, prob, lp, res = accepted
        channels.append(res.channel)
        placed.add_polyline(res.channel.axis_mm)
        if pool[i].kind == "segment":
            added.append(pool[i].segment)
            results.append(res)
            n_implant += 1
        else:
            placed_poses.append(pool[i].pose)
            n_needles += 1
            log.append(f"needle {pool[i].label}: exit {np.round(pool[i].pose.exit_mm, 1).tolist()} mm, "
                       f"{pool[i].pose.length_mm:.1f} mm in tissue, lead {pool[i].lead_mm:g} mm ({res.reason})")
        entry["accepted"] = pool[i].label
        entry["objective_after"] = lp.objective
        record["iterations"].append(entry)
        if progress:
            progress(it, entry)
    timings["column_generation"] = time.perf_counter() - t1
    if sel.needle_program and max_needles and smp.scen is None and any(c.kind == "needle" for c in pool):
        # (robust plans keep column generation's needles: the program is nominal)
        t1 = time.perf_counter()
        channels, record["needle_program"] = _needle_program(case, env, smp, pool, cand_cols, split, channels,
                                                             max_needles, opts, seed, dspec.lp_rounds)
        n_needles = sum(c.kind == ChannelKind.NEEDLE for c in channels)
        timings["needle_program"] = time.perf_counter() - t1
        prog = record["needle_program"]
        log.append(f"needle program: {prog.get('kept', prog.get('status'))}; pool {prog.get('pool_size', 0)}, "
                   f"chosen {prog.get('chosen')}, gap {prog.get('gap')}")
    record.update({"status": status.value, "objective": lp.objective, "v100": [float(x) for x in lp.v100_fraction],
                   "added_segments": [int(s.id) for s in added], "added_needles": n_needles,
                   "time_s": time.perf_counter() - t0})
    layout = Layout("optimized", tuple(channels), base.unreached, tuple(base.segments) + tuple(added),
                    tuple(results), notes=tuple(log))
    return layout, record


def _needle_program(case, env, smp, pool, cand_cols, split, channels, budget: int, opts, seed: int, lp_rounds: int):
    """Column generation's needles chosen again by one integer program over a priced pool
    (:mod:`jointopt.select.needle_milp`); the program's set replaces them when the LP sequence on the subsample
    says it is better and every one of its guides is planned. Returns ``(channels, record)``."""
    base = [c for c in channels if c.kind != ChannelKind.NEEDLE]
    mine = [c for c in channels if c.kind == ChannelKind.NEEDLE]
    placed = ChannelObstacles(spacing_mm=OBSTACLE_SPACING_MM)
    for c in base:
        placed.add_polyline(c.axis_mm)
    poses = [pose_of(c) for c in base if c.kind != ChannelKind.IMPLANT]
    key = {(tuple(np.round(pool[i].pose.exit_mm, 9)), tuple(np.round(pool[i].pose.direction, 9))): i
           for i, c in enumerate(pool) if c.kind == "needle"}
    keep_pool = [key.get((tuple(np.round(pose_of(c).exit_mm, 9)), tuple(np.round(pose_of(c).direction, 9))))
                 for c in mine]
    if any(k is None for k in keep_pool):
        return channels, {"status": "skipped: a placed needle is not a candidate"}
    fit = [i for i, c in enumerate(pool) if c.kind == "needle" and (i in keep_pool or c.fits(placed, poses, case))]
    sub = [pool[i] for i in fit]
    sub_cols = [cand_cols[i] for i in fit]
    keep = [fit.index(i) for i in keep_pool]
    prob_base = smp.problem(smp.columns(base))
    lp_base = solve_dose_volume_lp(prob_base, rounds=lp_rounds)
    # column generation's needles on the plan without them, in that order
    r_cg = solve_dose_volume_lp(with_needles(prob_base, split, sub_cols, keep), rounds=lp_rounds)
    obj_cg, t_ref = r_cg.objective, np.asarray(r_cg.dwell_times_s)
    chosen, rec = choose_needles(case, prob_base, lp_base, sub, sub_cols, split, keep=keep, budget=budget,
                                 t_ref=t_ref)
    rec["objective_column_generation"] = obj_cg
    t_prog = rec.pop("program_times_s", None)
    if chosen is None or set(chosen) == set(keep):
        rec["kept"] = "column generation's needles" + ("" if chosen is None else " (the program chose them too)")
        return channels, rec
    sizes = {i: len(c.positions_mm) for i, c in enumerate(sub)}
    nb = prob_base.n_dwells
    starts = (t_prog, times_for(nb, sizes, t_ref, keep, chosen))
    obj_new, _ = trial_objective(prob_base, split, sub_cols, chosen, lp_rounds, starts)
    rec["objective_program"] = obj_new
    if obj_new <= obj_cg + 1e-9:
        rec["kept"] = "column generation's needles (the program's set is not better on the LP sequence)"
        return channels, rec
    planned, ids = [], []
    next_id = max(c.id for c in channels) + 1
    for i in chosen:
        res = sub[i].plan(case, env, placed, opts, seed, next_id)
        if res.status.solved:
            planned.append(res.channel)
            ids.append(i)
            placed.add_polyline(res.channel.axis_mm)
            next_id += 1
    if ids != chosen:
        rec["not_planned"] = [sub[i].label for i in chosen if i not in ids]
        obj_new, _ = trial_objective(prob_base, split, sub_cols, ids, lp_rounds,
                                     (times_for(nb, sizes, t_ref, keep, ids),))
        rec["objective_program_planned"] = obj_new
        if obj_new <= obj_cg + 1e-9:
            rec["kept"] = "column generation's needles (the program's planned set is not better)"
            return channels, rec
    rec["kept"] = "the program's needles"
    rec["replaced"] = [sub[i].label for i in keep]
    return list(base) + planned, rec


def _plan_added(case, env, placed, opts, segment, seed: int, channel_id: int):
    """Arc-RRT for one added segment around the placed channels (the other orientation if needed)."""
    planner = make_planner(case, env, placed.copy_with(None), opts)
    res, _ = plan_segment(planner, segment, np.random.default_rng([seed, RNG_ADDED, segment.id]),
                          channel_id=channel_id, try_reversed=case.planner.try_reversed)
    return res


@dataclass(frozen=True, slots=True)
class Column:
    """A candidate of column generation: an implant dwell segment or an interstitial needle, with its dwell
    positions (k, 3) and source directions (k, 3), a test that it still fits beside the channels placed, and
    how to plan its channel."""

    kind: str  # "segment" | "needle"
    id: int
    positions_mm: np.ndarray
    directions: np.ndarray
    segment: object = None  # DwellSegment (kind "segment")
    pose: GuidePose | None = None  # kind "needle"
    lead_mm: float = 0.0

    @property
    def label(self):
        return int(self.id) if self.kind == "segment" else f"n{self.id}"

    def fits(self, placed: ChannelObstacles, poses, case) -> bool:
        sep = case.channel.separation_mm
        if self.kind == "segment":
            c = self.segment
            return placed.min_distance(np.linspace(c.start_mm, c.tip_mm, 24), upper_bound_mm=sep + 1).min() >= sep
        lead = self.pose.exit_mm - np.linspace(0.0, self.lead_mm, 8)[:, None] * self.pose.direction
        if placed.min_distance(lead, upper_bound_mm=sep + 1).min() < sep:
            return False
        # the OAR rules of its own tissue part were checked when it was made (needle_candidates); what the
        # channels placed since can break is the separation from their tissue parts
        return not any(tissue_distance_mm(self.pose, o) < case.spec.interstitial.separation_mm - 1e-9
                       for o in poses)

    def plan(self, case, env, placed, opts, seed: int, channel_id: int):
        if self.kind == "segment":
            return _plan_added(case, env, placed, opts, self.segment, seed, channel_id)
        res, _ = plan_guide(case, env, placed.copy_with(None), self.pose, channel_id=channel_id, seed=seed)
        return res


def needle_columns(case, env, fixed, trees: OarTrees | None = None) -> list[Column]:
    """The case's needle candidates (``interstitial`` block) as columns: each with its lead (the shortest with
    full wall clearance; a candidate without one is dropped) and its dwell positions from the tip back to the
    start of the lead."""
    spec = case.spec.interstitial
    if spec is None or spec.max_needles == 0:
        return []
    tandem = next((pose_of(c) for c in fixed if c.kind == ChannelKind.TANDEM), None)
    wall_req = env.checker(ChannelObstacles(), case.planner.check_spacing_mm).wall_requirement_mm
    out = []
    for k, pose in enumerate(needle_candidates(case, tandem=tandem, trees=trees)):
        lead = lead_length_mm(env, pose, wall_req)
        if lead is None:
            continue
        pos = guide_dwell_positions(pose, lead, case.dwell.step_mm)
        if len(pos) == 0:
            continue
        out.append(Column("needle", k, pos, np.repeat(np.asarray(pose.direction)[None], len(pos), 0), pose=pose,
                          lead_mm=lead))
    return out


class _Sample:
    """The selection's dose model on a subsample of ``n_points`` points per structure: dose-rate columns of the
    placed channels (``cur``) and of every candidate (``cand_cols``), and the dose-volume problem of a set of
    columns."""

    def __init__(self, case, full, n_points: int, seed: int, channels, pool):
        self.case = case
        self.dp, _ = subsample(full, n_points, np.random.default_rng([seed, RNG_SELECTION_POINTS]))
        self.pts = self.dp.points_mm
        self.is_target = [k == "target" for k in self.dp.kinds]
        self.cur = self.columns(channels)
        self.cand_cols = [self.rates(c.positions_mm, c.directions) for c in pool]
        # robust: the scenarios' OAR rates of the placed channels now, of a candidate when it is priced in a
        # scenario whose rows have a dual (cached per candidate and scenario)
        self.scen = robust_scenarios(case, implant_center_mm(case)) if case.spec.robust is not None else None
        self.pool = pool
        self._scen_cache: dict = {}
        self.cur_scen = ()
        self._cur = None
        if self.scen is not None:
            self.model = list(range(self.scen.count))  # the scenario numbers in the model (pool ones appended)
            if channels:
                P = np.vstack([c.dwell_positions_mm for c in channels])
                poses = [(needle_pose(c), len(c.dwell_positions_mm)) for c in channels]
                self._cur = (P, np.vstack([c.dwell_directions for c in channels]), NeedleTissue.from_poses(P, poses))
            self.cur_scen = tuple(self._current_scenario(s) for s in self.model)

    @property
    def oar_pts(self):
        return [p for p, t in zip(self.pts, self.is_target) if not t]

    def _rate_args(self):
        return {"source": self.case.dwell.source, "air_kerma_strength_U": self.case.dwell.air_kerma_strength_U}

    def _current_scenario(self, s: int):
        if self._cur is None:
            return tuple(np.zeros((len(p), 0)) for p in self.oar_pts)
        P, D, tissue = self._cur
        return scenario_rate(self.scen, s, self.oar_pts, P, D, tissue=tissue, **self._rate_args())

    def _candidate_scenario(self, i: int, si: int):
        """Candidate ``i``'s rates in the model's ``si``-th scenario."""
        key = (i, self.model[si])
        if key not in self._scen_cache:
            c = self.pool[i]
            tissue = NeedleTissue.from_poses(c.positions_mm, [(c.pose, len(c.positions_mm))])
            self._scen_cache[key] = scenario_rate(self.scen, self.model[si], self.oar_pts, c.positions_mm,
                                                  c.directions, tissue=tissue, **self._rate_args())
        return self._scen_cache[key]

    def candidate_scenarios(self, i: int):
        """Per scenario, per OAR, candidate ``i``'s rates (for a trial LP with its columns)."""
        return tuple(self._candidate_scenario(i, si) for si in range(len(self.model)))

    def pool_rounds(self, lp, lp_rounds: int):
        """The check pool on the placed channels (as the dose stage's, :func:`jointopt.dose.stage._pool_rounds`):
        the pool displacements that matter join the selection's scenarios before any candidate is priced, so the
        layout is chosen against them too. Returns ``(problem, LP result, record)``."""
        rob = self.case.spec.robust
        discard = pool_discard(self.scen, rob.pool_within)
        oars = [(n, v) for n, k, v in zip(self.dp.names, self.dp.kinds, self.dp.voxel_cm3) if k == "oar"]
        limits = [threshold_gy(self.case, n, "oar") for n, _ in oars]
        state = {"prob": self.problem(self.cur), "lp": lp}
        if self._cur is None or not oars:
            return state["prob"], lp, {"rounds": 0, "added": 0}
        P, D, tissue = self._cur

        def grow(worst) -> bool:
            self.model += [self.scen.count + int(i) for i in worst]
            self.cur_scen = self.cur_scen + tuple(self._current_scenario(self.scen.count + int(i)) for i in worst)
            state["prob"] = self.problem(self.cur)
            state["lp"] = solve_dose_volume_lp(state["prob"], rounds=lp_rounds)
            return True

        rounds, added, _ = pool_rounds(self.scen, limits, discard=discard, grow=grow, d2cc_at=lambda: pool_d2cc_gy(
            self.scen, self.oar_pts, [v for _, v in oars], P, D, state["lp"].dwell_times_s, tissue=tissue,
            **self._rate_args()))
        return state["prob"], state["lp"], {"rounds": rounds, "added": len(added)}

    def scenario_block(self, fits, si: int):
        """Per OAR, the rates of the candidates ``fits`` (stacked in that order) in scenario ``si`` (pricing)."""
        per = [self._candidate_scenario(i, si) for i in fits]
        return [np.hstack([p[k] for p in per]) for k in range(len(self.oar_pts))]

    def rates(self, P, D):
        src, sk = self.case.dwell.source, self.case.dwell.air_kerma_strength_U
        return [dose_rate_matrix(p, P, D, source=src, air_kerma_strength_U=sk) for p in self.pts]

    def columns(self, chs):
        if not chs:
            return [np.zeros((len(p), 0)) for p in self.pts]
        return self.rates(np.vstack([c.dwell_positions_mm for c in chs]), np.vstack([c.dwell_directions for c in chs]))

    def split(self, cols):  # (target blocks, OAR blocks)
        return ([c for c, t in zip(cols, self.is_target) if t], [c for c, t in zip(cols, self.is_target) if not t])

    def problem(self, cols):
        dspec = self.case.spec.dose
        st = structures(self.case, self.dp, cols)
        prob = DVProblem.from_structures([s for s in st if s.kind == "target"], [s for s in st if s.kind == "oar"],
                                         max_dwell_time_s=dspec.max_dwell_time_s,
                                         v150_max_fraction=v150_fraction(dspec))
        if self.scen is None:
            return prob
        rob = self.case.spec.robust
        return prob.with_scenarios(self.cur_scen, rob.mode, rob.confidence)
