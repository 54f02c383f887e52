"""The seed's Channel Layout Algorithm (Algorithm 1): segments most distant from E first, one arc-RRT per
segment, every channel found becomes an obstacle for the next."""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..constants import OBSTACLE_SPACING_MM, RNG_LAYOUT
from ..records import Channel, DwellSegment, Layout, PlanResult
from .environment import Environment
from .problem import make_planner, plan_segment
from .validity import ChannelObstacles


def order_segments(segments, entry_center_mm) -> list[DwellSegment]:
    """Decreasing distance of the segment's proximal end from the entry centre (ties by id)."""
    return sorted(segments, key=lambda s: (-float(np.linalg.norm(s.start_mm - entry_center_mm)), s.id))


def plan_layout(case, env: Environment, segments, *, seed: int, method: str = "rrt",
                reserve_segments: bool = True, fixed: tuple[Channel, ...] = (),
                progress: Callable[[int, PlanResult], None] | None = None) -> Layout:
    """Plan a channel for each segment. ``reserve_segments`` also keeps channels away from the segments still
    to be planned (an addition to the seed, which only avoids channels already found). ``fixed`` channels (the
    guides: tandem, needles) are placed first: they are obstacles from the start and the layout's first
    channels; the planned ones are numbered after them."""
    ordered = order_segments(segments, case.entry.center_mm)
    placed = ChannelObstacles(spacing_mm=OBSTACLE_SPACING_MM)
    for ch in fixed:
        placed.add_polyline(ch.axis_mm)
    channels, unreached, results = list(fixed), [], []
    for k, seg in enumerate(ordered):
        obstacles = placed.copy_with(None)
        if reserve_segments:
            for other in ordered[k + 1:]:
                obstacles.add_polyline(np.array([other.start_mm, other.tip_mm]))
        planner = make_planner(case, env, obstacles)
        res, _ = plan_segment(planner, seg, np.random.default_rng([seed, RNG_LAYOUT, seg.id]),
                              channel_id=len(channels), try_reversed=case.planner.try_reversed)
        results.append(res)
        if progress is not None:
            progress(k, res)
        if res.status.solved:
            channels.append(res.channel)
            placed.add_polyline(res.channel.axis_mm)
        else:
            unreached.append((seg.id, f"{res.status.value}: {res.reason}"))
    return Layout(method, tuple(channels), tuple(unreached), tuple(ordered), tuple(results))
