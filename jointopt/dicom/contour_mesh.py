"""CLOSED_PLANAR contours -> one closed, outward-oriented triangle mesh per ROI.

The planes may have any orientation: the normal is fitted to the contours (Newell's method) or given (a CT's
ImageOrientationPatient). Each plane's contours are read by the even-odd rule (holes, several contours per plane)
into a manifold3d ``CrossSection``; each plane stands for a slab that reaches halfway to the neighbouring planes
(the end planes, and the planes next to a gap in the stack, reach as far on their open side as on the other).
The contour-stack volume is sum(area x slab thickness). Two reconstructions:

- ``method="smooth"`` (the default): shape-based interpolation between the planes (:mod:`.surface`), a smooth
  surface whose normals follow the anatomy, its volume restored to the contour stack's (measured on the gyn1
  phantom: within 0.01 %; 0.1-0.6 % before the correction);
- ``method="slabs"``: the slabs themselves, extruded and united at once (``Manifold.batch_boolean``; neighbouring
  slabs overlap by ``overlap_mm``, 1e-4 mm, so that slabs which exactly touch merge into one body): a staircase
  that reproduces the contour-stack volume up to the overlaps (well below 0.01 %), with needle triangles."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import manifold3d
import numpy as np
import trimesh

from ..geometry.meshes import body_count, from_manifold, min_triangle_angle_deg
from ..geometry.vectors import perpendicular
from ..status import CaseError
from .surface import reconstruct

#: contours whose points spread further than this along the plane normal are not planar (mm)
PLANARITY_TOLERANCE_MM = 0.1
#: contours whose mean offsets differ by less than this lie on the same plane (mm)
SAME_PLANE_TOLERANCE_MM = 0.05
#: a gap between planes wider than this many times both neighbouring gaps is a gap in the structure: the slabs
#: on either side do not reach into it (they reach as far as their other neighbour)
GAP_FACTOR = 2.5
#: neighbouring slabs overlap by this (mm) so that exactly touching slabs merge
SLAB_OVERLAP_MM = 1e-4
#: the reconstructions: shape-based interpolation (smooth) and the slab stack
METHODS = ("smooth", "slabs")
#: a smooth surface further than this from the contour-stack volume before its volume is restored gets a note (%)
SMOOTH_NOTE_PERCENT = 3.0


@dataclass(frozen=True)
class StackMesh:
    """The mesh of one ROI and how it was built."""
    mesh: trimesh.Trimesh
    normal: np.ndarray  # unit plane normal used
    contours: int
    planes: int
    offsets_mm: tuple[float, ...]  # plane offsets along the normal (x . normal), ascending
    thickness_min_mm: float
    thickness_median_mm: float
    thickness_max_mm: float
    gaps: int  # gaps in the stack (see GAP_FACTOR)
    contour_stack_volume_mm3: float
    mesh_volume_mm3: float
    volume_error_percent: float
    bodies: int
    seconds: float
    notes: tuple[str, ...] = ()
    method: str = "slabs"
    volume_error_before_correction_percent: float | None = None  # smooth: before the volume correction
    grid_mm: float | None = None  # smooth: its grid spacing
    faces: int = 0
    min_angle_deg: float | None = None  # smallest triangle angle

    @property
    def slab_thickness_mm(self) -> np.ndarray:  # pragma: no cover - convenience
        return np.array([self.thickness_min_mm, self.thickness_median_mm, self.thickness_max_mm])


def newell_normal(points_mm: np.ndarray) -> np.ndarray:
    """Area vector of a closed polygon ``(k, 3)`` (Newell's method): its direction is the polygon's normal (by
    the right-hand rule of its point order), its length the polygon's area."""
    p = np.asarray(points_mm, dtype=float)
    return 0.5 * np.cross(p, np.roll(p, -1, axis=0)).sum(axis=0)


def fit_normal(contours: Sequence[np.ndarray]) -> np.ndarray:
    """Unit normal of a stack of parallel planar contours: their area vectors, signs aligned, summed; sign
    chosen so that the largest component is positive (axial contours give +z). ValueError if degenerate."""
    vecs = np.array([newell_normal(c - c.mean(axis=0)) for c in contours if len(c) >= 3])
    if not len(vecs):
        raise ValueError("no contour with three or more points")
    ref = vecs[np.argmax(np.linalg.norm(vecs, axis=1))]
    if np.linalg.norm(ref) < 1e-9:
        raise ValueError("every contour is degenerate (zero area)")
    signs = np.where(vecs @ ref < 0, -1.0, 1.0)
    n = (signs[:, None] * vecs).sum(axis=0)
    n /= np.linalg.norm(n)
    return n if n[np.argmax(np.abs(n))] > 0 else -n


def _thickness(offsets: np.ndarray, default_mm: float | None, label: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per plane, how far its slab reaches below and above it (mm), and per pair of neighbouring planes whether
    a gap lies between them."""
    k = len(offsets)
    if k == 1:
        if default_mm is None:
            raise CaseError(f"{label}: all contours lie on one plane; its slice thickness is unknown (give the CT "
                            "series, --ct)")
        return np.array([default_mm / 2]), np.array([default_mm / 2]), np.zeros(0, dtype=bool)
    g = np.diff(offsets)
    left = np.concatenate([[np.inf], g[:-1]])  # the gap before each gap
    right = np.concatenate([g[1:], [np.inf]])
    neighbour = np.maximum(np.where(np.isfinite(left), left, 0.0), np.where(np.isfinite(right), right, 0.0))
    gap = (neighbour > 0) & (g > GAP_FACTOR * neighbour)
    below = np.full(k, np.nan)
    above = np.full(k, np.nan)
    below[1:] = np.where(gap, np.nan, g / 2)
    above[:-1] = np.where(gap, np.nan, g / 2)
    # open sides (ends of the stack, sides facing a gap) reach as far as the other side
    below = np.where(np.isnan(below), above, below)
    above = np.where(np.isnan(above), below, above)
    if np.any(np.isnan(below)):  # a plane with gaps on both sides: the median of the regular gaps
        regular = g[~gap]
        fill = float(np.median(regular)) / 2 if len(regular) else (default_mm or float(np.median(g))) / 2
        below = np.where(np.isnan(below), fill, below)
        above = np.where(np.isnan(above), fill, above)
    return below, above, gap


def contours_to_mesh(contours: Sequence[np.ndarray], *, normal=None, name: str = "ROI",
                     default_thickness_mm: float | None = None, overlap_mm: float = SLAB_OVERLAP_MM,
                     method: str = "smooth", grid_mm: float | None = None) -> StackMesh:
    """One closed mesh from CLOSED_PLANAR contours ``(k_i, 3)`` (patient mm). ``normal``: the planes' normal
    (e.g. from the CT's ImageOrientationPatient); default: fitted to the contours. ``method``: ``"smooth"``
    (shape-based interpolation, :mod:`.surface`; its volume restored to the contour stack's) or ``"slabs"`` (the
    exact slab stack). ``grid_mm``: the smooth surface's grid (default: chosen per structure). CaseError (one
    line, naming ``name``) for contours that are not on parallel planes."""
    import time

    t0 = time.perf_counter()
    label = f"ROI {name!r}"
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    contours = [np.asarray(c, dtype=float).reshape(-1, 3) for c in contours]
    notes: list[str] = []
    small = [c for c in contours if len(c) < 3]
    contours = [c for c in contours if len(c) >= 3]
    if small:
        notes.append(f"{name}: {len(small)} contour(s) with fewer than 3 points ignored")
    if not contours:
        raise CaseError(f"{label}: no contour with 3 or more points")
    try:
        n = fit_normal(contours) if normal is None else np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    except ValueError as exc:
        raise CaseError(f"{label}: {exc}") from None
    u = perpendicular(n)
    u = u / np.linalg.norm(u)
    v = np.cross(n, u)
    frame = np.column_stack([u, v, n])  # local (x, y, z) -> patient; det +1
    heights = [c @ n for c in contours]
    spread = np.array([h.max() - h.min() for h in heights])
    worst = int(np.argmax(spread))
    if spread[worst] > PLANARITY_TOLERANCE_MM:
        raise CaseError(f"{label}: contour {worst + 1} is not in a plane with normal "
                        f"[{n[0]:.4f}, {n[1]:.4f}, {n[2]:.4f}] (its points spread {spread[worst]:.3g} mm along it; "
                        f"expected at most {PLANARITY_TOLERANCE_MM} mm): expected parallel planar contours")
    offset_of = np.array([h.mean() for h in heights])
    order = np.argsort(offset_of, kind="stable")
    planes: list[list[int]] = []
    plane_offsets: list[float] = []
    for i in order:
        if planes and offset_of[i] - plane_offsets[-1] <= SAME_PLANE_TOLERANCE_MM:
            planes[-1].append(int(i))
        else:
            planes.append([int(i)])
            plane_offsets.append(float(offset_of[i]))
    polys = [[np.ascontiguousarray((contours[i] @ frame)[:, :2]) for i in members] for members in planes]
    sections = [manifold3d.CrossSection.even_odd(p) for p in polys]
    areas = np.array([0.0 if cs.is_empty() else cs.area() for cs in sections])
    keep = areas > 0
    empty = int(np.sum(~keep))
    if empty:
        notes.append(f"{name}: {empty} plane(s) whose contours enclose no area (even-odd) ignored")
    if not keep.any():
        raise CaseError(f"{label}: its contours enclose no area")
    offsets = np.array([offset_of[p].mean() for p in planes])[keep]
    polys = [p for p, k in zip(polys, keep) if k]
    sections = [cs for cs, k in zip(sections, keep) if k]
    areas = areas[keep]
    below, above, gap = _thickness(offsets, default_thickness_mm, label)
    gaps = int(gap.sum())
    if gaps:
        notes.append(f"{name}: {gaps} gap(s) in the contour stack (a plane spacing over {GAP_FACTOR:g} x its "
                     "neighbours'): the surface does not reach into them")
    thickness = below + above
    stack = float(np.sum(areas * thickness))
    to_patient = np.eye(4)
    to_patient[:3, :3] = frame
    before, grid = None, None
    if method == "slabs":
        slabs = []
        for k, cs in enumerate(sections):
            slab = cs.extrude(below[k] + above[k] + 2 * overlap_mm)
            slabs.append(slab.translate([0.0, 0.0, offsets[k] - below[k] - overlap_mm]))
        union = manifold3d.Manifold.batch_boolean(slabs, manifold3d.OpType.Add)
        union = union.transform(np.column_stack([frame, np.zeros(3)]))
        bodies = len(union.decompose())
        mesh = from_manifold(union)
    else:
        surf = reconstruct(polys, offsets, below, above, gap, target_volume_mm3=stack, grid_mm=grid_mm)
        mesh = surf.mesh.apply_transform(to_patient)
        bodies = body_count(mesh)
        before, grid = 100.0 * (surf.volume_before_correction_mm3 - stack) / stack, surf.grid_mm
        if abs(before) > SMOOTH_NOTE_PERCENT:
            notes.append(f"{name}: the smooth surface held {before:+.1f} % of the contour stack's volume before its "
                         "volume was restored (contours that move about as far as their width from plane to "
                         "plane); its shape between the planes is approximate")
    vol = float(mesh.volume)
    if not (mesh.is_watertight and mesh.is_winding_consistent and vol > 0):
        raise CaseError(f"{label}: the mesh built from its contours is not closed and outward oriented")
    return StackMesh(mesh=mesh, normal=n, contours=len(contours), planes=len(planes),
                     offsets_mm=tuple(float(o) for o in offsets), thickness_min_mm=float(thickness.min()),
                     thickness_median_mm=float(np.median(thickness)), thickness_max_mm=float(thickness.max()),
                     gaps=gaps, contour_stack_volume_mm3=stack, mesh_volume_mm3=vol,
                     volume_error_percent=100.0 * (vol - stack) / stack, bodies=bodies,
                     seconds=time.perf_counter() - t0, notes=tuple(notes), method=method,
                     volume_error_before_correction_percent=before, grid_mm=grid, faces=len(mesh.faces),
                     min_angle_deg=min_triangle_angle_deg(mesh.vertices, mesh.faces))
