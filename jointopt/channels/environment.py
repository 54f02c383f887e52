"""The planning environment of one case: the walls, the clearance field and the margins every planner uses.

The clearance grid refines itself: built at ``planner.sdf_spacing_mm``, its interpolation error is measured where
it can change a decision (:func:`.validity.build_clearance_field`); while that error is above
``GRID_ERROR_ALLOWANCE_SPACINGS`` x the requested spacing, the grid is built again finer (the spacing scaled by
the ratio, the error of a trilinear lookup being about proportional to it), within ``GRID_MAX_NODES`` nodes. A
mesh that is still not within the allowance at the finest grid the budget allows is diagnosed
(:func:`diagnose_mesh`): only an ambiguous one (open, inconsistently wound, self-intersecting) fails the plan;
a valid one is planned with the larger margin, and the plan's notes say so."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import (CLEARANCE_BAND_EXTRA_MM, GRID_ERROR_ALLOWANCE_SPACINGS, GRID_MAX_NODES,
                         GRID_REFINE_MAX_ROUNDS)
from .validity import (ChannelObstacles, ClearanceField, ValidityChecker, WallModel, build_clearance_field,
                       build_wall_model, grid_nodes)


@dataclass(frozen=True, slots=True)
class GridRefinement:
    """How the clearance grid was built: the spacings tried and the error each measured (mm), the allowance, and
    whether the last one is within it."""

    spacings_mm: tuple[float, ...]
    errors_mm: tuple[float, ...]
    allowance_mm: float
    within: bool
    budget_nodes: int
    problems: tuple[str, ...] = ()  # when not within: what makes the implant mesh ambiguous (empty: nothing)

    @property
    def refined(self) -> bool:
        return len(self.spacings_mm) > 1


@dataclass(frozen=True, slots=True)
class Environment:
    """Everything the planners need about the free space of one case."""

    walls: WallModel
    field: ClearanceField
    margin_mm: float  # added to the channel clearance by every planner (grid error + extra margin)
    clearance_mm: float
    separation_mm: float
    grid: GridRefinement | None = None

    def checker(self, obstacles: ChannelObstacles, check_spacing_mm: float) -> ValidityChecker:
        return ValidityChecker(self.field, clearance_mm=self.clearance_mm, separation_mm=self.separation_mm,
                               margin_mm=self.margin_mm, obstacles=obstacles, check_spacing_mm=check_spacing_mm)


def refine_spacing(spacing_mm: float, error_mm: float, allowance_mm: float) -> float:
    """The next, finer spacing: scaled by the ratio of the allowance to the error (with 10 % to spare), at least
    a fifth and at most 0.8 of the spacing."""
    return float(spacing_mm * np.clip(0.9 * allowance_mm / error_mm, 0.2, 0.8))


def build_environment(case, rng: np.random.Generator) -> Environment:
    ch = case.channel
    walls = build_wall_model(case.implant, case.voids, case.entry, ch.clearance_mm)
    band = ch.clearance_mm + CLEARANCE_BAND_EXTRA_MM
    spacing = float(case.planner.sdf_spacing_mm)
    allowance = GRID_ERROR_ALLOWANCE_SPACINGS * spacing
    spacings, errors = [], []
    while True:
        field = build_clearance_field(walls, spacing_mm=spacing, band_mm=band, rng=rng, decision_mm=ch.clearance_mm)
        spacings.append(spacing)
        errors.append(float(field.error_mm))
        if field.error_mm <= allowance or len(spacings) > GRID_REFINE_MAX_ROUNDS:
            break
        finer = refine_spacing(spacing, field.error_mm, allowance)
        if grid_nodes(walls, finer) > GRID_MAX_NODES:
            # the finest spacing the budget allows, if it is still a real step
            lo, hi = finer, spacing
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if grid_nodes(walls, mid) <= GRID_MAX_NODES else (mid, hi)
            finer = hi
            if finer > 0.95 * spacing:
                break
        spacing = finer
    within = bool(errors[-1] <= allowance)
    grid = GridRefinement(tuple(spacings), tuple(errors), float(allowance), within, int(GRID_MAX_NODES),
                          () if within else diagnose_mesh(case.implant))
    margin = field.error_mm + case.planner.extra_margin_mm
    return Environment(walls, field, float(margin), ch.clearance_mm, ch.separation_mm, grid)


def diagnose_mesh(mesh) -> tuple[str, ...]:
    """What makes a closed mesh's inside ambiguous, one phrase each (empty: nothing found): open, inconsistently
    wound, or crossing itself (triangle pairs that intersect, :func:`jointopt.geometry.meshes.self_intersections`)."""
    import trimesh

    from ..geometry.meshes import self_intersections

    tm = trimesh.Trimesh(np.asarray(mesh.vertices_mm), np.asarray(mesh.faces), process=False)
    out = []
    if not tm.is_watertight:
        out.append("it is not closed (not watertight)")
    if not tm.is_winding_consistent:
        out.append("its faces are not consistently wound")
    crossing = self_intersections(tm.vertices, tm.faces)
    if len(crossing):
        p = tm.triangles_center[crossing[0, 0]]
        out.append(f"it intersects itself (at least {len(crossing)} crossing triangle pair(s), one at "
                   f"{np.round(p, 2).tolist()} mm)")
    return tuple(out)
