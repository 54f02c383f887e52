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
                      overrides={"selection": {"max_candidates": 30, "time_limit_s": 10.0, "refine": False}})
    return load_case(path)


@pytest.mark.slow
def test_optimized_small_case_is_verified_and_logged(small_case, tmp_path):
    plan, written = solve(small_case, method="optimized", out_dir=tmp_path / "opt")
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
    assert plan["dose"]["optimizer"]["status"] in ("optimal", "optimal_inaccurate", "time_limit")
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
