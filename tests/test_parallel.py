"""Forked workers for independent pieces of one plan (jointopt.parallel): same results as the serial loop,
whatever the number of workers; the pre-check's verdicts and the optimized method's seed layout included."""
from __future__ import annotations

import os

import numpy as np

from jointopt import parallel


def _work(x):
    rng = np.random.default_rng([7, x])  # each task its own stream
    return x, float(rng.random()), os.getpid()


def test_fork_map_equals_the_serial_loop_and_uses_other_processes(monkeypatch):
    monkeypatch.setenv("JOINTOPT_WORKERS", "2")
    items = list(range(9))
    got = parallel.fork_map(_work, items)
    want = [_work(x) for x in items]
    assert [g[:2] for g in got] == [w[:2] for w in want]
    assert {g[2] for g in got} - {os.getpid()}  # forked workers did the work
    monkeypatch.setenv("JOINTOPT_WORKERS", "1")
    assert {g[2] for g in parallel.fork_map(_work, items)} == {os.getpid()}


def test_a_worker_does_not_fork_again(monkeypatch):
    monkeypatch.setenv("JOINTOPT_WORKERS", "2")
    inner = parallel.fork_map(lambda _x: parallel.workers(), [0, 1])
    assert inner == [1, 1]


def test_background_runs_beside_the_caller(monkeypatch):
    state = {"v": 3}
    monkeypatch.setenv("JOINTOPT_WORKERS", "2")
    bg = parallel.Background(lambda: (state["v"] * 2, os.getpid()))  # the fork inherits the closure's state
    v, pid = bg.result()
    assert v == 6 and pid != os.getpid()
    monkeypatch.setenv("JOINTOPT_WORKERS", "1")
    assert parallel.Background(lambda: os.getpid()).result() == os.getpid()


def test_precheck_verdicts_do_not_depend_on_the_workers(tmp_path, monkeypatch):
    import trimesh
    from conftest import box_mesh, write_case

    from jointopt.candidates import generate_candidates
    from jointopt.case import load_case
    from jointopt.channels import build_environment
    from jointopt.select.column_generation import precheck

    target = trimesh.creation.icosphere(subdivisions=2, radius=6.0)
    target.apply_translation([27.5, 0, 40])
    implant = box_mesh([40, 40, 60], [0, 0, 30]).subdivide().subdivide().subdivide()  # faces small enough to mark
    case = load_case(write_case(tmp_path, implant=implant, targets={"tumor": (target, 7.0)}))
    env = build_environment(case, np.random.default_rng(0))
    segs = generate_candidates(case, env, rng=np.random.default_rng(0)).segments
    assert len(segs) >= 2
    out = {}
    for n in ("1", "2"):
        monkeypatch.setenv("JOINTOPT_WORKERS", n)
        kept, log = precheck(case, env, segs, seed=0)
        out[n] = ([s.id for s in kept], [np.asarray(s.dwell_positions_mm).tolist() for s in kept], log)
    assert out["1"] == out["2"]
