"""Documented tolerances and defaults, in one place (lengths in mm, angles in degrees where named ``_deg``)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Tolerances:
    #: entry point may lie this far off the base plane / outside the entry disk radius (mm)
    entry_plane_mm: float = 1e-3
    #: an entry centre may be at most this far from the implant surface (case validation, mm)
    entry_center_surface_mm: float = 0.5
    #: |normal| must be within this of 1
    unit_normal: float = 1e-3
    #: verification may accept a clearance or separation this much below the rule (mm); covers float round-off
    verify_distance_mm: float = 1e-3
    #: relative tolerance on the bend radius in verification (turning-angle estimate is exact on arcs)
    verify_bend_radius_rel: float = 1e-6
    #: entry angle tolerance in verification (deg)
    verify_entry_angle_deg: float = 1e-3
    #: largest allowed spacing of a plan's axis points (mm)
    axis_spacing_mm: float = 0.5
    #: dwell positions must lie this close to the channel axis (mm)
    dwell_on_axis_mm: float = 1e-3
    #: volume (mm^3) of intersection above which a target counts as overlapping the implant
    overlap_volume_mm3: float = 1e-2


TOL = Tolerances()

#: exemption radius around the entry disk, in units of the required wall clearance: the base surface within
#: ``entry.radius_mm + clearance`` of the entry centre is where lumens pierce the base and is not a wall.
ENTRY_EXEMPT_EXTRA_CLEARANCES = 1.0

#: distance from the closed channel tip (axis end) to the first (distal-most) dwell position (mm): the source
#: capsule's distal half; typical Ir-192 HDR capsules are 3.5-5 mm long with the active core centred 2-2.5 mm
#: from the tip.
TIP_TO_FIRST_DWELL_MM = 2.5

#: the lumen is extended this far outside the base along the entry tangent so the boolean opens it cleanly (mm)
LUMEN_BASE_OVERSHOOT_MM = 2.0

#: mesh cleaning on load (jointopt.case): vertices closer than this fraction of the mesh's bounding-box diagonal
#: are welded into one (1e-6 mm on a 100 mm implant; float32 STL coordinates are ~1e-6 relative apart)
MESH_WELD_TOLERANCE_REL = 1e-8
#: a triangle whose smallest angle is below this is a sliver (needle or cap) and is repaired on load (deg)
MESH_SLIVER_ANGLE_DEG = 1.0
#: cleaning moves the surface at most this far by an edge flip (mm; far below CT and printer resolution)
MESH_CLEAN_TOLERANCE_MM = 1e-3
#: a needle triangle's short edge is collapsed when at most this long (mm; below a printer's ~0.1 mm and a CT's
#: ~1 mm; 1e-3 left needles of 0.009 deg in a dented-edge test, which broke candidate generation: no dwell)
MESH_COLLAPSE_MAX_EDGE_MM = 0.02
#: a cleaned mesh must keep its volume within this relative tolerance, or the uncleaned mesh is kept
MESH_CLEAN_VOLUME_REL = 1e-3

#: default limits for a structure overlapping the implant (contours block of the case file): deeper or larger
#: overlaps are refused, thinner ones are clipped to the implant's outside
MAX_OVERLAP_DEPTH_MM = 1.5
MAX_OVERLAP_PERCENT = 5.0
#: pieces a clip leaves that are smaller than this are dropped (mm^3; zero-volume slivers of the boolean)
CLIP_MIN_PIECE_MM3 = 1e-2

#: the clearance grid stores exact distances within clearance + this band (mm); beyond it only the sign
CLEARANCE_BAND_EXTRA_MM = 4.0
