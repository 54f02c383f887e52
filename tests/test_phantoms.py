"""Tests of jointopt.testing.phantoms: every generated case is a valid, deterministic case
directory; gyn1 matches the anatomy of Garg et al. 2013, Sec. V."""

from __future__ import annotations

import itertools
import math
import pathlib

import igl
import numpy as np
import pytest
import trimesh
import yaml

from jointopt.testing import phantoms

REPO = pathlib.Path(__file__).resolve().parents[1]

TOP_KEYS = ["name", "description", "implant", "entry", "targets", "oars", "channel", "dwell", "planner", "dose"]

WRITERS = {
    "gyn1": phantoms.write_gyn1_case,
    "bent_canal": phantoms.write_bent_canal_case,
    "gyn_voids": phantoms.write_void_case,
    "narrow": phantoms.write_narrow_case,
}


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


ROTATION = _rotation([1.0, -2.0, 0.5], 0.9)
TRANSLATION = [12.5, -40.0, 7.25]


@pytest.fixture(scope="module")
def case_dirs(tmp_path_factory):
    """{case name: YAML path} for every writer, plus transformed copies."""
    out = tmp_path_factory.mktemp("cases")
    paths = {name: write(out) for name, write in WRITERS.items()}
    xf = out / "xf"
    for src in ("gyn1", "gyn_voids"):
        paths[f"{src}_transformed"] = phantoms.write_transformed_case(paths[src], xf, ROTATION, TRANSLATION)
    return paths


def _load(yaml_path):
    yaml_path = pathlib.Path(yaml_path)
    doc = yaml.safe_load(yaml_path.read_text())
    meshes = {"implant": phantoms.load_stl(yaml_path.parent / doc["implant"]["mesh"])}
    voids = [phantoms.load_stl(yaml_path.parent / v) for v in doc["implant"]["voids"]]
    for group in ("targets", "oars"):
        for item in doc[group]:
            meshes[item["name"]] = phantoms.load_stl(yaml_path.parent / item["mesh"])
    return doc, meshes, voids


def _sd(points, mesh):
    d, _, _, _ = igl.signed_distance(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        np.ascontiguousarray(mesh.faces, dtype=np.int64),
        igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL,
    )
    return d


ALL = list(WRITERS) + ["gyn1_transformed", "gyn_voids_transformed"]


def test_embree_backend_present():
    assert trimesh.ray.has_embree


@pytest.mark.parametrize("name", ALL)
def test_yaml_format(case_dirs, name):
    path = case_dirs[name]
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == TOP_KEYS
    assert path.name == f"{doc['name']}.yaml"
    assert set(doc["implant"]) == {"mesh", "voids"}
    assert set(doc["entry"]) == {"center_mm", "normal", "radius_mm"}
    assert set(doc["channel"]) == {"diameter_mm", "min_bend_radius_mm", "max_entry_angle_deg", "wall_mm"}
    assert set(doc["dwell"]) == {"step_mm", "source", "air_kerma_strength_U"}
    assert set(doc["planner"]) == {"seed"}
    assert doc["dose"] == {"optimizer": "dose_volume", "v150_max_percent": 60}
    assert doc["targets"] and all(set(t) == {"name", "mesh", "prescription_gy"} for t in doc["targets"])
    assert all(set(o) == {"name", "mesh", "d2cc_limit_gy"} for o in doc["oars"])
    rels = [doc["implant"]["mesh"], *doc["implant"]["voids"]] + [x["mesh"] for x in doc["targets"] + doc["oars"]]
    for rel in rels:
        assert not pathlib.PurePosixPath(rel).is_absolute()
        data = (path.parent / rel).read_bytes()
        assert data[:80] == phantoms.STL_HEADER  # binary STL
        assert len(data) == 84 + 50 * int(np.frombuffer(data[80:84], "<u4")[0])
    assert math.isclose(np.linalg.norm(doc["entry"]["normal"]), 1.0, rel_tol=1e-9)


@pytest.mark.parametrize("name", ALL)
def test_meshes_closed_and_outward(case_dirs, name):
    _, meshes, voids = _load(case_dirs[name])
    for mesh in [*meshes.values(), *voids]:
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0
        assert mesh.area_faces.min() > 1e-3  # mm^2: no degenerate faces
        assert len(mesh.faces) <= (30000 if name.startswith("gyn1") else 6000)


@pytest.mark.parametrize("name", ALL)
def test_organs_do_not_overlap(case_dirs, name):
    _, meshes, _ = _load(case_dirs[name])
    for (na, a), (nb, b) in itertools.combinations(meshes.items(), 2):
        # exact boolean: empty intersection (also excludes nesting)
        assert phantoms.overlap_volume_mm3(a, b) == 0.0, (na, nb)
        # no vertex of either mesh inside or within 0.3 mm of the other
        assert _sd(a.vertices, b).min() > 0.3, (na, nb)
        assert _sd(b.vertices, a).min() > 0.3, (na, nb)
    implant = meshes["implant"]
    for na, organ in meshes.items():
        if na != "implant":  # embree-backed inside test agrees
            assert not implant.contains(organ.vertices).any()
            assert not organ.contains(implant.vertices).any()


@pytest.mark.parametrize("name", ALL)
def test_voids_inside_implant(case_dirs, name):
    _, meshes, voids = _load(case_dirs[name])
    if name.startswith("gyn_voids"):
        assert len(voids) == 2
    for void in voids:
        assert phantoms.wall_clearance_mm(void, meshes["implant"]) > 5.0
        assert meshes["implant"].contains(void.vertices).all()


@pytest.mark.parametrize("name", ALL)
def test_entry_on_flat_base(case_dirs, name):
    doc, meshes, voids = _load(case_dirs[name])
    implant = meshes["implant"]
    centre = np.asarray(doc["entry"]["center_mm"], dtype=float)
    normal = np.asarray(doc["entry"]["normal"], dtype=float)
    radius = float(doc["entry"]["radius_mm"])
    # points of the entry disk (centre and rim) lie on the implant surface,
    # on faces whose outward normal is the entry normal
    e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    ang = np.linspace(0.0, 2 * np.pi, 36, endpoint=False)
    rim = centre + radius * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    disk = np.vstack([centre, 0.5 * (centre + rim), rim])
    d, face, _, _ = igl.signed_distance(disk, implant.vertices, implant.faces.astype(np.int64))
    assert abs(d[0]) < 0.5
    assert np.abs(d).max() < 1e-3
    assert np.allclose(implant.face_normals[face], normal, atol=1e-4)
    # the implant is behind the disk, nothing of it in front; margin around the rim
    assert (_sd(disk - 0.5 * normal, implant) < 0).all()
    margin = centre + (radius + 2.0) * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    assert (_sd(margin - 0.5 * normal, implant) < 0).all()
    assert (implant.vertices @ normal <= centre @ normal + 1e-4).all()
    # no void, target or OAR in the cylinder over the entry disk right above it
    for mesh in [*voids, *(m for n, m in meshes.items() if n != "implant")]:
        assert _sd(disk - 3.0 * normal, mesh).min() > 0


def test_gyn1_anatomy(case_dirs):
    doc, m, voids = _load(case_dirs["gyn1"])
    assert [t["name"] for t in doc["targets"]] == ["side_tumor", "top_tumor"]
    assert [o["name"] for o in doc["oars"]] == ["bladder", "rectum"]
    assert voids == []
    implant = m["implant"]
    assert np.allclose(implant.extents, [52.0, 54.0, 70.0], atol=0.5)
    assert abs(implant.bounds[0, 2]) < 1e-9
    assert 5000 <= len(implant.faces) <= 30000
    assert doc["entry"]["center_mm"] == [0.0, 0.0, 0.0] and doc["entry"]["normal"] == [0.0, 0.0, -1.0]
    vol = {n: mesh.volume / 1000.0 for n, mesh in m.items()}
    assert 2.0 <= vol["side_tumor"] <= 3.0
    assert 8.0 <= vol["top_tumor"] <= 12.0
    assert 100.0 <= vol["bladder"] <= 150.0
    # cross-sections: ~32 x 30 at the base, widest near the fornices
    base = implant.section([0, 0, 1], [0, 0, 0.5]).extents
    assert np.allclose(base[:2], [32.0, 30.0], atol=1.0)
    # cervix recess: the top centre lies a few mm below the top
    top_centre = implant.ray.intersects_location([[0.0, 0.0, 100.0]], [[0.0, 0.0, -1.0]])[0]
    assert 2.0 <= 70.0 - top_centre[:, 2].max() <= 6.0
    # positions
    side, top = m["side_tumor"], m["top_tumor"]
    assert side.centroid[0] > 20.0 and 30.0 <= side.centroid[2] <= 40.0
    assert top.centroid[2] > 75.0 and (top.vertices[:, 2] > 70.0).mean() > 0.9
    far = _sd(top.vertices, implant).max()
    assert 20.0 <= far <= 30.0
    assert m["bladder"].centroid[1] > 30.0
    assert m["rectum"].centroid[1] < -25.0
    rectum_width = m["rectum"].section([0, 0, 1], [0, 0, 40.0]).extents
    assert 20.0 <= rectum_width[0] <= 30.0 and 20.0 <= rectum_width[1] <= 30.0
    # gaps to the implant
    gap = {n: phantoms.mesh_gap_mm(implant, mesh) for n, mesh in m.items() if n != "implant"}
    assert 0.5 <= gap["side_tumor"] <= 2.0
    assert 0.5 <= gap["top_tumor"] <= 5.0
    assert 3.0 <= gap["bladder"] <= 10.0
    assert 3.0 <= gap["rectum"] <= 10.0
    # the side tumor hugs the wall: a large part of its surface is within 3 mm
    assert (_sd(side.vertices, implant) < 3.0).mean() > 0.4


def test_bent_canal_bends(case_dirs):
    _, m, _ = _load(case_dirs["bent_canal"])
    implant, target = m["implant"], m["bend_tumor"]
    # the distal end is displaced towards +x by the bend, the target sits on -x
    top = implant.vertices[implant.vertices[:, 2] > implant.bounds[1, 2] - 3.0]
    assert top[:, 0].mean() > 15.0
    assert target.centroid[0] < -10.0
    assert 60.0 <= implant.extents[2] <= 80.0
    base = implant.section([0, 0, 1], [0, 0, 0.5]).extents
    assert np.allclose(base[:2], [30.0, 30.0], atol=0.5)
    # the distal axis is tilted by the bend angle (25 deg): the pole is the vertex
    # furthest along it, and lies off the z axis by about 38 sin(25 deg) + 5.4 mm
    axis = np.array([math.sin(math.radians(25.0)), 0.0, math.cos(math.radians(25.0))])
    pole = implant.vertices[np.argmax(implant.vertices @ axis)]
    assert 15.0 <= pole[0] <= 30.0


def test_narrow_cross_section(case_dirs):
    _, m, _ = _load(case_dirs["narrow"])
    assert np.allclose(m["implant"].extents, [18.0, 16.0, 60.0], atol=0.5)


@pytest.mark.parametrize("src", ["gyn1", "gyn_voids"])
def test_transformed_case_is_rigid_copy(case_dirs, src):
    doc0, m0, v0 = _load(case_dirs[src])
    doc1, m1, v1 = _load(case_dirs[f"{src}_transformed"])
    assert list(m0) == list(m1) and len(v0) == len(v1)
    for name in m0:
        assert m1[name].volume == pytest.approx(m0[name].volume, rel=1e-5)
        expected = m0[name].vertices @ ROTATION.T + TRANSLATION
        assert np.abs(m1[name].vertices - expected).max() < 1e-4
    for a, b in zip(v0, v1):
        assert b.volume == pytest.approx(a.volume, rel=1e-5)
    for na, nb in itertools.combinations(m0, 2):
        g0 = phantoms.mesh_gap_mm(m0[na], m0[nb], exact=False)
        g1 = phantoms.mesh_gap_mm(m1[na], m1[nb], exact=False)
        assert g1 == pytest.approx(g0, abs=2e-3)
    c0, n0 = np.array(doc0["entry"]["center_mm"]), np.array(doc0["entry"]["normal"])
    assert np.allclose(doc1["entry"]["center_mm"], ROTATION @ c0 + TRANSLATION, atol=1e-6)
    assert np.allclose(doc1["entry"]["normal"], ROTATION @ n0, atol=1e-6)
    for key in ("channel", "dwell", "planner"):
        assert doc1[key] == doc0[key]


def test_transformed_case_rejects_non_rigid(case_dirs, tmp_path):
    with pytest.raises(ValueError):
        phantoms.write_transformed_case(case_dirs["narrow"], tmp_path, np.diag([1.0, 1.0, -1.0]), [0, 0, 0])
    with pytest.raises(ValueError):
        phantoms.write_transformed_case(case_dirs["narrow"], tmp_path, 2 * np.eye(3), [0, 0, 0])


def _tree_bytes(yaml_path):
    yaml_path = pathlib.Path(yaml_path)
    files = [yaml_path, *sorted((yaml_path.parent / yaml_path.stem).glob("*.stl"))]
    return {f.name: f.read_bytes() for f in files}


@pytest.mark.parametrize("name", list(WRITERS))
def test_deterministic(case_dirs, tmp_path, name):
    again = WRITERS[name](tmp_path)
    assert _tree_bytes(again) == _tree_bytes(case_dirs[name])


def test_transformed_deterministic(case_dirs, tmp_path):
    again = phantoms.write_transformed_case(case_dirs["gyn1"], tmp_path, ROTATION, TRANSLATION)
    assert _tree_bytes(again) == _tree_bytes(case_dirs["gyn1_transformed"])


def test_committed_gyn1_is_current(case_dirs):
    committed = REPO / "cases" / "gyn1.yaml"
    if not committed.exists():
        pytest.skip("cases/gyn1.yaml not generated; run scripts/make_gyn1.py")
    assert _tree_bytes(committed) == _tree_bytes(case_dirs["gyn1"]), "rerun scripts/make_gyn1.py"
