"""The default entry zone of an imported implant: its flat base, trimmed exactly flat, and the largest disc in it.

The base is the flat side of the implant the catheters enter through (the introitus of a vaginal mould, the outer
face of a surface mould). Each flat side of the implant's convex hull is judged by what trimming there would leave:
the implant's section ``SECTION_DEPTHS_MM[0]`` behind the side's plane (past the rim bulge and ripple a surface
reconstructed from contours has there). The base is the side whose section

* holds the largest disc (a strip along a straight wall, a hull side bridging a concavity such as the inside of
  a bent canal, hold small ones),
* is compact, a disc rather than a strip (the section along a curved wall is long and narrow),
* holds about the same disc ``SECTION_DEPTHS_MM[1]`` behind (a cut: the walls rise steeply from a flat base; a
  curved wall holds a much larger one deeper),
* has hull faces that rise steeply from its plane ``STEEP_BAND_MM`` behind it (the flat end cap a contour stack
  puts over a curved dome where its planes stop holds the same disc deeper along the stack's vertical walls, but
  its hull slopes away gently), and
* faces away from the disease: no target lies beyond its plane (the source enters from outside the patient),
  and, as a weak preference, it faces away from the targets' centroid.

Its score is the disc radius x (that radius / the deeper one)^4 x the hull's rise (1 - the area-weighted mean
cosine between its faces in the band and the side's normal) x (the disc's area / the section's) x the share of
the targets behind its plane x (3 + cos(angle to the direction away from the targets)) / 4. A surface reconstructed from contours
(:mod:`.surface`) is then trimmed just inside that side, which makes it exactly flat; a slab stack's staircase
base, from contours oblique to it, is trimmed flat to the plane of its outer corners. The entry disc is the
largest disc inside the flat face (a maximum inscribed circle, to about 0.02 mm), less ``ENTRY_MARGIN_MM``,
at most ``ENTRY_MAX_RADIUS_MM``; centred as near the face's area centroid as that disc allows.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import trimesh

from ..geometry.meshes import from_manifold, to_manifold
from ..status import CaseError

#: the default entry disc's radius: the largest that fits in the face, less this margin, at most ENTRY_MAX_RADIUS_MM
ENTRY_MARGIN_MM = 1.0
ENTRY_MAX_RADIUS_MM = 12.0
#: faces whose normals lie within this angle of a given normal face the same way (the flat face, the base fit)
FACET_ANGLE_DEG = 3.0
#: faces of the implant's hull whose normals lie within this angle of the side's largest face (and planes within
#: HULL_SIDE_OFFSET_MM of it) form one flat side: a reconstructed base bulges at its rim by tenths of a millimetre,
#: unevenly, which tilts the hull faces over it by a few degrees
HULL_SIDE_ANGLE_DEG = 6.0
HULL_SIDE_OFFSET_MM = 0.5
#: a side is judged by the implant's sections this far behind its plane (mm): the first holds the entry disc
#: (past a reconstructed base's rim bulge and ripple), the second tells a cut from a curved wall
SECTION_DEPTHS_MM = (2.0, 8.0)
#: the band behind a side (mm) whose hull faces tell how steeply the implant leaves the side's plane
STEEP_BAND_MM = (2.0, 5.0)
#: hull sides scored, the largest first (the rest are slivers of curved parts)
MAX_SIDES = 40
#: a base whose normal differs from the contour planes' by more than this is a staircase (trimmed flat)
STAIRCASE_ANGLE_DEG = 1.0
#: the cut lies this much deeper than the staircase's steps (mm)
TRIM_EXTRA_MM = 0.05
#: a smooth implant's flat side: the faces facing the entry within this of the outermost one (mm)
BASE_BAND_MM = 2.0
#: ... found from the faces within this angle of the hull side's normal (deg; measured: a wavy base 11 deg oblique
#: to the contour planes leans its hull side 5.8 deg)
BASE_SEED_ANGLE_DEG = 10.0
#: ... and its plane refitted to the faces within this angle (deg) and these distances (mm) of the previous
#: fit, while they keep this fraction of the side's area
BASE_FIT_ANGLE_DEG = 1.0
BASE_FIT_TOLERANCES_MM = (0.05, 0.01, 0.002)
BASE_FIT_MIN_AREA = 0.25
#: before a smooth implant is trimmed, its vertices are moved at least this fraction of its median edge length
#: off the cut plane
TRIM_CLEARANCE = 0.2


def unit_vector(v, what: str) -> np.ndarray:
    """``v`` as a unit 3-vector; CaseError (one line naming ``what``) for a zero vector."""
    v = np.asarray(v, dtype=float).reshape(3)
    n = float(np.linalg.norm(v))
    if not n > 0:
        raise CaseError(f"{what}: expected a non-zero vector, got {v.tolist()}")
    return v / n


def plane_basis(n: np.ndarray) -> np.ndarray:
    """Two unit vectors ``(2, 3)`` spanning the plane normal to ``n``."""
    a = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return np.array([u, np.cross(n, u)])


# ---------------------------------------------------------------------------------------------------------------
# The largest disc in a planar region
# ---------------------------------------------------------------------------------------------------------------

def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance ``(k,)`` of 2D points ``p (k, 2)`` to the nearest of the segments ``a -> b`` ``(m, 2)``."""
    out = np.full(len(p), np.inf)
    ab = b - a
    L2 = np.maximum((ab * ab).sum(1), 1e-18)
    for s in range(0, len(p), 2048):
        q = p[s:s + 2048]
        t = np.clip(((q[:, None, :] - a[None]) * ab[None]).sum(-1) / L2[None], 0.0, 1.0)
        d = q[:, None, :] - (a[None] + t[..., None] * ab[None])
        out[s:s + 2048] = np.sqrt((d * d).sum(-1).min(axis=1))
    return out


def _inside_triangles(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Which 2D points ``p (k, 2)`` lie in any of the triangles ``tri (m, 3, 2)`` (edges included)."""
    inside = np.zeros(len(p), dtype=bool)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1 = b - a, c - a
    det = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    ok = np.abs(det) > 1e-14
    a, v0, v1, det = a[ok], v0[ok], v1[ok], det[ok]
    for s in range(0, len(p), 1024):
        q = p[s:s + 1024, None, :] - a[None]
        u = (q[..., 0] * v1[None, :, 1] - q[..., 1] * v1[None, :, 0]) / det[None]
        w = (v0[None, :, 0] * q[..., 1] - v0[None, :, 1] * q[..., 0]) / det[None]
        inside[s:s + 1024] = np.any((u >= -1e-9) & (w >= -1e-9) & (u + w <= 1 + 1e-9), axis=1)
    return inside


def largest_disc(tri2d: np.ndarray, boundary2d: np.ndarray, *, resolution_mm: float = 0.02) -> tuple[np.ndarray, float]:
    """The largest disc inside a planar region given as triangles ``(m, 3, 2)`` whose boundary is the segments
    ``boundary2d (b, 2, 2)``: ``(centre (2,), radius)`` (:func:`max_disc`)."""
    return max_disc(lambda p: _inside_triangles(p, tri2d), boundary2d, resolution_mm=resolution_mm)


def max_disc(inside, boundary2d: np.ndarray, *, resolution_mm: float = 0.02,
             area_out: list | None = None) -> tuple[np.ndarray, float]:
    """The largest disc inside a planar region whose boundary is the segments ``boundary2d (b, 2, 2)`` and whose
    points ``p (k, 2)`` are those with ``inside(p)``: ``(centre (2,), radius)``. A grid search (about 60 x 60 nodes
    over the boundary's box), then grids 10 times finer around the best node until the step is below
    ``resolution_mm``: the radius is within about that of the exact maximum inscribed circle. ``area_out``: the
    region's area (mm^2, from the first grid) is appended to it."""
    if len(boundary2d) == 0:
        if area_out is not None:
            area_out.append(0.0)
        return np.zeros(2), 0.0
    lo, hi = boundary2d.reshape(-1, 2).min(axis=0), boundary2d.reshape(-1, 2).max(axis=0)
    step = float(max(hi - lo)) / 60.0
    if not step > 0:
        return lo, 0.0
    a, b = boundary2d[:, 0], boundary2d[:, 1]
    xs = [np.arange(lo[i], hi[i] + step, step) for i in range(2)]
    pts = np.stack(np.meshgrid(*xs, indexing="ij"), axis=-1).reshape(-1, 2)
    best_c, best_r = lo, 0.0
    first = True
    while True:
        pts = pts[inside(pts)]
        if first and area_out is not None:
            area_out.append(len(pts) * step * step)
        first = False
        if len(pts):
            r = _segment_distance(pts, a, b)
            k = int(np.argmax(r))
            if r[k] > best_r:
                best_c, best_r = pts[k], float(r[k])
        if step <= resolution_mm:
            return best_c, best_r
        step /= 10.0
        off = step * np.arange(-10, 11)
        pts = best_c + np.stack(np.meshgrid(off, off, indexing="ij"), axis=-1).reshape(-1, 2)


def _faces_disc(mesh: trimesh.Trimesh, faces: np.ndarray, n: np.ndarray, *, cap_mm: float = np.inf,
                margin_mm: float = 0.0) -> tuple[np.ndarray, float]:
    """The largest disc in the (planar) region of ``faces`` of ``mesh`` whose normal is ``n``: (centre in 3D on
    the region's plane, radius). With ``cap_mm``: only a disc of ``min(cap_mm, largest - margin_mm) + margin_mm``
    is needed, and its centre is the point nearest the region's area centroid that holds it (the centroid itself
    when it does: on a wide face the largest disc's centre is poorly defined, the centroid is not)."""
    basis = plane_basis(n)
    tri = mesh.triangles[faces]
    tri2d = tri @ basis.T
    edges = np.sort(mesh.faces[faces][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    boundary = mesh.vertices[uniq[count == 1]] @ basis.T  # (b, 2, 2)
    c2, r = largest_disc(tri2d, boundary)
    level = float((tri.reshape(-1, 3) @ n).mean())
    if np.isfinite(cap_mm) and r - margin_mm > 0:
        need = min(cap_mm, r - margin_mm) + margin_mm
        e1, e2 = tri2d[:, 1] - tri2d[:, 0], tri2d[:, 2] - tri2d[:, 0]
        area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) / 2
        centroid = (tri2d.mean(axis=1) * area[:, None]).sum(axis=0) / area.sum()
        a, b = boundary[:, 0], boundary[:, 1]
        # candidates: the segment from the centroid to the largest disc's centre, 0.02 mm apart
        t = np.linspace(0.0, 1.0, max(2, int(np.ceil(np.linalg.norm(c2 - centroid) / 0.02)) + 1))
        line = centroid + t[:, None] * (c2 - centroid)
        ok = _inside_triangles(line, tri2d) & (_segment_distance(line, a, b) >= need - 1e-9)
        if ok.any():
            c2 = line[int(np.argmax(ok))]
            r = float(_segment_distance(c2[None], a, b)[0])
    return c2 @ basis + level * n, r


# ---------------------------------------------------------------------------------------------------------------
# The base
# ---------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BaseSide:
    """A candidate base: a flat side of the implant's hull, and why it scored as it did."""
    normal: np.ndarray
    disc_radius_mm: float  # the largest disc in the implant's section SECTION_DEPTHS_MM[0] behind the side
    steep: float  # that disc's radius over the one SECTION_DEPTHS_MM[1] behind (a cut: ~1; a curved wall: ~0.5)
    rise: float  # how steeply the hull leaves the side's plane STEEP_BAND_MM behind it (1 - mean cos)
    compact: float  # the disc's area over the section's (a base: ~0.9; a strip along a wall: ~0.2)
    behind: float  # share of the targets' vertices behind its plane
    away_deg: float  # angle to the direction away from the targets' centroid
    score: float


def section_disc(mesh: trimesh.Trimesh, normal: np.ndarray, level_mm: float, V: np.ndarray,
                 F: np.ndarray) -> tuple[float, float]:
    """The radius (mm) of the largest disc in the implant's section by the plane ``x . normal = level_mm`` (its
    boundary: the plane's cut of the faces; its inside: the winding number of the closed mesh ``V, F``), and the
    section's area (mm^2)."""
    import igl

    origin = level_mm * normal
    segs = trimesh.intersections.mesh_plane(mesh, normal, origin)
    if len(segs) == 0:
        return 0.0, 0.0
    basis = plane_basis(normal)

    def inside(p2: np.ndarray) -> np.ndarray:
        p3 = np.ascontiguousarray(p2 @ basis + origin, dtype=np.float64)
        return np.asarray(igl.fast_winding_number(V, F, p3)) > 0.5

    area: list = []
    r = max_disc(inside, np.asarray(segs) @ basis.T, resolution_mm=0.05, area_out=area)[1]
    return r, area[0]


def _hull_sides(hull: trimesh.Trimesh) -> list[tuple[int, np.ndarray]]:
    """Hull faces grouped into flat sides (normals within HULL_SIDE_ANGLE_DEG of the group's largest face and
    planes within HULL_SIDE_OFFSET_MM of it), the largest sides first (at most MAX_SIDES): (largest face,
    members)."""
    normals = np.asarray(hull.face_normals)
    areas = np.asarray(hull.area_faces)
    centres = np.asarray(hull.triangles_center)
    order = np.argsort(-areas, kind="stable")
    free = np.ones(len(areas), dtype=bool)
    cos = np.cos(np.radians(HULL_SIDE_ANGLE_DEG))
    groups = []
    for i in order:
        if not free[i]:
            continue
        # (planes compared along the seed's normal: far from the origin a tilt of each face's own plane moves
        # its offset by much more than the face moves)
        off = np.abs((centres - centres[i]) @ normals[i])
        members = np.flatnonzero(free & (normals @ normals[i] > cos) & (off < HULL_SIDE_OFFSET_MM))
        free[members] = False
        groups.append((int(i), members))
    groups.sort(key=lambda g: -float(areas[g[1]].sum()))
    return groups[:MAX_SIDES]


def base_sides(mesh: trimesh.Trimesh, targets: Sequence[trimesh.Trimesh], away: np.ndarray, *,
               step_mm: float | None = None) -> list[BaseSide]:
    """Every candidate base side of ``mesh``, the best first (see the module docstring). ``step_mm``: a slab
    stack's thickness (its surface lies on the side within a step, with tilted faces)."""
    hull = mesh.convex_hull
    hn, hc, ha = np.asarray(hull.face_normals), np.asarray(hull.triangles_center), np.asarray(hull.area_faces)
    tv = np.vstack([t.vertices for t in targets]) if targets else np.zeros((0, 3))
    out = []
    V = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    F = np.ascontiguousarray(mesh.faces, dtype=np.int64)
    first, second = SECTION_DEPTHS_MM
    if step_mm is not None:  # a slab stack: below its staircase
        first, second = first + step_mm, second + step_mm
    for seed, _ in _hull_sides(hull):
        # the side's plane: its largest hull face's (the hull of a flat base or of a staircase's outer corners
        # triangulates that plane exactly; a mean of the side's normals would lean toward the rounded rim)
        n = np.asarray(hull.face_normals)[seed]
        support = float((V @ n).max())
        # what trimming there would leave: the implant's section a little behind the side holds the entry disc,
        # and a cut (the walls at a flat base) holds about the same disc a few millimetres deeper, where a curved
        # wall or a stack's end cap over one (where the contours stop) holds a much larger one
        r, area = section_disc(mesh, n, support - first, V, F)
        if r <= 0.0 or area <= 0.0:
            continue
        steep = min(1.0, r / max(section_disc(mesh, n, support - second, V, F)[0], 1e-9))
        compact = min(1.0, np.pi * r * r / area)
        behind = float(np.mean(tv @ n <= support + 1e-6)) if len(tv) else 1.0
        ang = float(np.degrees(np.arccos(np.clip(n @ away, -1.0, 1.0))))
        hh = support - hc @ n
        band = (hh > STEEP_BAND_MM[0]) & (hh < STEEP_BAND_MM[1])
        wa = ha[band]
        rise = 1.0 - float((wa * np.clip(hn[band] @ n, 0.0, 1.0)).sum() / wa.sum()) if wa.sum() > 0 else 1.0
        score = r * steep ** 4 * rise * compact * behind * (3.0 + np.cos(np.radians(ang))) / 4.0
        out.append(BaseSide(n, r, steep, rise, compact, behind, ang, float(score)))
    out.sort(key=lambda s: -s.score)
    return out


def _base_plane(mesh: trimesh.Trimesh, b: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """The plane of a smooth surface's flat side facing ``b``: the faces whose normals lie within
    FACET_ANGLE_DEG of ``b`` and within BASE_BAND_MM of the outermost such face, fitted (area-weighted least
    squares) -> (unit outward normal, the lowest height of their corners along it, whether the side is already
    exactly flat and outermost: the faces of the last fit in one plane within 1e-6 mm, nothing beyond it)."""
    cos = np.cos(np.radians(FACET_ANGLE_DEG))
    fn = np.asarray(mesh.face_normals)
    centres = np.asarray(mesh.triangles_center)
    area = np.asarray(mesh.area_faces)
    # a wavy base's hull side may lean BASE_SEED_ANGLE_DEG from it: first a coarse fit to the faces within that
    # angle, then the side's faces within FACET_ANGLE_DEG of that fit
    seed = b
    for angle in (BASE_SEED_ANGLE_DEG, FACET_ANGLE_DEG):
        cand = np.flatnonzero(fn @ seed > np.cos(np.radians(angle)))
        if len(cand) < 3:
            return b, float((mesh.vertices @ b).max()), False
        h = centres[cand] @ seed
        faces = cand[h > h.max() - BASE_BAND_MM]
        if angle == FACET_ANGLE_DEG:
            break
        w = area[faces]
        c = (centres[faces] * w[:, None]).sum(axis=0) / w.sum()
        fit = np.linalg.svd((centres[faces] - c) * np.sqrt(w)[:, None], full_matrices=False)[2][-1]
        fit = fit if fit @ b > 0 else -fit
        if fit @ b > np.cos(np.radians(BASE_SEED_ANGLE_DEG)):
            seed = fit
    side = faces
    b = n = seed
    for tol in (*BASE_FIT_TOLERANCES_MM, None):
        # fit; then refit to the faces that lie in the fitted plane (not the rounded rim), as long as they keep
        # BASE_FIT_MIN_AREA of the side
        w = area[faces]
        c = (centres[faces] * w[:, None]).sum(axis=0) / w.sum()
        fit = np.linalg.svd((centres[faces] - c) * np.sqrt(w)[:, None], full_matrices=False)[2][-1]
        fit = fit if fit @ b > 0 else -fit
        if fit @ b < cos:  # a fit far from the hull's side: keep the side's normal
            break
        n = fit
        if tol is None:
            break
        inner = faces[(fn[faces] @ n > np.cos(np.radians(BASE_FIT_ANGLE_DEG))) & (np.abs((centres[faces] - c) @ n) < tol)]
        if len(inner) < 3 or area[inner].sum() < BASE_FIT_MIN_AREA * area[side].sum():
            break
        faces = inner
    plane = mesh.vertices[np.unique(mesh.faces[faces])] @ n
    flat = bool(plane.max() - plane.min() < 1e-6 and (mesh.vertices @ n).max() < plane.max() + 1e-6)
    return n, float((mesh.vertices[np.unique(mesh.faces[side])] @ n).min()), flat


def _clear_of_plane(mesh: trimesh.Trimesh, b: np.ndarray, level_mm: float) -> trimesh.Trimesh:
    """``mesh`` with the vertices that lie within TRIM_CLEARANCE x the median edge length of the plane
    ``x . b = level_mm`` moved along ``b`` to that distance from it (on their side), so that the cut meets no
    edge near its end (which would leave needle triangles)."""
    eps = TRIM_CLEARANCE * float(np.median(mesh.edges_unique_length))
    h = mesh.vertices @ b - level_mm
    near = np.abs(h) < eps
    if not near.any():
        return mesh
    v = np.array(mesh.vertices)
    v[near] += (np.where(h[near] < 0, -eps, eps) - h[near])[:, None] * b
    return trimesh.Trimesh(v, mesh.faces, process=False)


def _flat_face(mesh: trimesh.Trimesh, normal: np.ndarray, level_mm: float | None = None):
    """The largest planar facet of ``mesh`` with outward normal within FACET_ANGLE_DEG of ``normal`` (and, if
    ``level_mm`` is given, lying at ``x . normal = level_mm`` within 0.01 mm): (face indices, area) or None."""
    best = None
    cos = np.cos(np.radians(FACET_ANGLE_DEG))
    groups = [np.asarray(f) for f in mesh.facets]
    single = np.setdiff1d(np.arange(len(mesh.faces)), np.concatenate(groups) if groups else [])
    groups += [np.array([i]) for i in single if mesh.face_normals[i] @ normal > cos]
    for faces in groups:
        fn = mesh.face_normals[faces[0]]
        if fn @ normal <= cos:
            continue
        if level_mm is not None and abs(float(mesh.triangles_center[faces[0]] @ normal) - level_mm) > 0.01:
            continue
        area = float(mesh.area_faces[faces].sum())
        if best is None or area > best[1]:
            best = (faces, area)
    return best


@dataclass(frozen=True)
class EntryChoice:
    center_mm: np.ndarray
    normal: np.ndarray
    radius_mm: float
    how: str
    implant: trimesh.Trimesh  # trimmed, if it was
    removed_mm3: float


_GIVE = "give the entry zone (--entry-center/--entry-normal/--entry-radius)"


def choose_entry(implant: trimesh.Trimesh, targets: Sequence[trimesh.Trimesh], *, stack_normal: np.ndarray | None,
                 stack_thickness_mm: float | None, center=None, normal=None, radius_mm: float | None = None,
                 smooth: bool = False) -> EntryChoice:
    """The entry zone (given, or the default: the implant's base, see the module docstring) and the implant,
    trimmed to a flat entry plane when its base is a staircase of contours oblique to it, or (``smooth``: a
    surface reconstructed from contours, :mod:`.surface`) always, just inside its flat side, which makes that
    side exactly flat."""
    given = center is not None
    smooth = bool(smooth and stack_normal is not None)
    if given:
        b = unit_vector(normal, "--entry-normal")
        how = "given"
    else:
        vol = np.array([t.volume for t in targets])
        tc = (np.array([t.center_mass for t in targets]) * vol[:, None]).sum(axis=0) / vol.sum()
        away = implant.center_mass - tc
        if np.linalg.norm(away) < 1e-6:
            raise CaseError(f"implant: its centroid coincides with the targets'; {_GIVE}")
        away = away / np.linalg.norm(away)
        step = None
        if stack_normal is not None and not smooth:
            step = float(stack_thickness_mm or 0.0)  # a slab stack: its base may be a staircase
        sides = base_sides(implant, targets, away, step_mm=step)
        if not sides or sides[0].score <= 0:
            raise CaseError(f"implant: no flat side of the implant with the targets behind it; {_GIVE}")
        best = sides[0]
        b = best.normal
        how = (f"default: the implant's base, the side of its hull whose section {SECTION_DEPTHS_MM[0]:g} mm behind "
               f"holds the largest disc ({best.disc_radius_mm:.1f} mm; {100 * best.steep:.0f} % of the one "
               f"{SECTION_DEPTHS_MM[1]:g} mm behind: a cut), with {100 * best.behind:.0f} % of the targets behind it, "
               f"{best.away_deg:.0f} deg from the direction away from the targets")
    staircase = stack_normal is not None and abs(float(stack_normal @ b)) < np.cos(np.radians(STAIRCASE_ANGLE_DEG))
    removed = 0.0
    level = None
    flat = False
    if smooth and not given:
        b, lowest, flat = _base_plane(implant, b)
    if (smooth and not flat) or staircase:
        heights = implant.vertices @ b
        if given:
            level = float(np.asarray(center, dtype=float) @ b)
        elif smooth:
            level = lowest - TRIM_EXTRA_MM
        else:
            step = float(stack_thickness_mm or 0.0) * abs(float(stack_normal @ b))
            level = float(heights.max()) - step - TRIM_EXTRA_MM
        if smooth:
            implant = _clear_of_plane(implant, b, level)
        m = to_manifold(implant)
        trimmed = m.trim_by_plane((-b).tolist(), -level)
        if trimmed.is_empty():
            raise CaseError("implant: trimming its staircase base to the entry plane leaves nothing")
        removed = float(m.volume() - trimmed.volume())
        implant = from_manifold(trimmed)
        tilt = np.degrees(np.arccos(min(1.0, abs(float(stack_normal @ b)))))
        if smooth:
            how += (f"; the surface reconstructed from the contours (planes {tilt:.1f} deg to the base) trimmed "
                    f"flat just inside its base, at {level:.3f} mm along the entry normal")
        else:
            how += (f"; the base was a staircase (contour planes {tilt:.1f} deg oblique to it), trimmed flat at "
                    f"{level:.3f} mm along the entry normal")
    if given:
        return EntryChoice(np.asarray(center, dtype=float), b, float(radius_mm), how, implant, removed)
    face = _flat_face(implant, b, level)
    if face is None:
        raise CaseError(f"implant: no flat face on its base; {_GIVE}")
    faces, _ = face
    fn = implant.face_normals[faces]
    n = (implant.area_faces[faces, None] * fn).sum(axis=0)
    n = n / np.linalg.norm(n)
    c, clear = _faces_disc(implant, faces, n, cap_mm=ENTRY_MAX_RADIUS_MM, margin_mm=ENTRY_MARGIN_MM)
    c, _, _ = trimesh.proximity.closest_point(implant, c[None])
    r = min(ENTRY_MAX_RADIUS_MM, clear - ENTRY_MARGIN_MM)
    if r <= 0:
        raise CaseError(f"implant: its flat base is too small for an entry disc (a disc of {clear:.2g} mm radius "
                        f"fits); {_GIVE}")
    return EntryChoice(c[0], n, float(r), how + f"; centre = the point nearest the flat face's centroid that holds the entry disc, "
                       f"radius {r:.2f} mm (the face holds {clear:.2f} mm there, less {ENTRY_MARGIN_MM:g} mm, at most "
                       f"{ENTRY_MAX_RADIUS_MM:g})", implant, removed)
