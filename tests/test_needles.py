"""Interstitial needles: disease beyond the cavity reached by guides that leave the implant (issue: tandem and
needles). The distant-tumour phantom: implant-only below 60 % V100, with needles >= 90 % within the D2cc limits;
the blocked phantom: the needles' OAR margin binds; every needle rule is checked by verification."""
from __future__ import annotations

import json
from dataclasses import replace

import igl
import numpy as np
import pytest
import yaml

from jointopt.case import load_case
from jointopt.channels.guides import GuidePose
from jointopt.channels.needles import OarTrees, needle_candidates, tissue_violations
from jointopt.evaluate import verify_channels
from jointopt.pipeline import solve
from jointopt.records import ChannelAxis
from jointopt.select.needle_counts import best_row, choose_count
from jointopt.testing import phantoms

from conftest import run_cli

ICIS = {"max_needles": 6, "max_depth_mm": 40, "oar_margin_mm": 5, "separation_mm": 5, "max_exit_angle_deg": 45}


def _plans(tmp, make, *, implant_only: bool = True):
    """(case with needles, the implant-only plan (None unless ``implant_only``), the plan with needles, its
    directory)."""
    path = make(tmp)
    doc = yaml.safe_load(path.read_text())
    implant_only = solve(load_case(path), method="optimized", out_dir=tmp / "implant_only", report=False)[0] if implant_only else None
    doc["interstitial"] = dict(ICIS)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    case = load_case(path)
    icis, out = solve(case, method="optimized", out_dir=tmp / "icis", report=False)  # (drawn in test_icis_gyn1)
    return case, implant_only, icis, out


@pytest.fixture(scope="module")
def parametrial(tmp_path_factory):
    return _plans(tmp_path_factory.mktemp("parametrial"), phantoms.write_parametrial_case)


@pytest.fixture(scope="module")
def blocked(tmp_path_factory):
    return _plans(tmp_path_factory.mktemp("blocked"), phantoms.write_blocked_case, implant_only=False)


def test_every_kernel_specialisation_is_warmed_up(parametrial):
    """After two optimized plans (one with needles) in this process, every specialisation of the compiled kernels
    is one :mod:`jointopt.warmup` lists (else the suite's warm-up misses it and each worker compiles it)."""
    from jointopt.warmup import kernels

    listed = kernels()
    for disp, sigs in listed:
        used = set(disp.signatures)
        assert used <= set(map(tuple, sigs)), (disp, used - set(map(tuple, sigs)))
    assert sum(bool(disp.signatures) for disp, _ in listed) >= len(listed) - 2  # (not vacuous: the plans ran them)


def _needles(plan):
    return [c for c in plan.channels if c.kind == "needle"]


def _needles_json(plan: dict):
    """The needles of a plan.json as written (a dict)."""
    return [c for c in plan["channels"] if c["kind"] == "needle"]


@pytest.mark.slow
def test_needles_reach_the_distant_tumour(parametrial):
    case, implant_only, icis, out = parametrial
    v_in = implant_only.dose.targets["parametrium"].V100
    v_icis = icis.dose.targets["parametrium"].V100
    assert v_in < 60.0, v_in
    assert v_icis >= 90.0, v_icis
    assert _needles(icis) and not _needles(implant_only)
    for o, m in icis.dose.oars.items():
        assert m.within_limit, (o, m)
    assert icis.status == "ok" and icis.verification.passed, icis.verification.violations
    assert icis.printable.passed and all(icis.printable.lumens_open)
    r = run_cli("verify", out)
    assert r.returncode == 0, r.stdout + r.stderr
    assert icis.selection.detail["needle_candidates"] > 0


@pytest.mark.slow
def test_the_joint_refinement_is_used_when_it_verifies(parametrial):
    """The parametrial plans' joint refinement verifies and is shorter than the sequential result; its channels at
    their length bound read a few nanometres longer than their seeds, and keeping those seeds (the rule before
    TOL.refine_length_mm) broke the separation of the set, so the joint result was thrown away."""
    _, implant_only, icis, _ = parametrial
    joint = [p.refinement for p in (implant_only, icis) if sum(c.kind == "implant" for c in p.channels) > 1]
    assert implant_only.refinement in joint  # (the plan with needles may have one implant channel: nothing joint)
    for r in joint:
        assert r.mode == "joint", r.detail["joint_reason"]
        assert r.final_length_mm < r.detail["sequential_length_mm"] - 0.01, r


@pytest.mark.slow
def test_every_needle_keeps_its_rules(parametrial):
    case, _, icis, _ = parametrial
    spec = case.spec.interstitial
    for n in _needles(icis):
        axis, e = np.asarray(n.axis_mm), np.asarray(n.exit_mm)
        tissue = axis[np.linalg.norm(axis - axis[0], axis=1) >= np.linalg.norm(e - axis[0]) - 1e-9]
        assert np.linalg.norm(axis[-1] - e) <= spec.max_depth_mm + 1e-9
        for o in case.oars:
            d, *_ = igl.signed_distance(tissue, np.asarray(o.mesh.vertices_mm, float), np.asarray(o.mesh.faces, np.int64))
            assert np.abs(d).min() >= spec.oar_margin_mm, o.name
        # the dwell positions lie in the tissue part and the lead, on the needle's line
        dw = np.asarray(n.dwell_positions_mm)
        d = (axis[-1] - e) / np.linalg.norm(axis[-1] - e)
        assert (((dw - e) @ d) > -n.lead_mm - 1e-6).all() and ((dw - e) @ d > 0).sum() >= 3


@pytest.mark.slow
def test_the_oar_margin_binds_when_an_oar_blocks_the_way(blocked):
    case, _, icis, _ = blocked
    assert icis.dose.targets["parametrium"].V100 >= 90.0
    ureter = next(o for o in case.oars if o.name == "ureter")
    V, F = np.asarray(ureter.mesh.vertices_mm, float), np.asarray(ureter.mesh.faces, np.int64)
    closest = []
    for n in _needles(icis):
        axis, e = np.asarray(n.axis_mm), np.asarray(n.exit_mm)
        k = int(np.argmin(np.linalg.norm(axis - e, axis=1)))
        d, *_ = igl.signed_distance(axis[k:], V, F)
        closest.append(float(np.abs(d).min()))
    assert closest and min(closest) >= case.spec.interstitial.oar_margin_mm
    assert min(closest) < case.spec.interstitial.oar_margin_mm + 1.5, closest  # it binds: the way in is past it


def test_candidates_keep_the_tissue_rules(tmp_path):
    path = phantoms.write_blocked_case(tmp_path)
    doc = yaml.safe_load(path.read_text())
    doc["interstitial"] = dict(ICIS)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    case = load_case(path)
    cands = needle_candidates(case)
    assert cands
    assert all(not tissue_violations(case, c) for c in cands)
    assert all(c.length_mm <= ICIS["max_depth_mm"] + 1e-9 for c in cands)
    # a needle straight through the ureter breaks the margin: the rule can fail
    ureter = next(o for o in case.oars if o.name == "ureter").mesh.to_trimesh()
    tumour = case.targets[0].mesh.to_trimesh()
    implant = case.implant.to_trimesh()
    p = np.array([implant.bounds[1][0], 0.0, ureter.centroid[2]])
    d = (tumour.centroid - p) / np.linalg.norm(tumour.centroid - p)
    through = GuidePose("needle", p, d, 30.0)
    assert any("ureter" in v for v in tissue_violations(case, through))
    # two needles closer than separation_mm in tissue
    a = cands[0]
    b = GuidePose("needle", a.exit_mm + 1.0 * np.cross(a.direction, [0, 0, 1.0]), a.direction, a.length_mm)
    assert any("in tissue" in v for v in tissue_violations(case, b, others=(a,)))


def test_cached_oar_trees_give_the_one_off_libigl_numbers(tmp_path):
    """OarTrees (built once per case) answers what igl.signed_distance (unsigned) and igl.fast_winding_number
    answer when they build their trees per call: the same numbers, bit for bit, inside, outside and on the
    surface."""
    case = load_case(phantoms.write_blocked_case(tmp_path))
    trees = OarTrees(case)
    rng = np.random.default_rng(7)
    for k, o in enumerate(case.oars):
        V = np.asarray(o.mesh.vertices_mm, dtype=np.float64)
        F = np.asarray(o.mesh.faces, dtype=np.int64)
        m = o.mesh.to_trimesh()
        inward = m.vertices[:50] - 0.3 * m.vertex_normals[:50]
        P = np.vstack([V.mean(axis=0) + rng.normal(0.0, 1.5 * np.ptp(V, axis=0).max(), (300, 3)), V[:20], inward])
        d, *_ = igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_UNSIGNED)
        assert np.array_equal(trees.distance_mm(k, P), np.abs(d))
        w = np.asarray(igl.fast_winding_number(V, F, P))
        assert np.array_equal(trees.winding_number(k, P), w)
        assert (w > 0.5).any() and (w < 0.5).any()


@pytest.mark.slow
def test_verification_catches_broken_needles(parametrial):
    case, _, icis, _ = parametrial
    n = _needles(icis)[0]
    good = ChannelAxis(n.id, np.asarray(n.axis_mm), np.asarray(n.dwell_positions_mm), kind="needle",
                       exit_mm=np.asarray(n.exit_mm), lead_mm=n.lead_mm)
    assert verify_channels(case, [good])[0] == []
    axis = np.asarray(n.axis_mm).copy()
    e = np.asarray(n.exit_mm)
    d = (axis[-1] - e) / np.linalg.norm(axis[-1] - e)
    long = np.vstack([axis, axis[-1] + np.arange(0.5, 20.1, 0.5)[:, None] * d])  # 20 mm deeper than allowed
    viol, _ = verify_channels(case, [replace(good, axis_mm=long)])
    assert any("max_depth_mm" in v for v in viol), viol
    tight = case.spec.model_copy(update={"interstitial": case.spec.interstitial.model_copy(
        update={"max_exit_angle_deg": 0.5})})
    viol, _ = verify_channels(replace(case, spec=tight), [good])
    assert any("exit angle" in v for v in viol), viol


@pytest.mark.slow
def test_plan_json_records_needles(parametrial):
    _, _, icis, out = parametrial
    on_disk = json.loads((out / "plan.json").read_text())
    for n in _needles_json(on_disk):
        assert set(("exit_mm", "lead_mm", "dwell_times_s")) <= set(n)
        assert len(n["dwell_times_s"]) == len(n["dwell_positions_mm"])
    rows = on_disk["needle_counts"]["rows"]  # column generation placed the last row's; the chosen row is written
    assert on_disk["selection"]["added_needles"] == rows[-1]["needles"]
    assert on_disk["needle_counts"]["chosen"] == len(_needles_json(on_disk))


# ------------------------------------------------------------------------------------------ the needle-count table
def test_needle_count_table_as_written(parametrial):
    """The plan for every needle count placed (issue 28, part 2): the last row is the plan written (the same
    dose numbers, bit for bit), row 0 has no needle, the marginal values are the rows' differences; summary.md and
    report.html (as written) carry the table and the figure."""
    case, _, icis, out = parametrial
    nc = icis.needle_counts
    n = sum(c.kind == "needle" for c in icis.channels)  # the plan written: the chosen row's needles
    assert n >= 1 and nc.chosen == n and [r.needles for r in nc.rows] == list(range(len(nc.rows)))
    last, first = nc.rows[nc.chosen], nc.rows[0]
    assert last.v100_percent == {t: m.V100 for t, m in icis.dose.targets.items()}
    assert last.d2cc_gy == {o: m.D2cc for o, m in icis.dose.oars.items()}
    assert last.total_dwell_time_s == icis.dose.total_dwell_time_s and last.channels == len(icis.channels)
    assert first.channels == len(icis.channels) - n
    assert nc.chosen == best_row(nc.rows)
    for k, gains in enumerate(nc.marginal_v100_points, start=1):
        for t, g in gains.items():
            assert g == pytest.approx(nc.rows[k].v100_percent[t] - nc.rows[k - 1].v100_percent[t])
    # the distant tumour: the needle is what covers it
    assert last.v100_percent["parametrium"] - first.v100_percent["parametrium"] > 30
    summary = (out / "summary.md").read_text()
    assert "## Needle count" in summary and f"| {n} | " in summary
    on_disk = json.loads((out / "plan.json").read_text())
    assert on_disk["needle_counts"]["chosen"] == n and len(on_disk["needle_counts"]["rows"]) == len(nc.rows)


def test_needle_count_figure_in_the_report(parametrial, tmp_path):
    from jointopt.report.html import report_html

    case, _, icis, _ = parametrial
    page = report_html(icis, case)
    assert 'id="needle-counts-table"' in page and '<img id="fig-needle-counts"' in page
    assert 'data-key="/needle_counts/rows/0/v100_percent/parametrium"' in page


def test_choose_smallest_within(tmp_path):
    """interstitial.choose smallest_within: the fewest needles within the given V100 points of the best row's:
    with 100 points, none: the plan written has no needle, verifies, and its dose is row 0's."""
    path = phantoms.write_parametrial_case(tmp_path)
    doc = yaml.safe_load(path.read_text())
    doc["interstitial"] = {**ICIS, "choose": {"smallest_within": 100.0}}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    plan, out = solve(load_case(path), method="optimized", out_dir=tmp_path / "small", report=False)
    nc = plan.needle_counts
    assert plan.ok and nc.chosen == 0 and len(nc.rows) >= 2 and "smallest_within 100" in nc.rule
    assert not any(c.kind == "needle" for c in plan.channels)
    assert {t: m.V100 for t, m in plan.dose.targets.items()} == nc.rows[0].v100_percent
    r = run_cli("verify", out / "plan.json")
    assert r.returncode == 0, r.stdout + r.stderr
    assert any("interstitial.choose: 0 of" in x for x in plan.notes)


def _rows(*v100s, failed=()):
    from jointopt.records.plan import NeedleCountRow

    return tuple(NeedleCountRow(needles=k, channels=3 + k, status="infeasible" if k in failed else "optimal",
                                v100_percent={} if k in failed else {"a": a, "b": b},
                                d90_gy={} if k in failed else {"a": 7.0, "b": 7.0}, d2cc_gy={},
                                total_dwell_time_s=None if k in failed else 100.0)
                 for k, (a, b) in enumerate(v100s))


@pytest.mark.parametrize("rows,choose,want", [
    (_rows((50, 60), (90, 95), (89, 94)), "best", 1),  # a later needle lowers coverage: not written
    (_rows((50, 60), (90, 95), (92, 96)), "best", 2),
    (_rows((50, 60), (90, 95), (90, 95)), "best", 1),  # equal: the fewer needles
    (_rows((50, 60), (91, 96), (92, 96.5)), {"smallest_within": 1.0}, 1),
    (_rows((50, 60), (91, 94), (92, 96.5)), {"smallest_within": 1.0}, 2),  # b is 2.5 points short
    (_rows((99, 99), (99.5, 99.5)), {"smallest_within": 1.0}, 0),
    (_rows((50, 60), (90, 95), (0, 0), failed=(2,)), "best", 1),  # a failed row is never best
])
def test_choose_count(rows, choose, want):
    from jointopt.case import InterstitialSpec

    spec = InterstitialSpec.model_validate({"choose": choose})
    assert choose_count(rows, spec)[0] == want


def test_clear_of_is_the_exact_distance_test(tmp_path):
    """OarTrees.clear_of (a vertex k-d tree bound, exact distances only where the bound cannot decide) answers
    what the exact distance answers, on both sides of the threshold."""
    case = load_case(phantoms.write_blocked_case(tmp_path))
    trees = OarTrees(case)
    rng = np.random.default_rng(3)
    for k, o in enumerate(case.oars):
        V = np.asarray(o.mesh.vertices_mm, dtype=np.float64)
        P = V.mean(axis=0) + rng.normal(0.0, np.ptp(V, axis=0).max(), (4000, 3))
        d = trees.distance_mm(k, P)
        for need in (0.5, 5.0, 12.0):
            got = trees.clear_of(k, P, need)
            assert np.array_equal(got, d >= need)
            assert got.any() and (~got).any()


@pytest.mark.own_group(seconds=10)  # (no module fixture shared)
def test_candidates_at_clinical_scale_on_a_cervix_phantom(tmp_path):
    """Issue 28: >= 500 candidates from a surface grid of exits, every one within the exit cone of its exit's
    outward normal, within max_depth_mm, and keeping every tissue rule (the OAR margin, the separation from the
    tandem) by the exact check; several exits along the implant axis (a template's direction) among them."""
    import trimesh

    from jointopt.channels.guides import tandem_pose
    from jointopt.testing.cervix import write_cervix_case

    case = load_case(write_cervix_case(tmp_path, "cervix_icis_bilateral"))
    spec = case.spec.interstitial
    tandem = tandem_pose(case)
    trees = OarTrees(case)
    cands = needle_candidates(case, tandem=tandem, trees=trees)
    assert len(cands) >= 500
    E = np.array([c.exit_mm for c in cands])
    D = np.array([c.direction for c in cands])
    implant = case.implant.to_trimesh()
    _, dist, fi = trimesh.proximity.closest_point(implant, E)
    assert dist.max() < 1e-6
    cosang = np.einsum("ij,ij->i", implant.face_normals[fi], D)
    assert np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() <= spec.max_exit_angle_deg + 1e-6
    assert max(c.length_mm for c in cands) <= spec.max_depth_mm + 1e-9
    assert all(not tissue_violations(case, c, others=(tandem,), trees=trees) for c in cands)
    axis = -np.asarray(case.entry.normal)
    assert (D @ axis > 1 - 1e-9).sum() >= 10
