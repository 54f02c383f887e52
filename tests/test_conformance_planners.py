"""Planner conformance kit: every channel planner backend must pass these known-answer problems.

Backends are listed in PLANNERS; each takes (case, env, segment, seed) and returns a PlanResult.
"""
from __future__ import annotations

import numpy as np
import pytest

from jointopt.case import load_case
from jointopt.geometry import dwell_positions_on_segment
from jointopt.evaluate import verify_channels
from jointopt.geometry import frozen
from jointopt.channels import ChannelObstacles, build_environment
from jointopt.channels.rrt import ArcRRT, ArcSpace, RRTOptions
from jointopt.records import DwellSegment
from jointopt.status import Status

from conftest import box_mesh, write_case


def _arc_rrt(case, env, segment, seed, max_iterations=3000):
    opts = RRTOptions(max_iterations=max_iterations, time_limit_s=20.0)
    rrt = ArcRRT(ArcSpace(case.channel.min_bend_radius_mm), env.checker(ChannelObstacles(), opts.check_spacing_mm),
                 case.entry, max_entry_angle_deg=case.channel.max_entry_angle_deg,
                 separation_mm=case.channel.separation_mm, options=opts)
    return rrt.plan(segment, np.random.default_rng(seed))


PLANNERS = {"arc_rrt": _arc_rrt}


def _segment(start, tip, step=5.0):
    start, tip = np.asarray(start, float), np.asarray(tip, float)
    d = (tip - start) / np.linalg.norm(tip - start)
    return DwellSegment(0, frozen(start), frozen(tip), frozen(d), dwell_positions_on_segment(start, tip, step))


@pytest.fixture(scope="module")
def walled_box(tmp_path_factory):
    """A void slab spans the cross-section between the base and the segment, leaving 1 mm gaps: no channel
    can pass with 2.25 mm clearance."""
    tmp = tmp_path_factory.mktemp("walled")
    target = box_mesh([5, 10, 10], [25, 0, 40])
    slab = box_mesh([38, 38, 4], [0, 0, 22])
    case = load_case(write_case(tmp, implant=box_mesh([40, 40, 60], [0, 0, 30]), targets={"t": (target, 7.0)},
                                voids=[slab]))
    return case, build_environment(case, np.random.default_rng(0))


@pytest.mark.parametrize("planner", PLANNERS)
def test_open_box_is_solved_and_verifies(open_box, planner):
    case, env = open_box
    seg = _segment([12, 0, 35], [12, 0, 50])
    res = PLANNERS[planner](case, env, seg, 0)
    assert res.status == Status.EXACT_SOLUTION
    ch = res.channel
    assert np.allclose(ch.axis_mm[-1], seg.tip_mm)
    # length never below the straight-line bound from E to the tip
    assert ch.length_mm >= np.linalg.norm(seg.tip_mm - ch.axis_mm[0]) - 1e-9
    viol, _ = verify_channels(case, [ch])
    assert viol == []


@pytest.mark.parametrize("planner", PLANNERS)
def test_bent_requirement_is_solved(open_box, planner):
    case, env = open_box
    seg = _segment([-5, 0, 45], [10, 0, 45])  # horizontal: the channel must turn 90 degrees
    res = PLANNERS[planner](case, env, seg, 1)
    assert res.status == Status.EXACT_SOLUTION
    viol, checks = verify_channels(case, [res.channel])
    assert viol == [] and checks[0].min_bend_radius_mm >= case.channel.min_bend_radius_mm * (1 - 1e-3)


@pytest.mark.parametrize("planner", PLANNERS)
def test_walled_off_goal_is_a_status_not_an_exception(walled_box, planner):
    case, env = walled_box
    seg = _segment([0, 0, 35], [0, 0, 50])
    res = PLANNERS[planner](case, env, seg, 0, max_iterations=400)
    assert res.status in (Status.ITERATION_LIMIT, Status.TIME_LIMIT)
    assert res.channel is None and res.reason


@pytest.mark.parametrize("planner", PLANNERS)
def test_invalid_start_reported(open_box, planner):
    case, env = open_box
    seg = _segment([19.5, 0, 35], [19.5, 0, 50])  # 0.5 mm from the wall
    res = PLANNERS[planner](case, env, seg, 0)
    assert res.status == Status.INVALID_START and res.channel is None


@pytest.mark.parametrize("planner", PLANNERS)
def test_same_seed_same_plan(open_box, planner):
    case, env = open_box
    seg = _segment([-5, 0, 45], [10, 0, 45])
    a = PLANNERS[planner](case, env, seg, 7)
    b = PLANNERS[planner](case, env, seg, 7)
    assert np.array_equal(a.channel.axis_mm, b.channel.axis_mm)


@pytest.mark.parametrize("planner", PLANNERS)
def test_every_seed_gives_a_verified_channel(open_box, planner):
    """Planner and verification agree (entry angle on the first chord, self-clearance at 0.1 mm)."""
    case, env = open_box
    solved = 0
    for seed in range(8):
        for seg in (_segment([-5, 0, 45], [10, 0, 45]), _segment([12, 0, 35], [12, 0, 50])):
            res = PLANNERS[planner](case, env, seg, seed)
            if res.status == Status.EXACT_SOLUTION:
                solved += 1
                viol, _ = verify_channels(case, [res.channel])
                assert viol == [], (seed, viol)
    # these two segments in an open box are easy: most seeds must solve, or the agreement above proves nothing
    assert solved >= 12, f"only {solved} of 16 plans solved"
