"""Guides: channels that leave the implant, to reach disease beyond the cavity (the intrauterine tandem; the
interstitial needles will share this shape).

A guide is a straight *tissue part* from an exit point on the implant surface (the guide hole) to its tip,
reached inside the implant by a curvature-constrained channel from E that arrives at the exit with the guide's
direction. The last stretch inside, the *lead*, is straight and pierces the wall at the exit by design: it
runs from the deepest point with full wall clearance (``lead_mm`` before the exit) to the exit and is exempt
from the wall-clearance rule, as the entry disk is; every other rule holds on it. Inside the implant the guide
is planned like any channel: a straight channel from E when that is valid (the natural tandem along the cavity
axis), else the arc-RRT to the lead with the exit pose fixed, exactly as it fixes a dwell segment's pose.

Dwell positions lie on the tissue part and the lead, every ``dwell.step_mm`` from the tip (the first one
``TIP_TO_FIRST_DWELL_MM`` before it): the source dwells in the uterine canal and in the cervix.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import GUIDE_LEAD_MAX_MM, GUIDE_LEAD_STEP_MM, GUIDE_PROXY_MM, RNG_GUIDES, TOL
from ..geometry import dwell_positions_on_segment, frozen, normalize, perpendicular
from ..records import ArcPiece, Channel, ChannelKind, DwellSegment, PlanResult
from ..status import Status
from .environment import Environment
from .problem import make_planner, plan_segment
from .rrt import make_channel
from .validity import ChannelObstacles

#: the kinds of channel (:class:`jointopt.records.ChannelKind`, the one vocabulary), by their old names
KIND_IMPLANT, KIND_TANDEM, KIND_NEEDLE, KIND_APPLICATOR = (ChannelKind.IMPLANT, ChannelKind.TANDEM, ChannelKind.NEEDLE,
                                                           ChannelKind.APPLICATOR)


@dataclass(frozen=True, slots=True)
class GuidePose:
    """Where a guide leaves the implant: ``exit_mm`` (3,) on the implant surface, ``direction`` (3,) unit, into
    the tissue; ``length_mm`` of the tissue part beyond the exit."""

    kind: str
    exit_mm: np.ndarray
    direction: np.ndarray
    length_mm: float


def pose_of(channel) -> GuidePose:
    """A planned guide's pose, read back from its channel (``exit_mm`` set; the axis ends at the tissue tip)."""
    e = np.asarray(channel.exit_mm, dtype=float)
    tip = np.asarray(channel.axis_mm, dtype=float)[-1]
    length = float(np.linalg.norm(tip - e))
    return GuidePose(channel.kind, e, (tip - e) / length, length)


def tandem_pose(case) -> GuidePose | None:
    """The case's tandem (``tandem:`` block) as a pose, or None without one. Defaults: the os where the cavity
    axis (the inward entry normal from the entry centre) leaves the implant's distal end; the direction that
    axis."""
    spec = case.spec.tandem
    if spec is None:
        return None
    direction = case.entry.inward if spec.direction is None else normalize(np.asarray(spec.direction, dtype=float))
    if spec.os_mm is None:
        exit_mm = axis_exit(case.implant.to_trimesh(), case.entry.center_mm, case.entry.inward)
    else:
        exit_mm = np.asarray(spec.os_mm, dtype=float)
    return GuidePose(KIND_TANDEM, frozen(exit_mm), frozen(direction), float(spec.length_mm))


def axis_exit(implant, origin, direction) -> np.ndarray:
    """First point where the ray from just inside ``origin`` along ``direction`` leaves the implant (mm)."""
    direction = np.asarray(direction, dtype=float)
    o = np.asarray(origin, dtype=float) + 1e-3 * direction
    locs, _, _ = implant.ray.intersects_location(o[None], direction[None], multiple_hits=True)
    d = (locs - o) @ direction if len(locs) else np.zeros(0)
    if not np.any(d > 1e-6):
        raise ValueError("the cavity axis never leaves the implant")
    return locs[np.argmin(np.where(d > 1e-6, d, np.inf))]


def lead_length_mm(env: Environment, pose: GuidePose, wall_requirement_mm: float) -> float | None:
    """The shortest lead: the smallest depth (in steps of ``GUIDE_LEAD_STEP_MM``) behind the exit, along the
    guide's direction, at which the channel has its full wall clearance (and a straight proxy of
    ``GUIDE_PROXY_MM`` behind it too). None when there is none within ``GUIDE_LEAD_MAX_MM``."""
    d = np.asarray(pose.direction)
    depths = np.arange(GUIDE_LEAD_STEP_MM, GUIDE_LEAD_MAX_MM + 1e-9, GUIDE_LEAD_STEP_MM)
    for lead in depths:
        pts = pose.exit_mm - (lead + np.linspace(0.0, GUIDE_PROXY_MM, 5))[:, None] * d
        if np.all(env.field(pts) >= wall_requirement_mm) and np.all(env.walls.height_mm(pts) >= 0):
            return float(lead)
    return None


def guide_dwell_positions(pose: GuidePose, lead_mm: float, step_mm: float) -> np.ndarray:
    """Dwell positions (k, 3), tip side first, from the tip back to the start of the lead."""
    tip = pose.exit_mm + pose.length_mm * pose.direction
    start = pose.exit_mm - lead_mm * pose.direction
    return dwell_positions_on_segment(start, tip, step_mm)


def plan_guide(case, env: Environment, obstacles: ChannelObstacles, pose: GuidePose, *, channel_id: int,
               seed: int) -> tuple[PlanResult, float]:
    """Plan the inside part of a guide around ``obstacles``; returns ``(result, lead_mm)``. The result's channel
    (kind ``pose.kind``, ``exit_mm`` set) runs from E through the exit to the tissue tip."""
    checker = env.checker(obstacles, case.planner.check_spacing_mm)
    lead = lead_length_mm(env, pose, checker.wall_requirement_mm)
    if lead is None:
        return PlanResult(Status.INVALID_START, None, f"no point within {GUIDE_LEAD_MAX_MM:g} mm behind the "
                          f"{pose.kind} exit has the wall clearance", 0, 0.0, 0), 0.0
    d = np.asarray(pose.direction)
    lead_start = pose.exit_mm - lead * d
    tip = pose.exit_mm + pose.length_mm * d
    dwells = guide_dwell_positions(pose, lead, case.dwell.step_mm)
    guide_seg = DwellSegment(-1, frozen(lead_start), frozen(tip), frozen(d), dwells)
    straight = _straight_from_entry(case, checker, pose, lead_start)
    if straight is not None:
        pieces = [ArcPiece(frozen(straight), frozen(d), frozen(perpendicular(d)), 0.0,
                           float(np.linalg.norm(tip - straight)))]
        ch = make_channel(channel_id, guide_seg, pieces, TOL.axis_spacing_mm, origin="guide")
        return PlanResult(Status.EXACT_SOLUTION, _as_guide(ch, pose, lead), "straight from E", 0, 0.0, 1), lead
    proxy = DwellSegment(-1, frozen(lead_start - GUIDE_PROXY_MM * d), frozen(lead_start), frozen(d),
                         frozen(np.zeros((0, 3))))
    res, _ = plan_segment(make_planner(case, env, obstacles), proxy,
                          np.random.default_rng([seed, RNG_GUIDES, channel_id]), channel_id=channel_id,
                          try_reversed=False)
    if not res.status.solved:
        return res, lead
    arcs = list(res.channel.pieces[:-1])  # the proxy's straight piece is replaced by the whole straight run
    run = ArcPiece(frozen(proxy.start_mm), frozen(d), frozen(perpendicular(d)), 0.0,
                   float(np.linalg.norm(tip - proxy.start_mm)))
    seg = DwellSegment(-1, frozen(proxy.start_mm), frozen(tip), frozen(d), dwells)
    ch = make_channel(channel_id, seg, [*arcs, run], TOL.axis_spacing_mm, origin="guide")
    return (PlanResult(res.status, _as_guide(ch, pose, lead), res.reason, res.iterations, res.time_s, res.tree_size),
            lead)


def _straight_from_entry(case, checker, pose: GuidePose, lead_start: np.ndarray) -> np.ndarray | None:
    """The entry point of a straight channel along the guide's direction to the lead, when it is valid: on E,
    within the entry cone, clear of the walls and the obstacles all the way to the lead."""
    e = case.entry
    d = np.asarray(pose.direction)
    cos_in = float(d @ e.inward)
    if cos_in < np.cos(np.radians(case.channel.max_entry_angle_deg)):
        return None
    h = float((lead_start - e.center_mm) @ e.inward)
    start = lead_start - (h / cos_in) * d
    r = start - e.center_mm
    if np.linalg.norm(r - (r @ e.inward) * e.inward) > e.radius_mm:
        return None
    n = max(2, int(np.ceil(np.linalg.norm(lead_start - start) / checker.check_spacing_mm)) + 1)
    pts = start + np.linspace(0.0, 1.0, n)[:, None] * (lead_start - start)
    return start if checker.points_ok(pts[1:]) else None


def _as_guide(ch: Channel, pose: GuidePose, lead_mm: float) -> Channel:
    """The channel as a guide: its axis holds the exit point and the start of the lead exactly (both lie on its
    last, straight run), so every rule can be measured at them."""
    axis = np.asarray(ch.axis_mm)
    d = np.asarray(pose.direction)
    t = (axis - pose.exit_mm) @ d
    on_run = np.linalg.norm(axis - (pose.exit_mm + t[:, None] * d), axis=1) < 1e-9
    first = int(np.argmax(on_run[::-1] == False)) if not on_run.all() else len(axis)  # noqa: E712
    start = len(axis) - first  # the straight run is axis[start:]
    extra = np.array([-lead_mm, 0.0])
    ts = np.concatenate([t[start:], extra[extra > t[start] + 1e-9]])
    ts = np.unique(np.round(ts, 12))
    run = pose.exit_mm + ts[:, None] * d
    new_axis = np.vstack([axis[:start], run])
    return Channel(ch.id, ch.segment_id, frozen(new_axis), ch.dwell_positions_mm, ch.dwell_directions, ch.pieces,
                   ch.origin, kind=pose.kind, exit_mm=frozen(pose.exit_mm), lead_mm=float(lead_mm))


