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
    #: the joint refinement counts a channel as longer than its seed only beyond this (mm): the program bounds
    #: each channel's arc length by its seed's, so a larger difference is the solver's tolerance on that bound
    #: plus the axis polylines' chord sampling (3.5e-6 mm measured on the parametrial phantom)
    refine_length_mm: float = 1e-4


TOL = Tolerances()

#: the implant's base around the entry disk: faces whose outward normals lie within BASE_NORMAL_DEG of the entry
#: normal and whose corners lie within BASE_PLANE_TOLERANCE_MM of the entry plane (the tolerance a case's entry
#: centre may lie off the surface: a mesh from a segmentation is flat only to a few hundredths or tenths of a
#: millimetre there, its faces tilted by degrees)
BASE_NORMAL_DEG = 45.0
BASE_PLANE_TOLERANCE_MM = 0.5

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
#: overlaps are refused, thinner ones are clipped to the implant's outside. The depth tells a wall-sharing shell
#: (a segmentation draws a tumour on the vaginal wall over the mould's boundary, by up to about a voxel) from a
#: structure inside the implant; the share only refuses a structure mostly inside it (a mislabelled ROI): a thin
#: lesion sharing the wall loses a large share of its volume to a thin shell (measured on the anatomy corpus,
#: meshes by marching cubes: up to 5.2 % at 0.48 mm deep; a 1 cm^3 lens 3 mm thick clipped by 0.5 mm: ~17 %),
#: which the earlier 5 % refused
MAX_OVERLAP_DEPTH_MM = 1.5
MAX_OVERLAP_PERCENT = 25.0
#: pieces a clip leaves that are smaller than this are dropped (mm^3; zero-volume slivers of the boolean)
CLIP_MIN_PIECE_MM3 = 1e-2

#: the clearance grid stores exact distances within clearance + this band (mm); beyond it only the sign
CLEARANCE_BAND_EXTRA_MM = 4.0

# ------------------------------------------------------------------ random streams
#: every random choice derives from ``numpy.random.default_rng([planner.seed, STREAM, ...])``; the stream ids
#: keep the stages' draws independent (same case + seed = same plan). Segment-indexed streams carry the stream
#: id first, so segment ids never collide with the stage streams.
RNG_ENVIRONMENT = 1  # clearance-field error sampling
RNG_CANDIDATES = 2  # candidate segments (triangle sampling)
RNG_SUPERSET = 3  # optimized: candidate superset
RNG_SELECTION_POINTS = 4  # optimized: the selection's subsample of the dose points
RNG_LAYOUT = 5  # the seed's layout: [seed, RNG_LAYOUT, segment id]
RNG_PRECHECK = 7  # optimized: reachability pre-check, [seed, RNG_PRECHECK, segment id]
RNG_ADDED = 11  # optimized: channels added by column generation, [seed, RNG_ADDED, segment id]

#: channel axes already placed are sampled at this spacing for the obstacle KD-tree (mm)
OBSTACLE_SPACING_MM = 0.25

# ------------------------------------------------------------------ arc-RRT defaults (case planner block)
#: the defaults of the case's ``planner`` block and of :class:`jointopt.channels.rrt.RRTOptions` (one place)
RRT_STEP_MM = 6.0
RRT_MAX_ITERATIONS = 4000
RRT_TIME_LIMIT_S = 15.0  # a safety net: the iteration limit is the (deterministic) budget
RRT_ENTRY_SAMPLE_PROBABILITY = 0.15
RRT_ENTRY_CONNECT_ATTEMPTS = 4
RRT_CHECK_SPACING_MM = 0.25
#: the optimized method's reachability pre-check stops each try after this long (s): a quick verdict only
PRECHECK_TIME_LIMIT_S = 0.15

# ------------------------------------------------------------------ channel refinement defaults (case refine block)
#: the defaults of the case's ``refine`` block and of :class:`jointopt.channels.refine.RefineOptions` (one place)
REFINE_TIME_LIMIT_S = 60.0  # IPOPT wall time per program (one channel in sequential mode, or the joint program)
REFINE_MAX_ITER = 300  # IPOPT iterations per solve (per trust-region round)
REFINE_MAX_ROUNDS = 8  # trust-region rounds per program
REFINE_PIECE_LENGTH_MM = 3.0  # target length of one arc piece in the initial guess
REFINE_MIN_PIECE_LENGTH_MM = 0.5  # bounds on the piece lengths while optimising
REFINE_MAX_PIECE_LENGTH_MM = 5.0
REFINE_TOL = 1e-6  # IPOPT's tol
REFINE_CONSTR_VIOL_TOL = 1e-7  # IPOPT's constr_viol_tol
REFINE_EXTRA_CLEARANCE_MM = 0.0  # clearance demanded on top of the rule's clearance + the interpolant's margin
REFINE_BEND_WEIGHT_MM2 = 10.0  # weight of the bending energy sum |u|^2 h
REFINE_CLEARANCE_WEIGHT = 0.05  # weight of the (capped) clearance reward per mm of channel
REFINE_JOINT_MAX_PAIRS = 4000  # the joint program is skipped above this many separation pairs
REFINE_JOINT_SEED = "sequential"  # the joint program starts from the sequential result ("sequential") or the RRT's

#: the clearance grid's measured interpolation error (a sample maximum) is multiplied by this before it becomes
#: the planner's margin: a sample maximum underestimates the true maximum
GRID_ERROR_SAFETY_FACTOR = 1.25
#: the clearance grid is refined (jointopt.channels.environment) while its error is above this many requested
#: spacings (0.375 mm at the default 0.75 mm), within GRID_MAX_NODES nodes (about 64 MB of float64 values; the
#: build's temporaries take about 8 times that) and GRID_REFINE_MAX_ROUNDS refinements
GRID_ERROR_ALLOWANCE_SPACINGS = 0.5
GRID_MAX_NODES = 8_000_000
GRID_REFINE_MAX_ROUNDS = 3

# ------------------------------------------------------------------ dose optimization defaults
# The user-facing defaults are case.DoseSpec / case.SelectionSpec; these are the numbers they hold, defined once
# so the optimizer functions (jointopt.dose.optimize) default to the same values.

#: IPSA-style penalty LP (``dose.optimizer: lp``): weight of target underdose, of target dose above
#: ``PENALTY_MAX_TARGET_FACTOR`` x prescription, of OAR dose above its limit (per Gy, volume-weighted), and of the
#: dwell-time modulation restriction (per s of |t_i - t_j| between neighbours)
PENALTY_W_TARGET_UNDER = 5.0
PENALTY_W_TARGET_OVER = 0.5
PENALTY_W_OAR_OVER = 5.0
PENALTY_W_MODULATION = 0.05
PENALTY_MAX_TARGET_FACTOR = 1.5

#: rounds of the LP sequence (``dose.lp_rounds``)
LP_SEQUENCE_ROUNDS = 8

#: the dose-volume model (LP sequence and MILP): dose factor of the V150 cap; relative safety margin on every
#: threshold (covered needs p (1 + margin), an OAR point below its limit L (1 - margin)); penalty per
#: ``max_dwell_time_s`` of total dwell time (a tie-break towards shorter plans)
V150_FACTOR = 1.5
DOSE_VOLUME_THRESHOLD_MARGIN = 1e-6
DOSE_VOLUME_EPSILON_TIME = 1e-5
#: how the dose-volume objective weighs the targets: "mean" (each target's V100 counts equally, so a small target
#: is not traded for a large one) or "volume" (pooled V100). One value for the LP sequence and the MILP, so the
#: MILP's start (the LP sequence) optimizes the same objective.
DOSE_VOLUME_TARGET_WEIGHTING = "mean"

#: time limit of one dose optimization (``dose.time_limit_s``, s) and the relative MIP gap of the dose-volume MILP
#: in the dose stage (``dose.dose_volume_method: milp``)
DOSE_TIME_LIMIT_S = 60.0
DOSE_MIP_REL_GAP = 5e-4
#: the selection MILP (``selection.strategy: milp``): time limit per solve (s) and relative MIP gap
SELECTION_TIME_LIMIT_S = 30.0
SELECTION_MIP_REL_GAP = 1e-3
#: random stream of the dose stage's subsample of the dose points for the dose-volume MILP
#: (``dose.max_optimization_points``): ``[seed, RNG_DOSE_MILP_POINTS]``
RNG_DOSE_MILP_POINTS = 13

# ------------------------------------------------------------------ guides (tandem, needles)
#: the lead (the straight stretch before a guide's exit, exempt from the wall clearance) is searched in steps
#: of this, up to the maximum (mm)
GUIDE_LEAD_STEP_MM = 0.25
GUIDE_LEAD_MAX_MM = 15.0
#: the arc-RRT plans a guide to a straight proxy segment this long behind the lead (mm)
GUIDE_PROXY_MM = 1.0
#: a guide's lumen is extended this far beyond its exit so the boolean opens it cleanly (mm)
GUIDE_EXIT_OVERSHOOT_MM = 2.0
RNG_GUIDES = 17  # guides planned by the arc-RRT: [seed, RNG_GUIDES, channel id]
RNG_ROBUSTNESS = 19  # robustness displacements: [seed, RNG_ROBUSTNESS, sample]
RNG_ROBUST_SCENARIOS = 23  # the robust optimizer's scenarios (``robust:``): [robust.seed, RNG_ROBUST_SCENARIOS, scenario]
RNG_ROBUST_TIPS = 29  # needle-tip errors: [robust.seed, RNG_ROBUST_TIPS, scenario, needle key]
#: needles: tissue rules checked at points this far apart (mm). Candidates (issue 28, clinical scale): exit points
#: on a surface grid of this spacing (mm); per exit, the outward normal and rings of directions at these
#: fractions of ``max_exit_angle_deg`` (fraction, count); each ray followed every NEEDLE_RAY_STEP_MM; target
#: points on a grid of NEEDLE_TARGET_GRID_MM (the nearest aim); at most NEEDLE_MAX_CANDIDATES kept, spread
NEEDLE_CHECK_SPACING_MM = 0.1
NEEDLE_EXIT_SPACING_MM = 2.5
NEEDLE_CONE_RINGS = ((1 / 3, 6), (2 / 3, 10), (1.0, 14))
NEEDLE_RAY_STEP_MM = 1.0
NEEDLE_TARGET_GRID_MM = 2.0
NEEDLE_MAX_CANDIDATES = 1500
#: column generation: rounds whose every trial worth adding was a needle that was cut (its guide not found) that are
#: followed by another round rather than ending the search (with ~1400 needles the best few may all be unreachable)
CG_CUT_ROUNDS = 3
#: the final needle program (jointopt.select.needle_milp): pool size beyond column generation's needles, time limit
NEEDLE_MILP_POOL = 24
NEEDLE_MILP_NODE_LIMIT = 20  # branch-and-bound nodes: deterministic, unlike a time limit
NEEDLE_MILP_TIME_LIMIT_S = 60.0  # a safety only
#: tandem pose candidates (tandem.max_tilt_deg > 0): tilts in steps of this (deg), this many azimuths per step
TANDEM_TILT_STEP_DEG = 5.0
TANDEM_TILT_AZIMUTHS = 8
#: column generation: a selection objective (mean V100 on the subsample) at or above this is saturated: the
#: subsample is doubled (up to the full grid) until it is not, so candidates can be priced
SELECTION_SATURATED = 0.999
