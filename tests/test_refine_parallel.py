"""The sequential refinement pass on several processes (jointopt.channels.refine.parallel): the results of the
one-process pass exactly, however the channels are scheduled; the exactness check on a replayed trace; the
worker count from the environment."""
from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("casadi")

from jointopt.channels.layout import plan_layout  # noqa: E402
from jointopt.channels.refine import RefineOptions, refine_channels  # noqa: E402
from jointopt.channels.refine import parallel  # noqa: E402
from jointopt.channels.refine.grid import ClearanceGrid  # noqa: E402
from jointopt.channels.refine.parallel import refine_in_order, same_program, workers_from_env  # noqa: E402
from jointopt.channels.refine.rounds import ProgramTrace, _refine_one, _segment_for  # noqa: E402
from jointopt.geometry import dwell_positions_on_segment, frozen  # noqa: E402
from jointopt.records import DwellSegment  # noqa: E402

FAST = RefineOptions(time_limit_s=30.0, max_rounds=3)


def _segment(start, tip, seg_id) -> DwellSegment:
    start, tip = np.asarray(start, float), np.asarray(tip, float)
    d = (tip - start) / np.linalg.norm(tip - start)
    return DwellSegment(seg_id, frozen(start), frozen(tip), frozen(d), dwell_positions_on_segment(start, tip, 5.0))


@pytest.fixture(scope="module")
def four_channels(open_box):
    """Four RRT channels in the open box: two pairs of neighbours at opposite sides of the entry."""
    case, env = open_box
    segs = [_segment([-5, -6, 40], [10, -6, 40], 0), _segment([5, 6, 38], [-10, 6, 38], 1),
            _segment([0, 0, 28], [0, 0, 44], 2), _segment([12, 12, 30], [12, 12, 45], 3)]
    layout = plan_layout(case, env, segs, seed=1)
    assert len(layout.channels) == 4
    chans = list(layout.channels)
    by_id = {s.id: s for s in layout.segments}
    return chans, [_segment_for(c, by_id[c.segment_id]) for c in chans]


def _sequential(case, env, chans, segs, grid, options=FAST):
    """The one-process pass, with each channel's trace and the axes it was refined against."""
    current, out = list(chans), []
    for i in range(len(chans)):
        others = parallel._others(current, i, [])
        trace = ProgramTrace()
        r = _refine_one(case, env, chans[i], segs[i], others, options, grid, time.perf_counter(), trace)
        out.append((r, trace, others))
        current[i] = r.channel
    return out


def _same(a, b) -> bool:
    return (np.array_equal(a.channel.axis_mm, b.channel.axis_mm) and a.status == b.status and a.reason == b.reason
            and a.iterations == b.iterations and a.replaced_by_rrt == b.replaced_by_rrt
            and a.final_length_mm == b.final_length_mm)


def test_two_workers_give_the_one_process_results(open_box, four_channels, monkeypatch):
    case, env = open_box
    chans, segs = four_channels
    runs = {}
    for workers in ("1", "2"):
        monkeypatch.setenv("JOINTOPT_REFINE_WORKERS", workers)
        results, stats = refine_channels(case, env, chans, segs, options=FAST, joint=False)
        assert stats["sequential_workers"] == int(workers)
        runs[workers] = results
    assert all(_same(a, b) for a, b in zip(runs["1"], runs["2"]))
    # a channel left on its seed is the seed itself, whichever process refined it
    assert all((r.channel is c) == r.replaced_by_rrt for r, c in zip(runs["2"], chans))
    assert any(not r.replaced_by_rrt for r in runs["1"])  # (something was refined)


@pytest.mark.parametrize("order", ["ahead", "behind"])
def test_any_schedule_gives_the_sequential_results(open_box, four_channels, order):
    """Speculate on every channel as soon as a worker is free ("ahead": in order; "behind": the last ones
    first), so speculative runs are both kept and refined again: the results stay the sequential ones."""
    case, env = open_box
    chans, segs = four_channels
    grid = ClearanceGrid(env, [np.asarray(c.axis_mm) for c in chans], FAST)
    expected = [r for r, _, _ in _sequential(case, env, chans, segs, grid)]

    def schedule(first, n, started, committed):
        free = [i for i in range(first, n) if i not in started]
        if not free:
            return None
        return free[0] if order == "ahead" or first not in started else free[-1]

    results, stats = refine_in_order(case, env, chans, segs, FAST, grid, [], 2, schedule=schedule)
    assert all(_same(a, b) for a, b in zip(expected, results))
    assert stats["speculative"] + stats["rerun"] >= 1  # (a speculative run was checked)


def test_a_replayed_trace_tells_which_axes_change_the_program(open_box, four_channels):
    case, env = open_box
    chans, segs = four_channels
    grid = ClearanceGrid(env, [np.asarray(c.axis_mm) for c in chans], FAST)
    runs = _sequential(case, env, chans, segs, grid)
    i = next(k for k, (r, tr, _) in enumerate(runs) if tr.rounds and tr.rounds[0].fixed)  # (one with pairs)
    r, trace, others = runs[i]
    assert same_program(case, env, chans[i], segs[i], FAST, grid, trace, others, others)
    # an axis far from everything changes nothing (the chords after it are renumbered, not reordered)
    far = np.array([[300.0, 300.0, 0.0], [300.0, 300.0, 40.0]])
    assert same_program(case, env, chans[i], segs[i], FAST, grid, trace, others, [far] + list(others))
    # a neighbour moved next to the channel's first round start does
    xs = trace.rounds[0].xs[0]
    node = xs[:3]
    near = np.array([node + [2.0, -6.0, 1.0], node + [2.0, 6.0, 1.0]])
    assert not same_program(case, env, chans[i], segs[i], FAST, grid, trace, others, list(others) + [near])


def test_worker_count_comes_from_the_environment(monkeypatch):
    monkeypatch.setenv("JOINTOPT_REFINE_WORKERS", "1")
    assert workers_from_env() == 1
    monkeypatch.setenv("JOINTOPT_REFINE_WORKERS", "3")
    assert workers_from_env() == 3
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("JOINTOPT_REFINE_WORKERS", bad)
        with pytest.raises(ValueError, match="JOINTOPT_REFINE_WORKERS"):
            workers_from_env()
    monkeypatch.delenv("JOINTOPT_REFINE_WORKERS")
    monkeypatch.setenv("JOINTOPT_WORKERS", "1")  # (the project's setting, e.g. the test runner's)
    assert workers_from_env() == 1
    monkeypatch.delenv("JOINTOPT_WORKERS")
    assert 1 <= workers_from_env() <= parallel.MAX_WORKERS
