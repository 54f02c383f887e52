"""The planning environment of one case: the walls, the clearance field and the margins every planner uses."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import CLEARANCE_BAND_EXTRA_MM
from .validity import ChannelObstacles, ClearanceField, ValidityChecker, WallModel, build_clearance_field, build_wall_model


@dataclass(frozen=True, slots=True)
class Environment:
    """Everything the planners need about the free space of one case."""

    walls: WallModel
    field: ClearanceField
    margin_mm: float  # added to the channel clearance by every planner (grid error + extra margin)
    clearance_mm: float
    separation_mm: float

    def checker(self, obstacles: ChannelObstacles, check_spacing_mm: float) -> ValidityChecker:
        return ValidityChecker(self.field, clearance_mm=self.clearance_mm, separation_mm=self.separation_mm,
                               margin_mm=self.margin_mm, obstacles=obstacles, check_spacing_mm=check_spacing_mm)


def build_environment(case, rng: np.random.Generator) -> Environment:
    ch = case.channel
    walls = build_wall_model(case.implant, case.voids, case.entry, ch.clearance_mm)
    band = ch.clearance_mm + CLEARANCE_BAND_EXTRA_MM
    field = build_clearance_field(walls, spacing_mm=case.planner.sdf_spacing_mm, band_mm=band, rng=rng)
    margin = field.error_mm + case.planner.extra_margin_mm
    return Environment(walls, field, float(margin), ch.clearance_mm, ch.separation_mm)

