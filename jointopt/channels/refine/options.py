"""Options of the channel refinement: :class:`RefineOptions` (frozen; built from the case's ``refine`` block by
:meth:`RefineOptions.from_spec`) and the refinement's named tolerances (lengths in mm)."""
from __future__ import annotations

from dataclasses import dataclass, fields

from ...constants import (REFINE_BEND_WEIGHT_MM2, REFINE_CLEARANCE_WEIGHT, REFINE_CONSTR_VIOL_TOL,
                          REFINE_EXTRA_CLEARANCE_MM, REFINE_JOINT_MAX_PAIRS, REFINE_JOINT_SEED, REFINE_MAX_ITER,
                          REFINE_MAX_PIECE_LENGTH_MM, REFINE_MAX_ROUNDS, REFINE_MIN_PIECE_LENGTH_MM,
                          REFINE_PIECE_LENGTH_MM, REFINE_TIME_LIMIT_S, REFINE_TOL, TOL)

# ------------------------------------------------------------------ named tolerances (they change behaviour)
#: a solution is used only when IPOPT's largest constraint violation at it (in the constraints' own units:
#: mm for positions, mm^2 for the squared-distance constraints, 1 for the unit-tangent terms) is at most this
ACCEPT_CONSTRAINT_VIOLATION = 1e-5
#: ... and when the exact arcs rebuilt from it meet the next node (or the dwell segment) within this (mm)
ACCEPT_CONTINUITY_DEFECT_MM = 1e-5
#: a rebuilt piece whose curvature (1/mm) is at most this is a straight piece (its normal then any perpendicular)
STRAIGHT_CURVATURE_PER_MM = 1e-9
#: RRT arcs shorter than this (mm) are dropped from the initial guess; also the slack of the piece count
#: ``ceil(length / piece_length_mm - this)``
INITIAL_PIECE_EPS_MM = 1e-9
#: the tangent at s = this (mm) is kept inside the entry cone too: half the largest axis spacing, the midpoint of
#: the first axis chord on which ``verify`` measures the entry angle
ENTRY_CHORD_MID_MM = 0.5 * TOL.axis_spacing_mm
#: longest chord of the output axis (make_channel); its sagitta is added to the separation requirement
OUT_CHORD_MM = TOL.axis_spacing_mm
#: the refined channel is sampled this much below the allowed axis spacing (mm): piece lengths at their bounds
#: are multiples of 0.5 mm, and a junction's 1e-8 mm continuity defect must not push a chord over the spacing
SAMPLE_SPACING_SLACK_MM = 1e-6
#: node positions stay this far (mm) inside the clearance grid's box beyond one grid cell (the cubic B-spline
#: sums to one from the second node on; an arc between two nodes bulges out by at most h_max^2 kappa_max / 8) ...
NODE_INSET_MM = 0.5
#: ... and the lifted interior check points this far (mm) beyond one cell
CHECK_POINT_INSET_MM = 0.05
#: a round's solution "touches" a trust radius when a node is within this (mm) of it: another round follows
TRUST_TOUCH_MM = 1e-3
#: trust radii (mm) are capped here; a capped radius is no constraint (its bound becomes UNBOUNDED_TRUST_MM2)
TRUST_RADIUS_CAP_MM = 1e3
UNBOUNDED_TRUST_MM2 = 1e12
#: a channel ends in a dwell segment (or its reversal) when its last piece starts and its axis ends within this
#: (mm) of the segment's start and tip
SEGMENT_MATCH_MM = 1e-6
#: fixed chords shorter than this (mm; repeated vertices) are dropped
MIN_CHORD_MM = 1e-9
#: IPOPT options of the warm-started later rounds (they start from the previous round's solution and multipliers)
WARM_START_IPOPT = {"warm_start_init_point": "yes", "mu_init": 1e-4, "warm_start_bound_push": 1e-6,
                    "warm_start_bound_frac": 1e-6, "warm_start_slack_bound_push": 1e-6,
                    "warm_start_slack_bound_frac": 1e-6, "warm_start_mult_bound_push": 1e-6}

#: the options a case file may set (its ``refine`` block, :class:`jointopt.case.RefineSpec`); the rest are internal
CASE_KEYS = ("time_limit_s", "max_iter", "max_rounds", "piece_length_mm", "min_piece_length_mm",
             "max_piece_length_mm", "tol", "constr_viol_tol", "extra_clearance_mm", "bend_weight_mm2",
             "clearance_weight", "joint_max_pairs", "joint_seed")


@dataclass(frozen=True, slots=True)
class RefineOptions:
    """Tunables of the refinement (lengths in mm). Defaults measured on gyn1 (see :mod:`.nlp`).

    In the case file (``refine:`` block, same names and defaults): ``time_limit_s``, ``max_iter``,
    ``max_rounds``, ``piece_length_mm``, ``min_piece_length_mm``, ``max_piece_length_mm``, ``tol``,
    ``constr_viol_tol``, ``extra_clearance_mm``, ``bend_weight_mm2``, ``clearance_weight``,
    ``joint_max_pairs``, ``joint_seed``.

    Internal, not in the case file: ``checks_per_piece``, ``clearance_cap_mm``, ``clearance_smooth_mm``,
    ``length_regularization_per_mm``, ``separation_margin_mm``, ``curvature_safety``,
    ``entry_angle_margin_deg``, ``keep_length``, ``fixed_chord_mm``, ``fixed_chord_sag_mm``,
    ``trust_region_mm``, ``pair_reach_mm``, ``mumps_pivot_order``, ``box_padding_mm``, ``interpolation``,
    ``margin_samples`` (safety margins that keep the result verifiable, the formulation's discretisation and
    smoothing, and solver plumbing: changing them is a change of the method, for the tests and experiments).
    """

    #: target length of one arc piece in the initial guess (each RRT arc is split into equal sub-arcs)
    piece_length_mm: float = REFINE_PIECE_LENGTH_MM
    #: bounds on the piece lengths during optimisation (kappa_max * max must stay <= 1 rad)
    min_piece_length_mm: float = REFINE_MIN_PIECE_LENGTH_MM
    max_piece_length_mm: float = REFINE_MAX_PIECE_LENGTH_MM
    #: check points per piece (its start node + checks_per_piece - 1 interior points)
    checks_per_piece: int = 4
    #: weight of the bending energy sum |u|^2 h (mm^2)
    bend_weight_mm2: float = REFINE_BEND_WEIGHT_MM2
    #: weight of the clearance reward per mm of channel (dimensionless) and its cap above the minimum (mm)
    clearance_weight: float = REFINE_CLEARANCE_WEIGHT
    clearance_cap_mm: float = 1.0
    #: smoothing width of the capped reward (mm)
    clearance_smooth_mm: float = 0.1
    #: weight of the piece-length regulariser sum (h_{i+1} - h_i)^2 (1/mm)
    length_regularization_per_mm: float = 1e-2
    #: clearance demanded on top of the environment's clearance + margin (mm)
    extra_clearance_mm: float = REFINE_EXTRA_CLEARANCE_MM
    #: separation demanded on top of the case's separation (mm; not on the last piece), a safety margin on
    #: top of the exact chord and sagitta terms
    separation_margin_mm: float = 0.02
    #: the curvature bound used is (1 - curvature_safety) / r_min, so round-off never breaks verification
    curvature_safety: float = 1e-3
    #: the entry cone used is max_entry_angle_deg - entry_angle_margin_deg
    entry_angle_margin_deg: float = 0.01
    #: a channel's length may not exceed its seed's (the RRT path, or the sequential result in the joint
    #: program); a refined channel that is not shorter is not used (in the joint program: one longer than its
    #: seed by more than ``TOL.refine_length_mm``, the solver's tolerance on the bound)
    keep_length: bool = True
    #: fixed axes enter the separation constraints as chords through their vertices, at most this long and
    #: deviating at most this much from the axis (the deviation is added to the requirement)
    fixed_chord_mm: float = 3.0
    fixed_chord_sag_mm: float = 0.005
    #: node positions stay within this distance of each round's start (mm; nodes far from the other channels
    #: get more) ...
    trust_region_mm: float = 4.0
    #: ... separation pairs are the check points and chords within the largest requirement + this (mm) at
    #: the round's start (the solution is re-checked against all pairs) ...
    pair_reach_mm: float = 2.0
    #: ... for at most this many rounds (a round whose solution touches a trust radius, or violates a pair
    #: left out, starts another, warm-started)
    max_rounds: int = REFINE_MAX_ROUNDS
    #: the joint program starts from the sequential result ("sequential", which is then also the fallback)
    #: or from the RRT paths ("rrt"; on gyn1 this took > 300 s)
    joint_seed: str = REFINE_JOINT_SEED
    #: the joint program is skipped (the sequential result kept) when it would start with more separation
    #: pairs: pairs couple the channels where they crowd (at the entry), and the KKT factorisation grows
    #: with that cluster (gyn1, 9 channels, ~8 900 pairs: ~0.35 s per IPOPT iteration; forced, the joint
    #: program hit a 600 s limit after 2 rounds / 445 iterations, its first round gaining 0.6 % of objective)
    joint_max_pairs: int = REFINE_JOINT_MAX_PAIRS
    #: MUMPS fill-reducing ordering (IPOPT's mumps_pivot_order; 5 = METIS was 2x faster than the default on
    #: the joint program)
    mumps_pivot_order: int = 5
    #: positions stay in the clearance grid restricted to the channels' box + this padding (mm)
    box_padding_mm: float = 15.0
    #: clearance interpolant: "cubic" (C2 B-spline of the grid values, margin measured) or "linear"
    #: (trilinear, exactly the planner's grid lookup and margin; its kinks made IPOPT cycle on gyn1)
    interpolation: str = "cubic"
    #: sample points used to measure the cubic interpolant's over-estimate of the exact clearance
    margin_samples: int = 4000
    #: IPOPT, per solve; the time limit is per program (one channel in sequential mode, the joint program)
    max_iter: int = REFINE_MAX_ITER
    time_limit_s: float = REFINE_TIME_LIMIT_S
    tol: float = REFINE_TOL
    constr_viol_tol: float = REFINE_CONSTR_VIOL_TOL

    def __post_init__(self):
        if self.checks_per_piece < 1:
            raise ValueError("checks_per_piece must be >= 1")
        if not 0 < self.min_piece_length_mm <= self.piece_length_mm <= self.max_piece_length_mm:
            raise ValueError("need 0 < min_piece_length_mm <= piece_length_mm <= max_piece_length_mm")
        if self.interpolation not in ("cubic", "linear"):
            raise ValueError("interpolation must be 'cubic' or 'linear'")
        if self.joint_seed not in ("sequential", "rrt"):
            raise ValueError("joint_seed must be 'sequential' or 'rrt'")

    @classmethod
    def from_spec(cls, spec=None, **internal) -> "RefineOptions":
        """The options of a case's ``refine`` block (:class:`jointopt.case.RefineSpec`; None = the defaults),
        with ``internal`` options (keyword arguments, e.g. for tests) on top."""
        values = {} if spec is None else {k: getattr(spec, k) for k in CASE_KEYS}
        names = {f.name for f in fields(cls)}
        unknown = set(values) - names
        if unknown:  # pragma: no cover - CASE_KEYS and the fields are kept in step by the tests
            raise ValueError(f"unknown refine option(s) {sorted(unknown)}")
        return cls(**{**values, **internal})


__all__ = ["RefineOptions", "CASE_KEYS", "ACCEPT_CONSTRAINT_VIOLATION", "ACCEPT_CONTINUITY_DEFECT_MM",
           "STRAIGHT_CURVATURE_PER_MM"]
