"""The seed's Channel Layout Algorithm (Algorithm 1): segments most distant from E first, one arc-RRT per
segment, every channel found becomes an obstacle for the next."""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..records import DwellSegment, Layout, PlanResult
from ..status import Status
from . import Environment
from .rrt import ArcRRT, ArcSpace, RRTOptions
from .validity import ChannelObstacles


def order_segments(segments, entry_center_mm) -> list[DwellSegment]:
    """Decreasing distance of the segment's proximal end from the entry centre (ties by id)."""
    return sorted(segments, key=lambda s: (-float(np.linalg.norm(s.start_mm - entry_center_mm)), s.id))


def plan_layout(case, env: Environment, segments, *, seed: int, method: str = "rrt",
                reserve_segments: bool = True,
                progress: Callable[[int, PlanResult], None] | None = None) -> Layout:
    """Plan a channel for each segment. ``reserve_segments`` also keeps channels away from the segments still
    to be planned (an addition to the seed, which only avoids channels already found)."""
    opts = RRTOptions.from_planner_spec(case.planner)
    space = ArcSpace(case.channel.min_bend_radius_mm)
    ordered = order_segments(segments, case.entry.center_mm)
    placed = ChannelObstacles(spacing_mm=0.25)
    channels, unreached, results = [], [], []
    for k, seg in enumerate(ordered):
        obstacles = placed.copy_with(None)
        if reserve_segments:
            for other in ordered[k + 1:]:
                obstacles.add_polyline(np.array([other.start_mm, other.tip_mm]))
        rrt = ArcRRT(space, env.checker(obstacles, opts.check_spacing_mm), case.entry,
                     max_entry_angle_deg=case.channel.max_entry_angle_deg, separation_mm=case.channel.separation_mm,
                     options=opts)
        rng = np.random.default_rng([seed, seg.id])
        res = rrt.plan(seg, rng, channel_id=len(channels))
        if not res.status.solved and case.planner.try_reversed:
            rev = seg.reversed()
            res2 = rrt.plan(rev, rng, channel_id=len(channels))
            if res2.status.solved or res.status == Status.INVALID_START:
                res = _merge(res2, res)
        results.append(res)
        if progress is not None:
            progress(k, res)
        if res.status.solved:
            channels.append(res.channel)
            placed.add_polyline(res.channel.axis_mm)
        else:
            unreached.append((seg.id, f"{res.status.value}: {res.reason}"))
    return Layout(method, tuple(channels), tuple(unreached), tuple(ordered), tuple(results))


def _merge(new: PlanResult, old: PlanResult) -> PlanResult:
    return PlanResult(new.status, new.channel, new.reason, new.iterations + old.iterations, new.time_s + old.time_s,
                      new.tree_size, new.tree_points_mm)
