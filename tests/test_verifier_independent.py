"""The independent verifier (jointopt/verifier, python-fcl): analytic cases on a box implant, each rule broken
by a planted channel, and agreement with evaluate.verify_channels on the bundled phantoms."""
from __future__ import annotations

import ast
from dataclasses import replace

import numpy as np
import pytest

from conftest import ROOT, box_mesh, write_case
from jointopt.case import load_case
from jointopt.records import ChannelAxis
from jointopt.verifier import IndependentReport, check_plan_geometry
from jointopt.verifier.engine import capsule_object, mesh_object, segment_distance_mm, segment_segment_mm

import fcl

INTERSTITIAL = {"max_needles": 4, "max_depth_mm": 20, "oar_margin_mm": 5, "separation_mm": 5,
                "max_exit_angle_deg": 45}


@pytest.fixture(scope="module")
def box_case(tmp_path_factory):
    """A 40 x 40 x 60 mm box implant, base z = 0 (E: centre 0, radius 8, exemption 8 + 2.25), top z = 60; a
    target above it, an OAR box x 6..10, z 68..72 (beside the needles' line x = 0)."""
    tmp = tmp_path_factory.mktemp("verifier")
    path = write_case(tmp, implant=box_mesh([40, 40, 60], [0, 0, 30]),
                      targets={"tumor": (box_mesh([10, 10, 6], [0, 0, 66]), 7.0)},
                      oars={"bladder": (box_mesh([4, 4, 4], [8, 0, 70]), 6.0)},
                      overrides={"interstitial": INTERSTITIAL})
    return load_case(path)


def line(a, b, step=0.5) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(np.ceil(np.linalg.norm(b - a) / step)) + 1
    return a + np.linspace(0, 1, n)[:, None] * (b - a)


def chan(cid, axis, dwell=(), **kw) -> ChannelAxis:
    return ChannelAxis(cid, np.asarray(axis, float), np.asarray(dwell, float).reshape(-1, 3), **kw)


def needle(cid, x0, top_z=60.0, tip_z=75.0, lead=3.0) -> ChannelAxis:
    axis = np.vstack([line([x0, 0, 0], [x0, 0, top_z])[:-1], line([x0, 0, top_z], [x0, 0, tip_z])])
    return chan(cid, axis, [[x0, 0, tip_z - 2.5]], kind="needle", exit_mm=np.array([x0, 0, top_z]), lead_mm=lead)


def only(rep: IndependentReport, text: str) -> list[str]:
    return [v for v in rep.violations if text in v]


# ----------------------------------------------------------------------------------------- the engine
def test_fcl_capsule_distances_are_exact():
    box = box_mesh([20, 20, 20], [0, 0, 0])
    obj = mesh_object(box.vertices, box.faces)
    # inside, 1.5 mm from the face x = 10 (axis distance), lumen radius 1
    d, _ = segment_distance_mm(np.array([7.0, 0, 0]), np.array([8.5, 1, 0.3]), obj, 1.0)
    assert d == pytest.approx(1.5, abs=1e-6)
    # a capsule touching the wall: the segment itself is asked (0.3 mm)
    d, _ = segment_distance_mm(np.array([9.7, 0, 0]), np.array([9.7, 1, 0]), obj, 0.5)
    assert d == pytest.approx(0.3, abs=1e-6)
    # crossing the wall: 0
    d, _ = segment_distance_mm(np.array([9.0, 0, 0]), np.array([11.0, 0, 0]), obj, 0.5)
    assert d == 0.0
    # segment-segment: skew lines 2 apart, and parallel ones overlapping
    assert segment_segment_mm([0, 0, 0], [1, 0, 0], [0.5, -1, 2], [0.5, 1, 2]) == pytest.approx(2.0, abs=1e-9)
    assert segment_segment_mm([0, 0, 0], [0, 0, 5], [3, 4, 1], [3, 4, 9]) == pytest.approx(5.0, abs=1e-9)
    assert segment_segment_mm([0, 0, 0], [1, 0, 0], [3, 0, 0], [4, 0, 1]) == pytest.approx(2.0, abs=1e-9)
    res = fcl.DistanceResult()
    assert fcl.distance(capsule_object([0, 0, 0], [0, 0, 4], 1.0), capsule_object([5, 0, 0], [5, 0, 4], 1.0),
                        fcl.DistanceRequest(), res) == pytest.approx(3.0, abs=1e-9)


# ----------------------------------------------------------------------------------------- implant channels
def test_valid_straight_channel_passes_with_the_analytic_clearance(box_case):
    # from the centre of E straight up to z = 50: the top is 10 mm away, the base outside the exemption 10.25
    rep = check_plan_geometry(box_case, [chan(0, line([0, 0, 0], [0, 0, 50]), [[0, 0, 45], [0, 0, 40]])])
    assert rep.passed, rep.violations
    (c,) = rep.checks
    assert c.min_clearance_mm == pytest.approx(10.0, abs=1e-6)
    assert c.min_bend_radius_mm == np.inf and c.entry_angle_deg == pytest.approx(0.0, abs=1e-9)
    assert "python-fcl" in rep.engine
    # to z = 45: the base's exemption edge (8 + 2.25 mm) is nearest, within the polygon's 4e-4 mm
    rep = check_plan_geometry(box_case, [chan(0, line([0, 0, 0], [0, 0, 45]))])
    assert 10.25 - 1e-3 <= rep.checks[0].min_clearance_mm <= 10.25 + 1e-9


def test_too_close_to_the_wall(box_case):
    rep = check_plan_geometry(box_case, [chan(3, line([0, 0, 0], [0, 0, 58.5]))])
    (v,) = rep.violations
    assert v.startswith("channel 3: clearance 1.500 mm") and "below 2.25" in v
    assert rep.checks[0].min_clearance_mm == pytest.approx(1.5, abs=1e-6)


def test_axis_leaving_the_implant_has_clearance_zero(box_case):
    rep = check_plan_geometry(box_case, [chan(1, line([0, 0, 0], [0, 0, 65]))])
    assert only(rep, "leaves the implant at") and rep.checks[0].min_clearance_mm == 0.0


def _arc(radius, *, straight=10.0, step=0.25):
    up = line([0, 0, 0], [0, 0, straight], step)
    phi = np.linspace(0, np.pi / 2, int(np.ceil(np.pi / 2 * radius / step)) + 1)[1:]
    arc = np.stack([radius * (1 - np.cos(phi)), np.zeros_like(phi), straight + radius * np.sin(phi)], axis=1)
    return np.vstack([up, arc])


def test_bend_radius(box_case):
    ok = check_plan_geometry(box_case, [chan(0, _arc(10.0))])
    assert ok.passed, ok.violations
    assert ok.checks[0].min_bend_radius_mm == pytest.approx(10.0, rel=1e-9)
    rep = check_plan_geometry(box_case, [chan(2, _arc(5.0))])
    assert len(rep.violations) == 1 and rep.violations[0].startswith("channel 2: bend radius 5.000 mm")


def test_entry_rules(box_case):
    rep = check_plan_geometry(box_case, [chan(0, line([9, 0, 0], [9, 0, 30]))])
    assert only(rep, "channel 0: the entry point is 9.000 mm from the centre of E, outside its radius 8 mm")
    assert only(rep, "channel 0: clearance 1.250 mm")  # and 1.25 mm from the exemption's edge (10.25 mm)
    rep = check_plan_geometry(box_case, [chan(0, line([0, 0, 0.01], [0, 0, 30]))])
    assert only(rep, "off the entry plane") and len(rep.violations) == 1
    d = np.array([np.sin(np.radians(35)), 0, np.cos(np.radians(35))])
    rep = check_plan_geometry(box_case, [chan(0, line([0, 0, 0], 20 * d))])
    assert len(rep.violations) == 1 and rep.violations[0].startswith("channel 0: entry angle 35.000 deg")
    assert rep.checks[0].entry_angle_deg == pytest.approx(35.0, abs=1e-9)


def test_separation_between_channels(box_case):
    a = chan(0, line([0, 0, 0], [0, 0, 30]))
    rep = check_plan_geometry(box_case, [a, chan(1, line([3, 0, 0], [3, 0, 30]))])
    assert rep.violations == ("channels 0 and 1: axes 3.000 mm apart, below 3.5 mm (diameter + wall)",)
    assert check_plan_geometry(box_case, [a, chan(1, line([3.6, 0, 0], [3.6, 0, 30]))]).passed


def test_axis_and_dwell_rules(box_case):
    rep = check_plan_geometry(box_case, [chan(0, line([0, 0, 0], [0, 0, 30]), [[0.01, 0, 20]])])
    assert len(rep.violations) == 1 and rep.violations[0].startswith("channel 0: dwell position 0 lies 0.01 mm off")
    rep = check_plan_geometry(box_case, [chan(0, [[0, 0, 0], [0, 0, 30]])])
    assert len(rep.violations) == 1 and rep.violations[0].startswith("channel 0: axis points 30.000 mm apart")
    rep = check_plan_geometry(box_case, [chan(0, np.vstack([[[0, 0, 0]], line([0, 0, 0], [0, 0, 5])]))])
    assert only(rep, "repeats a point") and len(rep.violations) == 1
    rep = check_plan_geometry(box_case, [chan(0, [[0, 0, 0]])])
    assert not rep.checks and only(rep, "not at least two finite")


# ----------------------------------------------------------------------------------------- needles
def test_needle_rules(box_case):
    good = needle(0, 0.0)  # 6 mm from the OAR (x >= 6), 15 mm deep
    rep = check_plan_geometry(box_case, [good])
    assert rep.passed, rep.violations
    # walled up to the lead's start (z = 57): the top 3 mm away
    assert rep.checks[0].min_clearance_mm == pytest.approx(3.0, abs=1e-6)
    deep = check_plan_geometry(box_case, [needle(0, 0.0, tip_z=85.0)])
    assert len(deep.violations) == 1 and deep.violations[0].startswith("channel 0 (needle): depth 25.000 mm in tissue")
    near = check_plan_geometry(box_case, [needle(0, 3.0)])
    assert len(near.violations) == 1 and near.violations[0].startswith("channel 0 (needle): 3.000 mm from bladder")
    into = check_plan_geometry(box_case, [needle(0, 7.0)])
    assert only(into, "crosses bladder (distance 0)") and not only(into, "tip lies inside")
    tip_in = check_plan_geometry(box_case, [needle(0, 7.0, tip_z=70.0)])
    assert only(tip_in, "the tip lies inside bladder")
    two = check_plan_geometry(box_case, [needle(0, 0.0), needle(1, -4.0)])
    assert two.violations == ("channels 0 and 1 (needle, needle): 4.000 mm apart in tissue, below "
                              "interstitial.separation_mm 5",)
    bent = needle(0, 0.0)
    ax = np.array(bent.axis_mm)
    ax[-5:, 0] += 0.01  # the tip part not straight
    assert only(check_plan_geometry(box_case, [replace(bent, axis_mm=ax)]), "not straight from the lead's start")
    off = replace(good, exit_mm=np.array([0.0, 0.0, 59.0]))
    assert only(check_plan_geometry(box_case, [off]), "lies 1 mm off the implant surface")


# ----------------------------------------------------------------------------------------- the import rule
ALLOWED = {"jointopt.records", "jointopt.case", "jointopt.constants"}


def test_verifier_imports_no_planner_code():
    pkg = ROOT / "jointopt" / "verifier"
    for f in sorted(pkg.glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                if node.level:  # relative: ".engine" (inside the package) or "..constants"
                    if node.level == 1:
                        continue
                    mod = "jointopt." + mod
                names = [mod]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for m in names:
                assert m.split(".")[0] not in ("igl", "libigl"), f"{f.name} imports {m}"
                if m.startswith("jointopt"):
                    assert m in ALLOWED or m.startswith("jointopt.verifier"), f"{f.name} imports {m}"
        assert len(f.read_text().splitlines()) <= 500, f.name


# ----------------------------------------------------------------------------------------- agreement
def _axes(plan) -> list[ChannelAxis]:
    """The channels of a Plan as a plan file holds them."""
    return [ChannelAxis(int(c.id), np.array(c.axis_mm), np.array(c.dwell_positions_mm), kind=c.kind,
                        exit_mm=None if c.exit_mm is None else np.array(c.exit_mm), lead_mm=float(c.lead_mm or 0.0))
            for c in plan.channels]


def _both(case, axes):
    from jointopt.evaluate import verify_channels

    viol, checks = verify_channels(case, axes)
    return viol, {c.channel_id: c for c in checks}, check_plan_geometry(case, axes)


#: evaluate's wall drops a base face piece only when all of it (subdivided to 0.25 mm) is inside the exemption
#: radius: near E its clearance is up to about 0.25 mm lower than the definition's (conservative); elsewhere the
#: two agree within AGREE_MM (the planners' exact libigl distances on a 0.1 mm resampling vs fcl's capsules)
EXEMPT_CUT_MM = 0.25
AGREE_MM = 0.05


def _agree(case, axes, *, strict: bool):
    viol, ev, rep = _both(case, axes)
    assert viol == [] and rep.passed, (viol, rep.violations)
    assert sorted(ev) == sorted(c.channel_id for c in rep.checks)  # (each in its own order: the layout's)
    for c in rep.checks:
        e = ev[c.channel_id]
        diff = c.min_clearance_mm - e.min_clearance_mm
        assert -AGREE_MM <= diff <= (AGREE_MM if strict else EXEMPT_CUT_MM + AGREE_MM), (c, e)
        assert c.entry_angle_deg == pytest.approx(e.entry_angle_deg, abs=1e-6)
        if np.isfinite(e.min_bend_radius_mm):
            assert c.min_bend_radius_mm == pytest.approx(e.min_bend_radius_mm, rel=1e-3)
    return rep


def _planted(case, axes, rep):
    # one point moved 1 mm sideways: a kink both must report on that channel
    k = max(range(len(axes)), key=lambda i: len(axes[i].axis_mm))
    ax = np.array(axes[k].axis_mm)
    mid = len(ax) // 2
    t = ax[mid + 1] - ax[mid - 1]
    n = np.cross(t, [0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 * np.linalg.norm(t) else np.cross(t, [1.0, 0, 0])
    ax[mid] += n / np.linalg.norm(n)
    moved = axes[:k] + [replace(axes[k], axis_mm=ax)] + axes[k + 1:]
    viol, _, rep2 = _both(case, moved)
    cid = axes[k].id
    assert any(v.startswith(f"channel {cid}: bend radius") for v in viol)
    assert any(v.startswith(f"channel {cid}: bend radius") for v in rep2.violations)
    # the least-clearance implant channel shifted 1 mm in the entry plane: both flag the same directions
    c = min((c for c in rep.checks if axes[[a.id for a in axes].index(c.channel_id)].kind == "implant"),
            key=lambda c: c.min_clearance_mm)
    j = [a.id for a in axes].index(c.channel_id)
    flagged = 0
    for d in ([1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]):
        shifted = axes[:j] + [replace(axes[j], axis_mm=np.asarray(axes[j].axis_mm) + d,
                                      dwell_positions_mm=np.asarray(axes[j].dwell_positions_mm) + d)] + axes[j + 1:]
        viol, _, rep3 = _both(case, shifted)
        e_flag = any(v.startswith(f"channel {c.channel_id}: clearance") for v in viol)
        i_flag = any(v.startswith(f"channel {c.channel_id}: clearance") for v in rep3.violations)
        assert e_flag == i_flag, (d, viol, rep3.violations)
        flagged += e_flag
    assert flagged >= 1


@pytest.fixture(scope="module")
def gyn1_rrt():
    from jointopt.commands.solve import solve

    case = load_case(ROOT / "cases" / "gyn1.yaml")
    plan, _ = solve(case, method="rrt", dose=False)
    return case, _axes(plan)


def test_agreement_gyn1_rrt(gyn1_rrt):
    case, axes = gyn1_rrt
    rep = _agree(case, axes, strict=True)
    _planted(case, axes, rep)


@pytest.mark.slow
@pytest.mark.own_group(seconds=62)  # (its own solve of gyn1_icis: no module fixture shared)
def test_agreement_gyn1_icis_optimized():
    from jointopt.commands.solve import solve

    case = load_case(ROOT / "cases" / "gyn1_icis.yaml")
    plan, _ = solve(case, method="optimized", dose=False)
    axes = _axes(plan)
    assert {a.kind for a in axes} >= {"tandem", "implant"}
    rep = _agree(case, axes, strict=False)
    _planted(case, axes, rep)
    # the tandem's last two axis points dropped (the tip pulled back by up to 1 mm): its tissue length is no
    # longer the case's (both say so)
    t = next(i for i, a in enumerate(axes) if a.kind == "tandem")
    short = axes[:t] + [replace(axes[t], axis_mm=np.array(axes[t].axis_mm)[:-2])] + axes[t + 1:]
    viol, _, rep2 = _both(case, short)
    assert any("tissue length" in v for v in viol) and any("tissue length" in v for v in rep2.violations)


# ----------------------------------------------------------------------------------------- planted: both verifiers
# Each rule the independent verifier's author listed as untested with a planted violation: the smallest geometry
# that clearly breaks it (both verifiers must have a line for it, matched on each one's own wording) and a near
# twin that clearly keeps it (both pass).
def _flags(case, axes, ev_word: str, fcl_word: str):
    viol, ev, rep = _both(case, axes)
    assert any(ev_word in v for v in viol), ("evaluate.verify_channels", viol)
    assert only(rep, fcl_word), ("verifier.check_plan_geometry", rep.violations)
    return viol, ev, rep


def _passes(case, axes):
    viol, ev, rep = _both(case, axes)
    assert viol == [] and rep.passed, (viol, rep.violations)
    return ev, rep


def _small_case(tmp_path_factory, name, implant, *, target=((10, 10, 6), (0, 0, 66)), **kw):
    tmp = tmp_path_factory.mktemp(name)
    return load_case(write_case(tmp, implant=implant, targets={"tumor": (box_mesh(*target), 7.0)}, name=name, **kw))


def _helix(pitch, *, radius=10.0, x0=-7.0, z0=20.0, extra_rad=0.3, step=0.25) -> np.ndarray:
    """From (x0, 0, 0) straight (atan(c / radius) from the z axis, c = pitch / 2 pi) up to z0, then one turn and
    ``extra_rad`` of a helix about the y axis (radius ``radius``, bend radius (radius^2 + c^2) / radius): after
    the turn the axis runs beside its own start, ``pitch`` x 0.999 apart, some 63 mm further along it."""
    c = pitch / (2 * np.pi)
    d = np.array([0.0, c, radius]) / np.hypot(c, radius)
    p0 = np.array([x0, 0.0, 0.0])
    lead = line(p0, p0 + z0 / d[2] * d, step)
    q = lead[-1]
    T = 2 * np.pi + extra_rad
    t = np.linspace(0, T, int(np.ceil(T * np.hypot(c, radius) / step)) + 1)[1:]
    turn = np.stack([q[0] + radius * (1 - np.cos(t)), q[1] + c * t, q[2] + radius * np.sin(t)], axis=1)
    return np.vstack([lead, turn])


def test_planted_self_separation(box_case):
    # separation 3.5 mm, pi/2 * 3.5 = 5.50 mm: a helix of pitch 3 comes back 3.0 mm beside its own start
    viol, ev, rep = _flags(box_case, [chan(0, _helix(3.0))], "closer than 3.5 mm to itself", "close to itself")
    assert len(viol) == 1 and len(rep.violations) == 1, (viol, rep.violations)
    assert rep.violations[0].startswith("channel 0: the axis comes 2.99")  # 3 x cos(atan(c / 10)) = 2.997
    # its twin of pitch 4 (4.0 mm apart; the rest is the same: bend radius >= 10, clearance >= 3.1)
    ev, rep = _passes(box_case, [chan(0, _helix(4.0))])
    assert rep.checks[0].min_bend_radius_mm >= 10.0 and ev[0].min_clearance_mm > 3.0


@pytest.fixture(scope="module")
def bend3_case(tmp_path_factory):
    """The box implant with channel.min_bend_radius_mm 3: a U-turn fits inside E's exemption (radius 10.25)."""
    return _small_case(tmp_path_factory, "bend3", box_mesh([40, 40, 60], [0, 0, 30]),
                       overrides={"channel.min_bend_radius_mm": 3})


def _u_turn(z_end, *, r=3.0, h=6.0, step=0.25) -> np.ndarray:
    """Up from (-r, 0, 0) to z = h, a half circle of radius r, down at x = r to z = z_end (the legs 2 r apart)."""
    up = line([-r, 0, 0], [-r, 0, h], step)
    phi = np.linspace(np.pi, 0, int(np.ceil(np.pi * r / step)) + 1)[1:]
    arc = np.stack([r * np.cos(phi), np.zeros_like(phi), h + r * np.sin(phi)], axis=1)
    return np.vstack([up, arc, line([r, 0, h], [r, 0, z_end], step)[1:]])


def test_planted_base_plane(bend3_case):
    # down again through the exempt disk to 1 mm below the entry plane: out through the base
    viol, _, rep = _flags(bend3_case, [chan(0, _u_turn(-1.0))], "leaves the implant through the base",
                          "through the base plane")
    assert only(rep, "through the base plane (-1.000 mm below it")
    assert any("(-1.000 mm)" in v for v in viol if "through the base" in v), viol
    # the twin stops 1 mm above the plane (inside, 7 mm from the wall beyond the exemption)
    ev, rep = _passes(bend3_case, [chan(0, _u_turn(1.0))])
    assert ev[0].min_clearance_mm > 7.0 and rep.checks[0].min_clearance_mm > 7.0


@pytest.fixture(scope="module")
def void_case(tmp_path_factory):
    """The box implant with a void: a closed 6 x 6 x 10 mm box x 4..10, y -3..3, z 30..40."""
    return _small_case(tmp_path_factory, "void", box_mesh([40, 40, 60], [0, 0, 30]),
                       voids=[box_mesh([6, 6, 10], [7, 0, 35])])


def test_planted_void_clearance(void_case):
    assert len(void_case.voids) == 1
    # straight up at x = 2.5: 1.5 mm from the void's face x = 4 (the implant's wall is at least 7.75 mm away)
    viol, ev, rep = _flags(void_case, [chan(0, line([2.5, 0, 0], [2.5, 0, 50]))], "clearance 1.500 mm",
                           "clearance 1.500 mm")
    assert len(viol) == 1 and len(rep.violations) == 1, (viol, rep.violations)
    assert ev[0].min_clearance_mm == pytest.approx(1.5, abs=1e-6)
    assert rep.checks[0].min_clearance_mm == pytest.approx(1.5, abs=1e-6)
    # through the void: both say so
    viol, _, rep = _flags(void_case, [chan(0, line([5, 0, 0], [5, 0, 50]))], "clearance -1.000 mm",
                          "the axis enters void 0")
    # the twin at x = 0: 4 mm from the void, which is the nearest surface (both measure 4)
    ev, rep = _passes(void_case, [chan(0, line([0, 0, 0], [0, 0, 50]))])
    assert ev[0].min_clearance_mm == pytest.approx(4.0, abs=1e-6)
    assert rep.checks[0].min_clearance_mm == pytest.approx(4.0, abs=1e-6)


@pytest.fixture(scope="module")
def arch_case(tmp_path_factory):
    """An arch: the box implant (top z = 60), a pillar x 14..20 up to a roof x -20..20, z 80..86 (one closed body,
    manifold3d's union); interstitial.max_depth_mm 30; a target in the arch's opening."""
    import trimesh

    arch = trimesh.boolean.union([box_mesh([40, 40, 60], [0, 0, 30]), box_mesh([6, 40, 27], [17, 0, 72.5]),
                                  box_mesh([40, 40, 6], [0, 0, 83])], engine="manifold")
    assert arch.is_watertight and arch.volume == pytest.approx(40 * 40 * 60 + 6 * 40 * 20 + 40 * 40 * 6)
    return _small_case(tmp_path_factory, "arch", arch, target=((6, 6, 6), (0, 0, 70)),
                       overrides={"interstitial": {**INTERSTITIAL, "max_depth_mm": 30}})


def test_planted_needle_reenters_the_implant(arch_case):
    # out of the top at z = 60, straight up into the roof (tip z = 84, inside it) and through it (tip z = 88)
    for tip_z in (84.0, 88.0):
        viol, _, rep = _flags(arch_case, [needle(0, 0.0, tip_z=tip_z)], "re-enters the implant",
                              "re-enters the implant")
        assert len(viol) == 1 and len(rep.violations) == 1, (tip_z, viol, rep.violations)
    # the twin stops 5 mm under the roof
    _passes(arch_case, [needle(0, 0.0, tip_z=75.0)])


@pytest.fixture(scope="module")
def exit_case(tmp_path_factory):
    """A 60 x 40 x 40 mm box implant (base z = 0, top z = 40), interstitial.max_exit_angle_deg 20."""
    return _small_case(tmp_path_factory, "exitangle", box_mesh([60, 40, 40], [0, 0, 20]), target=((10, 10, 6), (10, 0, 55)),
                       overrides={"interstitial": {**INTERSTITIAL, "max_exit_angle_deg": 20}})


def _tilted_needle(cid, deg, *, x0=-6.0, top_z=40.0, depth=15.0, lead=3.0) -> ChannelAxis:
    """One straight needle from (x0, 0, 0), ``deg`` from the z axis (the entry angle and the exit angle at the
    top face z = top_z), ``depth`` mm into tissue."""
    d = np.array([np.sin(np.radians(deg)), 0.0, np.cos(np.radians(deg))])
    p0 = np.array([x0, 0.0, 0.0])
    e = p0 + top_z / d[2] * d
    tip = e + depth * d
    return chan(cid, np.vstack([line(p0, e)[:-1], line(e, tip)]), [tip - 2.5 * d], kind="needle", exit_mm=e,
                lead_mm=lead)


def test_planted_needle_exit_angle(exit_case):
    viol, _, rep = _flags(exit_case, [_tilted_needle(0, 25.0)], "exit angle 25.00 deg exceeds",
                          "exit angle 25.00 deg from the outward normal")
    assert len(viol) == 1 and len(rep.violations) == 1, (viol, rep.violations)
    assert "max_exit_angle_deg 20" in viol[0] and "max_exit_angle_deg 20" in rep.violations[0]
    _passes(exit_case, [_tilted_needle(0, 15.0)])


def test_planted_guide_exit_off_its_axis(box_case):
    good = needle(0, 0.0)
    # 0.5 mm sideways on the top face: on the implant surface, not on the axis
    off = replace(good, exit_mm=np.array([0.5, 0.0, 60.0]))
    viol, _, rep = _flags(box_case, [off], "exit_mm [0.5, 0.0, 60.0] is not on the axis",
                          "exit_mm [0.5, 0.0, 60.0] lies 0.5 mm off the axis")
    assert len(viol) == 1 and len(rep.violations) == 1, (viol, rep.violations)
    _passes(box_case, [good])


# ----------------------------------------------------------------------------------------- found disagreements
# found by the planted tests: the planners' check skipped the lead's start itself (up to 0.1 mm of walled axis
# unchecked); fixed in jointopt/channels/rules.py (the lead's start is checked exactly)
def test_guide_clearance_up_to_the_lead_start(box_case):
    axes = [needle(0, 0.0, lead=2.21)]
    viol, ev, rep = _both(box_case, axes)
    assert only(rep, "clearance 2.210 mm") and rep.checks[0].min_clearance_mm == pytest.approx(2.21, abs=1e-6)
    assert any(v.startswith("channel 0: clearance 2.210 mm") for v in viol), viol


# found by the planted tests: the verifier reported the wall's nearest point as the axis location; fixed in
# jointopt/verifier/engine.py (the segment's own nearest point)
def test_segment_distance_reports_the_segments_nearest_point():
    box = box_mesh([20, 20, 20], [0, 0, 0])
    obj = mesh_object(box.vertices, box.faces)
    for r in (1.0, 0.0):
        d, p = segment_distance_mm(np.array([7.0, 0, 0]), np.array([7.0, 1, 0]), obj, r)
        assert d == pytest.approx(3.0, abs=1e-6)
        assert p[0] == pytest.approx(7.0, abs=1e-6) and -1e-6 <= p[1] <= 1 + 1e-6, p
