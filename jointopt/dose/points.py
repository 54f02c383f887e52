"""Dose points of a case: regular grids inside every structure (each point standing for its voxel's volume), the
COIN tissue sample, and the one subsampler of point sets.

Targets use ``dose.target_grid_mm`` (1 mm default), OARs ``dose.oar_grid_mm`` (2 mm); the tissue sample
(outside the implant and the targets, ``dose.body_grid_mm``) gives the volume receiving the prescription for COIN.
Points in mm, case frame; voxel volumes in cm^3.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import igl
import numpy as np

from ..geometry.meshes import grid_points_in_mesh
from ..geometry import frozen


@dataclass(frozen=True, slots=True)
class DosePoints:
    """Per structure (targets first, then OARs, in case order): ``points_mm`` (m_k, 3) and the volume each point
    stands for, ``voxel_cm3``; plus the COIN tissue sample ``body_points_mm`` (b, 3)."""

    names: tuple[str, ...]
    kinds: tuple[str, ...]  # "target" or "oar"
    points_mm: tuple[np.ndarray, ...]
    voxel_cm3: tuple[float, ...]
    body_points_mm: np.ndarray
    body_voxel_cm3: float


def dose_points(case) -> DosePoints:
    """Grids inside every structure, and the COIN tissue sample."""
    spec = case.spec.dose
    names, kinds, pts, vox = [], [], [], []
    for t in case.targets:
        names.append(t.name)
        kinds.append("target")
        pts.append(frozen(grid_points_in_mesh(t.mesh.to_trimesh(), spec.target_grid_mm)))
        vox.append(spec.target_grid_mm**3 / 1000.0)
    for o in case.oars:
        names.append(o.name)
        kinds.append("oar")
        pts.append(frozen(grid_points_in_mesh(o.mesh.to_trimesh(), spec.oar_grid_mm)))
        vox.append(spec.oar_grid_mm**3 / 1000.0)
    # tissue sample: the box of targets + implant (+ margin), outside the implant and outside the targets
    boxes = [case.implant.vertices_mm] + [t.mesh.vertices_mm for t in case.targets]
    lo = np.min([b.min(axis=0) for b in boxes], axis=0) - spec.body_margin_mm
    hi = np.max([b.max(axis=0) for b in boxes], axis=0) + spec.body_margin_mm
    h = spec.body_grid_mm
    axes = [np.arange(lo[i], hi[i] + 1e-9, h) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    keep = ~_inside(case.implant, grid)
    for t in case.targets:
        keep &= ~_inside(t.mesh, grid)
    return DosePoints(tuple(names), tuple(kinds), tuple(pts), tuple(vox), frozen(grid[keep]), h**3 / 1000.0)


def subsample(dp: DosePoints, max_points: int, rng: np.random.Generator) -> tuple[DosePoints, tuple[np.ndarray, ...]]:
    """At most ``max_points`` points of every structure, drawn without replacement from ``rng`` (one draw per
    non-empty structure, in order; kept in grid order); each kept point stands for more volume, so every structure
    keeps its volume. The tissue sample is unchanged. Returns the subsample and, per structure, the indices kept
    (to take the same rows of dose-rate matrices). Keeps the selection and MILP models small."""
    pts, vox, kept = [], [], []
    for p, v in zip(dp.points_mm, dp.voxel_cm3):
        idx = np.sort(rng.choice(len(p), size=min(max_points, len(p)), replace=False)) if len(p) else np.zeros(0, int)
        kept.append(idx)
        pts.append(p[idx])
        vox.append(v * len(p) / max(1, len(idx)))
    return replace(dp, points_mm=tuple(pts), voxel_cm3=tuple(vox)), tuple(kept)


def _inside(mesh, points) -> np.ndarray:
    w = igl.fast_winding_number(np.asarray(mesh.vertices_mm, dtype=np.float64),
                                np.asarray(mesh.faces, dtype=np.int64), np.ascontiguousarray(points))
    return np.asarray(w) > 0.5
