"""One planning problem: a channel from the entry zone to one dwell segment around given obstacles.

The only place that builds an :class:`ArcRRT` for a case and the only "else try the segment travelled the other
way" (the seed's layout, the optimized method's added channels and its reachability pre-check all call it).
"""
from __future__ import annotations

import numpy as np

from ..records import DwellSegment, PlanResult
from ..status import Status
from .environment import Environment
from .rrt import ArcRRT, ArcSpace, RRTOptions
from .validity import ChannelObstacles


def make_planner(case, env: Environment, obstacles: ChannelObstacles, options: RRTOptions | None = None) -> ArcRRT:
    """The arc-RRT of ``case`` (its bend radius, entry zone, entry cone and separation) in ``env`` around
    ``obstacles``; ``options`` default to the case's ``planner`` block."""
    opts = options if options is not None else RRTOptions.from_planner_spec(case.planner)
    return ArcRRT(ArcSpace(case.channel.min_bend_radius_mm), env.checker(obstacles, opts.check_spacing_mm),
                  case.entry, max_entry_angle_deg=case.channel.max_entry_angle_deg,
                  separation_mm=case.channel.separation_mm, options=opts)


def plan_segment(planner: ArcRRT, segment: DwellSegment, rng: np.random.Generator, *, channel_id: int = 0,
                 try_reversed: bool = True) -> tuple[PlanResult, DwellSegment]:
    """Plan a channel to ``segment``; if that fails and ``try_reversed``, to the segment travelled the other way.

    Returns ``(result, segment planned)``: the reversed segment when that is the one that worked. The result
    counts the iterations and time of both tries; when both fail it is the reversed try's, unless the first
    failed for another reason than an invalid start (its reason is the more telling one)."""
    res = planner.plan(segment, rng, channel_id=channel_id)
    if res.status.solved or not try_reversed:
        return res, segment
    rev = segment.reversed()
    res2 = planner.plan(rev, rng, channel_id=channel_id)
    if res2.status.solved or res.status == Status.INVALID_START:
        return _merge(res2, res), (rev if res2.status.solved else segment)
    return _merge(res, res2), segment


def _merge(kept: PlanResult, other: PlanResult) -> PlanResult:
    return PlanResult(kept.status, kept.channel, kept.reason, kept.iterations + other.iterations,
                      kept.time_s + other.time_s, kept.tree_size, kept.tree_points_mm)
