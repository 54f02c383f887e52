"""Runs the stages in order; the only module that knows the order.

load_case -> build_environment -> generate_candidates -> plan_layout (method) -> evaluate -> export
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from .candidates import generate_candidates
from .dosimetry import plan_dose
from .case import Case, case_summary
from .evaluate import COVERAGE_NS, coverage_radii, grid_points_in_mesh, verify_channels
from .export import PLAN_SCHEMA, build_printable, channel_dict, segment_dict, summary_markdown, write_outputs
from .planning import build_environment
from .planning.layout import plan_layout
from .baselines import plan_linear, plan_ring
from .joint import plan_optimized

METHODS = ("ring", "linear", "rrt", "optimized")
#: methods whose channels are printed into the implant (and so must pass verification)
PRINTED = ("linear", "rrt", "optimized")

#: target grid for the coverage metric (mm)
COVERAGE_GRID_MM = 1.0


class _Timer:
    def __init__(self, on_stage: Callable[[str], None] | None = None):
        self.timings: dict[str, float] = {}
        self._on_stage = on_stage

    @contextmanager
    def stage(self, name: str):
        if self._on_stage:
            self._on_stage(name)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0


def solve(case: Case, *, method: str = "optimized", out_dir: Path | None = None, dose: bool = True,
          progress: Callable[[str, int, int, object], None] | None = None) -> tuple[dict, Path | None]:
    """Plan one case with one method; returns ``(plan dict, output directory or None)``.

    ``dose=False`` skips the dose stage (dwell times stay null), for geometry-only runs. ``progress(kind, k, n,
    obj)`` is called with ``("stage", 0, 0, name)`` when a stage starts, and for ``rrt`` with ``("start", 0,
    n_segments, None)`` and ``("segment", k, n_segments, PlanResult)`` per segment."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    timer = _Timer((lambda name: progress("stage", 0, 0, name)) if progress else None)
    seed = case.planner.seed
    with timer.stage("environment"):
        env = build_environment(case, np.random.default_rng([seed, 1]))
    with timer.stage("candidates"):
        cands = generate_candidates(case, env, rng=np.random.default_rng([seed, 2]))
    if progress and method == "rrt":
        progress("start", 0, len(cands.segments), None)
    with timer.stage("channels"):
        if method == "rrt":
            layout = plan_layout(case, env, cands.segments, seed=seed, method=method,
                                 reserve_segments=case.planner.reserve_segments,
                                 progress=(lambda k, r: progress("segment", k, len(cands.segments), r)) if progress else None)
        elif method == "optimized":
            layout, sel_record = plan_optimized(case, env, cands, seed=seed)
        elif method == "linear":
            layout = plan_linear(case, env, cands)
        else:
            layout = plan_ring(case, env)
    refine_record = None
    if method == "optimized" and case.spec.selection.refine and layout.channels:
        with timer.stage("refine"):
            layout, refine_record = _refine(case, env, layout)
    plan = _plan_dict(case, method, layout, cands, env, timer)
    if method == "optimized":
        plan["selection"] = sel_record
        plan["refinement"] = refine_record
    carved = lumens = None
    if method in PRINTED:
        with timer.stage("verify"):
            viol, checks = verify_channels(case, plan["channels"])
        by_id = {c.channel_id: c for c in checks}
        for c in plan["channels"]:
            if c["id"] in by_id:
                c["min_clearance_mm"] = by_id[c["id"]].min_clearance_mm
        plan["verification"] = {"passed": not viol, "violations": viol}
        with timer.stage("implant"):
            carved, lumens, report = build_printable(case.implant.to_trimesh(), layout.channels,
                                                     case.channel.diameter_mm)
        plan["printable"] = report
    else:
        plan["verification"] = {"passed": None, "violations": [],
                                "note": "applicator channels are not printed; the implant rules do not apply"}
        plan["printable"] = None
    with timer.stage("coverage"):
        plan["coverage"], plan["coverage_points"] = _coverage(case, layout.channels)
    if dose:
        with timer.stage("dose"):
            plan["dose"], times = plan_dose(case, layout.channels)
        if times is not None:
            for c, t in zip(plan["channels"], times):
                c["dwell_times_s"] = [float(x) for x in t]
    plan["timings_s"] = dict(timer.timings)
    written = None
    if out_dir is not None:
        files = {}
        if carved is not None:
            files["implant.stl"] = carved
        if layout.channels and lumens is not None:
            files["channels.stl"] = lumens
        plan["artifacts"] = {"implant_mesh": "implant.stl" if "implant.stl" in files else None,
                             "channels_mesh": "channels.stl" if "channels.stl" in files else None}
        written = write_outputs(out_dir, plan, files, summary_markdown(plan))
    return plan, written


def _refine(case: Case, env, layout):
    """CasADi refinement of every channel (joint, sequential fallback); unverified ones keep the RRT path."""
    from dataclasses import replace

    from .refine import refine_channels

    segs = {s.id: s for s in layout.segments}
    chans = list(layout.channels)
    results, stats = refine_channels(case, env, chans, [segs.get(c.segment_id) for c in chans], joint=True)
    new = [r.channel for r in results]
    record = dict(stats)
    record["channels"] = [{"id": int(c.id), "status": r.status, "reason": r.reason, "iterations": int(r.iterations),
                           "replaced_by_rrt": bool(r.replaced_by_rrt), "initial_length_mm": float(r.initial_length_mm),
                           "final_length_mm": float(r.final_length_mm)} for c, r in zip(chans, results)]
    return replace(layout, channels=tuple(new)), record


def _coverage(case: Case, channels) -> tuple[dict, dict]:
    dwell = np.vstack([c.dwell_positions_mm for c in channels]) if channels else np.zeros((0, 3))
    cov, npts = {}, {}
    for t in case.targets:
        pts = grid_points_in_mesh(t.mesh.to_trimesh(), COVERAGE_GRID_MM)
        radii = coverage_radii(pts, dwell, COVERAGE_NS)
        cov[t.name] = {str(k): v for k, v in radii.items()}
        npts[t.name] = int(len(pts))
    return cov, {"grid_mm": COVERAGE_GRID_MM, "points": npts}


def _plan_dict(case: Case, method: str, layout, cands, env, timer) -> dict:
    ch = case.channel
    n_dwell = int(sum(len(c.dwell_positions_mm) for c in layout.channels))
    return {
        "schema": PLAN_SCHEMA,
        "case": case_summary(case),
        "method": method,
        "seed": case.planner.seed,
        "channel": {"diameter_mm": ch.diameter_mm, "min_bend_radius_mm": ch.min_bend_radius_mm,
                    "wall_mm": ch.wall_mm, "max_entry_angle_deg": ch.max_entry_angle_deg},
        "dwell": {"step_mm": case.dwell.step_mm, "source": case.dwell.source,
                  "air_kerma_strength_U": case.dwell.air_kerma_strength_U},
        "stats": {"segments": len(layout.segments), "reached": len(layout.channels), "dwell_positions": n_dwell,
                  "marked_faces": cands.marked_faces, "marked_voxels": int(len(cands.voxel_points_mm)),
                  "voxels_covered_fraction": cands.coverage_fraction,
                  "clearance_grid_error_mm": env.field.error_mm, "planner_margin_mm": env.margin_mm},
        "channels": [channel_dict(c) for c in layout.channels],
        "segments": [segment_dict(s) for s in layout.segments],
        "unreached": [{"segment": int(s), "reason": r} for s, r in layout.unreached],
        "notes": list(layout.notes),
        "planner": [{"segment": int(s.id), "status": r.status.value, "iterations": r.iterations,
                     "time_s": r.time_s, "tree_size": r.tree_size}
                    for s, r in zip(layout.segments, layout.plan_results)],
        "coverage": {},
        "artifacts": {"implant_mesh": "implant.stl", "channels_mesh": "channels.stl"},
        "timings_s": {},
    }
