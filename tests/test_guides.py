"""The intrauterine tandem: a guide that leaves the implant through the os, planned with the implant's channels."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from jointopt.case import load_case
from jointopt.channels import build_environment
from jointopt.channels.guides import tandem_pose
from jointopt.channels.tandem_poses import plan_guides
from jointopt.evaluate import verify_channels
from jointopt.pipeline import solve
from jointopt.status import CaseError
from jointopt.testing import phantoms

from conftest import run_cli


def _with_tandem(tmp: Path, tandem: dict | None = None, make=phantoms.write_narrow_case) -> Path:
    path = make(tmp)
    doc = yaml.safe_load(path.read_text())
    doc["tandem"] = {"length_mm": 30} if tandem is None else tandem
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def narrow_tandem(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tandem")
    case = load_case(_with_tandem(tmp))
    plan, out = solve(case, method="rrt", dose=True, out_dir=tmp / "plan", report=False)
    return case, plan, out


def test_default_pose_is_the_cavity_axis_exit(tmp_path):
    case = load_case(_with_tandem(tmp_path))
    pose = tandem_pose(case)
    implant = case.implant.to_trimesh()
    assert np.allclose(pose.direction, case.entry.inward)
    assert abs(trimesh.proximity.signed_distance(implant, pose.exit_mm[None])[0]) < 1e-6
    assert np.allclose(pose.exit_mm[:2], case.entry.center_mm[:2], atol=1e-6)  # on the axis
    assert pose.exit_mm[2] > implant.bounds[1][2] - 10  # at the distal end


@pytest.mark.parametrize("tandem,msg", [
    ({"length_mm": 30, "direction": [0, 0, 2]}, "tandem.direction: expected a unit vector"),
    ({"length_mm": 30, "direction": [0, 0, -1]}, "tandem.direction: expected a direction out of the implant"),
    ({"length_mm": 30, "os_mm": [0, 0, 30]}, "tandem.os_mm: expected a point on the implant surface"),
    ({"length_mm": -5}, "tandem.length_mm"),
    ({"length_mm": 30, "diameter": 3}, "tandem.diameter: unknown key"),
    ({"length_mm": 30, "diameter_mm": 3}, "tandem.diameter_mm: expected at most channel.diameter_mm"),
    ({"length_mm": 30, "max_tilt_deg": -5}, "tandem.max_tilt_deg"),
    ({"length_mm": 30, "max_tilt_deg": 60}, "tandem.max_tilt_deg"),
])
def test_bad_tandem_is_one_line_exit_2(tmp_path, tandem, msg):
    path = _with_tandem(tmp_path, tandem)
    with pytest.raises(CaseError, match=msg.replace(".", r"\.")):
        load_case(path)
    r = run_cli("solve", path, "--method", "rrt", "--out", tmp_path / "o")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_the_tandem_plans_and_verifies(narrow_tandem):
    case, plan, out = narrow_tandem
    assert plan.status == "ok", plan.failures
    tandems = [c for c in plan.channels if c.kind == "tandem"]
    assert len(tandems) == 1
    t = tandems[0]
    axis = np.asarray(t.axis_mm)
    exit_mm = np.asarray(t.exit_mm)
    pose = tandem_pose(case)
    assert np.allclose(exit_mm, pose.exit_mm)
    assert np.linalg.norm(axis[-1] - exit_mm) == pytest.approx(30.0, abs=1e-6)
    # dwell positions in the tissue part (beyond the os), every step, and times from the optimizer
    beyond = (np.asarray(t.dwell_positions_mm) - exit_mm) @ pose.direction
    assert (beyond > 0).sum() >= 5 and len(t.dwell_times_s) == len(t.dwell_positions_mm)
    assert plan.verification.passed, plan.verification.violations
    # every implant channel keeps the separation from the tandem (checked by verification; here directly)
    from jointopt.geometry import polyline_polyline_distance

    for c in plan.channels:
        if c.kind == "implant":
            assert polyline_polyline_distance(np.asarray(c.axis_mm), axis) >= case.channel.separation_mm - 1e-3


def test_the_printed_guide_is_open_at_both_ends(narrow_tandem):
    case, plan, out = narrow_tandem
    assert plan.printable.passed and all(plan.printable.lumens_open)
    import igl

    m = trimesh.load(out / "implant.stl")
    t = next(c for c in plan.channels if c.kind == "tandem")
    exit_mm, axis = np.asarray(t.exit_mm), np.asarray(t.axis_mm)
    d = (axis[-1] - exit_mm) / np.linalg.norm(axis[-1] - exit_mm)
    probes = np.array([exit_mm - 1.0 * d, exit_mm - 0.2 * d, axis[0] + 0.5 * d, axis[0] + 5 * d])
    w = igl.fast_winding_number(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64), probes)
    assert np.all(np.asarray(w) < 0.5), w  # lumen open through the os and at the base


def test_cli_verify_accepts_the_tandem_plan_and_catches_a_bent_tandem(narrow_tandem, tmp_path):
    case, plan, out = narrow_tandem
    r = subprocess.run([sys.executable, "-m", "jointopt.cli", "verify", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    bad = json.loads((out / "plan.json").read_text())
    t = next(c for c in bad["channels"] if c["kind"] == "tandem")
    axis = np.asarray(t["axis_mm"])
    axis[-1] += np.array([3.0, 0.0, 0.0])  # the tip bent sideways: the tissue part is not straight
    t["axis_mm"] = axis.tolist()
    import shutil

    shutil.copytree(out, tmp_path / "bad")
    (tmp_path / "bad" / "plan.json").write_text(json.dumps(bad))
    r = run_cli("verify", tmp_path / "bad")
    assert r.returncode == 1 and "not straight" in r.stdout, r.stdout + r.stderr


def test_guide_rules_fail_on_a_tandem_into_an_oar(tmp_path):
    """The tip inside an OAR is a violation: an OAR put on the cavity axis beyond the os, the tandem into it."""
    path = _with_tandem(tmp_path, {"length_mm": 30})
    doc = yaml.safe_load(path.read_text())
    case0 = load_case(path)
    top = tandem_pose(case0).exit_mm
    blocker = phantoms.ellipsoid_mesh((6.0, 6.0, 8.0), top + np.array([0.0, 0.0, 25.0]), subdivisions=2)
    blocker.export(path.parent / "narrow" / "blocker.stl")
    doc["oars"].append({"name": "blocker", "mesh": "narrow/blocker.stl", "d2cc_limit_gy": 5.0})
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    case = load_case(path)
    env = build_environment(case, np.random.default_rng(0))
    chans, _, _ = plan_guides(case, env, seed=0)
    assert len(chans) == 1
    viol, _ = verify_channels(case, list(chans))
    assert any("tip lies inside blocker" in v for v in viol), viol
    viol_ok, _ = verify_channels(case0, list(chans))  # the same tandem without the OAR: no violation
    assert viol_ok == [], viol_ok


def test_without_a_tandem_nothing_changes(tmp_path):
    path = phantoms.write_narrow_case(tmp_path)
    plan, _ = solve(load_case(path), method="rrt", dose=False)
    assert all(c.kind == "implant" for c in plan.channels)
    assert not any(n.startswith("tandem") for n in plan.notes)


def test_tilted_directions_are_the_steps_around_the_given_one():
    from jointopt.channels.tandem_poses import tilted_directions

    d = np.array([0.0, 0.6, 0.8])
    out = tilted_directions(d, 12.0)
    assert len(out) == 1 + 2 * 8 and np.allclose(out[0][2], d)
    for tilt, _, w in out:
        assert np.isclose(np.linalg.norm(w), 1.0)
        assert np.isclose(np.degrees(np.arccos(np.clip(w @ d, -1, 1))), tilt, atol=1e-9)
    assert len(tilted_directions(d, 0.0)) == 1


def test_a_tilt_allowed_takes_the_tandem_past_an_oar_on_its_axis(tmp_path):
    """tandem.max_tilt_deg (issue 28): with an OAR on the cavity axis beyond the os, the given pose's tip lies in
    it (no candidate); the planner takes the tilted pose the tandem alone covers best, within the tilt, and it
    verifies. Without the tilt the given pose is planned as before (and breaks the rule)."""
    from jointopt.channels.tandem_poses import rank_tandem_poses, tandem_pose_candidates

    path = _with_tandem(tmp_path, {"length_mm": 30})
    doc = yaml.safe_load(path.read_text())
    top = tandem_pose(load_case(path)).exit_mm
    blocker = phantoms.ellipsoid_mesh((4.0, 4.0, 6.0), top + np.array([0.0, 0.0, 30.0]), subdivisions=2)
    blocker.export(path.parent / "narrow" / "blocker.stl")
    doc["oars"].append({"name": "blocker", "mesh": "narrow/blocker.stl", "d2cc_limit_gy": 5.0})
    doc["tandem"]["max_tilt_deg"] = 15
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    case = load_case(path)
    env = build_environment(case, np.random.default_rng(0))
    cands = tandem_pose_candidates(case, tandem_pose(case))
    assert cands and all(t > 0 for t, _, _ in cands)  # the given pose's tip is in the blocker
    ranked = rank_tandem_poses(case, env, cands, seed=0)
    assert [r[3] for r in ranked] == sorted((r[3] for r in ranked), reverse=True)
    chans, notes, unreached = plan_guides(case, env, seed=0)
    assert len(chans) == 1 and not unreached
    assert any(n.startswith("tandem pose: tilt") for n in notes), notes
    axis = np.asarray(chans[0].axis_mm)
    d = (axis[-1] - np.asarray(chans[0].exit_mm)) / np.linalg.norm(axis[-1] - np.asarray(chans[0].exit_mm))
    assert np.degrees(np.arccos(d @ case.entry.inward)) <= 15 + 1e-6
    viol, _ = verify_channels(case, list(chans))
    assert viol == [], viol
