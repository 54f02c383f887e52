"""Plan records for plan.json (schema ``jointopt.plan/1``, see docs/plan-format.md) and summary.md. Files are
written by :mod:`jointopt.outdir` (atomic, never deletes a foreign file); the printable implant by
:mod:`jointopt.printable`."""
from __future__ import annotations

import json

import numpy as np

from ..records import finite_or_none

PLAN_SCHEMA = "jointopt.plan/1"


def channel_dict(ch, *, dwell_times_s=None, min_clearance_mm=None) -> dict:
    return {
        "id": int(ch.id),
        "kind": ch.kind,
        "segment": int(ch.segment_id),
        "origin": ch.origin,
        "axis_mm": np.asarray(ch.axis_mm).tolist(),
        "dwell_positions_mm": np.asarray(ch.dwell_positions_mm).tolist(),
        "dwell_directions": np.asarray(ch.dwell_directions).tolist(),
        "dwell_times_s": None if dwell_times_s is None else [float(x) for x in dwell_times_s],
        "length_mm": ch.length_mm,
        "min_bend_radius_mm": finite_or_none(ch.min_bend_radius_mm),
        "min_clearance_mm": min_clearance_mm,
        "pieces": [{"length_mm": p.length_mm, "bend_radius_mm": finite_or_none(p.bend_radius_mm)}
                   for p in ch.pieces],
        **({} if ch.exit_mm is None else {"exit_mm": np.asarray(ch.exit_mm).tolist(), "lead_mm": float(ch.lead_mm)}),
    }


def segment_dict(s) -> dict:
    return {"id": int(s.id), "start_mm": s.start_mm.tolist(), "tip_mm": s.tip_mm.tolist(),
            "direction": s.direction.tolist(), "dwell_positions_mm": s.dwell_positions_mm.tolist()}




def case_summary(case) -> dict:
    """Small JSON-able description of a case (for plan.json)."""
    return {
        "name": case.name,
        "file": str(case.path),
        "content_sha256": case.content_sha256,
        "tandem": case.spec.tandem is not None,
        "interstitial": case.spec.interstitial is not None,
        "targets": {t.name: {"prescription_gy": t.prescription_gy, "volume_cm3": t.mesh.volume_mm3 / 1000}
                    for t in case.targets},
        "oars": {o.name: {"d2cc_limit_gy": o.d2cc_limit_gy, "volume_cm3": o.mesh.volume_mm3 / 1000}
                 for o in case.oars},
        "entry": {"center_mm": case.entry.center_mm.tolist(), "normal": case.entry.normal.tolist(),
                  "radius_mm": case.entry.radius_mm},
        "contours": {
            "overlaps": [{"structure": o.structure, "with": o.with_, "volume_mm3": o.volume_mm3,
                          "depth_mm": o.depth_mm, "action": o.action, "pieces": o.pieces,
                          "pieces_dropped": o.pieces_dropped} for o in case.overlaps],
            "cleaning": {c.field: {"file": c.file, "faces_before": c.faces_before, "faces_after": c.faces_after,
                                   "min_angle_before_deg": c.min_angle_before_deg,
                                   "min_angle_after_deg": c.min_angle_after_deg,
                                   "vertices_welded": c.vertices_welded, "faces_dropped": c.faces_dropped,
                                   "edges_collapsed": c.edges_collapsed, "edges_flipped": c.edges_flipped,
                                   "changed": c.changed, "reverted": c.reverted} for c in case.cleaning},
        },
    }


def plan_record(case, method: str, layout, cands, env) -> dict:
    """The plan.json record of one layout (stages add their records under their keys; see docs/plan-format.md)."""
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
                  "air_kerma_strength_U": case.dwell.air_kerma_strength_U,
                  "air_kerma_reference_datetime": case.dwell.air_kerma_reference_datetime},
        "stats": {"segments": len(layout.segments), "reached": len(layout.channels), "dwell_positions": n_dwell,
                  "marked_faces": cands.marked_faces, "marked_voxels": int(len(cands.voxel_points_mm)),
                  "voxels_covered_fraction": cands.coverage_fraction,
                  "clearance_grid_error_mm": env.field.error_mm, "planner_margin_mm": env.margin_mm,
                  "clearance_grid": None if env.grid is None else {
                      "spacings_mm": list(env.grid.spacings_mm), "errors_mm": list(env.grid.errors_mm),
                      "allowance_mm": env.grid.allowance_mm, "within": env.grid.within,
                      "mesh_problems": list(env.grid.problems)}},
        "channels": [channel_dict(c) for c in layout.channels],
        "segments": [segment_dict(s) for s in layout.segments],
        "unreached": [{"segment": int(s), "reason": r} for s, r in layout.unreached],
        "notes": [*case.notes, *layout.notes],
        "planner": [{"segment": int(s.id), "status": r.status.value, "iterations": r.iterations,
                     "time_s": r.time_s, "tree_size": r.tree_size}
                    for s, r in zip(layout.segments, layout.plan_results)],
        "coverage": {},
        "artifacts": {},
        "timings_s": {},
    }


def write_plan_json(plan: dict, directory) -> None:
    """The only writer of plan.json (strict JSON: no NaN or Infinity)."""
    from pathlib import Path

    (Path(directory) / "plan.json").write_text(json.dumps(plan, indent=1, allow_nan=False))


def channel_numbers(plan: dict) -> dict[int, int]:
    """Channel id -> its number on the implant (1, 2, ...): the connector order engraved on the entry face
    (``printable.connector_marks.connector_order_channel_ids``) when the plan has one, else the order of
    ``plan["channels"]``. The dwell table, the RT Plan's channel numbers and the report all use this."""
    ids = [int(c["id"]) for c in plan["channels"]]
    marks = (plan.get("printable") or {}).get("connector_marks") or {}
    order = [int(i) for i in marks.get("connector_order_channel_ids") or []]
    if sorted(order) != sorted(ids):
        order = ids
    return {cid: k + 1 for k, cid in enumerate(order)}
