"""Synthetic anatomy phantoms for jointopt test cases.

Pure functions that build closed triangle meshes (``trimesh.Trimesh``, mm) of an
intracavitary implant body and the surrounding organs, and functions that write
complete case directories (``<out_dir>/<name>.yaml`` + ``<out_dir>/<name>/*.stl``).

Frame of every generated case (before any rigid transform):

* ``z`` is the implant axis; the implant's flat base (entry face) is the plane
  ``z = 0`` and the body lies at ``z >= 0``; the entry centre is ``[0, 0, 0]`` and
  the base's outward normal is ``[0, 0, -1]``.
* ``x`` is patient left-right (lateral), ``y`` is anterior (+y) / posterior (-y).

Conventions
-----------
* All lengths are mm, volumes mm^3 unless a name says ``_cm3``; angles are
  radians unless a name ends in ``_deg``.
* Every mesh is watertight, winding-consistent and outward oriented (positive
  volume). Signed distances are positive inside, as everywhere in jointopt (trimesh's and the clearance
  field's convention).
* Everything is deterministic: no random numbers; placements found by a
  numerical search are rounded to 1 um before they are applied.
* STL files are binary, float32, with a fixed header, so two runs give
  byte-identical files.
"""

from __future__ import annotations

import math
import pathlib
from typing import Callable, Sequence

import numpy as np
import trimesh
import yaml

from ..geometry.meshes import to_manifold
from .shapes import (_bent_loft, _constant, _cosine_profile, _Loft, _loft_mesh, _semi, _sheared_loft, _wall_lens,
                     ellipsoid_mesh)

__all__ = [
    "ellipsoid_mesh",
    "gyn1_meshes",
    "write_binary_stl",
    "load_stl",
    "mesh_gap_mm",
    "overlap_volume_mm3",
    "wall_clearance_mm",
    "case_summary",
    "write_gyn1_case",
    "write_bent_canal_case",
    "write_void_case",
    "write_narrow_case",
    "write_parametrial_case",
    "write_blocked_case",
    "write_transformed_case",
]

#: Fixed 80-byte header of every STL file written here.
STL_HEADER = b"jointopt synthetic phantom, binary STL, units mm".ljust(80, b" ")

#: Settings shared by every generated case (the keys of the case format).
_CHANNEL = {"diameter_mm": 2.5, "min_bend_radius_mm": 10, "max_entry_angle_deg": 30, "wall_mm": 1.0}
_DWELL = {"step_mm": 5.0, "source": "GammaMedPlus-HDR", "air_kerma_strength_U": 40700}
_PLANNER = {"seed": 0}
#: the dosimetric protocol of every phantom: dwell times maximize V100 under hard D2cc limits and a hot-spot
#: cap (V150 <= 60 % of each target), the same optimizer for every method's layout
_DOSE = {"optimizer": "dose_volume", "v150_max_percent": 60}

#: Rounding of translations found by numerical search (mm), for determinism.
_PLACEMENT_ROUND_MM = 1e-3


# ---------------------------------------------------------------------------
# Distances and placement
# ---------------------------------------------------------------------------


def _signed_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Signed distance ``(n,)`` of ``points (n, 3)`` to a closed mesh, positive inside (libigl, pseudonormal:
    exact sign on these clean watertight meshes)."""
    import igl

    d, _, _, _ = igl.signed_distance(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(mesh.vertices, dtype=np.float64),
        np.ascontiguousarray(mesh.faces, dtype=np.int64),
        igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL,
    )
    return -np.asarray(d)


def _vertex_gap(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """Signed clearance estimate between two closed meshes: the smallest distance of either mesh's vertices to
    the other, outside it (negative when they overlap)."""
    return float(min((-_signed_distance(a.vertices, b)).min(), (-_signed_distance(b.vertices, a)).min()))


def overlap_volume_mm3(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """Volume (mm^3) of the intersection of two closed meshes (manifold3d boolean
    on float64 meshes); ``> 0`` when they overlap or one contains the other."""
    return float((to_manifold(a) ^ to_manifold(b)).volume())


def mesh_gap_mm(a: trimesh.Trimesh, b: trimesh.Trimesh, *, exact: bool = True) -> float:
    """Minimum distance (mm) between two disjoint closed meshes; ``0.0`` if they
    touch, overlap or one lies inside the other.

    ``exact=True``: triangle to triangle (manifold3d ``min_gap`` on float32
    copies; cost grows with the gap, ~1 s for 5k-face meshes 60 mm apart).
    ``exact=False``: the smallest distance of either mesh's vertices to the other
    mesh (libigl), an upper bound that misses only edge-edge closest pairs."""
    ma, mb = to_manifold(a), to_manifold(b)
    if (ma ^ mb).volume() > 0.0:
        return 0.0
    upper = _vertex_gap(a, b)  # >= the true gap when positive
    if upper <= 0.0:
        return 0.0
    if not exact:
        return upper
    return float(ma.min_gap(mb, upper + 0.01))


def wall_clearance_mm(inner: trimesh.Trimesh, outer: trimesh.Trimesh) -> float:
    """Clearance (mm) of a closed mesh lying inside another (e.g. a void inside
    the implant): the smallest distance of either mesh's vertices to the other's
    surface; negative if ``inner`` is not entirely inside ``outer``."""
    inside = _signed_distance(inner.vertices, outer)  # > 0 for inner vertices inside outer
    outside = -_signed_distance(outer.vertices, inner)  # > 0 for outer vertices outside inner
    return float(min(inside.min(), outside.min()))


def _translate_to_gap(
    mesh: trimesh.Trimesh, obstacle: trimesh.Trimesh, direction: Sequence[float], gap_mm: float
) -> trimesh.Trimesh:
    """Copy of ``mesh`` moved along ``direction`` so that its vertex clearance to
    ``obstacle`` is ``gap_mm`` (secant search; translation rounded to 1 um)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)

    def gap(t: float) -> float:
        return _vertex_gap(trimesh.Trimesh(mesh.vertices + t * d, mesh.faces, process=False), obstacle)

    t0, g0 = 0.0, gap(0.0)
    t1 = gap_mm - g0
    g1 = gap(t1)
    for _ in range(20):
        if abs(g1 - gap_mm) < 1e-4 or g1 == g0:
            break
        t0, t1 = t1, t1 + (gap_mm - g1) * (t1 - t0) / (g1 - g0)
        g0, g1 = g1, gap(t1)
    t = round(t1 / _PLACEMENT_ROUND_MM) * _PLACEMENT_ROUND_MM
    return trimesh.Trimesh(mesh.vertices + t * d, mesh.faces, process=False)


# ---------------------------------------------------------------------------
# gyn1
# ---------------------------------------------------------------------------

#: gyn1 implant: base 32 x 30 mm, widest 52 x 54 mm at z = 55, dome to z = 70.
_GYN1_BASE_SEMI = (16.0, 15.0)
_GYN1_TOP_SEMI = (26.0, 27.0)
_GYN1_WALL_MM = 55.0
_GYN1_DOME_MM = 15.0
_GYN1_RECESS = (4.0, 9.0)  # depth, radius (mm)


def _gyn1_loft() -> _Loft:
    fa = _cosine_profile(_GYN1_BASE_SEMI[0], _GYN1_TOP_SEMI[0], _GYN1_WALL_MM)
    fb = _cosine_profile(_GYN1_BASE_SEMI[1], _GYN1_TOP_SEMI[1], _GYN1_WALL_MM)
    return _bent_loft(_semi(fa, fb), straight_mm=_GYN1_WALL_MM)


def _gyn1_implant(loft: _Loft, *, fine: bool) -> trimesh.Trimesh:
    res = dict(n_theta=96, n_wall=45, n_base=8, n_cap=20) if fine else dict(n_theta=48, n_wall=23, n_base=5, n_cap=10)
    return _loft_mesh(
        loft,
        **res,
        cap_height_mm=_GYN1_DOME_MM,
        recess_depth_mm=_GYN1_RECESS[0],
        recess_radius_mm=_GYN1_RECESS[1],
    )


def _gyn1_rectum(implant_b: Callable, *, clearance_mm: float, fine: bool) -> trimesh.Trimesh:
    """Posterior tube (28 x 24 mm) from z = 2 to z = 82 whose centre line follows
    the implant's posterior wall ``y = -implant_b(z)``, offset by ``clearance_mm``."""
    semi = (14.0, 12.0)
    z0, length, dome = 12.0, 60.0, 10.0

    def centre_xy(s: np.ndarray) -> np.ndarray:
        y = -(implant_b(z0 + np.asarray(s, dtype=float)) + clearance_mm + semi[1])
        return np.column_stack([np.zeros_like(y), y])

    loft = _sheared_loft(_semi(_constant(semi[0]), _constant(semi[1])), centre_xy, z0_mm=z0, length_mm=length)
    res = dict(n_theta=48, n_wall=31, n_base=8, n_cap=8) if fine else dict(n_theta=24, n_wall=16, n_base=4, n_cap=4)
    return _loft_mesh(loft, **res, cap_height_mm=dome, base_height_mm=dome)


def gyn1_meshes() -> dict[str, trimesh.Trimesh]:
    """The gyn1 anatomy: ``{"implant", "side_tumor", "top_tumor", "bladder",
    "rectum"}`` -> closed meshes in the case frame (mm). See ``cases/README.md``."""
    loft = _gyn1_loft()
    implant = _gyn1_implant(loft, fine=True)
    side = _wall_lens(
        loft,
        theta0=0.0,
        s0_mm=35.0,
        half_circumferential_mm=12.0,
        half_axial_mm=11.0,
        thickness_mm=8.5,
        gap_mm=1.0,
        subdivisions=4,
    )
    top = ellipsoid_mesh((15.0, 13.0, 12.5), (0.0, 0.0, 82.0), subdivisions=4)
    top = _translate_to_gap(top, implant, (0.0, 0.0, 1.0), 2.0)
    bladder = ellipsoid_mesh((40.0, 24.0, 30.0), (0.0, 60.0, 48.0), subdivisions=4)
    bladder = _translate_to_gap(bladder, implant, (0.0, 1.0, 0.0), 6.0)
    rectum = _gyn1_rectum(_cosine_profile(_GYN1_BASE_SEMI[1], _GYN1_TOP_SEMI[1], _GYN1_WALL_MM), clearance_mm=4.0, fine=True)
    rectum = _translate_to_gap(rectum, implant, (0.0, -1.0, 0.0), 4.0)
    return {"implant": implant, "side_tumor": side, "top_tumor": top, "bladder": bladder, "rectum": rectum}


# ---------------------------------------------------------------------------
# Case files
# ---------------------------------------------------------------------------


def write_binary_stl(mesh: trimesh.Trimesh, path: str | pathlib.Path) -> None:
    """Write ``mesh`` as a binary STL (float32, fixed header, unit face normals)."""
    tris = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    record = np.dtype([("normal", "<f4", 3), ("tri", "<f4", (3, 3)), ("attr", "<u2")])
    data = np.zeros(len(tris), dtype=record)
    data["normal"] = normals
    data["tri"] = tris
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(STL_HEADER)
        fh.write(np.uint32(len(tris)).tobytes())
        fh.write(data.tobytes())


def load_stl(path: str | pathlib.Path) -> trimesh.Trimesh:
    """Read an STL written by :func:`write_binary_stl` (vertices merged)."""
    mesh = trimesh.load(str(path), file_type="stl", force="mesh")
    return mesh


def _clean(x):
    """Plain-Python YAML values: numpy scalars -> float, round off float noise."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_clean(v) for v in x]
    if isinstance(x, (bool, str, int)) or x is None:
        return x
    v = round(float(x), 9)
    return 0.0 if v == 0 else v


def _write_case(
    out_dir: str | pathlib.Path,
    name: str,
    description: str,
    *,
    implant: trimesh.Trimesh,
    voids: Sequence[tuple[str, trimesh.Trimesh]] = (),
    entry_center_mm: Sequence[float] = (0.0, 0.0, 0.0),
    entry_normal: Sequence[float] = (0.0, 0.0, -1.0),
    entry_radius_mm: float,
    targets: Sequence[tuple[str, trimesh.Trimesh, float]],
    oars: Sequence[tuple[str, trimesh.Trimesh, float]],
    channel: dict | None = None,
    dwell: dict | None = None,
    planner: dict | None = None,
    dose: dict | None = None,
) -> pathlib.Path:
    """Write ``<out_dir>/<name>.yaml`` and ``<out_dir>/<name>/*.stl``; return the YAML path."""
    out = pathlib.Path(out_dir)
    mesh_dir = out / name
    mesh_dir.mkdir(parents=True, exist_ok=True)

    def put(stem: str, mesh: trimesh.Trimesh) -> str:
        write_binary_stl(mesh, mesh_dir / f"{stem}.stl")
        return f"{name}/{stem}.stl"

    doc = {
        "name": name,
        "description": description,
        "implant": {"mesh": put("implant", implant), "voids": [put(stem, m) for stem, m in voids]},
        "entry": {"center_mm": list(entry_center_mm), "normal": list(entry_normal), "radius_mm": entry_radius_mm},
        "targets": [{"name": n, "mesh": put(n, m), "prescription_gy": rx} for n, m, rx in targets],
        "oars": [{"name": n, "mesh": put(n, m), "d2cc_limit_gy": lim} for n, m, lim in oars],
        "channel": dict(channel or _CHANNEL),
        "dwell": dict(dwell or _DWELL),
        "planner": dict(planner or _PLANNER),
        "dose": dict(dose or _DOSE),
    }
    path = out / f"{name}.yaml"
    with open(path, "w", encoding="utf-8") as fh:
        yaml.safe_dump(_clean(doc), fh, sort_keys=False, default_flow_style=None, width=100)
    return path


def write_gyn1_case(out_dir: str | pathlib.Path) -> pathlib.Path:
    """Write the gyn1 case (OB/GYN, after Garg et al. 2013, Sec. V) to
    ``out_dir/gyn1.yaml`` + ``out_dir/gyn1/*.stl``; return the YAML path."""
    m = gyn1_meshes()
    return _write_case(
        out_dir,
        "gyn1",
        "Synthetic OB/GYN phantom after Garg et al. (IEEE CASE 2013) Sec. V: vaginal-cavity implant "
        "(52 x 54 x 70 mm box, flat entry base at z=0, cervix recess at the distal dome), a side tumor on "
        "the +x vaginal wall, a top tumor above the cervix, bladder (+y) and rectum (-y). "
        "Generated by scripts/make_gyn1.py; see cases/README.md.",
        implant=m["implant"],
        entry_radius_mm=12,
        targets=[("side_tumor", m["side_tumor"], 7.0), ("top_tumor", m["top_tumor"], 7.0)],
        oars=[("bladder", m["bladder"], 6.0), ("rectum", m["rectum"], 4.5)],
    )


def write_bent_canal_case(out_dir: str | pathlib.Path) -> pathlib.Path:
    """Write ``bent_canal``: a 30 mm tube whose centre line runs 15 mm along +z,
    bends 25 deg towards +x on a 50 mm radius and runs 26 mm more, closed by a
    12 mm dome (about 75 mm along the centre line). One lens target on the outer
    (-x) side of the bend, one OAR anterior (+y). Returns the YAML path."""
    loft = _bent_loft(
        _semi(_constant(15.0), _constant(15.0)),
        straight_mm=15.0,
        bend_radius_mm=50.0,
        bend_angle=math.radians(25.0),
        tail_mm=26.0,
    )
    implant = _loft_mesh(loft, n_theta=48, n_wall=31, n_base=5, n_cap=8, cap_height_mm=12.0)
    arc_mid = 15.0 + 0.5 * 50.0 * math.radians(25.0)
    target = _wall_lens(
        loft,
        theta0=math.pi,
        s0_mm=arc_mid,
        half_circumferential_mm=10.0,
        half_axial_mm=12.0,
        thickness_mm=8.0,
        gap_mm=1.0,
        subdivisions=3,
    )
    oar = ellipsoid_mesh((22.0, 14.0, 25.0), (5.0, 35.0, 38.0), subdivisions=3)
    oar = _translate_to_gap(oar, implant, (0.0, 1.0, 0.0), 5.0)
    return _write_case(
        out_dir,
        "bent_canal",
        "Test phantom: 30 mm cavity bending 25 deg (radius 50 mm) towards +x; target on the outer side of "
        "the bend (-x), OAR anterior (+y). Written by jointopt.phantoms.write_bent_canal_case.",
        implant=implant,
        entry_radius_mm=10,
        targets=[("bend_tumor", target, 7.0)],
        oars=[("oar", oar, 5.0)],
    )


def write_void_case(out_dir: str | pathlib.Path) -> pathlib.Path:
    """Write ``gyn_voids``: a coarse gyn1-shaped implant with two closed voids
    inside (a 7 mm sphere on the axis at z = 25 and an 8 x 6 x 6 mm ellipsoid at
    (8, 0, 40), between the entry and the +x side tumor), a side tumor and a
    rectum. Returns the YAML path."""
    loft = _gyn1_loft()
    implant = _gyn1_implant(loft, fine=False)
    voids = [
        ("void_0", ellipsoid_mesh((3.5, 3.5, 3.5), (0.0, 0.0, 25.0), subdivisions=2)),
        ("void_1", ellipsoid_mesh((4.0, 3.0, 3.0), (8.0, 0.0, 40.0), subdivisions=2)),
    ]
    side = _wall_lens(
        loft,
        theta0=0.0,
        s0_mm=38.0,
        half_circumferential_mm=11.0,
        half_axial_mm=10.0,
        thickness_mm=9.0,
        gap_mm=1.5,
        subdivisions=3,
    )
    rectum = _gyn1_rectum(_cosine_profile(_GYN1_BASE_SEMI[1], _GYN1_TOP_SEMI[1], _GYN1_WALL_MM), clearance_mm=5.0, fine=False)
    rectum = _translate_to_gap(rectum, implant, (0.0, -1.0, 0.0), 5.0)
    return _write_case(
        out_dir,
        "gyn_voids",
        "Test phantom: coarse gyn1-shaped implant with two internal voids that channels must avoid, a side "
        "tumor on +x and a rectum on -y. Written by jointopt.phantoms.write_void_case.",
        implant=implant,
        voids=voids,
        entry_radius_mm=12,
        targets=[("side_tumor", side, 7.0)],
        oars=[("rectum", rectum, 4.5)],
    )


def write_parametrial_case(out_dir: str | pathlib.Path, *, gap_mm: float = 15.0) -> pathlib.Path:
    """Write ``parametrial``: the coarse gyn1-shaped implant with a tumour beside it, ``gap_mm`` (15 mm) from its
    +x wall at mid-height (a parametrial extension: 16 x 14 x 20 mm, so its far side lies about 30 mm from the
    cavity), a bladder (+y) and a rectum (-y). Channels inside the implant cannot reach it; needles can.
    Returns the YAML path."""
    loft = _gyn1_loft()
    implant = _gyn1_implant(loft, fine=False)
    tumour = ellipsoid_mesh((8.0, 7.0, 10.0), (0.0, 0.0, 35.0), subdivisions=3)
    tumour = _translate_to_gap(tumour, implant, (1.0, 0.0, 0.0), gap_mm)
    bladder = ellipsoid_mesh((30.0, 18.0, 24.0), (0.0, 50.0, 45.0), subdivisions=3)
    bladder = _translate_to_gap(bladder, implant, (0.0, 1.0, 0.0), 6.0)
    rectum = _gyn1_rectum(_cosine_profile(_GYN1_BASE_SEMI[1], _GYN1_TOP_SEMI[1], _GYN1_WALL_MM), clearance_mm=5.0,
                          fine=False)
    rectum = _translate_to_gap(rectum, implant, (0.0, -1.0, 0.0), 5.0)
    return _write_case(
        out_dir,
        "parametrial",
        f"Test phantom: coarse gyn1-shaped implant with a parametrial tumour {gap_mm:g} mm beyond its +x wall "
        "(beyond the reach of channels inside the implant), a bladder (+y) and a rectum (-y). Written by "
        "jointopt.testing.phantoms.write_parametrial_case.",
        implant=implant,
        entry_radius_mm=12,
        targets=[("parametrium", tumour, 7.0)],
        oars=[("bladder", bladder, 6.0), ("rectum", rectum, 4.5)],
    )


def write_blocked_case(out_dir: str | pathlib.Path) -> pathlib.Path:
    """Write ``blocked``: the ``parametrial`` anatomy with a ureter-like OAR (a 6 x 6 x 14 mm ellipsoid) halfway
    between the implant's +x wall and the tumour, right on the straight way in: needles must pass it above or
    below and keep their OAR margin, which binds. Returns the YAML path."""
    base = write_parametrial_case(pathlib.Path(out_dir) / "_parametrial")
    doc = yaml.safe_load(base.read_text())
    implant = load_stl(base.parent / doc["implant"]["mesh"])
    tumour = load_stl(base.parent / doc["targets"][0]["mesh"])
    wall_x = float(implant.vertices[:, 0].max())
    lo_x = float(tumour.vertices[:, 0].min())
    ureter = ellipsoid_mesh((3.0, 3.0, 7.0), (0.5 * (wall_x + lo_x), 0.0, float(tumour.centroid[2])), subdivisions=2)
    return _write_case(
        out_dir,
        "blocked",
        "Test phantom: the parametrial anatomy with a ureter-like OAR between the implant and the tumour, on the "
        "straight way in (the needles' OAR margin binds). Written by jointopt.testing.phantoms.write_blocked_case.",
        implant=implant,
        entry_radius_mm=12,
        targets=[("parametrium", tumour, 7.0)],
        oars=[(o["name"], load_stl(base.parent / o["mesh"]), o["d2cc_limit_gy"]) for o in doc["oars"]]
        + [("ureter", ureter, 25.0)],  # 0.26 cm^3: smaller than 2 cm^3, its D2cc limit is nominal; its margin binds
    )


def write_narrow_case(out_dir: str | pathlib.Path) -> pathlib.Path:
    """Write ``narrow``: an 18 x 16 mm cavity, 60 mm long (52 mm wall + 8 mm dome),
    entry radius 5 mm, a lens target on its +x side at z = 30 and an OAR on -y.
    Returns the YAML path."""
    loft = _bent_loft(_semi(_constant(9.0), _constant(8.0)), straight_mm=52.0)
    implant = _loft_mesh(loft, n_theta=40, n_wall=27, n_base=4, n_cap=6, cap_height_mm=8.0)
    target = _wall_lens(
        loft,
        theta0=0.0,
        s0_mm=30.0,
        half_circumferential_mm=7.0,
        half_axial_mm=9.0,
        thickness_mm=6.0,
        gap_mm=1.0,
        subdivisions=3,
    )
    oar = ellipsoid_mesh((10.0, 9.0, 26.0), (0.0, -25.0, 32.0), subdivisions=3)
    oar = _translate_to_gap(oar, implant, (0.0, -1.0, 0.0), 4.0)
    return _write_case(
        out_dir,
        "narrow",
        "Test phantom: narrow 18 x 16 mm cavity, 60 mm long; target on +x, OAR on -y. "
        "Written by jointopt.phantoms.write_narrow_case.",
        implant=implant,
        entry_radius_mm=5,
        targets=[("side_tumor", target, 7.0)],
        oars=[("rectum", oar, 4.5)],
    )


def write_transformed_case(
    src_yaml: str | pathlib.Path,
    out_dir: str | pathlib.Path,
    rotation_matrix: np.ndarray | Sequence[Sequence[float]],
    translation_mm: Sequence[float],
) -> pathlib.Path:
    """Copy of the case ``src_yaml`` with every mesh and the entry moved by the
    rigid transform ``p -> R p + t`` (``rotation_matrix (3, 3)`` proper rotation,
    ``translation_mm (3,)``); the entry normal is rotated. Writes
    ``out_dir/<name>_transformed.yaml`` + ``out_dir/<name>_transformed/*.stl`` and
    returns the YAML path. Other keys are copied unchanged."""
    rot = np.asarray(rotation_matrix, dtype=float)
    shift = np.asarray(translation_mm, dtype=float).reshape(3)
    if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-9) or np.linalg.det(rot) < 0:
        raise ValueError("rotation_matrix must be a proper 3x3 rotation (orthonormal, det +1)")
    src_yaml = pathlib.Path(src_yaml)
    with open(src_yaml, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    name = f"{doc['name']}_transformed"
    out = pathlib.Path(out_dir)

    def move(rel: str) -> str:
        mesh = load_stl(src_yaml.parent / rel)
        new_rel = f"{name}/{pathlib.PurePosixPath(rel).name}"
        moved = trimesh.Trimesh(mesh.vertices @ rot.T + shift, mesh.faces, process=False)
        write_binary_stl(moved, out / new_rel)
        return new_rel

    doc["name"] = name
    doc["description"] = (
        f"{doc.get('description', '')} Rigidly transformed copy: R = {np.round(rot, 9).tolist()}, "
        f"t = {np.round(shift, 9).tolist()} mm."
    ).strip()
    doc["implant"]["mesh"] = move(doc["implant"]["mesh"])
    doc["implant"]["voids"] = [move(v) for v in doc["implant"].get("voids", [])]
    doc["entry"]["center_mm"] = (rot @ np.asarray(doc["entry"]["center_mm"], dtype=float) + shift).tolist()
    doc["entry"]["normal"] = (rot @ np.asarray(doc["entry"]["normal"], dtype=float)).tolist()
    for group in ("targets", "oars"):
        for item in doc.get(group, []):
            item["mesh"] = move(item["mesh"])
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.yaml"
    with open(path, "w", encoding="utf-8") as fh:
        yaml.safe_dump(_clean(doc), fh, sort_keys=False, default_flow_style=None, width=100)
    return path


# ---------------------------------------------------------------------------
# Summary (for README / scripts / tests)
# ---------------------------------------------------------------------------


def case_summary(yaml_path: str | pathlib.Path) -> dict:
    """Geometry numbers of a case, keyed by mesh name (``implant``, ``void_<i>``,
    target and OAR names): ``bbox_mm`` (3,) extents, ``bounds_mm`` (2, 3),
    ``volume_cm3``, ``faces``; ``gap_mm`` {(a, b): exact minimum distance} over
    all pairs of implant, targets and OARs; ``void_clearance_mm`` {void: clearance
    to the implant wall}; ``entry_offset_mm``: distance of the entry centre to
    the implant surface."""
    yaml_path = pathlib.Path(yaml_path)
    with open(yaml_path, encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    meshes = {"implant": load_stl(yaml_path.parent / doc["implant"]["mesh"])}
    for i, rel in enumerate(doc["implant"].get("voids", [])):
        meshes[f"void_{i}"] = load_stl(yaml_path.parent / rel)
    for group in ("targets", "oars"):
        for item in doc.get(group, []):
            meshes[item["name"]] = load_stl(yaml_path.parent / item["mesh"])
    names = [n for n in meshes if not n.startswith("void_")]
    gaps = {}
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            gaps[(a, b)] = mesh_gap_mm(meshes[a], meshes[b])
    voids = {n: wall_clearance_mm(m, meshes["implant"]) for n, m in meshes.items() if n.startswith("void_")}
    centre = np.asarray(doc["entry"]["center_mm"], dtype=float)[None, :]
    return {
        "bbox_mm": {n: m.extents.tolist() for n, m in meshes.items()},
        "bounds_mm": {n: m.bounds.tolist() for n, m in meshes.items()},
        "volume_cm3": {n: float(m.volume) / 1000.0 for n, m in meshes.items()},
        "faces": {n: len(m.faces) for n, m in meshes.items()},
        "gap_mm": gaps,
        "void_clearance_mm": voids,
        "entry_offset_mm": float(abs(_signed_distance(centre, meshes["implant"])[0])),
    }
