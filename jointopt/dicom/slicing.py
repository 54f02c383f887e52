"""Closed triangle mesh -> planar contours (what an RT Structure Set stores as CLOSED_PLANAR contours).

Planes are ``{x : (x - origin) . normal = offset}``. By default they are ``spacing_mm`` apart through the mesh's
extent along ``normal``, the first half a spacing inside it, so slabs of thickness ``spacing_mm`` centred on the
planes reproduce the volume. Each plane gives closed polygons in patient coordinates; holes come out as separate
polygons (the even-odd rule reconstructs them), several bodies as several polygons."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import trimesh

#: polygons with a smaller area (mm^2) are degenerate slivers and dropped
MIN_POLYGON_AREA_MM2 = 1e-6


@dataclass(frozen=True)
class SlicePlane:
    """The contours of one plane: ``offset_mm`` along the normal from the origin; each polygon ``(k, 3)`` in
    patient coordinates, closed implicitly (last point != first)."""
    offset_mm: float
    polygons_mm: tuple[np.ndarray, ...]


def unit(v, what: str = "normal") -> np.ndarray:
    v = np.asarray(v, dtype=float).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"{what} must be a non-zero 3-vector, got {v.tolist()}")
    return v / n


def default_offsets_mm(mesh: trimesh.Trimesh, normal, spacing_mm: float, origin_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Planes every ``spacing_mm`` through the mesh's extent along ``normal``, the first half a spacing inside."""
    if not spacing_mm > 0:
        raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
    n = unit(normal)
    d = (np.asarray(mesh.vertices, dtype=float) - np.asarray(origin_mm, dtype=float)) @ n
    lo, hi = float(d.min()), float(d.max())
    count = max(1, int(np.floor((hi - lo) / spacing_mm + 1e-9)))
    if lo + (count + 0.5) * spacing_mm < hi:  # pragma: no cover - floor covers it; kept for rounding safety
        count += 1
    return lo + (np.arange(count) + 0.5) * spacing_mm


def polygon_area_2d(points: np.ndarray) -> float:
    """Signed shoelace area of a closed 2D polygon ``(k, 2)`` (implicitly closed)."""
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def slice_mesh(mesh: trimesh.Trimesh, *, normal=(0.0, 0.0, 1.0), spacing_mm: float = 2.0,
               offsets_mm: Sequence[float] | None = None, origin_mm=(0.0, 0.0, 0.0)) -> tuple[SlicePlane, ...]:
    """Cut ``mesh`` by parallel planes; planes that cut nothing are omitted. ``offsets_mm`` (any order, uneven
    allowed) overrides ``spacing_mm``."""
    n = unit(normal)
    origin = np.asarray(origin_mm, dtype=float).reshape(3)
    if offsets_mm is None:
        offsets = default_offsets_mm(mesh, n, spacing_mm, origin)
    else:
        offsets = np.sort(np.asarray(list(offsets_mm), dtype=float).reshape(-1))
    if offsets.size == 0:
        return ()
    sections = mesh.section_multiplane(plane_origin=origin, plane_normal=n, heights=offsets)
    planes: list[SlicePlane] = []
    for offset, section in zip(offsets, sections):
        if section is None:
            continue
        to_3d = np.asarray(section.metadata["to_3D"], dtype=float)
        polygons: list[np.ndarray] = []
        for loop in section.discrete:
            loop = np.asarray(loop, dtype=float)
            if len(loop) < 4 or not np.allclose(loop[0], loop[-1], atol=1e-6):
                continue  # an open chain: the mesh is not closed there
            loop = loop[:-1]
            keep = np.ones(len(loop), dtype=bool)  # drop repeated consecutive points
            keep[1:] = np.linalg.norm(np.diff(loop, axis=0), axis=1) > 1e-9
            loop = loop[keep]
            if len(loop) < 3 or abs(polygon_area_2d(loop)) < MIN_POLYGON_AREA_MM2:
                continue
            pts = loop @ to_3d[:3, :2].T + to_3d[:3, 3]
            # put the points exactly on the plane (section numerics leave ~1e-12 mm off it)
            pts -= np.outer((pts - origin) @ n - offset, n)
            polygons.append(pts)
        if polygons:
            planes.append(SlicePlane(offset_mm=float(offset), polygons_mm=tuple(polygons)))
    return tuple(planes)
