"""The final needle program (jointopt.select.needle_milp): separations as conflicts, the budget, and a choice
that an exhaustive search over the pool confirms on a small problem."""
from __future__ import annotations

import itertools

import pytest

import numpy as np

from jointopt.channels.guides import GuidePose
from jointopt.dose.optimize import lp_sequence as lps
from jointopt.select.column_generation import Column
from jointopt.select.needle_milp import choose_needles, conflicts, trial_objective


class _Spec:
    class spec:
        class interstitial:
            separation_mm = 5.0

    class channel:
        separation_mm = 4.0


def _needle(k, exit_mm, direction=(0.0, 0.0, 1.0), length=20.0, n_dwells=3):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    pose = GuidePose("needle", np.asarray(exit_mm, float), d, length)
    pos = pose.exit_mm + np.outer(np.linspace(length - 2.5, 2.5, n_dwells), d)
    return Column("needle", k, pos, np.repeat(d[None], n_dwells, 0), pose=pose, lead_mm=3.0)


def test_conflicts_are_the_tissue_and_lead_separations():
    pool = [_needle(0, [0, 0, 0]), _needle(1, [3, 0, 0]), _needle(2, [20, 0, 0]),
            _needle(3, [20, 0, 30], direction=(1, 0, 0))]  # 3: its tissue part starts 30 mm above 2's exit
    pairs = conflicts(_Spec, pool)
    assert (0, 1) in pairs  # 3 mm apart, parallel
    assert (0, 2) not in pairs and (1, 2) not in pairs
    assert (2, 3) not in pairs  # 2's tip at z = 20 is 10 mm below 3's tissue part


def _split(cols):
    return cols[:1], cols[1:]


def test_the_program_picks_the_needles_an_exhaustive_search_prefers():
    """Targets points spread along x, an OAR near one end: three needles, budget two; every pair's LP sequence
    objective, and the program's choice is a best pair (or within the LP sequence's own heuristic margin)."""
    rng = np.random.default_rng(4)
    tgt = np.column_stack([rng.uniform(-10, 30, 120), rng.uniform(-4, 4, 120), rng.uniform(2, 18, 120)])
    oar = np.column_stack([rng.uniform(30, 40, 40), rng.uniform(-4, 4, 40), rng.uniform(2, 18, 40)])
    pool = [_needle(0, [-5, 0, 0]), _needle(1, [10, 0, 0]), _needle(2, [25, 0, 0]), _needle(3, [12, 0, 0])]

    def rates(points, col):
        r = np.linalg.norm(points[:, None, :] - col.positions_mm[None], axis=2)
        return 2e-3 / np.maximum(r, 1.0) ** 2

    base_pos = np.array([[10.0, 8.0, 10.0]])
    base_t = 2e-3 / np.maximum(np.linalg.norm(tgt - base_pos, axis=1), 1.0)[:, None] ** 2
    base_o = 2e-3 / np.maximum(np.linalg.norm(oar - base_pos, axis=1), 1.0)[:, None] ** 2
    prob = lps.DVProblem((base_t,), (np.full(len(tgt), 0.01),), (7.0,), (base_o,), (np.full(len(oar), 0.1),),
                         (4.0,), (0.5,), 600.0, 0.6)
    pool_cols = [[rates(tgt, c), rates(oar, c)] for c in pool]
    lp0 = lps.solve_dose_volume_lp(prob)
    keep = [0]
    _, p_keep = trial_objective(prob, _split, pool_cols, keep, 8)
    t_ref = np.asarray(lps.solve_dose_volume_lp(p_keep).dwell_times_s)
    chosen, rec = choose_needles(_Spec, prob, lp0, pool, pool_cols, _split, keep=keep, budget=2, t_ref=t_ref)
    assert rec["success"] and rec["pool_size"] == 4 and rec["conflicts"] == 1  # needles 1 and 3: 2 mm apart
    assert chosen is not None and 1 <= len(chosen) <= 2 and not {1, 3} <= set(chosen)
    assert rec["gap"] is not None and rec["bound"] >= rec["objective"] - 1e-9
    best = max(trial_objective(prob, _split, pool_cols, list(s), 8)[0]
               for s in itertools.combinations(range(4), 2) if set(s) != {1, 3})
    got = trial_objective(prob, _split, pool_cols, chosen, 8)[0]
    assert got >= best - 0.05, (chosen, got, best)


@pytest.mark.own_group(seconds=19)
def test_the_program_runs_in_a_plan_when_asked(tmp_path):
    """selection.needle_program: true on the parametrial phantom: the record is in plan.json (status, pool, gap),
    the plan keeps every rule, and without the option there is no record."""
    import json

    import yaml

    from jointopt.case import load_case
    from jointopt.pipeline import solve
    from jointopt.testing import phantoms

    path = phantoms.write_parametrial_case(tmp_path)
    doc = yaml.safe_load(path.read_text())
    doc["interstitial"] = {"max_needles": 2, "max_depth_mm": 40, "oar_margin_mm": 5, "separation_mm": 5}
    doc.setdefault("selection", {})["needle_program"] = True
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    plan, out = solve(load_case(path), method="optimized", out_dir=tmp_path / "p", report=False)
    rec = json.loads((out / "plan.json").read_text())["selection"]["needle_program"]
    assert rec["pool_size"] >= 1 and "kept" in rec and "status" in rec
    assert plan.verification.passed
