"""Refinement conformance (CasADi/IPOPT): straight corridor -> straight channel; a required bend keeps
radius >= r_min; impossible clearance -> a status with the RRT channel kept, never a crash."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("casadi")

from jointopt.evaluate import verify_channels  # noqa: E402
from jointopt.channels.refine import RefineOptions, refine_channel  # noqa: E402

from test_conformance_planners import _arc_rrt, _segment  # noqa: E402


FAST = RefineOptions(time_limit_s=20.0, max_rounds=2)


def test_straight_corridor_gives_a_straight_channel(open_box):
    case, env = open_box
    seg = _segment([0, 0, 30], [0, 0, 45])
    rrt = _arc_rrt(case, env, seg, 3).channel
    res = refine_channel(case, env, rrt, seg, [], options=FAST)
    # an RRT path that is already straight may be kept (refinement must be strictly shorter to replace it)
    ch = res.channel
    viol, _ = verify_channels(case, [ch])
    assert viol == []
    straight = np.linalg.norm(ch.axis_mm[-1] - ch.axis_mm[0])
    assert ch.length_mm <= straight + 0.5  # (nearly) the straight line
    assert ch.length_mm <= rrt.length_mm + 1e-6


def test_required_bend_keeps_the_minimum_radius(open_box):
    case, env = open_box
    seg = _segment([-5, 0, 45], [10, 0, 45])
    rrt = _arc_rrt(case, env, seg, 1).channel
    res = refine_channel(case, env, rrt, seg, [], options=FAST)
    viol, checks = verify_channels(case, [res.channel])
    assert viol == []
    assert checks[0].min_bend_radius_mm >= case.channel.min_bend_radius_mm * (1 - 1e-3)


def test_impossible_clearance_is_a_status(open_box):
    case, env = open_box
    seg = _segment([0, 0, 30], [0, 0, 45])
    rrt = _arc_rrt(case, env, seg, 3).channel
    res = refine_channel(case, env, rrt, seg, [], options=RefineOptions(extra_clearance_mm=30.0, time_limit_s=10.0,
                                                                        max_rounds=1))
    assert res.replaced_by_rrt and res.status != "optimal"
    assert np.array_equal(res.channel.axis_mm, rrt.axis_mm)
