"""Pure geometry on (n, 3) float arrays in mm, case frame: vectors and frames, circular arcs (the seed's
steering), polylines and their exact distances, and meshes (manifold3d booleans, lumens, cleaning)."""
from .arcs import arc_end, arc_states, bend_radius_ok, reachability_distance, sample_arc, steer, turning_radii
from .polylines import (densify_polyline, dwell_positions_on_segment, points_to_polyline_distance, polyline_length, polyline_polyline_distance,
                        segment_segment_distance)
from .vectors import any_perpendicular, frozen, normalize, perpendicular, rotation_between

__all__ = ["any_perpendicular", "arc_end", "arc_states", "bend_radius_ok", "densify_polyline", "dwell_positions_on_segment", "frozen", "normalize", "perpendicular",
           "points_to_polyline_distance", "polyline_length", "polyline_polyline_distance", "reachability_distance",
           "rotation_between", "sample_arc", "segment_segment_distance", "steer", "turning_radii"]
