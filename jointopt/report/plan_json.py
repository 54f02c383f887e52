"""Plan records for plan.json (schema ``jointopt.plan/1``, see docs/plan-format.md) and summary.md. Files are
written by :mod:`jointopt.outdir` (atomic, never deletes a foreign file); the printable implant by
:mod:`jointopt.printable`."""
from __future__ import annotations

import numpy as np

PLAN_SCHEMA = "jointopt.plan/1"


def channel_dict(ch, *, dwell_times_s=None, min_clearance_mm=None) -> dict:
    return {
        "id": int(ch.id),
        "segment": int(ch.segment_id),
        "origin": ch.origin,
        "axis_mm": np.asarray(ch.axis_mm).tolist(),
        "dwell_positions_mm": np.asarray(ch.dwell_positions_mm).tolist(),
        "dwell_directions": np.asarray(ch.dwell_directions).tolist(),
        "dwell_times_s": None if dwell_times_s is None else [float(x) for x in dwell_times_s],
        "length_mm": ch.length_mm,
        "min_bend_radius_mm": _finite_or_none(ch.min_bend_radius_mm),
        "min_clearance_mm": min_clearance_mm,
        "pieces": [{"length_mm": p.length_mm, "bend_radius_mm": _finite_or_none(p.bend_radius_mm)}
                   for p in ch.pieces],
    }


def segment_dict(s) -> dict:
    return {"id": int(s.id), "start_mm": s.start_mm.tolist(), "tip_mm": s.tip_mm.tolist(),
            "direction": s.direction.tolist(), "dwell_positions_mm": s.dwell_positions_mm.tolist()}


def _finite_or_none(x):
    return float(x) if np.isfinite(x) else None
