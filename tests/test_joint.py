"""Joint selection (--method optimized): entry capacity, the MILP loop on a small case, verified output."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from jointopt.case import load_case
from jointopt.joint import entry_capacity
from jointopt.pipeline import solve

from conftest import box_mesh, write_case


def test_entry_capacity_hexagonal_counts():
    assert entry_capacity(1.0, 3.5) == 1  # only the centre fits
    assert entry_capacity(3.5, 3.5) == 7  # centre + first hexagonal ring
    assert entry_capacity(12.0, 3.5) >= 37
    assert entry_capacity(12.0, 3.5) <= int(np.pi * (12 + 1.75) ** 2 / (np.pi * 1.75**2))  # area bound


@pytest.fixture(scope="module")
def small_case(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("joint")
    target = trimesh.creation.icosphere(subdivisions=2, radius=6.0)
    target.apply_translation([27.5, 0, 40])
    oar = box_mesh([10, 20, 20], [0, 32, 30])
    implant = box_mesh([40, 40, 60], [0, 0, 30]).subdivide().subdivide().subdivide()  # faces small enough to mark
    path = write_case(tmp, implant=implant, targets={"tumor": (target, 7.0)},
                      oars={"organ": (oar, 4.0)},
                      overrides={"selection": {"max_candidates": 30, "time_limit_s": 10.0, "refine": False},
                                 "dose": {"optimizer": "dose_volume", "v150_max_percent": 60}})
    return load_case(path)


def _with(case, **selection):
    spec = case.spec.model_copy(update={"selection": case.spec.selection.model_copy(update=selection)})
    return case.__class__(case.name, case.description, case.path, spec, case.implant, case.voids, case.entry,
                          case.targets, case.oars)


@pytest.mark.slow
def test_column_generation_keeps_the_seed_layout_and_only_adds(small_case, tmp_path):
    rrt, _ = solve(small_case, method="rrt", out_dir=None, dose=False)
    plan, written = solve(small_case, method="optimized", out_dir=tmp_path / "cg")
    assert plan["verification"]["passed"], plan["verification"]["violations"]
    assert (tmp_path / "cg" / "plan.json").exists()
    sel = plan["selection"]
    assert sel["strategy"] == "column_generation" and sel["seed_channels"] == rrt["stats"]["reached"]
    # every dwell position of the seed's plan is still there (refinement keeps the dwell segments' poses) ...
    seed_pos = np.vstack([c["dwell_positions_mm"] for c in rrt["channels"]])
    opt_pos = np.vstack([c["dwell_positions_mm"] for c in plan["channels"]])
    gap = np.min(np.linalg.norm(seed_pos[:, None] - opt_pos[None], axis=2), axis=1)
    assert gap.max() < 1e-6
    # ... so no coverage radius can be worse
    for tname, radii in rrt["coverage"].items():
        for n, r in radii.items():
            ro = plan["coverage"][tname][n]  # None: fewer than n dwell positions
            assert r is None or (ro is not None and ro <= r + 1e-9)
    # each accepted channel was worth at least min_gain on the selection points, and the log says why it stopped
    for it in sel["iterations"]:
        if it.get("accepted") is not None:
            assert it["objective_after"] >= it["objective"] + small_case.spec.selection.min_gain_percent / 100 - 1e-12
    assert sel["status"] in ("converged", "budget", "no_room", "no_candidates")
    assert len(plan["channels"]) == sel["seed_channels"] + len(sel["added_segments"])
    assert plan["dose"]["optimizer"]["status"] == "feasible"


@pytest.mark.slow
def test_optimized_small_case_is_verified_and_logged(small_case, tmp_path):
    plan, written = solve(_with(small_case, strategy="milp"), method="optimized", out_dir=tmp_path / "opt")
    assert plan["verification"]["passed"], plan["verification"]["violations"]
    sel = plan["selection"]
    assert sel["reachable"] <= sel["candidates"] and sel["iterations"]
    it0 = sel["iterations"][0]
    for key in ("status", "objective", "bound", "gap", "selected", "reached", "no_good_cuts"):
        assert key in it0
    # every selected segment either has a channel or got a no-good cut in that iteration
    for it in sel["iterations"]:
        if "reached" in it:
            assert it["reached"] + len(it["no_good_cuts"]) == len(it["selected"])
    assert plan["stats"]["reached"] >= 1
    assert plan["dose"]["optimizer"]["status"] in ("feasible", "optimal", "optimal_inaccurate", "time_limit")
    assert all(c["dwell_times_s"] is not None for c in plan["channels"])


@pytest.mark.slow
def test_optimized_with_refinement_is_verified(small_case, tmp_path):
    spec = small_case.spec.model_copy(update={"selection": small_case.spec.selection.model_copy(update={"refine": True})})
    case = small_case.__class__(small_case.name, small_case.description, small_case.path, spec, small_case.implant,
                                small_case.voids, small_case.entry, small_case.targets, small_case.oars)
    plan, _ = solve(case, method="optimized", out_dir=None, dose=False)
    assert plan["verification"]["passed"], plan["verification"]["violations"]
    ref = plan["refinement"]
    assert ref["mode"] in ("joint", "sequential") and len(ref["channels"]) == len(plan["channels"])
    assert "refine" in plan["timings_s"]
